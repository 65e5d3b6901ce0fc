// Pinhole camera with Brown–Conrady distortion, exactly as OpenCV defines it.
//
// Normalized coordinates (x, y) = (X/Z, Y/Z) in the camera frame are distorted by
//   r2 = x^2 + y^2,  radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
//   xd = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
//   yd = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
// and mapped to pixels by u = fx xd + skew yd + cx, v = fy yd + cy.
// (OpenCV's projectPoints ignores the skew entry of its camera matrix; with skew = 0 both agree.)
#pragma once

#include <Eigen/Core>
#include <optional>
#include <string>

namespace cellalign {

struct CameraModel {
  int width = 0;
  int height = 0;
  double fx = 0, fy = 0, skew = 0, cx = 0, cy = 0;
  double k1 = 0, k2 = 0, p1 = 0, p2 = 0, k3 = 0;
};

struct UndistortOptions {
  int max_iterations = 50;
  double tolerance_px = 1e-9;  // converged when the re-distorted point is this close, in pixels
};

struct UndistortReport {
  Eigen::Vector2d normalized = Eigen::Vector2d::Zero();  // undistorted (x, y)
  int iterations = 0;
  double residual_px = 0.0;  // distance of distort(normalized) to the input pixel
  bool converged = false;
};

// The one definition of the model, for any scalar type (double here, ceres::Jet in the
// refinement's cost functor): normalized (x, y) to distorted (xd, yd), and to pixels (u, v).
template <typename T>
void distort_normalized_t(const CameraModel& c, const T& x, const T& y, T& xd, T& yd) {
  const T r2 = x * x + y * y;
  const T radial = T(1.0) + r2 * (T(c.k1) + r2 * (T(c.k2) + r2 * T(c.k3)));  // Horner, as OpenCV
  const T xy2 = T(2.0) * x * y;
  xd = x * radial + T(c.p1) * xy2 + T(c.p2) * (r2 + T(2.0) * x * x);
  yd = y * radial + T(c.p1) * (r2 + T(2.0) * y * y) + T(c.p2) * xy2;
}
template <typename T>
void pixel_from_normalized_t(const CameraModel& c, const T& x, const T& y, T& u, T& v) {
  T xd, yd;
  distort_normalized_t(c, x, y, xd, yd);
  u = T(c.fx) * xd + T(c.skew) * yd + T(c.cx);
  v = T(c.fy) * yd + T(c.cy);
}

// Applies the distortion to normalized coordinates.
Eigen::Vector2d distort_normalized(const CameraModel& camera, const Eigen::Vector2d& undistorted) noexcept;

// Normalized undistorted coordinates to pixels (distortion applied).
Eigen::Vector2d pixel_from_normalized(const CameraModel& camera, const Eigen::Vector2d& normalized) noexcept;

// Projects a point in the camera frame to pixels. Empty when the point is not in front of the
// camera (Z <= 0) or the result is not finite.
std::optional<Eigen::Vector2d> project(const CameraModel& camera, const Eigen::Vector3d& point_camera) noexcept;

// Inverts the distortion by Newton iteration on pixel_from_normalized, starting from the
// distorted normalized point; checks convergence in pixels.
UndistortReport undistort_pixel(const CameraModel& camera, const Eigen::Vector2d& pixel,
                                const UndistortOptions& options = {}) noexcept;

// Jacobian of pixel_from_normalized with respect to the normalized coordinates (2x2).
Eigen::Matrix2d pixel_from_normalized_jacobian(const CameraModel& camera, const Eigen::Vector2d& normalized) noexcept;

// The 3x3 matrix K (fx skew cx; 0 fy cy; 0 0 1).
Eigen::Matrix3d camera_matrix(const CameraModel& camera) noexcept;

// Empty when the model is usable; otherwise a message naming the offending parameter and value
// (for example "fx: expected a positive finite number, got -3"). Throws only std::bad_alloc.
std::string camera_model_problem(const CameraModel& camera);

}  // namespace cellalign
