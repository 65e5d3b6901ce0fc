// Fakes for driving the cell controller in-process: a camera port serving rendered frames and
// the command round trip a PLC would make.
#pragma once
#include "cellalign/daemon/controller.hpp"

#include <atomic>
#include <cstdint>
#include <utility>
#include <vector>

namespace cellalign::testing {

// A frame as a healthy camera link delivers it.
inline CaptureResult frame_captured(GreyImage image, std::uint64_t frame_id, HostTimeNs host_time_ns) {
  CaptureResult r;
  r.status = CaptureStatus::ok;
  r.frame.image = std::move(image);
  r.frame.frame_id = frame_id;
  r.frame.host_time_ns = host_time_ns;
  return r;
}

// The status of a camera link that is up.
inline CameraStatus camera_link_up() noexcept {
  CameraStatus s;
  s.state = LinkState::up;
  return s;
}

// Serves the frame last selected (the first until then), stamped with the time of the trigger.
class SelectedFrameCamera final : public CameraPort {
 public:
  explicit SelectedFrameCamera(std::vector<GreyImage> frames) : frames_(std::move(frames)) {}
  void select(std::size_t k) { selected_.store(k); }
  bool open() noexcept override { return true; }
  void close() noexcept override {}
  CaptureResult capture(std::chrono::milliseconds) noexcept override {
    return frame_captured(frames_[selected_.load() % frames_.size()], ++id_, daemon::monotonic_now_ns());
  }
  CameraStatus status() const noexcept override { return camera_link_up(); }

 private:
  std::vector<GreyImage> frames_;
  std::atomic<std::size_t> selected_{0};
  std::uint64_t id_ = 0;
};

// One PLC command through the controller, run to its end on this thread; the result code.
inline ResultCode run_command(daemon::CellController& c, PlcCommandCode code, std::uint16_t request_id,
                                      std::uint16_t point = 0, std::uint16_t job = 0) {
  PlcCommand cmd;
  cmd.command = static_cast<std::uint16_t>(code);
  cmd.request_id = request_id;
  cmd.point_number = point;
  cmd.job_number = job;
  c.submit(cmd);
  c.run_pending();
  return c.machine_snapshot().result_code();
}

}  // namespace cellalign::testing
