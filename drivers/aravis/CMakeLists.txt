# The GigE Vision camera link: AravisCamera (CameraPort through libaravis) and the fake camera
# that speaks the same protocol on a local address (libaravis' ArvGvFakeCamera).
find_package(PkgConfig REQUIRED)
pkg_check_modules(ARAVIS REQUIRED IMPORTED_TARGET aravis-0.8)

add_library(cellalign_aravis STATIC ${CMAKE_CURRENT_SOURCE_DIR}/src/aravis_camera.cpp
  ${CMAKE_CURRENT_SOURCE_DIR}/src/thread_probe.cpp ${CMAKE_CURRENT_SOURCE_DIR}/src/host_check.cpp)
add_library(cellalign::aravis ALIAS cellalign_aravis)
target_include_directories(cellalign_aravis PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(cellalign_aravis PUBLIC cellalign_core Threads::Threads
  PRIVATE PkgConfig::ARAVIS cellalign_warnings)

# A tool, not a driver: it reads the PNG/PGM frames with OpenCV imgcodecs besides libaravis.
add_executable(cellalign-fake-camera ${CMAKE_CURRENT_SOURCE_DIR}/fake_camera/fake_camera_main.cpp)
target_link_libraries(cellalign-fake-camera PRIVATE PkgConfig::ARAVIS opencv_core opencv_imgcodecs
  Threads::Threads cellalign_warnings)
