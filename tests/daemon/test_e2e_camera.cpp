// End to end: camera faults as the PLC sees them, on a cell the test controls (its own fake
// GigE camera, robot simulator and cellalignd run as the unit runs it). Each case checks the
// result code, the state and the camera bit of link_flags, and the CAPTURE's record in the job's
// events.jsonl:
//   the camera killed during a job: CAMERA_UNAVAILABLE (5), FAULT while it is gone, and the
//     captures succeed again once it is back;
//   a camera that answers commands but never sends a frame: CAPTURE_TIMEOUT (6);
//   a camera whose frames change size behind the daemon's back: CAMERA_UNAVAILABLE (5);
//   and the release at exposure (register 13, our extension): set to the CAPTURE's request_id
//   while it is still BUSY, never for a capture refused before its frame.
#include <gtest/gtest.h>

#include <fstream>
#include <functional>
#include <thread>

#include <nlohmann/json.hpp>

#include "cellalign/daemon/controller.hpp"
#include "harness.hpp"

namespace cellalign::e2e {
namespace {

std::uint16_t code(ResultCode c) { return static_cast<std::uint16_t>(c); }
std::uint16_t state(PlcStateValue s) { return static_cast<std::uint16_t>(s); }

// NEW_JOB, and the robot at the first observation with its frame selected; returns its point
// (1-based, as the PLC names it).
std::uint16_t start_job_at_first_observation(OwnCell& cell, PlcClient& plc, std::uint16_t job) {
  if (plc.run(PlcCommandCode::new_job, 0, job).code() != 0) throw std::runtime_error("NEW_JOB refused");
  cell.position(0);
  return static_cast<std::uint16_t>(cell.frames().cell.session.observations[0].point + 1);
}

// The result codes of the job's CAPTURE events, in order.
std::vector<int> capture_codes(const OwnCell& cell) {
  std::vector<int> out;
  std::ifstream in(daemon::newest_job_directory(cell.state_directory()) / "events.jsonl");
  for (std::string line; std::getline(in, line);) {
    const nlohmann::json e = nlohmann::json::parse(line, nullptr, false);
    if (e.is_object() && e.value("operation", "") == "CAPTURE") out.push_back(e.value("result_code", -1));
  }
  return out;
}

// Waits (bounded) until the job's events hold `n` CAPTUREs: they are written by the log thread.
std::vector<int> wait_capture_codes(const OwnCell& cell, std::size_t n) {
  std::vector<int> codes;
  for (int i = 0; i < 100 && (codes = capture_codes(cell)).size() < n; ++i) std::this_thread::sleep_for(50ms);
  return codes;
}

TEST(E2eCamera, KilledDuringAJobIsCameraUnavailableThenRecovers) {
  OwnCell cell("camera-killed", {"127.0.0.30"});
  PlcClient plc(cell.plc_port());
  const std::uint16_t point = start_job_at_first_observation(cell, plc, 30);
  ASSERT_EQ(plc.run(PlcCommandCode::capture, point).code(), code(ResultCode::ok));

  cell.kill_camera();
  StateBlock s = plc.run(PlcCommandCode::capture, point, 0, 60s);
  EXPECT_EQ(s.code(), code(ResultCode::camera_unavailable));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.images(), 1);  // nothing of the job lost, nothing added
  // The link is seen down: the camera bit clears, and idle with a link down reads FAULT.
  s = plc.wait_flags([](std::uint16_t f) { return (f & kLinkCameraOk) == 0; }, 30s);
  EXPECT_EQ(s.link_flags() & kLinkCameraOk, 0);

  cell.start_camera();
  cell.select_frame(0);
  s = plc.wait_flags([](std::uint16_t f) { return (f & kLinkCameraOk) != 0; }, 60s);
  EXPECT_EQ(plc.run(PlcCommandCode::clear_error).code(), code(ResultCode::ok));
  s = plc.run(PlcCommandCode::capture, point, 0, 30s);
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.images(), 2);
  const std::vector<int> codes = wait_capture_codes(cell, 3);
  ASSERT_EQ(codes.size(), 3u);
  EXPECT_EQ(codes[0], static_cast<int>(ResultCode::ok));
  EXPECT_EQ(codes[1], static_cast<int>(ResultCode::camera_unavailable));
  EXPECT_EQ(codes[2], static_cast<int>(ResultCode::ok));
}

TEST(E2eCamera, ACameraThatNeverSendsIsCaptureTimeout) {
  OwnCellOptions o{"127.0.0.31"};
  o.camera_args = {"--drop-ratio", "1"};  // every GVSP packet dropped; GVCP answers as usual
  OwnCell cell("camera-silent", o);
  PlcClient plc(cell.plc_port());
  const std::uint16_t point = start_job_at_first_observation(cell, plc, 31);
  const StateBlock s = plc.run(PlcCommandCode::capture, point, 0, 60s);
  EXPECT_EQ(s.code(), code(ResultCode::capture_timeout));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.images(), 0);
  const std::vector<int> codes = wait_capture_codes(cell, 1);
  ASSERT_EQ(codes.size(), 1u);
  EXPECT_EQ(codes[0], static_cast<int>(ResultCode::capture_timeout));
}

TEST(E2eCamera, FramesOfTheWrongSizeAreCameraUnavailable) {
  OwnCell cell("camera-size", {"127.0.0.32"});
  PlcClient plc(cell.plc_port());
  const std::uint16_t point = start_job_at_first_observation(cell, plc, 32);
  cell.camera_fault("width 1024");  // the leader now says 1024 wide; the daemon expects 2048
  const StateBlock s = plc.run(PlcCommandCode::capture, point, 0, 60s);
  EXPECT_EQ(s.code(), code(ResultCode::camera_unavailable));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.images(), 0);
  const std::vector<int> codes = wait_capture_codes(cell, 1);
  ASSERT_EQ(codes.size(), 1u);
  EXPECT_EQ(codes[0], static_cast<int>(ResultCode::camera_unavailable));
}

TEST(E2eCamera, TheRobotIsReleasedWhenTheFrameIsTakenBeforeTheAcknowledgement) {
  OwnCell cell("camera-release", {"127.0.0.33"});
  PlcClient plc(cell.plc_port());
  const std::uint16_t point = start_job_at_first_observation(cell, plc, 33);
  const std::uint16_t id = plc.send(PlcCommandCode::capture, point);
  bool released_while_busy = false;
  StateBlock s;
  const auto deadline = std::chrono::steady_clock::now() + 30s;
  for (;;) {
    s = plc.state();
    if (s.ack() == id && s.state() != state(PlcStateValue::busy)) break;
    if (s.r[plc::state_reg::kExposureDoneRequestId] == id) released_while_busy = true;
    ASSERT_LT(std::chrono::steady_clock::now(), deadline) << "no acknowledgement";
    std::this_thread::sleep_for(1ms);
  }
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  // Detection and storing (about 100 ms here) follow the release: it is seen while BUSY.
  EXPECT_TRUE(released_while_busy);
  EXPECT_EQ(s.r[plc::state_reg::kExposureDoneRequestId], id);

  // Refused before any frame (the pose stream silent): acknowledged, never released.
  cell.robot_command("silent on");
  plc.wait_flags([](std::uint16_t f) { return (f & kLinkPoseFresh) == 0; }, 5s);
  s = plc.run(PlcCommandCode::capture, point);
  EXPECT_EQ(s.code(), code(ResultCode::pose_stale));
  EXPECT_EQ(s.r[plc::state_reg::kExposureDoneRequestId], id);  // still the earlier capture's
  cell.robot_command("silent off");
}

}  // namespace
}  // namespace cellalign::e2e
