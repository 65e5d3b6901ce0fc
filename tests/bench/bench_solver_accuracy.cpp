// Accuracy benchmark of the self-positioning solve on the simulated paper cell: the robust
// method and the paper's pipeline on the same data in the same run, with the bars of the solver
// issue checked and printed. Usage: bench_solver_accuracy [trials=200] [seed=1] [--tolerate ID]...
// The ctest runs 5000 trials: at 200 the medians scatter by 1 to 2 %, more than some margins.
// Exit code 0 when every bar is met (or named with --tolerate, printed as FAIL (tolerated)).
#include "cellalign/simulation.hpp"
#include "cellalign/solver.hpp"

#include <Eigen/Cholesky>
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <utility>
#include <vector>

using namespace cellalign;

namespace {

struct TrialError {
  bool solved = false;
  double rotation_deg = 0, translation_mm = 0, point_rms_mm = 0;
  int covered = 0, points = 0;  // true point error within predicted 3 sigma
  double mahalanobis2 = 0.0;    // sum over points of e^T Cov^-1 e (chi-square, 3 dof, if calibrated)
  bool flagged_outlier = false;
};

TrialError evaluate(const SimulatedCell& cell, const SolveProblem& problem, const SolveReport& r) {
  TrialError e;
  if (!r.ok()) return e;
  e.solved = true;
  e.rotation_deg = rad_to_deg(rotation_angle_between(r.base_from_workpiece.linear(), cell.base_from_workpiece.linear()));
  e.translation_mm = (r.base_from_workpiece.translation() - cell.base_from_workpiece.translation()).norm();
  double sum = 0;
  for (std::size_t i = 0; i < problem.points.size(); ++i) {
    const double d = (r.base_from_workpiece * problem.points[i] - cell.base_from_workpiece * problem.points[i]).norm();
    sum += d * d;
    ++e.points;
    e.covered += d <= r.points[i].three_sigma_mm ? 1 : 0;
    const Eigen::Vector3d err = r.base_from_workpiece * problem.points[i] - cell.base_from_workpiece * problem.points[i];
    e.mahalanobis2 += err.dot(r.points[i].covariance.ldlt().solve(err));
  }
  e.point_rms_mm = std::sqrt(sum / static_cast<double>(problem.points.size()));
  for (std::size_t k = 0; k < r.observations.size(); ++k)
    if (cell.outlier_of_observation[k] >= 0 && !r.observations[k].used) e.flagged_outlier = true;
  return e;
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

bool wrong_branch(const TrialError& e) { return !e.solved || e.rotation_deg > 1.0; }

CellGeometry subset(const CellGeometry& g, const std::vector<std::size_t>& keep) {
  CellGeometry s = g;
  s.points.clear();
  s.nominal_flange_poses.clear();
  for (std::size_t i : keep) {
    s.points.push_back(g.points[i]);
    s.nominal_flange_poses.push_back(g.nominal_flange_poses[i]);
  }
  return s;
}

// The simulation seed of trial i of one scenario. Each (seed, scenario, trial) gets its own
// stream, so runs with different seeds share no trial (seed + i made seeds 1 and 2 share all
// but one) and the scenarios of one run are independent of each other.
std::uint64_t trial_seed(std::uint64_t seed0, std::uint64_t scenario, int trial) {
  return (seed0 << 32) | (scenario << 24) | static_cast<std::uint64_t>(trial);
}

SolveOptions options_for(SolveMethod m, std::optional<double> trim = {}) {
  SolveOptions o;
  o.method = m;
  o.trim_keep_fraction = trim;
  return o;
}

// The paper's pipeline with the other reading of its trim: all images sorted in one list.
SolveOptions paper_trim_of_one_list() {
  SolveOptions o = options_for(SolveMethod::paper);
  o.trim_scope = SolveOptions::TrimScope::global;
  return o;
}

struct Run {
  std::vector<TrialError> errors;
};

int failures = 0;
int tolerated = 0;
std::vector<std::string> tolerate;
void bar(const char* id, bool ok, const char* what) {
  const bool excused = !ok && std::find(tolerate.begin(), tolerate.end(), id) != tolerate.end();
  std::printf("  [%s] %-14s %s\n", ok ? "PASS" : excused ? "FAIL (tolerated)" : "FAIL", id, what);
  failures += ok || excused ? 0 : 1;
  tolerated += excused ? 1 : 0;
}

}  // namespace

int main(int argc, char** argv) {
  std::vector<std::string> positional;
  for (int i = 1; i < argc; ++i) {
    if (std::string(argv[i]) == "--tolerate" && i + 1 < argc) {
      tolerate.emplace_back(argv[++i]);
    } else {
      positional.emplace_back(argv[i]);
    }
  }
  const int trials = !positional.empty() ? std::atoi(positional[0].c_str()) : 200;
  const std::uint64_t seed0 = positional.size() > 1 ? std::strtoull(positional[1].c_str(), nullptr, 10) : 1;
  if (trials < 1 || trials >= (1 << 24) || seed0 >= (std::uint64_t{1} << 32)) {
    std::fprintf(stderr, "bench_solver_accuracy: trials must be 1 to 16777215 and seed below 2^32 (got %s, %s)\n",
                 !positional.empty() ? positional[0].c_str() : "200", positional.size() > 1 ? positional[1].c_str() : "1");
    return 2;
  }
  const CellGeometry paper = paper_cell_geometry();
  std::printf("Simulated paper cell: pixel 0.1 px, robot 0.10 mm and 0.02 deg per axis, %d trials, seed %llu\n",
              trials, static_cast<unsigned long long>(seed0));
  std::printf("%-34s %-16s %8s %8s %9s %8s %8s\n", "scenario", "method", "solved", "wrong", "t med mm", "pt RMS", "cover3s");

  auto report_row = [](const char* scenario, const char* method, const std::vector<TrialError>& es) {
    int solved = 0, wrong = 0, covered = 0, points = 0;
    std::vector<double> t, p;
    for (const TrialError& e : es) {
      solved += e.solved;
      wrong += wrong_branch(e);
      if (!wrong_branch(e)) {
        t.push_back(e.translation_mm);
        p.push_back(e.point_rms_mm);
      }
      covered += e.covered;
      points += e.points;
    }
    std::printf("%-34s %-16s %8d %8d %9.3f %8.3f %7.1f%%\n", scenario, method, solved, wrong, median(t), median(p),
                points ? 100.0 * covered / points : 0.0);
  };

  // Robust and paper solves of `trials` simulated 6-image cells drawn with `so` (its seed set per
  // trial from seed stream `stream`).
  const auto six_image_trials = [&](int stream, SimulationOptions so) {
    std::pair<std::vector<TrialError>, std::vector<TrialError>> robust_paper;
    for (int i = 0; i < trials; ++i) {
      so.seed = trial_seed(seed0, stream, i);
      const SimulatedCell cell = simulate_cell(paper, so);
      const SolveProblem problem = solve_problem_from_session(cell.session);
      robust_paper.first.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, options_for(SolveMethod::robust))));
      robust_paper.second.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, options_for(SolveMethod::paper))));
    }
    return robust_paper;
  };

  // --- 6 images, one per point at the Table 4 poses.
  auto [r6, p6] = six_image_trials(0, SimulationOptions{});
  report_row("6 images", "robust", r6);
  report_row("6 images", "paper", p6);

  // --- 6 images, one per point, each capture pose tilted up to 15 degrees off the Table 4 pose
  // and its distance varied by 10 mm: where the paper's linear step lands on a wrong branch in
  // about 1 % of trials (measured 13 to 18 per 1000 over 6 to 35 degrees).
  SimulationOptions perturbed;
  perturbed.first_image_at_nominal = false;
  perturbed.pose_variation_deg = 15.0;
  auto [r6v, p6v] = six_image_trials(4, perturbed);
  report_row("6 images, poses perturbed 15 deg", "robust", r6v);
  report_row("6 images, poses perturbed 15 deg", "paper", p6v);

  // --- 24 images, 4 per point at varied poses.
  std::vector<TrialError> r24, p24t, p24, p24r, p24g;
  for (int i = 0; i < trials; ++i) {
    SimulationOptions so;
    so.seed = trial_seed(seed0, 1, i);
    so.images_per_point = 4;
    const SimulatedCell cell = simulate_cell(paper, so);
    const SolveProblem problem = solve_problem_from_session(cell.session);
    r24.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, options_for(SolveMethod::robust))));
    p24t.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, options_for(SolveMethod::paper))));
    p24.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, options_for(SolveMethod::paper, 1.0))));
    SolveOptions by_residual = options_for(SolveMethod::paper);
    by_residual.trim_score = SolveOptions::TrimScore::reprojection;
    p24r.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, by_residual)));
    p24g.push_back(evaluate(cell, problem, solve_workpiece_pose(problem, paper_trim_of_one_list())));
  }
  report_row("24 images", "robust", r24);
  report_row("24 images", "paper 80% trim", p24t);
  report_row("24 images", "paper no trim", p24);
  report_row("24 images", "paper trim (px)", p24r);
  report_row("24 images", "paper trim/all", p24g);

  // --- one gross outlier among 24.
  struct OutlierCase {
    const char* name;
    OutlierSpec spec;
  };
  const OutlierCase cases[] = {{"24 images + swapped label", {OutlierSpec::Kind::label_swap, 0, -1}},
                               {"24 images + centre 30 px off", {OutlierSpec::Kind::pixel_offset, 30, -1}},
                               {"24 images + centre 100 px off", {OutlierSpec::Kind::pixel_offset, 100, -1}}};
  std::vector<std::pair<int, int>> outlier_stats;  // within bound, flagged
  std::vector<int> paper_outlier_bad;
  for (const OutlierCase& c : cases) {
    std::vector<TrialError> ro, po, pg;
    int within = 0, flagged = 0, paper_bad = 0, global_bad = 0;
    for (int i = 0; i < trials; ++i) {
      SimulationOptions so;
      so.seed = trial_seed(seed0, 2, i);
      so.images_per_point = 4;
      const SimulatedCell clean = simulate_cell(paper, so);
      so.outliers = {c.spec};
      const SimulatedCell dirty = simulate_cell(paper, so);
      const SolveProblem pc = solve_problem_from_session(clean.session);
      const SolveProblem pd = solve_problem_from_session(dirty.session);
      const TrialError ec = evaluate(clean, pc, solve_workpiece_pose(pc, options_for(SolveMethod::robust)));
      const TrialError ed = evaluate(dirty, pd, solve_workpiece_pose(pd, options_for(SolveMethod::robust)));
      const TrialError ep = evaluate(dirty, pd, solve_workpiece_pose(pd, options_for(SolveMethod::paper)));
      const TrialError eg = evaluate(dirty, pd, solve_workpiece_pose(pd, paper_trim_of_one_list()));
      // The outlier bar: solved, and the point error within 1.25x + 0.1 mm of the clean trial's.
      const auto near_clean = [&ec](const TrialError& e) {
        return e.solved && ec.solved && e.point_rms_mm <= 1.25 * ec.point_rms_mm + 0.1;
      };
      ro.push_back(ed);
      po.push_back(ep);
      pg.push_back(eg);
      within += near_clean(ed);
      flagged += ed.flagged_outlier;
      paper_bad += !near_clean(ep);
      global_bad += !near_clean(eg);
    }
    report_row(c.name, "robust", ro);
    report_row(c.name, "paper 80% trim", po);
    report_row(c.name, "paper trim/all", pg);
    std::printf("%-34s %-16s within 1.25x+0.1mm of clean: %.1f%%, outlier flagged: %.1f%% (paper outside: %.1f%%, one-list trim %.1f%%)\n",
                "", "robust", 100.0 * within / trials, 100.0 * flagged / trials, 100.0 * paper_bad / trials,
                100.0 * global_bad / trials);
    outlier_stats.emplace_back(within, flagged);
    paper_outlier_bad.push_back(paper_bad);
  }

  // --- minimal data.
  std::vector<TrialError> m4, m3;
  const CellGeometry four = subset(paper, {0, 1, 4, 5});
  const CellGeometry three = subset(paper, {0, 3, 4});
  for (int i = 0; i < trials; ++i) {
    SimulationOptions so;
    so.seed = trial_seed(seed0, 3, i);
    const SimulatedCell c4 = simulate_cell(four, so);
    const SolveProblem q4 = solve_problem_from_session(c4.session);
    m4.push_back(evaluate(c4, q4, solve_workpiece_pose(q4, options_for(SolveMethod::robust))));
    so.images_per_point = 4;
    const SimulatedCell c3 = simulate_cell(three, so);
    const SolveProblem q3 = solve_problem_from_session(c3.session);
    m3.push_back(evaluate(c3, q3, solve_workpiece_pose(q3, options_for(SolveMethod::robust))));
  }
  report_row("4 points x 1 image (P1 P2 P5 P6)", "robust", m4);
  report_row("3 points x 4 images (P1 P4 P5)", "robust", m3);

  // --- bars.
  std::printf("\nBars:\n");
  auto count_wrong = [](const std::vector<TrialError>& es) {
    return static_cast<int>(std::count_if(es.begin(), es.end(), wrong_branch));
  };
  bar("6-branch", count_wrong(r6) == 0, "6 images: no flipped or wrong-branch robust solution");
  {
    char what[200];
    std::snprintf(what, sizeof what,
                  "6 images, poses perturbed: no wrong-branch robust solution (robust %d, paper %d of %d = %.2f %%)",
                  count_wrong(r6v), count_wrong(p6v), trials, 100.0 * count_wrong(p6v) / trials);
    // Seed 1 once had 1 of 5000 wrong here (trial 3612: one good image rejected, the other five
    // solved 3.4 degrees off); the global model test of the outlier stage (solver.cpp,
    // keep_all_when_globally_consistent) keeps such an image.
    bar("6-perturbed", count_wrong(r6v) == 0, what);
    // The case must exist: with no paper flip at all, the scenario would show nothing.
    bar("6-perturbed-case", trials < 500 || count_wrong(p6v) > 0, "6 images, poses perturbed: the paper's pipeline does flip here");
  }
  {
    std::vector<double> rr, pp;
    for (int i = 0; i < trials; ++i)
      if (!wrong_branch(p6[static_cast<std::size_t>(i)])) {
        rr.push_back(r6[static_cast<std::size_t>(i)].point_rms_mm);
        pp.push_back(p6[static_cast<std::size_t>(i)].point_rms_mm);
      }
    const double ratio = median(rr) / median(pp);
    std::printf("  6 images: robust/paper point RMS on paper-correct trials (%zu) = %.3f; paper wrong branch %d/%d\n",
                rr.size(), ratio, count_wrong(p6), trials);
    bar("6-rms", ratio <= 1.03, "6 images: point RMS within 3 % of the paper pipeline's where it converged correctly");
  }
  {
    auto med = [](const std::vector<TrialError>& es, bool point) {
      std::vector<double> v;
      for (const TrialError& e : es)
        if (!wrong_branch(e)) v.push_back(point ? e.point_rms_mm : e.translation_mm);
      return median(v);
    };
    const double rp = med(r24, true), rt = med(r24, false);
    std::printf("  24 images: point RMS robust %.3f / paper trim %.3f / no trim %.3f; t %.3f / %.3f / %.3f mm\n", rp,
                med(p24t, true), med(p24, true), rt, med(p24t, false), med(p24, false));
    std::printf("  24 images: robust / paper trim %.3f (point RMS), %.3f (t); against the one-list trim %.3f, %.3f\n",
                rp / med(p24t, true), rt / med(p24t, false), rp / med(p24g, true), rt / med(p24g, false));
    bar("24-vs-trim", rp <= 0.85 * med(p24t, true) && rt <= 0.85 * med(p24t, false),
        "24 images: point RMS and translation >= 15 % lower than the paper with its 80 % trim");
    // Without outliers both are (near) maximum-likelihood estimates of the same data. The robust
    // method pays for its outlier test: about 2.4 % of clean trials lose one good image to a
    // false alarm (1e-3 per observation), which raises its median by about 0.3 %; the medians of
    // 5000 trials scatter by about 0.3 % more. "No worse" allows 1 %.
    bar("24-vs-notrim", rp <= 1.01 * med(p24, true) && rt <= 1.01 * med(p24, false),
        "24 images: no worse than the paper without the trim (medians within 1 %)");
  }
  for (std::size_t c = 0; c < outlier_stats.size(); ++c) {
    char what[160];
    std::snprintf(what, sizeof what, "%s: >= 99 %% within 1.25x + 0.1 mm of the clean trial (%.1f %%) and flagged (%.1f %%)",
                  cases[c].name, 100.0 * outlier_stats[c].first / trials, 100.0 * outlier_stats[c].second / trials);
    const char* ids[] = {"outlier-swap", "outlier-30px", "outlier-100px"};
    bar(ids[c], outlier_stats[c].first >= 0.99 * trials && outlier_stats[c].second >= 0.99 * trials, what);
  }
  {
    const int ok4 = trials - count_wrong(m4), ok3 = trials - count_wrong(m3);
    char what[120];
    std::snprintf(what, sizeof what, "4 points x 1 image solved correctly in >= 99 %% (%.1f %%)", 100.0 * ok4 / trials);
    bar("minimal-4x1", ok4 >= 0.99 * trials, what);
    std::snprintf(what, sizeof what, "3 points x 4 images solved correctly in >= 98 %% (%.1f %%)", 100.0 * ok3 / trials);
    bar("minimal-3x4", ok3 >= 0.98 * trials, what);
  }
  {
    // Calibration, sharper than coverage: the mean squared Mahalanobis distance of the true point
    // errors is 3 (chi-square, 3 dof) when the covariance is right; 15 % allows the sampling
    // scatter of 200 trials of correlated points.
    for (const auto& [name, es] : {std::pair{"6 images", &r6}, std::pair{"24 images", &r24}}) {
      double sum = 0;
      int n = 0;
      for (const TrialError& e : *es) {
        sum += e.mahalanobis2;
        n += e.points;
      }
      char what[160];
      std::snprintf(what, sizeof what, "calibration %s: mean squared Mahalanobis point error %.2f (3 expected, 2.55..3.45)",
                    name, sum / std::max(n, 1));
      bar(std::string("calib-").append(name[0] == '6' ? "6" : "24").c_str(), sum / n >= 2.55 && sum / n <= 3.45, what);
    }
    int covered = 0, points = 0;
    for (const auto* es : {&r6, &r24, &m4, &m3})
      for (const TrialError& e : *es) {
        covered += e.covered;
        points += e.points;
      }
    const double f = 100.0 * covered / std::max(points, 1);
    char what[120];
    std::snprintf(what, sizeof what, "uncertainty: true point error within predicted 3 sigma in 98-100 %% (%.2f %%)", f);
    bar("coverage", f >= 98.0 && f <= 100.0, what);
  }
  std::printf("\n%d bar(s) failed, %d failed but tolerated\n", failures, tolerated);
  return failures == 0 ? 0 : 1;
}
