// Renders synthetic frames with exact ground truth: a ring target or a drilled hole on a
// textured metal plane, seen through the project's camera model (pinhole + Brown–Conrady),
// supersampled for exact anti-aliasing, with defocus blur, sensor noise and uneven light.
// Tests, benchmarks and the simulated cell all render their frames with this.
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/image.hpp"
#include "cellalign/target.hpp"

#include <cstdint>
#include <vector>

namespace cellalign {

struct RenderScene {
  CameraModel camera;
  // The target frame: circle centre at the origin, plate surface z = 0, normal +z towards the
  // camera side (the camera sees the plate from z > 0).
  Transform camera_from_target = Transform::Identity();
  TargetModel target;
  double blur_sigma_px = 1.0;      // Gaussian defocus blur
  double noise_grey = 2.0;         // sensor noise sigma, grey levels of 8 bit
  double light_gradient = 0.3;     // relative brightness change across the frame (uneven light)
  double background_grey = 170.0;  // mean plate brightness, 8-bit scale
  double target_dark_grey = 30.0;  // printed black / the dark bore
  double target_light_grey = 230.0;
  bool texture = true;             // brushed-metal texture on the plate
  int supersample = 4;             // samples per pixel per axis near edges
  int bytes_per_pixel = 1;         // 1: Mono8; 2: 16-bit (values scaled to 0..65535)
  std::uint64_t seed = 1;
  // Extra circles (other holes, rivets) and line scratches to test rejection, target frame mm.
  struct Circle { double x = 0, y = 0, radius = 1, grey = 40; };
  struct Scratch { double x0 = 0, y0 = 0, x1 = 0, y1 = 0, width = 0.05, grey = 90; };
  std::vector<Circle> distractor_circles;
  std::vector<Scratch> scratches;
  // Further drilled holes through the plate (a plate of holes for the hand-eye): centre on the
  // surface z = 0 and radius, target frame mm. Each goes through the target's plate thickness
  // and images like the target hole (void and wall greys of its polarity). Overlapping bores (or a
  // bore over the drawn target hole) are refused.
  struct Bore { double x = 0, y = 0, radius = 1; };
  std::vector<Bore> bores;
  bool draw_target = true;
};

struct RenderedFrame {
  GreyImage image;
  Eigen::Vector2d true_centre_px = Eigen::Vector2d::Zero();  // projection of the circle centre (distorted)
  bool centre_in_view = false;
};

// Throws std::invalid_argument for an unusable scene (bad camera, target behind the camera).
RenderedFrame render_frame(const RenderScene& scene);

}  // namespace cellalign
