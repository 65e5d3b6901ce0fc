// ModbusPlcServer: one poll() thread, non-blocking sockets, one MbapFramer and one output
// buffer per connection. Nothing a client does can block the thread: reads take what is there,
// writes that would block stay buffered (and that client's input is not read until they drain).
#include "cellalign/plc_modbus/modbus_plc_server.hpp"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <charconv>
#include <cstring>
#include <ctime>
#include <optional>
#include <stdexcept>
#include <system_error>

namespace cellalign::plc_modbus {

namespace {

HostTimeNs now_ns() noexcept {
  timespec ts{};
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<HostTimeNs>(ts.tv_sec) * 1'000'000'000 + ts.tv_nsec;
}

std::string errno_text(int e) { return std::error_code(e, std::generic_category()).message(); }

// An address in network byte order; IPv4-mapped IPv6 peers are folded into IPv4 so one
// allowlist entry covers a client however the socket was bound.
struct IpAddress {
  int family = AF_UNSPEC;
  std::array<std::uint8_t, 16> bytes{};
};

struct AddressRule {
  IpAddress address;
  int prefix_bits = 0;
};

std::optional<IpAddress> parse_ip(const std::string& text) noexcept {
  IpAddress a;
  if (inet_pton(AF_INET, text.c_str(), a.bytes.data()) == 1) {
    a.family = AF_INET;
    return a;
  }
  if (inet_pton(AF_INET6, text.c_str(), a.bytes.data()) == 1) {
    a.family = AF_INET6;
    return a;
  }
  return std::nullopt;
}

AddressRule parse_rule(const std::string& entry, const char* option) {
  const auto slash = entry.find('/');
  const std::string host = entry.substr(0, slash);
  const auto ip = parse_ip(host);
  if (!ip)
    throw std::invalid_argument(std::string("PlcServerOptions.") + option + ": '" + entry +
                                "' is not a numeric IPv4/IPv6 address or address/prefix");
  AddressRule rule{*ip, ip->family == AF_INET ? 32 : 128};
  if (slash != std::string::npos) {
    const std::string bits = entry.substr(slash + 1);
    int n = -1;
    const auto [end, ec] = std::from_chars(bits.data(), bits.data() + bits.size(), n);
    if (ec != std::errc() || end != bits.data() + bits.size() || n < 0 || n > rule.prefix_bits)
      throw std::invalid_argument(std::string("PlcServerOptions.") + option + ": '" + entry +
                                  "' has a prefix length outside 0.." +
                                  std::to_string(rule.prefix_bits));
    rule.prefix_bits = n;
  }
  return rule;
}

bool matches(const AddressRule& rule, const IpAddress& a) noexcept {
  if (rule.address.family != a.family) return false;
  int bits = rule.prefix_bits;
  for (std::size_t i = 0; bits > 0; ++i, bits -= 8) {
    const unsigned mask = bits >= 8 ? 0xFFu : (0xFFu << (8 - bits)) & 0xFFu;
    if (((rule.address.bytes[i] ^ a.bytes[i]) & mask) != 0) return false;
  }
  return true;
}

bool any_match(const std::vector<AddressRule>& rules, const IpAddress& a) noexcept {
  return std::any_of(rules.begin(), rules.end(),
                     [&](const AddressRule& r) { return matches(r, a); });
}

IpAddress peer_address(const sockaddr_storage& ss) noexcept {
  IpAddress a;
  if (ss.ss_family == AF_INET) {
    sockaddr_in sin{};
    std::memcpy(&sin, &ss, sizeof sin);
    a.family = AF_INET;
    std::memcpy(a.bytes.data(), &sin.sin_addr, 4);
  } else if (ss.ss_family == AF_INET6) {
    sockaddr_in6 sin6{};
    std::memcpy(&sin6, &ss, sizeof sin6);
    if (IN6_IS_ADDR_V4MAPPED(&sin6.sin6_addr)) {
      a.family = AF_INET;
      std::memcpy(a.bytes.data(), sin6.sin6_addr.s6_addr + 12, 4);
    } else {
      a.family = AF_INET6;
      std::memcpy(a.bytes.data(), sin6.sin6_addr.s6_addr, 16);
    }
  }
  return a;
}

void close_fd(int& fd) noexcept {
  if (fd >= 0) ::close(fd);
  fd = -1;
}

struct Connection {
  int fd = -1;
  bool writer = true;
  bool peer_closed = false;
  HostTimeNs last_receive_ns = 0;
  HostTimeNs partial_since_ns = 0;  // bytes of an unfinished frame waiting since (0: none)
  double tokens = 0.0;
  HostTimeNs tokens_ns = 0;
  MbapFramer framer;
  std::array<std::uint8_t, 4096> out{};
  std::size_t out_begin = 0;
  std::size_t out_end = 0;

  std::size_t pending() const noexcept { return out_end - out_begin; }
  std::size_t room() const noexcept { return out.size() - pending(); }
};

enum class CloseReason : std::uint8_t { peer, error, garbage, idle, frame_timeout, stopping };

}  // namespace

struct ModbusPlcServer::Impl {
  PlcServerOptions options;
  std::atomic<std::uint64_t> loop_turns{0};  // the poll loop's turns (watchdog)
  std::vector<AddressRule> allow;
  std::vector<AddressRule> writers;
  CommandHandler handler;

  std::thread thread;
  std::atomic<bool> running{false};
  std::atomic<std::uint16_t> port{0};
  int listen_fd = -1;
  int wake_fd = -1;

  mutable std::mutex state_mutex;
  PlcStateRegisters state{};
  mutable std::mutex command_mutex;
  PlcCommandRegisters command_mirror{};
  mutable std::mutex status_mutex;
  PlcServerStatus status;
  PlcServerCounters counters;
  std::atomic<std::uint64_t> publishes{0};

  // Server thread only.
  RegisterBank bank;
  std::uint16_t last_dispatched_request_id = 0;
  std::vector<std::unique_ptr<Connection>> connections;
  HostTimeNs accept_paused_until_ns = 0;

  bool open_listener() noexcept;
  void run() noexcept;
  void accept_all(HostTimeNs now) noexcept;
  bool receive(Connection& c, HostTimeNs now) noexcept;
  bool service(Connection& c) noexcept;
  bool handle_adu(Connection& c, std::span<const std::uint8_t> adu) noexcept;
  bool flush(Connection& c) noexcept;
  void mark_closed(Connection& c, CloseReason why) noexcept;
  int poll_timeout_ms(HostTimeNs now) const noexcept;
  void set_error(const std::string& message) noexcept {
    try {
      const std::lock_guard lock(status_mutex);
      status.last_error = message;
    } catch (...) {
    }
  }
};

ModbusPlcServer::ModbusPlcServer(PlcServerOptions options) : impl_(std::make_unique<Impl>()) {
  if (!parse_ip(options.bind_address))
    throw std::invalid_argument("PlcServerOptions.bind_address: '" + options.bind_address +
                                "' is not a numeric IPv4 or IPv6 address");
  if (options.max_connections < 1)
    throw std::invalid_argument("PlcServerOptions.max_connections: " +
                                std::to_string(options.max_connections) + ", expected >= 1");
  if (options.frame_timeout_ms < 0)
    throw std::invalid_argument("PlcServerOptions.frame_timeout_ms: " +
                                std::to_string(options.frame_timeout_ms) + ", expected >= 0");
  if (options.idle_timeout_ms < 0)
    throw std::invalid_argument("PlcServerOptions.idle_timeout_ms: " +
                                std::to_string(options.idle_timeout_ms) + ", expected >= 0");
  if (!(options.max_requests_per_second >= 0.0))
    throw std::invalid_argument("PlcServerOptions.max_requests_per_second: " +
                                std::to_string(options.max_requests_per_second) +
                                ", expected >= 0");
  if (options.listen_backlog < 1) options.listen_backlog = 1;
  for (const auto& e : options.allowlist) impl_->allow.push_back(parse_rule(e, "allowlist"));
  for (const auto& e : options.writers) impl_->writers.push_back(parse_rule(e, "writers"));
  impl_->options = std::move(options);
  impl_->connections.reserve(static_cast<std::size_t>(impl_->options.max_connections));
}

ModbusPlcServer::~ModbusPlcServer() { stop(); }

bool ModbusPlcServer::Impl::open_listener() noexcept {
  try {
    const auto ip = parse_ip(options.bind_address);
    const std::string where = options.bind_address + ":" + std::to_string(options.port);
    sockaddr_storage ss{};
    socklen_t len = 0;
    if (ip->family == AF_INET) {
      sockaddr_in sin{};
      sin.sin_family = AF_INET;
      sin.sin_port = htons(options.port);
      std::memcpy(&sin.sin_addr, ip->bytes.data(), 4);
      std::memcpy(&ss, &sin, sizeof sin);
      len = sizeof sin;
    } else {
      sockaddr_in6 sin6{};
      sin6.sin6_family = AF_INET6;
      sin6.sin6_port = htons(options.port);
      std::memcpy(&sin6.sin6_addr, ip->bytes.data(), 16);
      std::memcpy(&ss, &sin6, sizeof sin6);
      len = sizeof sin6;
    }
    listen_fd = ::socket(ip->family, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (listen_fd < 0) {
      set_error("socket for " + where + ": " + errno_text(errno));
      return false;
    }
    const int one = 1;
    const int zero = 0;
    setsockopt(listen_fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    // "::" serves IPv4 clients too.
    if (ip->family == AF_INET6) setsockopt(listen_fd, IPPROTO_IPV6, IPV6_V6ONLY, &zero, sizeof zero);
    if (::bind(listen_fd, reinterpret_cast<const sockaddr*>(&ss), len) != 0 ||  // NOLINT
        ::listen(listen_fd, options.listen_backlog) != 0) {
      set_error("bind/listen " + where + ": " + errno_text(errno));
      close_fd(listen_fd);
      return false;
    }
    sockaddr_storage bound{};
    socklen_t bound_len = sizeof bound;
    if (getsockname(listen_fd, reinterpret_cast<sockaddr*>(&bound), &bound_len) == 0) {  // NOLINT
      sockaddr_in sin{};
      std::memcpy(&sin, &bound, sizeof sin);  // sin_port sits at the same offset in sockaddr_in6
      port.store(ntohs(sin.sin_port));
    }
    wake_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    if (wake_fd < 0) {
      set_error("eventfd: " + errno_text(errno));
      close_fd(listen_fd);
      return false;
    }
    return true;
  } catch (...) {
    set_error("out of memory opening the listener");
    close_fd(listen_fd);
    return false;
  }
}

bool ModbusPlcServer::start(CommandHandler on_command) noexcept {
  Impl& m = *impl_;
  if (m.thread.joinable()) {
    m.set_error("start: already started");
    return false;
  }
  if (!m.open_listener()) return false;
  try {
    m.handler = std::move(on_command);
    m.running.store(true);
    m.thread = std::thread([&m] { m.run(); });
    const std::lock_guard lock(m.status_mutex);
    m.status.state = LinkState::up;
    m.status.description = "modbus tcp " + m.options.bind_address + ":" +
                           std::to_string(m.port.load()) + " unit " +
                           std::to_string(m.options.unit_id);
    m.status.last_error.clear();
  } catch (...) {
    m.running.store(false);
    if (m.thread.joinable()) m.thread.join();
    close_fd(m.listen_fd);
    close_fd(m.wake_fd);
    m.set_error("start: could not start the server thread");
    return false;
  }
  return true;
}

void ModbusPlcServer::stop() noexcept {
  Impl& m = *impl_;
  if (!m.thread.joinable()) return;
  m.running.store(false);
  const std::uint64_t one = 1;
  [[maybe_unused]] const auto n = ::write(m.wake_fd, &one, sizeof one);
  m.thread.join();
  close_fd(m.listen_fd);
  close_fd(m.wake_fd);
  m.port.store(0);
  const std::lock_guard lock(m.status_mutex);
  m.status.state = LinkState::closed;
  m.status.clients = 0;
}

void ModbusPlcServer::publish(const PlcStateRegisters& state) noexcept {
  {
    const std::lock_guard lock(impl_->state_mutex);
    impl_->state = state;
  }
  impl_->publishes.fetch_add(1, std::memory_order_relaxed);
}

PlcStateRegisters ModbusPlcServer::published() const noexcept {
  const std::lock_guard lock(impl_->state_mutex);
  return impl_->state;
}

PlcCommandRegisters ModbusPlcServer::command_registers() const noexcept {
  const std::lock_guard lock(impl_->command_mutex);
  return impl_->command_mirror;
}

PlcServerStatus ModbusPlcServer::status() const noexcept {
  try {
    const std::lock_guard lock(impl_->status_mutex);
    PlcServerStatus s = impl_->status;
    s.loop_turns = impl_->loop_turns.load(std::memory_order_relaxed);
    return s;
  } catch (...) {
    return PlcServerStatus{};  // copying the strings ran out of memory
  }
}

PlcServerCounters ModbusPlcServer::counters() const noexcept {
  PlcServerCounters c;
  {
    const std::lock_guard lock(impl_->status_mutex);
    c = impl_->counters;
  }
  c.publishes = impl_->publishes.load(std::memory_order_relaxed);
  return c;
}

std::uint16_t ModbusPlcServer::bound_port() const noexcept { return impl_->port.load(); }

// ---- server thread

int ModbusPlcServer::Impl::poll_timeout_ms(HostTimeNs now) const noexcept {
  HostTimeNs wait = 1'000'000'000;  // wake at least once a second anyway
  if (options.idle_timeout_ms > 0) {
    const HostTimeNs idle = static_cast<HostTimeNs>(options.idle_timeout_ms) * 1'000'000;
    for (const auto& c : connections) wait = std::min(wait, c->last_receive_ns + idle - now);
  }
  if (options.frame_timeout_ms > 0) {
    const HostTimeNs limit = static_cast<HostTimeNs>(options.frame_timeout_ms) * 1'000'000;
    for (const auto& c : connections)
      if (c->partial_since_ns != 0) wait = std::min(wait, c->partial_since_ns + limit - now);
  }
  if (accept_paused_until_ns > now) wait = std::min(wait, accept_paused_until_ns - now);
  if (wait <= 0) return 0;
  return static_cast<int>(wait / 1'000'000 + 1);
}

void ModbusPlcServer::Impl::run() noexcept {
  std::vector<pollfd> fds;
  try {
    fds.reserve(connections.capacity() + 2);
  } catch (...) {
    set_error("server thread: out of memory");
  }
  while (running.load()) {
    HostTimeNs now = now_ns();
    const bool accepting = accept_paused_until_ns <= now;
    fds.clear();
    fds.push_back(pollfd{accepting ? listen_fd : -1, POLLIN, 0});
    fds.push_back(pollfd{wake_fd, POLLIN, 0});
    for (const auto& c : connections) {
      short events = 0;
      // A client that does not read its answers is not read from either (bounded buffers).
      if (!c->peer_closed && c->room() >= kMaxAduSize) events |= POLLIN;
      if (c->pending() > 0) events |= POLLOUT;
      fds.push_back(pollfd{c->fd, events, 0});
    }
    const int ready = ::poll(fds.data(), fds.size(), poll_timeout_ms(now));
    loop_turns.fetch_add(1, std::memory_order_relaxed);
    if (ready < 0 && errno != EINTR) {
      set_error("poll: " + errno_text(errno));
      ::usleep(10'000);  // do not spin on a persistent poll error
      continue;
    }
    now = now_ns();
    if (fds[1].revents != 0) {
      std::uint64_t drained = 0;
      [[maybe_unused]] const auto n = ::read(wake_fd, &drained, sizeof drained);
    }
    for (std::size_t i = 0; i < connections.size(); ++i) {
      Connection& c = *connections[i];
      const short rev = fds[i + 2].revents;
      bool ok = (rev & POLLNVAL) == 0;
      if (ok && (rev & (POLLIN | POLLHUP | POLLERR)) != 0) ok = receive(c, now);
      if (ok && rev != 0) ok = service(c);
      if (!ok)
        mark_closed(c, c.framer.garbage() ? CloseReason::garbage : CloseReason::error);
      else if (c.peer_closed && c.pending() == 0 && !c.framer.has_frame())
        mark_closed(c, CloseReason::peer);
      else if (options.idle_timeout_ms > 0 &&
               now - c.last_receive_ns >=
                   static_cast<HostTimeNs>(options.idle_timeout_ms) * 1'000'000)
        mark_closed(c, CloseReason::idle);
      else if (options.frame_timeout_ms > 0 && c.partial_since_ns != 0 &&
               now - c.partial_since_ns >=
                   static_cast<HostTimeNs>(options.frame_timeout_ms) * 1'000'000)
        mark_closed(c, CloseReason::frame_timeout);
    }
    // Erased after the pass: fds[i + 2] belongs to connections[i] only until then.
    std::erase_if(connections, [](const std::unique_ptr<Connection>& c) { return c->fd < 0; });
    {
      const std::lock_guard lock(status_mutex);
      status.clients = static_cast<int>(connections.size());
    }
    // fds for connections are stale after a close; they are rebuilt next pass.
    if (accepting && (fds[0].revents & POLLIN) != 0) accept_all(now);
  }
  for (auto& c : connections) mark_closed(*c, CloseReason::stopping);
  connections.clear();
}

// Counted before the close, so a client that sees the close also sees the count.
void ModbusPlcServer::Impl::mark_closed(Connection& c, CloseReason why) noexcept {
  {
    const std::lock_guard lock(status_mutex);
    if (why == CloseReason::idle) ++status.idle_closed;
    if (why == CloseReason::garbage) ++counters.garbage_closed;
    if (why == CloseReason::frame_timeout) ++counters.frame_timeouts;
  }
  close_fd(c.fd);
}

void ModbusPlcServer::Impl::accept_all(HostTimeNs now) noexcept {
  for (;;) {
    sockaddr_storage ss{};
    socklen_t len = sizeof ss;
    int fd = ::accept4(listen_fd, reinterpret_cast<sockaddr*>(&ss), &len,  // NOLINT
                       SOCK_NONBLOCK | SOCK_CLOEXEC);
    if (fd < 0) {
      if (errno == EINTR || errno == ECONNABORTED) continue;
      if (errno == EMFILE || errno == ENFILE || errno == ENOBUFS || errno == ENOMEM) {
        // The pending connection stays readable; pause accepting rather than spin.
        set_error("accept: " + errno_text(errno));
        accept_paused_until_ns = now + 100'000'000;
      }
      return;
    }
    const IpAddress peer = peer_address(ss);
    const bool allowed = allow.empty() || any_match(allow, peer);
    if (!allowed || connections.size() >= static_cast<std::size_t>(options.max_connections)) {
      {
        const std::lock_guard lock(status_mutex);
        ++status.refused_connections;
      }
      close_fd(fd);
      continue;
    }
    const int one = 1;
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);  // answers go out at once
    try {
      auto c = std::make_unique<Connection>();
      c->fd = fd;
      c->writer = writers.empty() || any_match(writers, peer);
      c->last_receive_ns = now;
      c->tokens = std::max(1.0, options.max_requests_per_second);
      c->tokens_ns = now;
      connections.push_back(std::move(c));
    } catch (...) {
      close_fd(fd);
      set_error("accept: out of memory");
      continue;
    }
    const std::lock_guard lock(status_mutex);
    status.clients = static_cast<int>(connections.size());
    ++counters.accepted_connections;
  }
}

bool ModbusPlcServer::Impl::receive(Connection& c, HostTimeNs now) noexcept {
  if (c.peer_closed) return true;
  const auto space = c.framer.free_space();
  if (space.empty()) return true;
  const ssize_t n = ::recv(c.fd, space.data(), space.size(), MSG_DONTWAIT);
  if (n > 0) {
    c.framer.commit(static_cast<std::size_t>(n));
    c.last_receive_ns = now;
    if (c.partial_since_ns == 0) c.partial_since_ns = now;  // cleared when a frame completes
    return true;
  }
  if (n == 0) {
    c.peer_closed = true;  // answer what already came, then close
    return true;
  }
  return errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR;
}

bool ModbusPlcServer::Impl::service(Connection& c) noexcept {
  for (int round = 0; round < 64; ++round) {
    while (c.room() >= kMaxAduSize) {
      std::span<const std::uint8_t> adu;
      const auto s = c.framer.next(adu);
      if (s == MbapFramer::Status::garbage) return false;
      if (s == MbapFramer::Status::incomplete) break;
      // The frame clock restarts with each completed frame; the rest waits from now.
      c.partial_since_ns = 0;
      if (!handle_adu(c, adu)) return false;
    }
    if (!flush(c)) return false;
    if (c.pending() > 0 || !c.framer.has_frame()) break;
  }
  if (c.framer.buffered() > 0 && c.partial_since_ns == 0) c.partial_since_ns = now_ns();
  if (c.framer.buffered() == 0) c.partial_since_ns = 0;
  return true;
}

bool ModbusPlcServer::Impl::handle_adu(Connection& c, std::span<const std::uint8_t> adu) noexcept {
  const HostTimeNs now = now_ns();
  bool limited = false;
  if (options.max_requests_per_second > 0.0) {
    // Token bucket: refills at the cap, holds up to one second's worth.
    const double capacity = std::max(1.0, options.max_requests_per_second);
    c.tokens = std::min(capacity, c.tokens + static_cast<double>(now - c.tokens_ns) * 1e-9 *
                                                 options.max_requests_per_second);
    c.tokens_ns = now;
    if (c.tokens >= 1.0)
      c.tokens -= 1.0;
    else
      limited = true;
  }
  {
    const std::lock_guard lock(state_mutex);  // one snapshot per request
    bank.state = state;
  }
  const PlcCommandRegisters before = bank.command;

  if (c.out_begin > 0 && c.out.size() - c.out_end < kMaxAduSize) {
    std::memmove(c.out.data(), c.out.data() + c.out_begin, c.pending());
    c.out_end -= c.out_begin;
    c.out_begin = 0;
  }
  const AduContext context{PduContext{options.base_address, c.writer}, options.unit_id,
                           options.also_accept_unit_0_and_255, options.other_unit_policy,
                           limited};
  const AduResult r = handle_modbus_request(
      adu, bank, context, std::span<std::uint8_t>(c.out).subspan(c.out_end, kMaxAduSize));
  if (!r.well_formed) return false;
  c.out_end += r.response_size;

  const std::uint8_t fc = adu[kMbapHeaderSize];
  const bool write_fc = fc == 0x06 || fc == 0x10 || fc == 0x17;
  {
    const std::lock_guard lock(status_mutex);
    ++status.requests;
    if (r.pdu.exception != ModbusException::none) ++status.exceptions;
    if (!r.unit_accepted) ++counters.other_unit;
    if (limited && r.unit_accepted) ++counters.rate_limited;
    if (write_fc && !c.writer && r.pdu.exception == ModbusException::illegal_function)
      ++counters.writes_refused;
    if (r.pdu.written_mask != 0 && bank.command[plc::command_reg::kPlcHeartbeat] != before[plc::command_reg::kPlcHeartbeat])
      status.last_heartbeat_change_ns = now;
  }
  if (r.pdu.written_mask == 0) return true;
  {
    const std::lock_guard lock(command_mutex);
    command_mirror = bank.command;
  }
  const std::uint16_t request_id = bank.command[plc::command_reg::kRequestId];
  if ((r.pdu.written_mask & (1u << plc::command_reg::kRequestId)) != 0 && request_id != 0 &&
      request_id != last_dispatched_request_id) {
    last_dispatched_request_id = request_id;
    {
      const std::lock_guard lock(status_mutex);
      ++counters.commands;
    }
    if (handler) {
      using namespace plc::command_reg;
      const PlcCommand command{bank.command[kCommand], bank.command[kRequestId], bank.command[kPointNumber],
                               bank.command[kJobNumber], bank.command[kPlcHeartbeat], now};
      try {
        handler(command);
      } catch (...) {
        set_error("command handler threw (request_id " + std::to_string(request_id) + ")");
      }
    }
  }
  return true;
}

bool ModbusPlcServer::Impl::flush(Connection& c) noexcept {
  while (c.pending() > 0) {
    const ssize_t n = ::send(c.fd, c.out.data() + c.out_begin, c.pending(),
                             MSG_NOSIGNAL | MSG_DONTWAIT);
    if (n > 0) {
      c.out_begin += static_cast<std::size_t>(n);
      continue;
    }
    if (n < 0 && errno == EINTR) continue;
    if (n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) return true;
    return false;
  }
  c.out_begin = 0;
  c.out_end = 0;
  return true;
}

}  // namespace cellalign::plc_modbus
