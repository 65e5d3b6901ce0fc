// End to end: SIGKILL cellalignd between captures, after a result and during a solve; restart it
// on the same config and state directory; the republished registers are those the PLC saw
// before, the job directory's session holds the accepted captures, and the PLC carries on.
#include <gtest/gtest.h>

#include <fstream>
#include <sstream>
#include <thread>

#include "cellalign/session.hpp"
#include "harness.hpp"

namespace cellalign::e2e {
namespace {

constexpr std::uint16_t kAllLinks = kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh | kLinkRobotStill;

std::string read_text(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// The one job directory of the state directory.
std::filesystem::path only_job_directory(const OwnCell& cell) {
  std::vector<std::filesystem::path> jobs;
  for (const auto& e : std::filesystem::directory_iterator(cell.state_directory() / "jobs"))
    if (e.is_directory()) jobs.push_back(e.path());
  if (jobs.size() != 1) throw std::runtime_error("expected one job directory, found " + std::to_string(jobs.size()));
  return jobs.front();
}

std::size_t session_observations(const OwnCell& cell) {
  const Session s = parse_session_text(read_text(only_job_directory(cell) / "session.json"));
  return s.observations.size();
}

// Registers that must survive a restart: ack_request_id, result_code, job_number, images,
// points, last_u, last_v, last_quality, and with a result the whole result block and sequence.
void expect_republished(const StateBlock& before, const StateBlock& after, bool with_result) {
  using namespace plc::state_reg;
  for (const std::size_t a : {kAckRequestId, kResultCode, kJobNumber, kImagesInJob, kPointsCovered, kLastU, kLastU + 1,
                              kLastV, kLastV + 1, kLastQuality, kResultSequence}) {
    EXPECT_EQ(after.r[a], before.r[a]) << "register " << a;
  }
  if (with_result) {
    for (std::size_t a = kX; a <= kWorstObservation; ++a) EXPECT_EQ(after.r[a], before.r[a]) << "register " << a;
  }
  EXPECT_EQ(after.state(), before.state());
}

// One CAPTURE at the point's pose for that round; no retry, any code is what the test sees.
StateBlock capture(OwnCell& cell, PlcClient& plc, std::size_t point, std::size_t round) {
  cell.position(cell.observations_of_point(point).at(round));
  return plc.run(PlcCommandCode::capture, static_cast<std::uint16_t>(point + 1), 0, 20s);
}

// The first CAPTURE after a SIGKILL and restart: the camera was left acquiring towards the
// dead process; the driver's AcquisitionStop on connect takes it back (no retry here).
StateBlock capture_after_restart(OwnCell& cell, PlcClient& plc, std::size_t point, std::size_t round) {
  return capture(cell, plc, point, round);
}

void expect_good_frame(const StateBlock& s) {
  EXPECT_EQ(s.code(), 0) << to_string(static_cast<ResultCode>(s.code()));
  const FrameError e = frame_error(s.frame(), paper_cell());
  EXPECT_LT(e.point_max_mm, 1.0);  // see test_e2e_job.cpp for the tolerances
  EXPECT_LT(e.translation_mm, 2.0);
  EXPECT_EQ(s.r[plc::state_reg::kVerdict], static_cast<std::uint16_t>(Verdict::ok));
  std::printf("after restart: points max %.3f mm, translation %.3f mm\n", e.point_max_mm, e.translation_mm);
}

TEST(E2eRestart, KillBetweenCapturesAndAfterResultThenCarryOn) {
  OwnCell cell("restart-captures", {"127.0.0.31"});
  auto plc = std::make_unique<PlcClient>(cell.plc_port());
  ASSERT_EQ(plc->run(PlcCommandCode::new_job, 0, 21).code(), 0);
  // k = 7 accepted captures: every point once, point 1 twice.
  for (std::size_t p = 0; p < 6; ++p) ASSERT_EQ(capture(cell, *plc, p, 0).code(), 0);
  ASSERT_EQ(capture(cell, *plc, 0, 1).code(), 0);
  const StateBlock before = plc->state();
  ASSERT_EQ(before.images(), 7);
  ASSERT_EQ(before.points(), 6);
  const std::uint16_t last_id = plc->last_request_id();

  cell.kill_daemon();
  EXPECT_EQ(session_observations(cell), 7u);
  cell.start_daemon();
  plc = std::make_unique<PlcClient>(cell.plc_port());
  plc->set_last_request_id(last_id);  // the PLC's own counter goes on
  const StateBlock after = plc->state();
  expect_republished(before, after, false);
  // The links come back after the restart (stillness needs its window of samples first).
  StateBlock linked = after;
  for (int i = 0; i < 50 && (linked.link_flags() & kAllLinks) != kAllLinks; ++i) {
    std::this_thread::sleep_for(100ms);
    linked = plc->state();
  }
  EXPECT_EQ(linked.link_flags() & kAllLinks, kAllLinks);
  EXPECT_EQ(session_observations(cell), 7u);

  // Carry on: the remaining 17 captures, then SOLVE.
  ASSERT_EQ(capture_after_restart(cell, *plc, 1, 1).code(), 0);
  for (std::size_t p = 2; p < 6; ++p) ASSERT_EQ(capture(cell, *plc, p, 1).code(), 0);
  for (std::size_t round = 2; round < 4; ++round)
    for (std::size_t p = 0; p < 6; ++p) ASSERT_EQ(capture(cell, *plc, p, round).code(), 0);
  const StateBlock solved = plc->run(PlcCommandCode::solve, 0, 0, 60s);
  EXPECT_EQ(solved.images(), 24);
  EXPECT_EQ(solved.job_number(), 21);
  EXPECT_EQ(solved.sequence(), 1);
  EXPECT_EQ(solved.state(), static_cast<std::uint16_t>(PlcStateValue::ready));
  expect_good_frame(solved);
  EXPECT_EQ(session_observations(cell), 24u);

  // Kill with a result published: it comes back bit for bit, READY.
  const std::uint16_t solve_id = plc->last_request_id();
  cell.kill_daemon();
  cell.start_daemon();
  plc = std::make_unique<PlcClient>(cell.plc_port());
  plc->set_last_request_id(solve_id);
  const StateBlock republished = plc->state();
  expect_republished(solved, republished, true);
  const nlohmann::json result = nlohmann::json::parse(read_text(only_job_directory(cell) / "result.json"));
  EXPECT_TRUE(result.is_object());

  // And the PLC can still work the job: one more capture invalidates the result (IDLE), SOLVE again.
  ASSERT_EQ(capture_after_restart(cell, *plc, 2, 0).code(), 0);
  const StateBlock more = plc->state();
  EXPECT_EQ(more.images(), 25);
  EXPECT_EQ(more.state(), static_cast<std::uint16_t>(PlcStateValue::idle));
  const StateBlock resolved = plc->run(PlcCommandCode::solve, 0, 0, 60s);
  EXPECT_EQ(resolved.sequence(), 2);
  expect_good_frame(resolved);
}

TEST(E2eRestart, KillDuringSolve) {
  OwnCell cell("restart-solve", {"127.0.0.32"});
  auto plc = std::make_unique<PlcClient>(cell.plc_port());
  ASSERT_EQ(plc->run(PlcCommandCode::new_job, 0, 22).code(), 0);
  for (std::size_t round = 0; round < 4; ++round)
    for (std::size_t p = 0; p < 6; ++p) ASSERT_EQ(capture(cell, *plc, p, round).code(), 0);
  const StateBlock before = plc->state();
  ASSERT_EQ(before.images(), 24);
  ASSERT_EQ(before.sequence(), 0);

  // SIGKILL right after the request: the solve itself takes ~20 ms, so the kill lands before,
  // during or just after it; both outcomes are checked below.
  const std::uint16_t solve_id = plc->send(PlcCommandCode::solve);
  cell.kill_daemon();
  const bool solve_finished_first = std::filesystem::exists(only_job_directory(cell) / "result.json");
  std::printf("SIGKILL %s the solve had written its result\n", solve_finished_first ? "after" : "before");
  EXPECT_EQ(session_observations(cell), 24u);

  cell.start_daemon();
  plc = std::make_unique<PlcClient>(cell.plc_port());
  plc->set_last_request_id(solve_id);
  const StateBlock after = plc->state();
  if (!solve_finished_first) {
    // The solve was never acknowledged: the PLC sees the job exactly as before its SOLVE.
    expect_republished(before, after, true);
  } else {
    // Persisted before the kill: acknowledged now, with its result.
    EXPECT_EQ(after.ack(), solve_id);
    EXPECT_EQ(after.sequence(), 1);
    EXPECT_EQ(after.images(), 24);
  }
  EXPECT_EQ(after.job_number(), 22);

  // The PLC sees no acknowledgement of its SOLVE (or its result) and asks again.
  const StateBlock solved = plc->run(PlcCommandCode::solve, 0, 0, 60s);
  EXPECT_EQ(solved.images(), 24);
  EXPECT_EQ(solved.sequence(), solve_finished_first ? 2 : 1);
  EXPECT_EQ(solved.state(), static_cast<std::uint16_t>(PlcStateValue::ready));
  expect_good_frame(solved);
}

// A PLC that writes its whole command block cyclically (common practice) rewrites the last
// request_id after the daemon restarts; the contract says each new value is executed once, so
// the already acknowledged request must not run a second time.
TEST(E2eRestart, RewrittenRequestIdAfterRestartIsNotExecutedAgain) {
  OwnCell cell("restart-rewrite", {"127.0.0.33"});
  auto plc = std::make_unique<PlcClient>(cell.plc_port());
  ASSERT_EQ(plc->run(PlcCommandCode::new_job, 0, 23).code(), 0);
  ASSERT_EQ(capture(cell, *plc, 0, 0).code(), 0);
  ASSERT_EQ(capture(cell, *plc, 1, 0).code(), 0);
  const StateBlock before = plc->state();
  const std::uint16_t last_id = plc->last_request_id();
  cell.kill_daemon();
  cell.start_daemon();
  plc = std::make_unique<PlcClient>(cell.plc_port());
  ASSERT_EQ(plc->state().ack(), last_id);
  // The same block again: CAPTURE point 2, request_id unchanged.
  plc->write_block(static_cast<std::uint16_t>(PlcCommandCode::capture), last_id, 2, 0);
  std::this_thread::sleep_for(1500ms);  // long enough for a capture to have run
  const StateBlock after = plc->state();
  EXPECT_EQ(after.images(), before.images()) << "the acknowledged CAPTURE ran a second time after the restart";
  EXPECT_EQ(after.ack(), last_id);
  EXPECT_EQ(session_observations(cell), 2u);
}

}  // namespace
}  // namespace cellalign::e2e
