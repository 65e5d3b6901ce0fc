// A simulated alignment cell: ground truth for tests, benchmarks and the demo.
//
// The robot takes a flange pose near a nominal capture pose per locating point, the camera
// (hand-eye camera_from_flange) sees the point at a pixel spread over the image, and the
// reported data carry the noise of a real cell: the detector's pixel noise and the robot's
// absolute positioning error (the reported pose differs from the true one by a small rigid
// perturbation, isotropic in position and in orientation).
#pragma once

#include "cellalign/camera_model.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/render.hpp"
#include "cellalign/session.hpp"

#include <cstdint>
#include <string>
#include <vector>

namespace cellalign {

struct CellGeometry {
  CameraModel camera;
  Transform camera_from_flange = Transform::Identity();
  std::vector<LocatingPoint> points;
  Transform base_from_workpiece = Transform::Identity();  // the ground truth
  std::vector<KukaPose> nominal_flange_poses;             // one per point: a pose that sees it
  double working_distance_mm = 220.0;
};

// The paper's cell: Table 1 points, Table 4 flange poses (pose 6 with y = -1338.22), its K and
// distortion, the TRITOP reference frame as ground truth, and a hand-eye chosen so that those
// poses see their points at the paper's working distance (see docs/simulation.md).
// Throws only std::bad_alloc.
CellGeometry paper_cell_geometry();

struct OutlierSpec {
  enum class Kind { label_swap, pixel_offset };
  Kind kind = Kind::pixel_offset;
  double offset_px = 30.0;  // pixel_offset only: the centre moves this far in a random direction
  int observation = -1;     // which observation (0-based); -1 picks one at random
};

struct SimulationOptions {
  int images_per_point = 1;
  double pixel_sigma_px = 0.1;
  double robot_position_sigma_mm = 0.10;      // per axis
  double robot_orientation_sigma_deg = 0.02;  // per axis
  double pose_variation_deg = 6.0;            // tilt of extra images away from the nominal pose
  double depth_variation_mm = 10.0;           // working distance varies by up to this much
  double image_margin = 0.1;                  // targets land inside the image less this fraction
  bool first_image_at_nominal = true;         // image 1 of each point is at the nominal orientation
  std::vector<OutlierSpec> outliers;
  std::uint64_t seed = 1;
};

struct SimulatedCell {
  Session session;                              // what the solver gets (reported poses, noisy pixels)
  Transform base_from_workpiece;                // ground truth
  std::vector<Transform> true_base_from_flange; // per observation
  std::vector<Eigen::Vector2d> true_pixel;      // per observation, before noise and outliers
  std::vector<int> outlier_of_observation;      // -1, or the index into options.outliers
};

// Throws std::invalid_argument for unusable options (no points, images_per_point < 1, an
// outlier index out of range or used twice, a point that falls outside the image).
SimulatedCell simulate_cell(const CellGeometry& geometry, const SimulationOptions& options);

// Geometry from a JSON document: camera, hand_eye, locating_points as in the session contract,
// plus "base_from_workpiece" (4x4) and "nominal_flange_poses" ([{x,y,z,a,b,c}] per point) and
// optional "working_distance_mm". Throws FormatError.
CellGeometry parse_cell_geometry(const nlohmann::json& document);

// The scene the camera of observation k truly sees (true flange pose): the target of its
// locating point, facing the camera of the point's first image, tilted by tilt_deg. Render it
// with render_frame; its true centre is cell.true_pixel[k]. Throws std::out_of_range for a bad k.
RenderScene render_scene_for_observation(const SimulatedCell& cell, std::size_t k, const TargetModel& target,
                                         double tilt_deg = 8.0);
// The surface normal of locating point `point` in those scenes (workpiece frame, unit; the side
// is not fixed): what a cell file gives as locating_points[i].normal. Throws std::out_of_range.
Eigen::Vector3d target_normal_in_workpiece(const SimulatedCell& cell, std::size_t point, double tilt_deg = 8.0);

// Ground truth as JSON (written beside the simulated session). Throws only std::bad_alloc.
nlohmann::json simulation_truth_to_json(const SimulatedCell& cell);

}  // namespace cellalign
