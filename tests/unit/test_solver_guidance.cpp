// Next-capture guidance against brute force: for every locating point, the true improvement of
// one more image of it. The truth is the solve of noise-free data at the true poses (the
// covariance formula the guidance uses too, but at the truth instead of the noisy estimate, and
// with the image really added and solved); a second test checks that first-order truth against
// Monte Carlo over whole noisy data sets.
#include "cellalign/simulation.hpp"
#include "cellalign/solver.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>
#include <limits>
#include <optional>
#include <random>
#include <vector>
#include "ordered_draws.hpp"

using namespace cellalign;

namespace {

// One observation's truth: where the robot really was and where the point really imaged.
struct TrueView {
  std::size_t point = 0;
  Transform base_from_flange = Transform::Identity();
  Eigen::Vector2d pixel = Eigen::Vector2d::Zero();
};

// A trial: a simulated cell with some images dropped, so that the points are unevenly covered
// and the guidance has a real choice.
struct Trial {
  SolveProblem problem;  // the data the guidance sees
  Transform base_from_workpiece;
  std::vector<TrueView> views;
};

Trial make_trial(std::uint64_t seed) {
  SimulationOptions o;
  o.images_per_point = 2;
  o.seed = seed;
  o.first_image_at_nominal = false;
  const SimulatedCell cell = simulate_cell(paper_cell_geometry(), o);
  Trial t;
  t.base_from_workpiece = cell.base_from_workpiece;
  const SolveProblem full = solve_problem_from_session(cell.session);
  t.problem = full;
  t.problem.observations.clear();
  // Keep image 1 of every point and image 2 of a random half of them (at least 7 images).
  std::mt19937_64 rng(seed * 7919 + 1);
  std::vector<bool> second(full.points.size());
  for (std::size_t i = 0; i < second.size(); ++i) second[i] = (rng() % 2) == 0;
  second[rng() % second.size()] = true;
  std::vector<int> seen(full.points.size(), 0);
  for (std::size_t k = 0; k < full.observations.size(); ++k) {
    const std::size_t i = full.observations[k].point;
    if (seen[i]++ > 0 && !second[i]) continue;
    t.problem.observations.push_back(full.observations[k]);
    t.views.push_back({i, cell.true_base_from_flange[k], cell.true_pixel[k]});
  }
  return t;
}

// The image the guidance means for point j, in truth: the camera orientation of the first image
// of j, the mean working distance, the point on the optical axis (the image centre).
TrueView guided_view(const Trial& t, std::size_t j) {
  const Transform flange_from_camera = t.problem.camera_from_flange.inverse();
  double depth = 0;
  Eigen::Matrix3d base_from_camera_r = Eigen::Matrix3d::Identity();
  bool found = false;
  for (const TrueView& v : t.views) {
    const Transform base_from_camera = v.base_from_flange * flange_from_camera;
    depth += (t.base_from_workpiece * t.problem.points[v.point] - base_from_camera.translation()).norm();
    if (v.point == j && !found) {
      base_from_camera_r = base_from_camera.linear();
      found = true;
    }
  }
  depth /= static_cast<double>(t.views.size());
  const Eigen::Vector3d x_base = t.base_from_workpiece * t.problem.points[j];
  const Transform base_from_camera = make_transform(base_from_camera_r, x_base - base_from_camera_r * Eigen::Vector3d(0, 0, depth));
  return {j, base_from_camera * t.problem.camera_from_flange, pixel_from_normalized(t.problem.camera, Eigen::Vector2d::Zero())};
}

// What the robot and the detector report for a true view: the simulator's noise model.
SolveObservation reported(const TrueView& v, const NoiseModel& n, std::mt19937_64& rng) {
  std::normal_distribution<double> g(0.0, 1.0);
  const Eigen::Vector3d w = n.robot_orientation_sigma_deg * 3.14159265358979323846 / 180.0 * cellalign::test::draw3(g, rng);
  const Eigen::Vector3d d = n.robot_position_sigma_mm * cellalign::test::draw3(g, rng);
  SolveObservation o;
  o.point = v.point;
  o.base_from_flange = make_transform(v.base_from_flange.linear() * so3_exp(w), v.base_from_flange.translation() + d);
  o.pixel = v.pixel + n.pixel_sigma_px * cellalign::test::draw2(g, rng);
  return o;
}

// The true worst 3-sigma over the locating points after the views of the trial plus `extra`:
// the solve of the noise-free data at the true poses, whose covariance is the expected one of
// the estimate to first order (the one the maximum-likelihood solve attains). The guidance
// computes its prediction from the noisy estimate; this is what it tries to predict.
double true_worst_three_sigma(const Trial& t, const std::optional<TrueView>& extra) {
  SolveProblem p = t.problem;
  p.observations.clear();
  const auto exact = [](const TrueView& v) {
    SolveObservation o;
    o.point = v.point;
    o.base_from_flange = v.base_from_flange;
    o.pixel = v.pixel;
    return o;
  };
  for (const TrueView& v : t.views) p.observations.push_back(exact(v));
  if (extra) p.observations.push_back(exact(*extra));
  const SolveReport r = solve_workpiece_pose(p, {});
  return r.ok() && !r.covariance_inflated ? r.predicted_error_mm : std::numeric_limits<double>::infinity();
}

// The same by Monte Carlo: 3 x the RMS error of the worst point over `data_sets` noisy data sets
// against the truth. Data set m draws the same noise whatever `extra` is (common random
// numbers). Used to check that the first-order value is the true one.
double monte_carlo_worst_three_sigma(const Trial& t, const std::optional<TrueView>& extra, int data_sets) {
  const NoiseModel noise;
  std::vector<double> sum2(t.problem.points.size(), 0.0);
  for (int m = 0; m < data_sets; ++m) {
    std::mt19937_64 rng(1000003ULL * static_cast<std::uint64_t>(m) + 17);
    SolveProblem p = t.problem;
    p.observations.clear();
    for (const TrueView& v : t.views) p.observations.push_back(reported(v, noise, rng));
    std::mt19937_64 extra_rng(2000003ULL * static_cast<std::uint64_t>(m) + 29);
    if (extra) p.observations.push_back(reported(*extra, noise, extra_rng));
    const SolveReport r = solve_workpiece_pose(p, {});
    if (!r.ok()) return std::numeric_limits<double>::infinity();
    for (std::size_t i = 0; i < p.points.size(); ++i)
      sum2[i] += (r.base_from_workpiece * p.points[i] - t.base_from_workpiece * p.points[i]).squaredNorm();
  }
  double worst = 0;
  for (double s : sum2) worst = std::max(worst, 3.0 * std::sqrt(s / data_sets));
  return worst;
}

}  // namespace

TEST(SolverGuidance, PicksThePointOfTheBestTrueImprovement) {
  // 30 cells of 7 to 12 images; for each, every point's true improvement (brute force: the
  // solve at the truth with one more image of that point). Bars (issue): the guidance picks the
  // point of the best true improvement in >= 90 % of the trials, and the chosen point's
  // improvement is within 10 % of the best in every trial.
  constexpr int kTrials = 30;
  int best_picked = 0;
  double worst_ratio = 1.0;
  for (int trial = 0; trial < kTrials; ++trial) {
    const Trial t = make_trial(static_cast<std::uint64_t>(500 + trial));
    const SolveReport r = solve_workpiece_pose(t.problem, {});
    ASSERT_TRUE(r.ok()) << r.message;
    ASSERT_TRUE(r.guidance.has_value());
    const double now = true_worst_three_sigma(t, std::nullopt);
    std::vector<double> improvement(t.problem.points.size());
    for (std::size_t j = 0; j < improvement.size(); ++j)
      improvement[j] = now - true_worst_three_sigma(t, guided_view(t, j));
    const std::size_t best = static_cast<std::size_t>(std::max_element(improvement.begin(), improvement.end()) - improvement.begin());
    const std::size_t chosen = r.guidance->point;
    ASSERT_LT(chosen, improvement.size());
    const double ratio = improvement[best] > 0 ? improvement[chosen] / improvement[best] : 1.0;
    worst_ratio = std::min(worst_ratio, ratio);
    if (chosen == best) ++best_picked;
    std::printf("trial %2d: %zu images, true worst 3-sigma now %.3f mm; improvement per point (mm):", trial,
                t.problem.observations.size(), now);
    for (double v : improvement) std::printf(" %.3f", v);
    std::printf("; guidance %zu (predicted %.3f -> %.3f), best %zu, ratio %.3f\n", chosen, r.guidance->predicted_error_now_mm,
                r.guidance->predicted_error_after_mm, best, ratio);
    EXPECT_GE(ratio, 0.9) << "trial " << trial;
  }
  std::printf("guidance picked the best point in %d of %d trials; worst improvement ratio %.3f\n", best_picked, kTrials, worst_ratio);
  EXPECT_GE(best_picked, (9 * kTrials + 9) / 10);
}

TEST(SolverGuidance, FirstOrderTruthMatchesMonteCarlo) {
  // The brute force above takes the first-order covariance at the truth as the true one. Checked
  // here by Monte Carlo on two trials (2000 noisy data sets each): the worst 3-sigma now and
  // after one more image of each point agree within 5 %, and the Monte Carlo improvement of the
  // point the first-order value ranks best is within 10 % of the Monte Carlo's own best (its
  // noise: at 1000 data sets, trial 15's two best differed by less than that noise).
  for (const int trial : {1, 12}) {
    const Trial t = make_trial(static_cast<std::uint64_t>(500 + trial));
    constexpr int kDataSets = 2000;
    const double now = true_worst_three_sigma(t, std::nullopt);
    const double mc_now = monte_carlo_worst_three_sigma(t, std::nullopt, kDataSets);
    EXPECT_NEAR(mc_now / now, 1.0, 0.05) << "trial " << trial;
    std::vector<double> first_order(t.problem.points.size()), mc(t.problem.points.size());
    for (std::size_t j = 0; j < mc.size(); ++j) {
      const TrueView v = guided_view(t, j);
      const double after = true_worst_three_sigma(t, v), mc_after = monte_carlo_worst_three_sigma(t, v, kDataSets);
      EXPECT_NEAR(mc_after / after, 1.0, 0.05) << "trial " << trial << " point " << j;
      first_order[j] = now - after;
      mc[j] = mc_now - mc_after;
    }
    const std::size_t fo_best = static_cast<std::size_t>(std::max_element(first_order.begin(), first_order.end()) - first_order.begin());
    const double mc_best = *std::max_element(mc.begin(), mc.end());
    std::printf("trial %d: worst 3-sigma now %.3f mm (Monte Carlo %.3f); improvement first order / Monte Carlo (mm):", trial, now, mc_now);
    for (std::size_t j = 0; j < mc.size(); ++j) std::printf(" %.3f/%.3f", first_order[j], mc[j]);
    std::printf("\n");
    EXPECT_GE(mc[fo_best], 0.9 * mc_best) << "trial " << trial;
  }
}
