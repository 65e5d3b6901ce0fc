#include "cellalign/simulation.hpp"

#include "cellalign/render_scenes.hpp"

#include <algorithm>
#include <cmath>
#include <random>
#include <stdexcept>

namespace cellalign {

CellGeometry paper_cell_geometry() {
  CellGeometry g;
  g.camera = paper_scene_camera();  // the paper's Zhang calibration

  // Table 1 (workpiece frame, mm).
  const double pts[6][3] = {{376.748, -1453.768, 432.573}, {668.369, -1432.380, 485.868},
                            {347.762, -1452.732, 979.239}, {679.321, -1421.106, 932.490},
                            {349.300, -1456.201, 1395.856}, {693.631, -1429.199, 1404.292}};
  for (int i = 0; i < 6; ++i)
    g.points.push_back({"P" + std::to_string(i + 1), Eigen::Vector3d(pts[i][0], pts[i][1], pts[i][2]), std::nullopt});

  // Table 4 (pose 6 with y = -1338.22: the paper prints the sign wrong).
  g.nominal_flange_poses = {{1059.33, -1170.31, 1173.08, -2.21, -1.85, 87.64},
                            {1012.76, -1349.55, 1452.22, -8.81, -8.57, 110.90},
                            {533.75, -1143.72, 1150.89, -3.12, -6.81, 89.25},
                            {581.64, -1320.48, 1432.41, -4.81, -6.87, 99.47},
                            {134.45, -1133.24, 1143.89, 1.09, 0.23, 88.05},
                            {102.64, -1338.22, 1495.01, 2.95, -5.64, 114.04}};

  // The TRITOP reference frame of the paper, printed to 3 digits: projected onto SO(3).
  Eigen::Matrix3d r;
  r << -0.0208, 0.0219, -0.999, -0.635, 0.772, 0.0296, 0.772, 0.635, -0.00156;
  g.base_from_workpiece = make_transform(nearest_rotation(r), Eigen::Vector3d(1543.204, -35.452, 1772.324));

  // Hand-eye. With the reference frame above, Table 4's poses put point i at flange coordinates
  // x in [-29, 19], y in [-44, -2], z in [204, 220] mm: the camera looks along flange +z. A camera
  // centre at flange (-5, -22, -8) sees all six at 212 to 228 mm (the paper's ~220 mm working
  // distance, 77 x 64 mm field at 7060 px focal length) and the Table 2 plate (z = 202.5) at
  // 210 mm. A small tilt (0.3 and -0.2 degrees) stands for the mounting error a real camera has.
  const Eigen::Matrix3d flange_from_camera_r =
      (Eigen::AngleAxisd(deg_to_rad(0.3), Eigen::Vector3d::UnitX()) *
       Eigen::AngleAxisd(deg_to_rad(-0.2), Eigen::Vector3d::UnitY()))
          .toRotationMatrix();
  g.camera_from_flange = make_transform(flange_from_camera_r, Eigen::Vector3d(-5.0, -22.0, -8.0)).inverse();
  g.working_distance_mm = 220.0;
  return g;
}

namespace {

// Random vectors drawn last component first. Function arguments are evaluated in an unspecified
// order (gcc: right to left, clang: left to right), so the former `Vector3d(n(rng), n(rng),
// n(rng))` simulated another cell for the same seed under each compiler. This is the order gcc,
// the project's compiler, always gave: every seed keeps the cell its bars were measured on.
template <class Distribution>
Eigen::Vector2d draw2(Distribution& d, std::mt19937_64& rng) {
  const double y = d(rng);
  const double x = d(rng);
  return {x, y};
}

template <class Distribution>
Eigen::Vector3d draw3(Distribution& d, std::mt19937_64& rng) {
  const double z = d(rng);
  const double y = d(rng);
  const double x = d(rng);
  return {x, y, z};
}

Eigen::Vector3d random_unit(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0.0, 1.0);
  return draw3(n, rng).normalized();
}

}  // namespace

SimulatedCell simulate_cell(const CellGeometry& g, const SimulationOptions& o) {
  if (g.points.empty()) throw std::invalid_argument("simulate_cell: the geometry has no locating points");
  if (g.nominal_flange_poses.size() != g.points.size())
    throw std::invalid_argument("simulate_cell: one nominal flange pose per locating point is needed");
  if (o.images_per_point < 1) throw std::invalid_argument("simulate_cell: images_per_point must be >= 1");
  if (!(o.image_margin >= 0.0 && o.image_margin < 0.5))
    throw std::invalid_argument("simulate_cell: image_margin must be in [0, 0.5)");

  std::mt19937_64 rng(o.seed);
  std::normal_distribution<double> gauss(0.0, 1.0);
  std::uniform_real_distribution<double> uni(0.0, 1.0);
  const Transform flange_from_camera = g.camera_from_flange.inverse();

  SimulatedCell cell;
  cell.base_from_workpiece = g.base_from_workpiece;
  Session& s = cell.session;
  s.camera = g.camera;
  s.camera_from_flange = g.camera_from_flange;
  s.points = g.points;

  for (int j = 0; j < o.images_per_point; ++j) {
    for (std::size_t i = 0; i < g.points.size(); ++i) {
      const Eigen::Vector3d x_base = g.base_from_workpiece * g.points[i].xyz;
      const Transform nominal = transform_from_kuka(g.nominal_flange_poses[i]);
      Transform true_base_from_flange = nominal;
      if (!(j == 0 && o.first_image_at_nominal)) {
        // Tilt the camera away from the nominal orientation, then place it so the point lands at
        // a random pixel at a random working distance.
        const double angle = deg_to_rad(o.pose_variation_deg) * (0.5 + 0.5 * uni(rng));
        const Eigen::Matrix3d base_from_camera_r =
            nominal.linear() * so3_exp(angle * random_unit(rng)) * flange_from_camera.linear();
        const double mu = o.image_margin + (1.0 - 2.0 * o.image_margin) * uni(rng);
        const double mv = o.image_margin + (1.0 - 2.0 * o.image_margin) * uni(rng);
        const Eigen::Vector2d pixel(mu * g.camera.width, mv * g.camera.height);
        const UndistortReport u = undistort_pixel(g.camera, pixel);
        if (!u.converged) throw std::invalid_argument("simulate_cell: the camera model cannot undistort the chosen pixel");
        const double depth = g.working_distance_mm + o.depth_variation_mm * (2.0 * uni(rng) - 1.0);
        const Eigen::Vector3d p_cam = depth * Eigen::Vector3d(u.normalized.x(), u.normalized.y(), 1.0);
        const Transform base_from_camera = make_transform(base_from_camera_r, x_base - base_from_camera_r * p_cam);
        true_base_from_flange = base_from_camera * g.camera_from_flange;
      }
      const Transform camera_from_base = g.camera_from_flange * true_base_from_flange.inverse();
      const auto pixel = project(g.camera, camera_from_base * x_base);
      if (!pixel) throw std::invalid_argument("simulate_cell: point " + g.points[i].id + " is behind the camera");
      if (pixel->x() < 0 || pixel->y() < 0 || pixel->x() > g.camera.width - 1 || pixel->y() > g.camera.height - 1)
        throw std::invalid_argument("simulate_cell: point " + g.points[i].id + " falls outside the image at its nominal pose");

      // The robot reports a pose off by its absolute accuracy; the detector adds pixel noise.
      const Eigen::Vector3d w = deg_to_rad(o.robot_orientation_sigma_deg) * draw3(gauss, rng);
      const Eigen::Vector3d d = o.robot_position_sigma_mm * draw3(gauss, rng);
      const Transform reported = make_transform(true_base_from_flange.linear() * so3_exp(w),
                                                true_base_from_flange.translation() + d);
      Observation obs;
      obs.point = i;
      obs.flange_pose = kuka_from_transform(reported);
      obs.base_from_flange = transform_from_kuka(*obs.flange_pose);
      obs.pixel = *pixel + o.pixel_sigma_px * draw2(gauss, rng);
      obs.id = g.points[i].id + "-" + std::to_string(j + 1);
      s.observations.push_back(obs);
      cell.true_base_from_flange.push_back(true_base_from_flange);
      cell.true_pixel.push_back(*pixel);
      cell.outlier_of_observation.push_back(-1);
    }
  }

  // Outliers, each on its own observation.
  const std::size_t count = s.observations.size();
  for (std::size_t q = 0; q < o.outliers.size(); ++q) {
    const OutlierSpec& spec = o.outliers[q];
    std::size_t k = 0;
    if (spec.observation >= 0) {
      k = static_cast<std::size_t>(spec.observation);
      if (k >= count) throw std::invalid_argument("simulate_cell: outlier observation index out of range");
      if (cell.outlier_of_observation[k] >= 0)
        throw std::invalid_argument("simulate_cell: two outliers on observation " + std::to_string(k));
    } else {
      std::vector<std::size_t> free;
      for (std::size_t c = 0; c < count; ++c)
        if (cell.outlier_of_observation[c] < 0) free.push_back(c);
      if (free.empty()) throw std::invalid_argument("simulate_cell: more outliers than observations");
      k = free[std::uniform_int_distribution<std::size_t>(0, free.size() - 1)(rng)];
    }
    cell.outlier_of_observation[k] = static_cast<int>(q);
    Observation& obs = s.observations[k];
    if (spec.kind == OutlierSpec::Kind::label_swap) {
      if (g.points.size() < 2) throw std::invalid_argument("simulate_cell: a label swap needs two points");
      std::size_t other = std::uniform_int_distribution<std::size_t>(0, g.points.size() - 2)(rng);
      if (other >= obs.point) ++other;
      obs.point = other;
    } else {
      const double phi = 2.0 * kPi * uni(rng);
      *obs.pixel += spec.offset_px * Eigen::Vector2d(std::cos(phi), std::sin(phi));
    }
  }
  return cell;
}

CellGeometry parse_cell_geometry(const nlohmann::json& doc) {
  if (!doc.is_object()) throw FormatError("", "expected a JSON object");
  // Reuse the session parser for camera, hand-eye and points.
  nlohmann::json as_session = {{"format", kSessionFormat}, {"robot", {{"euler", "kuka_abc"}}}, {"observations", nlohmann::json::array()}};
  for (const char* key : {"camera", "hand_eye", "locating_points"})
    if (doc.contains(key)) as_session[key] = doc[key];
  const Session s = parse_session(as_session);
  CellGeometry g;
  g.camera = s.camera;
  g.camera_from_flange = s.camera_from_flange;
  g.points = s.points;
  if (!doc.contains("base_from_workpiece")) throw FormatError("base_from_workpiece", "missing (expected a 4x4 matrix)");
  const Eigen::Matrix4d m = matrix_from_json(doc["base_from_workpiece"], "base_from_workpiece");
  if (!is_rigid(m, 1e-6))
    throw FormatError("base_from_workpiece", "expected a rigid transform (rotation orthonormal to 1e-6, last row 0 0 0 1), got " +
                                                 matrix_to_json(m).dump());
  g.base_from_workpiece = Transform(m);
  if (!doc.contains("nominal_flange_poses") || !doc["nominal_flange_poses"].is_array())
    throw FormatError("nominal_flange_poses", "missing (expected one {x,y,z,a,b,c} per locating point)");
  const auto& poses = doc["nominal_flange_poses"];
  if (poses.size() != g.points.size())
    throw FormatError("nominal_flange_poses", "expected " + std::to_string(g.points.size()) +
                                                  " poses (one per locating point), got " + std::to_string(poses.size()));
  for (std::size_t i = 0; i < poses.size(); ++i) {
    KukaPose p;
    double* fields[6] = {&p.x, &p.y, &p.z, &p.a, &p.b, &p.c};
    const char* names[6] = {"x", "y", "z", "a", "b", "c"};
    for (int f = 0; f < 6; ++f) {
      const std::string path = "nominal_flange_poses[" + std::to_string(i) + "]." + names[f];
      if (!poses[i].is_object() || !poses[i].contains(names[f]))
        throw FormatError(path, "missing (expected a number)");
      const nlohmann::json& v = poses[i][names[f]];
      if (!v.is_number()) throw FormatError(path, "expected a number, got " + v.dump().substr(0, 60));
      *fields[f] = v.get<double>();
      if (!std::isfinite(*fields[f])) throw FormatError(path, "expected a finite number, got " + v.dump());
    }
    g.nominal_flange_poses.push_back(p);
  }
  if (doc.contains("working_distance_mm")) {
    const auto& w = doc["working_distance_mm"];
    if (!w.is_number() || !(w.get<double>() > 0) || !std::isfinite(w.get<double>()))
      throw FormatError("working_distance_mm", "expected a positive number, got " + w.dump().substr(0, 60));
    g.working_distance_mm = w.get<double>();
  }
  return g;
}

namespace {

// target_normal_in_workpiece in the base frame. point < the number of points (checked by callers).
Eigen::Vector3d target_normal_in_base(const SimulatedCell& cell, std::size_t point, double tilt_deg) {
  const Session& s = cell.session;
  // The target faces the camera of the point's first (nominal) image, as an operator aims the
  // camera square at a target, tilted by tilt_deg (a real surface is never exactly square to the
  // tool): with the default 8 degrees and the 3 to 6 degree variation of further images, every
  // view is within about 15 degrees of the target normal. The first image of point i is
  // observation i.
  const Transform nominal_camera_from_base = s.camera_from_flange * cell.true_base_from_flange[point].inverse();
  const Eigen::Vector3d axis_base = nominal_camera_from_base.linear().transpose() * Eigen::Vector3d::UnitZ();
  Eigen::Vector3d n = -axis_base;
  const Eigen::Vector3d tilt_axis =
      Eigen::AngleAxisd(static_cast<double>(point), n).toRotationMatrix() * n.unitOrthogonal();
  return Eigen::AngleAxisd(deg_to_rad(tilt_deg), tilt_axis).toRotationMatrix() * n;
}

}  // namespace

Eigen::Vector3d target_normal_in_workpiece(const SimulatedCell& cell, std::size_t point, double tilt_deg) {
  if (point >= cell.session.points.size() || point >= cell.true_base_from_flange.size())
    throw std::out_of_range("target_normal_in_workpiece: no point " + std::to_string(point));
  return cell.base_from_workpiece.linear().transpose() * target_normal_in_base(cell, point, tilt_deg);
}

RenderScene render_scene_for_observation(const SimulatedCell& cell, std::size_t k, const TargetModel& target,
                                         double tilt_deg) {
  const Session& s = cell.session;
  if (k >= s.observations.size()) throw std::out_of_range("render_scene_for_observation: no observation " + std::to_string(k));
  // The true point of this observation (a swapped label does not move the physical target).
  std::size_t point = s.observations[k].point;
  const Eigen::Vector2d truth = cell.true_pixel[k];
  const Transform camera_from_base = s.camera_from_flange * cell.true_base_from_flange[k].inverse();
  for (std::size_t i = 0; i < s.points.size(); ++i) {
    const auto px = project(s.camera, camera_from_base * (cell.base_from_workpiece * s.points[i].xyz));
    if (px && (*px - truth).norm() < 1e-6) point = i;
  }
  const Eigen::Vector3d x = cell.base_from_workpiece * s.points[point].xyz;
  Eigen::Vector3d n = target_normal_in_base(cell, point, tilt_deg);
  if (n.dot(camera_from_base.inverse().translation() - x) < 0) n = -n;
  Eigen::Matrix3d r;
  r.col(2) = n;
  r.col(0) = n.unitOrthogonal();
  r.col(1) = n.cross(r.col(0));
  RenderScene scene;
  scene.camera = s.camera;
  scene.camera_from_target = camera_from_base * make_transform(r, x);
  scene.target = target;
  scene.seed = 1000 + k;
  return scene;
}

nlohmann::json simulation_truth_to_json(const SimulatedCell& cell) {
  nlohmann::json j;
  j["format"] = "cellalign.simulation-truth/1";
  j["base_from_workpiece"] = matrix_to_json(cell.base_from_workpiece.matrix());
  const KukaPose k = kuka_from_transform(cell.base_from_workpiece);
  j["base_from_workpiece_kuka"] = {{"x", k.x}, {"y", k.y}, {"z", k.z}, {"a", k.a}, {"b", k.b}, {"c", k.c}};
  nlohmann::json obs = nlohmann::json::array();
  for (std::size_t i = 0; i < cell.true_pixel.size(); ++i) {
    const KukaPose f = kuka_from_transform(cell.true_base_from_flange[i]);
    obs.push_back({{"index", i},
                   {"true_flange_pose", {{"x", f.x}, {"y", f.y}, {"z", f.z}, {"a", f.a}, {"b", f.b}, {"c", f.c}}},
                   {"true_pixel", {cell.true_pixel[i].x(), cell.true_pixel[i].y()}},
                   {"outlier", cell.outlier_of_observation[i] >= 0}});
  }
  j["observations"] = obs;
  return j;
}

}  // namespace cellalign
