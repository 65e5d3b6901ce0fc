// RSI answer latency (datagram received, kernel timestamp, to reply sent) at 250 Hz against the
// robot simulator over loopback, while another thread runs full-frame target detection
// (detect_target on a rendered 2448 x 2050 frame) in a loop. Once with SCHED_FIFO + mlockall on
// the receive thread, once without. The simulator runs SCHED_FIFO 70 in both (a controller is a
// hard real-time system; its own lateness would otherwise show as timeouts).
//
// Bar (exit 1 when missed): SCHED_FIFO p99.9 < 1 ms, the real-time request granted. Printed
// beside it: the machine's steal time over each run (/proc/stat), the share of the run the
// hypervisor gave the guest's CPUs to others; a steal of a few ms lands in the tail whatever the
// receive thread's priority.
//
// usage: bench_rsi_latency [SECONDS=60] [--mode both|fifo|normal] [--load-threads N=1]
#include "cellalign/detection.hpp"
#include "cellalign/kuka_rsi/rsi_pose_source.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <nlohmann/json.hpp>

#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <thread>
#include <vector>

#include "sim_process.hpp"

using namespace cellalign;
using namespace cellalign::kuka_rsi;

namespace {

// The machine's CPU time so far (all CPUs, clock ticks): total and stolen by the hypervisor.
struct CpuTicks {
  unsigned long long total = 0, steal = 0;
};
CpuTicks cpu_ticks() {
  CpuTicks t;
  std::FILE* f = std::fopen("/proc/stat", "r");
  if (f == nullptr) return t;
  unsigned long long v[8] = {};
  if (std::fscanf(f, "cpu %llu %llu %llu %llu %llu %llu %llu %llu", &v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6], &v[7]) == 8) {
    for (unsigned long long x : v) t.total += x;
    t.steal = v[7];
  }
  std::fclose(f);
  return t;
}

// Replies of 1 ms or more (the coarse bins and the overflow).
std::uint64_t replies_from_1ms(const RsiLatencyHistogram& h) {
  std::uint64_t n = 0;
  for (std::size_t b = RsiLatencyHistogram::kFineBins; b < RsiLatencyHistogram::kBins; ++b) n += h.counts[b];
  return n;
}

struct Row {
  std::string mode;
  double steal_pct = 0;
  std::string realtime;
  RsiStatistics stats;
  nlohmann::json sim;
  std::uint64_t detections = 0;
  double detect_ms = 0;
};

Row run(bool fifo, double seconds, int load_threads, const RenderedFrame& frame, const DetectionOptions& det) {
  Row row;
  row.mode = fifo ? "SCHED_FIFO 80" : "SCHED_OTHER";
  PoseStore store;
  RsiOptions o;
  o.bind_address = "127.0.0.1";
  o.port = 0;
  o.mode = RsiMode::answer;
  o.realtime = fifo;
  o.realtime_priority = 80;
  RsiPoseSource rsi(o, store);
  if (!rsi.open() || !rsi.start()) {
    std::fprintf(stderr, "bench_rsi_latency: %s\n", rsi.status().last_error.c_str());
    std::exit(1);
  }
  row.realtime = fifo ? (rsi.status().realtime ? "granted" : "refused: " + rsi.realtime_problem()) : "not asked";

  std::atomic<bool> stop{false};
  std::atomic<std::uint64_t> detections{0};
  std::atomic<std::int64_t> detect_ns{0};
  std::vector<std::thread> load;
  for (int i = 0; i < load_threads; ++i) {
    load.emplace_back([&] {
      while (!stop.load()) {
        const std::int64_t t0 = testing::now_ns();
        const DetectionReport r = detect_target(frame.image.view(), det);
        detect_ns += testing::now_ns() - t0;
        if (r.ok()) ++detections;
      }
    });
  }
  char duration[32];
  std::snprintf(duration, sizeof duration, "%.3f", seconds);
  const CpuTicks before = cpu_ticks();
  testing::SimProcess sim({"--target", "127.0.0.1:" + std::to_string(rsi.bound_port()), "--expect-answers",
                           "--duration-s", duration, "--realtime"});
  if (!sim.wait_for("ready", 5000)) {
    std::fprintf(stderr, "bench_rsi_latency: the simulator did not start (%s)\n", CELLALIGN_ROBOT_SIM);
    std::exit(1);
  }
  std::optional<std::string> last;
  while (auto line = sim.read_line(static_cast<int>(seconds * 1000) + 10000)) last = line;
  const CpuTicks after = cpu_ticks();
  if (after.total > before.total)
    row.steal_pct = 100.0 * static_cast<double>(after.steal - before.steal) / static_cast<double>(after.total - before.total);
  stop = true;
  for (auto& t : load) t.join();
  rsi.stop();
  row.stats = rsi.statistics();
  try {
    if (last) row.sim = nlohmann::json::parse(*last);
  } catch (...) {
  }
  row.detections = detections.load();
  row.detect_ms = row.detections ? static_cast<double>(detect_ns.load()) * 1e-6 / static_cast<double>(row.detections) : 0;
  return row;
}

}  // namespace

int main(int argc, char** argv) {
  double seconds = 60;
  std::string mode = "both";
  int load_threads = 1;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--mode" && i + 1 < argc) mode = argv[++i];
    else if (a == "--load-threads" && i + 1 < argc) load_threads = std::atoi(argv[++i]);
    else seconds = std::atof(a.c_str());
  }
  if (!(seconds > 0) || load_threads < 0 || (mode != "both" && mode != "fifo" && mode != "normal")) {
    std::fprintf(stderr, "usage: bench_rsi_latency [SECONDS=60] [--mode both|fifo|normal] [--load-threads N=1]\n");
    return 2;
  }
  const RenderScene scene = paper_ring_scene(220, 10, 30, Eigen::Vector2d(1224, 1025), 7);
  const RenderedFrame frame = render_frame(scene);
  DetectionOptions det;
  det.camera = scene.camera;
  det.target = scene.target;

  std::vector<Row> rows;
  if (mode != "normal") rows.push_back(run(true, seconds, load_threads, frame, det));
  if (mode != "fifo") rows.push_back(run(false, seconds, load_threads, frame, det));

  std::printf("RSI answer latency, received (kernel stamp) -> reply sent, 250 Hz, %.0f s per mode, %d detection "
              "thread(s) on a %dx%d frame\n",
              seconds, load_threads, frame.image.width, frame.image.height);
  std::printf("%-14s %8s %8s %8s %9s %8s %8s %10s %10s %12s %11s %9s %7s  %s\n", "mode", "replies", "p50_us", "p99_us",
              "p99.9_us", "max_us", ">1ms", "late>4ms", "unanswered", "sim_timeouts", "detections", "det_ms", "steal%",
              "realtime");
  for (const Row& r : rows) {
    const RsiLatencyHistogram& h = r.stats.reply_latency;
    const auto us = [](std::int64_t ns) { return static_cast<double>(ns) * 1e-3; };
    std::printf("%-14s %8llu %8.0f %8.0f %9.0f %8.0f %8llu %10llu %10llu %12s %11llu %9.2f %7.2f  %s\n", r.mode.c_str(),
                static_cast<unsigned long long>(r.stats.answers), us(h.quantile_ns(0.5)), us(h.quantile_ns(0.99)),
                us(h.quantile_ns(0.999)), us(h.max_ns), static_cast<unsigned long long>(replies_from_1ms(h)),
                static_cast<unsigned long long>(r.stats.late_answers), static_cast<unsigned long long>(r.stats.unanswered),
                r.sim.contains("timeouts") ? r.sim["timeouts"].dump().c_str() : "?",
                static_cast<unsigned long long>(r.detections), r.detect_ms, r.steal_pct, r.realtime.c_str());
  }
  std::printf("(percentiles are bin upper edges: 2 us bins below 1 ms; sim_timeouts: cycles the simulated controller "
              "saw no answer before its next cycle)\n");
  for (const Row& r : rows) std::printf("simulator %s: %s\n", r.mode.c_str(), r.sim.dump().c_str());
  bool ok = true;
  for (const Row& r : rows) {
    if (r.mode.rfind("SCHED_FIFO", 0) != 0) continue;
    const double p999_us = static_cast<double>(r.stats.reply_latency.quantile_ns(0.999)) * 1e-3;
    // The quantile is its 2 us bin's upper edge: 1000 means below 1 ms. Replies: at least 90 % of
    // the cycles, so an empty run cannot pass.
    const bool replied = static_cast<double>(r.stats.answers) >= 0.9 * 250.0 * seconds;
    const bool met = p999_us <= 1000 && r.realtime == "granted" && replied;
    std::printf("bar: SCHED_FIFO p99.9 %.0f us < 1 ms (bin upper edge <= 1000), real-time %s, %llu replies of %.0f cycles: %s\n",
                p999_us, r.realtime.c_str(), static_cast<unsigned long long>(r.stats.answers), 250.0 * seconds,
                met ? "met" : "MISSED");
    ok = ok && met;
  }
  return ok ? 0 : 1;
}
