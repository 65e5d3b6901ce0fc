// Renderers of calibration boards and hole plates (see calibration_targets.hpp).
#include "cellalign/calibration_targets.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include <Eigen/SVD>

#include <algorithm>
#include <cmath>
#include <random>
#include <stdexcept>

namespace cellalign {
namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// Ray direction (x, y, 1) in the camera frame of a distorted pixel; NaN when not invertible.
Eigen::Vector3d ray_of(const CameraModel& c, double u, double v) {
  const UndistortReport r = undistort_pixel(c, Eigen::Vector2d(u, v));
  if (!r.converged) return Eigen::Vector3d::Constant(kNaN);
  return {r.normalized.x(), r.normalized.y(), 1.0};
}

// Index of corner (i, j) in a row-major grid of (w + 1) corners per row, in size_t throughout.
std::size_t grid_index(int i, int j, int w) noexcept {
  return static_cast<std::size_t>(j) * (static_cast<std::size_t>(w) + 1) + static_cast<std::size_t>(i);
}

// Rays at pixel corners (u - 0.5, v - 0.5) over [u0, u1] x [v0, v1] (inclusive pixel range).
struct CornerRays {
  int u0 = 0, v0 = 0, w = 0, h = 0;  // corners: (w + 1) x (h + 1)
  std::vector<Eigen::Vector3d> d;
  const Eigen::Vector3d& at(int i, int j) const { return d[grid_index(i, j, w)]; }
};

CornerRays corner_rays(const CameraModel& c, int u0, int v0, int u1, int v1) {
  CornerRays r;
  r.u0 = u0;
  r.v0 = v0;
  r.w = u1 - u0 + 1;
  r.h = v1 - v0 + 1;
  r.d.resize(static_cast<std::size_t>(r.w + 1) * static_cast<std::size_t>(r.h + 1));
  for (int j = 0; j <= r.h; ++j)
    for (int i = 0; i <= r.w; ++i) r.d[grid_index(i, j, r.w)] = ray_of(c, u0 + i - 0.5, v0 + j - 0.5);
  return r;
}

void add_noise_and_blur(cv::Mat& img, double blur, double noise, std::uint64_t seed) {
  if (blur > 0) cv::GaussianBlur(img, img, cv::Size(0, 0), blur, blur, cv::BORDER_REFLECT);
  if (noise > 0) {
    std::mt19937_64 rng(seed);
    std::normal_distribution<double> n(0.0, noise);
    for (int v = 0; v < img.rows; ++v) {
      auto* row = img.ptr<float>(v);
      for (int u = 0; u < img.cols; ++u) row[u] = static_cast<float>(static_cast<double>(row[u]) + n(rng));
    }
  }
}

GreyImage to_grey(const cv::Mat& f) {
  GreyImage g;
  g.width = f.cols;
  g.height = f.rows;
  g.bytes_per_pixel = 1;
  g.pixels.resize(static_cast<std::size_t>(f.cols) * static_cast<std::size_t>(f.rows));
  for (int v = 0; v < f.rows; ++v) {
    const auto* row = f.ptr<float>(v);
    for (int u = 0; u < f.cols; ++u)
      g.pixels[static_cast<std::size_t>(v) * static_cast<std::size_t>(f.cols) + static_cast<std::size_t>(u)] =
          static_cast<std::uint8_t>(std::clamp(std::lround(static_cast<double>(row[u])), 0L, 255L));
  }
  return g;
}

void check_camera(const CameraModel& c) {
  if (std::string p = camera_model_problem(c); !p.empty()) throw std::invalid_argument("camera: " + p);
}

}  // namespace

BoardRenderScene paper_board_scene(const BoardModel& board, const Eigen::Vector3d& centre_camera_mm, double tilt_x_deg,
                                   double tilt_y_deg, std::uint64_t seed) {
  BoardRenderScene s;
  s.camera = paper_scene_camera();
  s.board = board;
  s.seed = seed;
  Eigen::Vector3d mid = Eigen::Vector3d::Zero();
  const std::vector<Eigen::Vector3d> points = board_points(board);
  for (const Eigen::Vector3d& p : points) mid += p;
  if (!points.empty()) mid /= static_cast<double>(points.size());
  const Eigen::Matrix3d camera_rot_board = (Eigen::AngleAxisd(deg_to_rad(tilt_y_deg), Eigen::Vector3d::UnitY()) *
                                            Eigen::AngleAxisd(deg_to_rad(tilt_x_deg), Eigen::Vector3d::UnitX()))
                                               .toRotationMatrix();
  s.camera_from_board = make_transform(camera_rot_board, centre_camera_mm - camera_rot_board * mid);
  return s;
}

RenderedBoard render_board(const BoardRenderScene& s) {
  check_camera(s.camera);
  if (std::string p = board_model_problem(s.board); !p.empty()) throw std::invalid_argument("board: " + p);
  const BoardModel& b = s.board;
  const double pitch = b.pitch_mm;
  const double margin = s.margin_mm < 0 ? pitch : s.margin_mm;
  const std::vector<Eigen::Vector3d> pts = board_points(b);
  double xmax = 0, ymax = 0;
  for (const Eigen::Vector3d& p : pts) {
    xmax = std::max(xmax, p.x());
    ymax = std::max(ymax, p.y());
  }
  // Pattern extent: a chessboard's outer squares reach one pitch beyond the inner corners.
  const double x0 = -pitch - margin, y0 = -pitch - margin, x1 = xmax + pitch + margin, y1 = ymax + pitch + margin;
  const double rad = s.circle_radius_fraction * pitch;
  const auto grey_at = [&](double x, double y) -> double {
    if (!(x >= x0 && x <= x1 && y >= y0 && y <= y1)) return s.background_grey;
    if (b.kind == BoardKind::chessboard) {
      if (x < -pitch || y < -pitch || x >= xmax + pitch || y >= ymax + pitch) return s.light_grey;
      const long i = static_cast<long>(std::floor(x / pitch)), j = static_cast<long>(std::floor(y / pitch));
      return ((i + j) % 2 == 0) ? s.dark_grey : s.light_grey;
    }
    const long r = std::lround(y / pitch);
    for (long rr = r - 1; rr <= r + 1; ++rr) {
      if (rr < 0 || rr >= b.rows) continue;
      const double off = b.kind == BoardKind::acircles ? static_cast<double>(rr % 2) : 0.0;
      const double step = b.kind == BoardKind::acircles ? 2.0 : 1.0;
      const long c = std::lround((x / pitch - off) / step);
      for (long cc = c - 1; cc <= c + 1; ++cc) {
        if (cc < 0 || cc >= b.cols) continue;
        const double cx = (step * static_cast<double>(cc) + off) * pitch, cy = static_cast<double>(rr) * pitch;
        if ((x - cx) * (x - cx) + (y - cy) * (y - cy) <= rad * rad) return s.dark_grey;
      }
    }
    return s.light_grey;
  };
  const Eigen::Matrix3d R = s.camera_from_board.linear();
  const Eigen::Vector3d t = s.camera_from_board.translation();
  const Eigen::Vector3d n = R.col(2);
  const double nt = n.dot(t);
  if (!(t.z() > 0)) throw std::invalid_argument("board behind the camera");
  const int W = s.camera.width, H = s.camera.height;
  const CornerRays rays = corner_rays(s.camera, 0, 0, W - 1, H - 1);
  // Board coordinates of every corner ray (NaN: misses the plane or behind the camera).
  std::vector<Eigen::Vector2d> bc(rays.d.size());
  for (std::size_t k = 0; k < rays.d.size(); ++k) {
    const Eigen::Vector3d& d = rays.d[k];
    const double den = n.dot(d);
    const double sc = den != 0 ? nt / den : kNaN;
    if (!(sc > 0) || !d.allFinite()) {
      bc[k] = Eigen::Vector2d::Constant(kNaN);
      continue;
    }
    const Eigen::Vector3d p = R.transpose() * (sc * d - t);
    bc[k] = p.head<2>();
  }
  const int ss = std::clamp(s.supersample, 1, 16);
  cv::Mat img(H, W, CV_32F);
  for (int v = 0; v < H; ++v) {
    auto* row = img.ptr<float>(v);
    for (int u = 0; u < W; ++u) {
      const Eigen::Vector2d& a = bc[grid_index(u, v, W)];
      const Eigen::Vector2d& bq = bc[grid_index(u + 1, v, W)];
      const Eigen::Vector2d& cq = bc[grid_index(u, v + 1, W)];
      const Eigen::Vector2d& dq = bc[grid_index(u + 1, v + 1, W)];
      if (!(a.allFinite() && bq.allFinite() && cq.allFinite() && dq.allFinite())) {
        row[u] = static_cast<float>(s.background_grey);
        continue;
      }
      double sum = 0;
      for (int j = 0; j < ss; ++j) {
        const double fy = (j + 0.5) / ss;
        for (int i = 0; i < ss; ++i) {
          const double fx = (i + 0.5) / ss;
          const Eigen::Vector2d p = (1 - fy) * ((1 - fx) * a + fx * bq) + fy * ((1 - fx) * cq + fx * dq);
          sum += grey_at(p.x(), p.y());
        }
      }
      row[u] = static_cast<float>(sum / (ss * ss));
    }
  }
  add_noise_and_blur(img, s.blur_sigma_px, s.noise_grey, s.seed);
  RenderedBoard out;
  out.image = to_grey(img);
  out.all_in_view = true;
  for (const Eigen::Vector3d& p : pts) {
    const auto px = project(s.camera, s.camera_from_board * p);
    out.true_points_px.push_back(px ? *px : Eigen::Vector2d::Constant(kNaN));
    if (!px || px->x() < 0 || px->y() < 0 || px->x() > W - 1 || px->y() > H - 1) out.all_in_view = false;
  }
  return out;
}

RenderedPlate render_plate(const PlateRenderScene& s) {
  check_camera(s.camera);
  if (s.holes_flange.empty()) throw std::invalid_argument("plate without holes");
  if (!(s.hole_radius_mm > 0)) throw std::invalid_argument("hole radius must be positive");
  const Eigen::Vector3d n_c = (s.camera_from_flange.linear() * s.normal_flange.normalized());
  std::vector<Eigen::Vector3d> centres_c;
  for (const Eigen::Vector3d& p : s.holes_flange) {
    const Eigen::Vector3d pc = s.camera_from_flange * p;
    if (!(pc.z() > 0)) throw std::invalid_argument("plate hole behind the camera");
    centres_c.push_back(pc);
  }
  const int W = s.camera.width, H = s.camera.height;
  cv::Mat img(H, W, CV_32F, cv::Scalar(s.plate_grey));
  // In-plane axes of the discs, for their outlines (bounding boxes).
  const Eigen::Vector3d e1 = n_c.unitOrthogonal(), e2 = n_c.cross(e1);
  const int ss = std::clamp(s.supersample, 1, 16);
  RenderedPlate out;
  for (const Eigen::Vector3d& c : centres_c) {
    const auto cp = project(s.camera, c);
    out.true_centres_px.push_back(cp ? *cp : Eigen::Vector2d::Constant(kNaN));
    double umin = 1e18, umax = -1e18, vmin = 1e18, vmax = -1e18;
    bool ok = true;
    for (int k = 0; k < 64; ++k) {
      const double ph = 2 * kPi * k / 64;
      const auto p = project(s.camera, c + s.hole_radius_mm * 1.05 * (std::cos(ph) * e1 + std::sin(ph) * e2));
      if (!p) {
        ok = false;
        break;
      }
      umin = std::min(umin, p->x());
      umax = std::max(umax, p->x());
      vmin = std::min(vmin, p->y());
      vmax = std::max(vmax, p->y());
    }
    if (!ok) continue;
    const int u0 = std::max(0, static_cast<int>(std::floor(umin)) - 2), u1 = std::min(W - 1, static_cast<int>(std::ceil(umax)) + 2);
    const int v0 = std::max(0, static_cast<int>(std::floor(vmin)) - 2), v1 = std::min(H - 1, static_cast<int>(std::ceil(vmax)) + 2);
    if (u0 > u1 || v0 > v1) continue;
    const CornerRays rays = corner_rays(s.camera, u0, v0, u1, v1);
    const double nc = n_c.dot(c);
    // Disc coordinates of each corner ray in this disc's plane.
    std::vector<Eigen::Vector2d> q(rays.d.size());
    for (std::size_t k = 0; k < rays.d.size(); ++k) {
      const double den = n_c.dot(rays.d[k]);
      const double sc = den != 0 ? nc / den : kNaN;
      const Eigen::Vector3d p = sc * rays.d[k] - c;
      q[k] = (sc > 0 && p.allFinite()) ? Eigen::Vector2d(p.dot(e1), p.dot(e2)) : Eigen::Vector2d::Constant(kNaN);
    }
    const double r2 = s.hole_radius_mm * s.hole_radius_mm;
    for (int v = v0; v <= v1; ++v) {
      auto* row = img.ptr<float>(v);
      for (int u = u0; u <= u1; ++u) {
        const int i = u - u0, j = v - v0;
        const Eigen::Vector2d& a = q[grid_index(i, j, rays.w)];
        const Eigen::Vector2d& b = q[grid_index(i + 1, j, rays.w)];
        const Eigen::Vector2d& cq = q[grid_index(i, j + 1, rays.w)];
        const Eigen::Vector2d& d = q[grid_index(i + 1, j + 1, rays.w)];
        if (!(a.allFinite() && b.allFinite() && cq.allFinite() && d.allFinite())) continue;
        int inside = 0;
        for (int jj = 0; jj < ss; ++jj) {
          const double fy = (jj + 0.5) / ss;
          for (int ii = 0; ii < ss; ++ii) {
            const double fx = (ii + 0.5) / ss;
            const Eigen::Vector2d p = (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * cq + fx * d);
            inside += p.squaredNorm() <= r2 ? 1 : 0;
          }
        }
        const double frac = static_cast<double>(inside) / (ss * ss);
        row[u] = static_cast<float>(static_cast<double>(row[u]) * (1 - frac) + s.dark_grey * frac);
      }
    }
  }
  add_noise_and_blur(img, s.blur_sigma_px, s.noise_grey, s.seed);
  out.image = to_grey(img);
  return out;
}

RenderedDrilledPlate render_drilled_plate(const DrilledPlateScene& s) {
  check_camera(s.camera);
  if (s.holes_flange.size() < 3) throw std::invalid_argument("a drilled plate needs at least 3 holes");
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& p : s.holes_flange) centroid += p;
  centroid /= static_cast<double>(s.holes_flange.size());
  Eigen::MatrixXd centred(3, static_cast<Eigen::Index>(s.holes_flange.size()));
  for (std::size_t k = 0; k < s.holes_flange.size(); ++k) centred.col(static_cast<Eigen::Index>(k)) = s.holes_flange[k] - centroid;
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(centred, Eigen::ComputeFullU);
  if (!(svd.singularValues()(1) > 1e-6 * std::max(1.0, svd.singularValues()(0)))) {
    throw std::invalid_argument("the plate's holes lie on a line: no plane");
  }
  // Plate frame: origin at the centroid, z the best-fit normal towards the camera.
  Eigen::Vector3d normal = svd.matrixU().col(2);
  const Eigen::Vector3d camera_in_flange = s.camera_from_flange.inverse().translation();
  if (normal.dot(camera_in_flange - centroid) < 0.0) normal = -normal;
  const Eigen::Vector3d e1 = svd.matrixU().col(0);
  const Eigen::Vector3d e2 = normal.cross(e1);
  Eigen::Matrix3d flange_rot_plate;
  flange_rot_plate << e1, e2, normal;
  const Transform flange_from_plate = make_transform(flange_rot_plate, centroid);

  RenderScene scene;
  scene.camera = s.camera;
  scene.camera_from_target = s.camera_from_flange * flange_from_plate;
  scene.target.kind = TargetModel::Kind::hole;
  scene.target.edge_radii_mm = {s.hole_radius_mm};
  scene.target.polarity = TargetModel::Polarity::dark_on_light;
  scene.target.plate_thickness_mm = s.plate_thickness_mm;
  scene.draw_target = false;  // every hole is a bore; the target frame is only the plate's
  scene.blur_sigma_px = s.blur_sigma_px;
  scene.noise_grey = s.noise_grey;
  scene.texture = s.texture;
  scene.seed = s.seed;

  RenderedDrilledPlate out;
  out.normal_flange = normal;
  for (const Eigen::Vector3d& p : s.holes_flange) {
    const Eigen::Vector3d in_plate = flange_from_plate.inverse() * p;
    out.max_off_plane_mm = std::max(out.max_off_plane_mm, std::abs(in_plate.z()));
    scene.bores.push_back({in_plate.x(), in_plate.y(), s.hole_radius_mm});
    const Eigen::Vector3d on_plane = flange_from_plate * Eigen::Vector3d(in_plate.x(), in_plate.y(), 0.0);
    out.holes_flange.push_back(on_plane);
    const auto px = project(s.camera, s.camera_from_flange * on_plane);
    out.true_centres_px.push_back(px ? *px : Eigen::Vector2d::Constant(kNaN));
  }
  RenderedFrame frame = render_frame(scene);  // validates the rest (plate in front, seen from its face)
  out.image = std::move(frame.image);
  return out;
}

}  // namespace cellalign
