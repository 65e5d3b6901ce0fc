// The plate hand-eye from images, detection included: every hole of the plate is found in each
// image, matched to the plate model and solved (calibration.hpp); then every hole is found again
// with the plate's normal in the camera frame, which the first solve gives and nothing before it
// can, so that each centre is corrected for perspective (for drilled holes, the bore wall hides
// part of the rim on one side: detection.hpp), and solved again from the corrected centres.
#pragma once

#include "cellalign/calibration.hpp"
#include "cellalign/detection.hpp"
#include "cellalign/image.hpp"

#include <cstddef>
#include <optional>
#include <span>
#include <string>
#include <vector>

namespace cellalign {

struct HandEyePlateImagesOptions {
  HandEyePlateOptions hand_eye;  // camera, plate, pixel sigma, leave-one-out
  // The detector's limits. Its target, camera, working distance and all_targets come from
  // `hand_eye`; its plane normal from the first solve.
  DetectionOptions detection;
  // A centre found with the normal replaces the first centre of a hole when it lies within this
  // of it (the correction moves a centre by tenths of a pixel).
  double max_correction_px = 3.0;
};

struct PlateImageHoles {
  std::vector<Eigen::Vector2d> first_px;                     // every target found, first pass
  std::vector<std::optional<Eigen::Vector2d>> first_hole_px; // per model hole, first pass (nullopt: unseen)
  std::vector<std::optional<Eigen::Vector2d>> hole_px;       // per model hole, as solved at the end
  std::vector<bool> corrected;                               // per model hole: hole_px is corrected
  std::string note;                                          // why nothing was corrected, if so
};

struct HandEyePlateImagesReport {
  // The final solve: from the corrected centres where there are any, else (or when that solve
  // fails, with a warning) the first. Its `matches` index each image's first_px.
  HandEyeReport hand_eye;
  HandEyeReport first;     // the solve from the uncorrected centres
  std::vector<PlateImageHoles> images;
  Eigen::Vector3d normal_flange = Eigen::Vector3d::UnitZ();  // best-fit plate normal, towards the camera
  std::size_t holes_seen = 0;      // model holes matched, over all images
  std::size_t holes_corrected = 0; // of those, corrected for perspective
  double max_shift_px = 0.0;       // largest move of a centre by the correction
  bool ok() const noexcept { return hand_eye.ok(); }
};

// `images[i]` is image i of the messages ("image i: ..."). An image of the wrong size, or one
// where no hole is found, is bad input; a failed second detection keeps the first centres and
// says so in that image's note. The normal corrects drilled holes through the detector's hole
// model and one-edge targets (flat discs) by the pole of the plate's vanishing line
// (detection.hpp). Never throws (bad_alloc aside).
HandEyePlateImagesReport calibrate_hand_eye_from_plate_images(std::span<const ImageView> images,
                                                              const HandEyePlateImagesOptions& options) noexcept;

// The plate's best-fit plane normal in the flange frame, oriented towards `towards_flange` (a
// point on the camera's side, flange frame). nullopt for fewer than 3 holes or holes on a line.
std::optional<Eigen::Vector3d> plate_normal_flange(const PlateModel& plate, const Eigen::Vector3d& towards_flange) noexcept;

}  // namespace cellalign
