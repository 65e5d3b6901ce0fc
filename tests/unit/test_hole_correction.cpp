// Perspective correction of drilled-hole centres from a first solve (hole_correction.hpp), on
// rendered frames of the simulated paper cell with the holes tilted 20 degrees from the nominal
// view: ground truth is the projection of each hole's true centre.
#include "cellalign/hole_correction.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/simulation.hpp"
#include "cellalign/solver.hpp"
#include "hole_cell.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>

namespace cellalign {
namespace {

using cellalign::testing::hole_cell;
using cellalign::testing::HoleCell;
using cellalign::testing::kHoleTiltDeg;

// The detector's configuration for the cell's holes.
DetectionOptions hole_detection(const HoleCell& h) {
  DetectionOptions d;
  d.camera = h.sim.session.camera;
  d.target = h.hole;
  return d;
}

// The session as a capture leaves it: centres detected without a normal; points with normals.
Session detected_session(const HoleCell& h) {
  Session s = h.sim.session;
  for (std::size_t k = 0; k < s.observations.size(); ++k) {
    const DetectionReport r = detect_target(h.frames[k].view(), hole_detection(h));
    EXPECT_TRUE(r.ok()) << k << ": " << r.reason;
    if (!r.ok()) continue;
    EXPECT_FALSE(r.targets.front().perspective_corrected);
    s.observations[k].pixel = r.targets.front().centre_px;
    s.observations[k].detection = {{"status", "ok"}, {"perspective_corrected", false}, {"frame_id", 100 + k}};
  }
  for (std::size_t i = 0; i < s.points.size(); ++i) s.points[i].normal = target_normal_in_workpiece(h.sim, i, kHoleTiltDeg);
  return s;
}

double pixel_rms(const Session& s, const SimulatedCell& cell) {
  double sum2 = 0;
  for (std::size_t k = 0; k < s.observations.size(); ++k) sum2 += (*s.observations[k].pixel - cell.true_pixel[k]).squaredNorm();
  return std::sqrt(sum2 / static_cast<double>(s.observations.size()));
}

double point_rms_mm(const SolveReport& r, const SimulatedCell& cell) {
  double sum2 = 0;
  for (const LocatingPoint& p : cell.session.points)
    sum2 += (r.base_from_workpiece * p.xyz - cell.base_from_workpiece * p.xyz).squaredNorm();
  return std::sqrt(sum2 / static_cast<double>(cell.session.points.size()));
}

ObservationImage images_of(const HoleCell& h) {
  return [&h](std::size_t k) -> std::optional<GreyImage> { return h.frames.at(k); };
}

TEST(HoleCorrection, FirstSolveNormalsRemoveThePerspectiveBias) {
  const HoleCell& h = hole_cell();
  Session s = detected_session(h);
  const double before_px = pixel_rms(s, h.sim);
  const SolveProblem first_problem = solve_problem_from_session(s);
  const SolveReport first = solve_workpiece_pose(first_problem, SolveOptions{});
  ASSERT_TRUE(first.ok()) << first.message;

  HoleCorrectionOptions o;
  o.detection = hole_detection(h);
  ASSERT_TRUE(hole_correction_applies(s, o.detection));
  const HoleCorrectionReport hc = correct_hole_centres(s, first_problem, first.base_from_workpiece, o, images_of(h));
  EXPECT_EQ(hc.corrected, s.observations.size());
  const double after_px = pixel_rms(s, h.sim);
  const SolveReport second = solve_workpiece_pose(solve_problem_from_session(s), SolveOptions{});
  ASSERT_TRUE(second.ok()) << second.message;
  std::printf("hole centres vs truth, RMS: %.4f px uncorrected, %.4f px corrected (largest shift %.3f px); "
              "points %.4f mm -> %.4f mm\n",
              before_px, after_px, hc.max_shift_px, point_rms_mm(first, h.sim), point_rms_mm(second, h.sim));
  // At 20 degrees the uncorrected bias is tenths of a pixel (issue: ~0.3 px); corrected, the
  // detector's own bar for holes with the normal known (0.04 px RMS) applies, with margin for
  // 12 frames.
  EXPECT_GT(before_px, 0.15);
  EXPECT_LT(after_px, 0.05);
  EXPECT_LT(point_rms_mm(second, h.sim), point_rms_mm(first, h.sim));
  for (const Observation& ob : s.observations) {
    EXPECT_TRUE(ob.detection.value("perspective_corrected", false));
    EXPECT_EQ(ob.detection["uncorrected_centre_px"].size(), 2u);
    EXPECT_TRUE(ob.detection.contains("frame_id"));  // what the capture recorded stays
  }

  // A second pass changes nothing: every observation says it is corrected already.
  const Session corrected = s;
  const HoleCorrectionReport again = correct_hole_centres(s, solve_problem_from_session(s), second.base_from_workpiece, o, images_of(h));
  EXPECT_EQ(again.corrected, 0u);
  for (std::size_t k = 0; k < s.observations.size(); ++k) {
    EXPECT_EQ(again.outcomes[k], HoleCorrectionOutcome::already_corrected);
    EXPECT_EQ(*s.observations[k].pixel, *corrected.observations[k].pixel);
  }
}

TEST(HoleCorrection, WhatCannotBeCorrectedIsKeptAndSaysWhy) {
  const HoleCell& h = hole_cell();
  Session s = detected_session(h);
  s.points[0].normal.reset();
  s.observations[1].pixel.reset();
  const Session before = s;
  const SolveProblem problem = solve_problem_from_session(s);
  const SolveReport first = solve_workpiece_pose(problem, SolveOptions{});
  ASSERT_TRUE(first.ok()) << first.message;
  HoleCorrectionOptions o;
  o.detection = hole_detection(h);
  const std::size_t unreadable = 2;
  const ObservationImage image_of = [&h](std::size_t k) -> std::optional<GreyImage> {
    if (k == unreadable) return std::nullopt;
    return h.frames.at(k);
  };
  const HoleCorrectionReport hc = correct_hole_centres(s, problem, first.base_from_workpiece, o, image_of);
  for (std::size_t k = 0; k < s.observations.size(); ++k) {
    const Observation& ob = s.observations[k];
    SCOPED_TRACE("observation " + std::to_string(k));
    if (before.observations[k].point == 0) {
      EXPECT_EQ(hc.outcomes[k], HoleCorrectionOutcome::no_normal);
    } else if (k == 1) {
      EXPECT_EQ(hc.outcomes[k], HoleCorrectionOutcome::no_pixel);
    } else if (k == unreadable) {
      EXPECT_EQ(hc.outcomes[k], HoleCorrectionOutcome::no_image);
    } else {
      EXPECT_EQ(hc.outcomes[k], HoleCorrectionOutcome::corrected);
      continue;
    }
    EXPECT_FALSE(hc.reasons[k].empty());
    EXPECT_EQ(ob.pixel.has_value(), before.observations[k].pixel.has_value());
    if (ob.pixel) {
      EXPECT_EQ(*ob.pixel, *before.observations[k].pixel);
    }
    EXPECT_EQ(ob.detection, before.observations[k].detection);
  }
  const nlohmann::json j = hole_correction_to_json(hc);
  EXPECT_EQ(j["corrected"].get<std::size_t>(), hc.corrected);
  EXPECT_EQ(j["not_corrected"].size(), s.observations.size() - hc.corrected);

  // A ring target is never touched.
  HoleCorrectionOptions ring = o;
  ring.detection.target.kind = TargetModel::Kind::ring;
  EXPECT_FALSE(hole_correction_applies(s, ring.detection));
  Session untouched = before;
  const HoleCorrectionReport none = correct_hole_centres(untouched, problem, first.base_from_workpiece, ring, image_of);
  EXPECT_EQ(none.corrected, 0u);
  for (HoleCorrectionOutcome outcome : none.outcomes) EXPECT_EQ(outcome, HoleCorrectionOutcome::not_a_hole);
}

TEST(HoleCorrection, NormalInTheCameraFrameFollowsTheTransforms) {
  // camera_from_workpiece = camera_from_flange * flange_from_base * base_from_workpiece.
  const Transform camera_from_flange = make_transform(Eigen::AngleAxisd(0.3, Eigen::Vector3d::UnitX()).toRotationMatrix(),
                                                      Eigen::Vector3d(1, 2, 3));
  const Transform base_from_flange = make_transform(Eigen::AngleAxisd(-1.1, Eigen::Vector3d::UnitZ()).toRotationMatrix(),
                                                    Eigen::Vector3d(900, -1100, 1200));
  const Transform base_from_workpiece = make_transform(Eigen::AngleAxisd(0.7, Eigen::Vector3d(1, 1, 0).normalized()).toRotationMatrix(),
                                                       Eigen::Vector3d(300, 50, -20));
  const Eigen::Vector3d n_workpiece(0.2, -0.1, 2.0);
  const Transform camera_from_workpiece = camera_from_flange * base_from_flange.inverse() * base_from_workpiece;
  // The normal as the difference of two points along it, mapped as points.
  const Eigen::Vector3d p(10, 20, 30);
  const Eigen::Vector3d want = (camera_from_workpiece * (p + n_workpiece) - camera_from_workpiece * p).normalized();
  const Eigen::Vector3d got = surface_normal_in_camera(camera_from_flange, base_from_flange, base_from_workpiece, n_workpiece);
  EXPECT_NEAR((got - want).norm(), 0.0, 1e-12);
  EXPECT_NEAR(got.norm(), 1.0, 1e-12);
}

}  // namespace
}  // namespace cellalign
