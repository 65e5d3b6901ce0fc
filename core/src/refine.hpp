// Internal: the Ceres refinement of base_from_workpiece over pixel residuals. Kept out of the
// public headers so only refine.cpp pays for including Ceres.
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"

#include <span>

namespace cellalign::detail {

struct RefineObservation {
  Eigen::Vector3d point_workpiece = Eigen::Vector3d::Zero();
  Transform camera_from_base = Transform::Identity();
  Eigen::Vector2d pixel = Eigen::Vector2d::Zero();          // measured, distorted
  Eigen::Matrix2d whitening = Eigen::Matrix2d::Identity();  // W with W^T W = Sigma^-1
};

struct RefineResult {
  Transform base_from_workpiece = Transform::Identity();
  int iterations = 0;
  bool usable = false;  // Ceres reported a usable solution
  double cost = 0.0;    // 0.5 * sum of squared whitened residuals
};

// Levenberg–Marquardt (Ceres, dense QR) from `initial`. Throws only std::bad_alloc.
RefineResult refine_reprojection(const CameraModel& camera, std::span<const RefineObservation> observations,
                                 const Transform& initial, int max_iterations);

}  // namespace cellalign::detail
