// The simulated paper cell with drilled holes as locating points, shared by the hole-correction
// tests: 6 points x 2 images, robot and pixel noise off (the solve's error then comes from the
// detected centres alone), every frame rendered with the holes tilted kHoleTiltDeg from the
// point's nominal view. Ground truth: SimulatedCell::true_pixel and base_from_workpiece.
#pragma once
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/simulation.hpp"

#include <vector>

namespace cellalign::testing {

constexpr double kHoleTiltDeg = 20.0;

struct HoleCell {
  SimulatedCell sim;
  std::vector<GreyImage> frames;  // per observation
  TargetModel hole;
};

// Rendered once per test process (about 2 s).
inline const HoleCell& hole_cell() {
  static const HoleCell c = [] {
    HoleCell h;
    SimulationOptions so;
    so.images_per_point = 2;
    so.pixel_sigma_px = 0.0;
    so.robot_position_sigma_mm = 0.0;
    so.robot_orientation_sigma_deg = 0.0;
    so.seed = 5;
    h.sim = simulate_cell(paper_cell_geometry(), so);
    h.hole = paper_hole_scene(220, 0, 0, Eigen::Vector2d(1200, 1000), 1).target;
    for (std::size_t k = 0; k < h.sim.session.observations.size(); ++k) {
      RenderScene scene = render_scene_for_observation(h.sim, k, h.hole, kHoleTiltDeg);
      scene.blur_sigma_px = 1.0;
      scene.noise_grey = 2.0;
      h.frames.push_back(render_frame(scene).image);
    }
    return h;
  }();
  return c;
}

}  // namespace cellalign::testing
