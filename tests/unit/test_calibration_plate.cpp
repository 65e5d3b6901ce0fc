// The plate hand-eye on a plate of drilled holes (issue 16, part 3): rendered by the hole
// renderer (bore walls, texture, uneven light) in the paper's full-size camera, detected, matched,
// solved, each hole corrected for perspective from the first solve's plate pose, solved again,
// and checked against the rendered truth.
#include "cellalign/calibration.hpp"
#include "cellalign/calibration_plate.hpp"
#include "cellalign/calibration_targets.hpp"
#include "cellalign/render_scenes.hpp"

#include <gtest/gtest.h>

#include <cstdio>

namespace cellalign {
namespace {

// Wei & Zhang, Table 2: the 9-hole plate, hole centres in flange coordinates (mm).
std::vector<Eigen::Vector3d> table2_holes() {
  return {{11.311, -14.132, 202.554}, {16.175, -9.970, 202.400}, {6.651, -9.969, 202.405},
          {22.245, -5.526, 202.545},  {12.721, -4.565, 202.549}, {2.419, -3.603, 202.554},
          {17.790, -0.121, 202.694},  {7.827, 0.841, 202.699},   {13.336, 5.284, 202.844}};
}

// The camera 220 mm from the plate centre on the flange's +z side, looking back at it, its axis
// tilted from the plate's normal by tilt_x about x then tilt_y about y.
Transform camera_from_flange_tilted(double tilt_x_deg, double tilt_y_deg) {
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& h : table2_holes()) c += h;
  c /= 9.0;
  const Eigen::Matrix3d tilt = (Eigen::AngleAxisd(deg_to_rad(tilt_x_deg), Eigen::Vector3d::UnitX()) *
                                Eigen::AngleAxisd(deg_to_rad(tilt_y_deg), Eigen::Vector3d::UnitY()) *
                                Eigen::AngleAxisd(deg_to_rad(30.0), Eigen::Vector3d::UnitZ()))
                                   .toRotationMatrix();
  const Eigen::Matrix3d flange_rot_camera = tilt * Eigen::Vector3d(1, -1, -1).asDiagonal();
  return make_transform(flange_rot_camera, c - flange_rot_camera.col(2) * 220.0).inverse();
}

struct PlateCase {
  double tilt_x_deg, tilt_y_deg;
  std::uint64_t seed;
};

struct PlateOutcome {
  double first_detection_max_px = 0, detection_max_px = 0;
  double first_rotation_deg = 0, first_translation_mm = 0;
  double rotation_deg = 0, translation_mm = 0;
  double stddev_rotation_deg = 0, stddev_translation_mm = 0;
  std::size_t corrected = 0, seen = 0;
  HandEyeReport report;
};

PlateOutcome run_plate_case(const PlateCase& c) {
  DrilledPlateScene scene;
  scene.camera = paper_scene_camera();
  scene.camera_from_flange = camera_from_flange_tilted(c.tilt_x_deg, c.tilt_y_deg);
  scene.holes_flange = table2_holes();
  scene.hole_radius_mm = 1.0;
  scene.plate_thickness_mm = 1.5;
  scene.seed = c.seed;
  const RenderedDrilledPlate img = render_drilled_plate(scene);

  HandEyePlateImagesOptions o;
  o.hand_eye.camera = scene.camera;
  for (std::size_t k = 0; k < img.holes_flange.size(); ++k) o.hand_eye.plate.holes.push_back({std::to_string(k + 1), img.holes_flange[k]});
  o.hand_eye.plate.target.kind = TargetModel::Kind::hole;
  o.hand_eye.plate.target.edge_radii_mm = {scene.hole_radius_mm};
  o.hand_eye.plate.target.polarity = TargetModel::Polarity::dark_on_light;
  o.hand_eye.plate.target.plate_thickness_mm = scene.plate_thickness_mm;
  const std::vector<ImageView> views = {img.image.view()};
  const HandEyePlateImagesReport r = calibrate_hand_eye_from_plate_images(views, o);
  EXPECT_TRUE(r.ok()) << r.hand_eye.reason;
  PlateOutcome out;
  if (!r.ok()) return out;
  const Transform& truth = scene.camera_from_flange;
  for (std::size_t h = 0; h < img.true_centres_px.size(); ++h) {
    const auto& first = r.images[0].first_hole_px[h];
    const auto& last = r.images[0].hole_px[h];
    EXPECT_TRUE(first && last) << "hole " << h + 1 << " not matched";
    if (!first || !last) continue;
    out.first_detection_max_px = std::max(out.first_detection_max_px, (*first - img.true_centres_px[h]).norm());
    out.detection_max_px = std::max(out.detection_max_px, (*last - img.true_centres_px[h]).norm());
  }
  out.first_rotation_deg = rad_to_deg(rotation_angle_between(r.first.camera_from_flange.linear(), truth.linear()));
  out.first_translation_mm = (r.first.camera_from_flange.translation() - truth.translation()).norm();
  out.rotation_deg = rad_to_deg(rotation_angle_between(r.hand_eye.camera_from_flange.linear(), truth.linear()));
  out.translation_mm = (r.hand_eye.camera_from_flange.translation() - truth.translation()).norm();
  out.stddev_rotation_deg = r.hand_eye.stddev.head<3>().norm();
  out.stddev_translation_mm = r.hand_eye.stddev.tail<3>().norm();
  out.corrected = r.holes_corrected;
  out.seen = r.holes_seen;
  out.report = r.hand_eye;
  return out;
}

// Bars, against the rendered truth: every hole matched and corrected; each corrected centre
// within 0.1 px of the true projection; the hand-eye within 0.1 deg and 0.5 mm of the truth (the
// flat-disc test's bars: one image of a 20 mm plate is weak in its tilt, docs/calibration.md), and
// within 4 of its own stated standard deviations (norms over the three axes).
TEST(CalibrationHandEyeDrilledPlate, CorrectedForPerspectiveAndWithinItsUncertainty) {
  const PlateCase cases[] = {{6.0, -4.0, 1}, {18.0, -10.0, 2}, {-12.0, 20.0, 3}};
  std::printf("drilled 9-hole plate (Table 2), 1 mm radius, 1.5 mm deep, paper camera 2448x2050 at 220 mm\n");
  std::printf("%-12s %-18s %-18s %-22s %-22s %s\n", "tilt x/y deg", "centre max px", "", "rotation err deg", "translation err mm",
              "stddev deg / mm");
  std::printf("%-12s %-9s %-8s %-11s %-10s %-11s %-10s\n", "", "first", "final", "first", "final", "first", "final");
  for (const PlateCase& c : cases) {
    const PlateOutcome o = run_plate_case(c);
    std::printf("%5.0f/%-6.0f %-9.3f %-8.3f %-11.4f %-10.4f %-11.4f %-10.4f %.4f / %.4f\n", c.tilt_x_deg, c.tilt_y_deg,
                o.first_detection_max_px, o.detection_max_px, o.first_rotation_deg, o.rotation_deg, o.first_translation_mm,
                o.translation_mm, o.stddev_rotation_deg, o.stddev_translation_mm);
    std::printf("  leave one out:");
    for (const LeaveOneOutRow& row : o.report.leave_one_out) std::printf(" %s %.3f px", row.id.c_str(), row.error_px);
    std::printf("\n");
    EXPECT_EQ(o.seen, 9u);
    EXPECT_EQ(o.corrected, 9u);
    EXPECT_LT(o.detection_max_px, 0.1);
    EXPECT_LT(o.rotation_deg, 0.1);
    EXPECT_LT(o.translation_mm, 0.5);
    EXPECT_LT(o.rotation_deg, 4 * o.stddev_rotation_deg);
    EXPECT_LT(o.translation_mm, 4 * o.stddev_translation_mm);
    EXPECT_EQ(o.report.leave_one_out.size(), 9u);
  }
}

TEST(CalibrationHandEyeDrilledPlate, RendererKeepsTheGivenCentresOnTheirPlane) {
  DrilledPlateScene scene;
  scene.camera = paper_scene_camera();
  scene.camera_from_flange = camera_from_flange_tilted(6.0, -4.0);
  scene.holes_flange = table2_holes();
  scene.texture = false;
  scene.noise_grey = 0;
  const RenderedDrilledPlate img = render_drilled_plate(scene);
  ASSERT_EQ(img.holes_flange.size(), 9u);
  // Table 2's centres lie up to 0.16 mm off their best-fit plane; each moves onto it along the normal.
  EXPECT_GT(img.max_off_plane_mm, 0.1);
  EXPECT_LT(img.max_off_plane_mm, 0.2);
  for (std::size_t k = 0; k < 9; ++k) {
    const Eigen::Vector3d moved = table2_holes()[k] - img.holes_flange[k];
    EXPECT_LE(moved.norm(), img.max_off_plane_mm + 1e-9);
    EXPECT_LT(moved.cross(img.normal_flange).norm(), 1e-9);
  }
  // The normal points to the camera.
  const Eigen::Vector3d camera_in_flange = scene.camera_from_flange.inverse().translation();
  EXPECT_GT(img.normal_flange.dot(camera_in_flange - img.holes_flange[0]), 0.0);
  EXPECT_NEAR(img.normal_flange.norm(), 1.0, 1e-12);
  scene.holes_flange = {{0, 0, 200}, {10, 0, 200}, {20, 0, 200}};
  EXPECT_THROW(render_drilled_plate(scene), std::invalid_argument);
}

// Bad input is bad input, named by the image's index; nothing is solved from it.
TEST(CalibrationHandEyeDrilledPlate, WrongSizeOrEmptyImageIsBadInput) {
  HandEyePlateImagesOptions o;
  o.hand_eye.camera = paper_scene_camera();
  for (std::size_t k = 0; k < 9; ++k) o.hand_eye.plate.holes.push_back({std::to_string(k + 1), table2_holes()[k]});
  o.hand_eye.plate.target.kind = TargetModel::Kind::hole;
  o.hand_eye.plate.target.edge_radii_mm = {1.0};
  GreyImage small;
  small.width = 640;
  small.height = 480;
  small.pixels.assign(640u * 480u, 128);
  GreyImage blank;
  blank.width = o.hand_eye.camera.width;
  blank.height = o.hand_eye.camera.height;
  blank.pixels.assign(static_cast<std::size_t>(blank.width) * static_cast<std::size_t>(blank.height), 128);
  for (const GreyImage* img : {&small, &blank}) {
    const std::vector<ImageView> views = {img->view()};
    const HandEyePlateImagesReport r = calibrate_hand_eye_from_plate_images(views, o);
    EXPECT_EQ(r.hand_eye.status, CalibrationStatus::bad_input);
    EXPECT_EQ(r.hand_eye.reason.rfind("image 0:", 0), 0u) << r.hand_eye.reason;
    EXPECT_EQ(r.holes_corrected, 0u);
  }
}

TEST(CalibrationHandEyeDrilledPlate, OverlappingBoresAreRefused) {
  DrilledPlateScene scene;
  scene.camera = paper_scene_camera();
  scene.camera_from_flange = camera_from_flange_tilted(6.0, -4.0);
  scene.holes_flange = {{0, 0, 200}, {1.5, 0, 200}, {0, 10, 200}};  // 1 mm radius, 1.5 mm apart
  EXPECT_THROW(render_drilled_plate(scene), std::invalid_argument);
}

}  // namespace
}  // namespace cellalign
