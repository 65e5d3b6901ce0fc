// The session file (cellalign.session/1) and the solve result (cellalign.result/1).
// The contract is ../shared/spec/session-format.md, restated in docs/session-format.md.
//
// Parsing works on nlohmann::json values and strings; reading files belongs to the callers
// (core does no I/O). Every error is a FormatError whose message names the JSON path, the value
// found and what was expected, e.g. "observations[3].flange_pose.b: expected a number, got \"x\"".
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"

#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace cellalign {

class FormatError : public std::runtime_error {
 public:
  FormatError(std::string path, const std::string& message)
      : std::runtime_error(path.empty() ? message : path + ": " + message), path_(std::move(path)) {}
  const std::string& path() const noexcept { return path_; }

 private:
  std::string path_;
};

inline constexpr const char* kSessionFormat = "cellalign.session/1";
inline constexpr const char* kResultFormat = "cellalign.result/1";

// Limits that keep a hostile file from exhausting memory; larger inputs are refused.
inline constexpr std::size_t kMaxLocatingPoints = 10000;
inline constexpr std::size_t kMaxObservations = 100000;

struct LocatingPoint {
  std::string id;
  Eigen::Vector3d xyz = Eigen::Vector3d::Zero();  // workpiece frame, mm
  // Optional extension: the surface normal at the point (workpiece frame, unit; either side).
  // Drilled holes are corrected for perspective from it after a first solve (hole_correction.hpp).
  std::optional<Eigen::Vector3d> normal;
};

// Optional extension: a robot on a linear rail (external axis E1). The solve then works in the
// rail's world frame: world_from_base(e) = Translation(direction * e) * world_from_base_at_zero.
struct LinearRail {
  Transform world_from_base_at_zero = Transform::Identity();
  Eigen::Vector3d direction = Eigen::Vector3d::UnitX();  // unit vector in the world frame
};

struct Observation {
  std::size_t point = 0;                 // index into Session::points
  Transform base_from_flange = Transform::Identity();
  std::optional<KukaPose> flange_pose;   // as given, when the file gave X Y Z A B C
  std::optional<Eigen::Vector2d> pixel;  // detected centre, distorted pixel coordinates
  std::optional<std::string> image;      // path relative to the session file
  std::optional<std::string> id;
  std::optional<std::string> timestamp;
  std::optional<double> weight;          // > 0; scales the observation's information
  std::optional<double> external_axis;   // rail position, mm (needs Session::rail)
  nlohmann::json detection;              // what the detector reported, kept as given (null if none)
};

struct Session {
  CameraModel camera;
  Transform camera_from_flange = Transform::Identity();
  bool hand_eye_as_flange_from_camera = false;  // how the file gave it (kept when written back)
  std::string euler = "kuka_abc";
  std::optional<LinearRail> rail;
  std::vector<LocatingPoint> points;
  std::vector<Observation> observations;
  nlohmann::json extra = nlohmann::json::object();  // unknown top-level keys, kept
};

// Throws FormatError.
Session parse_session(const nlohmann::json& document);
// Parses text first; a syntax error is a FormatError naming the byte offset. Throws FormatError.
Session parse_session_text(const std::string& text);
// The JSON parser every file of the project goes through: a syntax error names the byte offset,
// numbers that do not fit a double, duplicate keys and nesting deeper than 64 levels are refused
// (deep nesting would otherwise overflow the stack in nlohmann's recursive copy). Throws FormatError.
nlohmann::json parse_json_text(const std::string& text);
// The session in contract form (round-trips through parse_session). Throws only std::bad_alloc.
nlohmann::json session_to_json(const Session& session);

// The 4x4 row-major array form used by the contract. Throws only std::bad_alloc.
nlohmann::json matrix_to_json(const Eigen::Matrix4d& m);
// Throws FormatError naming `path` when the value is not a 4x4 array of finite numbers.
Eigen::Matrix4d matrix_from_json(const nlohmann::json& value, const std::string& path);

// A parsed result document (the required fields of cellalign.result/1).
struct ResultObservation {
  std::size_t index = 0;
  bool used = false;
  double residual_px = 0.0;
};
struct ResultSummary {
  Transform base_from_workpiece = Transform::Identity();
  KukaPose base_from_workpiece_kuka;
  double rms_px = 0.0;
  std::vector<ResultObservation> observations;
  nlohmann::json document;  // the whole document as read
};
// Throws FormatError.
ResultSummary parse_result(const nlohmann::json& document);

}  // namespace cellalign
