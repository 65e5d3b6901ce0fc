#include "links.hpp"

#include <arpa/inet.h>
#include <chrono>

#include "cellalign/aravis/aravis_camera.hpp"
#include "cellalign/aravis/host_check.hpp"
#include "cellalign/daemon/config_reader.hpp"
#include "cellalign/kuka_modbus/modbus_pose_source.hpp"
#include "cellalign/kuka_rsi/rsi_pose_source.hpp"
#include "cellalign/plc_modbus/modbus_plc_server.hpp"
#include "cellalign/replay/replay_camera.hpp"
#include "cellalign/replay/replay_pose_source.hpp"

namespace cellalign::daemon {
namespace {

using nlohmann::json;

AravisCameraOptions aravis_options(const DaemonConfig& c) {
  const ConfigReader r(c.file);
  const json& b = c.camera.options;
  const std::string p = "camera_link";
  r.check_keys(b, p, {"driver", "frame_timeout_ms", "camera", "pixel_format", "exposure_us", "gain_db", "region",
                      "packet_size", "stream_buffers", "reconnect_backoff_min_ms", "reconnect_backoff_max_ms",
                      "expected_width", "expected_height", "retrigger_after_ms", "max_retriggers", "replay"});
  AravisCameraOptions o;
  o.camera = r.text(b, p, "camera", "");
  o.pixel_format = r.text(b, p, "pixel_format", "Mono8", {"Mono8", "Mono12", "Mono16"});
  if (r.find(b, "exposure_us")) o.exposure_us = r.number(b, p, "exposure_us", 0, 1, 10e6);
  if (r.find(b, "gain_db")) o.gain_db = r.number(b, p, "gain_db", 0, -20, 60);
  if (r.find(b, "region")) {
    const json& g = r.object(b, p, "region");
    AravisRegion region;
    region.x = r.integer(g, p + ".region", "x", 0, 0, 65535);
    region.y = r.integer(g, p + ".region", "y", 0, 0, 65535);
    region.width = r.integer(g, p + ".region", "width", 0, 1, 65535);
    region.height = r.integer(g, p + ".region", "height", 0, 1, 65535);
    if (region.width == 0 || region.height == 0) r.fail(p + ".region", "expected width and height");
    o.region = region;
  }
  o.packet_size = r.integer(b, p, "packet_size", 0, 0, 16384);
  o.stream_buffers = r.integer(b, p, "stream_buffers", 4, 2, 64);
  o.reconnect_backoff_min = std::chrono::milliseconds(r.integer(b, p, "reconnect_backoff_min_ms", 200, 10, 60000));
  o.reconnect_backoff_max = std::chrono::milliseconds(r.integer(b, p, "reconnect_backoff_max_ms", 5000, 10, 600000));
  o.retrigger_after = std::chrono::milliseconds(r.integer(b, p, "retrigger_after_ms", 1000, 0, 60000));
  o.max_retriggers = r.integer(b, p, "max_retriggers", 2, 0, 10);
  // The frames must match the camera model the solver uses.
  o.expected_width = r.integer(b, p, "expected_width", c.cell.camera.width, 1, 65535);
  o.expected_height = r.integer(b, p, "expected_height", c.cell.camera.height, 1, 65535);
  return o;
}

std::vector<replay::ReplayFrame> replay_frames(const DaemonConfig& c) {
  const ConfigReader r(c.file);
  const json& b = r.object(c.camera.options, "camera_link", "replay", true);
  const std::string p = "camera_link.replay";
  r.check_keys(b, p, {"directory"});
  std::filesystem::path dir = r.text(b, p, "directory", "");
  if (dir.empty()) r.fail(p + ".directory", "expected a directory of PNG or PGM frames");
  if (dir.is_relative()) dir = c.file.parent_path() / dir;
  return replay::frames_from_directory(dir.string());
}

kuka_rsi::RsiOptions rsi_options(const DaemonConfig& c) {
  const ConfigReader r(c.file);
  const json& b = r.object(c.robot.options, "robot_link", "rsi");
  const std::string p = "robot_link.rsi";
  r.check_keys(b, p, {"bind_address", "controller_address", "port", "mode", "sen_type", "cycle_ms", "link_timeout_ms",
                      "realtime", "realtime_priority"});
  kuka_rsi::RsiOptions o;
  o.bind_address = r.text(b, p, "bind_address", "0.0.0.0");
  o.controller_address = r.text(b, p, "controller_address", "");
  in_addr parsed{};
  if (!o.controller_address.empty() && ::inet_pton(AF_INET, o.controller_address.c_str(), &parsed) != 1)
    r.fail(p + ".controller_address", "expected the robot controller's IPv4 address, got \"" + o.controller_address + "\"");
  o.port = static_cast<std::uint16_t>(r.integer(b, p, "port", 49152, 0, 65535));
  o.mode = r.text(b, p, "mode", "send_only", {"send_only", "answer"}) == "answer" ? kuka_rsi::RsiMode::answer
                                                                                 : kuka_rsi::RsiMode::send_only;
  o.sen_type = r.text(b, p, "sen_type", "ImFree");
  if (o.sen_type.empty() || o.sen_type.size() > 31) r.fail(p + ".sen_type", "expected 1 to 31 characters");
  o.cycle_ms = r.integer(b, p, "cycle_ms", 4, 4, 12);
  if (o.cycle_ms != 4 && o.cycle_ms != 12) r.fail(p + ".cycle_ms", "expected 4 or 12");
  o.link_timeout_ms = r.number(b, p, "link_timeout_ms", 100, 8, 10000);
  const json* rt = r.find(b, "realtime");
  if (rt != nullptr && !rt->is_boolean()) r.fail(p + ".realtime", "expected true or false, got " + config_preview(*rt));
  o.realtime = rt == nullptr || rt->get<bool>();
  o.realtime_priority = r.integer(b, p, "realtime_priority", 80, 1, 99);
  o.flange_from_tool = c.robot.flange_from_tool;
  o.world_from_base = c.robot.world_from_base;
  return o;
}

kuka_modbus::ModbusPoseOptions modbus_pose_options(const DaemonConfig& c) {
  const ConfigReader r(c.file);
  const json& b = r.object(c.robot.options, "robot_link", "modbus", true);
  const std::string p = "robot_link.modbus";
  r.check_keys(b, p, {"host", "port", "unit_id", "poll_period_ms", "function", "pose_address", "encoding", "word_order",
                      "position_scale", "angle_scale", "external_axis_count", "external_axis_scale", "sequence_address",
                      "response_timeout_ms", "connect_timeout_ms"});
  kuka_modbus::ModbusPoseOptions o;
  o.host = r.text(b, p, "host", "127.0.0.1");
  o.port = r.integer(b, p, "port", 502, 1, 65535);
  o.unit_id = r.integer(b, p, "unit_id", 1, 0, 255);
  o.poll_period_ms = r.integer(b, p, "poll_period_ms", 8, 1, 10000);
  o.function = r.text(b, p, "function", "holding", {"holding", "input"}) == "input" ? kuka_modbus::RegisterFunction::input
                                                                                   : kuka_modbus::RegisterFunction::holding;
  o.pose_address = r.integer(b, p, "pose_address", 0, 0, 65535 - 12);
  o.encoding = r.text(b, p, "encoding", "float32", {"float32", "int32_scaled"}) == "int32_scaled"
                   ? kuka_modbus::PoseEncoding::int32_scaled
                   : kuka_modbus::PoseEncoding::float32;
  o.word_order = *parse_word_order(r.text(b, p, "word_order", "ABCD", {"ABCD", "CDAB"}));
  o.position_scale = r.number(b, p, "position_scale", 1000, 1e-6, 1e9);
  o.angle_scale = r.number(b, p, "angle_scale", 1000, 1e-6, 1e9);
  o.external_axis_count = r.integer(b, p, "external_axis_count", 0, 0, static_cast<int>(kMaxExternalAxes));
  o.external_axis_scale = r.number(b, p, "external_axis_scale", 1000, 1e-6, 1e9);
  o.sequence_address = r.integer(b, p, "sequence_address", -1, -1, 65535);
  o.response_timeout_ms = r.integer(b, p, "response_timeout_ms", 200, 10, 10000);
  o.connect_timeout_ms = r.integer(b, p, "connect_timeout_ms", 1000, 10, 60000);
  o.flange_from_tool = c.robot.flange_from_tool;
  o.world_from_base = c.robot.world_from_base;
  try {
    kuka_modbus::validate(o);
  } catch (const std::exception& e) {
    r.fail(p, e.what());
  }
  return o;
}

std::filesystem::path replay_pose_log(const DaemonConfig& c) {
  const ConfigReader r(c.file);
  const json& b = r.object(c.robot.options, "robot_link", "replay", true);
  r.check_keys(b, "robot_link.replay", {"pose_log"});
  std::filesystem::path log = r.text(b, "robot_link.replay", "pose_log", "");
  if (log.empty()) r.fail("robot_link.replay.pose_log", "expected a pose log file (docs/pose-log.md)");
  if (log.is_relative()) log = c.file.parent_path() / log;
  return log;
}

plc_modbus::PlcServerOptions plc_options(const DaemonConfig& c) {
  const ConfigReader r(c.file);
  const json& b = c.plc.options;
  const std::string p = "plc";
  r.check_keys(b, p, {"bind_address", "port", "unit_id", "base_address", "float_word_order", "max_connections",
                      "idle_timeout_ms", "heartbeat_timeout_ms", "other_unit_policy", "allowlist", "writers",
                      "max_requests_per_second"});
  plc_modbus::PlcServerOptions o;
  o.bind_address = c.plc.bind_address;
  o.port = static_cast<std::uint16_t>(c.plc.port);
  o.base_address = static_cast<std::uint16_t>(c.plc.base_address);
  o.unit_id = static_cast<std::uint8_t>(c.plc.unit_id);
  o.max_connections = c.plc.max_connections;
  o.idle_timeout_ms = static_cast<int>(c.plc.idle_timeout_ms);
  o.other_unit_policy = *plc_modbus::parse_other_unit_policy(r.text(b, p, "other_unit_policy", "ignore", {"ignore", "exception"}));
  for (const char* key : {"allowlist", "writers"}) {
    const json* list = r.find(b, key);
    if (list == nullptr) continue;
    if (!list->is_array() || list->size() > 256) r.fail(p + "." + key, "expected an array of IP addresses");
    auto& out = std::string(key) == "allowlist" ? o.allowlist : o.writers;
    for (std::size_t i = 0; i < list->size(); ++i) {
      if (!(*list)[i].is_string())
        r.fail(p + "." + key + "[" + std::to_string(i) + "]", "expected an IP address, got " + config_preview((*list)[i]));
      out.push_back((*list)[i].get<std::string>());
    }
  }
  o.max_requests_per_second = r.number(b, p, "max_requests_per_second", 1000, 1, 1e6);
  return o;
}

}  // namespace

void check_link_config(const DaemonConfig& c) {
  if (c.camera.driver == "aravis") (void)aravis_options(c);
  else (void)replay_frames(c);
  if (c.robot.driver == "rsi") (void)rsi_options(c);
  else if (c.robot.driver == "modbus") (void)modbus_pose_options(c);
  else (void)replay_pose_log(c);
  (void)plc_options(c);
}

Links make_links(const DaemonConfig& c, PoseStore& store) {
  Links links;
  if (c.camera.driver == "aravis") {
    const AravisCameraOptions o = aravis_options(c);
    links.camera = std::make_unique<AravisCamera>(o);
    const CameraHostReport host = check_camera_host(o);
    links.host_check = host.line();
    for (const std::string& w : host.warnings) links.warnings.push_back("camera host check: " + w);
  } else {
    replay::ReplayCameraOptions o;
    o.expected_width = c.cell.camera.width;
    o.expected_height = c.cell.camera.height;
    links.camera = std::make_unique<replay::ReplayCamera>(replay_frames(c), o);
  }
  if (c.robot.driver == "rsi") {
    const kuka_rsi::RsiOptions o = rsi_options(c);
    links.pose_source = std::make_unique<kuka_rsi::RsiPoseSource>(o, store);
    if (o.controller_address.empty())
      links.warnings.push_back("robot_link.rsi.controller_address is not set: the first sender is taken as the controller");
  } else if (c.robot.driver == "modbus") {
    links.pose_source = std::make_unique<kuka_modbus::ModbusPoseSource>(modbus_pose_options(c), store);
  } else {
    replay::ReplayPoseOptions o;
    o.mode = replay::ReplayPoseMode::realtime;
    links.pose_source = std::make_unique<replay::ReplayPoseSource>(replay_pose_log(c).string(), store, o);
  }
  links.plc = std::make_unique<plc_modbus::ModbusPlcServer>(plc_options(c));
  return links;
}

}  // namespace cellalign::daemon
