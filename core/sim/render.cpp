#include "cellalign/render.hpp"

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <array>
#include <bit>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

namespace cellalign {

namespace {

// Undistorted rays are computed exactly on a coarse grid of pixels and interpolated in between:
// the inverse distortion is so smooth that bilinear interpolation over 8 px is off by ~1e-3 px,
// harmless for pixels away from edges. Pixels near edges use exact rays per sample.
constexpr int kGridStep = 8;
// Pixels whose centre lies within this many pixels of an edge's image are supersampled. An edge
// crosses a pixel only within 0.71 px; the rest is margin for the interpolated rays and scales.
constexpr double kEdgeMarginPx = 2.0;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

[[noreturn]] void fail(const std::string& what) { throw std::invalid_argument("render_frame: " + what); }

std::uint64_t splitmix64(std::uint64_t x) noexcept {
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30U)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27U)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31U);
}

// Uniform in [0, 1) from 53 hash bits.
double unit_from_hash(std::uint64_t h) noexcept { return static_cast<double>(h >> 11U) * 0x1.0p-53; }

// Independent streams per purpose, so changing one effect (say the texture) leaves the noise alone.
std::uint64_t sub_seed(std::uint64_t seed, std::uint64_t purpose) noexcept {
  return splitmix64(seed ^ splitmix64(purpose));
}

bool same_camera(const CameraModel& a, const CameraModel& b) noexcept {
  return a.width == b.width && a.height == b.height && a.fx == b.fx && a.fy == b.fy && a.skew == b.skew &&
         a.cx == b.cx && a.cy == b.cy && a.k1 == b.k1 && a.k2 == b.k2 && a.p1 == b.p1 && a.p2 == b.p2 &&
         a.k3 == b.k3;
}

// Normalized undistorted coordinates at pixels (i * kGridStep, j * kGridStep); NaN where the
// camera model has no ray (past the fold of the distortion).
struct RayGrid {
  CameraModel camera;
  int nx = 0;
  int ny = 0;
  std::vector<Eigen::Vector2d> xy;
  const Eigen::Vector2d& at(int i, int j) const noexcept { return xy[static_cast<std::size_t>(j) * static_cast<std::size_t>(nx) + static_cast<std::size_t>(i)]; }
};

std::shared_ptr<const RayGrid> build_ray_grid(const CameraModel& camera) {
  auto grid = std::make_shared<RayGrid>();
  grid->camera = camera;
  // One node past the last pixel on each axis, so every pixel has four surrounding nodes.
  grid->nx = (camera.width - 1) / kGridStep + 2;
  grid->ny = (camera.height - 1) / kGridStep + 2;
  grid->xy.resize(static_cast<std::size_t>(grid->nx) * static_cast<std::size_t>(grid->ny));
  for (int j = 0; j < grid->ny; ++j) {
    for (int i = 0; i < grid->nx; ++i) {
      const UndistortReport r = undistort_pixel(camera, Eigen::Vector2d(i * kGridStep, j * kGridStep));
      grid->xy[static_cast<std::size_t>(j) * static_cast<std::size_t>(grid->nx) + static_cast<std::size_t>(i)] =
          r.converged ? r.normalized : Eigen::Vector2d(kNaN, kNaN);
    }
  }
  return grid;
}

// A few cameras' grids are kept: building one costs ~80k undistortions, rendering a frame with
// it much less, and tests, benchmarks and the simulated cell render many frames per camera.
std::shared_ptr<const RayGrid> ray_grid_for(const CameraModel& camera) {
  static std::mutex mutex;
  static std::vector<std::shared_ptr<const RayGrid>> cache;  // most recently used last
  constexpr std::size_t kCapacity = 4;
  {
    const std::lock_guard<std::mutex> lock(mutex);
    for (auto it = cache.begin(); it != cache.end(); ++it) {
      if (same_camera((*it)->camera, camera)) {
        std::shared_ptr<const RayGrid> found = *it;
        cache.erase(it);
        cache.push_back(found);
        return found;
      }
    }
  }
  // Built outside the lock so other threads rendering with cached cameras are not held up.
  std::shared_ptr<const RayGrid> grid = build_ray_grid(camera);
  const std::lock_guard<std::mutex> lock(mutex);
  if (cache.size() >= kCapacity) cache.erase(cache.begin());
  cache.push_back(grid);
  return grid;
}

// Refines the ray of `pixel` from a close guess by chord Newton steps with a fixed inverse
// Jacobian (the guess is within a fraction of a pixel, so this converges in 2-3 steps).
bool exact_ray(const CameraModel& camera, const Eigen::Vector2d& pixel, const Eigen::Matrix2d& jacobian_inverse,
               Eigen::Vector2d& xy) noexcept {
  for (int iteration = 0; iteration < 8; ++iteration) {
    const Eigen::Vector2d residual = pixel_from_normalized(camera, xy) - pixel;
    if (!residual.allFinite()) return false;
    if (residual.squaredNorm() < 1e-20) return true;
    xy -= jacobian_inverse * residual;
  }
  const UndistortReport r = undistort_pixel(camera, pixel);
  xy = r.normalized;
  return r.converged;
}

// floor() through a truncating conversion: without SSE4.1 std::floor is a library call, and the
// texture takes six per pixel. Valid for |t| < 2^63, which plate coordinates keep far within.
struct LatticePoint {
  std::int64_t index;
  double fraction;  // in [0, 1)
};
LatticePoint lattice(double t) noexcept {
  auto i = static_cast<std::int64_t>(t);
  if (static_cast<double>(i) > t) --i;
  return {i, t - static_cast<double>(i)};
}

// Brushed metal: fine streaks across the brushing direction whose strength varies along it,
// coarser streaks, and a faint large-scale mottle. Built from hashed lattice values (linear
// interpolation), tiled with periods far larger than the field of view. Features are a few
// hundredths of a mm and up, i.e. at least ~1.5 px at the working distance, so evaluating the
// texture once per pixel (at its centre) does not alias visibly.
class BrushedTexture {
 public:
  BrushedTexture(std::uint64_t seed, double amplitude_grey) : amplitude_(amplitude_grey) {
    const double angle = 2.0 * kPi * unit_from_hash(sub_seed(seed, 11));
    cos_ = std::cos(angle);
    sin_ = std::sin(angle);
    fill(fine_, sub_seed(seed, 12));
    fill(modulation_, sub_seed(seed, 13));
    fill(coarse_, sub_seed(seed, 14));
    fill(mottle_, sub_seed(seed, 15));
  }

  double operator()(const Eigen::Vector2d& p) const noexcept {
    const double along = cos_ * p.x() + sin_ * p.y();
    const double across = -sin_ * p.x() + cos_ * p.y();
    const double streak = lerp1(fine_, across * (1.0 / 0.045));
    const double strength = 0.5 + 0.5 * lerp2<kModulationSide>(modulation_, along * (1.0 / 3.0), across * (1.0 / 0.6));
    const double coarse = lerp1(coarse_, across * (1.0 / 0.2));
    const double mottle = lerp2<kMottleSide>(mottle_, along * 0.25, across * 0.25);
    // The mix has a standard deviation of about 0.75 amplitude_ (measured over a frame).
    return amplitude_ * (2.2 * streak * strength + 0.9 * coarse + 0.6 * mottle);
  }

 private:
  static constexpr std::uint32_t kFine = 8192;            // x 0.045 mm: 369 mm period
  static constexpr std::uint32_t kModulationSide = 256;   // x 3 mm along, 0.6 mm across
  static constexpr std::uint32_t kCoarse = 4096;          // x 0.2 mm
  static constexpr std::uint32_t kMottleSide = 64;        // x 4 mm

  template <std::size_t N>
  static void fill(std::array<float, N>& table, std::uint64_t seed) noexcept {
    for (std::size_t k = 0; k < N; ++k) {
      table[k] = static_cast<float>(2.0 * unit_from_hash(splitmix64(seed + k)) - 1.0);
    }
  }

  template <std::size_t N>
  static double lerp1(const std::array<float, N>& table, double t) noexcept {
    constexpr auto mask = static_cast<std::uint32_t>(N - 1);
    const LatticePoint l = lattice(t);
    // Two's-complement wrap of negative lattice indices: N is a power of two.
    const auto i = static_cast<std::uint32_t>(l.index) & mask;
    const double a = static_cast<double>(table[i]);
    const double b = static_cast<double>(table[(i + 1U) & mask]);
    return a + l.fraction * (b - a);
  }

  // The side is a template parameter so the index masks are constants (and visibly in bounds).
  template <std::uint32_t Side>
  static double lerp2(const std::array<float, static_cast<std::size_t>(Side) * Side>& table, double s, double t) noexcept {
    constexpr std::uint32_t mask = Side - 1U;
    const LatticePoint ls = lattice(s);
    const LatticePoint lt = lattice(t);
    const auto i0 = static_cast<std::uint32_t>(ls.index) & mask;
    const auto j0 = static_cast<std::uint32_t>(lt.index) & mask;
    const std::uint32_t i1 = (i0 + 1U) & mask;
    const std::uint32_t j1 = (j0 + 1U) & mask;
    const double ws = ls.fraction;
    const double wt = lt.fraction;
    const double a = static_cast<double>(table[j0 * Side + i0]);
    const double b = static_cast<double>(table[j0 * Side + i1]);
    const double c = static_cast<double>(table[j1 * Side + i0]);
    const double d = static_cast<double>(table[j1 * Side + i1]);
    const double top = a + ws * (b - a);
    return top + wt * ((c + ws * (d - c)) - top);
  }

  double amplitude_;
  double cos_ = 1.0;
  double sin_ = 0.0;
  std::array<float, kFine> fine_{};
  std::array<float, static_cast<std::size_t>(kModulationSide) * kModulationSide> modulation_{};
  std::array<float, kCoarse> coarse_{};
  std::array<float, static_cast<std::size_t>(kMottleSide) * kMottleSide> mottle_{};
};

struct SegmentScratch {
  Eigen::Vector2d a;
  Eigen::Vector2d direction;  // unit, or zero for a dot
  double length = 0;
  double half_width = 0;
  double grey = 0;
  double distance(const Eigen::Vector2d& p) const noexcept {
    const Eigen::Vector2d d = p - a;
    const double t = std::clamp(d.dot(direction), 0.0, length);
    return (d - t * direction).norm();
  }
};

// The plate in the target frame and what lies on and in it.
class Surface {
 public:
  explicit Surface(const RenderScene& scene, const Eigen::Vector3d& camera_centre_target) {
    const TargetModel& target = scene.target;
    draw_ring_ = scene.draw_target && target.kind == TargetModel::Kind::ring;
    draw_hole_ = scene.draw_target && target.kind == TargetModel::Kind::hole;
    const bool light_first = target.polarity == TargetModel::Polarity::light_on_dark;
    const double first = light_first ? scene.target_light_grey : scene.target_dark_grey;
    const double second = light_first ? scene.target_dark_grey : scene.target_light_grey;
    for (std::size_t k = 0; k < target.edge_radii_mm.size(); ++k) {
      radii_.push_back(target.edge_radii_mm[k]);
      radii2_.push_back(target.edge_radii_mm[k] * target.edge_radii_mm[k]);
      level_grey_.push_back(k % 2 == 0 ? first : second);
    }
    // Holes: a backlit through-hole (light_on_dark) shows light, otherwise the void is dark.
    void_grey_ = light_first ? scene.target_light_grey : scene.target_dark_grey;
    wall_grey_ = 0.5 * (scene.background_grey + scene.target_dark_grey);
    // Rays from the camera centre map the plate surface onto the bottom plane z = -t by a
    // homothety about the camera centre with this ratio.
    bottom_ratio_ = 1.0 + target.plate_thickness_mm / camera_centre_target.z();
    camera_xy_ = camera_centre_target.head<2>();
    circles_ = scene.distractor_circles;
    bores_ = scene.bores;
    for (const RenderScene::Scratch& s : scene.scratches) {
      SegmentScratch seg;
      seg.a = Eigen::Vector2d(s.x0, s.y0);
      const Eigen::Vector2d d = Eigen::Vector2d(s.x1, s.y1) - seg.a;
      seg.length = d.norm();
      seg.direction = seg.length > 0.0 ? Eigen::Vector2d(d / seg.length) : Eigen::Vector2d::Zero();
      seg.half_width = 0.5 * s.width;
      seg.grey = s.grey;
      scratches_.push_back(seg);
    }
  }

  // Grey of the surface point where a ray meets z = 0; `plate_grey` is the textured metal.
  double grey(const Eigen::Vector2d& p, double plate_grey) const noexcept {
    const double rho2 = p.squaredNorm();
    if (draw_hole_ && rho2 < radii2_[0]) {
      // Through the opening: the ray meets the bore wall unless it is still inside the circle
      // when it reaches the bottom plane (the bore is convex, so it leaves it at most once).
      return bottom_point(p).squaredNorm() < radii2_[0] ? void_grey_ : wall_grey_;
    }
    for (const RenderScene::Bore& b : bores_) {
      const Eigen::Vector2d c(b.x, b.y);
      const double r2 = b.radius * b.radius;
      if ((p - c).squaredNorm() < r2) return (bottom_point(p) - c).squaredNorm() < r2 ? void_grey_ : wall_grey_;
    }
    if (draw_ring_ && rho2 < radii2_[0]) {
      std::size_t level = 1;
      while (level < radii2_.size() && rho2 < radii2_[level]) ++level;
      return level_grey_[level - 1];
    }
    // Later distractors lie on top of earlier ones.
    for (auto it = circles_.rbegin(); it != circles_.rend(); ++it) {
      const double dx = p.x() - it->x;
      const double dy = p.y() - it->y;
      if (dx * dx + dy * dy < it->radius * it->radius) return it->grey;
    }
    for (auto it = scratches_.rbegin(); it != scratches_.rend(); ++it) {
      if (it->distance(p) < it->half_width) return it->grey;
    }
    return plate_grey;
  }

  // Distance from p to the nearest edge, in mm on the plate surface (the bottom circle's
  // distance is mapped back up through the homothety, so one pixel scale serves both).
  double edge_distance(const Eigen::Vector2d& p) const noexcept {
    double best = std::numeric_limits<double>::infinity();
    if (draw_ring_ || draw_hole_) {
      const double rho = p.norm();
      for (const double r : radii_) best = std::min(best, std::abs(rho - r));
      if (draw_hole_ && rho < radii_[0]) {
        best = std::min(best, std::abs(bottom_point(p).norm() - radii_[0]) / bottom_ratio_);
      }
    }
    for (const RenderScene::Bore& b : bores_) {
      const Eigen::Vector2d c(b.x, b.y);
      const double rho = (p - c).norm();
      best = std::min(best, std::abs(rho - b.radius));
      if (rho < b.radius) best = std::min(best, std::abs((bottom_point(p) - c).norm() - b.radius) / bottom_ratio_);
    }
    for (const RenderScene::Circle& c : circles_) {
      const double dx = p.x() - c.x;
      const double dy = p.y() - c.y;
      best = std::min(best, std::abs(std::sqrt(dx * dx + dy * dy) - c.radius));
    }
    for (const SegmentScratch& s : scratches_) best = std::min(best, std::abs(s.distance(p) - s.half_width));
    return best;
  }

 private:
  Eigen::Vector2d bottom_point(const Eigen::Vector2d& p) const noexcept { return camera_xy_ + (p - camera_xy_) * bottom_ratio_; }

  bool draw_ring_ = false;
  bool draw_hole_ = false;
  std::vector<double> radii_;
  std::vector<double> radii2_;
  std::vector<double> level_grey_;
  double void_grey_ = 0;
  double wall_grey_ = 0;
  double bottom_ratio_ = 1;
  Eigen::Vector2d camera_xy_ = Eigen::Vector2d::Zero();
  std::vector<RenderScene::Circle> circles_;
  std::vector<RenderScene::Bore> bores_;
  std::vector<SegmentScratch> scratches_;
};

// Where the camera ray of normalized (x, y) meets the plate z = 0, in target-frame mm.
class PlaneIntersector {
 public:
  explicit PlaneIntersector(const Transform& camera_from_target) noexcept {
    target_from_camera_ = camera_from_target.linear().transpose();
    centre_ = -(target_from_camera_ * camera_from_target.translation());
  }
  const Eigen::Vector3d& camera_centre() const noexcept { return centre_; }
  // False when the ray misses the plate (at or above the horizon).
  bool hit(const Eigen::Vector2d& xy, Eigen::Vector2d& p) const noexcept {
    const Eigen::Vector3d d = target_from_camera_ * Eigen::Vector3d(xy.x(), xy.y(), 1.0);
    if (!(d.z() < 0.0)) return false;
    const double s = -centre_.z() / d.z();
    p = centre_.head<2>() + s * d.head<2>();
    // Grazing rays meet the plate absurdly far away; treat them as the horizon (this also keeps
    // the texture's lattice indices far from integer overflow).
    return p.allFinite() && p.cwiseAbs().maxCoeff() < 1e9;
  }

 private:
  Eigen::Matrix3d target_from_camera_;
  Eigen::Vector3d centre_;
};

void check_finite(double value, const char* name) {
  if (!std::isfinite(value)) fail(std::string(name) + ": expected a finite number, got " + std::to_string(value));
}

void validate(const RenderScene& scene) {
  if (const std::string problem = camera_model_problem(scene.camera); !problem.empty()) fail("camera: " + problem);
  const std::vector<double>& radii = scene.target.edge_radii_mm;
  if (radii.empty()) fail("target.edge_radii_mm is empty (expected the circle radii, outermost first)");
  for (std::size_t k = 0; k < radii.size(); ++k) {
    if (!std::isfinite(radii[k]) || !(radii[k] > 0.0)) {
      fail("target.edge_radii_mm[" + std::to_string(k) + "]: expected a positive radius, got " + std::to_string(radii[k]));
    }
    if (k > 0 && !(radii[k] < radii[k - 1])) fail("target.edge_radii_mm: expected strictly decreasing radii, outermost first");
  }
  if (scene.target.kind == TargetModel::Kind::hole &&
      (!std::isfinite(scene.target.plate_thickness_mm) || scene.target.plate_thickness_mm < 0.0)) {
    fail("target.plate_thickness_mm: expected a non-negative thickness, got " + std::to_string(scene.target.plate_thickness_mm));
  }
  if (!scene.camera_from_target.matrix().allFinite() || !is_rigid(scene.camera_from_target.matrix(), 1e-6)) {
    fail("camera_from_target is not a rigid transform");
  }
  const double centre_z = scene.camera_from_target.translation().z();
  if (!(centre_z > 0.0)) fail("the target centre is behind the camera (z = " + std::to_string(centre_z) + " mm)");
  const Eigen::Vector3d camera_in_target = scene.camera_from_target.inverse().translation();
  if (!(camera_in_target.z() > 0.0)) fail("the camera is behind the plate (it must see it from target z > 0)");
  if (scene.supersample < 1 || scene.supersample > 16) fail("supersample: expected 1..16, got " + std::to_string(scene.supersample));
  if (scene.bytes_per_pixel != 1 && scene.bytes_per_pixel != 2) {
    fail("bytes_per_pixel: expected 1 or 2, got " + std::to_string(scene.bytes_per_pixel));
  }
  check_finite(scene.blur_sigma_px, "blur_sigma_px");
  check_finite(scene.noise_grey, "noise_grey");
  check_finite(scene.light_gradient, "light_gradient");
  check_finite(scene.background_grey, "background_grey");
  check_finite(scene.target_dark_grey, "target_dark_grey");
  check_finite(scene.target_light_grey, "target_light_grey");
  if (scene.blur_sigma_px < 0.0 || scene.blur_sigma_px > 100.0) fail("blur_sigma_px: expected 0..100, got " + std::to_string(scene.blur_sigma_px));
  if (scene.noise_grey < 0.0) fail("noise_grey: expected a non-negative sigma, got " + std::to_string(scene.noise_grey));
  if (scene.light_gradient < 0.0 || scene.light_gradient > 1.0) {
    fail("light_gradient: expected 0..1, got " + std::to_string(scene.light_gradient));
  }
  for (const RenderScene::Circle& c : scene.distractor_circles) {
    check_finite(c.x, "distractor_circles.x");
    check_finite(c.y, "distractor_circles.y");
    check_finite(c.grey, "distractor_circles.grey");
    if (!std::isfinite(c.radius) || !(c.radius > 0.0)) fail("distractor_circles.radius: expected a positive radius, got " + std::to_string(c.radius));
  }
  for (const RenderScene::Bore& b : scene.bores) {
    check_finite(b.x, "bores.x");
    check_finite(b.y, "bores.y");
    if (!std::isfinite(b.radius) || !(b.radius > 0.0)) fail("bores.radius: expected a positive radius, got " + std::to_string(b.radius));
  }
  // A bore inside another would render as neither (the first that contains a point wins).
  for (std::size_t a = 0; a < scene.bores.size(); ++a) {
    const RenderScene::Bore& p = scene.bores[a];
    const bool target_hole = scene.draw_target && scene.target.kind == TargetModel::Kind::hole;
    if (target_hole && std::hypot(p.x, p.y) < p.radius + radii[0]) fail("bores[" + std::to_string(a) + "] overlaps the target hole");
    for (std::size_t b = a + 1; b < scene.bores.size(); ++b) {
      const RenderScene::Bore& q = scene.bores[b];
      if (std::hypot(p.x - q.x, p.y - q.y) < p.radius + q.radius) {
        fail("bores[" + std::to_string(a) + "] and bores[" + std::to_string(b) + "] overlap");
      }
    }
  }
  if (!scene.bores.empty() && (!std::isfinite(scene.target.plate_thickness_mm) || scene.target.plate_thickness_mm < 0.0)) {
    fail("target.plate_thickness_mm (the bores' depth): expected a non-negative thickness, got " +
         std::to_string(scene.target.plate_thickness_mm));
  }
  for (const RenderScene::Scratch& s : scene.scratches) {
    check_finite(s.x0, "scratches.x0");
    check_finite(s.y0, "scratches.y0");
    check_finite(s.x1, "scratches.x1");
    check_finite(s.y1, "scratches.y1");
    check_finite(s.grey, "scratches.grey");
    if (!std::isfinite(s.width) || !(s.width > 0.0)) fail("scratches.width: expected a positive width, got " + std::to_string(s.width));
  }
}

// Largest singular value of the 2x2 Jacobian with columns ju, jv: the longest plate distance,
// in mm, one pixel step can cover.
double max_stretch(const Eigen::Vector2d& ju, const Eigen::Vector2d& jv) noexcept {
  const double frobenius2 = ju.squaredNorm() + jv.squaredNorm();
  const double det = ju.x() * jv.y() - ju.y() * jv.x();
  return std::sqrt(0.5 * (frobenius2 + std::sqrt(std::max(0.0, frobenius2 * frobenius2 - 4.0 * det * det))));
}

// Plate mm per pixel for each grid cell, from the plate points of its corners; infinite where a
// corner has no ray or misses the plate, which sends those pixels to exact supersampling.
std::vector<double> cell_scales(const RayGrid& grid, const PlaneIntersector& plane) {
  std::vector<Eigen::Vector2d> points(grid.xy.size(), Eigen::Vector2d(kNaN, kNaN));
  for (std::size_t k = 0; k < grid.xy.size(); ++k) {
    Eigen::Vector2d p;
    if (grid.xy[k].allFinite() && plane.hit(grid.xy[k], p)) points[k] = p;
  }
  const auto at = [&](int i, int j) -> const Eigen::Vector2d& {
    return points[static_cast<std::size_t>(j) * static_cast<std::size_t>(grid.nx) + static_cast<std::size_t>(i)];
  };
  std::vector<double> scales(static_cast<std::size_t>(grid.nx - 1) * static_cast<std::size_t>(grid.ny - 1));
  constexpr double kInverseStep = 1.0 / kGridStep;
  for (int j = 0; j + 1 < grid.ny; ++j) {
    for (int i = 0; i + 1 < grid.nx; ++i) {
      const Eigen::Vector2d ju = 0.5 * kInverseStep * ((at(i + 1, j) - at(i, j)) + (at(i + 1, j + 1) - at(i, j + 1)));
      const Eigen::Vector2d jv = 0.5 * kInverseStep * ((at(i, j + 1) - at(i, j)) + (at(i + 1, j + 1) - at(i + 1, j)));
      const double s = max_stretch(ju, jv);
      // 5 % for the variation of the scale within the cell.
      scales[static_cast<std::size_t>(j) * static_cast<std::size_t>(grid.nx - 1) + static_cast<std::size_t>(i)] =
          std::isfinite(s) ? 1.05 * s : std::numeric_limits<double>::infinity();
    }
  }
  return scales;
}

// Multiplicative uneven light: 1 at the brightest corner, 1 - gradient at the opposite one,
// linear along a direction drawn from the seed. Dimming only, so nothing is pushed into clipping.
struct LightField {
  double gx = 0, gy = 0, offset = 1;
  double at(double u, double v) const noexcept { return offset + gx * u + gy * v; }
};

LightField light_field(const RenderScene& scene) noexcept {
  LightField light;
  if (scene.light_gradient == 0.0) return light;
  const double angle = 2.0 * kPi * unit_from_hash(sub_seed(scene.seed, 21));
  const double dx = std::cos(angle);
  const double dy = std::sin(angle);
  const double w = scene.camera.width - 0.5;
  const double h = scene.camera.height - 0.5;
  const std::array<double, 4> along{-0.5 * dx - 0.5 * dy, w * dx - 0.5 * dy, -0.5 * dx + h * dy, w * dx + h * dy};
  const double lo = *std::min_element(along.begin(), along.end());
  const double hi = *std::max_element(along.begin(), along.end());
  const double k = scene.light_gradient / (hi - lo);
  light.gx = -k * dx;
  light.gy = -k * dy;
  light.offset = 1.0 + k * lo;
  return light;
}

// Scene radiance per pixel (8-bit grey scale, float), anti-aliased, before blur and noise.
cv::Mat render_radiance(const RenderScene& scene) {
  const CameraModel& camera = scene.camera;
  const std::shared_ptr<const RayGrid> grid_ptr = ray_grid_for(camera);
  const RayGrid& grid = *grid_ptr;
  const PlaneIntersector plane(scene.camera_from_target);
  const Surface surface(scene, plane.camera_centre());
  const std::vector<double> scales = cell_scales(grid, plane);
  const LightField light = light_field(scene);
  std::unique_ptr<const BrushedTexture> texture;
  // A standard deviation of ~1.5 % of the plate grey: 2.5 levels at 170, "a few grey levels".
  if (scene.texture) texture = std::make_unique<const BrushedTexture>(sub_seed(scene.seed, 1), 0.02 * scene.background_grey);

  const int n = scene.supersample;
  std::vector<double> offsets(static_cast<std::size_t>(n));
  for (int k = 0; k < n; ++k) offsets[static_cast<std::size_t>(k)] = (k + 0.5) / n - 0.5;
  const double inverse_samples = 1.0 / (n * n);

  cv::Mat radiance(camera.height, camera.width, CV_32F);
  std::vector<Eigen::Vector2d> column(static_cast<std::size_t>(grid.nx));
  for (int v = 0; v < camera.height; ++v) {
    const int j = v / kGridStep;
    const double fy = static_cast<double>(v - j * kGridStep) / kGridStep;
    // Interpolate the grid once along v for this row; each pixel then interpolates along u.
    for (int i = 0; i < grid.nx; ++i) column[static_cast<std::size_t>(i)] = (1.0 - fy) * grid.at(i, j) + fy * grid.at(i, j + 1);
    float* out = radiance.ptr<float>(v);
    for (int u = 0; u < camera.width; ++u) {
      const int i = u / kGridStep;
      const double fx = static_cast<double>(u - i * kGridStep) / kGridStep;
      Eigen::Vector2d xy = (1.0 - fx) * column[static_cast<std::size_t>(i)] + fx * column[static_cast<std::size_t>(i) + 1];
      const Eigen::Vector2d pixel(u, v);
      if (!xy.allFinite()) {
        const UndistortReport r = undistort_pixel(camera, pixel);
        xy = r.converged ? r.normalized : Eigen::Vector2d(kNaN, kNaN);
      }
      Eigen::Vector2d p;
      const bool centre_hit = xy.allFinite() && plane.hit(xy, p);
      if (!centre_hit) {
        out[u] = 0.0F;  // no surface seen through this pixel
        continue;
      }
      const double plate_grey = scene.background_grey + (texture ? (*texture)(p) : 0.0);
      const double scale = scales[static_cast<std::size_t>(j) * static_cast<std::size_t>(grid.nx - 1) + static_cast<std::size_t>(i)];
      double value = 0.0;
      if (n > 1 && !(surface.edge_distance(p) > kEdgeMarginPx * scale)) {
        // Near an edge: a box filter over the pixel from n x n exact rays.
        const Eigen::Matrix2d jacobian_inverse = pixel_from_normalized_jacobian(camera, xy).inverse();
        double sum = 0.0;
        for (const double oy : offsets) {
          for (const double ox : offsets) {
            const Eigen::Vector2d offset(ox, oy);
            Eigen::Vector2d sample_xy = xy + jacobian_inverse * offset;
            Eigen::Vector2d q;
            if (exact_ray(camera, pixel + offset, jacobian_inverse, sample_xy) && plane.hit(sample_xy, q)) {
              sum += surface.grey(q, plate_grey);
            }
          }
        }
        value = sum * inverse_samples;
      } else {
        value = surface.grey(p, plate_grey);
      }
      out[u] = static_cast<float>(value * light.at(u, v));
    }
  }
  return radiance;
}

}  // namespace

RenderedFrame render_frame(const RenderScene& scene) {
  validate(scene);
  const CameraModel& camera = scene.camera;

  RenderedFrame frame;
  // The circle's true centre, not the centre of its (perspective-shifted) image.
  const std::optional<Eigen::Vector2d> centre = project(camera, scene.camera_from_target.translation());
  if (!centre) fail("the target centre does not project into the image plane");
  frame.true_centre_px = *centre;
  frame.centre_in_view = centre->x() >= -0.5 && centre->x() < camera.width - 0.5 && centre->y() >= -0.5 &&
                         centre->y() < camera.height - 0.5;

  cv::Mat image = render_radiance(scene);
  if (scene.blur_sigma_px > 0.0) {
    cv::GaussianBlur(image, image, cv::Size(0, 0), scene.blur_sigma_px, scene.blur_sigma_px, cv::BORDER_REFLECT);
  }
  if (scene.noise_grey > 0.0) {
    cv::Mat noise(image.size(), CV_32F);
    cv::RNG rng(sub_seed(scene.seed, 31));
    rng.fill(noise, cv::RNG::NORMAL, 0.0, scene.noise_grey);
    image += noise;
  }

  frame.image.width = camera.width;
  frame.image.height = camera.height;
  frame.image.bytes_per_pixel = scene.bytes_per_pixel;
  frame.image.pixels.resize(static_cast<std::size_t>(camera.width) * static_cast<std::size_t>(camera.height) *
                            static_cast<std::size_t>(scene.bytes_per_pixel));
  if (scene.bytes_per_pixel == 1) {
    // convertTo rounds and saturates; writing into a header over our buffer avoids a copy.
    cv::Mat out(camera.height, camera.width, CV_8U, frame.image.pixels.data());
    image.convertTo(out, CV_8U);
  } else {
    cv::Mat out16(camera.height, camera.width, CV_16U);
    image.convertTo(out16, CV_16U, 257.0);
    // GreyImage promises little-endian 16-bit samples whatever the host order.
    std::uint8_t* dst = frame.image.pixels.data();
    for (int v = 0; v < camera.height; ++v) {
      const std::uint16_t* src = out16.ptr<std::uint16_t>(v);
      for (int u = 0; u < camera.width; ++u) {
        *dst++ = static_cast<std::uint8_t>(src[u] & 0xFFU);
        *dst++ = static_cast<std::uint8_t>(src[u] >> 8U);
      }
    }
  }
  return frame;
}

}  // namespace cellalign
