// Cost of writing and reading pose log lines (docs/pose-log.md).
//   build/tests/replay/bench_pose_log
#include <benchmark/benchmark.h>

#include <random>
#include <string>
#include <vector>

#include "cellalign/geometry.hpp"
#include "cellalign/pose_log.hpp"
#include "../unit/ordered_draws.hpp"

namespace {

using namespace cellalign;

std::vector<PoseSample> samples(std::size_t n) {
  std::mt19937_64 rng(1);
  std::uniform_real_distribution<double> pos(-3000.0, 3000.0);
  std::uniform_real_distribution<double> ang(-180.0, 180.0);
  std::uniform_real_distribution<double> tilt(-90.0, 90.0);
  std::vector<PoseSample> v(n);
  for (std::size_t i = 0; i < n; ++i) {
    v[i].host_time_ns = static_cast<HostTimeNs>(1'000'000'000 + 4'000'000 * i);
    v[i].sequence = i;
    v[i].position = cellalign::test::draw3(pos, rng);
    const double c_deg = ang(rng);  // c first: ordered_draws.hpp says why
    const double b_deg = tilt(rng);
    const double a_deg = ang(rng);
    v[i].orientation = Eigen::Quaterniond(rotation_from_kuka_abc(a_deg, b_deg, c_deg));
  }
  return v;
}

void BM_FormatLine(benchmark::State& state) {
  const auto v = samples(1024);
  char buffer[kPoseLogMaxLineBytes];
  std::size_t i = 0;
  std::size_t bytes = 0;
  for (auto _ : state) {
    bytes += format_pose_log_line(v[i++ & 1023], buffer, sizeof buffer);
    benchmark::DoNotOptimize(buffer);
  }
  state.SetBytesProcessed(static_cast<std::int64_t>(bytes));
}
BENCHMARK(BM_FormatLine);

void BM_ParseLog(benchmark::State& state) {
  const auto v = samples(static_cast<std::size_t>(state.range(0)));
  std::string text;
  for (const auto& s : v) text += format_pose_log_line(s);
  for (auto _ : state) {
    const PoseLogReport r = parse_pose_log(text);
    benchmark::DoNotOptimize(r.samples.data());
  }
  state.SetItemsProcessed(state.iterations() * state.range(0));
  state.SetBytesProcessed(state.iterations() * static_cast<std::int64_t>(text.size()));
}
BENCHMARK(BM_ParseLog)->Arg(250)->Arg(10000);

}  // namespace

BENCHMARK_MAIN();
