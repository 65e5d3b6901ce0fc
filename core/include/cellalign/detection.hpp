// Sub-pixel detection of the locating point's centre in one frame: ring targets and drilled
// holes, with the perspective (eccentricity) correction, or a clear refusal with a reason.
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/image.hpp"
#include "cellalign/target.hpp"

#include <optional>
#include <string>
#include <vector>

namespace cellalign {

struct DetectionOptions {
  TargetModel target;
  CameraModel camera;
  double working_distance_mm = 220.0;  // expected size in pixels comes from this and the model
  double size_tolerance = 0.35;        // accepted relative deviation of the apparent size
  // Region of interest: when the expected position is known, search only within this radius.
  std::optional<Eigen::Vector2d> expected_px;
  double roi_radius_px = 300.0;
  // Unit normal of the target plane in the camera frame, when known (holes: from the robot pose
  // and a first solve). Without it a hole's centre is reported uncorrected.
  std::optional<Eigen::Vector3d> plane_normal_camera;
  bool all_targets = false;  // calibration plates: return every target, sorted
  double min_contrast_grey = 20.0;   // 8-bit scale
  double max_blur_sigma_px = 4.0;    // beyond this: out_of_focus
};

enum class DetectionStatus {
  ok,
  no_target,
  several_targets,
  cut_by_border,
  out_of_focus,
  low_contrast,
  wrong_size,
  bad_image,
};
const char* to_string(DetectionStatus status) noexcept;

struct Ellipse {
  Eigen::Vector2d centre = Eigen::Vector2d::Zero();  // undistorted pixel coordinates
  double semi_major = 0, semi_minor = 0;             // px
  double angle_rad = 0;                              // of the major axis from +u
};

struct Detection {
  Eigen::Vector2d centre_px = Eigen::Vector2d::Zero();  // distorted pixel coordinates (the session's `pixel`)
  std::vector<Ellipse> edges;                           // fitted edges, outermost first
  double quality = 0.0;                                 // 0..1
  double sigma_px = 0.0;                                // standard deviation of centre_px per axis
  bool perspective_corrected = false;
  std::string note;                                     // e.g. "hole: no plane normal, centre not corrected"
  std::vector<Eigen::Vector2d> edge_points_px;          // for overlays (distorted)
};

struct DetectionReport {
  DetectionStatus status = DetectionStatus::bad_image;
  std::string reason;              // one line, empty when ok
  std::vector<Detection> targets;  // one when ok (all_targets: every one, sorted by v then u)
  bool ok() const noexcept { return status == DetectionStatus::ok; }
};

// Never throws: bad input of any kind is a refusal with a reason.
DetectionReport detect_target(const ImageView& image, const DetectionOptions& options) noexcept;

}  // namespace cellalign
