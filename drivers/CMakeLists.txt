# drivers: one folder per hardware link, each implementing a port declared in core/ with exactly
# one vendor library. Drivers never include each other: each folder's target links core and its
# own vendor library only. Simulators of the far side of a link (fake camera, robot simulator)
# live beside the driver whose protocol they speak.
# Each one is required: a missing folder is a configure error, not a product without that link.
add_subdirectory(aravis)
add_subdirectory(kuka_rsi)
add_subdirectory(kuka_modbus)
add_subdirectory(plc_modbus)
add_subdirectory(replay)
