// The GigE Vision camera link through libaravis: implements cellalign::CameraPort.
//
// Threads (what runs where):
//  - open()/close() and the destructor: the daemon's control thread. open() configures the
//    camera once and starts the supervisor thread; close() stops and joins it.
//  - capture(): the worker thread only (one caller at a time). It sends the software trigger
//    (GVCP, from this thread) and waits on the aravis stream's buffer queue with the timeout.
//  - status(): any thread (a short mutex).
//  - The supervisor thread (ours) tears a lost connection down and reconnects with exponential
//    backoff between reconnect_backoff_min and _max. capture() never reconnects itself: while the
//    link is down it returns link_lost at once.
//  - libaravis runs its own threads: the GVSP stream receive thread per connection (fills our
//    buffers; we only push/pop them, no signals) and the GVCP heartbeat thread, which emits
//    "control-lost". Our handler only sets an atomic flag; no GLib main loop or main context is
//    used anywhere, so nothing here depends on which thread iterates a context.
//
// Loss of the camera is a state, never an exception: "control-lost", a failing trigger command,
// or max_consecutive_timeouts stream timeouts in a row put the link into `lost`; the supervisor
// reconnects and the link comes back `up` with the same configuration.
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>

#include "cellalign/ports/camera_port.hpp"

namespace cellalign {

struct AravisRegion {
  int x = 0;
  int y = 0;
  int width = 0;
  int height = 0;
};

struct AravisCameraOptions {
  // Which camera: a serial number, a user id (DeviceUserID), an aravis device id, or an IPv4
  // address ("192.168.10.20"; on loopback "127.0.0.1"). Empty: the only camera present (open
  // fails when there are none or more than one).
  std::string camera;
  // "Mono8" (delivered 8-bit), "Mono12" or "Mono16" (delivered as 16-bit little endian,
  // bytes_per_pixel 2, values as the camera sends them: Mono12 is 0..4095).
  std::string pixel_format = "Mono8";
  std::optional<double> exposure_us;  // unset: leave the camera's value
  std::optional<double> gain_db;      // unset: leave the camera's value
  std::optional<AravisRegion> region; // unset: leave the camera's region (often full sensor)
  int packet_size = 0;                // GigE packet size in bytes; 0 = auto-negotiate
  int stream_buffers = 4;             // buffers queued on the stream (>= 2)
  std::chrono::milliseconds reconnect_backoff_min{200};
  std::chrono::milliseconds reconnect_backoff_max{5000};
  // Consecutive capture timeouts (trigger accepted, no frame) after which the link is declared
  // lost and rebuilt (a camera that rebooted accepts commands but no longer streams to us).
  int max_consecutive_timeouts = 3;
  // A capture whose trigger has drawn no packet at all after this long triggers again, at most
  // max_retriggers times within its timeout (a camera still busy with a previous exposure
  // ignores a trigger; a frame sent before the stream could receive is lost whole). 0: never.
  // The frame still has to start after the first trigger; the robot is still at the pose.
  std::chrono::milliseconds retrigger_after{1000};
  int max_retriggers = 2;
  // How long connect() waits for the stream thread to be able to receive before starting
  // acquisition (thread_probe.hpp).
  std::chrono::milliseconds stream_ready_limit{2000};
  // When > 0, open() and every reconnect refuse a camera whose configured image is not this size.
  int expected_width = 0;
  int expected_height = 0;
};

class AravisCamera final : public CameraPort {
 public:
  // Validates the options (throws std::invalid_argument naming the option and value); does not
  // touch the network.
  explicit AravisCamera(AravisCameraOptions options);
  ~AravisCamera() override;
  AravisCamera(const AravisCamera&) = delete;
  AravisCamera& operator=(const AravisCamera&) = delete;

  // Connects and configures. Returns false when the camera cannot be opened now
  // (status().last_error says why); the supervisor keeps trying in the background and the link
  // comes up by itself. A configuration the camera refuses (unknown pixel format, region out of
  // range, wrong expected size) is also reported here and retried, since it cannot succeed
  // before the camera changes.
  bool open() noexcept override;
  void close() noexcept override;
  // Software trigger (TriggerMode On, TriggerSource Software, TriggerSoftware), then waits up
  // to `timeout` for the complete frame (re-triggering as AravisCameraOptions::retrigger_after
  // says). Frame::host_time_ns is CLOCK_MONOTONIC read just before
  // the trigger command is sent (the exposure starts after that, by the camera's trigger
  // latency; after a re-trigger, of the trigger the frame answers); frame_id and camera_timestamp_ns are the camera's block id and timestamp as
  // delivered (GEV 1.x block ids are 16-bit and wrap 65535 -> 1).
  CaptureResult capture(std::chrono::milliseconds timeout) noexcept override;
  CameraStatus status() const noexcept override;

  struct Impl;

 private:
  std::unique_ptr<Impl> impl_;
};

}  // namespace cellalign
