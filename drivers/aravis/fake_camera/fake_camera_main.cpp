// cellalign-fake-camera: a GigE Vision camera on a local address, built on libaravis' public
// ArvGvFakeCamera, serving frames from a directory of PNG/PGM images.
//
//   cellalign-fake-camera --frames DIR [--interface 127.0.0.1] [--serial CELLALIGN01] [--user-id U]
//                         [--width W --height H] [--order sequential|request] [--exit-on-eof]
//                         [--trigger-poll-hz 1000] [--drop-ratio 0..1]
//
// It speaks GVCP/GVSP exactly as the aravis fake device does (GenICam XML, registers, heartbeat,
// TriggerMode/TriggerSource/TriggerSoftware): with TriggerMode On and TriggerSource Software it
// sends one frame per TriggerSoftware, with TriggerMode Off it free-runs at AcquisitionFrameRate.
//
// Which image a frame carries:
//   sequential: the next file (sorted by name) on every frame sent, wrapping.
//   request:    the file selected on standard input, repeated until changed.
// Standard input (both modes) takes one command a line: `frame N` (0-based; in sequential mode
// the next frame sent is N), `next`, `quit`. Each accepted command is acknowledged on standard
// output with `frame N` (the frame now selected); a bad one with `error <why>`. When standard
// input closes the camera keeps serving, unless --exit-on-eof is given.
// Fault injection for tests: `fault width N`, `fault height N`, `fault pixel-format 0xHEX`
// rewrite the device's register behind the client's back, so the frames' GVSP leader no longer
// matches what the client configured (acknowledged with `fault <what> <value>`);
// `fault lose-next N` drops every packet of the next N frames sent (a frame lost whole, as when
// a camera sends before the client can receive; in request order the frame stays selected).
//
// Standard output: `ready <address>` once the camera listens (flushed), then the
// acknowledgements. Exit codes: 0 after SIGTERM/SIGINT/quit/EOF, 2 bad arguments or images,
// 3 cannot listen on the address (GVCP port 3956 in use or no such interface).
//
// Images: 8-bit or 16-bit grey (colour files are read as grey). Served as PixelFormat Mono8
// (16-bit sources shifted right by 8) or Mono16 (8-bit sources shifted left by 8, little
// endian), so a client can check pixels exactly. A frame smaller than the sensor is padded with
// 0, a larger one cropped; the client's region (OffsetX/Y, Width/Height) cuts from the image.
// Exposure and gain are accepted and ignored: the images are served as recorded.
//
// OpenCV imgcodecs reads the PNG files (this is a tool, not a driver: the driver library links
// libaravis only).
//
// Threads: main (setup, then sigwait), the aravis fake camera thread (GVCP, GVSP and our fill
// callback), and a standard-input reader. Signals are blocked in all of them and taken by
// sigwait in main, so no handler runs at an arbitrary point.
#include <arv.h>
#include <arpa/inet.h>
#include <ifaddrs.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <cerrno>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <iostream>
#include <mutex>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <string>
#include <thread>
#include <vector>

namespace {

constexpr int kExitBadInput = 2;
constexpr int kExitCannotListen = 3;
constexpr int kSensorMax = 2048;  // ARV_FAKE_CAMERA_SENSOR_WIDTH/HEIGHT: the fake device's limit
constexpr std::uint16_t kGvcpPort = 3956;
constexpr guint32 kUserDefinedNameOffset = 0x00e8;

struct Image {
  int width = 0;
  int height = 0;
  bool sixteen = false;
  std::vector<std::uint8_t> px8;    // row-major, as served in Mono8
  std::vector<std::uint16_t> px16;  // row-major, as served in Mono16 (8-bit sources << 8)
};

struct Options {
  std::string frames_dir;
  std::string interface_name = "127.0.0.1";
  std::string serial = "CELLALIGN01";
  std::string user_id;
  int width = 0;
  int height = 0;
  bool request_order = false;
  bool exit_on_eof = false;
  double trigger_poll_hz = 1000.0;
  double drop_ratio = 0.0;
};

struct Server {
  ArvFakeCamera* fake = nullptr;  // for fault injection (register writes behind the client's back)
  ArvGvFakeCamera* gv = nullptr;  // its GigE side: the packet loss ratio is a property of it
  double drop_ratio = 0.0;        // --drop-ratio, restored after lost frames
  std::atomic<int> lose_next{0};  // `fault lose-next N`: frames still to lose whole
  bool losing = false;            // fill thread only: the frame being sent is lost
  std::vector<Image> frames;
  std::atomic<std::size_t> selected{0};  // request: served frame; sequential: next frame
  bool request_order = false;
  std::mutex out_mutex;

  void say(const std::string& line) {
    std::lock_guard lock(out_mutex);
    std::fputs(line.c_str(), stdout);
    std::fputc('\n', stdout);
    std::fflush(stdout);
  }
};

[[noreturn]] void usage_error(const std::string& what) {
  const bool help = what == "help";
  if (!help) std::fprintf(stderr, "cellalign-fake-camera: %s\n", what.c_str());
  std::fprintf(help ? stdout : stderr,
               "usage: cellalign-fake-camera --frames DIR [--interface ADDR|NAME] [--serial S] [--user-id U]\n"
               "       [--width W --height H] [--order sequential|request] [--exit-on-eof]\n"
               "       [--trigger-poll-hz HZ] [--drop-ratio R]\n");
  std::exit(help ? 0 : kExitBadInput);
}

int parse_int(const std::string& flag, const std::string& v) {
  try {
    std::size_t used = 0;
    const int x = std::stoi(v, &used);
    if (used != v.size()) throw std::invalid_argument(v);
    return x;
  } catch (const std::exception&) {
    usage_error(flag + ": '" + v + "' is not an integer");
  }
}

double parse_double(const std::string& flag, const std::string& v) {
  try {
    std::size_t used = 0;
    const double x = std::stod(v, &used);
    if (used != v.size()) throw std::invalid_argument(v);
    return x;
  } catch (const std::exception&) {
    usage_error(flag + ": '" + v + "' is not a number");
  }
}

Options parse_args(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) usage_error(a + " needs a value");
      return argv[++i];
    };
    if (a == "--frames") o.frames_dir = value();
    else if (a == "--interface") o.interface_name = value();
    else if (a == "--serial") o.serial = value();
    else if (a == "--user-id") o.user_id = value();
    else if (a == "--width") o.width = parse_int(a, value());
    else if (a == "--height") o.height = parse_int(a, value());
    else if (a == "--order") {
      const std::string v = value();
      if (v == "request") o.request_order = true;
      else if (v == "sequential") o.request_order = false;
      else usage_error("--order: '" + v + "' is not sequential or request");
    } else if (a == "--exit-on-eof") o.exit_on_eof = true;
    else if (a == "--trigger-poll-hz") o.trigger_poll_hz = parse_double(a, value());
    else if (a == "--drop-ratio") o.drop_ratio = parse_double(a, value());
    else if (a == "--help" || a == "-h") usage_error("help");
    else usage_error("unknown argument '" + a + "'");
  }
  if (o.frames_dir.empty()) usage_error("--frames DIR is required");
  if (o.serial.empty() || o.serial.size() >= 16) usage_error("--serial: '" + o.serial + "' must be 1..15 characters");
  if (o.user_id.size() >= 16) usage_error("--user-id: '" + o.user_id + "' must be at most 15 characters");
  if (o.width < 0 || o.width > kSensorMax || o.height < 0 || o.height > kSensorMax)
    usage_error("--width/--height: " + std::to_string(o.width) + " x " + std::to_string(o.height) +
                " outside 1..2048 (the fake device's sensor limit)");
  if (!(o.trigger_poll_hz >= 1.0 && o.trigger_poll_hz <= 10000.0))
    usage_error("--trigger-poll-hz: " + std::to_string(o.trigger_poll_hz) + " outside 1..10000");
  if (!(o.drop_ratio >= 0.0 && o.drop_ratio <= 1.0))
    usage_error("--drop-ratio: " + std::to_string(o.drop_ratio) + " outside 0..1");
  return o;
}

std::vector<Image> load_frames(const std::string& dir) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) usage_error("--frames: '" + dir + "' is not a directory");
  std::vector<fs::path> files;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    if (!e.is_regular_file()) continue;
    std::string ext = e.path().extension().string();
    std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char ch) { return static_cast<char>(std::tolower(ch)); });
    if (ext == ".png" || ext == ".pgm" || ext == ".pnm") files.push_back(e.path());
  }
  if (ec) usage_error("--frames: cannot list '" + dir + "': " + ec.message());
  std::sort(files.begin(), files.end());
  if (files.empty()) usage_error("--frames: no .png/.pgm file in '" + dir + "'");
  std::vector<Image> out;
  for (const auto& f : files) {
    cv::Mat m = cv::imread(f.string(), cv::IMREAD_UNCHANGED);
    if (!m.empty() && m.channels() != 1) m = cv::imread(f.string(), cv::IMREAD_GRAYSCALE);
    if (m.empty()) usage_error("--frames: cannot read '" + f.string() + "' as an image");
    if (m.depth() != CV_8U && m.depth() != CV_16U)
      usage_error("--frames: '" + f.string() + "' is neither 8-bit nor 16-bit grey");
    Image img;
    img.width = m.cols;
    img.height = m.rows;
    img.sixteen = m.depth() == CV_16U;
    const std::size_t n = static_cast<std::size_t>(m.cols) * static_cast<std::size_t>(m.rows);
    img.px8.resize(n);
    img.px16.resize(n);
    // Whole-image OpenCV operations, exact: 8-bit v is served in Mono16 as v << 8 (v * 256 fits),
    // 16-bit v in Mono8 as v >> 8, which is the high byte of each little-endian sample (channel 1
    // of the same memory read as two 8-bit channels). A per-pixel loop here took ~20 s for 25
    // full frames in a TSan build, where every access of our code is instrumented.
    cv::Mat px8(m.rows, m.cols, CV_8UC1, img.px8.data());
    cv::Mat px16(m.rows, m.cols, CV_16UC1, img.px16.data());
    static_assert(std::endian::native == std::endian::little, "the high byte of a sample is its second byte");
    if (img.sixteen) {
      m.copyTo(px16);
      cv::extractChannel(cv::Mat(m.rows, m.cols, CV_8UC2, m.data, m.step), px8, 1);
    } else {
      m.copyTo(px8);
      m.convertTo(px16, CV_16U, 256.0);
    }
    out.push_back(std::move(img));
  }
  return out;
}

// Runs on the aravis fake camera thread for every frame it sends. Inside this callback
// arv_buffer_get_data reports size 0 (the fake sets the received size after the callback), so
// the size comes from the image geometry the fake already checked against the allocation.
void fill_frame(ArvBuffer* buffer, void* user, guint32 /*exposure_us*/, guint32 /*gain*/,
                ArvPixelFormat pixel_format) {
  auto* srv = static_cast<Server*>(user);
  const int w = arv_buffer_get_image_width(buffer);
  const int h = arv_buffer_get_image_height(buffer);
  const int ox = arv_buffer_get_image_x(buffer);
  const int oy = arv_buffer_get_image_y(buffer);
  // The fake device's data pointer is its own buffer; writing it is the purpose of the hook.
  auto* dst = static_cast<std::uint8_t*>(const_cast<void*>(arv_buffer_get_data(buffer, nullptr)));
  if (dst == nullptr || w <= 0 || h <= 0 || srv->frames.empty()) return;

  std::size_t index;
  if (srv->request_order) {
    index = srv->selected.load();
  } else {
    index = srv->selected.fetch_add(1);
  }
  // `fault lose-next`: every packet of this frame is dropped (the ratio is read per packet by
  // the sending code that runs right after this callback, on this same thread).
  int lose = srv->lose_next.load();
  while (lose > 0 && !srv->lose_next.compare_exchange_weak(lose, lose - 1)) {
  }
  if (lose > 0 || srv->losing) {
    srv->losing = lose > 0;
    g_object_set(srv->gv, "gvsp-lost-ratio", srv->losing ? 1.0 : srv->drop_ratio, nullptr);
  }
  const Image& img = srv->frames[index % srv->frames.size()];
  const unsigned bits = (static_cast<unsigned>(pixel_format) >> 16) & 0xffu;
  const std::size_t bytes_pp = std::max<std::size_t>(1, bits / 8);

  const bool wide = pixel_format == ARV_PIXEL_FORMAT_MONO_16 || pixel_format == ARV_PIXEL_FORMAT_MONO_12;
  const unsigned shift = pixel_format == ARV_PIXEL_FORMAT_MONO_12 ? 4u : 0u;
  const std::size_t row_bytes = static_cast<std::size_t>(w) * bytes_pp;
  for (int y = 0; y < h; ++y) {
    std::uint8_t* row = dst + static_cast<std::size_t>(y) * row_bytes;
    const int sy = y + oy;
    // Pixels of this row that exist in the image; the rest is padding (0).
    const int inside = (sy < img.height && ox < img.width) ? std::min(w, img.width - ox) : 0;
    const std::size_t src0 = static_cast<std::size_t>(std::max(sy, 0)) * static_cast<std::size_t>(img.width) +
                             static_cast<std::size_t>(std::max(ox, 0));
    if (inside > 0 && !wide && bytes_pp == 1) {
      std::memcpy(row, img.px8.data() + src0, static_cast<std::size_t>(inside));
    } else if (inside > 0 && wide) {
      for (int x = 0; x < inside; ++x) {
        const auto v = static_cast<std::uint16_t>(img.px16[src0 + static_cast<std::size_t>(x)] >> shift);
        row[2 * static_cast<std::size_t>(x)] = static_cast<std::uint8_t>(v & 0xffu);  // GigE Vision: little endian
        row[2 * static_cast<std::size_t>(x) + 1] = static_cast<std::uint8_t>(v >> 8);
      }
    } else if (inside > 0) {
      for (int x = 0; x < inside; ++x)  // colour formats: grey in every channel
        std::memset(row + static_cast<std::size_t>(x) * bytes_pp, img.px8[src0 + static_cast<std::size_t>(x)], bytes_pp);
    }
    const std::size_t done = static_cast<std::size_t>(std::max(inside, 0)) * bytes_pp;
    if (done < row_bytes) std::memset(row + done, 0, row_bytes - done);
  }
}

// The IPv4 address the fake will listen on, for the `ready` line; empty when there is none.
std::string resolve_address(const std::string& iface) {
  in_addr a{};
  if (inet_pton(AF_INET, iface.c_str(), &a) == 1) return iface;
  ifaddrs* list = nullptr;
  if (getifaddrs(&list) != 0) return {};
  std::string found;
  for (ifaddrs* it = list; it != nullptr; it = it->ifa_next) {
    if (it->ifa_addr == nullptr || it->ifa_addr->sa_family != AF_INET) continue;
    if (iface != it->ifa_name) continue;
    char buf[INET_ADDRSTRLEN] = {};
    sockaddr_in sin{};
    std::memcpy(&sin, it->ifa_addr, sizeof sin);
    inet_ntop(AF_INET, &sin.sin_addr, buf, sizeof buf);
    found = buf;
    break;
  }
  freeifaddrs(list);
  return found;
}

// ArvGvFakeCamera reports itself running even when its GVCP bind failed, so we check the port
// ourselves first (another fake, or a test peer, still holding it).
bool gvcp_port_free(const std::string& address, std::string& why) {
  const int fd = ::socket(AF_INET, SOCK_DGRAM, 0);
  if (fd < 0) {
    why = std::string("socket: ") + std::strerror(errno);
    return false;
  }
  sockaddr_in sin{};
  sin.sin_family = AF_INET;
  sin.sin_port = htons(kGvcpPort);
  inet_pton(AF_INET, address.c_str(), &sin.sin_addr);
  sockaddr addr{};
  std::memcpy(&addr, &sin, sizeof sin);
  const bool ok = ::bind(fd, &addr, sizeof sin) == 0;
  if (!ok) why = std::string("bind ") + address + ":3956: " + std::strerror(errno);
  ::close(fd);
  return ok;
}

void read_commands(Server* srv, bool exit_on_eof) {
  std::string line;
  while (std::getline(std::cin, line)) {
    while (!line.empty() && (line.back() == '\r' || line.back() == ' ')) line.pop_back();
    if (line.empty()) continue;
    const std::size_t n = srv->frames.size();
    if (line == "quit") {
      kill(getpid(), SIGTERM);
      return;
    }
    if (line == "next") {
      const std::size_t now = (srv->selected.load() + (srv->request_order ? 1 : 0)) % n;
      srv->selected.store(now);
      srv->say("frame " + std::to_string(now));
      continue;
    }
    if (line.rfind("frame ", 0) == 0) {
      const std::string arg = line.substr(6);
      char* end = nullptr;
      errno = 0;
      const long long v = std::strtoll(arg.c_str(), &end, 10);
      if (errno != 0 || end == arg.c_str() || *end != '\0' || v < 0 || static_cast<unsigned long long>(v) >= n) {
        srv->say("error frame '" + arg + "' is not in 0.." + std::to_string(n - 1));
        continue;
      }
      srv->selected.store(static_cast<std::size_t>(v));
      srv->say("frame " + std::to_string(v));
      continue;
    }
    if (line.rfind("fault ", 0) == 0) {
      // fault width N | fault height N | fault pixel-format 0xHEX: change what the camera sends
      // without telling the client (the GVSP leader then disagrees with the configured image).
      char what[32] = {};
      long long value = -1;
      if (std::sscanf(line.c_str() + 6, "%31s %lli", what, &value) == 2) {
        const std::string w = what;
        guint32 reg = 0;
        if (w == "width") reg = ARV_FAKE_CAMERA_REGISTER_WIDTH;
        else if (w == "height") reg = ARV_FAKE_CAMERA_REGISTER_HEIGHT;
        else if (w == "pixel-format") reg = ARV_FAKE_CAMERA_REGISTER_PIXEL_FORMAT;
        if (w == "lose-next" && value >= 0 && value <= 1000000) {
          srv->lose_next.store(static_cast<int>(value));
          srv->say("fault " + w + " " + std::to_string(value));
          continue;
        }
        if (reg != 0 && value >= 0 && value <= 0xffffffffLL) {
          arv_fake_camera_write_register(srv->fake, reg, static_cast<guint32>(value));
          srv->say("fault " + w + " " + std::to_string(value));
          continue;
        }
      }
      srv->say("error bad fault '" + line + "' (fault width|height|pixel-format|lose-next VALUE)");
      continue;
    }
    srv->say("error unknown command '" + line + "' (frame N, next, fault ..., quit)");
  }
  if (exit_on_eof) kill(getpid(), SIGTERM);
}

}  // namespace

int main(int argc, char** argv) {
  const Options opt = parse_args(argc, argv);

  // Block the termination signals before any thread exists, so every thread inherits the mask
  // and only sigwait below sees them. SIGPIPE: a closed stdout must not kill us mid-frame.
  sigset_t sigs;
  sigemptyset(&sigs);
  sigaddset(&sigs, SIGINT);
  sigaddset(&sigs, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &sigs, nullptr);
  signal(SIGPIPE, SIG_IGN);

  auto srv = std::make_unique<Server>();
  srv->request_order = opt.request_order;
  try {
    srv->frames = load_frames(opt.frames_dir);
  } catch (const std::exception& e) {
    usage_error(std::string("--frames: ") + e.what());
  }
  const int width = opt.width > 0 ? opt.width : srv->frames.front().width;
  const int height = opt.height > 0 ? opt.height : srv->frames.front().height;
  if (width > kSensorMax || height > kSensorMax)
    usage_error("frame size " + std::to_string(width) + " x " + std::to_string(height) +
                " exceeds the fake device's 2048 x 2048 sensor; give --width/--height");

  const std::string address = resolve_address(opt.interface_name);
  if (address.empty()) {
    std::fprintf(stderr, "cellalign-fake-camera: no IPv4 address for interface '%s'\n", opt.interface_name.c_str());
    return kExitCannotListen;
  }
  std::string why;
  if (!gvcp_port_free(address, why)) {
    std::fprintf(stderr, "cellalign-fake-camera: cannot listen: %s\n", why.c_str());
    return kExitCannotListen;
  }

  ArvGvFakeCamera* gv = arv_gv_fake_camera_new_full(opt.interface_name.c_str(), opt.serial.c_str(), nullptr);
  if (gv == nullptr || !arv_gv_fake_camera_is_running(gv)) {
    std::fprintf(stderr, "cellalign-fake-camera: the fake camera did not start on '%s'\n", opt.interface_name.c_str());
    if (gv != nullptr) g_object_unref(gv);
    return kExitCannotListen;
  }
  if (opt.drop_ratio > 0.0) g_object_set(gv, "gvsp-lost-ratio", opt.drop_ratio, nullptr);
  ArvFakeCamera* fake = arv_gv_fake_camera_get_fake_camera(gv);
  // Sensor = the frames' size, so full-sensor clients get exactly the recorded images.
  arv_fake_camera_write_register(fake, ARV_FAKE_CAMERA_REGISTER_SENSOR_WIDTH, static_cast<guint32>(width));
  arv_fake_camera_write_register(fake, ARV_FAKE_CAMERA_REGISTER_SENSOR_HEIGHT, static_cast<guint32>(height));
  arv_fake_camera_write_register(fake, ARV_FAKE_CAMERA_REGISTER_WIDTH, static_cast<guint32>(width));
  arv_fake_camera_write_register(fake, ARV_FAKE_CAMERA_REGISTER_HEIGHT, static_cast<guint32>(height));
  if (!opt.user_id.empty()) {
    // GigE Vision bootstrap register "User-defined Name" (0x00E8, 16 bytes), part of the
    // discovery answer: what a DeviceUserID selector matches.
    char name[16] = {};
    opt.user_id.copy(name, sizeof name - 1);  // at most 15 characters (checked): NUL-terminated
    arv_fake_camera_write_memory(fake, kUserDefinedNameOffset, sizeof name, name);
  }
  // In trigger mode the fake checks for a software trigger once per 1/trigger_frequency.
  arv_fake_camera_set_trigger_frequency(fake, opt.trigger_poll_hz);
  srv->fake = fake;
  srv->gv = gv;
  srv->drop_ratio = opt.drop_ratio;
  arv_fake_camera_set_fill_pattern(fake, &fill_frame, srv.get());

  srv->say("ready " + address);
  std::fprintf(stderr, "cellalign-fake-camera: serial %s, %zu frames, %d x %d, order %s\n", opt.serial.c_str(),
               srv->frames.size(), width, height, opt.request_order ? "request" : "sequential");

  std::thread(read_commands, srv.get(), opt.exit_on_eof).detach();

  int sig = 0;
  sigwait(&sigs, &sig);
  // Joins the fake camera thread: no fill callback runs after this.
  g_object_unref(gv);
  std::fflush(stdout);
  // The stdin reader may still sit in a blocking read; _exit does not wait for it and skips
  // destructors that would race with it (srv is deliberately left alive).
  static_cast<void>(srv.release());
  std::_Exit(0);
}
