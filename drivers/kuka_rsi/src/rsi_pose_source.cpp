#include "cellalign/kuka_rsi/rsi_pose_source.hpp"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstring>
#include <future>
#include <mutex>
#include <stdexcept>

#include "rsi_parser.hpp"

namespace cellalign::kuka_rsi {

// ---------------------------------------------------------------------------------------------
// Histogram

std::size_t RsiLatencyHistogram::bin_of(std::int64_t ns) noexcept {
  if (ns < 0) ns = 0;
  if (ns < 1'000'000) return static_cast<std::size_t>(ns / 2'000);
  if (ns < 20'000'000) return kFineBins + static_cast<std::size_t>((ns - 1'000'000) / 50'000);
  return kBins - 1;
}

std::int64_t RsiLatencyHistogram::bin_upper_ns(std::size_t bin) noexcept {
  if (bin < kFineBins) return static_cast<std::int64_t>(bin + 1) * 2'000;
  if (bin < kFineBins + kCoarseBins) return 1'000'000 + static_cast<std::int64_t>(bin - kFineBins + 1) * 50'000;
  return INT64_MAX;
}

std::int64_t RsiLatencyHistogram::quantile_ns(double q) const noexcept {
  if (total == 0) return 0;
  q = std::clamp(q, 0.0, 1.0);
  // The smallest bin whose cumulative count reaches ceil(q * total).
  const auto rank = static_cast<std::uint64_t>(std::ceil(q * static_cast<double>(total)));
  std::uint64_t seen = 0;
  for (std::size_t i = 0; i < kBins; ++i) {
    seen += counts[i];
    if (seen >= std::max<std::uint64_t>(rank, 1)) return i == kBins - 1 ? max_ns : std::min(bin_upper_ns(i), max_ns);
  }
  return max_ns;
}

// ---------------------------------------------------------------------------------------------

namespace {

HostTimeNs monotonic_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<HostTimeNs>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

HostTimeNs realtime_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_REALTIME, &ts);
  return static_cast<HostTimeNs>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

using Counter = std::atomic<std::uint64_t>;

// Written by the receive thread only (relaxed increments); read by anyone.
struct AtomicStatistics {
  Counter packets{0}, accepted{0}, malformed{0}, oversized{0}, drained{0}, foreign{0}, duplicates{0}, reordered{0},
      ipoc_gaps{0}, missed_cycles{0}, resyncs{0}, answers{0}, late_answers{0}, unanswered{0}, send_errors{0},
      last_ipoc{0};
  std::atomic<std::int64_t> last_delay{-1};
  std::atomic<RsiParseStatus> last_parse_error{RsiParseStatus::ok};
  std::array<Counter, RsiLatencyHistogram::kBins> histogram{};
  std::atomic<std::int64_t> max_latency_ns{0};
};

void bump(Counter& c, std::uint64_t n = 1) noexcept { c.store(c.load(std::memory_order_relaxed) + n, std::memory_order_relaxed); }

bool xml_safe(const std::string& s) noexcept {
  for (const char c : s) {
    if (c == '"' || c == '<' || c == '>' || c == '&' || static_cast<unsigned char>(c) < 0x20) return false;
  }
  return true;
}

}  // namespace

struct RsiPoseSource::Impl {
  RsiOptions options;
  PoseStore& store;
  Transform tool_from_flange;
  in_addr bind_address{};
  in_addr controller{};             // accepted sender (receive thread after start)
  bool controller_known = false;    // configured, or latched from the first sender
  std::int64_t cycle_ns;

  int fd = -1;                       // control thread and the receive thread (while it runs)
  std::atomic<bool> is_open{false};  // for status() on any thread
  std::atomic<std::uint16_t> port{0};
  std::thread thread;
  std::atomic<bool> stop_requested{false};
  std::atomic<bool> running{false};
  std::atomic<bool> realtime_granted{false};
  std::atomic<std::uint64_t> loop_turns{0};  // the receive loop's turns (watchdog)
  std::atomic<HostTimeNs> last_valid_ns{0};
  std::atomic<const char*> runtime_error{nullptr};  // string literals only: no allocation
  AtomicStatistics stats;

  mutable std::mutex control_mutex;  // guards the strings the control thread writes
  std::string open_error;
  std::string realtime_problem;

  detail::RsiParser parser;
  std::array<char, 256> reply{};
  std::array<char, 256> control{};  // recvmsg ancillary data (SO_TIMESTAMPNS)

  Impl(const RsiOptions& o, PoseStore& s)
      : options(o), store(s), tool_from_flange(o.flange_from_tool.inverse(Eigen::Isometry)),
        cycle_ns(static_cast<std::int64_t>(o.cycle_ms) * 1'000'000), parser(o.receive_buffer_bytes) {}

  void run(std::promise<void>& started) noexcept;
  void handle(std::size_t length, bool truncated, HostTimeNs received_ns, const sockaddr_in& sender,
              std::uint64_t drained_before) noexcept;
  void try_realtime() noexcept;
};

RsiPoseSource::RsiPoseSource(const RsiOptions& options, PoseStore& store) {
  const auto fail = [](const std::string& what) { throw std::invalid_argument("RSI options: " + what); };
  in_addr address{};
  if (inet_pton(AF_INET, options.bind_address.c_str(), &address) != 1) {
    fail("bind_address '" + options.bind_address + "' is not an IPv4 address");
  }
  if (options.cycle_ms != 4 && options.cycle_ms != 12) {
    fail("cycle_ms must be 4 or 12, got " + std::to_string(options.cycle_ms));
  }
  if (options.sen_type.empty() || options.sen_type.size() > 64 || !xml_safe(options.sen_type)) {
    fail("sen_type '" + options.sen_type + "' must be 1..64 characters without quotes, <, >, &");
  }
  if (!is_rigid(options.flange_from_tool.matrix(), 1e-6)) fail("flange_from_tool is not a rigid transform");
  if (!is_rigid(options.world_from_base.matrix(), 1e-6)) fail("world_from_base is not a rigid transform");
  if (!(options.link_timeout_ms > 0) || !std::isfinite(options.link_timeout_ms)) {
    fail("link_timeout_ms must be > 0, got " + std::to_string(options.link_timeout_ms));
  }
  if (options.realtime_priority < 1 || options.realtime_priority > 99) {
    fail("realtime_priority must be in 1..99, got " + std::to_string(options.realtime_priority));
  }
  if (options.receive_buffer_bytes < 256 || options.receive_buffer_bytes > 65536) {
    fail("receive_buffer_bytes must be in 256..65536, got " + std::to_string(options.receive_buffer_bytes));
  }
  in_addr controller{};
  if (!options.controller_address.empty() && inet_pton(AF_INET, options.controller_address.c_str(), &controller) != 1) {
    fail("controller_address '" + options.controller_address + "' is not an IPv4 address");
  }
  impl_ = std::make_unique<Impl>(options, store);
  impl_->bind_address = address;
  impl_->controller = controller;
  impl_->controller_known = !options.controller_address.empty();
}

RsiPoseSource::~RsiPoseSource() {
  stop();
  close();
}

Transform RsiPoseSource::base_from_flange(const KukaPose& rist) const noexcept {
  return impl_->options.world_from_base * transform_from_kuka(rist) * impl_->tool_from_flange;
}

bool RsiPoseSource::open() noexcept {
  Impl& m = *impl_;
  if (m.fd >= 0) return true;
  const auto failed = [&](const char* what) {
    const int e = errno;
    std::lock_guard lock(m.control_mutex);
    try {
      m.open_error = std::string(what) + " " + m.options.bind_address + ":" + std::to_string(m.options.port) + ": " +
                     std::strerror(e);
    } catch (...) {
    }
    if (m.fd >= 0) ::close(m.fd);
    m.fd = -1;
    return false;
  };
  m.fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (m.fd < 0) return failed("socket");
  const int on = 1;
  // Kernel receive timestamps: latency and pose time are measured from the datagram's arrival,
  // not from when this thread got around to it.
  if (setsockopt(m.fd, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on) != 0) return failed("SO_TIMESTAMPNS on");
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(m.options.port);
  addr.sin_addr = m.bind_address;
  if (::bind(m.fd, reinterpret_cast<const sockaddr*>(&addr), sizeof addr) != 0) return failed("bind");
  socklen_t len = sizeof addr;
  if (getsockname(m.fd, reinterpret_cast<sockaddr*>(&addr), &len) != 0) return failed("getsockname");
  m.port.store(ntohs(addr.sin_port));
  m.is_open.store(true);
  std::lock_guard lock(m.control_mutex);
  m.open_error.clear();
  return true;
}

void RsiPoseSource::close() noexcept {
  stop();
  Impl& m = *impl_;
  m.is_open.store(false);
  if (m.fd >= 0) ::close(m.fd);
  m.fd = -1;
  m.port.store(0);
}

bool RsiPoseSource::start() noexcept {
  Impl& m = *impl_;
  if (m.running.load()) return true;
  if (m.fd < 0 && !open()) return false;
  m.stop_requested.store(false);
  try {
    std::promise<void> started;
    std::future<void> ready = started.get_future();
    m.thread = std::thread([&m, &started] { m.run(started); });
    ready.wait();  // realtime_problem() is settled when start() returns
  } catch (const std::exception& e) {
    std::lock_guard lock(m.control_mutex);
    m.open_error = std::string("cannot start the RSI thread: ") + e.what();
    return false;
  }
  m.running.store(true);
  return true;
}

void RsiPoseSource::stop() noexcept {
  Impl& m = *impl_;
  m.stop_requested.store(true);
  if (m.thread.joinable()) m.thread.join();
  m.running.store(false);
}

void RsiPoseSource::Impl::try_realtime() noexcept {
  std::string problem;
  if (options.realtime) {
    sched_param param{};
    param.sched_priority = options.realtime_priority;
    const int rc = pthread_setschedparam(pthread_self(), SCHED_FIFO, &param);
    if (rc != 0) {
      problem = "SCHED_FIFO priority " + std::to_string(options.realtime_priority) + " not permitted (" +
                std::strerror(rc) + ")";
    }
    if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0) {
      const int e = errno;
      problem += std::string(problem.empty() ? "" : "; ") + "mlockall failed (" + std::strerror(e) + ")";
    }
    // Touch the stack the loop will use, so no page fault lands inside a cycle.
    volatile unsigned char stack[64 * 1024];
    for (std::size_t i = 0; i < sizeof stack; i += 4096) stack[i] = 0;
    realtime_granted.store(problem.empty());
  } else {
    realtime_granted.store(false);
  }
  std::lock_guard lock(control_mutex);
  realtime_problem = problem;
}

void RsiPoseSource::Impl::run(std::promise<void>& started) noexcept {
  try {
    try_realtime();
  } catch (...) {
  }
  started.set_value();  // `started` lives on start()'s stack: not touched after this

  sockaddr_in sender{};
  iovec iov{};
  msghdr msg{};
  while (!stop_requested.load(std::memory_order_relaxed)) {
    pollfd p{fd, POLLIN, 0};
    const int ready = ::poll(&p, 1, 20);  // the timeout bounds stop()
    loop_turns.fetch_add(1, std::memory_order_relaxed);
    if (ready <= 0) continue;
    // Drain: only the newest datagram matters; older ones queued behind a stall are counted.
    bool got = false;
    std::uint64_t drained_now = 0;
    std::size_t length = 0;
    bool truncated = false;
    HostTimeNs received_ns = 0;
    sockaddr_in newest_sender{};
    for (;;) {
      iov.iov_base = parser.buffer();
      iov.iov_len = parser.capacity();
      msg = msghdr{};
      msg.msg_name = &sender;
      msg.msg_namelen = sizeof sender;
      msg.msg_iov = &iov;
      msg.msg_iovlen = 1;
      msg.msg_control = control.data();
      msg.msg_controllen = control.size();
      const ssize_t n = ::recvmsg(fd, &msg, MSG_DONTWAIT | MSG_TRUNC);
      if (n < 0) {
        if (errno == EINTR) continue;
        if (errno != EAGAIN && errno != EWOULDBLOCK) runtime_error.store("recvmsg failed", std::memory_order_relaxed);
        break;
      }
      const HostTimeNs mono = monotonic_ns();
      // Only the controller's datagrams reach the parser: a pose from anyone else is an injection.
      if (!controller_known) {
        controller = sender.sin_addr;
        controller_known = true;
      } else if (sender.sin_addr.s_addr != controller.s_addr) {
        bump(stats.foreign);
        continue;
      }
      bump(stats.packets);
      if (got) {
        ++drained_now;
        bump(stats.drained);
        if (options.mode == RsiMode::answer) bump(stats.unanswered);
      }
      got = true;
      length = static_cast<std::size_t>(n);
      truncated = length > parser.capacity() || (msg.msg_flags & MSG_TRUNC) != 0;
      newest_sender = sender;
      received_ns = mono;
      for (cmsghdr* c = CMSG_FIRSTHDR(&msg); c != nullptr; c = CMSG_NXTHDR(&msg, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS) {
          timespec ts{};
          std::memcpy(&ts, CMSG_DATA(c), sizeof ts);
          const HostTimeNs kernel_real = static_cast<HostTimeNs>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
          // CLOCK_REALTIME stamp -> monotonic: subtract its age now.
          const HostTimeNs age = realtime_ns() - kernel_real;
          if (age >= 0 && age < 1'000'000'000) received_ns = mono - age;
        }
      }
    }
    if (got) handle(length, truncated, received_ns, newest_sender, drained_now);
  }
}

void RsiPoseSource::Impl::handle(std::size_t length, bool truncated, HostTimeNs received_ns,
                                 const sockaddr_in& sender, std::uint64_t drained_before) noexcept {
  if (truncated) {
    bump(stats.oversized);
    bump(stats.malformed);
    stats.last_parse_error.store(RsiParseStatus::too_large, std::memory_order_relaxed);
    return;
  }
  RsiDatagram d;
  const RsiParseStatus status = parser.parse_in_place(length, d);
  if (status != RsiParseStatus::ok) {
    // No answer: without a readable IPOC there is nothing to echo; the controller counts it late.
    bump(stats.malformed);
    stats.last_parse_error.store(status, std::memory_order_relaxed);
    if (options.mode == RsiMode::answer) bump(stats.unanswered);
    return;
  }

  // Sequence: IPOC advances by the cycle in ms. Far backwards means the controller restarted.
  const std::uint64_t cycle = static_cast<std::uint64_t>(options.cycle_ms);
  const std::uint64_t last = stats.last_ipoc.load(std::memory_order_relaxed);
  const bool have_last = stats.accepted.load(std::memory_order_relaxed) > 0;
  if (have_last) {
    if (d.ipoc == last) {
      bump(stats.duplicates);
      return;
    }
    if (d.ipoc < last) {
      if (last - d.ipoc <= 1000 * cycle) {
        bump(stats.reordered);
        return;
      }
      bump(stats.resyncs);
    } else {
      // Datagrams drained unread just before this one account for part of the jump.
      const std::uint64_t delta = d.ipoc - last;
      const std::uint64_t expected = (drained_before + 1) * cycle;
      if (delta > 1000 * cycle) {
        bump(stats.resyncs);
      } else if (2 * delta > 2 * expected + cycle) {
        bump(stats.ipoc_gaps);
        bump(stats.missed_cycles, (delta + cycle / 2) / cycle - 1 - drained_before);
      }
    }
  }

  // Answer first: it is the part with a deadline.
  if (options.mode == RsiMode::answer) {
    const std::size_t n = format_rsi_answer(options.sen_type, d.ipoc, reply.data(), reply.size());
    const ssize_t sent = ::sendto(fd, reply.data(), n, MSG_DONTWAIT, reinterpret_cast<const sockaddr*>(&sender), sizeof sender);
    const HostTimeNs sent_ns = monotonic_ns();
    if (sent != static_cast<ssize_t>(n)) {
      bump(stats.send_errors);
      bump(stats.unanswered);
      runtime_error.store("sendto failed", std::memory_order_relaxed);
    } else {
      bump(stats.answers);
      const std::int64_t latency = sent_ns - received_ns;
      bump(stats.histogram[RsiLatencyHistogram::bin_of(latency)]);
      if (latency > stats.max_latency_ns.load(std::memory_order_relaxed)) {
        stats.max_latency_ns.store(latency, std::memory_order_relaxed);
      }
      if (latency > cycle_ns) bump(stats.late_answers);
    }
  }

  const Transform base_from_flange = options.world_from_base * transform_from_kuka(d.rist) * tool_from_flange;
  PoseSample s;
  s.host_time_ns = received_ns;
  s.position = base_from_flange.translation();
  s.orientation = Eigen::Quaterniond(base_from_flange.linear()).normalized();
  s.external_axes = d.external_axes;
  s.external_axis_count = d.external_axis_count;
  s.sequence = d.ipoc;
  store.push(s);

  stats.last_ipoc.store(d.ipoc, std::memory_order_relaxed);
  stats.last_delay.store(d.delay, std::memory_order_relaxed);
  bump(stats.accepted);
  last_valid_ns.store(received_ns, std::memory_order_relaxed);
}

RsiStatistics RsiPoseSource::statistics() const noexcept {
  const AtomicStatistics& a = impl_->stats;
  const auto r = [](const Counter& c) { return c.load(std::memory_order_relaxed); };
  RsiStatistics s;
  s.packets = r(a.packets);
  s.accepted = r(a.accepted);
  s.malformed = r(a.malformed);
  s.oversized = r(a.oversized);
  s.drained = r(a.drained);
  s.foreign = r(a.foreign);
  s.duplicates = r(a.duplicates);
  s.reordered = r(a.reordered);
  s.ipoc_gaps = r(a.ipoc_gaps);
  s.missed_cycles = r(a.missed_cycles);
  s.resyncs = r(a.resyncs);
  s.answers = r(a.answers);
  s.late_answers = r(a.late_answers);
  s.unanswered = r(a.unanswered);
  s.send_errors = r(a.send_errors);
  s.last_ipoc = r(a.last_ipoc);
  s.last_delay = a.last_delay.load(std::memory_order_relaxed);
  s.last_parse_error = a.last_parse_error.load(std::memory_order_relaxed);
  for (std::size_t i = 0; i < RsiLatencyHistogram::kBins; ++i) {
    s.reply_latency.counts[i] = r(a.histogram[i]);
    s.reply_latency.total += s.reply_latency.counts[i];
  }
  s.reply_latency.max_ns = a.max_latency_ns.load(std::memory_order_relaxed);
  return s;
}

std::uint16_t RsiPoseSource::bound_port() const noexcept { return impl_->port.load(); }

std::string RsiPoseSource::realtime_problem() const {
  std::lock_guard lock(impl_->control_mutex);
  return impl_->realtime_problem;
}

PoseLinkStatus RsiPoseSource::status() const noexcept {
  const Impl& m = *impl_;
  PoseLinkStatus s;
  const RsiStatistics st = statistics();
  s.packets = st.packets;
  s.malformed = st.malformed;
  s.late_answers = st.late_answers + st.unanswered;
  s.sequence_gaps = st.ipoc_gaps + st.reordered + st.duplicates;
  s.realtime = m.running.load() && m.realtime_granted.load();
  s.loop_turns = m.loop_turns.load(std::memory_order_relaxed);
  const HostTimeNs last = m.last_valid_ns.load();
  if (!m.is_open.load()) {
    s.state = LinkState::closed;
  } else if (!m.running.load()) {
    s.state = LinkState::connecting;
  } else if (st.accepted == 0) {
    s.state = LinkState::connecting;
  } else if (static_cast<double>(monotonic_ns() - last) > m.options.link_timeout_ms * 1e6) {
    s.state = LinkState::lost;
  } else {
    s.state = LinkState::up;
  }
  try {
    s.description = "RSI udp " + m.options.bind_address + ":" + std::to_string(m.port.load()) +
                    (m.options.mode == RsiMode::answer ? " answer mode" : " send-only") + ", " +
                    std::to_string(m.options.cycle_ms) + " ms, Sen Type " + m.options.sen_type;
    {
      std::lock_guard lock(m.control_mutex);
      s.last_error = m.open_error;
    }
    if (s.last_error.empty()) {
      if (const char* e = m.runtime_error.load()) {
        s.last_error = e;
      } else if (st.last_parse_error != RsiParseStatus::ok) {
        s.last_error = std::string("last malformed datagram: ") + to_string(st.last_parse_error);
      }
    }
    if (s.state == LinkState::lost && s.last_error.empty()) s.last_error = "no valid datagram within the link timeout";
  } catch (...) {
  }
  return s;
}

}  // namespace cellalign::kuka_rsi
