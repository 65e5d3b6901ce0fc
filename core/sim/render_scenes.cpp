#include "cellalign/render_scenes.hpp"

#include <cmath>
#include <stdexcept>
#include <string>

namespace cellalign {

CameraModel paper_scene_camera() noexcept {
  CameraModel c;
  c.width = 2448;
  c.height = 2050;
  c.fx = 7060.384;
  c.fy = 7058.370;
  c.cx = 1203.062;
  c.cy = 1071.345;
  c.k1 = -0.374;
  c.k2 = 0.218;
  c.p1 = -0.00145;
  c.p2 = 0.00129;
  return c;
}

Transform target_pose_at_pixel(const CameraModel& camera, double distance_mm, double tilt_deg,
                               double tilt_azimuth_deg, const Eigen::Vector2d& centre_px) {
  if (!std::isfinite(distance_mm) || !(distance_mm > 0.0)) {
    throw std::invalid_argument("target_pose_at_pixel: distance_mm must be positive, got " + std::to_string(distance_mm));
  }
  if (!std::isfinite(tilt_deg) || tilt_deg < 0.0 || tilt_deg > 89.0) {
    throw std::invalid_argument("target_pose_at_pixel: tilt_deg must be within [0, 89], got " + std::to_string(tilt_deg));
  }
  if (!std::isfinite(tilt_azimuth_deg)) throw std::invalid_argument("target_pose_at_pixel: tilt_azimuth_deg is not finite");
  const UndistortReport ray = undistort_pixel(camera, centre_px);
  if (!ray.converged) throw std::invalid_argument("target_pose_at_pixel: the centre pixel has no ray in this camera model");
  const Eigen::Vector3d position = distance_mm * Eigen::Vector3d(ray.normalized.x(), ray.normalized.y(), 1.0).normalized();

  const double tilt = deg_to_rad(tilt_deg);
  const double azimuth = deg_to_rad(tilt_azimuth_deg);
  // Leaning the normal towards the azimuth pushes that side of the plate away from the camera.
  const Eigen::Vector3d normal(std::sin(tilt) * std::cos(azimuth), std::sin(tilt) * std::sin(azimuth), -std::cos(tilt));
  // The tilt stays below 90 degrees, so camera x is never along the normal.
  const Eigen::Vector3d x_axis = (Eigen::Vector3d::UnitX() - normal.x() * normal).normalized();
  Eigen::Matrix3d rotation;
  rotation.col(0) = x_axis;
  rotation.col(1) = normal.cross(x_axis);
  rotation.col(2) = normal;
  return make_transform(rotation, position);
}

namespace {

RenderScene paper_scene(const TargetModel& target, double distance_mm, double tilt_deg, double tilt_azimuth_deg,
                        const Eigen::Vector2d& centre_px, std::uint64_t seed) {
  RenderScene scene;
  scene.camera = paper_scene_camera();
  scene.camera_from_target = target_pose_at_pixel(scene.camera, distance_mm, tilt_deg, tilt_azimuth_deg, centre_px);
  scene.target = target;
  scene.seed = seed;
  return scene;
}

}  // namespace

RenderScene paper_ring_scene(double distance_mm, double tilt_deg, double tilt_azimuth_deg,
                             const Eigen::Vector2d& centre_px, std::uint64_t seed) {
  TargetModel target;
  target.kind = TargetModel::Kind::ring;
  target.edge_radii_mm = {3.0, 2.0, 1.0};
  target.polarity = TargetModel::Polarity::dark_on_light;
  return paper_scene(target, distance_mm, tilt_deg, tilt_azimuth_deg, centre_px, seed);
}

RenderScene paper_hole_scene(double distance_mm, double tilt_deg, double tilt_azimuth_deg,
                             const Eigen::Vector2d& centre_px, std::uint64_t seed) {
  TargetModel target;
  target.kind = TargetModel::Kind::hole;
  target.edge_radii_mm = {2.5};
  target.polarity = TargetModel::Polarity::dark_on_light;
  target.plate_thickness_mm = 3.0;
  return paper_scene(target, distance_mm, tilt_deg, tilt_azimuth_deg, centre_px, seed);
}

Eigen::Vector3d plane_normal_in_camera(const RenderScene& scene) noexcept {
  return scene.camera_from_target.linear().col(2);
}

}  // namespace cellalign
