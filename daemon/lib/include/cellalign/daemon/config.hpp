// The daemon's configuration (cellalign.config/1), one JSON file; config/README.md documents it
// and config/cellalign.example.json is the shipped example.
//
// What the cell is (camera intrinsics, hand-eye, locating points, target) is a session document
// without observations: the `cell` block, or a file named by `cell_file`. Every job's session is
// this template plus the job's observations, so the calibration outputs drop straight in.
// Link blocks are kept as JSON here and turned into driver options by cellalignd (core and this
// library know no driver).
#pragma once

#include <cstdint>
#include <filesystem>
#include <stdexcept>
#include <string>

#include <nlohmann/json.hpp>

#include "cellalign/detection.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/job.hpp"
#include "cellalign/ports/pose_port.hpp"
#include "cellalign/register_codec.hpp"
#include "cellalign/session.hpp"
#include "cellalign/solver.hpp"

namespace cellalign::daemon {

// A configuration error: names the file, the JSON path, the bad value and what was expected.
class ConfigError : public std::runtime_error {
 public:
  ConfigError(const std::filesystem::path& file, const std::string& path, const std::string& message)
      : std::runtime_error(file.string() + ": " + (path.empty() ? "" : path + ": ") + message), path_(path) {}
  const std::string& path() const noexcept { return path_; }

 private:
  std::string path_;
};

struct CameraLinkConfig {
  std::string driver = "aravis";  // aravis | replay
  double frame_timeout_ms = 2000;
  nlohmann::json options = nlohmann::json::object();  // the whole block, for the driver
};

struct RobotLinkConfig {
  std::string driver = "rsi";  // rsi | modbus | replay
  Transform flange_from_tool = Transform::Identity();  // the TOOL the robot program uses
  Transform world_from_base = Transform::Identity();   // the BASE it uses (robot base = world)
  double max_pose_age_ms = 100;     // a pose older than this is stale
  double max_pose_gap_ms = 50;      // interpolation across a larger gap is refused
  StillnessOptions stillness;
  nlohmann::json options = nlohmann::json::object();
};

struct PlcConfig {
  std::string bind_address = "127.0.0.1";
  int port = 1502;
  int unit_id = 1;
  int base_address = 0;
  WordOrder float_word_order = WordOrder::abcd;
  int max_connections = 8;
  double idle_timeout_ms = 60000;
  double heartbeat_timeout_ms = 0;  // 0: PLC heartbeat not supervised
  nlohmann::json options = nlohmann::json::object();
};

struct StorageConfig {
  std::filesystem::path state_directory = "/var/lib/cellalign";
  int keep_jobs = 50;
  double pose_log_before_ms = 1000;  // pose stream kept around each capture
  double pose_log_after_ms = 200;
};

// Bounds of one worker operation: past them the watchdog stops its pings (systemd restarts).
struct WatchdogConfig {
  double capture_bound_ms = 30000;  // CAPTURE, NEW_JOB, ABORT_JOB
  double solve_bound_ms = 300000;   // SOLVE (solve, hole correction, re-solve)
};

struct DaemonConfig {
  std::filesystem::path file;       // where it was read from
  std::string digest;               // FNV-1a 64 of the file's bytes, hex (reports, logs)
  nlohmann::json document;          // the whole file as read (each job keeps a copy)
  nlohmann::json cell_template;     // session document, observations []
  Session cell;                     // parsed template
  // Dates (Unix seconds, UTC) of the cell's camera and hand_eye provenance; nullopt: not recorded.
  std::optional<std::int64_t> camera_calibrated_utc;
  std::optional<std::int64_t> hand_eye_calibrated_utc;
  DetectionOptions detection;
  CameraLinkConfig camera;
  RobotLinkConfig robot;
  PlcConfig plc;
  SolveOptions solver;
  Tolerances tolerances;
  StorageConfig storage;
  double still_wait_ms = 1500;      // CAPTURE waits this long for the robot to settle
  WatchdogConfig watchdog;
  std::string log_level = "info";
};

// Reads and validates. Throws ConfigError (file, JSON path, value, expectation).
DaemonConfig load_config(const std::filesystem::path& file);
// The same from text already read (`file` only names it in messages). Throws ConfigError.
DaemonConfig parse_config(const std::string& text, const std::filesystem::path& file);

}  // namespace cellalign::daemon
