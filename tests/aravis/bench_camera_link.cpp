// bench_camera_link: cellalign-fake-camera -> AravisCamera over loopback, 2048 x 1712 Mono8.
//
//   bench_camera_link [captures=200] [packet_size=0 (auto)] [load_threads=0]
//
// load_threads: that many threads keep the cores busy with full-frame image work meanwhile
// (Gaussian blur and Canny edges of a 2048 x 1712 frame, as detection does), so the receive
// thread must wait for a core now and then. Run it unprivileged to measure the UDP receiver:
//   setpriv --reuid=65534 --regid=65534 --clear-groups --inh-caps=-all --bounding-set=-all
//     build/tests/aravis/bench_camera_link 300 8192 1
// The receiver in use (packet socket or UDP) is printed from the host check.
// Spawns the fake camera (sequential order, 4 distinct frames), opens the driver on 127.0.0.1
// and captures back to back: each capture is software trigger -> complete frame in hand, so the
// frame rate is 1 / (trigger-to-frame latency + copy). Prints frames per second, the
// trigger-to-frame latency (median, p95, max), and counts of incomplete/timeout/other results;
// every frame is compared with the file it should carry. Exit code 1 when a bar is missed
// (>= 10 fps, no incomplete frame, every frame pixel-exact).
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include <atomic>
#include <thread>

#include <opencv2/imgproc.hpp>

#include "camera_harness.hpp"
#include "cellalign/aravis/aravis_camera.hpp"
#include "cellalign/aravis/host_check.hpp"

using namespace std::chrono;
namespace t = cellalign::test;

int main(int argc, char** argv) {
  const int captures = argc > 1 ? std::max(10, std::atoi(argv[1])) : 200;
  const int packet_size = argc > 2 ? std::atoi(argv[2]) : 0;
  const int load_threads = argc > 3 ? std::clamp(std::atoi(argv[3]), 0, 16) : 0;
  constexpr int kWidth = 2048;
  constexpr int kHeight = 1712;
  constexpr int kFrames = 4;

  t::TempDir dir("bench-camera");
  const auto frames = t::write_frames(dir.path(), kFrames, kWidth, kHeight, 8);
  t::ChildProcess fake;
  if (!fake.start({CELLALIGN_FAKE_CAMERA, "--frames", dir.path().string()})) {
    std::fprintf(stderr, "cannot start %s\n", CELLALIGN_FAKE_CAMERA);
    return 2;
  }
  const auto ready = fake.read_line(seconds(20));
  if (!ready || ready->rfind("ready ", 0) != 0) {
    std::fprintf(stderr, "fake camera not ready (127.0.0.1:3956 in use?)\n");
    return 2;
  }

  cellalign::AravisCameraOptions o;
  o.camera = "127.0.0.1";
  o.packet_size = packet_size;
  o.expected_width = kWidth;
  o.expected_height = kHeight;
  o.max_consecutive_timeouts = 1000;
  cellalign::AravisCamera cam(o);
  if (!cam.open()) {
    std::fprintf(stderr, "open failed: %s\n", cam.status().last_error.c_str());
    return 2;
  }

  // Warm-up: the first trigger waits for the fake's first poll of the trigger register.
  for (int i = 0; i < 4; ++i) cam.capture(milliseconds(2000));
  const cellalign::CameraHostReport host = cellalign::check_camera_host(o);

  // The load: full-frame image work on every thread asked for, until the captures are done.
  std::atomic<bool> stop_load{false};
  std::atomic<long> load_rounds{0};
  std::vector<std::thread> load;
  for (int i = 0; i < load_threads; ++i)
    load.emplace_back([&, i] {
      const cv::Mat& src = frames[static_cast<std::size_t>(i % kFrames)];
      cv::Mat blurred, edges;
      while (!stop_load.load(std::memory_order_relaxed)) {
        cv::GaussianBlur(src, blurred, cv::Size(0, 0), 1.5);
        cv::Canny(blurred, edges, 30, 90);
        load_rounds.fetch_add(1, std::memory_order_relaxed);
      }
    });
  const cellalign::CameraStatus before = cam.status();

  std::vector<double> latency_ms;
  int ok = 0, incomplete = 0, timeouts = 0, other = 0, mismatched = 0;
  int expected_file = 4 % kFrames;  // the warm-up consumed files 0..3
  const auto t0 = steady_clock::now();
  for (int i = 0; i < captures; ++i) {
    const auto a = steady_clock::now();
    const auto r = cam.capture(milliseconds(2000));
    const auto b = steady_clock::now();
    switch (r.status) {
      case cellalign::CaptureStatus::ok: {
        ++ok;
        latency_ms.push_back(duration<double, std::milli>(b - a).count());
        const cv::Mat& want = frames[static_cast<std::size_t>(expected_file)];
        if (r.frame.image.pixels.size() != want.total() ||
            std::memcmp(r.frame.image.pixels.data(), want.data, want.total()) != 0)
          ++mismatched;
        break;
      }
      case cellalign::CaptureStatus::incomplete: ++incomplete; break;
      case cellalign::CaptureStatus::timeout: ++timeouts; break;
      default: ++other; break;
    }
    expected_file = (expected_file + 1) % kFrames;  // every trigger advances the fake's file
  }
  const double seconds_total = duration<double>(steady_clock::now() - t0).count();
  stop_load = true;
  for (std::thread& th : load) th.join();
  std::sort(latency_ms.begin(), latency_ms.end());
  auto pct = [&](double p) {
    if (latency_ms.empty()) return 0.0;
    const auto k = static_cast<std::size_t>(p * static_cast<double>(latency_ms.size() - 1) + 0.5);
    return latency_ms[std::min(k, latency_ms.size() - 1)];
  };
  const double fps = static_cast<double>(ok) / seconds_total;
  const auto st = cam.status();

  std::printf("camera link: cellalign-fake-camera -> AravisCamera, 127.0.0.1, %d x %d Mono8 (%.1f MB/frame), "
              "packet size %s\n",
              kWidth, kHeight, kWidth * kHeight / 1e6, packet_size > 0 ? std::to_string(packet_size).c_str() : "auto");
  std::printf("%-34s %12s %10s\n", "metric", "value", "bar");
  std::printf("%-34s %12d %10s\n", "captures", captures, "");
  std::printf("%-34s %12.1f %10s\n", "frames per second (ok frames)", fps, ">= 10");
  std::printf("%-34s %12.2f %10s\n", "trigger -> frame, median [ms]", pct(0.5), "");
  std::printf("%-34s %12.2f %10s\n", "trigger -> frame, p95 [ms]", pct(0.95), "");
  std::printf("%-34s %12.2f %10s\n", "trigger -> frame, max [ms]", latency_ms.empty() ? 0.0 : latency_ms.back(), "");
  std::printf("%-34s %12d %10s\n", "ok", ok, "");
  std::printf("%-34s %12d %10s\n", "incomplete", incomplete, "0");
  std::printf("%-34s %12d %10s\n", "timeout", timeouts, "0");
  std::printf("%-34s %12d %10s\n", "other failures", other, "0");
  std::printf("%-34s %12d %10s\n", "pixel mismatches", mismatched, "0");
  std::printf("%-34s %12llu %10s\n", "re-triggers (hidden retries)", static_cast<unsigned long long>(st.retriggers - before.retriggers), "0");
  std::printf("%-34s %12llu %10s\n", "stream rebuilds (hidden retries)",
              static_cast<unsigned long long>(st.stream_rebuilds - before.stream_rebuilds), "0");
  std::printf("%-34s %12llu %10s\n", "resent packets (hidden retries)",
              static_cast<unsigned long long>(st.resent_packets - before.resent_packets), "0");
  std::printf("%-34s %12d %10s\n", "load threads (full-frame blur + Canny)", load_threads, "");
  std::printf("%-34s %12.1f %10s\n", "load rounds per second", static_cast<double>(load_rounds.load()) / seconds_total, "");
  std::printf("%-34s %12s\n", "link state at end", cellalign::to_string(st.state));
  std::printf("%s\n", host.line().c_str());
  std::printf("camera: %s\n", st.description.c_str());
  cam.close();
  const bool pass = fps >= 10.0 && incomplete == 0 && timeouts == 0 && other == 0 && mismatched == 0 &&
                    st.retriggers == before.retriggers && st.stream_rebuilds == before.stream_rebuilds &&
                    st.resent_packets == before.resent_packets;
  std::printf("%s\n", pass ? "PASS" : "FAIL");
  return pass ? 0 : 1;
}
