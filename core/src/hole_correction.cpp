#include "cellalign/hole_correction.hpp"

#include "cellalign/detection_json.hpp"

#include <algorithm>
#include <cmath>

namespace cellalign {

const char* to_string(HoleCorrectionOutcome outcome) noexcept {
  switch (outcome) {
    case HoleCorrectionOutcome::corrected: return "corrected";
    case HoleCorrectionOutcome::already_corrected: return "already_corrected";
    case HoleCorrectionOutcome::no_normal: return "no_normal";
    case HoleCorrectionOutcome::no_pixel: return "no_pixel";
    case HoleCorrectionOutcome::no_image: return "no_image";
    case HoleCorrectionOutcome::refused: return "refused";
    case HoleCorrectionOutcome::not_a_hole: return "not_a_hole";
  }
  return "unknown";
}

Eigen::Vector3d surface_normal_in_camera(const Transform& camera_from_flange, const Transform& base_from_flange,
                                         const Transform& base_from_workpiece,
                                         const Eigen::Vector3d& normal_workpiece) noexcept {
  // A direction: only the rotations act.
  const Eigen::Matrix3d camera_from_workpiece =
      camera_from_flange.linear() * base_from_flange.linear().transpose() * base_from_workpiece.linear();
  return (camera_from_workpiece * normal_workpiece).normalized();
}

bool hole_correction_applies(const Session& session, const DetectionOptions& options) noexcept {
  if (options.target.kind != TargetModel::Kind::hole) return false;
  return std::any_of(session.points.begin(), session.points.end(), [](const LocatingPoint& p) { return p.normal.has_value(); });
}

namespace {

// Whether a detection report says the centre is corrected already. The types are checked before
// each access, so nlohmann's accessors do not throw here.
bool marked_corrected(const nlohmann::json& detection) {
  if (!detection.is_object()) return false;
  const auto it = detection.find("perspective_corrected");
  return it != detection.end() && it->is_boolean() && it->get<bool>();
}

}  // namespace

HoleCorrectionReport correct_hole_centres(Session& session, const SolveProblem& problem,
                                          const Transform& base_from_workpiece, const HoleCorrectionOptions& options,
                                          const ObservationImage& image_of) {
  HoleCorrectionReport report;
  const std::size_t n = session.observations.size();
  if (options.detection.target.kind != TargetModel::Kind::hole) {
    report.outcomes.assign(n, HoleCorrectionOutcome::not_a_hole);
    report.reasons.assign(n, "the target is not a drilled hole");
    return report;
  }
  report.outcomes.assign(n, HoleCorrectionOutcome::no_normal);
  report.reasons.assign(n, std::string());
  for (std::size_t k = 0; k < n; ++k) {
    Observation& o = session.observations[k];
    auto outcome = [&](HoleCorrectionOutcome what, std::string why) {
      report.outcomes[k] = what;
      report.reasons[k] = std::move(why);
    };
    if (!o.pixel) {
      outcome(HoleCorrectionOutcome::no_pixel, "no detected centre");
      continue;
    }
    if (marked_corrected(o.detection)) {
      outcome(HoleCorrectionOutcome::already_corrected, "");
      continue;
    }
    if (o.point >= session.points.size() || !session.points[o.point].normal) {
      outcome(HoleCorrectionOutcome::no_normal, "the locating point has no surface normal");
      continue;
    }
    if (k >= problem.observations.size()) {
      outcome(HoleCorrectionOutcome::no_pixel, "not in the solve problem");
      continue;
    }
    std::optional<GreyImage> image = image_of ? image_of(k) : std::nullopt;
    if (!image) {
      outcome(HoleCorrectionOutcome::no_image, "its frame could not be read");
      continue;
    }
    DetectionOptions d = options.detection;
    d.all_targets = false;
    d.expected_px = *o.pixel;
    d.roi_radius_px = options.roi_radius_px;
    // The problem's flange pose is in the solve frame (rail: world), like base_from_workpiece.
    d.plane_normal_camera = surface_normal_in_camera(problem.camera_from_flange, problem.observations[k].base_from_flange,
                                                     base_from_workpiece, *session.points[o.point].normal);
    const DetectionReport r = detect_target(image->view(), d);
    if (!r.ok() || !r.targets.front().perspective_corrected) {
      outcome(HoleCorrectionOutcome::refused, r.ok() ? "the detector did not apply the normal: " + r.targets.front().note
                                                     : std::string(to_string(r.status)) + ": " + r.reason);
      continue;
    }
    const Detection& t = r.targets.front();
    const Eigen::Vector2d first = *o.pixel;
    const Eigen::Vector3d& normal = *d.plane_normal_camera;
    o.pixel = t.centre_px;
    nlohmann::json det = {{"status", "ok"},
                          {"centre_px", {t.centre_px.x(), t.centre_px.y()}},
                          {"sigma_px", t.sigma_px},
                          {"quality", t.quality},
                          {"perspective_corrected", true},
                          {"plane_normal_camera", {normal.x(), normal.y(), normal.z()}},
                          {"uncorrected_centre_px", {first.x(), first.y()}},
                          {"edges", detection_edges_to_json(t.edges)}};
    // What the capture recorded besides the centre (frame id, timestamps) stays.
    if (o.detection.is_object())
      for (const auto& [key, value] : o.detection.items())
        if (!det.contains(key) && key != "note") det[key] = value;
    if (!t.note.empty()) det["note"] = t.note;
    o.detection = std::move(det);
    report.outcomes[k] = HoleCorrectionOutcome::corrected;
    ++report.corrected;
    report.max_shift_px = std::max(report.max_shift_px, (t.centre_px - first).norm());
  }
  return report;
}

nlohmann::json hole_correction_to_json(const HoleCorrectionReport& report) {
  nlohmann::json counts = nlohmann::json::object();
  for (HoleCorrectionOutcome o : report.outcomes) {
    const char* key = to_string(o);
    counts[key] = counts.value(key, 0) + 1;
  }
  nlohmann::json skipped = nlohmann::json::array();
  for (std::size_t k = 0; k < report.outcomes.size(); ++k)
    if (report.outcomes[k] != HoleCorrectionOutcome::corrected && report.outcomes[k] != HoleCorrectionOutcome::already_corrected)
      skipped.push_back({{"index", k}, {"outcome", to_string(report.outcomes[k])}, {"reason", report.reasons[k]}});
  return {{"normals_from", "first solve"},
          {"corrected", report.corrected},
          {"outcomes", counts},
          {"max_shift_px", report.max_shift_px},
          {"not_corrected", skipped}};
}

}  // namespace cellalign
