// Ready-made render scenes for the detector's tests and benchmarks: the paper's camera looking at
// a ring target or a drilled hole placed so that its true centre projects at a chosen pixel.
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/render.hpp"

#include <cstdint>

namespace cellalign {

// The paper's camera: 2448 x 2050, fx 7060.384, fy 7058.370, cx 1203.062, cy 1071.345,
// k1 -0.374, k2 0.218, p1 -0.00145, p2 0.00129.
CameraModel paper_scene_camera() noexcept;

// A target pose whose centre lies `distance_mm` from the camera centre (Euclidean, along the
// ray) on the ray of `centre_px` (distorted pixel), so its true centre projects exactly there.
// The plate is tilted by `tilt_deg` from fronto-parallel (normal against the optical axis) and
// recedes towards the image direction `tilt_azimuth_deg` (measured from +u towards +v): that
// side of the target is farther from the camera. Target x is the camera's x projected onto the
// plate. Throws std::invalid_argument for a distance <= 0, a tilt outside [0, 89] or a pixel
// with no ray.
Transform target_pose_at_pixel(const CameraModel& camera, double distance_mm, double tilt_deg,
                               double tilt_azimuth_deg, const Eigen::Vector2d& centre_px);

// The paper's camera, a dark-on-light ring target {3.0, 2.0, 1.0} mm, the given pose and seed,
// and RenderScene's defaults for light, blur, noise and texture.
RenderScene paper_ring_scene(double distance_mm, double tilt_deg, double tilt_azimuth_deg,
                             const Eigen::Vector2d& centre_px, std::uint64_t seed);

// The same with a drilled hole of 5 mm diameter (radius 2.5) through a 3 mm plate.
RenderScene paper_hole_scene(double distance_mm, double tilt_deg, double tilt_azimuth_deg,
                             const Eigen::Vector2d& centre_px, std::uint64_t seed);

// Unit normal of the plate in the camera frame: target +z, pointing to the camera's side
// (its z component is negative for a plate in front of the camera).
Eigen::Vector3d plane_normal_in_camera(const RenderScene& scene) noexcept;

}  // namespace cellalign
