// The self-positioning solve: base_from_workpiece from single-point images.
//
// Pipeline (method robust), in the order of PoseLib: minimal solver -> robust estimator ->
// refinement, options in, a report out.
//  1. every pixel is undistorted into a ray in the base frame (camera centre + direction);
//  2. LO-RANSAC over the generalized P3P solver (plus the closed-form ray-intersection
//     initializer when points have several images); each hypothesis is scored by the distance of
//     the predicted point to each ray, normalized by that observation's noise (pixel sigma and the
//     robot's position/orientation sigma propagated to the point);
//  3. Ceres refinement of the pixel reprojection error with the full distortion model, each
//     residual whitened by its own 2x2 covariance (pixel noise + robot pose noise through the
//     projection Jacobian): the maximum-likelihood estimate under the noise model;
//  4. statistical outlier decision: an observation whose studentized residual exceeds the
//     chi-square threshold is rejected (the worst first, then refit); one RANSAC left out that
//     the refined pose explains is admitted;
//  5. covariance of the six pose parameters, predicted error at every locating point and point of
//     interest, and guidance on which point to image once more.
// Method paper runs the paper's pipeline faithfully: linear (eq. 5), SVD projection, linear t
// (eq. 7), unweighted Levenberg–Marquardt on pixels (eq. 8), and with several images per point
// its fixed trim (keep the best 80 % by ray-to-point distance, eq. 9 as read in NOTES.md) and a
// second refinement.
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/session.hpp"

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

namespace cellalign {

// Standard deviations of what goes into a solve. The robot's are its absolute positioning error
// at one pose, per axis, isotropic: true base_from_flange = [R Exp(w), t + d] of the reported
// [R, t], w ~ N(0, sigma_orientation^2 I), d ~ N(0, sigma_position^2 I).
struct NoiseModel {
  double pixel_sigma_px = 0.1;
  double robot_position_sigma_mm = 0.10;
  double robot_orientation_sigma_deg = 0.02;
};

enum class SolveMethod { robust, paper };

struct SolveOptions {
  SolveMethod method = SolveMethod::robust;
  NoiseModel noise;
  // Probability that a good observation is rejected (sets the chi-square threshold, 2 dof).
  double outlier_false_alarm = 1e-3;
  int ransac_min_iterations = 8;
  int ransac_max_iterations = 400;
  double ransac_confidence = 0.9999;
  std::uint64_t seed = 0x5eed;  // the same input always gives the same answer
  // Keep only the best fraction of observations by ray-to-point distance (the paper's trim).
  // Method paper: applied when a point has two or more images. Method robust: 1 (off) unless set.
  std::optional<double> trim_keep_fraction;
  // How the trim ranks images. The paper's eq. 9 is not computable as printed (NOTES.md); the two
  // sound readings: ray_distance, each image's ray against the least-squares intersection of the
  // rays of its point; reprojection, each image's pixel residual under the current solution.
  enum class TrimScore { ray_distance, reprojection };
  TrimScore trim_score = TrimScore::ray_distance;
  // Over which images the trim sorts. The paper evaluates "each image of the i-th point" against
  // the other images of that point (eq. 9 is indexed by point i and image j), then keeps "the
  // first 80 % of the sorted images". per_point sorts within each point and keeps
  // floor(fraction x n) of its n images (at least 1), so 3 of 4; global sorts all images in one
  // list and keeps floor(fraction x N) (at least 4). per_point is the default: of the two
  // readings only it behaves as our requirements describe the paper's trim (20 to 30 % worse
  // than no trim on clean data); docs/solver.md measures both.
  enum class TrimScope { global, per_point };
  TrimScope trim_scope = TrimScope::per_point;
  // Scale the covariance by the variance factor when the chi-square test says the noise model is
  // too optimistic for this data (p < 1 %), so the predicted error is never knowingly too small.
  bool inflate_covariance_when_inconsistent = true;
  std::vector<Eigen::Vector3d> points_of_interest;  // workpiece frame, mm
  std::vector<std::string> points_of_interest_names;
};

struct SolveObservation {
  std::size_t point = 0;  // index into SolveProblem::points
  Transform base_from_flange = Transform::Identity();  // in the solve frame (rail: world)
  Eigen::Vector2d pixel = Eigen::Vector2d::Zero();     // distorted pixel coordinates
  double weight = 1.0;
  // Non-empty when this observation cannot take part (no detected centre, detection refused):
  // it is reported as not used with this reason, and the solve goes on without it.
  std::string set_aside_reason;
};

struct SolveProblem {
  // The frame the poses and the result are in: "base" (the robot base), or "rail_world" when the
  // robot is on a rail and base_from_flange / base_from_workpiece are world_from_flange /
  // world_from_workpiece of the rail's world frame.
  std::string frame = "base";
  CameraModel camera;
  Transform camera_from_flange = Transform::Identity();
  std::vector<Eigen::Vector3d> points;  // workpiece frame
  std::vector<std::string> point_ids;
  std::vector<SolveObservation> observations;
};

// The solve problem of a session: rail positions folded into world_from_flange. An observation
// without a pixel (only an image that was not detected) is set aside with a reason. Throws
// FormatError naming the observation when a rail position is missing.
SolveProblem solve_problem_from_session(const Session& session);

enum class SolveStatus {
  ok,
  invalid_input,         // non-finite numbers, unusable camera, point index out of range
  too_few_observations,  // fewer than 4 usable observations (3 rays admit up to 8 poses)
  too_few_points,        // fewer than 3 distinct locating points
  points_collinear,      // the locating points seen lie on a line: rotation about it is free
  single_pose,           // every ray comes from the same flange pose
  no_consensus,          // no pose agrees with enough observations
  degenerate_geometry,   // the observations do not determine all six parameters
  internal_error,
};
const char* to_string(SolveStatus status) noexcept;

struct ObservationResult {
  std::size_t index = 0;
  bool used = false;
  Eigen::Vector2d residual_px = Eigen::Vector2d::Zero();  // measured - predicted
  double residual_norm_px = 0.0;
  double normalized_residual = 0.0;  // sqrt(r^T Sigma^-1 r) in the final fit
  // The outlier test: studentized residual in sigma units (the observation against the fit
  // without it); a good one is chi-distributed with 2 dof. 0 when the others cannot check it.
  double outlier_test = 0.0;
  double ray_distance_mm = 0.0;      // distance of the predicted point to the measured ray
  std::string rejection;             // why it was not used (empty when used)
};

struct PointResult {
  std::string id;
  Eigen::Vector3d workpiece_xyz = Eigen::Vector3d::Zero();
  Eigen::Vector3d base_xyz = Eigen::Vector3d::Zero();
  Eigen::Matrix3d covariance = Eigen::Matrix3d::Zero();  // of base_xyz, mm^2
  double sigma_mm = 0.0;      // sqrt(trace(covariance)): RMS position error
  double three_sigma_mm = 0.0;
  int observations_used = 0;
};

struct Guidance {
  std::size_t point = 0;         // the locating point to image once more
  std::string id;
  double predicted_error_now_mm = 0.0;    // worst 3-sigma over the locating points now
  double predicted_error_after_mm = 0.0;  // and after one more image of `point`
};

struct SolveStats {
  int ransac_iterations = 0;
  int ransac_hypotheses = 0;
  int ransac_inliers = 0;
  int refine_iterations = 0;
  int outlier_rounds = 0;
  double time_us = 0.0;
};

struct SolveReport {
  SolveStatus status = SolveStatus::internal_error;
  std::string message;  // one line: the reason when not ok, a summary when ok
  SolveMethod method = SolveMethod::robust;
  Transform base_from_workpiece = Transform::Identity();
  KukaPose base_from_workpiece_kuka;
  // Covariance of (rotation vector of a left perturbation in the base frame [rad], translation
  // [mm]): base_from_workpiece = [Exp(dw) R, t + dt].
  Matrix6d covariance = Matrix6d::Zero();
  Vector6d sigma_kuka = Vector6d::Zero();  // x y z [mm], a b c [deg]
  double rms_px = 0.0;                     // over used observations
  double chi2 = 0.0;                       // sum of squared normalized residuals of used ones
  int dof = 0;
  double variance_factor = 0.0;            // chi2 / dof
  bool noise_model_consistent = true;
  bool covariance_inflated = false;
  double inlier_threshold_sigma = 0.0;     // outlier test threshold from the noise model
  // Robust residual scale relative to the noise model (median test statistic); >= 1. The
  // outlier threshold is inlier_threshold_sigma * residual_scale.
  double residual_scale = 1.0;
  std::vector<ObservationResult> observations;
  std::vector<PointResult> points;
  std::vector<PointResult> points_of_interest;
  double predicted_error_mm = 0.0;         // max 3-sigma over the locating points
  int worst_observation = -1;              // 0-based, the largest outlier_test (-1 none)
  std::optional<Guidance> guidance;
  SolveStats stats;
  bool ok() const noexcept { return status == SolveStatus::ok; }
};

// Never throws: every failure is a status with a message (an allocation failure is reported as
// internal_error). An observation whose pixel lies outside the image or cannot be undistorted is
// set aside with a reason and the solve goes on without it.
SolveReport solve_workpiece_pose(const SolveProblem& problem, const SolveOptions& options) noexcept;

// The result document (cellalign.result/1 plus our extensions). Throws only std::bad_alloc.
nlohmann::json result_to_json(const SolveReport& report, const SolveProblem& problem);

}  // namespace cellalign
