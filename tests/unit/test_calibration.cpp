// Calibration: intrinsics from rendered boards and synthetic correspondences, hand-eye from the
// paper's 9-hole plate (Table 2) with its leave-one-out validation (Table 3), classic AX = XB,
// and the refusals of bad input.
#include "cellalign/calibration.hpp"
#include "cellalign/calibration_targets.hpp"
#include "cellalign/detection.hpp"
#include "cellalign/render_scenes.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <random>
#include "ordered_draws.hpp"

namespace cellalign {
namespace {

// A small, strongly distorted camera for the board tests (reduced resolution keeps them fast).
CameraModel small_camera() {
  CameraModel c;
  c.width = 640;
  c.height = 480;
  c.fx = 820.0;
  c.fy = 817.0;
  c.cx = 323.5;
  c.cy = 236.0;
  c.k1 = -0.28;
  c.k2 = 0.12;
  c.p1 = 0.0008;
  c.p2 = -0.0006;
  return c;
}

// Board pose: board centre at `centre` (camera frame, mm), tilted about the camera's x and y axes.
Transform board_pose(const BoardModel& b, const Eigen::Vector3d& centre, double tilt_x_deg, double tilt_y_deg, double spin_deg) {
  const std::vector<Eigen::Vector3d> pts = board_points(b);
  Eigen::Vector3d mid = Eigen::Vector3d::Zero();
  for (const auto& p : pts) mid += p;
  mid /= static_cast<double>(pts.size());
  const Eigen::Matrix3d r = (Eigen::AngleAxisd(deg_to_rad(tilt_x_deg), Eigen::Vector3d::UnitX()) *
                             Eigen::AngleAxisd(deg_to_rad(tilt_y_deg), Eigen::Vector3d::UnitY()) *
                             Eigen::AngleAxisd(deg_to_rad(spin_deg), Eigen::Vector3d::UnitZ()))
                                .toRotationMatrix();
  return make_transform(r, centre - r * mid);
}

// Largest pixel disagreement of two models over the image (what matters to the solve).
double max_mapping_difference_px(const CameraModel& a, const CameraModel& b) {
  double worst = 0;
  const Eigen::Matrix3d kinv = camera_matrix(a).inverse();
  // Over the inner 3/4 of the frame: the corners are extrapolation for any calibration.
  for (int v = a.height / 8; v <= a.height * 7 / 8; v += a.height / 16)
    for (int u = a.width / 8; u <= a.width * 7 / 8; u += a.width / 16) {
      const UndistortReport n = undistort_pixel(a, Eigen::Vector2d(u, v));
      if (!n.converged) continue;
      worst = std::max(worst, (pixel_from_normalized(b, n.normalized) - Eigen::Vector2d(u, v)).norm());
    }
  (void)kinv;
  return worst;
}

struct ViewSpec {
  double x, y, z, tx, ty, spin;
};

// Ten views: tilts of 25-35 degrees in all directions, the board pushed towards each corner.
const std::vector<ViewSpec>& view_specs() {
  static const std::vector<ViewSpec> v = {
      {0, 0, 420, 0, 0, 0},       {-55, -40, 430, 30, -25, 5},  {55, -40, 430, 30, 25, -5}, {-55, 40, 430, -30, -25, 3},
      {55, 40, 430, -30, 25, -3}, {0, 0, 380, 35, 0, 10},       {0, 0, 380, 0, 35, -10},    {-40, 0, 450, -20, 30, 0},
      {40, 30, 460, 25, -30, 0},  {0, -40, 400, -35, 10, 15}};
  return v;
}

std::vector<IntrinsicsView> rendered_views(const CameraModel& cam, const BoardModel& board, std::size_t n, double noise_grey,
                                           std::vector<Transform>* truth = nullptr) {
  std::vector<IntrinsicsView> views;
  for (std::size_t i = 0; i < n; ++i) {
    const ViewSpec& s = view_specs()[i];
    BoardRenderScene scene;
    scene.camera = cam;
    scene.board = board;
    scene.camera_from_board = board_pose(board, {s.x, s.y, s.z}, s.tx, s.ty, s.spin);
    scene.noise_grey = noise_grey;
    scene.seed = 100 + i;
    const RenderedBoard r = render_board(scene);
    EXPECT_TRUE(r.all_in_view) << "view " << i;
    const BoardDetection d = detect_board(r.image.view(), board);
    EXPECT_TRUE(d.found) << "view " << i << ": " << d.reason;
    if (!d.found) continue;
    // The finder's corners against the truth (order may be reversed on a symmetric board).
    double e_fwd = 0, e_rev = 0;
    const std::size_t np = d.points_px.size();
    for (std::size_t k = 0; k < np; ++k) {
      e_fwd = std::max(e_fwd, (d.points_px[k] - r.true_points_px[k]).norm());
      e_rev = std::max(e_rev, (d.points_px[np - 1 - k] - r.true_points_px[k]).norm());
    }
    EXPECT_LT(std::min(e_fwd, e_rev), 0.5) << "view " << i;
    views.push_back({"view" + std::to_string(i), d.points_px});
    if (truth) truth->push_back(scene.camera_from_board);
  }
  return views;
}

TEST(CalibrationIntrinsics, RecoversCameraFromRenderedChessboards) {
  const CameraModel truth = small_camera();
  const BoardModel board{BoardKind::chessboard, 9, 6, 15.0};
  const std::vector<IntrinsicsView> views = rendered_views(truth, board, 10, 1.5);
  ASSERT_EQ(views.size(), 10u);
  IntrinsicsOptions o;
  o.board = board;
  o.width = truth.width;
  o.height = truth.height;
  o.estimate_k3 = false;
  const IntrinsicsReport r = calibrate_camera_intrinsics(views, o);
  ASSERT_TRUE(r.ok()) << r.reason;
  std::printf("chessboard: rms %.4f px  fx %.3f (%.3f) fy %.3f (%.3f) cx %.3f (%.3f) cy %.3f (%.3f) k1 %.5f k2 %.5f  map %.4f px\n",
              r.rms_px, r.camera.fx, r.stddev[0], r.camera.fy, r.stddev[1], r.camera.cx, r.stddev[3], r.camera.cy, r.stddev[4],
              r.camera.k1, r.camera.k2, max_mapping_difference_px(truth, r.camera));
  EXPECT_LT(r.rms_px, 0.15);
  // Absolute bars, and within 4 of the stated standard deviations.
  const double t[10] = {truth.fx, truth.fy, truth.skew, truth.cx, truth.cy, truth.k1, truth.k2, truth.p1, truth.p2, truth.k3};
  const double e[10] = {r.camera.fx, r.camera.fy, r.camera.skew, r.camera.cx, r.camera.cy,
                        r.camera.k1, r.camera.k2, r.camera.p1, r.camera.p2, r.camera.k3};
  for (std::size_t k : {0, 1, 3, 4, 5, 6, 7, 8}) EXPECT_LT(std::abs(e[k] - t[k]), 4 * r.stddev[k]) << kIntrinsicNames[k];
  EXPECT_NEAR(r.camera.fx, truth.fx, 0.003 * truth.fx);
  EXPECT_NEAR(r.camera.fy, truth.fy, 0.003 * truth.fy);
  EXPECT_NEAR(r.camera.cx, truth.cx, 3.0);
  EXPECT_NEAR(r.camera.cy, truth.cy, 3.0);
  EXPECT_NEAR(r.camera.k1, truth.k1, 0.01);
  EXPECT_NEAR(r.camera.k2, truth.k2, 0.03);
  // The principal point trades against the view rotations, so the ray-to-pixel map of the
  // estimate differs by more than the residuals (here ~2 px in the inner frame at cx off by 1.7 px).
  EXPECT_LT(max_mapping_difference_px(truth, r.camera), 3.0);
  EXPECT_EQ(r.stddev[9], 0.0);  // k3 fixed
  for (std::size_t k : {0, 1, 3, 4, 5, 6}) EXPECT_GT(r.stddev[k], 0.0);
  EXPECT_GT(r.coverage, 0.5);
  for (const IntrinsicsViewReport& v : r.views) EXPECT_FALSE(v.outlier) << v.name;
}

TEST(CalibrationIntrinsics, RecoversCameraFromRenderedCircleGrids) {
  const CameraModel truth = small_camera();
  for (const BoardModel board : {BoardModel{BoardKind::circles, 7, 5, 18.0}, BoardModel{BoardKind::acircles, 4, 9, 12.0}}) {
    SCOPED_TRACE(to_string(board.kind));
    const std::vector<IntrinsicsView> views = rendered_views(truth, board, 8, 1.5);
    ASSERT_EQ(views.size(), 8u);
    IntrinsicsOptions o;
    o.board = board;
    o.width = truth.width;
    o.height = truth.height;
    o.estimate_k3 = false;
    const IntrinsicsReport r = calibrate_camera_intrinsics(views, o);
    ASSERT_TRUE(r.ok()) << r.reason;
    std::printf("%s: rms %.4f px  fx %.3f fy %.3f cx %.3f cy %.3f k1 %.5f k2 %.5f  map %.4f px\n", to_string(board.kind), r.rms_px,
                r.camera.fx, r.camera.fy, r.camera.cx, r.camera.cy, r.camera.k1, r.camera.k2, max_mapping_difference_px(truth, r.camera));
    EXPECT_LT(r.rms_px, 0.3);
    EXPECT_NEAR(r.camera.fx, truth.fx, 0.01 * truth.fx);
    EXPECT_NEAR(r.camera.fy, truth.fy, 0.01 * truth.fy);
    EXPECT_NEAR(r.camera.cx, truth.cx, 4.0);
    EXPECT_NEAR(r.camera.cy, truth.cy, 4.0);
    EXPECT_LT(max_mapping_difference_px(truth, r.camera), 1.5);
  }
}

// A circle grid filling the view: circles of about 50 px radius (beyond OpenCV's default blob
// area limit of 5000 px^2) are found, each centre within 1.5 px of the truth. Not closer: these
// are circles 100 px across reaching the image corners under k1 = -0.28, where the lens bends
// the disc so much over its own width that its image is no conic (worst 0.74 px with the conic
// fit; the blob centroids were 0.66-0.89 px). Undoing that needs the lens, which is what this
// calibration is for; the paper camera's discs at 30 degrees are 0.01 px (the test below).
TEST(CalibrationIntrinsics, LargeCirclesOfABoardFillingTheViewAreFound) {
  const CameraModel cam = small_camera();
  const BoardModel board{BoardKind::circles, 4, 3, 40.0};
  BoardRenderScene scene;
  scene.camera = cam;
  scene.board = board;
  scene.camera_from_board = board_pose(board, {0, 0, 195}, 4, -3, 0);
  scene.margin_mm = 25;
  const RenderedBoard rendered = render_board(scene);
  const BoardDetection d = detect_board(rendered.image.view(), board);
  ASSERT_TRUE(d.found) << d.reason;
  ASSERT_EQ(d.points_px.size(), rendered.true_points_px.size());
  const double radius_px = cam.fx * scene.circle_radius_fraction * board.pitch_mm / 195.0;
  EXPECT_GT(radius_px, 45.0);
  // A symmetric grid maps onto itself under a half turn, so the finder's order may start at
  // either end (harmless for intrinsics: each view has its own board pose): compared as sets.
  double worst = 0;
  for (std::size_t i = 0; i < d.points_px.size(); ++i) {
    double nearest = 1e9;
    for (const auto& t : rendered.true_points_px) nearest = std::min(nearest, (d.points_px[i] - t).norm());
    worst = std::max(worst, nearest);
  }
  std::printf("circles of %.0f px radius filling the view: worst centre %.3f px, %zu of %zu refined\n", radius_px, worst,
              d.refined_points, d.points_px.size());
  EXPECT_LT(worst, 1.5);
  EXPECT_EQ(d.refined_points, d.points_px.size());
}

// The paper's camera's own frames (2448 x 2050): a whole board is found and refined in the full
// frame, a board partly out of view and a frame with no board are skipped, each with its outcome.
// (The time per frame, bar 2 s, is bench_board_detection's.)
TEST(CalibrationBoards, FullSizeFramesWholePartialAndEmpty) {
  const BoardModel board{BoardKind::chessboard, 9, 6, 10.0};
  {
    const RenderedBoard r = render_board(paper_board_scene(board, {5, -4, 400}, 25, -10, 11));
    ASSERT_TRUE(r.all_in_view);
    const BoardDetection d = detect_board(r.image.view(), board);
    ASSERT_EQ(d.outcome, BoardOutcome::found) << d.reason;
    ASSERT_TRUE(d.found);
    ASSERT_EQ(d.points_px.size(), r.true_points_px.size());
    double worst = 0;
    for (std::size_t k = 0; k < d.points_px.size(); ++k) worst = std::max(worst, (d.points_px[k] - r.true_points_px[k]).norm());
    // cornerSubPix in the full frame, not the coarse corner (one coarse pixel is 4 px here).
    EXPECT_LT(worst, 0.3);
  }
  {
    const RenderedBoard r = render_board(paper_board_scene(board, {50, 0, 400}, 17, 0, 12));
    ASSERT_FALSE(r.all_in_view);
    const BoardDetection d = detect_board(r.image.view(), board);
    EXPECT_EQ(d.outcome, BoardOutcome::partial_board) << d.reason;
    EXPECT_FALSE(d.found);
    EXPECT_TRUE(d.points_px.empty());
  }
  {
    const RenderedFrame f = render_frame(paper_hole_scene(400, 10, 0, {1224, 1025}, 3));
    const BoardDetection d = detect_board(f.image.view(), board);
    EXPECT_EQ(d.outcome, BoardOutcome::no_board) << d.reason;
    EXPECT_FALSE(d.found);
  }
}

// Circle-grid centres measured by the target detector with the perspective correction, on the
// paper camera's full-size frames with the board tilted 30 degrees: RMS over the whole grid
// against the projected true centres at most 0.05 px (blob centroids: 0.2-0.3 px, from the
// perspective alone, bench_board_detection's table).
TEST(CalibrationBoards, CircleGridCentresRefinedAtThirtyDegrees) {
  struct Case {
    BoardModel board;
    double tilt_x, tilt_y;
  };
  const Case cases[] = {{{BoardKind::circles, 7, 5, 12.0}, 30, 0},
                        {{BoardKind::circles, 7, 5, 12.0}, 0, -30},
                        {{BoardKind::acircles, 4, 9, 8.0}, 21, 21}};
  std::uint64_t seed = 60;
  for (const Case& c : cases) {
    const RenderedBoard r = render_board(paper_board_scene(c.board, {4, -3, 400}, c.tilt_x, c.tilt_y, ++seed));
    ASSERT_TRUE(r.all_in_view);
    const BoardDetection d = detect_board(r.image.view(), c.board);
    ASSERT_TRUE(d.found) << d.reason;
    ASSERT_EQ(d.points_px.size(), r.true_points_px.size());
    EXPECT_EQ(d.refined_points, d.points_px.size());
    // A symmetric grid may come in either order (a half turn maps it onto itself).
    double ss_fwd = 0, ss_rev = 0;
    const std::size_t n = d.points_px.size();
    for (std::size_t k = 0; k < n; ++k) {
      ss_fwd += (d.points_px[k] - r.true_points_px[k]).squaredNorm();
      ss_rev += (d.points_px[n - 1 - k] - r.true_points_px[k]).squaredNorm();
    }
    const double rms = std::sqrt(std::min(ss_fwd, ss_rev) / static_cast<double>(n));
    std::printf("%s %dx%d tilt %.0f/%.0f deg: centre RMS %.4f px over %zu circles (%zu refined)\n", to_string(c.board.kind),
                c.board.cols, c.board.rows, c.tilt_x, c.tilt_y, rms, n, d.refined_points);
    EXPECT_LE(rms, 0.05) << to_string(c.board.kind) << " tilt " << c.tilt_x << "/" << c.tilt_y;
  }
}

// Exact projections plus Gaussian noise: the estimator itself, with k3 and skew free.
std::vector<IntrinsicsView> synthetic_views(const CameraModel& cam, const BoardModel& board, double sigma, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> n(0.0, sigma);
  std::vector<IntrinsicsView> views;
  const std::vector<Eigen::Vector3d> pts = board_points(board);
  for (std::size_t i = 0; i < view_specs().size(); ++i) {
    const ViewSpec& s = view_specs()[i];
    const Transform pose = board_pose(board, {s.x, s.y, s.z}, s.tx, s.ty, s.spin);
    IntrinsicsView v;
    v.name = "synthetic" + std::to_string(i);
    for (const auto& p : pts) v.points_px.push_back(*project(cam, pose * p) + cellalign::test::draw2(n, rng));
    views.push_back(v);
  }
  return views;
}

TEST(CalibrationIntrinsics, SkewAndK3FromSyntheticCorrespondences) {
  CameraModel truth = small_camera();
  truth.skew = 1.5;
  truth.k3 = -0.05;
  const BoardModel board{BoardKind::chessboard, 9, 6, 25.0};
  const std::vector<IntrinsicsView> views = synthetic_views(truth, board, 0.1, 7);
  IntrinsicsOptions o;
  o.board = board;
  o.width = truth.width;
  o.height = truth.height;
  o.estimate_k3 = true;
  o.estimate_skew = true;
  const IntrinsicsReport r = calibrate_camera_intrinsics(views, o);
  ASSERT_TRUE(r.ok()) << r.reason;
  std::printf("skew+k3, 0.1 px: rms %.4f  fx %.3f+-%.3f skew %.3f+-%.3f k3 %.4f+-%.4f map %.4f px\n", r.rms_px, r.camera.fx, r.stddev[0],
              r.camera.skew, r.stddev[2], r.camera.k3, r.stddev[9], max_mapping_difference_px(truth, r.camera));
  EXPECT_NEAR(r.rms_px, 0.1 * std::sqrt(2.0), 0.03);  // per-point 2D RMS of 0.1 px per axis
  EXPECT_NEAR(r.camera.skew, truth.skew, std::max(0.5, 4 * r.stddev[2]));
  EXPECT_NEAR(r.camera.fx, truth.fx, 4 * r.stddev[0]);
  EXPECT_NEAR(r.camera.cx, truth.cx, 4 * r.stddev[3]);
  EXPECT_NEAR(r.camera.k3, truth.k3, 4 * r.stddev[9]);
  EXPECT_LT(max_mapping_difference_px(truth, r.camera), 1.0);
}

TEST(CalibrationIntrinsics, OutlierViewIsFlaggedAndDropped) {
  const CameraModel truth = small_camera();
  const BoardModel board{BoardKind::chessboard, 9, 6, 25.0};
  std::vector<IntrinsicsView> views = synthetic_views(truth, board, 0.05, 3);
  for (std::size_t k = 0; k < views[4].points_px.size(); k += 3) views[4].points_px[k] += Eigen::Vector2d(2.0, -1.5);
  IntrinsicsOptions o;
  o.board = board;
  o.width = truth.width;
  o.height = truth.height;
  o.estimate_k3 = false;
  const IntrinsicsReport kept = calibrate_camera_intrinsics(views, o);
  ASSERT_TRUE(kept.ok()) << kept.reason;
  EXPECT_TRUE(kept.views[4].outlier);
  EXPECT_TRUE(kept.views[4].used);
  o.drop_outliers = true;
  const IntrinsicsReport dropped = calibrate_camera_intrinsics(views, o);
  ASSERT_TRUE(dropped.ok()) << dropped.reason;
  EXPECT_FALSE(dropped.views[4].used);
  EXPECT_LT(dropped.rms_px, 0.1);
  EXPECT_LT(max_mapping_difference_px(truth, dropped.camera), max_mapping_difference_px(truth, kept.camera));
}

TEST(CalibrationIntrinsics, RefusesTooFewViewsDegenerateViewsAndBlankImages) {
  const CameraModel truth = small_camera();
  const BoardModel board{BoardKind::chessboard, 9, 6, 25.0};
  IntrinsicsOptions o;
  o.board = board;
  o.width = truth.width;
  o.height = truth.height;
  std::vector<IntrinsicsView> views = synthetic_views(truth, board, 0.1, 1);
  views.resize(2);
  EXPECT_EQ(calibrate_camera_intrinsics(views, o).status, CalibrationStatus::bad_input);
  views.front().points_px.pop_back();
  EXPECT_EQ(calibrate_camera_intrinsics(views, o).status, CalibrationStatus::bad_input);
  // Fronto-parallel views only, moved sideways: the focal length is not determined.
  std::vector<IntrinsicsView> flat;
  const std::vector<Eigen::Vector3d> pts = board_points(board);
  std::mt19937_64 rng(5);
  std::normal_distribution<double> n(0.0, 0.1);
  for (int i = 0; i < 5; ++i) {
    const Transform pose = board_pose(board, {-40.0 + 20 * i, 10.0 * (i % 2), 420}, 0, 0, 0);
    IntrinsicsView v{"flat" + std::to_string(i), {}};
    for (const auto& p : pts) v.points_px.push_back(*project(truth, pose * p) + cellalign::test::draw2(n, rng));
    flat.push_back(v);
  }
  EXPECT_EQ(calibrate_camera_intrinsics(flat, o).status, CalibrationStatus::failed);
  // A blank frame: no board.
  GreyImage blank;
  blank.width = 320;
  blank.height = 240;
  blank.pixels.assign(320 * 240, 128);
  EXPECT_FALSE(detect_board(blank.view(), board).found);
  EXPECT_FALSE(detect_board(ImageView{}, board).found);
  EXPECT_FALSE(detect_board(blank.view(), BoardModel{BoardKind::chessboard, 1, 6, 25.0}).found);
}

// ---------------------------------------------------------------------------------------------
// Hand-eye from the 9-hole plate (Table 2)
// ---------------------------------------------------------------------------------------------

PlateModel table2_plate() {
  const double xyz[9][3] = {{11.311, -14.132, 202.554}, {16.175, -9.970, 202.400}, {6.651, -9.969, 202.405},
                            {22.245, -5.526, 202.545},  {12.721, -4.565, 202.549}, {2.419, -3.603, 202.554},
                            {17.790, -0.121, 202.694},  {7.827, 0.841, 202.699},   {13.336, 5.284, 202.844}};
  PlateModel p;
  for (int i = 0; i < 9; ++i) p.holes.push_back({std::to_string(i + 1), Eigen::Vector3d(xyz[i][0], xyz[i][1], xyz[i][2])});
  p.target.kind = TargetModel::Kind::ring;
  p.target.edge_radii_mm = {1.0};
  p.target.polarity = TargetModel::Polarity::dark_on_light;
  return p;
}

// The camera 220 mm from the plate centre on the flange's +z side, looking back at it, tilted
// by a few degrees (as mounted on an end effector).
Transform plate_camera_from_flange() {
  const PlateModel p = table2_plate();
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const auto& h : p.holes) c += h.flange_mm;
  c /= 9.0;
  const Eigen::Matrix3d tilt = (Eigen::AngleAxisd(deg_to_rad(6.0), Eigen::Vector3d::UnitX()) *
                                Eigen::AngleAxisd(deg_to_rad(-4.0), Eigen::Vector3d::UnitY()) *
                                Eigen::AngleAxisd(deg_to_rad(30.0), Eigen::Vector3d::UnitZ()))
                                   .toRotationMatrix();
  // flange_from_camera: camera z looks along -z of the flange, towards the plate.
  const Eigen::Matrix3d r_fc = tilt * Eigen::Vector3d(1, -1, -1).asDiagonal();
  const Eigen::Vector3d cam_pos = c - r_fc.col(2) * 220.0;
  return make_transform(r_fc, cam_pos).inverse();
}

TEST(CalibrationHandEyePlate, Table3LeaveOneOutAtPointOnePixelNoise) {
  const CameraModel cam = paper_scene_camera();
  const PlateModel plate = table2_plate();
  const Transform truth = plate_camera_from_flange();
  HandEyePlateOptions o;
  o.camera = cam;
  o.plate = plate;
  // "0.1 px noise": RMS image displacement of 0.1 px, i.e. 0.1/sqrt(2) px per axis.
  const double sigma_axis = 0.1 / std::sqrt(2.0);
  std::mt19937_64 rng(2020);
  std::normal_distribution<double> n(0.0, sigma_axis);
  const int trials = 200;
  double loo_sum = 0, loo_min = 1e9, loo_max = 0, rot_sq = 0, tr_sq = 0, sd_rot = 0, sd_tr = 0;
  int loo_count = 0;
  for (int t = 0; t < trials; ++t) {
    std::vector<std::optional<Eigen::Vector2d>> px;
    for (const auto& h : plate.holes) px.push_back(*project(cam, truth * h.flange_mm) + cellalign::test::draw2(n, rng));
    const std::vector<std::vector<std::optional<Eigen::Vector2d>>> images = {px};
    const HandEyeReport r = calibrate_hand_eye_from_plate_matched(images, o);
    ASSERT_TRUE(r.ok()) << r.reason;
    ASSERT_EQ(r.leave_one_out.size(), 9u);
    double trial_mean = 0;
    for (const LeaveOneOutRow& row : r.leave_one_out) {
      loo_sum += row.error_px;
      trial_mean += row.error_px / 9;
      ++loo_count;
      EXPECT_NEAR(row.error_mm, row.error_px * 0.031, 0.01 * row.error_px + 1e-6);  // ~0.031 mm/px at 220 mm
    }
    loo_min = std::min(loo_min, trial_mean);
    loo_max = std::max(loo_max, trial_mean);
    const double rot = rotation_angle_between(r.camera_from_flange.linear(), truth.linear());
    const double tr = (r.camera_from_flange.translation() - truth.translation()).norm();
    rot_sq += rot * rot;
    tr_sq += tr * tr;
    sd_rot += r.stddev.head<3>().squaredNorm();
    sd_tr += r.stddev.tail<3>().squaredNorm();
    if (t == 0) {
      std::printf("Table 3 (one trial), leave-one-out error per held-out hole:\n  hole ");
      for (const auto& row : r.leave_one_out) std::printf("%7s", row.id.c_str());
      std::printf("\n  px   ");
      for (const auto& row : r.leave_one_out) std::printf("%7.3f", row.error_px);
      std::printf("\n  mm   ");
      for (const auto& row : r.leave_one_out) std::printf("%7.4f", row.error_mm);
      std::printf("\n  rms %.3f px; stddev rx ry rz %.4f %.4f %.4f deg, tx ty tz %.4f %.4f %.4f mm\n", r.rms_px, r.stddev(0), r.stddev(1),
                  r.stddev(2), r.stddev(3), r.stddev(4), r.stddev(5));
    }
  }
  const double loo_mean = loo_sum / loo_count;
  std::printf("over %d trials: mean leave-one-out error %.4f px (trial means %.4f..%.4f; paper 0.100..0.125, mean 0.112)\n", trials,
              loo_mean, loo_min, loo_max);
  std::printf("  rotation error rms %.5f deg (predicted %.5f), translation error rms %.4f mm (predicted %.4f)\n",
              rad_to_deg(std::sqrt(rot_sq / trials)), std::sqrt(sd_rot / trials), std::sqrt(tr_sq / trials), std::sqrt(sd_tr / trials));
  EXPECT_GT(loo_mean, 0.09);
  EXPECT_LT(loo_mean, 0.15);
  // For comparison: 0.1 px per axis (an RMS displacement of 0.14 px).
  {
    std::normal_distribution<double> n_axis(0.0, 0.1);
    double sum = 0;
    int count = 0;
    for (int t = 0; t < trials; ++t) {
      std::vector<std::optional<Eigen::Vector2d>> px;
      for (const auto& h : plate.holes) px.push_back(*project(cam, truth * h.flange_mm) + cellalign::test::draw2(n_axis, rng));
      const std::vector<std::vector<std::optional<Eigen::Vector2d>>> images = {px};
      const HandEyeReport r = calibrate_hand_eye_from_plate_matched(images, o);
      ASSERT_TRUE(r.ok()) << r.reason;
      for (const LeaveOneOutRow& row : r.leave_one_out) {
        sum += row.error_px;
        ++count;
      }
    }
    std::printf("with 0.1 px per axis instead: mean leave-one-out error %.4f px\n", sum / count);
    EXPECT_NEAR(sum / count / loo_mean, std::sqrt(2.0), 0.15);
  }
  // The stated uncertainty matches the actual scatter within 25 %.
  EXPECT_NEAR(rad_to_deg(std::sqrt(rot_sq / trials)) / std::sqrt(sd_rot / trials), 1.0, 0.25);
  EXPECT_NEAR(std::sqrt(tr_sq / trials) / std::sqrt(sd_tr / trials), 1.0, 0.25);
}

TEST(CalibrationHandEyePlate, MatchesShuffledDetectionsByGeometry) {
  const CameraModel cam = paper_scene_camera();
  const PlateModel plate = table2_plate();
  const Transform truth = plate_camera_from_flange();
  std::mt19937_64 rng(11);
  std::normal_distribution<double> n(0.0, 0.07);
  std::vector<Eigen::Vector2d> det;
  for (const auto& h : plate.holes) det.push_back(*project(cam, truth * h.flange_mm) + cellalign::test::draw2(n, rng));
  std::vector<std::size_t> perm(det.size());
  std::iota(perm.begin(), perm.end(), 0);
  std::shuffle(perm.begin(), perm.end(), rng);
  std::vector<Eigen::Vector2d> shuffled;
  for (std::size_t k : perm) shuffled.push_back(det[k]);
  shuffled.push_back({300.0, 1800.0});  // a stray target elsewhere in the frame
  HandEyePlateOptions o;
  o.camera = cam;
  o.plate = plate;
  const std::vector<std::vector<Eigen::Vector2d>> images = {shuffled};
  const HandEyeReport r = calibrate_hand_eye_from_plate(images, o);
  ASSERT_TRUE(r.ok()) << r.reason;
  ASSERT_EQ(r.matches.size(), 1u);
  for (std::size_t h = 0; h < 9; ++h) EXPECT_EQ(r.matches[0][h], static_cast<int>(std::find(perm.begin(), perm.end(), h) - perm.begin()));
  EXPECT_LT(rad_to_deg(rotation_angle_between(r.camera_from_flange.linear(), truth.linear())), 0.05);
  EXPECT_LT((r.camera_from_flange.translation() - truth.translation()).norm(), 0.5);

  // A different plate (holes of another pattern) does not match: refused, not a wrong answer.
  PlateModel wrong = plate;
  for (std::size_t h = 0; h < wrong.holes.size(); ++h)
    wrong.holes[h].flange_mm = Eigen::Vector3d(5.0 * static_cast<double>(h % 3), 8.0 * static_cast<double>(h / 3) + (h == 4 ? 3 : 0), 202.5);
  o.plate = wrong;
  EXPECT_EQ(calibrate_hand_eye_from_plate(images, o).status, CalibrationStatus::failed);
  // Too few targets.
  o.plate = plate;
  const std::vector<std::vector<Eigen::Vector2d>> few = {{det[0], det[1], det[2]}};
  EXPECT_NE(calibrate_hand_eye_from_plate(few, o).status, CalibrationStatus::ok);
}

TEST(CalibrationHandEyePlate, MatchesAmongManyStrayTargets) {
  const CameraModel cam = paper_scene_camera();
  const PlateModel plate = table2_plate();
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  for (const auto& h : plate.holes) centroid += h.flange_mm / 9.0;
  for (const double tilt_deg : {0.0, 45.0}) {
    SCOPED_TRACE(tilt_deg);
    // The plate turned about its centre (in the camera frame) by the tilt: strong perspective.
    const Eigen::Vector3d c_cam = plate_camera_from_flange() * centroid;
    const Eigen::Matrix3d rt = Eigen::AngleAxisd(deg_to_rad(tilt_deg), Eigen::Vector3d(1, 1, 0).normalized()).toRotationMatrix();
    const Transform truth = make_transform(rt, c_cam - rt * c_cam) * plate_camera_from_flange();
    std::mt19937_64 rng(5);
    std::uniform_real_distribution<double> u(100.0, 2300.0), v(100.0, 1950.0);
    std::vector<Eigen::Vector2d> det;
    for (int k = 0; k < 21; ++k) {  // rivets, dirt: 21 strays (v drawn first: ordered_draws.hpp says why)
      const double y = v(rng);
      const double x = u(rng);
      det.emplace_back(x, y);
    }
    for (const auto& h : plate.holes) det.push_back(*project(cam, truth * h.flange_mm));
    std::shuffle(det.begin(), det.end(), rng);
    HandEyePlateOptions o;
    o.camera = cam;
    o.plate = plate;
    const std::vector<std::vector<Eigen::Vector2d>> images = {det};
    const auto t0 = std::chrono::steady_clock::now();
    const HandEyeReport r = calibrate_hand_eye_from_plate(images, o);
    std::printf("30 candidates (9 holes, 21 strays): matched in %.2f s\n",
                std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    ASSERT_TRUE(r.ok()) << r.reason;
    EXPECT_LT(rad_to_deg(rotation_angle_between(r.camera_from_flange.linear(), truth.linear())), 1e-6);
  }
}

TEST(CalibrationHandEyePlate, FromRenderedPlateImage) {
  // Half the paper's resolution (same field of view) keeps the render quick.
  CameraModel cam = paper_scene_camera();
  cam.width /= 2;
  cam.height /= 2;
  cam.fx /= 2;
  cam.fy /= 2;
  cam.cx = (cam.cx + 0.5) / 2 - 0.5;
  cam.cy = (cam.cy + 0.5) / 2 - 0.5;
  const PlateModel plate = table2_plate();
  const Transform truth = plate_camera_from_flange();
  PlateRenderScene scene;
  scene.camera = cam;
  scene.camera_from_flange = truth;
  for (const auto& h : plate.holes) scene.holes_flange.push_back(h.flange_mm);
  scene.hole_radius_mm = 1.0;
  const RenderedPlate img = render_plate(scene);
  DetectionOptions d;
  d.camera = cam;
  d.target = plate.target;
  d.working_distance_mm = 220.0;
  d.all_targets = true;
  const DetectionReport det = detect_target(img.image.view(), d);
  ASSERT_TRUE(det.ok()) << det.reason;
  ASSERT_EQ(det.targets.size(), 9u);
  std::vector<Eigen::Vector2d> centres;
  for (const Detection& t : det.targets) centres.push_back(t.centre_px);
  HandEyePlateOptions o;
  o.camera = cam;
  o.plate = plate;
  const std::vector<std::vector<Eigen::Vector2d>> images = {centres};
  const HandEyeReport r = calibrate_hand_eye_from_plate(images, o);
  ASSERT_TRUE(r.ok()) << r.reason;
  double max_det = 0;
  for (std::size_t h = 0; h < 9; ++h)
    max_det = std::max(max_det, (centres[static_cast<std::size_t>(r.matches[0][h])] - img.true_centres_px[h]).norm());
  const double rot = rad_to_deg(rotation_angle_between(r.camera_from_flange.linear(), truth.linear()));
  const double tr = (r.camera_from_flange.translation() - truth.translation()).norm();
  std::printf("rendered plate: detector max error %.3f px, rms %.3f px, rotation error %.4f deg, translation error %.3f mm\n", max_det,
              r.rms_px, rot, tr);
  EXPECT_LT(max_det, 0.3);
  EXPECT_LT(rot, 0.1);
  EXPECT_LT(tr, 0.5);
}

TEST(CalibrationHandEyePlate, PlateFileErrorsNameThePlace) {
  EXPECT_THROW(parse_plate_text("{\"format\": \"cellalign.plate/1\", \"holes\": [{\"id\": \"1\", \"xyz\": [1, 2]}]}"), FormatError);
  try {
    parse_plate_text("id,x,y,z\n1,0,0,0\n2,1,0,0\n3,0,1,oops\n");
    FAIL();
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "line 4");
  }
  EXPECT_THROW(parse_plate_text("1,0,0,0\n2,1,0,0\n3,0,1,0\n"), FormatError);  // fewer than 4 holes
  EXPECT_THROW(parse_plate_text("1,0,0,0\n1,1,0,0\n3,0,1,0\n4,1,1,0\n"), FormatError);  // duplicate id
  const PlateModel p = parse_plate_text("# Table 2\nid,x,y,z\n1,11.311,-14.132,202.554\n2,16.175,-9.970,202.400\n"
                                        "3,6.651,-9.969,202.405\n4,22.245,-5.526,202.545\n");
  ASSERT_EQ(p.holes.size(), 4u);
  EXPECT_EQ(p.holes[3].id, "4");
  const PlateModel round = parse_plate_text(plate_to_json(table2_plate()).dump());
  ASSERT_EQ(round.holes.size(), 9u);
  EXPECT_EQ(round.holes[8].flange_mm, table2_plate().holes[8].flange_mm);
  EXPECT_EQ(round.target.edge_radii_mm, std::vector<double>{1.0});
}

// ---------------------------------------------------------------------------------------------
// AX = XB
// ---------------------------------------------------------------------------------------------

struct AxXbCell {
  CameraModel camera = small_camera();
  BoardModel board{BoardKind::chessboard, 9, 6, 25.0};
  Transform camera_from_flange;
  Transform base_from_board;
  std::vector<Transform> base_from_flange;
};

// The board on the table, the camera looking down at it from ~420 mm, flange poses varied by
// +-20 degrees about all axes.
AxXbCell ax_xb_cell(int stations, bool single_axis) {
  AxXbCell c;
  c.camera_from_flange = make_transform(so3_exp(Eigen::Vector3d(0.02, -0.03, 0.6)), Eigen::Vector3d(12.0, -30.0, 150.0));
  c.base_from_board = make_transform(so3_exp(Eigen::Vector3d(kPi, 0, 0.3)), Eigen::Vector3d(800.0, -200.0, 50.0));
  const std::vector<Eigen::Vector3d> pts = board_points(c.board);
  Eigen::Vector3d mid = Eigen::Vector3d::Zero();
  for (const auto& p : pts) mid += p;
  mid /= static_cast<double>(pts.size());
  std::mt19937_64 rng(42);
  std::uniform_real_distribution<double> a(-20.0, 20.0);
  for (int i = 0; i < stations; ++i) {
    // camera_from_board wanted: board centre 420 mm ahead, tilted.
    Eigen::Vector3d w(0, 0, 0);
    if (single_axis) {
      w.z() = deg_to_rad(a(rng));
    } else {
      const Eigen::Vector3d drawn = cellalign::test::draw3(a, rng);
      w = Eigen::Vector3d(deg_to_rad(drawn.x()), deg_to_rad(drawn.y()), deg_to_rad(drawn.z()));
    }
    const Eigen::Matrix3d r = so3_exp(w);
    const Eigen::Vector2d shift = cellalign::test::draw2(a, rng);
    const Transform camera_from_board = make_transform(r, Eigen::Vector3d(0.1 * shift.x(), 0.1 * shift.y(), 420.0) - r * mid);
    c.base_from_flange.push_back(c.base_from_board * camera_from_board.inverse() * c.camera_from_flange);
  }
  return c;
}

std::vector<HandEyeStation> ax_xb_stations(const AxXbCell& c, double sigma, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> n(0.0, sigma);
  std::vector<HandEyeStation> st;
  const std::vector<Eigen::Vector3d> pts = board_points(c.board);
  for (std::size_t i = 0; i < c.base_from_flange.size(); ++i) {
    HandEyeStation s;
    s.name = "pose" + std::to_string(i);
    s.base_from_flange = c.base_from_flange[i];
    for (const auto& p : pts) {
      const auto px = project(c.camera, c.camera_from_flange * c.base_from_flange[i].inverse() * c.base_from_board * p);
      EXPECT_TRUE(px.has_value());
      s.points_px.push_back(*px + cellalign::test::draw2(n, rng));
    }
    st.push_back(s);
  }
  return st;
}

TEST(CalibrationHandEyeAxXb, RecoversHandEyeFromSyntheticStations) {
  const AxXbCell cell = ax_xb_cell(8, false);
  std::vector<HandEyeStation> st = ax_xb_stations(cell, 0.1, 9);
  // A symmetric board found in reversed order in one image must not break the solve.
  std::reverse(st[3].points_px.begin(), st[3].points_px.end());
  HandEyeAxXbOptions o;
  o.camera = cell.camera;
  o.board = cell.board;
  const HandEyeAxXbReport r = calibrate_hand_eye_ax_xb(st, o);
  ASSERT_TRUE(r.hand_eye.ok()) << r.hand_eye.reason;
  const double rot = rad_to_deg(rotation_angle_between(r.hand_eye.camera_from_flange.linear(), cell.camera_from_flange.linear()));
  const double tr = (r.hand_eye.camera_from_flange.translation() - cell.camera_from_flange.translation()).norm();
  std::printf("AX=XB, 8 poses, 0.1 px: rotation error %.5f deg, translation error %.4f mm, rms %.4f px; stddev %.5f deg %.4f mm\n", rot, tr,
              r.hand_eye.rms_px, r.hand_eye.stddev.head<3>().norm(), r.hand_eye.stddev.tail<3>().norm());
  for (const auto& m : r.methods)
    std::printf("  %-10s %s rotation %.4f deg, translation %.3f mm from refined\n", m.method.c_str(), m.usable ? "ok" : "--",
                m.rotation_deg_from_refined, m.translation_mm_from_refined);
  // Within 4 of the stated standard deviations (norms over the three axes).
  EXPECT_LT(rot, 4 * r.hand_eye.stddev.head<3>().norm());
  EXPECT_LT(tr, 4 * r.hand_eye.stddev.tail<3>().norm());
  EXPECT_LT(rot, 0.3);
  EXPECT_LT(tr, 0.5);
  EXPECT_LT(r.hand_eye.rms_px, 0.2);
  EXPECT_EQ(r.methods.size(), 5u);
  // The closed forms agree with the refinement to a few tenths of a degree and about a millimetre,
  // except Andreff's linear method, whose translation is poor with base translations of ~1 m:
  // that one, and only that one, is flagged, warned about, and kept out of the start.
  std::printf("  spread %.4f deg %.3f mm; consensus off the refined by %.4f deg %.3f mm\n", r.spread_rotation_deg,
              r.spread_translation_mm, rad_to_deg(rotation_angle_between(r.consensus_camera_from_flange.linear(), r.hand_eye.camera_from_flange.linear())),
              (r.consensus_camera_from_flange.translation() - r.hand_eye.camera_from_flange.translation()).norm());
  for (const auto& m : r.methods) {
    EXPECT_TRUE(m.usable) << m.method;
    EXPECT_LT(m.rotation_deg_from_refined, 0.5) << m.method;
    if (m.method != "Andreff") {
      EXPECT_LT(m.translation_mm_from_refined, 2.0) << m.method;
      EXPECT_FALSE(m.disagrees) << m.method;
    } else {
      EXPECT_GT(m.translation_mm_from_refined, 10.0);
      EXPECT_TRUE(m.disagrees);
    }
  }
  EXPECT_EQ(r.hand_eye.warnings.size(), 1u);
  // The start is the consensus of the four: within their spread of the refined result.
  EXPECT_LT((r.consensus_camera_from_flange.translation() - r.hand_eye.camera_from_flange.translation()).norm(), 2.0);
  EXPECT_LT((r.base_from_board.translation() - cell.base_from_board.translation()).norm(), 1.0);
}

// Exact correspondences: the five closed forms agree to far below the floors, none is flagged,
// and nothing is warned about.
TEST(CalibrationHandEyeAxXb, AgreeingMethodsRaiseNoWarning) {
  const AxXbCell cell = ax_xb_cell(8, false);
  HandEyeAxXbOptions o;
  o.camera = cell.camera;
  o.board = cell.board;
  const HandEyeAxXbReport r = calibrate_hand_eye_ax_xb(ax_xb_stations(cell, 0.0, 9), o);
  ASSERT_TRUE(r.hand_eye.ok()) << r.hand_eye.reason;
  for (const auto& m : r.methods) {
    std::printf("  %-10s %.6f deg %.4f mm from the consensus\n", m.method.c_str(), m.rotation_deg_from_consensus,
                m.translation_mm_from_consensus);
    EXPECT_FALSE(m.disagrees) << m.method;
  }
  EXPECT_TRUE(r.hand_eye.warnings.empty());
  EXPECT_LT((r.hand_eye.camera_from_flange.translation() - cell.camera_from_flange.translation()).norm(), 1e-3);
}

// The consensus rule on its own: three methods with one far off, and five with two far off,
// flag exactly the far ones; two methods have no spread and flag nothing.
TEST(CalibrationHandEyeAxXb, ConsensusFlagsTheFarMethodsWithThreeAndWithTwoOutliers) {
  const auto method = [](const char* name, double rx_deg, double tx_mm) {
    HandEyeMethodResult m;
    m.method = name;
    m.usable = true;
    m.camera_from_flange = make_transform(so3_exp(Eigen::Vector3d(deg_to_rad(rx_deg), 0, 0)), Eigen::Vector3d(tx_mm, 0, 150));
    return m;
  };
  {
    std::vector<HandEyeMethodResult> m = {method("a", 0.00, 0.0), method("b", 0.01, 0.2), method("c", 0.30, 40.0)};
    const HandEyeConsensus c = hand_eye_consensus(m, {});
    EXPECT_FALSE(m[0].disagrees);
    EXPECT_FALSE(m[1].disagrees);
    EXPECT_TRUE(m[2].disagrees);
    EXPECT_EQ(c.agreeing, 2);
    EXPECT_EQ(c.warnings.size(), 1u);
    EXPECT_NEAR(c.camera_from_flange.translation().x(), 0.1, 1e-9);
  }
  {
    std::vector<HandEyeMethodResult> m = {method("a", 0.00, 0.0), method("b", 0.01, 0.2), method("c", 0.02, -0.1),
                                          method("d", 0.40, 60.0), method("e", -0.35, 55.0)};
    const HandEyeConsensus c = hand_eye_consensus(m, {});
    for (std::size_t i = 0; i < 3; ++i) EXPECT_FALSE(m[i].disagrees) << m[i].method;
    EXPECT_TRUE(m[3].disagrees);
    EXPECT_TRUE(m[4].disagrees);
    EXPECT_EQ(c.agreeing, 3);
  }
  {
    std::vector<HandEyeMethodResult> m = {method("a", 0.0, 0.0), method("b", 0.3, 40.0)};
    const HandEyeConsensus c = hand_eye_consensus(m, {});
    EXPECT_FALSE(m[0].disagrees);
    EXPECT_FALSE(m[1].disagrees);
    EXPECT_TRUE(c.warnings.empty());
  }
}

TEST(CalibrationHandEyeAxXb, RefusesDegenerateAndTooFewPoses) {
  HandEyeAxXbOptions o;
  {
    const AxXbCell cell = ax_xb_cell(6, true);  // rotations about the camera axis only
    o.camera = cell.camera;
    o.board = cell.board;
    EXPECT_EQ(calibrate_hand_eye_ax_xb(ax_xb_stations(cell, 0.1, 1), o).hand_eye.status, CalibrationStatus::failed);
  }
  const AxXbCell cell = ax_xb_cell(2, false);
  EXPECT_EQ(calibrate_hand_eye_ax_xb(ax_xb_stations(cell, 0.1, 1), o).hand_eye.status, CalibrationStatus::bad_input);
}

TEST(CalibrationBlocks, CameraAndHandEyeBlocksAreTheSessionContract) {
  const CameraModel c = small_camera();
  const nlohmann::json block = camera_block(c);
  const CameraModel back = parse_camera_document(block);
  EXPECT_EQ(back.fx, c.fx);
  EXPECT_EQ(back.k2, c.k2);
  EXPECT_EQ(back.width, c.width);
  EXPECT_EQ(parse_camera_document(nlohmann::json{{"camera", block}}).cy, c.cy);
  nlohmann::json bad = block;
  bad["fx"] = -1;
  try {
    parse_camera_document(bad);
    FAIL();
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "camera.fx");
  }
  const nlohmann::json he = hand_eye_block(plate_camera_from_flange());
  ASSERT_TRUE(he.contains("camera_from_flange"));
  EXPECT_TRUE(matrix_from_json(he["camera_from_flange"], "x").isApprox(plate_camera_from_flange().matrix(), 1e-12));
  const std::vector<PoseEntry> poses = parse_poses_text(
      R"({"format": "cellalign.poses/1", "euler": "kuka_abc", "poses": [{"image": "a.png", "flange_pose": {"x": 1, "y": 2, "z": 3, "a": 4, "b": 5, "c": 6}}]})");
  ASSERT_EQ(poses.size(), 1u);
  EXPECT_EQ(poses[0].flange_pose.c, 6.0);
  try {
    parse_poses_text(R"({"format": "cellalign.poses/1", "poses": [{"image": "a.png", "flange_pose": {"x": 1, "y": 2, "z": 3, "a": 4, "b": 5}}]})");
    FAIL();
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "poses[0].flange_pose.c");
  }
}

}  // namespace
}  // namespace cellalign
