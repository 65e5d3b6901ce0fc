// cellalign replay JOBDIR: runs a recorded job through the daemon's controller again, on the
// replay camera (the job's frames, with their recorded times) and the job's pose logs (preloaded
// into the pose store), under a clock that shows each capture its recorded time. Every input is
// what the daemon saw the first time, so the result must be the same to the last digit; the
// command compares it with the job's result.json and says so.
#include <chrono>
#include <algorithm>
#include <optional>
#include <filesystem>
#include <iostream>
#include <memory>
#include <stdexcept>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "cellalign/daemon/config.hpp"
#include "cellalign/daemon/controller.hpp"
#include "cellalign/daemon/job_store.hpp"
#include "cellalign/job.hpp"
#include "cellalign/replay/replay_camera.hpp"
#include "cellalign/replay/replay_pose_source.hpp"
#include "commands.hpp"
#include "cellalign/provenance.hpp"
#include "files.hpp"

namespace cellalign::cli {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

// The recorded time: set before each capture; a wait moves it on. The pose store sees the
// recorded samples up to the time the clock shows, as the daemon saw them then.
class ReplayClock final : public daemon::Clock {
 public:
  explicit ReplayClock(replay::ReplayPoseSource& poses) : poses_(poses) {}
  HostTimeNs now() const noexcept override { return now_; }
  void sleep_ms(double ms) noexcept override { set(now_ + static_cast<HostTimeNs>(ms * 1e6)); }
  void set(HostTimeNs t) noexcept {
    now_ = t;
    poses_.feed_until(t);
  }
  // The wall time the recorded SOLVE saw, as far as the result tells it (its calibration ages):
  // the replay then judges the calibration's age as the cell did.
  std::int64_t utc_seconds() const noexcept override { return utc_ ? *utc_ : Clock::utc_seconds(); }
  void set_utc(std::optional<std::int64_t> utc) noexcept { utc_ = utc; }

 private:
  replay::ReplayPoseSource& poses_;
  HostTimeNs now_ = 0;
  std::optional<std::int64_t> utc_;
};

// A wall time at which the recorded SOLVE's calibration ages come out the same. Each dated block
// says the SOLVE was in [date + age days, date + age days + 1 day); the latest of those lower
// bounds lies in all of them. nullopt when the result records no dated calibration.
std::optional<std::int64_t> recorded_solve_utc(const fs::path& result_file) {
  std::optional<std::int64_t> latest;
  try {
    const json r = parse_json_text(read_file_bounded(result_file));
    const auto ages = r.find("calibration_age");
    if (ages == r.end() || !ages->is_object()) return std::nullopt;
    for (const char* block : {"camera", "hand_eye"}) {
      const auto b = ages->find(block);
      if (b == ages->end() || !b->is_object()) continue;
      const auto date = b->find("utc_date");
      const auto days = b->find("age_days");
      if (date == b->end() || days == b->end() || !date->is_string() || !days->is_number_integer()) continue;
      if (const auto t = parse_utc_date(date->get<std::string>())) {
        const std::int64_t lower = *t + days->get<std::int64_t>() * 86400;
        latest = latest ? std::max(*latest, lower) : lower;
      }
    }
  } catch (const std::exception&) {
    return std::nullopt;
  }
  return latest;
}

struct ReplayArgs {
  std::string job;
  std::string out;
  bool json_output = false;
};

int run_replay(const ReplayArgs& a) {
  const fs::path job(a.job);
  // Unreadable or damaged job files are bad input (exit 2); everything after is a replay that
  // ran and failed or differed (exit 1).
  struct BadJob : std::invalid_argument {
    using std::invalid_argument::invalid_argument;
  };
  // The configuration the job ran with, and where this replay may write.
  const fs::path config_file = job / "job_config.json";
  const fs::path out =
      a.out.empty() ? fs::temp_directory_path() / ("cellalign-replay-" + std::to_string(::getpid())) : fs::path(a.out);
  fs::remove_all(out / "state");
  json document;
  JobMachine recorded({1, 4, 3, 1000});
  daemon::DaemonConfig config;
  try {
    document = parse_json_text(read_file_bounded(config_file));
    if (!document.is_object()) throw std::runtime_error(config_file.string() + ": not a configuration");
    document["storage"]["state_directory"] = (out / "state").string();
    config = daemon::parse_config(document.dump(), config_file);
    recorded = JobMachine({config.cell.points.size(), 4, 3, 1000});
    recorded.restore(parse_json_text(read_file_bounded(job / "job.json")));
  } catch (const std::exception& e) {
    throw BadJob(e.what());
  }
  if (recorded.captures().empty()) throw BadJob((job / "job.json").string() + ": the job has no capture");

  // Frames in capture order with their recorded times; every pose logged around them.
  std::vector<replay::ReplayFrame> frames;
  std::vector<PoseSample> samples;
  try {
    for (const JobCapture& c : recorded.captures()) {
      frames.push_back({(job / c.frame_file).string(), c.frame_id, 0, c.frame_time_ns});
      const std::vector<PoseSample> log = replay::load_pose_log((job / c.pose_log_file).string());
      samples.insert(samples.end(), log.begin(), log.end());
    }
  } catch (const std::exception& e) {
    throw BadJob(e.what());
  }
  std::stable_sort(samples.begin(), samples.end(),
                   [](const PoseSample& x, const PoseSample& y) { return x.host_time_ns < y.host_time_ns; });
  // Windows of neighbouring captures overlap: keep each sample once.
  samples.erase(std::unique(samples.begin(), samples.end(),
                            [](const PoseSample& x, const PoseSample& y) {
                              return x.host_time_ns == y.host_time_ns && x.sequence == y.sequence;
                            }),
                samples.end());

  PoseStore store(samples.size() + 16);
  replay::ReplayPoseSource poses(samples, store, {replay::ReplayPoseMode::stepped, false});
  replay::ReplayCamera camera(frames);
  if (!poses.open() || !poses.start()) throw std::runtime_error("the pose logs hold no sample");
  if (!camera.open()) throw std::runtime_error("replay camera: " + camera.status().last_error);

  daemon::JobStore job_store(config.storage.state_directory, 2);
  if (const daemon::StoreResult r = job_store.open(); !r.ok()) throw std::runtime_error(r.error);
  ReplayClock clock(poses);
  daemon::ControllerPorts ports;
  ports.camera = &camera;
  ports.poses = &store;
  ports.pose_link_status = [&poses] { return poses.status(); };
  daemon::CellController controller(config, ports, job_store, clock);

  std::uint16_t request = 0;
  auto command = [&](PlcCommandCode code, std::uint16_t point, std::uint16_t job_number) {
    PlcCommand c;
    c.command = static_cast<std::uint16_t>(code);
    c.request_id = ++request;
    c.point_number = point;
    c.job_number = job_number;
    controller.submit(c);
    controller.run_pending();
    return controller.machine_snapshot().result_code();
  };
  clock.set(recorded.captures().front().frame_time_ns);
  if (ResultCode rc = command(PlcCommandCode::new_job, 0, recorded.job_number()); rc != ResultCode::ok)
    throw std::runtime_error(std::string("NEW_JOB: ") + to_string(rc));
  json captures = json::array();
  bool same_pixels = true;
  std::size_t done = 0;
  for (const JobCapture& c : recorded.captures()) {
    std::cerr << "\rreplaying capture " << ++done << " of " << recorded.captures().size() << std::flush;
    // Shortly before the frame, when the PLC's CAPTURE arrived with the robot still.
    clock.set(c.frame_time_ns - 1'000'000);
    const ResultCode rc = command(PlcCommandCode::capture, static_cast<std::uint16_t>(c.point + 1), 0);
    const JobMachine m = controller.machine_snapshot();
    const bool accepted = rc == ResultCode::ok;
    const bool same = accepted && m.captures().back().pixel == c.pixel &&
                      m.captures().back().base_from_flange.matrix() == c.base_from_flange.matrix();
    same_pixels = same_pixels && same;
    captures.push_back({{"point", c.point + 1}, {"result", to_string(rc)}, {"identical", same}});
  }
  std::cerr << "\n";
  clock.set_utc(recorded_solve_utc(job / "result.json"));
  const ResultCode solve_code = command(PlcCommandCode::solve, 0, 0);
  // The command log and the report are written off the worker, as in the daemon: let them
  // finish, so the replay directory holds them (and a temporary one is removed after them).
  if (!controller.wait_background_idle(std::chrono::minutes(5)))
    std::cerr << "replay: the command log or the report was still being written after 5 min\n";

  const fs::path replay_result = job_store.job_directory(controller.current_serial()) / "result.json";
  bool identical = false;
  json diff = json::object();
  if (fs::exists(job / "result.json") && fs::exists(replay_result)) {
    json original = parse_json_text(read_file_bounded(job / "result.json"));
    json again = parse_json_text(read_file_bounded(replay_result));
    // The job block names the run (serial, sequence); timing differs by nature.
    for (json* j : {&original, &again}) {
      j->erase("job");
      if (j->contains("stats")) (*j)["stats"].erase("time_us");
    }
    identical = original == again;
    for (const char* key : {"base_from_workpiece", "base_from_workpiece_kuka", "rms_px", "predicted_error_mm"})
      if (original.contains(key) && again.contains(key) && original[key] != again[key]) diff[key] = {original[key], again[key]};
  }
  const json report = {{"job", job.string()},
                       {"captures", captures},
                       {"captures_identical", same_pixels},
                       {"solve", to_string(solve_code)},
                       {"result_identical", identical},
                       {"differences", diff},
                       {"replay_directory", job_store.job_directory(controller.current_serial()).string()}};
  if (a.json_output) {
    std::cout << report.dump(2) << "\n";
  } else {
    std::cout << "replayed " << recorded.captures().size() << " captures of job " << recorded.job_number() << " from "
              << job.string() << "\n"
              << "captures: " << (same_pixels ? "every pixel and pose identical" : "DIFFERENT (see --json)") << "\n"
              << "SOLVE: " << to_string(solve_code) << "; result "
              << (identical ? "identical to the recorded result.json, to the last digit" : "DIFFERS from the recorded result.json")
              << "\n";
    if (!diff.empty()) std::cout << diff.dump(2) << "\n";
  }
  if (a.out.empty()) fs::remove_all(out);  // a temporary replay leaves nothing behind
  return identical && same_pixels ? kExitOk : kExitSolveFailed;
}

}  // namespace

void add_replay_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<ReplayArgs>();
  CLI::App* cmd = app.add_subcommand("replay", "Run a recorded job directory through the daemon's controller again");
  cmd->footer("Example:\n  cellalign replay /var/lib/cellalign/jobs/job-000012\n"
              "Exit codes: 0 captures and result identical to the recording, 1 they differ or the replay failed, "
              "2 the job directory is unreadable.");
  cmd->add_option("job", args->job, "job directory (job.json, job_config.json, frames/, poses/, result.json)")->required();
  cmd->add_option("--out", args->out, "where the replayed job is written (default a temporary directory)");
  cmd->add_flag("--json", args->json_output, "print the comparison as JSON");
  cmd->callback([args, &exit_code] {
    try {
      exit_code = run_replay(*args);
    } catch (const std::invalid_argument& e) {
      std::cerr << "cellalign replay: " << e.what() << "\n";
      exit_code = kExitBadInput;
    } catch (const std::exception& e) {
      std::cerr << "cellalign replay: " << e.what() << "\n";
      exit_code = kExitSolveFailed;
    }
  });
}

}  // namespace cellalign::cli
