# PLC link: the Modbus TCP server the cell PLC talks to (docs/plc-interface.md).
# libmodbus supplies the protocol constants here and the clients in the tests; framing,
# sockets and request handling are ours (see modbus_protocol.cpp for why).

add_library(cellalign_plc_modbus STATIC modbus_protocol.cpp modbus_plc_server.cpp)
target_include_directories(cellalign_plc_modbus PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(cellalign_plc_modbus PUBLIC cellalign_core Threads::Threads
  PRIVATE PkgConfig::LIBMODBUS cellalign_warnings)
