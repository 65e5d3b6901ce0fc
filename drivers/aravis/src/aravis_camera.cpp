// AravisCamera: see the header for the thread map. Every libaravis call that can fail takes a
// GError and its message ends up in CaptureResult::reason or CameraStatus::last_error.
#include "cellalign/aravis/aravis_camera.hpp"
#include "cellalign/aravis/frame_order.hpp"
#include "cellalign/aravis/thread_probe.hpp"

#include <arv.h>
#include <arpa/inet.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <future>
#include <mutex>
#include <stdexcept>
#include <thread>
#include <utility>

namespace cellalign {
namespace {

// Wall clock against CLOCK_MONOTONIC within a capture: NTP slews by at most 500 ppm (0.5 ms/s
// over a 3 s timeout is 1.5 ms); anything beyond 20 ms is a step.
constexpr std::int64_t kClockStepToleranceNs = 20'000'000;

HostTimeNs monotonic_now_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<HostTimeNs>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

// Takes the message out of a GError (and frees it). Empty when there was no error.
std::string take_error(GError*& error) {
  if (error == nullptr) return {};
  std::string message = error->message != nullptr ? error->message : "unknown aravis error";
  g_clear_error(&error);
  return message;
}

const char* buffer_status_name(ArvBufferStatus s) noexcept {
  switch (s) {
    case ARV_BUFFER_STATUS_UNKNOWN: return "unknown";
    case ARV_BUFFER_STATUS_SUCCESS: return "success";
    case ARV_BUFFER_STATUS_CLEARED: return "cleared";
    case ARV_BUFFER_STATUS_TIMEOUT: return "timeout (packets missing when the frame expired)";
    case ARV_BUFFER_STATUS_MISSING_PACKETS: return "missing packets";
    case ARV_BUFFER_STATUS_WRONG_PACKET_ID: return "wrong packet id";
    case ARV_BUFFER_STATUS_SIZE_MISMATCH: return "size mismatch (buffer smaller than payload)";
    case ARV_BUFFER_STATUS_FILLING: return "still filling";
    case ARV_BUFFER_STATUS_ABORTED: return "aborted";
  }
  return "unrecognised status";
}

bool is_ipv4(const std::string& s) noexcept {
  in_addr a{};
  return inet_pton(AF_INET, s.c_str(), &a) == 1;
}

struct PixelFormatSpec {
  ArvPixelFormat format;
  int bytes_per_pixel;
};

std::optional<PixelFormatSpec> pixel_format_spec(const std::string& name) noexcept {
  if (name == "Mono8") return PixelFormatSpec{ARV_PIXEL_FORMAT_MONO_8, 1};
  if (name == "Mono12") return PixelFormatSpec{ARV_PIXEL_FORMAT_MONO_12, 2};
  if (name == "Mono16") return PixelFormatSpec{ARV_PIXEL_FORMAT_MONO_16, 2};
  return std::nullopt;
}

// Per connection: why it must be rebuilt. Set by the heartbeat handler (dead) or by capture()
// (dead, or answering but not streaming); read by capture() and the supervisor. A request made
// against an old connection lands on the old flag, so it can never tear down a newer one.
enum Loss : int { kNotLost = 0, kLostDead = 1, kLostAnswering = 2 };
using LostFlag = std::shared_ptr<std::atomic<int>>;

void mark_lost(const LostFlag& f, Loss why) noexcept {
  int expected = kNotLost;
  f->compare_exchange_strong(expected, why);  // the first verdict stands (dead beats answering)
}

std::atomic<int> g_reapers{0};  // connections still being torn down on detached threads

void wait_for_reapers() noexcept {
  for (int i = 0; i < 1000 && g_reapers.load() > 0; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(10));
}

// "control-lost" runs on aravis' heartbeat thread. The handler owns a reference to its
// connection's flag (released by GLib when the handler is gone, after any emission in flight),
// so it never touches the camera object and cannot outlive what it writes to.
void on_control_lost(ArvDevice* /*device*/, gpointer user_data) noexcept {
  mark_lost(*static_cast<LostFlag*>(user_data), kLostDead);
}
void release_lost_flag(gpointer user_data, GClosure* /*closure*/) noexcept { delete static_cast<LostFlag*>(user_data); }

// One connected, configured, acquiring camera. Destroyed as a whole on loss.
struct Connection {
  ArvCamera* camera = nullptr;
  ArvStream* stream = nullptr;
  ArvDevice* device = nullptr;  // borrowed from camera
  gulong control_lost_handler = 0;
  LostFlag lost = std::make_shared<std::atomic<int>>(kNotLost);
  int width = 0;
  int height = 0;
  int bytes_per_pixel = 1;
  ArvPixelFormat pixel_format = ARV_PIXEL_FORMAT_MONO_8;
  std::string description;
  bool acquiring = false;
  guint payload = 0;            // bytes per frame, as the camera reported it at connect
  unsigned stream_rebuilds = 0;  // streams thrown away at connect for stray packets
  // The stream thread's id, from the stream callback's INIT event (runs on that thread).
  std::atomic<pid_t> stream_tid{0};
};

// aravis stream callback: runs on the stream thread. Only INIT is used (the thread's id for
// the readiness check in connect()); per-buffer events return at once.
void on_stream_event(void* user_data, ArvStreamCallbackType type, ArvBuffer* /*buffer*/) noexcept {
  if (type == ARV_STREAM_CALLBACK_TYPE_INIT) static_cast<std::atomic<pid_t>*>(user_data)->store(gettid());
}

// Packets the stream has taken in so far (every packet of every frame, complete or not).
std::uint64_t received_packets(ArvStream* stream) noexcept {
  return arv_stream_get_info_uint64_by_name(stream, "n_received_packets");
}

// Packets the camera sent again on the stream's request so far (GVSP resend; a GigE stream only).
std::uint64_t resent_packets(ArvStream* stream) noexcept {
  if (stream == nullptr || !ARV_IS_GV_STREAM(stream)) return 0;
  guint64 resent = 0, missing = 0;
  arv_gv_stream_get_statistics(ARV_GV_STREAM(stream), &resent, &missing);
  return resent;
}

}  // namespace

struct AravisCamera::Impl {
  explicit Impl(AravisCameraOptions o) : options(std::move(o)) {}

  AravisCameraOptions options;
  PixelFormatSpec format{ARV_PIXEL_FORMAT_MONO_8, 1};
  std::atomic<std::uint64_t> supervisor_turns{0};  // the supervisor loop's turns (watchdog)

  mutable std::mutex status_mutex;
  CameraStatus stat;  // guarded by status_mutex

  // The connection. capture() holds conn_mutex for its whole trigger-and-wait; the supervisor
  // takes it only to take a lost connection out or to put a new one in.
  std::mutex conn_mutex;
  std::unique_ptr<Connection> conn;
  int consecutive_timeouts = 0;  // guarded by conn_mutex

  std::atomic<bool> opened{false};
  // The installed connection's flag; null while there is none (open failed, or rebuilding).
  // Written by open() before the supervisor starts, then by the supervisor only.
  LostFlag watched_lost;

  std::mutex sup_mutex;
  std::condition_variable sup_cv;
  bool sup_stop = false;        // guarded by sup_mutex
  std::thread supervisor;

  void set_state(LinkState s, const std::string& error) {
    std::lock_guard lock(status_mutex);
    stat.state = s;
    if (!error.empty()) stat.last_error = error;
  }

  // capture() only, holding conn_mutex, about the connection it is using.
  void request_reconnect(Connection& c, const std::string& why, Loss loss) {
    {
      std::lock_guard lock(status_mutex);
      if (stat.state == LinkState::up) stat.state = LinkState::lost;
      stat.last_error = why;
    }
    mark_lost(c.lost, loss);
    sup_cv.notify_all();
  }

  // Builds a connection; nullptr and `error` on failure. Runs on the control thread (open) or the
  // supervisor thread, never concurrently with another connect().
  std::unique_ptr<Connection> connect(std::string& error);
  bool build_stream(Connection& c, std::string& error);
  bool rebuild_stream(Connection& c, std::string& error);
  static void destroy(std::unique_ptr<Connection> c, bool camera_reachable) noexcept;
  static void reap(std::unique_ptr<Connection> c, bool camera_reachable, std::chrono::milliseconds wait) noexcept;
  void supervise();
  CaptureResult capture(std::chrono::milliseconds timeout);
};

// The stream of `c`, checked clean before acquisition starts. As root (or with CAP_NET_RAW)
// aravis receives through a packet socket that takes in every packet on every interface from its
// creation until its port filter is attached, some 25 ms later (the 32 MiB ring is built in
// between). Whatever lands in the ring then is parsed as the stream's first packet, and its
// bytes become aravis' "last frame id": frames whose id lies up to 100 below are then discarded
// as late. Most strays are harmless, but a TCP SYN on loopback (MSS option 65495 read as an
// extended frame id) wedges the stream for the fake camera's ids (65401 on). No camera packet is
// due before AcquisitionStart, so a stream that has taken in any packet by then is rebuilt, up
// to kCleanStreamAttempts times; the last one is kept (most strays are harmless), and a wedge
// that shows in a capture rebuilds the stream there (rebuild_stream). A plain UDP socket would
// avoid strays but loses packets of a 3.5 MB burst when its thread waits for a core.
// Control thread (connect) or the capture caller holding conn_mutex (rebuild_stream).
bool AravisCamera::Impl::build_stream(Connection& c, std::string& error) {
  constexpr int kCleanStreamAttempts = 4;
  for (int attempt = 1;; ++attempt) {
    GError* gerr = nullptr;
    c.stream_tid.store(0);
    c.stream = arv_camera_create_stream(c.camera, &on_stream_event, &c.stream_tid, &gerr);
    if (c.stream == nullptr) {
      error = c.description + ": cannot create the stream: " + take_error(gerr);
      return false;
    }
    // The UDP receiver's (used without the packet socket) buffer: two frames, so a frame still
    // queued when the next one arrives, or a receive thread kept from its core for a while,
    // loses nothing. The kernel caps the request at net.core.rmem_max (and doubles it for its
    // per-packet overhead). aravis' default leaves the kernel's 208 kB, which loses most of a
    // multi-megabyte burst.
    if (ARV_IS_GV_STREAM(c.stream))
      g_object_set(c.stream, "socket-buffer", ARV_GV_STREAM_SOCKET_BUFFER_FIXED, "socket-buffer-size",
                   static_cast<gint>(std::min<std::size_t>(std::size_t{2} * c.payload, std::size_t{1} << 30)), nullptr);
    for (int i = 0; i < options.stream_buffers; ++i)
      arv_stream_push_buffer(c.stream, arv_buffer_new_allocate(c.payload));

    // Start acquisition only once the stream thread can receive (thread_probe.hpp says why: a
    // frame sent before is lost whole). Bounded: a slow or unreadable thread state delays open by
    // at most the limit, and the capture's re-trigger covers a frame lost after all.
    const auto limit = std::chrono::steady_clock::now() + options.stream_ready_limit;
    while (c.stream_tid.load() == 0 && std::chrono::steady_clock::now() < limit)
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(limit - std::chrono::steady_clock::now());
    const aravis::ThreadWait ready =
        aravis::wait_until_thread_polls(c.stream_tid.load(), std::max(left, std::chrono::milliseconds(0)));
    const bool last = !ARV_IS_GV_DEVICE(c.device) || attempt >= kCleanStreamAttempts;
    // The ring hands over a partly filled block after its 5 ms retire timeout: give a stray
    // taken in before the filter the time to reach the counter.
    if (!last) std::this_thread::sleep_for(std::chrono::milliseconds(30));
    if (last || received_packets(c.stream) == 0) {
      if (ready != aravis::ThreadWait::in_poll) c.description += ", stream readiness not confirmed";
      return true;
    }
    ++c.stream_rebuilds;
    g_object_unref(c.stream);  // joins its thread
    c.stream = nullptr;
  }
}

// A stream that took packets without yielding a frame: stop, a new clean stream, start again.
// Capture caller, holding conn_mutex. False (and `error`) when the camera refuses.
bool AravisCamera::Impl::rebuild_stream(Connection& c, std::string& error) {
  GError* gerr = nullptr;
  arv_camera_stop_acquisition(c.camera, &gerr);
  if (gerr) {
    error = c.description + ": AcquisitionStop refused while rebuilding the stream: " + take_error(gerr);
    return false;
  }
  c.acquiring = false;
  g_object_unref(c.stream);
  c.stream = nullptr;
  if (!build_stream(c, error)) return false;
  arv_camera_start_acquisition(c.camera, &gerr);
  if (gerr) {
    error = c.description + ": AcquisitionStart refused after rebuilding the stream: " + take_error(gerr);
    return false;
  }
  c.acquiring = true;
  return true;
}

std::unique_ptr<Connection> AravisCamera::Impl::connect(std::string& error) {
  GError* gerr = nullptr;
  auto c = std::make_unique<Connection>();
  const std::string& sel = options.camera;
  auto fail = [&](const std::string& what) {
    error = what;
    destroy(std::move(c), true);
    return nullptr;
  };

  if (sel.empty()) {
    arv_update_device_list();
    const unsigned n = arv_get_n_devices();
    if (n == 0) return fail("camera: no camera found (options.camera is empty: the only camera present)");
    if (n > 1) {
      std::string ids;
      for (unsigned i = 0; i < n; ++i) {
        const char* id = arv_get_device_id(i);
        ids += (i ? ", " : "") + std::string(id != nullptr ? id : "?");
      }
      return fail("camera: " + std::to_string(n) + " cameras found (" + ids +
                  "); set options.camera to a serial number, user id or address");
    }
    const char* id = arv_get_device_id(0);
    c->camera = arv_camera_new(id, &gerr);
  } else if (is_ipv4(sel)) {
    c->camera = arv_camera_new(sel.c_str(), &gerr);
  } else {
    // aravis itself matches its device id (vendor-model-serial) and the GigE user-defined name;
    // a bare serial number or MAC we match here against the discovered list.
    arv_update_device_list();
    std::string id;
    int matches = 0;
    for (unsigned i = 0; i < arv_get_n_devices(); ++i) {
      auto same = [&](const char* v) { return v != nullptr && sel == v; };
      if (same(arv_get_device_id(i)) || same(arv_get_device_serial_nbr(i)) || same(arv_get_device_physical_id(i))) {
        const char* dev = arv_get_device_id(i);
        if (dev != nullptr && id != dev) ++matches;
        if (dev != nullptr) id = dev;
      }
    }
    if (matches > 1) return fail("camera '" + sel + "': " + std::to_string(matches) + " cameras match; name one by address");
    c->camera = arv_camera_new(id.empty() ? sel.c_str() : id.c_str(), &gerr);
  }
  if (c->camera == nullptr) {
    const std::string msg = take_error(gerr);
    return fail("camera '" + sel + "': not found or not reachable" + (msg.empty() ? "" : ": " + msg));
  }
  c->device = arv_camera_get_device(c->camera);

  // Describe the camera first so every later error names it.
  {
    const char* vendor = arv_camera_get_vendor_name(c->camera, nullptr);
    const char* model = arv_camera_get_model_name(c->camera, nullptr);
    const char* serial = arv_camera_get_device_serial_number(c->camera, nullptr);
    c->description = std::string(vendor ? vendor : "?") + " " + (model ? model : "?") +
                     " serial " + (serial ? serial : "?");
    if (ARV_IS_GV_DEVICE(c->device)) {
      GSocketAddress* addr = arv_gv_device_get_device_address(ARV_GV_DEVICE(c->device));
      if (addr != nullptr && G_IS_INET_SOCKET_ADDRESS(addr)) {
        gchar* s = g_inet_address_to_string(g_inet_socket_address_get_address(G_INET_SOCKET_ADDRESS(addr)));
        c->description += std::string(" at ") + s;
        g_free(s);
      }
    }
  }
  const std::string who = c->description;

  // A known state first: a controller that died without stopping acquisition (killed, power
  // cut) can leave the camera acquiring and streaming to its old address, which the camera may
  // keep after we set ours. AcquisitionStop closes that stream; on an idle camera it is a no-op.
  arv_camera_stop_acquisition(c->camera, &gerr);
  take_error(gerr);

  if (arv_camera_is_gv_device(c->camera)) {
    if (options.packet_size > 0) {
      arv_camera_gv_set_packet_size(c->camera, options.packet_size, &gerr);
      if (gerr) return fail(who + ": packet_size " + std::to_string(options.packet_size) + " refused: " + take_error(gerr));
    } else {
      // Auto-negotiation fires test packets; a camera without that support keeps its default,
      // which still works (only slower), so a failure here is not fatal.
      arv_camera_gv_auto_packet_size(c->camera, &gerr);
      take_error(gerr);
    }
  }

  arv_camera_set_pixel_format_from_string(c->camera, options.pixel_format.c_str(), &gerr);
  if (gerr) return fail(who + ": pixel_format '" + options.pixel_format + "' refused: " + take_error(gerr));

  if (options.region) {
    const AravisRegion& r = *options.region;
    arv_camera_set_region(c->camera, r.x, r.y, r.width, r.height, &gerr);
    if (gerr)
      return fail(who + ": region " + std::to_string(r.x) + "," + std::to_string(r.y) + "," +
                  std::to_string(r.width) + "," + std::to_string(r.height) + " refused: " + take_error(gerr));
  }
  if (options.exposure_us) {
    if (arv_camera_is_feature_available(c->camera, "ExposureAuto", nullptr)) {
      arv_camera_set_exposure_time_auto(c->camera, ARV_AUTO_OFF, &gerr);
      take_error(gerr);  // some cameras list it but lock it; the explicit value below decides
    }
    arv_camera_set_exposure_time(c->camera, *options.exposure_us, &gerr);
    if (gerr) return fail(who + ": exposure_us " + std::to_string(*options.exposure_us) + " refused: " + take_error(gerr));
  }
  if (options.gain_db) {
    if (arv_camera_is_feature_available(c->camera, "GainAuto", nullptr)) {
      arv_camera_set_gain_auto(c->camera, ARV_AUTO_OFF, &gerr);
      take_error(gerr);
    }
    arv_camera_set_gain(c->camera, *options.gain_db, &gerr);
    if (gerr) return fail(who + ": gain_db " + std::to_string(*options.gain_db) + " refused: " + take_error(gerr));
  }

  arv_camera_set_acquisition_mode(c->camera, ARV_ACQUISITION_MODE_CONTINUOUS, &gerr);
  if (gerr) return fail(who + ": AcquisitionMode Continuous refused: " + take_error(gerr));
  if (arv_camera_is_feature_available(c->camera, "TriggerSelector", nullptr)) {
    arv_camera_set_string(c->camera, "TriggerSelector", "FrameStart", &gerr);
    take_error(gerr);  // cameras with a single trigger have no FrameStart entry
  }
  arv_camera_set_string(c->camera, "TriggerMode", "On", &gerr);
  if (gerr) return fail(who + ": TriggerMode On refused: " + take_error(gerr));
  arv_camera_set_string(c->camera, "TriggerSource", "Software", &gerr);
  if (gerr) return fail(who + ": TriggerSource Software refused: " + take_error(gerr));

  // Read back what the camera really does: that is what the frames are checked against.
  int x = 0, y = 0;
  arv_camera_get_region(c->camera, &x, &y, &c->width, &c->height, &gerr);
  if (gerr) return fail(who + ": cannot read the region back: " + take_error(gerr));
  c->pixel_format = arv_camera_get_pixel_format(c->camera, &gerr);
  if (gerr) return fail(who + ": cannot read PixelFormat back: " + take_error(gerr));
  if (c->pixel_format != format.format)
    return fail(who + ": PixelFormat reads back as 0x" + [&] {
      char b[16];
      std::snprintf(b, sizeof b, "%08x", static_cast<unsigned>(c->pixel_format));
      return std::string(b);
    }() + ", not " + options.pixel_format);
  c->bytes_per_pixel = format.bytes_per_pixel;
  if ((options.expected_width > 0 && c->width != options.expected_width) ||
      (options.expected_height > 0 && c->height != options.expected_height))
    return fail(who + ": image is " + std::to_string(c->width) + " x " + std::to_string(c->height) +
                ", expected " + std::to_string(options.expected_width) + " x " +
                std::to_string(options.expected_height));
  const guint payload = arv_camera_get_payload(c->camera, &gerr);
  if (gerr || payload == 0) return fail(who + ": cannot read the payload size: " + take_error(gerr));

  if (arv_camera_is_gv_device(c->camera)) {
    const guint ps = arv_camera_gv_get_packet_size(c->camera, &gerr);
    if (!gerr) c->description += ", packet size " + std::to_string(ps);
    take_error(gerr);
  }

  c->payload = payload;
  {
    std::string why;
    if (!build_stream(*c, why)) return fail(why);
  }
  if (c->stream_rebuilds > 0)
    c->description += ", stream rebuilt " + std::to_string(c->stream_rebuilds) + " time" +
                      (c->stream_rebuilds == 1 ? "" : "s") + " (stray packets before its filter)";

  // G_CALLBACK is a C-style cast; the cast to GCallback (void(*)(void)) is the GLib idiom.
  c->control_lost_handler = g_signal_connect_data(
      c->device, "control-lost", reinterpret_cast<GCallback>(&on_control_lost), new LostFlag(c->lost),
      &release_lost_flag, static_cast<GConnectFlags>(0));

  arv_camera_start_acquisition(c->camera, &gerr);
  if (gerr) return fail(who + ": AcquisitionStart refused: " + take_error(gerr));
  c->acquiring = true;
  return c;
}

void AravisCamera::Impl::destroy(std::unique_ptr<Connection> c, bool camera_reachable) noexcept {
  if (!c) return;
  if (c->camera != nullptr && c->acquiring && camera_reachable) {
    GError* gerr = nullptr;
    arv_camera_stop_acquisition(c->camera, &gerr);
    g_clear_error(&gerr);
  }
  if (c->control_lost_handler != 0 && c->device != nullptr)
    g_signal_handler_disconnect(c->device, c->control_lost_handler);
  // The stream first (joins its receive thread), then the camera (its device joins the
  // heartbeat thread and gives up control).
  if (c->stream != nullptr) g_object_unref(c->stream);
  if (c->camera != nullptr) g_object_unref(c->camera);
}

// Tearing down a connection to a dead camera costs seconds (the stream and the device each send
// a GVCP write that times out with retries), so it runs on a detached thread that owns nothing
// but the connection; we wait for it at most `wait`. Late writes from it cannot disturb a new
// connection: a camera ignores writes from anyone but its controller.
void AravisCamera::Impl::reap(std::unique_ptr<Connection> c, bool camera_reachable,
                              std::chrono::milliseconds wait) noexcept {
  if (!c) return;
  // Process exit waits (bounded) for reapers still talking to libaravis, whose own destructors
  // run after atexit handlers.
  static std::once_flag registered;
  std::call_once(registered, [] { std::atexit(&wait_for_reapers); });
  try {
    auto done = std::make_shared<std::promise<void>>();
    auto finished = done->get_future();
    g_reapers.fetch_add(1);
    std::thread([c = std::move(c), camera_reachable, done]() mutable {
      destroy(std::move(c), camera_reachable);
      g_reapers.fetch_sub(1);
      done->set_value();
    }).detach();
    if (wait.count() > 0) finished.wait_for(wait);
  } catch (...) {
    // No thread could be started (out of resources): the connection leaks rather than block.
    g_reapers.fetch_sub(1);
  }
}

void AravisCamera::Impl::supervise() {
  auto backoff = options.reconnect_backoff_min;
  for (;;) {
    {
      std::unique_lock lock(sup_mutex);
      // The heartbeat handler only sets the connection's flag; polling it every 100 ms bounds
      // how late a loss while idle is noticed.
      auto needed = [&] { return !watched_lost || watched_lost->load() != kNotLost; };
      sup_cv.wait_for(lock, std::chrono::milliseconds(100), [&] { return sup_stop || needed(); });
      supervisor_turns.fetch_add(1, std::memory_order_relaxed);
      if (sup_stop) return;
      if (!needed()) continue;
    }
    const bool graceful = watched_lost && watched_lost->load() == kLostAnswering;
    if (watched_lost && watched_lost->load() == kLostDead) {
      std::lock_guard lock(status_mutex);
      if (stat.state == LinkState::up) {
        stat.state = LinkState::lost;
        stat.last_error = "control-lost: the camera stopped answering the heartbeat";
      }
    }
    std::unique_ptr<Connection> old;
    {
      std::lock_guard lock(conn_mutex);
      old = std::move(conn);
      consecutive_timeouts = 0;
    }
    if (graceful) {
      // The camera answers but does not stream: stop it and give up control properly (fast on a
      // live camera), or our next take-control would be refused while we still hold it.
      destroy(std::move(old), true);
    } else {
      reap(std::move(old), false, std::chrono::milliseconds(0));
    }
    watched_lost.reset();

    for (;;) {
      {
        std::lock_guard lock(sup_mutex);
        if (sup_stop) return;
      }
      std::string error;
      auto fresh = connect(error);
      supervisor_turns.fetch_add(1, std::memory_order_relaxed);
      if (fresh) {
        const std::string desc = fresh->description;
        watched_lost = fresh->lost;
        {
          std::lock_guard lock(conn_mutex);
          conn = std::move(fresh);
          consecutive_timeouts = 0;
        }
        {
          std::lock_guard lock(status_mutex);
          if (stat.state == LinkState::lost) ++stat.reconnects;  // not the first connect after a failed open()
          stat.state = LinkState::up;
          stat.description = desc;
        }
        backoff = options.reconnect_backoff_min;
        break;
      }
      {
        std::lock_guard lock(status_mutex);
        stat.last_error = error;
      }
      std::unique_lock lock(sup_mutex);
      if (sup_cv.wait_for(lock, backoff, [&] { return sup_stop; })) return;
      backoff = std::min(backoff * 2, options.reconnect_backoff_max);
    }
  }
}

CaptureResult AravisCamera::Impl::capture(std::chrono::milliseconds timeout) {
  CaptureResult r;
  if (!opened.load()) {
    r.status = CaptureStatus::not_open;
    r.reason = "open() was not called";
    return r;
  }
  std::lock_guard lock(conn_mutex);
  if (!conn || conn->lost->load() != kNotLost) {
    r.status = CaptureStatus::link_lost;
    std::lock_guard slock(status_mutex);
    r.reason = "camera link is " + std::string(to_string(stat.state)) +
               (stat.last_error.empty() ? "" : ": " + stat.last_error);
    return r;
  }
  Connection& c = *conn;

  // Requeue whatever is waiting: a frame from an earlier timed-out trigger is not this one.
  while (ArvBuffer* stale = arv_stream_try_pop_buffer(c.stream)) arv_stream_push_buffer(c.stream, stale);

  // Every trigger sent, first one at [0]: a frame answers the last one sent before its first
  // packet, and its host time is that trigger's (max_retriggers <= 10, checked; one more after
  // each stream rebuild).
  constexpr int kMaxStreamRebuilds = 3;
  std::array<aravis::TriggerClocks, 11 + kMaxStreamRebuilds> triggers{};
  std::size_t sent = 0;
  // Sends TriggerSoftware and records it; false (and r filled as link_lost) when the camera
  // refuses it. The clocks are read before the send: the camera can answer (and the stream stamp
  // the frame's first packet) before the command's acknowledge is back.
  auto send_trigger = [&](const char* which) {
    triggers[sent++] = {static_cast<std::int64_t>(g_get_real_time()) * 1000, static_cast<std::int64_t>(monotonic_now_ns())};
    GError* gerr = nullptr;
    arv_camera_software_trigger(c.camera, &gerr);
    if (!gerr) return true;
    const std::string msg = c.description + ": TriggerSoftware" + which + " failed: " + take_error(gerr);
    request_reconnect(c, msg, kLostDead);
    r.status = CaptureStatus::link_lost;
    r.reason = msg;
    return false;
  };
  if (!send_trigger("")) return r;
  const aravis::TriggerClocks trigger_clocks = triggers[0];
  const HostTimeNs trigger_host_ns = trigger_clocks.monotonic_ns;

  // Resent packets of this capture, whichever way it ends, into the status (the controller puts
  // the difference into the capture's event: a resend is a hidden retry). The counter is the
  // stream's: a rebuild adds the old stream's share and starts over on the new one.
  struct ResendTally {
    Impl& impl;
    Connection& c;
    std::uint64_t at_start = 0, counted = 0;
    void add_stream_share() noexcept {
      const std::uint64_t now = resent_packets(c.stream);
      if (now > at_start) counted += now - at_start;
      at_start = now;
    }
    ~ResendTally() {
      add_stream_share();
      if (counted == 0) return;
      std::lock_guard slock(impl.status_mutex);
      impl.stat.resent_packets += counted;
    }
  } resend{*this, c, resent_packets(c.stream), 0};
  const auto triggered_at = std::chrono::steady_clock::now();
  const auto deadline = triggered_at + timeout;
  std::uint64_t packets_at_trigger = received_packets(c.stream);
  guint64 completed_at_trigger = 0, failures_at_trigger = 0, underruns_at_trigger = 0;
  arv_stream_get_statistics(c.stream, &completed_at_trigger, &failures_at_trigger, &underruns_at_trigger);
  int retriggers = 0;
  auto next_retrigger = triggered_at + options.retrigger_after;
  // Wedge watch: packets that stop coming without the stream completing or failing a frame
  // (aravis closes an unfinished frame as failed within its 100 ms frame retention).
  std::uint64_t packets_seen = packets_at_trigger;
  auto packets_changed_at = triggered_at;
  int stream_rebuilds = 0;
  constexpr auto kWedgeQuiet = std::chrono::milliseconds(500);
  for (;;) {
    const auto now = std::chrono::steady_clock::now();
    const auto left = std::chrono::duration_cast<std::chrono::microseconds>(deadline - now);
    if (left.count() <= 0) break;
    if (const std::uint64_t pk = received_packets(c.stream); pk != packets_seen) {
      packets_seen = pk;
      packets_changed_at = now;
    } else if (stream_rebuilds < kMaxStreamRebuilds && pk > packets_at_trigger && now - packets_changed_at >= kWedgeQuiet) {
      guint64 done = 0, failed = 0, lacked = 0;
      arv_stream_get_statistics(c.stream, &done, &failed, &lacked);
      if (done == completed_at_trigger && failed == failures_at_trigger && lacked == underruns_at_trigger) {
        // The stream took a frame's packets and discarded them (see build_stream): a new one.
        std::string why;
        resend.add_stream_share();
        const bool rebuilt = rebuild_stream(c, why);
        resend.at_start = resent_packets(c.stream);  // the new stream's count (or the old one's, kept)
        if (!rebuilt) {
          request_reconnect(c, why, kLostAnswering);
          r.status = CaptureStatus::link_lost;
          r.reason = why;
          return r;
        }
        ++stream_rebuilds;
        {
          std::lock_guard slock(status_mutex);
          ++stat.stream_rebuilds;
          stat.last_error = c.description + ": the stream took packets without yielding a frame; rebuilt it";
        }
        if (!send_trigger(" (after the stream rebuild)")) return r;
        packets_at_trigger = packets_seen = received_packets(c.stream);
        arv_stream_get_statistics(c.stream, &completed_at_trigger, &failures_at_trigger, &underruns_at_trigger);
        packets_changed_at = next_retrigger = std::chrono::steady_clock::now();
        next_retrigger += options.retrigger_after;
        continue;
      }
    }
    if (options.retrigger_after.count() > 0 && retriggers < options.max_retriggers && now >= next_retrigger &&
        received_packets(c.stream) == packets_at_trigger) {
      // Nothing at all has come since the trigger: no frame is on its way, trigger again.
      if (!send_trigger(" (again)")) return r;
      ++retriggers;
      next_retrigger = now + options.retrigger_after;
      std::lock_guard slock(status_mutex);
      ++stat.retriggers;
    }
    // Slices of at most 50 ms so a control-lost during the wait ends it early.
    const auto slice = std::min<std::int64_t>(left.count(), 50'000);
    ArvBuffer* buf = arv_stream_timeout_pop_buffer(c.stream, static_cast<guint64>(slice));
    if (buf == nullptr) {
      if (c.lost->load() != kNotLost) {
        r.status = CaptureStatus::link_lost;
        r.reason = c.description + ": control lost while waiting for the frame";
        request_reconnect(c, r.reason, kLostDead);
        return r;
      }
      continue;
    }
    // The receive thread stamps a buffer with the host's real time when its first packet came
    // in: anything started before our trigger was sent answers an earlier trigger.
    std::int64_t step_ns = 0;
    const aravis::FrameOrder order =
        aravis::order_of_frame(arv_buffer_get_system_timestamp(buf), trigger_clocks,
                               static_cast<std::int64_t>(g_get_real_time()) * 1000,
                               static_cast<std::int64_t>(monotonic_now_ns()), kClockStepToleranceNs, step_ns);
    if (order == aravis::FrameOrder::earlier_trigger) {
      arv_stream_push_buffer(c.stream, buf);
      continue;
    }
    if (order == aravis::FrameOrder::clock_stepped) {
      arv_stream_push_buffer(c.stream, buf);
      char why[160];
      std::snprintf(why, sizeof why, ": the host's wall clock was stepped by %+.3f s during the capture; the frame "
                    "cannot be told from an earlier trigger's, capture again", static_cast<double>(step_ns) * 1e-9);
      r.status = CaptureStatus::error;
      r.reason = c.description + why;
      std::lock_guard slock(status_mutex);
      ++stat.frames_rejected;
      stat.last_error = r.reason;
      return r;
    }
    consecutive_timeouts = 0;
    const ArvBufferStatus bs = arv_buffer_get_status(buf);
    auto reject = [&](CaptureStatus s, std::string why) {
      arv_stream_push_buffer(c.stream, buf);
      r.status = s;
      r.reason = std::move(why);
      std::lock_guard slock(status_mutex);
      ++stat.frames_rejected;
      stat.last_error = r.reason;
      return r;
    };
    if (bs != ARV_BUFFER_STATUS_SUCCESS)
      return reject(CaptureStatus::incomplete, c.description + ": frame " +
                    std::to_string(arv_buffer_get_frame_id(buf)) + " rejected: " + buffer_status_name(bs));
    const ArvBufferPayloadType pt = arv_buffer_get_payload_type(buf);
    if (pt != ARV_BUFFER_PAYLOAD_TYPE_IMAGE && pt != ARV_BUFFER_PAYLOAD_TYPE_EXTENDED_CHUNK_DATA)
      return reject(CaptureStatus::wrong_format, c.description + ": payload type " +
                    std::to_string(static_cast<int>(pt)) + " is not an image");
    const ArvPixelFormat pf = arv_buffer_get_image_pixel_format(buf);
    const int w = arv_buffer_get_image_width(buf);
    const int h = arv_buffer_get_image_height(buf);
    if (pf != c.pixel_format)
      return reject(CaptureStatus::wrong_format, c.description + ": frame pixel format 0x" + [&] {
        char b[16];
        std::snprintf(b, sizeof b, "%08x", static_cast<unsigned>(pf));
        return std::string(b);
      }() + " is not the configured " + options.pixel_format);
    if (w != c.width || h != c.height)
      return reject(CaptureStatus::wrong_format, c.description + ": frame is " + std::to_string(w) + " x " +
                    std::to_string(h) + ", configured " + std::to_string(c.width) + " x " + std::to_string(c.height));
    gint x_pad = 0, y_pad = 0;
    arv_buffer_get_image_padding(buf, &x_pad, &y_pad);
    size_t size = 0;
    const auto* data = static_cast<const std::uint8_t*>(arv_buffer_get_image_data(buf, &size));
    const size_t row = static_cast<size_t>(w) * static_cast<size_t>(c.bytes_per_pixel);
    const size_t stride = row + static_cast<size_t>(std::max(0, x_pad));
    const size_t needed = h > 0 ? stride * static_cast<size_t>(h - 1) + row : 0;
    if (data == nullptr || w <= 0 || h <= 0 || size < needed)
      return reject(CaptureStatus::wrong_format, c.description + ": frame holds " + std::to_string(size) +
                    " bytes, " + std::to_string(needed) + " needed for " + std::to_string(w) + " x " +
                    std::to_string(h));

    r.frame.image.width = w;
    r.frame.image.height = h;
    r.frame.image.bytes_per_pixel = c.bytes_per_pixel;
    r.frame.image.pixels.resize(row * static_cast<size_t>(h));
    if (stride == row) {
      std::memcpy(r.frame.image.pixels.data(), data, row * static_cast<size_t>(h));
    } else {
      for (int yy = 0; yy < h; ++yy)
        std::memcpy(r.frame.image.pixels.data() + row * static_cast<size_t>(yy),
                    data + stride * static_cast<size_t>(yy), row);
    }
    r.frame.frame_id = arv_buffer_get_frame_id(buf);
    r.frame.camera_timestamp_ns = arv_buffer_get_timestamp(buf);
    r.frame.host_time_ns = trigger_host_ns;
    for (std::size_t k = sent - 1; k > 0; --k) {
      if (static_cast<std::int64_t>(arv_buffer_get_system_timestamp(buf)) >= triggers[k].real_ns) {
        r.frame.host_time_ns = triggers[k].monotonic_ns;
        break;
      }
    }
    arv_stream_push_buffer(c.stream, buf);
    r.status = CaptureStatus::ok;
    std::lock_guard slock(status_mutex);
    ++stat.frames_ok;
    return r;
  }

  r.status = CaptureStatus::timeout;
  {
    // What the stream saw meanwhile tells a silent camera (no packets: trigger ignored, wrong
    // stream destination, firewall) from frames that arrived broken or found no free buffer.
    guint64 completed = 0, failures = 0, underruns = 0;
    arv_stream_get_statistics(c.stream, &completed, &failures, &underruns);
    gint in_queue = 0, out_queue = 0;
    arv_stream_get_n_buffers(c.stream, &in_queue, &out_queue);
    char why[256];
    std::snprintf(why, sizeof why,
                  ": no frame within %lld ms of the trigger (%d re-trigger%s; meanwhile the stream received %llu "
                  "packets, completed %llu frames, failed %llu, lacked a buffer %llu times; buffers free %d, "
                  "waiting %d)",
                  static_cast<long long>(timeout.count()), retriggers, retriggers == 1 ? "" : "s",
                  static_cast<unsigned long long>(received_packets(c.stream) - packets_at_trigger),
                  static_cast<unsigned long long>(completed - completed_at_trigger),
                  static_cast<unsigned long long>(failures - failures_at_trigger),
                  static_cast<unsigned long long>(underruns - underruns_at_trigger), in_queue, out_queue);
    r.reason = c.description + why;
  }
  {
    std::lock_guard slock(status_mutex);
    ++stat.timeouts;
    stat.last_error = r.reason;
  }
  if (++consecutive_timeouts >= options.max_consecutive_timeouts) {
    // Commands are accepted but nothing streams: typically a camera that rebooted under us.
    request_reconnect(c, c.description + ": " + std::to_string(consecutive_timeouts) +
                      " capture timeouts in a row; reconnecting", kLostAnswering);
  }
  return r;
}

AravisCamera::AravisCamera(AravisCameraOptions options) : impl_(std::make_unique<Impl>(std::move(options))) {
  const AravisCameraOptions& o = impl_->options;
  const auto spec = pixel_format_spec(o.pixel_format);
  if (!spec)
    throw std::invalid_argument("AravisCameraOptions.pixel_format: '" + o.pixel_format +
                                "' is not one of Mono8, Mono12, Mono16");
  impl_->format = *spec;
  if (o.stream_buffers < 2 || o.stream_buffers > 64)
    throw std::invalid_argument("AravisCameraOptions.stream_buffers: " + std::to_string(o.stream_buffers) +
                                " is outside 2..64");
  if (o.packet_size < 0 || o.packet_size > 65535)
    throw std::invalid_argument("AravisCameraOptions.packet_size: " + std::to_string(o.packet_size) +
                                " is outside 0 (auto) ..65535");
  if (o.reconnect_backoff_min.count() <= 0 || o.reconnect_backoff_max < o.reconnect_backoff_min)
    throw std::invalid_argument("AravisCameraOptions.reconnect_backoff_min/max: " +
                                std::to_string(o.reconnect_backoff_min.count()) + "/" +
                                std::to_string(o.reconnect_backoff_max.count()) + " ms: need 0 < min <= max");
  if (o.retrigger_after.count() < 0 || o.max_retriggers < 0 || o.max_retriggers > 10)
    throw std::invalid_argument("AravisCameraOptions.retrigger_after/max_retriggers: " +
                                std::to_string(o.retrigger_after.count()) + " ms / " + std::to_string(o.max_retriggers) +
                                " must be >= 0 ms / 0..10");
  if (o.stream_ready_limit.count() < 0)
    throw std::invalid_argument("AravisCameraOptions.stream_ready_limit: " +
                                std::to_string(o.stream_ready_limit.count()) + " ms must be >= 0");
  if (o.max_consecutive_timeouts < 1)
    throw std::invalid_argument("AravisCameraOptions.max_consecutive_timeouts: " +
                                std::to_string(o.max_consecutive_timeouts) + " must be >= 1");
  if (o.exposure_us && !(*o.exposure_us > 0.0))
    throw std::invalid_argument("AravisCameraOptions.exposure_us: " + std::to_string(*o.exposure_us) + " must be > 0");
  if (o.region && (o.region->x < 0 || o.region->y < 0 || o.region->width <= 0 || o.region->height <= 0))
    throw std::invalid_argument("AravisCameraOptions.region: " + std::to_string(o.region->x) + "," +
                                std::to_string(o.region->y) + "," + std::to_string(o.region->width) + "," +
                                std::to_string(o.region->height) + " needs x,y >= 0 and width,height > 0");
  if (o.expected_width < 0 || o.expected_height < 0)
    throw std::invalid_argument("AravisCameraOptions.expected_width/height must be >= 0");
}

AravisCamera::~AravisCamera() { close(); }

bool AravisCamera::open() noexcept {
  Impl& m = *impl_;
  if (m.opened.load()) return status().state == LinkState::up;
  try {
    m.set_state(LinkState::connecting, {});
    std::string error;
    auto c = m.connect(error);
    const bool ok = c != nullptr;
    {
      std::lock_guard lock(m.conn_mutex);
      m.watched_lost = c ? c->lost : nullptr;
      m.conn = std::move(c);
      m.consecutive_timeouts = 0;
    }
    {
      std::lock_guard lock(m.status_mutex);
      if (ok) {
        m.stat.state = LinkState::up;
        m.stat.description = m.conn->description;
      } else {
        m.stat.last_error = error;
      }
    }
    {
      std::lock_guard lock(m.sup_mutex);
      m.sup_stop = false;
    }
    m.opened.store(true);
    m.supervisor = std::thread([&m] { m.supervise(); });
    return ok;
  } catch (const std::exception& e) {
    m.set_state(LinkState::closed, std::string("open: ") + e.what());
    return false;
  }
}

void AravisCamera::close() noexcept {
  Impl& m = *impl_;
  if (!m.opened.exchange(false)) return;
  {
    std::lock_guard lock(m.sup_mutex);
    m.sup_stop = true;
  }
  m.sup_cv.notify_all();
  if (m.supervisor.joinable()) m.supervisor.join();
  std::unique_ptr<Connection> c;
  {
    std::lock_guard lock(m.conn_mutex);
    c = std::move(m.conn);
  }
  const bool reachable = c && c->lost->load() == kNotLost && status().state == LinkState::up;
  // A live camera is released in milliseconds; a dead one would hold close() for seconds.
  Impl::reap(std::move(c), reachable, std::chrono::milliseconds(1500));
  m.watched_lost.reset();
  std::lock_guard lock(m.status_mutex);
  m.stat.state = LinkState::closed;
}

CaptureResult AravisCamera::capture(std::chrono::milliseconds timeout) noexcept {
  try {
    return impl_->capture(timeout);
  } catch (const std::exception& e) {
    CaptureResult r;
    r.status = CaptureStatus::error;
    r.reason = std::string("capture: ") + e.what();
    return r;
  }
}

CameraStatus AravisCamera::status() const noexcept {
  try {
    std::lock_guard lock(impl_->status_mutex);
    CameraStatus s = impl_->stat;
    s.loop_turns = impl_->supervisor_turns.load(std::memory_order_relaxed);
    return s;
  } catch (...) {
    CameraStatus s;
    s.last_error = "status: out of memory";
    return s;
  }
}

}  // namespace cellalign
