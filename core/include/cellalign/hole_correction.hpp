// Perspective correction of drilled-hole centres after a first solve.
//
// A hole's imaged ellipse is not centred on the image of the hole's centre; the detector
// corrects it from the plate normal in the camera frame (DetectionOptions::plane_normal_camera),
// which nobody knows at capture time. After a first solve with the uncorrected centres it is
// known: the point's surface normal (LocatingPoint::normal, workpiece frame) carried through
//   camera_from_workpiece = camera_from_flange * inverse(base_from_flange) * base_from_workpiece.
// The robot's orientation error (0.02 deg) and the first solve's (hundredths of a degree) are far
// inside the 2 degrees the detector's correction tolerates. The centres shift by tenths of a
// pixel, so one more solve with them is all it takes; no iteration.
#pragma once
#include "cellalign/detection.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/image.hpp"
#include "cellalign/session.hpp"
#include "cellalign/solver.hpp"

#include <cstddef>
#include <functional>
#include <optional>
#include <string>
#include <vector>

namespace cellalign {

// The plate normal of a locating point in the camera frame of one capture. normal_workpiece
// need not be unit; the result is.
Eigen::Vector3d surface_normal_in_camera(const Transform& camera_from_flange, const Transform& base_from_flange,
                                         const Transform& base_from_workpiece,
                                         const Eigen::Vector3d& normal_workpiece) noexcept;

struct HoleCorrectionOptions {
  DetectionOptions detection;  // the detector's configuration (target model, camera, limits)
  // The search stays near the first centre: the correction moves it by tenths of a pixel.
  double roi_radius_px = 120.0;
};

enum class HoleCorrectionOutcome {
  corrected,          // detected again with the normal; the pixel is the corrected centre
  already_corrected,  // its detection says perspective_corrected: kept as it is
  no_normal,          // the point has no surface normal: kept uncorrected
  no_pixel,           // nothing detected in the first place (set aside by the solve)
  no_image,           // its frame could not be read: kept uncorrected
  refused,            // the detector refused the frame with the normal: kept uncorrected
  not_a_hole,         // the target is not a drilled hole (rings correct themselves)
};
const char* to_string(HoleCorrectionOutcome outcome) noexcept;

struct HoleCorrectionReport {
  std::vector<HoleCorrectionOutcome> outcomes;  // per observation
  std::vector<std::string> reasons;             // per observation, empty when corrected
  std::size_t corrected = 0;
  double max_shift_px = 0;  // largest move of a centre
};

// The frame of observation k, or nullopt when it cannot be had (missing, unreadable).
// Called on the caller's thread; must not throw.
using ObservationImage = std::function<std::optional<GreyImage>(std::size_t observation)>;

// Re-detects every hole observation of `session` that has a pixel, a frame and a point with a
// normal, with the plate normal from `base_from_workpiece` (the first solve, in the frame of
// `problem` = solve_problem_from_session(session): base, or the rail's world). Each corrected
// observation gets the corrected centre as its pixel and the detector's report (with
// "perspective_corrected": true, the first centre and the normal used) as its detection.
// Nothing else changes. Throws std::bad_alloc only; detector refusals are outcomes.
HoleCorrectionReport correct_hole_centres(Session& session, const SolveProblem& problem,
                                          const Transform& base_from_workpiece, const HoleCorrectionOptions& options,
                                          const ObservationImage& image_of);

// True when `options` detect holes and some point of `session` carries a normal: the case
// where correct_hole_centres can change anything.
bool hole_correction_applies(const Session& session, const DetectionOptions& options) noexcept;

// The report for a result document: counts per outcome and the largest shift.
// Throws std::bad_alloc only.
nlohmann::json hole_correction_to_json(const HoleCorrectionReport& report);

}  // namespace cellalign
