// The shipped systemd unit: `systemd-analyze verify` finds nothing to say about it,
// `systemd-analyze security --offline=yes` scores it no worse than systemd/README.md documents,
// it carries the settings the daemon's notify protocol and exit codes rely on, and the
// sysusers.d file is valid. Skips when systemd-analyze (or systemd-sysusers) is not installed.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <poll.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <map>
#include <optional>
#include <regex>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "service_sandbox.hpp"

#ifndef CELLALIGND
#error "CELLALIGND (path of the cellalignd executable) must be defined"
#endif
#ifndef CELLALIGN_SYSTEMD_DIR
#error "CELLALIGN_SYSTEMD_DIR (the systemd/ folder of the source tree) must be defined"
#endif

namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

// The exposure measured and explained in systemd/README.md. Lower it there and here together.
constexpr double kDocumentedExposure = 1.8;

const fs::path kUnit = fs::path(CELLALIGN_SYSTEMD_DIR) / "cellalignd.service";
const fs::path kSysusers = fs::path(CELLALIGN_SYSTEMD_DIR) / "cellalign.sysusers.conf";

std::optional<fs::path> find_tool(const std::string& name) {
  for (const char* dir : {"/usr/bin", "/bin", "/usr/sbin", "/sbin", "/usr/local/bin"}) {
    const fs::path p = fs::path(dir) / name;
    if (::access(p.c_str(), X_OK) == 0) return p;
  }
  return std::nullopt;
}

struct RunResult {
  int status = -1;  // exit status, 128 + signal, or -1 on timeout
  std::string output;  // stdout and stderr together
};

// Runs argv with a bounded wait; SIGKILL after timeout.
RunResult run(const std::vector<std::string>& args, std::chrono::milliseconds timeout = 60s) {
  std::vector<std::string> a = args;
  std::vector<char*> argv;
  for (std::string& s : a) argv.push_back(s.data());
  argv.push_back(nullptr);
  int pipe_fds[2];
  if (::pipe2(pipe_fds, O_CLOEXEC) != 0) throw std::runtime_error("pipe failed");
  const pid_t pid = ::fork();
  if (pid < 0) throw std::runtime_error("fork failed");
  if (pid == 0) {
    ::dup2(pipe_fds[1], STDOUT_FILENO);
    ::dup2(pipe_fds[1], STDERR_FILENO);
    ::execv(argv[0], argv.data());
    ::_exit(127);
  }
  ::close(pipe_fds[1]);
  RunResult r;
  const auto deadline = Clock::now() + timeout;
  bool open = true;
  while (open) {
    const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now()).count();
    if (left <= 0) break;
    pollfd p{pipe_fds[0], POLLIN, 0};
    if (::poll(&p, 1, static_cast<int>(left)) <= 0) continue;
    char buffer[4096];
    const ssize_t n = ::read(pipe_fds[0], buffer, sizeof buffer);
    if (n <= 0) open = false;
    else r.output.append(buffer, static_cast<std::size_t>(n));
  }
  ::close(pipe_fds[0]);
  int status = 0;
  while (::waitpid(pid, &status, WNOHANG) == 0) {
    if (Clock::now() > deadline) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
      return r;
    }
    std::this_thread::sleep_for(5ms);
  }
  r.status = WIFEXITED(status) ? WEXITSTATUS(status) : WIFSIGNALED(status) ? 128 + WTERMSIG(status) : -1;
  return r;
}

std::string read_text(const fs::path& p) {
  std::ifstream in(p);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

// [Section] -> key -> values (a key may repeat), comments and blank lines skipped.
std::map<std::string, std::multimap<std::string, std::string>> parse_unit(const std::string& text) {
  std::map<std::string, std::multimap<std::string, std::string>> out;
  std::istringstream in(text);
  std::string line, section;
  while (std::getline(in, line)) {
    if (line.empty() || line[0] == '#' || line[0] == ';') continue;
    if (line.front() == '[' && line.back() == ']') {
      section = line.substr(1, line.size() - 2);
      continue;
    }
    const std::size_t eq = line.find('=');
    if (eq == std::string::npos) continue;
    out[section].emplace(line.substr(0, eq), line.substr(eq + 1));
  }
  return out;
}

class ServiceUnitTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/cellalign-unit-XXXXXX";
    ASSERT_NE(::mkdtemp(tmpl), nullptr);
    dir_ = tmpl;
  }
  void TearDown() override {
    std::error_code ec;
    fs::remove_all(dir_, ec);
  }
  fs::path dir_;
};

TEST_F(ServiceUnitTest, SystemdAnalyzeVerifyFindsNothing) {
  const auto analyze = find_tool("systemd-analyze");
  if (!analyze) GTEST_SKIP() << "systemd-analyze not installed";
  // verify checks that ExecStart exists: a copy of the unit pointing at the built daemon.
  std::string text = read_text(kUnit);
  ASSERT_FALSE(text.empty()) << kUnit;
  const std::string shipped = "ExecStart=/usr/bin/cellalignd ";
  const std::size_t at = text.find(shipped);
  ASSERT_NE(at, std::string::npos) << "the unit no longer starts /usr/bin/cellalignd";
  text.replace(at, shipped.size(), std::string("ExecStart=") + CELLALIGND + " ");
  const fs::path copy = dir_ / "cellalignd.service";
  std::ofstream(copy) << text;

  const RunResult r = run({analyze->string(), "verify", "--man=no", copy.string()});
  EXPECT_EQ(r.status, 0) << r.output;
  // verify exits 0 on unknown keys and bad values ("...ignoring"): any line about our unit fails.
  std::istringstream lines(r.output);
  std::string line;
  while (std::getline(lines, line)) EXPECT_EQ(line.find("cellalignd"), std::string::npos) << line;
}

TEST_F(ServiceUnitTest, SecurityExposureIsAtMostTheDocumentedScore) {
  const auto analyze = find_tool("systemd-analyze");
  if (!analyze) GTEST_SKIP() << "systemd-analyze not installed";
  const RunResult r = run({analyze->string(), "security", "--offline=yes", "--no-pager", kUnit.string()});
  const std::regex overall(R"(Overall exposure level for cellalignd\.service: ([0-9]+\.[0-9]+))");
  std::smatch m;
  ASSERT_TRUE(std::regex_search(r.output, m, overall)) << r.output;
  const double exposure = std::stod(m[1].str());
  std::printf("systemd-analyze security --offline=yes: exposure %.1f (documented %.1f, aim 2.5)\n", exposure,
              kDocumentedExposure);
  EXPECT_LE(exposure, kDocumentedExposure + 1e-9) << r.output;
  EXPECT_LE(exposure, 2.5);
}

TEST_F(ServiceUnitTest, UnitCarriesWhatTheDaemonReliesOn) {
  const auto unit = parse_unit(read_text(kUnit));
  ASSERT_TRUE(unit.count("Service")) << kUnit;
  const auto& s = unit.at("Service");
  auto value = [&](const std::string& key) {
    const auto it = s.find(key);
    return it == s.end() ? std::string("<unset>") : it->second;
  };
  EXPECT_EQ(value("Type"), "notify");
  EXPECT_EQ(value("NotifyAccess"), "main");
  EXPECT_EQ(value("WatchdogSec"), "10");
  EXPECT_EQ(value("Restart"), "on-failure");
  EXPECT_EQ(value("RestartPreventExitStatus"), "78");
  EXPECT_EQ(value("TimeoutStopSec"), "5");
  EXPECT_EQ(value("ExecStart"), "/usr/bin/cellalignd --config /etc/cellalign/cellalign.json");
  EXPECT_EQ(value("ExecReload"), "/bin/kill -HUP $MAINPID");
  EXPECT_EQ(value("User"), "cellalign");
  EXPECT_EQ(value("StateDirectory"), "cellalign");
  EXPECT_EQ(value("StateDirectoryMode"), "0750");
  EXPECT_EQ(value("ConfigurationDirectory"), "cellalign");
  EXPECT_EQ(value("UMask"), "0027");
  EXPECT_EQ(value("NoNewPrivileges"), "yes");
  EXPECT_EQ(value("ProtectSystem"), "strict");
  EXPECT_EQ(value("LimitRTPRIO"), "90");
  EXPECT_EQ(value("LimitMEMLOCK"), "infinity");
  // The capabilities and address families are exactly those the tests run the daemon with
  // (daemon/cellalign/service_sandbox.cpp), so no test passes on a permission the unit lacks.
  const auto words = [](const std::string& text) {
    std::istringstream in(text);
    std::vector<std::string> out;
    for (std::string w; in >> w;) out.push_back(w);
    return out;
  };
  const std::vector<std::string> caps = cellalign::cli::capability_names(cellalign::cli::unit_capabilities());
  EXPECT_EQ(words(value("CapabilityBoundingSet")), caps);
  EXPECT_EQ(words(value("AmbientCapabilities")), caps);
  EXPECT_EQ(words(value("RestrictAddressFamilies")),
            cellalign::cli::address_family_names(cellalign::cli::unit_address_families()));
  // RestrictRealtime=yes would forbid the RSI thread's SCHED_FIFO.
  EXPECT_EQ(s.count("RestrictRealtime"), 0u);
}

// The daemon's exit status for a bad config is the one the unit does not restart on.
TEST_F(ServiceUnitTest, InvalidConfigStatusIsTheRestartPreventedOne) {
  const fs::path bad = dir_ / "bad.json";
  std::ofstream(bad) << "{\"format\": \"something else\"}";
  const RunResult check = run({CELLALIGND, "--check-config", bad.string()}, 10s);
  EXPECT_EQ(check.status, 78) << check.output;
  const RunResult start = run({CELLALIGND, "--config", bad.string()}, 10s);
  EXPECT_EQ(start.status, 78) << start.output;
}

TEST_F(ServiceUnitTest, SysusersFileDeclaresTheServiceUser) {
  const auto sysusers = find_tool("systemd-sysusers");
  if (!sysusers) GTEST_SKIP() << "systemd-sysusers not installed";
  fs::create_directories(dir_ / "etc");
  const RunResult r = run({sysusers->string(), "--dry-run", "--root=" + dir_.string(), fs::absolute(kSysusers).string()});
  EXPECT_EQ(r.status, 0) << r.output;
  // Nothing is written with --dry-run.
  EXPECT_FALSE(fs::exists(dir_ / "etc" / "passwd"));
  // The user the unit runs as is the one declared.
  const std::string text = read_text(kSysusers);
  EXPECT_TRUE(std::regex_search(text, std::regex(R"((^|\n)u cellalign )"))) << text;
}

}  // namespace
