// The robot pose port and the pose store it fills.
//
// A pose source (RSI, Modbus, replay) receives the robot's pose on its own thread and pushes
// every sample into a PoseStore; the daemon queries the store ("pose at the frame's time",
// "still for the last T ms", "fresh"). The store is single-writer (the source's thread) and
// many-reader, without locks and without allocation after construction.
//
// Lifecycle of a source: open() (bind / connect, may fail) -> start() (its thread runs) ->
// stop() -> close(). Thread context: lifecycle from the control thread; status() from any.
#pragma once

#include <array>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "cellalign/geometry.hpp"
#include "cellalign/ports/link_state.hpp"

namespace cellalign {

constexpr std::size_t kMaxExternalAxes = 6;

// One pose sample as the store keeps it: base_from_flange (robot base frame, after tool and
// base corrections), plus what came with it.
struct PoseSample {
  HostTimeNs host_time_ns = 0;          // host monotonic time of reception
  Eigen::Vector3d position = Eigen::Vector3d::Zero();              // mm
  Eigen::Quaterniond orientation = Eigen::Quaterniond::Identity(); // base_from_flange rotation
  std::array<double, kMaxExternalAxes> external_axes{};  // mm or degrees as the controller sends
  std::uint8_t external_axis_count = 0;
  std::uint64_t sequence = 0;  // IPOC for RSI, counter for Modbus, line for replay

  Transform base_from_flange() const noexcept;
};

enum class PoseQueryStatus : std::uint8_t {
  ok,
  empty,        // no sample yet
  too_old,      // t is older than the history kept
  in_future,    // t is newer than the newest sample by more than the allowed extrapolation
  gap,          // the samples around t are further apart than allowed (link hiccup)
};

constexpr const char* to_string(PoseQueryStatus s) noexcept {
  switch (s) {
    case PoseQueryStatus::ok: return "ok";
    case PoseQueryStatus::empty: return "empty";
    case PoseQueryStatus::too_old: return "too_old";
    case PoseQueryStatus::in_future: return "in_future";
    case PoseQueryStatus::gap: return "gap";
  }
  return "unknown";
}

struct PoseQuery {
  PoseQueryStatus status = PoseQueryStatus::empty;
  PoseSample sample;  // interpolated (position linear, orientation slerp) when ok
};

struct StillnessOptions {
  double window_ms = 300;        // the robot must have been still this long
  double max_translation_mm = 0.05;  // spread of positions over the window
  double max_rotation_deg = 0.01;    // spread of orientations over the window
};

struct StillnessReport {
  bool still = false;
  bool enough_history = false;  // the window is covered by samples
  double translation_mm = 0;    // largest distance from the window's newest sample
  double rotation_deg = 0;
};

// Fixed-capacity history ring (capacity fixed at construction; 4 ms samples, 4096 = 16 s).
// push() from one writer thread only; the queries from any thread (seqlock per slot: a reader
// that races the writer retries).
class PoseStore {
 public:
  explicit PoseStore(std::size_t capacity = 4096);
  ~PoseStore();
  PoseStore(const PoseStore&) = delete;
  PoseStore& operator=(const PoseStore&) = delete;

  void push(const PoseSample& sample) noexcept;
  void clear() noexcept;  // writer side only

  std::optional<PoseSample> latest() const noexcept;
  // Pose at host time t. max_gap_ms: two neighbours further apart than this give `gap`;
  // max_extrapolation_ms: t may be this much newer than the newest sample (returns the newest).
  PoseQuery pose_at(HostTimeNs t, double max_gap_ms = 50, double max_extrapolation_ms = 20) const noexcept;
  StillnessReport stillness(HostTimeNs now, const StillnessOptions& options) const noexcept;
  // True when the newest sample is at most max_age_ms older than now.
  bool fresh(HostTimeNs now, double max_age_ms) const noexcept;
  std::uint64_t samples_pushed() const noexcept;
  // Appends the samples with t0 <= host_time_ns <= t1, oldest first, to `out` (allocates: not
  // for the RSI thread; the daemon's worker logs the pose stream around a capture with it).
  // Returns how many were appended. Throws std::bad_alloc only.
  std::size_t samples_between(HostTimeNs t0, HostTimeNs t1, std::vector<PoseSample>& out) const;

 private:
  struct Slot;
  std::size_t capacity_;
  std::unique_ptr<Slot[]> slots_;
  std::atomic<std::uint64_t> count_{0};  // samples pushed so far; slot = index % capacity
  std::atomic<std::uint64_t> first_{0};  // first index still valid after clear()
  bool read(std::uint64_t index, PoseSample& out) const noexcept;
  void range(std::uint64_t& lo, std::uint64_t& hi) const noexcept;
};

struct PoseLinkStatus {
  LinkState state = LinkState::closed;
  std::string description;      // e.g. "RSI udp 0.0.0.0:49152 answer mode"
  std::uint64_t packets = 0;
  std::uint64_t malformed = 0;
  std::uint64_t late_answers = 0;   // RSI answer mode: reply later than the cycle
  std::uint64_t sequence_gaps = 0;  // IPOC jumps of more than one cycle, torn Modbus reads
  std::uint64_t reconnects = 0;
  std::string last_error;
  bool realtime = false;  // the receive thread runs SCHED_FIFO with locked memory
  // Changes every time the link's own thread turns its loop (at least every 100 ms while it
  // runs): the watchdog's proof that the thread is not hung. 0 while no thread runs.
  std::uint64_t loop_turns = 0;
};

class PoseSourcePort {
 public:
  virtual ~PoseSourcePort() = default;
  virtual bool open() noexcept = 0;   // false: status().last_error says why
  virtual bool start() noexcept = 0;  // starts the receive thread
  virtual void stop() noexcept = 0;   // joins it; within 100 ms
  virtual void close() noexcept = 0;
  virtual PoseLinkStatus status() const noexcept = 0;
};

}  // namespace cellalign
