// The daemon's SOLVE with drilled-hole targets and surface normals in the cell file: the hole
// centres are detected uncorrected at capture, corrected from a first solve at SOLVE, and the
// job's session and result say so. A whole job through the cell controller, on rendered frames
// of the simulated paper cell (holes tilted 20 degrees from the nominal view) and the true
// flange poses (robot noise off, so the published frame's error comes from the centres alone).
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <sstream>
#include <sys/wait.h>
#include <thread>
#include <unistd.h>

#include "cellalign/daemon/config.hpp"
#include "cellalign/daemon/controller.hpp"
#include "cellalign/provenance.hpp"
#include "cellalign/daemon/job_store.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/session.hpp"
#include "cellalign/simulation.hpp"
#include "cli_runner.hpp"
#include "controller_fakes.hpp"
#include "hole_cell.hpp"

namespace cellalign::daemon {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

using cellalign::testing::hole_cell;
using cellalign::testing::HoleCell;
using cellalign::testing::kHoleTiltDeg;
using cellalign::testing::SelectedFrameCamera;

// The example daemon config with the simulated cell inline: its camera, hand-eye and points,
// hole targets and, with `normals`, each point's surface normal.
// The test's wall clock: 2026-12-20T12:00:00Z.
constexpr std::int64_t kTestUtc = 1797768000;

class DatedClock final : public Clock {
 public:
  HostTimeNs now() const noexcept override { return steady_.now(); }
  void sleep_ms(double ms) noexcept override { steady_.sleep_ms(ms); }
  std::int64_t utc_seconds() const noexcept override { return kTestUtc; }

 private:
  SteadyClock steady_;
};

std::string config_text(const fs::path& state, const HoleCell& h, bool normals) {
  const fs::path dir = fs::path(CELLALIGN_TEST_DATA) / ".." / ".." / "config";
  std::ifstream in(dir / "cellalign.example.json");
  std::stringstream a;
  a << in.rdbuf();
  json j = json::parse(a.str());
  Session cell = h.sim.session;
  cell.observations.clear();
  if (normals)
    for (std::size_t i = 0; i < cell.points.size(); ++i) cell.points[i].normal = target_normal_in_workpiece(h.sim, i, kHoleTiltDeg);
  json doc = session_to_json(cell);
  // Provenance as cellalign calibrate writes it: the camera 45 days, the hand-eye 10 days before
  // the test's wall clock (kTestUtc); the job's session must keep both through hole correction.
  doc["camera"]["provenance"] = {{"utc_date", format_utc_date(kTestUtc - 45 * 86400 - 3600)}, {"method", "zhang"}};
  doc["hand_eye"]["provenance"] = {{"utc_date", format_utc_date(kTestUtc - 10 * 86400)}, {"method", "plate"}};
  doc["target"] = {{"kind", "hole"}, {"edge_radii_mm", h.hole.edge_radii_mm}, {"plate_thickness_mm", h.hole.plate_thickness_mm}};
  j.erase("cell_file");
  j["cell"] = doc;
  j["storage"]["state_directory"] = state.string();
  j["storage"]["pose_log_after_ms"] = 10;
  j["robot_link"]["stillness"]["window_ms"] = 50;
  // 12 images predict more than the example's 0.6 mm: the verdict is not what is tested here.
  j["tolerances"]["warn_predicted_error_mm"] = 5.0;
  j["tolerances"]["fail_predicted_error_mm"] = 10.0;
  j["tolerances"]["max_calibration_age_days"] = 30;
  return j.dump();
}

class ControllerHoles : public ::testing::TestWithParam<bool> {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("cellalign-test-controller-holes-" + std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    config_ = parse_config(config_text(dir_ / "state", hole_cell(), GetParam()), dir_ / "cellalign.json");
    camera_ = std::make_unique<SelectedFrameCamera>(hole_cell().frames);
    feeder_ = std::thread([this] {
      // A still robot at 250 Hz, at the true flange pose of the selected observation.
      std::uint64_t seq = 0;
      while (!stop_.load()) {
        const Transform& t = hole_cell().sim.true_base_from_flange[selected_.load()];
        PoseSample s;
        s.host_time_ns = monotonic_now_ns();
        s.position = t.translation();
        s.orientation = Eigen::Quaterniond(t.linear());
        s.sequence = ++seq;
        poses_.push(s);
        std::this_thread::sleep_for(std::chrono::milliseconds(4));
      }
    });
  }
  void TearDown() override {
    stop_.store(true);
    feeder_.join();
    fs::remove_all(dir_);
  }

  ResultCode run(CellController& c, PlcCommandCode code, std::uint16_t point = 0, std::uint16_t job = 0) {
    return cellalign::testing::run_command(c, code, ++request_, point, job);
  }

  fs::path dir_;
  DaemonConfig config_;
  std::unique_ptr<SelectedFrameCamera> camera_;
  std::atomic<std::size_t> selected_{0};
  PoseStore poses_;
  DatedClock clock_;
  std::thread feeder_;
  std::atomic<bool> stop_{false};
  std::uint16_t request_ = 0;
};

json read_json(const fs::path& p) {
  std::ifstream in(p);
  std::stringstream s;
  s << in.rdbuf();
  return json::parse(s.str());
}

TEST_P(ControllerHoles, SolveCorrectsHoleCentresFromTheFirstSolve) {
  const bool normals = GetParam();
  const HoleCell& h = hole_cell();
  JobStore store(config_.storage.state_directory, config_.storage.keep_jobs);
  ASSERT_TRUE(store.open().ok());
  ControllerPorts ports;
  ports.camera = camera_.get();
  ports.poses = &poses_;
  ports.pose_link_status = [] {
    PoseLinkStatus s;
    s.state = LinkState::up;
    return s;
  };
  CellController c(config_, ports, store, clock_);
  ASSERT_EQ(run(c, PlcCommandCode::new_job, 0, 3), ResultCode::ok);
  const auto& obs = h.sim.session.observations;
  for (std::size_t k = 0; k < obs.size(); ++k) {
    selected_.store(k);
    camera_->select(k);
    std::this_thread::sleep_for(std::chrono::milliseconds(120));  // the stillness window fills at the new pose
    ASSERT_EQ(run(c, PlcCommandCode::capture, static_cast<std::uint16_t>(obs[k].point + 1)), ResultCode::ok) << "capture " << k;
  }
  ASSERT_EQ(run(c, PlcCommandCode::solve), ResultCode::ok);
  const fs::path job = store.job_directory(c.current_serial());
  const json result = read_json(job / "result.json");
  const json session_doc = read_json(job / "session.json");
  const Session session = parse_session(session_doc);
  ASSERT_EQ(session.observations.size(), obs.size());

  // The calibration's age: a camera of 45 days past max_calibration_age_days 30 makes the result
  // WARN with one reason; the ages are in the result and in registers 14 and 15; the provenance
  // is still in the job's session (rewritten by hole correction with normals).
  EXPECT_EQ(result["verdict"], "WARN");
  ASSERT_TRUE(result.contains("warnings"));
  EXPECT_EQ(result["warnings"].size(), 1u);
  EXPECT_EQ(result["calibration_age"]["camera"]["age_days"], 45);
  EXPECT_EQ(result["calibration_age"]["hand_eye"]["age_days"], 10);
  EXPECT_EQ(result["tolerances"]["max_calibration_age_days"], 30.0);
  EXPECT_EQ(c.registers(0)[plc::state_reg::kCameraCalibrationAgeDays], 45);
  EXPECT_EQ(c.registers(0)[plc::state_reg::kHandEyeCalibrationAgeDays], 10);
  EXPECT_EQ(session_doc["camera"]["provenance"], config_.cell_template["camera"]["provenance"]);
  EXPECT_EQ(session_doc["hand_eye"]["provenance"], config_.cell_template["hand_eye"]["provenance"]);

  double sum2 = 0;
  for (std::size_t k = 0; k < obs.size(); ++k) {
    sum2 += (*session.observations[k].pixel - h.sim.true_pixel[k]).squaredNorm();
    EXPECT_EQ(session.observations[k].detection.value("perspective_corrected", !normals), normals) << k;
  }
  const double pixel_rms = std::sqrt(sum2 / static_cast<double>(obs.size()));
  const Transform solved(matrix_from_json(result["base_from_workpiece"], "base_from_workpiece"));
  double err2 = 0;
  for (const LocatingPoint& p : h.sim.session.points) err2 += (solved * p.xyz - h.sim.base_from_workpiece * p.xyz).squaredNorm();
  const double point_rms = std::sqrt(err2 / static_cast<double>(h.sim.session.points.size()));
  std::printf("%s: centres in the job's session %.4f px RMS from the truth; published frame, point RMS %.4f mm\n",
              normals ? "with normals" : "without normals", pixel_rms, point_rms);
  if (normals) {
    ASSERT_TRUE(result.contains("hole_correction"));
    EXPECT_EQ(result["hole_correction"]["corrected"].get<std::size_t>(), obs.size());
    EXPECT_LT(pixel_rms, 0.05);
    // Robot noise is off: what is left is the detector's 0.01 px (0.0007 mm measured).
    EXPECT_LT(point_rms, 0.005);

    // Offline, the job's session solves to the published frame: its centres are the corrected
    // ones and say so, so nothing is corrected twice.
    const auto again = cellalign::testing::run_cli("solve " + (job / "session.json").string() + " --json");
    ASSERT_EQ(again.exit_code, 0) << again.out;
    const json offline = json::parse(again.out);
    EXPECT_EQ(offline["hole_correction"]["corrected"].get<int>(), 0);
    const Eigen::Matrix4d m_off = matrix_from_json(offline["base_from_workpiece"], "base_from_workpiece");
    EXPECT_LT((m_off - solved.matrix()).cwiseAbs().maxCoeff(), 1e-6);

    // And from the frames alone (no pixels): detection, first solve, correction, second solve.
    json images_only = read_json(job / "session.json");
    for (json& o : images_only["observations"]) {
      o.erase("pixel");
      o.erase("detection");
    }
    {
      std::ofstream out(job / "session_images.json");
      out << images_only.dump(1);
    }
    const auto fresh = cellalign::testing::run_cli("solve " + (job / "session_images.json").string() + " --json");
    ASSERT_EQ(fresh.exit_code, 0) << fresh.out;
    const json from_frames = json::parse(fresh.out);
    EXPECT_EQ(from_frames["hole_correction"]["corrected"].get<std::size_t>(), obs.size());
    const Transform solved_off(matrix_from_json(from_frames["base_from_workpiece"], "base_from_workpiece"));
    EXPECT_LT((solved_off.matrix() - solved.matrix()).cwiseAbs().maxCoeff(), 1e-6);
  } else {
    // No normal anywhere: nothing to correct with, the centres stay as detected.
    EXPECT_FALSE(result.contains("hole_correction"));
    EXPECT_GT(pixel_rms, 0.15);
  }
}

INSTANTIATE_TEST_SUITE_P(WithAndWithoutNormals, ControllerHoles, ::testing::Bool(),
                         [](const ::testing::TestParamInfo<bool>& i) { return i.param ? "WithNormals" : "WithoutNormals"; });

}  // namespace
}  // namespace cellalign::daemon
