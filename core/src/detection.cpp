// Detector of the locating point: coarse blob search at reduced resolution, sub-pixel edges on
// radial profiles at full resolution, robust ellipse fits in undistorted pixels, perspective
// correction of the centre, and refusals with reasons.
//
// Pipeline (one frame):
//  1. Validate the view and the options (any problem is bad_image with a reason).
//  2. Coarse: area-average by f (1/4 for the usual size), subtract a robust local background
//     (box mean of the pixels that are not themselves part of a blob), threshold the difference
//     at half the minimum contrast in both polarities, take outer contours and gate them by size
//     (expected radius fx r / distance), shape (ellipse fill, convexity, axis ratio >= cos 35 deg)
//     and, for rings, the concentric structure (band means alternate at the model's radius
//     ratios).
//  3. Fine: gradient peaks along 1-px-spaced radial profiles from the coarse centre; edge points
//     undistorted through the camera model; robust direct ellipse fits; a second pass of profiles
//     along the fitted ellipses' normals (straight lines in undistorted pixels, sampled in the
//     distorted image) and refits.
//  4. Centre: rings from the concentric ellipses (their centres move linearly with r^2, the
//     intercept at r = 0 is the image of the common centre); holes with a plane normal as a 3-D
//     circle fitted to the edge points, then refined on the grey levels of the profiles by a
//     model of the surface edge and the bore wall (fit_hole_profiles); without a normal, the
//     ellipse centre uncorrected; re-distorted into the frame's pixels.
#include "cellalign/detection.hpp"

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/core/hal/intrin.hpp>

#include <Eigen/Dense>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <exception>
#include <limits>
#include <new>

namespace cellalign {

const char* to_string(DetectionStatus status) noexcept {
  switch (status) {
    case DetectionStatus::ok: return "ok";
    case DetectionStatus::no_target: return "no_target";
    case DetectionStatus::several_targets: return "several_targets";
    case DetectionStatus::cut_by_border: return "cut_by_border";
    case DetectionStatus::out_of_focus: return "out_of_focus";
    case DetectionStatus::low_contrast: return "low_contrast";
    case DetectionStatus::wrong_size: return "wrong_size";
    case DetectionStatus::bad_image: return "bad_image";
  }
  return "unknown";
}

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kInwardTrim = 2.0;  // holes: inward residuals beyond this many sigmas are wall-pulled

constexpr double kCos35 = 0.8191520442889918;
// Scale of the formal centre sigma (2 rms^2 / N per axis) to the true RMS error, calibrated on
// rendered frames (texture and blur make neighbouring edge points correlated, so the formal value
// is optimistic), plus a floor for the residual systematic error of the edge model.
// Rings' edges come from step fits on the whole transition, nearly independent from profile to
// profile, so their formal value holds; holes keep the wall's systematic pull.
constexpr double kSigmaScaleRing = 1.0;
constexpr double kSigmaScaleHole = 2.0;
// Holes refined by the grey-level profile model (fit_hole_profiles): its formal variance holds
// the noise but not the remaining model error (texture correlated along the profiles, the
// normal's prior). Calibrated on `bench_detection --kinds hole --per-bin 48 --distractors 0
// --no-baselines` (144 frames, 0-30 deg): per-axis RMS error over the mean sigma 0.57, 0.63 and
// 0.48 in the three tilt bins at 2.8, geometric mean 0.556, so 2.8 x 0.556 = 1.6. Checked on
// the detection_bars ctest's set (rings drawn first, so other frames; docs/detection.md).
constexpr double kSigmaScaleHoleProfile = 1.6;
constexpr double kSigmaFloorPx = 0.004;

std::string fmt(double v, int digits = 3) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", digits, v);
  return buf;
}

// ---------------------------------------------------------------------------------------------
// Conics and the direct ellipse fit.

// A x^2 + B x y + C y^2 + D x + E y + F = 0.
struct Conic {
  double A = 0, B = 0, C = 0, D = 0, E = 0, F = 0;
  Eigen::Matrix3d matrix() const {
    Eigen::Matrix3d m;
    m << A, B / 2, D / 2, B / 2, C, E / 2, D / 2, E / 2, F;
    return m;
  }
  double value(const Eigen::Vector2d& p) const {
    const double x = p.x(), y = p.y();
    return A * x * x + B * x * y + C * y * y + D * x + E * y + F;
  }
  // First-order (Sampson) distance |F| / |grad F|: the geometric distance to first order.
  double distance(const Eigen::Vector2d& p) const {
    const double x = p.x(), y = p.y();
    const double gx = 2 * A * x + B * y + D;
    const double gy = B * x + 2 * C * y + E;
    const double g = std::hypot(gx, gy);
    return g > 0 ? value(p) / g : std::numeric_limits<double>::infinity();
  }
};

// Halir & Flusser's numerically stable form of Fitzgibbon's direct least-squares ellipse fit
// (minimise the algebraic distance subject to 4AC - B^2 = 1, which forces an ellipse). The points
// are centred and scaled first so the scatter matrices are well conditioned.
std::optional<Conic> fit_ellipse_direct(const std::vector<Eigen::Vector2d>& pts) {
  const std::size_t n = pts.size();
  if (n < 6) return std::nullopt;
  Eigen::Vector2d mean = Eigen::Vector2d::Zero();
  for (const auto& p : pts) mean += p;
  mean /= static_cast<double>(n);
  double s = 0;
  for (const auto& p : pts) s += (p - mean).squaredNorm();
  s = std::sqrt(s / static_cast<double>(n));
  if (!(s > 0)) return std::nullopt;
  Eigen::Matrix3d S1 = Eigen::Matrix3d::Zero(), S2 = Eigen::Matrix3d::Zero(), S3 = Eigen::Matrix3d::Zero();
  for (const auto& p : pts) {
    const double x = (p.x() - mean.x()) / s, y = (p.y() - mean.y()) / s;
    const Eigen::Vector3d d1(x * x, x * y, y * y), d2(x, y, 1.0);
    S1 += d1 * d1.transpose();
    S2 += d1 * d2.transpose();
    S3 += d2 * d2.transpose();
  }
  const Eigen::FullPivLU<Eigen::Matrix3d> lu(S3);
  if (!lu.isInvertible()) return std::nullopt;
  const Eigen::Matrix3d T = -lu.inverse() * S2.transpose();
  const Eigen::Matrix3d M = S1 + S2 * T;
  // Premultiply by the inverse of the constraint matrix [[0,0,2],[0,-1,0],[2,0,0]].
  Eigen::Matrix3d Mc;
  Mc.row(0) = M.row(2) / 2;
  Mc.row(1) = -M.row(1);
  Mc.row(2) = M.row(0) / 2;
  const Eigen::EigenSolver<Eigen::Matrix3d> es(Mc);
  if (es.info() != Eigen::Success) return std::nullopt;
  int best = -1;
  double best_cond = 0;
  for (int i = 0; i < 3; ++i) {
    const Eigen::Vector3d v = es.eigenvectors().col(i).real();
    const double cond = 4 * v(0) * v(2) - v(1) * v(1);
    if (cond > best_cond) {
      best_cond = cond;
      best = i;
    }
  }
  if (best < 0) return std::nullopt;
  const Eigen::Vector3d a1 = es.eigenvectors().col(best).real();
  const Eigen::Vector3d a2 = T * a1;
  // Undo the normalisation: x' = (x - mx)/s, y' = (y - my)/s.
  const double a = a1(0), b = a1(1), c = a1(2), d = a2(0), e = a2(1), f = a2(2);
  const double mx = mean.x(), my = mean.y(), s2 = s * s;
  Conic k;
  k.A = a / s2;
  k.B = b / s2;
  k.C = c / s2;
  k.D = (-2 * a * mx - b * my) / s2 + d / s;
  k.E = (-2 * c * my - b * mx) / s2 + e / s;
  k.F = (a * mx * mx + b * mx * my + c * my * my) / s2 - (d * mx + e * my) / s + f;
  return k;
}

std::optional<Ellipse> ellipse_from_conic(const Conic& k_in) {
  // The fit's eigenvector has an arbitrary sign; with A + C < 0 the axes below would swap.
  Conic k = k_in;
  if (k.A + k.C < 0) k = {-k.A, -k.B, -k.C, -k.D, -k.E, -k.F};
  const double det = 4 * k.A * k.C - k.B * k.B;
  if (!(det > 0)) return std::nullopt;
  Ellipse e;
  e.centre = {(k.B * k.E - 2 * k.C * k.D) / det, (k.B * k.D - 2 * k.A * k.E) / det};
  // Value at the centre; the quadratic part's eigenvalues give the semi-axes.
  const double f0 = k.value(e.centre);
  const Eigen::Matrix2d Q = (Eigen::Matrix2d() << k.A, k.B / 2, k.B / 2, k.C).finished();
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> es(Q);
  const double l0 = es.eigenvalues()(0), l1 = es.eigenvalues()(1);  // ascending
  if (!(-f0 / l0 > 0) || !(-f0 / l1 > 0)) return std::nullopt;
  e.semi_major = std::sqrt(-f0 / l0);
  e.semi_minor = std::sqrt(-f0 / l1);
  const Eigen::Vector2d major = es.eigenvectors().col(0);
  e.angle_rad = std::atan2(major.y(), major.x());
  if (!std::isfinite(e.semi_major) || !std::isfinite(e.centre.x()) || !std::isfinite(e.centre.y())) return std::nullopt;
  return e;
}

struct RobustFit {
  Conic conic;
  Ellipse ellipse;
  std::vector<Eigen::Vector2d> inliers;
  double rms = 0;  // geometric residual RMS of the inliers, px
  double inlier_fraction = 0;
};

// Fit, reject by geometric residual beyond 3 robust sigmas (MAD), refit; a few rounds.
std::optional<RobustFit> robust_fit(const std::vector<Eigen::Vector2d>& pts, std::size_t min_points) {
  if (pts.size() < std::max<std::size_t>(min_points, 6)) return std::nullopt;
  std::vector<Eigen::Vector2d> cur = pts;
  RobustFit out;
  for (int round = 0; round < 4; ++round) {
    const auto conic = fit_ellipse_direct(cur);
    if (!conic) return std::nullopt;
    std::vector<double> res(pts.size());
    for (std::size_t i = 0; i < pts.size(); ++i) res[i] = std::abs(conic->distance(pts[i]));
    std::vector<double> sorted = res;
    std::nth_element(sorted.begin(), sorted.begin() + static_cast<std::ptrdiff_t>(sorted.size() / 2), sorted.end());
    const double mad = 1.4826 * sorted[sorted.size() / 2];
    const double limit = std::max(3.0 * mad, 0.05);
    std::vector<Eigen::Vector2d> next;
    next.reserve(pts.size());
    double ss = 0;
    for (std::size_t i = 0; i < pts.size(); ++i)
      if (res[i] <= limit) {
        next.push_back(pts[i]);
        ss += res[i] * res[i];
      }
    out.conic = *conic;
    if (next.size() < std::max<std::size_t>(min_points, 6)) return std::nullopt;
    const bool same = next.size() == cur.size();
    cur.swap(next);
    out.rms = std::sqrt(ss / static_cast<double>(cur.size()));
    if (same && round > 0) break;
  }
  const auto conic = fit_ellipse_direct(cur);
  if (!conic) return std::nullopt;
  out.conic = *conic;
  const auto e = ellipse_from_conic(out.conic);
  if (!e) return std::nullopt;
  out.ellipse = *e;
  double ss = 0;
  for (const auto& p : cur) ss += out.conic.distance(p) * out.conic.distance(p);
  out.rms = std::sqrt(ss / static_cast<double>(cur.size()));
  out.inlier_fraction = static_cast<double>(cur.size()) / static_cast<double>(pts.size());
  out.inliers = std::move(cur);
  return out;
}

// ---------------------------------------------------------------------------------------------
// Full-resolution sampling.

struct Sampler {
  const std::uint8_t* data = nullptr;
  int w = 0, h = 0, bpp = 1;
  std::size_t stride = 0;
  double scale = 1.0;  // to the 8-bit grey scale

  double pixel(int x, int y) const {
    const std::uint8_t* row = data + static_cast<std::size_t>(y) * stride;
    if (bpp == 1) return row[x];
    std::uint16_t v;
    std::memcpy(&v, row + 2 * static_cast<std::size_t>(x), 2);
    return v;
  }
  // Bilinear, pixel centres at integer coordinates; false outside the frame.
  bool sample(double x, double y, double& out) const {
    if (!(x >= 0 && y >= 0 && x < w - 1 && y < h - 1)) return false;
    const int x0 = static_cast<int>(x), y0 = static_cast<int>(y);
    const double fx = x - x0, fy = y - y0;
    const double a = pixel(x0, y0), b = pixel(x0 + 1, y0), c = pixel(x0, y0 + 1), d = pixel(x0 + 1, y0 + 1);
    out = scale * ((a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy);
    return true;
  }
};

struct Lens {
  const CameraModel* camera = nullptr;
  Eigen::Matrix3d K, Kinv;
  // Distorted pixel -> undistorted pixel (the pinhole image through K).
  std::optional<Eigen::Vector2d> undistort(const Eigen::Vector2d& px) const {
    const UndistortReport r = undistort_pixel(*camera, px);
    if (!r.converged) return std::nullopt;
    return (K * r.normalized.homogeneous()).hnormalized();
  }
  Eigen::Vector2d distort(const Eigen::Vector2d& upx) const {
    return pixel_from_normalized(*camera, (Kinv * upx.homogeneous()).hnormalized());
  }
};

struct EdgeHit {
  double t = 0;         // position along the profile
  double strength = 0;  // signed gradient at the peak (grey / px), > 0
  double width = -1;    // sigma of the gradient peak from the Gaussian fit (< 0: not available)
  double step_width = -1;  // sigma from the step: contrast / (peak gradient sqrt(2 pi))
  // Distance (px) to the nearest other gradient peak of the same sign and at least a quarter of
  // this one's strength in the window; infinity when there is none. Holes: a second edge close
  // by (the bore wall's) pulls this one's position.
  double neighbour = std::numeric_limits<double>::infinity();
};

// Least-squares fit of a blurred step a + b Phi((x - t) / w) to the profile samples within about
// 2.5 widths of the first estimate (Gauss-Newton, a few steps from a close start). Under white
// noise this is the maximum-likelihood edge position and uses every sample of the transition,
// where the three-point peak fit uses three noisy differences. Empty when it does not settle.
std::optional<double> fit_step(const std::vector<double>& I, double t_init, double w_init, int sign) {
  const int m = static_cast<int>(I.size());
  const int half = std::clamp(static_cast<int>(std::lround(2.5 * w_init)), 3, 10);
  const int j0 = std::max(0, static_cast<int>(std::lround(t_init)) - half);
  const int j1 = std::min(m - 1, static_cast<int>(std::lround(t_init)) + half);
  if (j1 - j0 < 6) return std::nullopt;
  const double lo = sign > 0 ? I[static_cast<std::size_t>(j0)] : I[static_cast<std::size_t>(j1)];
  const double hi = sign > 0 ? I[static_cast<std::size_t>(j1)] : I[static_cast<std::size_t>(j0)];
  // Parameters: a, b, t, w; b carries the sign of the step.
  double a = sign > 0 ? lo : hi, b = sign * (hi - lo), t = t_init, w = std::max(0.6, w_init);
  if (!(sign * b > 0)) return std::nullopt;
  constexpr double kInvSqrt2 = 0.70710678118654752, kInvSqrt2Pi = 0.3989422804014327;
  for (int it = 0; it < 4; ++it) {
    Eigen::Matrix4d N = Eigen::Matrix4d::Zero();
    Eigen::Vector4d r = Eigen::Vector4d::Zero();
    for (int j = j0; j <= j1; ++j) {
      const double z = (j - t) / w;
      const double Phi = 0.5 * (1 + std::erf(z * kInvSqrt2));
      const double phi = kInvSqrt2Pi * std::exp(-0.5 * z * z);
      const Eigen::Vector4d J(1.0, Phi, -b * phi / w, -b * phi * z / w);
      const double res = I[static_cast<std::size_t>(j)] - (a + b * Phi);
      N += J * J.transpose();
      r += J * res;
    }
    N.diagonal() *= 1.0 + 1e-6;
    const Eigen::Vector4d d = N.ldlt().solve(r);
    if (!d.allFinite()) return std::nullopt;
    a += d(0);
    b += d(1);
    t += std::clamp(d(2), -1.0, 1.0);
    w = std::clamp(w + d(3), 0.4, 3.0 * w_init + 1.0);
    if (std::abs(d(2)) < 1e-3) break;
  }
  if (!(sign * b > 0) || !(std::abs(t - t_init) < 1.5)) return std::nullopt;
  return t;
}

// Gradient peak of the expected sign on a profile sampled at 1 px: central differences, then a
// 3-point Gaussian fit (exact for a Gaussian-blurred step's derivative; parabola when a sample is
// not positive). outermost: the last local maximum reaching half the strongest (holes: the
// surface edge lies outside the bore wall's edge).
std::optional<EdgeHit> locate_edge(const std::vector<double>& I, double t0, int sign, bool outermost, bool step_fit = false) {
  const int m = static_cast<int>(I.size());
  if (m < 7) return std::nullopt;
  std::vector<double> g(I.size(), 0.0);
  for (int j = 1; j + 1 < m; ++j) g[j] = sign * 0.5 * (I[j + 1] - I[j - 1]);
  int jmax = -1;
  for (int j = 2; j + 2 < m; ++j)
    if (jmax < 0 || g[j] > g[jmax]) jmax = j;
  if (jmax < 0 || !(g[jmax] > 0)) return std::nullopt;
  if (outermost) {
    for (int j = m - 3; j > jmax; --j)
      if (g[j] >= 0.5 * g[jmax] && g[j] >= g[j - 1] && g[j] >= g[j + 1]) {
        jmax = j;
        break;
      }
  }
  // A peak on the window's rim is the flank of something outside the window.
  if (g[jmax - 1] > g[jmax] || g[jmax + 1] > g[jmax]) return std::nullopt;
  double neighbour = std::numeric_limits<double>::infinity();
  for (int j = 1; j + 1 < m; ++j)
    if (j != jmax && g[j] >= 0.25 * g[jmax] && g[j] >= g[j - 1] && g[j] >= g[j + 1])
      neighbour = std::min(neighbour, static_cast<double>(std::abs(j - jmax)));
  const double gm = g[jmax - 1], g0 = g[jmax], gp = g[jmax + 1];
  EdgeHit hit;
  hit.strength = g0;
  hit.neighbour = neighbour;
  // A Gaussian-blurred step of height h has the peak gradient h / (sigma sqrt(2 pi)); the window's
  // ends give h. Robust where neighbouring edges of opposite sign narrow the peak (rings).
  const double step = sign * ((I[static_cast<std::size_t>(m - 1)] + I[static_cast<std::size_t>(m - 2)]) - (I[0] + I[1])) / 2;
  if (step > 0) hit.step_width = step / (g0 * 2.5066282746310002);
  double delta = 0;
  if (gm > 0 && gp > 0) {
    const double lm = std::log(gm), l0 = std::log(g0), lp = std::log(gp);
    const double d2 = lm - 2 * l0 + lp;
    if (d2 < 0) {
      delta = 0.5 * (lm - lp) / d2;
      hit.width = std::sqrt(-1.0 / d2);
    }
  } else {
    const double d2 = gm - 2 * g0 + gp;
    if (d2 < 0) delta = 0.5 * (gm - gp) / d2;
  }
  if (!(std::abs(delta) <= 0.5)) delta = std::clamp(delta, -0.5, 0.5);
  hit.t = t0 + jmax + delta;
  // A step fit over a window holding a second edge would fit neither; the peak stays.
  if (step_fit && !(outermost && neighbour < 2.0 * std::clamp(2.5 * (hit.width > 0 ? hit.width : 1.5), 3.0, 10.0))) {
    // Sigma of the step itself: the gradient peak's width less the central difference's base.
    const double w0 = hit.width > 0 ? std::sqrt(std::max(0.36, hit.width * hit.width - 0.33)) : 1.5;
    const auto t = fit_step(I, jmax + delta, w0, sign);
    if (!t) return std::nullopt;
    hit.t = t0 + *t;
  }
  return hit;
}

// ---------------------------------------------------------------------------------------------
// Coarse candidates.

enum class Verdict { good, wrong_size, low_contrast, no_structure, cut };

struct Candidate {
  Eigen::Vector2d centre = Eigen::Vector2d::Zero();  // full-resolution distorted px
  double a = 0, b = 0, angle = 0;                    // full-resolution px
  int polarity = 1;                                  // +1: inside darker than outside
  double contrast = 0;                               // outer edge, grey
  double size_ratio = 1;                             // a / expected
  Verdict verdict = Verdict::good;
  std::string why;
};

struct Setup {
  const DetectionOptions* opt = nullptr;
  Sampler sampler;
  Lens lens;
  double expected_radius_px = 0;  // outer edge
  std::vector<double> radii;      // mm, outermost first
  bool ring = true;
};

// Mean of `diff` in bands of normalised elliptical radius; returns false when a band is empty.
bool band_means(const cv::Mat& diff, const cv::RotatedRect& box, const std::vector<std::pair<double, double>>& bands,
                std::vector<double>& means) {
  const double a = static_cast<double>(box.size.width) / 2.0, b = static_cast<double>(box.size.height) / 2.0;
  const double ang = static_cast<double>(box.angle) * kPi / 180.0;
  const double bcx = static_cast<double>(box.center.x), bcy = static_cast<double>(box.center.y);
  const double ca = std::cos(ang), sa = std::sin(ang);
  double rho_max = 0;
  for (const auto& bd : bands) rho_max = std::max(rho_max, bd.second);
  const double reach = rho_max * std::max(a, b) + 1;
  const int x0 = std::max(0, static_cast<int>(bcx - reach)), x1 = std::min(diff.cols - 1, static_cast<int>(bcx + reach));
  const int y0 = std::max(0, static_cast<int>(bcy - reach)), y1 = std::min(diff.rows - 1, static_cast<int>(bcy + reach));
  std::vector<double> sum(bands.size(), 0.0);
  std::vector<int> cnt(bands.size(), 0);
  for (int y = y0; y <= y1; ++y) {
    const float* row = diff.ptr<float>(y);
    for (int x = x0; x <= x1; ++x) {
      const double dx = x - bcx, dy = y - bcy;
      const double u = (dx * ca + dy * sa) / a, v = (-dx * sa + dy * ca) / b;
      const double rho = std::sqrt(u * u + v * v);
      for (std::size_t k = 0; k < bands.size(); ++k)
        if (rho >= bands[k].first && rho < bands[k].second) {
          sum[k] += static_cast<double>(row[x]);
          ++cnt[k];
        }
    }
  }
  means.assign(bands.size(), 0.0);
  for (std::size_t k = 0; k < bands.size(); ++k) {
    if (cnt[k] < 3) return false;
    means[k] = sum[k] / cnt[k];
  }
  return true;
}

struct CoarseResult {
  std::vector<Candidate> candidates;
  std::string global_problem;  // e.g. uniform image
  DetectionStatus global_status = DetectionStatus::ok;
};

// Mean over f x f blocks, scaled to the 8-bit grey level, straight into floats: one pass over the
// full frame with integer row sums (cheaper than an 8-bit resize followed by a float copy, and
// free of OpenCV's thread dispatch, which costs more than it saves on one core).
template <typename T>
void area_reduce_rows(const cv::Mat& src, int f, double scale, cv::Mat& dst) {
  const int W = dst.cols;
  std::vector<std::uint32_t> acc(static_cast<std::size_t>(src.cols));
  const float k = static_cast<float>(scale / (f * f));
  for (int y = 0; y < dst.rows; ++y) {
    std::fill(acc.begin(), acc.end(), 0u);
    for (int r = 0; r < f; ++r) {
      const T* row = src.ptr<T>(y * f + r);
      std::uint32_t* a = acc.data();
      for (int x = 0; x < src.cols; ++x) a[x] += row[x];
    }
    float* out = dst.ptr<float>(y);
    const std::uint32_t* a = acc.data();
    for (int x = 0; x < W; ++x) {
      std::uint32_t sum = 0;
      for (int c = 0; c < f; ++c) sum += a[x * f + c];
      out[x] = k * static_cast<float>(sum);
    }
  }
}

// The usual case (8 bit, f = 4): column sums of four rows in 16 bit (vectorised by the
// compiler), then the four sums of a block added at once as the lanes of a 64-bit word (one
// multiply puts their sum, at most 4080 * 4, in the top lane).
void area_reduce_8u_4(const cv::Mat& src, double scale, cv::Mat& dst) {
  const int W = dst.cols, n = 4 * W;
  std::vector<std::uint16_t> acc(static_cast<std::size_t>(n));
  const float k = static_cast<float>(scale / 16.0);
  for (int y = 0; y < dst.rows; ++y) {
    const std::uint8_t* r0 = src.ptr<std::uint8_t>(4 * y);
    const std::uint8_t* r1 = src.ptr<std::uint8_t>(4 * y + 1);
    const std::uint8_t* r2 = src.ptr<std::uint8_t>(4 * y + 2);
    const std::uint8_t* r3 = src.ptr<std::uint8_t>(4 * y + 3);
    std::uint16_t* a = acc.data();
    int x = 0;
#if CV_SIMD128
    // Explicit SIMD: at -O2 the compiler's cheap cost model leaves this loop scalar.
    for (; x + 16 <= n; x += 16) {
      cv::v_uint16x8 l0, h0, l1, h1, l2, h2, l3, h3;
      cv::v_expand(cv::v_load(r0 + x), l0, h0);
      cv::v_expand(cv::v_load(r1 + x), l1, h1);
      cv::v_expand(cv::v_load(r2 + x), l2, h2);
      cv::v_expand(cv::v_load(r3 + x), l3, h3);
      cv::v_store(a + x, (l0 + l1) + (l2 + l3));
      cv::v_store(a + x + 8, (h0 + h1) + (h2 + h3));
    }
#endif
    for (; x < n; ++x) a[x] = static_cast<std::uint16_t>(r0[x] + r1[x] + r2[x] + r3[x]);
    float* out = dst.ptr<float>(y);
    for (int i = 0; i < W; ++i) {
      std::uint64_t v;
      std::memcpy(&v, a + 4 * static_cast<std::ptrdiff_t>(i), 8);
      out[i] = k * static_cast<float>((v * 0x0001000100010001ull) >> 48);
    }
  }
}

cv::Mat area_reduce(const cv::Mat& src, int f, double scale) {
  cv::Mat dst(src.rows / f, src.cols / f, CV_32F);
  if (src.depth() == CV_8U && f == 4)
    area_reduce_8u_4(src, scale, dst);
  else if (src.depth() == CV_8U)
    area_reduce_rows<std::uint8_t>(src, f, scale, dst);
  else
    area_reduce_rows<std::uint16_t>(src, f, scale, dst);
  return dst;
}

CoarseResult find_candidates(const cv::Mat& full, const Setup& s) {
  const DetectionOptions& opt = *s.opt;
  CoarseResult out;
  // Region: the whole frame, or a square around the expected position with room for a target
  // whose centre lies on the ROI circle.
  cv::Rect region(0, 0, full.cols, full.rows);
  if (opt.expected_px) {
    const double margin = opt.roi_radius_px + 1.6 * s.expected_radius_px * (1 + opt.size_tolerance) + 8;
    const double ex = opt.expected_px->x(), ey = opt.expected_px->y();
    const int x0 = static_cast<int>(std::floor(std::clamp(ex - margin, 0.0, static_cast<double>(full.cols))));
    const int y0 = static_cast<int>(std::floor(std::clamp(ey - margin, 0.0, static_cast<double>(full.rows))));
    const int x1 = static_cast<int>(std::ceil(std::clamp(ex + margin, 0.0, static_cast<double>(full.cols))));
    const int y1 = static_cast<int>(std::ceil(std::clamp(ey + margin, 0.0, static_cast<double>(full.rows))));
    region = cv::Rect(x0, y0, x1 - x0, y1 - y0);
  }
  // Reduction so that the outer radius spans at least ~12 coarse pixels.
  const int f = std::clamp(static_cast<int>(s.expected_radius_px / 12.0), 1, 4);
  region.width -= region.width % f;
  region.height -= region.height % f;
  if (region.width < 8 * f || region.height < 8 * f) {
    out.global_status = DetectionStatus::no_target;
    out.global_problem = "region of interest lies outside the frame";
    return out;
  }
  const cv::Mat src = full(region);
  cv::Mat small = area_reduce(src, f, s.sampler.scale);
  {
    cv::Mat sat;
    cv::compare(small, 254.0, sat, cv::CMP_GE);
    const double frac = cv::countNonZero(sat) / static_cast<double>(small.total());
    if (frac > 0.5) {
      out.global_status = DetectionStatus::bad_image;
      out.global_problem = "overexposed: " + fmt(100 * frac, 0) + " % of the image saturated";
      return out;
    }
  }
  double lo = 0, hi = 0;
  cv::minMaxLoc(small, &lo, &hi);
  if (hi - lo < 0.25 * opt.min_contrast_grey) {
    // A uniform frame (lens cap, dark, blown out): say so rather than "no target". Within a
    // region of interest it only means the target is not there.
    out.global_status = opt.expected_px ? DetectionStatus::no_target : DetectionStatus::low_contrast;
    out.global_problem = std::string(opt.expected_px ? "region of interest" : "image") + " without contrast (grey " +
                         fmt(lo, 0) + ".." + fmt(hi, 0) + " in the 8-bit scale)";
    return out;
  }

  // Local background: box mean over ~8 expected radii; second pass leaves out the pixels that
  // differ from the first estimate by more than the threshold (the targets themselves), so a
  // dark target does not pull the background down around itself and create a false bright halo.
  // The background is smooth on the scale of the box, so it is estimated on a further reduced
  // image and interpolated back (most of the cost of the coarse stage otherwise).
  const double thr = 0.5 * opt.min_contrast_grey;
  const int g = std::clamp(static_cast<int>(s.expected_radius_px / f / 6.0), 1, 4);
  cv::Mat tiny;
  if (g > 1 && small.cols >= 8 * g && small.rows >= 8 * g)
    cv::resize(small, tiny, cv::Size(small.cols / g, small.rows / g), 0, 0, cv::INTER_AREA);
  else
    tiny = small;
  const double gs = static_cast<double>(small.cols) / tiny.cols;
  const double rc = s.expected_radius_px / f;
  int k = static_cast<int>(8 * rc / gs) | 1;
  k = std::min(k, (std::min(tiny.cols, tiny.rows) - 1) | 1);
  k = std::max(k, 3);
  cv::Mat bg1, diff1, keep, num, den, bg_tiny, bg;
  cv::blur(tiny, bg1, cv::Size(k, k), cv::Point(-1, -1), cv::BORDER_REFLECT);
  cv::absdiff(tiny, bg1, diff1);
  cv::compare(diff1, thr, keep, cv::CMP_LT);
  keep.convertTo(keep, CV_32F, 1.0 / 255.0);
  cv::blur(tiny.mul(keep), num, cv::Size(k, k), cv::Point(-1, -1), cv::BORDER_REFLECT);
  cv::blur(keep, den, cv::Size(k, k), cv::Point(-1, -1), cv::BORDER_REFLECT);
  cv::max(den, 0.05, den);
  cv::divide(num, den, bg_tiny);
  if (tiny.size() != small.size())
    cv::resize(bg_tiny, bg, small.size(), 0, 0, cv::INTER_LINEAR);
  else
    bg = bg_tiny;
  cv::Mat diff = small - bg;

  const int polarity_choice = opt.target.polarity == TargetModel::Polarity::dark_on_light   ? 1
                              : opt.target.polarity == TargetModel::Polarity::light_on_dark ? -1
                                                                                            : 0;
  const bool frame_left = region.x == 0, frame_top = region.y == 0;
  const bool frame_right = region.x + region.width >= full.cols - f, frame_bottom = region.y + region.height >= full.rows - f;

  for (int pol : {1, -1}) {
    if (polarity_choice != 0 && pol != polarity_choice) continue;
    cv::Mat mask;
    if (pol > 0)
      cv::compare(diff, -thr, mask, cv::CMP_LT);
    else
      cv::compare(diff, thr, mask, cv::CMP_GT);
    std::vector<std::vector<cv::Point>> contours;
    cv::findContours(mask, contours, cv::RETR_EXTERNAL, cv::CHAIN_APPROX_NONE);
    for (const auto& c : contours) {
      if (c.size() < 8) continue;
      const double area = cv::contourArea(c);
      if (area < kPi * (0.3 * rc) * (0.3 * rc)) continue;  // texture, dust: not even a candidate
      const cv::Rect br = cv::boundingRect(c);
      const bool touches = (br.x <= 0 && frame_left) || (br.y <= 0 && frame_top) ||
                           (br.x + br.width >= small.cols && frame_right) || (br.y + br.height >= small.rows && frame_bottom);
      const bool touches_roi = br.x <= 0 || br.y <= 0 || br.x + br.width >= small.cols || br.y + br.height >= small.rows;
      const double max_extent = 2 * rc * (1 + opt.size_tolerance) + 2;
      if (touches) {
        if (br.width <= max_extent && br.height <= max_extent && area > 0.15 * kPi * rc * rc) {
          Candidate cand;
          cand.verdict = Verdict::cut;
          cand.centre = {f * (br.x + 0.5 * br.width) + (f - 1) / 2.0 + region.x, f * (br.y + 0.5 * br.height) + (f - 1) / 2.0 + region.y};
          cand.why = "blob of the target's size touches the frame border";
          out.candidates.push_back(cand);
        }
        continue;
      }
      if (touches_roi) continue;  // a blob cut by the ROI (not the frame): outside the search
      const cv::RotatedRect box = cv::fitEllipse(c);
      const double bw = static_cast<double>(box.size.width), bh = static_cast<double>(box.size.height);
      const double a = std::max(bw, bh) / 2.0;
      const double b = std::min(bw, bh) / 2.0;
      if (!(b > 0)) continue;
      std::vector<cv::Point> hull;
      cv::convexHull(c, hull);
      const double hull_area = cv::contourArea(hull);
      const double fill = area / (kPi * a * b);
      // Shape: a filled ellipse (rings: the outer contour encloses the inner rings).
      if (fill < 0.8 || fill > 1.2 || hull_area <= 0 || area / hull_area < 0.88 || b / a < kCos35 - 0.05) continue;
      Candidate cand;
      cand.polarity = pol;
      cand.centre = {f * static_cast<double>(box.center.x) + (f - 1) / 2.0 + region.x,
                     f * static_cast<double>(box.center.y) + (f - 1) / 2.0 + region.y};
      cand.a = a * f;
      cand.b = b * f;
      cand.angle = (static_cast<double>(box.angle) + (bw >= bh ? 0.0 : 90.0)) * kPi / 180.0;
      // The mask boundary sits on the outer foot of the blurred edge: about a coarse pixel wide.
      cand.size_ratio = (a - 0.5) / rc;
      if (std::abs(cand.size_ratio - 1) > opt.size_tolerance) {
        cand.verdict = Verdict::wrong_size;
        cand.why = "blob radius " + fmt((a - 0.5) * f, 1) + " px, expected " + fmt(s.expected_radius_px, 1) + " px";
        out.candidates.push_back(cand);
        continue;
      }
      if (opt.expected_px && (cand.centre - *opt.expected_px).norm() > opt.roi_radius_px) continue;
      // Structure: band means of the background-corrected image between the model's edges.
      std::vector<std::pair<double, double>> bands;
      const double m = std::max(1.5 / b, 0.07);
      bands.emplace_back(1.0 + m + 0.05, 1.45);  // outside
      for (std::size_t e = 0; e < s.radii.size(); ++e) {
        const double outer = s.radii[e] / s.radii[0];
        const double inner = e + 1 < s.radii.size() ? s.radii[e + 1] / s.radii[0] : 0.0;
        // Holes: only the outer part of the opening (the bore wall can fill the rest).
        const double lo_rho = s.ring ? inner + (inner > 0 ? m : 0.0) : 0.55;
        bands.emplace_back(lo_rho, outer - m);
      }
      std::vector<double> means;
      cv::RotatedRect nb = box;
      if (!band_means(diff, nb, bands, means)) {
        cand.verdict = Verdict::no_structure;
        cand.why = "too small to check the ring structure";
        out.candidates.push_back(cand);
        continue;
      }
      // Edge e separates band e+1 (inside) from band e (outside); inside darker for polarity +1 at
      // the outer edge, alternating inwards.
      cand.contrast = pol * (means[0] - means[1]);
      bool structure = true;
      for (std::size_t e = 1; e < s.radii.size() && s.ring; ++e) {
        const double sign = (e % 2 == 0) ? 1.0 : -1.0;
        const double ce = pol * sign * (means[e] - means[e + 1]);
        if (ce < std::max(0.5 * opt.min_contrast_grey, 0.25 * cand.contrast)) structure = false;
      }
      if (cand.contrast < opt.min_contrast_grey) {
        cand.verdict = Verdict::low_contrast;
        cand.why = "contrast " + fmt(cand.contrast, 1) + " grey, minimum " + fmt(opt.min_contrast_grey, 1);
      } else if (!structure) {
        cand.verdict = Verdict::no_structure;
        cand.why = "blob of the right size without the ring structure";
      }
      out.candidates.push_back(cand);
    }
  }
  return out;
}

// ---------------------------------------------------------------------------------------------
// Fine stage.

struct EdgeFit {
  RobustFit fit;
  double width = 0;     // median gradient-peak sigma, px
  double strength = 0;  // median gradient, grey / px
  std::size_t rays = 0;
};

struct Fine {
  DetectionStatus status = DetectionStatus::ok;
  std::string reason;
  Detection det;
};

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

// Pass 1: radial profiles from the coarse centre in the distorted image; the search window of
// edge k is centred on the coarse ellipse scaled by r_k / r_0.
std::vector<Eigen::Vector2d> radial_pass(const Setup& s, const Candidate& c, std::size_t edge, int sign, double half_window,
                                         std::vector<double>& widths, std::vector<double>& strengths, std::size_t& rays) {
  const double scale = s.radii[edge] / s.radii[0];
  const double mean_r = 0.5 * (c.a + c.b) * scale;
  const int n = std::clamp(static_cast<int>(2 * kPi * mean_r / 1.5), 48, 720);
  rays = static_cast<std::size_t>(n);
  std::vector<Eigen::Vector2d> pts;
  pts.reserve(static_cast<std::size_t>(n));
  std::vector<double> prof;
  const int len = static_cast<int>(std::ceil(2 * half_window)) + 3;
  for (int i = 0; i < n; ++i) {
    const double th = 2 * kPi * i / n;
    const double dth = th - c.angle;
    const double rho = c.a * c.b / std::hypot(c.b * std::cos(dth), c.a * std::sin(dth)) * scale;
    const Eigen::Vector2d dir(std::cos(th), std::sin(th));
    const double t0 = rho - half_window - 1;
    if (t0 < 1) continue;
    prof.assign(static_cast<std::size_t>(len), 0.0);
    bool ok = true;
    for (int j = 0; j < len && ok; ++j) {
      const Eigen::Vector2d p = c.centre + (t0 + j) * dir;
      ok = s.sampler.sample(p.x(), p.y(), prof[static_cast<std::size_t>(j)]);
    }
    if (!ok) continue;
    const auto hit = locate_edge(prof, t0, sign, !s.ring);
    if (!hit) continue;
    const auto u = s.lens.undistort(c.centre + hit->t * dir);
    if (!u) continue;
    pts.push_back(*u);
    const double wd = s.ring ? hit->step_width : hit->width;
    if (wd > 0) widths.push_back(wd);
    strengths.push_back(hit->strength);
  }
  return pts;
}

// Pass 2: profiles along the normals of the fitted ellipse, i.e. straight lines in undistorted
// pixels; each sample is mapped into the distorted frame to read the image.
std::vector<Eigen::Vector2d> normal_pass(const Setup& s, const Ellipse& e, int sign, double half_window,
                                         std::vector<double>& widths, std::vector<double>& strengths, std::size_t& rays) {
  const double perimeter = kPi * (3 * (e.semi_major + e.semi_minor) -
                                  std::sqrt((3 * e.semi_major + e.semi_minor) * (e.semi_major + 3 * e.semi_minor)));
  const int n = std::clamp(static_cast<int>(perimeter), 64, 1500);
  rays = static_cast<std::size_t>(n);
  const double ca = std::cos(e.angle_rad), sa = std::sin(e.angle_rad);
  std::vector<Eigen::Vector2d> pts;
  pts.reserve(static_cast<std::size_t>(n));
  const int len = static_cast<int>(std::ceil(2 * half_window)) + 3;
  std::vector<double> prof(static_cast<std::size_t>(len));
  for (int i = 0; i < n; ++i) {
    const double ph = 2 * kPi * (i + 0.5) / n;
    const double lx = e.semi_major * std::cos(ph), ly = e.semi_minor * std::sin(ph);
    const Eigen::Vector2d p = e.centre + Eigen::Vector2d(ca * lx - sa * ly, sa * lx + ca * ly);
    const double nx = e.semi_minor * std::cos(ph), ny = e.semi_major * std::sin(ph);
    Eigen::Vector2d nrm(ca * nx - sa * ny, sa * nx + ca * ny);
    nrm.normalize();
    const double t0 = -half_window - 1;
    bool ok = true;
    for (int j = 0; j < len && ok; ++j) {
      const Eigen::Vector2d q = s.lens.distort(p + (t0 + j) * nrm);
      ok = s.sampler.sample(q.x(), q.y(), prof[static_cast<std::size_t>(j)]);
    }
    if (!ok) continue;
    const auto hit = locate_edge(prof, t0, sign, !s.ring, true);
    if (!hit) continue;
    pts.push_back(p + hit->t * nrm);
    const double wd = s.ring ? hit->step_width : hit->width;
    if (wd > 0) widths.push_back(wd);
    strengths.push_back(hit->strength);
  }
  return pts;
}


// ---------------------------------------------------------------------------------------------
// Holes with a known plane normal: the circle itself in 3-D.
//
// A circle of radius R, centre C (camera frame, mm) on the plane with unit normal n is seen on
// the cone of rays x (normalised, x = K^-1 u) with
//   (n.C)^2 |x|^2 - 2 (n.C)(C.x)(n.x) + (|C|^2 - R^2)(n.x)^2 = 0,
// from |lambda x - C| = R with lambda = (n.C)/(n.x) (the ray's point on the plane), times (n.x)^2.
// That is x^T Q x = 0 with Q = (n.C)^2 I - (n.C)(C n^T + n C^T) + (|C|^2 - R^2) n n^T, and in
// undistorted pixels Q_u = K^-T Q K^-1. Residual of edge point u: its Sampson distance to Q_u,
//   r = (u~^T Q_u u~) / |grad_u (u~^T Q_u u~)|, grad = 2 (Q_u u~)_{0,1},
// the first-order geometric distance in px. Three unknowns (C), fitted by Gauss-Newton; the image
// of the centre is then K C exactly, with no pole construction on a general ellipse.
//
// Which edge points to trust: on the far side the bore wall shows as a band between the surface
// edge and the image of the bottom edge. Where the band is narrow the two edges merge, or pull on
// each other, and the measured edge lies inside the surface edge; never outside it. So the
// trimming is one-sided: a point more than kInwardTrim robust sigmas inside the circle is taken
// as pulled by the wall and left out, one outside only beyond 3 sigmas (texture, a scratch). The
// wall's position is not predicted from the normal and the plate thickness: a normal 2 degrees
// off moves the predicted band by t sin(2 deg), about 3 px at 220 mm, as much as the band itself
// in a near-frontal view.
struct HoleFit {
  Eigen::Vector3d C = Eigen::Vector3d::Zero();
  Eigen::Vector2d centre_u = Eigen::Vector2d::Zero();
  double var = 0;  // per axis, px^2
  double rms = 0;
  std::vector<Eigen::Vector2d> inliers;
};

Eigen::Matrix3d circle_conic_px(const Eigen::Vector3d& C, const Eigen::Vector3d& n, double R, const Eigen::Matrix3d& Kinv) {
  const double nc = n.dot(C);
  const Eigen::Matrix3d Q = nc * nc * Eigen::Matrix3d::Identity() - nc * (C * n.transpose() + n * C.transpose()) +
                            (C.squaredNorm() - R * R) * (n * n.transpose());
  return Kinv.transpose() * Q * Kinv;
}

double sampson_px(const Eigen::Matrix3d& Qu, const Eigen::Vector2d& u) {
  const Eigen::Vector3d uh = u.homogeneous();
  const Eigen::Vector3d g = Qu * uh;
  const double gn = 2 * std::hypot(g.x(), g.y());
  return gn > 0 ? uh.dot(g) / gn : 0.0;
}

// Gauss-Newton normal equations of the Sampson residuals of the points in use for circle centre
// C (numeric Jacobian, forward differences: three unknowns, a few hundred points).
struct CircleNormalEquations {
  Eigen::Matrix3d N = Eigen::Matrix3d::Zero();
  Eigen::Vector3d g = Eigen::Vector3d::Zero();  // J^T r
  double ss = 0;                                // sum of r^2
  std::size_t m = 0;                            // points in use
};

CircleNormalEquations circle_normal_equations(const std::vector<Eigen::Vector2d>& pts, const std::vector<char>& use,
                                              const Eigen::Vector3d& C, const Eigen::Vector3d& n, double R,
                                              const Eigen::Matrix3d& Kinv) {
  CircleNormalEquations e;
  const Eigen::Matrix3d Q0 = circle_conic_px(C, n, R, Kinv);
  std::array<Eigen::Matrix3d, 3> Qp;
  const double h = 1e-5 * C.norm();
  for (int k = 0; k < 3; ++k) {
    Eigen::Vector3d Cp = C;
    Cp(k) += h;
    Qp[static_cast<std::size_t>(k)] = circle_conic_px(Cp, n, R, Kinv);
  }
  for (std::size_t i = 0; i < pts.size(); ++i) {
    if (!use[i]) continue;
    const double r0 = sampson_px(Q0, pts[i]);
    Eigen::Vector3d J;
    for (int k = 0; k < 3; ++k) J(k) = (sampson_px(Qp[static_cast<std::size_t>(k)], pts[i]) - r0) / h;
    e.N += J * J.transpose();
    e.g += J * r0;
    e.ss += r0 * r0;
    ++e.m;
  }
  return e;
}

std::optional<HoleFit> fit_hole_with_normal(const std::vector<Eigen::Vector2d>& pts, const Lens& lens, Eigen::Vector3d n,
                                            double R, const Eigen::Vector2d& centre0, double semi_major) {
  if (pts.size() < 12 || !(semi_major > 0)) return std::nullopt;
  n.normalize();
  // Start: on the ray through the first centre estimate, at the depth the size gives.
  const double f = 0.5 * (lens.K(0, 0) + lens.K(1, 1));
  const Eigen::Vector3d ray = lens.Kinv * centre0.homogeneous();
  HoleFit out;
  out.C = ray / ray.z() * (f * R / semi_major);
  std::vector<char> use(pts.size(), 1);
  std::vector<double> r(pts.size());
  double sigma = 1.0;
  for (int round = 0; round < 4; ++round) {
    // Which points: the wall band from the current circle, and residuals within 3 sigma.
    const Eigen::Matrix3d Qu = circle_conic_px(out.C, n, R, lens.Kinv);
    const Eigen::Vector3d ch = lens.K * out.C;
    const double outside_sign = ch.dot(Qu * ch) > 0 ? -1.0 : 1.0;
    std::size_t kept = 0;
    for (std::size_t i = 0; i < pts.size(); ++i) {
      bool ok = true;
      if (ok && round > 0) {
        // One-sided: the wall only ever pulls an edge point inwards (negative Sampson distance
        // with Q positive outside), so inward residuals beyond noise are dropped, outward ones
        // only as outliers.
        const double ri = sampson_px(Qu, pts[i]) * outside_sign;
        if (ri > 3 * sigma || ri < -kInwardTrim * sigma) ok = false;
      }
      use[i] = ok ? 1 : 0;
      kept += ok ? 1 : 0;
    }
    if (kept < 12) return std::nullopt;
    // Gauss-Newton on C.
    for (int it = 0; it < 8; ++it) {
      CircleNormalEquations e = circle_normal_equations(pts, use, out.C, n, R, lens.Kinv);
      Eigen::Matrix3d& N = e.N;
      const Eigen::Vector3d& g = e.g;
      N.diagonal() *= 1.0 + 1e-9;
      const Eigen::Vector3d d = N.ldlt().solve(-g);
      if (!d.allFinite()) return std::nullopt;
      out.C += d;
      if (d.norm() < 1e-7 * out.C.norm()) break;
    }
    // Residual scale (MAD) of the points in use.
    const Eigen::Matrix3d Q1 = circle_conic_px(out.C, n, R, lens.Kinv);
    std::vector<double> a;
    for (std::size_t i = 0; i < pts.size(); ++i)
      if (use[i]) a.push_back(std::abs(sampson_px(Q1, pts[i])));
    std::nth_element(a.begin(), a.begin() + static_cast<std::ptrdiff_t>(a.size() / 2), a.end());
    sigma = std::max(1.4826 * a[a.size() / 2], 0.02);
  }
  if (!(out.C.z() > 0) || !out.C.allFinite()) return std::nullopt;
  // Covariance of C from the last normal equations, propagated to the image of the centre.
  const CircleNormalEquations final_eq = circle_normal_equations(pts, use, out.C, n, R, lens.Kinv);
  for (std::size_t i = 0; i < pts.size(); ++i)
    if (use[i]) out.inliers.push_back(pts[i]);
  const Eigen::Matrix3d& N = final_eq.N;
  const double h = 1e-5 * out.C.norm();
  out.rms = std::sqrt(final_eq.ss / static_cast<double>(final_eq.m));
  const Eigen::Matrix3d cov = std::max(out.rms * out.rms, 0.02 * 0.02) * N.inverse();
  const Eigen::Vector3d kc = lens.K * out.C;
  out.centre_u = kc.hnormalized();
  Eigen::Matrix<double, 2, 3> Jc;
  for (int k = 0; k < 3; ++k) {
    Eigen::Vector3d Cp = out.C;
    Cp(k) += h;
    Jc.col(k) = ((lens.K * Cp).hnormalized() - out.centre_u) / h;
  }
  out.var = 0.5 * (Jc * cov * Jc.transpose()).trace();
  if (!std::isfinite(out.var)) return std::nullopt;
  return out;
}

// ---------------------------------------------------------------------------------------------
// Holes with a known plane normal, last stage: the grey levels themselves.
//
// The gradient peaks above locate the surface edge well wherever the bore wall's band is wide or
// absent, but where it is 1 to 4 px wide (near-frontal views) the wall's inner edge merges with
// the surface edge and pulls the peak inwards along an arc; trimming cannot remove a pull that
// covers half the circle smoothly, and the circle fit turns it into a shift. So the last stage
// models the profiles as the renderer's geometry makes them: along a profile line p + s d
// (undistorted px, s outward) the grey is
//   m(s) = alpha + kappa (rho T(s) + (1 - rho) V(s)),  T = Phi((s1 - s) / w),  V = Phi((min(s1, s2) - s) / w),
// T the blurred indicator of "inside the surface circle" and V of "inside both it and the image
// of the bottom circle" (the bore's far end: the void seen through the bore): alpha is the
// plate, kappa the plate-to-void contrast and rho the wall's share of it. Along the line both
// regions are half-lines s < s1 and s < s2, so their intersection is s < min(s1, s2) and its
// blur is V; the product T B of the two blurred indicators (B = Phi((s2 - s) / w)) is not: where
// the wall is thinner than the blur (near-frontal views, and the ends of every crescent) it
// darkens the edge as if the void began inside it (T B = Phi^2 at s1 = s2), and the fit then
// pulled the centre by a quarter pixel at 1.5 deg of tilt. Where the bottom circle's image
// reaches beyond the surface edge (the near side) V = T and the profile is a single step. rho is one for the whole bore: with
// a free wall level per profile a single step could be explained by either circle, and the
// bottom circle would take over the surface edge. s1 is where the line meets the
// surface circle (centre C, radius R, normal n: circle_conic_px), s2 where it meets the bottom
// circle (centre D, same R and n; D is free, as the wall's place depends on the plate thickness
// and on a normal known to 2 degrees only). Unknowns: C, D (mm, camera frame), log w and rho
// shared, (alpha, kappa) per profile (uneven light, texture). Least squares on the samples
// r = I - m, Gauss-Newton with Levenberg damping; the per-profile levels are eliminated by the
// Schur complement. With z_k = (s_k - s) / w and zv the one of min(s1, s2):
//   dm/ds1 = kappa (rho + (1 - rho) [s1 <= s2]) phi(z1) / w,  dm/ds2 = kappa (1 - rho) [s2 < s1] phi(z2) / w,
//   dm/drho = kappa (T - V),  dm/dlog w = -kappa (rho phi(z1) z1 + (1 - rho) phi(zv) zv)
// (min is not differentiable at s1 = s2; either side's derivative serves Gauss-Newton there),
// and ds1/dC, ds2/dD by differences of the line-conic intersection. The centre's image is K C.
// Phi and phi by table (linear interpolation at 1/128 steps over |z| <= 8: error below 2e-6,
// against 20-40 ns per std::erf; the profile model evaluates a few hundred thousand).
struct NormalTable {
  static constexpr double kStep = 1.0 / 128.0;
  static constexpr int kN = 8 * 128;
  std::array<double, 2 * kN + 2> Phi{}, phi{};
  NormalTable() {
    for (int k = 0; k <= 2 * kN + 1; ++k) {
      const double z = (k - kN) * kStep;
      Phi[static_cast<std::size_t>(k)] = 0.5 * (1 + std::erf(z * 0.70710678118654752));
      phi[static_cast<std::size_t>(k)] = 0.3989422804014327 * std::exp(-0.5 * z * z);
    }
  }
  void eval(double z, double& P, double& p) const noexcept {
    if (z <= -8.0) {
      P = 0;
      p = 0;
      return;
    }
    if (z >= 8.0) {
      P = 1;
      p = 0;
      return;
    }
    const double x = (z + 8.0) * 128.0;
    const int k = static_cast<int>(x);
    const double f = x - k;
    const auto i = static_cast<std::size_t>(k);
    P = Phi[i] + f * (Phi[i + 1] - Phi[i]);
    p = phi[i] + f * (phi[i + 1] - phi[i]);
  }
};

const NormalTable& normal_table() {
  static const NormalTable table;
  return table;
}

struct ProfileSet {
  std::vector<Eigen::Vector2d> p, d;  // line origin (on the first circle) and outward direction
  std::vector<double> I;              // samples, profile-major
  int lo = 0, hi = 0;                 // sample offsets lo..hi along each line
  std::size_t per() const { return static_cast<std::size_t>(hi - lo) + 1; }
};

// Where the line p + s d meets the conic Qu: the root nearest `near` (largest when `largest`).
std::optional<double> line_conic(const Eigen::Matrix3d& Qu, const Eigen::Vector2d& p, const Eigen::Vector2d& d, double near,
                                 bool largest) {
  const Eigen::Vector3d x0 = p.homogeneous(), x1(d.x(), d.y(), 0.0);
  const double a = x1.dot(Qu * x1), b = x1.dot(Qu * x0), c = x0.dot(Qu * x0);
  const double disc = b * b - a * c;
  if (!(disc >= 0) || a == 0) return std::nullopt;
  const double q = std::sqrt(disc);
  const double r1 = (-b + q) / a, r2 = (-b - q) / a;
  if (largest) return std::max(r1, r2);
  return std::abs(r1 - near) < std::abs(r2 - near) ? r1 : r2;
}

struct ProfileModelFit {
  Eigen::Vector3d C = Eigen::Vector3d::Zero();
  Eigen::Vector2d centre_u = Eigen::Vector2d::Zero();
  double var = 0;    // per axis, px^2, formal
  double rms = 0;    // grey levels
  std::size_t profiles = 0;
};

std::optional<ProfileModelFit> fit_hole_profiles(const Setup& s, const HoleFit& h0, Eigen::Vector3d n, double R,
                                                 double thickness_mm, double w0, double normal_sigma_deg) {
  n.normalize();
  if (n.dot(h0.C) < 0) n = -n;  // away from the camera: the bore's far end lies at C + t n
  const Eigen::Vector3d u = n.unitOrthogonal(), v = n.cross(u);
  const Eigen::Matrix3d& K = s.lens.K;
  const Eigen::Matrix3d& Kinv = s.lens.Kinv;
  const Eigen::Matrix3d Q0 = circle_conic_px(h0.C, n, R, Kinv);
  const Eigen::Vector3d c0h = K * h0.C;
  const double inside = c0h.dot(Q0 * c0h) < 0 ? -1.0 : 1.0;  // sign of the conic inside the circle

  ProfileSet ps;
  w0 = std::clamp(w0, 0.6, 3.0);
  ps.hi = static_cast<int>(std::ceil(3 + 3 * w0));
  ps.lo = -(ps.hi + 8);
  const double radius_px = K(0, 0) * R / h0.C.z();
  const int m = std::clamp(static_cast<int>(2 * kPi * radius_px / 3), 48, 240);
  std::vector<double> prof(ps.per());
  for (int i = 0; i < m; ++i) {
    const double ph = 2 * kPi * (i + 0.25) / m;
    const Eigen::Vector3d P = h0.C + R * (std::cos(ph) * u + std::sin(ph) * v);
    const Eigen::Vector2d p = (K * P).hnormalized();
    const Eigen::Vector3d g = Q0 * p.homogeneous();
    Eigen::Vector2d d(g.x(), g.y());
    if (!(d.norm() > 0)) continue;
    d = d.normalized() * (inside < 0 ? 1.0 : -1.0);
    bool ok = true;
    for (int j = ps.lo; j <= ps.hi && ok; ++j) {
      const Eigen::Vector2d q = s.lens.distort(p + j * d);
      ok = s.sampler.sample(q.x(), q.y(), prof[static_cast<std::size_t>(j - ps.lo)]);
    }
    if (!ok) continue;
    ps.p.push_back(p);
    ps.d.push_back(d);
    ps.I.insert(ps.I.end(), prof.begin(), prof.end());
  }
  const std::size_t np = ps.p.size();
  if (np < 24) return std::nullopt;
  const std::size_t per = ps.per();

  // Parameters: theta = (C, depth t of the bore, tilt of the normal (2), log w, rho); levels
  // (alpha, kappa) per profile. The bottom circle is centred at C + t n: a drilled bore is
  // perpendicular to the surface, so where the wall shows, and how wide, measures the normal.
  // The normal n(a, b) = normalise(n0 + a u + b v) is refined with the prior a, b ~ N(0,
  // sigma_n^2): a normal 2 degrees off biases the centre by about 0.03 px through the
  // perspective correction alone, and the wall and the ellipse's shape measure the tilt.
  constexpr int kG = 8;
  using VecG = Eigen::Matrix<double, kG, 1>;
  using MatG = Eigen::Matrix<double, kG, kG>;
  struct State {
    Eigen::Vector3d C;
    double t = 3.0;
    Eigen::Vector2d tilt = Eigen::Vector2d::Zero();
    double logw = 0;
    double rho = 0.5;
    std::vector<Eigen::Vector2d> lev;
  };
  struct Cross {
    std::vector<double> s1, s2;
    std::vector<char> has2;
    std::vector<Eigen::Matrix<double, 1, 3>> ds1, ds2;  // by C
    std::vector<double> dt2;                           // s2 by t
    std::vector<Eigen::Matrix<double, 1, 2>> dn1, dn2;  // by the tilt
    bool ok = true;
  };
  const Eigen::Vector3d n0 = n;
  auto normal_of = [&](const Eigen::Vector2d& t) -> Eigen::Vector3d { return (n0 + t.x() * u + t.y() * v).normalized(); };
  std::vector<char> use(np, 1);
  auto crossings = [&](const Eigen::Vector3d& C, double t, const Eigen::Vector2d& tilt, bool with_derivatives) {
    Cross x;
    x.s1.assign(np, 0.0);
    x.s2.assign(np, 0.0);
    x.has2.assign(np, 0);
    x.ds1.assign(np, Eigen::Matrix<double, 1, 3>::Zero());
    x.ds2.assign(np, Eigen::Matrix<double, 1, 3>::Zero());
    x.dn1.assign(np, Eigen::Matrix<double, 1, 2>::Zero());
    x.dn2.assign(np, Eigen::Matrix<double, 1, 2>::Zero());
    x.dt2.assign(np, 0.0);
    const Eigen::Vector3d nn = normal_of(tilt);
    const Eigen::Matrix3d Qt = circle_conic_px(C, nn, R, Kinv), Qb = circle_conic_px(C + t * nn, nn, R, Kinv);
    std::array<Eigen::Matrix3d, 3> Qtp, Qbp;
    std::array<Eigen::Matrix3d, 2> Qtn, Qbn;
    Eigen::Matrix3d Qbt;
    const double h = 1e-6 * C.norm();
    constexpr double hn = 1e-6, ht = 1e-5;
    if (with_derivatives) {
      for (int k = 0; k < 3; ++k) {
        Eigen::Vector3d e = Eigen::Vector3d::Zero();
        e(k) = h;
        Qtp[static_cast<std::size_t>(k)] = circle_conic_px(C + e, nn, R, Kinv);
        Qbp[static_cast<std::size_t>(k)] = circle_conic_px(C + e + t * nn, nn, R, Kinv);
      }
      for (int k = 0; k < 2; ++k) {
        Eigen::Vector2d e = tilt;
        e(k) += hn;
        const Eigen::Vector3d np_ = normal_of(e);
        Qtn[static_cast<std::size_t>(k)] = circle_conic_px(C, np_, R, Kinv);
        Qbn[static_cast<std::size_t>(k)] = circle_conic_px(C + t * np_, np_, R, Kinv);
      }
      Qbt = circle_conic_px(C + (t + ht) * nn, nn, R, Kinv);
    }
    for (std::size_t i = 0; i < np; ++i) {
      const auto s1 = line_conic(Qt, ps.p[i], ps.d[i], 0.0, false);
      if (!s1 || std::abs(*s1) > 6.0) {
        if (use[i]) x.ok = false;
        continue;
      }
      x.s1[i] = *s1;
      const auto s2 = line_conic(Qb, ps.p[i], ps.d[i], 0.0, true);
      x.has2[i] = s2.has_value() ? 1 : 0;
      if (s2) x.s2[i] = *s2;
      if (!with_derivatives) continue;
      // Forward difference of the crossing along profile i for a conic built from a stepped
      // parameter; 0 when the stepped conic misses the profile.
      auto step = [&](const auto& Q, double from, bool far, double by) {
        const auto a = line_conic(Q, ps.p[i], ps.d[i], from, far);
        return a ? (*a - from) / by : 0.0;
      };
      for (std::size_t k = 0; k < 3; ++k) {
        x.ds1[i](static_cast<Eigen::Index>(k)) = step(Qtp[k], *s1, false, h);
        if (s2) x.ds2[i](static_cast<Eigen::Index>(k)) = step(Qbp[k], *s2, true, h);
      }
      for (std::size_t k = 0; k < 2; ++k) {
        x.dn1[i](static_cast<Eigen::Index>(k)) = step(Qtn[k], *s1, false, hn);
        if (s2) x.dn2[i](static_cast<Eigen::Index>(k)) = step(Qbn[k], *s2, true, hn);
      }
      if (s2) x.dt2[i] = step(Qbt, *s2, true, ht);
    }
    return x;
  };
  // The model's shape at sample j of profile i per unit of kappa, and its derivatives by s1, s2,
  // log w and rho (the comment above fit_hole_profiles derives them).
  struct Shape {
    double f, ds1, ds2, dlogw, drho;
  };
  const NormalTable& nt = normal_table();
  // The first round fits the smooth product V = T B, the second the exact V from there: with
  // min(s1, s2) the cost is flat in the bottom circle wherever it lies outside the surface
  // circle, and from the 3-D circle fit's start (up to a pixel off at near-frontal views) the
  // exact model alone can settle with the wall on the wrong side (0.78 px off, one frame in 48).
  bool exact_void = false;
  auto shape_at = [&](const Cross& x, std::size_t i, int j, double w, double rho) {
    double T = 0, pT = 0;
    const double z1 = (x.s1[i] - j) / w;
    nt.eval(z1, T, pT);
    // V: the void, inside both circles; none along a line that misses the bottom circle.
    double V = 0, pV = 0, zv = 0;
    bool void_from_s2 = false;
    if (x.has2[i] && !exact_void) {
      // The smooth stand-in of the first round, V = T B, and its derivatives.
      double B = 0, pB = 0;
      const double z2 = (x.s2[i] - j) / w;
      nt.eval(z2, B, pB);
      Shape q;
      q.f = T * (rho + (1 - rho) * B);
      q.ds1 = (rho + (1 - rho) * B) * pT / w;
      q.ds2 = (1 - rho) * T * pB / w;
      q.dlogw = -((rho + (1 - rho) * B) * pT * z1 + (1 - rho) * T * pB * z2);
      q.drho = T * (1 - B);
      return q;
    }
    if (x.has2[i]) {
      void_from_s2 = x.s2[i] < x.s1[i];
      if (void_from_s2) {
        zv = (x.s2[i] - j) / w;
        nt.eval(zv, V, pV);
      } else {
        zv = z1;
        V = T;
        pV = pT;
      }
    }
    Shape q;
    q.f = rho * T + (1 - rho) * V;
    q.ds1 = (rho * pT + (x.has2[i] && !void_from_s2 ? (1 - rho) * pT : 0.0)) / w;
    q.ds2 = void_from_s2 ? (1 - rho) * pV / w : 0.0;
    q.dlogw = -(rho * pT * z1 + (1 - rho) * pV * zv);
    q.drho = T - V;
    return q;
  };
  auto sample = [&](std::size_t i, int j) { return ps.I[i * per + static_cast<std::size_t>(j - ps.lo)]; };
  // Levels by linear least squares for a given geometry; returns the cost.
  // Levels by linear least squares for a given geometry; returns the cost. `stride` > 1 uses
  // every stride-th profile only (the choice of a start).
  auto solve_levels = [&](const Cross& x, double w, double rho, std::vector<Eigen::Vector2d>& lev, std::size_t stride = 1) {
    double cost = 0;
    lev.assign(np, Eigen::Vector2d::Zero());
    for (std::size_t i = 0; i < np; i += stride) {
      if (!use[i]) continue;
      // Closed-form 2 x 2 least squares for y = alpha + kappa f.
      double sf = 0, sff = 0, sy = 0, sfy = 0, syy = 0;
      for (int j = ps.lo; j <= ps.hi; ++j) {
        const double f = shape_at(x, i, j, w, rho).f;
        const double y = sample(i, j);
        sf += f;
        sff += f * f;
        sy += y;
        sfy += f * y;
        syy += y * y;
      }
      const double nn = static_cast<double>(per);
      const double det = nn * sff - sf * sf;
      if (!(det > 1e-9 * nn * nn)) {
        lev[i] = Eigen::Vector2d(sy / nn, 0.0);
        cost += syy - sy * sy / nn;
        continue;
      }
      const double kappa = (nn * sfy - sf * sy) / det;
      const double alpha = (sy - kappa * sf) / nn;
      lev[i] = Eigen::Vector2d(alpha, kappa);
      // Residual sum of squares of the linear fit, in closed form.
      cost += std::max(0.0, syy - alpha * sy - kappa * sfy);
    }
    return cost;
  };

  State st;
  st.C = h0.C;
  st.logw = std::log(w0);
  // The bottom circle's start: the plate thickness along the normal, and a few depths around it
  // (a normal 2 degrees off moves the wall by about t sin 2 deg); the best by the level fit.
  double best = std::numeric_limits<double>::infinity();
  // Near-frontal views make the wall's place depend strongly on the normal's small error, so
  // the start also tries the normal turned by the prior's sigma in four directions.
  const double sigma_start = std::max(normal_sigma_deg, 0.05) * kPi / 180.0;
  const std::array<Eigen::Vector2d, 5> tilts{Eigen::Vector2d(0, 0), Eigen::Vector2d(sigma_start, 0),
                                             Eigen::Vector2d(-sigma_start, 0), Eigen::Vector2d(0, sigma_start),
                                             Eigen::Vector2d(0, -sigma_start)};
  for (const Eigen::Vector2d& tilt0 : tilts)
    for (double t : {thickness_mm, 0.5 * thickness_mm, 1.5 * thickness_mm}) {
      const Cross x = crossings(h0.C, t, tilt0, false);
      if (!x.ok) continue;
      std::vector<Eigen::Vector2d> lev;
      const double cost = solve_levels(x, w0, st.rho, lev, 3);
      if (cost < best) {
        best = cost;
        st.t = t;
        st.tilt = tilt0;
      }
    }
  if (!std::isfinite(best)) return std::nullopt;
  {
    const Cross x = crossings(h0.C, st.t, st.tilt, false);
    best = solve_levels(x, w0, st.rho, st.lev);
  }
  // Noise variance from the start's level fit (grey^2 per sample), for the prior's weight.
  const double noise_var = best / std::max(1.0, static_cast<double>(np * per) - static_cast<double>(2 * np));
  const double sigma_n = std::max(normal_sigma_deg, 0.05) * kPi / 180.0;
  const double prior_weight = noise_var / (sigma_n * sigma_n);
  double lambda = 1e-3;
  double cost = best + prior_weight * st.tilt.squaredNorm();
  MatG S_last = MatG::Identity();
  for (int round = 0; round < 2; ++round) {
    for (int it = 0; it < 15; ++it) {
      const Cross x = crossings(st.C, st.t, st.tilt, true);
      if (!x.ok) return std::nullopt;
      const double w = std::exp(st.logw);
      const double rho = st.rho;
      std::vector<Eigen::Matrix2d> Ainv(np);
      std::vector<Eigen::Matrix<double, 2, kG>> Bm(np);
      std::vector<Eigen::Vector2d> ar(np);
      MatG S = MatG::Zero();
      VecG rhs = VecG::Zero();
      for (std::size_t i = 0; i < np; ++i) {
        if (!use[i]) continue;
        // Per sample the model depends on the globals only through (s1, s2, log w, rho): sums are
        // taken in that space (h) and mapped to the globals once per profile, g = M h.
        Eigen::Matrix2d A = Eigen::Matrix2d::Zero();
        Eigen::Matrix<double, 2, 4> Lh = Eigen::Matrix<double, 2, 4>::Zero();
        Eigen::Matrix4d H = Eigen::Matrix4d::Zero();
        Eigen::Vector4d hr = Eigen::Vector4d::Zero();
        Eigen::Vector2d ai = Eigen::Vector2d::Zero();
        const double kappa = st.lev[i](1);
        for (int j = ps.lo; j <= ps.hi; ++j) {
          const Shape q = shape_at(x, i, j, w, rho);
          const double r = sample(i, j) - (st.lev[i](0) + kappa * q.f);
          const Eigen::Vector2d l(1.0, q.f);
          const Eigen::Vector4d hv(kappa * q.ds1, kappa * q.ds2, kappa * q.dlogw, kappa * q.drho);
          A += l * l.transpose();
          Lh += l * hv.transpose();
          H += hv * hv.transpose();
          hr += hv * r;
          ai += l * r;
        }
        Eigen::Matrix<double, kG, 4> M = Eigen::Matrix<double, kG, 4>::Zero();
        M.block<3, 1>(0, 0) = x.ds1[i].transpose();
        M.block<3, 1>(0, 1) = x.ds2[i].transpose();
        M(3, 1) = x.dt2[i];
        M.block<2, 1>(4, 0) = x.dn1[i].transpose();
        M.block<2, 1>(4, 1) = x.dn2[i].transpose();
        M(6, 2) = 1;
        M(7, 3) = 1;
        const Eigen::Matrix<double, 2, kG> Bi = Lh * M.transpose();
        S += M * H * M.transpose();
        rhs += M * hr;
        A.diagonal().array() += 1e-9 * (A.trace() + 1e-9);
        Ainv[i] = A.inverse();
        Bm[i] = Bi;
        ar[i] = ai;
        S -= Bi.transpose() * Ainv[i] * Bi;
        rhs -= Bi.transpose() * Ainv[i] * ai;
      }
      // The normal's prior, in the data's units: noise variance over the prior's variance.
      S(4, 4) += prior_weight;
      S(5, 5) += prior_weight;
      rhs.segment<2>(4) -= prior_weight * st.tilt;
      S_last = S;
      bool accepted = false, converged = false;
      for (int tries = 0; tries < 8 && !accepted; ++tries) {
        MatG Sd = S;
        Sd.diagonal() *= 1.0 + lambda;
        Sd.diagonal().array() += 1e-12;
        const VecG dth = Sd.ldlt().solve(rhs);
        if (!dth.allFinite()) return std::nullopt;
        State trial = st;
        trial.C += dth.segment<3>(0);
        trial.t = std::clamp(st.t + std::clamp(dth(3), -1.0, 1.0), 0.0, 4 * thickness_mm + 1.0);
        trial.tilt += dth.segment<2>(4);
        trial.logw = std::clamp(st.logw + std::clamp(dth(6), -0.3, 0.3), std::log(0.3), std::log(5.0));
        trial.rho = std::clamp(st.rho + std::clamp(dth(7), -0.2, 0.2), 0.15, 0.85);
        const Cross xt = crossings(trial.C, trial.t, trial.tilt, false);
        if (!xt.ok) {
          lambda *= 4;
          continue;
        }
        // The levels are refitted exactly for the trial geometry (variable projection).
        const double c = solve_levels(xt, std::exp(trial.logw), trial.rho, trial.lev) + prior_weight * trial.tilt.squaredNorm();
        if (c < cost) {
          converged = cost - c < 1e-9 * cost + 1e-12 || dth.segment<3>(0).norm() < 1e-8 * st.C.norm();
          st = std::move(trial);
          cost = c;
          lambda = std::max(lambda / 3, 1e-7);
          accepted = true;
        } else {
          lambda *= 4;
        }
      }
      if (!accepted || converged) break;
    }
    if (round == 1) break;
    // Profiles that the model does not explain (a scratch, a rivet edge across the line): out,
    // then refit.
    const Cross x = crossings(st.C, st.t, st.tilt, false);
    const double w = std::exp(st.logw);
    std::vector<double> prms(np, 0.0), kept;
    for (std::size_t i = 0; i < np; ++i) {
      if (!use[i]) continue;
      double ss = 0;
      for (int j = ps.lo; j <= ps.hi; ++j) {
        const double r = sample(i, j) - (st.lev[i](0) + st.lev[i](1) * shape_at(x, i, j, w, st.rho).f);
        ss += r * r;
      }
      prms[i] = std::sqrt(ss / static_cast<double>(per));
      kept.push_back(prms[i]);
    }
    const double med = median(kept);
    for (std::size_t i = 0; i < np; ++i)
      if (use[i] && prms[i] > 3 * med + 0.5) use[i] = 0;
    exact_void = true;
    lambda = 1e-3;
    cost = solve_levels(x, w, st.rho, st.lev) + prior_weight * st.tilt.squaredNorm();
  }

  ProfileModelFit out;
  out.C = st.C;
  out.centre_u = (K * st.C).hnormalized();
  std::size_t used = 0;
  for (char c : use) used += c ? 1 : 0;
  out.profiles = used;
  const double dof = static_cast<double>(used * per) - static_cast<double>(2 * used + kG);
  if (!(dof > 0) || !(st.C.z() > 0) || !st.C.allFinite()) return std::nullopt;
  const double sigma2 = cost / dof;
  out.rms = std::sqrt(sigma2);
  const MatG cov = sigma2 * S_last.inverse();
  Eigen::Matrix<double, 2, 3> Jc;
  const double h = 1e-5 * st.C.norm();
  for (int k = 0; k < 3; ++k) {
    Eigen::Vector3d Cp = st.C;
    Cp(k) += h;
    Jc.col(k) = ((K * Cp).hnormalized() - out.centre_u) / h;
  }
  out.var = 0.5 * (Jc * cov.topLeftCorner<3, 3>() * Jc.transpose()).trace();
  if (!std::isfinite(out.var)) return std::nullopt;
  return out;
}

Fine refine(const Setup& s, const Candidate& c) {
  const DetectionOptions& opt = *s.opt;
  Fine out;
  const std::size_t ne = s.ring ? s.radii.size() : 1;
  std::vector<std::optional<EdgeFit>> fits(ne);
  const double px_per_mm = 0.5 * (c.a + c.b) / s.radii[0];
  double blur_width = 1.5;
  for (std::size_t e = 0; e < ne; ++e) {
    // Outward from dark to light is a positive gradient; the outer edge of a dark target is
    // dark->light outwards, and the sign alternates inwards.
    const int sign = c.polarity * ((e % 2 == 0) ? 1 : -1);
    double gap = std::numeric_limits<double>::infinity();
    if (e > 0) gap = std::min(gap, (s.radii[e - 1] - s.radii[e]) * px_per_mm);
    if (e + 1 < s.radii.size() && s.ring) gap = std::min(gap, (s.radii[e] - s.radii[e + 1]) * px_per_mm);
    if (!s.ring && s.radii.size() == 1) gap = s.radii[0] * px_per_mm;
    const double radius_px = s.radii[e] * px_per_mm;
    const double w1 = std::max(4.0, std::min({0.4 * gap, 0.3 * radius_px, 14.0}));
    std::vector<double> widths, strengths;
    std::size_t rays = 0;
    const auto p1 = radial_pass(s, c, e, sign, w1, widths, strengths, rays);
    if (p1.size() < rays / 2) continue;
    auto f1 = robust_fit(p1, rays / 3);
    if (!f1) continue;
    if (e == 0) blur_width = std::max(1.0, median(widths));
    const double w2 = std::max(3.0, std::min({3.0 + 2.5 * blur_width, 0.45 * gap, 0.3 * radius_px}));
    widths.clear();
    strengths.clear();
    const auto p2 = normal_pass(s, f1->ellipse, sign, w2, widths, strengths, rays);
    if (p2.size() < rays / 2) continue;
    auto f2 = robust_fit(p2, rays / 3);
    if (!f2) continue;
    EdgeFit ef;
    ef.fit = std::move(*f2);
    ef.width = median(widths);
    ef.strength = median(strengths);
    ef.rays = rays;
    fits[e] = std::move(ef);
  }
  if (!fits[0]) {
    // Distinguish a blurred target from nothing at all.
    out.status = DetectionStatus::no_target;
    out.reason = "outer edge not found along the profiles";
    return out;
  }
  const EdgeFit& outer = *fits[0];
  // Gradient-peak width = blur combined with the pixel box (1/12) and the central difference's
  // two-pixel base (1/3).
  const double blur_sigma = std::sqrt(std::max(0.0, outer.width * outer.width - 0.42));
  if (blur_sigma > opt.max_blur_sigma_px) {
    out.status = DetectionStatus::out_of_focus;
    out.reason = "edge blur sigma " + fmt(blur_sigma, 2) + " px exceeds " + fmt(opt.max_blur_sigma_px, 2) + " px";
    return out;
  }
  // The fitted outer ellipse must lie in the frame (a cut ellipse is fitted from a partial arc).
  for (int i = 0; i < 72; ++i) {
    const double ph = 2 * kPi * i / 72;
    const Ellipse& E = outer.fit.ellipse;
    const double lx = E.semi_major * std::cos(ph), ly = E.semi_minor * std::sin(ph);
    const Eigen::Vector2d p = E.centre + Eigen::Vector2d(std::cos(E.angle_rad) * lx - std::sin(E.angle_rad) * ly,
                                                         std::sin(E.angle_rad) * lx + std::cos(E.angle_rad) * ly);
    const Eigen::Vector2d q = s.lens.distort(p);
    if (!(q.x() >= 2 && q.y() >= 2 && q.x() <= s.sampler.w - 3 && q.y() <= s.sampler.h - 3)) {
      out.status = DetectionStatus::cut_by_border;
      out.reason = "the target's outer edge leaves the frame";
      return out;
    }
  }
  // Apparent size check at full resolution.
  const double size_ratio = outer.fit.ellipse.semi_major / s.expected_radius_px;
  if (std::abs(size_ratio - 1) > opt.size_tolerance) {
    out.status = DetectionStatus::wrong_size;
    out.reason = "outer edge radius " + fmt(outer.fit.ellipse.semi_major, 1) + " px, expected " + fmt(s.expected_radius_px, 1);
    return out;
  }
  // Inner edges must be concentric and at the model's ratios, else they are not used.
  std::vector<std::size_t> used{0};
  for (std::size_t e = 1; e < ne; ++e) {
    if (!fits[e]) continue;
    const Ellipse& E = fits[e]->fit.ellipse;
    const double ratio = E.semi_major / outer.fit.ellipse.semi_major;
    const double want = s.radii[e] / s.radii[0];
    if ((E.centre - outer.fit.ellipse.centre).norm() < 0.05 * outer.fit.ellipse.semi_major + 1.0 &&
        std::abs(ratio / want - 1) < 0.12)
      used.push_back(e);
  }

  Detection& d = out.det;
  // Formal centre variance per axis of an ellipse fit: about 2 rms^2 / N.
  auto centre_var = [](const EdgeFit& ef) {
    const double r = std::max(ef.fit.rms, 0.02);
    return 2 * r * r / static_cast<double>(ef.fit.inliers.size());
  };
  Eigen::Vector2d centre_u = outer.fit.ellipse.centre;
  double var = centre_var(outer);
  double sigma_scale = s.ring ? kSigmaScaleRing : kSigmaScaleHole;
  std::optional<HoleFit> hole;
  if (s.ring && used.size() >= 2) {
    // Ellipse centres of concentric circles: e_k = c + r_k^2 v to first order (the exact form is
    // a ratio whose second-order term is r^2 sin^2(tilt) / Z^2 ~ 1e-4 of the offset). Weighted
    // least squares for (c, v); the intercept c is the image of the common centre.
    Eigen::Matrix2d N = Eigen::Matrix2d::Zero();
    Eigen::Matrix<double, 2, 2> rhs = Eigen::Matrix2d::Zero();  // columns: x, y
    for (std::size_t e : used) {
      const double w = 1.0 / centre_var(*fits[e]);
      const double r2 = s.radii[e] * s.radii[e];
      const Eigen::Vector2d row(1.0, r2);
      N += w * row * row.transpose();
      rhs.col(0) += w * row * fits[e]->fit.ellipse.centre.x();
      rhs.col(1) += w * row * fits[e]->fit.ellipse.centre.y();
    }
    const Eigen::Matrix2d Ninv = N.inverse();
    const Eigen::Matrix2d sol = Ninv * rhs;
    centre_u = {sol(0, 0), sol(0, 1)};
    var = Ninv(0, 0);
    d.perspective_corrected = true;
  } else if (!s.ring && opt.plane_normal_camera && opt.plane_normal_camera->allFinite() &&
             opt.plane_normal_camera->norm() > 0.5 &&
             (hole = fit_hole_with_normal(outer.fit.inliers, s.lens, *opt.plane_normal_camera, s.radii[0],
                                          outer.fit.ellipse.centre, outer.fit.ellipse.semi_major)) &&
             (hole->centre_u - centre_u).norm() < 0.2 * outer.fit.ellipse.semi_major) {
    centre_u = hole->centre_u;
    var = hole->var;
    d.perspective_corrected = true;
    const auto prof = fit_hole_profiles(s, *hole, *opt.plane_normal_camera, s.radii[0], opt.target.plate_thickness_mm,
                                  outer.width, 2.0);

    if (prof && (prof->centre_u - centre_u).norm() < 2.0) {
      centre_u = prof->centre_u;
      var = prof->var;
      sigma_scale = kSigmaScaleHoleProfile;
    }
  } else if (opt.plane_normal_camera && opt.plane_normal_camera->allFinite() && opt.plane_normal_camera->norm() > 0.5) {
    // The circle's centre is the pole of the plane's line at infinity; its image is the pole of
    // the vanishing line l = K^-T n with respect to the image conic: c ~ C^-1 l.
    const Eigen::Vector3d l = s.lens.K.transpose().inverse() * opt.plane_normal_camera->normalized();
    const Eigen::Vector3d ch = outer.fit.conic.matrix().fullPivLu().solve(l);
    if (std::abs(ch.z()) > 1e-12 && ch.allFinite()) {
      const Eigen::Vector2d cc = ch.hnormalized();
      if ((cc - centre_u).norm() < 0.2 * outer.fit.ellipse.semi_major) {
        centre_u = cc;
        d.perspective_corrected = true;
      }
    }
    if (!d.perspective_corrected) d.note = "plane normal inconsistent with the ellipse: centre not corrected";
  } else {
    d.note = s.ring ? "single ring edge: centre not corrected" : "no plane normal: centre not corrected";
  }
  d.centre_px = s.lens.distort(centre_u);
  for (std::size_t e : used) d.edges.push_back(fits[e]->fit.ellipse);
  if (hole && d.perspective_corrected) {
    // The points the circle was fitted to (the wall side's merged edges are not among them).
    for (const auto& p : hole->inliers) d.edge_points_px.push_back(s.lens.distort(p));
  } else {
    for (std::size_t e : used)
      for (const auto& p : fits[e]->fit.inliers) d.edge_points_px.push_back(s.lens.distort(p));
  }
  d.sigma_px = std::hypot(sigma_scale * std::sqrt(var), kSigmaFloorPx);
  // Quality: fraction of the profiles that gave an inlier edge, residual relative to 0.3 px,
  // and the edge strength relative to the minimum contrast's.
  const double found = static_cast<double>(outer.fit.inliers.size()) / static_cast<double>(std::max<std::size_t>(outer.rays, 1));
  const double contrast_term = std::min(1.0, outer.strength * outer.width * 2.5 / (3 * opt.min_contrast_grey));
  d.quality = std::clamp(found * std::exp(-outer.fit.rms / 0.3) * contrast_term, 0.0, 1.0);
  if (!std::isfinite(d.centre_px.x()) || !std::isfinite(d.centre_px.y())) {
    out.status = DetectionStatus::no_target;
    out.reason = "centre not finite";
  }
  return out;
}

std::string image_problem(const ImageView& im) {
  if (im.data == nullptr) return "null image data";
  if (im.width <= 0 || im.height <= 0)
    return "image size " + std::to_string(im.width) + " x " + std::to_string(im.height) + " is not positive";
  if (im.width < 32 || im.height < 32)
    return "image " + std::to_string(im.width) + " x " + std::to_string(im.height) + " is smaller than 32 x 32";
  if (im.width > 20000 || im.height > 20000)
    return "image " + std::to_string(im.width) + " x " + std::to_string(im.height) + " exceeds 20000 px";
  if (im.bytes_per_pixel != 1 && im.bytes_per_pixel != 2)
    return "bytes_per_pixel " + std::to_string(im.bytes_per_pixel) + " (expected 1 or 2)";
  const std::size_t row = static_cast<std::size_t>(im.width) * static_cast<std::size_t>(im.bytes_per_pixel);
  if (im.stride < row) return "stride " + std::to_string(im.stride) + " smaller than a row of " + std::to_string(row) + " bytes";
  if (im.stride > (std::size_t{1} << 31)) return "stride " + std::to_string(im.stride) + " implausibly large";
  return {};
}

std::string options_problem(const DetectionOptions& o) {
  const auto& r = o.target.edge_radii_mm;
  if (r.empty()) return "target model without edge radii";
  if (r.size() > 16) return "target model with more than 16 edges";
  for (std::size_t i = 0; i < r.size(); ++i) {
    if (!(r[i] > 0) || !std::isfinite(r[i])) return "edge radius " + fmt(r[i]) + " mm is not positive";
    if (i > 0 && !(r[i] < r[i - 1])) return "edge radii must be strictly decreasing (outermost first)";
  }
  if (!(o.working_distance_mm > 0) || !std::isfinite(o.working_distance_mm)) return "working distance must be positive";
  if (!(o.size_tolerance > 0 && o.size_tolerance < 1)) return "size_tolerance must be in (0, 1)";
  if (!(o.min_contrast_grey > 0) || !std::isfinite(o.min_contrast_grey)) return "min_contrast_grey must be positive";
  if (!(o.max_blur_sigma_px > 0)) return "max_blur_sigma_px must be positive";
  if (o.expected_px && (!o.expected_px->allFinite() || !(o.roi_radius_px > 0) || !std::isfinite(o.roi_radius_px)))
    return "expected_px / roi_radius_px not finite and positive";
  return {};
}

DetectionReport refuse(DetectionStatus st, std::string why) {
  DetectionReport r;
  r.status = st;
  r.reason = std::move(why);
  return r;
}

DetectionReport detect_impl(const ImageView& image, const DetectionOptions& opt) {
  if (std::string p = image_problem(image); !p.empty()) return refuse(DetectionStatus::bad_image, p);
  if (std::string p = camera_model_problem(opt.camera); !p.empty()) return refuse(DetectionStatus::bad_image, "camera: " + p);
  if (opt.camera.width != image.width || opt.camera.height != image.height)
    return refuse(DetectionStatus::bad_image, "image is " + std::to_string(image.width) + " x " + std::to_string(image.height) +
                                                  " but the camera model is " + std::to_string(opt.camera.width) + " x " +
                                                  std::to_string(opt.camera.height));
  if (std::string p = options_problem(opt); !p.empty()) return refuse(DetectionStatus::bad_image, "options: " + p);

  Setup s;
  s.opt = &opt;
  s.ring = opt.target.kind == TargetModel::Kind::ring;
  s.radii = opt.target.edge_radii_mm;
  if (!s.ring) s.radii.resize(1);
  s.expected_radius_px = opt.camera.fx * s.radii[0] / opt.working_distance_mm;
  if (s.expected_radius_px < 6) return refuse(DetectionStatus::wrong_size, "expected radius " + fmt(s.expected_radius_px, 1) + " px is too small to measure");
  if (s.expected_radius_px > 0.45 * std::min(image.width, image.height))
    return refuse(DetectionStatus::wrong_size, "expected radius " + fmt(s.expected_radius_px, 0) + " px does not fit the frame");
  s.sampler = {image.data, image.width, image.height, image.bytes_per_pixel, image.stride, 1.0};
  s.lens.camera = &opt.camera;
  s.lens.K = camera_matrix(opt.camera);
  s.lens.Kinv = s.lens.K.inverse();

  const int type = image.bytes_per_pixel == 1 ? CV_8UC1 : CV_16UC1;
  // Wrap without copying; OpenCV's Mat wants a non-const pointer but nothing here writes to it.
  const cv::Mat full(image.height, image.width, type, const_cast<std::uint8_t*>(image.data), image.stride);
  if (image.bytes_per_pixel == 2) {
    // 16-bit frames: full-scale 16 bit, or 12 bit delivered unscaled (maximum below 4096).
    double mx = 0;
    cv::minMaxLoc(full, nullptr, &mx);
    s.sampler.scale = mx < 4096 ? 255.0 / 4095.0 : 255.0 / 65535.0;
  }

  CoarseResult coarse = find_candidates(full, s);
  if (coarse.global_status != DetectionStatus::ok) return refuse(coarse.global_status, coarse.global_problem);

  // Good candidates, concentric duplicates merged (keep the better size match).
  std::vector<Candidate> good;
  for (const Candidate& c : coarse.candidates)
    if (c.verdict == Verdict::good) good.push_back(c);
  std::sort(good.begin(), good.end(), [](const Candidate& x, const Candidate& y) { return std::abs(x.size_ratio - 1) < std::abs(y.size_ratio - 1); });
  std::vector<Candidate> merged;
  for (const Candidate& c : good) {
    bool dup = false;
    for (const Candidate& m : merged)
      if ((m.centre - c.centre).norm() < 0.5 * s.expected_radius_px) dup = true;
    if (!dup) merged.push_back(c);
  }

  DetectionReport report;
  std::vector<Fine> failures;
  for (const Candidate& c : merged) {
    Fine f = refine(s, c);
    if (f.status == DetectionStatus::ok)
      report.targets.push_back(std::move(f.det));
    else
      failures.push_back(std::move(f));
  }
  if (!report.targets.empty()) {
    if (report.targets.size() > 1 && !opt.all_targets) {
      std::string where;
      for (std::size_t i = 0; i < report.targets.size() && i < 4; ++i)
        where += (i ? ", (" : "(") + fmt(report.targets[i].centre_px.x(), 0) + ", " + fmt(report.targets[i].centre_px.y(), 0) + ")";
      DetectionReport r = refuse(DetectionStatus::several_targets, std::to_string(report.targets.size()) + " targets at " + where);
      r.targets = std::move(report.targets);
      return r;
    }
    // Sort by rows (v within a target radius), then u.
    auto& t = report.targets;
    std::sort(t.begin(), t.end(), [](const Detection& x, const Detection& y) { return x.centre_px.y() < y.centre_px.y(); });
    std::vector<int> row(t.size(), 0);
    for (std::size_t i = 1; i < t.size(); ++i)
      row[i] = row[i - 1] + (t[i].centre_px.y() - t[i - 1].centre_px.y() > s.expected_radius_px ? 1 : 0);
    std::vector<std::size_t> idx(t.size());
    for (std::size_t i = 0; i < idx.size(); ++i) idx[i] = i;
    std::stable_sort(idx.begin(), idx.end(), [&](std::size_t x, std::size_t y) {
      return row[x] != row[y] ? row[x] < row[y] : t[x].centre_px.x() < t[y].centre_px.x();
    });
    std::vector<Detection> sorted;
    sorted.reserve(idx.size());
    for (std::size_t i : idx) sorted.push_back(std::move(t[i]));
    t = std::move(sorted);
    report.status = DetectionStatus::ok;
    return report;
  }
  if (!failures.empty()) return refuse(failures.front().status, failures.front().reason);
  // No good candidate: the most specific reason.
  for (Verdict v : {Verdict::cut, Verdict::low_contrast, Verdict::wrong_size, Verdict::no_structure})
    for (const Candidate& c : coarse.candidates)
      if (c.verdict == v) {
        const DetectionStatus st = v == Verdict::cut            ? DetectionStatus::cut_by_border
                                   : v == Verdict::low_contrast ? DetectionStatus::low_contrast
                                   : v == Verdict::wrong_size   ? DetectionStatus::wrong_size
                                                                : DetectionStatus::no_target;
        return refuse(st, c.why);
      }
  return refuse(DetectionStatus::no_target, opt.expected_px ? "no target within the region of interest" : "no blob of the target's size and shape");
}

}  // namespace

DetectionReport detect_target(const ImageView& image, const DetectionOptions& options) noexcept {
  try {
    return detect_impl(image, options);
  } catch (const cv::Exception& e) {
    DetectionReport r;
    r.status = DetectionStatus::bad_image;
    try {
      r.reason = std::string("OpenCV: ") + e.what();
    } catch (...) {
    }
    return r;
  } catch (const std::bad_alloc&) {
    DetectionReport r;
    r.status = DetectionStatus::bad_image;
    r.reason = "out of memory";  // fits the small-string buffer: no allocation
    return r;
  } catch (const std::exception& e) {
    DetectionReport r;
    r.status = DetectionStatus::bad_image;
    try {
      r.reason = std::string("internal error: ") + e.what();
    } catch (...) {
    }
    return r;
  } catch (...) {
    return DetectionReport{};
  }
}

}  // namespace cellalign
