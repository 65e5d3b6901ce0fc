// cellalign-robot-sim: plays the KUKA controller's side of RSI on loopback. Every IPO cycle
// (timer-driven, absolute deadlines on CLOCK_MONOTONIC) it sends <Rob TYPE="KUKA"> with RIst,
// optional EIst, Delay and IPOC to the sensor; with --expect-answers it checks each answer the
// way the controller does (IPOC echoed, in before the next cycle, else a late packet / timeout).
//
// stdout protocol (line-buffered, flushed): "ready" once sending, "arrived N" when move N has
// ended and the robot is still, "error MESSAGE" for a bad command, one JSON line of statistics
// on "stats" and on exit (quit, SIGTERM, SIGINT, --duration-s).
#include <arpa/inet.h>
#include <netdb.h>
#include <netinet/in.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <fstream>
#include <mutex>
#include <optional>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>
#include <pugixml.hpp>

#include "cellalign/geometry.hpp"

namespace {

using cellalign::KukaPose;

std::atomic<bool> g_stop{false};
extern "C" void on_signal(int) { g_stop.store(true); }

std::int64_t monotonic_ns() {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<std::int64_t>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

// A mutex with priority inheritance: the cycle thread (SCHED_FIFO) shares state with the
// command thread (SCHED_OTHER). With a plain mutex, a command thread preempted while holding it
// on a loaded machine holds the controller's cycle for a whole time slice, and the test would
// blame the sensor for the controller's own lateness.
class PiMutex {
 public:
  PiMutex() {
    pthread_mutexattr_t attr;
    pthread_mutexattr_init(&attr);
    const int rc = pthread_mutexattr_setprotocol(&attr, PTHREAD_PRIO_INHERIT);
    if (rc != 0) std::fprintf(stderr, "cellalign-robot-sim: no priority inheritance for the cycle mutex (%s)\n", std::strerror(rc));
    if (const int e = pthread_mutex_init(&m_, &attr); e != 0) {
      std::fprintf(stderr, "cellalign-robot-sim: cannot create the cycle mutex (%s)\n", std::strerror(e));
      std::abort();
    }
    pthread_mutexattr_destroy(&attr);
  }
  ~PiMutex() { pthread_mutex_destroy(&m_); }
  PiMutex(const PiMutex&) = delete;
  PiMutex& operator=(const PiMutex&) = delete;
  void lock() noexcept { pthread_mutex_lock(&m_); }
  void unlock() noexcept { pthread_mutex_unlock(&m_); }

 private:
  pthread_mutex_t m_;
};

// Times (CLOCK_MONOTONIC, ns) of the first kCapacity events of one kind, for the statistics:
// a test lines them up with what else the machine did at that moment.
class EventTimes {
 public:
  static constexpr std::size_t kCapacity = 2048;
  void add(std::int64_t t_ns) noexcept {
    if (count_ < kCapacity) times_[count_] = t_ns;
    ++count_;
  }
  nlohmann::json to_json_ms() const {
    nlohmann::json a = nlohmann::json::array();
    for (std::size_t i = 0; i < std::min(count_, kCapacity); ++i) a.push_back(static_cast<double>(times_[i]) * 1e-6);
    return a;
  }

 private:
  std::array<std::int64_t, kCapacity> times_{};
  std::size_t count_ = 0;
};

timespec to_timespec(std::int64_t ns) {
  timespec ts{};
  ts.tv_sec = static_cast<time_t>(ns / 1'000'000'000);
  ts.tv_nsec = static_cast<long>(ns % 1'000'000'000);
  return ts;
}

struct Pose {
  Eigen::Vector3d p = Eigen::Vector3d::Zero();
  Eigen::Quaterniond q = Eigen::Quaterniond::Identity();
};

Pose pose_from_kuka(const KukaPose& k) {
  Pose r;
  r.p = Eigen::Vector3d(k.x, k.y, k.z);
  r.q = Eigen::Quaterniond(cellalign::rotation_from_kuka_abc(k.a, k.b, k.c)).normalized();
  return r;
}

struct Segment {
  Pose target;
  double move_ms = -1;  // < 0: from the distance
  double dwell_ms = 0;
  std::uint64_t number = 0;
};

double default_move_ms(const Pose& from, const Pose& to) {
  // 250 mm/s and 45 deg/s, at least 200 ms: a cautious cell speed.
  const double mm = (to.p - from.p).norm();
  const double deg = cellalign::rad_to_deg(from.q.angularDistance(to.q));
  return std::max({200.0, mm / 0.25, deg / 0.045});
}

struct Options {
  sockaddr_in target{};
  sockaddr_in bind{};
  int cycle_ms = 4;
  bool expect_answers = false;
  std::string trajectory;
  KukaPose start{1000, 0, 1000, 180, 0, 180};
  std::vector<double> eist;
  std::uint64_t ipoc_start = 1000;
  double duration_s = 0;
  int max_late = 0;
  bool realtime = false;
  std::string type = "KUKA";
};

[[noreturn]] void usage_error(const std::string& what) {
  std::fprintf(stderr,
               "cellalign-robot-sim: %s\n"
               "usage: cellalign-robot-sim --target HOST:PORT [--bind HOST:PORT] [--cycle-ms 4|12]\n"
               "         [--expect-answers] [--max-late N] [--trajectory FILE] [--start X,Y,Z,A,B,C]\n"
               "         [--eist E1,E2,..] [--ipoc-start N] [--duration-s S] [--type KUKA] [--realtime]\n",
               what.c_str());
  std::exit(2);
}

sockaddr_in parse_endpoint(const std::string& text, const char* option) {
  const auto colon = text.rfind(':');
  if (colon == std::string::npos) usage_error(std::string(option) + " needs HOST:PORT, got '" + text + "'");
  const std::string host = text.substr(0, colon);
  const std::string port = text.substr(colon + 1);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  unsigned p = 0;
  const auto [end, ec] = std::from_chars(port.data(), port.data() + port.size(), p);
  if (ec != std::errc{} || end != port.data() + port.size() || p > 65535) {
    usage_error(std::string(option) + ": bad port '" + port + "'");
  }
  a.sin_port = htons(static_cast<std::uint16_t>(p));
  if (host.empty() || host == "*") {
    a.sin_addr.s_addr = htonl(INADDR_ANY);
  } else if (inet_pton(AF_INET, host.c_str(), &a.sin_addr) != 1) {
    addrinfo hints{};
    hints.ai_family = AF_INET;
    hints.ai_socktype = SOCK_DGRAM;
    addrinfo* res = nullptr;
    if (getaddrinfo(host.c_str(), nullptr, &hints, &res) != 0 || res == nullptr) {
      usage_error(std::string(option) + ": cannot resolve '" + host + "'");
    }
    a.sin_addr = reinterpret_cast<sockaddr_in*>(res->ai_addr)->sin_addr;
    freeaddrinfo(res);
  }
  return a;
}

std::vector<double> parse_list(const std::string& text, const char* option) {
  std::vector<double> v;
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    double d = 0;
    const auto [end, ec] = std::from_chars(item.data(), item.data() + item.size(), d);
    if (ec != std::errc{} || end != item.data() + item.size() || !std::isfinite(d)) {
      usage_error(std::string(option) + ": '" + item + "' is not a number");
    }
    v.push_back(d);
  }
  return v;
}

Options parse_options(int argc, char** argv) {
  Options o;
  o.bind.sin_family = AF_INET;
  o.bind.sin_addr.s_addr = htonl(INADDR_ANY);
  bool have_target = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const auto value = [&]() -> std::string {
      if (i + 1 >= argc) usage_error(a + " needs a value");
      return argv[++i];
    };
    if (a == "--target") { o.target = parse_endpoint(value(), "--target"); have_target = true; }
    else if (a == "--bind") o.bind = parse_endpoint(value(), "--bind");
    else if (a == "--cycle-ms") {
      const std::string v = value();
      if (v == "4") o.cycle_ms = 4; else if (v == "12") o.cycle_ms = 12;
      else usage_error("--cycle-ms must be 4 or 12, got '" + v + "'");
    }
    else if (a == "--expect-answers") o.expect_answers = true;
    else if (a == "--max-late") {
      const auto v = parse_list(value(), "--max-late");
      if (v.size() != 1 || v[0] < 0 || v[0] > 1e6) usage_error("--max-late needs one count >= 0");
      o.max_late = static_cast<int>(v[0]);
    }
    else if (a == "--trajectory") o.trajectory = value();
    else if (a == "--start") {
      const auto v = parse_list(value(), "--start");
      if (v.size() != 6) usage_error("--start needs X,Y,Z,A,B,C");
      o.start = {v[0], v[1], v[2], v[3], v[4], v[5]};
    }
    else if (a == "--eist") {
      o.eist = parse_list(value(), "--eist");
      if (o.eist.empty() || o.eist.size() > 6) usage_error("--eist needs 1 to 6 values");
    }
    else if (a == "--ipoc-start") {
      const std::string v = value();
      const auto [end, ec] = std::from_chars(v.data(), v.data() + v.size(), o.ipoc_start);
      if (ec != std::errc{} || end != v.data() + v.size()) usage_error("--ipoc-start: bad value '" + v + "'");
    }
    else if (a == "--duration-s") {
      const auto v = parse_list(value(), "--duration-s");
      if (v.size() != 1 || v[0] < 0) usage_error("--duration-s needs one value >= 0");
      o.duration_s = v[0];
    }
    else if (a == "--type") o.type = value();
    else if (a == "--realtime") o.realtime = true;
    else if (a == "--help" || a == "-h") usage_error("help");
    else usage_error("unknown option '" + a + "'");
  }
  if (!have_target) usage_error("--target HOST:PORT is required");
  return o;
}

std::vector<Segment> load_trajectory(const std::string& path) {
  std::ifstream in(path);
  if (!in) usage_error("--trajectory: cannot open '" + path + "'");
  std::vector<Segment> out;
  try {
    const nlohmann::json j = nlohmann::json::parse(in);
    if (!j.is_array()) usage_error("--trajectory '" + path + "': expected a JSON list of poses");
    for (std::size_t i = 0; i < j.size(); ++i) {
      const auto& e = j[i];
      KukaPose k;
      k.x = e.at("x").get<double>(); k.y = e.at("y").get<double>(); k.z = e.at("z").get<double>();
      k.a = e.at("a").get<double>(); k.b = e.at("b").get<double>(); k.c = e.at("c").get<double>();
      Segment s;
      s.target = pose_from_kuka(k);
      s.move_ms = e.value("move_ms", -1.0);
      s.dwell_ms = e.value("dwell_ms", 0.0);
      if (!std::isfinite(k.x + k.y + k.z + k.a + k.b + k.c) || !std::isfinite(s.move_ms) || !std::isfinite(s.dwell_ms) ||
          s.dwell_ms < 0) {
        usage_error("--trajectory '" + path + "': entry " + std::to_string(i) + " has a bad value");
      }
      out.push_back(s);
    }
  } catch (const nlohmann::json::exception& e) {
    usage_error("--trajectory '" + path + "': " + e.what());
  }
  return out;
}

// Round-trip histogram in 1 us bins up to 20 ms.
struct RttHistogram {
  std::vector<std::uint64_t> bins = std::vector<std::uint64_t>(20001, 0);
  std::uint64_t total = 0;
  std::int64_t max_us = 0;
  void add(std::int64_t ns) {
    const std::int64_t us = std::max<std::int64_t>(0, ns / 1000);
    ++bins[static_cast<std::size_t>(std::min<std::int64_t>(us, 20000))];
    ++total;
    max_us = std::max(max_us, us);
  }
  std::int64_t quantile(double q) const {
    if (total == 0) return 0;
    const auto rank = std::max<std::uint64_t>(1, static_cast<std::uint64_t>(std::ceil(q * static_cast<double>(total))));
    std::uint64_t seen = 0;
    for (std::size_t i = 0; i < bins.size(); ++i) {
      seen += bins[i];
      if (seen >= rank) return static_cast<std::int64_t>(i);
    }
    return max_us;
  }
};

class Robot {
 public:
  explicit Robot(const Options& o) : options_(o), current_(pose_from_kuka(o.start)) {}

  void enqueue(Segment s) {
    std::lock_guard lock(mutex_);
    s.number = ++segments_;
    queue_.push_back(s);
  }
  void set_jitter(double mm, double deg) {
    std::lock_guard lock(mutex_);
    jitter_mm_ = mm;
    jitter_deg_ = deg;
  }
  void set_silent(bool on) { silent_.store(on); }
  std::uint64_t arrived() const { return arrived_.load(); }

  int open_socket() {
    fd_ = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (fd_ < 0) return errno;
    if (::bind(fd_, reinterpret_cast<const sockaddr*>(&options_.bind), sizeof options_.bind) != 0) return errno;
    return 0;
  }

  void run() {
    if (options_.realtime) {
      sched_param p{};
      p.sched_priority = 70;
      if (const int rc = pthread_setschedparam(pthread_self(), SCHED_FIFO, &p); rc != 0) {
        std::fprintf(stderr, "cellalign-robot-sim: SCHED_FIFO not permitted (%s)\n", std::strerror(rc));
      }
    }
    const std::int64_t cycle = static_cast<std::int64_t>(options_.cycle_ms) * 1'000'000;
    std::uint64_t ipoc = options_.ipoc_start;
    std::int64_t deadline = monotonic_ns();
    std::mt19937_64 rng(12345);
    std::normal_distribution<double> normal(0.0, 1.0);
    char datagram[1024];
    char answer[2048];
    while (!g_stop.load() && !stopped_by_timeout_.load()) {
      const std::int64_t tick = deadline;
      deadline += cycle;
      Pose pose = step(tick);
      double jmm = 0, jdeg = 0;
      {
        std::lock_guard lock(mutex_);
        jmm = jitter_mm_;
        jdeg = jitter_deg_;
      }
      KukaPose k;
      k.x = pose.p.x(); k.y = pose.p.y(); k.z = pose.p.z();
      const Eigen::Vector3d abc = cellalign::kuka_abc_from_rotation(pose.q.toRotationMatrix());
      k.a = abc.x(); k.b = abc.y(); k.c = abc.z();
      if (jmm > 0) { k.x += jmm * normal(rng); k.y += jmm * normal(rng); k.z += jmm * normal(rng); }
      if (jdeg > 0) { k.a += jdeg * normal(rng); k.b += jdeg * normal(rng); k.c += jdeg * normal(rng); }

      if (!silent_.load()) {
        const std::size_t n = format_rob(datagram, sizeof datagram, k, ipoc);
        const std::int64_t sent_ns = monotonic_ns();
        if (::sendto(fd_, datagram, n, 0, reinterpret_cast<const sockaddr*>(&options_.target), sizeof options_.target) ==
            static_cast<ssize_t>(n)) {
          sent_.fetch_add(1);
        } else {
          send_errors_.fetch_add(1);
        }
        if (options_.expect_answers) wait_for_answer(ipoc, sent_ns, deadline, answer, sizeof answer);
      }
      ipoc += static_cast<std::uint64_t>(options_.cycle_ms);
      // Absolute deadlines: a slow cycle does not push every later cycle back.
      const timespec ts = to_timespec(deadline);
      while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {
      }
      const std::int64_t now = monotonic_ns();
      if (now - deadline > cycle) {  // descheduled for whole cycles: the IPO clock moved on
        const std::int64_t missed = (now - deadline) / cycle;
        overruns_.fetch_add(static_cast<std::uint64_t>(missed));
        {
          std::lock_guard lock(mutex_);
          overrun_at_.add(now);
        }
        deadline += missed * cycle;
        ipoc += static_cast<std::uint64_t>(missed * options_.cycle_ms);
      }
    }
  }

  // The cycle thread takes the same mutex every cycle: under it only plain copies and the
  // histogram's quantiles; the JSON is built after it is released.
  std::string statistics_json() {
    std::uint64_t on_time = 0, late = 0, timeouts = 0, mismatches = 0, malformed = 0, max_consecutive = 0, moves = 0;
    std::int64_t p50 = 0, p99 = 0, p999 = 0, max_us = 0;
    EventTimes timeout_at, overrun_at;
    {
      std::lock_guard lock(mutex_);
      on_time = on_time_;
      late = late_;
      timeouts = timeouts_;
      mismatches = mismatches_;
      malformed = malformed_;
      max_consecutive = max_consecutive_;
      moves = segments_;
      timeout_at = timeout_at_;
      overrun_at = overrun_at_;
      p50 = rtt_.quantile(0.5);
      p99 = rtt_.quantile(0.99);
      p999 = rtt_.quantile(0.999);
      max_us = rtt_.max_us;
    }
    nlohmann::json j;
    j["sent"] = sent_.load();
    j["send_errors"] = send_errors_.load();
    j["cycle_ms"] = options_.cycle_ms;
    j["expect_answers"] = options_.expect_answers;
    j["answers_on_time"] = on_time;
    j["late_answers"] = late;
    j["timeouts"] = timeouts;
    j["ipoc_mismatches"] = mismatches;
    j["malformed_answers"] = malformed;
    j["max_consecutive_timeouts"] = max_consecutive;
    j["stopped_by_timeout"] = stopped_by_timeout_.load();
    j["overruns"] = overruns_.load();
    // When each timeout's cycle ended and when the controller itself woke whole cycles late
    // (CLOCK_MONOTONIC, ms; the first EventTimes::kCapacity of each).
    j["timeout_at_ms"] = timeout_at.to_json_ms();
    j["overrun_at_ms"] = overrun_at.to_json_ms();
    j["moves"] = moves;
    j["arrived"] = arrived_.load();
    j["rtt_us"] = {{"p50", p50}, {"p99", p99}, {"p999", p999}, {"max", max_us}};
    return j.dump();
  }

  int fd() const { return fd_; }

 private:
  std::size_t format_rob(char* out, std::size_t cap, const KukaPose& k, std::uint64_t ipoc) {
    int n = std::snprintf(out, cap,
                          "<Rob TYPE=\"%s\"><RIst X=\"%.4f\" Y=\"%.4f\" Z=\"%.4f\" A=\"%.4f\" B=\"%.4f\" C=\"%.4f\"/>",
                          options_.type.c_str(), k.x, k.y, k.z, k.a, k.b, k.c);
    if (!options_.eist.empty()) {
      n += std::snprintf(out + n, cap - static_cast<std::size_t>(n), "<EIst");
      for (std::size_t i = 0; i < options_.eist.size(); ++i) {
        n += std::snprintf(out + n, cap - static_cast<std::size_t>(n), " E%zu=\"%.4f\"", i + 1, options_.eist[i]);
      }
      n += std::snprintf(out + n, cap - static_cast<std::size_t>(n), "/>");
    }
    std::uint64_t delay = 0;
    {
      std::lock_guard lock(mutex_);
      delay = timeouts_;
    }
    n += std::snprintf(out + n, cap - static_cast<std::size_t>(n), "<Delay D=\"%llu\"/><IPOC>%llu</IPOC></Rob>",
                       static_cast<unsigned long long>(delay), static_cast<unsigned long long>(ipoc));
    return static_cast<std::size_t>(std::min<int>(n, static_cast<int>(cap) - 1));
  }

  void wait_for_answer(std::uint64_t ipoc, std::int64_t sent_ns, std::int64_t deadline, char* buf, std::size_t cap) {
    bool answered = false;
    for (;;) {
      const std::int64_t left = deadline - monotonic_ns();
      if (left <= 0) break;
      pollfd p{fd_, POLLIN, 0};
      const timespec ts = to_timespec(left);
      const int r = ::ppoll(&p, 1, &ts, nullptr);
      if (r < 0 && errno == EINTR) continue;
      if (r <= 0) break;
      for (;;) {
        const ssize_t n = ::recv(fd_, buf, cap - 1, MSG_DONTWAIT);
        if (n < 0) break;
        const std::int64_t now = monotonic_ns();
        buf[n] = '\0';
        pugi::xml_document doc;
        const pugi::xml_parse_result res = doc.load_buffer(buf, static_cast<std::size_t>(n));
        const pugi::xml_node root = doc.document_element();
        std::uint64_t got = 0;
        const char* text = root.child("IPOC").child_value();
        const auto [end, ec] = std::from_chars(text, text + std::strlen(text), got);
        std::lock_guard lock(mutex_);
        if (!res || std::strcmp(root.name(), "Sen") != 0 || ec != std::errc{} || *end != '\0') {
          ++malformed_;
        } else if (got == ipoc && !answered) {
          answered = true;
          ++on_time_;
          rtt_.add(now - sent_ns);
        } else if (got < ipoc) {
          ++late_;  // the answer to an earlier cycle, already counted as a timeout
        } else {
          ++mismatches_;
        }
      }
      if (answered) break;
    }
    std::lock_guard lock(mutex_);
    if (answered) {
      consecutive_ = 0;
      return;
    }
    ++timeouts_;
    timeout_at_.add(deadline);
    ++consecutive_;
    max_consecutive_ = std::max(max_consecutive_, consecutive_);
    // The controller stops RSI after the configured number of successive late packets.
    if (options_.max_late > 0 && consecutive_ >= static_cast<std::uint64_t>(options_.max_late)) {
      stopped_by_timeout_.store(true);
    }
  }

  // The commanded pose at time t: smooth (minimum-jerk) moves between queued targets.
  Pose step(std::int64_t t) {
    std::lock_guard lock(mutex_);
    if (!active_ && !queue_.empty()) {
      seg_ = queue_.front();
      queue_.pop_front();
      seg_from_ = current_;
      if (seg_.move_ms < 0) seg_.move_ms = default_move_ms(seg_from_, seg_.target);
      seg_start_ = t;
      active_ = true;
      seg_arrived_ = false;
    }
    if (active_) {
      const double e_ms = static_cast<double>(t - seg_start_) * 1e-6;
      if (e_ms < seg_.move_ms) {
        const double u = e_ms / seg_.move_ms;
        const double s = u * u * u * (10 - 15 * u + 6 * u * u);
        current_.p = seg_from_.p + s * (seg_.target.p - seg_from_.p);
        current_.q = seg_from_.q.slerp(s, seg_.target.q);
      } else {
        current_ = seg_.target;
        if (!seg_arrived_) {
          seg_arrived_ = true;
          arrived_.store(seg_.number);
        }
        if (e_ms >= seg_.move_ms + seg_.dwell_ms) active_ = false;
      }
    }
    return current_;
  }

  Options options_;
  int fd_ = -1;
  PiMutex mutex_;
  std::deque<Segment> queue_;
  std::uint64_t segments_ = 0;
  Pose current_;
  bool active_ = false;
  bool seg_arrived_ = false;
  Segment seg_;
  Pose seg_from_;
  std::int64_t seg_start_ = 0;
  double jitter_mm_ = 0, jitter_deg_ = 0;
  std::atomic<bool> silent_{false};
  std::atomic<std::uint64_t> arrived_{0};
  std::atomic<std::uint64_t> sent_{0}, send_errors_{0}, overruns_{0};
  std::atomic<bool> stopped_by_timeout_{false};
  std::uint64_t on_time_ = 0, late_ = 0, timeouts_ = 0, mismatches_ = 0, malformed_ = 0;
  std::uint64_t consecutive_ = 0, max_consecutive_ = 0;
  RttHistogram rtt_;
  EventTimes timeout_at_, overrun_at_;
};

void say(const std::string& line) {
  std::fputs(line.c_str(), stdout);
  std::fputc('\n', stdout);
  std::fflush(stdout);
}

// Returns false for quit.
bool command(Robot& robot, const std::string& line) {
  std::istringstream in(line);
  std::string verb;
  if (!(in >> verb)) return true;
  std::vector<double> args;
  std::string word;
  std::vector<std::string> words;
  while (in >> word) words.push_back(word);
  const auto numbers = [&](std::size_t min, std::size_t max) -> bool {
    if (words.size() < min || words.size() > max) return false;
    for (const auto& w : words) {
      double d = 0;
      const auto [end, ec] = std::from_chars(w.data(), w.data() + w.size(), d);
      if (ec != std::errc{} || end != w.data() + w.size() || !std::isfinite(d)) return false;
      args.push_back(d);
    }
    return true;
  };
  if (verb == "move") {
    if (!numbers(6, 7) || (args.size() == 7 && args[6] < 0)) {
      say("error move needs X Y Z A B C [move_ms >= 0]");
      return true;
    }
    Segment s;
    s.target = pose_from_kuka({args[0], args[1], args[2], args[3], args[4], args[5]});
    if (args.size() == 7) s.move_ms = args[6];
    robot.enqueue(s);
  } else if (verb == "jitter") {
    if (!numbers(2, 2) || args[0] < 0 || args[1] < 0) {
      say("error jitter needs MM DEG >= 0");
      return true;
    }
    robot.set_jitter(args[0], args[1]);
  } else if (verb == "silent") {
    if (words.size() != 1 || (words[0] != "on" && words[0] != "off")) {
      say("error silent needs on|off");
      return true;
    }
    robot.set_silent(words[0] == "on");
  } else if (verb == "stats") {
    say(robot.statistics_json());
  } else if (verb == "quit") {
    return false;
  } else {
    say("error unknown command '" + verb + "'");
  }
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  const Options options = parse_options(argc, argv);
  Robot robot(options);
  if (!options.trajectory.empty()) {
    for (const Segment& s : load_trajectory(options.trajectory)) robot.enqueue(s);
  }
  if (const int e = robot.open_socket(); e != 0) {
    std::fprintf(stderr, "cellalign-robot-sim: cannot bind the socket: %s\n", std::strerror(e));
    return 1;
  }
  struct sigaction sa{};
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGTERM, &sa, nullptr);
  sigaction(SIGINT, &sa, nullptr);
  signal(SIGPIPE, SIG_IGN);

  std::thread cycle([&robot] { robot.run(); });
  say("ready");

  const std::int64_t end_ns =
      options.duration_s > 0 ? monotonic_ns() + static_cast<std::int64_t>(options.duration_s * 1e9) : INT64_MAX;
  std::uint64_t printed = 0;
  bool stdin_open = true;
  std::string pending;
  char buf[4096];
  while (!g_stop.load() && monotonic_ns() < end_ns) {
    for (const std::uint64_t a = robot.arrived(); printed < a;) say("arrived " + std::to_string(++printed));
    if (!stdin_open) {
      usleep(5000);
      continue;
    }
    pollfd p{0, POLLIN, 0};
    const int r = ::poll(&p, 1, 5);
    if (r <= 0) continue;
    const ssize_t n = ::read(0, buf, sizeof buf);
    if (n <= 0) {
      if (n < 0 && errno == EINTR) continue;
      stdin_open = false;  // EOF: keep playing until a signal or --duration-s
      continue;
    }
    pending.append(buf, static_cast<std::size_t>(n));
    for (std::size_t nl; (nl = pending.find('\n')) != std::string::npos;) {
      const std::string line = pending.substr(0, nl);
      pending.erase(0, nl + 1);
      if (!command(robot, line)) g_stop.store(true);
    }
  }
  g_stop.store(true);
  cycle.join();
  for (const std::uint64_t a = robot.arrived(); printed < a;) say("arrived " + std::to_string(++printed));
  say(robot.statistics_json());
  return 0;
}
