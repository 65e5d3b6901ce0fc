// Detector bench: centre error (RMS / max per tilt bin) of our detector against OpenCV baselines
// (adaptive threshold + contour + cv::fitEllipse; cv::SimpleBlobDetector) on the same rendered
// frames, false detections on frames with distractors only, and the median time per full frame.
//
// Usage: bench_detection [--per-bin N=8] [--distractors N=100] [--repeats N=1] [--normal-error-deg D=2]
//                        [--kinds ring,hole] [--good N=0] [--pairs N=0] [--no-baselines]
//                        [--verbose (one line per frame; holes also with the exact normal)]
//                        [--ablate (verbose, and each hole frame again without light gradient, texture, noise)]
// Bars (exit 1 when one fails, the list printed at the end): in each tilt bin, ring RMS <= 0.02
// px, hole RMS <= 0.04 px, no good target refused, per-axis RMS over the mean reported sigma
// within 0.67..1.5; 0 false detections as a ring and as a hole on the distractor frames.
// --no-baselines skips the OpenCV baselines and our uncorrected centre (their columns show -).
// --pairs N: N frames of each kind with a second target of the same kind in view, 8 to 30 mm
// away on the plate (a second hole is a dark disc of the hole's size, without a bore wall):
// every one should be refused as several_targets.
// --good N: N more frames of each kind, drawn over the whole range the detector must accept
// (distance 215..225 mm, tilt 0..30 deg in any direction, anywhere in the frame, blur 0.5..2 px,
// noise 0..5 grey, uneven light), counting the good targets refused, by reason (issue: <= 1 %).
// Holes get the plane normal rotated by exactly D degrees about a random axis (the daemon knows
// it from the robot pose and a first solve, to about that).
#include "cellalign/detection.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <optional>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "../unit/ordered_draws.hpp"

using namespace cellalign;

namespace {

struct Acc {
  double sum2 = 0, max = 0, sigma_sum = 0;
  int n = 0, missed = 0;
  void add(double e, double sigma = 0) {
    sum2 += e * e;
    max = std::max(max, e);
    sigma_sum += sigma;
    ++n;
  }
  double rms() const { return n ? std::sqrt(sum2 / n) : 0.0; }
  // Per-axis RMS error over the mean reported sigma (sigma_px is per axis): 1 when honest.
  double sigma_ratio() const { return n && sigma_sum > 0 ? std::sqrt(sum2 / (2.0 * n)) / (sigma_sum / n) : 0.0; }
  std::string str() const {
    char b[96];
    if (n == 0)
      std::snprintf(b, sizeof b, "%8s %8s %4d", "-", "-", missed);
    else
      std::snprintf(b, sizeof b, "%8.4f %8.4f %4d", std::sqrt(sum2 / n), max, missed);
    return b;
  }
};

// The true normal n tilted by exactly `deg` about a random axis perpendicular to it: what the
// daemon knows from the robot pose and a first solve, to about 2 degrees.
Eigen::Vector3d normal_off_by(const Eigen::Vector3d& n, double deg, std::mt19937_64& rng) {
  std::uniform_real_distribution<double> U(0, 1);
  // Drawn z, y, x: the order the bench drew them in before this helper (its tables are in docs).
  const double z = U(rng) - 0.5, y = U(rng) - 0.5, x = U(rng) - 0.5;
  const Eigen::Vector3d axis = n.cross(Eigen::Vector3d(x, y, z)).normalized();
  return Eigen::AngleAxisd(deg * 3.14159265358979 / 180, axis) * n;
}

cv::Mat mat_of(const GreyImage& img) {
  // The bench renders Mono8; OpenCV's Mat wants a non-const pointer but nothing writes to it.
  return cv::Mat(img.height, img.width, CV_8UC1, const_cast<std::uint8_t*>(img.pixels.data()),
                 static_cast<std::size_t>(img.width));
}

// Baseline 1, the textbook pipeline: local (adaptive mean) threshold, outer contours, the contour
// whose area matches the expected outer disc (size tolerance, up to 35 degrees of tilt), and the
// centre of cv::fitEllipse on it. No perspective correction.
std::optional<Eigen::Vector2d> baseline_contour(const GreyImage& img, double expected_r) {
  const cv::Mat m = mat_of(img);
  cv::Mat bin;
  const int block = (static_cast<int>(4 * expected_r) | 1);
  cv::adaptiveThreshold(m, bin, 255, cv::ADAPTIVE_THRESH_MEAN_C, cv::THRESH_BINARY_INV, block, 15);
  std::vector<std::vector<cv::Point>> contours;
  cv::findContours(bin, contours, cv::RETR_EXTERNAL, cv::CHAIN_APPROX_NONE);
  const double amin = 3.14159265 * expected_r * expected_r * 0.65 * 0.65 * 0.8, amax = 3.14159265 * expected_r * expected_r * 1.35 * 1.35;
  std::optional<Eigen::Vector2d> best;
  double best_score = 1e9;
  for (const auto& c : contours) {
    if (c.size() < 20) continue;
    const double area = cv::contourArea(c);
    if (area < amin || area > amax) continue;
    const cv::Rect br = cv::boundingRect(c);
    if (br.x <= 0 || br.y <= 0 || br.x + br.width >= m.cols || br.y + br.height >= m.rows) continue;
    const cv::RotatedRect e = cv::fitEllipse(c);
    const double w = static_cast<double>(e.size.width), h = static_cast<double>(e.size.height);
    const double a = 0.5 * std::max(w, h), b = 0.5 * std::min(w, h);
    if (!(b > 0) || b / a < 0.75 || area / (3.14159265 * a * b) < 0.85) continue;  // not an ellipse
    const double score = std::abs(a / expected_r - 1);
    if (score < best_score) {
      best_score = score;
      best = Eigen::Vector2d(static_cast<double>(e.center.x), static_cast<double>(e.center.y));
    }
  }
  return best;
}

// Baseline 2: cv::SimpleBlobDetector (multi-threshold dark blobs, centres of the components
// stable over the thresholds) with the area limits raised to the target's size; the blob whose
// size matches best.
std::optional<Eigen::Vector2d> baseline_blob(const GreyImage& img, double expected_r) {
  cv::SimpleBlobDetector::Params p;
  p.blobColor = 0;
  p.filterByArea = true;
  p.minArea = static_cast<float>(3.14159265 * expected_r * expected_r * 0.65 * 0.65 * 0.8);
  p.maxArea = static_cast<float>(3.14159265 * expected_r * expected_r * 1.35 * 1.35);
  p.filterByCircularity = false;
  p.filterByConvexity = true;
  p.minConvexity = 0.9F;
  p.filterByInertia = true;
  p.minInertiaRatio = 0.6F;  // cos^2 of ~40 degrees of tilt
  p.minDistBetweenBlobs = static_cast<float>(expected_r);
  const cv::Ptr<cv::SimpleBlobDetector> det = cv::SimpleBlobDetector::create(p);
  std::vector<cv::KeyPoint> kps;
  det->detect(mat_of(img), kps);
  std::optional<Eigen::Vector2d> best;
  double best_score = 1e9;
  for (const cv::KeyPoint& k : kps) {
    const double score = std::abs(0.5 * static_cast<double>(k.size) / expected_r - 1);
    if (score < best_score) {
      best_score = score;
      best = Eigen::Vector2d(static_cast<double>(k.pt.x), static_cast<double>(k.pt.y));
    }
  }
  return best;
}

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

}  // namespace

// Part markings as distractors: text drawn with a small stroke font (each glyph a few polylines
// on a 4 x 6 grid, O and 0 as ellipses, the size of a hole or a ring), as scratches in the
// target frame, mm.
const char* glyph_strokes(char c) {
  switch (c) {
    case 'A': return "0,0 2,6 4,0|1,3 3,3";
    case 'B': return "0,0 0,6 3,6 4,5 3,3 0,3|3,3 4,2 3,0 0,0";
    case 'D': return "0,0 0,6 2.5,6 4,4.5 4,1.5 2.5,0 0,0";
    case 'E': return "4,0 0,0 0,6 4,6|0,3 3,3";
    case 'H': return "0,0 0,6|4,0 4,6|0,3 4,3";
    case 'L': return "0,6 0,0 4,0";
    case 'N': return "0,0 0,6 4,0 4,6";
    case 'P': return "0,0 0,6 3,6 4,5 4,4 3,3 0,3";
    case 'R': return "0,0 0,6 3,6 4,5 4,4 3,3 0,3|2,3 4,0";
    case 'S': return "4,5 3,6 1,6 0,5 0,4 1,3 3,3 4,2 4,1 3,0 1,0 0,1";
    case 'T': return "0,6 4,6|2,6 2,0";
    case 'X': return "0,0 4,6|0,6 4,0";
    case '1': return "1,5 2,6 2,0|1,0 3,0";
    case '2': return "0,5 1,6 3,6 4,5 4,4 0,0 4,0";
    case '3': return "0,6 4,6 2,3.5 3,3.5 4,2.5 4,1 3,0 1,0 0,1";
    case '4': return "3,0 3,6 0,2 4,2";
    case '5': return "4,6 0,6 0,3.5 3,3.5 4,2.5 4,1 3,0 0,0";
    case '7': return "0,6 4,6 1.5,0";
    case '8': return "1,3 0,4 0,5 1,6 3,6 4,5 4,4 3,3 1,3 0,2 0,1 1,0 3,0 4,1 4,2 3,3";
    case '-': return "0.5,3 3.5,3";
    case '/': return "0,0 4,6";
    default: return "";
  }
}

void add_text(RenderScene& scene, const std::string& text, Eigen::Vector2d origin, double height_mm, double angle_rad,
              double stroke_mm, double grey) {
  const double unit = height_mm / 6.0;
  const Eigen::Rotation2Dd rot(angle_rad);
  auto to_plate = [&](double gx, double gy, double pen) { return Eigen::Vector2d(origin + rot * (unit * Eigen::Vector2d(pen + gx, gy))); };
  auto stroke = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
    RenderScene::Scratch sc;
    sc.x0 = a.x();
    sc.y0 = a.y();
    sc.x1 = b.x();
    sc.y1 = b.y();
    sc.width = stroke_mm;
    sc.grey = grey;
    scene.scratches.push_back(sc);
  };
  double pen = 0;
  for (char c : text) {
    if (c == 'O' || c == '0') {
      for (int k = 0; k < 20; ++k) {
        const double a0 = 2 * 3.14159265358979 * k / 20, a1 = 2 * 3.14159265358979 * (k + 1) / 20;
        stroke(to_plate(2 + 2 * std::cos(a0), 3 + 3 * std::sin(a0), pen), to_plate(2 + 2 * std::cos(a1), 3 + 3 * std::sin(a1), pen));
      }
    } else {
      std::string g = glyph_strokes(c);
      std::size_t start = 0;
      while (start < g.size()) {
        const std::size_t bar = g.find('|', start);
        const std::string line = g.substr(start, bar == std::string::npos ? std::string::npos : bar - start);
        std::vector<Eigen::Vector2d> pts;
        std::size_t q = 0;
        while (q < line.size()) {
          const std::size_t sp = line.find(' ', q);
          const std::string xy = line.substr(q, sp == std::string::npos ? std::string::npos : sp - q);
          const std::size_t comma = xy.find(',');
          pts.push_back(to_plate(std::stod(xy.substr(0, comma)), std::stod(xy.substr(comma + 1)), pen));
          q = sp == std::string::npos ? line.size() : sp + 1;
        }
        for (std::size_t k = 1; k < pts.size(); ++k) stroke(pts[k - 1], pts[k]);
        start = bar == std::string::npos ? g.size() : bar + 1;
      }
    }
    pen += 6.0;
  }
}


// The detector's bars (issue 16): each bin of each kind, and the distractor sets.
constexpr double kRingRmsBarPx = 0.02;
constexpr double kHoleRmsBarPx = 0.04;
constexpr double kSigmaRatioLow = 0.67;
constexpr double kSigmaRatioHigh = 1.5;

// Pass/fail lines printed after the tables; the exit status is 1 when one failed.
struct Bars {
  std::vector<std::pair<bool, std::string>> lines;
  void add(bool pass, const std::string& what) { lines.emplace_back(pass, what); }
  int report() const {
    int failed = 0;
    std::printf("\nBars:\n");
    for (const auto& [pass, what] : lines) {
      std::printf("  [%s] %s\n", pass ? "PASS" : "FAIL", what.c_str());
      failed += pass ? 0 : 1;
    }
    std::printf("%d of %zu bars failed\n", failed, lines.size());
    return failed == 0 ? 0 : 1;
  }
};

struct FalseDetections {
  int ours = 0, contour = 0, blob = 0;
};

// Frames with no target and distractors only, looked for as a ring (ring = true) or a hole: 4
// discs too small or too large, 3 scratches, one or two lines of part-marking text.
FalseDetections false_detections(bool ring, int frames, bool baselines, std::mt19937_64& rng) {
  std::uniform_real_distribution<double> U(0, 1);
  FalseDetections out;
  for (int i = 0; i < frames; ++i) {
    const double tilt = 15 * U(rng), rotation = 360 * U(rng);
    const auto seed = static_cast<std::uint64_t>((ring ? 6000 : 5000) + i);
    RenderScene scene = ring ? paper_ring_scene(220, tilt, rotation, Eigen::Vector2d(1200, 1000), seed)
                             : paper_hole_scene(220, tilt, rotation, Eigen::Vector2d(1200, 1000), seed);
    scene.draw_target = false;
    for (int k = 0; k < 4; ++k) {
      RenderScene::Circle ci;
      ci.x = -25 + 50 * U(rng);
      ci.y = -20 + 40 * U(rng);
      ci.radius = U(rng) < 0.5 ? 1.0 + 0.6 * U(rng) : 3.6 + 2 * U(rng);  // too small or too large
      ci.grey = U(rng) < 0.5 ? 40 : 220;
      scene.distractor_circles.push_back(ci);
    }
    for (int k = 0; k < 3; ++k) {
      RenderScene::Scratch sc;
      sc.x0 = -30 + 60 * U(rng);
      sc.y0 = -25 + 50 * U(rng);
      sc.x1 = sc.x0 + 20 * (U(rng) - 0.5);
      sc.y1 = sc.y0 + 20 * (U(rng) - 0.5);
      sc.width = 0.05 + 0.3 * U(rng);
      scene.scratches.push_back(sc);
    }
    // Part markings: one or two lines of text, 2 to 8 mm high (an O as large as the hole), dark
    // ink or light etching, any orientation.
    static const char* const kMarkings[] = {"P/N A320-5741", "LOT 0815", "SN 20461 RH", "D8-1073 O", "HOLE 05", "X-TRA 7"};
    const int lines = 1 + static_cast<int>(2 * U(rng));
    for (int k = 0; k < lines; ++k) {
      const std::string text = kMarkings[static_cast<std::size_t>(6 * U(rng)) % 6];
      // Drawn last argument first: ordered_draws.hpp says why.
      const int grey = U(rng) < 0.7 ? 40 : 220;
      const double contrast = 0.15 + 0.45 * U(rng);
      const double angle = 2 * 3.14159265358979 * U(rng);
      const double height_mm = 2 + 6 * U(rng);
      const Eigen::Vector2d at = cellalign::test::draw2(U, rng);
      add_text(scene, text, Eigen::Vector2d(-30 + 40 * at.x(), -22 + 44 * at.y()), height_mm, angle, contrast, grey);
    }
    const RenderedFrame f = render_frame(scene);
    DetectionOptions o;
    o.camera = scene.camera;
    o.target = scene.target;
    if (detect_target(f.image.view(), o).ok()) ++out.ours;
    if (!baselines) continue;
    const double expected_r = scene.camera.fx * scene.target.edge_radii_mm[0] / 220.0;
    if (baseline_contour(f.image, expected_r)) ++out.contour;
    if (baseline_blob(f.image, expected_r)) ++out.blob;
  }
  return out;
}

// --ablate: the same hole frame rendered again without one of what a clean render leaves out
// (uneven light, texture, noise), each detected with the exact normal, so that a frame's error
// can be traced to the part of the scene the detector's model does not describe.
void print_ablation(const RenderScene& scene, const DetectionOptions& exact) {
  struct Variant { const char* name; RenderScene scene; };
  std::vector<Variant> variants;
  variants.push_back({"no light gradient", scene});
  variants.back().scene.light_gradient = 0;
  variants.push_back({"no texture", scene});
  variants.back().scene.texture = false;
  variants.push_back({"no noise", scene});
  variants.back().scene.noise_grey = 0;
  variants.push_back({"clean", scene});
  variants.back().scene.light_gradient = 0;
  variants.back().scene.texture = false;
  variants.back().scene.noise_grey = 0;
  variants.push_back({"clean, blur 0.5 px", variants.back().scene});
  variants.back().scene.blur_sigma_px = 0.5;
  variants.push_back({"clean, 16-fold supersampling", variants[variants.size() - 2].scene});
  variants.back().scene.supersample = 16;
  for (const Variant& v : variants) {
    const RenderedFrame f = render_frame(v.scene);
    const DetectionReport r = detect_target(f.image.view(), exact);
    if (r.ok()) std::printf("\n      %s: error %.4f px", v.name, (r.targets[0].centre_px - f.true_centre_px).norm());
    else std::printf("\n      %s: refused (%s)", v.name, to_string(r.status));
  }
}

int main(int argc, char** argv) {
  int per_bin = 8, distractor_frames = 100, repeats = 1, good_frames = 0, pair_frames = 0;
  double normal_error_deg = 2.0;
  bool rings = true, holes = true, verbose = false, baselines = true, ablate = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const bool has = i + 1 < argc;
    if (a == "--per-bin" && has) per_bin = std::max(1, std::atoi(argv[++i]));
    else if (a == "--distractors" && has) distractor_frames = std::max(0, std::atoi(argv[++i]));
    else if (a == "--repeats" && has) repeats = std::max(1, std::atoi(argv[++i]));
    else if (a == "--good" && has) good_frames = std::max(0, std::atoi(argv[++i]));
    else if (a == "--pairs" && has) pair_frames = std::max(0, std::atoi(argv[++i]));
    else if (a == "--normal-error-deg" && has) normal_error_deg = std::atof(argv[++i]);
    else if (a == "--verbose") verbose = true;
    else if (a == "--ablate") verbose = ablate = true;
    else if (a == "--no-baselines") baselines = false;
    else if (a == "--kinds" && has) {
      const std::string k = argv[++i];
      rings = k.find("ring") != std::string::npos;
      holes = k.find("hole") != std::string::npos;
    } else {
      std::fprintf(stderr, "usage: bench_detection [--per-bin N=8] [--distractors N=100] [--repeats N=1] "
                           "[--normal-error-deg D=2] [--kinds ring,hole] [--good N=0] [--pairs N=0] [--no-baselines] [--verbose] [--ablate]\n");
      return 2;
    }
  }
  std::mt19937_64 rng(42);
  std::uniform_real_distribution<double> U(0, 1);
  std::vector<double> times;
  std::printf("Centre error in px (RMS, max, misses) on rendered frames, %d per bin, blur 0.5..2 px, noise 0..5 grey\n",
              per_bin);
  std::printf("%-5s %-8s | %-23s | %-6s | %-23s | %-23s | %-23s\n", "kind", "tilt", "ours", "sigma", "ours, no correction",
              "contour + fitEllipse", "SimpleBlobDetector");
  Bars bars;
  for (int kind = 0; kind < 2; ++kind) {
    if ((kind == 0 && !rings) || (kind == 1 && !holes)) continue;
    for (int bin = 0; bin < 3; ++bin) {
      Acc ours, raw, cont, base;
      for (int i = 0; i < per_bin; ++i) {
        const double tilt = 10.0 * bin + 10.0 * U(rng);
        const Eigen::Vector2d drawn_c = cellalign::test::draw2(U, rng);
        const Eigen::Vector2d c(250 + drawn_c.x() * 1950, 250 + drawn_c.y() * 1550);
        const auto seed = static_cast<std::uint64_t>(1000 * kind + 100 * bin + i + 1);
        RenderScene scene = kind == 0 ? paper_ring_scene(220, tilt, 360 * U(rng), c, seed)
                                      : paper_hole_scene(220, tilt, 360 * U(rng), c, seed);
        scene.blur_sigma_px = 0.5 + 1.5 * U(rng);
        scene.noise_grey = 5 * U(rng);
        const RenderedFrame f = render_frame(scene);
        DetectionOptions o;
        o.camera = scene.camera;
        o.target = scene.target;
        if (kind == 1) {
          o.plane_normal_camera = normal_off_by(plane_normal_in_camera(scene), normal_error_deg, rng);
        }
        DetectionReport r;
        double best = 1e30;
        for (int k = 0; k < repeats; ++k) {
          const double t0 = now_ms();
          r = detect_target(f.image.view(), o);
          best = std::min(best, now_ms() - t0);
        }
        times.push_back(best);
        if (r.ok()) ours.add((r.targets[0].centre_px - f.true_centre_px).norm(), r.targets[0].sigma_px); else ++ours.missed;
        if (verbose && r.ok()) {
          std::printf("  %s tilt %.1f at %.0f,%.0f blur %.2f noise %.1f: error %.4f px, sigma %.4f px, %zu edge points", kind == 0 ? "ring" : "hole", tilt, c.x(), c.y(),
                      scene.blur_sigma_px, scene.noise_grey, (r.targets[0].centre_px - f.true_centre_px).norm(), r.targets[0].sigma_px,
                      r.targets[0].edge_points_px.size());
          if (kind == 1) {  // beside it, the same frame with the exact plane normal
            DetectionOptions exact = o;
            exact.plane_normal_camera = plane_normal_in_camera(scene);
            const DetectionReport re = detect_target(f.image.view(), exact);
            if (re.ok()) std::printf("; exact normal: error %.4f px, sigma %.4f px", (re.targets[0].centre_px - f.true_centre_px).norm(), re.targets[0].sigma_px);
            if (ablate) print_ablation(scene, exact);
          }
          std::printf("\n");
        }
        if (!baselines) continue;
        o.plane_normal_camera.reset();
        if (kind == 0) o.target.edge_radii_mm = {o.target.edge_radii_mm[0]};  // one edge: no ring correction
        const DetectionReport r0 = detect_target(f.image.view(), o);
        if (r0.ok()) raw.add((r0.targets[0].centre_px - f.true_centre_px).norm()); else ++raw.missed;
        const double er = scene.camera.fx * scene.target.edge_radii_mm[0] / 220.0;
        const auto ce = baseline_contour(f.image, er);
        if (ce) cont.add((*ce - f.true_centre_px).norm()); else ++cont.missed;
        const auto b = baseline_blob(f.image, er);
        if (b) base.add((*b - f.true_centre_px).norm()); else ++base.missed;
      }
      char tilt_s[16];
      std::snprintf(tilt_s, sizeof tilt_s, "%d-%d", 10 * bin, 10 * bin + 10);
      std::printf("%-5s %-8s | %s | %6.2f | %s | %s | %s\n", kind == 0 ? "ring" : "hole", tilt_s, ours.str().c_str(), ours.sigma_ratio(),
                  raw.str().c_str(), cont.str().c_str(), base.str().c_str());
      const std::string what = std::string(kind == 0 ? "ring" : "hole") + " " + tilt_s + " deg";
      const double rms_bar = kind == 0 ? kRingRmsBarPx : kHoleRmsBarPx;
      char b[160];
      std::snprintf(b, sizeof b, "%s: RMS %.4f px <= %.2f px, no good target refused (%d)", what.c_str(), ours.rms(), rms_bar, ours.missed);
      bars.add(ours.n > 0 && ours.rms() <= rms_bar && ours.missed == 0, b);
      std::snprintf(b, sizeof b, "%s: per-axis RMS / mean sigma %.2f in %.2f..%.2f", what.c_str(), ours.sigma_ratio(), kSigmaRatioLow,
                    kSigmaRatioHigh);
      bars.add(ours.sigma_ratio() >= kSigmaRatioLow && ours.sigma_ratio() <= kSigmaRatioHigh, b);
    }
  }
  // Refusals of good targets over the whole accepted range (a refusal costs the operator a
  // re-capture; the issue allows at most 1 %).
  for (int kind = 0; kind < 2 && good_frames > 0; ++kind) {
    if ((kind == 0 && !rings) || (kind == 1 && !holes)) continue;
    std::vector<int> by_reason(static_cast<std::size_t>(DetectionStatus::bad_image) + 1, 0);
    Acc good;
    for (int i = 0; i < good_frames; ++i) {
      const double distance = 215 + 10 * U(rng);
      const double tilt = 30 * U(rng);
      const Eigen::Vector2d drawn_c = cellalign::test::draw2(U, rng);
      const Eigen::Vector2d c(250 + drawn_c.x() * 1950, 250 + drawn_c.y() * 1550);
      const auto seed = static_cast<std::uint64_t>(20000 + 10000 * kind + i);
      RenderScene scene = kind == 0 ? paper_ring_scene(distance, tilt, 360 * U(rng), c, seed)
                                    : paper_hole_scene(distance, tilt, 360 * U(rng), c, seed);
      scene.blur_sigma_px = 0.5 + 1.5 * U(rng);
      scene.noise_grey = 5 * U(rng);
      const RenderedFrame f = render_frame(scene);
      DetectionOptions o;
      o.camera = scene.camera;
      o.target = scene.target;  // working distance stays the nominal 220 mm: the daemon's view
      if (kind == 1) {
        o.plane_normal_camera = normal_off_by(plane_normal_in_camera(scene), normal_error_deg, rng);
      }
      const DetectionReport r = detect_target(f.image.view(), o);
      ++by_reason[static_cast<std::size_t>(r.status)];
      if (r.ok()) good.add((r.targets[0].centre_px - f.true_centre_px).norm());
      else if (verbose)
        std::printf("  refused %s: distance %.1f tilt %.1f at %.0f,%.0f blur %.2f noise %.1f: %s\n", kind == 0 ? "ring" : "hole",
                    distance, tilt, c.x(), c.y(), scene.blur_sigma_px, scene.noise_grey, to_string(r.status));
    }
    const int refused = good_frames - by_reason[static_cast<std::size_t>(DetectionStatus::ok)];
    std::printf("Good %ss over the whole range: %d frames, refused %d (%.2f %%)", kind == 0 ? "ring" : "hole", good_frames, refused,
                100.0 * refused / good_frames);
    for (std::size_t k = 1; k < by_reason.size(); ++k)
      if (by_reason[k] > 0) std::printf(", %s %d", to_string(static_cast<DetectionStatus>(k)), by_reason[k]);
    std::printf("; centre error of the accepted RMS / max: %s\n", good.str().c_str());
  }

  // Two targets in view: the detector must not pick one (the daemon would image the wrong point).
  for (int kind = 0; kind < 2 && pair_frames > 0; ++kind) {
    if ((kind == 0 && !rings) || (kind == 1 && !holes)) continue;
    std::vector<int> by_reason(static_cast<std::size_t>(DetectionStatus::bad_image) + 1, 0);
    int drawn = 0;
    for (int i = 0; drawn < pair_frames && i < 20 * pair_frames; ++i) {
      const double tilt = 30 * U(rng);
      const Eigen::Vector2d drawn_c = cellalign::test::draw2(U, rng);
      const Eigen::Vector2d c(500 + drawn_c.x() * 1450, 450 + drawn_c.y() * 1150);
      const auto seed = static_cast<std::uint64_t>(40000 + 10000 * kind + i);
      const double rotation_deg = 360 * U(rng);  // drawn first: ordered_draws.hpp says why
      const double distance_mm = 215 + 10 * U(rng);
      RenderScene scene = kind == 0 ? paper_ring_scene(distance_mm, tilt, rotation_deg, c, seed)
                                    : paper_hole_scene(distance_mm, tilt, rotation_deg, c, seed);
      scene.blur_sigma_px = 0.5 + 1.5 * U(rng);
      scene.noise_grey = 5 * U(rng);
      const double dist = 8 + 22 * U(rng), dir = 2 * 3.14159265358979 * U(rng);
      const Eigen::Vector3d second_target(dist * std::cos(dir), dist * std::sin(dir), 0);
      const auto second_px = project(scene.camera, scene.camera_from_target * second_target);
      // The second target must lie whole inside the frame, or it is a border case, not a pair.
      const double margin = 250;
      if (!second_px || second_px->x() < margin || second_px->y() < margin || second_px->x() > scene.camera.width - margin ||
          second_px->y() > scene.camera.height - margin)
        continue;
      // Circles are painted last-first: outermost first, so the inner ones lie on top.
      const auto& radii = scene.target.edge_radii_mm;
      for (std::size_t k = 0; k < radii.size(); ++k) {
        RenderScene::Circle ci;
        ci.x = second_target.x();
        ci.y = second_target.y();
        ci.radius = radii[k];
        ci.grey = k % 2 == 0 ? scene.target_dark_grey : scene.target_light_grey;
        scene.distractor_circles.push_back(ci);
      }
      const RenderedFrame f = render_frame(scene);
      DetectionOptions o;
      o.camera = scene.camera;
      o.target = scene.target;
      if (kind == 1) o.plane_normal_camera = plane_normal_in_camera(scene);
      const DetectionReport r = detect_target(f.image.view(), o);
      ++by_reason[static_cast<std::size_t>(r.status)];
      ++drawn;
      if (verbose && r.status != DetectionStatus::several_targets)
        std::printf("  pair of %ss at %.0f,%.0f and %.0f,%.0f, tilt %.1f: %s\n", kind == 0 ? "ring" : "hole", c.x(), c.y(),
                    second_px->x(), second_px->y(), tilt, to_string(r.status));
    }
    std::printf("Two %ss in view: %d frames, several_targets %d", kind == 0 ? "ring" : "hole", drawn,
                by_reason[static_cast<std::size_t>(DetectionStatus::several_targets)]);
    for (std::size_t k = 0; k < by_reason.size(); ++k)
      if (by_reason[k] > 0 && k != static_cast<std::size_t>(DetectionStatus::several_targets))
        std::printf(", %s %d", to_string(static_cast<DetectionStatus>(k)), by_reason[k]);
    std::printf("\n");
  }

  // False detections: no target, distractors (scratches, rivet discs, holes of the wrong size,
  // part-marking text), looked for as a hole and then as a ring.
  for (int kind : {1, 0}) {
    if ((kind == 0 && !rings) || (kind == 1 && !holes)) continue;
    const FalseDetections fd = false_detections(kind == 0, distractor_frames, baselines, rng);
    std::printf("False detections as a %s on %d frames with distractors only (scratches, discs of the wrong size, text): ours %d",
                kind == 0 ? "ring" : "hole", distractor_frames, fd.ours);
    if (baselines) std::printf(", contour + fitEllipse %d, SimpleBlobDetector %d", fd.contour, fd.blob);
    std::printf("\n");
    char b[120];
    std::snprintf(b, sizeof b, "%s: %d false detections on %d distractor frames (0 allowed; none drawn is not a pass)",
                  kind == 0 ? "ring" : "hole", fd.ours, distractor_frames);
    bars.add(distractor_frames > 0 && fd.ours == 0, b);
  }
  std::sort(times.begin(), times.end());
  if (!times.empty())
    std::printf("Time per full 2448x2050 frame (ours, one core): median %.2f ms, max %.2f ms (target <= 6 ms)\n",
                times[times.size() / 2], times.back());
  return bars.report();
}
