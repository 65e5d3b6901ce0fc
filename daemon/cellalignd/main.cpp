// cellalignd: the cell service. Threads:
//   main      signals (SIGTERM/SIGINT stop, SIGHUP reload), state publication to the PLC every
//             50 ms and on change, heartbeat, sd_notify STATUS= and WATCHDOG=1;
//   worker    the controller's operations (capture, detect, solve, persist);
//   RSI / Modbus pose thread, PLC server thread, camera thread: owned by their drivers.
// WATCHDOG=1 is sent only while every guarded loop progresses (worker, within its operation's
// bound; PLC server; pose link; camera supervisor), so a hung thread makes systemd restart the
// service. An invalid config exits with 78 (EX_CONFIG).
#include <atomic>
#include <cerrno>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <iostream>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include <CLI/CLI.hpp>
#include <spdlog/sinks/stdout_sinks.h>
#include <spdlog/sinks/systemd_sink.h>
#include <spdlog/spdlog.h>
#include <systemd/sd-daemon.h>

#include "cellalign/daemon/config.hpp"
#include "cellalign/daemon/controller.hpp"
#include "cellalign/daemon/job_store.hpp"
#include "links.hpp"

namespace cellalign::daemon {
namespace {

constexpr int kExitConfig = 78;  // EX_CONFIG: systemd's RestartPreventExitStatus
constexpr int kExitFailure = 1;

void setup_logging(const std::string& level) {
  std::shared_ptr<spdlog::logger> logger;
  // JOURNAL_STREAM is set by systemd when stderr goes to the journal (a notify socket alone does
  // not mean a journal exists: a test harness may give one without the other).
  if (std::getenv("JOURNAL_STREAM") != nullptr) {
    // Under systemd: straight to the journal with its priority, no second timestamp.
    logger = std::make_shared<spdlog::logger>("cellalignd", std::make_shared<spdlog::sinks::systemd_sink_mt>());
  } else {
    logger = std::make_shared<spdlog::logger>("cellalignd", std::make_shared<spdlog::sinks::stderr_sink_mt>());
    logger->set_pattern("%Y-%m-%d %H:%M:%S.%e %^%l%$ %v");
  }
  logger->set_level(spdlog::level::from_str(level));
  logger->flush_on(spdlog::level::info);
  spdlog::set_default_logger(logger);
}

// One running configuration: links, store, controller and worker. A reload builds a new one.
class Service {
 public:
  explicit Service(DaemonConfig config)
      : config_(std::move(config)),
        store_(config_.storage.state_directory, config_.storage.keep_jobs),
        links_(make_links(config_, poses_)) {
    ControllerPorts ports;
    ports.camera = links_.camera.get();
    ports.poses = &poses_;
    PoseSourcePort* source = links_.pose_source.get();
    ports.pose_link_status = [source] { return source->status(); };
    controller_ = std::make_unique<CellController>(config_, ports, store_, clock_);
    // The watchdog test's fault hook (inert unless the variable is set; the unit never sets it).
    if (const char* hang = std::getenv("CELLALIGN_FAULT_HANG_WORKER_MS")) {
      const int ms = std::atoi(hang);
      if (ms > 0) {
        spdlog::warn("fault hook: every operation hangs the worker for {} ms (CELLALIGN_FAULT_HANG_WORKER_MS)", ms);
        controller_->set_fault_hang_ms(ms);
      }
    }
  }

  ~Service() { stop(); }

  // Opens everything. False: a fatal problem (PLC port or RSI port cannot be bound).
  bool start() {
    if (const StoreResult r = store_.open(); !r.ok())
      spdlog::error("state directory unusable, every job command will fail with STORAGE_FAILED: {}", r.error);
    spdlog::info("{}", controller_->restore());
    if (!links_.host_check.empty()) spdlog::info("{}", links_.host_check);
    for (const std::string& w : links_.warnings) spdlog::warn("{}", w);
    // The link's description says how it was set up (receiver, and any stream rebuilt at
    // connect for stray packets): a capture's hidden retry is then read against it.
    if (!links_.camera->open())
      spdlog::warn("camera not reachable yet ({}); retrying in the background", links_.camera->status().last_error);
    else
      spdlog::info("camera link: {}", links_.camera->status().description);
    if (!links_.pose_source->open()) {
      spdlog::error("robot pose link cannot open: {}", links_.pose_source->status().last_error);
      return false;
    }
    if (!links_.pose_source->start()) {
      spdlog::error("robot pose link cannot start: {}", links_.pose_source->status().last_error);
      return false;
    }
    const PoseLinkStatus ps = links_.pose_source->status();
    spdlog::info("robot pose link: {}{}", ps.description, ps.realtime ? " (SCHED_FIFO, memory locked)" : " (not real-time)");
    worker_ = std::thread([this] { controller_->run_worker(); });
    // A change is published at once by the thread that made it (the PLC server's for a command
    // answered at once, the worker's for an operation's end), not at the main loop's next turn
    // (up to 20 ms later): a PLC polling every few ms sees its answer on its next read.
    controller_->set_on_change([this] { publish(); });
    if (!links_.plc->start([this](const PlcCommand& c) { controller_->submit(c); })) {
      spdlog::error("PLC server cannot start: {}", links_.plc->status().last_error);
      return false;
    }
    spdlog::info("PLC server: {}", links_.plc->status().description);
    publish();
    return true;
  }

  void stop() noexcept {
    if (stopped_) return;
    stopped_ = true;
    if (links_.plc) links_.plc->stop();
    if (controller_) controller_->stop();
    if (worker_.joinable()) worker_.join();
    if (links_.pose_source) {
      log_pose_link_totals("at stop");
      links_.pose_source->stop();
      links_.pose_source->close();
    }
    if (links_.camera) links_.camera->close();
  }

  // Any thread. The mutex keeps the snapshots in order (a newer one never overwritten by an
  // older one); it is held for the snapshot and the copy into the server, never across I/O.
  void publish() noexcept {
    std::lock_guard lock(publish_mutex_);
    changed_.store(false, std::memory_order_relaxed);
    links_.plc->publish(controller_->registers(heartbeat_.load(std::memory_order_relaxed)));
  }

  // The daemon's own view of the robot link, beside what the controller counts: answers late or
  // not sent (its receive thread's fault, or the machine's), IPOC gaps (cycles that never
  // arrived: the controller's side or the network). Every 60 s and at stop.
  void log_pose_link_totals(const char* when) noexcept {
    const PoseLinkStatus s = links_.pose_source->status();
    spdlog::info("pose link totals {}: {} datagrams, {} answered late or not at all, {} sequence gaps, {} malformed", when,
                 s.packets, s.late_answers, s.sequence_gaps, s.malformed);
  }

  void tick(HostTimeNs now) noexcept {
    if (now - last_pose_totals_ns_ >= 60'000'000'000) {
      if (last_pose_totals_ns_ != 0) log_pose_link_totals("(every 60 s)");
      last_pose_totals_ns_ = now;
    }
    if (now - last_heartbeat_ns_ >= 100'000'000) {
      heartbeat_.fetch_add(1, std::memory_order_relaxed);
      last_heartbeat_ns_ = now;
      changed_.store(true, std::memory_order_relaxed);
    }
    if (config_.plc.heartbeat_timeout_ms > 0) {
      // Supervision starts with the first heartbeat change the PLC makes.
      const HostTimeNs last = links_.plc->status().last_heartbeat_change_ns;
      const bool ok = last == 0 || static_cast<double>(now - last) <= config_.plc.heartbeat_timeout_ms * 1e6;
      if (ok != plc_heartbeat_ok_) {
        plc_heartbeat_ok_ = ok;
        controller_->set_plc_heartbeat_ok(ok);
        changed_.store(true, std::memory_order_relaxed);
        if (ok) spdlog::info("PLC heartbeat back");
        else spdlog::warn("PLC heartbeat stale for more than {} ms: state FAULT while idle", config_.plc.heartbeat_timeout_ms);
      }
    }
    if (changed_.load(std::memory_order_acquire) || now - last_publish_ns_ >= 50'000'000) {
      publish();
      last_publish_ns_ = now;
    }
  }

  // Alive: every guarded loop made progress within its bound (docs/daemon.md, "Watchdog"):
  // the worker (its loop turns every 100 ms when idle; inside an operation, until that
  // operation's bound), the PLC server's poll loop, the pose link's receive loop and the camera
  // supervisor. The first loop found stalled is logged once, by name.
  bool alive(HostTimeNs now) noexcept {
    constexpr HostTimeNs kLoopBound = 2'000'000'000;
    // A connect attempt to an absent camera takes about 2.5 s, and waits for a running capture.
    constexpr HostTimeNs kCameraBound = 20'000'000'000;
    const char* stalled = nullptr;
    const HostTimeNs op = controller_->operation_started_ns();
    if (op != 0) {
      const bool solving = controller_->machine_snapshot().operation() == JobOperation::solve;
      const double bound_ms = solving ? config_.watchdog.solve_bound_ms : config_.watchdog.capture_bound_ms;
      worker_guard_.changed_ns = now;  // the loop turns again once the operation ends
      if (static_cast<double>(now - op) > bound_ms * 1e6) stalled = "worker (operation past its bound)";
    } else if (!progressed(worker_guard_, controller_->worker_ticks(), now, kLoopBound)) {
      stalled = "worker";
    }
    const PlcServerStatus plc = links_.plc->status();
    if (stalled == nullptr && (plc.state != LinkState::up || !progressed(plc_guard_, plc.loop_turns, now, kLoopBound)))
      stalled = "PLC server";
    if (stalled == nullptr && !progressed(pose_guard_, links_.pose_source->status().loop_turns, now, kLoopBound))
      stalled = "pose link receive loop";
    if (stalled == nullptr && !progressed(camera_guard_, links_.camera->status().loop_turns, now, kCameraBound))
      stalled = "camera supervisor";
    if (stalled != stalled_) {
      if (stalled != nullptr) spdlog::error("watchdog: {} made no progress within its bound; WATCHDOG=1 withheld", stalled);
      else spdlog::info("watchdog: every guarded loop progresses again");
      stalled_ = stalled;
    }
    return stalled == nullptr;
  }

  bool busy() const { return controller_->machine_snapshot().busy(); }
  // Between jobs: nothing running, and no job whose captures are not solved yet (a job keeps the
  // configuration it was captured with).
  bool between_jobs() const {
    const JobMachine m = controller_->machine_snapshot();
    return !m.busy() && (!m.has_job() || m.captures().empty() || m.result_current());
  }
  std::string status_line() const { return controller_->status_line(); }
  const DaemonConfig& config() const { return config_; }

 private:
  DaemonConfig config_;
  JobStore store_;
  PoseStore poses_;
  SteadyClock clock_;
  Links links_;
  std::unique_ptr<CellController> controller_;
  std::thread worker_;
  std::atomic<bool> changed_{true};
  std::atomic<std::uint16_t> heartbeat_{0};
  std::mutex publish_mutex_;
  HostTimeNs last_heartbeat_ns_ = 0, last_publish_ns_ = 0, last_pose_totals_ns_ = 0;
  struct Guard {
    std::uint64_t last = 0;
    HostTimeNs changed_ns = 0;
  };
  // True when `turns` moved within `bound_ns`. A loop still at 0 turns has no thread (a link
  // without one, as the replay drivers): not guarded.
  static bool progressed(Guard& g, std::uint64_t turns, HostTimeNs now, HostTimeNs bound_ns) noexcept {
    if (g.changed_ns == 0 || turns != g.last) {
      g.last = turns;
      g.changed_ns = now;
    }
    return turns == 0 || now - g.changed_ns <= bound_ns;
  }
  Guard worker_guard_, plc_guard_, pose_guard_, camera_guard_;
  const char* stalled_ = nullptr;
  bool stopped_ = false;
  bool plc_heartbeat_ok_ = true;
};

int run(const std::filesystem::path& config_file) {
  DaemonConfig config;
  try {
    config = load_config(config_file);
    check_link_config(config);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "cellalignd: invalid configuration: %s\n", e.what());
    sd_notifyf(0, "STATUS=invalid configuration: %s", e.what());
    return kExitConfig;
  }
  setup_logging(config.log_level);
  spdlog::info("cellalignd {} starting, config {} (digest {}), {} locating points, state {}", CELLALIGN_VERSION,
               config_file.string(), config.digest, config.cell.points.size(), config.storage.state_directory.string());
  spdlog::info("{}", calibration_age_line(config, SteadyClock().utc_seconds()));

  // Signals are taken synchronously by this thread only; every other thread inherits the mask.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  std::unique_ptr<Service> service;
  try {
    service = std::make_unique<Service>(std::move(config));
  } catch (const std::exception& e) {
    spdlog::error("cannot build the links: {}", e.what());
    return kExitConfig;
  }
  if (!service->start()) {
    sd_notify(0, "STATUS=start failed, see the log");
    return kExitFailure;
  }

  std::uint64_t watchdog_usec = 0;
  const bool watchdog = sd_watchdog_enabled(0, &watchdog_usec) > 0;
  std::string status = service->status_line();
  sd_notifyf(0, "READY=1\nSTATUS=%s", status.c_str());
  spdlog::info("ready: {}", status);

  bool reload_pending = false;
  HostTimeNs last_watchdog = 0, last_status = 0;
  for (;;) {
    timespec timeout{0, 20'000'000};
    siginfo_t info{};
    const int sig = sigtimedwait(&signals, &info, &timeout);
    const HostTimeNs now = monotonic_now_ns();
    if (sig == SIGTERM || sig == SIGINT) {
      spdlog::info("signal {}: stopping", sig);
      sd_notify(0, "STOPPING=1\nSTATUS=stopping");
      service->stop();
      spdlog::info("stopped");
      return 0;
    }
    if (sig == SIGHUP) {
      reload_pending = true;
      if (!service->between_jobs()) spdlog::info("SIGHUP: reload deferred until the job is solved, aborted or a new one starts");
    }
    if (reload_pending && service->between_jobs()) {
      reload_pending = false;
      // Between jobs: the job is on disk, the new service restores it.
      bool reloading = false;
      try {
        DaemonConfig next = load_config(config_file);
        check_link_config(next);
        // Built (not opened) before the running one stops: a driver that refuses its options
        // leaves the running service untouched.
        auto next_service = std::make_unique<Service>(std::move(next));
        sd_notify(0, "RELOADING=1");
        reloading = true;
        service->stop();
        service = std::move(next_service);
        if (!service->start()) {
          spdlog::error("reload: the new configuration cannot start its links; exiting for a restart");
          return kExitFailure;
        }
        spdlog::info("configuration reloaded (digest {})", service->config().digest);
        spdlog::info("{}", calibration_age_line(service->config(), SteadyClock().utc_seconds()));
      } catch (const std::exception& e) {
        spdlog::error("reload refused, keeping the running configuration: {}", e.what());
      }
      // READY=1 closes the handling of the SIGHUP either way (after RELOADING=1 when reloaded).
      if (!reloading) sd_notify(0, "STATUS=reload refused: the running configuration stays (see the log)");
      sd_notify(0, "READY=1");
    }
    service->tick(now);
    if (watchdog && now - last_watchdog >= static_cast<HostTimeNs>(watchdog_usec) * 1000 / 3) {
      if (service->alive(now)) {
        sd_notify(0, "WATCHDOG=1");
        last_watchdog = now;
      }
    }
    if (now - last_status >= 1'000'000'000) {
      const std::string s = service->status_line();
      if (s != status) {
        status = s;
        sd_notifyf(0, "STATUS=%s", status.c_str());
      }
      last_status = now;
    }
  }
}

}  // namespace
}  // namespace cellalign::daemon

int main(int argc, char** argv) {
  CLI::App app{"cellalignd: robot-to-workpiece alignment service of the drilling cell"};
  app.footer("Example:\n  cellalignd --config /etc/cellalign/cellalign.json\n  cellalignd --check-config cell.json");
  std::string config = "/etc/cellalign/cellalign.json";
  std::string check;
  app.add_option("-c,--config", config, "configuration file (cellalign.config/1)");
  app.add_option("--check-config", check, "validate FILE and exit (0 valid, 78 invalid)");
  app.set_version_flag("--version", CELLALIGN_VERSION);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  if (!check.empty()) {
    try {
      const cellalign::daemon::DaemonConfig c = cellalign::daemon::load_config(check);
      cellalign::daemon::check_link_config(c);
      std::printf("%s: valid; %zu locating points, camera %s, robot %s, PLC %s:%d, state %s, digest %s\n", check.c_str(),
                  c.cell.points.size(), c.camera.driver.c_str(), c.robot.driver.c_str(), c.plc.bind_address.c_str(),
                  c.plc.port, c.storage.state_directory.c_str(), c.digest.c_str());
      return 0;
    } catch (const std::exception& e) {
      std::fprintf(stderr, "%s\n", e.what());
      return cellalign::daemon::kExitConfig;
    }
  }
  return cellalign::daemon::run(config);
}
