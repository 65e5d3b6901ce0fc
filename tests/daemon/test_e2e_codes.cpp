// End to end: the result codes of the contract as a PLC sees them, with the state and
// link_flags registers, on a cell the test controls (its own fake camera, robot simulator and
// cellalignd): unknown point, no job, not enough data, bad command, missing target, moving
// robot, stale pose, a command while BUSY; CLEAR_ERROR returns to IDLE.
#include <gtest/gtest.h>

#include <functional>
#include <thread>

#include "harness.hpp"

namespace cellalign::e2e {
namespace {

constexpr std::uint16_t kAllLinks = kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh | kLinkRobotStill;

std::uint16_t code(ResultCode c) { return static_cast<std::uint16_t>(c); }
std::uint16_t state(PlcStateValue s) { return static_cast<std::uint16_t>(s); }

// Polls until the link flags satisfy `pred`. Throws on timeout.
void expect_clear_error_to_idle(PlcClient& plc) {
  const StateBlock s = plc.run(PlcCommandCode::clear_error);
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.state(), state(PlcStateValue::idle));
}

TEST(E2eCodes, CommandsDecidedAtOnce) {
  OwnCell cell("codes-immediate", {"127.0.0.23"});
  PlcClient plc(cell.plc_port());
  // The stillness window (200 ms) fills after the robot simulator's first samples.
  StateBlock s = plc.wait_flags([](std::uint16_t f) { return (f & kAllLinks) == kAllLinks; }, 5s);
  EXPECT_EQ(s.state(), state(PlcStateValue::idle));

  s = plc.run(PlcCommandCode::capture, 1);
  EXPECT_EQ(s.code(), code(ResultCode::no_job));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.link_flags() & kAllLinks, kAllLinks);
  expect_clear_error_to_idle(plc);

  s = plc.run(PlcCommandCode::solve);
  EXPECT_EQ(s.code(), code(ResultCode::no_job));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  expect_clear_error_to_idle(plc);

  s = plc.wait_ack(plc.send_raw(9, 0, 0), 5s);
  EXPECT_EQ(s.code(), code(ResultCode::bad_command));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  s = plc.wait_ack(plc.send_raw(0, 0, 0), 5s);  // "none" with a new request_id: not a command either
  EXPECT_EQ(s.code(), code(ResultCode::bad_command));
  expect_clear_error_to_idle(plc);

  s = plc.run(PlcCommandCode::new_job, 0, 5);
  ASSERT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.job_number(), 5);
  EXPECT_EQ(s.images(), 0);
  EXPECT_EQ(s.state(), state(PlcStateValue::idle));

  for (const std::uint16_t bad_point : {std::uint16_t{7}, std::uint16_t{0}, std::uint16_t{65535}}) {
    s = plc.run(PlcCommandCode::capture, bad_point);
    EXPECT_EQ(s.code(), code(ResultCode::unknown_point)) << "point " << bad_point;
    EXPECT_EQ(s.state(), state(PlcStateValue::error));
    EXPECT_EQ(s.images(), 0);
    EXPECT_EQ(s.job_number(), 5);
  }
  expect_clear_error_to_idle(plc);

  // Three captures of three points: below the four observations a solve needs.
  for (std::size_t p = 0; p < 3; ++p) {
    cell.position(cell.observations_of_point(p).front());
    s = plc.run(PlcCommandCode::capture, static_cast<std::uint16_t>(p + 1));
    ASSERT_EQ(s.code(), code(ResultCode::ok)) << "point " << p + 1;
  }
  EXPECT_EQ(s.images(), 3);
  EXPECT_EQ(s.points(), 3);
  s = plc.run(PlcCommandCode::solve);
  EXPECT_EQ(s.code(), code(ResultCode::not_enough_data));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.sequence(), 0);
  EXPECT_EQ(s.images(), 3);
  expect_clear_error_to_idle(plc);
}

TEST(E2eCodes, FrameWithoutTargetGivesTargetNotFound) {
  OwnCell cell("codes-no-target", {"127.0.0.24"});
  PlcClient plc(cell.plc_port());
  ASSERT_EQ(plc.run(PlcCommandCode::new_job, 0, 6).code(), 0);
  cell.position(0);
  cell.select_frame(cell.frames().no_target_frame);
  StateBlock s = plc.run(PlcCommandCode::capture, 1);
  EXPECT_EQ(s.code(), code(ResultCode::target_not_found));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.images(), 0);
  EXPECT_EQ(s.points(), 0);
  EXPECT_EQ(s.link_flags() & kAllLinks, kAllLinks);
  // Nothing lost: the refused frame is in the job directory.
  std::size_t frames = 0;
  for (const auto& job : std::filesystem::directory_iterator(cell.state_directory() / "jobs"))
    if (std::filesystem::exists(job.path() / "frames"))
      for ([[maybe_unused]] const auto& f : std::filesystem::directory_iterator(job.path() / "frames")) ++frames;
  EXPECT_EQ(frames, 1u);
  expect_clear_error_to_idle(plc);
  cell.select_frame(0);
  s = plc.run(PlcCommandCode::capture, 1);
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.images(), 1);
  EXPECT_EQ(s.points(), 1);
}

TEST(E2eCodes, JitteringRobotGivesRobotMoving) {
  OwnCell cell("codes-moving", {"127.0.0.25"});
  PlcClient plc(cell.plc_port());
  ASSERT_EQ(plc.run(PlcCommandCode::new_job, 0, 7).code(), 0);
  cell.position(0);
  cell.robot_command("jitter 0.5 0.05");
  StateBlock s = plc.wait_flags([](std::uint16_t f) { return (f & kLinkRobotStill) == 0; }, 5s);
  EXPECT_EQ(s.link_flags() & (kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh), kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh);
  s = plc.run(PlcCommandCode::capture, 1, 0, 20s);  // waits still_wait_ms (1.5 s) for stillness
  EXPECT_EQ(s.code(), code(ResultCode::robot_moving));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.images(), 0);
  EXPECT_EQ(s.link_flags() & kLinkRobotStill, 0);
  EXPECT_EQ(s.link_flags() & kLinkPoseFresh, kLinkPoseFresh);
  cell.robot_command("jitter 0 0");
  plc.wait_flags([](std::uint16_t f) { return (f & kAllLinks) == kAllLinks; }, 5s);
  expect_clear_error_to_idle(plc);
  s = plc.run(PlcCommandCode::capture, 1);
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.images(), 1);
}

TEST(E2eCodes, SilentRobotGivesPoseStale) {
  OwnCell cell("codes-stale", {"127.0.0.26"});
  PlcClient plc(cell.plc_port());
  ASSERT_EQ(plc.run(PlcCommandCode::new_job, 0, 8).code(), 0);
  cell.position(0);
  cell.robot_command("silent on");
  StateBlock s = plc.wait_flags([](std::uint16_t f) { return (f & kLinkPoseFresh) == 0; }, 5s);
  // Idle with the pose link down: FAULT.
  s = plc.wait_state(PlcStateValue::fault, 5s);
  EXPECT_EQ(s.link_flags() & kLinkCameraOk, kLinkCameraOk);
  EXPECT_EQ(s.link_flags() & (kLinkPoseFresh | kLinkRobotStill), 0);
  s = plc.run(PlcCommandCode::capture, 1);
  EXPECT_EQ(s.code(), code(ResultCode::pose_stale));
  EXPECT_EQ(s.state(), state(PlcStateValue::error));
  EXPECT_EQ(s.images(), 0);
  EXPECT_EQ(s.link_flags() & kLinkPoseFresh, 0);
  cell.robot_command("silent off");
  plc.wait_flags([](std::uint16_t f) { return (f & kAllLinks) == kAllLinks; }, 10s);
  expect_clear_error_to_idle(plc);
  s = plc.run(PlcCommandCode::capture, 1);
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.images(), 1);
}

TEST(E2eCodes, CommandWhileBusyGivesBusyAndChangesNothing) {
  // A capture kept BUSY for ~1 s: the robot is still moving when the PLC asks, and the daemon
  // waits for it to settle (still_wait_ms raised so the wait cannot run out on a loaded machine).
  OwnCell cell("codes-busy", {"127.0.0.27", {{"capture", {{"still_wait_ms", 4000}}}}});
  PlcClient plc(cell.plc_port());
  ASSERT_EQ(plc.run(PlcCommandCode::new_job, 0, 11).code(), 0);
  cell.position(0);
  ASSERT_EQ(plc.run(PlcCommandCode::capture, 1).code(), 0);
  const StateBlock before = plc.state();
  ASSERT_EQ(before.images(), 1);

  const std::size_t k = cell.observations_of_point(1).front();
  cell.select_frame(k);
  cell.move_robot(k, 1500, false);
  // Ask only once the daemon sees the motion (else the first milliseconds of a smooth move pass
  // for still).
  plc.wait_flags([](std::uint16_t f) { return (f & kLinkRobotStill) == 0; }, 3s);
  const std::uint16_t capture_id = plc.send(PlcCommandCode::capture, 2);
  StateBlock s = plc.wait_state(PlcStateValue::busy, 2s);

  // While BUSY: NEW_JOB, SOLVE, CAPTURE, ABORT and a bad command are all answered BUSY.
  struct Attempt {
    std::uint16_t command, point, job;
  };
  for (const Attempt a : {Attempt{1, 0, 99}, Attempt{3, 0, 0}, Attempt{2, 3, 0}, Attempt{4, 0, 0}, Attempt{9, 0, 0}}) {
    const std::uint16_t id = plc.send_raw(a.command, a.point, a.job);
    const auto deadline = std::chrono::steady_clock::now() + 2s;
    for (s = plc.state(); s.ack() != id && std::chrono::steady_clock::now() < deadline; s = plc.state())
      std::this_thread::sleep_for(2ms);  // the server's rate cap is 1000 requests/s
    ASSERT_EQ(s.ack(), id) << "command " << a.command << " while busy was not answered";
    EXPECT_EQ(s.code(), code(ResultCode::busy)) << "command " << a.command;
    EXPECT_EQ(s.state(), state(PlcStateValue::busy)) << "the capture must still be running";
    EXPECT_EQ(s.job_number(), 11);
    EXPECT_EQ(s.images(), 1);
    EXPECT_EQ(s.sequence(), before.sequence());
  }
  // The capture that was running finishes normally; nothing else happened.
  s = plc.wait_ack(capture_id, 10s);
  EXPECT_EQ(s.code(), code(ResultCode::ok));
  EXPECT_EQ(s.job_number(), 11);
  EXPECT_EQ(s.images(), 2);
  EXPECT_EQ(s.points(), 2);
  EXPECT_EQ(s.sequence(), before.sequence());
  EXPECT_EQ(s.state(), state(PlcStateValue::idle));
}

}  // namespace
}  // namespace cellalign::e2e
