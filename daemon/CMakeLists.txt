# daemon: executables and wiring.
file(GLOB CELLALIGN_CLI_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cellalign/*.cpp)
add_executable(cellalign ${CELLALIGN_CLI_SOURCES})
target_link_libraries(cellalign PRIVATE cellalign_core cellalign_sim CLI11::CLI11 spdlog::spdlog
  opencv_core opencv_imgproc opencv_imgcodecs cellalign_warnings)
target_compile_definitions(cellalign PRIVATE CELLALIGN_VERSION="${PROJECT_VERSION}")
