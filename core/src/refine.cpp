#include "refine.hpp"

#include <ceres/ceres.h>
#include <ceres/rotation.h>

namespace cellalign::detail {
namespace {

// Residual of one image, whitened:
//   X_base   = Exp(dw) * (R0 P) + t0 + dt          (left perturbation of the current estimate)
//   X_cam    = camera_from_base * X_base
//   (x, y)   = (X_cam.x / X_cam.z, X_cam.y / X_cam.z)
//   (xd, yd) = Brown–Conrady(x, y);  u = fx xd + skew yd + cx,  v = fy yd + cy
//   r        = W * ([u v] - measured)              with W^T W = Sigma^-1 of this observation
// so the sum of squared r is the negative log-likelihood under the noise model (eq. 8 of the
// paper, weighted). The perturbation is parameterized around R0 so that the solution and the
// covariance are taken in the same tangent space; Exp is exact for any dw, so one solve suffices.
struct WhitenedReprojection {
  WhitenedReprojection(const CameraModel& camera, const RefineObservation& obs, const Eigen::Vector3d& rotated_point,
                       const Eigen::Vector3d& t0)
      : camera_(camera), obs_(obs), rotated_point_(rotated_point), t0_(t0) {}

  template <typename T>
  bool operator()(const T* const delta, T* residual) const {
    const T p[3] = {T(rotated_point_.x()), T(rotated_point_.y()), T(rotated_point_.z())};
    T q[3];
    ceres::AngleAxisRotatePoint(delta, p, q);
    T xb[3] = {q[0] + T(t0_.x()) + delta[3], q[1] + T(t0_.y()) + delta[4], q[2] + T(t0_.z()) + delta[5]};
    const Eigen::Matrix3d& r = obs_.camera_from_base.linear();
    const Eigen::Vector3d& t = obs_.camera_from_base.translation();
    T xc[3];
    for (int i = 0; i < 3; ++i) xc[i] = T(r(i, 0)) * xb[0] + T(r(i, 1)) * xb[1] + T(r(i, 2)) * xb[2] + T(t(i));
    if (!(xc[2] > T(1e-9))) return false;
    T u, v;
    pixel_from_normalized_t(camera_, xc[0] / xc[2], xc[1] / xc[2], u, v);
    const T du = u - T(obs_.pixel.x());
    const T dv = v - T(obs_.pixel.y());
    residual[0] = T(obs_.whitening(0, 0)) * du + T(obs_.whitening(0, 1)) * dv;
    residual[1] = T(obs_.whitening(1, 0)) * du + T(obs_.whitening(1, 1)) * dv;
    return true;
  }

  const CameraModel& camera_;
  const RefineObservation& obs_;
  Eigen::Vector3d rotated_point_;
  Eigen::Vector3d t0_;
};

}  // namespace

RefineResult refine_reprojection(const CameraModel& camera, std::span<const RefineObservation> observations,
                                 const Transform& initial, int max_iterations) {
  RefineResult result;
  result.base_from_workpiece = initial;
  if (observations.empty()) return result;

  // A point behind a camera at the start cannot be evaluated; say so instead of letting the
  // minimizer fail (and log) on its first step.
  for (const RefineObservation& obs : observations)
    if (!((obs.camera_from_base * (initial * obs.point_workpiece)).z() > 1e-9)) return result;

  double delta[6] = {0, 0, 0, 0, 0, 0};
  ceres::Problem::Options problem_options;
  problem_options.enable_fast_removal = false;
  ceres::Problem problem(problem_options);
  const Eigen::Matrix3d r0 = initial.linear();
  const Eigen::Vector3d t0 = initial.translation();
  for (const RefineObservation& obs : observations) {
    auto* cost = new ceres::AutoDiffCostFunction<WhitenedReprojection, 2, 6>(
        new WhitenedReprojection(camera, obs, r0 * obs.point_workpiece, t0));
    problem.AddResidualBlock(cost, nullptr, delta);
  }
  ceres::Solver::Options options;
  options.linear_solver_type = ceres::DENSE_QR;
  options.max_num_iterations = max_iterations;
  options.minimizer_progress_to_stdout = false;
  options.logging_type = ceres::SILENT;
  options.num_threads = 1;
  options.function_tolerance = 1e-12;
  options.gradient_tolerance = 1e-14;
  options.parameter_tolerance = 1e-12;
  ceres::Solver::Summary summary;
  ceres::Solve(options, &problem, &summary);

  const Eigen::Vector3d dw(delta[0], delta[1], delta[2]);
  const Eigen::Vector3d dt(delta[3], delta[4], delta[5]);
  result.base_from_workpiece = make_transform(so3_exp(dw) * r0, t0 + dt);
  result.iterations = static_cast<int>(summary.iterations.size());
  result.usable = summary.IsSolutionUsable();
  result.cost = summary.final_cost;
  return result;
}

}  // namespace cellalign::detail
