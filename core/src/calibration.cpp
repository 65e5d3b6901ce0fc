// Boards, camera intrinsics, the plate and poses files, the output blocks.
#include "cellalign/calibration.hpp"
#include "calibration_guard.hpp"

#include "cellalign/target_json.hpp"

#include <ceres/ceres.h>
#include <ceres/rotation.h>
#include <opencv2/calib3d.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <set>
#include <sstream>

namespace cellalign {

const char* to_string(BoardKind kind) noexcept {
  switch (kind) {
    case BoardKind::chessboard: return "chessboard";
    case BoardKind::circles: return "circles";
    case BoardKind::acircles: return "acircles";
  }
  return "?";
}

const char* to_string(CalibrationStatus status) noexcept {
  switch (status) {
    case CalibrationStatus::ok: return "ok";
    case CalibrationStatus::bad_input: return "bad_input";
    case CalibrationStatus::failed: return "failed";
  }
  return "?";
}

std::string board_model_problem(const BoardModel& b) {
  const auto num = [](double v) {
    std::ostringstream s;
    s << v;
    return s.str();
  };
  if (b.cols < 2 || b.cols > 100) return "cols: expected 2..100, got " + std::to_string(b.cols);
  if (b.rows < 2 || b.rows > 100) return "rows: expected 2..100, got " + std::to_string(b.rows);
  if (!(std::isfinite(b.pitch_mm) && b.pitch_mm > 0)) return "pitch: expected a positive number of mm, got " + num(b.pitch_mm);
  if (b.kind == BoardKind::chessboard && b.cols == b.rows)
    return "chessboard " + std::to_string(b.cols) + "x" + std::to_string(b.rows) +
           ": a square board has no defined orientation; use cols != rows";
  return {};
}

std::vector<Eigen::Vector3d> board_points(const BoardModel& b) {
  std::vector<Eigen::Vector3d> p;
  p.reserve(static_cast<std::size_t>(std::max(0, b.cols * b.rows)));
  for (int r = 0; r < b.rows; ++r)
    for (int c = 0; c < b.cols; ++c) {
      const double x = b.kind == BoardKind::acircles ? (2 * c + r % 2) * b.pitch_mm : c * b.pitch_mm;
      p.emplace_back(x, r * b.pitch_mm, 0.0);
    }
  return p;
}

namespace {

cv::Mat grey8_from_view(const ImageView& image) {
  cv::Mat raw(image.height, image.width, image.bytes_per_pixel == 2 ? CV_16UC1 : CV_8UC1,
                    const_cast<std::uint8_t*>(image.data), image.stride);
  if (image.bytes_per_pixel == 1) return raw;
  double mx = 0;
  cv::minMaxLoc(raw, nullptr, &mx);
  cv::Mat out;
  raw.convertTo(out, CV_8U, mx > 0 ? 255.0 / mx : 1.0);
  return out;
}

}  // namespace

namespace {

std::string board_name(const BoardModel& b) {
  return std::string(to_string(b.kind)) + " " + std::to_string(b.cols) + "x" + std::to_string(b.rows);
}

// A copy halved (2 x 2 box average) until its long side is at most kBoardCoarseSidePx. Coarse
// pixel c covers full pixels 2c and 2c + 1, so its centre maps to 2c + 0.5 per level.
struct CoarseImage {
  cv::Mat image;
  int levels = 0;
  cv::Point2f to_full(const cv::Point2f& p) const {
    const float scale = static_cast<float>(1 << levels);
    const float shift = (scale - 1.0F) / 2.0F;
    return {p.x * scale + shift, p.y * scale + shift};
  }
};

CoarseImage coarse_copy(const cv::Mat& grey) {
  CoarseImage c{grey, 0};
  while (std::max(c.image.cols, c.image.rows) > kBoardCoarseSidePx && c.levels < 6) {
    cv::Mat half;
    cv::resize(c.image, half, cv::Size(c.image.cols / 2, c.image.rows / 2), 0, 0, cv::INTER_AREA);
    c.image = half;
    ++c.levels;
  }
  return c;
}

void find_chessboard(const cv::Mat& grey, const BoardModel& board, BoardDetection& d) {
  const cv::Size size(board.cols, board.rows);
  const CoarseImage coarse = coarse_copy(grey);
  // The fast check first: a frame with no board costs milliseconds, not the finder's full search.
  if (!cv::checkChessboard(coarse.image, size)) {
    d.outcome = BoardOutcome::no_board;
    d.reason = "no " + board_name(board) + " in view";
    return;
  }
  std::vector<cv::Point2f> pts;
  if (!cv::findChessboardCorners(coarse.image, size, pts,
                                 cv::CALIB_CB_ADAPTIVE_THRESH | cv::CALIB_CB_NORMALIZE_IMAGE | cv::CALIB_CB_FAST_CHECK) ||
      pts.size() != static_cast<std::size_t>(board.cols) * static_cast<std::size_t>(board.rows)) {
    d.outcome = BoardOutcome::partial_board;
    d.reason = "a chessboard is in view but not all " + std::to_string(board.cols) + "x" + std::to_string(board.rows) +
               " corners: partly out of the frame, covered, or too oblique";
    return;
  }
  for (cv::Point2f& p : pts) p = coarse.to_full(p);
  // Refinement window from the corner spacing: large enough to see the saddle, small enough not
  // to reach the neighbouring corners. The cap (15 px half width) is raised to 2^levels + 2 for
  // a coarse level so deep that one coarse pixel would not fit in it.
  double spacing = 1e9;
  const auto at = [&](int r, int c) {
    return static_cast<std::size_t>(r) * static_cast<std::size_t>(board.cols) + static_cast<std::size_t>(c);
  };
  for (int r = 0; r < board.rows; ++r)
    for (int c = 0; c + 1 < board.cols; ++c) {
      const cv::Point2f dd = pts[at(r, c + 1)] - pts[at(r, c)];
      spacing = std::min(spacing, std::hypot(static_cast<double>(dd.x), static_cast<double>(dd.y)));
    }
  const int half = std::clamp(static_cast<int>(spacing * 0.35), 2, std::max(15, (1 << coarse.levels) + 2));
  cv::cornerSubPix(grey, pts, cv::Size(half, half), cv::Size(-1, -1),
                   cv::TermCriteria(cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 50, 1e-4));
  d.points_px.reserve(pts.size());
  for (const cv::Point2f& p : pts) d.points_px.emplace_back(static_cast<double>(p.x), static_cast<double>(p.y));
  d.found = true;
  d.outcome = BoardOutcome::found;
}

// The image of the board plane's line at infinity, l = H^-T (0, 0, 1), from a homography of the
// given board points (x, y) to their pixels. Empty when the points do not fix it.
std::optional<Eigen::Vector3d> vanishing_line(const std::vector<cv::Point2f>& board_xy, const std::vector<cv::Point2f>& px) {
  if (board_xy.size() < 4) return std::nullopt;
  const cv::Mat h = cv::findHomography(board_xy, px, 0);
  if (h.empty()) return std::nullopt;
  Eigen::Matrix3d he;
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) he(a, b) = h.at<double>(a, b);
  const Eigen::Vector3d l = he.inverse().transpose() * Eigen::Vector3d::UnitZ();
  if (!l.allFinite() || l.norm() == 0.0) return std::nullopt;
  return l.normalized();
}

double bilinear(const cv::Mat& g, double u, double v) {
  const int u0 = static_cast<int>(std::floor(u)), v0 = static_cast<int>(std::floor(v));
  if (u0 < 0 || v0 < 0 || u0 + 1 >= g.cols || v0 + 1 >= g.rows) return std::nan("");
  const double fu = u - u0, fv = v - v0;
  const auto at = [&](int x, int y) { return static_cast<double>(g.at<std::uint8_t>(y, x)); };
  return (1 - fv) * ((1 - fu) * at(u0, v0) + fu * at(u0 + 1, v0)) + fv * ((1 - fu) * at(u0, v0 + 1) + fu * at(u0 + 1, v0 + 1));
}

// Edge points of one disc of about `radius_px` around `centre`: on each ray, the edge nearest the
// steepest grey change between 0.6 and 1.4 radii, placed by area, not by the gradient's peak.
// Over a window w = +-2.5 px about the peak, a step from grey a to grey b at t_e has
// integral (f - a) dt = (b - a)(t_end - t_e), so t_e = t_end - integral / (b - a). The peak of a
// gradient taken from interpolated samples locks to the pixel grid (measured: 0.035 px RMS of
// the centres on 10 px discs); the area does not, to first order.
std::vector<Eigen::Vector2d> disc_edge_points(const cv::Mat& g, const Eigen::Vector2d& centre, double radius_px) {
  constexpr double kStep = 0.25;
  constexpr int kWindow = 10;  // samples, 2.5 px
  const int rays = std::clamp(static_cast<int>(2.0 * kPi * radius_px), 64, 720);
  std::vector<Eigen::Vector2d> edge;
  std::vector<double> profile;
  for (int k = 0; k < rays; ++k) {
    const double angle = 2.0 * kPi * k / rays;
    const Eigen::Vector2d dir(std::cos(angle), std::sin(angle));
    profile.clear();
    const double t0 = 0.6 * radius_px, t1 = 1.4 * radius_px;
    const int samples = static_cast<int>(std::floor((t1 - t0) / kStep)) + 1;
    for (int i = 0; i < samples; ++i) {
      const Eigen::Vector2d q = centre + (t0 + i * kStep) * dir;
      profile.push_back(bilinear(g, q.x(), q.y()));
    }
    const std::size_t n = profile.size();
    if (n < 2 * kWindow + 3) continue;
    std::size_t peak = 0;
    double steepest = 0;
    for (std::size_t i = kWindow + 1; i + kWindow + 1 < n; ++i) {
      const double d = std::abs(profile[i + 2] - profile[i - 2]);
      if (std::isfinite(d) && d > steepest) {
        steepest = d;
        peak = i;
      }
    }
    if (peak == 0) continue;
    const std::size_t lo = peak - kWindow, hi = peak + kWindow;
    // The plateau greys: three samples at each end of the window.
    const double a = (profile[lo - 1] + profile[lo] + profile[lo + 1]) / 3.0;
    const double b = (profile[hi - 1] + profile[hi] + profile[hi + 1]) / 3.0;
    if (!std::isfinite(a + b) || std::abs(b - a) < 10.0) continue;
    double area = 0;
    for (std::size_t i = lo; i < hi; ++i) area += kStep * ((profile[i] + profile[i + 1]) / 2.0 - a);
    if (!std::isfinite(area)) continue;
    const double t_end = t0 + static_cast<double>(hi) * kStep;
    const double t_edge = t_end - area / (b - a);
    if (t_edge < t0 + static_cast<double>(lo) * kStep || t_edge > t_end) continue;
    edge.push_back(centre + t_edge * dir);
  }
  return edge;
}

// Conic through the points by algebraic least squares (coordinates centred and scaled for
// conditioning), as the symmetric matrix C with x^T C x = 0 in pixels. One robust pass drops the
// points whose algebraic residual, scaled to pixels by the gradient, exceeds 3 x the median.
std::optional<Eigen::Matrix3d> fit_conic(std::vector<Eigen::Vector2d> pts) {
  for (int pass = 0; pass < 2; ++pass) {
    if (pts.size() < 12) return std::nullopt;
    Eigen::Vector2d mean = Eigen::Vector2d::Zero();
    for (const auto& p : pts) mean += p;
    mean /= static_cast<double>(pts.size());
    double spread = 0;
    for (const auto& p : pts) spread += (p - mean).norm();
    spread /= static_cast<double>(pts.size());
    if (!(spread > 0)) return std::nullopt;
    Eigen::MatrixXd a(static_cast<Eigen::Index>(pts.size()), 6);
    for (std::size_t i = 0; i < pts.size(); ++i) {
      const Eigen::Vector2d q = (pts[i] - mean) / spread;
      a.row(static_cast<Eigen::Index>(i)) << q.x() * q.x(), q.x() * q.y(), q.y() * q.y(), q.x(), q.y(), 1.0;
    }
    const Eigen::JacobiSVD<Eigen::MatrixXd> svd(a, Eigen::ComputeFullV);
    const Eigen::VectorXd c = svd.matrixV().col(5);
    Eigen::Matrix3d cn;
    cn << c(0), c(1) / 2, c(3) / 2, c(1) / 2, c(2), c(4) / 2, c(3) / 2, c(4) / 2, c(5);
    // Back to pixels: q = T x with T = [1/s 0 -mx/s; 0 1/s -my/s; 0 0 1], so C = T^T Cn T.
    Eigen::Matrix3d t = Eigen::Matrix3d::Identity();
    t(0, 0) = t(1, 1) = 1.0 / spread;
    t(0, 2) = -mean.x() / spread;
    t(1, 2) = -mean.y() / spread;
    const Eigen::Matrix3d conic = t.transpose() * cn * t;
    if (pass == 1) return conic;
    std::vector<double> r(pts.size());
    for (std::size_t i = 0; i < pts.size(); ++i) {
      const Eigen::Vector3d x = pts[i].homogeneous();
      const Eigen::Vector3d grad = conic * x;
      r[i] = std::abs(x.dot(grad)) / std::max(2.0 * grad.head<2>().norm(), 1e-300);
    }
    std::vector<double> sorted = r;
    std::nth_element(sorted.begin(), sorted.begin() + static_cast<std::ptrdiff_t>(sorted.size() / 2), sorted.end());
    const double limit = 3.0 * std::max(sorted[sorted.size() / 2], 0.01);
    std::vector<Eigen::Vector2d> kept;
    for (std::size_t i = 0; i < pts.size(); ++i)
      if (r[i] <= limit) kept.push_back(pts[i]);
    pts = std::move(kept);
  }
  return std::nullopt;
}

// Each circle of a found grid measured again: edge points on rays at full resolution, a conic
// fitted to them, and the perspective correction. The image of a circle's centre is not the
// centre of its image's ellipse but the pole of the plane's vanishing line l with respect to
// the conic C: c ~ C^-1 l. l comes from a homography of the circle's grid neighbours (within two
// spacings) to their pixels: the lens' distortion is not known yet (this feeds the intrinsics),
// and over a neighbourhood it is close to projective, where over the whole board it is not. A
// circle whose fit fails, or lands far from its blob, keeps the blob centre.
void refine_circle_centres(const cv::Mat& grey, const BoardModel& board, std::vector<cv::Point2f>& pts, BoardDetection& d) {
  const std::vector<Eigen::Vector3d> model = board_points(board);
  // Radius of each disc: the grid's pixel spacing is known, the disc's share of it is not, so the
  // radius is measured from the blob's own area (dark pixels below the local mid-grey).
  double spacing_px = 1e9, spacing_mm = 1e9;
  for (std::size_t a = 0; a < pts.size(); ++a)
    for (std::size_t b = a + 1; b < pts.size(); ++b) {
      spacing_px = std::min(spacing_px, static_cast<double>(cv::norm(pts[a] - pts[b])));
      spacing_mm = std::min(spacing_mm, (model[a] - model[b]).norm());
    }
  for (std::size_t i = 0; i < pts.size(); ++i) {
    const Eigen::Vector2d blob(static_cast<double>(pts[i].x), static_cast<double>(pts[i].y));
    const int half = static_cast<int>(0.5 * spacing_px);
    const cv::Rect box = cv::Rect(static_cast<int>(blob.x()) - half, static_cast<int>(blob.y()) - half, 2 * half + 1, 2 * half + 1) &
                         cv::Rect(0, 0, grey.cols, grey.rows);
    if (box.width < 8 || box.height < 8) continue;
    double lo = 0, hi = 0;
    cv::minMaxLoc(grey(box), &lo, &hi);
    cv::Mat dark;
    cv::compare(grey(box), (lo + hi) / 2, dark, cv::CMP_LT);
    const double radius_px = std::sqrt(cv::countNonZero(dark) / kPi);
    if (!(radius_px > 3) || radius_px > 0.5 * spacing_px) continue;
    std::vector<cv::Point2f> near_xy, near_px;
    for (std::size_t j = 0; j < pts.size(); ++j)
      if ((model[j] - model[i]).norm() <= 2.01 * spacing_mm) {
        near_xy.emplace_back(static_cast<float>(model[j].x()), static_cast<float>(model[j].y()));
        near_px.push_back(pts[j]);
      }
    const std::optional<Eigen::Vector3d> line = vanishing_line(near_xy, near_px);
    const std::optional<Eigen::Matrix3d> conic = fit_conic(disc_edge_points(grey, blob, radius_px));
    if (!line || !conic) continue;
    const Eigen::Vector3d ch = conic->fullPivLu().solve(*line);
    if (!ch.allFinite() || std::abs(ch.z()) < 1e-12) continue;
    const Eigen::Vector2d c = ch.hnormalized();
    if ((c - blob).norm() > 0.2 * radius_px + 1.0) continue;  // not this circle
    pts[i] = cv::Point2f(static_cast<float>(c.x()), static_cast<float>(c.y()));
    ++d.refined_points;
  }
}

void find_circle_grid(const cv::Mat& grey, const BoardModel& board, BoardDetection& d) {
  const cv::Size size(board.cols, board.rows);
  // OpenCV's default blob detector accepts 25 to 5000 px^2: circles of a board filling the
  // view (radius > 40 px) would not be found. Any area up to the image's share per circle.
  cv::SimpleBlobDetector::Params blobs;
  blobs.minArea = 25;
  blobs.maxArea = static_cast<float>(static_cast<double>(grey.total()) / (static_cast<double>(board.cols) * static_cast<double>(board.rows)));
  blobs.maxArea = std::max(blobs.maxArea, 5000.0F);
  const cv::Ptr<cv::SimpleBlobDetector> detector = cv::SimpleBlobDetector::create(blobs);
  const int grid = board.kind == BoardKind::circles ? cv::CALIB_CB_SYMMETRIC_GRID : cv::CALIB_CB_ASYMMETRIC_GRID;
  std::vector<cv::Point2f> pts;
  bool found = cv::findCirclesGrid(grey, size, pts, grid, detector);
  // The graph-based grid search misses small grids (4 x 3) that the clustering one finds.
  if (!found) found = cv::findCirclesGrid(grey, size, pts, grid | cv::CALIB_CB_CLUSTERING, detector);
  if (!found || pts.size() != static_cast<std::size_t>(board.cols) * static_cast<std::size_t>(board.rows)) {
    d.outcome = BoardOutcome::no_board;
    d.reason = "no " + board_name(board) + " found";
    return;
  }
  refine_circle_centres(grey, board, pts, d);
  d.points_px.reserve(pts.size());
  for (const cv::Point2f& p : pts) d.points_px.emplace_back(static_cast<double>(p.x), static_cast<double>(p.y));
  d.found = true;
  d.outcome = BoardOutcome::found;
}

}  // namespace

const char* to_string(BoardOutcome outcome) noexcept {
  switch (outcome) {
    case BoardOutcome::found: return "found";
    case BoardOutcome::no_board: return "no_board";
    case BoardOutcome::partial_board: return "partial_board";
    case BoardOutcome::bad_input: return "bad_input";
    case BoardOutcome::finder_failed: return "finder_failed";
  }
  return "?";
}

BoardDetection detect_board(const ImageView& image, const BoardModel& board) noexcept {
  BoardDetection d;
  try {
    if (std::string p = board_model_problem(board); !p.empty()) {
      d.outcome = BoardOutcome::bad_input;
      d.reason = "board: " + p;
      return d;
    }
    if (image.data == nullptr || image.width < 16 || image.height < 16 ||
        (image.bytes_per_pixel != 1 && image.bytes_per_pixel != 2) ||
        image.stride < static_cast<std::size_t>(image.width) * static_cast<std::size_t>(image.bytes_per_pixel)) {
      d.outcome = BoardOutcome::bad_input;
      d.reason = "not a usable grey image";
      return d;
    }
    const cv::Mat grey = grey8_from_view(image);
    if (board.kind == BoardKind::chessboard)
      find_chessboard(grey, board, d);
    else
      find_circle_grid(grey, board, d);
  } catch (const std::exception& e) {
    d.found = false;
    d.outcome = BoardOutcome::finder_failed;
    d.points_px.clear();
    d.reason = std::string("board finder failed: ") + e.what();
  }
  return d;
}

// ---------------------------------------------------------------------------------------------
// Intrinsics
// ---------------------------------------------------------------------------------------------

namespace {

// Reprojection residual of one board point with every intrinsic a parameter (the skew
// refinement). The model is camera_model.hpp's, written out for a Jet-valued camera:
//   X_c = R(w) P + t;  (x, y) = X_c.xy / X_c.z;  (xd, yd) = Brown–Conrady(x, y; k1 k2 p1 p2 k3)
//   u = fx xd + skew yd + cx,  v = fy yd + cy;  r = [u v] - measured   (px, unit weight)
// Unweighted: the finder's corner noise is taken equal for all points; the covariance is scaled
// by the residual variance afterwards.
struct BoardPointResidual {
  BoardPointResidual(const Eigen::Vector3d& p, const Eigen::Vector2d& m) : p_(p), m_(m) {}
  template <typename T>
  bool operator()(const T* const k, const T* const pose, T* r) const {
    const T p[3] = {T(p_.x()), T(p_.y()), T(p_.z())};
    T q[3];
    ceres::AngleAxisRotatePoint(pose, p, q);
    q[0] += pose[3];
    q[1] += pose[4];
    q[2] += pose[5];
    if (!(q[2] > T(1e-9))) return false;
    const T x = q[0] / q[2], y = q[1] / q[2];
    const T r2 = x * x + y * y;
    const T radial = T(1.0) + r2 * (k[5] + r2 * (k[6] + r2 * k[9]));
    const T xy2 = T(2.0) * x * y;
    const T xd = x * radial + k[7] * xy2 + k[8] * (r2 + T(2.0) * x * x);
    const T yd = y * radial + k[7] * (r2 + T(2.0) * y * y) + k[8] * xy2;
    r[0] = k[0] * xd + k[2] * yd + k[3] - T(m_.x());
    r[1] = k[1] * yd + k[4] - T(m_.y());
    return true;
  }
  Eigen::Vector3d p_;
  Eigen::Vector2d m_;
};

struct IntrinsicsRun {
  bool ok = false;
  std::string reason;
  CameraModel camera;
  std::array<double, 10> stddev{};
  std::vector<Transform> poses;
};

IntrinsicsRun run_intrinsics(const std::vector<const IntrinsicsView*>& views, const IntrinsicsOptions& o) {
  IntrinsicsRun run;
  const std::vector<Eigen::Vector3d> model = board_points(o.board);
  std::vector<std::vector<cv::Point3f>> obj;
  std::vector<std::vector<cv::Point2f>> img;
  for (const IntrinsicsView* v : views) {
    std::vector<cv::Point3f> o3;
    std::vector<cv::Point2f> i2;
    for (std::size_t j = 0; j < model.size(); ++j) {
      o3.emplace_back(static_cast<float>(model[j].x()), static_cast<float>(model[j].y()), 0.0f);
      i2.emplace_back(static_cast<float>(v->points_px[j].x()), static_cast<float>(v->points_px[j].y()));
    }
    obj.push_back(std::move(o3));
    img.push_back(std::move(i2));
  }
  cv::Mat K = cv::Mat::eye(3, 3, CV_64F), dist = cv::Mat::zeros(5, 1, CV_64F);
  std::vector<cv::Mat> rvecs, tvecs;
  cv::Mat sd_in, sd_ex, per_view;
  int flags = 0;
  if (!o.estimate_k3) flags |= cv::CALIB_FIX_K3;
  try {
    cv::calibrateCamera(obj, img, cv::Size(o.width, o.height), K, dist, rvecs, tvecs, sd_in, sd_ex, per_view, flags,
                        cv::TermCriteria(cv::TermCriteria::COUNT + cv::TermCriteria::EPS, 100, 1e-12));
  } catch (const cv::Exception& e) {
    run.reason = std::string("calibrateCamera failed (degenerate views?): ") + e.err;
    return run;
  }
  CameraModel& c = run.camera;
  c.width = o.width;
  c.height = o.height;
  c.fx = K.at<double>(0, 0);
  c.fy = K.at<double>(1, 1);
  c.cx = K.at<double>(0, 2);
  c.cy = K.at<double>(1, 2);
  c.skew = 0;
  c.k1 = dist.at<double>(0);
  c.k2 = dist.at<double>(1);
  c.p1 = dist.at<double>(2);
  c.p2 = dist.at<double>(3);
  c.k3 = dist.at<double>(4);
  // OpenCV's order: fx fy cx cy k1 k2 p1 p2 k3 ...
  const auto sd = [&](int i) { return sd_in.total() > static_cast<std::size_t>(i) ? sd_in.at<double>(i) : 0.0; };
  run.stddev = {sd(0), sd(1), 0.0, sd(2), sd(3), sd(4), sd(5), sd(6), sd(7), o.estimate_k3 ? sd(8) : 0.0};
  for (std::size_t i = 0; i < rvecs.size(); ++i) {
    const Eigen::Vector3d w(rvecs[i].at<double>(0), rvecs[i].at<double>(1), rvecs[i].at<double>(2));
    const Eigen::Vector3d t(tvecs[i].at<double>(0), tvecs[i].at<double>(1), tvecs[i].at<double>(2));
    run.poses.push_back(make_transform(so3_exp(w), t));
  }

  if (o.estimate_skew) {
    double k[10] = {c.fx, c.fy, 0.0, c.cx, c.cy, c.k1, c.k2, c.p1, c.p2, c.k3};
    std::vector<std::array<double, 6>> pose(views.size());
    ceres::Problem problem;
    for (std::size_t i = 0; i < views.size(); ++i) {
      const Eigen::Vector3d w = so3_log(run.poses[i].linear());
      const Eigen::Vector3d t = run.poses[i].translation();
      pose[i] = {w.x(), w.y(), w.z(), t.x(), t.y(), t.z()};
      for (std::size_t j = 0; j < model.size(); ++j)
        problem.AddResidualBlock(new ceres::AutoDiffCostFunction<BoardPointResidual, 2, 10, 6>(
                                     new BoardPointResidual(model[j], views[i]->points_px[j])),
                                 nullptr, k, pose[i].data());
    }
    if (!o.estimate_k3) problem.SetManifold(k, new ceres::SubsetManifold(10, {9}));
    ceres::Solver::Options so;
    so.linear_solver_type = ceres::DENSE_SCHUR;
    so.logging_type = ceres::SILENT;
    so.max_num_iterations = 100;
    so.function_tolerance = 1e-14;
    so.parameter_tolerance = 1e-14;
    ceres::Solver::Summary summary;
    ceres::Solve(so, &problem, &summary);
    if (!summary.IsSolutionUsable()) {
      run.reason = "skew refinement did not converge: " + summary.message;
      return run;
    }
    c.fx = k[0];
    c.fy = k[1];
    c.skew = k[2];
    c.cx = k[3];
    c.cy = k[4];
    c.k1 = k[5];
    c.k2 = k[6];
    c.p1 = k[7];
    c.p2 = k[8];
    c.k3 = k[9];
    for (std::size_t i = 0; i < views.size(); ++i)
      run.poses[i] = make_transform(so3_exp(Eigen::Vector3d(pose[i][0], pose[i][1], pose[i][2])),
                                    Eigen::Vector3d(pose[i][3], pose[i][4], pose[i][5]));
    ceres::Covariance::Options co;
    co.algorithm_type = ceres::DENSE_SVD;
    co.null_space_rank = -1;
    ceres::Covariance cov(co);
    std::vector<std::pair<const double*, const double*>> blocks = {{k, k}};
    const std::size_t n_res = views.size() * model.size() * 2;
    const std::size_t n_par = views.size() * 6 + (o.estimate_k3 ? 10u : 9u);
    const double s2 = n_res > n_par ? 2.0 * summary.final_cost / static_cast<double>(n_res - n_par) : 0.0;
    if (cov.Compute(blocks, &problem)) {
      double m[100];
      cov.GetCovarianceBlock(k, k, m);
      for (int i = 0; i < 10; ++i) run.stddev[static_cast<std::size_t>(i)] = std::sqrt(std::max(0.0, m[static_cast<std::ptrdiff_t>(i) * 11] * s2));
    } else {
      run.stddev.fill(std::numeric_limits<double>::infinity());
    }
  }
  run.ok = true;
  return run;
}

}  // namespace

// The body of calibrate_camera_intrinsics; throws what OpenCV or the allocator throw.
static IntrinsicsReport calibrate_camera_intrinsics_unguarded(std::span<const IntrinsicsView> views, const IntrinsicsOptions& o) {
  IntrinsicsReport rep;
  rep.status = CalibrationStatus::bad_input;
  if (std::string p = board_model_problem(o.board); !p.empty()) {
    rep.reason = "board: " + p;
    return rep;
  }
  if (o.width <= 0 || o.height <= 0) {
    rep.reason = "image size unknown";
    return rep;
  }
  const std::size_t n = static_cast<std::size_t>(o.board.cols) * static_cast<std::size_t>(o.board.rows);
  for (const IntrinsicsView& v : views) {
    if (v.points_px.size() != n) {
      rep.reason = v.name + ": expected " + std::to_string(n) + " board points, got " + std::to_string(v.points_px.size());
      return rep;
    }
    for (const Eigen::Vector2d& p : v.points_px)
      if (!p.allFinite()) {
        rep.reason = v.name + ": non-finite board point";
        return rep;
      }
  }
  if (views.size() < static_cast<std::size_t>(std::max(1, o.min_views))) {
    rep.reason = "too few views with the board: " + std::to_string(views.size()) + " (at least " +
                 std::to_string(o.min_views) + " needed, with the board tilted differently in each)";
    return rep;
  }

  std::vector<const IntrinsicsView*> used;
  for (const IntrinsicsView& v : views) used.push_back(&v);
  IntrinsicsRun run = run_intrinsics(used, o);
  std::vector<bool> is_used(views.size(), true);

  const std::vector<Eigen::Vector3d> model = board_points(o.board);
  // Per view pose for every view (also dropped ones, for their overlay): PnP with the final model.
  const auto view_rms = [&](const IntrinsicsRun& r, std::vector<Transform>& poses_all) {
    std::vector<double> rms(views.size(), 0.0);
    std::size_t k = 0;
    for (std::size_t i = 0; i < views.size(); ++i) {
      Transform pose = Transform::Identity();
      if (is_used[i]) {
        pose = r.poses[k++];
      } else {
        std::vector<cv::Point3d> o3;
        std::vector<cv::Point2d> i2;
        for (std::size_t j = 0; j < n; ++j) {
          o3.emplace_back(model[j].x(), model[j].y(), 0.0);
          i2.emplace_back(views[i].points_px[j].x(), views[i].points_px[j].y());
        }
        const cv::Matx33d K(r.camera.fx, r.camera.skew, r.camera.cx, 0, r.camera.fy, r.camera.cy, 0, 0, 1);
        const cv::Matx<double, 5, 1> d(r.camera.k1, r.camera.k2, r.camera.p1, r.camera.p2, r.camera.k3);
        cv::Vec3d rv, tv;
        try {
          cv::solvePnP(o3, i2, K, d, rv, tv, false, cv::SOLVEPNP_ITERATIVE);
        } catch (const cv::Exception&) {
        }
        pose = make_transform(so3_exp(Eigen::Vector3d(rv[0], rv[1], rv[2])), Eigen::Vector3d(tv[0], tv[1], tv[2]));
      }
      poses_all[i] = pose;
      double ss = 0;
      for (std::size_t j = 0; j < n; ++j) {
        const auto px = project(r.camera, pose * model[j]);
        ss += px ? (*px - views[i].points_px[j]).squaredNorm() : 1e12;
      }
      rms[i] = std::sqrt(ss / static_cast<double>(n));
    }
    return rms;
  };

  if (!run.ok) {
    rep.status = CalibrationStatus::failed;
    rep.reason = run.reason;
    return rep;
  }
  {
    double spread = 0;
    for (std::size_t i = 0; i < run.poses.size(); ++i)
      for (std::size_t j = i + 1; j < run.poses.size(); ++j) {
        const double c = std::clamp(run.poses[i].linear().col(2).dot(run.poses[j].linear().col(2)), -1.0, 1.0);
        spread = std::max(spread, rad_to_deg(std::acos(c)));
      }
    if (spread < o.min_view_angle_deg) {
      rep.status = CalibrationStatus::failed;
      rep.reason = "degenerate views: the board planes of all views are parallel to within " + std::to_string(spread) +
                   " degrees, which leaves the focal length undetermined; tilt the board by 20-45 degrees in different directions";
      return rep;
    }
  }
  std::vector<Transform> poses_all(views.size(), Transform::Identity());
  std::vector<double> rms = view_rms(run, poses_all);
  std::vector<double> sorted = rms;
  std::sort(sorted.begin(), sorted.end());
  const double median = sorted[sorted.size() / 2];
  std::vector<bool> outlier(views.size(), false);
  std::size_t n_out = 0;
  for (std::size_t i = 0; i < views.size(); ++i)
    if (rms[i] > o.outlier_factor * median && rms[i] > o.outlier_min_px) {
      outlier[i] = true;
      ++n_out;
    }
  if (o.drop_outliers && n_out > 0) {
    if (views.size() - n_out < static_cast<std::size_t>(std::max(1, o.min_views))) {
      rep.warnings.push_back("outlier views not dropped: too few would remain");
    } else {
      std::vector<const IntrinsicsView*> kept;
      for (std::size_t i = 0; i < views.size(); ++i) {
        is_used[i] = !outlier[i];
        if (is_used[i]) kept.push_back(&views[i]);
      }
      run = run_intrinsics(kept, o);
      if (!run.ok) {
        rep.status = CalibrationStatus::failed;
        rep.reason = "after dropping outliers: " + run.reason;
        return rep;
      }
      rms = view_rms(run, poses_all);
    }
  }

  rep.camera = run.camera;
  rep.stddev = run.stddev;
  double ss = 0;
  std::size_t count = 0;
  for (std::size_t i = 0; i < views.size(); ++i) {
    IntrinsicsViewReport vr;
    vr.name = views[i].name;
    vr.rms_px = rms[i];
    vr.outlier = outlier[i];
    vr.used = is_used[i];
    vr.camera_from_board = poses_all[i];
    for (std::size_t j = 0; j < n; ++j) {
      const auto px = project(run.camera, poses_all[i] * model[j]);
      vr.reprojected_px.push_back(px ? *px : Eigen::Vector2d(std::nan(""), std::nan("")));
    }
    if (is_used[i]) {
      ss += rms[i] * rms[i] * static_cast<double>(n);
      count += n;
    }
    rep.views.push_back(std::move(vr));
  }
  rep.rms_px = std::sqrt(ss / static_cast<double>(std::max<std::size_t>(1, count)));

  // Coverage by the detected points of the used views.
  const int g = std::clamp(o.coverage_grid, 2, 64);
  std::vector<char> cell(static_cast<std::size_t>(g) * static_cast<std::size_t>(g), 0);
  for (std::size_t i = 0; i < views.size(); ++i) {
    if (!is_used[i]) continue;
    for (const Eigen::Vector2d& p : views[i].points_px) {
      const int cu = std::clamp(static_cast<int>(p.x() / o.width * g), 0, g - 1);
      const int cv_ = std::clamp(static_cast<int>(p.y() / o.height * g), 0, g - 1);
      cell[static_cast<std::size_t>(cv_) * static_cast<std::size_t>(g) + static_cast<std::size_t>(cu)] = 1;
    }
  }
  rep.coverage = static_cast<double>(std::count(cell.begin(), cell.end(), 1)) / (g * g);
  rep.corners_covered = {cell[0] != 0, cell[static_cast<std::size_t>(g - 1)] != 0,
                         cell[static_cast<std::size_t>(g - 1) * static_cast<std::size_t>(g)] != 0, cell[static_cast<std::size_t>(g) * static_cast<std::size_t>(g) - 1] != 0};
  static constexpr std::array<const char*, 4> corner_names = {"top-left", "top-right", "bottom-left", "bottom-right"};
  std::string missing;
  for (std::size_t k = 0; k < 4; ++k)
    if (!rep.corners_covered[k]) missing += std::string(missing.empty() ? "" : ", ") + corner_names[k];
  if (!missing.empty())
    rep.warnings.push_back("image corners never covered by the board (" + missing +
                           "): the distortion there is extrapolated; add views with the board in those corners");
  for (std::size_t i = 0; i < views.size(); ++i)
    if (outlier[i])
      rep.warnings.push_back(views[i].name + ": outlier view, RMS " + std::to_string(rms[i]) + " px" +
                             (is_used[i] ? " (kept; --drop-outliers re-runs without it)" : " (dropped)"));

  // Degenerate geometry shows as an unconstrained focal length (e.g. all views parallel).
  const double rel_f = std::max(rep.stddev[0] / rep.camera.fx, rep.stddev[1] / rep.camera.fy);
  if (!std::isfinite(rel_f) || rel_f > o.max_relative_sigma_f || !std::isfinite(rep.rms_px) ||
      !camera_model_problem(rep.camera).empty()) {
    rep.status = CalibrationStatus::failed;
    rep.reason = "degenerate views: the focal length is not determined (relative standard deviation " +
                 std::to_string(rel_f) + "); tilt the board by 20-45 degrees in different directions";
    return rep;
  }
  rep.status = CalibrationStatus::ok;
  return rep;
}

IntrinsicsReport calibrate_camera_intrinsics(std::span<const IntrinsicsView> views, const IntrinsicsOptions& o) noexcept {
  return detail::run_calibration_guarded<IntrinsicsReport>([&] { return calibrate_camera_intrinsics_unguarded(views, o); },
                                                 [](IntrinsicsReport& r) -> auto& { return r; });
}

// ---------------------------------------------------------------------------------------------
// Files and blocks
// ---------------------------------------------------------------------------------------------

namespace {

std::string dump_short(const nlohmann::json& v) {
  std::string s = v.dump();
  if (s.size() > 40) s = s.substr(0, 37) + "...";
  return s;
}

double finite_number(const nlohmann::json& v, const std::string& path) {
  if (!v.is_number() || !std::isfinite(v.get<double>())) throw FormatError(path, "expected a finite number, got " + dump_short(v));
  return v.get<double>();
}

Eigen::Vector3d vector3(const nlohmann::json& v, const std::string& path) {
  if (!v.is_array() || v.size() != 3) throw FormatError(path, "expected an array of 3 numbers, got " + dump_short(v));
  return {finite_number(v[0], path + "[0]"), finite_number(v[1], path + "[1]"), finite_number(v[2], path + "[2]")};
}

void check_plate(const PlateModel& p, const std::string& where) {
  if (p.holes.size() < 4)
    throw FormatError(where, "expected at least 4 holes (PnP), got " + std::to_string(p.holes.size()));
  if (p.holes.size() > 200) throw FormatError(where, "expected at most 200 holes, got " + std::to_string(p.holes.size()));
  std::set<std::string> ids;
  for (const PlateHole& h : p.holes)
    if (!ids.insert(h.id).second) throw FormatError(where, "hole id \"" + h.id + "\" given twice");
}

}  // namespace

PlateModel parse_plate_text(const std::string& text) {
  PlateModel plate;
  const std::size_t first = text.find_first_not_of(" \t\r\n");
  if (first != std::string::npos && text[first] == '{') {
    const nlohmann::json doc = parse_json_text(text);
    const auto fmt = doc.find("format");
    if (fmt == doc.end() || !fmt->is_string() || fmt->get<std::string>() != "cellalign.plate/1")
      throw FormatError("format", "expected \"cellalign.plate/1\", got " + (fmt == doc.end() ? std::string("nothing") : dump_short(*fmt)));
    const auto frame = doc.find("frame");
    if (frame != doc.end() && !(frame->is_string() && frame->get<std::string>() == "flange"))
      throw FormatError("frame", "expected \"flange\" (hole coordinates in the flange frame), got " + dump_short(*frame));
    const auto holes = doc.find("holes");
    if (holes == doc.end() || !holes->is_array()) throw FormatError("holes", "expected an array of {id, xyz}");
    for (std::size_t i = 0; i < holes->size(); ++i) {
      const std::string path = "holes[" + std::to_string(i) + "]";
      const nlohmann::json& h = (*holes)[i];
      if (!h.is_object()) throw FormatError(path, "expected an object {id, xyz}, got " + dump_short(h));
      PlateHole hole;
      const auto id = h.find("id");
      if (id == h.end()) hole.id = std::to_string(i + 1);
      else if (id->is_string()) hole.id = id->get<std::string>();
      else if (id->is_number_integer()) hole.id = std::to_string(id->get<long long>());
      else throw FormatError(path + ".id", "expected a string, got " + dump_short(*id));
      const auto xyz = h.find("xyz");
      if (xyz == h.end()) throw FormatError(path + ".xyz", "missing (hole centre in flange coordinates, mm)");
      hole.flange_mm = vector3(*xyz, path + ".xyz");
      plate.holes.push_back(hole);
    }
    const auto target = doc.find("target");
    const DetectionOptions d = detection_options_from_target_block(target == doc.end() ? nullptr : &*target, CameraModel{});
    plate.target = d.target;
    plate.working_distance_mm = d.working_distance_mm;
    const auto towards = doc.find("towards_camera");
    if (towards != doc.end()) {
      const Eigen::Vector3d v = vector3(*towards, "towards_camera");
      if (!(v.norm() > 1e-9)) throw FormatError("towards_camera", "expected a non-zero direction");
      plate.towards_camera = v.normalized();
    }
    check_plate(plate, "holes");
    return plate;
  }
  // CSV: id,x,y,z per line.
  std::istringstream in(text);
  std::string line;
  int line_no = 0;
  bool header_seen = false;
  while (std::getline(in, line)) {
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    const std::size_t s = line.find_first_not_of(" \t");
    if (s == std::string::npos || line[s] == '#') continue;
    std::vector<std::string> f;
    std::string cellv;
    std::istringstream ls(line);
    while (std::getline(ls, cellv, ',')) {
      const std::size_t a = cellv.find_first_not_of(" \t"), b = cellv.find_last_not_of(" \t");
      f.push_back(a == std::string::npos ? std::string() : cellv.substr(a, b - a + 1));
    }
    const std::string where = "line " + std::to_string(line_no);
    if (f.size() != 4) throw FormatError(where, "expected 4 fields id,x,y,z, got " + std::to_string(f.size()));
    double v[3];
    bool numeric = true;
    for (int k = 0; k < 3; ++k) {
      const std::string& t = f[static_cast<std::size_t>(k) + 1];
      char* end = nullptr;
      v[k] = std::strtod(t.c_str(), &end);
      if (t.empty() || end != t.c_str() + t.size() || !std::isfinite(v[k])) numeric = false;
    }
    if (!numeric) {
      if (!header_seen && plate.holes.empty()) {
        header_seen = true;  // "id,x,y,z"
        continue;
      }
      throw FormatError(where, "expected numbers x,y,z in mm, got \"" + line.substr(0, 60) + "\"");
    }
    plate.holes.push_back({f[0], Eigen::Vector3d(v[0], v[1], v[2])});
  }
  // CSV carries no target description: a dark disc of 1 mm radius (the JSON form says otherwise).
  plate.target.kind = TargetModel::Kind::ring;
  plate.target.edge_radii_mm = {1.0};
  check_plate(plate, "holes");
  return plate;
}

nlohmann::json plate_to_json(const PlateModel& plate) {
  nlohmann::json j;
  j["format"] = "cellalign.plate/1";
  j["frame"] = "flange";
  j["holes"] = nlohmann::json::array();
  for (const PlateHole& h : plate.holes) j["holes"].push_back({{"id", h.id}, {"xyz", {h.flange_mm.x(), h.flange_mm.y(), h.flange_mm.z()}}});
  nlohmann::json t;
  t["kind"] = plate.target.kind == TargetModel::Kind::ring ? "ring" : "hole";
  t["edge_radii_mm"] = plate.target.edge_radii_mm;
  t["polarity"] = plate.target.polarity == TargetModel::Polarity::dark_on_light   ? "dark_on_light"
                  : plate.target.polarity == TargetModel::Polarity::light_on_dark ? "light_on_dark"
                                                                                  : "automatic";
  if (plate.target.kind == TargetModel::Kind::hole) t["plate_thickness_mm"] = plate.target.plate_thickness_mm;
  t["working_distance_mm"] = plate.working_distance_mm;
  j["target"] = t;
  if (plate.towards_camera) j["towards_camera"] = {plate.towards_camera->x(), plate.towards_camera->y(), plate.towards_camera->z()};
  return j;
}

std::vector<PoseEntry> parse_poses_text(const std::string& text) {
  const nlohmann::json doc = parse_json_text(text);
  if (!doc.is_object()) throw FormatError("", "expected an object {format, euler, poses}");
  const auto fmt = doc.find("format");
  if (fmt == doc.end() || !fmt->is_string() || fmt->get<std::string>() != "cellalign.poses/1")
    throw FormatError("format", "expected \"cellalign.poses/1\", got " + (fmt == doc.end() ? std::string("nothing") : dump_short(*fmt)));
  const auto euler = doc.find("euler");
  if (euler != doc.end() && !(euler->is_string() && euler->get<std::string>() == "kuka_abc"))
    throw FormatError("euler", "expected \"kuka_abc\", got " + dump_short(*euler));
  const auto poses = doc.find("poses");
  if (poses == doc.end() || !poses->is_array()) throw FormatError("poses", "expected an array of {image, flange_pose}");
  std::vector<PoseEntry> out;
  std::set<std::string> seen;
  for (std::size_t i = 0; i < poses->size(); ++i) {
    const std::string path = "poses[" + std::to_string(i) + "]";
    const nlohmann::json& p = (*poses)[i];
    if (!p.is_object()) throw FormatError(path, "expected an object {image, flange_pose}, got " + dump_short(p));
    const auto image = p.find("image");
    if (image == p.end() || !image->is_string() || image->get<std::string>().empty())
      throw FormatError(path + ".image", "expected the image file name");
    PoseEntry e;
    e.image = image->get<std::string>();
    if (!seen.insert(e.image).second) throw FormatError(path + ".image", "\"" + e.image + "\" given twice");
    const auto fp = p.find("flange_pose");
    if (fp == p.end() || !fp->is_object()) throw FormatError(path + ".flange_pose", "expected an object {x, y, z, a, b, c}");
    double* dst[6] = {&e.flange_pose.x, &e.flange_pose.y, &e.flange_pose.z, &e.flange_pose.a, &e.flange_pose.b, &e.flange_pose.c};
    const char* keys[6] = {"x", "y", "z", "a", "b", "c"};
    for (int k = 0; k < 6; ++k) {
      const auto v = fp->find(keys[k]);
      const std::string kp = path + ".flange_pose." + keys[k];
      if (v == fp->end()) throw FormatError(kp, "missing");
      *dst[k] = finite_number(*v, kp);
    }
    out.push_back(e);
  }
  return out;
}

namespace {

Session block_session() {
  Session s;
  s.points.push_back({"P", Eigen::Vector3d::Zero(), std::nullopt});
  return s;
}

}  // namespace

nlohmann::json camera_block(const CameraModel& camera) {
  Session s = block_session();
  s.camera = camera;
  return session_to_json(s)["camera"];
}

nlohmann::json hand_eye_block(const Transform& camera_from_flange) {
  Session s = block_session();
  s.camera_from_flange = camera_from_flange;
  return session_to_json(s)["hand_eye"];
}

CameraModel parse_camera_document(const nlohmann::json& document) {
  if (!document.is_object()) throw FormatError("", "expected an object (a camera block, {\"camera\": ...} or a session)");
  if (document.contains("format") && document.contains("observations")) return parse_session(document).camera;
  nlohmann::json wrapped;
  wrapped["format"] = kSessionFormat;
  wrapped["camera"] = document.contains("camera") ? document["camera"] : document;
  wrapped["hand_eye"] = hand_eye_block(Transform::Identity());
  wrapped["robot"] = {{"euler", "kuka_abc"}};
  wrapped["locating_points"] = nlohmann::json::array({{{"id", "P"}, {"xyz", {0, 0, 0}}}});
  wrapped["observations"] = nlohmann::json::array();
  return parse_session(wrapped).camera;
}

}  // namespace cellalign
