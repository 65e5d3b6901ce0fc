// bench_plc_poll: what the PLC's clients see of the server while the worker writes to disk.
//
// cellalignd runs as its unit runs it (the harness), on loopback with the fake GigE camera and the
// robot simulator. While one PLC runs a job of CAPTUREs (each writes and fsyncs a 3.5 MB frame,
// its pose log, session.json, job.json and machine.json before its acknowledgement):
//   - 16 clients poll the state block (one read of registers 0..40 each, every --period-ms);
//   - one client writes a command whenever the state is BUSY (CAPTURE of a point that does not
//     exist: answered BUSY while the worker runs, UNKNOWN_POINT otherwise; both at once, on the
//     PLC server thread) and times request_id written -> its acknowledgement read back;
//   - a disk load (--disk-load-mb every 200 ms, default 32; 0 = none) dirties the page cache of
//     the state directory's file system and fdatasyncs it, so the worker's fsyncs wait behind
//     other writes, as on a busy industrial PC.
// The clients run at SCHED_FIFO 50 when the machine allows it, as a PLC's cycle is real-time:
// on this 2-core machine their own wake-ups would otherwise be measured with the server.
// Printed: the latency of each kind, over the whole run and only while a CAPTURE was in flight
// (the worker persisting), median, p99, p99.9, max. Bar (exit 1 when missed): p99 <= 5 ms for
// the polls and for the BUSY answers, both while a CAPTURE is in flight and overall; every main
// CAPTURE accepted; at least 100 BUSY answers measured; no command left unanswered for 1 s; at
// most 2 % of the commands overtaken (their answer replaced by the CAPTURE's before it was read,
// so not measured); the disk load ran.
//
//   bench_plc_poll [--captures N (24)] [--period-ms P (10)] [--disk-load-mb M (32)]
//                  [--camera-address 127.0.0.41]
#include <fcntl.h>
#include <pthread.h>
#include <sched.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cstdio>
#include <cstring>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "harness.hpp"

namespace {

using namespace cellalign;
using namespace cellalign::e2e;
using Clock = std::chrono::steady_clock;

double ms_between(Clock::time_point a, Clock::time_point b) { return std::chrono::duration<double, std::milli>(b - a).count(); }

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const double pos = q * static_cast<double>(v.size() - 1);
  const std::size_t i = static_cast<std::size_t>(pos);
  const double f = pos - static_cast<double>(i);
  return i + 1 < v.size() ? v[i] * (1 - f) + v[i + 1] * f : v[i];
}

// Samples of one kind, split by whether a CAPTURE was in flight when the request was sent.
struct Samples {
  std::mutex mutex;
  std::vector<double> all, in_capture;
  void add(double ms, bool capturing) {
    std::lock_guard lock(mutex);
    all.push_back(ms);
    if (capturing) in_capture.push_back(ms);
  }
};

void row(const char* what, const std::vector<double>& v) {
  std::printf("| %-44s | %7zu | %7.2f | %7.2f | %7.2f | %7.2f |\n", what, v.size(), percentile(v, 0.5), percentile(v, 0.99),
              percentile(v, 0.999), v.empty() ? 0.0 : *std::max_element(v.begin(), v.end()));
}

// SCHED_FIFO 50 for the calling client thread; false when refused (then it runs as it is).
bool client_realtime() {
  sched_param p{};
  p.sched_priority = 50;
  return pthread_setschedparam(pthread_self(), SCHED_FIFO, &p) == 0;
}

// Dirties `mb` MB in `dir` and fdatasyncs it, over and over, until `stop`. Returns the rounds.
int disk_load(const std::filesystem::path& dir, int mb, const std::atomic<bool>& stop) {
  const std::filesystem::path file = dir / "bench-disk-load.bin";
  std::vector<char> block(1 << 20, 'x');
  int rounds = 0;
  while (!stop.load()) {
    const auto start = Clock::now();
    const int fd = ::open(file.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0600);
    if (fd < 0) return rounds;
    for (int i = 0; i < mb && !stop.load(); ++i)
      if (::write(fd, block.data(), block.size()) < 0) break;
    ::fdatasync(fd);
    ::close(fd);
    ++rounds;
    // A disk load, not a CPU hog: at most `mb` MB every 200 ms.
    std::this_thread::sleep_until(start + std::chrono::milliseconds(200));
  }
  std::error_code ec;
  std::filesystem::remove(file, ec);
  return rounds;
}

}  // namespace

int main(int argc, char** argv) {
  int captures = 24, period_ms = 10, disk_mb = 32;
  std::string address = "127.0.0.41";
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--captures" && i + 1 < argc) captures = std::max(1, std::atoi(argv[++i]));
    else if (a == "--period-ms" && i + 1 < argc) period_ms = std::max(1, std::atoi(argv[++i]));
    else if (a == "--disk-load-mb" && i + 1 < argc) disk_mb = std::max(0, std::atoi(argv[++i]));
    else if (a == "--camera-address" && i + 1 < argc) address = argv[++i];
    else {
      std::fprintf(stderr, "usage: bench_plc_poll [--captures N] [--period-ms P] [--disk-load-mb M] [--camera-address 127.0.0.x]\n");
      return 2;
    }
  }
  try {
    // 18 connections: the main PLC, 16 pollers, the commanding client (the shipped cap is 8).
    OwnCell cell("bench-plc-poll", {address, {{"plc", {{"max_connections", 20}}}}});
    PlcClient plc(cell.plc_port());
    if (plc.run(PlcCommandCode::new_job, 0, 1).code() != 0) throw std::runtime_error("NEW_JOB refused");

    std::atomic<bool> stop{false}, capturing{false};
    std::atomic<int> client_errors{0}, clients_realtime{0}, unanswered{0};
    Samples polls, busy_answers;
    std::atomic<int> unknown_point{0}, overtaken{0};
    std::vector<std::thread> threads;
    for (int k = 0; k < 16; ++k)
      threads.emplace_back([&] {
        try {
          if (client_realtime()) clients_realtime.fetch_add(1);
          PlcClient poller(cell.plc_port());
          auto next = Clock::now();
          while (!stop.load()) {
            const bool during = capturing.load();
            const auto t0 = Clock::now();
            (void)poller.state();
            polls.add(ms_between(t0, Clock::now()), during);
            next += std::chrono::milliseconds(period_ms);
            std::this_thread::sleep_until(next);
          }
        } catch (const std::exception& e) {
          std::fprintf(stderr, "poller: %s\n", e.what());
          client_errors.fetch_add(1);
        }
      });
    threads.emplace_back([&] {
      // The client that commands while the worker runs. Its request ids start far from the main
      // PLC's, and each command block goes in one write, so the two never mix.
      try {
        if (client_realtime()) clients_realtime.fetch_add(1);
        PlcClient busy(cell.plc_port());
        std::uint16_t id = 30000;
        while (!stop.load()) {
          const StateBlock before = busy.state();
          if (before.state() != static_cast<std::uint16_t>(PlcStateValue::busy)) {
            std::this_thread::sleep_for(2ms);
            continue;
          }
          const bool during = capturing.load();
          ++id;
          const auto t0 = Clock::now();
          busy.write_block(static_cast<std::uint16_t>(PlcCommandCode::capture), id, 999, 0);
          for (;;) {
            const StateBlock s = busy.state();
            if (s.ack() == id) {
              const double ms = ms_between(t0, Clock::now());
              if (s.code() == static_cast<std::uint16_t>(ResultCode::busy)) busy_answers.add(ms, during);
              else unknown_point.fetch_add(1);
              break;
            }
            // The worker finished and acknowledged the CAPTURE over our answer: not measured.
            if (s.ack() != before.ack()) {
              overtaken.fetch_add(1);
              break;
            }
            if (Clock::now() - t0 > 1s) {
              unanswered.fetch_add(1);
              break;
            }
            std::this_thread::sleep_for(std::chrono::microseconds(200));
          }
          std::this_thread::sleep_for(5ms);
        }
      } catch (const std::exception& e) {
        std::fprintf(stderr, "busy client: %s\n", e.what());
        client_errors.fetch_add(1);
      }
    });
    int disk_rounds = 0;
    std::thread disk;
    if (disk_mb > 0) disk = std::thread([&] { disk_rounds = disk_load(cell.state_directory(), disk_mb, stop); });

    const std::size_t n_obs = cell.frames().cell.session.observations.size();
    std::vector<double> capture_ms;
    int refused = 0;
    std::uint16_t id = plc.last_request_id();  // NEW_JOB used the first
    for (int k = 0; k < captures; ++k) {
      const std::size_t obs = static_cast<std::size_t>(k) % n_obs;
      cell.position(obs);
      std::this_thread::sleep_for(250ms);  // settled: the stillness window (200 ms) is full
      const std::uint16_t images = plc.state().images();
      capturing.store(true);
      const auto t0 = Clock::now();
      plc.write_block(static_cast<std::uint16_t>(PlcCommandCode::capture), ++id,
                      static_cast<std::uint16_t>(cell.frames().cell.session.observations[obs].point + 1), 0);
      // The other client moves the acknowledgement too: the capture is over when the state has
      // left BUSY after it started (or its own acknowledgement shows), accepted when the image
      // count grew.
      bool started = false, over = false;
      std::uint16_t code = 0;
      while (!over && Clock::now() - t0 < 30s) {
        const StateBlock s = plc.state();
        const bool busy = s.state() == static_cast<std::uint16_t>(PlcStateValue::busy);
        started = started || busy || s.ack() == id;
        if (s.ack() == id) code = s.code();
        over = started && !busy;
        if (over && s.images() == images + 1) capture_ms.push_back(ms_between(t0, Clock::now()));
        else if (over) {
          ++refused;
          std::fprintf(stderr, "CAPTURE %d not accepted: %s\n", k + 1, to_string(static_cast<ResultCode>(code)));
        }
        if (!over) std::this_thread::sleep_for(1ms);
      }
      capturing.store(false);
      if (!over) {
        ++refused;
        std::fprintf(stderr, "CAPTURE %d: no end within 30 s\n", k + 1);
      }
    }
    stop.store(true);
    for (std::thread& t : threads) t.join();
    if (disk.joinable()) disk.join();

    std::printf("bench_plc_poll: cellalignd over loopback as the unit runs it; %d CAPTUREs (%d not accepted), 16 clients polling\n"
                "the state block every %d ms, one client commanding while BUSY; disk load %d MB + fdatasync every 200 ms (%d rounds)\n"
                "in %s\n\n",
                captures, refused, period_ms, disk_mb, disk_rounds, cell.state_directory().c_str());
    std::printf("| %-44s | %7s | %7s | %7s | %7s | %7s |\n", "latency (ms)", "n", "median", "p99", "p99.9", "max");
    std::printf("|%s|%s|%s|%s|%s|%s|\n", std::string(46, '-').c_str(), std::string(9, '-').c_str(), std::string(9, '-').c_str(),
                std::string(9, '-').c_str(), std::string(9, '-').c_str(), std::string(9, '-').c_str());
    row("state block read, all", polls.all);
    row("state block read, CAPTURE in flight", polls.in_capture);
    row("command -> BUSY acknowledged, all", busy_answers.all);
    row("command -> BUSY acknowledged, CAPTURE in flight", busy_answers.in_capture);
    row("CAPTURE -> done (main PLC)", capture_ms);
    std::printf("\nother answers of the commanding client: %d UNKNOWN_POINT (the worker had just finished), %d overtaken by the "
                "CAPTURE's acknowledgement (not measured), %d unanswered for 1 s; client errors: %d; clients at SCHED_FIFO 50: "
                "%d of 17\n",
                unknown_point.load(), overtaken.load(), unanswered.load(), client_errors.load(), clients_realtime.load());
    const double p_polls = std::max(percentile(polls.all, 0.99), percentile(polls.in_capture, 0.99));
    const double p_busy = std::max(percentile(busy_answers.all, 0.99), percentile(busy_answers.in_capture, 0.99));
    const std::size_t commands = busy_answers.all.size() + static_cast<std::size_t>(unknown_point.load() + overtaken.load());
    const bool enough = busy_answers.in_capture.size() >= 100 && !polls.in_capture.empty() && unanswered.load() == 0 &&
                        static_cast<double>(overtaken.load()) <= 0.02 * static_cast<double>(commands) &&
                        (disk_mb == 0 || disk_rounds > 0);
    std::printf("bar: state block reads p99 %.2f ms <= 5 ms: %s\n", p_polls, p_polls <= 5 ? "met" : "MISSED");
    std::printf("bar: BUSY answers p99 %.2f ms <= 5 ms: %s\n", p_busy, p_busy <= 5 ? "met" : "MISSED");
    std::printf("bar: every CAPTURE accepted, >= 100 BUSY answers while a CAPTURE was in flight, none unanswered, <= 2 %% "
                "overtaken, the disk load ran, no client error: %s\n",
                refused == 0 && enough && client_errors.load() == 0 ? "met" : "MISSED");
    return p_polls <= 5 && p_busy <= 5 && refused == 0 && enough && client_errors.load() == 0 ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench_plc_poll: %s\n", e.what());
    return 1;
  }
}
