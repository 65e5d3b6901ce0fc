// cellalign cell: the whole simulated cell on one machine.
//
// It renders the frames of a simulated alignment of the paper's cell (six points of its
// Table 1, flange poses near its Table 4), then starts
//   cellalign-fake-camera  a GigE Vision camera on loopback serving those frames,
//   cellalign-robot-sim    the KUKA side of RSI, reporting the robot's (noisy) flange pose,
//   cellalignd             the service, on them, with its PLC server on an internal port,
// and a Modbus "cell bus" on the PLC port that forwards every request to the daemon unchanged.
// The bus plays the robot program: when a PLC's CAPTURE of point k passes through it, the robot
// first drives to a taught capture pose of point k and the camera is set to the frame rendered
// there, as a real robot would have been positioned before its PLC asked for the capture. So any
// PLC written from the register map alone can run a job, in any order, and get the frame back.
//
// Without --external-plc, a built-in PLC runs a whole job through the registers (NEW_JOB,
// CAPTURE of every point, several images each, SOLVE) and the result is printed against the
// ground truth the frames were rendered from.
#include <arpa/inet.h>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <iostream>
#include <map>
#include <memory>
#include <mutex>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <string>
#include <sys/socket.h>
#include <sys/stat.h>
#include <thread>
#include <unistd.h>
#include <vector>

#include <CLI/CLI.hpp>
#include <modbus.h>
#include <nlohmann/json.hpp>

#include "cellalign/daemon/job_store.hpp"
#include "cellalign/job.hpp"
#include "cellalign/register_codec.hpp"
#include "cellalign/render.hpp"
#include "cellalign/simulation.hpp"
#include "child_process.hpp"
#include "service_sandbox.hpp"
#include "commands.hpp"
#include "files.hpp"

namespace cellalign::cli {
namespace {

using namespace std::chrono_literals;
using nlohmann::json;

struct CellArgs {
  int images_per_point = 4;
  std::uint64_t seed = 7;
  std::string out;
  bool external_plc = false;
  int port = 0;  // PLC port; 0: 1502 with --external-plc, else any free port
  std::string camera_address = "127.0.0.1";
  bool json_output = false;
  double grey_noise = 2.0;
  double blur = 1.0;
  bool plain = false;  // no texture, no sensor noise, even light: small frames for fixtures
};

std::atomic<bool> g_stop{false};
void on_stop_signal(int) { g_stop.store(true); }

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

std::string kuka_words(const KukaPose& k) {
  char line[200];
  std::snprintf(line, sizeof line, "%.6f %.6f %.6f %.6f %.6f %.6f", k.x, k.y, k.z, k.a, k.b, k.c);
  return line;
}

// ---- the robot program: capture poses per point ------------------------------------------

class RobotProgram {
 public:
  RobotProgram(const SimulatedCell& cell, ChildProcess& robot, ChildProcess& camera)
      : cell_(cell), robot_(robot), camera_(camera) {
    for (std::size_t k = 0; k < cell.session.observations.size(); ++k)
      poses_of_point_[cell.session.observations[k].point].push_back(k);
  }

  // Drives to the next capture pose of point (0-based) and selects its frame. Thread safe.
  bool position_for(std::size_t point) {
    std::lock_guard lock(mutex_);
    const auto it = poses_of_point_.find(point);
    if (it == poses_of_point_.end() || it->second.empty()) return false;
    std::size_t& next = next_of_point_[point];
    const std::size_t k = it->second[next % it->second.size()];
    ++next;
    const KukaPose reported = kuka_from_transform(cell_.session.observations[k].base_from_flange);
    if (!robot_.write_line("move " + kuka_words(reported) + " 250")) return false;
    ++moves_;
    if (!robot_.wait_for_line("arrived " + std::to_string(moves_), 10s)) return false;
    if (!camera_.write_line("frame " + std::to_string(k))) return false;
    return camera_.wait_for_line("frame " + std::to_string(k), 5s).has_value();
  }

 private:
  const SimulatedCell& cell_;
  ChildProcess& robot_;
  ChildProcess& camera_;
  std::mutex mutex_;
  std::map<std::size_t, std::vector<std::size_t>> poses_of_point_;
  std::map<std::size_t, std::size_t> next_of_point_;
  std::uint64_t moves_ = 0;
};

// ---- the cell bus: Modbus TCP pass-through that positions the robot before a CAPTURE ------

bool read_exact(int fd, std::uint8_t* p, std::size_t n, int timeout_ms) {
  std::size_t done = 0;
  while (done < n) {
    pollfd q{fd, POLLIN, 0};
    const int r = ::poll(&q, 1, timeout_ms);
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0) return false;
    const ssize_t got = ::recv(fd, p + done, n - done, 0);
    if (got <= 0) return false;
    done += static_cast<std::size_t>(got);
  }
  return true;
}

bool send_all(int fd, const std::uint8_t* p, std::size_t n) {
  std::size_t done = 0;
  while (done < n) {
    const ssize_t s = ::send(fd, p + done, n - done, MSG_NOSIGNAL);
    if (s < 0 && errno == EINTR) continue;
    if (s <= 0) return false;
    done += static_cast<std::size_t>(s);
  }
  return true;
}

class CellBus {
 public:
  CellBus(int listen_port, int daemon_port, std::size_t points, RobotProgram& program)
      : daemon_port_(daemon_port), points_(points), program_(program) {
    listen_fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    const int one = 1;
    ::setsockopt(listen_fd_, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons(static_cast<std::uint16_t>(listen_port));
    if (listen_fd_ < 0 || ::bind(listen_fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 || ::listen(listen_fd_, 16) != 0)
      throw std::runtime_error("cannot listen on 127.0.0.1:" + std::to_string(listen_port) + ": " + std::strerror(errno));
    acceptor_ = std::thread([this] { accept_loop(); });
  }

  ~CellBus() {
    stop_.store(true);
    ::shutdown(listen_fd_, SHUT_RDWR);
    if (acceptor_.joinable()) acceptor_.join();
    for (std::thread& t : connections_) t.join();
    ::close(listen_fd_);
  }

 private:
  void accept_loop() {
    while (!stop_.load()) {
      pollfd q{listen_fd_, POLLIN, 0};
      if (::poll(&q, 1, 100) <= 0) continue;
      const int client = ::accept4(listen_fd_, nullptr, nullptr, SOCK_CLOEXEC);
      if (client < 0) continue;
      connections_.emplace_back([this, client] { serve(client); });
    }
  }

  int connect_daemon() const {
    const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons(static_cast<std::uint16_t>(daemon_port_));
    if (fd >= 0 && ::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0) {
      const int one = 1;
      ::setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
      return fd;
    }
    if (fd >= 0) ::close(fd);
    return -1;
  }

  // The command block as the PLCs wrote it through the bus (addresses 0..4).
  void apply_write(const std::uint8_t* pdu, std::size_t n, std::uint16_t& old_request, bool& capture, std::size_t& point) {
    std::lock_guard lock(mutex_);
    using namespace plc::command_reg;
    old_request = shadow_[kRequestId];
    auto put = [&](std::size_t addr, std::uint16_t v) {
      if (addr < shadow_.size()) shadow_[addr] = v;
    };
    const std::uint8_t fc = pdu[0];
    if (fc == 0x06 && n >= 5) {
      put(static_cast<std::size_t>((pdu[1] << 8) | pdu[2]), static_cast<std::uint16_t>((pdu[3] << 8) | pdu[4]));
    } else if ((fc == 0x10 && n >= 6) || (fc == 0x17 && n >= 10)) {
      const std::size_t o = fc == 0x10 ? 1 : 5;  // FC23: read part first, then the write part
      const std::size_t addr = static_cast<std::size_t>((pdu[o] << 8) | pdu[o + 1]);
      const std::size_t qty = static_cast<std::size_t>((pdu[o + 2] << 8) | pdu[o + 3]);
      for (std::size_t i = 0; i < qty && o + 5 + 2 * i + 1 < n; ++i)
        put(addr + i, static_cast<std::uint16_t>((pdu[o + 5 + 2 * i] << 8) | pdu[o + 6 + 2 * i]));
    }
    const std::uint16_t point_number = shadow_[kPointNumber];
    capture = shadow_[kRequestId] != old_request && shadow_[kRequestId] != 0 &&
              shadow_[kCommand] == static_cast<std::uint16_t>(PlcCommandCode::capture) && point_number >= 1 &&
              point_number <= points_;
    point = point_number >= 1 ? point_number - 1u : 0;
  }

  void serve(int client) {
    const int one = 1;
    ::setsockopt(client, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    const int upstream = connect_daemon();
    std::vector<std::uint8_t> adu(260);
    while (upstream >= 0 && !stop_.load()) {
      // One request: MBAP header (7 bytes) then length - 1 bytes of PDU.
      pollfd q{client, POLLIN, 0};
      const int ready = ::poll(&q, 1, 100);
      if (ready == 0 || (ready < 0 && errno == EINTR)) continue;
      if (ready < 0 || !read_exact(client, adu.data(), 7, 2000)) break;  // closed, or a torn header
      const std::size_t length = static_cast<std::size_t>((adu[4] << 8) | adu[5]);
      if (length < 2 || length > 254 || !read_exact(client, adu.data() + 7, length - 1, 2000)) break;
      const std::size_t pdu_len = length - 1;
      const std::uint8_t fc = adu[7];
      if (fc == 0x06 || fc == 0x10 || fc == 0x17) {
        std::uint16_t old_request = 0;
        bool capture = false;
        std::size_t point = 0;
        apply_write(adu.data() + 7, pdu_len, old_request, capture, point);
        if (capture) program_.position_for(point);
      }
      if (!send_all(upstream, adu.data(), 7 + pdu_len)) break;
      std::vector<std::uint8_t> answer(260);
      if (!read_exact(upstream, answer.data(), 7, 5000)) {
        // The daemon did not answer (e.g. another unit id): nor do we.
        continue;
      }
      const std::size_t alen = static_cast<std::size_t>((answer[4] << 8) | answer[5]);
      if (alen < 2 || alen > 254 || !read_exact(upstream, answer.data() + 7, alen - 1, 2000)) break;
      if (!send_all(client, answer.data(), 6 + alen)) break;
    }
    if (upstream >= 0) ::close(upstream);
    ::close(client);
  }

  int listen_fd_ = -1;
  int daemon_port_;
  std::size_t points_;
  RobotProgram& program_;
  std::atomic<bool> stop_{false};
  std::thread acceptor_;
  std::vector<std::thread> connections_;
  std::mutex mutex_;
  PlcCommandRegisters shadow_{};
};

// ---- the built-in PLC ---------------------------------------------------------------------

class Plc {
 public:
  explicit Plc(int port) {
    ctx_ = modbus_new_tcp("127.0.0.1", port);
    if (ctx_ == nullptr) throw std::runtime_error("modbus context");
    modbus_set_slave(ctx_, 1);
    modbus_set_response_timeout(ctx_, 15, 0);
    if (modbus_connect(ctx_) != 0) throw std::runtime_error(std::string("PLC cannot connect: ") + modbus_strerror(errno));
  }
  ~Plc() {
    modbus_close(ctx_);
    modbus_free(ctx_);
  }

  PlcStateRegisters state() {
    PlcStateRegisters r{};
    if (modbus_read_input_registers(ctx_, plc::state_reg::kState, kPlcStateRegisters, r.data()) != kPlcStateRegisters)
      throw std::runtime_error(std::string("PLC read failed: ") + modbus_strerror(errno));
    return r;
  }

  // Writes the command and its parameters, then a new request_id; waits for the acknowledgement.
  ResultCode run(PlcCommandCode command, std::uint16_t point, std::uint16_t job, std::chrono::seconds timeout) {
    const std::uint16_t id = ++request_id_;
    // The command block up to job_number with request_id 0, then the new request_id alone.
    namespace reg = plc::command_reg;
    std::uint16_t params[reg::kJobNumber + 1] = {};
    params[reg::kCommand] = static_cast<std::uint16_t>(command);
    params[reg::kPointNumber] = point;
    params[reg::kJobNumber] = job;
    constexpr int n = static_cast<int>(reg::kJobNumber + 1);
    if (modbus_write_registers(ctx_, reg::kCommand, n, params) != n ||
        modbus_write_register(ctx_, reg::kRequestId, id) != 1)
      throw std::runtime_error(std::string("PLC write failed: ") + modbus_strerror(errno));
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    while (std::chrono::steady_clock::now() < deadline) {
      const PlcStateRegisters s = state();
      namespace reg = plc::state_reg;
      if (s[reg::kAckRequestId] == id && s[reg::kState] != static_cast<std::uint16_t>(PlcStateValue::busy))
        return static_cast<ResultCode>(s[reg::kResultCode]);
      std::this_thread::sleep_for(20ms);
    }
    throw std::runtime_error("no acknowledgement of request " + std::to_string(id));
  }

 private:
  modbus_t* ctx_ = nullptr;
  std::uint16_t request_id_ = 0;
};

bool wait_for_daemon(int port, ChildProcess& daemon, std::chrono::seconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    if (!daemon.running()) return false;
    try {
      Plc plc(port);
      const PlcStateRegisters s = plc.state();
      // Up, and the camera and the robot pose link are seen.
      using namespace plc::state_reg;
      if (s[kState] != static_cast<std::uint16_t>(PlcStateValue::starting) && (s[kLinkFlags] & kLinkCameraOk) &&
          (s[kLinkFlags] & kLinkPoseFresh))
        return true;
    } catch (const std::exception&) {
    }
    std::this_thread::sleep_for(200ms);
  }
  return false;
}

json config_document(const CellArgs& a, int rsi_port, int daemon_port, const std::filesystem::path& dir) {
  return {{"format", "cellalign.config/1"},
          {"cell_file", "cell.json"},
          {"camera_link", {{"driver", "aravis"}, {"camera", a.camera_address}, {"pixel_format", "Mono8"}, {"frame_timeout_ms", 3000},
                           {"packet_size", 8192}}},  // loopback MTU: 3x faster than the 1400 of auto-negotiation here
          {"robot_link",
           {{"driver", "rsi"},
            {"rsi", {{"bind_address", "127.0.0.1"}, {"controller_address", "127.0.0.1"}, {"port", rsi_port}, {"mode", "answer"}, {"realtime", false}}},
            {"max_pose_age_ms", 100},
            {"stillness", {{"window_ms", 200}, {"max_translation_mm", 0.01}, {"max_rotation_deg", 0.005}}}}},
          {"plc", {{"bind_address", "127.0.0.1"}, {"port", daemon_port}}},
          {"solver", {{"method", "robust"}}},
          {"tolerances", {{"warn_predicted_error_mm", 1.5}, {"fail_predicted_error_mm", 3.0}}},
          {"storage", {{"state_directory", (dir / "state").string()}, {"keep_jobs", 10}, {"pose_log_after_ms", 50}}},
          {"log", {{"level", "info"}}}};
}

int run_cell(const CellArgs& a) {
  const auto t0 = std::chrono::steady_clock::now();
  // 1. The simulated alignment, on a 2048 x 1712 region of the paper's 2448 x 2050 sensor (the
  // fake GigE device serves at most 2048 x 2048); the principal point moves with the region.
  CellGeometry geometry = paper_cell_geometry();
  const int off_x = (geometry.camera.width - 2048) / 2, off_y = (geometry.camera.height - 1712) / 2;
  geometry.camera.width = 2048;
  geometry.camera.height = 1712;
  geometry.camera.cx -= off_x;
  geometry.camera.cy -= off_y;
  SimulationOptions options;
  options.images_per_point = a.images_per_point;
  options.seed = a.seed;
  const SimulatedCell cell = simulate_cell(geometry, options);

  std::filesystem::path dir = a.out;
  if (dir.empty()) {
    char tmpl[] = "/tmp/cellalign-cell-XXXXXX";
    if (::mkdtemp(tmpl) == nullptr) throw std::runtime_error("mkdtemp failed");
    dir = tmpl;
    // The daemon runs as the service user: it must reach its config and state here.
    ::chmod(tmpl, 0755);
  }
  // Absolute, so every path printed and written into the config opens from anywhere (a relative
  // path in the config resolves against the config file's folder).
  dir = std::filesystem::absolute(dir).lexically_normal();
  std::filesystem::create_directories(dir / "frames");
  TargetModel ring;
  ring.kind = TargetModel::Kind::ring;
  ring.edge_radii_mm = {3.0, 2.0, 1.0};
  const std::size_t n = cell.session.observations.size();
  for (std::size_t k = 0; k < n; ++k) {
    RenderScene scene = render_scene_for_observation(cell, k, ring);
    scene.noise_grey = a.grey_noise;
    scene.blur_sigma_px = a.blur;
    scene.seed = a.seed * 1000 + k;
    if (a.plain) {
      scene.texture = false;
      scene.noise_grey = 0;
      scene.light_gradient = 0;
    }
    char name[32];
    std::snprintf(name, sizeof name, "frame_%03zu.png", k);
    write_grey_png(dir / "frames" / name, render_frame(scene).image);
    std::cerr << "\rrendering frames " << (k + 1) << " / " << n << std::flush;
  }
  std::cerr << "\n";
  Session templ = cell.session;
  templ.observations.clear();
  json cell_doc = session_to_json(templ);
  cell_doc["target"] = {{"kind", "ring"}, {"edge_radii_mm", ring.edge_radii_mm}};
  write_file_atomic(dir / "cell.json", cell_doc.dump(2) + "\n");
  write_file_atomic(dir / "truth.json", simulation_truth_to_json(cell).dump(2) + "\n");
  const int rsi_port = free_port(SOCK_DGRAM);
  const int daemon_port = free_port(SOCK_STREAM);
  const int plc_port = a.port != 0 ? a.port : (a.external_plc ? 1502 : free_port(SOCK_STREAM));
  write_file_atomic(dir / "config.json", config_document(a, rsi_port, daemon_port, dir).dump(2) + "\n");

  // 2. The processes.
  ChildProcess camera, robot, daemon;
  camera.start({find_tool("cellalign-fake-camera"), "--frames", (dir / "frames").string(), "--interface", a.camera_address,
                "--order", "request", "--width", "2048", "--height", "1712"},
               (dir / "fake-camera.log").string());
  if (!camera.wait_for_line("ready", 20s)) throw std::runtime_error("the fake camera did not start (see " + (dir / "fake-camera.log").string() + ")");
  const KukaPose first = kuka_from_transform(cell.session.observations.front().base_from_flange);
  char start[200];
  std::snprintf(start, sizeof start, "%.6f,%.6f,%.6f,%.6f,%.6f,%.6f", first.x, first.y, first.z, first.a, first.b, first.c);
  robot.start({find_tool("cellalign-robot-sim"), "--target", "127.0.0.1:" + std::to_string(rsi_port), "--expect-answers",
               "--start", start},
              (dir / "robot-sim.log").string());
  if (!robot.wait_for_line("ready", 10s)) throw std::runtime_error("the robot simulator did not start");
  // cellalignd as its unit runs it: the service user, the unit's capabilities and families.
  const ServiceSandbox sandbox = shipped_unit_sandbox();
  give_to_service_user((dir / "state").string(), sandbox);
  for (const char* file : {"config.json", "cell.json"}) let_service_read((dir / file).string(), sandbox);
  std::cerr << "cellalignd runs as the unit runs it: " << sandbox.describe() << "\n";
  const SandboxProgram unit(sandbox);
  daemon.start({find_tool("cellalignd"), "--config", (dir / "config.json").string()}, (dir / "cellalignd.log").string(), false,
               &unit);
  std::cerr << "waiting for cellalignd and its links (camera, robot pose)...\n";
  if (!wait_for_daemon(daemon_port, daemon, 30s))
    throw std::runtime_error("cellalignd did not come up with its links (see " + (dir / "cellalignd.log").string() + ")");
  RobotProgram program(cell, robot, camera);
  CellBus bus(plc_port, daemon_port, cell.session.points.size(), program);

  const KukaPose truth = kuka_from_transform(cell.base_from_workpiece);
  if (a.external_plc) {
    const json line = {{"points", cell.session.points.size()},
                       {"base_from_workpiece_kuka", {{"x", truth.x}, {"y", truth.y}, {"z", truth.z}, {"a", truth.a}, {"b", truth.b}, {"c", truth.c}}},
                       {"plc", {{"address", "127.0.0.1"}, {"port", plc_port}, {"unit_id", 1}}},
                       {"images_per_point", a.images_per_point},
                       {"directory", dir.string()},
                       {"jobs_directory", (dir / "state" / "jobs").string()}};
    std::cout << line.dump() << std::endl;
    std::signal(SIGTERM, on_stop_signal);
    std::signal(SIGINT, on_stop_signal);
    while (!g_stop.load() && daemon.running()) std::this_thread::sleep_for(100ms);
    return kExitOk;
  }

  // 3. The built-in PLC runs the job: every image of every point, point by point, then SOLVE.
  Plc plc(plc_port);
  const auto job_start = std::chrono::steady_clock::now();
  ResultCode code = plc.run(PlcCommandCode::new_job, 0, 42, 10s);
  if (code != ResultCode::ok) throw std::runtime_error(std::string("NEW_JOB: ") + to_string(code));
  int refused = 0;
  for (int round = 0; round < a.images_per_point; ++round) {
    for (std::size_t p = 0; p < cell.session.points.size(); ++p) {
      code = plc.run(PlcCommandCode::capture, static_cast<std::uint16_t>(p + 1), 0, 20s);
      const PlcStateRegisters s = plc.state();
      std::fprintf(stderr, "CAPTURE point %zu: %-16s u %8.2f v %8.2f quality %.3f  (%u images, %u points)\n", p + 1,
                     to_string(code), static_cast<double>(decode_f32(&s[plc::state_reg::kLastU], WordOrder::abcd)),
                     static_cast<double>(decode_f32(&s[plc::state_reg::kLastV], WordOrder::abcd)),
                     s[plc::state_reg::kLastQuality] / 1000.0, s[plc::state_reg::kImagesInJob],
                     s[plc::state_reg::kPointsCovered]);
      if (code != ResultCode::ok) ++refused;
    }
  }
  code = plc.run(PlcCommandCode::solve, 0, 0, 30s);
  const PlcStateRegisters s = plc.state();
  const double job_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - job_start).count();
  using namespace plc::state_reg;
  const auto f = [&](std::size_t addr) { return static_cast<double>(decode_f32(&s[addr], WordOrder::abcd)); };
  const KukaPose got{f(kX), f(kY), f(kZ), f(kA), f(kB), f(kC)};
  // Errors at the locating points: the same comparison as `cellalign solve --truth`.
  const Transform published = transform_from_kuka(got);
  SolveProblem points_only;
  for (const LocatingPoint& p : cell.session.points) points_only.points.push_back(p.xyz);
  const TruthComparison cmp = compare_with_truth(published, cell.base_from_workpiece, points_only);
  const std::filesystem::path job_dir = cellalign::daemon::newest_job_directory(dir / "state");
  const cellalign::daemon::CaptureRetryTotals retries = cellalign::daemon::read_capture_retries(job_dir);
  const double rms_mm = cmp.point_rms_mm, worst_mm = cmp.point_max_mm, dt = cmp.translation_mm, dr = cmp.rotation_deg;
  const json report = {{"result_code", to_string(code)},
                       {"state", s[kState]},
                       {"verdict", s[kVerdict]},
                       {"images", s[kImagesInJob]},
                       {"refused_captures", refused},
                       {"used_observations", s[kUsedObservations]},
                       {"rejected_observations", s[kRejectedObservations]},
                       {"rms_px", f(kRmsPx)},
                       {"predicted_error_mm", f(kPredictedErrorMm)},
                       {"published_kuka", {{"x", got.x}, {"y", got.y}, {"z", got.z}, {"a", got.a}, {"b", got.b}, {"c", got.c}}},
                       {"truth_kuka", {{"x", truth.x}, {"y", truth.y}, {"z", truth.z}, {"a", truth.a}, {"b", truth.b}, {"c", truth.c}}},
                       {"translation_error_mm", dt},
                       {"rotation_error_deg", dr},
                       {"point_error_rms_mm", rms_mm},
                       {"point_error_max_mm", worst_mm},
                       {"job_seconds", job_s},
                       {"camera_link_retries", {{"captures", retries.captures}, {"retriggers", retries.retriggers},
                                                {"stream_rebuilds", retries.stream_rebuilds},
                                                {"resent_packets", retries.resent_packets}}},
                       {"directory", dir.string()},
                       {"job_directory", job_dir.string()}};
  if (a.json_output) {
    std::cout << report.dump(2) << "\n";
  } else {
    std::printf("\nSimulated cell: %zu points x %d images, fake GigE camera %s, robot simulator over RSI, PLC over Modbus TCP\n",
                cell.session.points.size(), a.images_per_point, a.camera_address.c_str());
    std::printf("SOLVE: %s, verdict %u (1 OK, 2 WARN, 3 FAIL), %u used, %u rejected, rms %.3f px, predicted 3-sigma %.3f mm\n",
                to_string(code), s[kVerdict], s[kUsedObservations], s[kRejectedObservations], f(kRmsPx),
                f(kPredictedErrorMm));
    std::printf("            %12s %12s %12s %10s %10s %10s\n", "X mm", "Y mm", "Z mm", "A deg", "B deg", "C deg");
    std::printf("published   %12.3f %12.3f %12.3f %10.4f %10.4f %10.4f\n", got.x, got.y, got.z, got.a, got.b, got.c);
    std::printf("truth       %12.3f %12.3f %12.3f %10.4f %10.4f %10.4f\n", truth.x, truth.y, truth.z, truth.a, truth.b, truth.c);
    std::printf("error: translation %.3f mm, rotation %.4f deg; at the locating points RMS %.3f mm, max %.3f mm "
                "(predicted 3-sigma %.3f mm)\n",
                dt, dr, rms_mm, worst_mm, f(34));
    std::printf("camera link: %llu captures, %llu re-triggers, %llu stream rebuilds, %llu resent packets (hidden retries; 0 "
                "expected)\n",
                static_cast<unsigned long long>(retries.captures), static_cast<unsigned long long>(retries.retriggers),
                static_cast<unsigned long long>(retries.stream_rebuilds), static_cast<unsigned long long>(retries.resent_packets));
    std::printf("job %.1f s through the registers, %.1f s in all\n", job_s,
                std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    std::printf("job directory: %s  (cellalign replay / cellalign report take it)\n",
                job_dir.c_str());
  }
  return code == ResultCode::ok ? kExitOk : kExitSolveFailed;
}

}  // namespace

void add_cell_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<CellArgs>();
  CLI::App* cmd = app.add_subcommand("cell", "Run the whole simulated cell: fake GigE camera, robot simulator, cellalignd, PLC");
  cmd->footer(
      "Examples:\n  cellalign cell                      a whole job through the registers, result against truth\n"
      "  cellalign cell --external-plc --port 1502   serve until SIGTERM, for an outside PLC\n"
      "Exit codes: 0 job solved, 1 the cell or the job failed, 2 bad arguments or cannot write the working directory.");
  cmd->add_option("--images-per-point", args->images_per_point, "captures of each point")->capture_default_str()->check(CLI::Range(1, 20));
  cmd->add_option("--seed", args->seed, "simulation seed")->capture_default_str();
  cmd->add_option("--out", args->out, "working directory (frames, configs, logs, job state); default a new /tmp directory");
  cmd->add_flag("--external-plc", args->external_plc, "bring the cell up and wait for an outside PLC (prints the truth as one JSON line)");
  cmd->add_option("--port", args->port, "PLC port on 127.0.0.1 (default 1502 with --external-plc)")->check(CLI::Range(1, 65535));
  cmd->add_option("--camera-address", args->camera_address, "loopback address of the fake camera (127.x.y.z)")->capture_default_str();
  cmd->add_option("--grey-noise", args->grey_noise, "sensor noise of the rendered frames, grey levels")->capture_default_str();
  cmd->add_flag("--plain", args->plain, "plain frames (no texture, no sensor noise, even light): small job directories");
  cmd->add_flag("--json", args->json_output, "print the result as JSON");
  cmd->callback([args, &exit_code] {
    try {
      exit_code = run_cell(*args);
    } catch (const std::filesystem::filesystem_error& e) {
      std::cerr << "cellalign cell: " << e.what() << "\n";
      exit_code = kExitBadInput;
    } catch (const std::exception& e) {
      std::cerr << "cellalign cell: " << e.what() << "\n";
      exit_code = kExitSolveFailed;
    }
  });
}

}  // namespace cellalign::cli
