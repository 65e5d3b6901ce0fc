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

# Extra compile options of the test targets (a list; empty by default). CI's trees set -O0
# (.ci/build, .ci/sanitize's ASan tree): a test source then compiles in half the time
# (test_session.cpp under ASan+UBSan: 51 s at -O1, 27 s at -O0; in the normal tree 44 s at -O2 -g,
# 24 s at -O0 -g), while what it tests (core, drivers, daemon, the simulator) keeps the
# tree's level, and a test whose own code is light takes as long as before
# (Detection.RingAccuracyOverTiltBlurNoise: 108 s at -O1, 110 s at -O0). Targets whose own code
# does the heavy numerical work keep the tree's level: the benches, and the tests below
# (SolverGuidance.FirstOrderTruthMatchesMonteCarlo: 91 s at -O1, 173 s at -O0). docs/ci.md.
set(CELLALIGN_TEST_COMPILE_OPTIONS "" CACHE STRING "extra compile options of the test targets (not the numerical ones)")
set(CELLALIGN_NUMERICAL_TESTS test_solver test_solver_guidance test_minimal_solvers test_geometry
  test_calibration test_calibration_plate test_hole_correction test_controller_holes)
# And the timing tests' own code keeps the tree's level too: the client side of the latency bars
# (the e2e harness, which also compiles two of the daemon's sources, and the soak; the benches
# match ^bench_ below).
set(CELLALIGN_TIMING_CLIENTS cellalign_e2e_harness soak_cell)
function(cellalign_test_compile_options directory)
  get_property(targets DIRECTORY ${directory} PROPERTY BUILDSYSTEM_TARGETS)
  foreach(target ${targets})
    get_target_property(type ${target} TYPE)
    if(type STREQUAL "EXECUTABLE" OR type STREQUAL "STATIC_LIBRARY")
      if(NOT target IN_LIST CELLALIGN_NUMERICAL_TESTS AND NOT target IN_LIST CELLALIGN_TIMING_CLIENTS
          AND NOT target MATCHES "^bench_")
        target_compile_options(${target} PRIVATE ${CELLALIGN_TEST_COMPILE_OPTIONS})
      endif()
    endif()
  endforeach()
  get_property(subdirectories DIRECTORY ${directory} PROPERTY SUBDIRECTORIES)
  foreach(subdirectory ${subdirectories})
    cellalign_test_compile_options(${subdirectory})
  endforeach()
endfunction()
if(CELLALIGN_TEST_COMPILE_OPTIONS)
  cellalign_test_compile_options(${CMAKE_CURRENT_SOURCE_DIR})
endif()
