# Camera link tests: AravisCamera against GigE Vision peers on 127.0.0.1 (our fake camera process
# and aravis' arv-fake-gv-camera-0.8). Every peer binds 127.0.0.1:3956 (GVCP's fixed port), so the
# tests take the RESOURCE_LOCK gige_loopback_3956: any other suite that starts a fake GigE camera
# on loopback must take the same lock.
include(GoogleTest)
add_executable(test_aravis_camera ${CMAKE_CURRENT_SOURCE_DIR}/test_aravis_camera.cpp)
target_link_libraries(test_aravis_camera PRIVATE cellalign_aravis GTest::gtest GTest::gtest_main
  opencv_core opencv_imgcodecs cellalign_warnings)
target_compile_definitions(test_aravis_camera PRIVATE
  CELLALIGN_FAKE_CAMERA="$<TARGET_FILE:cellalign-fake-camera>")
add_dependencies(test_aravis_camera cellalign-fake-camera)
gtest_discover_tests(test_aravis_camera DISCOVERY_TIMEOUT 60
  PROPERTIES TIMEOUT 120 RESOURCE_LOCK gige_loopback_3956)

# Frame-to-trigger ordering across wall-clock steps (no camera needed).
add_executable(test_frame_order ${CMAKE_CURRENT_SOURCE_DIR}/test_frame_order.cpp)
target_link_libraries(test_frame_order PRIVATE cellalign_aravis GTest::gtest GTest::gtest_main cellalign_warnings)
gtest_discover_tests(test_frame_order DISCOVERY_TIMEOUT 60)

# Stream-thread readiness through /proc (no camera needed).
add_executable(test_thread_probe ${CMAKE_CURRENT_SOURCE_DIR}/test_thread_probe.cpp)
target_link_libraries(test_thread_probe PRIVATE cellalign_aravis GTest::gtest GTest::gtest_main Threads::Threads
  cellalign_warnings)
gtest_discover_tests(test_thread_probe DISCOVERY_TIMEOUT 60)

# The fake camera through plain libaravis: it honours TriggerMode.
find_package(PkgConfig REQUIRED)
pkg_check_modules(ARAVIS REQUIRED IMPORTED_TARGET aravis-0.8)
add_executable(test_fake_camera_trigger ${CMAKE_CURRENT_SOURCE_DIR}/test_fake_camera_trigger.cpp)
target_link_libraries(test_fake_camera_trigger PRIVATE PkgConfig::ARAVIS GTest::gtest GTest::gtest_main
  opencv_core opencv_imgcodecs cellalign_warnings)
target_compile_definitions(test_fake_camera_trigger PRIVATE
  CELLALIGN_FAKE_CAMERA="$<TARGET_FILE:cellalign-fake-camera>")
add_dependencies(test_fake_camera_trigger cellalign-fake-camera)
gtest_discover_tests(test_fake_camera_trigger DISCOVERY_TIMEOUT 60
  PROPERTIES TIMEOUT 60 RESOURCE_LOCK gige_loopback_3956)

# Link bench: frames per second and trigger-to-frame latency, 2048 x 1712 Mono8 over loopback.
add_executable(bench_camera_link ${CMAKE_CURRENT_SOURCE_DIR}/bench_camera_link.cpp)
target_link_libraries(bench_camera_link PRIVATE cellalign_aravis opencv_core opencv_imgproc opencv_imgcodecs cellalign_warnings)
target_compile_definitions(bench_camera_link PRIVATE
  CELLALIGN_FAKE_CAMERA="$<TARGET_FILE:cellalign-fake-camera>")
add_dependencies(bench_camera_link cellalign-fake-camera)
