# core: the domain. No I/O, no threads, no driver. Depends on std, Eigen, Ceres, OpenCV,
# nlohmann-json only; the link line below is the rule, and nothing here may name a driver.
file(GLOB CELLALIGN_CORE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
add_library(cellalign_core STATIC ${CELLALIGN_CORE_SOURCES})
add_library(cellalign::core ALIAS cellalign_core)
target_include_directories(cellalign_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(cellalign_core
  PUBLIC Eigen3::Eigen nlohmann_json::nlohmann_json
  PRIVATE Ceres::ceres opencv_core opencv_imgproc opencv_calib3d opencv_features2d cellalign_warnings)
set_target_properties(cellalign_core PROPERTIES POSITION_INDEPENDENT_CODE ON)

# The simulated cell (ground truth for tests, benchmarks and the demo). Pure computation too.
file(GLOB CELLALIGN_SIM_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/sim/*.cpp)
add_library(cellalign_sim STATIC ${CELLALIGN_SIM_SOURCES})
add_library(cellalign::sim ALIAS cellalign_sim)
target_include_directories(cellalign_sim PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(cellalign_sim PUBLIC cellalign_core PRIVATE opencv_core opencv_imgproc cellalign_warnings)
