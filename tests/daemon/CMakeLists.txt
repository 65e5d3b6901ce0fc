# Daemon tests. Each block belongs to one test area; append your own block, do not rewrite others.
include(GoogleTest)

# --- systemd tests ---
# The sd_notify protocol of cellalignd against a NOTIFY_SOCKET the test owns, and the shipped
# unit (systemd-analyze verify / security --offline, sysusers.d). Skip when systemd-analyze is absent.
add_executable(test_systemd_notify ${CMAKE_CURRENT_SOURCE_DIR}/test_systemd_notify.cpp
  ${PROJECT_SOURCE_DIR}/daemon/cellalign/service_sandbox.cpp)
target_include_directories(test_systemd_notify PRIVATE ${PROJECT_SOURCE_DIR}/daemon/cellalign)
target_link_libraries(test_systemd_notify PRIVATE GTest::gtest GTest::gtest_main nlohmann_json::nlohmann_json
  opencv_core opencv_imgcodecs Threads::Threads cellalign_warnings)
target_compile_definitions(test_systemd_notify PRIVATE
  CELLALIGND="$<TARGET_FILE:cellalignd>"
  CELLALIGN_TEST_DATA="${PROJECT_SOURCE_DIR}/tests/data")
add_dependencies(test_systemd_notify cellalignd)
gtest_discover_tests(test_systemd_notify DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 120 LABELS systemd)

add_executable(test_service_unit ${CMAKE_CURRENT_SOURCE_DIR}/test_service_unit.cpp
  ${PROJECT_SOURCE_DIR}/daemon/cellalign/service_sandbox.cpp)
target_include_directories(test_service_unit PRIVATE ${PROJECT_SOURCE_DIR}/daemon/cellalign)
target_link_libraries(test_service_unit PRIVATE GTest::gtest GTest::gtest_main cellalign_warnings)
target_compile_definitions(test_service_unit PRIVATE
  CELLALIGND="$<TARGET_FILE:cellalignd>"
  CELLALIGN_SYSTEMD_DIR="${PROJECT_SOURCE_DIR}/systemd")
add_dependencies(test_service_unit cellalignd)
gtest_discover_tests(test_service_unit DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 120 LABELS systemd)

# `cmake --install` into a temporary prefix (needs every installed executable built).
add_test(NAME systemd_install_layout
  COMMAND sh ${CMAKE_CURRENT_SOURCE_DIR}/systemd/check_install.sh ${CMAKE_BINARY_DIR})
set_tests_properties(systemd_install_layout PROPERTIES TIMEOUT 180 LABELS systemd)
# --- end of systemd tests ---

# --- e2e tests ---
# End to end through the PLC registers: fake GigE camera, robot simulator and cellalignd on
# loopback (tests/daemon/harness.*), or `cellalign cell --external-plc`; a libmodbus client,
# mbpoll and pymodbus (each skipped when absent). Every test asks for its own 127.0.0.x camera
# address and uses free ports; where loopback carries only 127.0.0.1 (aravis' fake device binds
# only to an address an interface has) the cameras share 127.0.0.1 under a RESOURCE_LOCK.
# Label e2e; `ctest -L e2e`.
add_library(cellalign_e2e_harness STATIC ${CMAKE_CURRENT_SOURCE_DIR}/harness.cpp
  ${PROJECT_SOURCE_DIR}/daemon/cellalign/child_process.cpp ${PROJECT_SOURCE_DIR}/daemon/cellalign/service_sandbox.cpp)
target_include_directories(cellalign_e2e_harness PUBLIC ${CMAKE_CURRENT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/daemon/cellalign)
target_link_libraries(cellalign_e2e_harness PUBLIC cellalign_daemon cellalign_core cellalign_sim PkgConfig::LIBMODBUS
  Threads::Threads GTest::gtest PRIVATE cellalign_warnings)
target_compile_definitions(cellalign_e2e_harness PRIVATE
  CELLALIGN_BIN_DIR="${CMAKE_BINARY_DIR}/bin"
  CELLALIGN_E2E_CACHE="${CMAKE_CURRENT_BINARY_DIR}/e2e-cache"
  CELLALIGN_E2E_WORK="${CMAKE_CURRENT_BINARY_DIR}/e2e-work")
set(E2E_TOOLS cellalign cellalignd cellalign-fake-camera cellalign-robot-sim)

file(GLOB CELLALIGN_E2E_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_e2e*.cpp)
foreach(test_source ${CELLALIGN_E2E_TESTS})
  get_filename_component(test_name ${test_source} NAME_WE)
  add_executable(${test_name} ${test_source})
  target_link_libraries(${test_name} PRIVATE cellalign_e2e_harness GTest::gtest GTest::gtest_main cellalign_warnings)
  add_dependencies(${test_name} ${E2E_TOOLS})
  # The lock: on a loopback with only 127.0.0.1 every fake camera needs 127.0.0.1:3956.
  gtest_discover_tests(${test_name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600 LABELS e2e
    RESOURCE_LOCK gige_loopback_3956)
endforeach()

# The timing benches: each prints its table and exits 1 on a missed bar. Label timing: .ci/test
# runs them alone, after the rest, one at a time (their bars are latency bars).
#   bench_plc_job   CAPTURE -> acknowledgement and robot release, SOLVE, NEW_JOB after SOLVE,
#                   the report of 48 captures;
#   bench_plc_poll  16 polling clients and one answered BUSY while the worker fsyncs frames.
add_executable(bench_plc_job ${CMAKE_CURRENT_SOURCE_DIR}/bench_plc_job.cpp)
target_link_libraries(bench_plc_job PRIVATE cellalign_e2e_harness cellalign_warnings)
add_dependencies(bench_plc_job ${E2E_TOOLS})
add_test(NAME bench_plc_job_48 COMMAND bench_plc_job --captures 48 --solves 5)
add_executable(bench_plc_poll ${CMAKE_CURRENT_SOURCE_DIR}/bench_plc_poll.cpp)
target_link_libraries(bench_plc_poll PRIVATE cellalign_e2e_harness cellalign_warnings)
add_dependencies(bench_plc_poll ${E2E_TOOLS})
add_test(NAME bench_plc_poll_24 COMMAND bench_plc_poll --captures 24)
set_tests_properties(bench_plc_job_48 bench_plc_poll_24 PROPERTIES TIMEOUT 600 LABELS "timing;e2e" RUN_SERIAL TRUE
  RESOURCE_LOCK gige_loopback_3956)

# The soak: job loop, 16 state-block clients at 50 Hz, RSI at 250 Hz, resources watched
# (tests/daemon/soak_cell.cpp says what is measured and bounded). Three minutes, at the
# contract's bounds (RSI unanswered <= 0.1 %, heartbeat gap <= 200 ms). Labels soak and timing:
# .ci/test runs it alone after the rest (`ctest -L timing`) and prints its table; a longer run is
# `build/tests/daemon/soak_cell --seconds 3600`.
add_executable(soak_cell ${CMAKE_CURRENT_SOURCE_DIR}/soak_cell.cpp)
target_link_libraries(soak_cell PRIVATE cellalign_e2e_harness cellalign_warnings)
add_dependencies(soak_cell ${E2E_TOOLS})
add_test(NAME soak_cell_3min COMMAND soak_cell --seconds 180 --max-rsi-unanswered-pct 0.1 --max-heartbeat-gap-ms 200)
set_tests_properties(soak_cell_3min PROPERTIES TIMEOUT 900 LABELS "soak;timing;e2e" RUN_SERIAL TRUE
  RESOURCE_LOCK gige_loopback_3956)
# --- end of e2e tests ---
