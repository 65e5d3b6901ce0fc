# PLC server tests: the socket-free protocol part, and the server over loopback sockets with
# libmodbus (and mbpoll / pymodbus when installed) as clients. Ephemeral ports only.
include(GoogleTest)

add_executable(test_modbus_protocol test_modbus_protocol.cpp)
target_link_libraries(test_modbus_protocol PRIVATE cellalign_plc_modbus GTest::gtest
  GTest::gtest_main cellalign_warnings)
gtest_discover_tests(test_modbus_protocol DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 60)

add_executable(test_modbus_plc_server test_modbus_plc_server.cpp)
target_link_libraries(test_modbus_plc_server PRIVATE cellalign_plc_modbus PkgConfig::LIBMODBUS
  GTest::gtest GTest::gtest_main Threads::Threads cellalign_warnings)
gtest_discover_tests(test_modbus_plc_server DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 120)

# Response-time percentiles for N clients polling the state block (not a ctest).
add_executable(bench_plc_server bench_plc_server.cpp)
target_link_libraries(bench_plc_server PRIVATE cellalign_plc_modbus PkgConfig::LIBMODBUS
  Threads::Threads cellalign_warnings)

# Fuzz target for the request handler and framer. With clang a libFuzzer binary (run it with
# a time bound, e.g. `fuzz_modbus_request -max_total_time=60`); with gcc a standalone driver
# whose bounded pseudo-random campaign runs as a ctest.
add_executable(fuzz_modbus_request fuzz_modbus_request.cpp)
target_link_libraries(fuzz_modbus_request PRIVATE cellalign_plc_modbus cellalign_warnings)
if(CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  target_compile_definitions(fuzz_modbus_request PRIVATE CELLALIGN_LIBFUZZER)
  target_compile_options(fuzz_modbus_request PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_options(fuzz_modbus_request PRIVATE -fsanitize=fuzzer,address,undefined)
else()
  add_test(NAME fuzz_modbus_request_smoke COMMAND fuzz_modbus_request)
  set_tests_properties(fuzz_modbus_request_smoke PROPERTIES TIMEOUT 120)
endif()
