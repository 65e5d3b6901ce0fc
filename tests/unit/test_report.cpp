// The alignment report (daemon/lib report.hpp) from the two recorded jobs in tests/data/jobs:
// self-contained, every figure present, the frame numbers of result.json, a size bound, the
// reprojection against the solver's residuals, bad input, and a headless Chromium rendering.
#include "cellalign/daemon/report.hpp"
#include "cellalign/daemon/files.hpp"
#include "cellalign/image.hpp"
#include "cellalign/session.hpp"
#include "cli_runner.hpp"

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <unistd.h>

namespace {

namespace fs = std::filesystem;
using cellalign::daemon::AlignmentReport;
using cellalign::daemon::ReportOptions;
using nlohmann::json;

const fs::path kJobs = fs::path(CELLALIGN_TEST_DATA) / "jobs";

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

json load(const fs::path& p) { return json::parse(slurp(p)); }

std::size_t count(const std::string& hay, const std::string& needle) {
  std::size_t n = 0;
  for (std::size_t at = hay.find(needle); at != std::string::npos; at = hay.find(needle, at + needle.size())) ++n;
  return n;
}

// The value of attribute `name` in the first element that has it.
std::string attribute(const std::string& html, const std::string& name) {
  const std::string key = name + "=\"";
  const std::size_t at = html.find(key);
  if (at == std::string::npos) return {};
  const std::size_t end = html.find('"', at + key.size());
  return html.substr(at + key.size(), end - at - key.size());
}

// A private copy of a recorded job (the report is written into the job directory).
class JobCopy {
 public:
  explicit JobCopy(const std::string& name)
      : dir_(fs::temp_directory_path() / ("cellalign-test-report-" + std::to_string(getpid()) + "-" + name)) {
    fs::remove_all(dir_);
    fs::copy(kJobs / name, dir_, fs::copy_options::recursive);
  }
  ~JobCopy() {
    std::error_code ec;
    fs::remove_all(dir_, ec);
  }
  const fs::path& dir() const { return dir_; }

 private:
  fs::path dir_;
};

ReportOptions fixed_options() {
  ReportOptions o;
  o.software_version = "test";
  o.generated_at = "2026-12-13 12:00:00 UTC";
  return o;
}

class RecordedJob : public ::testing::TestWithParam<std::string> {};

TEST_P(RecordedJob, ReportIsSelfContainedWithEveryFigureAndTheResultFrame) {
  const fs::path job = kJobs / GetParam();
  const AlignmentReport r = cellalign::daemon::make_alignment_report(job, fixed_options());
  const json session = load(job / "session.json");
  const json result = load(job / "result.json");
  const std::string& html = r.html;

  // Self-contained: nothing fetched from the network, no script, no external style or font.
  EXPECT_EQ(count(html, "src=\"http"), 0u);
  EXPECT_EQ(count(html, "href=\"http"), 0u);
  EXPECT_EQ(count(html, "url(http"), 0u);
  EXPECT_EQ(count(html, "@import"), 0u);
  EXPECT_EQ(count(html, "<script"), 0u);
  EXPECT_EQ(count(html, "<link"), 0u);
  EXPECT_EQ(count(html, "http://"), 0u);
  EXPECT_EQ(count(html, "https://"), 0u);

  // One tile per capture, each with an embedded crop.
  const std::size_t captures = session["observations"].size();
  EXPECT_EQ(r.tiles, captures);
  EXPECT_EQ(r.crops, captures);
  EXPECT_EQ(count(html, "data-observation=\""), captures);
  EXPECT_EQ(count(html, "<img alt=\"crop\" src=\"data:image/"), captures);
  EXPECT_EQ(r.used + r.rejected, captures);
  EXPECT_TRUE(r.warnings.empty()) << r.warnings.front();

  // The figures: residual chart with one bar per observation in each of its two panels, the top
  // view with one ellipse per locating point.
  EXPECT_EQ(count(html, "<svg id=\"residual-chart\""), 1u);
  EXPECT_EQ(count(html, "<svg id=\"top-view\""), 1u);
  EXPECT_EQ(count(html, "class=\"used\"><title>") + count(html, "class=\"rej\"><title>"), 2 * captures);
  EXPECT_EQ(count(html, "<ellipse "), result["points"].size() + result["points_of_interest"].size());

  // The frame: exactly the numbers of result.json, and as shown (3 / 4 decimals).
  const json& k = result["base_from_workpiece_kuka"];
  for (const char* axis : {"x", "y", "z", "a", "b", "c"}) {
    const std::string value = attribute(html, std::string("data-") + axis);
    ASSERT_FALSE(value.empty()) << axis;
    EXPECT_EQ(std::strtod(value.c_str(), nullptr), k[axis].get<double>()) << axis;
    char shown[64];
    std::snprintf(shown, sizeof shown, axis[0] <= 'c' ? "%.4f" : "%.3f", k[axis].get<double>());
    EXPECT_NE(html.find(std::string("<td>") + shown + "</td>"), std::string::npos) << axis << " " << shown;
  }
  const std::string verdict = result["verdict"].get<std::string>();
  EXPECT_EQ(r.verdict, verdict);
  EXPECT_NE(html.find("class=\"verdict " + verdict + "\""), std::string::npos);
  // Predicted error per locating point, as in result.json (3 decimals).
  for (const json& p : result["points"]) {
    char shown[64];
    std::snprintf(shown, sizeof shown, "<b>%.3f</b>", p["predicted_error_3sigma_mm"].get<double>());
    EXPECT_NE(html.find(shown), std::string::npos) << p["id"];
  }

  // Size: the page without the images stays in tens of kB; the crops a few kB each.
  const std::size_t embedded = r.image_bytes * 4 / 3 + 64;
  ASSERT_GT(html.size(), embedded);
  EXPECT_LT(html.size() - embedded, 60u * 1024u) << "page without images";
  EXPECT_LT(r.image_bytes / captures, 40u * 1024u) << "per crop";
}

// The reprojected position drawn on each crop is the solved point through the camera model:
// it must sit where the solver's residual says (measured - predicted = residual_uv_px).
TEST_P(RecordedJob, ReprojectionAgreesWithTheSolverResiduals) {
  const fs::path job = kJobs / GetParam();
  const AlignmentReport r = cellalign::daemon::make_alignment_report(job, fixed_options());
  const json session = load(job / "session.json");
  const json result = load(job / "result.json");
  std::size_t checked = 0;
  for (std::size_t at = r.html.find("data-observation=\""); at != std::string::npos; at = r.html.find("data-observation=\"", at + 1)) {
    const std::size_t k = std::stoul(r.html.substr(at + 18));
    const std::size_t q = r.html.find("data-reprojected=\"", at);
    ASSERT_NE(q, std::string::npos);
    double u = 0, v = 0;
    ASSERT_EQ(std::sscanf(r.html.c_str() + q + 18, "%lf %lf", &u, &v), 2);
    const json& o = result["observations"][k];
    ASSERT_EQ(o["index"].get<std::size_t>(), k);
    const double pu = session["observations"][k]["pixel"][0].get<double>() - o["residual_uv_px"][0].get<double>();
    const double pv = session["observations"][k]["pixel"][1].get<double>() - o["residual_uv_px"][1].get<double>();
    EXPECT_NEAR(u, pu, 1e-6) << "observation " << k;
    EXPECT_NEAR(v, pv, 1e-6) << "observation " << k;
    ++checked;
  }
  EXPECT_EQ(checked, session["observations"].size());
}

TEST_P(RecordedJob, WrittenAtomicallyIntoTheJobDirectory) {
  JobCopy copy(GetParam());
  const std::string error = cellalign::daemon::write_alignment_report(copy.dir(), fixed_options());
  ASSERT_EQ(error, "");
  const std::string written = slurp(copy.dir() / "report.html");
  EXPECT_EQ(written, cellalign::daemon::alignment_report_html(copy.dir(), fixed_options()));
  for (const auto& e : fs::directory_iterator(copy.dir())) EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos);
}

// Rendered by headless Chromium: the page loads from file:// without network and paints figures.
TEST_P(RecordedJob, RendersInHeadlessChromium) {
  if (std::system("command -v chromium >/dev/null 2>&1") != 0) GTEST_SKIP() << "chromium not installed";
  JobCopy copy(GetParam());
  ASSERT_EQ(cellalign::daemon::write_alignment_report(copy.dir(), fixed_options()), "");
  const fs::path png = copy.dir() / "screenshot.png";
  const fs::path profile = copy.dir() / "chromium-profile";
  // `timeout`: the test must not hang if the browser does.
  const std::string command = "timeout -k 5 120 chromium --headless --no-sandbox --disable-gpu --disable-dev-shm-usage "
                              "--no-first-run --user-data-dir=" + profile.string() + " --screenshot=" + png.string() +
                              " --window-size=1200,3000 file://" + (copy.dir() / "report.html").string() + " >/dev/null 2>&1";
  const int rc = std::system(command.c_str());
  ASSERT_EQ(rc, 0) << command;
  ASSERT_TRUE(fs::exists(png));
  const cv::Mat shot = cv::imread(png.string(), cv::IMREAD_COLOR);
  ASSERT_FALSE(shot.empty());
  EXPECT_EQ(shot.cols, 1200);
  EXPECT_EQ(shot.rows, 3000);
  cv::Scalar mean, stddev;
  cv::meanStdDev(shot, mean, stddev);
  EXPECT_GT(stddev[0] + stddev[1] + stddev[2], 30.0) << "blank page";
  // Coloured figures (verdict, tiles, bars) painted, not just black text on white.
  cv::Mat hsv;
  cv::cvtColor(shot, hsv, cv::COLOR_BGR2HSV);
  std::vector<cv::Mat> channels;
  cv::split(hsv, channels);
  const int coloured = cv::countNonZero(channels[1] > 100);
  EXPECT_GT(coloured, 5000) << "saturated pixels";
}

INSTANTIATE_TEST_SUITE_P(Jobs, RecordedJob, ::testing::Values("paper_cell_1x6", "paper_cell_2x6"));

TEST(Report, MissingOrBrokenInputNamesTheFile) {
  JobCopy copy("paper_cell_1x6");
  fs::remove(copy.dir() / "result.json");
  try {
    (void)cellalign::daemon::alignment_report_html(copy.dir(), fixed_options());
    FAIL() << "no exception";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("result.json"), std::string::npos);
  }
  EXPECT_NE(cellalign::daemon::write_alignment_report(copy.dir(), fixed_options()), "");
  EXPECT_FALSE(fs::exists(copy.dir() / "report.html"));

  std::ofstream(copy.dir() / "result.json") << "{\"format\": \"cellalign.result/1\", \"status\": \"ok\", \"rms_px\": ";
  try {
    (void)cellalign::daemon::alignment_report_html(copy.dir(), fixed_options());
    FAIL() << "no exception";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("result.json"), std::string::npos);
  }
  fs::copy_file(kJobs / "paper_cell_1x6" / "result.json", copy.dir() / "result.json", fs::copy_options::overwrite_existing);
  std::ofstream(copy.dir() / "session.json") << "[1, 2, 3]";
  try {
    (void)cellalign::daemon::alignment_report_html(copy.dir(), fixed_options());
    FAIL() << "no exception";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("session.json"), std::string::npos);
  }
  EXPECT_THROW((void)cellalign::daemon::alignment_report_html(copy.dir() / "no-such-job", fixed_options()), std::runtime_error);
}

TEST(Report, MissingFrameOrForeignPathGivesATileWithoutCrop) {
  JobCopy copy("paper_cell_1x6");
  fs::remove(copy.dir() / "frames" / "capture_002_p2.png");
  json session = load(copy.dir() / "session.json");
  session["observations"][4]["image"] = "../../../etc/passwd";
  std::ofstream(copy.dir() / "session.json") << session.dump();
  std::ofstream(copy.dir() / "frames" / "capture_003_p3.png") << "not a png";
  const AlignmentReport r = cellalign::daemon::make_alignment_report(copy.dir(), fixed_options());
  EXPECT_EQ(r.tiles, 6u);
  EXPECT_EQ(r.crops, 3u);
  EXPECT_GE(r.warnings.size(), 2u);
  EXPECT_NE(r.html.find("frame path outside the job directory"), std::string::npos);
}

// The daemon cuts each capture's crop while the frame is in memory (controller, crops/): the
// report then draws the same tiles from the crops alone, the frames gone.
TEST(Report, CropsCutAtCaptureGiveTheSameTilesWithoutTheFrames) {
  JobCopy copy("paper_cell_1x6");
  ReportOptions options = fixed_options();
  options.redetect_edges = false;  // the recorded detections carry no edges: none drawn either way
  const AlignmentReport from_frames = cellalign::daemon::make_alignment_report(copy.dir(), options);
  ASSERT_EQ(from_frames.crops, 6u);
  EXPECT_EQ(from_frames.crops_at_capture, 0u);
  json session = load(copy.dir() / "session.json");
  fs::create_directories(copy.dir() / "crops");
  for (std::size_t k = 0; k < session["observations"].size(); ++k) {
    json& o = session["observations"][k];
    const fs::path frame = copy.dir() / o["image"].get<std::string>();
    const cellalign::GreyImage image = cellalign::files::read_grey_image(frame);
    // The largest crop the report draws (half side 700 px), so every tile lies inside it.
    const cellalign::ImageCrop crop = cellalign::crop_square(image.view(), o["pixel"][0].get<double>(), o["pixel"][1].get<double>(), 700);
    ASSERT_FALSE(crop.image.pixels.empty());
    const std::string file = "crops/capture_" + std::to_string(k) + ".png";
    cellalign::files::write_grey_png(copy.dir() / file, crop.image);
    o["detection"]["crop"] = {{"file", file}, {"origin_px", {crop.x0, crop.y0}}};
    fs::remove(frame);
  }
  std::ofstream(copy.dir() / "session.json") << session.dump();
  const AlignmentReport from_crops = cellalign::daemon::make_alignment_report(copy.dir(), options);
  EXPECT_EQ(from_crops.crops, 6u);
  EXPECT_EQ(from_crops.crops_at_capture, 6u);
  EXPECT_EQ(from_crops.image_bytes, from_frames.image_bytes);
  EXPECT_EQ(from_crops.html, from_frames.html);
  // A crop that does not hold: the tile goes without, named (the frame is gone too).
  std::ofstream(copy.dir() / "crops" / "capture_0.png") << "not a png";
  const AlignmentReport damaged = cellalign::daemon::make_alignment_report(copy.dir(), options);
  EXPECT_EQ(damaged.crops, 5u);
  EXPECT_EQ(damaged.crops_at_capture, 5u);
}

// A crop that does not hold the whole tile (too small here; a centre moved by hole correction in
// the daemon) is not used: the tile comes from the frame, the same as without crops.
TEST(Report, ACropSmallerThanTheTileLeavesItToTheFrame) {
  JobCopy copy("paper_cell_1x6");
  ReportOptions options = fixed_options();
  options.redetect_edges = false;
  const AlignmentReport from_frames = cellalign::daemon::make_alignment_report(copy.dir(), options);
  json session = load(copy.dir() / "session.json");
  fs::create_directories(copy.dir() / "crops");
  for (std::size_t k = 0; k < session["observations"].size(); ++k) {
    json& o = session["observations"][k];
    const cellalign::GreyImage image = cellalign::files::read_grey_image(copy.dir() / o["image"].get<std::string>());
    const cellalign::ImageCrop crop = cellalign::crop_square(image.view(), o["pixel"][0].get<double>(), o["pixel"][1].get<double>(), 30);
    const std::string file = "crops/capture_" + std::to_string(k) + ".png";
    cellalign::files::write_grey_png(copy.dir() / file, crop.image);
    o["detection"]["crop"] = {{"file", file}, {"origin_px", {crop.x0, crop.y0}}, {"frame_size_px", {image.width, image.height}}};
  }
  std::ofstream(copy.dir() / "session.json") << session.dump();
  const AlignmentReport r = cellalign::daemon::make_alignment_report(copy.dir(), options);
  EXPECT_EQ(r.crops, 6u);
  EXPECT_EQ(r.crops_at_capture, 0u);
  EXPECT_EQ(r.html, from_frames.html);
}

TEST(Report, RefusedCapturesFromTheCommandLogGetTheirOwnTile) {
  JobCopy copy("paper_cell_1x6");
  std::ofstream(copy.dir() / "events.jsonl", std::ios::app)
      << "{\"operation\":\"CAPTURE\",\"point_number\":3,\"result\":\"TARGET_NOT_FOUND\",\"request_id\":99,"
         "\"detail\":\"detection: no_target: nothing (frame frames/capture_003_p3.png)\"}\n"
      << "{\"operation\":\"CAPTURE\",\"point_number\":4,\"result\":\"ROBOT_MOVING\",\"request_id\":100,\"detail\":\"moving\"}\n"
      << "not json\n";
  const AlignmentReport r = cellalign::daemon::make_alignment_report(copy.dir(), fixed_options());
  EXPECT_EQ(r.refused_captures, 2u);
  EXPECT_EQ(r.tiles, 8u);
  EXPECT_EQ(r.crops, 7u);  // the refused frame as a thumbnail; ROBOT_MOVING has none
  EXPECT_EQ(count(r.html, "data-refused=\"1\""), 2u);
}

TEST(ReportCli, WritesTheReportAndSummarizesItAsJson) {
  JobCopy copy("paper_cell_2x6");
  const fs::path out = copy.dir() / "elsewhere.html";
  const cellalign::testing::CliRun run = cellalign::testing::run_cli("report " + copy.dir().string() + " --json --out " + out.string());
  ASSERT_EQ(run.exit_code, 0);
  const json j = json::parse(run.out);
  EXPECT_EQ(j["tiles"], 12);
  EXPECT_EQ(j["crops"], 12);
  EXPECT_EQ(j["verdict"], "OK");
  EXPECT_EQ(j["bytes"].get<std::size_t>(), fs::file_size(out));
  EXPECT_FALSE(fs::exists(copy.dir() / "report.html"));
  const cellalign::testing::CliRun plain = cellalign::testing::run_cli("report " + copy.dir().string());
  EXPECT_EQ(plain.exit_code, 0);
  EXPECT_TRUE(fs::exists(copy.dir() / "report.html"));
}

TEST(ReportCli, ExitCodesSeparateBadInputFromAnUntrustworthyResult) {
  JobCopy copy("paper_cell_1x6");
  EXPECT_EQ(cellalign::testing::run_cli("report " + (copy.dir() / "missing").string()).exit_code, 2);
  EXPECT_EQ(cellalign::testing::run_cli("report").exit_code, 2);
  // A verdict FAIL: the report is written, the exit code says not to trust the result.
  json result = load(copy.dir() / "result.json");
  result["verdict"] = "FAIL";
  std::ofstream(copy.dir() / "result.json") << result.dump();
  EXPECT_EQ(cellalign::testing::run_cli("report " + copy.dir().string()).exit_code, 1);
  EXPECT_TRUE(fs::exists(copy.dir() / "report.html"));
  std::ofstream(copy.dir() / "result.json") << "{";
  EXPECT_EQ(cellalign::testing::run_cli("report " + copy.dir().string()).exit_code, 2);
  EXPECT_EQ(cellalign::testing::run_cli("report --help").exit_code, 0);
}

}  // namespace

namespace {

// Calibration metadata kept beside the model in the cell's blocks shows under Inputs, with the
// config digest and the software version.
TEST(Report, InputsShowCalibrationMetadataDigestAndVersion) {
  JobCopy copy("paper_cell_2x6");
  json session = load(copy.dir() / "session.json");
  session["camera"]["calibrated"] = "2026-12-01";
  session["hand_eye"]["source"] = "calib/hand_eye_<plate>.json";
  std::ofstream(copy.dir() / "session.json") << session.dump();
  const AlignmentReport r = cellalign::daemon::make_alignment_report(copy.dir(), fixed_options());
  EXPECT_NE(r.html.find("camera.calibrated: 2026-12-01"), std::string::npos);
  EXPECT_NE(r.html.find("hand_eye.source: calib/hand_eye_&lt;plate&gt;.json"), std::string::npos);  // escaped
  EXPECT_NE(r.html.find(load(copy.dir() / "result.json")["job"]["config_digest"].get<std::string>()), std::string::npos);
  EXPECT_NE(r.html.find("<td class=\"l\">test</td>"), std::string::npos);
}

// A block's provenance shows as its date, its age at the solve, and each input's digest.
TEST(Report, InputsShowCalibrationProvenanceAndAge) {
  JobCopy copy("paper_cell_2x6");
  json session = load(copy.dir() / "session.json");
  session["camera"]["provenance"] = {{"utc_date", "2026-11-05T09:30:00Z"},
                                     {"method", "zhang"},
                                     {"rms_px", 0.081},
                                     {"inputs", {{{"file", "shot_01.png"}, {"sha256", std::string(64, 'c')}}}}};
  std::ofstream(copy.dir() / "session.json") << session.dump();
  json result = load(copy.dir() / "result.json");
  result["calibration_age"] = {{"camera", {{"utc_date", "2026-11-05T09:30:00Z"}, {"age_days", 44}}}, {"hand_eye", nullptr}};
  result["warnings"] = {"camera calibration 44 days old, max_calibration_age_days 30"};
  std::ofstream(copy.dir() / "result.json") << result.dump();
  const AlignmentReport r = cellalign::daemon::make_alignment_report(copy.dir(), fixed_options());
  EXPECT_NE(r.html.find("2026-11-05T09:30:00Z (44 days"), std::string::npos);
  EXPECT_NE(r.html.find("shot_01.png (sha256 cccccccccccc"), std::string::npos);
  EXPECT_NE(r.html.find("RMS 0.081 px"), std::string::npos);
  // The reason a check beyond the figures turned the verdict is in the checks table.
  const std::size_t checks = r.html.find("<table id=\"checks\">");
  ASSERT_NE(checks, std::string::npos);
  EXPECT_NE(r.html.find("44 days old, max_calibration_age_days 30", checks), std::string::npos);
}

}  // namespace
