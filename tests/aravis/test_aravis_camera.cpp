// AravisCamera against real GigE Vision peers on loopback: our fake camera process (known
// images, pixel-exact), aravis' own arv-fake-gv-camera-0.8 (independent peer), and faults (peer
// killed and restarted, nothing served, dropped packets). All peers listen on 127.0.0.1:3956, so
// these tests hold the ctest RESOURCE_LOCK gige_loopback_3956 and never run in parallel with
// each other (or with any other suite that takes the same lock).
#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <atomic>
#include <thread>

#include <chrono>
#include <cstring>
#include <string>

#include "camera_harness.hpp"
#include "cellalign/aravis/aravis_camera.hpp"

using namespace std::chrono_literals;
using cellalign::AravisCamera;
using cellalign::AravisCameraOptions;
using cellalign::CaptureStatus;
using cellalign::LinkState;
namespace t = cellalign::test;

namespace {

// Starts cellalign-fake-camera and waits for its `ready` line. Returns an empty string when it
// listens, else why not (the caller skips: the port is taken by something outside this test).
// Our own fake camera: a start that fails (a crash, a bad argument, the port held past the
// retries) is a failure of the test, never a skip.
std::string start_fake(t::ChildProcess& child, const std::filesystem::path& frames,
                       std::vector<std::string> extra = {}) {
  std::vector<std::string> argv{CELLALIGN_FAKE_CAMERA, "--frames", frames.string()};
  argv.insert(argv.end(), extra.begin(), extra.end());
  // The port may still be held for a moment by a peer of the previous test; retry briefly.
  for (int attempt = 0; attempt < 20; ++attempt) {
    if (!child.start(argv)) return "cannot start " + std::string(CELLALIGN_FAKE_CAMERA);
    const auto line = child.read_line(10s);
    if (line && line->rfind("ready ", 0) == 0) return {};
    const auto code = child.wait_exit(2s);
    child.stop();
    if (code && *code == 3) {
      std::this_thread::sleep_for(250ms);
      continue;
    }
    return "fake camera did not become ready (exit " + (code ? std::to_string(*code) : "none") + ")";
  }
  return "127.0.0.1:3956 stays in use by another process";
}

AravisCameraOptions loopback_options() {
  AravisCameraOptions o;
  o.camera = "127.0.0.1";
  o.reconnect_backoff_min = 100ms;
  o.reconnect_backoff_max = 1000ms;
  return o;
}

bool same_pixels(const cellalign::GreyImage& got, const cv::Mat& want) {
  const int bpp = want.depth() == CV_16U ? 2 : 1;
  if (got.width != want.cols || got.height != want.rows || got.bytes_per_pixel != bpp) return false;
  for (int y = 0; y < want.rows; ++y)
    if (std::memcmp(got.pixels.data() + static_cast<std::size_t>(y) * static_cast<std::size_t>(want.cols * bpp),
                    want.ptr(y), static_cast<std::size_t>(want.cols * bpp)) != 0)
      return false;
  return true;
}

// Trigger to frame for the tests that check what arrives, not how fast: generous, because under
// a loaded CI machine (ctest -j2 beside a build) the fake camera process may wait for a core.
// The timing itself is measured by bench_camera_link.
constexpr auto kFrameTimeout = std::chrono::milliseconds(6000);

// GEV 1.x block ids are 16-bit and skip 0: 65535 is followed by 1.
bool id_follows(std::uint64_t prev, std::uint64_t next) {
  return next > prev || (prev >= 65000 && next < 1000);
}

std::int64_t monotonic_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

}  // namespace

TEST(AravisCameraOptions, InvalidOptionsThrowNamingTheOption) {
  AravisCameraOptions o;
  o.pixel_format = "RGB8";
  try {
    AravisCamera cam(o);
    FAIL() << "no exception";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("pixel_format"), std::string::npos);
  }
  o = AravisCameraOptions{};
  o.stream_buffers = 1;
  EXPECT_THROW(AravisCamera{o}, std::invalid_argument);
  o = AravisCameraOptions{};
  o.reconnect_backoff_max = 1ms;
  EXPECT_THROW(AravisCamera{o}, std::invalid_argument);
}

TEST(AravisCamera, CaptureBeforeOpenIsNotOpen) {
  AravisCamera cam(loopback_options());
  const auto r = cam.capture(100ms);
  EXPECT_EQ(r.status, CaptureStatus::not_open);
  EXPECT_EQ(cam.status().state, LinkState::closed);
}

TEST(AravisCamera, FakeCameraServesKnownFramesPixelExact) {
  t::TempDir dir("aravis-frames");
  const auto frames = t::write_frames(dir.path(), 3, 640, 480, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;

  AravisCamera cam(loopback_options());
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  EXPECT_EQ(cam.status().state, LinkState::up);
  EXPECT_NE(cam.status().description.find("CELLALIGN01"), std::string::npos) << cam.status().description;

  std::uint64_t prev_id = 0;
  std::int64_t prev_host = 0;
  for (int i = 0; i < 7; ++i) {
    const auto before = monotonic_ns();
    const auto r = cam.capture(kFrameTimeout);
    const auto after = monotonic_ns();
    ASSERT_EQ(r.status, CaptureStatus::ok) << i << ": " << r.reason;
    // Sequential order: trigger k serves file k mod 3.
    EXPECT_TRUE(same_pixels(r.frame.image, frames[static_cast<std::size_t>(i % 3)])) << "frame " << i;
    EXPECT_EQ(r.frame.image.bytes_per_pixel, 1);
    EXPECT_GT(r.frame.camera_timestamp_ns, 0u);
    EXPECT_GE(r.frame.host_time_ns, before);
    EXPECT_LE(r.frame.host_time_ns, after);
    if (i > 0) {
      EXPECT_TRUE(id_follows(prev_id, r.frame.frame_id)) << prev_id << " -> " << r.frame.frame_id;
      EXPECT_GT(r.frame.host_time_ns, prev_host);
    }
    prev_id = r.frame.frame_id;
    prev_host = r.frame.host_time_ns;
  }
  EXPECT_EQ(cam.status().frames_ok, 7u);
  EXPECT_EQ(cam.status().frames_rejected, 0u);
  cam.close();
  EXPECT_EQ(cam.status().state, LinkState::closed);
  EXPECT_EQ(cam.capture(100ms).status, CaptureStatus::not_open);
}

TEST(AravisCamera, SelectsTheCameraBySerialNumberOrUserId) {
  t::TempDir dir("aravis-select");
  const auto frames = t::write_frames(dir.path(), 1, 320, 240, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path(), {"--serial", "CATEST7", "--user-id", "cell-cam"}); !why.empty())
    FAIL() << why;
  for (const char* selector : {"CATEST7", "cell-cam", ""}) {
    auto o = loopback_options();
    o.camera = selector;
    AravisCamera cam(o);
    ASSERT_TRUE(cam.open()) << "selector '" << selector << "': " << cam.status().last_error;
    EXPECT_NE(cam.status().description.find("CATEST7"), std::string::npos) << cam.status().description;
    const auto r = cam.capture(kFrameTimeout);
    ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
    EXPECT_TRUE(same_pixels(r.frame.image, frames[0]));
    cam.close();
  }
  auto o = loopback_options();
  o.camera = "NO-SUCH-CAMERA";
  AravisCamera cam(o);
  EXPECT_FALSE(cam.open());
  EXPECT_NE(cam.status().last_error.find("NO-SUCH-CAMERA"), std::string::npos) << cam.status().last_error;
  EXPECT_EQ(cam.status().state, LinkState::connecting);
}

TEST(AravisCamera, Mono16FramesArrive16BitExact) {
  t::TempDir dir("aravis-frames16");
  const auto frames = t::write_frames(dir.path(), 2, 320, 200, 16);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.pixel_format = "Mono16";
  AravisCamera cam(o);
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  for (int i = 0; i < 4; ++i) {
    const auto r = cam.capture(kFrameTimeout);
    ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
    EXPECT_EQ(r.frame.image.bytes_per_pixel, 2);
    EXPECT_TRUE(same_pixels(r.frame.image, frames[static_cast<std::size_t>(i % 2)])) << "frame " << i;
  }
}

// A recording's depth need not match the configured format: the fake serves an 8-bit file in
// Mono16 as v << 8 and a 16-bit file in Mono8 as its high byte, v >> 8 (fake_camera_main.cpp).
TEST(AravisCamera, FramesOfTheOtherDepthArriveScaledExactly) {
  for (const int depth : {8, 16}) {
    SCOPED_TRACE("recorded depth " + std::to_string(depth));
    t::TempDir dir("aravis-frames-depth");
    const auto frames = t::write_frames(dir.path(), 1, 320, 200, depth);
    cv::Mat want;
    if (depth == 8) {
      frames[0].convertTo(want, CV_16U, 256.0);
    } else {
      want.create(frames[0].rows, frames[0].cols, CV_8U);
      for (int y = 0; y < want.rows; ++y)
        for (int x = 0; x < want.cols; ++x) want.at<std::uint8_t>(y, x) = static_cast<std::uint8_t>(frames[0].at<std::uint16_t>(y, x) >> 8);
    }
    t::ChildProcess fake;
    if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;
    auto o = loopback_options();
    o.pixel_format = depth == 8 ? "Mono16" : "Mono8";
    AravisCamera cam(o);
    ASSERT_TRUE(cam.open()) << cam.status().last_error;
    const auto r = cam.capture(kFrameTimeout);
    ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
    EXPECT_TRUE(same_pixels(r.frame.image, want));
  }
}

TEST(AravisCamera, RequestOrderServesTheFrameAskedForOnStdin) {
  t::TempDir dir("aravis-request");
  const auto frames = t::write_frames(dir.path(), 4, 256, 128, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path(), {"--order", "request"}); !why.empty()) FAIL() << why;

  AravisCamera cam(loopback_options());
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  for (int n : {2, 2, 0, 3, 1}) {
    ASSERT_TRUE(fake.write_line("frame " + std::to_string(n)));
    const auto ack = fake.read_line(2s);
    ASSERT_TRUE(ack.has_value());
    EXPECT_EQ(*ack, "frame " + std::to_string(n));
    const auto r = cam.capture(kFrameTimeout);
    ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
    EXPECT_TRUE(same_pixels(r.frame.image, frames[static_cast<std::size_t>(n)])) << "frame " << n;
  }
  ASSERT_TRUE(fake.write_line("frame 9"));
  const auto err = fake.read_line(2s);
  ASSERT_TRUE(err.has_value());
  EXPECT_EQ(err->rfind("error", 0), 0u) << *err;
  ASSERT_TRUE(fake.write_line("next"));
  EXPECT_EQ(fake.read_line(2s).value_or(""), "frame 2");
  // Standard input closed: the camera keeps serving the selected frame.
  fake.close_stdin();
  const auto r = cam.capture(kFrameTimeout);
  ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
  EXPECT_TRUE(same_pixels(r.frame.image, frames[2]));
}

// A frame lost whole (every packet dropped: as when a camera sends before the client's stream
// can receive, or ignores a trigger while busy): nothing at all answers the trigger, so the
// driver triggers again after retrigger_after, and the frame of the second trigger is taken.
TEST(AravisCamera, AFrameLostWholeIsTriggeredAgain) {
  t::TempDir dir("aravis-retrigger");
  const auto frames = t::write_frames(dir.path(), 3, 256, 128, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path(), {"--order", "request"}); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.retrigger_after = 300ms;
  o.max_retriggers = 2;
  AravisCamera cam(o);
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  EXPECT_EQ(cam.status().description.find("readiness not confirmed"), std::string::npos) << cam.status().description;
  ASSERT_TRUE(fake.write_line("frame 1"));
  ASSERT_EQ(fake.read_line(2s).value_or(""), "frame 1");
  ASSERT_TRUE(fake.write_line("fault lose-next 1"));
  ASSERT_EQ(fake.read_line(2s).value_or(""), "fault lose-next 1");
  const std::int64_t before = monotonic_ns();
  const auto r = cam.capture(kFrameTimeout);
  ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
  EXPECT_TRUE(same_pixels(r.frame.image, frames[1]));
  EXPECT_EQ(cam.status().retriggers, 1u);
  // The frame's time is the second trigger's, 300 ms after the first (not the first's).
  EXPECT_GE(r.frame.host_time_ns - before, 300'000'000);
  EXPECT_LT(r.frame.host_time_ns - before, 300'000'000 + 1'000'000'000);
  EXPECT_EQ(cam.status().timeouts, 0u);

  // A lost frame and no re-trigger allowed: a timeout whose reason says nothing arrived.
  cam.close();
  auto so = loopback_options();
  so.max_retriggers = 0;
  AravisCamera strict(so);
  ASSERT_TRUE(strict.open()) << strict.status().last_error;
  // Three frames to lose, not one: on a loaded machine the aravis fake can send more than one
  // frame for a trigger (a TriggerSoftware write whose ack came late is sent again, and the fake
  // executes both), and every frame it sends in this capture must be lost. Reset after.
  ASSERT_TRUE(fake.write_line("fault lose-next 3"));
  ASSERT_EQ(fake.read_line(2s).value_or(""), "fault lose-next 3");
  const auto lost = strict.capture(1500ms);
  EXPECT_EQ(lost.status, CaptureStatus::timeout);
  EXPECT_NE(lost.reason.find("0 re-triggers; meanwhile the stream received 0 packets"), std::string::npos) << lost.reason;
  EXPECT_EQ(strict.status().retriggers, 0u);
  ASSERT_TRUE(fake.write_line("fault lose-next 0"));
  ASSERT_EQ(fake.read_line(2s).value_or(""), "fault lose-next 0");
  // Nothing is lost any more: the next capture is whole.
  const auto next = strict.capture(kFrameTimeout);
  ASSERT_EQ(next.status, CaptureStatus::ok) << next.reason;
  EXPECT_TRUE(same_pixels(next.frame.image, frames[1]));
}

// Stray loopback traffic while the stream is being built. A packet socket (used as root) takes
// in every packet on every interface until its port filter is attached; the first one it takes
// sets aravis' idea of the last frame id. The stray datagrams here look like a GVSP leader of
// frame 65450, just above the fake's first ids (65401...), so a stream that took one in
// discards the fake's frames as late (without the checks, every capture here times out with
// "received 2506 packets, completed 0 frames, failed 0"). In a burst of one per millisecond
// about half the stream builds take one in (the window is short, longer on a loaded machine),
// and a connection whose every build took one is left to the capture's wedge watch. Every
// capture must deliver the frame. Rounds go on until rebuilds were seen a few times (at most 20).
TEST(AravisCamera, StrayLoopbackTrafficWhileTheStreamIsBuiltDoesNotWedgeIt) {
  t::TempDir dir("aravis-stray");
  const auto frames = t::write_frames(dir.path(), 1, 2048, 1712, 8);  // the simulated cell's size
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;

  const int sender = socket(AF_INET, SOCK_DGRAM, 0);
  ASSERT_GE(sender, 0);
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(9);  // discard port: nothing listens, the packet socket sees it anyway
  to.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::atomic<bool> stop{false};
  std::thread noise([&] {
    // status 0, block id 65450 (0xffaa), format 1 (leader), packet id 0.
    const unsigned char leader[8] = {0x00, 0x00, 0xff, 0xaa, 0x01, 0x00, 0x00, 0x00};
    // Bursts: 600 ms of one stray per millisecond, then 600 ms of quiet, so that a connection
    // built in a burst has its wedge found by the capture and rebuilt in a quiet spell.
    for (int ms = 0; !stop.load(); ++ms) {
      if (ms % 1200 < 600) sendto(sender, leader, sizeof leader, 0, reinterpret_cast<const sockaddr*>(&to), sizeof to);
      std::this_thread::sleep_for(1ms);
    }
  });
  std::uint64_t rebuilt = 0;
  for (int round = 0; round < 20 && (round < 5 || rebuilt < 3); ++round) {
    auto o = loopback_options();
    o.max_retriggers = 0;
    AravisCamera cam(o);
    ASSERT_TRUE(cam.open()) << cam.status().last_error;
    if (cam.status().description.find("stream rebuilt") != std::string::npos) ++rebuilt;
    const auto r = cam.capture(kFrameTimeout);
    EXPECT_EQ(r.status, CaptureStatus::ok) << "round " << round << ": " << r.reason;
    if (r.status == CaptureStatus::ok) {
      EXPECT_TRUE(same_pixels(r.frame.image, frames[0]));
    }
    rebuilt += cam.status().stream_rebuilds;
    std::printf("round %d: %s; rebuilt in capture %llu\n", round, cam.status().description.c_str(), static_cast<unsigned long long>(cam.status().stream_rebuilds));
    cam.close();
  }
  stop.store(true);
  noise.join();
  close(sender);
  // As root the packet socket is in use and the noise usually reaches it (about half the builds
  // here); without the privilege aravis uses a plain socket that never sees it. Whether a stray
  // lands in the short window is the kernel's timing (in one ASan run none did in 20 rounds):
  // then the captures above still had to succeed, but the rebuild paths were not exercised, and
  // the test says so by skipping rather than passing.
  if (rebuilt == 0)
    GTEST_SKIP() << "no stray packet reached a stream build (" << (geteuid() == 0 ? "root" : "not root")
                 << "): the rebuild paths were not exercised";
}

TEST(AravisCamera, RegionCutsFromTheServedImage) {
  t::TempDir dir("aravis-region");
  const auto frames = t::write_frames(dir.path(), 1, 640, 480, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.region = cellalign::AravisRegion{16, 8, 320, 240};
  o.expected_width = 320;
  o.expected_height = 240;
  AravisCamera cam(o);
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  const auto r = cam.capture(kFrameTimeout);
  ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
  EXPECT_TRUE(same_pixels(r.frame.image, frames[0](cv::Rect(16, 8, 320, 240)).clone()));
}

TEST(AravisCamera, ExpectedSizeMismatchRefusesToOpen) {
  t::TempDir dir("aravis-size");
  t::write_frames(dir.path(), 1, 320, 240, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.expected_width = 2048;
  o.expected_height = 1712;
  AravisCamera cam(o);
  EXPECT_FALSE(cam.open());
  EXPECT_NE(cam.status().last_error.find("expected 2048 x 1712"), std::string::npos) << cam.status().last_error;
  EXPECT_EQ(cam.capture(200ms).status, CaptureStatus::link_lost);
}

TEST(AravisCamera, NothingServedIsATimeoutWithinTheDeadline) {
  t::TempDir dir("aravis-timeout");
  t::write_frames(dir.path(), 1, 320, 240, 8);
  t::ChildProcess fake;
  // Every GVSP packet dropped: triggers are accepted, no frame ever arrives.
  if (const auto why = start_fake(fake, dir.path(), {"--drop-ratio", "1"}); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.max_consecutive_timeouts = 100;  // this test is about the timeout, not the reconnect
  AravisCamera cam(o);
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  for (int i = 0; i < 2; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    const auto r = cam.capture(300ms);
    const auto dt = std::chrono::steady_clock::now() - t0;
    EXPECT_EQ(r.status, CaptureStatus::timeout) << r.reason;
    EXPECT_GE(dt, 300ms);
    EXPECT_LT(dt, 800ms);
  }
  EXPECT_EQ(cam.status().timeouts, 2u);
  EXPECT_EQ(cam.status().state, LinkState::up);
}

TEST(AravisCamera, DroppedPacketsAreRejectedAsIncomplete) {
  t::TempDir dir("aravis-drop");
  const auto frames = t::write_frames(dir.path(), 1, 640, 480, 8);
  t::ChildProcess fake;
  // 3 % of the ~220 packets of each frame lost: practically every frame misses some.
  if (const auto why = start_fake(fake, dir.path(), {"--drop-ratio", "0.03"}); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.max_consecutive_timeouts = 100;
  o.packet_size = 1500;
  AravisCamera cam(o);
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  int incomplete = 0;
  for (int i = 0; i < 5; ++i) {
    const auto r = cam.capture(3000ms);
    if (r.status == CaptureStatus::incomplete) {
      ++incomplete;
      EXPECT_FALSE(r.reason.empty());
    } else if (r.status == CaptureStatus::ok) {
      EXPECT_TRUE(same_pixels(r.frame.image, frames[0]));  // a complete frame must be right
    } else {
      // A lost leader or trailer can also end as a timeout; never anything else.
      EXPECT_EQ(r.status, CaptureStatus::timeout) << r.reason;
    }
  }
  EXPECT_GE(incomplete, 1);
  EXPECT_EQ(cam.status().frames_rejected, static_cast<std::uint64_t>(incomplete));
}

TEST(AravisCamera, FramesThatDisagreeWithTheConfigurationAreWrongFormat) {
  t::TempDir dir("aravis-format");
  const auto frames = t::write_frames(dir.path(), 1, 320, 240, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;

  AravisCamera cam(loopback_options());
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  ASSERT_EQ(cam.capture(kFrameTimeout).status, CaptureStatus::ok);

  auto inject = [&](const std::string& fault) {
    ASSERT_TRUE(fake.write_line("fault " + fault));
    const auto ack = fake.read_line(2s);
    ASSERT_TRUE(ack.has_value());
    ASSERT_EQ(ack->rfind("fault", 0), 0u) << *ack;
  };
  inject("width 300");  // the leader now says 300 wide
  auto r = cam.capture(kFrameTimeout);
  EXPECT_EQ(r.status, CaptureStatus::wrong_format) << r.reason;
  EXPECT_NE(r.reason.find("300 x 240"), std::string::npos) << r.reason;
  inject("width 320");
  inject("pixel-format 0x01080009");  // BayerRG8: same size, other format
  r = cam.capture(kFrameTimeout);
  EXPECT_EQ(r.status, CaptureStatus::wrong_format) << r.reason;
  EXPECT_NE(r.reason.find("pixel format"), std::string::npos) << r.reason;
  inject("pixel-format 0x01080001");  // Mono8 again
  r = cam.capture(kFrameTimeout);
  ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
  EXPECT_TRUE(same_pixels(r.frame.image, frames[0]));
  EXPECT_EQ(cam.status().frames_rejected, 2u);
  EXPECT_EQ(cam.status().state, LinkState::up);
}

TEST(AravisCamera, RepeatedStreamTimeoutsRebuildTheLink) {
  t::TempDir dir("aravis-stall");
  t::write_frames(dir.path(), 1, 320, 240, 8);
  t::ChildProcess fake;
  if (const auto why = start_fake(fake, dir.path(), {"--drop-ratio", "1"}); !why.empty()) FAIL() << why;

  auto o = loopback_options();
  o.max_consecutive_timeouts = 2;
  AravisCamera cam(o);
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  EXPECT_EQ(cam.capture(200ms).status, CaptureStatus::timeout);
  EXPECT_EQ(cam.capture(200ms).status, CaptureStatus::timeout);
  // Two in a row: the link is declared lost and rebuilt by the supervisor.
  ASSERT_TRUE(t::wait_until([&] { return cam.status().reconnects >= 1 && cam.status().state == LinkState::up; }, 20s))
      << to_string(cam.status().state) << ": " << cam.status().last_error;
  EXPECT_EQ(cam.status().timeouts, 2u);
}

TEST(AravisCamera, CameraKilledAndRestartedIsLostThenRecovers) {
  t::TempDir dir("aravis-kill");
  const auto frames = t::write_frames(dir.path(), 2, 640, 480, 8);
  auto fake = std::make_unique<t::ChildProcess>();
  if (const auto why = start_fake(*fake, dir.path()); !why.empty()) FAIL() << why;

  AravisCamera cam(loopback_options());
  ASSERT_TRUE(cam.open()) << cam.status().last_error;
  ASSERT_EQ(cam.capture(kFrameTimeout).status, CaptureStatus::ok);

  fake->kill_hard();
  // Captures fail (timeouts, then link_lost) and the state goes to lost; nothing throws.
  bool saw_lost = false;
  const auto t0 = std::chrono::steady_clock::now();
  while (std::chrono::steady_clock::now() - t0 < 20s) {
    const auto r = cam.capture(500ms);
    EXPECT_NE(r.status, CaptureStatus::ok);
    if (r.status == CaptureStatus::link_lost && cam.status().state == LinkState::lost) {
      saw_lost = true;
      break;
    }
  }
  ASSERT_TRUE(saw_lost) << cam.status().last_error;

  fake = std::make_unique<t::ChildProcess>();
  if (const auto why = start_fake(*fake, dir.path()); !why.empty()) FAIL() << why;
  ASSERT_TRUE(t::wait_until([&] { return cam.status().state == LinkState::up; }, 30s))
      << to_string(cam.status().state) << ": " << cam.status().last_error;
  EXPECT_GE(cam.status().reconnects, 1u);
  // The restarted camera starts its sequence again at file 0.
  const auto r = cam.capture(kFrameTimeout);
  ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
  EXPECT_TRUE(same_pixels(r.frame.image, frames[0]));
}

TEST(AravisCamera, AbsentCameraComesUpWhenItAppears) {
  t::TempDir dir("aravis-late");
  const auto frames = t::write_frames(dir.path(), 1, 320, 240, 8);
  t::ChildProcess fake;  // declared first: the camera is closed while its peer still runs
  AravisCamera cam(loopback_options());
  EXPECT_FALSE(cam.open());
  EXPECT_FALSE(cam.status().last_error.empty());
  EXPECT_EQ(cam.capture(200ms).status, CaptureStatus::link_lost);

  if (const auto why = start_fake(fake, dir.path()); !why.empty()) FAIL() << why;
  ASSERT_TRUE(t::wait_until([&] { return cam.status().state == LinkState::up; }, 30s)) << cam.status().last_error;
  const auto r = cam.capture(kFrameTimeout);
  ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
  EXPECT_TRUE(same_pixels(r.frame.image, frames[0]));
}

TEST(AravisCamera, AravisOwnFakeCameraAsIndependentPeer) {
  const char* tool = "/usr/bin/arv-fake-gv-camera-0.8";
  if (access(tool, X_OK) != 0) GTEST_SKIP() << tool << " not installed (aravis-tools)";
  t::ChildProcess peer;
  ASSERT_TRUE(peer.start({tool, "-i", "127.0.0.1", "-s", "GV01"}));
  if (peer.wait_exit(500ms)) GTEST_SKIP() << tool << " exited at once (127.0.0.1:3956 in use?)";

  auto o = loopback_options();
  o.exposure_us = 10000.0;  // the peer's ramp is scaled by 1 + gain + log10(exposure / 10 ms)
  o.gain_db = 0.0;
  AravisCamera cam(o);
  cam.open();
  ASSERT_TRUE(t::wait_until([&] { return cam.status().state == LinkState::up; }, 15s)) << cam.status().last_error;
  EXPECT_NE(cam.status().description.find("GV01"), std::string::npos) << cam.status().description;
  std::uint64_t prev = 0;
  for (int i = 0; i < 3; ++i) {
    const auto r = cam.capture(kFrameTimeout);
    ASSERT_EQ(r.status, CaptureStatus::ok) << r.reason;
    const auto& img = r.frame.image;
    ASSERT_GT(img.width, 0);
    ASSERT_GT(img.height, 0);
    // aravis' diagonal ramp: (x + y + frame id) mod 255 at unit scale.
    int wrong = 0;
    for (int y = 0; y < img.height; y += 7)
      for (int x = 0; x < img.width; x += 5) {
        const auto want = static_cast<std::uint8_t>((static_cast<std::uint64_t>(x + y) + r.frame.frame_id) % 255);
        if (img.pixels[static_cast<std::size_t>(y) * static_cast<std::size_t>(img.width) + static_cast<std::size_t>(x)] != want)
          ++wrong;
      }
    EXPECT_EQ(wrong, 0) << "frame id " << r.frame.frame_id;
    EXPECT_GT(r.frame.camera_timestamp_ns, 0u);
    if (i > 0) {
      EXPECT_TRUE(id_follows(prev, r.frame.frame_id)) << prev << " -> " << r.frame.frame_id;
    }
    prev = r.frame.frame_id;
  }
}
