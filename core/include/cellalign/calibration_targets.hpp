// Synthetic images of calibration targets with exact ground truth, through the project's camera
// model (pinhole + Brown–Conrady): chessboards and circle grids for the intrinsics, and a hole
// plate on the flange for the hand-eye. Each pixel is integrated over a supersampled grid whose
// plane coordinates come from exact rays at the pixel corners (distortion is smooth on that
// scale), then blurred and given sensor noise. Pixel (u, v) is centred at integer coordinates.
#pragma once

#include "cellalign/calibration.hpp"
#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/image.hpp"

#include <cstdint>
#include <vector>

namespace cellalign {

struct BoardRenderScene {
  CameraModel camera;
  Transform camera_from_board = Transform::Identity();  // board frame as calibration.hpp defines it
  BoardModel board;
  double margin_mm = -1.0;              // white border beyond the pattern; < 0: one pitch
  double circle_radius_fraction = 0.3;  // circle radius / pitch (circle grids)
  double dark_grey = 30.0, light_grey = 220.0, background_grey = 90.0;
  double blur_sigma_px = 0.7;
  double noise_grey = 1.5;
  int supersample = 4;
  std::uint64_t seed = 1;
};

struct RenderedBoard {
  GreyImage image;
  std::vector<Eigen::Vector2d> true_points_px;  // board_points order, distorted pixels
  bool all_in_view = false;                     // every point projects inside the frame
};

// Throws std::invalid_argument for an unusable scene (bad camera or board, board behind the camera).
RenderedBoard render_board(const BoardRenderScene& scene);

// The paper's full-size camera (2448 x 2050) looking at `board`: the centre of the board's
// points at `centre_camera_mm` (camera frame), the board tilted by `tilt_x_deg` about the
// camera's x axis, then `tilt_y_deg` about its y axis. Throws only bad_alloc.
BoardRenderScene paper_board_scene(const BoardModel& board, const Eigen::Vector3d& centre_camera_mm, double tilt_x_deg,
                                   double tilt_y_deg, std::uint64_t seed);

struct PlateRenderScene {
  CameraModel camera;
  Transform camera_from_flange = Transform::Identity();
  std::vector<Eigen::Vector3d> holes_flange;                // centres, flange frame, mm
  Eigen::Vector3d normal_flange = Eigen::Vector3d::UnitZ(); // plate normal, flange frame
  double hole_radius_mm = 1.0;                              // each hole: a dark disc in the plate
  double dark_grey = 35.0, plate_grey = 190.0;
  double blur_sigma_px = 1.0;
  double noise_grey = 2.0;
  int supersample = 4;
  std::uint64_t seed = 1;
};

struct RenderedPlate {
  GreyImage image;
  std::vector<Eigen::Vector2d> true_centres_px;  // projections of the hole centres
};

// Each disc lies in the plane through its own centre with the plate's normal, so centres that
// are not exactly coplanar (Table 2) stay exact. Throws std::invalid_argument for an unusable scene.
RenderedPlate render_plate(const PlateRenderScene& scene);

// A plate of drilled through-holes on the flange, rendered by the hole renderer (render.hpp:
// textured metal, bore walls, uneven light), as the plate hand-eye sees it in a real cell.
struct DrilledPlateScene {
  CameraModel camera;
  Transform camera_from_flange = Transform::Identity();
  std::vector<Eigen::Vector3d> holes_flange;  // centres on the plate surface, flange frame, mm
  double hole_radius_mm = 1.0;
  double plate_thickness_mm = 1.5;
  double blur_sigma_px = 1.0;
  double noise_grey = 2.0;
  bool texture = true;
  std::uint64_t seed = 1;
};

struct RenderedDrilledPlate {
  GreyImage image;
  // The plate is flat: the given centres moved onto their best-fit plane, which is what was
  // drawn and is the ground truth (the plate model for a test), in the given order.
  std::vector<Eigen::Vector3d> holes_flange;
  Eigen::Vector3d normal_flange = Eigen::Vector3d::UnitZ();  // the plate's normal, towards the camera
  double max_off_plane_mm = 0.0;                             // how far a given centre lay off it
  std::vector<Eigen::Vector2d> true_centres_px;              // projections of holes_flange
};

// Throws std::invalid_argument for an unusable scene (fewer than 3 holes, holes on a line, the
// plate behind the camera or seen edge-on, a bad camera).
RenderedDrilledPlate render_drilled_plate(const DrilledPlateScene& scene);

}  // namespace cellalign
