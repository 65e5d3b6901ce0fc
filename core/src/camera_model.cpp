#include "cellalign/camera_model.hpp"

#include <array>
#include <charconv>
#include <cmath>

namespace cellalign {

namespace {

struct RadialTerms {
  double r2 = 0.0;
  double factor = 1.0;      // 1 + k1 r2 + k2 r2^2 + k3 r2^3
  double derivative = 0.0;  // d factor / d r2
};

RadialTerms radial_terms(const CameraModel& camera, const Eigen::Vector2d& p) noexcept {
  RadialTerms t;
  t.r2 = p.squaredNorm();
  // Horner form, same polynomial as OpenCV.
  t.factor = 1.0 + t.r2 * (camera.k1 + t.r2 * (camera.k2 + t.r2 * camera.k3));
  t.derivative = camera.k1 + t.r2 * (2.0 * camera.k2 + 3.0 * t.r2 * camera.k3);
  return t;
}

Eigen::Matrix2d distortion_jacobian(const CameraModel& camera, const Eigen::Vector2d& p) noexcept {
  const double x = p.x();
  const double y = p.y();
  const RadialTerms t = radial_terms(camera, p);
  Eigen::Matrix2d j;
  j(0, 0) = t.factor + 2.0 * x * x * t.derivative + 2.0 * camera.p1 * y + 6.0 * camera.p2 * x;
  j(0, 1) = 2.0 * x * y * t.derivative + 2.0 * camera.p1 * x + 2.0 * camera.p2 * y;
  j(1, 0) = 2.0 * x * y * t.derivative + 2.0 * camera.p1 * x + 2.0 * camera.p2 * y;
  j(1, 1) = t.factor + 2.0 * y * y * t.derivative + 6.0 * camera.p1 * y + 2.0 * camera.p2 * x;
  return j;
}

// True when d/dr [r * radial(r^2)] = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 (s = r^2) stays positive on
// [0, s_max]. Beyond the first fold the polynomial maps several radii onto one, and the roots
// out there are artefacts of the fit, not rays the lens actually images.
bool radial_monotonic_up_to(const CameraModel& camera, double s_max) noexcept {
  const auto g = [&](double s) { return 1.0 + s * (3.0 * camera.k1 + s * (5.0 * camera.k2 + s * 7.0 * camera.k3)); };
  if (!(g(s_max) > 0.0)) return false;
  // g has its interior extrema where g'(s) = 3 k1 + 10 k2 s + 21 k3 s^2 = 0; g(0) = 1.
  const double qa = 21.0 * camera.k3;
  const double qb = 10.0 * camera.k2;
  const double qc = 3.0 * camera.k1;
  std::array<double, 2> roots{-1.0, -1.0};
  if (qa == 0.0) {
    if (qb != 0.0) roots[0] = -qc / qb;
  } else {
    const double disc = qb * qb - 4.0 * qa * qc;
    if (disc >= 0.0) {
      // Numerically stable form of the quadratic roots.
      const double q = -0.5 * (qb + std::copysign(std::sqrt(disc), qb));
      roots[0] = q / qa;
      if (q != 0.0) roots[1] = qc / q;
    }
  }
  for (const double s : roots) {
    if (s > 0.0 && s < s_max && !(g(s) > 0.0)) return false;
  }
  return true;
}

std::string format_double(double value) {
  std::array<char, 64> buffer{};
  const auto result = std::to_chars(buffer.data(), buffer.data() + buffer.size(), value);
  return std::string(buffer.data(), result.ptr);
}

}  // namespace

Eigen::Vector2d distort_normalized(const CameraModel& camera, const Eigen::Vector2d& undistorted) noexcept {
  Eigen::Vector2d d;
  distort_normalized_t(camera, undistorted.x(), undistorted.y(), d.x(), d.y());
  return d;
}

Eigen::Vector2d pixel_from_normalized(const CameraModel& camera, const Eigen::Vector2d& normalized) noexcept {
  Eigen::Vector2d pixel;
  pixel_from_normalized_t(camera, normalized.x(), normalized.y(), pixel.x(), pixel.y());
  return pixel;
}

std::optional<Eigen::Vector2d> project(const CameraModel& camera, const Eigen::Vector3d& point_camera) noexcept {
  // The negated test also rejects a NaN depth.
  if (!point_camera.allFinite() || !(point_camera.z() > 0.0)) return std::nullopt;
  const Eigen::Vector2d pixel = pixel_from_normalized(camera, point_camera.head<2>() / point_camera.z());
  if (!pixel.allFinite()) return std::nullopt;
  return pixel;
}

Eigen::Matrix2d pixel_from_normalized_jacobian(const CameraModel& camera, const Eigen::Vector2d& normalized) noexcept {
  Eigen::Matrix2d k;
  k << camera.fx, camera.skew, 0.0, camera.fy;
  return k * distortion_jacobian(camera, normalized);
}

UndistortReport undistort_pixel(const CameraModel& camera, const Eigen::Vector2d& pixel,
                                const UndistortOptions& options) noexcept {
  UndistortReport report;
  const double yd = (pixel.y() - camera.cy) / camera.fy;
  const double xd = (pixel.x() - camera.cx - camera.skew * yd) / camera.fx;
  Eigen::Vector2d x(xd, yd);
  Eigen::Vector2d residual = pixel_from_normalized(camera, x) - pixel;
  double residual_norm = residual.norm();

  while (std::isfinite(residual_norm) && residual_norm > options.tolerance_px &&
         report.iterations < options.max_iterations) {
    const Eigen::Matrix2d j = pixel_from_normalized_jacobian(camera, x);
    const double det = j(0, 0) * j(1, 1) - j(0, 1) * j(1, 0);
    if (!std::isfinite(det) || det == 0.0) break;
    // Explicit 2x2 inverse: cheaper than a decomposition and exact enough for a Newton step.
    const Eigen::Vector2d step(( j(1, 1) * residual.x() - j(0, 1) * residual.y()) / det,
                               (-j(1, 0) * residual.x() + j(0, 0) * residual.y()) / det);
    ++report.iterations;
    // Halve the step while it makes things worse: near the border of a strongly distorted image
    // a full step can overshoot, and without this the iteration may wander off or cycle.
    double scale = 1.0;
    Eigen::Vector2d candidate = x - step;
    Eigen::Vector2d candidate_residual = pixel_from_normalized(camera, candidate) - pixel;
    double candidate_norm = candidate_residual.norm();
    for (int halvings = 0; halvings < 30 && !(candidate_norm < residual_norm); ++halvings) {
      scale *= 0.5;
      candidate = x - scale * step;
      candidate_residual = pixel_from_normalized(camera, candidate) - pixel;
      candidate_norm = candidate_residual.norm();
    }
    if (!(candidate_norm < residual_norm)) break;  // stalled at rounding level or a local minimum
    x = candidate;
    residual = candidate_residual;
    residual_norm = candidate_norm;
  }

  report.normalized = x;
  report.residual_px = residual_norm;
  const bool within_tolerance = x.allFinite() && std::isfinite(residual_norm) && residual_norm <= options.tolerance_px;
  // A pixel that is matched only past the fold of the distortion (or mirrored through the centre,
  // where the radial factor is negative) has no physical ray: refuse it rather than return it.
  const Eigen::Matrix2d jd = distortion_jacobian(camera, x);
  const double det = jd(0, 0) * jd(1, 1) - jd(0, 1) * jd(1, 0);
  report.converged = within_tolerance && radial_terms(camera, x).factor > 0.0 && det > 0.0 &&
                     radial_monotonic_up_to(camera, x.squaredNorm());
  return report;
}

Eigen::Matrix3d camera_matrix(const CameraModel& camera) noexcept {
  Eigen::Matrix3d k;
  k << camera.fx, camera.skew, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0;
  return k;
}

std::string camera_model_problem(const CameraModel& camera) {
  if (camera.width <= 0) return "width: expected a positive integer, got " + std::to_string(camera.width);
  if (camera.height <= 0) return "height: expected a positive integer, got " + std::to_string(camera.height);

  struct Named {
    const char* name;
    double value;
  };
  const std::array<Named, 2> positive{{{"fx", camera.fx}, {"fy", camera.fy}}};
  for (const Named& p : positive) {
    if (!std::isfinite(p.value) || !(p.value > 0.0)) {
      return std::string(p.name) + ": expected a positive finite number, got " + format_double(p.value);
    }
  }
  const std::array<Named, 8> finite{{{"cx", camera.cx},
                                     {"cy", camera.cy},
                                     {"skew", camera.skew},
                                     {"k1", camera.k1},
                                     {"k2", camera.k2},
                                     {"p1", camera.p1},
                                     {"p2", camera.p2},
                                     {"k3", camera.k3}}};
  for (const Named& p : finite) {
    if (!std::isfinite(p.value)) return std::string(p.name) + ": expected a finite number, got " + format_double(p.value);
  }
  return {};
}

}  // namespace cellalign
