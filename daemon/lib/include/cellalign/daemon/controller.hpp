// The cell controller: the job machine driven by PLC commands, carried out with the ports.
//
// submit() is called by the PLC server's thread for every new request_id: it decides at once
// (BUSY, NO_JOB, ...) or queues the operation for the worker and returns. The worker thread
// (run_worker, or run_pending for tests and replay) captures, detects, solves and persists;
// the state block the PLC reads comes from registers(). Everything the PLC has seen
// acknowledged has been persisted first (JobStore), and restore() brings it back after a
// restart.
//
// Thread context: submit() any thread; registers()/status_line() any thread; run_worker() on
// the worker thread; restore() before the links start.
#pragma once

#include <atomic>
#include <chrono>
#include <memory>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <functional>
#include <mutex>
#include <optional>
#include <string>

#include "cellalign/daemon/config.hpp"
#include "cellalign/daemon/job_store.hpp"
#include "cellalign/daemon/task_thread.hpp"
#include "cellalign/job.hpp"
#include "cellalign/ports/camera_port.hpp"
#include "cellalign/ports/plc_port.hpp"
#include "cellalign/ports/pose_port.hpp"

namespace cellalign::daemon {

// The time source of the controller: the steady clock in the cell, the recorded times in a
// replay (so stillness and pose lookups see exactly what they saw the first time).
class Clock {
 public:
  virtual ~Clock() = default;
  virtual HostTimeNs now() const noexcept = 0;
  virtual void sleep_ms(double ms) noexcept = 0;
  // Wall time, Unix seconds UTC: only for the calibration's age (days), never for intervals.
  // A replay or a test gives its own.
  virtual std::int64_t utc_seconds() const noexcept;
};

class SteadyClock final : public Clock {
 public:
  HostTimeNs now() const noexcept override;
  void sleep_ms(double ms) noexcept override;
};

HostTimeNs monotonic_now_ns() noexcept;

// The age in whole days of the cell's calibrations at `now_utc_seconds`, from the provenance
// dates the config read (nullopt: not recorded; negative: dated in the future).
CalibrationAges calibration_ages(const DaemonConfig& config, std::int64_t now_utc_seconds) noexcept;

// One log line: each calibration's date and age, or that none is recorded, and the configured
// maximum. Throws only bad_alloc.
std::string calibration_age_line(const DaemonConfig& config, std::int64_t now_utc_seconds);

struct ControllerPorts {
  CameraPort* camera = nullptr;
  PoseStore* poses = nullptr;
  std::function<PoseLinkStatus()> pose_link_status;  // the pose source's status()
};

// One finished command, for logs, tests and the replay.
struct CommandRecord {
  PlcCommand command;
  JobOperation operation = JobOperation::none;
  ResultCode code = ResultCode::ok;
  std::string detail;
};

// registers() adds the state block's extensions (docs/plc-interface.md) to the job machine's:
// plc::state_reg::kExposureDoneRequestId, the request_id of the last CAPTURE whose frame and
// pose are held, set before detection and persistence (the robot may move once it equals the
// request_id the PLC wrote); and the age in whole days of the camera's and the hand-eye's
// calibration, from the cell's provenance dates (plc::kAgeUnknown when not recorded, 0 when
// dated in the future, at most 65534).

class CellController {
 public:
  CellController(const DaemonConfig& config, ControllerPorts ports, JobStore& store, Clock& clock);
  ~CellController();
  CellController(const CellController&) = delete;
  CellController& operator=(const CellController&) = delete;

  // Reads machine.json back. Returns a line for the log; a damaged file is renamed aside and the
  // daemon starts without a job (the job directories stay on disk).
  std::string restore() noexcept;

  void submit(const PlcCommand& command) noexcept;

  // Worker: runs queued operations until stop() is called.
  void run_worker() noexcept;
  void stop() noexcept;
  // Runs the queued operation, if any, on the calling thread; true when one ran.
  bool run_pending() noexcept;

  PlcStateRegisters registers(std::uint16_t heartbeat) const noexcept;
  std::string status_line() const;
  // Changes every time the worker loop turns (idle or not): the watchdog's proof of life.
  std::uint64_t worker_ticks() const noexcept { return worker_ticks_.load(std::memory_order_relaxed); }
  // When the operation the worker runs now began (clock_.now()); 0 while it runs none. A
  // worker inside one operation for longer than its bound is hung (the watchdog stops).
  HostTimeNs operation_started_ns() const noexcept { return operation_started_ns_.load(std::memory_order_relaxed); }
  // Fault hook for the watchdog test: every operation first sleeps this long (the environment
  // variable CELLALIGN_FAULT_HANG_WORKER_MS, read by cellalignd at start; 0 = none).
  void set_fault_hang_ms(int ms) noexcept { fault_hang_ms_ = ms; }
  // PLC heartbeat supervision (plc.heartbeat_timeout_ms): false while the PLC's heartbeat is
  // stale; the state then reads FAULT when idle, as for a hardware link.
  void set_plc_heartbeat_ok(bool ok) noexcept { plc_heartbeat_ok_.store(ok, std::memory_order_relaxed); }
  // Called (on the thread that changed it) whenever the state block changed.
  void set_on_change(std::function<void()> on_change);

  // Waits until the log and report threads have written everything queued (tests, replay, a
  // clean stop); true when they have within the timeout.
  bool wait_background_idle(std::chrono::milliseconds timeout) const noexcept;

  JobMachine machine_snapshot() const;
  std::optional<CommandRecord> last_record() const;
  std::uint32_t current_serial() const;

 private:
  struct Pending {
    PlcCommand command;
    CommandDecision decision;
  };
  void run(const Pending& p) noexcept;
  ResultCode do_new_job(const Pending& p, std::string& detail);
  ResultCode do_capture(const Pending& p, std::string& detail);
  ResultCode do_solve(const Pending& p, std::string& detail);
  void take_report_crop(std::uint32_t serial, const std::string& name, const GreyImage& frame, const Detection& d,
                        nlohmann::json& detection) noexcept;
  ResultCode do_abort(const Pending& p, std::string& detail);
  std::string persist(const JobMachine& m, std::uint32_t serial);
  std::string write_session(const JobMachine& m, std::uint32_t serial);
  std::string write_job_config(std::uint32_t serial);
  std::uint16_t link_flags(bool& links_ok) const noexcept;
  void changed() noexcept;
  // One capture's hidden retries and where its time went (worker only), for its event.
  struct CaptureRetries {
    std::uint64_t retriggers = 0;
    std::uint64_t stream_rebuilds = 0;
    std::uint64_t resent_packets = 0;
    // Stages in ms: the wait for stillness, trigger to frame, the wait for the pose after the
    // frame, detection, writing the frame, the wait for the pose log's samples after the frame,
    // writing pose log, session and machine. -1: the stage did not run.
    double stillness_wait_ms = -1, trigger_to_frame_ms = -1, pose_wait_ms = -1, detection_ms = -1, frame_write_ms = -1,
           pose_log_wait_ms = -1, persist_ms = -1;
  };
  void log_event(const Pending& p, ResultCode code, const std::string& detail, std::uint32_t serial,
                 const CaptureRetries* retries = nullptr) noexcept;

  const DaemonConfig& config_;
  ControllerPorts ports_;
  JobStore& store_;
  Clock& clock_;

  mutable std::mutex mutex_;
  std::condition_variable wake_;
  JobMachine machine_;
  std::deque<Pending> queue_;
  bool stopping_ = false;
  std::optional<CommandRecord> last_record_;
  std::function<void()> on_change_;
  std::uint32_t attempts_in_job_ = 0;
  bool restored_with_ack_ = false;      // restore() found an acknowledged request
  bool commands_since_restore_ = false;  // capture attempts (frames named after them)
  std::atomic<std::uint64_t> worker_ticks_{0};
  std::atomic<bool> plc_heartbeat_ok_{true};
  std::atomic<std::uint64_t> dropped_events_{0};  // log lines and events not queued (out of memory); in status_line()
  std::atomic<HostTimeNs> operation_started_ns_{0};
  std::atomic<std::uint16_t> exposure_done_request_id_{0};
  int fault_hang_ms_ = 0;
  CaptureRetries capture_retries_;  // of the capture the worker runs (worker only)
  // The report crop of the capture the worker runs, posted to the report thread once that
  // capture is acknowledged OK (worker only).
  std::function<void()> pending_crop_;
  // Last members: destroyed first, so their queued tasks still find the store. The log thread,
  // declared last, goes first: its SOLVE tasks post to the report thread.
  std::unique_ptr<TaskThread> report_thread_;  // report crops and report.html after each SOLVE, nice +10
  std::unique_ptr<TaskThread> log_thread_;     // log lines and events.jsonl, in order
};

// The job's session document: the cell template plus one observation per accepted capture.
nlohmann::json job_session_document(const DaemonConfig& config, const JobMachine& machine);

}  // namespace cellalign::daemon
