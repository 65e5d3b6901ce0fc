// The alignment job as the PLC drives it: a state machine with no I/O and no threads.
//
// The PLC writes a command and a new request_id (docs/plc-interface.md). The daemon hands the
// command to JobMachine::on_command(), which either answers it at once (bad command, busy, no
// job, unknown point, not enough data, clear error) or starts an operation (new job, capture,
// solve, abort) that the daemon's worker carries out with the camera, the pose store, the
// detector, the solver and the job store; the worker reports back through finish_*(). Every
// published register comes from registers(), so the PLC sees exactly the machine's state.
//
// Thread context: not thread safe; the daemon keeps it under one mutex.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cellalign/geometry.hpp"
#include "cellalign/ports/plc_port.hpp"
#include "cellalign/register_codec.hpp"

namespace cellalign {

// The command, state, result code and verdict values, and the link flags: plc_register_map.hpp.

// One accepted capture: an observation of the session.
struct JobCapture {
  std::size_t point = 0;  // 0-based index into the configured locating points
  Transform base_from_flange = Transform::Identity();
  Eigen::Vector2d pixel = Eigen::Vector2d::Zero();  // detected centre, distorted px
  double quality = 0;        // 0..1
  double sigma_px = 0;
  std::string frame_file;    // relative to the job directory
  std::string pose_log_file; // relative to the job directory
  std::int64_t frame_time_ns = 0;
  std::uint64_t frame_id = 0;
  std::uint16_t request_id = 0;
  // What the camera link absorbed to get this frame (hidden retries; 0 when it worked at once).
  std::uint64_t retriggers = 0;
  std::uint64_t stream_rebuilds = 0;
  std::uint64_t resent_packets = 0;
  nlohmann::json detection;  // the detector's report, for the session's `detection`
};

// What SOLVE published.
struct JobResult {
  KukaPose base_from_workpiece_kuka;
  double rms_px = 0;
  double predicted_error_mm = 0;
  std::uint16_t used_observations = 0;
  std::uint16_t rejected_observations = 0;
  std::uint16_t worst_observation = 0;  // 1-based capture index, 0 none
  Verdict verdict = Verdict::none;
};

struct Tolerances {
  double warn_predicted_error_mm = 0.3;  // 3-sigma over the locating points
  double fail_predicted_error_mm = 0.6;
  double warn_rms_px = 8.0;   // residuals are mostly the robot's pose error: 0.1 mm is ~3 px at 220 mm
  double fail_rms_px = 15.0;
  std::uint16_t warn_rejected = 1;  // that many rejected observations or more: WARN
  std::uint16_t fail_rejected = 4;
  // A calibration (camera or hand-eye) older than this, or of unknown age, makes an OK result WARN.
  // 0: not checked.
  double max_calibration_age_days = 0;
};

// Verdict of a result against the tolerances.
Verdict judge_result(const JobResult& result, const Tolerances& tolerances) noexcept;

// Age in whole days of the camera and hand-eye calibrations (nullopt: not recorded).
struct CalibrationAges {
  std::optional<std::int64_t> camera_days;
  std::optional<std::int64_t> hand_eye_days;
};

// Why the calibration's age makes a result WARN, one line each; empty when it does not (or when
// max_calibration_age_days is 0). Throws only bad_alloc.
std::vector<std::string> calibration_age_warnings(const CalibrationAges& ages, const Tolerances& tolerances);

enum class JobOperation : std::uint8_t { none, new_job, capture, solve, abort_job };
const char* to_string(JobOperation op) noexcept;

struct CommandDecision {
  JobOperation start = JobOperation::none;  // none: answered at once with `code`
  ResultCode code = ResultCode::ok;
  std::size_t point = 0;                    // capture: 0-based point index
  std::uint16_t job_number = 0;             // new job
  std::string detail;                       // why, for the log
};

struct JobMachineOptions {
  std::size_t point_count = 0;          // configured locating points
  std::size_t min_observations = 4;     // SOLVE refused with NOT_ENOUGH_DATA below these
  std::size_t min_points = 3;
  std::size_t max_captures = 1000;      // per job
};

class JobMachine {
 public:
  explicit JobMachine(JobMachineOptions options) noexcept;

  // A new request_id arrived. Never throws.
  CommandDecision on_command(const PlcCommand& command) noexcept;

  // The worker's outcome of the operation on_command() started. Each ends the busy state and
  // sets ack_request_id to the operation's request_id with `code`.
  void finish_new_job(ResultCode code, std::uint16_t job_number, std::uint32_t job_serial) noexcept;
  void finish_capture(ResultCode code, const std::optional<JobCapture>& accepted,
                      std::optional<Eigen::Vector2d> last_pixel, double last_quality) noexcept;
  void finish_solve(ResultCode code, const std::optional<JobResult>& result) noexcept;
  void finish_abort(ResultCode code) noexcept;

  // The state block of the contract. link_flags: LinkFlag bits; links_ok false gives FAULT when
  // idle. heartbeat: the daemon's counter.
  PlcStateRegisters registers(std::uint16_t heartbeat, std::uint16_t link_flags, bool links_ok,
                              WordOrder order) const noexcept;
  PlcStateValue state(bool links_ok) const noexcept;

  bool busy() const noexcept { return operation_ != JobOperation::none; }
  JobOperation operation() const noexcept { return operation_; }
  bool has_job() const noexcept { return has_job_; }
  std::uint16_t job_number() const noexcept { return job_number_; }
  std::uint32_t job_serial() const noexcept { return job_serial_; }
  const std::vector<JobCapture>& captures() const noexcept { return captures_; }
  std::size_t points_covered() const noexcept;
  const std::optional<JobResult>& result() const noexcept { return result_; }
  std::uint16_t result_sequence() const noexcept { return result_sequence_; }
  // A result exists and no capture was taken since it was computed.
  bool result_current() const noexcept { return result_.has_value() && result_current_; }
  std::uint16_t ack_request_id() const noexcept { return ack_request_id_; }
  ResultCode result_code() const noexcept { return result_code_; }
  std::uint16_t busy_request_id() const noexcept { return busy_request_id_; }
  const JobMachineOptions& options() const noexcept { return options_; }

  // Persistence: the whole machine (not the operation in flight, which a restart forgets: the
  // PLC never saw it acknowledged). Throws FormatError (session.hpp) naming the JSON path.
  nlohmann::json to_json() const;
  void restore(const nlohmann::json& document);

 private:
  void answer(std::uint16_t request_id, ResultCode code) noexcept;
  JobMachineOptions options_;
  JobOperation operation_ = JobOperation::none;
  std::uint16_t busy_request_id_ = 0;
  std::uint16_t ack_request_id_ = 0;
  ResultCode result_code_ = ResultCode::ok;
  bool error_ = false;  // the last finished command failed (until a success or CLEAR_ERROR)
  bool has_job_ = false;
  std::uint16_t job_number_ = 0;
  std::uint32_t job_serial_ = 0;
  std::vector<JobCapture> captures_;
  std::optional<Eigen::Vector2d> last_pixel_;
  double last_quality_ = 0;
  std::optional<JobResult> result_;
  bool result_current_ = false;  // no capture since the result was computed
  std::uint16_t result_sequence_ = 0;
};

}  // namespace cellalign
