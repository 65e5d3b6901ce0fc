// The hardware links of cellalignd, built from the configuration's link blocks: the one place
// that knows every driver. Each *_options function validates its block and throws ConfigError
// (file, JSON path, value), so --check-config can run them without opening anything.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "cellalign/daemon/config.hpp"
#include "cellalign/ports/camera_port.hpp"
#include "cellalign/ports/plc_port.hpp"
#include "cellalign/ports/pose_port.hpp"

namespace cellalign::daemon {

struct Links {
  std::unique_ptr<CameraPort> camera;
  std::unique_ptr<PoseSourcePort> pose_source;
  std::unique_ptr<PlcPort> plc;
  std::string realtime_note;  // why the RSI thread is not real-time, when it is not
  // What the host gives the camera link (drivers/aravis host_check.hpp), logged at start.
  std::string host_check;
  std::vector<std::string> warnings;  // logged at start: host check findings, unsafe settings
};

// Validates every link block. Throws ConfigError.
void check_link_config(const DaemonConfig& config);

// Builds (does not open) the links. Throws ConfigError for a bad block.
Links make_links(const DaemonConfig& config, PoseStore& store);

}  // namespace cellalign::daemon
