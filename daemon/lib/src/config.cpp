#include "cellalign/daemon/config.hpp"
#include "cellalign/provenance.hpp"
#include "cellalign/daemon/config_reader.hpp"
#include "cellalign/daemon/files.hpp"

#include <cmath>
#include <cstdio>
#include <fstream>
#include <sstream>

#include "cellalign/target_json.hpp"

namespace cellalign::daemon {
namespace {

using nlohmann::json;

constexpr std::size_t kMaxConfigBytes = 4u << 20;


// Bounded like every input; the message of files::read_file_bounded already names the file.
std::string read_bounded(const std::filesystem::path& file) {
  try {
    return files::read_file_bounded(file, kMaxConfigBytes);
  } catch (const std::exception& e) {
    std::string why = e.what();
    const std::string prefix = file.string() + ": ";
    if (why.rfind(prefix, 0) == 0) why.erase(0, prefix.size());
    throw ConfigError(file, "", why);
  }
}

std::string fnv1a_hex(const std::string& bytes) {
  std::uint64_t h = 1469598103934665603ull;
  for (const unsigned char c : bytes) {
    h ^= c;
    h *= 1099511628211ull;
  }
  char out[17];
  std::snprintf(out, sizeof out, "%016llx", static_cast<unsigned long long>(h));
  return out;
}

}  // namespace

DaemonConfig parse_config(const std::string& text, const std::filesystem::path& file) {
  const ConfigReader r(file);
  json doc;
  try {
    doc = parse_json_text(text);
  } catch (const FormatError& e) {
    throw ConfigError(file, e.path(), e.what());
  }
  if (!doc.is_object()) r.fail("", "expected a JSON object (a cellalign.config/1 document)");
  if (r.text(doc, "", "format", "") != "cellalign.config/1")
    r.fail("format", "expected \"cellalign.config/1\", got " + (doc.contains("format") ? config_preview(doc["format"]) : "nothing"));
  r.check_keys(doc, "", {"format", "cell", "cell_file", "camera_link", "robot_link", "plc", "solver", "tolerances",
                         "storage", "capture", "watchdog", "log"});

  DaemonConfig c;
  c.file = file;
  c.digest = fnv1a_hex(text);
  c.document = doc;

  // The cell: inline, or a session file relative to the config file.
  const json* cell = r.find(doc, "cell");
  const json* cell_file = r.find(doc, "cell_file");
  if ((cell == nullptr) == (cell_file == nullptr)) r.fail("cell", "expected exactly one of \"cell\" or \"cell_file\"");
  std::filesystem::path cell_origin = file;
  if (cell_file != nullptr) {
    if (!cell_file->is_string()) r.fail("cell_file", "expected a path, got " + config_preview(*cell_file));
    std::filesystem::path p = cell_file->get<std::string>();
    if (p.is_relative()) p = file.parent_path() / p;
    cell_origin = p;
    try {
      c.cell_template = parse_json_text(read_bounded(p));
    } catch (const FormatError& e) {
      throw ConfigError(p, e.path(), e.what());
    }
  } else {
    c.cell_template = *cell;
  }
  if (!c.cell_template.is_object()) r.fail("cell", "expected a session document without observations");
  if (!c.cell_template.contains("observations")) c.cell_template["observations"] = json::array();
  if (!c.cell_template["observations"].is_array() || !c.cell_template["observations"].empty())
    r.fail(cell ? "cell.observations" : "observations", "expected [] (jobs add the observations)");
  const std::string cell_prefix = cell != nullptr ? "cell" : "";
  try {
    c.cell = parse_session(c.cell_template);
    c.detection = detection_options_from_session(c.cell);
  } catch (const FormatError& e) {
    throw ConfigError(cell_origin, ConfigReader::join(cell_prefix, e.path().c_str()), e.what());
  }
  if (c.cell.points.empty()) r.fail(ConfigReader::join(cell_prefix, "locating_points"), "expected at least one locating point");
  if (c.cell.points.size() > 0xFFFF) r.fail(ConfigReader::join(cell_prefix, "locating_points"), "more points than a u16 can address");
  if (c.cell.rail) r.fail(ConfigReader::join(cell_prefix, "robot.external_axis"), "a rail is not supported by the daemon yet");
  // Calibration provenance (optional): its date gives the calibration's age.
  for (const char* block : {"camera", "hand_eye"}) {
    const json& b = c.cell_template[block];
    if (!b.is_object() || !b.contains("provenance")) continue;
    const std::string path = ConfigReader::join(cell_prefix, (std::string(block) + ".provenance").c_str());
    try {
      const CalibrationProvenance p = parse_provenance(b["provenance"], path);
      (std::string(block) == "camera" ? c.camera_calibrated_utc : c.hand_eye_calibrated_utc) = parse_utc_date(p.utc_date);
    } catch (const FormatError& e) {
      throw ConfigError(cell_origin, e.path(), e.what());
    }
  }

  // Camera link.
  const json& cam = r.object(doc, "", "camera_link", true);
  c.camera.driver = r.text(cam, "camera_link", "driver", "aravis", {"aravis", "replay"});
  c.camera.frame_timeout_ms = r.number(cam, "camera_link", "frame_timeout_ms", 2000, 10, 60000);
  c.camera.options = cam;

  // Robot link.
  const json& rob = r.object(doc, "", "robot_link", true);
  c.robot.driver = r.text(rob, "robot_link", "driver", "rsi", {"rsi", "modbus", "replay"});
  c.robot.flange_from_tool = r.kuka_frame(rob, "robot_link", "flange_from_tool");
  c.robot.world_from_base = r.kuka_frame(rob, "robot_link", "world_from_base");
  c.robot.max_pose_age_ms = r.number(rob, "robot_link", "max_pose_age_ms", 100, 1, 10000);
  c.robot.max_pose_gap_ms = r.number(rob, "robot_link", "max_pose_gap_ms", 50, 1, 10000);
  const json& still = r.object(rob, "robot_link", "stillness");
  c.robot.stillness.window_ms = r.number(still, "robot_link.stillness", "window_ms", 300, 0, 10000);
  c.robot.stillness.max_translation_mm = r.number(still, "robot_link.stillness", "max_translation_mm", 0.05, 0, 100);
  c.robot.stillness.max_rotation_deg = r.number(still, "robot_link.stillness", "max_rotation_deg", 0.01, 0, 10);
  c.robot.options = rob;

  // PLC server.
  const json& plc = r.object(doc, "", "plc");
  c.plc.bind_address = r.text(plc, "plc", "bind_address", "127.0.0.1");
  c.plc.port = r.integer(plc, "plc", "port", 1502, 1, 65535);
  c.plc.unit_id = r.integer(plc, "plc", "unit_id", 1, 0, 255);
  c.plc.base_address = r.integer(plc, "plc", "base_address", 0, 0, 65535 - 200);
  const std::string order = r.text(plc, "plc", "float_word_order", "ABCD", {"ABCD", "CDAB"});
  c.plc.float_word_order = *parse_word_order(order);
  c.plc.max_connections = r.integer(plc, "plc", "max_connections", 8, 1, 256);
  c.plc.idle_timeout_ms = r.number(plc, "plc", "idle_timeout_ms", 60000, 100, 86400000);
  c.plc.heartbeat_timeout_ms = r.number(plc, "plc", "heartbeat_timeout_ms", 0, 0, 600000);
  c.plc.options = plc;

  // Solver and tolerances.
  const json& sol = r.object(doc, "", "solver");
  const std::string method = r.text(sol, "solver", "method", "robust", {"robust", "paper"});
  c.solver.method = method == "paper" ? SolveMethod::paper : SolveMethod::robust;
  const json& noise = r.object(sol, "solver", "noise");
  c.solver.noise.pixel_sigma_px = r.number(noise, "solver.noise", "pixel_sigma_px", 0.1, 1e-4, 100);
  c.solver.noise.robot_position_sigma_mm = r.number(noise, "solver.noise", "robot_position_sigma_mm", 0.1, 0, 100);
  c.solver.noise.robot_orientation_sigma_deg = r.number(noise, "solver.noise", "robot_orientation_sigma_deg", 0.02, 0, 10);
  if (r.find(sol, "trim_keep_fraction") != nullptr)
    c.solver.trim_keep_fraction = r.number(sol, "solver", "trim_keep_fraction", 1.0, 0.5, 1.0);
  if (const json* poi = r.find(sol, "points_of_interest")) {
    if (!poi->is_array() || poi->size() > 1000) r.fail("solver.points_of_interest", "expected an array of at most 1000 {id, xyz}");
    for (std::size_t i = 0; i < poi->size(); ++i) {
      const std::string path = "solver.points_of_interest[" + std::to_string(i) + "]";
      const json& p = (*poi)[i];
      if (!p.is_object() || !p.contains("xyz") || !p["xyz"].is_array() || p["xyz"].size() != 3)
        r.fail(path, "expected {\"id\": ..., \"xyz\": [x, y, z]}, got " + config_preview(p));
      Eigen::Vector3d xyz;
      for (int k = 0; k < 3; ++k) {
        if (!p["xyz"][static_cast<std::size_t>(k)].is_number()) r.fail(path + ".xyz", "expected three numbers");
        xyz[k] = p["xyz"][static_cast<std::size_t>(k)].get<double>();
      }
      c.solver.points_of_interest.push_back(xyz);
      c.solver.points_of_interest_names.push_back(r.text(p, path, "id", "poi" + std::to_string(i + 1)));
    }
  }
  const json& tol = r.object(doc, "", "tolerances");
  Tolerances& t = c.tolerances;
  t.warn_predicted_error_mm = r.number(tol, "tolerances", "warn_predicted_error_mm", t.warn_predicted_error_mm, 0, 1000);
  t.fail_predicted_error_mm = r.number(tol, "tolerances", "fail_predicted_error_mm", t.fail_predicted_error_mm, 0, 1000);
  t.warn_rms_px = r.number(tol, "tolerances", "warn_rms_px", t.warn_rms_px, 0, 1000);
  t.fail_rms_px = r.number(tol, "tolerances", "fail_rms_px", t.fail_rms_px, 0, 1000);
  t.warn_rejected = static_cast<std::uint16_t>(r.integer(tol, "tolerances", "warn_rejected", t.warn_rejected, 1, 65535));
  t.fail_rejected = static_cast<std::uint16_t>(r.integer(tol, "tolerances", "fail_rejected", t.fail_rejected, 1, 65535));
  t.max_calibration_age_days = r.number(tol, "tolerances", "max_calibration_age_days", t.max_calibration_age_days, 0, 36500);
  if (t.fail_predicted_error_mm < t.warn_predicted_error_mm)
    r.fail("tolerances.fail_predicted_error_mm", "expected at least warn_predicted_error_mm");

  // Storage.
  const json& st = r.object(doc, "", "storage");
  c.storage.state_directory = r.text(st, "storage", "state_directory", "/var/lib/cellalign");
  if (c.storage.state_directory.empty()) r.fail("storage.state_directory", "expected a directory path");
  if (c.storage.state_directory.is_relative()) c.storage.state_directory = file.parent_path() / c.storage.state_directory;
  c.storage.keep_jobs = r.integer(st, "storage", "keep_jobs", 50, 1, 100000);
  c.storage.pose_log_before_ms = r.number(st, "storage", "pose_log_before_ms", 1000, 0, 15000);
  c.storage.pose_log_after_ms = r.number(st, "storage", "pose_log_after_ms", 200, 0, 5000);

  const json& cap = r.object(doc, "", "capture");
  c.still_wait_ms = r.number(cap, "capture", "still_wait_ms", 1500, 0, 60000);

  // How long one operation may hold the worker before the watchdog counts it hung.
  const json& wd = r.object(doc, "", "watchdog");
  r.check_keys(wd, "watchdog", {"capture_bound_ms", "solve_bound_ms"});
  c.watchdog.capture_bound_ms = r.number(wd, "watchdog", "capture_bound_ms", c.watchdog.capture_bound_ms, 500, 600000);
  c.watchdog.solve_bound_ms = r.number(wd, "watchdog", "solve_bound_ms", c.watchdog.solve_bound_ms, 500, 3600000);

  const json& log = r.object(doc, "", "log");
  c.log_level = r.text(log, "log", "level", "info", {"trace", "debug", "info", "warn", "error"});
  return c;
}

// Absolute first: the relative paths inside resolve against the file's folder, whatever the
// daemon's working directory is (systemd starts it in /).
DaemonConfig load_config(const std::filesystem::path& file) {
  std::error_code ec;
  std::filesystem::path absolute = std::filesystem::absolute(file, ec);
  if (ec) absolute = file;
  return parse_config(read_bounded(absolute), absolute.lexically_normal());
}

}  // namespace cellalign::daemon
