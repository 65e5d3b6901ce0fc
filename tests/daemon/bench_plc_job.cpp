// bench_plc_job: what a PLC waits for, end to end over loopback.
//
//   CAPTURE  request_id written -> acknowledgement read back: the daemon's stillness check, the
//            software trigger of the fake GigE camera, a 2048 x 1712 Mono8 frame over loopback,
//            the pose at the frame's time, detection, and persistence (frame PNG, pose log,
//            session.json and machine.json written atomically with fsync) before the ack.
//   SOLVE    request_id written -> result published (the robust solve of the job, result.json
//            and machine.json persisted).
//   CAPTURE -> robot released: register 13 (state-block extension) equals the request_id: the
//            frame and its pose are held, detection and persistence go on.
//   NEW_JOB  right after the last SOLVE: what an outside PLC waits for while the report of that
//            SOLVE is written (off the worker; bar 500 ms).
//   report   the job's report.html (make_alignment_report on the solved job, in this process,
//            three times): crops cut at capture time, so no frame is decoded (bar 1 s each).
// The CAPTURE's stages come from the daemon's own record of each capture (the "timing_ms" of its
// events.jsonl line): stillness wait, trigger to frame, pose wait, detection, frame write, pose
// log wait, persistence. Bars (exit 1 when missed): CAPTURE p95 <= stillness window + 100 ms;
// NEW_JOB after SOLVE <= 500 ms; the report <= 1 s, every crop from capture; no hidden camera retry.
// The robot is positioned before each CAPTURE and has settled (not timed). The PLC polls the
// state block every millisecond.
//
//   bench_plc_job [--captures N (>= 24, default 48)] [--solves M (default 5)]
//                 [--camera-address 127.0.0.40] [--keep]
#include <algorithm>
#include <cstdio>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include <filesystem>
#include <fstream>
#include <map>

#include <nlohmann/json.hpp>

#include "cellalign/daemon/controller.hpp"
#include "cellalign/daemon/report.hpp"
#include "harness.hpp"

namespace {

using namespace cellalign;
using namespace cellalign::e2e;
using Clock = std::chrono::steady_clock;

double percentile(std::vector<double> v, double q) {
  std::sort(v.begin(), v.end());
  const double pos = q * static_cast<double>(v.size() - 1);
  const std::size_t i = static_cast<std::size_t>(pos);
  const double f = pos - static_cast<double>(i);
  return i + 1 < v.size() ? v[i] * (1 - f) + v[i + 1] * f : v[i];
}

// request_id written -> ack == id and not BUSY, polling every millisecond. `released_ms`: when
// register 13 (the frame and pose held, the robot may move) first equalled the id; -1 never.
double timed(PlcClient& plc, PlcCommandCode command, std::uint16_t point, std::uint16_t& code, double* released_ms = nullptr) {
  // Parameters first (untimed), then the request_id (timed from here).
  const std::uint16_t id = static_cast<std::uint16_t>(plc.last_request_id() + 1);
  plc.write_block(static_cast<std::uint16_t>(command), 0, point, 0);
  const auto t0 = Clock::now();
  plc.write_request_id(id);
  plc.set_last_request_id(id);
  if (released_ms != nullptr) *released_ms = -1;
  for (;;) {
    const StateBlock s = plc.state();
    const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
    if (released_ms != nullptr && *released_ms < 0 && s.r[cellalign::plc::state_reg::kExposureDoneRequestId] == id) *released_ms = ms;
    if (s.ack() == id && s.state() != static_cast<std::uint16_t>(PlcStateValue::busy)) {
      code = s.code();
      return ms;
    }
    if (Clock::now() - t0 > 60s) throw std::runtime_error("no acknowledgement within 60 s");
    std::this_thread::sleep_for(1ms);
  }
}

// Each stage's times over the job's accepted captures (events.jsonl, docs/daemon.md).
std::map<std::string, std::vector<double>> capture_stages(const std::filesystem::path& job) {
  std::map<std::string, std::vector<double>> out;
  std::ifstream in(job / "events.jsonl");
  for (std::string line; std::getline(in, line);) {
    const nlohmann::json e = nlohmann::json::parse(line, nullptr, false);
    if (!e.is_object() || e.value("operation", "") != "CAPTURE" || e.value("result_code", -1) != 0) continue;
    const nlohmann::json timing = e.value("timing_ms", nlohmann::json::object());
    for (const auto& [stage, ms] : timing.items()) out[stage].push_back(ms.get<double>());
  }
  return out;
}

void row(const char* what, const std::vector<double>& v) {
  std::printf("| %-34s | %5zu | %8.1f | %8.1f | %8.1f | %8.1f |\n", what, v.size(), percentile(v, 0.5), percentile(v, 0.95),
              *std::min_element(v.begin(), v.end()), *std::max_element(v.begin(), v.end()));
}

}  // namespace

int main(int argc, char** argv) {
  int captures = 48, solves = 5;
  std::string address = "127.0.0.40";
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--captures" && i + 1 < argc) captures = std::max(24, std::atoi(argv[++i]));
    else if (a == "--solves" && i + 1 < argc) solves = std::max(1, std::atoi(argv[++i]));
    else if (a == "--camera-address" && i + 1 < argc) address = argv[++i];
    else {
      std::fprintf(stderr, "usage: bench_plc_job [--captures N>=24] [--solves M] [--camera-address 127.0.0.x]\n");
      return 2;
    }
  }
  try {
    OwnCell cell("bench-plc-job", {address});
    PlcClient plc(cell.plc_port());
    std::uint16_t code = 0;
    plc.run(PlcCommandCode::new_job, 0, 1);
    const std::size_t n_obs = cell.frames().cell.session.observations.size();
    std::vector<double> capture_ms, released_ms, solve_ms;
    int refused = 0;
    for (int k = 0; k < captures; ++k) {
      const std::size_t obs = static_cast<std::size_t>(k) % n_obs;
      cell.position(obs);
      std::this_thread::sleep_for(250ms);  // settled: the stillness window (200 ms) is full
      double released = -1;
      const double ms = timed(plc, PlcCommandCode::capture,
                              static_cast<std::uint16_t>(cell.frames().cell.session.observations[obs].point + 1), code, &released);
      if (code != 0) {
        ++refused;
      } else {
        capture_ms.push_back(ms);
        if (released >= 0) released_ms.push_back(released);
      }
    }
    for (int k = 0; k < solves; ++k) {
      const double ms = timed(plc, PlcCommandCode::solve, 0, code);
      if (code != 0) std::fprintf(stderr, "SOLVE %d: %s\n", k, to_string(static_cast<ResultCode>(code)));
      solve_ms.push_back(ms);
    }
    const auto last_solve_at = std::filesystem::file_time_type::clock::now();
    const std::filesystem::path solved = cellalign::daemon::newest_job_directory(cell.state_directory());
    // NEW_JOB right after the last SOLVE, as an outside PLC sends it.
    const double new_job_ms = timed(plc, PlcCommandCode::new_job, 0, code);
    if (code != 0) std::fprintf(stderr, "NEW_JOB after SOLVE: %s\n", to_string(static_cast<ResultCode>(code)));
    // The daemon's own report of the last SOLVE first (its report thread wrote the crops before
    // it): report.html newer than that SOLVE's acknowledgement and unchanged for 3 s (the
    // reports of the earlier SOLVEs are queued before it, about 0.25 s each), then the report again here, timed,
    // with the daemon's report thread idle.
    const auto report_deadline = Clock::now() + 120s;
    bool daemon_report = false;
    std::filesystem::file_time_type seen{};
    auto seen_since = Clock::now();
    while (!daemon_report && Clock::now() < report_deadline) {
      std::error_code ec;
      const auto t = std::filesystem::last_write_time(solved / "report.html", ec);
      if (!ec && t != seen) {
        seen = t;
        seen_since = Clock::now();
      }
      daemon_report = !ec && seen > last_solve_at && Clock::now() - seen_since >= 3000ms;
      std::this_thread::sleep_for(50ms);
    }
    std::vector<double> report_ms;
    std::size_t crops_at_capture = 0, crops = 0;
    for (int k = 0; k < 3; ++k) {
      const auto t0 = Clock::now();
      const cellalign::daemon::AlignmentReport report = cellalign::daemon::make_alignment_report(solved, {});
      report_ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
      crops_at_capture = report.crops_at_capture;
      crops = report.crops;
    }
    std::printf("bench_plc_job: cellalignd over loopback, fake GigE camera %s (2048 x 1712 Mono8), robot simulator over RSI,\n"
                "state directory %s; %d captures (%d refused), %d solves of them; PLC polls every 1 ms\n\n",
                address.c_str(), cell.state_directory().c_str(), captures, refused, solves);
    std::printf("| %-34s | %5s | %8s | %8s | %8s | %8s |\n", "request -> acknowledgement", "n", "median", "p95", "min", "max");
    std::printf("|%s|%s|%s|%s|%s|%s|\n", std::string(36, '-').c_str(), std::string(7, '-').c_str(),
                std::string(10, '-').c_str(), std::string(10, '-').c_str(), std::string(10, '-').c_str(),
                std::string(10, '-').c_str());
    if (!released_ms.empty()) row("CAPTURE -> robot released (ms)", released_ms);
    if (!capture_ms.empty()) row("CAPTURE (ms)", capture_ms);
    for (const auto& [stage, v] : capture_stages(solved)) row(("  " + stage + " (ms)").c_str(), v);
    row("SOLVE (ms)", solve_ms);
    row("NEW_JOB right after SOLVE (ms)", {new_job_ms});
    row("report of the job (ms)", report_ms);
    const CaptureRetryTotals retries = cellalign::daemon::read_capture_retries(solved);
    std::printf("\ncamera link: %llu re-triggers, %llu stream rebuilds, %llu resent packets in %llu captures\n",
                static_cast<unsigned long long>(retries.retriggers), static_cast<unsigned long long>(retries.stream_rebuilds),
                static_cast<unsigned long long>(retries.resent_packets), static_cast<unsigned long long>(retries.captures));
    std::printf("config: stillness window 200 ms, pose log 50 ms after the frame (waited for), frame timeout 3000 ms\n");
    bool ok = refused == 0;
    const double capture_p95 = capture_ms.empty() ? 1e9 : percentile(capture_ms, 0.95);
    std::printf("bar: CAPTURE p95 %.1f ms <= 300 ms (stillness window + 100): %s\n", capture_p95, capture_p95 <= 300 ? "met" : "MISSED");
    std::printf("bar: NEW_JOB after SOLVE %.1f ms <= 500 ms: %s\n", new_job_ms, new_job_ms <= 500 ? "met" : "MISSED");
    const double report_max = *std::max_element(report_ms.begin(), report_ms.end());
    std::printf("report: runs %.0f, %.0f, %.0f ms; %zu crops, %zu of them cut at capture; the daemon wrote its own: %s\n",
                report_ms[0], report_ms[1], report_ms[2], crops, crops_at_capture, daemon_report ? "yes" : "NO");
    const bool report_ok = daemon_report && report_max <= 1000 && crops_at_capture == static_cast<std::size_t>(captures - refused);
    std::printf("bar: report of %d captures <= 1000 ms in each of 3 runs, every crop cut at capture: %s\n", captures - refused,
                report_ok ? "met" : "MISSED");
    std::printf("bar: no hidden camera retry: %s\n", retries.hidden() == 0 ? "met" : "MISSED");
    std::printf("robot released (register 13) seen before the acknowledgement in %zu of %zu captures\n", released_ms.size(),
                capture_ms.size());
    ok = ok && report_ok && released_ms.size() == capture_ms.size() && capture_p95 <= 300 && new_job_ms <= 500 && retries.hidden() == 0;
    return ok ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench_plc_job: %s\n", e.what());
    return 1;
  }
}
