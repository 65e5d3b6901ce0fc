cmake_minimum_required(VERSION 3.25)
project(cellalign VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "" FORCE)
endif()

option(CELLALIGN_WERROR "Treat warnings as errors" OFF)
option(CELLALIGN_BUILD_TESTS "Build tests and benchmarks" ON)
# The sanitizer trees build what their ctest runs: the benches that are no ctest, and the timing
# tests (label timing, not run under instrumentation), are left out of `all` (docs/ci.md).
option(CELLALIGN_CTEST_TARGETS_ONLY "Leave benches that are no ctest and the timing tests out of the default build" OFF)

# The linker, as -fuse-ld=<name> (empty: the compiler's default). CI's scripts (.ci/build,
# .ci/sanitize, .ci/fuzz) link with mold (.ci/setup installs it): the test executables link in a
# third of ld.bfd's time (test_controller: 4.6 s with bfd, 1.4 s with mold; docs/ci.md).
set(CELLALIGN_LINKER "" CACHE STRING "linker passed as -fuse-ld= (empty: the compiler's default)")
if(CELLALIGN_LINKER)
  find_program(CELLALIGN_LINKER_PATH NAMES ld.${CELLALIGN_LINKER} REQUIRED)
  add_link_options(-fuse-ld=${CELLALIGN_LINKER})
  message(STATUS "cellalign: linking with ${CELLALIGN_LINKER_PATH}")
endif()

# Warnings for our own code only; third-party headers come in as SYSTEM through imported targets.
add_library(cellalign_warnings INTERFACE)
target_compile_options(cellalign_warnings INTERFACE
  -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion -Wnon-virtual-dtor
  -Wold-style-cast -Woverloaded-virtual -Wdouble-promotion -Wformat=2
  $<$<BOOL:${CELLALIGN_WERROR}>:-Werror>)

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(Ceres 2.1 REQUIRED)
find_package(OpenCV 4 REQUIRED COMPONENTS core imgproc imgcodecs calib3d features2d)
find_package(nlohmann_json 3.10 REQUIRED)
find_package(spdlog REQUIRED)
find_package(CLI11 REQUIRED)
find_package(Threads REQUIRED)
# libmodbus has no CMake package: found once here, through pkg-config, for the whole tree (the PLC
# server's protocol constants, the pose gateway driver, the built-in PLC of `cellalign cell`, the
# test clients). GLOBAL: the imported target PkgConfig::LIBMODBUS is seen in every folder.
find_package(PkgConfig REQUIRED)
pkg_check_modules(LIBMODBUS REQUIRED IMPORTED_TARGET GLOBAL libmodbus>=3.1.6)

add_subdirectory(core)
add_subdirectory(drivers)
add_subdirectory(daemon)

# Installation (binaries, systemd unit, example config) and packaging (CPack .deb).
include(cmake/install.cmake)

if(CELLALIGN_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  find_package(benchmark REQUIRED)
  add_subdirectory(tests)
  if(CELLALIGN_CTEST_TARGETS_ONLY)
    # bench_detection is a ctest (detection_bars) that the ASan stage leaves out (.ci/hardening).
    set_target_properties(bench_solve_time bench_minimal_solvers bench_detection bench_detection_speed bench_render
      bench_board_detection bench_camera_link bench_rsi_latency bench_plc_server bench_pose_log bench_modbus_pose
      bench_plc_job bench_plc_poll soak_cell PROPERTIES EXCLUDE_FROM_ALL TRUE)
  endif()
endif()
