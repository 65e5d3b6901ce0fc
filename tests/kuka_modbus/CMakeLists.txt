# The Modbus pose source against a libmodbus server thread inside the test (loopback, port 0).
include(GoogleTest)
add_executable(test_modbus_pose_source ${CMAKE_CURRENT_SOURCE_DIR}/test_modbus_pose_source.cpp)
target_link_libraries(test_modbus_pose_source PRIVATE cellalign_kuka_modbus cellalign_core PkgConfig::LIBMODBUS
  GTest::gtest GTest::gtest_main Threads::Threads cellalign_warnings)
gtest_discover_tests(test_modbus_pose_source DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 120)

# Sample rate, spacing and round trip on loopback (prints a table; not a ctest test).
add_executable(bench_modbus_pose ${CMAKE_CURRENT_SOURCE_DIR}/bench_modbus_pose.cpp)
target_link_libraries(bench_modbus_pose PRIVATE cellalign_kuka_modbus cellalign_core PkgConfig::LIBMODBUS
  Threads::Threads cellalign_warnings)
