#include "cellalign/daemon/controller.hpp"
#include "cellalign/provenance.hpp"

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <filesystem>
#include <optional>
#include <thread>

#include <spdlog/fmt/fmt.h>
#include <spdlog/spdlog.h>

#include "cellalign/daemon/report.hpp"
#include "cellalign/daemon/files.hpp"
#include "cellalign/detection.hpp"
#include "cellalign/detection_json.hpp"
#include "cellalign/hole_correction.hpp"
#include "cellalign/pose_log.hpp"
#include "cellalign/session.hpp"
#include "cellalign/solver.hpp"

namespace cellalign::daemon {

using nlohmann::json;

HostTimeNs monotonic_now_ns() noexcept {
  timespec ts{};
  ::clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<HostTimeNs>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

HostTimeNs SteadyClock::now() const noexcept { return monotonic_now_ns(); }

std::int64_t Clock::utc_seconds() const noexcept {
  return std::chrono::duration_cast<std::chrono::seconds>(std::chrono::system_clock::now().time_since_epoch()).count();
}

namespace {

std::optional<std::int64_t> age_days(const std::optional<std::int64_t>& dated, std::int64_t now) noexcept {
  if (!dated) return std::nullopt;
  const std::int64_t d = now - *dated;
  return d >= 0 ? d / 86400 : -((-d + 86399) / 86400);
}

std::uint16_t age_register(const std::optional<std::int64_t>& days) noexcept {
  if (!days) return plc::kAgeUnknown;
  return static_cast<std::uint16_t>(std::clamp<std::int64_t>(*days, 0, plc::kAgeUnknown - 1));
}

}  // namespace

CalibrationAges calibration_ages(const DaemonConfig& config, std::int64_t now_utc_seconds) noexcept {
  return {age_days(config.camera_calibrated_utc, now_utc_seconds), age_days(config.hand_eye_calibrated_utc, now_utc_seconds)};
}

std::string calibration_age_line(const DaemonConfig& config, std::int64_t now_utc_seconds) {
  const CalibrationAges ages = calibration_ages(config, now_utc_seconds);
  const auto part = [](const char* what, const std::optional<std::int64_t>& dated, const std::optional<std::int64_t>& days) {
    if (!dated) return std::string(what) + " not dated (no provenance in the cell file)";
    return fmt::format("{} {} ({} days)", what, format_utc_date(*dated), *days);
  };
  std::string line = "calibration: " + part("camera", config.camera_calibrated_utc, ages.camera_days) + ", " +
                     part("hand-eye", config.hand_eye_calibrated_utc, ages.hand_eye_days);
  line += config.tolerances.max_calibration_age_days > 0
              ? fmt::format("; max_calibration_age_days {}", config.tolerances.max_calibration_age_days)
              : std::string("; age not checked (max_calibration_age_days 0)");
  for (const std::string& w : calibration_age_warnings(ages, config.tolerances)) line += "; WARN: " + w;
  return line;
}

void SteadyClock::sleep_ms(double ms) noexcept {
  if (ms <= 0) return;
  std::this_thread::sleep_for(std::chrono::microseconds(static_cast<std::int64_t>(ms * 1000.0)));
}

namespace {

constexpr HostTimeNs ns_from_ms(double ms) noexcept { return static_cast<HostTimeNs>(ms * 1e6); }

JobMachineOptions machine_options(const DaemonConfig& c) {
  JobMachineOptions o;
  o.point_count = c.cell.points.size();
  return o;
}

std::string capture_name(std::uint32_t attempt, std::size_t point) {
  char name[64];
  std::snprintf(name, sizeof name, "capture_%03u_p%zu", attempt, point + 1);
  return name;
}

ResultCode code_of(DetectionStatus s) noexcept {
  return s == DetectionStatus::several_targets ? ResultCode::multiple_targets : ResultCode::target_not_found;
}

ResultCode code_of(CaptureStatus s) noexcept {
  switch (s) {
    case CaptureStatus::ok: return ResultCode::ok;
    case CaptureStatus::timeout: return ResultCode::capture_timeout;
    default: return ResultCode::camera_unavailable;
  }
}

ResultCode code_of(SolveStatus s) noexcept {
  switch (s) {
    case SolveStatus::ok: return ResultCode::ok;
    case SolveStatus::too_few_observations:
    case SolveStatus::too_few_points: return ResultCode::not_enough_data;
    case SolveStatus::internal_error: return ResultCode::internal;
    default: return ResultCode::solve_failed;
  }
}

}  // namespace

json job_session_document(const DaemonConfig& config, const JobMachine& machine) {
  json doc = config.cell_template;
  json observations = json::array();
  std::size_t k = 0;
  for (const JobCapture& c : machine.captures()) {
    json o = {{"point", config.cell.points[c.point].id},
              {"base_from_flange", matrix_to_json(c.base_from_flange.matrix())},
              {"pixel", {c.pixel.x(), c.pixel.y()}},
              {"image", c.frame_file},
              {"id", "capture " + std::to_string(++k)},
              {"timestamp", std::to_string(c.frame_time_ns)},
              {"detection", c.detection}};
    observations.push_back(std::move(o));
  }
  doc["observations"] = std::move(observations);
  doc["job"] = {{"job_number", machine.job_number()}, {"serial", machine.job_serial()}, {"config_digest", config.digest}};
  return doc;
}

CellController::CellController(const DaemonConfig& config, ControllerPorts ports, JobStore& store, Clock& clock)
    : config_(config),
      ports_(std::move(ports)),
      store_(store),
      clock_(clock),
      machine_(machine_options(config)),
      report_thread_(std::make_unique<TaskThread>("cellalign-report", 10, true)),
      log_thread_(std::make_unique<TaskThread>("cellalign-log")) {}

CellController::~CellController() { stop(); }

void CellController::set_on_change(std::function<void()> on_change) {
  std::lock_guard lock(mutex_);
  on_change_ = std::move(on_change);
}

void CellController::changed() noexcept {
  std::function<void()> f;
  {
    std::lock_guard lock(mutex_);
    f = on_change_;
  }
  if (f) f();
}

std::string CellController::restore() noexcept {
  try {
    std::string error;
    const std::optional<json> doc = store_.load_machine(error);
    if (!doc) {
      if (error.empty()) return "no persisted job (first start)";
      const std::filesystem::path p = store_.state_directory() / "machine.json";
      std::error_code ec;
      std::filesystem::rename(p, p.string() + ".damaged", ec);
      return "persisted state unreadable, kept as machine.json.damaged, starting without a job: " + error;
    }
    JobMachine m(machine_options(config_));
    try {
      m.restore(*doc);
    } catch (const std::exception& e) {
      const std::filesystem::path p = store_.state_directory() / "machine.json";
      std::error_code ec;
      std::filesystem::rename(p, p.string() + ".damaged", ec);
      return std::string("persisted state refused, kept as machine.json.damaged, starting without a job: ") + e.what();
    }
    std::uint32_t attempts = 0;
    if (m.has_job()) {
      std::error_code ec;
      for (std::filesystem::directory_iterator it(store_.job_directory(m.job_serial()) / "frames", ec), end;
           !ec && it != end; it.increment(ec))
        ++attempts;
    }
    // A job without captures yet takes the configuration it is restored under (after a reload).
    std::string rewritten;
    if (m.has_job() && m.captures().empty()) rewritten = write_job_config(m.job_serial());
    {
      std::lock_guard lock(mutex_);
      machine_ = std::move(m);
      attempts_in_job_ = attempts;
      restored_with_ack_ = machine_.ack_request_id() != 0;
      commands_since_restore_ = false;
    }
    const JobMachine& r = machine_;
    char line[200];
    std::snprintf(line, sizeof line, "restored: job %u (serial %u) with %zu captures, %s, result sequence %u, last ack %u code %s",
                  r.job_number(), r.job_serial(), r.captures().size(), r.result() ? "result valid" : "no result",
                  r.result_sequence(), r.ack_request_id(), to_string(r.result_code()));
    return rewritten.empty() ? std::string(line) : std::string(line) + "; job_config.json not rewritten: " + rewritten;
  } catch (const std::exception& e) {
    return std::string("restore failed: ") + e.what();
  }
}

void CellController::submit(const PlcCommand& command) noexcept {
  try {
    bool queued = false;
    CommandDecision d;
    std::uint32_t serial = 0;
    {
      std::lock_guard lock(mutex_);
      // After a restart the server has forgotten the request ids it saw; a PLC that rewrites
      // its whole command block cyclically sends the last acknowledged id again. That value is
      // not new to the PLC: it was executed before the restart, so it is not run twice.
      const bool first_after_restore = restored_with_ack_ && !commands_since_restore_;
      commands_since_restore_ = true;
      if (first_after_restore && command.request_id == machine_.ack_request_id()) {
        spdlog::info("request {} was executed before the restart; not run again", command.request_id);
        return;
      }
      d = machine_.on_command(command);
      serial = machine_.job_serial();
      if (d.start != JobOperation::none) {
        queue_.push_back({command, d});
        queued = true;
      } else {
        last_record_ = CommandRecord{command, JobOperation::none, d.code, d.detail};
      }
    }
    if (queued) {
      wake_.notify_one();
    } else {
      log_event({command, d}, d.code, d.detail, serial);
    }
    changed();
  } catch (...) {
    // Allocation failure while queueing: the PLC sees no acknowledgement and times out.
  }
}

void CellController::stop() noexcept {
  {
    std::lock_guard lock(mutex_);
    stopping_ = true;
  }
  wake_.notify_all();
}

void CellController::run_worker() noexcept {
  for (;;) {
    std::optional<Pending> p;
    {
      std::unique_lock lock(mutex_);
      wake_.wait_for(lock, std::chrono::milliseconds(100), [&] { return stopping_ || !queue_.empty(); });
      worker_ticks_.fetch_add(1, std::memory_order_relaxed);
      if (stopping_) return;
      if (queue_.empty()) continue;
      p = queue_.front();
      queue_.pop_front();
    }
    run(*p);
  }
}

bool CellController::run_pending() noexcept {
  std::optional<Pending> p;
  {
    std::lock_guard lock(mutex_);
    if (queue_.empty()) return false;
    p = queue_.front();
    queue_.pop_front();
  }
  run(*p);
  return true;
}

void CellController::run(const Pending& p) noexcept {
  std::string detail;
  ResultCode code = ResultCode::internal;
  capture_retries_ = {};
  pending_crop_ = nullptr;
  operation_started_ns_.store(std::max<HostTimeNs>(1, clock_.now()), std::memory_order_relaxed);
  if (fault_hang_ms_ > 0) std::this_thread::sleep_for(std::chrono::milliseconds(fault_hang_ms_));
  try {
    switch (p.decision.start) {
      case JobOperation::new_job: code = do_new_job(p, detail); break;
      case JobOperation::capture: code = do_capture(p, detail); break;
      case JobOperation::solve: code = do_solve(p, detail); break;
      case JobOperation::abort_job: code = do_abort(p, detail); break;
      case JobOperation::none: return;
    }
  } catch (const std::exception& e) {
    // Whatever went wrong, the machine must leave BUSY with a code.
    detail = std::string("internal error: ") + e.what();
    code = ResultCode::internal;
    std::lock_guard lock(mutex_);
    if (machine_.busy()) {
      switch (machine_.operation()) {
        case JobOperation::new_job: machine_.finish_new_job(code, 0, 0); break;
        case JobOperation::capture: machine_.finish_capture(code, std::nullopt, std::nullopt, 0); break;
        case JobOperation::solve: machine_.finish_solve(code, std::nullopt); break;
        case JobOperation::abort_job: machine_.finish_abort(code); break;
        case JobOperation::none: break;
      }
    }
  }
  operation_started_ns_.store(0, std::memory_order_relaxed);
  std::uint32_t serial = 0;
  {
    std::lock_guard lock(mutex_);
    serial = machine_.job_serial();
    last_record_ = CommandRecord{p.command, p.decision.start, code, detail};
  }
  log_event(p, code, detail, serial, p.decision.start == JobOperation::capture ? &capture_retries_ : nullptr);
  changed();
  if (p.decision.start == JobOperation::capture && code == ResultCode::ok && pending_crop_) report_thread_->post(std::move(pending_crop_));
  pending_crop_ = nullptr;
  // The report for people, after the PLC has its answer, off the worker: queued behind the
  // SOLVE's event on the log thread (the report reads events.jsonl), then written on the report
  // thread, so the next command never waits for it.
  if (p.decision.start == JobOperation::solve && serial != 0) {
    const std::filesystem::path job = store_.job_directory(serial);
    TaskThread* reports = report_thread_.get();
    log_thread_->post([reports, job] {
      reports->post([job] {
        ReportOptions options;
        options.software_version = CELLALIGN_VERSION;
        const std::string error = write_alignment_report(job, options);
        if (!error.empty()) spdlog::warn("job report not written: {}", error);
      });
    });
  }
}

bool CellController::wait_background_idle(std::chrono::milliseconds timeout) const noexcept {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  const auto left = [&] {
    return std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
  };
  // The log thread first: it may still hand a report to the report thread.
  return log_thread_->wait_idle(left()) && report_thread_->wait_idle(left()) && log_thread_->idle();
}

std::string CellController::persist(const JobMachine& m, std::uint32_t serial) {
  const StoreResult r = store_.save_machine(serial, m.to_json());
  return r.error;
}

// The configuration the job runs with, cell inline, so the job directory replays on its own.
std::string CellController::write_job_config(std::uint32_t serial) {
  json job_config = config_.document;
  job_config.erase("cell_file");
  job_config["cell"] = config_.cell_template;
  return store_.write_text(serial, "job_config.json", job_config.dump(1)).error;
}

std::string CellController::write_session(const JobMachine& m, std::uint32_t serial) {
  const std::string text = job_session_document(config_, m).dump(1);
  return store_.write_text(serial, "session.json", text).error;
}

ResultCode CellController::do_new_job(const Pending& p, std::string& detail) {
  JobMachine next = machine_snapshot();
  const std::uint32_t serial = std::max(store_.next_serial(), next.job_serial() + 1);
  next.finish_new_job(ResultCode::ok, p.decision.job_number, serial);
  std::string error = store_.create_job(serial).error;
  if (error.empty()) error = write_job_config(serial);
  if (error.empty()) error = write_session(next, serial);
  if (error.empty()) error = persist(next, serial);
  std::lock_guard lock(mutex_);
  if (!error.empty()) {
    detail = "cannot persist the new job: " + error;
    machine_.finish_new_job(ResultCode::storage_failed, 0, 0);
    return ResultCode::storage_failed;
  }
  machine_ = std::move(next);
  attempts_in_job_ = 0;
  detail = "job directory " + store_.job_directory(serial).string();
  store_.prune(serial);
  return ResultCode::ok;
}

ResultCode CellController::do_capture(const Pending& p, std::string& detail) {
  const std::size_t point = p.decision.point;
  auto refuse = [&](ResultCode code, std::string why, std::optional<Eigen::Vector2d> px = std::nullopt, double q = 0) {
    detail = std::move(why);
    JobMachine after = machine_snapshot();
    after.finish_capture(code, std::nullopt, px, q);
    // A refusal is persisted too, so a restart republishes exactly what the PLC saw; if even
    // that fails the refusal still stands (nothing new was accepted).
    const std::string error = persist(after, after.job_serial());
    if (!error.empty()) detail += "; state not persisted: " + error;
    std::lock_guard lock(mutex_);
    machine_ = std::move(after);
    return code;
  };
  PoseStore& poses = *ports_.poses;
  const RobotLinkConfig& rc = config_.robot;

  // 1. The pose link must be fresh and the robot still (waiting up to still_wait_ms to settle).
  HostTimeNs now = clock_.now();
  CaptureRetries& facts = capture_retries_;
  const auto ms_since = [&](HostTimeNs t0) { return static_cast<double>(clock_.now() - t0) * 1e-6; };
  const HostTimeNs t_start = now;
  if (!poses.fresh(now, rc.max_pose_age_ms)) return refuse(ResultCode::pose_stale, "no robot pose newer than max_pose_age_ms");
  const HostTimeNs wait_until = now + ns_from_ms(config_.still_wait_ms);
  StillnessReport still = poses.stillness(now, rc.stillness);
  while (!still.still && now < wait_until) {
    clock_.sleep_ms(20);
    now = clock_.now();
    still = poses.stillness(now, rc.stillness);
  }
  // A window the samples do not cover (a gap of more than 50 ms, or too short a history) says
  // nothing about motion: the pose link is what failed, so POSE_STALE, not ROBOT_MOVING with
  // 0.000 mm (seen in a loaded run: the robot simulator paused and the refusal read "moved").
  if (!still.still && !still.enough_history)
    return refuse(ResultCode::pose_stale, "the pose stream does not cover the stillness window (a gap or too short a history)");
  if (!still.still)
  {
    char why[160];
    std::snprintf(why, sizeof why, "robot not still: %.3f mm / %.4f deg over the window (limits %.3f mm, %.4f deg)",
                  still.translation_mm, still.rotation_deg, rc.stillness.max_translation_mm, rc.stillness.max_rotation_deg);
    return refuse(ResultCode::robot_moving, why);
  }

  facts.stillness_wait_ms = ms_since(t_start);
  // 2. The frame. What the link absorbed to get it (re-triggers, stream rebuilds) goes into the
  // capture's event and log line (log_event), so a retry that hides a fault shows
  // (docs/daemon.md, "Hidden retries").
  const CameraStatus camera_before = ports_.camera->status();
  const HostTimeNs t_trigger = clock_.now();
  CaptureResult frame = ports_.camera->capture(std::chrono::milliseconds(static_cast<std::int64_t>(config_.camera.frame_timeout_ms)));
  const CameraStatus camera_after = ports_.camera->status();
  facts.trigger_to_frame_ms = ms_since(t_trigger);
  // Counters only grow; a status that failed (zeros) must not wrap into a huge count.
  const auto grown = [](std::uint64_t after, std::uint64_t before) { return after > before ? after - before : 0; };
  facts.retriggers = grown(camera_after.retriggers, camera_before.retriggers);
  facts.stream_rebuilds = grown(camera_after.stream_rebuilds, camera_before.stream_rebuilds);
  facts.resent_packets = grown(camera_after.resent_packets, camera_before.resent_packets);
  if (frame.status != CaptureStatus::ok)
    return refuse(code_of(frame.status), std::string("camera: ") + to_string(frame.status) + ": " + frame.reason);
  const HostTimeNs t_frame = frame.frame.host_time_ns;

  // 3. The pose at the frame's time, and still at that time too. Interpolate between the
  // samples either side of the frame: wait for the first one after it (a replay then finds the
  // very same two neighbours).
  const HostTimeNs t_pose = clock_.now();
  for (const HostTimeNs until = t_frame + ns_from_ms(rc.max_pose_gap_ms);;) {
    const std::optional<PoseSample> newest = poses.latest();
    if ((newest && newest->host_time_ns > t_frame) || clock_.now() >= until) break;
    clock_.sleep_ms(1);
  }
  const PoseQuery pq = poses.pose_at(t_frame, rc.max_pose_gap_ms, rc.max_pose_age_ms);
  if (pq.status != PoseQueryStatus::ok)
    return refuse(ResultCode::pose_stale, std::string("no pose at the frame's time: ") + to_string(pq.status));
  const StillnessReport still_at_frame = poses.stillness(std::max(t_frame, now), rc.stillness);
  if (!still_at_frame.enough_history)
    return refuse(ResultCode::pose_stale, "the pose stream has a gap in the stillness window at the exposure");
  if (!still_at_frame.still) {
    char why[160];
    std::snprintf(why, sizeof why, "robot moved during the exposure: %.3f mm / %.4f deg", still_at_frame.translation_mm,
                  still_at_frame.rotation_deg);
    return refuse(ResultCode::robot_moving, why);
  }
  // The frame and its pose are held: the robot may move on while detection and persistence
  // go on (register 13, docs/plc-interface.md; as Cognex's Exposure Complete). The CAPTURE's
  // result still follows in ack_request_id / result_code.
  exposure_done_request_id_.store(p.command.request_id, std::memory_order_relaxed);
  changed();

  facts.pose_wait_ms = ms_since(t_pose);
  // 4. Detection.
  const HostTimeNs t_detect = clock_.now();
  const DetectionReport det = detect_target(frame.frame.image.view(), config_.detection);
  facts.detection_ms = ms_since(t_detect);

  // 5. Persist the frame and the pose stream whatever the detector said (nothing is lost).
  std::uint32_t attempt = 0, serial = 0;
  {
    std::lock_guard lock(mutex_);
    attempt = ++attempts_in_job_;
    serial = machine_.job_serial();
  }
  const std::string name = capture_name(attempt, point);
  const std::string frame_file = "frames/" + name + ".png";
  const std::string pose_file = "poses/" + name + ".jsonl";
  const HostTimeNs t_write = clock_.now();
  std::string error = store_.write_frame_png(serial, frame_file, frame.frame.image).error;
  facts.frame_write_ms = ms_since(t_write);
  const HostTimeNs t_persist = clock_.now();
  if (error.empty()) {
    // Wait for the samples after the frame to arrive, then log the window around it.
    const HostTimeNs t_end = t_frame + ns_from_ms(config_.storage.pose_log_after_ms);
    while (clock_.now() < t_end && poses.fresh(clock_.now(), rc.max_pose_age_ms)) clock_.sleep_ms(5);
    facts.pose_log_wait_ms = ms_since(t_persist);
    std::vector<PoseSample> window;
    poses.samples_between(t_frame - ns_from_ms(config_.storage.pose_log_before_ms), t_end, window);
    std::string text;
    text.reserve(window.size() * 200);
    char line[kPoseLogMaxLineBytes];
    for (const PoseSample& s : window) {
      const std::size_t n = format_pose_log_line(s, line, sizeof line);
      text.append(line, n);
    }
    error = store_.write_text(serial, pose_file, text).error;
  }
  if (!error.empty()) return refuse(ResultCode::storage_failed, "cannot persist the capture: " + error);

  if (!det.ok()) {
    return refuse(code_of(det.status), std::string("detection: ") + to_string(det.status) + ": " + det.reason + " (frame " +
                                           frame_file + ")");
  }
  const Detection& d = det.targets.front();

  JobCapture c;
  c.point = point;
  c.base_from_flange = pq.sample.base_from_flange();
  c.pixel = d.centre_px;
  c.quality = d.quality;
  c.sigma_px = d.sigma_px;
  c.frame_file = frame_file;
  c.pose_log_file = pose_file;
  c.frame_time_ns = t_frame;
  c.frame_id = frame.frame.frame_id;
  c.request_id = p.command.request_id;
  c.retriggers = facts.retriggers;
  c.stream_rebuilds = facts.stream_rebuilds;
  c.resent_packets = facts.resent_packets;
  c.detection = {{"status", "ok"},
                 {"centre_px", {d.centre_px.x(), d.centre_px.y()}},
                 {"sigma_px", d.sigma_px},
                 {"quality", d.quality},
                 {"perspective_corrected", d.perspective_corrected},
                 {"frame_id", frame.frame.frame_id},
                 {"camera_timestamp_ns", frame.frame.camera_timestamp_ns}};
  if (!d.note.empty()) c.detection["note"] = d.note;
  c.detection["edges"] = detection_edges_to_json(d.edges);
  take_report_crop(serial, name, frame.frame.image, d, c.detection);

  // 6. Session and machine on disk before the PLC sees the acknowledgement.
  JobMachine next = machine_snapshot();
  next.finish_capture(ResultCode::ok, c, d.centre_px, d.quality);
  error = write_session(next, serial);
  if (error.empty()) error = persist(next, serial);
  if (!error.empty()) return refuse(ResultCode::storage_failed, "cannot persist the capture: " + error, d.centre_px, d.quality);
  facts.persist_ms = ms_since(t_persist) - facts.pose_log_wait_ms;
  std::lock_guard lock(mutex_);
  machine_ = std::move(next);
  char line[200];
  std::snprintf(line, sizeof line, "u %.3f v %.3f quality %.3f sigma %.3f px; %zu captures, %zu points", d.centre_px.x(),
                d.centre_px.y(), d.quality, d.sigma_px, machine_.captures().size(), machine_.points_covered());
  detail = line;
  return ResultCode::ok;
}

// The report's crop of this capture, cut now while the frame is in memory (a copy of a few
// hundred kB) and written on the report thread once the capture is acknowledged OK (run()), so
// the report never decodes whole frames again and the acknowledgement does not wait for it. The
// capture's detection names the file, where it lies in the frame and the frame's size; until the
// file exists (or when it never does: a stop, a full disk), or when the report needs more than it
// holds (a centre moved by hole correction), the report reads the frame instead. At least 48 px
// each side of the centre: the report's magnified inset needs up to 41. 16-bit frames get none:
// the report scales them by the whole frame's range.
void CellController::take_report_crop(std::uint32_t serial, const std::string& name, const GreyImage& frame, const Detection& d,
                                      nlohmann::json& detection) noexcept {
  pending_crop_ = nullptr;
  try {
    if (d.edges.empty() || frame.bytes_per_pixel != 1) return;
    const double half = std::max(48.0, target_crop_half_px(d.edges.front().semi_major));
    ImageCrop crop = crop_square(frame.view(), d.centre_px.x(), d.centre_px.y(), half);
    if (crop.image.pixels.empty()) return;
    const std::string file = "crops/" + name + ".png";
    detection["crop"] = {{"file", file}, {"origin_px", {crop.x0, crop.y0}}, {"frame_size_px", {frame.width, frame.height}}};
    JobStore* store = &store_;
    pending_crop_ = [store, serial, file, crop = std::move(crop)] {
      const StoreResult r = store->write_crop_png(serial, file, crop.image);
      if (!r.ok()) spdlog::warn("report crop not written (the report reads the frame instead): {}", r.error);
    };
  } catch (const std::exception& e) {
    detection.erase("crop");
    pending_crop_ = nullptr;
    spdlog::warn("report crop not taken: {}", e.what());
  }
}

ResultCode CellController::do_solve(const Pending&, std::string& detail) {
  JobMachine next = machine_snapshot();
  Session session = parse_session(job_session_document(config_, next));
  SolveProblem problem = solve_problem_from_session(session);
  // The solve uses the exact poses and pixels held (the session's copies are the same doubles).
  SolveReport report = solve_workpiece_pose(problem, config_.solver);
  const std::uint32_t serial = next.job_serial();
  // Drilled holes: the first solve gives each capture's plate normal (from the cell file's
  // surface normals); the stored frames are detected again with it and solved once more.
  json hole_correction;
  if (report.ok() && hole_correction_applies(session, config_.detection)) {
    const std::filesystem::path job_dir = store_.job_directory(serial);
    const std::vector<JobCapture>& captures = next.captures();
    const ObservationImage image_of = [&](std::size_t k) -> std::optional<GreyImage> {
      if (k >= captures.size()) return std::nullopt;
      try {
        return files::read_grey_image(job_dir / captures[k].frame_file);
      } catch (const std::exception&) {
        return std::nullopt;  // counted as no_image, named in the result
      }
    };
    HoleCorrectionOptions hc_options;
    hc_options.detection = config_.detection;
    const HoleCorrectionReport hc = correct_hole_centres(session, problem, report.base_from_workpiece, hc_options, image_of);
    hole_correction = hole_correction_to_json(hc);
    if (hc.corrected > 0) {
      problem = solve_problem_from_session(session);
      report = solve_workpiece_pose(problem, config_.solver);
      // The job's session then holds the centres the published result was solved from, so an
      // offline `cellalign solve` of it gives the same answer.
      // session_to_json writes the camera and hand-eye models only: what the cell's camera and
      // hand_eye blocks carry beyond them (provenance, file names, dates) is copied back from the
      // template. (Extra keys elsewhere, e.g. in locating_points, are not kept yet.)
      json corrected = session_to_json(session);
      for (const char* block : {"camera", "hand_eye"}) {
        const json& from = config_.cell_template[block];
        if (!from.is_object() || !corrected[block].is_object()) continue;
        for (auto it = from.begin(); it != from.end(); ++it)
          if (!corrected[block].contains(it.key()) && it.key() != "camera_from_flange" && it.key() != "flange_from_camera")
            corrected[block][it.key()] = it.value();
      }
      const std::string error = store_.write_text(serial, "session.json", corrected.dump(1)).error;
      if (!error.empty()) {
        detail = "cannot persist the corrected session: " + error;
        std::lock_guard lock(mutex_);
        machine_.finish_solve(ResultCode::storage_failed, std::nullopt);
        return ResultCode::storage_failed;
      }
    }
    spdlog::info("solve: hole centres corrected for perspective in {} of {} captures (largest shift {:.3f} px)", hc.corrected,
                 session.observations.size(), hc.max_shift_px);
  }
  json result = result_to_json(report, problem);
  if (!hole_correction.is_null()) result["hole_correction"] = hole_correction;
  std::optional<JobResult> published;
  ResultCode code = code_of(report.status);
  if (report.ok()) {
    JobResult r;
    r.base_from_workpiece_kuka = report.base_from_workpiece_kuka;
    r.rms_px = report.rms_px;
    r.predicted_error_mm = report.predicted_error_mm;
    for (const ObservationResult& o : report.observations) (o.used ? r.used_observations : r.rejected_observations)++;
    r.worst_observation = report.worst_observation >= 0 ? static_cast<std::uint16_t>(report.worst_observation + 1) : 0;
    r.verdict = judge_result(r, config_.tolerances);
    // A stale calibration, or one of unknown age when a maximum is set, biases every result
    // silently: an OK result becomes WARN, with the reason (a FAIL stays FAIL).
    const CalibrationAges ages = calibration_ages(config_, clock_.utc_seconds());
    const std::vector<std::string> age_warnings = calibration_age_warnings(ages, config_.tolerances);
    if (!age_warnings.empty() && r.verdict == Verdict::ok) r.verdict = Verdict::warn;
    if (r.verdict == Verdict::fail) code = ResultCode::out_of_tolerance;
    published = r;
    result["verdict"] = to_string(r.verdict);
    if (!age_warnings.empty()) result["warnings"] = age_warnings;
    const auto age_json = [](const std::optional<std::int64_t>& dated, const std::optional<std::int64_t>& days) {
      return dated ? json{{"utc_date", format_utc_date(*dated)}, {"age_days", *days}} : json(nullptr);
    };
    // Only when the cell dates a calibration: a result of an undated cell reads as it always did.
    if (config_.camera_calibrated_utc || config_.hand_eye_calibrated_utc)
      result["calibration_age"] = {{"camera", age_json(config_.camera_calibrated_utc, ages.camera_days)},
                                   {"hand_eye", age_json(config_.hand_eye_calibrated_utc, ages.hand_eye_days)}};
    result["tolerances"] = {{"warn_predicted_error_mm", config_.tolerances.warn_predicted_error_mm},
                            {"fail_predicted_error_mm", config_.tolerances.fail_predicted_error_mm},
                            {"warn_rms_px", config_.tolerances.warn_rms_px},
                            {"fail_rms_px", config_.tolerances.fail_rms_px},
                            {"warn_rejected", config_.tolerances.warn_rejected},
                            {"fail_rejected", config_.tolerances.fail_rejected}};
    if (config_.tolerances.max_calibration_age_days > 0)
      result["tolerances"]["max_calibration_age_days"] = config_.tolerances.max_calibration_age_days;
  }
  result["job"] = {{"job_number", next.job_number()}, {"serial", serial}, {"config_digest", config_.digest},
                   {"result_code", to_string(code)}};
  next.finish_solve(code, published);
  result["job"]["result_sequence"] = next.result_sequence();
  std::string error = store_.write_text(serial, "result.json", result.dump(1)).error;
  if (error.empty()) error = persist(next, serial);
  std::lock_guard lock(mutex_);
  if (!error.empty()) {
    detail = "cannot persist the result: " + error;
    machine_.finish_solve(ResultCode::storage_failed, std::nullopt);
    return ResultCode::storage_failed;
  }
  machine_ = std::move(next);
  if (report.ok()) {
    const KukaPose& k = report.base_from_workpiece_kuka;
    char line[320];
    std::snprintf(line, sizeof line,
                  "X %.3f Y %.3f Z %.3f A %.4f B %.4f C %.4f; rms %.3f px; predicted 3-sigma %.3f mm; used %u rejected %u; "
                  "verdict %s",
                  k.x, k.y, k.z, k.a, k.b, k.c, report.rms_px, report.predicted_error_mm,
                  machine_.result()->used_observations, machine_.result()->rejected_observations,
                  to_string(machine_.result()->verdict));
    detail = line;
  } else {
    detail = std::string(to_string(report.status)) + ": " + report.message;
  }
  return code;
}

ResultCode CellController::do_abort(const Pending&, std::string& detail) {
  JobMachine next = machine_snapshot();
  const std::uint32_t serial = next.job_serial();
  next.finish_abort(ResultCode::ok);
  const std::string error = persist(next, 0);
  std::lock_guard lock(mutex_);
  if (!error.empty()) {
    detail = "cannot persist the abort: " + error;
    machine_.finish_abort(ResultCode::storage_failed);
    return ResultCode::storage_failed;
  }
  machine_ = std::move(next);
  detail = "job directory " + store_.job_directory(serial).string() + " kept";
  return ResultCode::ok;
}

// Called on the PLC server's thread (commands answered at once) and on the worker: the line and
// the event are built here, written on the log thread (the journal, events.jsonl and its
// fdatasync), so neither caller waits on I/O.
void CellController::log_event(const Pending& p, ResultCode code, const std::string& detail, std::uint32_t serial,
                               const CaptureRetries* retries) noexcept {
  try {
    const JobMachine m = machine_snapshot();
    const char* op = p.decision.start == JobOperation::none
                         ? (p.command.command == static_cast<std::uint16_t>(PlcCommandCode::clear_error) ? "CLEAR_ERROR" : "COMMAND")
                         : to_string(p.decision.start);
    const bool ok = code == ResultCode::ok;
    std::string line = fmt::format("job {} {} request {} point {}: {} {}", m.job_number(), op, p.command.request_id,
                                   p.command.point_number, to_string(code), detail);
    std::optional<json> event;
    if (serial != 0 && m.has_job()) {
      event = json{{"request_id", p.command.request_id},
                   {"command", p.command.command},
                   {"point_number", p.command.point_number},
                   {"job_number", p.command.job_number},
                   {"operation", to_string(p.decision.start)},
                   {"result_code", static_cast<int>(code)},
                   {"result", to_string(code)},
                   {"detail", detail},
                   {"time_ns", clock_.now()}};
      if (retries != nullptr) {
        (*event)["retriggers"] = retries->retriggers;
        (*event)["stream_rebuilds"] = retries->stream_rebuilds;
        (*event)["resent_packets"] = retries->resent_packets;
        json timing = json::object();
        const std::pair<const char*, double> stages[] = {
            {"stillness_wait", retries->stillness_wait_ms}, {"trigger_to_frame", retries->trigger_to_frame_ms},
            {"pose_wait", retries->pose_wait_ms},           {"detection", retries->detection_ms},
            {"frame_write", retries->frame_write_ms},       {"pose_log_wait", retries->pose_log_wait_ms},
            {"persist", retries->persist_ms}};
        for (const auto& [stage, ms] : stages)
          if (ms >= 0) timing[stage] = std::round(ms * 1000.0) / 1000.0;
        (*event)["timing_ms"] = std::move(timing);
      }
    }
    if (retries != nullptr && (retries->retriggers != 0 || retries->stream_rebuilds != 0 || retries->resent_packets != 0))
      line += fmt::format(" (camera link retried: {} re-trigger(s), {} stream rebuild(s), {} resent packet(s))", retries->retriggers,
                          retries->stream_rebuilds, retries->resent_packets);
    JobStore* store = &store_;
    const bool posted = log_thread_->post([store, ok, serial, line = std::move(line), event = std::move(event)] {
      if (ok) spdlog::info("{}", line);
      else spdlog::warn("{}", line);
      if (event) {
        if (const StoreResult r = store->append_event(serial, *event); !r.ok()) spdlog::warn("event not recorded: {}", r.error);
      }
    });
    if (!posted) dropped_events_.fetch_add(1, std::memory_order_relaxed);
  } catch (...) {
    // Logging must never take the worker or the PLC server down.
    dropped_events_.fetch_add(1, std::memory_order_relaxed);
  }
}

std::uint16_t CellController::link_flags(bool& links_ok) const noexcept {
  std::uint16_t f = 0;
  const bool camera_ok = ports_.camera != nullptr && ports_.camera->status().state == LinkState::up;
  bool robot_ok = false;
  try {
    robot_ok = ports_.pose_link_status && ports_.pose_link_status().state == LinkState::up;
  } catch (...) {
  }
  const HostTimeNs now = clock_.now();
  const bool fresh = ports_.poses != nullptr && ports_.poses->fresh(now, config_.robot.max_pose_age_ms);
  const bool still = fresh && ports_.poses->stillness(now, config_.robot.stillness).still;
  if (camera_ok) f |= kLinkCameraOk;
  if (robot_ok) f |= kLinkRobotOk;
  if (fresh) f |= kLinkPoseFresh;
  if (still) f |= kLinkRobotStill;
  links_ok = camera_ok && robot_ok && fresh && plc_heartbeat_ok_.load(std::memory_order_relaxed);
  return f;
}

PlcStateRegisters CellController::registers(std::uint16_t heartbeat) const noexcept {
  bool links_ok = false;
  const std::uint16_t flags = link_flags(links_ok);
  PlcStateRegisters r{};
  {
    std::lock_guard lock(mutex_);
    r = machine_.registers(heartbeat, flags, links_ok, config_.plc.float_word_order);
  }
  r[plc::state_reg::kExposureDoneRequestId] = exposure_done_request_id_.load(std::memory_order_relaxed);
  const CalibrationAges ages = calibration_ages(config_, clock_.utc_seconds());
  r[plc::state_reg::kCameraCalibrationAgeDays] = age_register(ages.camera_days);
  r[plc::state_reg::kHandEyeCalibrationAgeDays] = age_register(ages.hand_eye_days);
  return r;
}

std::string CellController::status_line() const {
  bool links_ok = false;
  const std::uint16_t flags = link_flags(links_ok);
  std::lock_guard lock(mutex_);
  char line[200];
  std::snprintf(line, sizeof line, "%s; job %u, %zu captures, %zu points; camera %s, robot %s%s%s",
                to_string(machine_.state(links_ok)), machine_.job_number(), machine_.captures().size(),
                machine_.points_covered(), (flags & kLinkCameraOk) ? "ok" : "down", (flags & kLinkRobotOk) ? "ok" : "down",
                (flags & kLinkPoseFresh) ? "" : " (pose stale)", (flags & kLinkRobotStill) ? ", still" : "");
  const std::uint64_t dropped = dropped_events_.load(std::memory_order_relaxed);
  return dropped == 0 ? std::string(line) : std::string(line) + "; " + std::to_string(dropped) + " log events lost (out of memory)";
}

JobMachine CellController::machine_snapshot() const {
  std::lock_guard lock(mutex_);
  return machine_;
}

std::optional<CommandRecord> CellController::last_record() const {
  std::lock_guard lock(mutex_);
  return last_record_;
}

std::uint32_t CellController::current_serial() const {
  std::lock_guard lock(mutex_);
  return machine_.job_serial();
}

}  // namespace cellalign::daemon
