// The cell controller against an unusable state directory: a full disk, a read-only or a
// vanished directory is STORAGE_FAILED with nothing of the persisted job lost; and old job
// directories are kept up to keep_jobs. The camera is a small fake serving one rendered ring
// frame; the robot is a still pose in the pose store.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <sstream>
#include <sys/mount.h>
#include <unistd.h>

#include <atomic>
#include <memory>
#include <thread>

#include "cellalign/daemon/config.hpp"
#include "cellalign/daemon/controller.hpp"
#include "cellalign/daemon/files.hpp"
#include "cellalign/daemon/job_store.hpp"
#include "cellalign/image.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/session.hpp"
#include "controller_fakes.hpp"

namespace cellalign::daemon {
namespace {

namespace state_reg = plc::state_reg;


namespace fs = std::filesystem;
using nlohmann::json;

using cellalign::testing::SelectedFrameCamera;

// The example cell with the render scenes' camera, so the rendered ring is found.
std::string config_text(const fs::path& state, int keep_jobs) {
  const fs::path dir = fs::path(CELLALIGN_TEST_DATA) / ".." / ".." / "config";
  std::ifstream in(dir / "cellalign.example.json"), cin(dir / "cell.example.json");
  std::stringstream a, b;
  a << in.rdbuf();
  b << cin.rdbuf();
  json j = json::parse(a.str());
  json cell = json::parse(b.str());
  const CameraModel c = paper_scene_camera();
  cell["camera"] = {{"width", c.width}, {"height", c.height}, {"fx", c.fx}, {"fy", c.fy}, {"skew", c.skew},
                    {"cx", c.cx}, {"cy", c.cy},
                    {"distortion", {{"model", "brown"}, {"k1", c.k1}, {"k2", c.k2}, {"p1", c.p1}, {"p2", c.p2}, {"k3", c.k3}}}};
  j.erase("cell_file");
  j["cell"] = cell;
  j["storage"]["state_directory"] = state.string();
  j["storage"]["keep_jobs"] = keep_jobs;
  j["storage"]["pose_log_after_ms"] = 10;
  j["robot_link"]["stillness"]["window_ms"] = 50;
  return j.dump();
}

class ControllerStorage : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("cellalign-test-controller-" + std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    config_ = parse_config(config_text(dir_ / "state", 2), dir_ / "cellalign.json");
    const RenderScene scene = paper_ring_scene(220, 10, 30, {1200, 1000}, 5);
    frame_ = render_frame(scene).image;
    camera_ = std::make_unique<SelectedFrameCamera>(std::vector<GreyImage>{frame_});
    feeder_ = std::thread([this] {
      // A still robot at 250 Hz.
      std::uint64_t seq = 0;
      while (!stop_.load()) {
        PoseSample s;
        s.host_time_ns = monotonic_now_ns();
        s.position = {1000, -1200, 1100};
        s.sequence = ++seq;
        poses_.push(s);
        std::this_thread::sleep_for(std::chrono::milliseconds(4));
      }
    });
    std::this_thread::sleep_for(std::chrono::milliseconds(150));  // the stillness window fills
  }
  void TearDown() override {
    stop_feeder();
    fs::remove_all(dir_);
  }

  // The test thread becomes the pose store's one writer.
  void stop_feeder() {
    stop_.store(true);
    if (feeder_.joinable()) feeder_.join();
  }

  std::unique_ptr<CellController> controller(JobStore& store, CameraPort* camera = nullptr) {
    ControllerPorts ports;
    ports.camera = camera != nullptr ? camera : camera_.get();
    ports.poses = &poses_;
    ports.pose_link_status = [] {
      PoseLinkStatus s;
      s.state = LinkState::up;
      return s;
    };
    return std::make_unique<CellController>(config_, ports, store, clock_);
  }

  ResultCode run(CellController& c, PlcCommandCode code, std::uint16_t point = 0, std::uint16_t job = 0) {
    return cellalign::testing::run_command(c, code, ++request_, point, job);
  }

  std::size_t observations_on_disk(const fs::path& job) {
    std::ifstream in(job / "session.json");
    std::stringstream s;
    s << in.rdbuf();
    return parse_session_text(s.str()).observations.size();
  }

  fs::path dir_;
  GreyImage frame_;
  DaemonConfig config_;
  std::unique_ptr<SelectedFrameCamera> camera_;
  PoseStore poses_;
  SteadyClock clock_;
  std::thread feeder_;
  std::atomic<bool> stop_{false};
  std::uint16_t request_ = 0;
};

TEST_F(ControllerStorage, UnwritableJobDirectoryIsStorageFailedAndLosesNothing) {
  JobStore store(config_.storage.state_directory, config_.storage.keep_jobs);
  ASSERT_TRUE(store.open().ok());
  auto c = controller(store);
  ASSERT_EQ(run(*c, PlcCommandCode::new_job, 0, 7), ResultCode::ok);
  ASSERT_EQ(run(*c, PlcCommandCode::capture, 1), ResultCode::ok);
  const fs::path job = store.job_directory(c->current_serial());
  ASSERT_EQ(observations_on_disk(job), 1u);

  // The frames directory is gone and a file stands in its place (as root a chmod would not
  // stop the writes; this fails the same way a read-only or full disk does).
  fs::remove_all(job / "frames");
  std::ofstream(job / "frames") << "not a directory";
  EXPECT_EQ(run(*c, PlcCommandCode::capture, 2), ResultCode::storage_failed);
  EXPECT_EQ(c->machine_snapshot().captures().size(), 1u);
  EXPECT_EQ(observations_on_disk(job), 1u);
  EXPECT_EQ(c->registers(0)[state_reg::kState], static_cast<std::uint16_t>(PlcStateValue::error));
  EXPECT_EQ(c->registers(0)[state_reg::kResultCode], static_cast<std::uint16_t>(ResultCode::storage_failed));

  // Fixed: the job carries on, and the persisted machine still says what the PLC saw.
  fs::remove(job / "frames");
  fs::create_directories(job / "frames");
  EXPECT_EQ(run(*c, PlcCommandCode::capture, 2), ResultCode::ok);
  EXPECT_EQ(observations_on_disk(job), 2u);
  JobStore again(config_.storage.state_directory, config_.storage.keep_jobs);
  auto restarted = controller(again);
  restarted->restore();
  EXPECT_EQ(restarted->registers(0)[state_reg::kImagesInJob], 2);
  EXPECT_EQ(restarted->registers(0)[state_reg::kAckRequestId], c->registers(0)[state_reg::kAckRequestId]);
}

// A real filesystem that fills up, then turns read-only, under a running job: a small tmpfs
// mounted as the state directory (needs root and mount permission; skipped otherwise).
class SmallFilesystem {
 public:
  explicit SmallFilesystem(fs::path where) : where_(std::move(where)) {
    fs::create_directories(where_);
    mounted_ = ::mount("tmpfs", where_.c_str(), "tmpfs", 0, "size=48m,mode=0750") == 0;
  }
  ~SmallFilesystem() {
    if (mounted_) ::umount2(where_.c_str(), MNT_DETACH);
  }
  SmallFilesystem(const SmallFilesystem&) = delete;
  SmallFilesystem& operator=(const SmallFilesystem&) = delete;
  bool mounted() const { return mounted_; }
  // Writes a filler file until the filesystem says ENOSPC; returns the bytes written.
  std::size_t fill() {
    std::ofstream out(where_ / "filler", std::ios::binary);
    const std::string block(64 * 1024, 'x');
    std::size_t n = 0;
    while (out.write(block.data(), static_cast<std::streamsize>(block.size())) && out.flush()) n += block.size();
    return n;
  }
  void empty() { fs::remove(where_ / "filler"); }
  bool set_read_only(bool ro) {
    return ::mount("tmpfs", where_.c_str(), "tmpfs", ro ? (MS_REMOUNT | MS_RDONLY) : static_cast<unsigned long>(MS_REMOUNT), "size=48m,mode=0750") == 0;
  }

 private:
  fs::path where_;
  bool mounted_ = false;
};

TEST_F(ControllerStorage, FilesystemFullThenReadOnlyMidJobIsStorageFailedAndLosesNothing) {
  SmallFilesystem small(dir_ / "small");
  if (!small.mounted()) GTEST_SKIP() << "cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)";
  const fs::path state = dir_ / "small" / "state";
  JobStore store(state, 2);
  ASSERT_TRUE(store.open().ok());
  auto c = controller(store);
  ASSERT_EQ(run(*c, PlcCommandCode::new_job, 0, 9), ResultCode::ok);
  ASSERT_EQ(run(*c, PlcCommandCode::capture, 1), ResultCode::ok);
  const fs::path job = store.job_directory(c->current_serial());
  ASSERT_EQ(observations_on_disk(job), 1u);

  // Full: ENOSPC while the frame is written. The capture's crop and events are written off the
  // worker; they are on disk first, so what fills the disk is the filler alone.
  ASSERT_TRUE(c->wait_background_idle(std::chrono::seconds(30)));
  ASSERT_GT(small.fill(), 0u);
  EXPECT_EQ(run(*c, PlcCommandCode::capture, 2), ResultCode::storage_failed);
  EXPECT_EQ(c->machine_snapshot().captures().size(), 1u);
  EXPECT_EQ(observations_on_disk(job), 1u);
  EXPECT_EQ(c->registers(0)[state_reg::kResultCode], static_cast<std::uint16_t>(ResultCode::storage_failed));

  // Space again: the job carries on.
  small.empty();
  ASSERT_EQ(run(*c, PlcCommandCode::capture, 2), ResultCode::ok);
  EXPECT_EQ(observations_on_disk(job), 2u);

  // Read-only (EROFS even for root). A remount to read-only is refused (EBUSY) while a file is
  // open for writing, so the background writers finish first.
  ASSERT_TRUE(c->wait_background_idle(std::chrono::seconds(30)));
  ASSERT_TRUE(small.set_read_only(true));
  EXPECT_EQ(run(*c, PlcCommandCode::capture, 3), ResultCode::storage_failed);
  EXPECT_EQ(run(*c, PlcCommandCode::new_job, 0, 10), ResultCode::storage_failed);
  EXPECT_EQ(c->machine_snapshot().captures().size(), 2u);
  EXPECT_EQ(observations_on_disk(job), 2u);

  // A restart on the read-only disk finds the job as the PLC last saw it persisted.
  JobStore again(state, 2);
  auto restarted = controller(again);
  restarted->restore();
  EXPECT_EQ(restarted->registers(0)[state_reg::kImagesInJob], 2);
  EXPECT_EQ(restarted->registers(0)[state_reg::kJobNumber], 9);

  ASSERT_TRUE(small.set_read_only(false));
  EXPECT_EQ(run(*c, PlcCommandCode::capture, 3), ResultCode::ok);
  EXPECT_EQ(observations_on_disk(job), 3u);
}

// The report's crop: cut from the frame in memory at CAPTURE, written off the worker into
// crops/, named with its place in the frame by the capture's detection, beside the fitted edges.
// The frames/ folder still counts capture attempts alone (a restored job names its next frame
// after them).
TEST_F(ControllerStorage, CaptureCutsTheReportCropAndWritesItOffTheWorker) {
  JobStore store(dir_ / "state", 2);
  ASSERT_TRUE(store.open().ok());
  {
    auto c = controller(store);
    ASSERT_EQ(run(*c, PlcCommandCode::new_job, 0, 1), ResultCode::ok);
    ASSERT_EQ(run(*c, PlcCommandCode::capture, 1), ResultCode::ok);
    ASSERT_TRUE(c->wait_background_idle(std::chrono::seconds(30)));
    const JobCapture cap = c->machine_snapshot().captures().back();
    ASSERT_TRUE(cap.detection.contains("edges"));
    ASSERT_FALSE(cap.detection["edges"].empty());
    const double outer = cap.detection["edges"][0]["semi_major_px"].get<double>();
    const ImageCrop want = crop_square(frame_.view(), cap.pixel.x(), cap.pixel.y(), std::max(48.0, target_crop_half_px(outer)));
    ASSERT_TRUE(cap.detection.contains("crop"));
    const json& crop = cap.detection["crop"];
    EXPECT_EQ(crop["origin_px"][0].get<int>(), want.x0);
    EXPECT_EQ(crop["origin_px"][1].get<int>(), want.y0);
    EXPECT_EQ(crop["frame_size_px"][0].get<int>(), frame_.width);
    EXPECT_EQ(crop["frame_size_px"][1].get<int>(), frame_.height);
    const fs::path job = store.job_directory(c->machine_snapshot().job_serial());
    const GreyImage written = files::read_grey_image(job / crop["file"].get<std::string>());
    EXPECT_EQ(written.width, want.image.width);
    EXPECT_EQ(written.height, want.image.height);
    EXPECT_TRUE(written.pixels == want.image.pixels) << "the crop is the frame's pixels, losslessly";
    // The session on disk names it too (the report reads the session).
    std::ifstream in(job / "session.json");
    std::stringstream text;
    text << in.rdbuf();
    EXPECT_EQ(parse_session_text(text.str()).observations.front().detection["crop"], crop);
  }
  auto again = controller(store);
  ASSERT_EQ(again->restore().find("restore failed"), std::string::npos);
  ASSERT_EQ(run(*again, PlcCommandCode::capture, 1), ResultCode::ok);
  EXPECT_EQ(again->machine_snapshot().captures().back().frame_file, "frames/capture_002_p1.png");
}

// At its trigger this camera writes the robot's samples as a pose stream that paused delivers
// them: after the last sample (at `last`), nothing for `gap`, then every 4 ms up to just after
// the frame, which is taken 80 ms after `last`. The robot never moves.
class PoseGapCamera final : public CameraPort {
 public:
  PoseGapCamera(GreyImage frame, PoseStore& poses, std::chrono::milliseconds gap)
      : frame_(std::move(frame)), poses_(poses), gap_ns_(gap.count() * 1'000'000) {}
  void set_last_sample(HostTimeNs last) { last_ = last; }
  bool open() noexcept override { return true; }
  void close() noexcept override {}
  CaptureResult capture(std::chrono::milliseconds) noexcept override {
    constexpr HostTimeNs kStep = 4'000'000;
    const HostTimeNs t_frame = last_ + 80'000'000;
    for (HostTimeNs t = last_ + std::max(kStep, gap_ns_); t <= t_frame + kStep; t += kStep) {
      PoseSample s;
      s.host_time_ns = t;
      s.position = {1000, -1200, 1100};
      s.sequence = ++sequence_;
      poses_.push(s);
    }
    return cellalign::testing::frame_captured(frame_, 1, t_frame);
  }
  CameraStatus status() const noexcept override { return cellalign::testing::camera_link_up(); }

 private:
  GreyImage frame_;
  PoseStore& poses_;
  HostTimeNs last_ = 0;
  HostTimeNs gap_ns_;
  std::uint64_t sequence_ = 1'000'000;
};

// A gap in the pose stream inside the stillness window at the exposure is the pose link's
// failure, POSE_STALE, and nothing is accepted; before, it was ROBOT_MOVING "0.000 mm". The same
// capture with the stream whole is accepted, so the fake itself is not what refuses.
TEST_F(ControllerStorage, PoseGapAtTheExposureIsPoseStaleNotRobotMoving) {
  stop_feeder();
  JobStore store(dir_ / "state", 2);
  ASSERT_TRUE(store.open().ok());
  ASSERT_GE(config_.robot.max_pose_gap_ms, 10.0);  // 4 ms samples either side of the frame
  ASSERT_LE(config_.robot.stillness.window_ms, 60.0);  // the window at the frame holds the 60 ms gap
  struct Case {
    std::chrono::milliseconds gap;
    ResultCode expected;
    std::size_t images;
  };
  for (const Case& k : {Case{std::chrono::milliseconds(60), ResultCode::pose_stale, 0},
                        Case{std::chrono::milliseconds(0), ResultCode::ok, 1}}) {
    SCOPED_TRACE("gap " + std::to_string(k.gap.count()) + " ms");
    PoseGapCamera camera(frame_, poses_, k.gap);
    auto c = controller(store, &camera);
    ASSERT_EQ(run(*c, PlcCommandCode::new_job, 0, 1), ResultCode::ok);
    poses_.clear();
    // A still robot over the last 300 ms, and 20 ms ahead (the check before the trigger then
    // finds it fresh even if this thread is descheduled a while).
    const HostTimeNs last = monotonic_now_ns() + 20'000'000;
    std::uint64_t sequence = 0;
    for (HostTimeNs t = last - 300'000'000; t <= last; t += 4'000'000) {
      PoseSample s;
      s.host_time_ns = t;
      s.position = {1000, -1200, 1100};
      s.sequence = ++sequence;
      poses_.push(s);
    }
    camera.set_last_sample(last);
    EXPECT_EQ(run(*c, PlcCommandCode::capture, 1), k.expected);
    EXPECT_EQ(c->machine_snapshot().captures().size(), k.images);
    ASSERT_TRUE(c->wait_background_idle(std::chrono::seconds(30)));
  }
}

TEST_F(ControllerStorage, UnusableStateDirectoryRefusesNewJobs) {
  // The state directory's place is taken by a file: nothing can be created below it.
  std::ofstream(dir_ / "state") << "x";
  JobStore store(dir_ / "state", 2);
  EXPECT_FALSE(store.open().ok());
  auto c = controller(store);
  EXPECT_EQ(run(*c, PlcCommandCode::new_job, 0, 1), ResultCode::storage_failed);
  EXPECT_FALSE(c->machine_snapshot().has_job());
}

TEST_F(ControllerStorage, OldJobsAreKeptUpToKeepJobs) {
  JobStore store(config_.storage.state_directory, 2);
  ASSERT_TRUE(store.open().ok());
  auto c = controller(store);
  for (std::uint16_t j = 1; j <= 4; ++j) ASSERT_EQ(run(*c, PlcCommandCode::new_job, 0, j), ResultCode::ok);
  std::size_t dirs = 0;
  for (const auto& e : fs::directory_iterator(dir_ / "state" / "jobs")) dirs += e.is_directory() ? 1 : 0;
  EXPECT_EQ(dirs, 2u);
  EXPECT_TRUE(fs::exists(store.job_directory(c->current_serial())));
}

}  // namespace
}  // namespace cellalign::daemon
