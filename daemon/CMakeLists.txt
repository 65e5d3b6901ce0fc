# daemon: executables and wiring.
#
# cellalign_daemon: what cellalignd and the command-line tool share: configuration, file helpers,
# the job store, the cell controller. It talks to hardware only through the ports of core, so it
# links no driver; the executables below wire the drivers in.
file(GLOB CELLALIGN_DAEMON_LIB_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/lib/src/*.cpp)
add_library(cellalign_daemon STATIC ${CELLALIGN_DAEMON_LIB_SOURCES})
target_include_directories(cellalign_daemon PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/lib/include)
target_link_libraries(cellalign_daemon PUBLIC cellalign_core spdlog::spdlog Threads::Threads
  PRIVATE opencv_core opencv_imgproc opencv_imgcodecs cellalign_warnings)
target_compile_definitions(cellalign_daemon PRIVATE CELLALIGN_VERSION="${PROJECT_VERSION}")

# The command-line tool. libmodbus: the built-in PLC of `cellalign cell`. OpenSSL's libcrypto: the
# SHA-256 of each input in a calibration's provenance.
find_package(OpenSSL 3 REQUIRED COMPONENTS Crypto)
file(GLOB CELLALIGN_CLI_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cellalign/*.cpp)
add_executable(cellalign ${CELLALIGN_CLI_SOURCES})
target_link_libraries(cellalign PRIVATE cellalign_daemon cellalign_replay cellalign_core cellalign_sim CLI11::CLI11 spdlog::spdlog
  opencv_core opencv_imgproc opencv_imgcodecs PkgConfig::LIBMODBUS OpenSSL::Crypto Threads::Threads cellalign_warnings)
target_compile_definitions(cellalign PRIVATE CELLALIGN_VERSION="${PROJECT_VERSION}")

# cellalignd: the service. It is the one place that wires every driver.
set(CELLALIGND_DRIVERS cellalign_aravis cellalign_kuka_rsi cellalign_kuka_modbus cellalign_plc_modbus cellalign_replay)
pkg_check_modules(SYSTEMD REQUIRED IMPORTED_TARGET libsystemd)
file(GLOB CELLALIGND_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cellalignd/*.cpp)
add_executable(cellalignd ${CELLALIGND_SOURCES})
target_link_libraries(cellalignd PRIVATE cellalign_daemon cellalign_core ${CELLALIGND_DRIVERS} CLI11::CLI11
  spdlog::spdlog PkgConfig::SYSTEMD Threads::Threads cellalign_warnings)
target_compile_definitions(cellalignd PRIVATE CELLALIGN_VERSION="${PROJECT_VERSION}" SPDLOG_ENABLE_SYSTEMD)

# Every executable of the product lands in one bin/ directory, so `cellalign cell` finds its
# siblings in the build tree exactly as in an installation.
set_target_properties(cellalign cellalignd cellalign-fake-camera cellalign-robot-sim
  PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
