# Installation and packaging: the executables, the systemd unit and system user, the example
# configuration and the documentation; CPack makes a Debian package of the same tree.
#
#   cmake --install build --prefix /usr          (the unit's ExecStart follows the prefix)
#   cd build && cpack -G DEB                     (cellalign_<version>_<arch>.deb, prefix /usr)
#
# Paths are relative to the prefix, so a /usr install gives /usr/bin, /usr/lib/systemd/system,
# /usr/lib/sysusers.d, /usr/share/cellalign and /usr/share/doc/cellalign.

set(CELLALIGN_UNIT_DIR lib/systemd/system)
set(CELLALIGN_SYSUSERS_DIR lib/sysusers.d)
set(CELLALIGN_DATA_DIR share/cellalign)
set(CELLALIGN_DOC_DIR share/doc/cellalign)

install(TARGETS cellalign cellalignd cellalign-fake-camera cellalign-robot-sim RUNTIME DESTINATION bin
        COMPONENT cellalign)

# The unit names /usr/bin/cellalignd; an install under another prefix gets its own path
# written in, at install time (the prefix of `cmake --install --prefix` is only known then).
set(CELLALIGN_UNIT_SOURCE ${CMAKE_CURRENT_SOURCE_DIR}/systemd/cellalignd.service)
set(CELLALIGN_UNIT_STAGED ${CMAKE_CURRENT_BINARY_DIR}/systemd/cellalignd.service)
install(CODE "
  file(READ \"${CELLALIGN_UNIT_SOURCE}\" unit_text)
  string(REPLACE \"/usr/bin/cellalignd\" \"\${CMAKE_INSTALL_PREFIX}/bin/cellalignd\" unit_text \"\${unit_text}\")
  file(WRITE \"${CELLALIGN_UNIT_STAGED}\" \"\${unit_text}\")
  file(INSTALL DESTINATION \"\${CMAKE_INSTALL_PREFIX}/${CELLALIGN_UNIT_DIR}\" TYPE FILE
       PERMISSIONS OWNER_READ OWNER_WRITE GROUP_READ WORLD_READ FILES \"${CELLALIGN_UNIT_STAGED}\")
" COMPONENT cellalign)

# sysusers.d wants a .conf name; the package's postinst runs systemd-sysusers on it.
install(FILES systemd/cellalign.sysusers.conf DESTINATION ${CELLALIGN_SYSUSERS_DIR} RENAME cellalign.conf
        COMPONENT cellalign)

# The example config and what it refers to (its cell_file, relative to it) and the schema:
# copy them together to /etc/cellalign.
install(FILES config/cellalign.example.json config/cell.example.json config/cellalign.schema.json
        DESTINATION ${CELLALIGN_DATA_DIR} COMPONENT cellalign)

# Documentation: the project README, docs/*.md, the unit's notes as systemd.md.
file(GLOB CELLALIGN_DOCS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/docs/*.md)
install(FILES ${CMAKE_CURRENT_SOURCE_DIR}/README.md ${CELLALIGN_DOCS} DESTINATION ${CELLALIGN_DOC_DIR}
        COMPONENT cellalign)
install(FILES config/README.md DESTINATION ${CELLALIGN_DOC_DIR} RENAME config.md COMPONENT cellalign)
install(FILES systemd/README.md DESTINATION ${CELLALIGN_DOC_DIR} RENAME systemd.md COMPONENT cellalign)

# ---- CPack: one Debian package ------------------------------------------------------------
set(CPACK_GENERATOR DEB)
set(CPACK_PACKAGE_NAME cellalign)
set(CPACK_PACKAGE_VENDOR "cellalign")
set(CPACK_PACKAGE_VERSION ${PROJECT_VERSION})
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY "robot-to-workpiece alignment service for robotic drilling cells")
set(CPACK_PACKAGE_DESCRIPTION
  "cellalignd solves the workpiece frame in the robot base frame from camera images of locating
holes and the robot's flange poses, and serves it to the cell PLC over Modbus TCP. The package
holds the service (systemd unit, system user), the cellalign command-line tool, the simulated
cell's fake GigE camera and robot simulator, an example configuration and the documentation.")
set(CPACK_PACKAGING_INSTALL_PREFIX /usr)
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
set(CPACK_DEBIAN_PACKAGE_MAINTAINER "cellalign maintainers <cellalign@localhost>")
set(CPACK_DEBIAN_PACKAGE_SECTION misc)
set(CPACK_DEBIAN_PACKAGE_PRIORITY optional)
set(CPACK_DEBIAN_PACKAGE_SHLIBDEPS ON)
# RelWithDebInfo binaries carry ~140 MB of debug info each; the package ships them stripped.
set(CPACK_STRIP_FILES TRUE)
# systemd-sysusers or adduser creates the user; either is enough.
set(CPACK_DEBIAN_PACKAGE_RECOMMENDS "systemd")
set(CPACK_DEBIAN_PACKAGE_SUGGESTS "mbpoll")
set(CELLALIGN_DEB_SCRIPTS ${CMAKE_CURRENT_SOURCE_DIR}/systemd/debian)
set(CPACK_DEBIAN_PACKAGE_CONTROL_EXTRA
  ${CELLALIGN_DEB_SCRIPTS}/postinst ${CELLALIGN_DEB_SCRIPTS}/prerm ${CELLALIGN_DEB_SCRIPTS}/postrm)
set(CPACK_DEBIAN_PACKAGE_CONTROL_STRICT_PERMISSION TRUE)
include(CPack)
