// Time per solve (robust estimator + Ceres refinement + covariance), one core, on the simulated
// paper cell. Targets: <= 100 us for 6 images, <= 250 us for 24.
#include "cellalign/simulation.hpp"
#include "cellalign/solver.hpp"

#include <benchmark/benchmark.h>

using namespace cellalign;

static void solve_bench(benchmark::State& state, SolveMethod method) {
  SimulationOptions so;
  so.images_per_point = static_cast<int>(state.range(0));
  so.seed = 42;
  const SimulatedCell cell = simulate_cell(paper_cell_geometry(), so);
  const SolveProblem problem = solve_problem_from_session(cell.session);
  SolveOptions options;
  options.method = method;
  for (auto _ : state) {
    SolveReport r = solve_workpiece_pose(problem, options);
    benchmark::DoNotOptimize(r);
    if (!r.ok()) state.SkipWithError(r.message.c_str());
  }
  state.SetLabel(std::to_string(problem.observations.size()) + " images");
}

static void BM_SolveRobust(benchmark::State& state) { solve_bench(state, SolveMethod::robust); }
static void BM_SolvePaper(benchmark::State& state) { solve_bench(state, SolveMethod::paper); }
BENCHMARK(BM_SolveRobust)->Arg(1)->Arg(4)->Unit(benchmark::kMicrosecond);
BENCHMARK(BM_SolvePaper)->Arg(1)->Arg(4)->Unit(benchmark::kMicrosecond);

BENCHMARK_MAIN();
