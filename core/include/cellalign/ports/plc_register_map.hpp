// The PLC register map: every address, command, state value, result code and verdict of the
// contract (plc-register-map.md), with our extensions, by name. The numbers are written here and
// nowhere else: the job machine, the Modbus server, the controller, `cellalign cell` and the
// tests use these names. docs/plc-interface.md is the integrator's copy of the same tables;
// tests/unit/test_plc_register_map.cpp checks it against these.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <string_view>

namespace cellalign {

// Block sizes: the command block at holding 0..4; the state block at input 0..40, mirrored
// read-only at holding 100..140.
inline constexpr int kPlcCommandRegisters = 5;
inline constexpr int kPlcStateRegisters = 41;
inline constexpr int kPlcStateMirrorOffset = 100;

namespace plc {

// Command block (holding registers, written by the PLC): addresses.
namespace command_reg {
inline constexpr std::size_t kCommand = 0;
inline constexpr std::size_t kRequestId = 1;
inline constexpr std::size_t kPointNumber = 2;
inline constexpr std::size_t kJobNumber = 3;
inline constexpr std::size_t kPlcHeartbeat = 4;
}  // namespace command_reg

// State block (input registers): addresses. An f32 takes its address and the next one.
namespace state_reg {
inline constexpr std::size_t kState = 0;
inline constexpr std::size_t kAckRequestId = 1;
inline constexpr std::size_t kResultCode = 2;
inline constexpr std::size_t kHeartbeat = 3;
inline constexpr std::size_t kJobNumber = 4;
inline constexpr std::size_t kImagesInJob = 5;
inline constexpr std::size_t kPointsCovered = 6;
inline constexpr std::size_t kLinkFlags = 7;
inline constexpr std::size_t kLastU = 8;
inline constexpr std::size_t kLastV = 10;
inline constexpr std::size_t kLastQuality = 12;
// Extensions (docs/plc-interface.md): the request_id of the last CAPTURE whose frame and pose
// are held; the calibrations' ages in whole days.
inline constexpr std::size_t kExposureDoneRequestId = 13;
inline constexpr std::size_t kCameraCalibrationAgeDays = 14;
inline constexpr std::size_t kHandEyeCalibrationAgeDays = 15;
// 16..19 reserved, read as 0.
inline constexpr std::size_t kX = 20;
inline constexpr std::size_t kY = 22;
inline constexpr std::size_t kZ = 24;
inline constexpr std::size_t kA = 26;
inline constexpr std::size_t kB = 28;
inline constexpr std::size_t kC = 30;
inline constexpr std::size_t kRmsPx = 32;
inline constexpr std::size_t kPredictedErrorMm = 34;
inline constexpr std::size_t kUsedObservations = 36;
inline constexpr std::size_t kRejectedObservations = 37;
inline constexpr std::size_t kVerdict = 38;
inline constexpr std::size_t kResultSequence = 39;
inline constexpr std::size_t kWorstObservation = 40;
}  // namespace state_reg

// The value of an age register when the cell file records no date.
inline constexpr std::uint16_t kAgeUnknown = 0xFFFF;

}  // namespace plc

// Register 0 of the command block.
enum class PlcCommandCode : std::uint16_t { none = 0, new_job = 1, capture = 2, solve = 3, abort_job = 4, clear_error = 5 };

// State register 0.
enum class PlcStateValue : std::uint16_t { starting = 0, idle = 1, busy = 2, ready = 3, error = 4, fault = 5 };

// State register 2: the contract's codes (1..14), plus our extension 15 for the state directory.
enum class ResultCode : std::uint16_t {
  ok = 0,
  bad_command = 1,
  busy = 2,
  no_job = 3,
  unknown_point = 4,
  camera_unavailable = 5,
  capture_timeout = 6,
  target_not_found = 7,
  multiple_targets = 8,
  robot_moving = 9,
  pose_stale = 10,
  not_enough_data = 11,
  solve_failed = 12,
  out_of_tolerance = 13,
  internal = 14,
  storage_failed = 15,  // extension: the job could not be persisted (disk full, read-only)
};

// State register 38.
enum class Verdict : std::uint16_t { none = 0, ok = 1, warn = 2, fail = 3 };

// Bits of state register 7.
enum LinkFlag : std::uint16_t {
  kLinkCameraOk = 1u << 0,
  kLinkRobotOk = 1u << 1,
  kLinkPoseFresh = 1u << 2,
  kLinkRobotStill = 1u << 3,
};

namespace plc {

enum class RegisterType : std::uint8_t { u16, f32 };

struct RegisterField {
  std::size_t address;
  std::string_view name;  // as in the contract's tables
  RegisterType type;
  bool extension;         // ours: documented in docs/plc-interface.md, not in the contract
};

inline constexpr std::array<RegisterField, kPlcCommandRegisters> kCommandBlock{{
    {command_reg::kCommand, "command", RegisterType::u16, false},
    {command_reg::kRequestId, "request_id", RegisterType::u16, false},
    {command_reg::kPointNumber, "point_number", RegisterType::u16, false},
    {command_reg::kJobNumber, "job_number", RegisterType::u16, false},
    {command_reg::kPlcHeartbeat, "plc_heartbeat", RegisterType::u16, false},
}};

inline constexpr std::array<RegisterField, 27> kStateBlock{{
    {state_reg::kState, "state", RegisterType::u16, false},
    {state_reg::kAckRequestId, "ack_request_id", RegisterType::u16, false},
    {state_reg::kResultCode, "result_code", RegisterType::u16, false},
    {state_reg::kHeartbeat, "heartbeat", RegisterType::u16, false},
    {state_reg::kJobNumber, "job_number", RegisterType::u16, false},
    {state_reg::kImagesInJob, "images_in_job", RegisterType::u16, false},
    {state_reg::kPointsCovered, "points_covered", RegisterType::u16, false},
    {state_reg::kLinkFlags, "link_flags", RegisterType::u16, false},
    {state_reg::kLastU, "last_u", RegisterType::f32, false},
    {state_reg::kLastV, "last_v", RegisterType::f32, false},
    {state_reg::kLastQuality, "last_quality", RegisterType::u16, false},
    {state_reg::kExposureDoneRequestId, "exposure_done_request_id", RegisterType::u16, true},
    {state_reg::kCameraCalibrationAgeDays, "camera_calibration_age_days", RegisterType::u16, true},
    {state_reg::kHandEyeCalibrationAgeDays, "hand_eye_calibration_age_days", RegisterType::u16, true},
    {state_reg::kX, "x", RegisterType::f32, false},
    {state_reg::kY, "y", RegisterType::f32, false},
    {state_reg::kZ, "z", RegisterType::f32, false},
    {state_reg::kA, "a", RegisterType::f32, false},
    {state_reg::kB, "b", RegisterType::f32, false},
    {state_reg::kC, "c", RegisterType::f32, false},
    {state_reg::kRmsPx, "rms_px", RegisterType::f32, false},
    {state_reg::kPredictedErrorMm, "predicted_error_mm", RegisterType::f32, false},
    {state_reg::kUsedObservations, "used_observations", RegisterType::u16, false},
    {state_reg::kRejectedObservations, "rejected_observations", RegisterType::u16, false},
    {state_reg::kVerdict, "verdict", RegisterType::u16, false},
    {state_reg::kResultSequence, "result_sequence", RegisterType::u16, false},
    {state_reg::kWorstObservation, "worst_observation", RegisterType::u16, false},
}};

template <typename E>
struct CodeName {
  E value;
  std::string_view name;   // as the contract writes it; every entry a literal (null-terminated)
  bool extension = false;  // ours: documented in docs/plc-interface.md, not in the contract
};

inline constexpr std::array<CodeName<PlcCommandCode>, 6> kCommandCodes{{
    {PlcCommandCode::none, "none"},
    {PlcCommandCode::new_job, "NEW_JOB"},
    {PlcCommandCode::capture, "CAPTURE"},
    {PlcCommandCode::solve, "SOLVE"},
    {PlcCommandCode::abort_job, "ABORT_JOB"},
    {PlcCommandCode::clear_error, "CLEAR_ERROR"},
}};

inline constexpr std::array<CodeName<PlcStateValue>, 6> kStateValues{{
    {PlcStateValue::starting, "STARTING"},
    {PlcStateValue::idle, "IDLE"},
    {PlcStateValue::busy, "BUSY"},
    {PlcStateValue::ready, "READY"},
    {PlcStateValue::error, "ERROR"},
    {PlcStateValue::fault, "FAULT"},
}};

inline constexpr std::array<CodeName<ResultCode>, 16> kResultCodes{{
    {ResultCode::ok, "OK"},
    {ResultCode::bad_command, "BAD_COMMAND"},
    {ResultCode::busy, "BUSY"},
    {ResultCode::no_job, "NO_JOB"},
    {ResultCode::unknown_point, "UNKNOWN_POINT"},
    {ResultCode::camera_unavailable, "CAMERA_UNAVAILABLE"},
    {ResultCode::capture_timeout, "CAPTURE_TIMEOUT"},
    {ResultCode::target_not_found, "TARGET_NOT_FOUND"},
    {ResultCode::multiple_targets, "MULTIPLE_TARGETS"},
    {ResultCode::robot_moving, "ROBOT_MOVING"},
    {ResultCode::pose_stale, "POSE_STALE"},
    {ResultCode::not_enough_data, "NOT_ENOUGH_DATA"},
    {ResultCode::solve_failed, "SOLVE_FAILED"},
    {ResultCode::out_of_tolerance, "OUT_OF_TOLERANCE"},
    {ResultCode::internal, "INTERNAL"},
    {ResultCode::storage_failed, "STORAGE_FAILED", true},
}};

inline constexpr std::array<CodeName<Verdict>, 4> kVerdicts{{
    {Verdict::none, "none"},
    {Verdict::ok, "OK"},
    {Verdict::warn, "WARN"},
    {Verdict::fail, "FAIL"},
}};

// The name of `value` in `table`, or `unknown` for a value the table does not hold (a register
// read from outside may hold anything).
template <typename E, std::size_t N>
constexpr const char* name_of(const std::array<CodeName<E>, N>& table, E value, const char* unknown) noexcept {
  for (const auto& entry : table) {
    if (entry.value == value) return entry.name.data();
  }
  return unknown;
}

}  // namespace plc

inline const char* to_string(ResultCode code) noexcept { return plc::name_of(plc::kResultCodes, code, "UNKNOWN"); }
inline const char* to_string(PlcStateValue state) noexcept { return plc::name_of(plc::kStateValues, state, "UNKNOWN"); }
inline const char* to_string(Verdict verdict) noexcept { return plc::name_of(plc::kVerdicts, verdict, "unknown"); }

}  // namespace cellalign
