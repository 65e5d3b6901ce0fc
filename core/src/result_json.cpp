#include "cellalign/solver.hpp"

namespace cellalign {
namespace {

nlohmann::json vec(const Eigen::VectorXd& v) {
  nlohmann::json a = nlohmann::json::array();
  for (Eigen::Index i = 0; i < v.size(); ++i) a.push_back(v(i));
  return a;
}

nlohmann::json mat(const Eigen::MatrixXd& m) {
  nlohmann::json rows = nlohmann::json::array();
  for (Eigen::Index r = 0; r < m.rows(); ++r) rows.push_back(vec(m.row(r).transpose()));
  return rows;
}

nlohmann::json point_json(const PointResult& p) {
  return {{"id", p.id},
          {"workpiece_xyz", vec(p.workpiece_xyz)},
          {"base_xyz", vec(p.base_xyz)},
          {"covariance_mm2", mat(p.covariance)},
          {"sigma_mm", p.sigma_mm},
          {"predicted_error_3sigma_mm", p.three_sigma_mm},
          {"observations_used", p.observations_used}};
}

}  // namespace

nlohmann::json result_to_json(const SolveReport& report, const SolveProblem& problem) {
  nlohmann::json j;
  j["format"] = kResultFormat;
  j["status"] = to_string(report.status);
  j["message"] = report.message;
  j["method"] = report.method == SolveMethod::paper ? "paper" : "robust";
  j["base_from_workpiece"] = matrix_to_json(report.base_from_workpiece.matrix());
  // With a rail the solve works in the rail's world frame (docs/session-format.md).
  j["frame"] = problem.frame;
  const KukaPose& k = report.base_from_workpiece_kuka;
  j["base_from_workpiece_kuka"] = {{"x", k.x}, {"y", k.y}, {"z", k.z}, {"a", k.a}, {"b", k.b}, {"c", k.c}};
  j["rms_px"] = report.rms_px;
  nlohmann::json obs = nlohmann::json::array();
  for (const ObservationResult& o : report.observations) {
    nlohmann::json e = {{"index", o.index},
                        {"used", o.used},
                        {"residual_px", o.residual_norm_px},
                        {"residual_uv_px", vec(o.residual_px)},
                        {"normalized_residual", std::isfinite(o.normalized_residual) ? nlohmann::json(o.normalized_residual) : nlohmann::json()},
                        {"outlier_test_sigma", std::isfinite(o.outlier_test) ? nlohmann::json(o.outlier_test) : nlohmann::json()},
                        {"ray_distance_mm", o.ray_distance_mm}};
    if (o.index < problem.observations.size()) {
      const std::size_t p = problem.observations[o.index].point;
      e["point"] = p < problem.point_ids.size() ? problem.point_ids[p] : "P" + std::to_string(p + 1);
    }
    if (!o.used) e["rejection"] = o.rejection;
    obs.push_back(e);
  }
  j["observations"] = obs;
  const Vector6d& s = report.sigma_kuka;
  j["uncertainty"] = {
      {"sigma_kuka", {{"x", s(0)}, {"y", s(1)}, {"z", s(2)}, {"a", s(3)}, {"b", s(4)}, {"c", s(5)}}},
      {"covariance", mat(report.covariance)},
      {"covariance_parameters", "rotation vector of a left perturbation in the base frame [rad], translation [mm]"},
      {"predicted_error_3sigma_mm", report.predicted_error_mm},
      {"chi2", report.chi2},
      {"dof", report.dof},
      {"variance_factor", report.variance_factor},
      {"noise_model_consistent", report.noise_model_consistent},
      {"covariance_inflated", report.covariance_inflated},
      {"inlier_threshold_sigma", report.inlier_threshold_sigma},
      {"residual_scale", report.residual_scale}};
  nlohmann::json points = nlohmann::json::array();
  for (const PointResult& p : report.points) points.push_back(point_json(p));
  j["points"] = points;
  nlohmann::json poi = nlohmann::json::array();
  for (const PointResult& p : report.points_of_interest) poi.push_back(point_json(p));
  j["points_of_interest"] = poi;
  j["worst_observation"] = report.worst_observation >= 0 ? nlohmann::json(report.worst_observation) : nlohmann::json();
  if (report.guidance) {
    j["guidance"] = {{"image_again", report.guidance->id},
                     {"point_index", report.guidance->point},
                     {"predicted_error_now_mm", report.guidance->predicted_error_now_mm},
                     {"predicted_error_after_mm", report.guidance->predicted_error_after_mm}};
  }
  j["stats"] = {{"ransac_iterations", report.stats.ransac_iterations},
                {"ransac_hypotheses", report.stats.ransac_hypotheses},
                {"ransac_inliers", report.stats.ransac_inliers},
                {"refine_iterations", report.stats.refine_iterations},
                {"outlier_rounds", report.stats.outlier_rounds},
                {"time_us", report.stats.time_us}};
  return j;
}

}  // namespace cellalign
