// Detector tests: centre accuracy on synthetic frames with exact ground truth, refusals, ROI and
// all-targets modes, and the honesty of sigma_px.
//
// Frames: drawn here at 8x resolution as exact perspective images of circles (with a pinhole
// camera the image of a circle is exactly the conic H^-T diag(1,1,-r^2) H^-1, H = K [r1 r2 t]),
// area-averaged down, blurred, with uneven light and noise. The true centre is H e3.
#include "cellalign/detection.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <gtest/gtest.h>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include <Eigen/Dense>
#include <cmath>
#include <cstdio>
#include <random>
#include "ordered_draws.hpp"

namespace cellalign {
namespace {

// The paper's camera without its distortion (synthetic frames drawn straight in pixels).
CameraModel test_camera() {
  CameraModel c = paper_scene_camera();
  c.k1 = c.k2 = c.p1 = c.p2 = c.k3 = 0.0;
  return c;
}

struct Pose {
  Eigen::Matrix3d R;  // camera_from_target rotation
  Eigen::Vector3d t;  // target origin in the camera frame
};

// Target whose centre images at `px`, `distance` along the ray, plate tilted by `tilt_deg` about
// an in-plane axis at `azimuth_deg`.
Pose make_pose(const CameraModel& cam, Eigen::Vector2d px, double distance, double tilt_deg, double azimuth_deg) {
  const Eigen::Vector3d ray((px.x() - cam.cx) / cam.fx, (px.y() - cam.cy) / cam.fy, 1.0);
  Pose p;
  p.t = distance * ray;
  const double az = deg_to_rad(azimuth_deg);
  const Eigen::Vector3d axis(std::cos(az), std::sin(az), 0.0);
  // diag(1,-1,-1): target z towards the camera.
  p.R = Eigen::AngleAxisd(deg_to_rad(tilt_deg), axis).toRotationMatrix() * Eigen::Vector3d(1, -1, -1).asDiagonal();
  return p;
}

struct Disc {
  double radius_mm;
  double z_mm = 0.0;  // plane offset along the target normal (bore bottom: -thickness)
};

// Polygon (in pixels of the 8x canvas, 8 fractional bits) of the image of a circle.
std::vector<cv::Point> circle_polygon(const CameraModel& cam, const Pose& pose, double r, double z, cv::Point2d origin,
                                      double ss) {
  std::vector<cv::Point> poly;
  const int n = 2000;
  for (int i = 0; i < n; ++i) {
    const double a = 2 * kPi * i / n;
    const Eigen::Vector3d X = pose.R * Eigen::Vector3d(r * std::cos(a), r * std::sin(a), z) + pose.t;
    const double u = cam.fx * X.x() / X.z() + cam.cx, v = cam.fy * X.y() / X.z() + cam.cy;
    // Canvas pixel centre k covers full-res [origin + k/ss - 0.5 + ..]: full = origin + (c + 0.5)/ss - 0.5.
    const double cu = (u - origin.x + 0.5) * ss - 0.5, cv_ = (v - origin.y + 0.5) * ss - 0.5;
    poly.emplace_back(static_cast<int>(std::lround(cu * 256)), static_cast<int>(std::lround(cv_ * 256)));
  }
  return poly;
}

struct SynthTarget {
  Eigen::Vector2d centre_px;
  double tilt_deg = 0, azimuth_deg = 0, distance = 220;
  bool hole = false;
  std::vector<double> radii{3.0, 2.0, 1.0};
  double dark = 30, light = 230, wall = 95;
  double thickness = 3.0;
};

struct SynthFrame {
  cv::Mat image;  // CV_8U
  std::vector<Eigen::Vector2d> truth;
  std::vector<Eigen::Vector3d> normals;  // plate normal in the camera frame
};

SynthFrame synth(const CameraModel& cam, const std::vector<SynthTarget>& targets, double blur, double noise,
                 std::uint64_t seed, double background = 170, double light_gradient = 0.3) {
  SynthFrame f;
  cv::Mat img(cam.height, cam.width, CV_32F, cv::Scalar(background));
  const double ss = 8;
  for (const SynthTarget& t : targets) {
    const Pose pose = make_pose(cam, t.centre_px, t.distance, t.tilt_deg, t.azimuth_deg);
    f.truth.emplace_back(cam.fx * pose.t.x() / pose.t.z() + cam.cx, cam.fy * pose.t.y() / pose.t.z() + cam.cy);
    f.normals.push_back(pose.R.col(2));
    const double rpx = cam.fx * t.radii[0] / t.distance * 1.3 + 8 * blur + 10;
    const int x0 = static_cast<int>(t.centre_px.x() - rpx), y0 = static_cast<int>(t.centre_px.y() - rpx);
    const int side = static_cast<int>(2 * rpx);
    cv::Mat canvas(side * 8, side * 8, CV_8U, cv::Scalar(0));  // label image
    const cv::Point2d origin(x0, y0);
    if (!t.hole) {
      for (std::size_t k = 0; k < t.radii.size(); ++k) {
        const auto poly = circle_polygon(cam, pose, t.radii[k], 0, origin, ss);
        cv::fillPoly(canvas, std::vector<std::vector<cv::Point>>{poly}, cv::Scalar(k % 2 == 0 ? 1 : 2), cv::LINE_8, 8);
      }
    } else {
      const auto top = circle_polygon(cam, pose, t.radii[0], 0, origin, ss);
      const auto bottom = circle_polygon(cam, pose, t.radii[0], -t.thickness, origin, ss);
      cv::Mat a(canvas.size(), CV_8U, cv::Scalar(0)), b(canvas.size(), CV_8U, cv::Scalar(0));
      cv::fillPoly(a, std::vector<std::vector<cv::Point>>{top}, cv::Scalar(1), cv::LINE_8, 8);
      cv::fillPoly(b, std::vector<std::vector<cv::Point>>{bottom}, cv::Scalar(1), cv::LINE_8, 8);
      canvas.setTo(3, a);        // wall
      canvas.setTo(1, a & b);    // through: dark
    }
    cv::Mat grey(canvas.size(), CV_32F, cv::Scalar(background));
    grey.setTo(t.dark, canvas == 1);
    grey.setTo(t.light, canvas == 2);
    grey.setTo(t.wall, canvas == 3);
    cv::Mat down;
    cv::resize(grey, down, cv::Size(side, side), 0, 0, cv::INTER_AREA);
    const cv::Rect dst = cv::Rect(x0, y0, side, side) & cv::Rect(0, 0, cam.width, cam.height);
    down(cv::Rect(dst.x - x0, dst.y - y0, dst.width, dst.height)).copyTo(img(dst));
  }
  if (blur > 0) cv::GaussianBlur(img, img, cv::Size(0, 0), blur, blur, cv::BORDER_REPLICATE);
  // Uneven light: linear ramp across the frame.
  for (int y = 0; y < img.rows; ++y) {
    float* row = img.ptr<float>(y);
    for (int x = 0; x < img.cols; ++x)
      row[x] *= static_cast<float>(1.0 + light_gradient * (x / static_cast<double>(img.cols) - 0.5));
  }
  if (noise > 0) {
    cv::Mat n(img.size(), CV_32F);
    cv::theRNG().state = seed * 7919 + 17;
    cv::randn(n, 0.0, noise);
    img += n;
  }
  img.convertTo(f.image, CV_8U);
  return f;
}

ImageView view_of(const cv::Mat& m) {
  return {m.data, m.cols, m.rows, static_cast<int>(m.elemSize()), m.step[0]};
}

DetectionOptions ring_options() {
  DetectionOptions o;
  o.camera = test_camera();
  o.target.kind = TargetModel::Kind::ring;
  o.target.edge_radii_mm = {3.0, 2.0, 1.0};
  return o;
}

DetectionOptions hole_options() {
  DetectionOptions o;
  o.camera = test_camera();
  o.target.kind = TargetModel::Kind::hole;
  o.target.edge_radii_mm = {2.5};
  return o;
}

struct Stats {
  double sum2 = 0, max = 0, sigma_sum = 0;
  int n = 0;
  void add(double e, double sigma) {
    sum2 += e * e;
    max = std::max(max, e);
    sigma_sum += sigma;
    ++n;
  }
  double rms() const { return n ? std::sqrt(sum2 / n) : 0; }
  // Per-axis RMS (sigma_px is per axis).
  double rms_axis() const { return rms() / std::sqrt(2.0); }
  double mean_sigma() const { return n ? sigma_sum / n : 0; }
};

// Accuracy on the project's renderer (distortion, brushed texture, uneven light, supersampled).
ImageView view_of(const GreyImage& g) { return g.view(); }

TEST(Detection, RingAccuracyOverTiltBlurNoise) {
  Stats st;
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> U(0, 1);
  int i = 0;
  for (double tilt : {0.0, 10.0, 20.0, 30.0}) {
    for (int rep = 0; rep < 6; ++rep, ++i) {
      const Eigen::Vector2d drawn = cellalign::test::draw2(U, rng);
      const Eigen::Vector2d c(250 + drawn.x() * 1950, 250 + drawn.y() * 1550);
      RenderScene scene = paper_ring_scene(220.0, tilt, 360 * U(rng), c, static_cast<std::uint64_t>(i + 1));
      scene.blur_sigma_px = 0.5 + 1.5 * U(rng);
      scene.noise_grey = 5.0 * U(rng);
      const RenderedFrame f = render_frame(scene);
      DetectionOptions o = ring_options();
      o.camera = scene.camera;
      o.target = scene.target;
      const DetectionReport r = detect_target(view_of(f.image), o);
      ASSERT_TRUE(r.ok()) << to_string(r.status) << ": " << r.reason << " tilt " << tilt;
      ASSERT_EQ(r.targets.size(), 1u);
      const double e = (r.targets[0].centre_px - f.true_centre_px).norm();
      EXPECT_TRUE(r.targets[0].perspective_corrected);
      EXPECT_GE(r.targets[0].edges.size(), 2u);  // an inner edge may be dropped as inconsistent
      st.add(e, r.targets[0].sigma_px);
      std::printf("ring tilt %4.1f blur %.2f noise %.2f at (%4.0f, %4.0f): error %.4f px (sigma %.4f) quality %.2f\n", tilt,
                  scene.blur_sigma_px, scene.noise_grey, c.x(), c.y(), e, r.targets[0].sigma_px, r.targets[0].quality);
    }
  }
  std::printf("RING: RMS %.4f px, max %.4f px over %d frames; per-axis RMS / mean sigma = %.2f\n", st.rms(), st.max, st.n,
              st.rms_axis() / st.mean_sigma());
  // Achieved: 0.0069 px RMS, 0.021 px max (targets 0.02 / 0.06), with the step fit along the
  // normals; the worst frames have noise 4-5 grey and blur ~2 px together.
  EXPECT_LE(st.rms(), 0.009);
  EXPECT_LE(st.max, 0.03);
  EXPECT_GT(st.rms_axis() / st.mean_sigma(), 0.5);
  EXPECT_LT(st.rms_axis() / st.mean_sigma(), 2.0);
}

TEST(Detection, HoleAccuracyWithPlaneNormal) {
  Stats st, uncorrected;
  std::mt19937_64 rng(9);
  std::uniform_real_distribution<double> U(0, 1);
  int i = 0;
  for (double tilt : {0.0, 10.0, 20.0, 30.0}) {
    for (int rep = 0; rep < 5; ++rep, ++i) {
      const Eigen::Vector2d drawn = cellalign::test::draw2(U, rng);
      const Eigen::Vector2d c(250 + drawn.x() * 1950, 250 + drawn.y() * 1550);
      RenderScene scene = paper_hole_scene(220.0, tilt, 360 * U(rng), c, static_cast<std::uint64_t>(100 + i));
      scene.blur_sigma_px = 0.5 + 1.5 * U(rng);
      scene.noise_grey = 5.0 * U(rng);
      const RenderedFrame f = render_frame(scene);
      DetectionOptions o = hole_options();
      o.camera = scene.camera;
      o.target = scene.target;
      // The normal known to within 2 degrees.
      const Eigen::Vector3d n = plane_normal_in_camera(scene);
      const Eigen::Vector3d perp = n.unitOrthogonal();
      const double azimuth = 2 * kPi * U(rng);  // drawn first: ordered_draws.hpp says why
      const double tilt_deg = 2.0 * U(rng);
      const Eigen::Vector3d n2 = Eigen::AngleAxisd(deg_to_rad(tilt_deg), Eigen::AngleAxisd(azimuth, n) * perp) * n;
      o.plane_normal_camera = n2;
      const DetectionReport r = detect_target(view_of(f.image), o);
      ASSERT_TRUE(r.ok()) << to_string(r.status) << ": " << r.reason << " tilt " << tilt;
      EXPECT_TRUE(r.targets[0].perspective_corrected);
      const double e = (r.targets[0].centre_px - f.true_centre_px).norm();
      st.add(e, r.targets[0].sigma_px);
      o.plane_normal_camera.reset();
      const DetectionReport r0 = detect_target(view_of(f.image), o);
      ASSERT_TRUE(r0.ok());
      EXPECT_FALSE(r0.targets[0].perspective_corrected);
      EXPECT_NE(r0.targets[0].note.find("no plane normal"), std::string::npos);
      const double e0 = (r0.targets[0].centre_px - f.true_centre_px).norm();
      uncorrected.add(e0, r0.targets[0].sigma_px);
      const Ellipse& E = r.targets[0].edges[0];
      std::printf("hole tilt %4.1f blur %.2f noise %.2f at (%4.0f, %4.0f): error %.4f px corrected (sigma %.4f), %.4f px uncorrected; axes %.2f %.2f\n",
                  tilt, scene.blur_sigma_px, scene.noise_grey, c.x(), c.y(), e, r.targets[0].sigma_px, e0, E.semi_major, E.semi_minor);
    }
  }
  std::printf("HOLE (normal within 2 deg): RMS %.4f px, max %.4f px; uncorrected RMS %.4f px, max %.4f; per-axis RMS / mean sigma = %.2f\n",
              st.rms(), st.max, uncorrected.rms(), uncorrected.max, st.rms_axis() / st.mean_sigma());
  // The bars for holes: RMS <= 0.04 px, the reported sigma within 0.67..1.5 of the
  // per-axis RMS. Achieved (2026-12-23, the exact void model): 0.0198 px RMS, 0.0438 max, ratio
  // 1.09; before it 0.056 / 0.197, the two worst fronto-parallel (docs/detection.md).
  EXPECT_LE(st.rms(), 0.04);
  EXPECT_LE(st.max, 0.1);
  EXPECT_GE(st.rms_axis() / st.mean_sigma(), 0.67);
  EXPECT_LE(st.rms_axis() / st.mean_sigma(), 1.5);
}

TEST(Detection, SixteenBitFrame) {
  const CameraModel cam = test_camera();
  SynthTarget t;
  t.centre_px = {1000, 800};
  t.tilt_deg = 15;
  const SynthFrame f = synth(cam, {t}, 1.0, 2.0, 3);
  cv::Mat m16;
  f.image.convertTo(m16, CV_16U, 257.0);
  const DetectionReport r = detect_target(view_of(m16), ring_options());
  ASSERT_TRUE(r.ok()) << r.reason;
  EXPECT_LT((r.targets[0].centre_px - f.truth[0]).norm(), 0.06);
}

TEST(Detection, RegionOfInterestSelectsOneOfTwo) {
  const CameraModel cam = test_camera();
  SynthTarget a, b;
  a.centre_px = {600, 600};
  b.centre_px = {1800, 1400};
  const SynthFrame f = synth(cam, {a, b}, 1.0, 2.0, 4);
  DetectionOptions o = ring_options();
  const DetectionReport all = detect_target(view_of(f.image), o);
  EXPECT_EQ(all.status, DetectionStatus::several_targets) << all.reason;
  o.expected_px = Eigen::Vector2d(1780, 1420);
  o.roi_radius_px = 150;
  const DetectionReport r = detect_target(view_of(f.image), o);
  ASSERT_TRUE(r.ok()) << r.reason;
  EXPECT_LT((r.targets[0].centre_px - f.truth[1]).norm(), 0.06);
  o.expected_px = Eigen::Vector2d(1200, 1000);
  EXPECT_EQ(detect_target(view_of(f.image), o).status, DetectionStatus::no_target);
}

TEST(Detection, CutByBorder) {
  const CameraModel cam = test_camera();
  SynthTarget t;
  t.centre_px = {10, 900};  // half out of the frame
  const SynthFrame f = synth(cam, {t}, 1.0, 2.0, 5);
  const DetectionReport r = detect_target(view_of(f.image), ring_options());
  EXPECT_EQ(r.status, DetectionStatus::cut_by_border) << r.reason;
}

TEST(Detection, WrongSizeLowContrastOutOfFocus) {
  const CameraModel cam = test_camera();
  SynthTarget far;
  far.centre_px = {1200, 1000};
  far.distance = 400;  // 55 % of the expected size
  SynthFrame f = synth(cam, {far}, 1.0, 2.0, 6);
  DetectionReport r = detect_target(view_of(f.image), ring_options());
  EXPECT_EQ(r.status, DetectionStatus::wrong_size) << r.reason;

  SynthTarget faint;
  faint.centre_px = {1200, 1000};
  faint.dark = 158;
  faint.light = 182;
  f = synth(cam, {faint}, 1.0, 1.0, 7);
  r = detect_target(view_of(f.image), ring_options());
  EXPECT_EQ(r.status, DetectionStatus::low_contrast) << r.reason;

  SynthTarget blurred;
  blurred.centre_px = {1200, 1000};
  f = synth(cam, {blurred}, 7.0, 1.0, 8);
  r = detect_target(view_of(f.image), ring_options());
  EXPECT_EQ(r.status, DetectionStatus::out_of_focus) << r.reason;
}

TEST(Detection, RefusesBadFramesWithoutCrashing) {
  const CameraModel cam = test_camera();
  const DetectionOptions o = ring_options();
  cv::Mat blank(cam.height, cam.width, CV_8U, cv::Scalar(128));
  cv::Mat noise(blank.size(), CV_8U);
  cv::theRNG().state = 11;
  cv::randn(noise, 128, 3);
  DetectionReport r = detect_target(view_of(noise), o);
  EXPECT_EQ(r.status, DetectionStatus::no_target) << r.reason;
  r = detect_target(view_of(blank), o);
  EXPECT_EQ(r.status, DetectionStatus::low_contrast) << r.reason;
  cv::Mat black(blank.size(), CV_8U, cv::Scalar(0)), white(blank.size(), CV_8U, cv::Scalar(255));
  EXPECT_FALSE(detect_target(view_of(black), o).ok());
  r = detect_target(view_of(white), o);
  EXPECT_EQ(r.status, DetectionStatus::bad_image) << r.reason;
  // Saturated: a target on a blown-out frame.
  SynthTarget t;
  t.centre_px = {1200, 1000};
  SynthFrame f = synth(cam, {t}, 1.0, 1.0, 12, 300.0);
  r = detect_target(view_of(f.image), o);
  EXPECT_EQ(r.status, DetectionStatus::bad_image) << r.reason;

  std::vector<std::uint8_t> tiny(16 * 16, 100);
  EXPECT_EQ(detect_target({tiny.data(), 16, 16, 1, 16}, o).status, DetectionStatus::bad_image);
  EXPECT_EQ(detect_target({nullptr, 1000000, 1000000, 1, 1000000}, o).status, DetectionStatus::bad_image);
  EXPECT_EQ(detect_target({nullptr, 2448, 2050, 1, 2448}, o).status, DetectionStatus::bad_image);
  EXPECT_EQ(detect_target({blank.data, 2448, 2050, 3, 2448 * 3}, o).status, DetectionStatus::bad_image);
  EXPECT_EQ(detect_target({blank.data, 2448, 2050, 1, 100}, o).status, DetectionStatus::bad_image);
  EXPECT_EQ(detect_target({blank.data, -5, 2050, 1, 2448}, o).status, DetectionStatus::bad_image);
  EXPECT_EQ(detect_target({blank.data, 30000, 10, 1, 30000}, o).status, DetectionStatus::bad_image);
  DetectionOptions bad = o;
  bad.camera.fx = -1;
  r = detect_target(view_of(blank), bad);
  EXPECT_EQ(r.status, DetectionStatus::bad_image);
  EXPECT_FALSE(r.reason.empty());
  bad = o;
  bad.target.edge_radii_mm = {};
  EXPECT_EQ(detect_target(view_of(blank), bad).status, DetectionStatus::bad_image);
  bad = o;
  bad.expected_px = Eigen::Vector2d(-5000, 1e9);
  EXPECT_FALSE(detect_target(view_of(f.image), bad).ok());
}

TEST(Detection, AllTargetsOnPlateOfNineHoles) {
  const CameraModel cam = test_camera();
  std::vector<SynthTarget> holes;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      SynthTarget t;
      t.hole = true;
      t.radii = {2.5};
      // Slightly jittered rows, columns given out of order.
      t.centre_px = {400.0 + 700.0 * ((c + r) % 3), 400.0 + 600.0 * r + 5.0 * c};
      t.tilt_deg = 8;
      t.azimuth_deg = 30;
      holes.push_back(t);
    }
  const SynthFrame f = synth(cam, holes, 1.0, 2.0, 13);
  DetectionOptions o = hole_options();
  o.all_targets = true;
  const DetectionReport r = detect_target(view_of(f.image), o);
  ASSERT_TRUE(r.ok()) << r.reason;
  ASSERT_EQ(r.targets.size(), 9u);
  for (std::size_t i = 0; i < 9; ++i) {
    const int row = static_cast<int>(i / 3), col = static_cast<int>(i % 3);
    EXPECT_NEAR(r.targets[i].centre_px.x(), 400.0 + 700.0 * col, 3.0) << i;
    EXPECT_NEAR(r.targets[i].centre_px.y(), 400.0 + 600.0 * row, 15.0) << i;
  }
  o.all_targets = false;
  EXPECT_EQ(detect_target(view_of(f.image), o).status, DetectionStatus::several_targets);
}

}  // namespace
}  // namespace cellalign
