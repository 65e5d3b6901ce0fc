// Calibration of what the solve takes as given: the camera intrinsics (Zhang's method on a
// chessboard or circle grid), the hand-eye transform camera_from_flange from one image of a hole
// plate mounted on the flange (the paper's Tables 2 and 3), and the classic AX = XB hand-eye from
// robot poses and images of a fixed board, refined jointly by reprojection error.
//
// Core does no I/O: images come in as ImageView, plate and pose files as text; the CLI
// (`cellalign calibrate ...`) reads the files and writes the session contract's blocks.
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/image.hpp"
#include "cellalign/session.hpp"
#include "cellalign/target.hpp"

#include <array>
#include <optional>
#include <span>
#include <string>
#include <vector>

namespace cellalign {

// ---------------------------------------------------------------------------------------------
// Boards
// ---------------------------------------------------------------------------------------------

enum class BoardKind { chessboard, circles, acircles };
const char* to_string(BoardKind kind) noexcept;

// cols x rows as OpenCV's finders count them: inner corners of a chessboard, circles of a grid.
// Board frame: z = 0 on the board, x along a row (cols), y down the columns (rows), mm.
//   chessboard, circles: point (c, r) at (c * pitch, r * pitch)
//   acircles (OpenCV's asymmetric grid): point (c, r) at ((2 c + r % 2) * pitch, r * pitch),
//   i.e. `pitch` is half the centre distance along a row, as in OpenCV's calibration sample.
struct BoardModel {
  BoardKind kind = BoardKind::chessboard;
  int cols = 9;
  int rows = 6;
  double pitch_mm = 10.0;
};

// Empty when usable, else the reason ("cols: expected 2..100, got 1"). Throws only bad_alloc.
std::string board_model_problem(const BoardModel& board);

// The board's points in the order the finder returns them (row by row). Throws only bad_alloc.
std::vector<Eigen::Vector3d> board_points(const BoardModel& board);

// Why a board was or was not taken from an image. A calibration set has frames without a board,
// or with only part of one: those are skipped with their outcome, never waited on.
enum class BoardOutcome {
  found,
  no_board,       // nothing board-like in view
  partial_board,  // a board is in view, but not all cols x rows points (out of frame, covered, too oblique)
  bad_input,      // not a usable grey image, or not a usable board model
  finder_failed,  // the finder raised an error
};
const char* to_string(BoardOutcome outcome) noexcept;

struct BoardDetection {
  bool found = false;
  BoardOutcome outcome = BoardOutcome::no_board;
  std::string reason;                      // why not, one line
  std::vector<Eigen::Vector2d> points_px;  // distorted pixels, board_points order
  std::size_t refined_points = 0;          // circle grids: centres measured by the target detector
};

// Chessboards: coarse to fine. OpenCV's finder runs on a copy halved until its long side is at
// most kBoardCoarseSidePx (with its fast check first), and cornerSubPix refines the corners in
// the full frame. OpenCV 4.6's finder alone stalls for minutes on a full 2448 x 2050 frame that
// holds part of a board. Circle grids: OpenCV's grid finder orders the blobs, then the project's
// target detector measures each centre (conic fit with the perspective correction). Never throws.
inline constexpr int kBoardCoarseSidePx = 800;
BoardDetection detect_board(const ImageView& image, const BoardModel& board) noexcept;

// ---------------------------------------------------------------------------------------------
// Status shared by the three calibrations
// ---------------------------------------------------------------------------------------------

enum class CalibrationStatus {
  ok,
  bad_input,   // too few views/holes, inconsistent sizes, unusable options: the CLI's exit 2
  failed,      // the data were valid but do not determine the answer (degenerate views, no match): exit 1
};
const char* to_string(CalibrationStatus status) noexcept;

// ---------------------------------------------------------------------------------------------
// Camera intrinsics
// ---------------------------------------------------------------------------------------------

struct IntrinsicsView {
  std::string name;                           // image file, for messages
  std::vector<Eigen::Vector2d> points_px;     // detections in board_points order
};

struct IntrinsicsOptions {
  BoardModel board;
  int width = 0, height = 0;   // image size, px
  bool estimate_k3 = true;     // false: k3 fixed at 0 (`--no-k3`)
  bool estimate_skew = false;  // OpenCV cannot: a Ceres refinement with our model follows
  bool drop_outliers = false;  // re-run without the flagged views
  double outlier_factor = 2.0; // a view is an outlier when its RMS > factor * median RMS ...
  double outlier_min_px = 0.1; // ... and > this (so perfect data flags nothing)
  int min_views = 3;
  int coverage_grid = 8;       // coverage measured on a grid of this many cells per axis
  double max_relative_sigma_f = 0.05;  // focal length standard deviation beyond this: degenerate
  // Parallel board planes (e.g. all fronto-parallel) leave the focal length undetermined, exactly
  // (f and the distortion coefficients rescale together), whatever the covariance says.
  double min_view_angle_deg = 5.0;     // largest angle between two views' board normals must exceed this
};

struct IntrinsicsViewReport {
  std::string name;
  double rms_px = 0.0;
  bool outlier = false;
  bool used = true;                                 // false when dropped as an outlier
  Transform camera_from_board = Transform::Identity();
  std::vector<Eigen::Vector2d> reprojected_px;      // with the final model (also for dropped views)
};

// Parameter order of `stddev`: fx fy skew cx cy k1 k2 p1 p2 k3 (0 for parameters held fixed).
inline constexpr std::array<const char*, 10> kIntrinsicNames = {"fx", "fy", "skew", "cx", "cy",
                                                                "k1", "k2", "p1", "p2", "k3"};

struct IntrinsicsReport {
  CalibrationStatus status = CalibrationStatus::bad_input;
  std::string reason;
  CameraModel camera;
  double rms_px = 0.0;  // over all used points
  std::array<double, 10> stddev{};
  std::vector<IntrinsicsViewReport> views;
  double coverage = 0.0;                       // fraction of grid cells with a detected point
  std::array<bool, 4> corners_covered{};       // top-left, top-right, bottom-left, bottom-right cell
  std::vector<std::string> warnings;
  bool ok() const noexcept { return status == CalibrationStatus::ok; }
};

// Zhang's method (cv::calibrateCameraExtended), then, with estimate_skew, a joint Ceres
// refinement of all parameters and view poses with the project's camera model. Never throws
// (std::bad_alloc aside).
IntrinsicsReport calibrate_camera_intrinsics(std::span<const IntrinsicsView> views, const IntrinsicsOptions& options) noexcept;

// ---------------------------------------------------------------------------------------------
// Hand-eye from a hole plate on the flange
// ---------------------------------------------------------------------------------------------

struct PlateHole {
  std::string id;
  Eigen::Vector3d flange_mm = Eigen::Vector3d::Zero();
};

struct PlateModel {
  std::vector<PlateHole> holes;
  TargetModel target;                 // what each hole looks like to the detector
  double working_distance_mm = 220.0; // for the detector's expected size
  // Optional: a direction in the flange frame from the plate towards the camera; rejects the
  // mirror-image match of a nearly planar plate when given.
  std::optional<Eigen::Vector3d> towards_camera;
};

// The plate file: JSON (cellalign.plate/1, see docs/calibration.md) or CSV ("id,x,y,z" lines, a
// header line and '#' comments allowed). Throws FormatError naming the JSON path or CSV line.
PlateModel parse_plate_text(const std::string& text);
nlohmann::json plate_to_json(const PlateModel& plate);

struct HandEyePlateOptions {
  CameraModel camera;
  PlateModel plate;
  // Pixel noise for the covariance; <= 0: estimated from the residuals (needs > 3 holes).
  double pixel_sigma_px = 0.0;
  bool leave_one_out = true;
  std::size_t max_detections = 30;   // more candidates than this per image: refused (matching cost)
};

struct HoleResidual {
  std::size_t image = 0;
  std::string id;
  Eigen::Vector2d measured_px = Eigen::Vector2d::Zero();
  Eigen::Vector2d predicted_px = Eigen::Vector2d::Zero();
  double residual_px = 0.0;
};

struct LeaveOneOutRow {
  std::string id;     // the held-out hole
  double error_px = 0.0;  // sqrt(du^2 + dv^2), mean over the images that saw it
  double error_mm = 0.0;  // the same at the hole's depth: error_px * Z / f
};

struct HandEyeReport {
  CalibrationStatus status = CalibrationStatus::bad_input;
  std::string reason;
  Transform camera_from_flange = Transform::Identity();
  // Covariance of the left perturbation (rotation vector rad, translation mm) of camera_from_flange.
  Matrix6d covariance = Matrix6d::Zero();
  Vector6d stddev = Vector6d::Zero();  // rx ry rz in degrees, tx ty tz in mm
  double sigma_px = 0.0;               // the pixel sigma used for the covariance
  double rms_px = 0.0;
  std::vector<HoleResidual> residuals;
  std::vector<LeaveOneOutRow> leave_one_out;
  std::vector<std::vector<int>> matches;  // per image: detection index of each model hole (-1: unseen)
  std::vector<std::string> warnings;
  bool ok() const noexcept { return status == CalibrationStatus::ok; }
};

// Matches model holes to detections by geometry (homography of the plate's best-fit plane over
// ordered 4-tuples, scored by count then RMS, so detection order does not matter and extra
// detections are ignored), then SQPnP on the undistorted points and a Ceres refinement of the
// reprojection error with the full distortion model over all images. Never throws (bad_alloc aside).
HandEyeReport calibrate_hand_eye_from_plate(std::span<const std::vector<Eigen::Vector2d>> detections_per_image,
                                            const HandEyePlateOptions& options) noexcept;

// The same when the correspondences are already known: per image, the pixel of each model hole
// (nullopt: not seen). Used by the above after matching and by the synthetic Table 3 test.
HandEyeReport calibrate_hand_eye_from_plate_matched(
    std::span<const std::vector<std::optional<Eigen::Vector2d>>> pixels_per_image, const HandEyePlateOptions& options) noexcept;

// ---------------------------------------------------------------------------------------------
// Classic hand-eye, AX = XB
// ---------------------------------------------------------------------------------------------

struct HandEyeStation {
  std::string name;                                    // image file, for messages
  Transform base_from_flange = Transform::Identity();  // robot pose at the image
  std::vector<Eigen::Vector2d> points_px;              // board detections, board_points order
};

// How far the closed forms may scatter about their consensus before one is said to disagree: more
// than `spread_factor` times the median distance of the methods from their medoid, and more than
// the floor (so that near-perfect data, where all agree to microns, flags nothing).
struct HandEyeConsensusOptions {
  double spread_factor = 3.0;
  double rotation_floor_deg = 0.05;
  double translation_floor_mm = 0.5;
};

struct HandEyeAxXbOptions {
  CameraModel camera;
  BoardModel board;
  int min_stations = 3;
  double min_rotation_deg = 5.0;  // the relative rotations must span at least two axes by this much
  HandEyeConsensusOptions consensus;
};

struct HandEyeMethodResult {
  std::string method;  // Tsai, Park, Horaud, Andreff, Daniilidis
  Transform camera_from_flange = Transform::Identity();
  double rotation_deg_from_refined = 0.0;
  double translation_mm_from_refined = 0.0;
  double rotation_deg_from_consensus = 0.0;
  double translation_mm_from_consensus = 0.0;
  bool usable = false;
  bool disagrees = false;  // beyond the methods' spread: left out of the consensus, and a warning
};

struct HandEyeConsensus {
  Transform camera_from_flange = Transform::Identity();  // mean of the methods that agree
  int agreeing = 0;
  double spread_rotation_deg = 0.0;
  double spread_translation_mm = 0.0;
  std::vector<std::string> warnings;  // one per method that disagrees
};

// The consensus of the closed forms' results: a usable method farther from their medoid than
// spread_factor x their spread (and than the floors) disagrees. Fewer than three usable methods
// have no spread to measure against: none is singled out. Writes each method's distance from the
// consensus and its `disagrees` flag. Throws only bad_alloc.
HandEyeConsensus hand_eye_consensus(std::vector<HandEyeMethodResult>& methods, const HandEyeConsensusOptions& options);

struct HandEyeAxXbReport {
  HandEyeReport hand_eye;  // refined camera_from_flange, covariance, residuals (HoleResidual.id = point index)
  Transform base_from_board = Transform::Identity();
  std::vector<HandEyeMethodResult> methods;
  double methods_max_rotation_deg = 0.0;   // largest disagreement of the five with the refined result
  double methods_max_translation_mm = 0.0;
  // The start of the joint refinement: the mean of the methods that agree (disagrees == false);
  // with fewer than three agreeing, the method that reprojects best.
  Transform consensus_camera_from_flange = Transform::Identity();
  double spread_rotation_deg = 0.0;  // the methods' median distance from their medoid
  double spread_translation_mm = 0.0;
  std::vector<double> station_rms_px;
};

// cv::calibrateHandEye with all five methods; their consensus (a method beyond their spread is
// flagged, warned about and left out); then a joint Ceres refinement of camera_from_flange and
// base_from_board from the consensus, minimizing the reprojection error of every board point in
// every image.
// Never throws (bad_alloc aside).
HandEyeAxXbReport calibrate_hand_eye_ax_xb(std::span<const HandEyeStation> stations, const HandEyeAxXbOptions& options) noexcept;

// The poses file of `cellalign calibrate hand-eye` (cellalign.poses/1, docs/calibration.md):
// per image file name, the flange pose as KUKA x y z a b c. Throws FormatError.
struct PoseEntry {
  std::string image;
  KukaPose flange_pose;
};
std::vector<PoseEntry> parse_poses_text(const std::string& text);

// ---------------------------------------------------------------------------------------------
// Output blocks
// ---------------------------------------------------------------------------------------------

// The session contract's `camera` and `hand_eye` blocks, exactly as session_to_json writes them.
nlohmann::json camera_block(const CameraModel& camera);
nlohmann::json hand_eye_block(const Transform& camera_from_flange);

// Reads a camera model from a document that is a session, an object with a `camera` member, or
// a bare camera block. Throws FormatError with the contract's paths ("camera.fx: ...").
CameraModel parse_camera_document(const nlohmann::json& document);

}  // namespace cellalign
