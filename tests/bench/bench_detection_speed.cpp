// Full-frame detection time (Google Benchmark): one 2448 x 2050 Mono8 frame of the paper's camera
// with one target, the whole frame searched (no region of interest), OpenCV held to one thread so
// the figure is one core's. Target: median at most 6 ms.
//
//   bench_detection_speed --benchmark_repetitions=20 --benchmark_report_aggregates_only=true
#include <benchmark/benchmark.h>

#include <opencv2/core.hpp>

#include "cellalign/detection.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

namespace {

using namespace cellalign;

struct Case {
  RenderedFrame frame;
  DetectionOptions options;
};

// Rendered once per kind (rendering takes longer than detecting).
const Case& case_of(bool hole) {
  static const Case cases[2] = {
      [] {
        Case c;
        const RenderScene s = paper_ring_scene(220, 20, 35, {1500, 800}, 11);
        c.frame = render_frame(s);
        c.options.camera = s.camera;
        c.options.target = s.target;
        return c;
      }(),
      [] {
        Case c;
        const RenderScene s = paper_hole_scene(220, 20, 35, {900, 1200}, 12);
        c.frame = render_frame(s);
        c.options.camera = s.camera;
        c.options.target = s.target;
        c.options.plane_normal_camera = plane_normal_in_camera(s);
        return c;
      }()};
  return cases[hole ? 1 : 0];
}

void detect_full_frame(benchmark::State& state) {
  cv::setNumThreads(1);
  const Case& c = case_of(state.range(0) == 1);
  for (auto _ : state) {
    DetectionReport r = detect_target(c.frame.image.view(), c.options);
    benchmark::DoNotOptimize(r);
    if (!r.ok()) state.SkipWithError("target not detected");
  }
  state.SetLabel(state.range(0) == 1 ? "hole, plane normal given" : "ring");
}

}  // namespace

BENCHMARK(detect_full_frame)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond)->MinTime(2.0);
BENCHMARK_MAIN();
