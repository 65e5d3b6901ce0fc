// Hand-eye calibration: from a hole plate on the flange (the paper's method) and AX = XB.
#include "cellalign/calibration.hpp"
#include "calibration_guard.hpp"

#include <ceres/ceres.h>
#include <ceres/rotation.h>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <limits>
#include <map>
#include <numeric>

namespace cellalign {
namespace {

// Residual of one hole (or board point) in one image, in pixels, unit weight:
//   X_c      = Exp(dw) * (R0 Q) + t0 + dt     (left perturbation of camera_from_flange's estimate;
//                                              Q = the point in flange coordinates)
//   (x, y)   = X_c.xy / X_c.z;  (u, v) = pixel_from_normalized(camera, x, y)   (camera_model.hpp)
//   r        = [u v] - measured
// Unit weight because every hole centre has the same detector noise; the covariance is scaled by
// the pixel variance afterwards. Exp is exact for any dw, so one solve suffices and the covariance
// lives in the tangent space the report states.
struct FlangePointResidual {
  FlangePointResidual(const CameraModel& c, const Eigen::Vector3d& rotated, const Eigen::Vector3d& t0, const Eigen::Vector2d& m)
      : c_(c), rq_(rotated), t0_(t0), m_(m) {}
  template <typename T>
  bool operator()(const T* const d, T* r) const {
    const T p[3] = {T(rq_.x()), T(rq_.y()), T(rq_.z())};
    T q[3];
    ceres::AngleAxisRotatePoint(d, p, q);
    const T x = q[0] + T(t0_.x()) + d[3], y = q[1] + T(t0_.y()) + d[4], z = q[2] + T(t0_.z()) + d[5];
    if (!(z > T(1e-9))) return false;
    T u, v;
    pixel_from_normalized_t(c_, x / z, y / z, u, v);
    r[0] = u - T(m_.x());
    r[1] = v - T(m_.y());
    return true;
  }
  const CameraModel& c_;
  Eigen::Vector3d rq_, t0_;
  Eigen::Vector2d m_;
};

struct PlateObs {
  std::size_t image;
  std::size_t hole;
  Eigen::Vector2d px;
};

ceres::Solver::Options solver_options() {
  ceres::Solver::Options so;
  so.linear_solver_type = ceres::DENSE_QR;
  so.logging_type = ceres::SILENT;
  so.max_num_iterations = 100;
  so.num_threads = 1;
  so.function_tolerance = 1e-14;
  so.gradient_tolerance = 1e-16;
  so.parameter_tolerance = 1e-14;
  return so;
}

struct PoseFit {
  bool ok = false;
  Transform camera_from_flange = Transform::Identity();
  Matrix6d jtj_inv = Matrix6d::Zero();  // (J^T J)^-1 at the solution, unit pixel weight
  double ssr = 0.0;
  std::string reason;
};

// SQPnP on undistorted normalized points of the image with most holes, then Ceres over all.
PoseFit fit_flange_pose(const CameraModel& camera, const std::vector<PlateHole>& holes, const std::vector<PlateObs>& obs,
                        const std::optional<Transform>& start) {
  PoseFit fit;
  Transform x0 = Transform::Identity();
  if (start) {
    x0 = *start;
  } else {
    std::map<std::size_t, std::vector<const PlateObs*>> by_image;
    for (const PlateObs& o : obs) by_image[o.image].push_back(&o);
    const std::vector<const PlateObs*>* best = nullptr;
    for (const auto& [img, v] : by_image)
      if (best == nullptr || v.size() > best->size()) best = &v;
    if (best == nullptr || best->size() < 4) {
      fit.reason = "fewer than 4 holes in every image";
      return fit;
    }
    std::vector<cv::Point3d> o3;
    std::vector<cv::Point2d> i2;
    for (const PlateObs* o : *best) {
      const UndistortReport u = undistort_pixel(camera, o->px);
      if (!u.converged) {
        fit.reason = "a hole pixel cannot be undistorted (outside the lens model)";
        return fit;
      }
      const Eigen::Vector3d& p = holes[o->hole].flange_mm;
      o3.emplace_back(p.x(), p.y(), p.z());
      i2.emplace_back(u.normalized.x(), u.normalized.y());
    }
    cv::Vec3d rv, tv;
    try {
      if (!cv::solvePnP(o3, i2, cv::Matx33d::eye(), cv::noArray(), rv, tv, false, cv::SOLVEPNP_SQPNP)) {
        fit.reason = "PnP found no pose";
        return fit;
      }
    } catch (const cv::Exception& e) {
      fit.reason = std::string("PnP failed: ") + e.err;
      return fit;
    }
    x0 = make_transform(so3_exp(Eigen::Vector3d(rv[0], rv[1], rv[2])), Eigen::Vector3d(tv[0], tv[1], tv[2]));
  }
  for (const PlateObs& o : obs)
    if (!((x0 * holes[o.hole].flange_mm).z() > 1e-6)) {
      fit.reason = "PnP pose puts a hole behind the camera";
      return fit;
    }
  double delta[6] = {0, 0, 0, 0, 0, 0};
  ceres::Problem problem;
  const Eigen::Matrix3d r0 = x0.linear();
  const Eigen::Vector3d t0 = x0.translation();
  for (const PlateObs& o : obs)
    problem.AddResidualBlock(new ceres::AutoDiffCostFunction<FlangePointResidual, 2, 6>(
                                 new FlangePointResidual(camera, r0 * holes[o.hole].flange_mm, t0, o.px)),
                             nullptr, delta);
  ceres::Solver::Summary summary;
  ceres::Solve(solver_options(), &problem, &summary);
  if (!summary.IsSolutionUsable()) {
    fit.reason = "refinement failed: " + summary.message;
    return fit;
  }
  fit.camera_from_flange = make_transform(so3_exp(Eigen::Vector3d(delta[0], delta[1], delta[2])) * r0,
                                          t0 + Eigen::Vector3d(delta[3], delta[4], delta[5]));
  fit.ssr = 2.0 * summary.final_cost;
  // J at the solution (re-linearized around it), for the covariance.
  Eigen::Matrix<double, 6, 6> jtj = Eigen::Matrix<double, 6, 6>::Zero();
  const Eigen::Matrix3d r1 = fit.camera_from_flange.linear();
  const Eigen::Vector3d t1 = fit.camera_from_flange.translation();
  for (const PlateObs& o : obs) {
    ceres::AutoDiffCostFunction<FlangePointResidual, 2, 6> f(new FlangePointResidual(camera, r1 * holes[o.hole].flange_mm, t1, o.px));
    const double zero[6] = {0, 0, 0, 0, 0, 0};
    const double* params[1] = {zero};
    double res[2];
    double jac[12];
    double* jacs[1] = {jac};
    if (!f.Evaluate(params, res, jacs)) {
      fit.reason = "Jacobian not available at the solution";
      return fit;
    }
    const Eigen::Map<const Eigen::Matrix<double, 2, 6, Eigen::RowMajor>> J(jac);
    jtj += J.transpose() * J;
  }
  Eigen::JacobiSVD<Matrix6d> svd(jtj);
  const double smax = svd.singularValues()(0), smin = svd.singularValues()(5);
  if (!(smin > smax * 1e-14)) {
    fit.reason = "the holes do not determine the pose (degenerate geometry)";
    return fit;
  }
  fit.jtj_inv = jtj.inverse();
  fit.ok = true;
  return fit;
}

Vector6d stddev_from_covariance(const Matrix6d& c) {
  Vector6d s;
  for (int i = 0; i < 6; ++i) s(i) = std::sqrt(std::max(0.0, c(i, i)));
  for (int i = 0; i < 3; ++i) s(i) = rad_to_deg(s(i));
  return s;
}

}  // namespace

// The body of calibrate_hand_eye_from_plate_matched; throws what OpenCV or the allocator throw.
static HandEyeReport calibrate_hand_eye_from_plate_matched_unguarded(std::span<const std::vector<std::optional<Eigen::Vector2d>>> pixels,
                                                    const HandEyePlateOptions& o) {
  HandEyeReport rep;
  rep.status = CalibrationStatus::bad_input;
  if (std::string p = camera_model_problem(o.camera); !p.empty()) {
    rep.reason = "camera: " + p;
    return rep;
  }
  const std::vector<PlateHole>& holes = o.plate.holes;
  if (holes.size() < 4) {
    rep.reason = "plate: at least 4 holes needed, got " + std::to_string(holes.size());
    return rep;
  }
  if (pixels.empty()) {
    rep.reason = "no plate image";
    return rep;
  }
  std::vector<PlateObs> obs;
  std::vector<int> seen(holes.size(), 0);
  for (std::size_t i = 0; i < pixels.size(); ++i) {
    if (pixels[i].size() != holes.size()) {
      rep.reason = "image " + std::to_string(i) + ": " + std::to_string(pixels[i].size()) + " entries for " +
                   std::to_string(holes.size()) + " holes";
      return rep;
    }
    for (std::size_t h = 0; h < holes.size(); ++h)
      if (pixels[i][h]) {
        if (!pixels[i][h]->allFinite()) {
          rep.reason = "image " + std::to_string(i) + ", hole " + holes[h].id + ": non-finite pixel";
          return rep;
        }
        obs.push_back({i, h, *pixels[i][h]});
        ++seen[h];
      }
  }
  const auto n_seen = static_cast<std::size_t>(std::count_if(seen.begin(), seen.end(), [](int s) { return s > 0; }));
  if (n_seen < 4) {
    rep.reason = "only " + std::to_string(n_seen) + " plate holes seen; at least 4 needed";
    return rep;
  }
  const PoseFit fit = fit_flange_pose(o.camera, holes, obs, std::nullopt);
  if (!fit.ok) {
    rep.status = CalibrationStatus::failed;
    rep.reason = fit.reason;
    return rep;
  }
  rep.camera_from_flange = fit.camera_from_flange;
  if (o.plate.towards_camera) {
    Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
    for (const PlateHole& h : holes) centroid += h.flange_mm;
    centroid /= static_cast<double>(holes.size());
    const Eigen::Vector3d camera_in_flange = fit.camera_from_flange.inverse().translation();
    if ((camera_in_flange - centroid).dot(*o.plate.towards_camera) <= 0) {
      rep.status = CalibrationStatus::failed;
      rep.reason = "the fitted camera is behind the plate (towards_camera of the plate file): wrong hole match or wrong plate file";
      return rep;
    }
  }
  const std::size_t dof = 2 * obs.size() > 6 ? 2 * obs.size() - 6 : 0;
  rep.sigma_px = o.pixel_sigma_px > 0 ? o.pixel_sigma_px : (dof > 0 ? std::sqrt(fit.ssr / static_cast<double>(dof)) : 0.0);
  if (o.pixel_sigma_px <= 0 && dof == 0) rep.warnings.push_back("no redundancy: the uncertainty is not estimated");
  rep.covariance = fit.jtj_inv * (rep.sigma_px * rep.sigma_px);
  rep.stddev = stddev_from_covariance(rep.covariance);
  double ss = 0;
  for (const PlateObs& ob : obs) {
    HoleResidual r;
    r.image = ob.image;
    r.id = holes[ob.hole].id;
    r.measured_px = ob.px;
    const auto p = project(o.camera, fit.camera_from_flange * holes[ob.hole].flange_mm);
    r.predicted_px = p ? *p : Eigen::Vector2d::Constant(std::nan(""));
    r.residual_px = (r.predicted_px - r.measured_px).norm();
    ss += r.residual_px * r.residual_px;
    rep.residuals.push_back(r);
  }
  rep.rms_px = std::sqrt(ss / static_cast<double>(obs.size()));

  if (o.leave_one_out) {
    if (n_seen < 5) {
      rep.warnings.push_back("leave-one-out needs at least 5 holes seen");
    } else {
      const double f = 0.5 * (o.camera.fx + o.camera.fy);
      for (std::size_t h = 0; h < holes.size(); ++h) {
        if (seen[h] == 0) continue;
        std::vector<PlateObs> rest;
        for (const PlateObs& ob : obs)
          if (ob.hole != h) rest.push_back(ob);
        const PoseFit loo = fit_flange_pose(o.camera, holes, rest, fit.camera_from_flange);
        LeaveOneOutRow row;
        row.id = holes[h].id;
        if (!loo.ok) {
          row.error_px = row.error_mm = std::numeric_limits<double>::infinity();
          rep.warnings.push_back("leave-one-out without hole " + holes[h].id + ": " + loo.reason);
        } else {
          double e = 0, emm = 0;
          int k = 0;
          for (const PlateObs& ob : obs) {
            if (ob.hole != h) continue;
            const Eigen::Vector3d pc = loo.camera_from_flange * holes[h].flange_mm;
            const auto p = project(o.camera, pc);
            const double d = p ? (*p - ob.px).norm() : std::numeric_limits<double>::infinity();
            e += d;
            emm += d * pc.z() / f;
            ++k;
          }
          row.error_px = e / k;
          row.error_mm = emm / k;
        }
        rep.leave_one_out.push_back(row);
      }
    }
  }
  rep.status = CalibrationStatus::ok;
  return rep;
}

HandEyeReport calibrate_hand_eye_from_plate_matched(std::span<const std::vector<std::optional<Eigen::Vector2d>>> pixels,
                                                    const HandEyePlateOptions& o) noexcept {
  return detail::run_calibration_guarded<HandEyeReport>([&] { return calibrate_hand_eye_from_plate_matched_unguarded(pixels, o); },
                                                 [](HandEyeReport& r) -> auto& { return r; });
}

namespace {

struct PlateMatch {
  std::vector<int> hole_to_detection;
  int count = 0;
  double rms_px = std::numeric_limits<double>::infinity();
  bool ambiguous = false;
  double runner_up_rms_px = std::numeric_limits<double>::infinity();
};

// Hole matching by geometry. The plate is taken as planar (its best-fit plane), so a homography
// maps its plane coordinates to the undistorted image; every ordered 4-tuple of detections is
// tried against 4 well-spread model holes, and the assignment matching most holes with the
// smallest RMS wins. A runner-up assignment almost as good means the pattern is too symmetric.
PlateMatch match_plate(const std::vector<Eigen::Vector2d>& detections, const PlateModel& plate, const CameraModel& camera) {
  PlateMatch best;
  const std::size_t nh = plate.holes.size(), nd = detections.size();
  best.hole_to_detection.assign(nh, -1);
  if (nd < 4) return best;
  std::vector<cv::Point2d> und(nd);
  for (std::size_t i = 0; i < nd; ++i) {
    const UndistortReport u = undistort_pixel(camera, detections[i]);
    und[i] = cv::Point2d(u.normalized.x(), u.normalized.y());
  }
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const PlateHole& h : plate.holes) c += h.flange_mm;
  c /= static_cast<double>(nh);
  Eigen::MatrixXd a(3, nh);
  for (std::size_t h = 0; h < nh; ++h) a.col(static_cast<Eigen::Index>(h)) = plate.holes[h].flange_mm - c;
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(a, Eigen::ComputeThinU);
  const Eigen::Vector3d e1 = svd.matrixU().col(0), e2 = svd.matrixU().col(1);
  std::vector<cv::Point2d> q(nh);
  for (std::size_t h = 0; h < nh; ++h) {
    const Eigen::Vector3d d = plate.holes[h].flange_mm - c;
    q[h] = cv::Point2d(d.dot(e1), d.dot(e2));
  }
  // Base holes: far apart, no three collinear.
  const auto dist = [&](std::size_t i, std::size_t j) { return cv::norm(q[i] - q[j]); };
  std::size_t b0 = 0;
  for (std::size_t h = 1; h < nh; ++h)
    if (cv::norm(q[h]) > cv::norm(q[b0])) b0 = h;
  std::size_t b1 = b0 == 0 ? 1 : 0;
  for (std::size_t h = 0; h < nh; ++h)
    if (dist(h, b0) > dist(b1, b0)) b1 = h;
  const auto area = [&](std::size_t i, std::size_t j, std::size_t k) {
    const cv::Point2d u = q[j] - q[i], v = q[k] - q[i];
    return std::abs(u.x * v.y - u.y * v.x);
  };
  std::size_t b2 = nh, b3 = nh;
  for (std::size_t h = 0; h < nh; ++h)
    if (h != b0 && h != b1 && (b2 == nh || area(b0, b1, h) > area(b0, b1, b2))) b2 = h;
  for (std::size_t h = 0; h < nh; ++h) {
    if (h == b0 || h == b1 || h == b2) continue;
    const auto score = [&](std::size_t k) { return std::min({area(b0, b1, k), area(b0, b2, k), area(b1, b2, k)}); };
    if (b3 == nh || score(h) > score(b3)) b3 = h;
  }
  const cv::Point2f src[4] = {cv::Point2f(static_cast<float>(q[b0].x), static_cast<float>(q[b0].y)),
                              cv::Point2f(static_cast<float>(q[b1].x), static_cast<float>(q[b1].y)),
                              cv::Point2f(static_cast<float>(q[b2].x), static_cast<float>(q[b2].y)),
                              cv::Point2f(static_cast<float>(q[b3].x), static_cast<float>(q[b3].y))};
  const double f = 0.5 * (camera.fx + camera.fy);
  std::vector<std::vector<int>> seen_assignments;
  struct Candidate {
    std::vector<int> assign;
    int count;
    double rms;
  };
  std::vector<Candidate> top;  // best few distinct assignments
  std::vector<cv::Point2d> mapped(nh);
  for (std::size_t i0 = 0; i0 < nd; ++i0)
    for (std::size_t i1 = 0; i1 < nd; ++i1) {
      if (i1 == i0) continue;
      for (std::size_t i2 = 0; i2 < nd; ++i2) {
        if (i2 == i0 || i2 == i1) continue;
        // The plate is small in the field of view, so the affine map of the first three base
        // holes predicts the fourth to a fraction of the hole spacing: only the two detections
        // nearest that prediction are tried as the fourth (n^3 instead of n^4 tuples).
        std::array<std::size_t, 2> fourth = {nd, nd};
        {
          const cv::Point2d p0 = und[i0] * f, p1 = und[i1] * f, p2 = und[i2] * f;
          const cv::Point2d ea = q[b1] - q[b0], eb = q[b2] - q[b0];
          const double det = ea.x * eb.y - ea.y * eb.x;
          if (std::abs(det) < 1e-12) continue;
          // Affine coordinates (s, t) of a model point in the base triangle, mapped to the image.
          const auto affine = [&](const cv::Point2d& m) {
            const cv::Point2d d = m - q[b0];
            const double cs = (d.x * eb.y - d.y * eb.x) / det, ct = (ea.x * d.y - ea.y * d.x) / det;
            return p0 + cs * (p1 - p0) + ct * (p2 - p0);
          };
          double sep = std::numeric_limits<double>::infinity();
          std::vector<cv::Point2d> am(nh);
          for (std::size_t h = 0; h < nh; ++h) am[h] = affine(q[h]);
          for (std::size_t h = 0; h < nh; ++h)
            for (std::size_t k = h + 1; k < nh; ++k) sep = std::min(sep, cv::norm(am[h] - am[k]));
          if (!(sep > 2.0)) continue;
          double d1 = 0.6 * sep, d2 = 0.6 * sep;
          for (std::size_t d = 0; d < nd; ++d) {
            if (d == i0 || d == i1 || d == i2) continue;
            const double dd = cv::norm(und[d] * f - am[b3]);
            if (dd < d1) {
              d2 = d1;
              fourth[1] = fourth[0];
              d1 = dd;
              fourth[0] = d;
            } else if (dd < d2) {
              d2 = dd;
              fourth[1] = d;
            }
          }
        }
        for (const std::size_t i3 : fourth) {
          if (i3 >= nd) continue;
          const std::size_t idx[4] = {i0, i1, i2, i3};
          cv::Point2f dst[4];
          for (int k = 0; k < 4; ++k)
            dst[k] = cv::Point2f(static_cast<float>(und[idx[k]].x * f), static_cast<float>(und[idx[k]].y * f));
          cv::Mat H = cv::getPerspectiveTransform(src, dst);
          if (H.empty() || !cv::checkRange(H)) continue;
          std::vector<cv::Point2d> qv(q.begin(), q.end());
          cv::perspectiveTransform(qv, mapped, H);
          double min_sep = std::numeric_limits<double>::infinity();
          for (std::size_t h = 0; h < nh; ++h)
            for (std::size_t k = h + 1; k < nh; ++k) min_sep = std::min(min_sep, cv::norm(mapped[h] - mapped[k]));
          if (!(min_sep > 2.0)) continue;  // px: a degenerate mapping
          const double tol = 0.3 * min_sep;
          std::vector<int> assign(nh, -1);
          std::vector<double> d2(nh, 0.0);
          std::vector<int> owner(nd, -1);
          for (std::size_t h = 0; h < nh; ++h) {
            double bd = tol * tol;
            int bi = -1;
            for (std::size_t d = 0; d < nd; ++d) {
              const double dd = std::pow(und[d].x * f - mapped[h].x, 2) + std::pow(und[d].y * f - mapped[h].y, 2);
              if (dd < bd) {
                bd = dd;
                bi = static_cast<int>(d);
              }
            }
            if (bi >= 0) {
              const auto ub = static_cast<std::size_t>(bi);
              if (owner[ub] >= 0) {  // one detection claimed twice: keep the closer hole
                const auto other = static_cast<std::size_t>(owner[ub]);
                if (d2[other] <= bd) continue;
                assign[other] = -1;
              }
              owner[ub] = static_cast<int>(h);
              assign[h] = bi;
              d2[h] = bd;
            }
          }
          int count = 0;
          for (std::size_t h = 0; h < nh; ++h) count += assign[h] >= 0 ? 1 : 0;
          if (count < 4) continue;
          // Least-squares homography over all matched holes, then the RMS of that fit.
          std::vector<cv::Point2d> ms, ds;
          for (std::size_t h = 0; h < nh; ++h)
            if (assign[h] >= 0) {
              ms.push_back(q[h]);
              ds.push_back(und[static_cast<std::size_t>(assign[h])] * f);
            }
          cv::Mat H2 = count > 4 ? cv::findHomography(ms, ds, 0) : H;
          if (H2.empty()) continue;
          std::vector<cv::Point2d> m2;
          cv::perspectiveTransform(ms, m2, H2);
          double ss = 0;
          for (std::size_t k = 0; k < ms.size(); ++k) ss += std::pow(cv::norm(m2[k] - ds[k]), 2);
          const double rms = std::sqrt(ss / static_cast<double>(ms.size()));
          if (std::find_if(top.begin(), top.end(), [&](const Candidate& t) { return t.assign == assign; }) != top.end()) continue;
          top.push_back({assign, count, rms});
          std::sort(top.begin(), top.end(), [](const Candidate& x, const Candidate& y) {
            return x.count != y.count ? x.count > y.count : x.rms < y.rms;
          });
          if (top.size() > 4) top.pop_back();
        }
      }
    }
  if (top.empty()) return best;
  best.hole_to_detection = top[0].assign;
  best.count = top[0].count;
  best.rms_px = top[0].rms;
  if (top.size() > 1 && top[1].count == top[0].count) {
    best.runner_up_rms_px = top[1].rms;
    // Detector noise is ~0.1 px; a wrong assignment of an asymmetric plate misses by pixels.
    best.ambiguous = top[1].rms < 3.0 * top[0].rms + 0.5;
  }
  return best;
}

}  // namespace

// The body of calibrate_hand_eye_from_plate; throws what OpenCV or the allocator throw.
static HandEyeReport calibrate_hand_eye_from_plate_unguarded(std::span<const std::vector<Eigen::Vector2d>> detections,
                                            const HandEyePlateOptions& o) {
  HandEyeReport rep;
  if (std::string p = camera_model_problem(o.camera); !p.empty()) {
    rep.reason = "camera: " + p;
    return rep;
  }
  const std::size_t nh = o.plate.holes.size();
  if (nh < 4) {
    rep.reason = "plate: at least 4 holes needed, got " + std::to_string(nh);
    return rep;
  }
  std::vector<std::vector<std::optional<Eigen::Vector2d>>> pixels;
  std::vector<std::vector<int>> matches;
  std::vector<std::string> warnings;
  for (std::size_t i = 0; i < detections.size(); ++i) {
    const std::string name = "image " + std::to_string(i);
    if (detections[i].size() > o.max_detections) {
      rep.status = CalibrationStatus::bad_input;
      rep.reason = name + ": " + std::to_string(detections[i].size()) + " candidate targets, at most " +
                   std::to_string(o.max_detections) + " are matched";
      return rep;
    }
    const std::size_t need = std::max<std::size_t>(4, (nh + 1) / 2);
    if (detections[i].size() < need) {
      rep.status = CalibrationStatus::failed;
      rep.reason = name + ": " + std::to_string(detections[i].size()) + " targets detected, at least " + std::to_string(need) +
                   " of the " + std::to_string(nh) + " plate holes needed";
      return rep;
    }
    const PlateMatch m = match_plate(detections[i], o.plate, o.camera);
    if (static_cast<std::size_t>(m.count) < need) {
      rep.status = CalibrationStatus::failed;
      rep.reason = name + ": the detected targets do not match the plate's hole pattern (best: " + std::to_string(m.count) +
                   " of " + std::to_string(nh) + " holes); wrong plate file?";
      return rep;
    }
    // The true assignment fits the plane model to the detector noise plus the parallax of holes
    // off the best-fit plane (Table 2: 0.16 mm, ~0.3 px); a wrong plate misses by pixels.
    if (m.rms_px > 2.0) {
      rep.status = CalibrationStatus::failed;
      rep.reason = name + ": the detected targets do not match the plate's hole pattern (best assignment fits to " +
                   std::to_string(m.rms_px) + " px RMS); wrong plate file?";
      return rep;
    }
    if (m.ambiguous) {
      rep.status = CalibrationStatus::failed;
      rep.reason = name + ": the hole pattern matches two ways (RMS " + std::to_string(m.rms_px) + " and " +
                   std::to_string(m.runner_up_rms_px) + " px); the plate is too symmetric to match by geometry";
      return rep;
    }
    if (static_cast<std::size_t>(m.count) < nh)
      warnings.push_back(name + ": " + std::to_string(nh - static_cast<std::size_t>(m.count)) + " plate holes not found");
    std::vector<std::optional<Eigen::Vector2d>> px(nh);
    for (std::size_t h = 0; h < nh; ++h)
      if (m.hole_to_detection[h] >= 0) px[h] = detections[i][static_cast<std::size_t>(m.hole_to_detection[h])];
    pixels.push_back(std::move(px));
    matches.push_back(m.hole_to_detection);
  }
  rep = calibrate_hand_eye_from_plate_matched(pixels, o);
  rep.matches = std::move(matches);
  rep.warnings.insert(rep.warnings.begin(), warnings.begin(), warnings.end());
  return rep;
}

HandEyeReport calibrate_hand_eye_from_plate(std::span<const std::vector<Eigen::Vector2d>> detections,
                                            const HandEyePlateOptions& o) noexcept {
  return detail::run_calibration_guarded<HandEyeReport>([&] { return calibrate_hand_eye_from_plate_unguarded(detections, o); },
                                                 [](HandEyeReport& r) -> auto& { return r; });
}

// ---------------------------------------------------------------------------------------------
// AX = XB
// ---------------------------------------------------------------------------------------------

namespace {

// Residual of board point P in image i, in pixels, unit weight:
//   Y       = Exp(db) * (RB0 P) + tB0 + dbt                      (board point in the base frame)
//   Q       = flange_from_base_i * Y                              (known robot pose)
//   X_c     = Exp(dx) * (RX0 Q) + tX0 + dxt                       (camera_from_flange, left perturbation)
//   r       = pixel_from_normalized(X_c.xy / X_c.z) - measured
// Both unknowns are perturbed on the left around their starting estimates (exact Exp), so the
// covariance of dx is in the same tangent space as the plate method's.
struct StationResidual {
  StationResidual(const CameraModel& c, const Eigen::Vector3d& rb_p, const Eigen::Vector3d& tb0, const Transform& flange_from_base,
                  const Eigen::Matrix3d& rx0, const Eigen::Vector3d& tx0, const Eigen::Vector2d& m)
      : c_(c), rbp_(rb_p), tb0_(tb0), fb_(flange_from_base), rx0_(rx0), tx0_(tx0), m_(m) {}
  template <typename T>
  bool operator()(const T* const dx, const T* const db, T* r) const {
    const T p[3] = {T(rbp_.x()), T(rbp_.y()), T(rbp_.z())};
    T y[3];
    ceres::AngleAxisRotatePoint(db, p, y);
    for (int k = 0; k < 3; ++k) y[k] += T(tb0_(k)) + db[3 + k];
    T qx[3];
    for (int i = 0; i < 3; ++i)
      qx[i] = T(fb_.linear()(i, 0)) * y[0] + T(fb_.linear()(i, 1)) * y[1] + T(fb_.linear()(i, 2)) * y[2] + T(fb_.translation()(i));
    T rq[3];
    for (int i = 0; i < 3; ++i) rq[i] = T(rx0_(i, 0)) * qx[0] + T(rx0_(i, 1)) * qx[1] + T(rx0_(i, 2)) * qx[2];
    T xc[3];
    ceres::AngleAxisRotatePoint(dx, rq, xc);
    for (int k = 0; k < 3; ++k) xc[k] += T(tx0_(k)) + dx[3 + k];
    if (!(xc[2] > T(1e-9))) return false;
    T u, v;
    pixel_from_normalized_t(c_, xc[0] / xc[2], xc[1] / xc[2], u, v);
    r[0] = u - T(m_.x());
    r[1] = v - T(m_.y());
    return true;
  }
  const CameraModel& c_;
  Eigen::Vector3d rbp_, tb0_;
  Transform fb_;
  Eigen::Matrix3d rx0_;
  Eigen::Vector3d tx0_;
  Eigen::Vector2d m_;
};

std::optional<Transform> board_pose(const CameraModel& camera, const std::vector<Eigen::Vector3d>& model,
                                    const std::vector<Eigen::Vector2d>& px) {
  std::vector<cv::Point3d> o3;
  std::vector<cv::Point2d> i2;
  for (std::size_t j = 0; j < model.size(); ++j) {
    const UndistortReport u = undistort_pixel(camera, px[j]);
    if (!u.converged) return std::nullopt;
    o3.emplace_back(model[j].x(), model[j].y(), model[j].z());
    i2.emplace_back(u.normalized.x(), u.normalized.y());
  }
  cv::Vec3d rv, tv;
  try {
    if (!cv::solvePnP(o3, i2, cv::Matx33d::eye(), cv::noArray(), rv, tv, false, cv::SOLVEPNP_ITERATIVE)) return std::nullopt;
  } catch (const cv::Exception&) {
    return std::nullopt;
  }
  return make_transform(so3_exp(Eigen::Vector3d(rv[0], rv[1], rv[2])), Eigen::Vector3d(tv[0], tv[1], tv[2]));
}

cv::Mat cv_mat(const Eigen::Matrix3d& r) {
  cv::Mat m(3, 3, CV_64F);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) m.at<double>(i, j) = r(i, j);
  return m;
}
cv::Mat cv_vec(const Eigen::Vector3d& t) {
  cv::Mat m(3, 1, CV_64F);
  for (int i = 0; i < 3; ++i) m.at<double>(i) = t(i);
  return m;
}

}  // namespace

namespace {

double rotation_deg_between(const Transform& a, const Transform& b) {
  return rad_to_deg(rotation_angle_between(a.linear(), b.linear()));
}

double median_of(std::vector<double> v) {
  if (v.empty()) return 0.0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  if (v.size() % 2 == 1) return *mid;
  return (*mid + *std::max_element(v.begin(), mid)) / 2.0;
}

}  // namespace

// The medoid (the usable method with the least summed distance to the others, rotation and
// translation each relative to their median, so neither unit dominates) anchors the consensus;
// the spread is the median distance of the usable methods from the medoid.
HandEyeConsensus hand_eye_consensus(std::vector<HandEyeMethodResult>& methods, const HandEyeConsensusOptions& o) {
  HandEyeConsensus out;
  double& spread_deg = out.spread_rotation_deg;
  double& spread_mm = out.spread_translation_mm;
  std::vector<std::string>& warnings = out.warnings;
  std::vector<std::size_t> usable;
  for (std::size_t i = 0; i < methods.size(); ++i)
    if (methods[i].usable) usable.push_back(i);
  if (usable.empty()) return out;
  std::size_t medoid = usable.front();
  if (usable.size() >= 3) {
    std::vector<double> all_deg, all_mm;
    for (std::size_t a : usable)
      for (std::size_t b : usable)
        if (a < b) {
          all_deg.push_back(rotation_deg_between(methods[a].camera_from_flange, methods[b].camera_from_flange));
          all_mm.push_back((methods[a].camera_from_flange.translation() - methods[b].camera_from_flange.translation()).norm());
        }
    const double scale_deg = std::max(median_of(all_deg), 1e-9), scale_mm = std::max(median_of(all_mm), 1e-9);
    double best = std::numeric_limits<double>::infinity();
    for (std::size_t a : usable) {
      double sum = 0;
      for (std::size_t b : usable)
        sum += rotation_deg_between(methods[a].camera_from_flange, methods[b].camera_from_flange) / scale_deg +
               (methods[a].camera_from_flange.translation() - methods[b].camera_from_flange.translation()).norm() / scale_mm;
      if (sum < best) {
        best = sum;
        medoid = a;
      }
    }
  }
  const Transform& anchor = methods[medoid].camera_from_flange;
  // The medoid's own distance (0) counts: with three methods the spread is then the nearer
  // other one's distance, so the farther one can stand out; with five and two outliers the
  // median is still one of the three that agree.
  std::vector<double> from_deg, from_mm;
  for (std::size_t a : usable) {
    HandEyeMethodResult& m = methods[a];
    m.rotation_deg_from_consensus = rotation_deg_between(m.camera_from_flange, anchor);
    m.translation_mm_from_consensus = (m.camera_from_flange.translation() - anchor.translation()).norm();
    from_deg.push_back(m.rotation_deg_from_consensus);
    from_mm.push_back(m.translation_mm_from_consensus);
  }
  spread_deg = median_of(from_deg);
  spread_mm = median_of(from_mm);
  const double limit_deg = std::max(o.spread_factor * spread_deg, o.rotation_floor_deg);
  const double limit_mm = std::max(o.spread_factor * spread_mm, o.translation_floor_mm);
  Eigen::Matrix3d rotation_sum = Eigen::Matrix3d::Zero();
  Eigen::Vector3d translation_sum = Eigen::Vector3d::Zero();
  int agreeing = 0;
  for (std::size_t a : usable) {
    HandEyeMethodResult& m = methods[a];
    // Fewer than three methods have no spread to measure against: none is singled out.
    m.disagrees = usable.size() >= 3 && (m.rotation_deg_from_consensus > limit_deg || m.translation_mm_from_consensus > limit_mm);
    if (m.disagrees) continue;
    rotation_sum += m.camera_from_flange.linear();
    translation_sum += m.camera_from_flange.translation();
    ++agreeing;
  }
  const Transform consensus = make_transform(nearest_rotation(rotation_sum), translation_sum / static_cast<double>(agreeing));
  out.agreeing = agreeing;
  out.camera_from_flange = consensus;
  for (std::size_t a : usable) {
    HandEyeMethodResult& m = methods[a];
    m.rotation_deg_from_consensus = rotation_deg_between(m.camera_from_flange, consensus);
    m.translation_mm_from_consensus = (m.camera_from_flange.translation() - consensus.translation()).norm();
    if (!m.disagrees) continue;
    char line[320];
    std::snprintf(line, sizeof line,
                  "the %s method disagrees with the others by %.3f deg / %.2f mm (their spread: %.3f deg / %.2f mm); "
                  "left out of the start of the refinement",
                  m.method.c_str(), m.rotation_deg_from_consensus, m.translation_mm_from_consensus, spread_deg, spread_mm);
    warnings.emplace_back(line);
  }
  return out;
}


// The body of calibrate_hand_eye_ax_xb; throws what OpenCV or the allocator throw.
static HandEyeAxXbReport calibrate_hand_eye_ax_xb_unguarded(std::span<const HandEyeStation> stations, const HandEyeAxXbOptions& o) {
  HandEyeAxXbReport out;
  HandEyeReport& rep = out.hand_eye;
  rep.status = CalibrationStatus::bad_input;
  if (std::string p = camera_model_problem(o.camera); !p.empty()) {
    rep.reason = "camera: " + p;
    return out;
  }
  if (std::string p = board_model_problem(o.board); !p.empty()) {
    rep.reason = "board: " + p;
    return out;
  }
  if (stations.size() < static_cast<std::size_t>(std::max(3, o.min_stations))) {
    rep.reason = "too few robot poses with the board: " + std::to_string(stations.size()) + " (at least " +
                 std::to_string(std::max(3, o.min_stations)) + ")";
    return out;
  }
  const std::vector<Eigen::Vector3d> model = board_points(o.board);
  std::vector<std::vector<Eigen::Vector2d>> px;
  std::vector<Transform> cam_from_board;
  for (const HandEyeStation& s : stations) {
    if (s.points_px.size() != model.size()) {
      rep.reason = s.name + ": expected " + std::to_string(model.size()) + " board points, got " + std::to_string(s.points_px.size());
      return out;
    }
    px.push_back(s.points_px);
    const auto pose = board_pose(o.camera, model, s.points_px);
    if (!pose) {
      rep.status = CalibrationStatus::failed;
      rep.reason = s.name + ": no board pose (PnP failed)";
      return out;
    }
    cam_from_board.push_back(*pose);
  }
  // A symmetric board may be found in reversed order (rotated by 180 degrees) in some images.
  // Rotation angles are invariant under AX = XB, so the order whose camera motion turns by the
  // same angle as the flange motion relative to image 0 is the consistent one.
  if (o.board.kind != BoardKind::acircles) {
    for (std::size_t i = 1; i < stations.size(); ++i) {
      const double flange_angle = rotation_angle_between(stations[i].base_from_flange.linear(), stations[0].base_from_flange.linear());
      const auto cam_angle = [&](const Transform& c) { return rotation_angle_between(c.linear(), cam_from_board[0].linear()); };
      std::vector<Eigen::Vector2d> rev(px[i].rbegin(), px[i].rend());
      const auto pose = board_pose(o.camera, model, rev);
      if (pose && std::abs(cam_angle(*pose) - flange_angle) < std::abs(cam_angle(cam_from_board[i]) - flange_angle)) {
        px[i] = rev;
        cam_from_board[i] = *pose;
      }
    }
  }
  // Degenerate motions: the relative rotations must turn about at least two distinct axes.
  {
    std::vector<Eigen::Vector3d> axes;
    for (std::size_t i = 0; i < stations.size(); ++i)
      for (std::size_t j = i + 1; j < stations.size(); ++j) {
        const Eigen::Vector3d w =
            so3_log(stations[i].base_from_flange.linear().transpose() * stations[j].base_from_flange.linear());
        if (w.norm() > deg_to_rad(o.min_rotation_deg)) axes.push_back(w.normalized());
      }
    double max_sin = 0;
    for (std::size_t i = 0; i < axes.size(); ++i)
      for (std::size_t j = i + 1; j < axes.size(); ++j) max_sin = std::max(max_sin, axes[i].cross(axes[j]).norm());
    if (axes.size() < 2 || max_sin < std::sin(deg_to_rad(10.0))) {
      rep.status = CalibrationStatus::failed;
      rep.reason = "degenerate robot poses: the flange must rotate by more than " + std::to_string(o.min_rotation_deg) +
                   " degrees about at least two different axes between the images";
      return out;
    }
  }
  std::vector<cv::Mat> r_g2b, t_g2b, r_t2c, t_t2c;
  for (std::size_t i = 0; i < stations.size(); ++i) {
    r_g2b.push_back(cv_mat(stations[i].base_from_flange.linear()));
    t_g2b.push_back(cv_vec(stations[i].base_from_flange.translation()));
    r_t2c.push_back(cv_mat(cam_from_board[i].linear()));
    t_t2c.push_back(cv_vec(cam_from_board[i].translation()));
  }
  const std::pair<const char*, cv::HandEyeCalibrationMethod> methods[] = {
      {"Tsai", cv::CALIB_HAND_EYE_TSAI},       {"Park", cv::CALIB_HAND_EYE_PARK},
      {"Horaud", cv::CALIB_HAND_EYE_HORAUD},   {"Andreff", cv::CALIB_HAND_EYE_ANDREFF},
      {"Daniilidis", cv::CALIB_HAND_EYE_DANIILIDIS}};
  // Board in the base frame from image i given a hand-eye X: base_from_flange_i * X^-1 * camera_from_board_i.
  const auto base_from_board_mean = [&](const Transform& x) {
    Eigen::Matrix3d rs = Eigen::Matrix3d::Zero();
    Eigen::Vector3d ts = Eigen::Vector3d::Zero();
    for (std::size_t i = 0; i < stations.size(); ++i) {
      const Transform b = stations[i].base_from_flange * x.inverse() * cam_from_board[i];
      rs += b.linear();
      ts += b.translation();
    }
    return make_transform(nearest_rotation(rs), ts / static_cast<double>(stations.size()));
  };
  bool any_usable = false;
  for (const auto& [name, method] : methods) {
    HandEyeMethodResult mr;
    mr.method = name;
    try {
      cv::Mat r, t;
      cv::calibrateHandEye(r_g2b, t_g2b, r_t2c, t_t2c, r, t, method);
      Eigen::Matrix3d re;
      Eigen::Vector3d te;
      for (int a = 0; a < 3; ++a) {
        te(a) = t.at<double>(a);
        for (int b = 0; b < 3; ++b) re(a, b) = r.at<double>(a, b);
      }
      if (re.allFinite() && te.allFinite()) {
        mr.camera_from_flange = make_transform(nearest_rotation(re), te).inverse();  // OpenCV gives cam2gripper
        mr.usable = true;
        any_usable = true;
      }
    } catch (const cv::Exception&) {
      mr.usable = false;
    }
    out.methods.push_back(mr);
  }
  if (!any_usable) {
    rep.status = CalibrationStatus::failed;
    rep.reason = "no hand-eye method gave a usable start";
    return out;
  }
  HandEyeConsensus consensus = hand_eye_consensus(out.methods, o.consensus);
  out.spread_rotation_deg = consensus.spread_rotation_deg;
  out.spread_translation_mm = consensus.spread_translation_mm;
  rep.warnings.insert(rep.warnings.end(), consensus.warnings.begin(), consensus.warnings.end());
  Transform x0 = consensus.camera_from_flange;
  if (consensus.agreeing < 3) {
    // Too few agree to call anything a consensus: the method that reprojects best starts it.
    double best_ss = std::numeric_limits<double>::infinity();
    for (const HandEyeMethodResult& m : out.methods) {
      if (!m.usable) continue;
      const Transform b = base_from_board_mean(m.camera_from_flange);
      double ss = 0;
      for (std::size_t i = 0; i < stations.size(); ++i)
        for (std::size_t j = 0; j < model.size(); ++j) {
          const auto p = project(o.camera, m.camera_from_flange * stations[i].base_from_flange.inverse() * b * model[j]);
          ss += p ? (*p - px[i][j]).squaredNorm() : 1e18;
        }
      if (ss < best_ss) {
        best_ss = ss;
        x0 = m.camera_from_flange;
      }
    }
  }
  out.consensus_camera_from_flange = x0;
  const Transform b0 = base_from_board_mean(x0);
  double dx[6] = {0, 0, 0, 0, 0, 0}, db[6] = {0, 0, 0, 0, 0, 0};
  ceres::Problem problem;
  const Eigen::Matrix3d rx0 = x0.linear(), rb0 = b0.linear();
  const Eigen::Vector3d tx0 = x0.translation(), tb0 = b0.translation();
  for (std::size_t i = 0; i < stations.size(); ++i) {
    const Transform fb = stations[i].base_from_flange.inverse();
    for (std::size_t j = 0; j < model.size(); ++j)
      problem.AddResidualBlock(new ceres::AutoDiffCostFunction<StationResidual, 2, 6, 6>(
                                   new StationResidual(o.camera, rb0 * model[j], tb0, fb, rx0, tx0, px[i][j])),
                               nullptr, dx, db);
  }
  ceres::Solver::Summary summary;
  ceres::Solve(solver_options(), &problem, &summary);
  if (!summary.IsSolutionUsable()) {
    rep.status = CalibrationStatus::failed;
    rep.reason = "joint refinement failed: " + summary.message;
    return out;
  }
  rep.camera_from_flange =
      make_transform(so3_exp(Eigen::Vector3d(dx[0], dx[1], dx[2])) * rx0, tx0 + Eigen::Vector3d(dx[3], dx[4], dx[5]));
  out.base_from_board =
      make_transform(so3_exp(Eigen::Vector3d(db[0], db[1], db[2])) * rb0, tb0 + Eigen::Vector3d(db[3], db[4], db[5]));
  // Covariance of dx with db marginalized; the perturbation is re-based at the solution only to
  // first order (dx is small after one solve), which is what the stated standard deviations need.
  ceres::Covariance::Options co;
  co.algorithm_type = ceres::DENSE_SVD;
  ceres::Covariance cov(co);
  const std::vector<std::pair<const double*, const double*>> blocks = {{dx, dx}};
  const std::size_t nres = 2 * stations.size() * model.size();
  rep.sigma_px = nres > 12 ? std::sqrt(2.0 * summary.final_cost / static_cast<double>(nres - 12)) : 0.0;
  if (cov.Compute(blocks, &problem)) {
    double m[36];
    cov.GetCovarianceBlock(dx, dx, m);
    rep.covariance = Eigen::Map<Eigen::Matrix<double, 6, 6, Eigen::RowMajor>>(m) * (rep.sigma_px * rep.sigma_px);
    rep.stddev = stddev_from_covariance(rep.covariance);
  } else {
    rep.status = CalibrationStatus::failed;
    rep.reason = "the poses do not determine the hand-eye transform (singular covariance)";
    return out;
  }
  double ss_all = 0;
  for (std::size_t i = 0; i < stations.size(); ++i) {
    double ss = 0;
    for (std::size_t j = 0; j < model.size(); ++j) {
      HoleResidual r;
      r.image = i;
      r.id = std::to_string(j);
      r.measured_px = px[i][j];
      const auto p = project(o.camera, rep.camera_from_flange * stations[i].base_from_flange.inverse() * out.base_from_board * model[j]);
      r.predicted_px = p ? *p : Eigen::Vector2d::Constant(std::nan(""));
      r.residual_px = (r.predicted_px - r.measured_px).norm();
      ss += r.residual_px * r.residual_px;
      rep.residuals.push_back(r);
    }
    ss_all += ss;
    out.station_rms_px.push_back(std::sqrt(ss / static_cast<double>(model.size())));
  }
  rep.rms_px = std::sqrt(ss_all / static_cast<double>(stations.size() * model.size()));
  for (HandEyeMethodResult& mr : out.methods) {
    if (!mr.usable) continue;
    mr.rotation_deg_from_refined = rad_to_deg(rotation_angle_between(mr.camera_from_flange.linear(), rep.camera_from_flange.linear()));
    mr.translation_mm_from_refined = (mr.camera_from_flange.translation() - rep.camera_from_flange.translation()).norm();
    out.methods_max_rotation_deg = std::max(out.methods_max_rotation_deg, mr.rotation_deg_from_refined);
    out.methods_max_translation_mm = std::max(out.methods_max_translation_mm, mr.translation_mm_from_refined);
  }
  rep.status = CalibrationStatus::ok;
  return out;
}

HandEyeAxXbReport calibrate_hand_eye_ax_xb(std::span<const HandEyeStation> stations, const HandEyeAxXbOptions& o) noexcept {
  return detail::run_calibration_guarded<HandEyeAxXbReport>([&] { return calibrate_hand_eye_ax_xb_unguarded(stations, o); },
                                                 [](HandEyeAxXbReport& r) -> auto& { return r.hand_eye; });
}

}  // namespace cellalign
