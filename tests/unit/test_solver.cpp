// The self-positioning solve against ground truth from the simulated paper cell.
#include "cellalign/simulation.hpp"
#include "cellalign/solver.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <fstream>
#include <random>
#include "ordered_draws.hpp"

using namespace cellalign;

namespace {

SimulatedCell make_cell(int images_per_point, std::uint64_t seed, double px = 0.1, double mm = 0.1, double deg = 0.02,
                        std::vector<OutlierSpec> outliers = {}) {
  SimulationOptions o;
  o.images_per_point = images_per_point;
  o.seed = seed;
  o.pixel_sigma_px = px;
  o.robot_position_sigma_mm = mm;
  o.robot_orientation_sigma_deg = deg;
  o.outliers = std::move(outliers);
  return simulate_cell(paper_cell_geometry(), o);
}

double point_rms(const Transform& est, const Transform& truth, const SolveProblem& p) {
  double s = 0;
  for (const auto& x : p.points) s += (est * x - truth * x).squaredNorm();
  return std::sqrt(s / static_cast<double>(p.points.size()));
}

}  // namespace

TEST(Solver, ExactOnNoiseFreeData) {
  for (SolveMethod method : {SolveMethod::robust, SolveMethod::paper}) {
    for (int ipp : {1, 4}) {
      const SimulatedCell cell = make_cell(ipp, 11, 0, 0, 0);
      const SolveProblem problem = solve_problem_from_session(cell.session);
      SolveOptions o;
      o.method = method;
      o.trim_keep_fraction = 1.0;
      const SolveReport r = solve_workpiece_pose(problem, o);
      ASSERT_TRUE(r.ok()) << r.message;
      const double scale = cell.base_from_workpiece.translation().norm();
      EXPECT_LT(rotation_angle_between(r.base_from_workpiece.linear(), cell.base_from_workpiece.linear()), 1e-9);
      EXPECT_LT((r.base_from_workpiece.translation() - cell.base_from_workpiece.translation()).norm(), 1e-9 * scale);
      EXPECT_LT(r.rms_px, 1e-6);
      for (const auto& ob : r.observations) EXPECT_TRUE(ob.used);
    }
  }
}

TEST(Solver, PaperTrimKeepsItsFractionGloballyOrPerPoint) {
  // 6 points x 4 images: one global list keeps floor(0.8 x 24) = 19; per point floor(0.8 x 4) = 3
  // of each point's 4, 18 in all.
  const SimulatedCell cell = make_cell(4, 21);
  const SolveProblem problem = solve_problem_from_session(cell.session);
  for (SolveOptions::TrimScope scope : {SolveOptions::TrimScope::global, SolveOptions::TrimScope::per_point}) {
    SolveOptions o;
    o.method = SolveMethod::paper;
    o.trim_scope = scope;
    const SolveReport r = solve_workpiece_pose(problem, o);
    ASSERT_TRUE(r.ok()) << r.message;
    std::vector<int> used_of_point(problem.points.size(), 0);
    int used = 0;
    for (std::size_t k = 0; k < r.observations.size(); ++k)
      if (r.observations[k].used) {
        ++used;
        ++used_of_point[problem.observations[k].point];
      }
    if (scope == SolveOptions::TrimScope::global) {
      EXPECT_EQ(used, 19);
    } else {
      EXPECT_EQ(used, 18);
      for (int n : used_of_point) EXPECT_EQ(n, 3);
    }
    EXPECT_LT(point_rms(r.base_from_workpiece, cell.base_from_workpiece, problem), 1.0);
  }
}

TEST(Solver, PaperSessionOfTable4Solves) {
  // The paper's own poses with pixels rendered from its reference frame and our hand-eye.
  const SimulatedCell cell = make_cell(1, 3);
  const SolveProblem problem = solve_problem_from_session(cell.session);
  ASSERT_EQ(problem.observations.size(), 6u);
  const SolveReport r = solve_workpiece_pose(problem, {});
  ASSERT_TRUE(r.ok()) << r.message;
  // 6 images at this noise: a few mm at most at the points (the paper: 1.8 mm at the origin).
  EXPECT_LT(point_rms(r.base_from_workpiece, cell.base_from_workpiece, problem), 3.0);
  EXPECT_EQ(r.dof, 6);
  ASSERT_TRUE(r.guidance.has_value());
  EXPECT_LT(r.guidance->predicted_error_after_mm, r.guidance->predicted_error_now_mm);
}

TEST(Solver, MonteCarloAccuracyAndCoverage) {
  // 60 trials of 24 images: the median point error is near the maximum-likelihood level and the
  // predicted 3-sigma error covers the true one at nearly every point.
  std::vector<double> rms;
  int covered = 0, total = 0;
  for (int t = 0; t < 60; ++t) {
    const SimulatedCell cell = make_cell(4, 1000 + static_cast<std::uint64_t>(t));
    const SolveProblem problem = solve_problem_from_session(cell.session);
    const SolveReport r = solve_workpiece_pose(problem, {});
    ASSERT_TRUE(r.ok()) << r.message;
    rms.push_back(point_rms(r.base_from_workpiece, cell.base_from_workpiece, problem));
    for (std::size_t i = 0; i < problem.points.size(); ++i) {
      const double e = (r.base_from_workpiece * problem.points[i] - cell.base_from_workpiece * problem.points[i]).norm();
      covered += e <= r.points[i].three_sigma_mm;
      ++total;
    }
  }
  std::sort(rms.begin(), rms.end());
  EXPECT_LT(rms[rms.size() / 2], 0.35);  // reference: ML ~0.18-0.25 mm
  EXPECT_GE(static_cast<double>(covered) / total, 0.97);
}

// Points of interest: the predicted 3-sigma error covers the true error at each of them in at
// least 98 % of trials. The points are inside the locating points' hull, 300 mm beyond it, and
// 150 mm off their plane; 6 and 24 images; 2000 trials each.
TEST(Solver, PointsOfInterestThreeSigmaCoversTheTrueError) {
  const SimulatedCell first = make_cell(1, 1);
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  const SolveProblem shape = solve_problem_from_session(first.session);
  for (const Eigen::Vector3d& p : shape.points) centroid += p;
  centroid /= static_cast<double>(shape.points.size());
  const std::vector<Eigen::Vector3d> pois = {centroid, centroid + Eigen::Vector3d(300, 0, 0), centroid + Eigen::Vector3d(0, 0, 150)};
  for (int images_per_point : {1, 4}) {
    SolveOptions o;
    o.points_of_interest = pois;
    std::vector<int> covered(pois.size(), 0);
    constexpr int kTrials = 2000;
    for (int t = 0; t < kTrials; ++t) {
      const SimulatedCell cell = make_cell(images_per_point, 5000 + static_cast<std::uint64_t>(t));
      const SolveProblem problem = solve_problem_from_session(cell.session);
      const SolveReport r = solve_workpiece_pose(problem, o);
      ASSERT_TRUE(r.ok()) << r.message;
      ASSERT_EQ(r.points_of_interest.size(), pois.size());
      for (std::size_t i = 0; i < pois.size(); ++i) {
        const double e = (r.base_from_workpiece * pois[i] - cell.base_from_workpiece * pois[i]).norm();
        covered[i] += e <= r.points_of_interest[i].three_sigma_mm;
      }
    }
    for (std::size_t i = 0; i < pois.size(); ++i) {
      const double share = static_cast<double>(covered[i]) / kTrials;
      std::printf("%d images: point of interest %zu: 3 sigma covers the true error in %.1f %% of %d trials\n",
                  6 * images_per_point, i + 1, 100 * share, kTrials);
      EXPECT_GE(share, 0.98) << "images per point " << images_per_point << ", poi " << i;
    }
  }
}

TEST(Solver, FlagsSwappedLabelAndOffsetCentre) {
  for (OutlierSpec spec : {OutlierSpec{OutlierSpec::Kind::label_swap, 0, 5}, OutlierSpec{OutlierSpec::Kind::pixel_offset, 30, 9},
                           OutlierSpec{OutlierSpec::Kind::pixel_offset, 100, 17}}) {
    const SimulatedCell clean = make_cell(4, 77);
    const SimulatedCell dirty = make_cell(4, 77, 0.1, 0.1, 0.02, {spec});
    const SolveProblem pc = solve_problem_from_session(clean.session);
    const SolveProblem pd = solve_problem_from_session(dirty.session);
    const SolveReport rc = solve_workpiece_pose(pc, {});
    const SolveReport rd = solve_workpiece_pose(pd, {});
    ASSERT_TRUE(rc.ok() && rd.ok());
    const auto k = static_cast<std::size_t>(spec.observation);
    EXPECT_FALSE(rd.observations[k].used);
    EXPECT_FALSE(rd.observations[k].rejection.empty());
    EXPECT_LE(point_rms(rd.base_from_workpiece, dirty.base_from_workpiece, pd),
              1.25 * point_rms(rc.base_from_workpiece, clean.base_from_workpiece, pc) + 0.1);
    EXPECT_EQ(rd.worst_observation, static_cast<int>(k));
  }
}

TEST(Solver, RailFoldsIntoWorldFrame) {
  // The same cell seen from a robot on a rail: world_from_base(e) = Translation(direction * e) *
  // world_from_base_at_zero. The simulated poses are world poses; the session carries base poses
  // base_from_flange = inverse(world_from_base(e)) * world_from_flange. The solve, in the world
  // frame, must give the simulated world_from_workpiece exactly (noise-free data).
  SimulatedCell cell = make_cell(2, 5, 0, 0, 0);
  Session s = cell.session;
  s.rail = LinearRail{};
  s.rail->direction = Eigen::Vector3d(0.8, 0.6, 0.0);
  s.rail->world_from_base_at_zero =
      make_transform(so3_exp(Eigen::Vector3d(0.01, -0.02, 0.3)), Eigen::Vector3d(250.0, -40.0, 12.0));
  for (std::size_t k = 0; k < s.observations.size(); ++k) {
    const double e = 150.0 * static_cast<double>(k) - 400.0;
    s.observations[k].external_axis = e;
    Transform world_from_base = s.rail->world_from_base_at_zero;
    world_from_base.pretranslate(s.rail->direction * e);
    s.observations[k].base_from_flange = world_from_base.inverse() * cell.session.observations[k].base_from_flange;
  }
  const SolveProblem problem = solve_problem_from_session(s);
  const SolveReport r = solve_workpiece_pose(problem, {});
  ASSERT_TRUE(r.ok()) << r.message;
  EXPECT_LT((r.base_from_workpiece.translation() - cell.base_from_workpiece.translation()).norm(), 1e-6);
  EXPECT_LT(rotation_angle_between(r.base_from_workpiece.linear(), cell.base_from_workpiece.linear()), 1e-9);
  // Dropping the rail makes the same data inconsistent: the folding is what makes it solvable.
  Session no_rail = s;
  no_rail.rail.reset();
  for (auto& o : no_rail.observations) o.external_axis.reset();
  const SolveReport wrong = solve_workpiece_pose(solve_problem_from_session(no_rail), {});
  EXPECT_FALSE(wrong.ok() && (wrong.base_from_workpiece.translation() - cell.base_from_workpiece.translation()).norm() < 1.0);
}

TEST(Solver, ClearFailures) {
  const SimulatedCell cell = make_cell(1, 9);
  const SolveProblem full = solve_problem_from_session(cell.session);
  {
    SolveProblem p = full;
    p.observations.resize(3);
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::too_few_observations);
  }
  {
    SolveProblem p = full;
    for (auto& o : p.observations) o.point = o.point % 2;  // only P1 and P2
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::too_few_points);
  }
  {
    SolveProblem p = full;
    for (auto& o : p.observations) o.base_from_flange = p.observations[0].base_from_flange;
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::single_pose);
  }
  {
    SolveProblem p = full;
    for (std::size_t i = 0; i < p.points.size(); ++i) p.points[i] = Eigen::Vector3d(100.0 * static_cast<double>(i), 0, 0);
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::points_collinear);
  }
  {
    // Pixels scattered at random: nothing agrees.
    SolveProblem p = solve_problem_from_session(make_cell(4, 9).session);
    std::mt19937 rng(3);
    std::uniform_real_distribution<double> u(100, 1900);
    for (auto& o : p.observations) o.pixel = cellalign::test::draw2(u, rng);
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::no_consensus);
  }
  {
    SolveProblem p = full;
    p.observations[2].pixel.x() = std::numeric_limits<double>::quiet_NaN();
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::invalid_input);
  }
  {
    SolveProblem p = full;
    p.observations[1].point = 99;
    EXPECT_EQ(solve_workpiece_pose(p, {}).status, SolveStatus::invalid_input);
  }
  {
    SolveOptions o;
    o.method = SolveMethod::paper;
    SolveProblem p = full;
    p.observations.resize(5);
    EXPECT_EQ(solve_workpiece_pose(p, o).status, SolveStatus::too_few_observations);
  }
}

TEST(Solver, SameInputSameAnswer) {
  const SolveProblem p = solve_problem_from_session(make_cell(4, 21).session);
  const SolveReport a = solve_workpiece_pose(p, {});
  const SolveReport b = solve_workpiece_pose(p, {});
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a.base_from_workpiece.matrix(), b.base_from_workpiece.matrix());
}

TEST(Solver, ResultDocumentHasContractFields) {
  const SolveProblem p = solve_problem_from_session(make_cell(1, 2).session);
  const SolveReport r = solve_workpiece_pose(p, {});
  ASSERT_TRUE(r.ok());
  const nlohmann::json j = result_to_json(r, p);
  const ResultSummary s = parse_result(j);
  EXPECT_TRUE(s.base_from_workpiece.matrix().isApprox(r.base_from_workpiece.matrix(), 1e-12));
  EXPECT_NEAR(s.rms_px, r.rms_px, 1e-12);
  ASSERT_EQ(s.observations.size(), p.observations.size());
  EXPECT_NEAR(s.base_from_workpiece_kuka.a, r.base_from_workpiece_kuka.a, 1e-12);
}

TEST(Solver, PaperDataFileSolvesToTheReferenceFrame) {
  // tests/data/paper_session.json: Tables 1 and 4 with the paper's camera; pixels are the
  // reference frame seen through the simulator's hand-eye, rounded to 0.001 px.
  std::ifstream file(std::string(CELLALIGN_TEST_DATA) + "/paper_session.json");
  ASSERT_TRUE(file);
  const Session session = parse_session(nlohmann::json::parse(file));
  const SolveProblem problem = solve_problem_from_session(session);
  const Transform truth = paper_cell_geometry().base_from_workpiece;
  for (SolveMethod m : {SolveMethod::robust, SolveMethod::paper}) {
    SolveOptions o;
    o.method = m;
    const SolveReport r = solve_workpiece_pose(problem, o);
    ASSERT_TRUE(r.ok()) << r.message;
    EXPECT_LT(rotation_angle_between(r.base_from_workpiece.linear(), truth.linear()), 1e-6);
    EXPECT_LT((r.base_from_workpiece.translation() - truth.translation()).norm(), 0.01);
    EXPECT_LT(r.rms_px, 0.002);
  }
}

TEST(Solver, SurvivesHostileInput) {
  // Random and extreme problems: every one ends in a status (ok or a clear failure), never a crash
  // or a non-finite answer reported as ok.
  std::mt19937_64 rng(99);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  const double extremes[] = {0.0, 1e-300, -1e-300, 1e300, -1e300, 1e7, std::numeric_limits<double>::quiet_NaN(),
                             std::numeric_limits<double>::infinity()};
  const SolveProblem base = solve_problem_from_session(make_cell(2, 31).session);
  int ok = 0;
  for (int t = 0; t < 300; ++t) {
    SolveProblem p = base;
    const int kind = t % 6;
    for (auto& o : p.observations) {
      if (kind == 0) o.pixel = 3000 * cellalign::test::draw2(u, rng);
      if (kind == 1) o.pixel.x() = extremes[rng() % 8];
      if (kind == 2) o.base_from_flange.translation().x() = extremes[rng() % 8];
      if (kind == 3) o.weight = std::abs(extremes[rng() % 8]);
      if (kind == 4) o.point = rng() % (p.points.size() + 2);
    }
    if (kind == 5) p.points[rng() % p.points.size()] = Eigen::Vector3d::Constant(extremes[rng() % 8]);
    const SolveReport r = solve_workpiece_pose(p, {});
    if (r.ok()) {
      ++ok;
      EXPECT_TRUE(r.base_from_workpiece.matrix().allFinite());
      EXPECT_TRUE(r.covariance.allFinite());
    } else {
      EXPECT_FALSE(r.message.empty());
    }
  }
  EXPECT_GT(ok, 0);  // some of the perturbed problems are still solvable
}

TEST(Solver, GoodImageThatCarriesTheGeometryIsKept) {
  // Trial 3612 of the accuracy bench's perturbed 6-image scenario (seed 1, stream 4): one good
  // image fails its own outlier test by chance, and the other five alone solve 3.4 degrees off.
  // The global model test keeps it: all six used, the frame within 1 degree and a few mm.
  SimulationOptions o;
  o.seed = (std::uint64_t{1} << 32) | (std::uint64_t{4} << 24) | 3612U;
  o.first_image_at_nominal = false;
  o.pose_variation_deg = 15.0;
  const SimulatedCell cell = simulate_cell(paper_cell_geometry(), o);
  const SolveProblem problem = solve_problem_from_session(cell.session);
  const SolveReport r = solve_workpiece_pose(problem, {});
  ASSERT_TRUE(r.ok()) << r.message;
  int used = 0;
  for (const auto& ob : r.observations) used += ob.used ? 1 : 0;
  EXPECT_EQ(used, 6);
  EXPECT_GT(r.stats.outlier_rounds, 0);  // the loop did reject it (this is still that trial)
  EXPECT_LT(rotation_angle_between(r.base_from_workpiece.linear(), cell.base_from_workpiece.linear()) * 180.0 / 3.14159265358979, 1.0);
  EXPECT_LT(point_rms(r.base_from_workpiece, cell.base_from_workpiece, problem), 5.0);
}

TEST(Solver, ModerateOutlierAmongManyStaysRejected) {
  // A centre 30 px off among 24 images passes the global chi-square test but not its own: it is
  // still rejected (the global test alone lacks the power to see it).
  const SimulatedCell cell = make_cell(4, 77, 0.1, 0.1, 0.02, {OutlierSpec{OutlierSpec::Kind::pixel_offset, 30.0, 5}});
  const SolveProblem problem = solve_problem_from_session(cell.session);
  const SolveReport r = solve_workpiece_pose(problem, {});
  ASSERT_TRUE(r.ok()) << r.message;
  EXPECT_FALSE(r.observations[5].used);
  for (std::size_t k = 0; k < r.observations.size(); ++k) {
    if (k != 5) {
      EXPECT_TRUE(r.observations[k].used) << k;
    }
  }
}

TEST(Solver, GrossOutlierAmongSixImagesStaysRejected) {
  // One image per point, perturbed poses (where every image carries the geometry): a centre 30 px
  // off fails the global chi-square test, so its rejection stands.
  SimulationOptions o;
  o.seed = 4242;
  o.first_image_at_nominal = false;
  o.pose_variation_deg = 15.0;
  o.outliers = {OutlierSpec{OutlierSpec::Kind::pixel_offset, 30.0, 2}};
  const SimulatedCell cell = simulate_cell(paper_cell_geometry(), o);
  const SolveProblem problem = solve_problem_from_session(cell.session);
  const SolveReport r = solve_workpiece_pose(problem, {});
  ASSERT_TRUE(r.ok()) << r.message;
  EXPECT_FALSE(r.observations[2].used);
  for (std::size_t k = 0; k < r.observations.size(); ++k) {
    if (k != 2) {
      EXPECT_TRUE(r.observations[k].used) << k;
    }
  }
}
