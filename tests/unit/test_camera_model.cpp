#include "cellalign/camera_model.hpp"
#include "cellalign/render_scenes.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <random>
#include <vector>
#include "ordered_draws.hpp"

namespace cellalign {
namespace {

// Industrial camera of the paper (2448 x 2050, long lens, moderate barrel distortion).
CameraModel paper_camera() { return paper_scene_camera(); }

// Strong wide-angle distortion. The focal length is 1400 rather than 1000: with f = 1000 the
// image corners (distorted radius 1.10) lie beyond the maximum 0.907 that r * radial(r^2)
// reaches at its fold (r = 1.46), so no ray images there and round trips cannot exist.
CameraModel wide_camera() {
  CameraModel c;
  c.width = 1920;
  c.height = 1080;
  c.fx = 1400.0;
  c.fy = 1400.0;
  c.cx = 959.5;
  c.cy = 539.5;
  c.k1 = -0.3;
  c.k2 = 0.1;
  c.p1 = 0.001;
  c.p2 = -0.0005;
  c.k3 = -0.02;
  return c;
}

// Pixels covering the whole image, edges and corners included (pixel centres span
// [0, width-1], the image itself [-0.5, width-0.5]).
std::vector<Eigen::Vector2d> dense_grid(const CameraModel& c, int nu, int nv) {
  std::vector<Eigen::Vector2d> grid;
  const double u0 = -0.5;
  const double v0 = -0.5;
  const double u1 = c.width - 0.5;
  const double v1 = c.height - 0.5;
  for (int i = 0; i < nv; ++i) {
    for (int j = 0; j < nu; ++j) {
      grid.emplace_back(u0 + (u1 - u0) * j / (nu - 1), v0 + (v1 - v0) * i / (nv - 1));
    }
  }
  return grid;
}

cv::Matx33d cv_camera_matrix(const CameraModel& c) {
  return {c.fx, c.skew, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0};
}

std::vector<double> cv_distortion(const CameraModel& c) { return {c.k1, c.k2, c.p1, c.p2, c.k3}; }

class BothCameras : public ::testing::TestWithParam<CameraModel> {};

INSTANTIATE_TEST_SUITE_P(Models, BothCameras, ::testing::Values(paper_camera(), wide_camera()),
                         [](const ::testing::TestParamInfo<CameraModel>& param) {
                           return param.index == 0 ? std::string("Paper") : std::string("WideAngle");
                         });

TEST_P(BothCameras, RoundTripOverWholeImage) {
  const CameraModel c = GetParam();
  double max_error = 0.0;
  int max_iterations = 0;
  int failures = 0;
  for (const Eigen::Vector2d& pixel : dense_grid(c, 123, 103)) {
    const UndistortReport r = undistort_pixel(c, pixel);
    if (!r.converged) ++failures;
    EXPECT_LE(r.residual_px, 1e-9);
    const auto back = project(c, Eigen::Vector3d(r.normalized.x(), r.normalized.y(), 1.0));
    ASSERT_TRUE(back.has_value());
    max_error = std::max(max_error, (*back - pixel).norm());
    max_iterations = std::max(max_iterations, r.iterations);
  }
  EXPECT_EQ(failures, 0);
  EXPECT_LT(max_error, 1e-6);
  EXPECT_LE(max_iterations, 20);  // Newton: a handful of steps even at the corners
}

TEST_P(BothCameras, ProjectAgreesWithOpenCv) {
  const CameraModel c = GetParam();
  std::mt19937_64 rng(20240611);
  std::uniform_real_distribution<double> u_dist(-0.5, c.width - 0.5);
  std::uniform_real_distribution<double> v_dist(-0.5, c.height - 0.5);
  std::uniform_real_distribution<double> depth_dist(50.0, 5000.0);

  std::vector<cv::Point3d> points;
  std::vector<Eigen::Vector3d> eigen_points;
  for (int i = 0; i < 5000; ++i) {
    // Random rays that land inside the image, at random depths.
    const double v_px = v_dist(rng);  // v first: ordered_draws.hpp says why
    const double u_px = u_dist(rng);
    const UndistortReport r = undistort_pixel(c, Eigen::Vector2d(u_px, v_px));
    ASSERT_TRUE(r.converged);
    const double z = depth_dist(rng);
    const Eigen::Vector3d p(r.normalized.x() * z, r.normalized.y() * z, z);
    eigen_points.push_back(p);
    points.emplace_back(p.x(), p.y(), p.z());
  }
  std::vector<cv::Point2d> cv_pixels;
  cv::projectPoints(points, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), cv_camera_matrix(c), cv_distortion(c),
                    cv_pixels);
  ASSERT_EQ(cv_pixels.size(), points.size());

  double max_abs = 0.0;
  double max_rel = 0.0;
  for (std::size_t i = 0; i < points.size(); ++i) {
    const auto ours = project(c, eigen_points[i]);
    ASSERT_TRUE(ours.has_value());
    const Eigen::Vector2d theirs(cv_pixels[i].x, cv_pixels[i].y);
    const double diff = (*ours - theirs).norm();
    max_abs = std::max(max_abs, diff);
    max_rel = std::max(max_rel, diff / theirs.norm());
  }
  EXPECT_LT(max_abs, 1e-7);
  EXPECT_LT(max_rel, 1e-9);
}

TEST_P(BothCameras, UndistortAgreesWithOpenCv) {
  const CameraModel c = GetParam();
  const std::vector<Eigen::Vector2d> grid = dense_grid(c, 61, 51);
  std::vector<cv::Point2d> src;
  for (const Eigen::Vector2d& p : grid) src.emplace_back(p.x(), p.y());

  // OpenCV's default undistortPoints stops after 5 fixed-point iterations: off by ~3e-6 px for
  // the paper lens and by ~4 px in the wide-angle corners, so it is no reference. With
  // COUNT+EPS (200, 1e-14) the iteration runs to rounding level (its EPS is in pixels and is
  // never reached, so all 200 steps run), which makes a 1e-12 comparison in normalized
  // coordinates fair: 1e-12 is ~7e-9 px for the paper lens and ~1.4e-9 px for the wide one.
  std::vector<cv::Point2d> dst;
  cv::undistortPoints(src, dst, cv_camera_matrix(c), cv_distortion(c), cv::noArray(), cv::noArray(),
                      cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 200, 1e-14));
  ASSERT_EQ(dst.size(), src.size());

  double max_diff = 0.0;
  for (std::size_t i = 0; i < grid.size(); ++i) {
    const UndistortReport r = undistort_pixel(c, grid[i]);
    ASSERT_TRUE(r.converged);
    max_diff = std::max(max_diff, (r.normalized - Eigen::Vector2d(dst[i].x, dst[i].y)).norm());
  }
  EXPECT_LT(max_diff, 1e-12);
}

TEST_P(BothCameras, JacobianMatchesCentralDifferences) {
  CameraModel c = GetParam();
  c.skew = 3.5;  // the Jacobian must carry the skew term too
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> dist(-1.0, 1.0);
  // Normalized extent of the image, so the samples cover the field of view.
  const double half_x = 0.5 * c.width / c.fx;
  const double half_y = 0.5 * c.height / c.fy;
  const double h = 1e-6;
  for (int i = 0; i < 500; ++i) {
    const Eigen::Vector2d drawn = cellalign::test::draw2(dist, rng);
    const Eigen::Vector2d x(half_x * drawn.x(), half_y * drawn.y());
    const Eigen::Matrix2d analytic = pixel_from_normalized_jacobian(c, x);
    Eigen::Matrix2d numeric;
    for (int k = 0; k < 2; ++k) {
      const Eigen::Vector2d dx = h * Eigen::Vector2d::Unit(k);
      numeric.col(k) = (pixel_from_normalized(c, x + dx) - pixel_from_normalized(c, x - dx)) / (2.0 * h);
    }
    // Truncation error ~h^2 f''' and rounding ~eps |u| / h are both below 1e-6 of |J| here.
    EXPECT_LT((analytic - numeric).cwiseAbs().maxCoeff(), 1e-6 * analytic.cwiseAbs().maxCoeff())
        << "at " << x.transpose() << "\nanalytic\n" << analytic << "\nnumeric\n" << numeric;
  }
}

TEST(CameraModel, SkewIsAppliedAndInverted) {
  CameraModel c = paper_camera();
  c.skew = 12.0;
  const Eigen::Vector2d n(0.05, -0.04);
  const Eigen::Vector2d d = distort_normalized(c, n);
  const Eigen::Vector2d pixel = pixel_from_normalized(c, n);
  EXPECT_NEAR(pixel.x(), c.fx * d.x() + 12.0 * d.y() + c.cx, 1e-9);
  EXPECT_NEAR(pixel.y(), c.fy * d.y() + c.cy, 1e-9);
  const UndistortReport r = undistort_pixel(c, pixel);
  EXPECT_TRUE(r.converged);
  EXPECT_LT((r.normalized - n).norm(), 1e-13);
}

TEST(CameraModel, DistortionMatchesFormula) {
  const CameraModel c = wide_camera();
  const double x = 0.3;
  const double y = -0.2;
  const double r2 = x * x + y * y;
  const double radial = 1 + c.k1 * r2 + c.k2 * r2 * r2 + c.k3 * r2 * r2 * r2;
  const Eigen::Vector2d d = distort_normalized(c, Eigen::Vector2d(x, y));
  EXPECT_NEAR(d.x(), x * radial + 2 * c.p1 * x * y + c.p2 * (r2 + 2 * x * x), 1e-15);
  EXPECT_NEAR(d.y(), y * radial + c.p1 * (r2 + 2 * y * y) + 2 * c.p2 * x * y, 1e-15);
}

TEST(CameraModel, CameraMatrix) {
  CameraModel c = paper_camera();
  c.skew = 0.25;
  Eigen::Matrix3d expected;
  expected << c.fx, 0.25, c.cx, 0, c.fy, c.cy, 0, 0, 1;
  EXPECT_EQ(camera_matrix(c), expected);
}

TEST(CameraModel, ProjectRejectsPointsBehindOrNonFinite) {
  const CameraModel c = paper_camera();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const double inf = std::numeric_limits<double>::infinity();
  EXPECT_FALSE(project(c, Eigen::Vector3d(0.0, 0.0, 0.0)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(1.0, 2.0, 0.0)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(1.0, 2.0, -0.0)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(1.0, 2.0, -100.0)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(nan, 2.0, 100.0)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(1.0, inf, 100.0)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(1.0, 2.0, nan)).has_value());
  EXPECT_FALSE(project(c, Eigen::Vector3d(1.0, 2.0, inf)).has_value());
  // Finite input whose distortion overflows.
  EXPECT_FALSE(project(c, Eigen::Vector3d(1e300, 1e300, 1e-300)).has_value());

  const auto centre = project(c, Eigen::Vector3d(0.0, 0.0, 220.0));
  ASSERT_TRUE(centre.has_value());
  EXPECT_NEAR(centre->x(), c.cx, 1e-12);
  EXPECT_NEAR(centre->y(), c.cy, 1e-12);
}

TEST(CameraModel, UndistortRefusesAbsurdModel) {
  CameraModel c = paper_camera();
  c.k1 = -50.0;  // folds already at r = 0.082, well inside the image (corner r ~ 0.23)
  const std::vector<Eigen::Vector2d> corners{
      {-0.5, -0.5}, {c.width - 0.5, -0.5}, {-0.5, c.height - 0.5}, {c.width - 0.5, c.height - 0.5}};
  for (const Eigen::Vector2d& corner : corners) {
    const UndistortReport r = undistort_pixel(c, corner);
    EXPECT_FALSE(r.converged) << "corner " << corner.transpose() << " -> " << r.normalized.transpose()
                              << " residual " << r.residual_px << " after " << r.iterations;
  }
  // The principal point itself is still fine.
  EXPECT_TRUE(undistort_pixel(c, Eigen::Vector2d(c.cx, c.cy)).converged);
}

TEST(CameraModel, UndistortRefusesPixelsBeyondTheFold) {
  // The wide-angle lens with f = 1000: its corners cannot be reached by any ray.
  CameraModel c = wide_camera();
  c.fx = 1000.0;
  c.fy = 1000.0;
  const UndistortReport corner = undistort_pixel(c, Eigen::Vector2d(-0.5, -0.5));
  EXPECT_FALSE(corner.converged);
  EXPECT_GT(corner.residual_px, 1.0);
  // The middle of the image still works.
  EXPECT_TRUE(undistort_pixel(c, Eigen::Vector2d(800.0, 400.0)).converged);
}

TEST(CameraModel, UndistortRefusesMirroredSolution) {
  // With k1 = -50 the point mirrored through the centre at r ~ 0.19 maps onto the corner
  // (r (1 - 50 r^2) = -0.23): a root of the equations, but not a ray that images there.
  CameraModel c = paper_camera();
  c.k1 = -50.0;
  c.k2 = 0.0;
  c.p1 = 0.0;
  c.p2 = 0.0;
  const Eigen::Vector2d corner(-0.5, -0.5);
  const Eigen::Vector2d direction = Eigen::Vector2d((corner.x() - c.cx) / c.fx, (corner.y() - c.cy) / c.fy);
  // Solve t (1 - 50 t^2) = -|direction| for the mirrored root by bisection, then check that it
  // really projects onto the corner.
  const double rd = direction.norm();
  double lo = 0.15;
  double hi = 0.3;
  for (int i = 0; i < 200; ++i) {
    const double mid = 0.5 * (lo + hi);
    // r (1 - 50 r^2) decreases on [0.15, 0.3].
    if (mid * (1 - 50 * mid * mid) > -rd) {
      lo = mid;
    } else {
      hi = mid;
    }
  }
  const Eigen::Vector2d mirrored = -direction / rd * lo;
  ASSERT_LT((pixel_from_normalized(c, mirrored) - corner).norm(), 1e-6);
  const UndistortReport r = undistort_pixel(c, corner);
  EXPECT_FALSE(r.converged);
}

TEST(CameraModel, UndistortRespectsIterationBudgetAndBadInput) {
  const CameraModel c = paper_camera();
  UndistortOptions no_iterations;
  no_iterations.max_iterations = 0;
  const UndistortReport r0 = undistort_pixel(c, Eigen::Vector2d(10.0, 10.0), no_iterations);
  EXPECT_FALSE(r0.converged);
  EXPECT_EQ(r0.iterations, 0);
  EXPECT_GT(r0.residual_px, 1.0);

  const UndistortReport r = undistort_pixel(c, Eigen::Vector2d(10.0, 10.0));
  EXPECT_TRUE(r.converged);
  EXPECT_GT(r.iterations, 0);
  EXPECT_LE(r.residual_px, 1e-9);

  const double nan = std::numeric_limits<double>::quiet_NaN();
  EXPECT_FALSE(undistort_pixel(c, Eigen::Vector2d(nan, 10.0)).converged);
  CameraModel broken = c;
  broken.fx = 0.0;
  EXPECT_FALSE(undistort_pixel(broken, Eigen::Vector2d(10.0, 10.0)).converged);
}

TEST(CameraModel, ProblemReportsBadParameters) {
  EXPECT_EQ(camera_model_problem(paper_camera()), "");
  EXPECT_EQ(camera_model_problem(wide_camera()), "");

  CameraModel c = paper_camera();
  c.fx = -3.0;
  EXPECT_EQ(camera_model_problem(c), "fx: expected a positive finite number, got -3");
  c.fx = 0.0;
  EXPECT_EQ(camera_model_problem(c), "fx: expected a positive finite number, got 0");

  c = paper_camera();
  c.fy = std::numeric_limits<double>::infinity();
  EXPECT_EQ(camera_model_problem(c), "fy: expected a positive finite number, got inf");

  c = paper_camera();
  c.cx = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(camera_model_problem(c), "cx: expected a finite number, got nan");

  c = paper_camera();
  c.k2 = -std::numeric_limits<double>::infinity();
  EXPECT_EQ(camera_model_problem(c), "k2: expected a finite number, got -inf");

  c = paper_camera();
  c.width = 0;
  EXPECT_EQ(camera_model_problem(c), "width: expected a positive integer, got 0");

  c = paper_camera();
  c.height = -2;
  EXPECT_EQ(camera_model_problem(c), "height: expected a positive integer, got -2");
}

}  // namespace
}  // namespace cellalign
