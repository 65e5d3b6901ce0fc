#include "harness.hpp"

#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <fcntl.h>
#include <ifaddrs.h>
#include <netinet/in.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <csignal>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <stdexcept>
#include <thread>

#include <modbus.h>

#include "cellalign/daemon/files.hpp"
#include "cellalign/register_codec.hpp"
#include "cellalign/render.hpp"
#include "cellalign/session.hpp"

namespace cellalign::e2e {

using nlohmann::json;
using Clock = std::chrono::steady_clock;

std::string tool(const std::string& name) { return std::string(CELLALIGN_BIN_DIR) + "/" + name; }

int free_port(int type) {
  const int fd = ::socket(AF_INET, type, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t n = sizeof a;
  int port = 0;
  if (fd >= 0 && ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0 &&
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &n) == 0)
    port = ntohs(a.sin_port);
  if (fd >= 0) ::close(fd);
  if (port == 0) throw std::runtime_error("no free local port");
  return port;
}

std::string usable_camera_address(const std::string& wanted) {
  ifaddrs* list = nullptr;
  bool found = false;
  if (::getifaddrs(&list) == 0) {
    for (ifaddrs* it = list; it != nullptr && !found; it = it->ifa_next) {
      if (it->ifa_addr == nullptr || it->ifa_addr->sa_family != AF_INET) continue;
      sockaddr_in sin{};
      std::memcpy(&sin, it->ifa_addr, sizeof sin);
      char buf[INET_ADDRSTRLEN] = {};
      ::inet_ntop(AF_INET, &sin.sin_addr, buf, sizeof buf);
      found = wanted == buf;
    }
    ::freeifaddrs(list);
  }
  if (found) return wanted;
  std::fprintf(stderr, "e2e harness: no interface carries %s; the fake camera uses 127.0.0.1\n", wanted.c_str());
  return "127.0.0.1";
}

AddressLock::AddressLock(const std::string& address, std::chrono::milliseconds timeout) {
  const std::string path = "/tmp/cellalign-e2e-gvcp-" + address + ".lock";
  fd_ = ::open(path.c_str(), O_CREAT | O_RDWR | O_CLOEXEC, 0666);
  if (fd_ < 0) throw std::runtime_error(path + ": " + std::strerror(errno));
  const auto deadline = Clock::now() + timeout;
  while (::flock(fd_, LOCK_EX | LOCK_NB) != 0) {
    if (Clock::now() > deadline) {
      ::close(fd_);
      throw std::runtime_error("camera address " + address + " stayed locked by another e2e test (" + path + ")");
    }
    std::this_thread::sleep_for(100ms);
  }
}

AddressLock::~AddressLock() {
  if (fd_ >= 0) ::close(fd_);  // releases the flock
}

std::filesystem::path scratch_directory(const std::string& test_name) {
  const std::filesystem::path dir =
      std::filesystem::path(CELLALIGN_E2E_WORK) / (test_name + "-" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

// ---- frames ----------------------------------------------------------------------------------

namespace {

constexpr std::uint64_t kSeed = 7;
constexpr int kImagesPerPoint = 4;

// The simulated alignment of `cellalign cell` (cmd_cell.cpp): 2048 x 1712 region, principal
// point moved with it.
SimulatedCell simulate_paper_cell() {
  CellGeometry geometry = paper_cell_geometry();
  const int off_x = (geometry.camera.width - 2048) / 2, off_y = (geometry.camera.height - 1712) / 2;
  geometry.camera.width = 2048;
  geometry.camera.height = 1712;
  geometry.camera.cx -= off_x;
  geometry.camera.cy -= off_y;
  SimulationOptions options;
  options.images_per_point = kImagesPerPoint;
  options.seed = kSeed;
  return simulate_cell(geometry, options);
}

TargetModel ring_target() {
  TargetModel ring;
  ring.kind = TargetModel::Kind::ring;
  ring.edge_radii_mm = {3.0, 2.0, 1.0};
  return ring;
}

CellFrames make_frames() {
  CellFrames f;
  f.cell = simulate_paper_cell();
  f.truth = kuka_from_transform(f.cell.base_from_workpiece);
  const std::filesystem::path cache = std::filesystem::path(CELLALIGN_E2E_CACHE) / "paper-seed7-ipp4";
  std::filesystem::create_directories(cache / "frames");
  f.frames_dir = cache / "frames";
  f.cell_file = cache / "cell.json";
  const std::size_t n = f.cell.session.observations.size();
  f.no_target_frame = n;

  // One renderer at a time across processes (ctest -j2); the marker says the set is complete.
  const std::string lock_path = (cache / "lock").string();
  const int lock = ::open(lock_path.c_str(), O_CREAT | O_RDWR | O_CLOEXEC, 0644);
  if (lock < 0) throw std::runtime_error(lock_path + ": " + std::strerror(errno));
  if (::flock(lock, LOCK_EX) != 0) {
    ::close(lock);
    throw std::runtime_error(lock_path + ": flock failed");
  }
  try {
    if (!std::filesystem::exists(cache / "complete")) {
      const TargetModel ring = ring_target();
      for (std::size_t k = 0; k <= n; ++k) {
        RenderScene scene = render_scene_for_observation(f.cell, std::min(k, n - 1), ring);
        scene.noise_grey = 2.0;
        scene.blur_sigma_px = 1.0;
        scene.seed = kSeed * 1000 + k;
        char name[48];
        if (k < n) {
          std::snprintf(name, sizeof name, "frame_%03zu.png", k);
        } else {
          scene.draw_target = false;  // the plate only: nothing to detect
          std::snprintf(name, sizeof name, "frame_%03zu_no_target.png", k);
        }
        files::write_grey_png(f.frames_dir / name, render_frame(scene).image);
      }
      Session templ = f.cell.session;
      templ.observations.clear();
      json doc = session_to_json(templ);
      doc["target"] = {{"kind", "ring"}, {"edge_radii_mm", ring.edge_radii_mm}};
      files::write_file_atomic(f.cell_file, doc.dump(2) + "\n");
      files::write_file_atomic(cache / "complete", "1\n");
    }
  } catch (...) {
    ::flock(lock, LOCK_UN);
    ::close(lock);
    throw;
  }
  ::flock(lock, LOCK_UN);
  ::close(lock);
  return f;
}

}  // namespace

const SimulatedCell& paper_cell() {
  static const SimulatedCell cell = simulate_paper_cell();
  return cell;
}

const CellFrames& paper_cell_frames() {
  static const CellFrames frames = make_frames();
  return frames;
}

FrameError frame_error(const KukaPose& published, const SimulatedCell& cell) {
  const Transform p = transform_from_kuka(published);
  FrameError e;
  double sum2 = 0;
  for (const LocatingPoint& lp : cell.session.points) {
    const double d = (p * lp.xyz - cell.base_from_workpiece * lp.xyz).norm();
    e.point_max_mm = std::max(e.point_max_mm, d);
    sum2 += d * d;
  }
  e.point_rms_mm = std::sqrt(sum2 / static_cast<double>(cell.session.points.size()));
  e.translation_mm = (p.translation() - cell.base_from_workpiece.translation()).norm();
  e.rotation_deg = rad_to_deg(rotation_angle_between(p.rotation(), cell.base_from_workpiece.rotation()));
  return e;
}

// ---- PLC ---------------------------------------------------------------------------------------

float StateBlock::f32(std::size_t addr) const { return decode_f32(&r[addr], WordOrder::abcd); }

KukaPose StateBlock::frame() const {
  using namespace plc::state_reg;
  return {f32(kX), f32(kY), f32(kZ), f32(kA), f32(kB), f32(kC)};
}

PlcClient::PlcClient(int port, std::chrono::milliseconds timeout, int unit_id) {
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    ctx_ = modbus_new_tcp("127.0.0.1", port);
    if (ctx_ == nullptr) throw std::runtime_error("modbus_new_tcp failed");
    modbus_set_slave(ctx_, unit_id);
    modbus_set_response_timeout(ctx_, 5, 0);
    if (modbus_connect(ctx_) == 0) return;
    const std::string why = modbus_strerror(errno);
    modbus_free(ctx_);
    ctx_ = nullptr;
    if (Clock::now() > deadline) throw std::runtime_error("PLC client cannot connect to port " + std::to_string(port) + ": " + why);
    std::this_thread::sleep_for(100ms);
  }
}

PlcClient::~PlcClient() {
  if (ctx_ != nullptr) {
    modbus_close(ctx_);
    modbus_free(ctx_);
  }
}

StateBlock PlcClient::state() {
  StateBlock s;
  if (modbus_read_input_registers(ctx_, plc::state_reg::kState, kPlcStateRegisters, s.r.data()) != kPlcStateRegisters)
    throw std::runtime_error(std::string("reading the state block failed: ") + modbus_strerror(errno));
  return s;
}

std::uint16_t PlcClient::send_raw(std::uint16_t command, std::uint16_t point, std::uint16_t job) {
  std::uint16_t id = ++request_id_;
  if (id == 0) id = request_id_ = 1;
  write_block(command, 0, point, job);
  // Parameters first (request_id 0 is never executed), then the new request_id.
  write_request_id(id);
  return id;
}

void PlcClient::write_block(std::uint16_t command, std::uint16_t request_id, std::uint16_t point, std::uint16_t job) {
  // The command block up to job_number (plc_heartbeat is the PLC's own).
  using namespace plc::command_reg;
  std::uint16_t block[kJobNumber + 1] = {};
  block[kCommand] = command;
  block[kRequestId] = request_id;
  block[kPointNumber] = point;
  block[kJobNumber] = job;
  constexpr int n = static_cast<int>(kJobNumber + 1);
  if (modbus_write_registers(ctx_, kCommand, n, block) != n)
    throw std::runtime_error(std::string("writing the command block failed: ") + modbus_strerror(errno));
}

std::uint16_t PlcClient::send(PlcCommandCode command, std::uint16_t point, std::uint16_t job) {
  return send_raw(static_cast<std::uint16_t>(command), point, job);
}

void PlcClient::write_request_id(std::uint16_t id) {
  if (modbus_write_register(ctx_, plc::command_reg::kRequestId, id) != 1)
    throw std::runtime_error(std::string("writing request_id failed: ") + modbus_strerror(errno));
}

StateBlock PlcClient::wait_ack(std::uint16_t id, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    const StateBlock s = state();
    if (s.ack() == id && s.state() != static_cast<std::uint16_t>(PlcStateValue::busy)) return s;
    if (Clock::now() > deadline)
      throw std::runtime_error("no acknowledgement of request " + std::to_string(id) + " (ack " + std::to_string(s.ack()) +
                               ", state " + std::to_string(s.state()) + ")");
    std::this_thread::sleep_for(5ms);
  }
}

StateBlock PlcClient::run(PlcCommandCode command, std::uint16_t point, std::uint16_t job, std::chrono::milliseconds timeout) {
  return wait_ack(send(command, point, job), timeout);
}

StateBlock PlcClient::wait_state(PlcStateValue state, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    const StateBlock s = this->state();
    if (s.state() == static_cast<std::uint16_t>(state)) return s;
    if (Clock::now() > deadline)
      throw std::runtime_error("state " + std::to_string(s.state()) + " never became " + to_string(state));
    std::this_thread::sleep_for(2ms);
  }
}

StateBlock PlcClient::wait_flags(const std::function<bool(std::uint16_t)>& pred, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  for (;;) {
    const StateBlock s = state();
    if (pred(s.link_flags())) return s;
    if (Clock::now() > deadline)
      throw std::runtime_error("link_flags never reached the expected value (now " + std::to_string(s.link_flags()) + ")");
    std::this_thread::sleep_for(10ms);
  }
}

// ---- OwnCell -----------------------------------------------------------------------------------

namespace {

std::string kuka_words(const KukaPose& k) {
  char line[200];
  std::snprintf(line, sizeof line, "%.6f %.6f %.6f %.6f %.6f %.6f", k.x, k.y, k.z, k.a, k.b, k.c);
  return line;
}

}  // namespace

OwnCell::OwnCell(const std::string& test_name, OwnCellOptions options)
    : frames_(paper_cell_frames()),
      address_(usable_camera_address(options.camera_address)),
      lock_(std::make_unique<AddressLock>(address_)),
      dir_(scratch_directory(test_name)) {
  options.camera_address = address_;
  const int rsi_port = free_port(SOCK_DGRAM);
  plc_port_ = free_port(SOCK_STREAM);
  json config = {{"format", "cellalign.config/1"},
                 {"cell_file", frames_.cell_file.string()},
                 {"camera_link", {{"driver", "aravis"}, {"camera", options.camera_address}, {"pixel_format", "Mono8"},
                                  {"frame_timeout_ms", 3000}}},
                 {"robot_link",
                  {{"driver", "rsi"},
                   {"rsi", {{"bind_address", "127.0.0.1"}, {"controller_address", "127.0.0.1"}, {"port", rsi_port}, {"mode", "answer"}, {"realtime", false}}},
                   {"max_pose_age_ms", 100},
                   {"stillness", {{"window_ms", 200}, {"max_translation_mm", 0.01}, {"max_rotation_deg", 0.005}}}}},
                 {"plc", {{"bind_address", "127.0.0.1"}, {"port", plc_port_}}},
                 {"solver", {{"method", "robust"}}},
                 {"tolerances", {{"warn_predicted_error_mm", 1.5}, {"fail_predicted_error_mm", 3.0}}},
                 {"storage", {{"state_directory", (dir_ / "state").string()}, {"keep_jobs", 10}, {"pose_log_after_ms", 50}}},
                 {"log", {{"level", "info"}}}};
  config.merge_patch(options.config_patch);
  files::write_file_atomic(dir_ / "config.json", config.dump(2) + "\n");

  start_camera(options.camera_args);
  const KukaPose first = kuka_from_transform(frames_.cell.session.observations.front().base_from_flange);
  char start[200];
  std::snprintf(start, sizeof start, "%.6f,%.6f,%.6f,%.6f,%.6f,%.6f", first.x, first.y, first.z, first.a, first.b, first.c);
  std::vector<std::string> robot_args{tool("cellalign-robot-sim"), "--target", "127.0.0.1:" + std::to_string(rsi_port),
                                      "--expect-answers", "--start", start};
  if (options.robot_realtime) robot_args.emplace_back("--realtime");
  robot_.start(robot_args, (dir_ / "robot-sim.log").string());
  if (!robot_.wait_for_line("ready", 10s)) throw std::runtime_error("the robot simulator did not start");
  select_frame(0);
  start_daemon();
}

OwnCell::~OwnCell() {
  daemon_.terminate();
  robot_.terminate();
  camera_.terminate();
  // A failed test shows what the daemon said about it: its warnings and errors (a refused
  // capture's detail, a link's loss), the last 40.
  if (::testing::Test::HasFailure()) {
    std::ifstream in(dir_ / "cellalignd.log");
    std::vector<std::string> keep;
    for (std::string line; std::getline(in, line);)
      if (line.find(" warning ") != std::string::npos || line.find(" error ") != std::string::npos) keep.push_back(line);
    const std::size_t from = keep.size() > 40 ? keep.size() - 40 : 0;
    std::printf("---- cellalignd warnings and errors (%s) ----\n", (dir_ / "cellalignd.log").c_str());
    for (std::size_t i = from; i < keep.size(); ++i) std::printf("%s\n", keep[i].c_str());
  }
}

const cli::ServiceSandbox& unit_sandbox() {
  static const cli::ServiceSandbox sandbox = [] {
    cli::ServiceSandbox s = cli::shipped_unit_sandbox();
    std::printf("cellalignd runs as the unit runs it: %s\n", s.describe().c_str());
    return s;
  }();
  return sandbox;
}

void start_as_unit(cli::ChildProcess& daemon, const std::filesystem::path& config, const std::filesystem::path& state_directory,
                   const std::filesystem::path& log) {
  const cli::ServiceSandbox& sandbox = unit_sandbox();
  cli::give_to_service_user(state_directory.string(), sandbox);
  cli::let_service_read(config.string(), sandbox);
  // The cell file the config names (the shared frame cache's, or the test's own).
  const nlohmann::json doc = nlohmann::json::parse(files::read_file_bounded(config, 1u << 20));
  if (doc.contains("cell_file")) {
    std::filesystem::path cell = doc["cell_file"].get<std::string>();
    if (cell.is_relative()) cell = config.parent_path() / cell;
    cli::let_service_read(cell.string(), sandbox);
  }
  const cli::SandboxProgram program(sandbox);
  daemon.start({tool("cellalignd"), "--config", config.string()}, log.string(), false, &program);
}

void OwnCell::start_daemon() {
  start_as_unit(daemon_, dir_ / "config.json", state_directory(), dir_ / "cellalignd.log");
  wait_daemon_up(30s);
}

bool OwnCell::daemon_running() { return daemon_.running(); }

namespace {

// SIGKILL, then waits (5 s at most) until the child is reaped. Throws.
void kill_and_reap(cli::ChildProcess& child, const std::string& what) {
  const pid_t pid = child.pid();
  if (pid <= 0) throw std::runtime_error("no " + what + " to kill");
  ::kill(pid, SIGKILL);
  const auto deadline = Clock::now() + 5s;
  while (child.running()) {
    if (Clock::now() > deadline) throw std::runtime_error(what + " survived SIGKILL for 5 s");
    std::this_thread::sleep_for(5ms);
  }
}

}  // namespace

void OwnCell::kill_daemon() { kill_and_reap(daemon_, "cellalignd"); }
int OwnCell::stop_daemon() { return daemon_.terminate(); }

void OwnCell::wait_daemon_up(std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  while (Clock::now() < deadline) {
    if (!daemon_.running())
      throw std::runtime_error("cellalignd exited during start (see " + (dir_ / "cellalignd.log").string() + ")");
    try {
      PlcClient plc(plc_port_, 200ms);
      const StateBlock s = plc.state();
      if (s.state() != static_cast<std::uint16_t>(PlcStateValue::starting) && (s.link_flags() & kLinkCameraOk) &&
          (s.link_flags() & kLinkPoseFresh))
        return;
    } catch (const std::exception&) {
    }
    std::this_thread::sleep_for(100ms);
  }
  throw std::runtime_error("cellalignd did not come up with its links (see " + (dir_ / "cellalignd.log").string() + ")");
}

void OwnCell::move_robot(std::size_t observation, int move_ms, bool wait) {
  const KukaPose reported = kuka_from_transform(frames_.cell.session.observations.at(observation).base_from_flange);
  if (!robot_.write_line("move " + kuka_words(reported) + " " + std::to_string(move_ms)))
    throw std::runtime_error("the robot simulator is gone");
  ++moves_;
  if (wait && !robot_.wait_for_line("arrived " + std::to_string(moves_), 10s))
    throw std::runtime_error("the robot did not arrive at observation " + std::to_string(observation));
}

void OwnCell::position(std::size_t observation, int move_ms) {
  move_robot(observation, move_ms, true);
  select_frame(observation);
}

void OwnCell::start_camera(const std::vector<std::string>& args) {
  std::vector<std::string> argv{tool("cellalign-fake-camera"), "--frames", frames_.frames_dir.string(), "--interface", address_,
                                "--order", "request", "--width", "2048", "--height", "1712"};
  argv.insert(argv.end(), args.begin(), args.end());
  camera_.start(argv, (dir_ / "fake-camera.log").string());
  if (!camera_.wait_for_line("ready", 20s))
    throw std::runtime_error("the fake camera did not start on " + address_ + " (see " + (dir_ / "fake-camera.log").string() + ")");
}

void OwnCell::kill_camera() {
  kill_and_reap(camera_, "the fake camera");
  camera_.terminate();  // reaped already: closes its pipes
}

void OwnCell::camera_fault(const std::string& fault) {
  if (!camera_.write_line("fault " + fault) || !camera_.wait_for_line("fault " + fault, 5s))
    throw std::runtime_error("the fake camera did not take the fault '" + fault + "'");
}

void OwnCell::select_frame(std::size_t frame) {
  if (!camera_.write_line("frame " + std::to_string(frame)) || !camera_.wait_for_line("frame " + std::to_string(frame), 5s))
    throw std::runtime_error("the fake camera did not select frame " + std::to_string(frame));
}

void OwnCell::robot_command(const std::string& line) {
  if (!robot_.write_line(line)) throw std::runtime_error("the robot simulator is gone");
  // The simulator answers only errors; give its stdin reader (5 ms poll) a moment.
  std::this_thread::sleep_for(30ms);
}

json OwnCell::robot_statistics() {
  if (!robot_.write_line("stats")) throw std::runtime_error("the robot simulator is gone");
  const auto line = robot_.wait_for_line("{", 5s);
  if (!line) throw std::runtime_error("the robot simulator did not report its statistics");
  return json::parse(*line);
}

std::vector<std::size_t> OwnCell::observations_of_point(std::size_t point) const {
  std::vector<std::size_t> out;
  const auto& obs = frames_.cell.session.observations;
  for (std::size_t k = 0; k < obs.size(); ++k)
    if (obs[k].point == point) out.push_back(k);
  return out;
}

// ---- ExternalCell ------------------------------------------------------------------------------

ExternalCell::ExternalCell(const std::string& test_name, const std::string& camera_address)
    : address_(usable_camera_address(camera_address)),
      lock_(std::make_unique<AddressLock>(address_)),
      dir_(scratch_directory(test_name)),
      port_(free_port(SOCK_STREAM)) {
  cell_.start({tool("cellalign"), "cell", "--external-plc", "--port", std::to_string(port_), "--camera-address", address_,
               "--out", dir_.string()},
              (dir_ / "cell.log").string());
  // Rendering 24 frames and bringing three processes up: generous on a loaded 2-core machine.
  const std::optional<std::string> line = cell_.wait_for_line("{", 180s);
  if (!line) throw std::runtime_error("cellalign cell printed no JSON line (see " + (dir_ / "cell.log").string() + ")");
  line_ = json::parse(*line);
}

ExternalCell::~ExternalCell() { cell_.terminate(10s); }

KukaPose ExternalCell::truth() const {
  const json& t = line_.at("base_from_workpiece_kuka");
  return {t.at("x").get<double>(), t.at("y").get<double>(), t.at("z").get<double>(),
          t.at("a").get<double>(), t.at("b").get<double>(), t.at("c").get<double>()};
}

// ---- a whole job ------------------------------------------------------------------------------

JobRun run_whole_job(PlcClient& plc, std::uint16_t job_number, std::size_t points, int rounds, OwnCell* cell) {
  JobRun run;
  const StateBlock s = plc.run(PlcCommandCode::new_job, 0, job_number, 10s);
  if (s.code() != 0) throw std::runtime_error(std::string("NEW_JOB: ") + to_string(static_cast<ResultCode>(s.code())));
  for (int round = 0; round < rounds; ++round) {
    for (std::size_t p = 0; p < points; ++p) {
      if (cell != nullptr) cell->position(cell->observations_of_point(p).at(static_cast<std::size_t>(round)));
      const auto t0 = Clock::now();
      const StateBlock c = plc.run(PlcCommandCode::capture, static_cast<std::uint16_t>(p + 1), 0, 20s);
      run.capture_ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
      if (c.code() != 0) ++run.refused;
    }
  }
  const auto t0 = Clock::now();
  run.after_solve = plc.run(PlcCommandCode::solve, 0, 0, 60s);
  run.solve_ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  return run;
}

// ---- hidden retries ----------------------------------------------------------------------------

CaptureRetryTotals capture_retries(const std::filesystem::path& jobs_directory) {
  CaptureRetryTotals t;
  std::error_code ec;
  for (std::filesystem::directory_iterator it(jobs_directory, ec), end; !ec && it != end; it.increment(ec)) {
    const CaptureRetryTotals j = daemon::read_capture_retries(it->path());
    t.captures += j.captures;
    t.retriggers += j.retriggers;
    t.stream_rebuilds += j.stream_rebuilds;
    t.resent_packets += j.resent_packets;
  }
  return t;
}

// ---- shell -----------------------------------------------------------------------------------

int run_shell(const std::string& command, std::string& output) {
  output.clear();
  FILE* p = ::popen(command.c_str(), "r");
  if (p == nullptr) return -1;
  char buf[4096];
  std::size_t n = 0;
  while ((n = std::fread(buf, 1, sizeof buf, p)) > 0) output.append(buf, n);
  const int status = ::pclose(p);
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

bool shell_has(const std::string& probe) {
  std::string out;
  return run_shell(probe + " >/dev/null 2>&1", out) == 0;
}

}  // namespace cellalign::e2e
