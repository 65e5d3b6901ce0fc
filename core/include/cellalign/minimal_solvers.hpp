// Closed-form and minimal solvers for the generalized (non-central) absolute pose problem.
//
// Every image gives one ray in the robot base frame, from its own camera centre. The unknown is
// base_from_workpiece: for observation k, base_from_workpiece * point_k lies on ray_k.
#pragma once

#include "cellalign/geometry.hpp"

#include <array>
#include <optional>
#include <span>
#include <vector>

namespace cellalign {

// A ray in the base frame: camera centre and unit direction (pointing into the scene).
struct Ray {
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  Eigen::Vector3d direction = Eigen::Vector3d::UnitZ();
};

// Generalized P3P (gP3P): all rigid transforms T = base_from_workpiece with T * points[k] on
// rays[k] at positive depth, k = 0, 1, 2. Up to 8 solutions (the problem reduces to an octic
// polynomial in the first depth). Writes them to `solutions` and returns how many. Degenerate
// input (coincident or collinear points, parallel coincident rays) gives 0 or fewer solutions.
int solve_generalized_p3p(const std::array<Ray, 3>& rays, const std::array<Eigen::Vector3d, 3>& points,
                          std::array<Transform, 8>& solutions) noexcept;

// Rigid transform dst_from_src minimizing sum |dst_k - (R src_k + t)|^2 (Kabsch / Umeyama without
// scale, det(R) = +1). Empty when fewer than 3 points or they are collinear.
std::optional<Transform> align_point_sets(std::span<const Eigen::Vector3d> src,
                                          std::span<const Eigen::Vector3d> dst) noexcept;

// Least-squares intersection of rays: the point minimizing the sum of squared distances to the
// rays. Empty when fewer than 2 rays or they are (nearly) parallel.
std::optional<Eigen::Vector3d> intersect_rays(std::span<const Ray> rays) noexcept;

// Closed-form n-point initializer: for every locating point seen in two or more images, the rays
// are intersected in the base frame; the intersections are aligned to the workpiece points.
// point_of_ray[k] is the index into `points` of ray k. Empty when fewer than 3 non-collinear
// points have two or more usable rays. Throws only std::bad_alloc.
std::optional<Transform> solve_from_ray_intersections(std::span<const Ray> rays,
                                                      std::span<const std::size_t> point_of_ray,
                                                      std::span<const Eigen::Vector3d> points);

// The paper's linear method (its eqs. 4 to 7), faithfully: with M_k = K * camera_from_flange *
// inverse(base_from_flange_k) (3x4) and the UNDISTORTED pixel (u_k, v_k) of point P_k,
//  1. least squares on the 2N x 12 system of eq. 5 for [r1 r2 r3 t] (N >= 6),
//  2. nearest rotation R' = U V^T (det +1),
//  3. translation re-solved linearly with R' fixed (eq. 7).
struct PaperLinearObservation {
  Eigen::Matrix<double, 3, 4> projection;  // M_k
  Eigen::Vector2d pixel;                   // undistorted pixel (u, v)
  Eigen::Vector3d point;                   // P_k, workpiece frame
};
// Empty with fewer than 6 observations or a rank-deficient system. Throws only std::bad_alloc.
std::optional<Transform> solve_paper_linear(std::span<const PaperLinearObservation> observations);

}  // namespace cellalign
