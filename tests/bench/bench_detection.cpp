// Detector bench: centre error (RMS / max per tilt bin) of our detector against a blob baseline
// (global Otsu threshold + connected component + area centroid, what cv::SimpleBlobDetector
// reports) on the same rendered frames, false detections on frames with distractors only, and
// the median time per full frame.
//
// Usage: bench_detection [frames_per_bin=8] [distractor_frames=100]
#include "cellalign/detection.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <optional>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <string>
#include <vector>

using namespace cellalign;

namespace {

struct Acc {
  double sum2 = 0, max = 0;
  int n = 0, missed = 0;
  void add(double e) {
    sum2 += e * e;
    max = std::max(max, e);
    ++n;
  }
  std::string str() const {
    char b[96];
    if (n == 0)
      std::snprintf(b, sizeof b, "%8s %8s %4d", "-", "-", missed);
    else
      std::snprintf(b, sizeof b, "%8.4f %8.4f %4d", std::sqrt(sum2 / n), max, missed);
    return b;
  }
};

// Baseline in the manner of cv::SimpleBlobDetector / threshold + moments: a global Otsu
// threshold, 4-connected components of the dark class, the component of the expected area
// (within the size tolerance, allowing 35 degrees of tilt) and its area centroid. Written here
// because the bench targets get no OpenCV include path (tests/CMakeLists.txt is not ours).
std::optional<Eigen::Vector2d> baseline_blob(const GreyImage& img, double expected_r) {
  const int w = img.width, h = img.height;
  std::vector<double> g(static_cast<std::size_t>(w) * static_cast<std::size_t>(h));
  for (std::size_t i = 0; i < g.size(); ++i)
    g[i] = img.bytes_per_pixel == 1 ? img.pixels[i] : (img.pixels[2 * i] | (img.pixels[2 * i + 1] << 8)) / 257.0;
  std::vector<double> hist(256, 0.0);
  for (double v : g) hist[static_cast<std::size_t>(std::clamp(v, 0.0, 255.0))] += 1;
  double total = static_cast<double>(g.size()), sum = 0;
  for (int i = 0; i < 256; ++i) sum += i * hist[static_cast<std::size_t>(i)];
  double wb = 0, sb = 0, best_var = -1;
  int thr = 128;
  for (int t = 0; t < 256; ++t) {
    wb += hist[static_cast<std::size_t>(t)];
    sb += t * hist[static_cast<std::size_t>(t)];
    if (wb <= 0 || wb >= total) continue;
    const double mb = sb / wb, mf = (sum - sb) / (total - wb);
    const double var = wb * (total - wb) * (mb - mf) * (mb - mf);
    if (var > best_var) {
      best_var = var;
      thr = t;
    }
  }
  std::vector<int> label(g.size(), 0);
  std::vector<std::size_t> stack;
  const double amin = 3.14159265 * expected_r * expected_r * 0.65 * 0.65 * 0.8, amax = 3.14159265 * expected_r * expected_r * 1.35 * 1.35;
  std::optional<Eigen::Vector2d> best;
  double best_score = 1e9;
  int next = 0;
  for (std::size_t s0 = 0; s0 < g.size(); ++s0) {
    if (label[s0] || g[s0] > thr) continue;
    label[s0] = ++next;
    stack.assign(1, s0);
    double n = 0, sx = 0, sy = 0;
    bool border = false;
    while (!stack.empty()) {
      const std::size_t p = stack.back();
      stack.pop_back();
      const int x = static_cast<int>(p % static_cast<std::size_t>(w)), y = static_cast<int>(p / static_cast<std::size_t>(w));
      n += 1;
      sx += x;
      sy += y;
      if (x == 0 || y == 0 || x == w - 1 || y == h - 1) {
        border = true;
        continue;
      }
      for (std::size_t q : {p - 1, p + 1, p - static_cast<std::size_t>(w), p + static_cast<std::size_t>(w)})
        if (!label[q] && g[q] <= thr) {
          label[q] = next;
          stack.push_back(q);
        }
    }
    if (border || n < amin || n > amax) continue;
    const double score = std::abs(std::sqrt(n / 3.14159265) / expected_r - 1);
    if (score < best_score) {
      best_score = score;
      best = Eigen::Vector2d(sx / n, sy / n);
    }
  }
  return best;
}

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

}  // namespace

int main(int argc, char** argv) {
  const int per_bin = argc > 1 ? std::max(1, std::atoi(argv[1])) : 8;
  const int distractor_frames = argc > 2 ? std::max(0, std::atoi(argv[2])) : 100;
  // Timing repeats per frame (the fastest of them counts: the others include cache warm-up).
  const int repeats = argc > 3 ? std::max(1, std::atoi(argv[3])) : 1;
  std::mt19937_64 rng(42);
  std::uniform_real_distribution<double> U(0, 1);
  std::vector<double> times;
  std::printf("Centre error in px (RMS, max, misses) on rendered frames, %d per bin, blur 0.5..2 px, noise 0..5 grey\n",
              per_bin);
  std::printf("%-5s %-8s | %-23s | %-23s | %-23s\n", "kind", "tilt", "ours", "ours, no correction", "Otsu blob centroid");
  for (int kind = 0; kind < 2; ++kind) {
    for (int bin = 0; bin < 3; ++bin) {
      Acc ours, raw, base;
      for (int i = 0; i < per_bin; ++i) {
        const double tilt = 10.0 * bin + 10.0 * U(rng);
        const Eigen::Vector2d c(250 + U(rng) * 1950, 250 + U(rng) * 1550);
        const auto seed = static_cast<std::uint64_t>(1000 * kind + 100 * bin + i + 1);
        RenderScene scene = kind == 0 ? paper_ring_scene(220, tilt, 360 * U(rng), c, seed)
                                      : paper_hole_scene(220, tilt, 360 * U(rng), c, seed);
        scene.blur_sigma_px = 0.5 + 1.5 * U(rng);
        scene.noise_grey = 5 * U(rng);
        const RenderedFrame f = render_frame(scene);
        DetectionOptions o;
        o.camera = scene.camera;
        o.target = scene.target;
        if (kind == 1) o.plane_normal_camera = plane_normal_in_camera(scene);
        DetectionReport r;
        double best = 1e30;
        for (int k = 0; k < repeats; ++k) {
          const double t0 = now_ms();
          r = detect_target(f.image.view(), o);
          best = std::min(best, now_ms() - t0);
        }
        times.push_back(best);
        if (r.ok()) ours.add((r.targets[0].centre_px - f.true_centre_px).norm()); else ++ours.missed;
        o.plane_normal_camera.reset();
        if (kind == 0) o.target.edge_radii_mm = {o.target.edge_radii_mm[0]};  // one edge: no ring correction
        const DetectionReport r0 = detect_target(f.image.view(), o);
        if (r0.ok()) raw.add((r0.targets[0].centre_px - f.true_centre_px).norm()); else ++raw.missed;
        const auto b = baseline_blob(f.image, scene.camera.fx * scene.target.edge_radii_mm[0] / 220.0);
        if (b) base.add((*b - f.true_centre_px).norm()); else ++base.missed;
      }
      char tilt_s[16];
      std::snprintf(tilt_s, sizeof tilt_s, "%d-%d", 10 * bin, 10 * bin + 10);
      std::printf("%-5s %-8s | %s | %s | %s\n", kind == 0 ? "ring" : "hole", tilt_s, ours.str().c_str(), raw.str().c_str(),
                  base.str().c_str());
    }
  }
  // False detections: no target, distractors (scratches, rivet discs, holes of the wrong size).
  int false_ours = 0, false_base = 0;
  for (int i = 0; i < distractor_frames; ++i) {
    RenderScene scene = paper_hole_scene(220, 15 * U(rng), 360 * U(rng), Eigen::Vector2d(1200, 1000),
                                         static_cast<std::uint64_t>(5000 + i));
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
      RenderScene::Scratch s;
      s.x0 = -30 + 60 * U(rng);
      s.y0 = -25 + 50 * U(rng);
      s.x1 = s.x0 + 20 * (U(rng) - 0.5);
      s.y1 = s.y0 + 20 * (U(rng) - 0.5);
      s.width = 0.05 + 0.3 * U(rng);
      scene.scratches.push_back(s);
    }
    const RenderedFrame f = render_frame(scene);
    DetectionOptions o;
    o.camera = scene.camera;
    o.target = scene.target;
    if (detect_target(f.image.view(), o).ok()) ++false_ours;
    if (baseline_blob(f.image, scene.camera.fx * 2.5 / 220.0)) ++false_base;
  }
  std::printf("False detections on %d frames with distractors only: ours %d, Otsu blob centroid %d\n", distractor_frames,
              false_ours, false_base);
  std::sort(times.begin(), times.end());
  if (!times.empty())
    std::printf("Time per full 2448x2050 frame (ours, one core): median %.2f ms, max %.2f ms (target <= 6 ms)\n",
                times[times.size() / 2], times.back());
  return 0;
}
