# The robot pose over Modbus TCP (a gateway or the PLC exposes it in registers); libmodbus only.
add_library(cellalign_kuka_modbus STATIC ${CMAKE_CURRENT_SOURCE_DIR}/modbus_pose_source.cpp)
target_include_directories(cellalign_kuka_modbus PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(cellalign_kuka_modbus PUBLIC cellalign_core Threads::Threads
  PRIVATE PkgConfig::LIBMODBUS cellalign_warnings)
