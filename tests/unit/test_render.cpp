#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace cellalign {
namespace {

// Grey of a pixel on the 8-bit scale, for either output depth.
double grey(const RenderedFrame& f, int u, int v) {
  const std::size_t i = (static_cast<std::size_t>(v) * static_cast<std::size_t>(f.image.width) + static_cast<std::size_t>(u)) *
                        static_cast<std::size_t>(f.image.bytes_per_pixel);
  if (f.image.bytes_per_pixel == 1) return f.image.pixels[i];
  return (f.image.pixels[i] + 256.0 * f.image.pixels[i + 1]) / 257.0;
}

// No texture, noise, blur or uneven light: every pixel away from an edge has an exact grey.
void make_clean(RenderScene& s) {
  s.texture = false;
  s.noise_grey = 0.0;
  s.blur_sigma_px = 0.0;
  s.light_gradient = 0.0;
}

// A small distortion-free camera with the paper's focal lengths (fast, and analytic areas).
CameraModel pinhole_camera() {
  CameraModel c;
  c.width = 640;
  c.height = 480;
  c.fx = 7060.384;
  c.fy = 7058.370;
  c.cx = 320.3;
  c.cy = 240.7;
  return c;
}

// The paper's intrinsics and distortion on a 640 x 480 crop around the principal point.
CameraModel paper_crop_camera() {
  CameraModel c = paper_scene_camera();
  c.width = 640;
  c.height = 480;
  c.cx = 320.3;
  c.cy = 240.7;
  return c;
}

RenderScene fronto_parallel_scene(const CameraModel& camera, std::vector<double> radii) {
  RenderScene s;
  s.camera = camera;
  s.camera_from_target = target_pose_at_pixel(camera, 220.0, 0.0, 0.0, Eigen::Vector2d(camera.cx, camera.cy));
  s.target.kind = TargetModel::Kind::ring;
  s.target.edge_radii_mm = std::move(radii);
  s.target.polarity = TargetModel::Polarity::dark_on_light;
  make_clean(s);
  return s;
}

// The plate point seen at the centre of pixel (u, v), target frame.
Eigen::Vector2d plate_point(const RenderScene& s, int u, int v) {
  const UndistortReport r = undistort_pixel(s.camera, Eigen::Vector2d(u, v));
  const Transform target_from_camera = s.camera_from_target.inverse();
  const Eigen::Vector3d c = target_from_camera.translation();
  const Eigen::Vector3d d = target_from_camera.linear() * Eigen::Vector3d(r.normalized.x(), r.normalized.y(), 1.0);
  return (c + (-c.z() / d.z()) * d).head<2>();
}

TEST(Render, SameSeedSameBytesOtherSeedOtherBytes) {
  const RenderScene s = paper_ring_scene(220.0, 15.0, 40.0, Eigen::Vector2d(1100.0, 900.0), 7);
  const RenderedFrame a = render_frame(s);
  const RenderedFrame b = render_frame(s);
  EXPECT_EQ(a.image.pixels, b.image.pixels);
  RenderScene other = s;
  other.seed = 8;
  EXPECT_NE(render_frame(other).image.pixels, a.image.pixels);
}

TEST(Render, TrueCentreIsTheProjectionOfTheCircleCentre) {
  const Eigen::Vector2d wanted(1500.25, 700.75);
  const RenderScene s = paper_ring_scene(218.0, 25.0, 130.0, wanted, 3);
  const RenderedFrame f = render_frame(s);
  const std::optional<Eigen::Vector2d> projected = project(s.camera, s.camera_from_target * Eigen::Vector3d::Zero());
  ASSERT_TRUE(projected.has_value());
  EXPECT_LT((f.true_centre_px - *projected).norm(), 1e-12);
  EXPECT_LT((f.true_centre_px - wanted).norm(), 1e-6);
  EXPECT_TRUE(f.centre_in_view);
  EXPECT_EQ(f.image.width, 2448);
  EXPECT_EQ(f.image.height, 2050);
  EXPECT_EQ(f.image.pixels.size(), 2448U * 2050U);

  RenderScene outside = s;
  outside.camera_from_target = target_pose_at_pixel(s.camera, 220.0, 0.0, 0.0, Eigen::Vector2d(-40.0, 300.0));
  const RenderedFrame g = render_frame(outside);
  EXPECT_FALSE(g.centre_in_view);
  EXPECT_NEAR(g.true_centre_px.x(), -40.0, 1e-6);
}

TEST(Render, PaperScenesPlaceAndTiltThePlate) {
  const RenderScene s = paper_hole_scene(222.0, 20.0, 60.0, Eigen::Vector2d(800.0, 1300.0), 1);
  EXPECT_NEAR(s.camera_from_target.translation().norm(), 222.0, 1e-9);
  const Eigen::Vector3d n = plane_normal_in_camera(s);
  EXPECT_NEAR(n.norm(), 1.0, 1e-12);
  EXPECT_NEAR(rad_to_deg(std::acos(-n.z())), 20.0, 1e-9);
  EXPECT_EQ(s.target.kind, TargetModel::Kind::hole);
  ASSERT_EQ(s.target.edge_radii_mm.size(), 1U);
  EXPECT_DOUBLE_EQ(s.target.edge_radii_mm[0], 2.5);
  // The azimuth side recedes: a plate point towards it is farther from the camera.
  const Eigen::Vector2d centre = *project(s.camera, s.camera_from_target.translation());
  const Eigen::Vector2d dir(std::cos(deg_to_rad(60.0)), std::sin(deg_to_rad(60.0)));
  const Eigen::Vector2d far_pixel = centre + 200.0 * dir;
  const Eigen::Vector2d near_pixel = centre - 200.0 * dir;
  const auto depth_at = [&](const Eigen::Vector2d& px) {
    const Eigen::Vector2d xy = undistort_pixel(s.camera, px).normalized;
    const Eigen::Vector3d ray(xy.x(), xy.y(), 1.0);
    // Depth along the ray where it meets the plane n . (P - P0) = 0.
    return n.dot(s.camera_from_target.translation()) / n.dot(ray);
  };
  EXPECT_GT(depth_at(far_pixel), depth_at(near_pixel));
}

TEST(Render, FrontoParallelRingHasExactLevels) {
  for (const auto polarity : {TargetModel::Polarity::dark_on_light, TargetModel::Polarity::light_on_dark}) {
    RenderScene s = fronto_parallel_scene(pinhole_camera(), {3.0, 2.0, 1.0});
    s.target.polarity = polarity;
    const bool dark_first = polarity == TargetModel::Polarity::dark_on_light;
    const double outer = dark_first ? s.target_dark_grey : s.target_light_grey;
    const double inner = dark_first ? s.target_light_grey : s.target_dark_grey;
    const RenderedFrame f = render_frame(s);
    // Bands 0.1 mm (~3 px) clear of every edge.
    struct Band { double lo, hi, expected, sum = 0; int count = 0; };
    std::vector<Band> bands{{0.0, 0.9, outer}, {1.1, 1.9, inner}, {2.1, 2.9, outer}, {3.1, 1e9, s.background_grey}};
    for (int v = 0; v < f.image.height; ++v) {
      for (int u = 0; u < f.image.width; ++u) {
        const double rho = plate_point(s, u, v).norm();
        for (Band& b : bands) {
          if (rho > b.lo && rho < b.hi) {
            b.sum += grey(f, u, v);
            ++b.count;
          }
        }
      }
    }
    for (const Band& b : bands) {
      ASSERT_GT(b.count, 100);
      EXPECT_NEAR(b.sum / b.count, b.expected, 1e-9) << "band " << b.lo << ".." << b.hi;
    }
  }
}

// Dark area in pixels from the anti-aliased fractions; the analytic area is pi r^2 over the
// pixel footprint (Z/fx)(Z/fy) of a fronto-parallel plate at depth Z.
double dark_area_px(const RenderScene& s, const RenderedFrame& f) {
  double area = 0.0;
  for (int v = 0; v < f.image.height; ++v) {
    for (int u = 0; u < f.image.width; ++u) {
      area += (s.background_grey - grey(f, u, v)) / (s.background_grey - s.target_dark_grey);
    }
  }
  return area;
}

TEST(Render, DarkDiscAreaMatchesTheAnalyticArea) {
  for (const CameraModel& camera : {pinhole_camera(), paper_crop_camera()}) {
    RenderScene s = fronto_parallel_scene(camera, {3.0});
    s.bytes_per_pixel = 2;
    const RenderedFrame f = render_frame(s);
    const double expected = kPi * 9.0 * camera.fx * camera.fy / (220.0 * 220.0);
    EXPECT_NEAR(dark_area_px(s, f) / expected, 1.0, 0.005);
  }
  // The rings too: dark annulus 2..3 plus dark disc below 1 against light between, on the plate.
  RenderScene s = fronto_parallel_scene(pinhole_camera(), {3.0, 2.0, 1.0});
  s.bytes_per_pixel = 2;
  s.target_light_grey = s.background_grey;  // so the dark fraction is read off one contrast
  const RenderedFrame f = render_frame(s);
  const double expected = kPi * (9.0 - 4.0 + 1.0) * s.camera.fx * s.camera.fy / (220.0 * 220.0);
  EXPECT_NEAR(dark_area_px(s, f) / expected, 1.0, 0.005);
}

TEST(Render, SixteenBitIsTheEightBitScaleTimes257) {
  RenderScene s = paper_ring_scene(220.0, 10.0, 200.0, Eigen::Vector2d(320.0, 240.0), 5);
  s.camera = paper_crop_camera();
  s.camera_from_target = target_pose_at_pixel(s.camera, 220.0, 10.0, 200.0, Eigen::Vector2d(320.0, 240.0));
  const RenderedFrame f8 = render_frame(s);
  s.bytes_per_pixel = 2;
  const RenderedFrame f16 = render_frame(s);
  ASSERT_EQ(f16.image.bytes_per_pixel, 2);
  ASSERT_EQ(f16.image.pixels.size(), 2 * f8.image.pixels.size());
  double worst = 0.0;
  double brightest = 0.0;
  for (int v = 0; v < f8.image.height; ++v) {
    for (int u = 0; u < f8.image.width; ++u) {
      worst = std::max(worst, std::abs(grey(f16, u, v) - grey(f8, u, v)));
      brightest = std::max(brightest, grey(f16, u, v) * 257.0);
    }
  }
  // Both quantize the same float image: 8 bit to the nearest level, 16 bit 257 times finer.
  EXPECT_LE(worst, 0.5 + 1.0 / 257.0);
  EXPECT_GT(brightest, 255.0);

  // Out-of-range radiance clamps at both ends, at either depth.
  make_clean(s);
  s.background_grey = 400.0;
  s.target_dark_grey = -50.0;
  for (const int bytes : {1, 2}) {
    s.bytes_per_pixel = bytes;
    const RenderedFrame c = render_frame(s);
    EXPECT_DOUBLE_EQ(grey(c, 0, 0), 255.0);
    const int u = static_cast<int>(std::lround(c.true_centre_px.x()));
    const int v = static_cast<int>(std::lround(c.true_centre_px.y()));
    EXPECT_DOUBLE_EQ(grey(c, u, v), 0.0);
  }
}

// Intensity centroid of the dark disc on a clean plate (weights: dark fraction).
Eigen::Vector2d dark_centroid(const RenderScene& s, const RenderedFrame& f) {
  Eigen::Vector2d sum = Eigen::Vector2d::Zero();
  double total = 0.0;
  for (int v = 0; v < f.image.height; ++v) {
    for (int u = 0; u < f.image.width; ++u) {
      const double w = (s.background_grey - grey(f, u, v)) / (s.background_grey - s.target_dark_grey);
      sum += w * Eigen::Vector2d(u, v);
      total += w;
    }
  }
  return sum / total;
}

TEST(Render, TiltedDiscCentroidShiftsTowardsTheNearSide) {
  // On the optical axis of a pinhole camera, tilted 30 degrees receding towards +u: the image is
  // an ellipse whose centre lies f r^2 sin(t) cos(t) / (Z^2 - r^2 sin^2(t)) towards -u.
  RenderScene s = fronto_parallel_scene(pinhole_camera(), {3.0});
  s.camera_from_target = target_pose_at_pixel(s.camera, 220.0, 30.0, 0.0, Eigen::Vector2d(s.camera.cx, s.camera.cy));
  s.bytes_per_pixel = 2;
  s.supersample = 8;
  const RenderedFrame f = render_frame(s);
  const Eigen::Vector2d shift = dark_centroid(s, f) - f.true_centre_px;
  const double t = deg_to_rad(30.0);
  const double expected = -s.camera.fx * 9.0 * std::sin(t) * std::cos(t) / (220.0 * 220.0 - 9.0 * std::sin(t) * std::sin(t));
  EXPECT_NEAR(shift.x(), expected, 0.01);
  EXPECT_NEAR(shift.y(), 0.0, 0.01);

  // The paper camera off-centre, blurred, another azimuth: shift towards the near side, 0.05..1.5 px.
  RenderScene p = paper_ring_scene(220.0, 30.0, 120.0, Eigen::Vector2d(900.0, 1250.0), 2);
  p.target.edge_radii_mm = {3.0};
  make_clean(p);
  p.blur_sigma_px = 1.0;
  p.bytes_per_pixel = 2;
  const RenderedFrame g = render_frame(p);
  const Eigen::Vector2d shift_p = dark_centroid(p, g) - g.true_centre_px;
  // The near side in the image: where a small step on the plate against the depth gradient goes.
  const Eigen::Matrix3d r = p.camera_from_target.linear();
  const Eigen::Vector3d towards_camera = -Eigen::Vector3d(r(2, 0), r(2, 1), 0.0).normalized();
  const Eigen::Vector2d near_dir =
      (*project(p.camera, p.camera_from_target * (0.01 * towards_camera)) - g.true_centre_px).normalized();
  EXPECT_GT(shift_p.norm(), 0.05);
  EXPECT_LT(shift_p.norm(), 1.5);
  EXPECT_GT(shift_p.normalized().dot(near_dir), 0.9) << "shift " << shift_p.transpose();
}

TEST(Render, TiltedHoleShowsTheBoreWallOnTheFarSide) {
  const double azimuth = 45.0;
  const auto wall_pixels = [&](double tilt, Eigen::Vector2d& wall_centroid) {
    RenderScene s = paper_hole_scene(220.0, tilt, azimuth, Eigen::Vector2d(1203.062, 1071.345), 4);
    make_clean(s);
    const RenderedFrame f = render_frame(s);
    const double wall = 0.5 * (s.background_grey + s.target_dark_grey);
    int count = 0;
    int dark = 0;
    Eigen::Vector2d sum = Eigen::Vector2d::Zero();
    const int u0 = static_cast<int>(f.true_centre_px.x());
    const int v0 = static_cast<int>(f.true_centre_px.y());
    for (int v = v0 - 120; v <= v0 + 120; ++v) {
      for (int u = u0 - 120; u <= u0 + 120; ++u) {
        // Only pixels well inside the opening (0.1 mm, ~3 px), so rim anti-aliasing never counts.
        if (plate_point(s, u, v).norm() > 2.4) continue;
        const double g = grey(f, u, v);
        if (std::abs(g - wall) < 1.0) {
          ++count;
          sum += Eigen::Vector2d(u, v);
        }
        if (g == s.target_dark_grey) ++dark;
      }
    }
    EXPECT_GT(dark, 1000);
    wall_centroid = count > 0 ? Eigen::Vector2d(sum / count - f.true_centre_px) : Eigen::Vector2d::Zero();
    return count;
  };
  Eigen::Vector2d centroid;
  EXPECT_EQ(wall_pixels(0.0, centroid), 0);
  const int tilted = wall_pixels(30.0, centroid);
  EXPECT_GT(tilted, 2000);
  const Eigen::Vector2d far_dir(std::cos(deg_to_rad(azimuth)), std::sin(deg_to_rad(azimuth)));
  EXPECT_GT(centroid.normalized().dot(far_dir), 0.9) << "wall centroid offset " << centroid.transpose();
}

// Brute force: every pixel of a window supersampled with rays from undistort_pixel, the hole's
// bore found by intersecting the ray with the cylinder (the renderer maps the bottom instead).
// Layering as documented: target over distractor circles over scratches over the plate.
double reference_grey(const RenderScene& s, const Eigen::Vector2d& pixel) {
  const Transform target_from_camera = s.camera_from_target.inverse();
  const Eigen::Vector3d c = target_from_camera.translation();
  const Eigen::Vector2d xy = undistort_pixel(s.camera, pixel).normalized;
  const Eigen::Vector3d d = target_from_camera.linear() * Eigen::Vector3d(xy.x(), xy.y(), 1.0);
  const Eigen::Vector2d p = (c + (-c.z() / d.z()) * d).head<2>();
  const std::vector<double>& radii = s.target.edge_radii_mm;
  if (s.target.kind == TargetModel::Kind::hole) {
    const double r = radii[0];
    if (p.norm() < r) {
      // Far root of |c.xy + t d.xy| = r: where the ray leaves the bore.
      const double a = d.head<2>().squaredNorm();
      const double b = 2.0 * c.head<2>().dot(d.head<2>());
      const double cc = c.head<2>().squaredNorm() - r * r;
      const double t = (-b + std::sqrt(b * b - 4.0 * a * cc)) / (2.0 * a);
      const double z_exit = c.z() + t * d.z();
      return z_exit > -s.target.plate_thickness_mm ? 0.5 * (s.background_grey + s.target_dark_grey) : s.target_dark_grey;
    }
  } else {
    int inside = 0;
    for (const double r : radii) inside += p.norm() < r ? 1 : 0;
    if (inside > 0) return inside % 2 == 1 ? s.target_dark_grey : s.target_light_grey;
  }
  for (auto it = s.distractor_circles.rbegin(); it != s.distractor_circles.rend(); ++it) {
    if ((p - Eigen::Vector2d(it->x, it->y)).norm() < it->radius) return it->grey;
  }
  for (auto it = s.scratches.rbegin(); it != s.scratches.rend(); ++it) {
    const Eigen::Vector2d a(it->x0, it->y0);
    const Eigen::Vector2d b(it->x1, it->y1);
    const double t = std::clamp((p - a).dot(b - a) / (b - a).squaredNorm(), 0.0, 1.0);
    if ((p - (a + t * (b - a))).norm() < 0.5 * it->width) return it->grey;
  }
  return s.background_grey;
}

TEST(Render, AdaptiveSupersamplingMatchesBruteForce) {
  RenderScene ring = paper_ring_scene(220.0, 25.0, 200.0, Eigen::Vector2d(330.0, 250.0), 9);
  ring.camera = paper_crop_camera();
  ring.camera_from_target = target_pose_at_pixel(ring.camera, 220.0, 25.0, 200.0, Eigen::Vector2d(330.0, 250.0));
  ring.distractor_circles.push_back({3.2, 0.5, 0.6, 60.0});
  ring.scratches.push_back({-4.0, -3.6, 4.0, 2.5, 0.04, 110.0});  // ~1.3 px wide, under the target
  RenderScene hole = paper_hole_scene(220.0, 30.0, 70.0, Eigen::Vector2d(300.0, 230.0), 9);
  hole.camera = ring.camera;
  hole.camera_from_target = target_pose_at_pixel(hole.camera, 220.0, 30.0, 70.0, Eigen::Vector2d(300.0, 230.0));
  for (RenderScene s : {ring, hole}) {
    make_clean(s);
    s.bytes_per_pixel = 2;
    const RenderedFrame f = render_frame(s);
    const int n = s.supersample;
    double worst = 0.0;
    int edge_pixels = 0;
    const int u0 = static_cast<int>(f.true_centre_px.x());
    const int v0 = static_cast<int>(f.true_centre_px.y());
    for (int v = v0 - 125; v <= v0 + 125; ++v) {
      for (int u = u0 - 125; u <= u0 + 125; ++u) {
        double sum = 0.0;
        for (int j = 0; j < n; ++j) {
          for (int i = 0; i < n; ++i) {
            sum += reference_grey(s, Eigen::Vector2d(u + (i + 0.5) / n - 0.5, v + (j + 0.5) / n - 0.5));
          }
        }
        const double expected = sum / (n * n);
        const double got = grey(f, u, v);
        edge_pixels += std::abs(expected - reference_grey(s, Eigen::Vector2d(u, v))) > 1e-9 ? 1 : 0;
        worst = std::max(worst, std::abs(got - expected));
      }
    }
    EXPECT_GT(edge_pixels, 500);
    // 16-bit rounding only; one sample classified differently would cost several grey levels.
    EXPECT_LT(worst, 0.01) << (s.target.kind == TargetModel::Kind::hole ? "hole" : "ring");
  }
}

TEST(Render, DistractorsAndScratchesWithoutTheTarget) {
  RenderScene s = fronto_parallel_scene(paper_crop_camera(), {3.0, 2.0, 1.0});
  s.draw_target = false;
  s.distractor_circles.push_back({4.0, 0.0, 0.8, 40.0});
  s.scratches.push_back({-6.0, -5.0, 6.0, -5.0, 0.3, 90.0});
  const RenderedFrame f = render_frame(s);
  const auto at = [&](double x, double y) {
    const Eigen::Vector2d px = *project(s.camera, s.camera_from_target * Eigen::Vector3d(x, y, 0.0));
    return grey(f, static_cast<int>(std::lround(px.x())), static_cast<int>(std::lround(px.y())));
  };
  EXPECT_DOUBLE_EQ(at(0.0, 0.0), s.background_grey);
  EXPECT_DOUBLE_EQ(at(4.0, 0.0), 40.0);
  EXPECT_DOUBLE_EQ(at(0.0, -5.0), 90.0);
  EXPECT_DOUBLE_EQ(at(0.0, -4.0), s.background_grey);
}

TEST(Render, TextureIsFaintAndLightDimsOnly) {
  RenderScene s = fronto_parallel_scene(paper_crop_camera(), {3.0, 2.0, 1.0});
  s.draw_target = false;
  s.texture = true;
  s.bytes_per_pixel = 2;
  const RenderedFrame textured = render_frame(s);
  double sum = 0.0;
  double sum2 = 0.0;
  const int n = textured.image.width * textured.image.height;
  for (int v = 0; v < textured.image.height; ++v) {
    for (int u = 0; u < textured.image.width; ++u) {
      const double g = grey(textured, u, v) - s.background_grey;
      sum += g;
      sum2 += g * g;
    }
  }
  const double mean = sum / n;
  const double sd = std::sqrt(sum2 / n - mean * mean);
  EXPECT_NEAR(mean, 0.0, 1.5);
  EXPECT_GT(sd, 1.0);
  EXPECT_LT(sd, 8.0);

  s.texture = false;
  s.light_gradient = 0.3;
  const RenderedFrame lit = render_frame(s);
  double lo = 1e9;
  double hi = 0.0;
  for (int v = 0; v < lit.image.height; ++v) {
    for (int u = 0; u < lit.image.width; ++u) {
      lo = std::min(lo, grey(lit, u, v));
      hi = std::max(hi, grey(lit, u, v));
    }
  }
  EXPECT_LE(hi, s.background_grey + 1e-9);
  EXPECT_GT(hi, s.background_grey * 0.97);
  EXPECT_LT(lo, hi);
  EXPECT_GT(lo, s.background_grey * 0.7 - 1e-9);
}

TEST(Render, NoSupersamplingAndBlurStillRender) {
  RenderScene s = fronto_parallel_scene(pinhole_camera(), {3.0, 2.0, 1.0});
  s.supersample = 1;
  s.blur_sigma_px = 2.0;
  s.noise_grey = 3.0;
  const RenderedFrame f = render_frame(s);
  const int u = static_cast<int>(std::lround(f.true_centre_px.x()));
  const int v = static_cast<int>(std::lround(f.true_centre_px.y()));
  EXPECT_LT(grey(f, u, v), 50.0);
  EXPECT_GT(grey(f, 5, 5), 150.0);
}

TEST(Render, BadScenesThrow) {
  const RenderScene good = fronto_parallel_scene(pinhole_camera(), {3.0, 2.0, 1.0});
  EXPECT_NO_THROW(render_frame(good));

  RenderScene s = good;
  s.camera.fx = -3.0;
  try {
    render_frame(s);
    ADD_FAILURE() << "a bad camera rendered";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("fx"), std::string::npos) << e.what();
  }

  s = good;
  s.camera_from_target.translation().z() = -220.0;
  EXPECT_THROW(render_frame(s), std::invalid_argument);

  s = good;  // in front of the camera but seen from behind the plate
  s.camera_from_target = Transform::Identity();
  s.camera_from_target.translation() = Eigen::Vector3d(0.0, 0.0, 220.0);
  EXPECT_THROW(render_frame(s), std::invalid_argument);

  s = good;
  s.target.edge_radii_mm.clear();
  EXPECT_THROW(render_frame(s), std::invalid_argument);
  s.target.edge_radii_mm = {1.0, 2.0};
  EXPECT_THROW(render_frame(s), std::invalid_argument);
  s.target.edge_radii_mm = {3.0, -1.0};
  EXPECT_THROW(render_frame(s), std::invalid_argument);

  s = good;
  s.supersample = 0;
  EXPECT_THROW(render_frame(s), std::invalid_argument);
  s = good;
  s.bytes_per_pixel = 3;
  EXPECT_THROW(render_frame(s), std::invalid_argument);
  s = good;
  s.blur_sigma_px = std::nan("");
  EXPECT_THROW(render_frame(s), std::invalid_argument);

  EXPECT_THROW(paper_ring_scene(-1.0, 0.0, 0.0, Eigen::Vector2d(100.0, 100.0), 1), std::invalid_argument);
  EXPECT_THROW(paper_ring_scene(220.0, 95.0, 0.0, Eigen::Vector2d(100.0, 100.0), 1), std::invalid_argument);
}

}  // namespace
}  // namespace cellalign
