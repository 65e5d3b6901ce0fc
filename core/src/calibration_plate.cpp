// The plate hand-eye from images, with the perspective correction (calibration_plate.hpp).
#include "cellalign/calibration_plate.hpp"

#include "calibration_guard.hpp"

#include <Eigen/SVD>

#include <algorithm>
#include <limits>

namespace cellalign {
namespace {

DetectionOptions plate_detection(const HandEyePlateImagesOptions& o) {
  DetectionOptions d = o.detection;
  d.camera = o.hand_eye.camera;
  d.target = o.hand_eye.plate.target;
  d.working_distance_mm = o.hand_eye.plate.working_distance_mm;
  d.all_targets = true;
  d.expected_px.reset();
  d.plane_normal_camera.reset();
  return d;
}

// Stage 1: every target in every image, without a normal. An image that cannot be used is bad
// input, named by its index. Returns false then, with the report's status and reason set.
bool detect_first(std::span<const ImageView> images, const HandEyePlateImagesOptions& o, HandEyePlateImagesReport& rep) {
  const DetectionOptions d = plate_detection(o);
  for (std::size_t i = 0; i < images.size(); ++i) {
    const std::string name = "image " + std::to_string(i) + ":";
    if (images[i].width != o.hand_eye.camera.width || images[i].height != o.hand_eye.camera.height) {
      rep.hand_eye.status = CalibrationStatus::bad_input;
      rep.hand_eye.reason = name + " " + std::to_string(images[i].width) + "x" + std::to_string(images[i].height) +
                            " px, the camera is " + std::to_string(o.hand_eye.camera.width) + "x" +
                            std::to_string(o.hand_eye.camera.height);
      return false;
    }
    const DetectionReport r = detect_target(images[i], d);
    if (!r.ok()) {
      rep.hand_eye.status = CalibrationStatus::bad_input;
      rep.hand_eye.reason = name + " no plate holes found: " + std::string(to_string(r.status)) + ": " + r.reason;
      return false;
    }
    PlateImageHoles holes;
    for (const Detection& t : r.targets) holes.first_px.push_back(t.centre_px);
    rep.images.push_back(std::move(holes));
  }
  return true;
}

// Stage 2's bookkeeping: the first pass's centre of each model hole, from the first solve's matches.
void record_first_matches(HandEyePlateImagesReport& rep, std::size_t holes) {
  for (std::size_t i = 0; i < rep.images.size(); ++i) {
    PlateImageHoles& img = rep.images[i];
    img.first_hole_px.assign(holes, std::nullopt);
    img.corrected.assign(holes, false);
    if (i >= rep.first.matches.size()) continue;
    for (std::size_t h = 0; h < holes && h < rep.first.matches[i].size(); ++h) {
      const int k = rep.first.matches[i][h];
      if (k >= 0 && static_cast<std::size_t>(k) < img.first_px.size()) {
        img.first_hole_px[h] = img.first_px[static_cast<std::size_t>(k)];
        ++rep.holes_seen;
      }
    }
    img.hole_px = img.first_hole_px;
  }
}

// Stage 3: every target again with the plate's normal in the camera frame; each model hole takes
// the corrected centre nearest its first one, when close enough and actually corrected.
void correct_image(const ImageView& image, const Eigen::Vector3d& normal_camera, const HandEyePlateImagesOptions& o,
                   PlateImageHoles& img, HandEyePlateImagesReport& rep) {
  DetectionOptions d = plate_detection(o);
  d.plane_normal_camera = normal_camera;
  const DetectionReport r = detect_target(image, d);
  if (!r.ok()) {
    img.note = std::string("detection with the plate normal refused the image (") + to_string(r.status) + ": " + r.reason +
               "): centres not corrected";
    return;
  }
  std::size_t uncorrected = 0;
  for (std::size_t h = 0; h < img.first_hole_px.size(); ++h) {
    if (!img.first_hole_px[h]) continue;
    const Detection* best = nullptr;
    double best_distance = std::numeric_limits<double>::infinity();
    for (const Detection& t : r.targets) {
      const double distance = (t.centre_px - *img.first_hole_px[h]).norm();
      if (distance < best_distance) {
        best_distance = distance;
        best = &t;
      }
    }
    if (best == nullptr || !(best_distance <= o.max_correction_px) || !best->perspective_corrected) {
      ++uncorrected;
      continue;
    }
    img.hole_px[h] = best->centre_px;
    img.corrected[h] = true;
    ++rep.holes_corrected;
    rep.max_shift_px = std::max(rep.max_shift_px, best_distance);
  }
  if (uncorrected > 0) img.note = std::to_string(uncorrected) + " hole(s) not corrected (no corrected centre near the first)";
}

HandEyePlateImagesReport calibrate_unguarded(std::span<const ImageView> images, const HandEyePlateImagesOptions& o) {
  HandEyePlateImagesReport rep;
  if (!detect_first(images, o, rep)) {
    rep.first = rep.hand_eye;
    return rep;
  }
  std::vector<std::vector<Eigen::Vector2d>> detections;
  detections.reserve(rep.images.size());
  for (const PlateImageHoles& img : rep.images) detections.push_back(img.first_px);
  rep.first = calibrate_hand_eye_from_plate(detections, o.hand_eye);
  rep.hand_eye = rep.first;
  if (!rep.first.ok()) return rep;
  const std::size_t holes = o.hand_eye.plate.holes.size();
  record_first_matches(rep, holes);

  const Eigen::Vector3d camera_in_flange = rep.first.camera_from_flange.inverse().translation();
  const std::optional<Eigen::Vector3d> normal = plate_normal_flange(o.hand_eye.plate, camera_in_flange);
  if (!normal) return rep;  // the first solve would have refused such a plate; nothing to correct from
  rep.normal_flange = *normal;
  const Eigen::Vector3d normal_camera = rep.first.camera_from_flange.linear() * *normal;
  for (std::size_t i = 0; i < images.size(); ++i) correct_image(images[i], normal_camera, o, rep.images[i], rep);
  if (rep.holes_corrected == 0) return rep;

  std::vector<std::vector<std::optional<Eigen::Vector2d>>> pixels;
  pixels.reserve(rep.images.size());
  for (const PlateImageHoles& img : rep.images) pixels.push_back(img.hole_px);
  HandEyeReport corrected = calibrate_hand_eye_from_plate_matched(pixels, o.hand_eye);
  if (!corrected.ok()) {
    // The first solve stands; the correction is an improvement, not a condition.
    rep.hand_eye.warnings.push_back("the solve from the perspective-corrected centres failed (" + corrected.reason +
                                    "): the uncorrected solve is reported");
    return rep;
  }
  corrected.matches = rep.first.matches;  // indices into the first pass's detections (PlateImageHoles::first_px)
  // The matching's warnings (holes not found in an image) hold for the corrected solve too.
  corrected.warnings.insert(corrected.warnings.begin(), rep.first.warnings.begin(), rep.first.warnings.end());
  rep.hand_eye = std::move(corrected);
  return rep;
}

}  // namespace

std::optional<Eigen::Vector3d> plate_normal_flange(const PlateModel& plate, const Eigen::Vector3d& towards_flange) noexcept {
  if (plate.holes.size() < 3) return std::nullopt;
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  for (const PlateHole& h : plate.holes) centroid += h.flange_mm;
  centroid /= static_cast<double>(plate.holes.size());
  Eigen::Matrix3d scatter = Eigen::Matrix3d::Zero();
  for (const PlateHole& h : plate.holes) scatter += (h.flange_mm - centroid) * (h.flange_mm - centroid).transpose();
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(scatter, Eigen::ComputeFullU);
  const Eigen::Vector3d& sv = svd.singularValues();
  if (!sv.allFinite() || !(sv(1) > 1e-12 * std::max(1.0, sv(0)))) return std::nullopt;
  Eigen::Vector3d n = svd.matrixU().col(2);
  if (n.dot(towards_flange - centroid) < 0.0) n = -n;
  return n;
}

HandEyePlateImagesReport calibrate_hand_eye_from_plate_images(std::span<const ImageView> images,
                                                              const HandEyePlateImagesOptions& options) noexcept {
  return detail::run_calibration_guarded<HandEyePlateImagesReport>([&] { return calibrate_unguarded(images, options); },
                                                                   [](HandEyePlateImagesReport& r) -> auto& { return r.hand_eye; });
}

}  // namespace cellalign
