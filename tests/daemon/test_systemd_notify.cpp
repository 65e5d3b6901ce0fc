// The sd_notify protocol of cellalignd, seen from a NOTIFY_SOCKET this test owns (what systemd
// sees with Type=notify, NotifyAccess=main, WatchdogSec): READY=1 once the links are open,
// STATUS= lines, WATCHDOG=1 at a third of WATCHDOG_USEC while it runs, STOPPING=1 and exit 0 on
// SIGTERM, exit 78 without READY=1 on an invalid config, RELOADING=1 then READY=1 on SIGHUP, and
// a garbage config on SIGHUP keeps the old one running.
//
// The daemon runs on the replay camera (one small PNG) and the replay pose source (a tiny pose
// log, realtime mode), so the only socket it opens is its PLC server on 127.0.0.1 at a free port.
// Every wait is bounded; the daemon is SIGKILLed if a test ends while it still runs.
#include <arpa/inet.h>
#include <fcntl.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "service_sandbox.hpp"

#ifndef CELLALIGND
#error "CELLALIGND (path of the cellalignd executable) must be defined"
#endif
#ifndef CELLALIGN_TEST_DATA
#error "CELLALIGN_TEST_DATA must be defined"
#endif

namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;
using nlohmann::json;

constexpr int kExitConfig = 78;

// ---- the notify socket ------------------------------------------------------------------

struct Message {
  std::string text;      // one datagram: newline-separated VAR=value lines
  pid_t sender = -1;     // from SCM_CREDENTIALS (SO_PASSCRED)
  Clock::time_point at;
};

// An AF_UNIX datagram socket, like systemd's notify socket, read by its own thread.
class NotifySocket {
 public:
  explicit NotifySocket(const fs::path& path) : path_(path) {
    fd_ = ::socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (fd_ < 0) throw std::runtime_error("socket(AF_UNIX) failed");
    sockaddr_un a{};
    a.sun_family = AF_UNIX;
    if (path.string().size() >= sizeof a.sun_path) throw std::runtime_error("socket path too long: " + path.string());
    std::strncpy(a.sun_path, path.c_str(), sizeof a.sun_path - 1);
    ::unlink(path.c_str());
    if (::bind(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0)
      throw std::runtime_error("bind " + path.string() + ": " + std::strerror(errno));
    // Writable by the service user, as systemd's own notify socket is (srwxrwxrwx).
    ::chmod(path.c_str(), 0777);
    const int one = 1;
    ::setsockopt(fd_, SOL_SOCKET, SO_PASSCRED, &one, sizeof one);
    reader_ = std::thread([this] { read_loop(); });
  }
  ~NotifySocket() {
    stop_.store(true);
    reader_.join();
    ::close(fd_);
    ::unlink(path_.c_str());
  }
  NotifySocket(const NotifySocket&) = delete;
  NotifySocket& operator=(const NotifySocket&) = delete;

  std::vector<Message> messages() const {
    std::lock_guard lock(mutex_);
    return messages_;
  }
  std::size_t size() const {
    std::lock_guard lock(mutex_);
    return messages_.size();
  }

  // Index of the first message at or after `from` holding the line `line` exactly (or, when
  // prefix, a line starting with it). Waits up to timeout.
  std::optional<std::size_t> wait_for_line(const std::string& line, std::size_t from, std::chrono::milliseconds timeout,
                                           bool prefix = false) const {
    const auto deadline = Clock::now() + timeout;
    for (;;) {
      {
        std::lock_guard lock(mutex_);
        for (std::size_t i = from; i < messages_.size(); ++i)
          if (has_line(messages_[i].text, line, prefix)) return i;
      }
      if (Clock::now() > deadline) return std::nullopt;
      std::this_thread::sleep_for(5ms);
    }
  }

  // Messages at index >= from holding the line.
  std::size_t count_line(const std::string& line, std::size_t from = 0) const {
    std::lock_guard lock(mutex_);
    std::size_t n = 0;
    for (std::size_t i = from; i < messages_.size(); ++i) n += has_line(messages_[i].text, line, false) ? 1 : 0;
    return n;
  }

  static bool has_line(const std::string& text, const std::string& line, bool prefix) {
    std::size_t start = 0;
    while (start <= text.size()) {
      std::size_t end = text.find('\n', start);
      if (end == std::string::npos) end = text.size();
      const std::string l = text.substr(start, end - start);
      if (prefix ? l.rfind(line, 0) == 0 : l == line) return true;
      start = end + 1;
    }
    return false;
  }

 private:
  void read_loop() {
    while (!stop_.load()) {
      pollfd p{fd_, POLLIN, 0};
      if (::poll(&p, 1, 20) <= 0) continue;
      char buffer[4096];
      alignas(cmsghdr) char control[CMSG_SPACE(sizeof(ucred))];
      iovec iov{buffer, sizeof buffer};
      msghdr m{};
      m.msg_iov = &iov;
      m.msg_iovlen = 1;
      m.msg_control = control;
      m.msg_controllen = sizeof control;
      const ssize_t n = ::recvmsg(fd_, &m, MSG_DONTWAIT);
      if (n < 0) continue;
      Message msg;
      msg.text.assign(buffer, static_cast<std::size_t>(n));
      msg.at = Clock::now();
      for (cmsghdr* c = CMSG_FIRSTHDR(&m); c != nullptr; c = CMSG_NXTHDR(&m, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_CREDENTIALS) {
          ucred cred{};
          std::memcpy(&cred, CMSG_DATA(c), sizeof cred);
          msg.sender = cred.pid;
        }
      }
      std::lock_guard lock(mutex_);
      messages_.push_back(std::move(msg));
    }
  }

  fs::path path_;
  int fd_ = -1;
  std::atomic<bool> stop_{false};
  std::thread reader_;
  mutable std::mutex mutex_;
  std::vector<Message> messages_;
};

// ---- the daemon process -----------------------------------------------------------------

enum class WatchdogPid { child, unset, other };

class Daemon {
 public:
  Daemon() = default;
  ~Daemon() {
    if (pid_ > 0) {
      ::kill(pid_, SIGKILL);
      int status = 0;
      ::waitpid(pid_, &status, 0);
    }
  }
  Daemon(const Daemon&) = delete;
  Daemon& operator=(const Daemon&) = delete;

  // Starts `cellalignd --config file` with the notify environment, as the unit runs it
  // (service_sandbox.hpp: its user, capabilities, address families); output into log.
  // `extra_env`: more VAR=value entries (the fault hook).
  void start(const fs::path& config, const fs::path& notify_socket, const fs::path& log, WatchdogPid watchdog_pid,
             std::uint64_t watchdog_usec = 1'000'000, const std::vector<std::string>& extra_env = {}) {
    // Everything the child needs is built before fork(): after it only async-signal-safe calls.
    std::vector<std::string> env_strings;
    for (char** e = environ; *e != nullptr; ++e) {
      const std::string v = *e;
      if (v.rfind("NOTIFY_SOCKET=", 0) == 0 || v.rfind("WATCHDOG_", 0) == 0 || v.rfind("JOURNAL_STREAM=", 0) == 0)
        continue;
      env_strings.push_back(v);
    }
    env_strings.push_back("NOTIFY_SOCKET=" + notify_socket.string());
    env_strings.push_back("WATCHDOG_USEC=" + std::to_string(watchdog_usec));
    for (const std::string& e : extra_env) env_strings.push_back(e);
    // sd_watchdog_enabled(): WATCHDOG_PID unset means "any process"; set, it must be getpid().
    constexpr std::size_t kNoSlot = static_cast<std::size_t>(-1);
    std::size_t pid_slot = kNoSlot;  // the entry the child fills with its own pid
    if (watchdog_pid == WatchdogPid::child) {
      pid_slot = env_strings.size();
      env_strings.push_back("WATCHDOG_PID=" + std::string(20, '\0'));
    } else if (watchdog_pid == WatchdogPid::other) {
      env_strings.push_back("WATCHDOG_PID=" + std::to_string(::getpid()));  // this test, not the daemon
    }
    std::vector<char*> envp;
    for (std::string& s : env_strings) envp.push_back(s.data());
    envp.push_back(nullptr);
    std::string exe = CELLALIGND, flag = "--config", file = config.string();
    char* argv[] = {exe.data(), flag.data(), file.data(), nullptr};
    const int out = ::open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (out < 0) throw std::runtime_error("cannot open " + log.string());
    static const cellalign::cli::ServiceSandbox sandbox = cellalign::cli::shipped_unit_sandbox();
    cellalign::cli::give_to_service_user((config.parent_path() / "state").string(), sandbox);
    const cellalign::cli::SandboxProgram unit(sandbox);

    const pid_t pid = ::fork();
    if (pid < 0) throw std::runtime_error("fork failed");
    if (pid == 0) {
      if (pid_slot != kNoSlot) {
        // WATCHDOG_PID=<own pid>, formatted without allocating.
        char* p = envp[pid_slot] + std::strlen("WATCHDOG_PID=");
        char digits[20];
        int n = 0;
        for (long v = static_cast<long>(::getpid()); v > 0 && n < 20; v /= 10) digits[n++] = static_cast<char>('0' + v % 10);
        while (n > 0) *p++ = digits[--n];
        *p = '\0';
      }
      ::dup2(out, STDOUT_FILENO);
      ::dup2(out, STDERR_FILENO);
      const int null_in = ::open("/dev/null", O_RDONLY);
      if (null_in >= 0) ::dup2(null_in, STDIN_FILENO);
      sigset_t none;
      sigemptyset(&none);
      ::sigprocmask(SIG_SETMASK, &none, nullptr);
      unit.apply_in_child();
      ::execve(argv[0], argv, envp.data());
      ::_exit(127);
    }
    ::close(out);
    pid_ = pid;
  }

  pid_t pid() const { return pid_; }

  // Exit status (or 128 + signal) if the process ended within timeout, nullopt otherwise.
  std::optional<int> wait_exit(std::chrono::milliseconds timeout) {
    const auto deadline = Clock::now() + timeout;
    for (;;) {
      int status = 0;
      const pid_t r = ::waitpid(pid_, &status, WNOHANG);
      if (r == pid_) {
        pid_ = -1;
        if (WIFEXITED(status)) return WEXITSTATUS(status);
        if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
        return -1;
      }
      if (Clock::now() > deadline) return std::nullopt;
      std::this_thread::sleep_for(5ms);
    }
  }

  bool running() {
    if (pid_ <= 0) return false;
    int status = 0;
    return ::waitpid(pid_, &status, WNOHANG) == 0;
  }

  void signal(int sig) const { ::kill(pid_, sig); }

 private:
  pid_t pid_ = -1;
};

// ---- the PLC port -----------------------------------------------------------------------

int free_tcp_port() {
  const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t n = sizeof a;
  int port = 0;
  if (fd >= 0 && ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0 &&
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &n) == 0)
    port = ntohs(a.sin_port);
  if (fd >= 0) ::close(fd);
  return port;
}

// One Modbus TCP request to the daemon on loopback; the reply's first `expected` bytes, or
// nullopt when the server does not answer them within 1 s.
std::optional<std::vector<std::uint8_t>> modbus_exchange(int port, const std::vector<std::uint8_t>& request, std::size_t expected) {
  const int fd = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC | SOCK_NONBLOCK, 0);
  if (fd < 0) return std::nullopt;
  struct Closer {
    int fd;
    ~Closer() { ::close(fd); }
  } closer{fd};
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  a.sin_port = htons(static_cast<std::uint16_t>(port));
  if (::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) != 0 && errno != EINPROGRESS) return std::nullopt;
  pollfd p{fd, POLLOUT, 0};
  if (::poll(&p, 1, 1000) != 1) return std::nullopt;
  int err = 0;
  socklen_t len = sizeof err;
  ::getsockopt(fd, SOL_SOCKET, SO_ERROR, &err, &len);
  if (err != 0) return std::nullopt;
  if (::send(fd, request.data(), request.size(), MSG_NOSIGNAL) != static_cast<ssize_t>(request.size())) return std::nullopt;
  std::vector<std::uint8_t> reply(256);
  std::size_t got = 0;
  const auto deadline = Clock::now() + 1s;
  while (got < expected) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now()).count();
    if (left <= 0) return std::nullopt;
    pollfd q{fd, POLLIN, 0};
    if (::poll(&q, 1, static_cast<int>(left)) != 1) return std::nullopt;
    const ssize_t n = ::recv(fd, reply.data() + got, reply.size() - got, 0);
    if (n <= 0) return std::nullopt;
    got += static_cast<std::size_t>(n);
  }
  reply.resize(got);
  return reply;
}

// Reads input registers 0..3 of the state block (function 04); returns the heartbeat
// (register 3), or nullopt when the server does not answer within 1 s.
std::optional<std::uint16_t> read_heartbeat(int port) {
  // MBAP: transaction 0x0107, protocol 0, length 6, unit 1; PDU: 04, address 0, quantity 4.
  const auto reply = modbus_exchange(port, {0x01, 0x07, 0x00, 0x00, 0x00, 0x06, 0x01, 0x04, 0x00, 0x00, 0x00, 0x04}, 7 + 2 + 8);
  if (!reply) return std::nullopt;
  const std::vector<std::uint8_t>& r = *reply;
  if (r[0] != 0x01 || r[1] != 0x07 || r[7] != 0x04 || r[8] != 8) return std::nullopt;
  return static_cast<std::uint16_t>((r[9 + 6] << 8) | r[9 + 7]);
}

// Writes the command block (holding 0..3: command, request_id, point, job) in one request
// (function 16), as a cyclic PLC does; true when the server acknowledged the write.
bool send_command(int port, std::uint16_t command, std::uint16_t request_id, std::uint16_t point, std::uint16_t job) {
  std::vector<std::uint8_t> q{0x02, 0x01, 0x00, 0x00, 0x00, 0x0f, 0x01, 0x10, 0x00, 0x00, 0x00, 0x04, 0x08};
  for (const std::uint16_t v : {command, request_id, point, job}) {
    q.push_back(static_cast<std::uint8_t>(v >> 8));
    q.push_back(static_cast<std::uint8_t>(v & 0xff));
  }
  const auto reply = modbus_exchange(port, q, 12);
  return reply && (*reply)[7] == 0x10;
}

// ---- the fixture: a replay cell in a temporary directory --------------------------------

class NotifyTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/cellalign-notify-XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    dir_ = tmpl;
    ::chmod(tmpl, 0755);  // the daemon runs as the service user
    fs::create_directories(dir_ / "frames");
    // One small frame: the daemon only needs it to open the replay camera (no capture here).
    cv::Mat frame(48, 64, CV_8UC1, cv::Scalar(128));
    ASSERT_TRUE(cv::imwrite((dir_ / "frames" / "frame_000.png").string(), frame));
    // A tiny pose log: 50 still samples at 4 ms (docs/pose-log.md), played in real time.
    std::ofstream log(dir_ / "poses.jsonl");
    for (int i = 0; i < 50; ++i)
      log << "{\"t_ns\":" << (1'000'000'000LL + 4'000'000LL * i) << ",\"seq\":" << i
          << ",\"x\":1500.5,\"y\":-212.25,\"z\":812.5,\"a\":10,\"b\":80,\"c\":-170}\n";
    log.close();
    // The cell: the paper's session without observations.
    std::ifstream in(fs::path(CELLALIGN_TEST_DATA) / "paper_session.json");
    ASSERT_TRUE(in.good());
    json cell = json::parse(in);
    cell["observations"] = json::array();
    std::ofstream(dir_ / "cell.json") << cell.dump(2) << "\n";
    port_ = free_tcp_port();
    ASSERT_GT(port_, 0);
    write_config(dir_ / "config.json", "info");
    socket_ = std::make_unique<NotifySocket>(dir_ / "notify.sock");
  }

  void TearDown() override {
    daemon_.reset();
    socket_.reset();
    if (::testing::Test::HasFailure()) {
      std::ifstream log(dir_ / "cellalignd.log");
      std::fprintf(stderr, "---- cellalignd output (%s) ----\n%s\n", (dir_ / "cellalignd.log").c_str(),
                   std::string(std::istreambuf_iterator<char>(log), {}).c_str());
    } else {
      std::error_code ec;
      fs::remove_all(dir_, ec);
    }
  }

  void write_config(const fs::path& file, const std::string& level, const json& patch = json::object()) const {
    json config = {
        {"format", "cellalign.config/1"},
        {"cell_file", "cell.json"},
        {"camera_link", {{"driver", "replay"}, {"replay", {{"directory", "frames"}}}}},
        {"robot_link", {{"driver", "replay"}, {"replay", {{"pose_log", "poses.jsonl"}}}}},
        {"plc", {{"bind_address", "127.0.0.1"}, {"port", port_}}},
        {"storage", {{"state_directory", (dir_ / "state").string()}, {"keep_jobs", 3}}},
        {"log", {{"level", level}}}};
    config.merge_patch(patch);
    // Atomic replacement, as an editor or config management would do it.
    const fs::path tmp = file.string() + ".tmp";
    std::ofstream(tmp) << config.dump(2) << "\n";
    fs::rename(tmp, file);
  }

  void start(WatchdogPid watchdog_pid = WatchdogPid::child, const std::vector<std::string>& extra_env = {}) {
    daemon_ = std::make_unique<Daemon>();
    daemon_->start(dir_ / "config.json", dir_ / "notify.sock", dir_ / "cellalignd.log", watchdog_pid, 1'000'000, extra_env);
  }

  // Waits for READY=1 (from message index `from`); returns its index.
  std::size_t expect_ready(std::size_t from = 0, std::chrono::milliseconds timeout = 10s) {
    const auto i = socket_->wait_for_line("READY=1", from, timeout);
    EXPECT_TRUE(i.has_value()) << "no READY=1 within " << timeout.count() << " ms";
    return i.value_or(socket_->size());
  }

  // WATCHDOG=1 messages in the next `window`.
  std::size_t watchdogs_during(std::chrono::milliseconds window) {
    const std::size_t from = socket_->size();
    std::this_thread::sleep_for(window);
    return socket_->count_line("WATCHDOG=1", from);
  }

  // The PLC server answers and the heartbeat moves (the daemon's main loop turns).
  void expect_plc_alive() {
    const auto h1 = read_heartbeat(port_);
    ASSERT_TRUE(h1.has_value()) << "PLC port " << port_ << " does not answer";
    std::this_thread::sleep_for(350ms);
    const auto h2 = read_heartbeat(port_);
    ASSERT_TRUE(h2.has_value()) << "PLC port " << port_ << " does not answer";
    EXPECT_NE(*h1, *h2) << "heartbeat register does not count";
  }

  fs::path dir_;
  int port_ = 0;
  std::unique_ptr<NotifySocket> socket_;
  std::unique_ptr<Daemon> daemon_;
};

TEST_F(NotifyTest, ReadyStatusWatchdogThenCleanStopOnSigterm) {
  start();
  const std::size_t ready = expect_ready();
  ASSERT_FALSE(HasFailure());
  // STATUS= comes with READY=1 or on its own.
  EXPECT_TRUE(socket_->wait_for_line("STATUS=", 0, 1s, true).has_value());
  // The PLC server is up when READY=1 is sent.
  expect_plc_alive();
  // WATCHDOG_USEC = 1 s: a ping every third of it, so >= 3 in 2 s (6 expected).
  EXPECT_GE(watchdogs_during(2s), 3u);
  // NotifyAccess=main: every message comes from the main process.
  for (const Message& m : socket_->messages()) EXPECT_EQ(m.sender, daemon_->pid()) << m.text;

  const std::size_t before_stop = socket_->size();
  const auto t0 = Clock::now();
  daemon_->signal(SIGTERM);
  const auto code = daemon_->wait_exit(2s);
  ASSERT_TRUE(code.has_value()) << "still running 2 s after SIGTERM";
  EXPECT_EQ(*code, 0);
  EXPECT_LT(Clock::now() - t0, 2s);
  EXPECT_TRUE(socket_->wait_for_line("STOPPING=1", before_stop, 200ms).has_value());
  // Nothing claims readiness again on the way out.
  EXPECT_EQ(socket_->count_line("READY=1", ready + 1), 0u);
}

TEST_F(NotifyTest, InvalidConfigExits78WithoutReady) {
  std::ofstream(dir_ / "config.json") << "{\"format\": \"cellalign.config/1\", \"cell_file\": \"missing.json\"}\n";
  start();
  const auto code = daemon_->wait_exit(5s);
  ASSERT_TRUE(code.has_value()) << "an invalid config did not end the daemon within 5 s";
  EXPECT_EQ(*code, kExitConfig);
  std::this_thread::sleep_for(50ms);  // the reader thread drains what was sent before the exit
  EXPECT_EQ(socket_->count_line("READY=1"), 0u);
  EXPECT_EQ(socket_->count_line("WATCHDOG=1"), 0u);
}

TEST_F(NotifyTest, NotJsonConfigExits78WithoutReady) {
  std::ofstream(dir_ / "config.json") << "\x01\x02 this is not JSON {{{";
  start();
  const auto code = daemon_->wait_exit(5s);
  ASSERT_TRUE(code.has_value());
  EXPECT_EQ(*code, kExitConfig);
  std::this_thread::sleep_for(50ms);
  EXPECT_EQ(socket_->count_line("READY=1"), 0u);
}

TEST_F(NotifyTest, SighupWithValidConfigReloadsAndIsReadyAgain) {
  start();
  const std::size_t ready = expect_ready();
  ASSERT_FALSE(HasFailure());
  write_config(dir_ / "config.json", "debug");  // a changed, valid config
  const std::size_t from = socket_->size();
  daemon_->signal(SIGHUP);
  const auto reloading = socket_->wait_for_line("RELOADING=1", from, 5s);
  ASSERT_TRUE(reloading.has_value()) << "no RELOADING=1 after SIGHUP";
  const auto ready_again = socket_->wait_for_line("READY=1", *reloading, 5s);
  ASSERT_TRUE(ready_again.has_value()) << "no READY=1 after RELOADING=1";
  EXPECT_GT(*ready_again, ready);
  EXPECT_TRUE(daemon_->running());
  expect_plc_alive();  // the new PLC server took the same port
  EXPECT_GE(watchdogs_during(2s), 3u);
  const auto t0 = Clock::now();
  daemon_->signal(SIGTERM);
  const auto code = daemon_->wait_exit(2s);
  ASSERT_TRUE(code.has_value());
  EXPECT_EQ(*code, 0);
  EXPECT_LT(Clock::now() - t0, 2s);
}

TEST_F(NotifyTest, SighupWithGarbageConfigKeepsTheOldOneRunning) {
  start();
  const std::size_t ready = expect_ready();
  ASSERT_FALSE(HasFailure());
  {
    const fs::path tmp = dir_ / "config.json.tmp";
    std::ofstream(tmp) << "garbage \xff\xfe{\"format\":";
    fs::rename(tmp, dir_ / "config.json");
  }
  const std::size_t from = socket_->size();
  daemon_->signal(SIGHUP);
  // The daemon answers a handled SIGHUP with READY=1; a refused reload never says RELOADING=1.
  const auto handled = socket_->wait_for_line("READY=1", std::max(from, ready + 1), 5s);
  ASSERT_TRUE(handled.has_value()) << "the SIGHUP was not handled within 5 s";
  EXPECT_EQ(socket_->count_line("RELOADING=1", from), 0u);
  EXPECT_TRUE(daemon_->running());
  expect_plc_alive();
  EXPECT_GE(watchdogs_during(2s), 3u);
  EXPECT_TRUE(daemon_->running());
  daemon_->signal(SIGTERM);
  const auto code = daemon_->wait_exit(2s);
  ASSERT_TRUE(code.has_value());
  EXPECT_EQ(*code, 0);
}

// sd_watchdog_enabled(): WATCHDOG_PID names the process meant to ping; another process's pid
// disables the pings, an unset WATCHDOG_PID enables them for whoever reads WATCHDOG_USEC.
TEST_F(NotifyTest, WatchdogPidOfAnotherProcessMeansNoPings) {
  start(WatchdogPid::other);
  expect_ready();
  ASSERT_FALSE(HasFailure());
  EXPECT_EQ(watchdogs_during(1500ms), 0u);
}

TEST_F(NotifyTest, UnsetWatchdogPidStillPings) {
  start(WatchdogPid::unset);
  expect_ready();
  ASSERT_FALSE(HasFailure());
  EXPECT_GE(watchdogs_during(2s), 3u);
}

// A worker hung inside an operation: the fault hook makes every operation sleep 30 s, the bound
// is 1.5 s. Within WatchdogSec (1 s here) after the bound the pings stop, while the PLC server
// still answers (the hang is the worker's alone).
TEST_F(NotifyTest, AWorkerHungPastItsBoundStopsThePings) {
  write_config(dir_ / "config.json", "info", {{"watchdog", {{"capture_bound_ms", 1500}}}});
  start(WatchdogPid::child, {"CELLALIGN_FAULT_HANG_WORKER_MS=30000"});
  expect_ready();
  ASSERT_FALSE(HasFailure());
  EXPECT_GE(watchdogs_during(2s), 3u);  // idle: the worker loop turns
  ASSERT_TRUE(send_command(port_, 1, 1, 0, 7)) << "NEW_JOB not written";
  const auto sent = Clock::now();
  // Pings may go on until the bound (1.5 s) has passed; none from then + WatchdogSec (1 s) on:
  // systemd would have killed the service by then.
  std::this_thread::sleep_until(sent + 1500ms + 1s);
  const std::size_t from = socket_->size();
  std::this_thread::sleep_until(sent + 1500ms + 1s + 1s);
  EXPECT_EQ(socket_->count_line("WATCHDOG=1", from), 0u) << "pings went on with the worker hung";
  expect_plc_alive();
}

}  // namespace
