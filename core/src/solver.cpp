#include "cellalign/solver.hpp"

#include "cellalign/minimal_solvers.hpp"
#include "refine.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/SVD>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <map>
#include <cmath>
#include <numeric>
#include <random>
#include <set>

namespace cellalign {

const char* to_string(SolveStatus status) noexcept {
  switch (status) {
    case SolveStatus::ok: return "ok";
    case SolveStatus::invalid_input: return "invalid_input";
    case SolveStatus::too_few_observations: return "too_few_observations";
    case SolveStatus::too_few_points: return "too_few_points";
    case SolveStatus::points_collinear: return "points_collinear";
    case SolveStatus::single_pose: return "single_pose";
    case SolveStatus::no_consensus: return "no_consensus";
    case SolveStatus::degenerate_geometry: return "degenerate_geometry";
    case SolveStatus::internal_error: return "internal_error";
  }
  return "unknown";
}

SolveProblem solve_problem_from_session(const Session& session) {
  SolveProblem problem;
  if (session.rail) problem.frame = "rail_world";
  problem.camera = session.camera;
  problem.camera_from_flange = session.camera_from_flange;
  for (const LocatingPoint& p : session.points) {
    problem.points.push_back(p.xyz);
    problem.point_ids.push_back(p.id);
  }
  for (std::size_t k = 0; k < session.observations.size(); ++k) {
    const Observation& o = session.observations[k];
    const std::string path = "observations[" + std::to_string(k) + "]";
    SolveObservation s;
    s.point = o.point;
    if (o.pixel) {
      s.pixel = *o.pixel;
    } else {
      s.set_aside_reason = "no detected centre: the image was not detected (or detection refused it)";
    }
    s.weight = o.weight.value_or(1.0);
    s.base_from_flange = o.base_from_flange;
    if (session.rail) {
      if (!o.external_axis) throw FormatError(path + ".external_axis", "missing (the robot is on a rail)");
      // world_from_flange = Translation(direction * e) * world_from_base_at_zero * base_from_flange
      Transform world_from_base = session.rail->world_from_base_at_zero;
      world_from_base.pretranslate(session.rail->direction * *o.external_axis);
      s.base_from_flange = world_from_base * o.base_from_flange;
    }
    problem.observations.push_back(s);
  }
  return problem;
}

namespace {

using Clock = std::chrono::steady_clock;

// The id of locating point i, or its 1-based number when the problem carries no ids.
std::string point_name(const SolveProblem& problem, std::size_t i) {
  return i < problem.point_ids.size() ? problem.point_ids[i] : "P" + std::to_string(i + 1);
}

// Everything the estimators need about one observation, precomputed once.
struct Prepared {
  Ray ray;                           // base frame
  Eigen::Vector3d flange_origin;     // base frame
  Eigen::Matrix3d flange_from_base_r;
  Transform camera_from_base;
  Eigen::Vector3d e1, e2;            // orthonormal basis perpendicular to the ray
  Eigen::Vector2d normalized;        // undistorted normalized coordinates
  std::size_t point = 0;
  double weight = 1.0;
};

struct NoiseTerms {
  double pixel_sigma_mm_per_depth;  // pixel sigma / focal length
  double position_var;              // mm^2
  double orientation_var;           // rad^2
  double pixel_var;                 // px^2
};

NoiseTerms noise_terms(const NoiseModel& noise, const CameraModel& camera) {
  const double f = 0.5 * (camera.fx + camera.fy);
  const double so = deg_to_rad(noise.robot_orientation_sigma_deg);
  return {noise.pixel_sigma_px / f, noise.robot_position_sigma_mm * noise.robot_position_sigma_mm, so * so,
          noise.pixel_sigma_px * noise.pixel_sigma_px};
}

// Squared normalized distance of the predicted point X to the ray of `p`, infinity behind the
// camera. Per axis across the ray the noise is: robot position sigma, robot orientation sigma
// times the lever from the flange origin to the point, and pixel sigma times depth / focal.
double ray_chi2(const Prepared& p, const Eigen::Vector3d& x, const NoiseTerms& n) {
  const Eigen::Vector3d v = x - p.ray.origin;
  const double depth = v.dot(p.ray.direction);
  if (!(depth > 0.0)) return std::numeric_limits<double>::infinity();
  const double lateral2 = std::max(0.0, v.squaredNorm() - depth * depth);
  const double lever2 = (x - p.flange_origin).squaredNorm();
  const double pix = n.pixel_sigma_mm_per_depth * depth;
  const double var = n.position_var + n.orientation_var * lever2 + pix * pix;
  return p.weight * lateral2 / var;
}

// Pixel covariance of one observation at the current estimate: pixel noise plus the robot pose
// noise through the projection. With p_f = flange_from_base X, a pose error [R Exp(w), t + d]
// moves p_f by (p_f x w) - R^T d, so J_robot = J_pix(X_cam) * R_cf * [ [p_f]x , -R^T ].
struct PixelPrediction {
  bool valid = false;
  Eigen::Vector2d pixel;
  Eigen::Matrix<double, 2, 3> d_pixel_d_cam;  // Jacobian wrt the point in the camera frame
  Eigen::Vector3d cam;
};

PixelPrediction predict_pixel(const CameraModel& camera, const Transform& camera_from_base, const Eigen::Vector3d& x) {
  PixelPrediction out;
  out.cam = camera_from_base * x;
  if (!(out.cam.z() > 1e-9)) return out;
  const Eigen::Vector2d n(out.cam.x() / out.cam.z(), out.cam.y() / out.cam.z());
  out.pixel = pixel_from_normalized(camera, n);
  const Eigen::Matrix2d jd = pixel_from_normalized_jacobian(camera, n);
  Eigen::Matrix<double, 2, 3> jn;
  const double iz = 1.0 / out.cam.z();
  jn << iz, 0, -n.x() * iz, 0, iz, -n.y() * iz;
  out.d_pixel_d_cam = jd * jn;
  out.valid = out.pixel.allFinite();
  return out;
}

Eigen::Matrix3d skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d s;
  s << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return s;
}

struct Linearized {
  bool valid = false;
  Eigen::Vector2d residual;               // measured - predicted
  Eigen::Matrix2d covariance;             // of the residual
  Eigen::Matrix2d whitening;              // W^T W = covariance^-1
  Eigen::Matrix<double, 2, 6> jacobian;   // of the predicted pixel wrt (dw, dt) of the pose
};

Linearized linearize(const SolveProblem& problem, const Prepared& p, const SolveObservation& obs,
                     const Transform& base_from_workpiece, const NoiseTerms& n) {
  Linearized out;
  const Eigen::Vector3d rp = base_from_workpiece.linear() * problem.points[obs.point];
  const Eigen::Vector3d x = rp + base_from_workpiece.translation();
  const PixelPrediction pred = predict_pixel(problem.camera, p.camera_from_base, x);
  if (!pred.valid) return out;
  out.residual = obs.pixel - pred.pixel;
  const Eigen::Matrix<double, 2, 3> d_base = pred.d_pixel_d_cam * p.camera_from_base.linear();
  out.jacobian.leftCols<3>() = -d_base * skew(rp);
  out.jacobian.rightCols<3>() = d_base;
  const Eigen::Vector3d p_flange = p.flange_from_base_r * (x - p.flange_origin);
  const Eigen::Matrix<double, 2, 3> d_flange = pred.d_pixel_d_cam * problem.camera_from_flange.linear();
  const Eigen::Matrix<double, 2, 3> j_rot = d_flange * skew(p_flange);
  const Eigen::Matrix<double, 2, 3> j_pos = -d_flange * p.flange_from_base_r;
  out.covariance = n.pixel_var * Eigen::Matrix2d::Identity() + n.orientation_var * j_rot * j_rot.transpose() +
                   n.position_var * j_pos * j_pos.transpose();
  out.covariance /= p.weight;
  const Eigen::LLT<Eigen::Matrix2d> llt(out.covariance);
  if (llt.info() != Eigen::Success) return out;
  // Sigma = L L^T  ->  Sigma^-1 = L^-T L^-1, so W = L^-1.
  out.whitening = llt.matrixL().solve(Eigen::Matrix2d::Identity());
  out.valid = out.residual.allFinite() && out.whitening.allFinite();
  return out;
}

// Chi-square quantile by the Wilson–Hilferty approximation (good to ~1 % for dof >= 2); the
// normal quantile by bisection on erfc (called once per solve).
double chi2_quantile(double dof, double p) {
  double lo = -10, hi = 10;
  for (int i = 0; i < 100; ++i) {
    const double mid = 0.5 * (lo + hi);
    const double cdf = 0.5 * std::erfc(-mid / std::sqrt(2.0));
    (cdf < p ? lo : hi) = mid;
  }
  const double z = 0.5 * (lo + hi);
  const double a = 2.0 / (9.0 * dof);
  const double c = 1.0 - a + z * std::sqrt(a);
  return dof * c * c * c;
}

bool prepare(const SolveProblem& problem, std::vector<Prepared>& prepared, std::string& why) {
  prepared.clear();
  prepared.reserve(problem.observations.size());
  const Transform flange_from_camera = problem.camera_from_flange.inverse();
  for (std::size_t k = 0; k < problem.observations.size(); ++k) {
    const SolveObservation& o = problem.observations[k];
    if (o.point >= problem.points.size()) {
      why = "observation " + std::to_string(k) + " refers to locating point " + std::to_string(o.point) +
            " of " + std::to_string(problem.points.size());
      return false;
    }
    if (!o.pixel.allFinite() || !o.base_from_flange.matrix().allFinite() || !(o.weight > 0.0) ||
        !std::isfinite(o.weight)) {
      why = "observation " + std::to_string(k) + " has a non-finite pixel, pose or weight";
      return false;
    }
    const UndistortReport u = undistort_pixel(problem.camera, o.pixel);
    if (!u.converged) {
      why = "observation " + std::to_string(k) + ": pixel (" + std::to_string(o.pixel.x()) + ", " +
            std::to_string(o.pixel.y()) + ") cannot be undistorted with this camera model";
      return false;
    }
    Prepared p;
    const Transform base_from_camera = o.base_from_flange * flange_from_camera;
    p.camera_from_base = base_from_camera.inverse();
    p.ray.origin = base_from_camera.translation();
    p.ray.direction = (base_from_camera.linear() * Eigen::Vector3d(u.normalized.x(), u.normalized.y(), 1.0)).normalized();
    p.flange_origin = o.base_from_flange.translation();
    p.flange_from_base_r = o.base_from_flange.linear().transpose();
    p.e1 = p.ray.direction.unitOrthogonal();
    p.e2 = p.ray.direction.cross(p.e1);
    p.normalized = u.normalized;
    p.point = o.point;
    p.weight = o.weight;
    prepared.push_back(p);
  }
  return true;
}

// Gauss–Newton on the normalized ray distances of `subset` (the LO step of LO-RANSAC and the
// polish of minimal solutions). Residual r = [e1 e2]^T (X - o) / sigma, X = Exp(dw) R P + t + dt,
// dX/d(dw, dt) = [ -[R P]x , I ].
Transform refine_ray_distance(const SolveProblem& problem, const std::vector<Prepared>& prep,
                              const std::vector<std::size_t>& subset, Transform t, const NoiseTerms& n, int iterations) {
  for (int it = 0; it < iterations; ++it) {
    Matrix6d h = Matrix6d::Zero();
    Vector6d g = Vector6d::Zero();
    for (std::size_t k : subset) {
      const Prepared& p = prep[k];
      const Eigen::Vector3d rp = t.linear() * problem.points[p.point];
      const Eigen::Vector3d x = rp + t.translation();
      const Eigen::Vector3d v = x - p.ray.origin;
      const double depth = std::max(v.dot(p.ray.direction), 1.0);
      const double pix = n.pixel_sigma_mm_per_depth * depth;
      const double var = (n.position_var + n.orientation_var * (x - p.flange_origin).squaredNorm() + pix * pix) / p.weight;
      const double inv_sigma = 1.0 / std::sqrt(var);
      Eigen::Matrix<double, 2, 3> b;
      b.row(0) = p.e1.transpose() * inv_sigma;
      b.row(1) = p.e2.transpose() * inv_sigma;
      const Eigen::Vector2d r = b * v;
      Eigen::Matrix<double, 2, 6> j;
      j.leftCols<3>() = -b * skew(rp);
      j.rightCols<3>() = b;
      h.noalias() += j.transpose() * j;
      g.noalias() += j.transpose() * r;
    }
    const Eigen::LDLT<Matrix6d> ldlt(h);
    if (ldlt.info() != Eigen::Success) break;
    const Vector6d d = -ldlt.solve(g);
    if (!d.allFinite()) break;
    t = make_transform(so3_exp(d.head<3>()) * t.linear(), t.translation() + d.tail<3>());
    if (d.head<3>().norm() < 1e-12 && d.tail<3>().norm() < 1e-9) break;
  }
  return t;
}

struct Scored {
  Transform pose = Transform::Identity();
  double cost = std::numeric_limits<double>::infinity();
  std::vector<std::size_t> inliers;
};

void score(const SolveProblem& problem, const std::vector<Prepared>& prep, const Transform& t, const NoiseTerms& n,
           double threshold2, Scored& out) {
  out.pose = t;
  out.cost = 0.0;
  out.inliers.clear();
  for (std::size_t k = 0; k < prep.size(); ++k) {
    const double e2 = ray_chi2(prep[k], t * problem.points[prep[k].point], n);
    if (e2 < threshold2) {
      out.cost += e2;
      out.inliers.push_back(k);
    } else {
      out.cost += threshold2;
    }
  }
}

std::size_t distinct_points(const std::vector<Prepared>& prep, const std::vector<std::size_t>& subset) {
  std::set<std::size_t> s;
  for (std::size_t k : subset) s.insert(prep[k].point);
  return s.size();
}

// Ratio of the second to the first singular value of the centred point set (0 = collinear).
double collinearity(const SolveProblem& problem, const std::set<std::size_t>& points) {
  if (points.size() < 3) return 0.0;
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (std::size_t i : points) mean += problem.points[i];
  mean /= static_cast<double>(points.size());
  Eigen::Matrix3d c = Eigen::Matrix3d::Zero();
  for (std::size_t i : points) c += (problem.points[i] - mean) * (problem.points[i] - mean).transpose();
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(c);
  const Eigen::Vector3d ev = es.eigenvalues().cwiseMax(0.0);  // ascending
  if (!(ev(2) > 0.0)) return 0.0;
  return std::sqrt(ev(1) / ev(2));
}

struct RansacResult {
  bool found = false;
  Scored best;
  int iterations = 0;
  int hypotheses = 0;
};

RansacResult lo_ransac(const SolveProblem& problem, const std::vector<Prepared>& prep, const SolveOptions& options,
                       const NoiseTerms& n, double threshold2) {
  RansacResult result;
  const std::size_t count = prep.size();
  std::mt19937_64 rng(options.seed);
  std::array<Transform, 8> solutions;
  Scored candidate;

  auto consider = [&](const Transform& t) {
    ++result.hypotheses;
    score(problem, prep, t, n, threshold2, candidate);
    if (candidate.cost >= result.best.cost) return;
    // Local optimization: refit on everything within a loose threshold that shrinks to the
    // real one, rescoring each time. A minimal sample from noisy rays extrapolates poorly to far
    // points (here: weak depth, nearly parallel rays), so the true inliers of a good hypothesis
    // can sit beyond the threshold until the pose has been refit on more than the sample.
    Scored current = candidate;
    Scored loose;
    for (double factor : {1e12, 16.0, 4.0, 1.0, 1.0}) {
      score(problem, prep, current.pose, n, factor * threshold2, loose);
      if (loose.inliers.size() < 3) continue;
      const Transform refit = refine_ray_distance(problem, prep, loose.inliers, current.pose, n, 4);
      Scored next;
      score(problem, prep, refit, n, threshold2, next);
      if (next.cost < current.cost - 1e-9) current = std::move(next);
    }
    result.best = std::move(current);
    result.found = true;
  };

  // Closed-form initializer first: cheap, and exact on points imaged several times.
  {
    std::vector<Ray> rays;
    std::vector<std::size_t> point_of_ray;
    for (const Prepared& p : prep) {
      rays.push_back(p.ray);
      point_of_ray.push_back(p.point);
    }
    if (auto t = solve_from_ray_intersections(rays, point_of_ray, problem.points)) consider(*t);
  }

  // Samples are three distinct, non-collinear points first, then one image of each, so a point
  // imaged many times does not crowd the others out of the samples.
  std::vector<std::vector<std::size_t>> by_point(problem.points.size());
  for (std::size_t k = 0; k < count; ++k) by_point[prep[k].point].push_back(k);
  std::vector<std::size_t> seen;
  for (std::size_t i = 0; i < by_point.size(); ++i)
    if (!by_point[i].empty()) seen.push_back(i);
  if (seen.size() < 3) return result;
  std::uniform_int_distribution<std::size_t> pick_point(0, seen.size() - 1);
  auto pick_image = [&](std::size_t point) {
    const std::vector<std::size_t>& images = by_point[point];
    return images[std::uniform_int_distribution<std::size_t>(0, images.size() - 1)(rng)];
  };

  int needed = options.ransac_max_iterations;
  for (int it = 0; it < options.ransac_max_iterations && it < needed; ++it) {
    ++result.iterations;
    std::size_t pa = 0, pb = 0, pc = 0;
    bool ok = false;
    for (int attempt = 0; attempt < 100 && !ok; ++attempt) {
      pa = seen[pick_point(rng)];
      pb = seen[pick_point(rng)];
      pc = seen[pick_point(rng)];
      if (pa == pb || pa == pc || pb == pc) continue;
      const Eigen::Vector3d u = problem.points[pb] - problem.points[pa];
      const Eigen::Vector3d v = problem.points[pc] - problem.points[pa];
      ok = u.cross(v).norm() > 1e-3 * u.norm() * v.norm();
    }
    if (!ok) continue;
    const std::size_t a = pick_image(pa), b = pick_image(pb), c = pick_image(pc);
    const int ns = solve_generalized_p3p({prep[a].ray, prep[b].ray, prep[c].ray},
                                         {problem.points[prep[a].point], problem.points[prep[b].point],
                                          problem.points[prep[c].point]},
                                         solutions);
    for (int s = 0; s < ns; ++s) consider(solutions[static_cast<std::size_t>(s)]);
    // A hypothesis that every observation agrees with ends the search: a wrong branch cannot
    // explain all rays within the noise. Otherwise sample at least the minimum, then as many as
    // the inlier ratio asks for the confidence.
    if (result.found && result.best.inliers.size() == count) break;
    if (result.found && it + 1 >= options.ransac_min_iterations) {
      const double w = static_cast<double>(result.best.inliers.size()) / static_cast<double>(count);
      const double w3 = w * w * w;
      if (w3 >= 1.0 - 1e-12) {
        needed = it + 1;
      } else if (w3 > 0.0) {
        const double k = std::log(1.0 - options.ransac_confidence) / std::log(1.0 - w3);
        needed = static_cast<int>(std::min<double>(options.ransac_max_iterations, std::ceil(k)));
      }
    }
  }
  return result;
}

// Paper's reliability score (eq. 9 as read in NOTES.md): per point, intersect the rays of its
// images; each image scores the distance of its ray to that intersection. Points with one image
// score 0 (they cannot be judged that way).
std::vector<double> paper_scores(const std::vector<Prepared>& prep, const std::vector<std::size_t>& subset) {
  std::vector<double> scores(prep.size(), 0.0);
  std::map<std::size_t, std::vector<std::size_t>> by_point;
  for (std::size_t k : subset) by_point[prep[k].point].push_back(k);
  for (const auto& [point, members] : by_point) {
    if (members.size() < 2) continue;
    std::vector<Ray> rays;
    for (std::size_t k : members) rays.push_back(prep[k].ray);
    const auto x = intersect_rays(rays);
    if (!x) continue;
    for (std::size_t k : members) {
      const Eigen::Vector3d v = *x - prep[k].ray.origin;
      scores[k] = (v - v.dot(prep[k].ray.direction) * prep[k].ray.direction).norm();
    }
  }
  return scores;
}

std::vector<std::size_t> trim_by_paper_score(const std::vector<Prepared>& prep, const std::vector<Linearized>& lin,
                                             const std::vector<std::size_t>& subset, double keep_fraction,
                                             SolveOptions::TrimScore how, SolveOptions::TrimScope scope) {
  std::vector<double> scores;
  if (how == SolveOptions::TrimScore::ray_distance) {
    scores = paper_scores(prep, subset);
  } else {
    scores.assign(prep.size(), 0.0);
    for (std::size_t k : subset)
      scores[k] = lin[k].valid ? lin[k].residual.norm() : std::numeric_limits<double>::infinity();
  }
  const auto best_first = [&](std::size_t x, std::size_t y) { return scores[x] < scores[y]; };
  const auto kept_of = [&](std::size_t n, std::size_t at_least) {
    return std::max<std::size_t>(at_least, static_cast<std::size_t>(std::floor(keep_fraction * static_cast<double>(n) + 1e-9)));
  };
  std::vector<std::size_t> order;
  if (scope == SolveOptions::TrimScope::global) {
    order = subset;
    std::stable_sort(order.begin(), order.end(), best_first);
    if (const std::size_t keep = kept_of(subset.size(), 4); keep < order.size()) order.resize(keep);
  } else {
    std::vector<std::size_t> points;
    points.reserve(subset.size());
    for (std::size_t k : subset) points.push_back(prep[k].point);
    std::sort(points.begin(), points.end());
    points.erase(std::unique(points.begin(), points.end()), points.end());
    for (std::size_t p : points) {
      std::vector<std::size_t> of_point;
      for (std::size_t k : subset)
        if (prep[k].point == p) of_point.push_back(k);
      std::stable_sort(of_point.begin(), of_point.end(), best_first);
      of_point.resize(std::min(of_point.size(), kept_of(of_point.size(), 1)));
      order.insert(order.end(), of_point.begin(), of_point.end());
    }
  }
  std::sort(order.begin(), order.end());
  return order;
}

detail::RefineResult refine_subset(const SolveProblem& problem, const std::vector<Prepared>& prep,
                                   const std::vector<Linearized>& lin, const std::vector<std::size_t>& subset,
                                   const Transform& initial, bool whiten) {
  std::vector<detail::RefineObservation> obs;
  obs.reserve(subset.size());
  for (std::size_t k : subset) {
    detail::RefineObservation r;
    r.point_workpiece = problem.points[prep[k].point];
    r.camera_from_base = prep[k].camera_from_base;
    r.pixel = problem.observations[k].pixel;
    r.whitening = whiten && lin[k].valid ? lin[k].whitening : Eigen::Matrix2d::Identity();
    obs.push_back(r);
  }
  return detail::refine_reprojection(problem.camera, obs, initial, 100);
}

void linearize_all(const SolveProblem& problem, const std::vector<Prepared>& prep, const Transform& t,
                   const NoiseTerms& n, std::vector<Linearized>& lin) {
  lin.resize(prep.size());
  for (std::size_t k = 0; k < prep.size(); ++k)
    lin[k] = linearize(problem, prep[k], problem.observations[k], t, n);
}

double worst_three_sigma(const Matrix6d& cov, const Transform& t, const std::vector<Eigen::Vector3d>& points) {
  double worst = 0.0;
  for (const Eigen::Vector3d& p : points) {
    Eigen::Matrix<double, 3, 6> j;
    j.leftCols<3>() = -skew(t.linear() * p);
    j.rightCols<3>() = Eigen::Matrix3d::Identity();
    worst = std::max(worst, 3.0 * std::sqrt((j * cov * j.transpose()).trace()));
  }
  return worst;
}

PointResult point_result(const std::string& id, const Eigen::Vector3d& p, const Transform& t, const Matrix6d& cov) {
  PointResult r;
  r.id = id;
  r.workpiece_xyz = p;
  r.base_xyz = t * p;
  Eigen::Matrix<double, 3, 6> j;
  j.leftCols<3>() = -skew(t.linear() * p);
  j.rightCols<3>() = Eigen::Matrix3d::Identity();
  r.covariance = j * cov * j.transpose();
  r.sigma_mm = std::sqrt(std::max(0.0, r.covariance.trace()));
  r.three_sigma_mm = 3.0 * r.sigma_mm;
  return r;
}

// Covariance of KUKA x y z a b c by central differences of the conversion.
Vector6d kuka_sigma(const Transform& t, const Matrix6d& cov) {
  Eigen::Matrix<double, 6, 6> j;
  for (int i = 0; i < 6; ++i) {
    const double h = i < 3 ? 1e-7 : 1e-5;
    Vector6d d = Vector6d::Zero();
    d(i) = h;
    const Transform tp = make_transform(so3_exp(d.head<3>()) * t.linear(), t.translation() + d.tail<3>());
    const Transform tm = make_transform(so3_exp(-d.head<3>()) * t.linear(), t.translation() - d.tail<3>());
    const KukaPose kp = kuka_from_transform(tp);
    const KukaPose km = kuka_from_transform(tm);
    j(0, i) = (kp.x - km.x) / (2 * h);
    j(1, i) = (kp.y - km.y) / (2 * h);
    j(2, i) = (kp.z - km.z) / (2 * h);
    j(3, i) = wrap_degrees(kp.a - km.a) / (2 * h);
    j(4, i) = wrap_degrees(kp.b - km.b) / (2 * h);
    j(5, i) = wrap_degrees(kp.c - km.c) / (2 * h);
  }
  const Matrix6d c = j * cov * j.transpose();
  return c.diagonal().cwiseMax(0.0).cwiseSqrt();
}

// Outlier test statistic of every observation against the fit on `used`, chi-square with 2 dof
// for a good one. In whitened form (r = W residual, A = W J, N = sum over used of A^T A):
//   used k:      r^T (I - A N^-1 A^T)^-1 r   (studentized: the fit includes k)
//   not used k:  r^T (I + A N^-1 A^T)^-1 r   (predictive: the fit excludes k)
// Both equal the statistic of k against the fit without k (exact for linear least squares).
// An observation the others cannot check (I - H nearly singular) gets 0: it cannot be judged.
// Information matrix of the pose from the whitened Jacobians of `subset` (invalid ones skipped).
Matrix6d information_of(const std::vector<Linearized>& lin, const std::vector<std::size_t>& subset) {
  Matrix6d info = Matrix6d::Zero();
  for (std::size_t k : subset) {
    if (!lin[k].valid) continue;
    const Eigen::Matrix<double, 2, 6> wj = lin[k].whitening * lin[k].jacobian;
    info.noalias() += wj.transpose() * wj;
  }
  return info;
}

std::vector<double> outlier_statistics(const std::vector<Linearized>& lin, const std::vector<std::size_t>& used,
                                       std::size_t count) {
  std::vector<double> stat(count, std::numeric_limits<double>::infinity());
  const Eigen::LDLT<Matrix6d> ldlt(information_of(lin, used));
  if (ldlt.info() != Eigen::Success) return stat;
  std::vector<char> is_used(count, 0);
  for (std::size_t k : used) is_used[k] = 1;
  for (std::size_t k = 0; k < count; ++k) {
    if (!lin[k].valid) continue;
    const Eigen::Matrix<double, 2, 6> a = lin[k].whitening * lin[k].jacobian;
    const Eigen::Vector2d r = lin[k].whitening * lin[k].residual;
    const Eigen::Matrix2d h = a * ldlt.solve(a.transpose());
    const Eigen::Matrix2d m = is_used[k] ? Eigen::Matrix2d(Eigen::Matrix2d::Identity() - h)
                                         : Eigen::Matrix2d(Eigen::Matrix2d::Identity() + h);
    if (is_used[k] && m.determinant() < 1e-6) {
      stat[k] = 0.0;
      continue;
    }
    stat[k] = r.dot(m.inverse() * r);
  }
  return stat;
}

// The worst predicted 3-sigma point error of the fit on `subset` linearized in `lin` (infinity
// when the subset does not determine the pose).
double subset_worst_three_sigma(const std::vector<Linearized>& lin, const std::vector<std::size_t>& subset, const Transform& pose,
                                const std::vector<Eigen::Vector3d>& points) {
  const Eigen::LDLT<Matrix6d> ldlt(information_of(lin, subset));
  if (ldlt.info() != Eigen::Success || !(ldlt.vectorD().minCoeff() > 1e-12 * ldlt.vectorD().maxCoeff()))
    return std::numeric_limits<double>::infinity();
  return worst_three_sigma(ldlt.solve(Matrix6d::Identity()), pose, points);
}

// Baarda's order: the global model test before the tests of single observations. Rejections
// are undone when the fit on every observation is consistent with the noise model (its
// chi-square, 2 N - 6 dof, within the 1 - false_alarm quantile) and either
//   - every observation passes its own test at that fit's pose (the rejection was made at a
//     pose the rejected observation no longer pulled, which a weak geometry lets drift), or
//   - the rejected observations carry the geometry: without them the predicted worst 3-sigma
//     is more than kCarriesGeometry times the fit with them. A good observation fails its own
//     test by chance at the false-alarm rate (1e-3); when the others alone are a weak geometry
//     (one image per point, poses far from the nominal ones) their fit drifts far: seen in the
//     bench, one good image rejected and the other five solved 3.4 degrees off.
// The global test alone lacks the power to see one moderate error among many (a centre 30 px
// off among 24 images), and such an error does not carry the geometry, so it stays rejected.
void keep_all_when_globally_consistent(const SolveProblem& problem, const std::vector<Prepared>& prep, const NoiseTerms& n,
                                       const std::vector<std::size_t>& all, double false_alarm, double limit2, Transform& pose,
                                       std::vector<std::size_t>& used, std::vector<Linearized>& lin, SolveReport& report) {
  constexpr double kCarriesGeometry = 3.0;
  // An observation that cannot be linearized at this pose (behind the camera) would enter the
  // refinement unwhitened: no second look then.
  for (std::size_t k : all)
    if (!lin[k].valid) return;
  const detail::RefineResult r = refine_subset(problem, prep, lin, all, pose, true);
  report.stats.refine_iterations += r.iterations;
  if (!r.usable) return;
  std::vector<Linearized> lin_all;
  linearize_all(problem, prep, r.base_from_workpiece, n, lin_all);
  double chi2 = 0.0;
  for (std::size_t k : all) {
    if (!lin_all[k].valid) return;
    chi2 += (lin_all[k].whitening * lin_all[k].residual).squaredNorm();
  }
  const double dof = 2.0 * static_cast<double>(all.size()) - 6.0;
  if (!(dof > 0) || chi2 > chi2_quantile(dof, 1.0 - false_alarm)) return;
  const std::vector<double> stat = outlier_statistics(lin_all, all, all.size());
  const bool each_passes = std::all_of(all.begin(), all.end(), [&](std::size_t k) { return stat[k] <= limit2; });
  if (!each_passes) {
    const double with_all = subset_worst_three_sigma(lin_all, all, r.base_from_workpiece, problem.points);
    const double without = subset_worst_three_sigma(lin, used, pose, problem.points);
    if (!(without > kCarriesGeometry * with_all)) return;
  }
  pose = r.base_from_workpiece;
  used = all;
  lin = std::move(lin_all);
}

SolveReport fail(SolveReport report, SolveStatus status, std::string message) {
  report.status = status;
  report.message = std::move(message);
  return report;
}

SolveReport solve_valid(const SolveProblem& problem, const SolveOptions& options) {
  const auto start = Clock::now();
  SolveReport report;
  report.method = options.method;
  const std::size_t count = problem.observations.size();

  if (std::string why = camera_model_problem(problem.camera); !why.empty())
    return fail(report, SolveStatus::invalid_input, "camera: " + why);
  if (!is_rigid(problem.camera_from_flange.matrix(), 1e-6))
    return fail(report, SolveStatus::invalid_input, "camera_from_flange is not a rigid transform");
  const NoiseModel& nm = options.noise;
  if (!(nm.pixel_sigma_px > 0) || !(nm.robot_position_sigma_mm >= 0) || !(nm.robot_orientation_sigma_deg >= 0) ||
      !std::isfinite(nm.pixel_sigma_px + nm.robot_position_sigma_mm + nm.robot_orientation_sigma_deg))
    return fail(report, SolveStatus::invalid_input,
                "noise model: pixel sigma must be > 0 and robot sigmas >= 0, all finite");

  std::vector<Prepared> prep;
  std::string why;
  if (!prepare(problem, prep, why)) return fail(report, SolveStatus::invalid_input, why);

  report.observations.resize(count);
  for (std::size_t k = 0; k < count; ++k) report.observations[k].index = k;

  std::vector<std::size_t> all(count);
  std::iota(all.begin(), all.end(), std::size_t{0});
  std::set<std::size_t> seen_points;
  for (const Prepared& p : prep) seen_points.insert(p.point);
  if (seen_points.size() < 3)
    return fail(report, SolveStatus::too_few_points,
                "too few points: " + std::to_string(seen_points.size()) +
                    " distinct locating point(s) imaged, at least 3 needed (rotation about the line through two is free)");
  if (count < 4)
    return fail(report, SolveStatus::too_few_observations,
                "too few observations: " + std::to_string(count) +
                    ", at least 4 needed (3 images admit up to 8 poses)");
  if (options.method == SolveMethod::paper && count < 6)
    return fail(report, SolveStatus::too_few_observations,
                "too few observations for the paper's linear method: " + std::to_string(count) + ", at least 6 needed");
  if (collinearity(problem, seen_points) < 1e-3)
    return fail(report, SolveStatus::points_collinear,
                "the imaged locating points are collinear: rotation about their line is not determined");
  {
    bool single = true;
    const Transform& first = problem.observations[0].base_from_flange;
    for (const SolveObservation& o : problem.observations) {
      if ((o.base_from_flange.translation() - first.translation()).norm() > 0.01 ||
          rotation_angle_between(o.base_from_flange.linear(), first.linear()) > 1e-5) {
        single = false;
        break;
      }
    }
    if (single)
      return fail(report, SolveStatus::single_pose,
                  "all observations carry the same flange pose: each image needs its own pose (was the pose "
                  "recorded for every image?)");
  }

  const NoiseTerms n = noise_terms(options.noise, problem.camera);
  const double threshold2 = -2.0 * std::log(options.outlier_false_alarm);  // chi-square, 2 dof
  report.inlier_threshold_sigma = std::sqrt(threshold2);

  Transform pose;
  std::vector<std::size_t> used;
  std::vector<Linearized> lin;
  std::map<std::size_t, std::string> reasons;

  if (options.method == SolveMethod::paper) {
    std::vector<PaperLinearObservation> linear;
    const Eigen::Matrix3d k = camera_matrix(problem.camera);
    for (std::size_t i = 0; i < count; ++i) {
      PaperLinearObservation o;
      o.projection = k * prep[i].camera_from_base.matrix().topRows<3>();
      o.pixel = (k * Eigen::Vector3d(prep[i].normalized.x(), prep[i].normalized.y(), 1.0)).head<2>();
      o.point = problem.points[prep[i].point];
      linear.push_back(o);
    }
    const auto initial = solve_paper_linear(linear);
    if (!initial) return fail(report, SolveStatus::degenerate_geometry, "the paper's linear system is rank deficient");
    linearize_all(problem, prep, *initial, n, lin);
    detail::RefineResult r = refine_subset(problem, prep, lin, all, *initial, false);
    report.stats.refine_iterations += r.iterations;
    pose = r.base_from_workpiece;
    used = all;
    bool several = false;
    std::map<std::size_t, int> per_point;
    for (const Prepared& p : prep) several |= ++per_point[p.point] >= 2;
    const double keep = options.trim_keep_fraction.value_or(0.8);
    if (several && keep < 1.0) {
      linearize_all(problem, prep, pose, n, lin);
      used = trim_by_paper_score(prep, lin, all, keep, options.trim_score, options.trim_scope);
      r = refine_subset(problem, prep, lin, used, pose, false);
      report.stats.refine_iterations += r.iterations;
      pose = r.base_from_workpiece;
      for (std::size_t k2 : all)
        if (!std::binary_search(used.begin(), used.end(), k2)) reasons[k2] = "trimmed: outside the kept fraction (the paper's fixed trim)";
    }
    linearize_all(problem, prep, pose, n, lin);
  } else {
    const RansacResult ransac = lo_ransac(problem, prep, options, n, threshold2);
    report.stats.ransac_iterations = ransac.iterations;
    report.stats.ransac_hypotheses = ransac.hypotheses;
    if (!ransac.found || ransac.best.inliers.size() < 4 || distinct_points(prep, ransac.best.inliers) < 3)
      return fail(report, SolveStatus::no_consensus,
                  "no consensus: no pose agrees with 4 or more observations of 3 or more points within the noise model");
    report.stats.ransac_inliers = static_cast<int>(ransac.best.inliers.size());
    pose = ransac.best.pose;
    used = ransac.best.inliers;
    std::vector<char> in_use(count, 0), removed(count, 0);
    for (std::size_t k : used) in_use[k] = 1;
    auto rebuild_used = [&] {
      used.clear();
      for (std::size_t k = 0; k < count; ++k)
        if (in_use[k]) used.push_back(k);
    };
    for (int round = 0; round < static_cast<int>(2 * count + 2); ++round) {
      linearize_all(problem, prep, pose, n, lin);
      const detail::RefineResult r = refine_subset(problem, prep, lin, used, pose, true);
      report.stats.refine_iterations += r.iterations;
      if (r.usable) pose = r.base_from_workpiece;
      linearize_all(problem, prep, pose, n, lin);
      // The test statistic is the studentized residual (leave-one-out predictive residual):
      // a high-leverage good observation has a small residual in the fit that includes it and a
      // large one in the fit that leaves it out, so neither residual alone is fair.
      const std::vector<double> stat = outlier_statistics(lin, used, count);
      // When the data are noisier than the noise model says, every threshold would cut into good
      // data; the median statistic of the used set (robust to the outliers themselves; chi-square
      // with 2 dof has median 1.386) scales the threshold up, never down.
      std::vector<double> used_stat;
      for (std::size_t k : used)
        if (std::isfinite(stat[k]) && stat[k] > 0.0) used_stat.push_back(stat[k]);
      double scale2 = 1.0;
      if (used_stat.size() >= 8) {
        std::nth_element(used_stat.begin(), used_stat.begin() + static_cast<std::ptrdiff_t>(used_stat.size() / 2), used_stat.end());
        // Only a clear excess counts: the median of a few dozen statistics scatters by ~25 %,
        // and a threshold widened on noise alone would let moderate outliers through.
        const double estimate = used_stat[used_stat.size() / 2] / 1.386;
        scale2 = estimate > 1.5 ? estimate : 1.0;
      }
      report.residual_scale = std::sqrt(scale2);
      const double limit = threshold2 * scale2;
      // Worst used observation beyond the threshold goes; one at a time, since one gross error
      // drags the fit and inflates its neighbours' residuals. After many rounds (many gross
      // errors), everything beyond the threshold goes at once so the solve stays bounded.
      double worst = -1;
      std::size_t worst_k = 0;
      for (std::size_t k : used) {
        if (stat[k] > worst) {
          worst = stat[k];
          worst_k = k;
        }
      }
      if (worst > limit && used.size() > 4) {
        if (round < 20) {
          in_use[worst_k] = 0;
          removed[worst_k] = 1;
        } else {
          for (std::size_t k : used)
            if (stat[k] > limit) in_use[k] = 0, removed[k] = 1;
        }
        rebuild_used();
        ++report.stats.outlier_rounds;
        continue;
      }
      // Re-admit what RANSAC left out but the refined pose explains. Observations this loop
      // rejected stay out, which keeps the loop from cycling.
      bool admitted = false;
      for (std::size_t k = 0; k < count; ++k) {
        if (removed[k] || in_use[k] || !lin[k].valid) continue;
        if (stat[k] < limit) {
          in_use[k] = 1;
          admitted = true;
        }
      }
      if (!admitted) break;
      rebuild_used();
    }
    std::sort(used.begin(), used.end());
    if (used.size() < count) keep_all_when_globally_consistent(problem, prep, n, all, options.outlier_false_alarm,
                                                                 threshold2 * report.residual_scale * report.residual_scale, pose, used,
                                                                 lin, report);
    if (used.size() < 4 || distinct_points(prep, used) < 3 || 2 * used.size() < count)
      return fail(report, SolveStatus::no_consensus,
                  "no consensus: only " + std::to_string(used.size()) + " of " + std::to_string(count) +
                      " observations agree within the noise model");
    if (options.trim_keep_fraction && *options.trim_keep_fraction < 1.0) {
      const std::vector<std::size_t> kept = trim_by_paper_score(prep, lin, used, *options.trim_keep_fraction, options.trim_score,
                                                                   options.trim_scope);
      for (std::size_t k : used)
        if (!std::binary_search(kept.begin(), kept.end(), k)) reasons[k] = "trimmed: outside the kept fraction (the paper's fixed trim)";
      used = kept;
      const detail::RefineResult r = refine_subset(problem, prep, lin, used, pose, true);
      if (r.usable) pose = r.base_from_workpiece;
      linearize_all(problem, prep, pose, n, lin);
    }
  }

  const std::vector<double> stat = outlier_statistics(lin, used, count);
    for (std::size_t k = 0; k < count; ++k) {
      if (std::binary_search(used.begin(), used.end(), k) || reasons.count(k)) continue;
      if (!lin[k].valid) {
        reasons[k] = "at the solution the point lies behind this image's camera";
        continue;
      }
      char buf[160];
      std::snprintf(buf, sizeof buf, "outlier: residual %.1f sigma (studentized) exceeds %.1f sigma",
                    std::sqrt(stat[k]), report.inlier_threshold_sigma * report.residual_scale);
      std::string reason = buf;
      // A label swap shows as a ray that passes through another locating point.
      for (std::size_t j = 0; j < problem.points.size(); ++j) {
        if (j == prep[k].point) continue;
        if (ray_chi2(prep[k], pose * problem.points[j], n) < threshold2) {
          reason += "; the ray fits locating point " + point_name(problem, j) +
                    " instead (point label swapped?)";
          break;
        }
      }
      reasons[k] = reason;
    }

  // Information matrix and covariance at the final pose.
  const Matrix6d info = information_of(lin, used);
  double chi2 = 0.0, sq_px = 0.0;
  for (std::size_t k : used) {
    if (!lin[k].valid) continue;
    chi2 += (lin[k].whitening * lin[k].residual).squaredNorm();
    sq_px += lin[k].residual.squaredNorm();
  }
  const Vector6d scale = info.diagonal().cwiseMax(1e-300).cwiseSqrt().cwiseInverse();
  const Matrix6d scaled = scale.asDiagonal() * info * scale.asDiagonal();
  const Eigen::SelfAdjointEigenSolver<Matrix6d> es(scaled);
  if (es.info() != Eigen::Success || !(es.eigenvalues()(0) > 1e-12 * es.eigenvalues()(5)))
    return fail(report, SolveStatus::degenerate_geometry,
                "the observations do not determine all six pose parameters (information matrix is singular)");
  Matrix6d cov = scale.asDiagonal() * scaled.inverse() * scale.asDiagonal();
  if (options.method == SolveMethod::paper) {
    // The paper's estimate is unweighted least squares: its covariance is the sandwich
    // (J^T J)^-1 (sum J_k^T Sigma_k J_k) (J^T J)^-1, never smaller than the weighted one.
    Matrix6d jtj = Matrix6d::Zero(), meat = Matrix6d::Zero();
    for (std::size_t k : used) {
      if (!lin[k].valid) continue;
      jtj.noalias() += lin[k].jacobian.transpose() * lin[k].jacobian;
      meat.noalias() += lin[k].jacobian.transpose() * lin[k].covariance * lin[k].jacobian;
    }
    const Vector6d js = jtj.diagonal().cwiseMax(1e-300).cwiseSqrt().cwiseInverse();
    const Matrix6d bread = js.asDiagonal() * (js.asDiagonal() * jtj * js.asDiagonal()).inverse() * js.asDiagonal();
    cov = bread * meat * bread;
  }

  report.dof = static_cast<int>(2 * used.size()) - 6;
  report.chi2 = chi2;
  report.variance_factor = report.dof > 0 ? chi2 / report.dof : 0.0;
  report.noise_model_consistent = report.dof <= 0 || chi2 <= chi2_quantile(report.dof, 0.99);
  if (!report.noise_model_consistent && options.inflate_covariance_when_inconsistent) {
    cov *= report.variance_factor;
    report.covariance_inflated = true;
  }

  report.status = SolveStatus::ok;
  report.base_from_workpiece = pose;
  report.base_from_workpiece_kuka = kuka_from_transform(pose);
  report.covariance = cov;
  report.sigma_kuka = kuka_sigma(pose, cov);
  report.rms_px = used.empty() ? 0.0 : std::sqrt(sq_px / static_cast<double>(used.size()));

  double worst_e = -1;
  for (std::size_t k = 0; k < count; ++k) {
    ObservationResult& o = report.observations[k];
    o.used = std::binary_search(used.begin(), used.end(), k);
    if (lin[k].valid) {
      o.residual_px = lin[k].residual;
      o.residual_norm_px = lin[k].residual.norm();
      o.normalized_residual = (lin[k].whitening * lin[k].residual).norm();
    } else {
      o.normalized_residual = std::numeric_limits<double>::infinity();
    }
    const Eigen::Vector3d v = pose * problem.points[prep[k].point] - prep[k].ray.origin;
    o.ray_distance_mm = (v - v.dot(prep[k].ray.direction) * prep[k].ray.direction).norm();
    o.outlier_test = std::sqrt(stat[k]);
    if (!o.used) o.rejection = reasons.count(k) ? reasons[k] : "not used";
    if (o.outlier_test > worst_e) {
      worst_e = o.outlier_test;
      report.worst_observation = static_cast<int>(k);
    }
  }

  std::vector<int> used_per_point(problem.points.size(), 0);
  for (std::size_t k : used) ++used_per_point[prep[k].point];
  for (std::size_t i = 0; i < problem.points.size(); ++i) {
    PointResult pr = point_result(point_name(problem, i), problem.points[i], pose, cov);
    pr.observations_used = used_per_point[i];
    report.predicted_error_mm = std::max(report.predicted_error_mm, pr.three_sigma_mm);
    report.points.push_back(pr);
  }
  for (std::size_t i = 0; i < options.points_of_interest.size(); ++i) {
    const std::string name = i < options.points_of_interest_names.size() ? options.points_of_interest_names[i]
                                                                          : "poi" + std::to_string(i + 1);
    report.points_of_interest.push_back(point_result(name, options.points_of_interest[i], pose, cov));
  }

  // Guidance: one more image of point j, taken like the existing ones (the camera orientation of
  // an image of j, or the mean of all, at the mean working distance, target at the image centre).
  {
    double mean_depth = 0.0;
    Eigen::Matrix3d mean_r = Eigen::Matrix3d::Zero();
    for (std::size_t k : used) {
      mean_depth += (pose * problem.points[prep[k].point] - prep[k].ray.origin).norm();
      mean_r += prep[k].camera_from_base.linear().transpose();
    }
    mean_depth /= static_cast<double>(used.size());
    mean_r = nearest_rotation(mean_r);
    const double now = report.predicted_error_mm;
    Guidance best;
    best.predicted_error_now_mm = now;
    best.predicted_error_after_mm = std::numeric_limits<double>::infinity();
    for (std::size_t j = 0; j < problem.points.size(); ++j) {
      Eigen::Matrix3d base_from_camera_r = mean_r;
      for (std::size_t k : used)
        if (prep[k].point == j) {
          base_from_camera_r = prep[k].camera_from_base.linear().transpose();
          break;
        }
      const Eigen::Vector3d x = pose * problem.points[j];
      const Transform base_from_camera =
          make_transform(base_from_camera_r, x - base_from_camera_r * Eigen::Vector3d(0, 0, mean_depth));
      Prepared p;
      p.camera_from_base = base_from_camera.inverse();
      const Transform base_from_flange = base_from_camera * problem.camera_from_flange;
      p.flange_origin = base_from_flange.translation();
      p.flange_from_base_r = base_from_flange.linear().transpose();
      p.weight = 1.0;
      SolveObservation o;
      o.point = j;
      o.pixel = pixel_from_normalized(problem.camera, Eigen::Vector2d::Zero());
      const Linearized l = linearize(problem, p, o, pose, n);
      if (!l.valid) continue;
      const Eigen::Matrix<double, 2, 6> wj = l.whitening * l.jacobian;
      Matrix6d cov_after = (info + wj.transpose() * wj).inverse();
      if (report.covariance_inflated) cov_after *= report.variance_factor;
      const double after = worst_three_sigma(cov_after, pose, problem.points);
      if (after < best.predicted_error_after_mm) {
        best.point = j;
        best.id = point_name(problem, j);
        best.predicted_error_after_mm = after;
      }
    }
    if (std::isfinite(best.predicted_error_after_mm)) report.guidance = best;
  }

  char summary[200];
  std::snprintf(summary, sizeof summary, "solved with %zu of %zu observations, rms %.3f px, predicted 3-sigma error %.3f mm",
                used.size(), count, report.rms_px, report.predicted_error_mm);
  report.message = summary;
  report.stats.time_us = std::chrono::duration<double, std::micro>(Clock::now() - start).count();
  return report;
}


// Checks what must hold for any solve, sets aside single observations that cannot be used (a
// pixel outside the image or one the camera model cannot undistort: rejected with a reason, the
// solve goes on without them), solves the rest, and maps the report back to the caller's indices.
SolveReport solve_impl(const SolveProblem& problem, const SolveOptions& options) {
  SolveReport report;
  report.method = options.method;
  constexpr double kMaxCoordinate = 1e7;  // mm: 10 km bounds any cell; beyond it numbers lose meaning
  const auto invalid = [&](std::string why) { return fail(report, SolveStatus::invalid_input, std::move(why)); };
  if (!(options.outlier_false_alarm > 0.0 && options.outlier_false_alarm < 0.5))
    return invalid("options: outlier_false_alarm must be in (0, 0.5)");
  if (!(options.ransac_confidence > 0.0 && options.ransac_confidence < 1.0))
    return invalid("options: ransac_confidence must be in (0, 1)");
  if (options.ransac_max_iterations < 1 || options.ransac_min_iterations < 0)
    return invalid("options: ransac iterations must be positive");
  if (options.trim_keep_fraction && !(*options.trim_keep_fraction > 0.0 && *options.trim_keep_fraction <= 1.0))
    return invalid("options: trim_keep_fraction must be in (0, 1]");
  for (std::size_t i = 0; i < options.points_of_interest.size(); ++i)
    if (!options.points_of_interest[i].allFinite() || options.points_of_interest[i].cwiseAbs().maxCoeff() > kMaxCoordinate)
      return invalid("options: point of interest " + std::to_string(i + 1) + " is not a finite coordinate");
  for (std::size_t i = 0; i < problem.points.size(); ++i)
    if (!problem.points[i].allFinite() || problem.points[i].cwiseAbs().maxCoeff() > kMaxCoordinate)
      return invalid("locating point " + point_name(problem, i) + " is not a finite coordinate within 1e7 mm");
  std::vector<std::size_t> kept;
  std::vector<std::string> set_aside(problem.observations.size());
  for (std::size_t k = 0; k < problem.observations.size(); ++k) {
    const SolveObservation& o = problem.observations[k];
    if (!o.base_from_flange.matrix().allFinite() || o.base_from_flange.translation().cwiseAbs().maxCoeff() > kMaxCoordinate)
      return invalid("observation " + std::to_string(k) + ": the flange pose is not finite or beyond 1e7 mm");
    if (!(o.weight >= 1e-6 && o.weight <= 1e6))
      return invalid("observation " + std::to_string(k) + ": weight must be in [1e-6, 1e6]");
    if (!o.set_aside_reason.empty()) {
      set_aside[k] = o.set_aside_reason;
      continue;
    }
    if (!o.pixel.allFinite()) return invalid("observation " + std::to_string(k) + ": the pixel is not finite");
    const bool inside = o.pixel.x() >= -0.5 && o.pixel.y() >= -0.5 && o.pixel.x() <= problem.camera.width - 0.5 &&
                        o.pixel.y() <= problem.camera.height - 0.5;
    if (!inside) {
      set_aside[k] = "the pixel lies outside the " + std::to_string(problem.camera.width) + " x " +
                     std::to_string(problem.camera.height) + " image";
      continue;
    }
    if (camera_model_problem(problem.camera).empty() && !undistort_pixel(problem.camera, o.pixel).converged) {
      set_aside[k] = "the camera model cannot undistort this pixel";
      continue;
    }
    kept.push_back(k);
  }
  if (kept.size() == problem.observations.size()) return solve_valid(problem, options);

  SolveProblem sub = problem;
  sub.observations.clear();
  for (std::size_t k : kept) sub.observations.push_back(problem.observations[k]);
  SolveReport r = solve_valid(sub, options);
  std::vector<ObservationResult> all(problem.observations.size());
  for (std::size_t k = 0; k < all.size(); ++k) {
    all[k].index = k;
    all[k].rejection = set_aside[k];
    all[k].normalized_residual = std::numeric_limits<double>::infinity();
    all[k].outlier_test = std::numeric_limits<double>::infinity();
  }
  for (std::size_t i = 0; i < r.observations.size(); ++i) {
    all[kept[i]] = r.observations[i];
    all[kept[i]].index = kept[i];
  }
  r.observations = std::move(all);
  if (r.worst_observation >= 0) r.worst_observation = static_cast<int>(kept[static_cast<std::size_t>(r.worst_observation)]);
  return r;
}

}  // namespace

SolveReport solve_workpiece_pose(const SolveProblem& problem, const SolveOptions& options) noexcept {
  try {
    return solve_impl(problem, options);
  } catch (const std::exception& e) {
    SolveReport r;
    r.status = SolveStatus::internal_error;
    r.message = std::string("internal error: ") + e.what();
    return r;
  } catch (...) {
    SolveReport r;
    r.status = SolveStatus::internal_error;
    r.message = "internal error";
    return r;
  }
}

}  // namespace cellalign
