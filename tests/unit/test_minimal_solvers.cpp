// Tests of the minimal and closed-form generalized pose solvers on synthetic generalized cameras
// with a known base_from_workpiece.
#include "cellalign/minimal_solvers.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstddef>
#include <iostream>
#include <limits>
#include <random>
#include <vector>

namespace {

using cellalign::Ray;
using cellalign::Transform;
using Eigen::Vector3d;

double uniform(std::mt19937_64& rng, double lo, double hi) {
  return std::uniform_real_distribution<double>(lo, hi)(rng);
}

Vector3d uniform_vector(std::mt19937_64& rng, const Vector3d& half_extent) {
  return {uniform(rng, -half_extent.x(), half_extent.x()), uniform(rng, -half_extent.y(), half_extent.y()),
          uniform(rng, -half_extent.z(), half_extent.z())};
}

Eigen::Matrix3d random_rotation(std::mt19937_64& rng) {
  std::normal_distribution<double> normal(0.0, 1.0);
  // z first: ordered_draws.hpp says why.
  const double qz = normal(rng);
  const double qy = normal(rng);
  const double qx = normal(rng);
  const double qw = normal(rng);
  Eigen::Quaterniond q(qw, qx, qy, qz);
  q.normalize();
  return q.toRotationMatrix();
}

// A unit vector within max_angle of `axis`, uniformly spread in azimuth.
Vector3d tilted(std::mt19937_64& rng, const Vector3d& axis, double max_angle_rad) {
  const Vector3d a = axis.normalized();
  const Vector3d perpendicular = a.unitOrthogonal();
  const double azimuth = uniform(rng, -cellalign::kPi, cellalign::kPi);
  const double tilt = uniform(rng, 0.0, max_angle_rad);
  const Vector3d swing = Eigen::AngleAxisd(azimuth, a) * perpendicular;
  return Eigen::AngleAxisd(tilt, swing) * a;
}

double distance_to_ray(const Ray& ray, const Vector3d& x) {
  const Vector3d d = ray.direction.normalized();
  const Vector3d v = x - ray.origin;
  return (v - v.dot(d) * d).norm();
}

double twice_area_ratio(const std::array<Vector3d, 3>& p) {
  const double longest = std::max({(p[1] - p[0]).norm(), (p[2] - p[0]).norm(), (p[2] - p[1]).norm()});
  return (p[1] - p[0]).cross(p[2] - p[0]).norm() / (longest * longest);
}

struct Gp3pCase {
  std::array<Ray, 3> rays;
  std::array<Vector3d, 3> points;  // workpiece frame
  Transform truth = Transform::Identity();
  double scale = 1.0;  // magnitude of the coordinates, for relative tolerances
};

void finish_case(Gp3pCase& c, const std::array<Vector3d, 3>& base_points) {
  c.scale = c.truth.translation().norm();
  for (int k = 0; k < 3; ++k) {
    c.scale = std::max({c.scale, c.points[k].norm(), base_points[k].norm(), c.rays[k].origin.norm()});
  }
}

// Like the real cell: locating points spread over ~1 m of workpiece, the camera looking down at
// each from ~220 mm (its axis within 30 degrees of the workpiece normal), so the three centres are
// as far apart as the points (>= 0.3 m) and the rays nearly parallel.
Gp3pCase cell_case(std::mt19937_64& rng) {
  Gp3pCase c;
  const Eigen::Matrix3d tilt = Eigen::AngleAxisd(uniform(rng, -0.2, 0.2), Vector3d::UnitX()).toRotationMatrix() *
                               Eigen::AngleAxisd(uniform(rng, -0.2, 0.2), Vector3d::UnitY()).toRotationMatrix();
  const Eigen::Matrix3d yaw = Eigen::AngleAxisd(uniform(rng, -cellalign::kPi, cellalign::kPi), Vector3d::UnitZ()).toRotationMatrix();
  c.truth = cellalign::make_transform(yaw * tilt, Vector3d(uniform(rng, 1200, 2000), uniform(rng, -600, 600),
                                                           uniform(rng, 0, 800)));
  for (;;) {
    for (auto& p : c.points) p = uniform_vector(rng, Vector3d(500, 400, 100));
    const double shortest = std::min({(c.points[1] - c.points[0]).norm(), (c.points[2] - c.points[0]).norm(),
                                      (c.points[2] - c.points[1]).norm()});
    if (shortest > 300.0 && twice_area_ratio(c.points) > 0.1) break;
  }
  std::array<Vector3d, 3> x;
  for (int k = 0; k < 3; ++k) {
    x[k] = c.truth * c.points[k];
    const Vector3d view = c.truth.linear() * tilted(rng, -Vector3d::UnitZ(), cellalign::deg_to_rad(30.0));
    c.rays[k].origin = x[k] - uniform(rng, 200.0, 240.0) * view;
    c.rays[k].direction = view;
  }
  finish_case(c, x);
  return c;
}

// Anything goes: random pose, points in a 1 m cube, centres anywhere in a 3 m cube. Only
// triangles thinner than 1% (area over longest side squared) and depths below 50 mm are redrawn.
Gp3pCase generic_case(std::mt19937_64& rng) {
  Gp3pCase c;
  c.truth = cellalign::make_transform(random_rotation(rng), uniform_vector(rng, Vector3d(1000, 1000, 1000)));
  do {
    for (auto& p : c.points) p = uniform_vector(rng, Vector3d(500, 500, 500));
  } while (twice_area_ratio(c.points) < 0.01);
  std::array<Vector3d, 3> x;
  for (int k = 0; k < 3; ++k) {
    x[k] = c.truth * c.points[k];
    do {
      c.rays[k].origin = uniform_vector(rng, Vector3d(1500, 1500, 1500));
    } while ((x[k] - c.rays[k].origin).norm() < 50.0);
    // Direction deliberately not normalized: the solver must not rely on it.
    c.rays[k].direction = (x[k] - c.rays[k].origin) * uniform(rng, 0.5, 2.0) / 1000.0;
  }
  finish_case(c, x);
  return c;
}

struct TrialStatistics {
  int trials = 0;
  int truth_missing = 0;
  int invalid_solutions = 0;
  int total_solutions = 0;
  double worst_rotation = 0.0;     // of the best solution, over trials where it was found
  double worst_translation = 0.0;  // relative to the scale
};

void run_trial(const Gp3pCase& c, TrialStatistics& stats) {
  std::array<Transform, 8> solutions;
  const int n = cellalign::solve_generalized_p3p(c.rays, c.points, solutions);
  ++stats.trials;
  stats.total_solutions += n;
  double best_rotation = std::numeric_limits<double>::infinity();
  double best_translation = std::numeric_limits<double>::infinity();
  for (int i = 0; i < n; ++i) {
    const Transform& t = solutions[i];
    bool valid = t.matrix().allFinite() && cellalign::is_rigid(t.matrix(), 1e-9);
    for (int k = 0; k < 3 && valid; ++k) {
      const Vector3d x = t * c.points[k];
      valid = distance_to_ray(c.rays[k], x) < 1e-6 && (x - c.rays[k].origin).dot(c.rays[k].direction) > 0.0;
    }
    if (!valid) {
      ++stats.invalid_solutions;
      std::cout << "  invalid solution in trial " << stats.trials - 1 << ":";
      for (int k = 0; k < 3; ++k) std::cout << " " << distance_to_ray(c.rays[k], t * c.points[k]);
      std::cout << "\n";
    }
    const double rotation = cellalign::rotation_angle_between(t.linear(), c.truth.linear());
    const double translation = (t.translation() - c.truth.translation()).norm() / c.scale;
    if (rotation + translation < best_rotation + best_translation) {
      best_rotation = rotation;
      best_translation = translation;
    }
  }
  if (best_rotation < 1e-9 && best_translation < 1e-9) {
    stats.worst_rotation = std::max(stats.worst_rotation, best_rotation);
    stats.worst_translation = std::max(stats.worst_translation, best_translation);
  } else {
    ++stats.truth_missing;
    std::cout << "  truth missed in trial " << stats.trials - 1 << ": " << n << " solutions, nearest "
              << best_rotation << " rad, " << best_translation << " relative\n";
  }
}

void report(const char* name, const TrialStatistics& s) {
  std::cout << "[ gP3P     ] " << name << ": truth missed in " << s.truth_missing << " of " << s.trials << " ("
            << 100.0 * s.truth_missing / s.trials << " %), " << static_cast<double>(s.total_solutions) / s.trials
            << " solutions per call, " << s.invalid_solutions << " invalid; worst error when found: "
            << s.worst_rotation << " rad, " << s.worst_translation << " relative\n";
}

TEST(GeneralizedP3P, FindsTruthOnCellGeometry) {
  std::mt19937_64 rng(20240611);
  TrialStatistics stats;
  for (int trial = 0; trial < 2000; ++trial) run_trial(cell_case(rng), stats);
  report("cell geometry", stats);
  EXPECT_LE(stats.truth_missing, 10);  // >= 99.5 %
  EXPECT_EQ(stats.invalid_solutions, 0);
}

TEST(GeneralizedP3P, FindsTruthOnGenericConfigurations) {
  std::mt19937_64 rng(77);
  TrialStatistics stats;
  for (int trial = 0; trial < 2000; ++trial) run_trial(generic_case(rng), stats);
  report("generic", stats);
  EXPECT_LE(stats.truth_missing, 10);  // >= 99.5 %
  EXPECT_EQ(stats.invalid_solutions, 0);
}

// A central camera (all rays from one centre) is the classical P3P, a special case.
TEST(GeneralizedP3P, FindsTruthForCentralCamera) {
  std::mt19937_64 rng(5);
  TrialStatistics stats;
  for (int trial = 0; trial < 500; ++trial) {
    Gp3pCase c = generic_case(rng);
    for (int k = 0; k < 3; ++k) {
      c.rays[k].origin = c.rays[0].origin;
      c.rays[k].direction = c.truth * c.points[k] - c.rays[0].origin;
    }
    if ((c.truth * c.points[0] - c.rays[0].origin).norm() < 50.0) continue;
    run_trial(c, stats);
  }
  report("central camera", stats);
  EXPECT_LE(stats.truth_missing, stats.trials / 200);
  EXPECT_EQ(stats.invalid_solutions, 0);
}

// Changing units (mm to m) and moving the whole scene far from the origin changes nothing.
TEST(GeneralizedP3P, IndependentOfUnitsAndOrigin) {
  std::mt19937_64 rng(11);
  for (int trial = 0; trial < 50; ++trial) {
    Gp3pCase c = cell_case(rng);
    const Vector3d offset(2e4, -3e4, 1e4);
    for (auto& ray : c.rays) ray.origin = (ray.origin + offset) * 1e-3;
    for (auto& p : c.points) p *= 1e-3;
    c.truth.translation() = (c.truth.translation() + offset) * 1e-3;
    c.scale = 40.0;
    TrialStatistics stats;
    run_trial(c, stats);
    EXPECT_EQ(stats.truth_missing, 0) << "trial " << trial;
  }
}

void expect_only_valid(const std::array<Ray, 3>& rays, const std::array<Vector3d, 3>& points, const char* what) {
  std::array<Transform, 8> solutions;
  const int n = cellalign::solve_generalized_p3p(rays, points, solutions);
  EXPECT_GE(n, 0) << what;
  EXPECT_LE(n, 8) << what;
  for (int i = 0; i < n; ++i) {
    EXPECT_TRUE(solutions[i].matrix().allFinite()) << what;
    EXPECT_TRUE(cellalign::is_rigid(solutions[i].matrix(), 1e-9)) << what;
    for (int k = 0; k < 3; ++k) EXPECT_LT(distance_to_ray(rays[k], solutions[i] * points[k]), 1e-6) << what;
  }
}

TEST(GeneralizedP3P, DegenerateInputsGiveNoInvalidSolutions) {
  std::mt19937_64 rng(3);
  for (int trial = 0; trial < 20; ++trial) {
    const Gp3pCase c = cell_case(rng);
    {
      auto points = c.points;
      points[1] = points[0];
      expect_only_valid(c.rays, points, "two identical points");
      std::array<Transform, 8> solutions;
      EXPECT_EQ(cellalign::solve_generalized_p3p(c.rays, points, solutions), 0);
    }
    {
      auto points = c.points;
      points[2] = points[0] + 0.37 * (points[1] - points[0]);
      expect_only_valid(c.rays, points, "collinear points");
      std::array<Transform, 8> solutions;
      EXPECT_EQ(cellalign::solve_generalized_p3p(c.rays, points, solutions), 0);
    }
    {
      // Rays 1 and 2 on one line (one camera centre, same direction), the data still consistent
      // when point 2 is placed on it too.
      auto rays = c.rays;
      auto points = c.points;
      rays[1] = rays[0];
      points[1] = c.truth.inverse() * (rays[0].origin + 400.0 * rays[0].direction.normalized());
      expect_only_valid(rays, points, "coincident rays");
    }
    {
      auto rays = c.rays;
      for (auto& ray : rays) ray.direction = c.rays[0].direction;
      expect_only_valid(rays, c.points, "parallel rays");
    }
    {
      auto rays = c.rays;
      rays[2].direction = Vector3d::Zero();
      std::array<Transform, 8> solutions;
      EXPECT_EQ(cellalign::solve_generalized_p3p(rays, c.points, solutions), 0);
      rays = c.rays;
      rays[1].origin.x() = std::numeric_limits<double>::quiet_NaN();
      EXPECT_EQ(cellalign::solve_generalized_p3p(rays, c.points, solutions), 0);
      auto points = c.points;
      points[0].z() = std::numeric_limits<double>::infinity();
      EXPECT_EQ(cellalign::solve_generalized_p3p(c.rays, points, solutions), 0);
    }
  }
}

// ----------------------------------------------------------------------------------------------

TEST(IntersectRays, ExactOnNoiseFreeRays) {
  std::mt19937_64 rng(17);
  for (int trial = 0; trial < 200; ++trial) {
    const Vector3d x = uniform_vector(rng, Vector3d(2000, 2000, 1000));
    std::vector<Ray> rays(2 + trial % 5);
    for (Ray& ray : rays) {
      ray.origin = x + uniform(rng, 150, 300) * tilted(rng, Vector3d::UnitZ(), 0.5);
      ray.direction = (x - ray.origin) * uniform(rng, 0.1, 10.0);
    }
    const auto result = cellalign::intersect_rays(rays);
    ASSERT_TRUE(result.has_value());
    EXPECT_LT((*result - x).norm(), 1e-9 * x.norm()) << "trial " << trial;
  }
}

TEST(IntersectRays, RejectsParallelAndTooFewRays) {
  const Vector3d d(0.3, -0.2, 1.0);
  std::vector<Ray> rays{{Vector3d(0, 0, 0), d}, {Vector3d(50, 0, 0), d}, {Vector3d(0, 70, 0), -d}};
  EXPECT_FALSE(cellalign::intersect_rays(rays).has_value());
  EXPECT_FALSE(cellalign::intersect_rays(std::span<const Ray>(rays.data(), 1)).has_value());
  EXPECT_FALSE(cellalign::intersect_rays({}).has_value());
  rays[2].direction = Vector3d::Zero();
  EXPECT_FALSE(cellalign::intersect_rays(rays).has_value());
}

TEST(IntersectRays, LeastSquaresForSkewRays) {
  // Two skew lines: x axis at z = 0 and y axis at z = 10. The closest points are the origins of
  // each line's foot, so the least-squares point is their midpoint (0, 0, 5).
  const std::vector<Ray> rays{{Vector3d(-5, 0, 0), Vector3d::UnitX()}, {Vector3d(0, 3, 10), Vector3d::UnitY()}};
  const auto x = cellalign::intersect_rays(rays);
  ASSERT_TRUE(x.has_value());
  EXPECT_LT((*x - Vector3d(0, 0, 5)).norm(), 1e-12);
}

TEST(AlignPointSets, ExactOnNoiseFreePoints) {
  std::mt19937_64 rng(19);
  for (int trial = 0; trial < 200; ++trial) {
    const Transform truth =
        cellalign::make_transform(random_rotation(rng), uniform_vector(rng, Vector3d(2000, 2000, 2000)));
    std::vector<Vector3d> src(3 + trial % 8);
    std::vector<Vector3d> dst;
    for (auto& p : src) {
      p = uniform_vector(rng, Vector3d(500, 500, 500));
      if (trial % 3 == 0) p.z() = 0.0;  // planar sets are fine too
      dst.push_back(truth * p);
    }
    const auto result = cellalign::align_point_sets(src, dst);
    ASSERT_TRUE(result.has_value());
    EXPECT_TRUE(cellalign::is_rigid(result->matrix(), 1e-12));
    EXPECT_LT(cellalign::rotation_angle_between(result->linear(), truth.linear()), 1e-10);
    EXPECT_LT((result->translation() - truth.translation()).norm(), 1e-9 * 3000.0);
  }
}

TEST(AlignPointSets, RejectsCollinearAndMismatched) {
  std::vector<Vector3d> src;
  std::vector<Vector3d> dst;
  const Transform truth = cellalign::make_transform(cellalign::rotation_from_kuka_abc(30, 20, 10), Vector3d(1, 2, 3));
  for (int k = 0; k < 5; ++k) {
    src.push_back(Vector3d(10, 20, 30) + k * Vector3d(1.5, -0.5, 2.0));
    dst.push_back(truth * src.back());
  }
  EXPECT_FALSE(cellalign::align_point_sets(src, dst).has_value());
  src.push_back(Vector3d(100, 0, 0));
  EXPECT_FALSE(cellalign::align_point_sets(src, dst).has_value());  // sizes differ
  dst.push_back(truth * src.back());
  EXPECT_TRUE(cellalign::align_point_sets(src, dst).has_value());
  EXPECT_FALSE(cellalign::align_point_sets(std::span<const Vector3d>(src.data(), 2),
                                           std::span<const Vector3d>(dst.data(), 2))
                   .has_value());
  // Collinear target, non-collinear source.
  std::vector<Vector3d> flat = dst;
  flat.back() = dst[0] + 7.0 * (dst[1] - dst[0]);
  EXPECT_FALSE(cellalign::align_point_sets(src, flat).has_value());
}

TEST(SolveFromRayIntersections, ExactWhenPointsHaveSeveralRays) {
  std::mt19937_64 rng(23);
  for (int trial = 0; trial < 100; ++trial) {
    const Gp3pCase c = cell_case(rng);
    std::vector<Vector3d> points(c.points.begin(), c.points.end());
    points.push_back(uniform_vector(rng, Vector3d(500, 400, 100)));  // seen once: not usable
    points.push_back(uniform_vector(rng, Vector3d(500, 400, 100)));  // seen 3 times
    std::vector<Ray> rays;
    std::vector<std::size_t> point_of_ray;
    const std::array<int, 5> images{2, 3, 2, 1, 3};
    for (std::size_t p = 0; p < points.size(); ++p) {
      const Vector3d x = c.truth * points[p];
      for (int i = 0; i < images[p]; ++i) {
        const Vector3d view = c.truth.linear() * tilted(rng, -Vector3d::UnitZ(), 0.3);
        rays.push_back({x - 220.0 * view, view});
        point_of_ray.push_back(p);
      }
    }
    // The order of the observations must not matter.
    std::vector<std::size_t> order(rays.size());
    for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
    std::shuffle(order.begin(), order.end(), rng);
    std::vector<Ray> shuffled_rays;
    std::vector<std::size_t> shuffled_points;
    for (std::size_t i : order) {
      shuffled_rays.push_back(rays[i]);
      shuffled_points.push_back(point_of_ray[i]);
    }
    const auto result = cellalign::solve_from_ray_intersections(shuffled_rays, shuffled_points, points);
    ASSERT_TRUE(result.has_value());
    EXPECT_LT(cellalign::rotation_angle_between(result->linear(), c.truth.linear()), 1e-9);
    EXPECT_LT((result->translation() - c.truth.translation()).norm(), 1e-9 * c.scale);
  }
}

TEST(SolveFromRayIntersections, EmptyWithoutThreeIntersectablePoints) {
  std::mt19937_64 rng(29);
  const Gp3pCase c = cell_case(rng);
  std::vector<Vector3d> points(c.points.begin(), c.points.end());
  std::vector<Ray> rays;
  std::vector<std::size_t> point_of_ray;
  for (std::size_t p = 0; p < 3; ++p) {
    const Vector3d x = c.truth * points[p];
    for (int i = 0; i < (p == 2 ? 1 : 2); ++i) {
      const Vector3d view = c.truth.linear() * tilted(rng, -Vector3d::UnitZ(), 0.3);
      rays.push_back({x - 220.0 * view, view});
      point_of_ray.push_back(p);
    }
  }
  EXPECT_FALSE(cellalign::solve_from_ray_intersections(rays, point_of_ray, points).has_value());
  point_of_ray.back() = 7;  // out of range: ignored
  EXPECT_FALSE(cellalign::solve_from_ray_intersections(rays, point_of_ray, points).has_value());
  point_of_ray.pop_back();  // size mismatch
  EXPECT_FALSE(cellalign::solve_from_ray_intersections(rays, point_of_ray, points).has_value());
}

// ----------------------------------------------------------------------------------------------
// The paper's linear method on projections M_k = K * camera_from_flange * flange_from_base_k.

struct PaperScene {
  Transform truth = Transform::Identity();
  std::vector<cellalign::PaperLinearObservation> observations;
  double scale = 1.0;
};

PaperScene paper_scene(std::mt19937_64& rng, int num_points, int images_per_point, bool planar) {
  Eigen::Matrix3d k;
  k << 7060, 0, 1203, 0, 7060, 1071, 0, 0, 1;
  const Transform camera_from_flange =
      cellalign::make_transform(cellalign::rotation_from_kuka_abc(90.5, -0.7, 179.2), Vector3d(-32.0, 81.0, 118.0));
  PaperScene scene;
  scene.truth = cellalign::make_transform(
      Eigen::AngleAxisd(uniform(rng, -cellalign::kPi, cellalign::kPi), Vector3d::UnitZ()).toRotationMatrix() *
          Eigen::AngleAxisd(uniform(rng, -0.1, 0.1), Vector3d::UnitX()).toRotationMatrix(),
      Vector3d(uniform(rng, 1200, 2000), uniform(rng, -600, 600), uniform(rng, 0, 800)));
  scene.scale = scene.truth.translation().norm() + 800.0;
  for (int p = 0; p < num_points; ++p) {
    Vector3d point = uniform_vector(rng, Vector3d(500, 400, 150));
    if (planar) point.z() = 0.0;
    const Vector3d x = scene.truth * point;
    for (int i = 0; i < images_per_point; ++i) {
      // Camera axis within 20 degrees of the workpiece normal, ~220 mm away, then turned by up to
      // 2 degrees so the point lands anywhere near the image centre.
      const Vector3d axis = scene.truth.linear() * tilted(rng, -Vector3d::UnitZ(), cellalign::deg_to_rad(20.0));
      Eigen::Matrix3d base_r_camera;
      base_r_camera.col(2) = axis;
      base_r_camera.col(0) = Eigen::AngleAxisd(uniform(rng, -cellalign::kPi, cellalign::kPi), axis) * axis.unitOrthogonal();
      base_r_camera.col(1) = axis.cross(base_r_camera.col(0));
      base_r_camera = Eigen::AngleAxisd(cellalign::deg_to_rad(2.0), tilted(rng, axis, cellalign::kPi / 2)) * base_r_camera;
      const Transform base_from_camera = cellalign::make_transform(base_r_camera, x - uniform(rng, 200, 240) * axis);
      const Transform base_from_flange = base_from_camera * camera_from_flange;
      const Eigen::Matrix4d camera_from_base = (camera_from_flange * base_from_flange.inverse()).matrix();
      cellalign::PaperLinearObservation obs;
      obs.projection = k * camera_from_base.topRows<3>();
      const Eigen::Vector3d h = obs.projection * x.homogeneous();
      obs.pixel = h.hnormalized();
      obs.point = point;
      scene.observations.push_back(obs);
    }
  }
  return scene;
}

TEST(SolvePaperLinear, ExactOnNoiseFreeData) {
  std::mt19937_64 rng(31);
  const std::array<std::array<int, 2>, 4> layouts{{{6, 1}, {8, 1}, {6, 4}, {12, 2}}};
  for (const auto& layout : layouts) {
    for (int trial = 0; trial < 50; ++trial) {
      const PaperScene scene = paper_scene(rng, layout[0], layout[1], false);
      const auto result = cellalign::solve_paper_linear(scene.observations);
      ASSERT_TRUE(result.has_value()) << layout[0] << " x " << layout[1];
      EXPECT_TRUE(cellalign::is_rigid(result->matrix(), 1e-12));
      EXPECT_LT(cellalign::rotation_angle_between(result->linear(), scene.truth.linear()), 1e-9)
          << layout[0] << " x " << layout[1] << " trial " << trial;
      EXPECT_LT((result->translation() - scene.truth.translation()).norm(), 1e-9 * scene.scale)
          << layout[0] << " x " << layout[1] << " trial " << trial;
    }
  }
}

TEST(SolvePaperLinear, EmptyBelowSixObservations) {
  std::mt19937_64 rng(37);
  const PaperScene scene = paper_scene(rng, 5, 1, false);
  EXPECT_FALSE(cellalign::solve_paper_linear(scene.observations).has_value());
  EXPECT_FALSE(cellalign::solve_paper_linear({}).has_value());
}

TEST(SolvePaperLinear, EmptyWhenRankDeficient) {
  // All points in the workpiece plane Z = 0: r3 never enters eq. 5.
  std::mt19937_64 rng(41);
  const PaperScene scene = paper_scene(rng, 8, 2, true);
  EXPECT_FALSE(cellalign::solve_paper_linear(scene.observations).has_value());
}

}  // namespace
