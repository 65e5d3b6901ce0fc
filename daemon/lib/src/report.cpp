#include "cellalign/daemon/report.hpp"

#include "cellalign/camera_model.hpp"
#include "cellalign/daemon/files.hpp"
#include "cellalign/detection.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/provenance.hpp"
#include "cellalign/session.hpp"
#include "cellalign/target_json.hpp"

#include <Eigen/Eigenvalues>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <cstdarg>
#include <cstdio>
#include <ctime>
#include <limits>
#include <optional>
#include <stdexcept>

namespace cellalign::daemon {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr std::size_t kMaxChartBars = 1000;  // beyond this the chart shows the first ones (size bound)

__attribute__((format(printf, 1, 2))) std::string fmt(const char* format, ...) {
  char buf[512];
  va_list args;
  va_start(args, format);
  const int n = std::vsnprintf(buf, sizeof buf, format, args);
  va_end(args);
  if (n < 0) return {};
  return std::string(buf, std::min(static_cast<std::size_t>(n), sizeof buf - 1));
}

std::string esc(const std::string& s) {
  std::string out;
  out.reserve(s.size());
  for (const char c : s) {
    switch (c) {
      case '&': out += "&amp;"; break;
      case '<': out += "&lt;"; break;
      case '>': out += "&gt;"; break;
      case '"': out += "&quot;"; break;
      case '\'': out += "&#39;"; break;
      default: out += c;
    }
  }
  return out;
}

// A number for people; a dash when there is none.
std::string num(double v, int decimals) {
  if (!std::isfinite(v)) return "&ndash;";
  return fmt("%.*f", decimals, v);
}
// The same number exactly (shortest round trip is not needed: 17 digits read back identically).
std::string exact(double v) { return std::isfinite(v) ? fmt("%.17g", v) : std::string("nan"); }

std::string base64(const std::vector<std::uint8_t>& data) {
  static const char* const table = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string out;
  out.reserve((data.size() + 2) / 3 * 4);
  std::size_t i = 0;
  for (; i + 2 < data.size(); i += 3) {
    const std::uint32_t v = (std::uint32_t{data[i]} << 16) | (std::uint32_t{data[i + 1]} << 8) | data[i + 2];
    out += table[(v >> 18) & 63];
    out += table[(v >> 12) & 63];
    out += table[(v >> 6) & 63];
    out += table[v & 63];
  }
  if (i < data.size()) {
    const std::uint32_t v = (std::uint32_t{data[i]} << 16) | (i + 1 < data.size() ? std::uint32_t{data[i + 1]} << 8 : 0u);
    out += table[(v >> 18) & 63];
    out += table[(v >> 12) & 63];
    out += i + 1 < data.size() ? table[(v >> 6) & 63] : '=';
    out += '=';
  }
  return out;
}

// Tolerant readers for the optional fields of the documents (JSON null: none).
double number(const json& j, const char* key, double fallback = kNaN) {
  if (!j.is_object()) return fallback;
  const auto it = j.find(key);
  return it != j.end() && it->is_number() ? it->get<double>() : fallback;
}
std::string text(const json& j, const char* key, const std::string& fallback = "") {
  if (!j.is_object()) return fallback;
  const auto it = j.find(key);
  if (it == j.end() || it->is_null()) return fallback;
  return it->is_string() ? it->get<std::string>() : it->dump();
}
const json& member(const json& j, const char* key) {
  static const json null_value;
  if (!j.is_object()) return null_value;
  const auto it = j.find(key);
  return it == j.end() ? null_value : *it;
}
std::optional<Eigen::Vector3d> vec3(const json& j) {
  if (!j.is_array() || j.size() != 3) return std::nullopt;
  Eigen::Vector3d v;
  for (int i = 0; i < 3; ++i) {
    if (!j[static_cast<std::size_t>(i)].is_number()) return std::nullopt;
    v(i) = j[static_cast<std::size_t>(i)].get<double>();
  }
  return v;
}
std::optional<Eigen::Matrix3d> mat3(const json& j) {
  if (!j.is_array() || j.size() != 3) return std::nullopt;
  Eigen::Matrix3d m;
  for (int r = 0; r < 3; ++r) {
    const std::optional<Eigen::Vector3d> row = vec3(j[static_cast<std::size_t>(r)]);
    if (!row) return std::nullopt;
    m.row(r) = row->transpose();
  }
  return m.allFinite() ? std::optional<Eigen::Matrix3d>(m) : std::nullopt;
}

json read_json_file(const fs::path& file) {
  try {
    return parse_json_text(files::read_file_bounded(file));
  } catch (const std::exception& e) {
    const std::string what = e.what();
    // read_file_bounded names the file itself; the parser does not.
    throw std::runtime_error(what.rfind(file.string(), 0) == 0 ? what : file.string() + ": " + what);
  }
}

std::string utc_now() {
  const std::time_t t = std::time(nullptr);
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[64];
  std::strftime(buf, sizeof buf, "%Y-%m-%d %H:%M:%S UTC", &tm);
  return buf;
}

// A relative path inside the job directory; anything else is refused (a session is data, and
// the report must not embed arbitrary files of the machine).
std::optional<fs::path> inside_job(const fs::path& job, const std::string& relative) {
  if (relative.empty()) return std::nullopt;
  const fs::path p(relative);
  if (p.is_absolute()) return std::nullopt;
  for (const fs::path& part : p)
    if (part == "..") return std::nullopt;
  return job / p;
}

// ---------------------------------------------------------------------------------------------
// Tiles

struct Tile {
  std::size_t observation = 0;      // index into the session's observations (accepted captures)
  bool refused_capture = false;     // refused by the daemon at CAPTURE (no observation)
  std::string title;                // "#3 P4 (capture 4)"
  std::string state;                // used | rejected | refused
  std::string why;                  // rejection / refusal reason
  std::vector<std::string> lines;   // figures under the crop
  std::string image_uri;            // data:image/...;base64,...
  std::string image_note;           // why there is no crop
  std::optional<Eigen::Vector2d> reprojected;  // the solved point in the image, px
};

struct EllipsePx {
  Eigen::Vector2d centre;  // undistorted pixels
  double a = 0, b = 0, angle = 0;
};

std::vector<EllipsePx> edges_from_detection(const json& detection) {
  std::vector<EllipsePx> out;
  const json& edges = member(detection, "edges");
  if (!edges.is_array()) return out;
  for (const json& e : edges) {
    const json& c = member(e, "centre_undistorted_px");
    if (!c.is_array() || c.size() != 2 || !c[0].is_number() || !c[1].is_number()) continue;
    EllipsePx p;
    p.centre = {c[0].get<double>(), c[1].get<double>()};
    p.a = number(e, "semi_major_px");
    p.b = number(e, "semi_minor_px");
    p.angle = deg_to_rad(number(e, "angle_deg", 0.0));
    if (std::isfinite(p.a) && std::isfinite(p.b) && p.a > 0 && p.b > 0 && p.a < 1e5) out.push_back(p);
  }
  return out;
}

cv::Mat to_grey8(const GreyImage& image) {
  const cv::Mat m(image.height, image.width, image.bytes_per_pixel == 2 ? CV_16UC1 : CV_8UC1,
                  const_cast<std::uint8_t*>(image.pixels.data()),
                  static_cast<std::size_t>(image.width) * static_cast<std::size_t>(image.bytes_per_pixel));
  if (image.bytes_per_pixel != 2) return m.clone();
  double mx = 0;
  cv::minMaxLoc(m, nullptr, &mx);
  cv::Mat out;
  m.convertTo(out, CV_8U, mx < 4096 ? 255.0 / 4095.0 : 255.0 / 65535.0);
  return out;
}

// PNG or JPEG, whichever is smaller, as a data URI. Empty on failure.
std::string encode_data_uri(const cv::Mat& bgr, std::size_t& bytes) {
  std::vector<std::uint8_t> png, jpg;
  try {
    cv::imencode(".png", bgr, png, {cv::IMWRITE_PNG_COMPRESSION, 3});
    cv::imencode(".jpg", bgr, jpg, {cv::IMWRITE_JPEG_QUALITY, 88});
  } catch (const cv::Exception&) {
    return {};
  }
  const bool use_jpg = !jpg.empty() && (png.empty() || jpg.size() < png.size());
  const std::vector<std::uint8_t>& data = use_jpg ? jpg : png;
  if (data.empty()) return {};
  bytes += data.size();
  return std::string(use_jpg ? "data:image/jpeg;base64," : "data:image/png;base64,") + base64(data);
}

// The crop a capture recorded ("crop": {"file", "origin_px"} in its detection), when its file
// exists inside the job directory.
struct RecordedCrop {
  fs::path file;
  int x0 = 0, y0 = 0;
  int frame_width = 0, frame_height = 0;  // 0: not recorded
};
std::optional<RecordedCrop> recorded_crop(const fs::path& job, const json& detection) {
  const json& crop = member(detection, "crop");
  const json& origin = member(crop, "origin_px");
  if (!origin.is_array() || origin.size() != 2 || !origin[0].is_number_integer() || !origin[1].is_number_integer()) return std::nullopt;
  const std::optional<fs::path> file = inside_job(job, text(crop, "file"));
  std::error_code ec;
  if (!file || !fs::is_regular_file(*file, ec)) return std::nullopt;
  const std::int64_t x0 = origin[0].get<std::int64_t>(), y0 = origin[1].get<std::int64_t>();
  if (x0 < 0 || y0 < 0 || x0 > 1'000'000 || y0 > 1'000'000) return std::nullopt;
  RecordedCrop out{*file, static_cast<int>(x0), static_cast<int>(y0)};
  const json& size = member(crop, "frame_size_px");
  if (size.is_array() && size.size() == 2 && size[0].is_number_integer() && size[1].is_number_integer() &&
      size[0].get<std::int64_t>() > 0 && size[1].get<std::int64_t>() > 0 && size[0].get<std::int64_t>() < 1'000'000 &&
      size[1].get<std::int64_t>() < 1'000'000) {
    out.frame_width = size[0].get<int>();
    out.frame_height = size[1].get<int>();
  }
  return out;
}

struct CropGeometry {
  double x0 = 0, y0 = 0, scale = 1;  // image pixel p -> tile ((p - x0 + 0.5) * scale - 0.5)
  cv::Point2d to_tile(const Eigen::Vector2d& p) const {
    return {(p.x() - x0 + 0.5) * scale - 0.5, (p.y() - y0 + 0.5) * scale - 0.5};
  }
};

cv::Point fixed(const cv::Point2d& p) {  // 4 fractional bits, so sub-pixel positions show
  return {static_cast<int>(std::lround(p.x * 16)), static_cast<int>(std::lround(p.y * 16))};
}

void draw_cross(cv::Mat& img, const cv::Point2d& c, double r, const cv::Scalar& colour, bool diagonal) {
  const double dx = diagonal ? r * 0.7071 : r, dy = diagonal ? r * 0.7071 : 0;
  cv::line(img, fixed({c.x - dx, c.y - dy}), fixed({c.x + dx, c.y + dy}), colour, 1, cv::LINE_AA, 4);
  cv::line(img, fixed({c.x - (diagonal ? dx : 0), c.y + (diagonal ? dy : r)}),
           fixed({c.x + (diagonal ? dx : 0), c.y - (diagonal ? dy : r)}), colour, 1, cv::LINE_AA, 4);
}

// The side of the frame patch the inset magnifies (image px), from the residual it must show.
int inset_patch_px(double residual_px) { return static_cast<int>(std::ceil(std::clamp(2.6 * residual_px + 6.0, 10.0, 80.0))); }

struct CropInput {
  const GreyImage* image = nullptr;  // the whole frame, or the capture's crop of it
  int origin_x = 0, origin_y = 0;    // the frame pixel of the image's pixel (0, 0)
  Eigen::Vector2d detected = Eigen::Vector2d::Zero();
  std::optional<Eigen::Vector2d> reprojected;
  std::vector<EllipsePx> edges;
  double half_px = 100;
  const CameraModel* camera = nullptr;
  int tile_px = 200;
};

// Whether a recorded crop holds every frame pixel the tile draws: the tile's square and the
// inset's patch, each clipped to the frame (beyond it the frame would not have them either).
bool crop_holds_tile(const RecordedCrop& rc, const GreyImage& crop, const CropInput& in) {
  const int side = std::max(8, static_cast<int>(std::lround(2 * in.half_px)));
  const cv::Rect square(static_cast<int>(std::lround(in.detected.x() - side / 2.0)),
                        static_cast<int>(std::lround(in.detected.y() - side / 2.0)), side, side);
  const double residual = in.reprojected ? (*in.reprojected - in.detected).norm() : 0.0;
  const int margin = inset_patch_px(residual) / 2 + 2;  // getRectSubPix reads one pixel beyond the patch
  const cv::Rect inset(static_cast<int>(std::floor(in.detected.x())) - margin, static_cast<int>(std::floor(in.detected.y())) - margin,
                       2 * margin + 1, 2 * margin + 1);
  constexpr int kFar = 1 << 28;
  const cv::Rect frame = rc.frame_width > 0 ? cv::Rect(0, 0, rc.frame_width, rc.frame_height) : cv::Rect(-kFar, -kFar, 2 * kFar, 2 * kFar);
  const cv::Rect held(rc.x0, rc.y0, crop.width, crop.height);
  const auto holds = [&](const cv::Rect& r) {
    const cv::Rect need = r & frame;
    return (need & held) == need;
  };
  return holds(square) && holds(inset);
}

cv::Mat draw_crop(const CropInput& in) {
  const cv::Mat grey = to_grey8(*in.image);
  const int side = std::max(8, static_cast<int>(std::lround(2 * in.half_px)));
  const int x0 = static_cast<int>(std::lround(in.detected.x() - side / 2.0));
  const int y0 = static_cast<int>(std::lround(in.detected.y() - side / 2.0));
  cv::Mat canvas(side, side, CV_8UC1, cv::Scalar(40));
  const cv::Rect want(x0, y0, side, side);
  const cv::Rect have = want & cv::Rect(in.origin_x, in.origin_y, grey.cols, grey.rows);
  if (have.area() > 0)
    grey(cv::Rect(have.x - in.origin_x, have.y - in.origin_y, have.width, have.height))
        .copyTo(canvas(cv::Rect(have.x - x0, have.y - y0, have.width, have.height)));
  cv::Mat scaled;
  const double s = static_cast<double>(in.tile_px) / side;
  cv::resize(canvas, scaled, cv::Size(in.tile_px, in.tile_px), 0, 0, s < 1 ? cv::INTER_AREA : cv::INTER_LINEAR);
  cv::Mat bgr;
  cv::cvtColor(scaled, bgr, cv::COLOR_GRAY2BGR);
  const CropGeometry g{static_cast<double>(x0), static_cast<double>(y0), s};
  // Edges are ellipses in undistorted pixels: a polygon of each mapped through the lens.
  const Eigen::Matrix3d k_inv = camera_matrix(*in.camera).inverse();
  for (const EllipsePx& e : in.edges) {
    std::vector<cv::Point> poly;
    for (int i = 0; i < 120; ++i) {
      const double ph = 2 * kPi * i / 120;
      const double lx = e.a * std::cos(ph), ly = e.b * std::sin(ph);
      const Eigen::Vector2d u = e.centre + Eigen::Vector2d(std::cos(e.angle) * lx - std::sin(e.angle) * ly,
                                                           std::sin(e.angle) * lx + std::cos(e.angle) * ly);
      poly.push_back(fixed(g.to_tile(pixel_from_normalized(*in.camera, (k_inv * u.homogeneous()).hnormalized()))));
    }
    cv::polylines(bgr, std::vector<std::vector<cv::Point>>{poly}, true, cv::Scalar(0, 165, 255), 1, cv::LINE_AA, 4);
  }
  const cv::Point2d d = g.to_tile(in.detected);
  if (in.reprojected) {
    const cv::Point2d r = g.to_tile(*in.reprojected);
    cv::line(bgr, fixed(d), fixed(r), cv::Scalar(255, 255, 0), 1, cv::LINE_AA, 4);
    cv::circle(bgr, fixed(r), 6 * 16, cv::Scalar(0, 220, 0), 1, cv::LINE_AA, 4);
    draw_cross(bgr, r, 4, cv::Scalar(0, 220, 0), true);
  }
  draw_cross(bgr, d, 9, cv::Scalar(40, 40, 255), false);
  // Inset, bottom right: the centre magnified, so a residual of a few pixels is visible.
  const double residual = in.reprojected ? (*in.reprojected - in.detected).norm() : 0.0;
  const int inset = std::max(48, in.tile_px * 9 / 25);
  const int patch_px = inset_patch_px(residual);  // image px in the inset
  const double zoom = static_cast<double>(inset) / patch_px;
  cv::Mat patch;
  const cv::Point2f centre(static_cast<float>(in.detected.x() - in.origin_x), static_cast<float>(in.detected.y() - in.origin_y));
  cv::getRectSubPix(grey, cv::Size(patch_px, patch_px), centre, patch);
  cv::Mat big, big_bgr;
  cv::resize(patch, big, cv::Size(inset, inset), 0, 0, cv::INTER_CUBIC);
  cv::cvtColor(big, big_bgr, cv::COLOR_GRAY2BGR);
  // getRectSubPix puts `centre` at patch coordinate (patch_px - 1) / 2.
  const CropGeometry z{in.detected.x() - (patch_px - 1) / 2.0, in.detected.y() - (patch_px - 1) / 2.0, zoom};
  const cv::Point2d zd = z.to_tile(in.detected);
  if (in.reprojected) {
    const cv::Point2d zr = z.to_tile(*in.reprojected);
    cv::line(big_bgr, fixed(zd), fixed(zr), cv::Scalar(255, 255, 0), 1, cv::LINE_AA, 4);
    cv::circle(big_bgr, fixed(zr), 5 * 16, cv::Scalar(0, 220, 0), 2, cv::LINE_AA, 4);
  }
  draw_cross(big_bgr, zd, 7, cv::Scalar(40, 40, 255), false);
  cv::putText(big_bgr, cv::format("x%.0f", zoom * side / in.tile_px), cv::Point(3, 12), cv::FONT_HERSHEY_PLAIN, 0.8,
              cv::Scalar(255, 255, 255), 1, cv::LINE_AA);
  const cv::Rect where(bgr.cols - inset - 1, bgr.rows - inset - 1, inset, inset);
  big_bgr.copyTo(bgr(where));
  cv::rectangle(bgr, where, cv::Scalar(255, 255, 255), 1);
  return bgr;
}

cv::Mat thumbnail(const GreyImage& image, int width) {
  const cv::Mat grey = to_grey8(image);
  const int w = std::max(16, width);
  const int h = std::max(1, static_cast<int>(std::lround(static_cast<double>(grey.rows) * w / std::max(1, grey.cols))));
  cv::Mat small, bgr;
  cv::resize(grey, small, cv::Size(w, h), 0, 0, cv::INTER_AREA);
  cv::cvtColor(small, bgr, cv::COLOR_GRAY2BGR);
  return bgr;
}

// The camera's view of a solved point for observation `o`.
std::optional<Eigen::Vector2d> reproject(const Session& session, const Observation& o, const Transform& base_from_workpiece,
                                         bool rail_world) {
  if (o.point >= session.points.size()) return std::nullopt;
  Transform world_from_flange = o.base_from_flange;
  if (rail_world && session.rail && o.external_axis) {
    const Transform world_from_base =
        Eigen::Translation3d(session.rail->direction * *o.external_axis) * session.rail->world_from_base_at_zero;
    world_from_flange = world_from_base * o.base_from_flange;
  }
  const Eigen::Vector3d p_camera =
      session.camera_from_flange * (world_from_flange.inverse() * (base_from_workpiece * session.points[o.point].xyz));
  return project(session.camera, p_camera);
}

// ---------------------------------------------------------------------------------------------
// Figures

double nice_step(double range, int target_ticks) {
  if (!(range > 0) || !std::isfinite(range)) return 1;
  const double raw = range / target_ticks;
  const double mag = std::pow(10.0, std::floor(std::log10(raw)));
  for (const double f : {1.0, 2.0, 5.0, 10.0})
    if (raw <= f * mag) return f * mag;
  return 10 * mag;
}

// One panel of bars with an axis; values < 0 or non-finite are drawn as 0.
void bar_panel(std::string& svg, const std::vector<double>& values, const std::vector<bool>& used,
               const std::vector<std::string>& tips, double x, double y, double w, double h, const std::string& label,
               double threshold, const std::string& threshold_label) {
  double vmax = threshold > 0 && std::isfinite(threshold) ? threshold * 1.15 : 0;
  for (const double v : values)
    if (std::isfinite(v)) vmax = std::max(vmax, v);
  if (!(vmax > 0)) vmax = 1;
  const double step = nice_step(vmax, 4);
  vmax = std::ceil(vmax / step) * step;
  svg += fmt("<text x=\"%.1f\" y=\"%.1f\" class=\"lbl\">%s</text>", x, y - 6, esc(label).c_str());
  for (double t = 0; t <= vmax + step * 1e-9; t += step) {
    const double ty = y + h - t / vmax * h;
    svg += fmt("<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" class=\"grid\"/>", x, ty, x + w, ty);
    svg += fmt("<text x=\"%.1f\" y=\"%.1f\" class=\"tick\" text-anchor=\"end\">%g</text>", x - 4, ty + 4, t);
  }
  const std::size_t n = values.size();
  const double bw = n > 0 ? w / static_cast<double>(n) : w;
  for (std::size_t i = 0; i < n; ++i) {
    const double v = std::isfinite(values[i]) && values[i] > 0 ? std::min(values[i], vmax) : 0;
    const double bh = v / vmax * h;
    svg += fmt("<rect x=\"%.2f\" y=\"%.2f\" width=\"%.2f\" height=\"%.2f\" class=\"%s\"><title>", x + static_cast<double>(i) * bw + bw * 0.1,
               y + h - bh, std::max(0.5, bw * 0.8), bh, used[i] ? "used" : "rej");
    svg += esc(tips[i]) + "</title></rect>";
  }
  if (threshold > 0 && std::isfinite(threshold)) {
    const double ty = y + h - threshold / vmax * h;
    svg += fmt("<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" class=\"thr\"/>", x, ty, x + w, ty);
    svg += fmt("<text x=\"%.1f\" y=\"%.1f\" class=\"tick\" text-anchor=\"end\">%s</text>", x + w, ty - 3,
               esc(threshold_label).c_str());
  }
  svg += fmt("<line x1=\"%.1f\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" class=\"axis\"/>", x, y + h, x + w, y + h);
}

std::string residual_chart(const json& observations, double threshold_sigma) {
  std::vector<double> px, test;
  std::vector<bool> used;
  std::vector<std::string> tips, labels;
  const std::size_t total = observations.is_array() ? observations.size() : 0;
  const std::size_t n = std::min(total, kMaxChartBars);
  for (std::size_t i = 0; i < n; ++i) {
    const json& o = observations[i];
    px.push_back(number(o, "residual_px"));
    test.push_back(number(o, "outlier_test_sigma"));
    used.push_back(member(o, "used").is_boolean() && member(o, "used").get<bool>());
    const std::string point = text(o, "point", "?");
    labels.push_back(fmt("%zu", i + 1) + " " + point);
    tips.push_back(labels.back() + ": " + fmt("%.3f px, outlier test %.2f sigma", px.back(), test.back()) +
                   (used.back() ? "" : ", rejected: " + text(o, "rejection")));
  }
  const double width = 980, left = 50, plot_w = width - left - 20;
  std::string svg = fmt("<svg id=\"residual-chart\" class=\"fig\" viewBox=\"0 0 %.0f 330\" width=\"%.0f\" height=\"330\" role=\"img\">",
                        width, width);
  svg += "<title>Residual per observation</title>";
  bar_panel(svg, px, used, tips, left, 24, plot_w, 120, "reprojection residual, px", 0, "");
  bar_panel(svg, test, used, tips, left, 176, plot_w, 110, "outlier test (residual against the fit without it), sigma",
            threshold_sigma, fmt("rejection threshold %.2f sigma", threshold_sigma));
  const double bw = n > 0 ? plot_w / static_cast<double>(n) : plot_w;
  const std::size_t every = std::max<std::size_t>(1, static_cast<std::size_t>(std::ceil(40.0 / bw)));
  for (std::size_t i = 0; i < n; i += every)
    svg += fmt("<text x=\"%.1f\" y=\"304\" class=\"tick\" text-anchor=\"middle\">", left + (static_cast<double>(i) + 0.5) * bw) +
           esc(labels[i]) + "</text>";
  svg += "<rect x=\"50\" y=\"314\" width=\"10\" height=\"10\" class=\"used\"/><text x=\"64\" y=\"323\" class=\"tick\">used</text>"
         "<rect x=\"110\" y=\"314\" width=\"10\" height=\"10\" class=\"rej\"/><text x=\"124\" y=\"323\" class=\"tick\">rejected</text>";
  if (total > n) svg += fmt("<text x=\"200\" y=\"323\" class=\"tick\">first %zu of %zu observations</text>", n, total);
  svg += fmt("<text x=\"%.0f\" y=\"323\" class=\"tick\" text-anchor=\"end\">observation number and locating point</text>", width - 20);
  svg += "</svg>";
  return svg;
}

struct ViewPoint {
  std::string id;
  Eigen::Vector3d workpiece = Eigen::Vector3d::Zero();
  std::optional<Eigen::Matrix3d> covariance_workpiece;  // mm^2
  double three_sigma = kNaN;
  bool interest = false;
};

std::string top_view(const std::vector<ViewPoint>& points, std::string& caption) {
  const double W = 640, H = 480, margin = 60;
  std::string svg = fmt("<svg id=\"top-view\" class=\"fig\" viewBox=\"0 0 %.0f %.0f\" width=\"%.0f\" height=\"%.0f\" role=\"img\">",
                        W, H, W, H);
  svg += "<title>Workpiece points with 3-sigma uncertainty ellipses</title>";
  if (points.empty()) {
    caption = "no points";
    return svg + "<text x=\"20\" y=\"40\">no points in the result</text></svg>";
  }
  // View along the workpiece axis with the least spread of the points: for a flat part, its normal.
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (const ViewPoint& p : points) mean += p.workpiece;
  mean /= static_cast<double>(points.size());
  Eigen::Vector3d spread = Eigen::Vector3d::Zero();
  for (const ViewPoint& p : points) spread += (p.workpiece - mean).cwiseAbs2();
  int drop = 0;
  spread.minCoeff(&drop);
  const int ax = drop == 0 ? 1 : 0;
  const int ay = drop == 2 ? 1 : 2;
  const char* names = "XYZ";
  double xmin = 1e300, xmax = -1e300, ymin = 1e300, ymax = -1e300;
  for (const ViewPoint& p : points) {
    xmin = std::min(xmin, p.workpiece(ax));
    xmax = std::max(xmax, p.workpiece(ax));
    ymin = std::min(ymin, p.workpiece(ay));
    ymax = std::max(ymax, p.workpiece(ay));
  }
  const double span = std::max({xmax - xmin, ymax - ymin, 1.0});
  const double scale = std::min((W - 2 * margin) / std::max(xmax - xmin, span * 0.2), (H - 2 * margin) / std::max(ymax - ymin, span * 0.2));
  const double cx = (xmin + xmax) / 2, cy = (ymin + ymax) / 2;
  const auto sx = [&](double v) { return W / 2 + (v - cx) * scale; };
  const auto sy = [&](double v) { return H / 2 - (v - cy) * scale; };  // up on the page = +axis
  // Ellipses are far smaller than the part: drawn enlarged by a 1-2-5 factor stated in the caption.
  double largest = 0;
  for (const ViewPoint& p : points)
    if (p.covariance_workpiece) {
      Eigen::Matrix2d c;
      c << (*p.covariance_workpiece)(ax, ax), (*p.covariance_workpiece)(ax, ay), (*p.covariance_workpiece)(ay, ax),
          (*p.covariance_workpiece)(ay, ay);
      const double l = Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d>(c).eigenvalues().maxCoeff();
      if (std::isfinite(l) && l > 0) largest = std::max(largest, 3 * std::sqrt(l));
    }
  double enlarge = 1;
  if (largest > 0) {
    const double want = 0.07 * std::min(W, H) / (largest * scale);
    enlarge = want > 1 ? nice_step(want * 4, 4) : 1;  // nice_step(4v,4) is the 1-2-5 value near v
  }
  // Axes.
  const double step = nice_step(span, 5);
  for (double t = std::ceil((cx - (W / 2 - 20) / scale) / step) * step; sx(t) < W - 10; t += step) {
    svg += fmt("<line x1=\"%.1f\" y1=\"20\" x2=\"%.1f\" y2=\"%.1f\" class=\"grid\"/>", sx(t), sx(t), H - 30);
    svg += fmt("<text x=\"%.1f\" y=\"%.1f\" class=\"tick\" text-anchor=\"middle\">%g</text>", sx(t), H - 16, t);
  }
  for (double t = std::ceil((cy - (H / 2 - 30) / scale) / step) * step; sy(t) > 20; t += step) {
    svg += fmt("<line x1=\"40\" y1=\"%.1f\" x2=\"%.1f\" y2=\"%.1f\" class=\"grid\"/>", sy(t), W - 10, sy(t));
    svg += fmt("<text x=\"36\" y=\"%.1f\" class=\"tick\" text-anchor=\"end\">%g</text>", sy(t) + 4, t);
  }
  svg += fmt("<text x=\"%.0f\" y=\"%.0f\" class=\"lbl\" text-anchor=\"end\">workpiece %c, mm &#8594;</text>", W - 12, H - 2, names[ax]);
  svg += fmt("<text x=\"8\" y=\"14\" class=\"lbl\">&#8593; workpiece %c, mm</text>", names[ay]);
  for (const ViewPoint& p : points) {
    const double px = sx(p.workpiece(ax)), py = sy(p.workpiece(ay));
    if (p.covariance_workpiece) {
      Eigen::Matrix2d c;
      c << (*p.covariance_workpiece)(ax, ax), (*p.covariance_workpiece)(ax, ay), (*p.covariance_workpiece)(ay, ax),
          (*p.covariance_workpiece)(ay, ay);
      const Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> es(c);
      const Eigen::Vector2d l = es.eigenvalues().cwiseMax(0.0);
      const Eigen::Vector2d major = es.eigenvectors().col(1);
      const double rx = 3 * std::sqrt(l(1)) * scale * enlarge, ry = 3 * std::sqrt(l(0)) * scale * enlarge;
      // Screen y points down: the angle flips sign.
      const double angle = -rad_to_deg(std::atan2(major(1), major(0)));
      if (std::isfinite(rx) && std::isfinite(ry) && std::isfinite(angle))
        svg += fmt("<ellipse cx=\"%.1f\" cy=\"%.1f\" rx=\"%.2f\" ry=\"%.2f\" transform=\"rotate(%.2f %.1f %.1f)\" class=\"%s\"/>", px,
                   py, std::max(rx, 0.5), std::max(ry, 0.5), angle, px, py, p.interest ? "unc poi" : "unc");
    }
    if (p.interest)
      svg += fmt("<path d=\"M%.1f %.1fl5 5l-5 5l-5 -5z\" class=\"poi\"/>", px, py - 5);
    else
      svg += fmt("<circle cx=\"%.1f\" cy=\"%.1f\" r=\"3\" class=\"pt\"/>", px, py);
    svg += fmt("<text x=\"%.1f\" y=\"%.1f\" class=\"tick\">", px + 8, py - 8) + esc(p.id) +
           (std::isfinite(p.three_sigma) ? fmt(" %.2f mm", p.three_sigma) : std::string()) + "</text>";
  }
  svg += "</svg>";
  caption = fmt("View along workpiece %c (the axis with the least spread of the points), ", names[drop]) +
            "looking at the " + std::string(1, names[ax]) + "-" + std::string(1, names[ay]) +
            " plane. Ellipses: 3-sigma position uncertainty of each point in that plane, drawn " +
            (enlarge > 1 ? fmt("enlarged %g times", enlarge) : std::string("to scale")) +
            "; the label gives the predicted 3-sigma error in space (mm).";
  return svg;
}

std::string matrix_table(const Eigen::Matrix4d& m, const std::string& id) {
  std::string s = "<table class=\"mat\"" + (id.empty() ? std::string() : " id=\"" + id + "\"") + ">";
  for (int r = 0; r < 4; ++r) {
    s += "<tr>";
    for (int c = 0; c < 4; ++c) s += "<td>" + num(m(r, c), c == 3 ? 3 : 7) + "</td>";
    s += "</tr>";
  }
  return s + "</table>";
}

const char* kStyle =
    "body{font-family:sans-serif;margin:16px;color:#222;max-width:1180px}h1{font-size:22px;margin:0 0 4px}"
    "h2{font-size:17px;border-bottom:1px solid #ccc;padding-bottom:2px;margin-top:22px}"
    "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
    "th{background:#f0f0f0}td.l,th.l{text-align:left}.mat td{font-family:monospace;border:none;padding:1px 8px}"
    ".verdict{display:inline-block;padding:6px 14px;font-size:20px;font-weight:bold;color:#fff;border-radius:4px}"
    ".OK{background:#2e7d32}.WARN{background:#e69500}.FAIL,.NONE{background:#c62828}"
    ".tiles{display:flex;flex-wrap:wrap;gap:8px}.tile{width:216px;border:3px solid #2e7d32;padding:4px;font-size:12px}"
    ".tile.rejected,.tile.refused{border-color:#c62828}.tile img{display:block;width:200px;image-rendering:pixelated}"
    ".tile .t{font-weight:bold}.tile .why{color:#c62828}.noimg{height:60px;background:#eee;color:#666;padding:4px}"
    ".fig{border:1px solid #ddd;background:#fff;max-width:100%;height:auto}.lbl{font-size:13px}.tick{font-size:11px;fill:#444}"
    ".grid{stroke:#e4e4e4}.axis{stroke:#444}.thr{stroke:#c62828;stroke-dasharray:5 3}rect.used{fill:#2f6fb0}"
    "rect.rej{fill:#c62828}.unc{fill:rgba(47,111,176,.25);stroke:#2f6fb0}.unc.poi{fill:rgba(230,149,0,.25);stroke:#e69500}"
    ".pt{fill:#222}.poi{fill:#e69500}.note{color:#555;font-size:13px}.warn{color:#b26a00}"
    ".key span{display:inline-block;margin-right:14px}";

}  // namespace

// ---------------------------------------------------------------------------------------------

namespace {

// One line of the Inputs table for a block's provenance: its date, its age at the job's SOLVE
// (result.json's calibration_age), the method, the RMS, the version and the inputs; a provenance
// that does not parse is shown as it is, with the reason.
std::string provenance_line(const char* block, const json& provenance, const json& age) {
  try {
    const CalibrationProvenance p = parse_provenance(provenance, std::string(block) + ".provenance");
    std::string line = std::string(block) + ": calibrated " + p.utc_date;
    if (age.is_object() && age.contains("age_days") && age["age_days"].is_number_integer())
      line += " (" + std::to_string(age["age_days"].get<long long>()) + " days before the solve)";
    if (!p.method.empty()) line += ", method " + p.method;
    if (p.rms_px > 0) line += fmt(", RMS %.3f px", p.rms_px);
    if (!p.software_version.empty()) line += ", by " + p.software_version;
    if (!p.inputs.empty()) {
      line += ", from " + std::to_string(p.inputs.size()) + " file(s):";
      for (const ProvenanceInput& in : p.inputs) line += " " + in.file + " (sha256 " + in.sha256.substr(0, 12) + "...)";
    }
    return esc(line);
  } catch (const std::exception& e) {
    return esc(std::string(block) + ".provenance: " + provenance.dump() + " (" + e.what() + ")");
  }
}

}  // namespace

AlignmentReport make_alignment_report(const fs::path& job, const ReportOptions& options) {
  std::error_code ec;
  if (!fs::is_directory(job, ec)) throw std::runtime_error(job.string() + ": not a job directory");
  AlignmentReport report;
  const int tile_px = std::clamp(options.tile_px, 64, 800);

  // Required: the session and the result.
  const fs::path session_file = job / "session.json";
  const json session_doc = read_json_file(session_file);
  Session session;
  try {
    session = parse_session(session_doc);
  } catch (const std::exception& e) {
    throw std::runtime_error(session_file.string() + ": " + e.what());
  }
  const fs::path result_file = job / "result.json";
  const json result = read_json_file(result_file);
  ResultSummary summary;
  const std::string status = text(result, "status", "ok");
  const bool solved = status == "ok";
  if (solved) {
    try {
      summary = parse_result(result);
    } catch (const std::exception& e) {
      throw std::runtime_error(result_file.string() + ": " + e.what());
    }
  } else if (!result.is_object()) {
    throw std::runtime_error(result_file.string() + ": expected a cellalign.result/1 object");
  }
  // Optional companions.
  auto optional_json = [&](const char* name) -> json {
    const fs::path p = job / name;
    if (!fs::exists(p, ec)) return json();
    try {
      return read_json_file(p);
    } catch (const std::exception& e) {
      report.warnings.push_back(e.what());
      return json();
    }
  };
  const json job_doc = optional_json("job.json");
  const json job_config = optional_json("job_config.json");
  std::vector<json> events;
  if (fs::exists(job / "events.jsonl", ec)) {
    try {
      const std::string all = files::read_file_bounded(job / "events.jsonl", 16u << 20);
      std::size_t start = 0, bad = 0;
      while (start < all.size()) {
        std::size_t end = all.find('\n', start);
        if (end == std::string::npos) end = all.size();
        const std::string line = all.substr(start, end - start);
        start = end + 1;
        if (line.find_first_not_of(" \r\t") == std::string::npos) continue;
        try {
          events.push_back(parse_json_text(line));
        } catch (const std::exception&) {
          ++bad;
        }
      }
      if (bad > 0) report.warnings.push_back((job / "events.jsonl").string() + fmt(": %zu unreadable line(s) skipped", bad));
    } catch (const std::exception& e) {
      report.warnings.push_back(e.what());
    }
  }

  report.status = status;
  const std::string verdict = solved ? text(result, "verdict", "NONE") : "NONE";
  report.verdict = verdict == "OK" || verdict == "WARN" || verdict == "FAIL" ? verdict : "NONE";
  const bool rail_world = text(result, "frame") == "rail_world";
  const Transform base_from_workpiece = summary.base_from_workpiece;
  const json& res_obs = member(result, "observations");
  const json& job_block = member(result, "job").is_object() ? member(result, "job") : member(session_doc, "job");

  DetectionOptions detect_options;
  try {
    detect_options = detection_options_from_session(session);
  } catch (const std::exception& e) {
    report.warnings.push_back(session_file.string() + ": target block: " + e.what() + " (default ring used for the crops)");
    detect_options.camera = session.camera;
  }
  double expected_radius_px = 100;
  if (!detect_options.target.edge_radii_mm.empty() && detect_options.working_distance_mm > 0)
    expected_radius_px = *std::max_element(detect_options.target.edge_radii_mm.begin(), detect_options.target.edge_radii_mm.end()) *
                         session.camera.fx / detect_options.working_distance_mm;
  if (!std::isfinite(expected_radius_px) || expected_radius_px <= 0) expected_radius_px = 100;

  // Result per observation, by index.
  std::vector<const json*> result_of(session.observations.size(), nullptr);
  if (res_obs.is_array())
    for (const json& o : res_obs) {
      const double i = number(o, "index", -1);
      if (i >= 0 && i < static_cast<double>(result_of.size())) result_of[static_cast<std::size_t>(i)] = &o;
    }

  // Captures refused by the daemon: the CAPTURE events that did not answer OK.
  struct Refusal {
    std::string point, result, detail, frame;
  };
  std::vector<Refusal> refusals;
  for (const json& e : events) {
    if (text(e, "operation") != "CAPTURE" || text(e, "result") == "OK") continue;
    Refusal r{text(e, "point_number"), text(e, "result"), text(e, "detail"), ""};
    const std::size_t at = r.detail.find("(frame ");
    if (at != std::string::npos) {
      const std::size_t close = r.detail.find(')', at);
      if (close != std::string::npos) r.frame = r.detail.substr(at + 7, close - at - 7);
    }
    refusals.push_back(r);
  }

  const std::size_t total_tiles = session.observations.size() + refusals.size();
  std::vector<Tile> tiles;
  for (std::size_t k = 0; k < session.observations.size(); ++k) {
    const Observation& o = session.observations[k];
    const json* r = result_of[k];
    Tile t;
    t.observation = k;
    const std::string pid = o.point < session.points.size() ? session.points[o.point].id : "?";
    t.title = fmt("#%zu ", k + 1) + pid + (o.id ? " (" + *o.id + ")" : std::string());
    const bool used = r && member(*r, "used").is_boolean() && member(*r, "used").get<bool>();
    t.state = !r ? "rejected" : used ? "used" : "rejected";
    if (!r)
      t.why = solved ? "not in the result" : "no solution: " + text(result, "message");
    else if (!used)
      t.why = text(*r, "rejection", "rejected");
    if (used)
      ++report.used;
    else
      ++report.rejected;
    if (r) {
      const json& uv = member(*r, "residual_uv_px");
      const bool has_uv = uv.is_array() && uv.size() == 2 && uv[0].is_number() && uv[1].is_number();
      t.lines.push_back("residual " + num(number(*r, "residual_px"), 2) + " px" +
                        (has_uv ? " (du " + num(uv[0].get<double>(), 2) + ", dv " + num(uv[1].get<double>(), 2) + ")" : std::string()));
      t.lines.push_back("at the target " + num(number(*r, "ray_distance_mm"), 3) + " mm (ray distance)");
      t.lines.push_back("normalized " + num(number(*r, "normalized_residual"), 2) + " &sigma;, outlier test " +
                        num(number(*r, "outlier_test_sigma"), 2) + " &sigma;");
    }
    if (o.pixel) t.lines.push_back("centre " + num(o.pixel->x(), 2) + ", " + num(o.pixel->y(), 2) + " px");
    const double quality = number(o.detection, "quality");
    if (std::isfinite(quality))
      t.lines.push_back("quality " + num(quality, 3) + ", &sigma; " + num(number(o.detection, "sigma_px"), 3) + " px");
    if (solved) t.reprojected = reproject(session, o, base_from_workpiece, rail_world);
    // The crop.
    std::string frame_rel = o.image ? *o.image : std::string();
    if (frame_rel.empty() && job_doc.is_object() && member(job_doc, "captures").is_array() && k < job_doc["captures"].size())
      frame_rel = text(job_doc["captures"][k], "frame_file");
    if (!o.pixel) {
      t.image_note = "no detected centre";
    } else if (tiles.size() >= options.max_crops) {
      t.image_note = "crop left out (more than " + std::to_string(options.max_crops) + " captures)";
    } else if (const std::optional<fs::path> frame = inside_job(job, frame_rel); !frame) {
      t.image_note = frame_rel.empty() ? "no frame recorded" : "frame path outside the job directory: " + frame_rel;
    } else {
      try {
        CropInput in;
        in.detected = *o.pixel;
        in.camera = &session.camera;
        in.tile_px = tile_px;
        in.reprojected = t.reprojected;
        in.edges = edges_from_detection(o.detection);
        in.half_px = target_crop_half_px(in.edges.empty() ? expected_radius_px : in.edges.front().a);
        // The crop the daemon cut at capture time when it is there and holds what the tile shows
        // (small: no frame decoded), else the frame.
        std::optional<RecordedCrop> recorded = recorded_crop(job, o.detection);
        GreyImage image;
        if (recorded) {
          try {
            image = files::read_grey_image(recorded->file);
            if (!crop_holds_tile(*recorded, image, in)) recorded.reset();  // e.g. a centre moved by hole correction
          } catch (const std::exception&) {
            recorded.reset();  // a damaged crop: the frame has it all
          }
        }
        if (!recorded) {
          image = files::read_grey_image(*frame);
        } else {
          ++report.crops_at_capture;
          in.origin_x = recorded->x0;
          in.origin_y = recorded->y0;
        }
        in.image = &image;
        if (in.edges.empty() && options.redetect_edges && !recorded) {
          DetectionOptions d = detect_options;
          d.camera = session.camera;
          d.expected_px = *o.pixel;
          d.roi_radius_px = std::max(60.0, 2.0 * expected_radius_px);
          const DetectionReport dr = detect_target(image.view(), d);
          if (dr.ok())
            for (const Ellipse& e : dr.targets.front().edges) in.edges.push_back({e.centre, e.semi_major, e.semi_minor, e.angle_rad});
          if (!in.edges.empty()) in.half_px = target_crop_half_px(in.edges.front().a);
        }
        const cv::Mat crop = draw_crop(in);
        t.image_uri = encode_data_uri(crop, report.image_bytes);
        if (t.image_uri.empty()) t.image_note = "the crop could not be encoded";
        t.lines.push_back(fmt("crop %.0f px square, shown at %d px", 2 * in.half_px, tile_px));
      } catch (const std::exception& e) {
        t.image_note = e.what();
        report.warnings.push_back(e.what());
      }
    }
    tiles.push_back(std::move(t));
    if (options.progress) options.progress(tiles.size(), total_tiles);
  }
  for (const Refusal& r : refusals) {
    Tile t;
    t.refused_capture = true;
    t.state = "refused";
    t.title = "CAPTURE point " + r.point + ": " + r.result;
    t.why = r.detail;
    if (r.frame.empty()) {
      t.image_note = "no frame (refused before the image)";
    } else if (const std::optional<fs::path> frame = inside_job(job, r.frame); !frame) {
      t.image_note = "frame path outside the job directory";
    } else if (tiles.size() >= options.max_crops) {
      t.image_note = "image left out (size bound)";
    } else {
      try {
        t.image_uri = encode_data_uri(thumbnail(files::read_grey_image(*frame), tile_px), report.image_bytes);
        t.lines.push_back("whole frame " + esc(r.frame));
      } catch (const std::exception& e) {
        t.image_note = e.what();
      }
    }
    ++report.refused_captures;
    tiles.push_back(std::move(t));
    if (options.progress) options.progress(tiles.size(), total_tiles);
  }
  report.tiles = tiles.size();
  for (const Tile& t : tiles)
    if (!t.image_uri.empty()) ++report.crops;

  // ------------------------------------------------------------------------------- the page
  const std::string job_number = text(job_block, "job_number", "?");
  std::string h;
  h.reserve(64 * 1024 + report.image_bytes * 4 / 3);
  h += "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>cellalign alignment report, job " + esc(job_number) +
       "</title><style>" + kStyle + "</style></head><body>\n";
  h += "<h1>Alignment report &middot; job " + esc(job_number) + " (serial " + esc(text(job_block, "serial", "?")) + ")</h1>\n";
  h += "<div class=\"note\">" + esc(job.string()) + " &middot; generated " +
       esc(options.generated_at.empty() ? utc_now() : options.generated_at) + " &middot; cellalign " +
       esc(options.software_version.empty() ? "unknown" : options.software_version) + "</div>\n";

  // Verdict and why.
  h += "<h2>Verdict</h2>\n<p><span id=\"verdict\" class=\"verdict " + report.verdict + "\">" +
       (report.verdict == "NONE" ? std::string("NO SOLUTION") : report.verdict) + "</span> &nbsp;" + esc(text(result, "message")) + "</p>\n";
  const json& uncertainty = member(result, "uncertainty");
  const json& tol = member(result, "tolerances");
  if (solved) {
    struct Check {
      const char* what;
      double value, warn, fail;
      const char* unit;
      bool at_threshold;  // the count fails at the threshold, the figures above it (judge_result)
    };
    const Check checks[] = {
        {"predicted 3-sigma error over the locating points", number(uncertainty, "predicted_error_3sigma_mm"),
         number(tol, "warn_predicted_error_mm"), number(tol, "fail_predicted_error_mm"), "mm", false},
        {"reprojection RMS", number(result, "rms_px"), number(tol, "warn_rms_px"), number(tol, "fail_rms_px"), "px", false},
        {"rejected observations", static_cast<double>(report.rejected), number(tol, "warn_rejected"), number(tol, "fail_rejected"), "", true},
    };
    h += "<table id=\"checks\"><tr><th class=\"l\">check</th><th>value</th><th>WARN beyond</th><th>FAIL beyond</th><th class=\"l\">state</th></tr>";
    for (const Check& c : checks) {
      const auto beyond = [&](double limit) { return std::isfinite(limit) && (c.at_threshold ? c.value >= limit : c.value > limit); };
      const bool fail = !std::isfinite(c.value) || beyond(c.fail), warn = beyond(c.warn);
      const int decimals = c.unit[0] ? 3 : 0;
      h += std::string("<tr><td class=\"l\">") + c.what + "</td><td>" + num(c.value, decimals) + " " + c.unit + "</td><td>" +
           num(c.warn, decimals) + "</td><td>" + num(c.fail, decimals) + "</td><td class=\"l\">" +
           (fail ? "<b>FAIL</b>" : warn ? "<b class=\"warn\">WARN</b>" : "ok") + "</td></tr>";
    }
    // Checks beyond the table's figures that turned the verdict (calibration age): their reasons.
    if (member(result, "warnings").is_array())
      for (const json& w : member(result, "warnings"))
        if (w.is_string())
          h += "<tr><td class=\"l\" colspan=\"4\">" + esc(w.get<std::string>()) + "</td><td class=\"l\"><b class=\"warn\">WARN</b></td></tr>";
    h += "</table>\n";
    const bool consistent = !member(uncertainty, "noise_model_consistent").is_boolean() || member(uncertainty, "noise_model_consistent").get<bool>();
    h += "<p class=\"note\">Fit against the noise model: chi&sup2;/dof " + num(number(uncertainty, "variance_factor"), 2) + " (" +
         esc(text(uncertainty, "dof", "?")) + " dof)" +
         (consistent ? std::string(", consistent.") : std::string(", <b class=\"warn\">residuals larger than the noise model allows</b>")) +
         (member(uncertainty, "covariance_inflated").is_boolean() && member(uncertainty, "covariance_inflated").get<bool>()
              ? " The uncertainty below was scaled up accordingly."
              : "") +
         " Method " + esc(text(result, "method", "?")) + ", " + fmt("%zu used, %zu rejected", report.used, report.rejected) +
         (report.refused_captures ? fmt(", %zu capture(s) refused by the daemon", report.refused_captures) : std::string()) + ".</p>\n";
    const json& g = member(result, "guidance");
    if (g.is_object())
      h += "<p id=\"guidance\">Guidance: one more image of <b>" + esc(text(g, "image_again")) + "</b> would lower the predicted error most: " +
           num(number(g, "predicted_error_now_mm"), 3) + " &rarr; " + num(number(g, "predicted_error_after_mm"), 3) + " mm.</p>\n";
    const double worst = number(result, "worst_observation", -1);
    if (worst >= 0) h += fmt("<p class=\"note\">Observation that disagrees most: #%.0f.</p>\n", worst + 1);
  }

  // Result frame.
  if (solved) {
    const KukaPose& k = summary.base_from_workpiece_kuka;
    const json& s = member(uncertainty, "sigma_kuka");
    const std::string frame_name = rail_world ? "world_from_workpiece (rail world frame)" : "base_from_workpiece";
    h += "<h2>Result frame: " + frame_name + "</h2>\n";
    h += "<table id=\"result-frame\" data-x=\"" + exact(k.x) + "\" data-y=\"" + exact(k.y) + "\" data-z=\"" + exact(k.z) + "\" data-a=\"" +
         exact(k.a) + "\" data-b=\"" + exact(k.b) + "\" data-c=\"" + exact(k.c) + "\">";
    h += "<tr><th></th><th>X mm</th><th>Y mm</th><th>Z mm</th><th>A deg</th><th>B deg</th><th>C deg</th></tr>";
    h += "<tr><th class=\"l\">KUKA frame</th><td>" + num(k.x, 3) + "</td><td>" + num(k.y, 3) + "</td><td>" + num(k.z, 3) + "</td><td>" +
         num(k.a, 4) + "</td><td>" + num(k.b, 4) + "</td><td>" + num(k.c, 4) + "</td></tr>";
    h += "<tr><th class=\"l\">1 sigma</th><td>" + num(number(s, "x"), 3) + "</td><td>" + num(number(s, "y"), 3) + "</td><td>" +
         num(number(s, "z"), 3) + "</td><td>" + num(number(s, "a"), 4) + "</td><td>" + num(number(s, "b"), 4) + "</td><td>" +
         num(number(s, "c"), 4) + "</td></tr></table>\n";
    h += "<p class=\"note\">As a 4x4 matrix (p_base = base_from_workpiece &middot; p_workpiece, mm):</p>" +
         matrix_table(base_from_workpiece.matrix(), "result-matrix") + "\n";
    h += fmt("<p class=\"note\">Reprojection RMS %.3f px.</p>\n", summary.rms_px);
  }

  // Predicted error per point.
  std::vector<ViewPoint> view;
  const Eigen::Matrix3d r_bw = base_from_workpiece.rotation();
  auto point_rows = [&](const json& list, bool interest) {
    std::string rows;
    if (!list.is_array()) return rows;
    for (const json& p : list) {
      ViewPoint v;
      v.id = text(p, "id", "?");
      v.interest = interest;
      v.three_sigma = number(p, "predicted_error_3sigma_mm");
      const std::optional<Eigen::Vector3d> w = vec3(member(p, "workpiece_xyz"));
      const std::optional<Eigen::Vector3d> b = vec3(member(p, "base_xyz"));
      if (const std::optional<Eigen::Matrix3d> c = mat3(member(p, "covariance_mm2")))
        v.covariance_workpiece = r_bw.transpose() * *c * r_bw;  // the result gives it in the base frame
      if (w) {
        v.workpiece = *w;
        view.push_back(v);
      }
      rows += "<tr><td class=\"l\">" + esc(v.id) + (interest ? " (point of interest)" : "") + "</td><td>" +
              (w ? num((*w)(0), 1) + ", " + num((*w)(1), 1) + ", " + num((*w)(2), 1) : "&ndash;") + "</td><td>" +
              (b ? num((*b)(0), 1) + ", " + num((*b)(1), 1) + ", " + num((*b)(2), 1) : "&ndash;") + "</td><td>" +
              num(number(p, "sigma_mm"), 3) + "</td><td><b>" + num(v.three_sigma, 3) + "</b></td><td>" +
              (interest ? std::string("&ndash;") : esc(text(p, "observations_used", "?"))) + "</td></tr>";
    }
    return rows;
  };
  if (solved) {
    h += "<h2>Predicted error</h2>\n<table id=\"point-errors\"><tr><th class=\"l\">point</th><th>workpiece x, y, z mm</th>"
         "<th>base x, y, z mm</th><th>&sigma; mm (RMS)</th><th>3&sigma; mm</th><th>images used</th></tr>";
    h += point_rows(member(result, "points"), false);
    h += point_rows(member(result, "points_of_interest"), true);
    h += "</table>\n";
    std::string caption;
    const std::string svg = top_view(view, caption);
    h += "<h2>Top view of the workpiece points</h2>\n" + svg + "\n<p class=\"note\">" + esc(caption) + "</p>\n";
    h += "<h2>Residuals per observation</h2>\n" + residual_chart(res_obs, number(uncertainty, "inlier_threshold_sigma")) + "\n";
    h += "<p class=\"note\">Top: distance between the detected centre and the solved point projected into the image. "
         "Bottom: the same residual tested against the fit made without that observation; an observation above the dashed "
         "line is rejected as an outlier. Hover a bar for its numbers.</p>\n";
  }

  // Tiles.
  h += fmt("<h2>Captures (%zu)</h2>\n", tiles.size());
  h += "<p class=\"key note\"><span>red cross: detected centre</span><span>green circle and x: the solved point projected "
       "through the camera model</span><span>orange: fitted target edges</span><span>cyan line: the residual</span><span>inset: the centre "
       "magnified (factor relative to the crop)</span></p>\n";
  h += "<div class=\"tiles\">\n";
  for (const Tile& t : tiles) {
    h += "<div class=\"tile " + t.state + "\"" +
         (t.refused_capture ? std::string(" data-refused=\"1\"") : " data-observation=\"" + std::to_string(t.observation) + "\"") +
         (t.reprojected ? " data-reprojected=\"" + exact(t.reprojected->x()) + " " + exact(t.reprojected->y()) + "\"" : std::string()) + ">";
    h += "<div class=\"t\">" + esc(t.title) + " &middot; " + (t.state == "used" ? "used" : t.state == "refused" ? "REFUSED" : "REJECTED") + "</div>";
    if (!t.image_uri.empty())
      h += "<img alt=\"crop\" src=\"" + t.image_uri + "\">";
    else
      h += "<div class=\"noimg\">" + esc(t.image_note) + "</div>";
    if (!t.why.empty()) h += "<div class=\"why\">" + esc(t.why) + "</div>";
    for (const std::string& l : t.lines) h += "<div>" + l + "</div>";  // lines hold escaped text and entities
    h += "</div>\n";
  }
  h += "</div>\n";

  // Inputs.
  h += "<h2>Inputs</h2>\n<table id=\"inputs\">";
  auto row = [&](const std::string& k, const std::string& v) { h += "<tr><th class=\"l\">" + k + "</th><td class=\"l\">" + v + "</td></tr>"; };
  const CameraModel& c = session.camera;
  row("camera", fmt("%d x %d px, fx %.3f fy %.3f, cx %.3f cy %.3f, skew %.3f; k1 %.5g k2 %.5g p1 %.5g p2 %.5g k3 %.5g", c.width, c.height,
                    c.fx, c.fy, c.cx, c.cy, c.skew, c.k1, c.k2, c.p1, c.p2, c.k3));
  row(session.hand_eye_as_flange_from_camera ? "hand-eye (given as flange_from_camera; shown camera_from_flange)" : "hand-eye camera_from_flange",
      matrix_table(session.camera_from_flange.matrix(), ""));
  row("target", esc(member(session_doc, "target").is_null() ? std::string("default ring, edges 3, 2, 1 mm") : member(session_doc, "target").dump()));
  // Calibration metadata: whatever the cell's blocks carry beyond the model (file names, dates).
  std::string calib;
  for (const char* block : {"camera", "hand_eye"}) {
    const json& b = member(session_doc, block);
    if (!b.is_object()) continue;
    for (auto it = b.begin(); it != b.end(); ++it) {
      static const char* const model_keys[] = {"width", "height", "fx", "fy", "skew", "cx", "cy", "distortion", "camera_from_flange", "flange_from_camera"};
      if (std::find_if(std::begin(model_keys), std::end(model_keys), [&](const char* m) { return it.key() == m; }) != std::end(model_keys)) continue;
      if (it.key() == "provenance") {
        calib += provenance_line(block, *it, member(member(result, "calibration_age"), block)) + "<br>";
        continue;
      }
      calib += esc(std::string(block) + "." + it.key() + ": " + (it->is_string() ? it->get<std::string>() : it->dump())) + "<br>";
    }
  }
  for (const char* key : {"calibration", "calibrations"})
    if (!member(session_doc, key).is_null()) calib += esc(std::string(key) + ": " + member(session_doc, key).dump()) + "<br>";
  row("calibration files and dates", calib.empty() ? std::string("not recorded in the job (the cell's camera and hand_eye blocks carry no metadata)") : calib);
  if (job_config.is_object() && member(job_config, "cell_file").is_string()) row("cell file", esc(text(job_config, "cell_file")));
  row("config digest", esc(text(job_block, "config_digest", "unknown")) + " (FNV-1a 64 of the configuration file)");
  if (job_config.is_object()) {
    const json& rl = member(job_config, "robot_link");
    row("robot link", esc(text(rl, "driver", "rsi")) + (member(rl, "flange_from_tool").is_object() ? ", TOOL " + esc(member(rl, "flange_from_tool").dump()) : "") +
                          (member(rl, "world_from_base").is_object() ? ", BASE " + esc(member(rl, "world_from_base").dump()) : ""));
    row("camera link", esc(text(member(job_config, "camera_link"), "driver", "aravis")) + " " + esc(text(member(job_config, "camera_link"), "camera")));
    const json& sv = member(job_config, "solver");
    row("solver", esc(sv.is_null() ? std::string("defaults") : sv.dump()));
    row("tolerances", esc(tol.is_null() ? text(job_config, "tolerances", "defaults") : tol.dump()));
  }
  row("software version", esc(options.software_version.empty() ? "unknown" : options.software_version));
  const json& stats = member(result, "stats");
  if (stats.is_object()) row("solve", esc(stats.dump()));
  h += "</table>\n";

  // Command log.
  if (!events.empty()) {
    h += fmt("<h2>Command log (%zu)</h2>\n<details><summary>events.jsonl</summary><table id=\"events\">", events.size());
    h += "<tr><th>#</th><th class=\"l\">command</th><th>point</th><th class=\"l\">result</th><th class=\"l\">detail</th></tr>";
    std::size_t n = 0;
    for (const json& e : events) {
      if (++n > 2000) break;
      h += "<tr><td>" + esc(text(e, "request_id")) + "</td><td class=\"l\">" + esc(text(e, "operation")) + "</td><td>" +
           esc(text(e, "point_number")) + "</td><td class=\"l\">" + esc(text(e, "result")) + "</td><td class=\"l\">" +
           esc(text(e, "detail")) + "</td></tr>";
    }
    h += "</table></details>\n";
  }
  if (!report.warnings.empty()) {
    h += "<h2>Notes</h2><ul class=\"warn\">";
    for (const std::string& w : report.warnings) h += "<li>" + esc(w) + "</li>";
    h += "</ul>\n";
  }
  h += "</body></html>\n";
  report.html = std::move(h);
  return report;
}

std::string alignment_report_html(const fs::path& job_directory, const ReportOptions& options) {
  return make_alignment_report(job_directory, options).html;
}

std::string write_alignment_report(const fs::path& job_directory, const ReportOptions& options) noexcept {
  try {
    const AlignmentReport r = make_alignment_report(job_directory, options);
    return files::try_write_file_atomic(job_directory / "report.html", r.html);
  } catch (const std::exception& e) {
    return std::string("alignment report: ") + e.what();
  } catch (...) {
    return "alignment report: unknown error";
  }
}

}  // namespace cellalign::daemon
