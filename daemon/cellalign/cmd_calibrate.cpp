// cellalign calibrate: camera intrinsics from board images, the hand-eye transform from one image
// of a hole plate on the flange, and the classic AX = XB hand-eye from robot poses and board
// images. Each prints a human summary (or --json) and can write the session contract's block
// (`camera` or `hand_eye`) with --out, ready to paste into a session or the cell description.
#include "commands.hpp"
#include "files.hpp"

#include "cellalign/calibration.hpp"
#include "cellalign/calibration_plate.hpp"
#include "cellalign/provenance.hpp"
#include "cellalign/session.hpp"

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <openssl/evp.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <memory>

namespace cellalign::cli {
namespace {

// Progress on stderr, only once the command has run for more than a second.
class Progress {
 public:
  explicit Progress(std::string what) : what_(std::move(what)), start_(std::chrono::steady_clock::now()) {}
  void step(const std::string& message) const {
    if (std::chrono::steady_clock::now() - start_ > std::chrono::seconds(1)) std::cerr << what_ << ": " << message << "\n";
  }

 private:
  std::string what_;
  std::chrono::steady_clock::time_point start_;
};

std::string num(double v, int decimals) {
  std::ostringstream s;
  s.setf(std::ios::fixed);
  s.precision(decimals);
  s << v;
  return s.str();
}

BoardKind board_kind(const std::string& s) {
  if (s == "chessboard") return BoardKind::chessboard;
  if (s == "circles") return BoardKind::circles;
  return BoardKind::acircles;
}

struct BoardArgs {
  std::string kind = "chessboard";
  int cols = 0, rows = 0;
  double pitch = 0;
  BoardModel model() const { return {board_kind(kind), cols, rows, pitch}; }
};

void add_board_options(CLI::App* cmd, BoardArgs& b) {
  cmd->add_option("--board", b.kind, "chessboard | circles | acircles")
      ->required()
      ->check(CLI::IsMember({"chessboard", "circles", "acircles"}));
  cmd->add_option("--cols", b.cols, "points per row: inner corners (chessboard) or circles")->required();
  cmd->add_option("--rows", b.rows, "rows of points")->required();
  cmd->add_option("--pitch", b.pitch,
                  "mm between neighbouring points (acircles: half the centre distance along a row, as OpenCV)")
      ->required();
}

cv::Mat grey8(const GreyImage& g) {
  const cv::Mat raw(g.height, g.width, g.bytes_per_pixel == 2 ? CV_16UC1 : CV_8UC1, const_cast<std::uint8_t*>(g.pixels.data()));
  if (g.bytes_per_pixel == 1) return raw.clone();
  double mx = 0;
  cv::minMaxLoc(raw, nullptr, &mx);
  cv::Mat out;
  raw.convertTo(out, CV_8U, mx > 0 ? 255.0 / mx : 1.0);
  return out;
}

cv::Point fixed(const Eigen::Vector2d& p) {
  return {static_cast<int>(std::lround(p.x() * 16)), static_cast<int>(std::lround(p.y() * 16))};
}

// Detected points as green circles, reprojected as red crosses; a line of text on top.
void write_overlay(const std::filesystem::path& path, const GreyImage& image, const std::vector<Eigen::Vector2d>& detected,
                   const std::vector<Eigen::Vector2d>& reprojected, const std::string& text) {
  cv::Mat bgr;
  cv::cvtColor(grey8(image), bgr, cv::COLOR_GRAY2BGR);
  const int s = std::max(3, image.width / 300);
  for (const Eigen::Vector2d& p : detected) cv::circle(bgr, fixed(p), s * 16, cv::Scalar(0, 200, 0), 1, cv::LINE_AA, 4);
  for (const Eigen::Vector2d& p : reprojected) {
    if (!p.allFinite()) continue;
    cv::line(bgr, fixed(p + Eigen::Vector2d(-s, 0)), fixed(p + Eigen::Vector2d(s, 0)), cv::Scalar(0, 0, 255), 1, cv::LINE_AA, 4);
    cv::line(bgr, fixed(p + Eigen::Vector2d(0, -s)), fixed(p + Eigen::Vector2d(0, s)), cv::Scalar(0, 0, 255), 1, cv::LINE_AA, 4);
  }
  cv::putText(bgr, text, cv::Point(10, 10 + 3 * s), cv::FONT_HERSHEY_SIMPLEX, std::max(0.5, image.width / 1500.0), cv::Scalar(0, 128, 255),
              std::max(1, image.width / 1200));
  bool ok = false;
  try {
    ok = cv::imwrite(path.string(), bgr);
  } catch (const cv::Exception&) {
    ok = false;
  }
  if (!ok) throw std::runtime_error("cannot write overlay " + path.string());
}

CameraModel read_camera(const std::string& file) {
  try {
    return parse_camera_document(parse_json_text(read_file_bounded(file)));
  } catch (const std::exception& e) {
    // The file reader names the file already; the parsers do not.
    const std::string what = e.what();
    throw std::runtime_error(what.rfind(file + ":", 0) == 0 ? what : file + ": " + what);
  }
}

// SHA-256 of a file's bytes, lower-case hex. Throws std::runtime_error naming the file.
std::string sha256_of_file(const std::string& file) {
  std::ifstream in(file, std::ios::binary);
  if (!in) throw std::runtime_error(file + ": cannot open for the provenance digest");
  const std::unique_ptr<EVP_MD_CTX, decltype(&EVP_MD_CTX_free)> ctx(EVP_MD_CTX_new(), &EVP_MD_CTX_free);
  if (!ctx || EVP_DigestInit_ex(ctx.get(), EVP_sha256(), nullptr) != 1) throw std::runtime_error("SHA-256 unavailable");
  std::vector<char> buf(1 << 16);
  while (in) {
    in.read(buf.data(), static_cast<std::streamsize>(buf.size()));
    if (in.gcount() > 0 && EVP_DigestUpdate(ctx.get(), buf.data(), static_cast<std::size_t>(in.gcount())) != 1)
      throw std::runtime_error("SHA-256 failed");
  }
  if (in.bad()) throw std::runtime_error(file + ": read error for the provenance digest");
  unsigned char md[EVP_MAX_MD_SIZE];
  unsigned int len = 0;
  if (EVP_DigestFinal_ex(ctx.get(), md, &len) != 1) throw std::runtime_error("SHA-256 failed");
  std::string hex;
  static constexpr char kHex[] = "0123456789abcdef";
  for (unsigned int i = 0; i < len; ++i) {
    hex += kHex[md[i] >> 4];
    hex += kHex[md[i] & 15];
  }
  return hex;
}

// The provenance of a block this run produces: now (UTC), this build, the method, the RMS, and
// every input file with its digest. Throws std::runtime_error naming an unreadable input.
nlohmann::json provenance_of(const char* method, double rms_px, const std::vector<std::string>& inputs) {
  CalibrationProvenance p;
  p.utc_date = format_utc_date(std::chrono::duration_cast<std::chrono::seconds>(
                                   std::chrono::system_clock::now().time_since_epoch()).count());
  p.software_version = std::string("cellalign ") + CELLALIGN_VERSION;
  p.method = method;
  p.rms_px = rms_px;
  for (const std::string& f : inputs) p.inputs.push_back({f, sha256_of_file(f)});
  return provenance_to_json(p);
}

void write_block(const std::string& out, const char* key, const nlohmann::json& block) {
  nlohmann::json doc;
  doc[key] = block;
  write_file_atomic(out, doc.dump(2) + "\n");
}

nlohmann::json vec2(const Eigen::Vector2d& p) { return nlohmann::json::array({p.x(), p.y()}); }

nlohmann::json hand_eye_report_json(const HandEyeReport& r) {
  nlohmann::json j;
  j["hand_eye"] = hand_eye_block(r.camera_from_flange);
  j["rms_px"] = r.rms_px;
  j["sigma_px"] = r.sigma_px;
  const Transform fc = r.camera_from_flange.inverse();
  const KukaPose k = kuka_from_transform(fc);
  j["flange_from_camera_kuka"] = {{"x", k.x}, {"y", k.y}, {"z", k.z}, {"a", k.a}, {"b", k.b}, {"c", k.c}};
  j["stddev"] = {{"rx_deg", r.stddev(0)}, {"ry_deg", r.stddev(1)}, {"rz_deg", r.stddev(2)},
                 {"tx_mm", r.stddev(3)},  {"ty_mm", r.stddev(4)},  {"tz_mm", r.stddev(5)}};
  j["covariance"] = nlohmann::json::array();
  for (int a = 0; a < 6; ++a) {
    nlohmann::json row = nlohmann::json::array();
    for (int b = 0; b < 6; ++b) row.push_back(r.covariance(a, b));
    j["covariance"].push_back(row);
  }
  j["residuals"] = nlohmann::json::array();
  for (const HoleResidual& h : r.residuals)
    j["residuals"].push_back({{"image", h.image}, {"id", h.id}, {"measured_px", vec2(h.measured_px)},
                              {"predicted_px", vec2(h.predicted_px)}, {"residual_px", h.residual_px}});
  j["warnings"] = r.warnings;
  return j;
}

// The plate hand-eye's perspective correction: counts, the largest shift, and per image which
// holes were corrected and any note. Throws std::bad_alloc only.
nlohmann::json plate_correction_json(const HandEyePlateImagesReport& r, const std::vector<std::string>& files) {
  nlohmann::json j;
  j["holes_seen"] = r.holes_seen;
  j["holes_corrected"] = r.holes_corrected;
  j["max_shift_px"] = r.max_shift_px;
  j["plate_normal_flange"] = {r.normal_flange.x(), r.normal_flange.y(), r.normal_flange.z()};
  j["images"] = nlohmann::json::array();
  for (std::size_t i = 0; i < r.images.size() && i < files.size(); ++i) {
    nlohmann::json img{{"image", files[i]}, {"corrected", r.images[i].corrected}};
    if (!r.images[i].note.empty()) img["note"] = r.images[i].note;
    j["images"].push_back(img);
  }
  return j;
}

void print_hand_eye(const HandEyeReport& r) {
  const Eigen::Matrix4d m = r.camera_from_flange.matrix();
  std::cout << "camera_from_flange:\n";
  for (int a = 0; a < 4; ++a) {
    char line[160];
    std::snprintf(line, sizeof line, "  %12.9f %12.9f %12.9f %12.5f\n", m(a, 0), m(a, 1), m(a, 2), m(a, 3));
    std::cout << line;
  }
  const KukaPose k = kuka_from_transform(r.camera_from_flange.inverse());
  char line[256];
  std::snprintf(line, sizeof line, "flange_from_camera as KUKA: x %.4f y %.4f z %.4f mm  a %.5f b %.5f c %.5f deg\n", k.x, k.y, k.z, k.a,
                k.b, k.c);
  std::cout << line;
  std::snprintf(line, sizeof line,
                "standard deviations (left perturbation of camera_from_flange, sigma %.3f px): rx %.5f ry %.5f rz %.5f deg  "
                "tx %.4f ty %.4f tz %.4f mm\n",
                r.sigma_px, r.stddev(0), r.stddev(1), r.stddev(2), r.stddev(3), r.stddev(4), r.stddev(5));
  std::cout << line;
  std::cout << "reprojection RMS " << num(r.rms_px, 4) << " px over " << r.residuals.size() << " points\n";
}

// ---------------------------------------------------------------------------------------------

struct IntrinsicsArgs {
  BoardArgs board;
  std::vector<std::string> images;
  bool no_k3 = false, skew = false, drop_outliers = false, json = false;
  std::string overlays, out;
};

int run_intrinsics(const IntrinsicsArgs& a) {
  const char* who = "cellalign calibrate intrinsics";
  const BoardModel board = a.board.model();
  if (std::string p = board_model_problem(board); !p.empty()) {
    std::cerr << who << ": --board/--cols/--rows/--pitch: " << p << "\n";
    return kExitBadInput;
  }
  Progress progress(who);
  std::vector<GreyImage> images;
  std::vector<IntrinsicsView> views;
  std::vector<std::size_t> view_image;
  std::vector<std::string> without_board;
  nlohmann::json skipped = nlohmann::json::array();
  int width = 0, height = 0;
  for (std::size_t i = 0; i < a.images.size(); ++i) {
    progress.step("image " + std::to_string(i + 1) + "/" + std::to_string(a.images.size()) + ": " + a.images[i]);
    GreyImage img;
    try {
      img = read_grey_image(a.images[i]);
    } catch (const std::exception& e) {
      std::cerr << who << ": " << e.what() << "\n";
      return kExitBadInput;
    }
    if (i == 0) {
      width = img.width;
      height = img.height;
    } else if (img.width != width || img.height != height) {
      std::cerr << who << ": " << a.images[i] << ": " << img.width << "x" << img.height << " px, but " << a.images[0] << " is "
                << width << "x" << height << " (one camera, one size)\n";
      return kExitBadInput;
    }
    const BoardDetection d = detect_board(img.view(), board);
    if (!d.found) {
      std::cerr << who << ": " << a.images[i] << ": " << d.reason << " (image skipped)\n";
      without_board.push_back(a.images[i]);
      skipped.push_back({{"image", a.images[i]}, {"outcome", to_string(d.outcome)}, {"reason", d.reason}});
    } else {
      views.push_back({a.images[i], d.points_px});
      view_image.push_back(i);
    }
    images.push_back(std::move(img));
  }
  IntrinsicsOptions o;
  o.board = board;
  o.width = width;
  o.height = height;
  o.estimate_k3 = !a.no_k3;
  o.estimate_skew = a.skew;
  o.drop_outliers = a.drop_outliers;
  if (views.size() < static_cast<std::size_t>(o.min_views)) {
    std::cerr << who << ": too few images with the board: " << views.size() << " of " << a.images.size() << " (at least "
              << o.min_views << ", the board tilted differently in each)\n";
    return kExitBadInput;
  }
  progress.step("calibrating from " + std::to_string(views.size()) + " views");
  const IntrinsicsReport r = calibrate_camera_intrinsics(views, o);
  if (!r.ok()) {
    std::cerr << who << ": " << r.reason << "\n";
    return r.status == CalibrationStatus::bad_input ? kExitBadInput : kExitSolveFailed;
  }
  if (!a.overlays.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(a.overlays, ec);
    try {
      for (std::size_t k = 0; k < views.size(); ++k) {
        const std::filesystem::path src(views[k].name);
        write_overlay(std::filesystem::path(a.overlays) / (src.stem().string() + "_overlay.png"), images[view_image[k]], views[k].points_px,
                      r.views[k].reprojected_px,
                      "RMS " + num(r.views[k].rms_px, 3) + " px" + (r.views[k].outlier ? "  OUTLIER" : "") +
                          (r.views[k].used ? "" : " (dropped)"));
      }
    } catch (const std::exception& e) {
      std::cerr << who << ": " << e.what() << "\n";
      return kExitBadInput;
    }
  }
  nlohmann::json block = camera_block(r.camera);
  try {
    std::vector<std::string> used;
    used.reserve(views.size());
    for (const IntrinsicsView& v : views) used.push_back(v.name);
    block["provenance"] = provenance_of(a.skew ? "zhang+ceres_skew" : "zhang", r.rms_px, used);
    if (!a.out.empty()) write_block(a.out, "camera", block);
  } catch (const std::exception& e) {
    std::cerr << who << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  if (a.json) {
    nlohmann::json j;
    j["camera"] = block;
    j["rms_px"] = r.rms_px;
    nlohmann::json sd;
    for (std::size_t k = 0; k < kIntrinsicNames.size(); ++k) sd[kIntrinsicNames[k]] = r.stddev[k];
    j["stddev"] = sd;
    j["views"] = nlohmann::json::array();
    for (const IntrinsicsViewReport& v : r.views)
      j["views"].push_back({{"image", v.name}, {"rms_px", v.rms_px}, {"outlier", v.outlier}, {"used", v.used}});
    j["images_without_board"] = without_board;
    j["images_skipped"] = skipped;
    j["coverage"] = r.coverage;
    j["corners_covered"] = {{"top_left", r.corners_covered[0]}, {"top_right", r.corners_covered[1]},
                            {"bottom_left", r.corners_covered[2]}, {"bottom_right", r.corners_covered[3]}};
    j["warnings"] = r.warnings;
    std::cout << j.dump(2) << "\n";
  } else {
    const CameraModel& c = r.camera;
    const double v[10] = {c.fx, c.fy, c.skew, c.cx, c.cy, c.k1, c.k2, c.p1, c.p2, c.k3};
    std::cout << "camera " << c.width << "x" << c.height << " from " << views.size() << " views (" << to_string(board.kind) << " "
              << board.cols << "x" << board.rows << ", pitch " << board.pitch_mm << " mm)\n";
    for (std::size_t k = 0; k < 10; ++k) {
      char line[128];
      std::snprintf(line, sizeof line, "  %-4s %14.6f  +- %.6f%s\n", kIntrinsicNames[k], v[k], r.stddev[k],
                    r.stddev[k] == 0.0 && (k == 2 || k == 9) ? "  (fixed)" : "");
      std::cout << line;
    }
    std::cout << "RMS reprojection error " << num(r.rms_px, 4) << " px\n";
    for (const IntrinsicsViewReport& vr : r.views)
      std::cout << "  " << vr.name << ": RMS " << num(vr.rms_px, 4) << " px" << (vr.outlier ? "  outlier" : "")
                << (vr.used ? "" : " (dropped)") << "\n";
    std::cout << "coverage " << num(100 * r.coverage, 0) << " % of the image\n";
    for (const std::string& w : r.warnings) std::cout << "warning: " << w << "\n";
    if (!a.out.empty()) std::cout << "camera block written to " << a.out << "\n";
  }
  return kExitOk;
}

// ---------------------------------------------------------------------------------------------

struct PlateArgs {
  std::string camera, plate, out;
  std::vector<std::string> images;
  double sigma = 0;
  bool json = false;
};

int run_plate(const PlateArgs& a) {
  const char* who = "cellalign calibrate hand-eye-plate";
  Progress progress(who);
  HandEyePlateOptions o;
  try {
    o.camera = read_camera(a.camera);
  } catch (const std::exception& e) {
    std::cerr << who << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  try {
    o.plate = parse_plate_text(read_file_bounded(a.plate));
  } catch (const std::exception& e) {
    std::cerr << who << ": " << a.plate << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  o.pixel_sigma_px = a.sigma;
  std::vector<GreyImage> images;
  for (const std::string& file : a.images) {
    progress.step("reading " + file);
    try {
      images.push_back(read_grey_image(file));
    } catch (const std::exception& e) {
      std::cerr << who << ": " << e.what() << "\n";
      return kExitBadInput;
    }
  }
  std::vector<ImageView> views;
  views.reserve(images.size());
  for (const GreyImage& img : images) views.push_back(img.view());
  progress.step("detecting, matching and solving (then again with each hole corrected for perspective)");
  HandEyePlateImagesOptions po;
  po.hand_eye = o;
  const HandEyePlateImagesReport pr = calibrate_hand_eye_from_plate_images(views, po);
  const HandEyeReport& r = pr.hand_eye;
  if (!r.ok()) {
    // The core names images by index; say which file.
    std::string reason = r.reason;
    for (std::size_t i = 0; i < a.images.size(); ++i) {
      const std::string tag = "image " + std::to_string(i) + ":";
      if (reason.rfind(tag, 0) == 0) reason = a.images[i] + ":" + reason.substr(tag.size());
    }
    std::cerr << who << ": " << reason << " (plate " << a.plate << ")\n";
    return r.status == CalibrationStatus::bad_input ? kExitBadInput : kExitSolveFailed;
  }
  nlohmann::json block = hand_eye_block(r.camera_from_flange);
  try {
    std::vector<std::string> inputs = a.images;
    inputs.push_back(a.plate);
    inputs.push_back(a.camera);
    block["provenance"] = provenance_of("plate", r.rms_px, inputs);
    if (!a.out.empty()) write_block(a.out, "hand_eye", block);
  } catch (const std::exception& e) {
    std::cerr << who << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  if (a.json) {
    nlohmann::json j = hand_eye_report_json(r);
    j["hand_eye"] = block;
    for (auto& res : j["residuals"]) res["image"] = a.images[res["image"].get<std::size_t>()];
    j["leave_one_out"] = nlohmann::json::array();
    for (const LeaveOneOutRow& row : r.leave_one_out)
      j["leave_one_out"].push_back({{"id", row.id}, {"error_px", row.error_px}, {"error_mm", row.error_mm}});
    j["perspective_correction"] = plate_correction_json(pr, a.images);
    std::cout << j.dump(2) << "\n";
  } else {
    std::cout << "hand-eye from " << a.images.size() << " plate image(s), " << o.plate.holes.size() << " holes (" << a.plate << ")\n";
    print_hand_eye(r);
    std::cout << "perspective correction: " << pr.holes_corrected << " of " << pr.holes_seen
              << " hole centres corrected from the first solve's plate normal, largest shift " << num(pr.max_shift_px, 4) << " px\n";
    for (std::size_t i = 0; i < pr.images.size(); ++i)
      if (!pr.images[i].note.empty()) std::cout << "  " << a.images[i] << ": " << pr.images[i].note << "\n";
    std::cout << "per hole: residual px\n";
    for (const HoleResidual& h : r.residuals)
      std::cout << "  " << a.images[h.image] << " hole " << h.id << ": " << num(h.residual_px, 4) << "\n";
    if (!r.leave_one_out.empty()) {
      std::cout << "leave one out (hole held out: its predicted-vs-detected distance)\n";
      for (const LeaveOneOutRow& row : r.leave_one_out)
        std::cout << "  hole " << row.id << ": " << num(row.error_px, 4) << " px  " << num(row.error_mm, 5) << " mm\n";
    }
    for (const std::string& w : r.warnings) std::cout << "warning: " << w << "\n";
    if (!a.out.empty()) std::cout << "hand_eye block written to " << a.out << "\n";
  }
  return kExitOk;
}

// ---------------------------------------------------------------------------------------------

struct AxXbArgs {
  std::string camera, poses, out;
  BoardArgs board;
  std::vector<std::string> images;
  bool json = false;
};

int run_ax_xb(const AxXbArgs& a) {
  const char* who = "cellalign calibrate hand-eye";
  Progress progress(who);
  HandEyeAxXbOptions o;
  o.board = a.board.model();
  if (std::string p = board_model_problem(o.board); !p.empty()) {
    std::cerr << who << ": --board/--cols/--rows/--pitch: " << p << "\n";
    return kExitBadInput;
  }
  try {
    o.camera = read_camera(a.camera);
  } catch (const std::exception& e) {
    std::cerr << who << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  std::vector<PoseEntry> poses;
  try {
    poses = parse_poses_text(read_file_bounded(a.poses));
  } catch (const std::exception& e) {
    std::cerr << who << ": " << a.poses << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  // An image's pose: the entry naming it as given, else the entry with the same file name.
  std::map<std::string, const PoseEntry*> by_name, by_base;
  for (const PoseEntry& p : poses) {
    by_name[p.image] = &p;
    by_base[std::filesystem::path(p.image).filename().string()] = &p;
  }
  std::vector<HandEyeStation> stations;
  std::vector<std::string> station_image;
  for (const std::string& file : a.images) {
    const PoseEntry* pose = nullptr;
    if (auto it = by_name.find(file); it != by_name.end()) pose = it->second;
    else if (auto jt = by_base.find(std::filesystem::path(file).filename().string()); jt != by_base.end()) pose = jt->second;
    if (pose == nullptr) {
      std::cerr << who << ": " << file << ": no pose for this image in " << a.poses << "\n";
      return kExitBadInput;
    }
    progress.step("board in " + file);
    GreyImage img;
    try {
      img = read_grey_image(file);
    } catch (const std::exception& e) {
      std::cerr << who << ": " << e.what() << "\n";
      return kExitBadInput;
    }
    if (img.width != o.camera.width || img.height != o.camera.height) {
      std::cerr << who << ": " << file << ": " << img.width << "x" << img.height << " px, the camera of " << a.camera << " is "
                << o.camera.width << "x" << o.camera.height << "\n";
      return kExitBadInput;
    }
    const BoardDetection d = detect_board(img.view(), o.board);
    if (!d.found) {
      std::cerr << who << ": " << file << ": " << d.reason << " (image skipped)\n";
      continue;
    }
    stations.push_back({file, transform_from_kuka(pose->flange_pose), d.points_px});
    station_image.push_back(file);
  }
  if (stations.size() < 3) {
    std::cerr << who << ": too few images with the board: " << stations.size() << " of " << a.images.size() << " (at least 3)\n";
    return kExitBadInput;
  }
  progress.step("solving from " + std::to_string(stations.size()) + " poses");
  const HandEyeAxXbReport r = calibrate_hand_eye_ax_xb(stations, o);
  if (!r.hand_eye.ok()) {
    std::cerr << who << ": " << r.hand_eye.reason << "\n";
    return r.hand_eye.status == CalibrationStatus::bad_input ? kExitBadInput : kExitSolveFailed;
  }
  nlohmann::json block = hand_eye_block(r.hand_eye.camera_from_flange);
  try {
    std::vector<std::string> inputs = station_image;
    inputs.push_back(a.poses);
    inputs.push_back(a.camera);
    block["provenance"] = provenance_of("ax_xb", r.hand_eye.rms_px, inputs);
    if (!a.out.empty()) write_block(a.out, "hand_eye", block);
  } catch (const std::exception& e) {
    std::cerr << who << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  if (a.json) {
    nlohmann::json j = hand_eye_report_json(r.hand_eye);
    j["hand_eye"] = block;
    j.erase("residuals");  // per point of every board: too long; per image below
    j["base_from_board"] = matrix_to_json(r.base_from_board.matrix());
    j["images"] = nlohmann::json::array();
    for (std::size_t i = 0; i < stations.size(); ++i) j["images"].push_back({{"image", station_image[i]}, {"rms_px", r.station_rms_px[i]}});
    j["methods"] = nlohmann::json::array();
    for (const HandEyeMethodResult& m : r.methods)
      j["methods"].push_back({{"method", m.method}, {"usable", m.usable}, {"camera_from_flange", matrix_to_json(m.camera_from_flange.matrix())},
                              {"rotation_deg_from_refined", m.rotation_deg_from_refined},
                              {"translation_mm_from_refined", m.translation_mm_from_refined},
                              {"rotation_deg_from_consensus", m.rotation_deg_from_consensus},
                              {"translation_mm_from_consensus", m.translation_mm_from_consensus},
                              {"disagrees", m.disagrees}});
    j["consensus_camera_from_flange"] = matrix_to_json(r.consensus_camera_from_flange.matrix());
    j["methods_spread"] = {{"rotation_deg", r.spread_rotation_deg}, {"translation_mm", r.spread_translation_mm}};
    j["methods_max_rotation_deg"] = r.methods_max_rotation_deg;
    j["methods_max_translation_mm"] = r.methods_max_translation_mm;
    std::cout << j.dump(2) << "\n";
  } else {
    std::cout << "hand-eye (AX = XB) from " << stations.size() << " robot poses, refined by reprojection\n";
    print_hand_eye(r.hand_eye);
    std::cout << "closed-form methods against the refined result:\n";
    for (const HandEyeMethodResult& m : r.methods)
      std::cout << "  " << m.method << ": "
                << (m.usable ? num(m.rotation_deg_from_refined, 4) + " deg, " + num(m.translation_mm_from_refined, 3) + " mm"
                             : std::string("failed"))
                << (m.disagrees ? "  DISAGREES (not in the start)" : "") << "\n";
    for (std::size_t i = 0; i < stations.size(); ++i)
      std::cout << "  " << station_image[i] << ": RMS " << num(r.station_rms_px[i], 4) << " px\n";
    for (const std::string& w : r.hand_eye.warnings) std::cout << "warning: " << w << "\n";
    if (!a.out.empty()) std::cout << "hand_eye block written to " << a.out << "\n";
  }
  return kExitOk;
}

}  // namespace

void add_calibrate_command(CLI::App& app, int& exit_code) {
  CLI::App* cal = app.add_subcommand("calibrate", "Calibrate the camera intrinsics or the hand-eye transform");
  cal->require_subcommand(1);

  auto ia = std::make_shared<IntrinsicsArgs>();
  CLI::App* in = cal->add_subcommand("intrinsics", "Camera intrinsics (Zhang) from images of a chessboard or circle grid");
  add_board_options(in, ia->board);
  in->add_option("images", ia->images, "8- or 16-bit grey PNG/PGM images of the board")->required();
  in->add_flag("--no-k3", ia->no_k3, "hold k3 at 0 (4-parameter distortion)");
  in->add_flag("--skew", ia->skew, "estimate the skew of K too (Ceres refinement after OpenCV)");
  in->add_flag("--drop-outliers", ia->drop_outliers, "re-run without the images flagged as outliers");
  in->add_option("--overlays", ia->overlays, "directory for one PNG per image: detected (green) and reprojected (red) points");
  in->add_flag("--json", ia->json, "print the report as JSON (with the camera block)");
  in->add_option("--out", ia->out, "write {\"camera\": ...} (the session contract's block) to this file");
  in->footer(
      "Example:\n  cellalign calibrate intrinsics --board chessboard --cols 9 --rows 6 --pitch 25 shots/*.png "
      "--overlays /tmp/ov --out camera.json\n"
      "Exit codes: 0 calibrated, 1 the views do not determine the camera (degenerate), 2 bad input "
      "(unreadable image, board in fewer than 3 images, bad options).");
  in->callback([ia, &exit_code] { exit_code = run_intrinsics(*ia); });

  auto pa = std::make_shared<PlateArgs>();
  CLI::App* pl = cal->add_subcommand("hand-eye-plate", "Hand-eye from one image of a hole plate on the flange (the paper's method)");
  pl->add_option("--camera", pa->camera, "camera block file (calibrate intrinsics --out), or a session")->required();
  pl->add_option("--plate", pa->plate, "plate file: holes in flange coordinates (cellalign.plate/1 JSON or id,x,y,z CSV)")->required();
  pl->add_option("images", pa->images, "image(s) of the plate")->required();
  pl->add_option("--pixel-sigma", pa->sigma, "hole-centre noise in px for the uncertainty (default: from the residuals)");
  pl->add_flag("--json", pa->json, "print the report as JSON (with the hand_eye block)");
  pl->add_option("--out", pa->out, "write {\"hand_eye\": ...} (the session contract's block) to this file");
  pl->footer(
      "Example:\n  cellalign calibrate hand-eye-plate --camera camera.json --plate tests/data/calibration/paper_table2_plate.json "
      "plate.png --out hand_eye.json\n"
      "Exit codes: 0 calibrated, 1 the holes do not match the plate or do not determine the pose, 2 bad input "
      "(unreadable file, invalid plate file, no holes found in an image).");
  pl->callback([pa, &exit_code] { exit_code = run_plate(*pa); });

  auto xa = std::make_shared<AxXbArgs>();
  CLI::App* ax = cal->add_subcommand("hand-eye", "Classic hand-eye (AX = XB) from robot poses and images of a fixed board");
  ax->add_option("--camera", xa->camera, "camera block file (calibrate intrinsics --out), or a session")->required();
  add_board_options(ax, xa->board);
  ax->add_option("--poses", xa->poses, "poses file (cellalign.poses/1): per image the flange pose x y z a b c")->required();
  ax->add_option("images", xa->images, "images of the board, one per pose")->required();
  ax->add_flag("--json", xa->json, "print the report as JSON (with the hand_eye block)");
  ax->add_option("--out", xa->out, "write {\"hand_eye\": ...} (the session contract's block) to this file");
  ax->footer(
      "Example:\n  cellalign calibrate hand-eye --camera camera.json --board chessboard --cols 9 --rows 6 --pitch 25 "
      "--poses poses.json pose_*.png --out hand_eye.json\n"
      "Exit codes: 0 calibrated, 1 degenerate poses or no usable solution, 2 bad input.");
  ax->callback([xa, &exit_code] { exit_code = run_ax_xb(*xa); });
}

}  // namespace cellalign::cli
