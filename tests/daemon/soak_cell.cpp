// soak_cell: the daemon under a cell's steady load for a bounded time, with its resources watched.
//
//   - the robot simulator sends RSI every 4 ms (250 Hz) in answer mode and counts, as the
//     controller does, every cycle whose answer came late or not at all; beside it the daemon's
//     own view (its totals logged at stop: answers it sent late or not at all, IPOC gaps), so a
//     late cycle is told apart as the daemon's or the simulator's/machine's;
//   - N Modbus clients (default 16, each its own connection) read the 40-register state block at
//     50 Hz each, timer-driven; each times its requests and watches the heartbeat register;
//   - one more client is the PLC: a job loop (NEW_JOB, a CAPTURE of every observation of the
//     simulated cell with the robot driven there first, SOLVE) repeating until the time is up;
//   - the fake GigE camera serves the frame of each pose on request;
//   - one probe thread per core at SCHED_FIFO 95 (MachineProbe) records every moment the
//     machine itself held a core for more than 2 ms; each controller timeout is set beside those
//     stalls (the first 20 listed, with the stall's length) and the simulator's own late
//     wake-ups are counted. The RSI bound leaves out the timeouts in such stalls (below).
// cellalignd's resident memory and open file descriptors are read from /proc at start, after
// the first job (warm-up: buffers and caches reach their working size) and at the end, each
// time between jobs (idle). Printed as a table; the exit status says whether every bound held.
//
// Bounds (exit 1 when one fails):
//   every job solves (result code 0) and its frame is within 1 mm of the truth at every point;
//   no Modbus request fails; heartbeat never unchanged for more than --max-heartbeat-gap-ms
//   (default 200: the contract's);
//   RSI cycles the controller saw unanswered in time while the machine ran (no stall of the
//   probes in the cycle): at most --max-rsi-unanswered-pct (0.1) % of those sent (the simulator
//   runs SCHED_FIFO, as a controller is hard real-time; the daemon's RSI thread too); the
//   number of all timeouts and of those in machine stalls is printed, the first 20 listed;
//   ctest uses these bounds, run alone (label soak);
//   no hidden retry of the camera link (re-trigger, stream rebuild) in any capture;
//   resident memory at the end at most --max-rss-growth-mib (default 16) above the warm-up value;
//   open descriptors and threads at the end equal to their warm-up counts.
//
//   soak_cell [--seconds S (default 180)] [--clients N (16)] [--poll-hz F (50)]
//             [--camera-address 127.0.0.42] [--max-rss-growth-mib M] [--max-heartbeat-gap-ms G]
//             [--max-rsi-unanswered-pct P]
#include <algorithm>
#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <pthread.h>
#include <sched.h>
#include <sys/wait.h>
#include <time.h>
#include <cstring>
#include <filesystem>
#include <memory>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "harness.hpp"

namespace {

using namespace cellalign;
using namespace cellalign::e2e;
using SteadyClock = std::chrono::steady_clock;
using nlohmann::json;

struct Resources {
  long rss_kib = -1;
  long threads = -1;
  long fds = -1;
};

// VmRSS and Threads from /proc/PID/status, the entries of /proc/PID/fd.
Resources resources_of(pid_t pid) {
  Resources r;
  std::ifstream status("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(status, line)) {
    if (line.rfind("VmRSS:", 0) == 0) r.rss_kib = std::atol(line.c_str() + 6);
    if (line.rfind("Threads:", 0) == 0) r.threads = std::atol(line.c_str() + 8);
  }
  std::error_code ec;
  long n = 0;
  for (auto it = std::filesystem::directory_iterator("/proc/" + std::to_string(pid) + "/fd", ec);
       !ec && it != std::filesystem::directory_iterator(); it.increment(ec))
    ++n;
  if (!ec) r.fds = n;
  return r;
}

double percentile(std::vector<double>& v, double q) {
  if (v.empty()) return 0;
  const std::size_t i = std::min(v.size() - 1, static_cast<std::size_t>(q * static_cast<double>(v.size() - 1) + 0.5));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(i), v.end());
  return v[i];
}

// One HMI-like client: reads the state block at `hz`, timer-driven (sleep_until a fixed
// schedule, so a slow answer does not shift later requests).
struct Poller {
  std::vector<double> response_ms;
  std::uint64_t errors = 0;
  double max_heartbeat_gap_ms = 0;
  std::string first_error;

  void run(int port, double hz, const std::atomic<bool>& stop) {
    try {
      PlcClient client(port);
      const auto period = std::chrono::duration_cast<SteadyClock::duration>(std::chrono::duration<double>(1.0 / hz));
      auto next = SteadyClock::now();
      std::optional<std::uint16_t> heartbeat;
      SteadyClock::time_point changed = SteadyClock::now();
      while (!stop.load()) {
        next += period;
        const auto t0 = SteadyClock::now();
        try {
          const StateBlock s = client.state();
          const auto t1 = SteadyClock::now();
          response_ms.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
          if (!heartbeat || *heartbeat != s.r[plc::state_reg::kHeartbeat]) {
            if (heartbeat)
              max_heartbeat_gap_ms =
                  std::max(max_heartbeat_gap_ms, std::chrono::duration<double, std::milli>(t1 - changed).count());
            heartbeat = s.r[plc::state_reg::kHeartbeat];
            changed = t1;
          }
        } catch (const std::exception& e) {
          if (errors++ == 0) first_error = e.what();
        }
        std::this_thread::sleep_until(next);
      }
    } catch (const std::exception& e) {
      ++errors;
      first_error = e.what();
    }
  }
};

struct Args {
  double seconds = 180;
  int clients = 16;
  double poll_hz = 50;
  std::string camera_address = "127.0.0.42";
  double max_rss_growth_mib = 16;
  double max_heartbeat_gap_ms = 200;
  double max_rsi_unanswered_pct = 0.1;
};

Args parse(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string s = argv[i];
    const bool has = i + 1 < argc;
    if (s == "--seconds" && has) a.seconds = std::atof(argv[++i]);
    else if (s == "--clients" && has) a.clients = std::atoi(argv[++i]);
    else if (s == "--poll-hz" && has) a.poll_hz = std::atof(argv[++i]);
    else if (s == "--camera-address" && has) a.camera_address = argv[++i];
    else if (s == "--max-rss-growth-mib" && has) a.max_rss_growth_mib = std::atof(argv[++i]);
    else if (s == "--max-heartbeat-gap-ms" && has) a.max_heartbeat_gap_ms = std::atof(argv[++i]);
    else if (s == "--max-rsi-unanswered-pct" && has) a.max_rsi_unanswered_pct = std::atof(argv[++i]);
    else {
      std::fprintf(stderr,
                   "usage: soak_cell [--seconds S] [--clients N] [--poll-hz F] [--camera-address 127.0.0.x]\n"
                   "                 [--max-rss-growth-mib M] [--max-heartbeat-gap-ms G] [--max-rsi-unanswered-pct P]\n");
      std::exit(2);
    }
  }
  if (a.seconds <= 0 || a.clients < 0 || a.poll_hz <= 0) {
    std::fprintf(stderr, "soak_cell: --seconds and --poll-hz must be > 0, --clients >= 0\n");
    std::exit(2);
  }
  return a;
}


// The machine's own view: one thread per core, pinned to it, at SCHED_FIFO 95 (above the
// daemon's RSI thread and the simulator), wakes every millisecond on an absolute deadline and
// records each wake-up more than kStallNs late. Nothing of ours runs above it, so a stall it
// sees is the machine's (the kernel or the hypervisor holding the core), not the daemon's or
// the simulator's code. (Measured on the 2-core CI machine: idle, no stall; with both cores
// busy, the hypervisor stops both for 4 to 24 ms at a time.)
class MachineProbe {
 public:
  static constexpr std::int64_t kPeriodNs = 1'000'000;
  static constexpr std::int64_t kStallNs = 2'000'000;
  struct Stall {
    std::int64_t woke_ns = 0;  // CLOCK_MONOTONIC
    std::int64_t late_ns = 0;  // the core was held from woke_ns - late_ns - kPeriodNs at most
  };

  explicit MachineProbe(int cpu) : cpu_(cpu), stalls_(kCapacity) {}
  ~MachineProbe() { stop(); }
  MachineProbe(const MachineProbe&) = delete;
  MachineProbe& operator=(const MachineProbe&) = delete;

  void start() {
    thread_ = std::thread([this] { run(); });
  }
  void stop() {
    stop_.store(true);
    if (thread_.joinable()) thread_.join();
  }
  bool realtime() const { return realtime_.load(); }
  std::vector<Stall> stalls() const {
    return {stalls_.begin(), stalls_.begin() + static_cast<std::ptrdiff_t>(std::min(count_.load(), kCapacity))};
  }
  std::size_t stall_count() const { return count_.load(); }

 private:
  static constexpr std::size_t kCapacity = 100000;
  static std::int64_t now_ns() {
    timespec ts{};
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
  }
  void run() {
    cpu_set_t one{};
    CPU_ZERO(&one);
    CPU_SET(cpu_, &one);
    const bool pinned = pthread_setaffinity_np(pthread_self(), sizeof one, &one) == 0;
    sched_param p{};
    p.sched_priority = 95;
    realtime_.store(pinned && pthread_setschedparam(pthread_self(), SCHED_FIFO, &p) == 0);
    std::int64_t next = now_ns();
    while (!stop_.load(std::memory_order_relaxed)) {
      next += kPeriodNs;
      const timespec ts{static_cast<time_t>(next / 1'000'000'000), static_cast<long>(next % 1'000'000'000)};
      while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {
      }
      const std::int64_t woke = now_ns();
      if (woke - next > kStallNs) {
        const std::size_t i = count_.load(std::memory_order_relaxed);
        if (i < kCapacity) stalls_[i] = {woke, woke - next};
        count_.store(i + 1, std::memory_order_release);
        next = woke;  // no catch-up burst after a stall
      }
    }
  }
  int cpu_;
  std::vector<Stall> stalls_;
  std::atomic<std::size_t> count_{0};
  std::atomic<bool> stop_{false}, realtime_{false};
  std::thread thread_;
};

// Each controller timeout of the soak (the end of its cycle, ms, CLOCK_MONOTONIC; those the
// simulator recorded after the `robot_before` statistics) set beside the machine's stalls: a
// timeout whose cycle [end - 4 ms, end] overlaps a stall of any core (widened by 1 ms) is one the
// machine explains. Any core, not all: a thread on a virtual core the hypervisor holds is stuck
// there (the guest's scheduler does not know the core is stopped), and which core the daemon's
// RSI thread or the simulator ran on in that cycle is not known.
struct TimeoutAttribution {
  std::size_t timeouts = 0;
  std::size_t during_machine_stall = 0;
  std::size_t controller_overruns = 0;  // the simulator itself woke whole cycles late
  std::string listing;                  // the first 20: seconds since `from_ns`, the stall
};

TimeoutAttribution attribute_timeouts(const nlohmann::json& robot_before, const nlohmann::json& robot_after, std::int64_t from_ns,
                                      const std::vector<MachineProbe::Stall>& stalls, double cycle_ms) {
  TimeoutAttribution a;
  const nlohmann::json none = nlohmann::json::array();
  const auto recorded_before = [&](const char* key) { return robot_before.value(key, none).size(); };
  const nlohmann::json overruns = robot_after.value("overrun_at_ms", none);
  if (overruns.size() > recorded_before("overrun_at_ms")) a.controller_overruns = overruns.size() - recorded_before("overrun_at_ms");
  const nlohmann::json timeouts = robot_after.value("timeout_at_ms", none);
  for (std::size_t i = recorded_before("timeout_at_ms"); i < timeouts.size(); ++i) {
    const double end_ms = timeouts[i].get<double>();
    ++a.timeouts;
    double held_ms = 0;
    for (const MachineProbe::Stall& s : stalls) {
      const double woke_ms = static_cast<double>(s.woke_ns) * 1e-6;
      const double from_ms = woke_ms - static_cast<double>(s.late_ns + MachineProbe::kPeriodNs) * 1e-6;
      if (from_ms <= end_ms + 1.0 && woke_ms >= end_ms - cycle_ms - 1.0) held_ms = std::max(held_ms, static_cast<double>(s.late_ns) * 1e-6);
    }
    if (held_ms > 0) ++a.during_machine_stall;
    if (a.timeouts <= 20) {
      char b[96];
      std::snprintf(b, sizeof b, " %.3f s (%s)", (end_ms * 1e6 - static_cast<double>(from_ns)) * 1e-9,
                    held_ms > 0 ? (std::to_string(static_cast<int>(held_ms + 0.5)) + " ms machine stall").c_str() : "machine ran");
      a.listing += b;
    }
  }
  return a;
}

}  // namespace

int main(int argc, char** argv) {
  const Args args = parse(argc, argv);
  // The daemon logs to its log file, not to a journal this process may have been started under
  // (the soak reads the daemon's totals from that file).
  ::unsetenv("JOURNAL_STREAM");
  try {
    // The RSI thread as in production (SCHED_FIFO when permitted); room for every client; a
    // short job history (each job keeps its 24 frames).
    OwnCellOptions options{args.camera_address};
    options.config_patch = {{"robot_link", {{"rsi", {{"realtime", true}}}}},
                            {"plc", {{"max_connections", args.clients + 4}}},
                            {"storage", {{"keep_jobs", 3}}}};
    options.robot_realtime = true;
    OwnCell cell("soak-cell", options);
    const pid_t daemon = cell.daemon_pid();
    const Resources at_start = resources_of(daemon);
    std::vector<std::unique_ptr<MachineProbe>> probes;
    for (int cpu = 0; cpu < static_cast<int>(std::max(1U, std::thread::hardware_concurrency())); ++cpu)
      probes.push_back(std::make_unique<MachineProbe>(cpu));
    for (auto& p : probes) p->start();
    timespec probe_from{};
    clock_gettime(CLOCK_MONOTONIC, &probe_from);
    const std::int64_t window_from_ns = static_cast<std::int64_t>(probe_from.tv_sec) * 1'000'000'000 + probe_from.tv_nsec;
    const json robot_before = cell.robot_statistics();

    std::atomic<bool> stop{false};
    std::vector<Poller> pollers(static_cast<std::size_t>(args.clients));
    std::vector<std::thread> threads;
    for (auto& p : pollers) threads.emplace_back([&p, &cell, &args, &stop] { p.run(cell.plc_port(), args.poll_hz, stop); });

    PlcClient plc(cell.plc_port());
    const auto& session = cell.frames().cell.session;
    const auto t_start = SteadyClock::now();
    const auto deadline = t_start + std::chrono::duration_cast<SteadyClock::duration>(std::chrono::duration<double>(args.seconds));
    int jobs = 0, jobs_failed = 0, captures = 0, captures_refused = 0;
    double worst_point_mm = 0;
    std::string first_failure;
    Resources after_warmup;
    std::vector<double> job_s;
    std::vector<Resources> per_job;  // after each job (idle)
    CaptureRetryTotals retries;      // hidden retries of the camera link, every job
    do {
      const auto tj = SteadyClock::now();
      const std::uint16_t job_number = static_cast<std::uint16_t>(jobs % 60000 + 1);
      StateBlock s = plc.run(PlcCommandCode::new_job, 0, job_number);
      bool failed = s.code() != 0;
      for (std::size_t k = 0; k < session.observations.size() && !failed; ++k) {
        cell.position(k);
        std::this_thread::sleep_for(250ms);  // settled: the stillness window (200 ms) is full
        s = plc.run(PlcCommandCode::capture, static_cast<std::uint16_t>(session.observations[k].point + 1), 0);
        ++captures;
        if (s.code() != 0) {
          ++captures_refused;
          if (first_failure.empty())
            first_failure = "job " + std::to_string(jobs + 1) + " capture " + std::to_string(k) + ": " +
                            to_string(static_cast<ResultCode>(s.code()));
        }
      }
      s = plc.run(PlcCommandCode::solve, 0, 0, 60s);
      if (s.code() != 0) {
        failed = true;
        if (first_failure.empty())
          first_failure = "job " + std::to_string(jobs + 1) + " solve: " + to_string(static_cast<ResultCode>(s.code()));
      } else {
        const FrameError e = frame_error(s.frame(), cell.frames().cell);
        worst_point_mm = std::max(worst_point_mm, e.point_max_mm);
        if (e.point_max_mm > 1.0) {
          failed = true;
          if (first_failure.empty()) first_failure = "job " + std::to_string(jobs + 1) + " frame off by " + std::to_string(e.point_max_mm) + " mm";
        }
      }
      ++jobs;
      if (failed) ++jobs_failed;
      job_s.push_back(std::chrono::duration<double>(SteadyClock::now() - tj).count());
      // Idle means the report of the job is written too (the report thread, after SOLVE).
      const std::filesystem::path job_dir = cellalign::daemon::newest_job_directory(cell.state_directory());
      for (int i = 0; i < 600 && !std::filesystem::exists(job_dir / "report.html"); ++i) std::this_thread::sleep_for(100ms);
      const CaptureRetryTotals r = cellalign::daemon::read_capture_retries(job_dir);
      retries.captures += r.captures;
      retries.retriggers += r.retriggers;
      retries.stream_rebuilds += r.stream_rebuilds;
      retries.resent_packets += r.resent_packets;
      per_job.push_back(resources_of(daemon));
      if (jobs == 1) after_warmup = per_job.back();
    } while (SteadyClock::now() < deadline);
    const Resources at_end = resources_of(daemon);
    stop = true;
    for (auto& t : threads) t.join();
    const json robot_after = cell.robot_statistics();
    for (auto& p : probes) p->stop();
    const double elapsed_s = std::chrono::duration<double>(SteadyClock::now() - t_start).count();
    // The daemon's own view of the same cycles: its totals, logged when it stops (SIGTERM, as
    // systemd stops it). Late answers it counts are its receive thread's (or the machine's);
    // sequence gaps are cycles that never reached it.
    const int stop_status = cell.stop_daemon();
    unsigned long long d_packets = 0, d_late = 0, d_gaps = 0, d_malformed = 0;
    bool daemon_view = false;
    if (!WIFEXITED(stop_status) || WEXITSTATUS(stop_status) != 0)
      std::printf("soak_cell: cellalignd did not stop cleanly on SIGTERM (wait status %d)\n", stop_status);
    {
      std::ifstream in(cell.daemon_log());
      const std::string key = "pose link totals at stop: ";
      for (std::string l; std::getline(in, l);)
        if (const std::size_t at = l.find(key); at != std::string::npos)
          daemon_view = std::sscanf(l.c_str() + at + key.size(),
                                    "%llu datagrams, %llu answered late or not at all, %llu sequence gaps, %llu malformed",
                                    &d_packets, &d_late, &d_gaps, &d_malformed) == 4;
    }

    std::vector<double> all;
    std::uint64_t modbus_errors = 0;
    double heartbeat_gap = 0;
    std::string modbus_first_error;
    for (auto& p : pollers) {
      all.insert(all.end(), p.response_ms.begin(), p.response_ms.end());
      modbus_errors += p.errors;
      heartbeat_gap = std::max(heartbeat_gap, p.max_heartbeat_gap_ms);
      if (modbus_first_error.empty()) modbus_first_error = p.first_error;
    }
    const auto counter = [&](const char* key) {
      return robot_after.value(key, std::int64_t{0}) - robot_before.value(key, std::int64_t{0});
    };
    const std::int64_t rsi_sent = counter("sent");
    const std::int64_t rsi_timeouts = counter("timeouts");
    const std::int64_t rsi_late = counter("late_answers");
    std::vector<MachineProbe::Stall> stalls;
    std::size_t stall_count = 0;
    bool probes_realtime = true;
    for (const auto& p : probes) {
      const std::vector<MachineProbe::Stall> own = p->stalls();
      stalls.insert(stalls.end(), own.begin(), own.end());
      stall_count += p->stall_count();
      probes_realtime = probes_realtime && p->realtime();
    }
    const TimeoutAttribution who = attribute_timeouts(robot_before, robot_after, window_from_ns, stalls, robot_after.value("cycle_ms", 4.0));
    double longest_stall_ms = 0;
    for (const auto& st : stalls) longest_stall_ms = std::max(longest_stall_ms, static_cast<double>(st.late_ns) * 1e-6);
    const double rss_growth_mib = static_cast<double>(at_end.rss_kib - after_warmup.rss_kib) / 1024.0;

    std::printf("soak_cell: %.0f s, %d jobs of %zu captures (%d refused, %d jobs failed), %d state-block clients at %.0f Hz\n\n",
                elapsed_s, jobs, session.observations.size(), captures_refused, jobs_failed, args.clients, args.poll_hz);
    std::printf("| %-42s | %12s |\n|%s|%s|\n", "measure", "value", std::string(44, '-').c_str(), std::string(14, '-').c_str());
    const auto line = [](const char* what, const std::string& v) { std::printf("| %-42s | %12s |\n", what, v.c_str()); };
    // Fixed-point with `digits` decimals.
    const auto num = [](double v, int digits) {
      char b[64];
      std::snprintf(b, sizeof b, "%.*f", digits, v);
      return std::string(b);
    };
    line("jobs (failed)", std::to_string(jobs) + " (" + std::to_string(jobs_failed) + ")");
    line("job time median (s)", num(percentile(job_s, 0.5), 1));
    line("worst locating point vs truth (mm)", num(worst_point_mm, 3));
    line("RSI cycles sent by the controller", std::to_string(rsi_sent));
    line("RSI cycles unanswered in time (timeouts)", std::to_string(rsi_timeouts));
    line("  of which answered late", std::to_string(rsi_late));
    line("  of which during a machine stall (probes)", std::to_string(who.during_machine_stall));
    line("  of which while the machine ran", std::to_string(rsi_timeouts - static_cast<std::int64_t>(who.during_machine_stall)));
    line("controller woke whole cycles late", std::to_string(who.controller_overruns));
    line(probes_realtime ? "machine stalls > 2 ms (probes, FIFO 95)" : "machine stalls > 2 ms (probes NOT RT)",
         std::to_string(stall_count));
    line("machine: longest stall (ms)", num(longest_stall_ms, 1));
    line("daemon: RSI datagrams received (whole run)", daemon_view ? std::to_string(d_packets) : "not logged");
    line("daemon: answered late or not (whole run)", daemon_view ? std::to_string(d_late) : "not logged");
    line("daemon: IPOC gaps, cycles never received", daemon_view ? std::to_string(d_gaps) : "not logged");
    line("camera retriggers / rebuilds / resent pkts", std::to_string(retries.retriggers) + " / " +
                                                          std::to_string(retries.stream_rebuilds) + " / " +
                                                          std::to_string(retries.resent_packets));
    line("Modbus state reads", std::to_string(all.size()));
    line("Modbus errors", std::to_string(modbus_errors));
    line("Modbus response p50 (ms)", num(percentile(all, 0.50), 3));
    line("Modbus response p99 (ms)", num(percentile(all, 0.99), 3));
    line("Modbus response p99.9 (ms)", num(percentile(all, 0.999), 3));
    line("Modbus response max (ms)", num(percentile(all, 1.0), 3));
    line("heartbeat longest unchanged (ms)", num(heartbeat_gap, 1));
    line("RSS start / warm-up / end (MiB)", num(static_cast<double>(at_start.rss_kib) / 1024.0, 1) + " / " +
                                               num(static_cast<double>(after_warmup.rss_kib) / 1024.0, 1) + " / " +
                                               num(static_cast<double>(at_end.rss_kib) / 1024.0, 1));
    line("open fds start / warm-up / end", std::to_string(at_start.fds) + " / " + std::to_string(after_warmup.fds) + " / " +
                                               std::to_string(at_end.fds));
    line("threads start / warm-up / end", std::to_string(at_start.threads) + " / " + std::to_string(after_warmup.threads) +
                                              " / " + std::to_string(at_end.threads));
    if (!who.listing.empty()) std::printf("\ncontroller timeouts (first 20, since the start):%s\n", who.listing.c_str());
    std::printf("\nresident memory after each job (MiB):");
    for (const Resources& r : per_job) std::printf(" %.1f", static_cast<double>(r.rss_kib) / 1024.0);
    std::printf("\n");

    std::vector<std::string> broken;
    if (jobs_failed > 0 || captures_refused > 0) broken.push_back("jobs: " + first_failure);
    if (retries.hidden() > 0)
      broken.push_back("camera link: " + std::to_string(retries.retriggers) + " re-triggers, " + std::to_string(retries.stream_rebuilds) +
                       " stream rebuilds, " + std::to_string(retries.resent_packets) + " resent packets in " +
                       std::to_string(retries.captures) + " captures");
    if (modbus_errors > 0) broken.push_back("Modbus: " + std::to_string(modbus_errors) + " failed reads, first: " + modbus_first_error);
    if (heartbeat_gap > args.max_heartbeat_gap_ms) broken.push_back("heartbeat unchanged for " + num(heartbeat_gap, 0) + " ms");
    // A late answer is also a timeout of its cycle (the controller moved on without it). The
    // bound is on the cycles the machine gave the cell to answer: a cycle in which the probes
    // (above every thread of ours) were held too is not a measurement of the daemon. Without
    // real-time probes nothing is excused.
    const std::int64_t excused = probes_realtime ? static_cast<std::int64_t>(who.during_machine_stall) : 0;
    const std::int64_t unexcused = std::max<std::int64_t>(0, rsi_timeouts - excused);
    if (static_cast<double>(unexcused) > args.max_rsi_unanswered_pct * 0.01 * static_cast<double>(rsi_sent))
      broken.push_back("RSI: " + std::to_string(unexcused) + " of " + std::to_string(rsi_sent) +
                       " cycles unanswered in time while the machine ran (" + std::to_string(rsi_timeouts) + " in all)");
    if (rss_growth_mib > args.max_rss_growth_mib)
      broken.push_back("resident memory grew " + num(rss_growth_mib, 1) + " MiB after warm-up");
    if (at_end.threads != after_warmup.threads)
      broken.push_back("threads " + std::to_string(after_warmup.threads) + " -> " + std::to_string(at_end.threads));
    if (at_end.fds != after_warmup.fds)
      broken.push_back("open descriptors " + std::to_string(after_warmup.fds) + " -> " + std::to_string(at_end.fds));
    if (at_end.rss_kib < 0 || at_end.fds < 0) broken.push_back("cellalignd's /proc entry could not be read");
    std::printf("\nbounds: every job solves within 1 mm; no hidden camera retry; no Modbus error; heartbeat gap <= %.0f ms;\n"
                "RSI cycles unanswered in time while the machine ran (no probe stall in the cycle) <= %.2f %% of those sent;\n"
                "RSS growth after warm-up <= %.0f MiB; descriptors and threads unchanged after warm-up\n",
                args.max_heartbeat_gap_ms, args.max_rsi_unanswered_pct, args.max_rss_growth_mib);
    for (const auto& b : broken) std::printf("FAILED: %s\n", b.c_str());
    std::printf("%s (state directory %s)\n", broken.empty() ? "soak_cell: all bounds held" : "soak_cell: bounds broken",
                cell.state_directory().c_str());
    return broken.empty() ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "soak_cell: %s\n", e.what());
    return 1;
  }
}
