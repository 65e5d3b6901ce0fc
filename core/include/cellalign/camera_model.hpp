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
