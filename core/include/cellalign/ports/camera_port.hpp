// The camera port: one software-triggered frame on request.
//
// Lifecycle: open() -> capture() any number of times -> close(). A driver may keep its own
// stream thread and reconnect with backoff after a loss; capture() then fails with
// link_lost until the camera is back, and status() says so.
//
// Thread context: open()/close() from the daemon's control thread; capture() from the worker
// thread only (one caller at a time); status() from any thread.
#pragma once

#include <chrono>
#include <cstdint>
#include <string>

#include "cellalign/image.hpp"
#include "cellalign/ports/link_state.hpp"

namespace cellalign {

struct Frame {
  GreyImage image;                     // Mono8, or 16-bit for Mono12/Mono16
  std::uint64_t frame_id = 0;          // the camera's block/frame id
  std::uint64_t camera_timestamp_ns = 0;  // the camera's own clock (0 when it has none)
  HostTimeNs host_time_ns = 0;         // host monotonic time of the exposure (used for the pose)
};

enum class CaptureStatus : std::uint8_t {
  ok,
  not_open,      // open() was not called or failed
  link_lost,     // camera unreachable (control lost, cable pulled, rebooting)
  timeout,       // triggered, no frame within the timeout
  incomplete,    // frame arrived with missing packets; rejected
  wrong_format,  // size or pixel format not what was configured
  error,         // anything else; reason says what
};

constexpr const char* to_string(CaptureStatus s) noexcept {
  switch (s) {
    case CaptureStatus::ok: return "ok";
    case CaptureStatus::not_open: return "not_open";
    case CaptureStatus::link_lost: return "link_lost";
    case CaptureStatus::timeout: return "timeout";
    case CaptureStatus::incomplete: return "incomplete";
    case CaptureStatus::wrong_format: return "wrong_format";
    case CaptureStatus::error: return "error";
  }
  return "unknown";
}

struct CaptureResult {
  CaptureStatus status = CaptureStatus::error;
  std::string reason;  // human readable when status != ok
  Frame frame;         // valid when status == ok
};

struct CameraStatus {
  LinkState state = LinkState::closed;
  std::string description;        // model / serial / address once known
  std::uint64_t frames_ok = 0;
  std::uint64_t frames_rejected = 0;  // incomplete, wrong size, wrong format
  std::uint64_t timeouts = 0;
  std::uint64_t retriggers = 0;       // triggers sent again because no packet answered the first
  std::uint64_t stream_rebuilds = 0;  // receive streams replaced in a capture because they took packets
                                      // without yielding a frame (the frame is then triggered again)
  std::uint64_t resent_packets = 0;   // packets the camera sent again on the host's request (GVSP resend)
  std::uint64_t reconnects = 0;
  // Changes every time the link's own thread turns its loop (at least every 100 ms while it
  // runs): the watchdog's proof that the thread is not hung. 0 while no thread runs.
  std::uint64_t loop_turns = 0;
  std::string last_error;
};

class CameraPort {
 public:
  virtual ~CameraPort() = default;
  // Connects and configures. Returns false (and status().last_error says why) when the camera
  // is not reachable now; a driver that reconnects keeps trying in the background.
  virtual bool open() noexcept = 0;
  virtual void close() noexcept = 0;
  // Software trigger, then waits up to `timeout` for the complete frame.
  virtual CaptureResult capture(std::chrono::milliseconds timeout) noexcept = 0;
  virtual CameraStatus status() const noexcept = 0;
};

}  // namespace cellalign
