# One executable per test file, so a test file that does not build only takes itself down.
file(GLOB CELLALIGN_UNIT_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/unit/test_*.cpp)
include(GoogleTest)
foreach(test_source ${CELLALIGN_UNIT_TESTS})
  get_filename_component(test_name ${test_source} NAME_WE)
  add_executable(${test_name} ${test_source})
  target_link_libraries(${test_name} PRIVATE cellalign_daemon cellalign_core cellalign_sim GTest::gtest GTest::gmock
    GTest::gtest_main Ceres::ceres opencv_core opencv_imgproc opencv_imgcodecs opencv_calib3d cellalign_warnings)
  target_compile_definitions(${test_name} PRIVATE
    CELLALIGN_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}/data"
    CELLALIGN_CLI="$<TARGET_FILE:cellalign>")
  add_dependencies(${test_name} cellalign)
  gtest_discover_tests(${test_name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600)
endforeach()

file(GLOB CELLALIGN_BENCHES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench/*.cpp)
foreach(bench_source ${CELLALIGN_BENCHES})
  get_filename_component(bench_name ${bench_source} NAME_WE)
  add_executable(${bench_name} ${bench_source})
  # OpenCV for the baselines the detector bench measures itself against (contours, blob detector).
  target_link_libraries(${bench_name} PRIVATE cellalign_core cellalign_sim benchmark::benchmark
    opencv_core opencv_imgproc opencv_features2d cellalign_warnings)
endforeach()

# The solver's accuracy bars (a table on stdout; fails when a bar is missed). Not a timing test.
# 5000 trials (about 20 s): at 200 the medians scatter by 1 to 2 %, as much as some bars' margins.
# The ASan build runs 500 (the first 500 of the same trials; 5000 take 9 minutes there): it
# checks memory, the normal build checks the statistics.
set(CELLALIGN_SOLVER_BENCH_TRIALS 5000 CACHE STRING "trials of the solver accuracy ctest")
add_test(NAME solver_accuracy_bars COMMAND bench_solver_accuracy ${CELLALIGN_SOLVER_BENCH_TRIALS} 1)
set_tests_properties(solver_accuracy_bars PROPERTIES TIMEOUT 900)

# The detector's bars (issue 16): in each tilt bin ring RMS <= 0.02 px, hole RMS <= 0.04 px, no
# good target refused, per-axis RMS over the mean reported sigma in 0.67..1.5; no false detection
# on the distractor frames as a ring or as a hole. The bench's fixed set of 8 frames per kind and
# bin and 10 distractor frames (about 80 s; the same bars as the full bench, which prints the same
# table: `bench_detection --per-bin 16 --distractors 20 --no-baselines`, about 3 minutes). Not run
# under ASan (.ci/hardening says why).
set(CELLALIGN_DETECTION_BENCH_PER_BIN 8 CACHE STRING "frames per kind and tilt bin of the detection ctest")
set(CELLALIGN_DETECTION_BENCH_DISTRACTORS 10 CACHE STRING "distractor frames of the detection ctest")
add_test(NAME detection_bars COMMAND bench_detection --per-bin ${CELLALIGN_DETECTION_BENCH_PER_BIN}
  --distractors ${CELLALIGN_DETECTION_BENCH_DISTRACTORS} --no-baselines)
set_tests_properties(detection_bars PROPERTIES TIMEOUT 1800)

# Board detection on the paper camera's full-size frames: every frame decided in <= 2 s, three
# timed runs each (a timing bar: label timing, run alone after the rest).
add_test(NAME board_detection_full_size COMMAND bench_board_detection 3)
set_tests_properties(board_detection_full_size PROPERTIES TIMEOUT 300 LABELS timing RUN_SERIAL TRUE)

# Driver and daemon tests: one folder each, with its own CMakeLists (they link driver targets).
foreach(suite aravis kuka_rsi kuka_modbus plc_modbus replay daemon fuzz)
  add_subdirectory(${suite})
endforeach()
