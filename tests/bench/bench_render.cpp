#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <benchmark/benchmark.h>

#include <cstdint>

namespace {

using cellalign::RenderScene;

// A full 2448 x 2050 Mono8 frame of the paper's ring target, tilted, with every effect on.
void BM_RenderRingFullFrameMono8(benchmark::State& state) {
  RenderScene scene = cellalign::paper_ring_scene(220.0, 20.0, 35.0, Eigen::Vector2d(1300.0, 950.0), 1);
  scene.supersample = static_cast<int>(state.range(0));
  // The first frame builds the camera's cached ray grid; time the steady state.
  benchmark::DoNotOptimize(cellalign::render_frame(scene));
  std::uint64_t seed = 1;
  for (auto _ : state) {
    scene.seed = ++seed;
    cellalign::RenderedFrame frame = cellalign::render_frame(scene);
    benchmark::DoNotOptimize(frame.image.pixels.data());
  }
  state.SetItemsProcessed(state.iterations() * 2448 * 2050);
}
BENCHMARK(BM_RenderRingFullFrameMono8)->Arg(4)->Arg(8)->Unit(benchmark::kMillisecond);

void BM_RenderHoleFullFrameMono8(benchmark::State& state) {
  RenderScene scene = cellalign::paper_hole_scene(220.0, 30.0, 200.0, Eigen::Vector2d(1000.0, 1100.0), 1);
  benchmark::DoNotOptimize(cellalign::render_frame(scene));
  for (auto _ : state) {
    cellalign::RenderedFrame frame = cellalign::render_frame(scene);
    benchmark::DoNotOptimize(frame.image.pixels.data());
  }
}
BENCHMARK(BM_RenderHoleFullFrameMono8)->Unit(benchmark::kMillisecond);

}  // namespace

BENCHMARK_MAIN();
