// cellalign detect: run the detector on image files, print centre and reason per image, and
// optionally draw the fitted edges and the centre on a colour overlay.
#include "commands.hpp"
#include "files.hpp"

#include "cellalign/detection.hpp"
#include "cellalign/detection_json.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/session.hpp"

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <memory>

namespace cellalign::cli {

namespace {

struct DetectArgs {
  std::vector<std::string> images;
  bool json = false;
  std::string overlay;
  std::vector<double> ring;
  double hole_diameter = 0;
  std::string camera;
  double distance = 220.0;
  std::vector<double> expected;
  double roi_radius = 300.0;
  std::vector<double> normal;
  bool all = false;
};

// Overlay file for image i of n: OUT.png itself for one image, OUT_<i>.png for several.
std::string overlay_path(const std::string& out, std::size_t i, std::size_t n) {
  if (n <= 1) return out;
  const std::filesystem::path p(out);
  return (p.parent_path() / (p.stem().string() + "_" + std::to_string(i) + p.extension().string())).string();
}

void draw_overlay(const cv::Mat& image, const DetectionReport& report, const CameraModel& camera, const std::string& path) {
  cv::Mat grey8;
  if (image.depth() == CV_16U) {
    double mx = 0;
    cv::minMaxLoc(image, nullptr, &mx);
    image.convertTo(grey8, CV_8U, mx < 4096 ? 255.0 / 4095.0 : 255.0 / 65535.0);
  } else {
    grey8 = image;
  }
  cv::Mat bgr;
  cv::cvtColor(grey8, bgr, cv::COLOR_GRAY2BGR);
  const Eigen::Matrix3d Kinv = camera_matrix(camera).inverse();
  // Drawn with 4 fractional bits so sub-pixel positions show at the right place.
  const auto pt = [](const Eigen::Vector2d& p) {
    return cv::Point(static_cast<int>(std::lround(p.x() * 16)), static_cast<int>(std::lround(p.y() * 16)));
  };
  for (const Detection& d : report.targets) {
    for (const Eigen::Vector2d& p : d.edge_points_px) cv::circle(bgr, pt(p), 16, cv::Scalar(0, 200, 0), -1, cv::LINE_AA, 4);
    // Edges are ellipses in undistorted pixels: map a polygon of each through the lens.
    for (const Ellipse& e : d.edges) {
      std::vector<cv::Point> poly;
      for (int i = 0; i < 180; ++i) {
        const double ph = 2 * 3.14159265358979323846 * i / 180;
        const double lx = e.semi_major * std::cos(ph), ly = e.semi_minor * std::sin(ph);
        const Eigen::Vector2d u = e.centre + Eigen::Vector2d(std::cos(e.angle_rad) * lx - std::sin(e.angle_rad) * ly,
                                                             std::sin(e.angle_rad) * lx + std::cos(e.angle_rad) * ly);
        poly.push_back(pt(pixel_from_normalized(camera, (Kinv * u.homogeneous()).hnormalized())));
      }
      cv::polylines(bgr, std::vector<std::vector<cv::Point>>{poly}, true, cv::Scalar(255, 128, 0), 1, cv::LINE_AA, 4);
    }
    const Eigen::Vector2d c = d.centre_px;
    cv::line(bgr, pt(c + Eigen::Vector2d(-12, 0)), pt(c + Eigen::Vector2d(12, 0)), cv::Scalar(0, 0, 255), 1, cv::LINE_AA, 4);
    cv::line(bgr, pt(c + Eigen::Vector2d(0, -12)), pt(c + Eigen::Vector2d(0, 12)), cv::Scalar(0, 0, 255), 1, cv::LINE_AA, 4);
  }
  if (!report.ok())
    cv::putText(bgr, std::string(to_string(report.status)) + ": " + report.reason, cv::Point(20, 40), cv::FONT_HERSHEY_SIMPLEX,
                1.0, cv::Scalar(0, 0, 255), 2);
  if (!cv::imwrite(path, bgr)) throw std::runtime_error("cannot write overlay " + path);
}

nlohmann::json report_json(const std::string& image, const DetectionReport& r) {
  nlohmann::json j;
  j["image"] = image;
  j["status"] = to_string(r.status);
  j["reason"] = r.reason;
  j["targets"] = nlohmann::json::array();
  for (const Detection& d : r.targets) {
    nlohmann::json t;
    t["centre_px"] = {d.centre_px.x(), d.centre_px.y()};
    t["sigma_px"] = d.sigma_px;
    t["quality"] = d.quality;
    t["perspective_corrected"] = d.perspective_corrected;
    t["note"] = d.note;
    t["edges"] = detection_edges_to_json(d.edges);
    j["targets"].push_back(t);
  }
  return j;
}

int run_detect(const DetectArgs& a) {
  DetectionOptions options;
  if (!a.ring.empty() && a.hole_diameter > 0) {
    std::cerr << "cellalign detect: give either --ring or --hole\n";
    return kExitBadInput;
  }
  if (a.hole_diameter > 0) {
    options.target.kind = TargetModel::Kind::hole;
    options.target.edge_radii_mm = {a.hole_diameter / 2};
  } else if (!a.ring.empty()) {
    options.target.kind = TargetModel::Kind::ring;
    options.target.edge_radii_mm = a.ring;
  }
  options.working_distance_mm = a.distance;
  options.all_targets = a.all;
  if (!a.expected.empty()) {
    if (a.expected.size() != 2) {
      std::cerr << "cellalign detect: --expected takes u,v\n";
      return kExitBadInput;
    }
    options.expected_px = Eigen::Vector2d(a.expected[0], a.expected[1]);
    options.roi_radius_px = a.roi_radius;
  }
  if (!a.normal.empty()) {
    if (a.normal.size() != 3) {
      std::cerr << "cellalign detect: --normal takes nx,ny,nz\n";
      return kExitBadInput;
    }
    options.plane_normal_camera = Eigen::Vector3d(a.normal[0], a.normal[1], a.normal[2]);
  }
  std::optional<CameraModel> session_camera;
  if (!a.camera.empty()) {
    try {
      session_camera = parse_session_text(read_file_bounded(a.camera)).camera;
    } catch (const std::exception& e) {
      std::cerr << "cellalign detect: " << a.camera << ": " << e.what() << "\n";
      return kExitBadInput;
    }
  }
  nlohmann::json all = nlohmann::json::array();
  bool bad_input = false, refused = false;
  const auto started = std::chrono::steady_clock::now();
  for (std::size_t i = 0; i < a.images.size(); ++i) {
    const std::string& file = a.images[i];
    if (std::chrono::steady_clock::now() - started > std::chrono::seconds(1))
      std::cerr << "\rdetecting " << (i + 1) << " of " << a.images.size() << std::flush;
    cv::Mat img;
    try {
      img = cv::imread(file, cv::IMREAD_UNCHANGED);
    } catch (const cv::Exception& e) {
      img.release();
    }
    if (img.empty() || img.channels() != 1 || (img.depth() != CV_8U && img.depth() != CV_16U)) {
      std::cerr << "cellalign detect: " << file << ": not a readable 8- or 16-bit grey PNG/PGM\n";
      bad_input = true;
      continue;
    }
    CameraModel camera;
    if (session_camera) {
      camera = *session_camera;
    } else {
      // Without a session: the paper's camera for its frame size, else an undistorted pinhole
      // of the same focal length centred on the image.
      camera = paper_scene_camera();
      if (camera.width != img.cols || camera.height != img.rows) {
        camera.width = img.cols;
        camera.height = img.rows;
        camera.cx = (img.cols - 1) / 2.0;
        camera.cy = (img.rows - 1) / 2.0;
        camera.k1 = camera.k2 = camera.p1 = camera.p2 = camera.k3 = 0;
      }
    }
    options.camera = camera;
    const ImageView view{img.data, img.cols, img.rows, static_cast<int>(img.elemSize()), img.step[0]};
    const DetectionReport r = detect_target(view, options);
    if (!r.ok()) refused = true;
    if (a.json) {
      all.push_back(report_json(file, r));
    } else {
      char line[512];
      if (r.ok()) {
        for (const Detection& d : r.targets) {
          std::snprintf(line, sizeof line, "%s: centre %.3f %.3f px  sigma %.3f px  quality %.2f%s%s\n", file.c_str(),
                        d.centre_px.x(), d.centre_px.y(), d.sigma_px, d.quality, d.note.empty() ? "" : "  ", d.note.c_str());
          std::cout << line;
        }
      } else {
        std::cout << file << ": " << to_string(r.status) << ": " << r.reason << "\n";
      }
    }
    if (!a.overlay.empty()) {
      try {
        draw_overlay(img, r, camera, overlay_path(a.overlay, i, a.images.size()));
      } catch (const std::exception& e) {
        std::cerr << "cellalign detect: " << e.what() << "\n";
        bad_input = true;
      }
    }
  }
  if (a.json) std::cout << all.dump(2) << "\n";
  if (bad_input) return kExitBadInput;
  return refused ? kExitSolveFailed : kExitOk;
}

}  // namespace

void add_detect_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<DetectArgs>();
  CLI::App* cmd = app.add_subcommand("detect", "Detect the locating point (ring target or drilled hole) in images");
  cmd->add_option("images", args->images, "8- or 16-bit grey PNG/PGM files")->required()->check(CLI::ExistingFile);
  cmd->add_flag("--json", args->json, "print a JSON array with one report per image");
  cmd->add_option("--overlay", args->overlay, "write a colour PNG with edges and centre (OUT_<i>.png for several images)");
  auto* ring = cmd->add_option("--ring", args->ring, "ring target: edge radii in mm, outermost first (default 3,2,1)")
                   ->delimiter(',');
  cmd->add_option("--hole", args->hole_diameter, "drilled hole of this diameter in mm")->excludes(ring);
  cmd->add_option("--camera", args->camera, "session file (cellalign.session/1) whose camera model to use")
      ->check(CLI::ExistingFile);
  cmd->add_option("--distance", args->distance, "working distance in mm (expected size)")->capture_default_str();
  cmd->add_option("--expected", args->expected, "expected centre u,v in px: search only near it")->delimiter(',');
  cmd->add_option("--roi-radius", args->roi_radius, "search radius around --expected in px")->capture_default_str();
  cmd->add_option("--normal", args->normal, "plate normal nx,ny,nz in the camera frame (hole perspective correction)")
      ->delimiter(',');
  cmd->add_flag("--all", args->all, "report every target (calibration plates), sorted by rows then u");
  cmd->footer(
      "Example:\n  cellalign detect frame_001.png --hole 5 --camera job/session.json --overlay check.png\n"
      "Exit codes: 0 detected in every image, 1 refused in some (reason printed), 2 bad input.");
  cmd->callback([args, &exit_code] { exit_code = run_detect(*args); });
}

}  // namespace cellalign::cli
