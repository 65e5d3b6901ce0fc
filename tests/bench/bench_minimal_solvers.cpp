// Timing of the minimal solvers: one gP3P call on cell-like data, one paper linear solve with 6 and
// 24 observations. Inputs are generated up front and cycled through, so the numbers are of the
// solvers alone and not of one lucky configuration.
#include "cellalign/minimal_solvers.hpp"

#include <benchmark/benchmark.h>

#include <array>
#include <cstddef>
#include <random>
#include <vector>

namespace {

using cellalign::Ray;
using cellalign::Transform;
using Eigen::Vector3d;

constexpr std::size_t kNumInputs = 256;

double uniform(std::mt19937_64& rng, double lo, double hi) {
  return std::uniform_real_distribution<double>(lo, hi)(rng);
}

Vector3d uniform_vector(std::mt19937_64& rng, const Vector3d& half) {
  return {uniform(rng, -half.x(), half.x()), uniform(rng, -half.y(), half.y()), uniform(rng, -half.z(), half.z())};
}

// Within max_angle of `axis`.
Vector3d tilted(std::mt19937_64& rng, const Vector3d& axis, double max_angle) {
  const Vector3d swing = Eigen::AngleAxisd(uniform(rng, -cellalign::kPi, cellalign::kPi), axis) * axis.unitOrthogonal();
  return Eigen::AngleAxisd(uniform(rng, 0.0, max_angle), swing) * axis;
}

Transform random_cell_pose(std::mt19937_64& rng) {
  const Eigen::Matrix3d r =
      Eigen::AngleAxisd(uniform(rng, -cellalign::kPi, cellalign::kPi), Vector3d::UnitZ()).toRotationMatrix() *
      Eigen::AngleAxisd(uniform(rng, -0.2, 0.2), Vector3d::UnitX()).toRotationMatrix();
  return cellalign::make_transform(r, Vector3d(uniform(rng, 1200, 2000), uniform(rng, -600, 600), uniform(rng, 0, 800)));
}

struct Gp3pInput {
  std::array<Ray, 3> rays;
  std::array<Vector3d, 3> points;
};

// Points spread over ~1 m, each seen from ~220 mm with the camera within 30 degrees of the
// workpiece normal (as in the unit tests' cell geometry).
std::vector<Gp3pInput> cell_inputs() {
  std::mt19937_64 rng(1);
  std::vector<Gp3pInput> inputs(kNumInputs);
  for (Gp3pInput& in : inputs) {
    const Transform truth = random_cell_pose(rng);
    for (;;) {
      for (auto& p : in.points) p = uniform_vector(rng, Vector3d(500, 400, 100));
      if ((in.points[1] - in.points[0]).norm() > 300 && (in.points[2] - in.points[0]).norm() > 300 &&
          (in.points[2] - in.points[1]).norm() > 300)
        break;
    }
    for (int k = 0; k < 3; ++k) {
      const Vector3d view = truth.linear() * tilted(rng, -Vector3d::UnitZ(), cellalign::deg_to_rad(30.0));
      in.rays[k] = {truth * in.points[k] - uniform(rng, 200, 240) * view, view};
    }
  }
  return inputs;
}

void BM_GeneralizedP3P_Cell(benchmark::State& state) {
  const std::vector<Gp3pInput> inputs = cell_inputs();
  std::array<Transform, 8> solutions;
  std::size_t i = 0;
  long total = 0;
  for (auto _ : state) {
    const Gp3pInput& in = inputs[i++ % kNumInputs];
    total += cellalign::solve_generalized_p3p(in.rays, in.points, solutions);
    benchmark::DoNotOptimize(solutions);
  }
  state.counters["solutions"] = benchmark::Counter(static_cast<double>(total), benchmark::Counter::kAvgIterations);
}
BENCHMARK(BM_GeneralizedP3P_Cell);

// Observations of the paper's linear method: M = K * camera_from_flange * flange_from_base,
// images_per_point images of 6 points.
std::vector<std::vector<cellalign::PaperLinearObservation>> paper_inputs(int images_per_point) {
  std::mt19937_64 rng(2);
  Eigen::Matrix3d k;
  k << 7060, 0, 1203, 0, 7060, 1071, 0, 0, 1;
  const Transform camera_from_flange =
      cellalign::make_transform(cellalign::rotation_from_kuka_abc(90.5, -0.7, 179.2), Vector3d(-32.0, 81.0, 118.0));
  std::vector<std::vector<cellalign::PaperLinearObservation>> inputs(kNumInputs);
  for (auto& observations : inputs) {
    const Transform truth = random_cell_pose(rng);
    for (int p = 0; p < 6; ++p) {
      const Vector3d point = uniform_vector(rng, Vector3d(500, 400, 150));
      const Vector3d x = truth * point;
      for (int i = 0; i < images_per_point; ++i) {
        const Vector3d axis = truth.linear() * tilted(rng, -Vector3d::UnitZ(), cellalign::deg_to_rad(20.0));
        Eigen::Matrix3d base_r_camera;
        base_r_camera.col(2) = axis;
        base_r_camera.col(0) = axis.unitOrthogonal();
        base_r_camera.col(1) = axis.cross(base_r_camera.col(0));
        const Transform base_from_flange =
            cellalign::make_transform(base_r_camera, x - 220.0 * axis) * camera_from_flange;
        cellalign::PaperLinearObservation obs;
        obs.projection = k * (camera_from_flange * base_from_flange.inverse()).matrix().topRows<3>();
        obs.pixel = (obs.projection * x.homogeneous()).hnormalized();
        obs.point = point;
        observations.push_back(obs);
      }
    }
  }
  return inputs;
}

void BM_PaperLinear(benchmark::State& state) {
  const auto inputs = paper_inputs(static_cast<int>(state.range(0)) / 6);
  std::size_t i = 0;
  for (auto _ : state) {
    auto result = cellalign::solve_paper_linear(inputs[i++ % kNumInputs]);
    benchmark::DoNotOptimize(result);
  }
}
BENCHMARK(BM_PaperLinear)->Arg(6)->Arg(24);

}  // namespace

BENCHMARK_MAIN();
