// The job state machine: the PLC contract's handshake, result codes and the state block, and
// persistence of the whole machine.
#include <gtest/gtest.h>

#include "cellalign/job.hpp"
#include "cellalign/session.hpp"

namespace cellalign {
namespace {

namespace state_reg = plc::state_reg;


PlcCommand command(PlcCommandCode code, std::uint16_t request_id, std::uint16_t point = 0, std::uint16_t job = 0) {
  PlcCommand c;
  c.command = static_cast<std::uint16_t>(code);
  c.request_id = request_id;
  c.point_number = point;
  c.job_number = job;
  return c;
}

JobCapture capture_of(std::size_t point) {
  JobCapture c;
  c.point = point;
  c.pixel = {1000.5 + static_cast<double>(point), 900.25};
  c.base_from_flange = make_transform(rotation_from_kuka_abc(10, 20, 30), {1, 2, 3});
  c.frame_file = "frames/capture_001.png";
  c.detection = {{"status", "ok"}};
  return c;
}

JobMachine machine_with_job(std::size_t points = 6) {
  JobMachine m({points, 4, 3, 100});
  EXPECT_EQ(m.on_command(command(PlcCommandCode::new_job, 1, 0, 42)).start, JobOperation::new_job);
  m.finish_new_job(ResultCode::ok, 42, 7);
  return m;
}

TEST(JobMachine, HandshakeOfAWholeJob) {
  JobMachine m({6, 4, 3, 100});
  EXPECT_EQ(m.state(true), PlcStateValue::idle);
  const CommandDecision d = m.on_command(command(PlcCommandCode::new_job, 1, 0, 42));
  EXPECT_EQ(d.start, JobOperation::new_job);
  EXPECT_EQ(d.job_number, 42);
  EXPECT_EQ(m.state(true), PlcStateValue::busy);
  m.finish_new_job(ResultCode::ok, 42, 7);
  EXPECT_EQ(m.ack_request_id(), 1);
  EXPECT_EQ(m.state(true), PlcStateValue::idle);
  std::uint16_t id = 2;
  for (std::uint16_t p = 1; p <= 4; ++p) {
    const CommandDecision c = m.on_command(command(PlcCommandCode::capture, id, p));
    ASSERT_EQ(c.start, JobOperation::capture);
    EXPECT_EQ(c.point, p - 1u);
    m.finish_capture(ResultCode::ok, capture_of(c.point), Eigen::Vector2d(1, 2), 0.9);
    EXPECT_EQ(m.ack_request_id(), id);
    ++id;
  }
  EXPECT_EQ(m.captures().size(), 4u);
  EXPECT_EQ(m.points_covered(), 4u);
  ASSERT_EQ(m.on_command(command(PlcCommandCode::solve, id)).start, JobOperation::solve);
  JobResult r;
  r.base_from_workpiece_kuka = {1, 2, 3, 4, 5, 6};
  r.verdict = Verdict::ok;
  r.used_observations = 4;
  m.finish_solve(ResultCode::ok, r);
  EXPECT_EQ(m.state(true), PlcStateValue::ready);
  EXPECT_EQ(m.result_sequence(), 1);
  const PlcStateRegisters regs = m.registers(5, 0xF, true, WordOrder::abcd);
  EXPECT_EQ(regs[state_reg::kState], 3);
  EXPECT_EQ(regs[state_reg::kAckRequestId], id);
  EXPECT_EQ(regs[state_reg::kResultCode], 0);
  EXPECT_EQ(regs[state_reg::kHeartbeat], 5);
  EXPECT_EQ(regs[state_reg::kJobNumber], 42);
  EXPECT_EQ(regs[state_reg::kImagesInJob], 4);
  EXPECT_EQ(regs[state_reg::kPointsCovered], 4);
  EXPECT_EQ(regs[state_reg::kLinkFlags], 0xF);
  EXPECT_FLOAT_EQ(decode_f32(&regs[state_reg::kX], WordOrder::abcd), 1.0f);
  EXPECT_FLOAT_EQ(decode_f32(&regs[state_reg::kC], WordOrder::abcd), 6.0f);
  EXPECT_EQ(regs[state_reg::kUsedObservations], 4);
  EXPECT_EQ(regs[state_reg::kVerdict], 1);
  EXPECT_EQ(regs[state_reg::kResultSequence], 1);
  // A further capture makes the result stale: READY goes back to IDLE, the registers stay.
  ASSERT_EQ(m.on_command(command(PlcCommandCode::capture, ++id, 5)).start, JobOperation::capture);
  m.finish_capture(ResultCode::ok, capture_of(4), Eigen::Vector2d(1, 2), 0.9);
  EXPECT_EQ(m.state(true), PlcStateValue::idle);
  EXPECT_EQ(m.registers(0, 0, true, WordOrder::abcd)[state_reg::kResultSequence], 1);
}

TEST(JobMachine, ImmediateRefusals) {
  JobMachine m({6, 4, 3, 100});
  m.on_command(command(PlcCommandCode::capture, 1, 1));
  EXPECT_EQ(m.result_code(), ResultCode::no_job);
  EXPECT_EQ(m.ack_request_id(), 1);
  EXPECT_EQ(m.state(true), PlcStateValue::error);
  m.on_command(command(PlcCommandCode::clear_error, 2));
  EXPECT_EQ(m.state(true), PlcStateValue::idle);
  EXPECT_EQ(m.result_code(), ResultCode::ok);
  m.on_command(command(static_cast<PlcCommandCode>(9), 3));
  EXPECT_EQ(m.result_code(), ResultCode::bad_command);
  m.on_command(command(PlcCommandCode::none, 4));
  EXPECT_EQ(m.result_code(), ResultCode::bad_command);

  JobMachine j = machine_with_job();
  j.on_command(command(PlcCommandCode::capture, 10, 7));
  EXPECT_EQ(j.result_code(), ResultCode::unknown_point);
  j.on_command(command(PlcCommandCode::capture, 11, 0));
  EXPECT_EQ(j.result_code(), ResultCode::unknown_point);
  j.on_command(command(PlcCommandCode::solve, 12));
  EXPECT_EQ(j.result_code(), ResultCode::not_enough_data);
  EXPECT_FALSE(j.busy());
}

TEST(JobMachine, CommandWhileBusyIsAnsweredBusyAndChangesNothing) {
  JobMachine m = machine_with_job();
  ASSERT_EQ(m.on_command(command(PlcCommandCode::capture, 20, 1)).start, JobOperation::capture);
  const CommandDecision d = m.on_command(command(PlcCommandCode::new_job, 21, 0, 99));
  EXPECT_EQ(d.start, JobOperation::none);
  EXPECT_EQ(d.code, ResultCode::busy);
  EXPECT_EQ(m.ack_request_id(), 21);
  EXPECT_EQ(m.result_code(), ResultCode::busy);
  EXPECT_TRUE(m.busy());
  EXPECT_EQ(m.job_number(), 42);
  m.finish_capture(ResultCode::ok, capture_of(0), Eigen::Vector2d(1, 2), 0.5);
  EXPECT_EQ(m.ack_request_id(), 20);
  EXPECT_EQ(m.result_code(), ResultCode::ok);
  EXPECT_EQ(m.captures().size(), 1u);
}

TEST(JobMachine, RefusedCaptureIsCountedNowhere) {
  JobMachine m = machine_with_job();
  ASSERT_EQ(m.on_command(command(PlcCommandCode::capture, 2, 3)).start, JobOperation::capture);
  m.finish_capture(ResultCode::target_not_found, std::nullopt, std::nullopt, 0);
  EXPECT_EQ(m.captures().size(), 0u);
  EXPECT_EQ(m.state(true), PlcStateValue::error);
  const PlcStateRegisters regs = m.registers(0, 0, true, WordOrder::abcd);
  EXPECT_EQ(regs[state_reg::kResultCode], 7);
  EXPECT_TRUE(std::isnan(decode_f32(&regs[state_reg::kLastU], WordOrder::abcd)));
  // The next successful command clears the error state.
  ASSERT_EQ(m.on_command(command(PlcCommandCode::capture, 3, 3)).start, JobOperation::capture);
  m.finish_capture(ResultCode::ok, capture_of(2), Eigen::Vector2d(1, 2), 0.5);
  EXPECT_EQ(m.state(true), PlcStateValue::idle);
}

TEST(JobMachine, FaultWhenLinksDownAndIdle) {
  JobMachine m = machine_with_job();
  EXPECT_EQ(m.state(false), PlcStateValue::fault);
  EXPECT_EQ(m.registers(0, 0, false, WordOrder::abcd)[state_reg::kState], 5);
}

TEST(JobMachine, FailedSolveClearsTheResult) {
  JobMachine m = machine_with_job();
  for (std::uint16_t p = 1; p <= 4; ++p) {
    m.on_command(command(PlcCommandCode::capture, static_cast<std::uint16_t>(p + 1), p));
    m.finish_capture(ResultCode::ok, capture_of(p - 1u), Eigen::Vector2d(1, 2), 0.9);
  }
  ASSERT_EQ(m.on_command(command(PlcCommandCode::solve, 9)).start, JobOperation::solve);
  m.finish_solve(ResultCode::solve_failed, std::nullopt);
  EXPECT_FALSE(m.result().has_value());
  EXPECT_EQ(m.result_sequence(), 0);
  const PlcStateRegisters regs = m.registers(0, 0, true, WordOrder::abcd);
  EXPECT_EQ(regs[state_reg::kVerdict], 0);
  EXPECT_EQ(regs[state_reg::kResultCode], 12);
}

TEST(JobMachine, AbortEndsTheJob) {
  JobMachine m = machine_with_job();
  ASSERT_EQ(m.on_command(command(PlcCommandCode::abort_job, 2)).start, JobOperation::abort_job);
  m.finish_abort(ResultCode::ok);
  EXPECT_FALSE(m.has_job());
  m.on_command(command(PlcCommandCode::capture, 3, 1));
  EXPECT_EQ(m.result_code(), ResultCode::no_job);
}

TEST(JobMachine, PersistenceRoundTripIsExact) {
  JobMachine m = machine_with_job();
  for (std::uint16_t p = 1; p <= 5; ++p) {
    m.on_command(command(PlcCommandCode::capture, static_cast<std::uint16_t>(p + 1), p));
    JobCapture c = capture_of(p - 1u);
    c.pixel.x() += 1.0 / 3.0;
    c.retriggers = p;
    c.stream_rebuilds = p % 2;
    c.resent_packets = 1000u * p;
    m.finish_capture(ResultCode::ok, c, c.pixel, 0.873);
  }
  m.on_command(command(PlcCommandCode::solve, 30));
  JobResult r;
  r.base_from_workpiece_kuka = {1.0 / 3.0, -2e-7, 1234.56789012345, 179.99999, -0.1, 45.0};
  r.rms_px = 0.123456789;
  r.predicted_error_mm = 0.2;
  r.verdict = Verdict::warn;
  r.worst_observation = 3;
  m.finish_solve(ResultCode::ok, r);
  const std::string text = m.to_json().dump();
  JobMachine back({6, 4, 3, 100});
  back.restore(parse_json_text(text));
  EXPECT_EQ(back.to_json().dump(), text);
  EXPECT_EQ(back.registers(3, 0xF, true, WordOrder::cdab), m.registers(3, 0xF, true, WordOrder::cdab));
  EXPECT_EQ(back.captures()[2].pixel.x(), m.captures()[2].pixel.x());
  EXPECT_EQ(back.captures()[2].retriggers, 3u);
  EXPECT_EQ(back.captures()[2].stream_rebuilds, 1u);
  EXPECT_EQ(back.captures()[2].resent_packets, 3000u);
  EXPECT_EQ(back.state(true), PlcStateValue::ready);
}

// A job recorded before the camera link's retries were counted has no "camera_link": 0 each. A
// malformed one is refused with its path.
TEST(JobMachine, CameraLinkRetriesAreOptionalButChecked) {
  JobMachine m = machine_with_job();
  m.on_command(command(PlcCommandCode::capture, 2, 1));
  m.finish_capture(ResultCode::ok, capture_of(0), Eigen::Vector2d(1, 2), 0.9);
  nlohmann::json j = m.to_json();
  j["captures"][0].erase("camera_link");
  JobMachine old_job({6, 4, 3, 100});
  old_job.restore(j);
  EXPECT_EQ(old_job.captures()[0].retriggers + old_job.captures()[0].stream_rebuilds + old_job.captures()[0].resent_packets, 0u);
  j["captures"][0]["camera_link"] = {{"retriggers", -1}, {"stream_rebuilds", 0}, {"resent_packets", 0}};
  JobMachine back({6, 4, 3, 100});
  try {
    back.restore(j);
    FAIL() << "accepted a negative retry count";
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "captures[0].camera_link.retriggers");
  }
}

TEST(JobMachine, RestoreRefusesDamagedDocumentsWithThePath) {
  JobMachine m = machine_with_job();
  m.on_command(command(PlcCommandCode::capture, 2, 1));
  m.finish_capture(ResultCode::ok, capture_of(0), Eigen::Vector2d(1, 2), 0.9);
  nlohmann::json j = m.to_json();
  j["captures"][0]["point"] = 99;
  JobMachine back({6, 4, 3, 100});
  try {
    back.restore(j);
    FAIL() << "accepted a capture of an unknown point";
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "captures[0].point");
  }
  EXPECT_FALSE(back.has_job());  // a failed restore leaves the machine as it was
}

TEST(JobMachine, Verdicts) {
  Tolerances t;
  JobResult r;
  r.predicted_error_mm = 0.1;
  r.rms_px = 0.5;
  EXPECT_EQ(judge_result(r, t), Verdict::ok);
  r.predicted_error_mm = 0.4;
  EXPECT_EQ(judge_result(r, t), Verdict::warn);
  r.predicted_error_mm = 0.7;
  EXPECT_EQ(judge_result(r, t), Verdict::fail);
  r.predicted_error_mm = std::nan("");
  EXPECT_EQ(judge_result(r, t), Verdict::fail);
  r.predicted_error_mm = 0.1;
  r.rejected_observations = 1;
  EXPECT_EQ(judge_result(r, t), Verdict::warn);
}

}  // namespace
// The calibration's age against max_calibration_age_days: off at 0; past it, unknown, or dated
// in the future, one reason each.
TEST(JobVerdict, CalibrationAgeWarnings) {
  Tolerances t;
  EXPECT_TRUE(calibration_age_warnings({std::nullopt, 400}, t).empty());  // not checked
  t.max_calibration_age_days = 30;
  EXPECT_TRUE(calibration_age_warnings({30, 0}, t).empty());
  EXPECT_EQ(calibration_age_warnings({31, 0}, t).size(), 1u);
  EXPECT_EQ(calibration_age_warnings({31, 45}, t).size(), 2u);
  EXPECT_EQ(calibration_age_warnings({std::nullopt, 2}, t).size(), 1u);
  EXPECT_EQ(calibration_age_warnings({-2, 2}, t).size(), 1u);
}

}  // namespace cellalign
