#include "service_sandbox.hpp"

#include <cerrno>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <grp.h>
#include <linux/audit.h>
#include <linux/capability.h>
#include <linux/filter.h>
#include <linux/seccomp.h>
#include <pwd.h>
#include <stdexcept>
#include <sys/prctl.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <unistd.h>

namespace cellalign::cli {

#if defined(__x86_64__)
constexpr std::uint32_t kAuditArch = AUDIT_ARCH_X86_64;
#elif defined(__aarch64__)
constexpr std::uint32_t kAuditArch = AUDIT_ARCH_AARCH64;
#else
#error "service_sandbox: add this architecture's AUDIT_ARCH_*"
#endif

struct PreparedSandbox {
  bool as_root = false;
  uid_t uid = 0;
  gid_t gid = 0;
  mode_t umask = 027;
  bool set_rtprio = false, set_memlock = false;
  rlimit rtprio{}, memlock{};
  int last_cap = 40;
  std::uint64_t keep = 0;  // capability bits kept
  std::vector<int> keep_list;
  std::vector<sock_filter> filter;
  sock_fprog program{};
};

namespace {

struct Named {
  int value;
  const char* name;
};
constexpr Named kCapabilityNames[] = {{CAP_NET_BIND_SERVICE, "CAP_NET_BIND_SERVICE"},
                                      {CAP_NET_RAW, "CAP_NET_RAW"},
                                      {CAP_SYS_NICE, "CAP_SYS_NICE"},
                                      {CAP_IPC_LOCK, "CAP_IPC_LOCK"}};
constexpr Named kFamilyNames[] = {
    {AF_INET, "AF_INET"}, {AF_INET6, "AF_INET6"}, {AF_UNIX, "AF_UNIX"}, {AF_NETLINK, "AF_NETLINK"}, {AF_PACKET, "AF_PACKET"}};

std::string name_of(const Named* table, std::size_t n, int value) {
  for (std::size_t i = 0; i < n; ++i)
    if (table[i].value == value) return table[i].name;
  return std::to_string(value);
}

// Whether root may raise a limit here (some containers drop CAP_SYS_RESOURCE from the bounding
// set): tried in a child so this process keeps its limits.
bool root_may_set_limit(int resource, rlimit value) {
  const pid_t pid = ::fork();
  if (pid < 0) return false;
  if (pid == 0) ::_exit(::setrlimit(resource, &value) == 0 ? 0 : 1);
  int status = 0;
  while (::waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  return WIFEXITED(status) && WEXITSTATUS(status) == 0;
}

rlimit limit_of(long v) {
  const rlim_t r = v < 0 ? RLIM_INFINITY : static_cast<rlim_t>(v);
  return rlimit{r, r};
}

int last_capability() {
  std::ifstream in("/proc/sys/kernel/cap_last_cap");
  int v = 40;
  if (!(in >> v)) v = 40;
  return v;
}

// socket() refused with EAFNOSUPPORT for any family outside the list, as systemd's
// RestrictAddressFamilies= does; another architecture's calls kill the process
// (SystemCallArchitectures=native).
std::vector<sock_filter> address_family_filter(const std::vector<int>& families) {
  const auto n = static_cast<unsigned>(families.size());
  std::vector<sock_filter> f;
  f.push_back(BPF_STMT(BPF_LD | BPF_W | BPF_ABS, offsetof(seccomp_data, arch)));
  f.push_back(BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, kAuditArch, 1, 0));
  f.push_back(BPF_STMT(BPF_RET | BPF_K, SECCOMP_RET_KILL_PROCESS));
  f.push_back(BPF_STMT(BPF_LD | BPF_W | BPF_ABS, offsetof(seccomp_data, nr)));
  f.push_back(BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, static_cast<std::uint32_t>(__NR_socket), 1, 0));
  f.push_back(BPF_STMT(BPF_RET | BPF_K, SECCOMP_RET_ALLOW));
  // The low 32 bits of the first argument (little endian): the family is an int.
  f.push_back(BPF_STMT(BPF_LD | BPF_W | BPF_ABS, offsetof(seccomp_data, args[0])));
  for (unsigned i = 0; i < n; ++i)
    f.push_back(BPF_JUMP(BPF_JMP | BPF_JEQ | BPF_K, static_cast<std::uint32_t>(families[i]), static_cast<std::uint8_t>(n - i), 0));
  f.push_back(BPF_STMT(BPF_RET | BPF_K, SECCOMP_RET_ERRNO | (EAFNOSUPPORT & SECCOMP_RET_DATA)));
  f.push_back(BPF_STMT(BPF_RET | BPF_K, SECCOMP_RET_ALLOW));
  return f;
}

[[noreturn]] void child_fail(const char* step) noexcept {
  const int e = errno;
  const char* prefix = "service sandbox: ";
  (void)!::write(STDERR_FILENO, prefix, std::strlen(prefix));
  (void)!::write(STDERR_FILENO, step, std::strlen(step));
  const char* sep = ": ";
  (void)!::write(STDERR_FILENO, sep, 2);
  const char* msg = ::strerror(e);
  (void)!::write(STDERR_FILENO, msg, std::strlen(msg));
  (void)!::write(STDERR_FILENO, "\n", 1);
  ::_exit(126);
}

}  // namespace

std::vector<std::string> capability_names(const std::vector<int>& caps) {
  std::vector<std::string> out;
  for (int c : caps) out.push_back(name_of(kCapabilityNames, std::size(kCapabilityNames), c));
  return out;
}

std::vector<std::string> address_family_names(const std::vector<int>& families) {
  std::vector<std::string> out;
  for (int f : families) out.push_back(name_of(kFamilyNames, std::size(kFamilyNames), f));
  return out;
}

std::string ServiceSandbox::describe() const {
  const auto join = [](const std::vector<std::string>& v) {
    std::string s;
    for (const std::string& x : v) s += (s.empty() ? "" : " ") + x;
    return s.empty() ? std::string("none") : s;
  };
  std::string s = "user " + user + " (" + std::to_string(uid) + ":" + std::to_string(gid) + "), capabilities " +
                  join(capability_names(capabilities)) + ", address families " + join(address_family_names(address_families)) +
                  ", LimitRTPRIO " + std::to_string(rtprio) + ", LimitMEMLOCK " + (memlock < 0 ? "infinity" : std::to_string(memlock)) +
                  ", no_new_privs";
  if (!substitutes.empty())
    s += "; this machine refuses to raise those limits, so " + join(capability_names(substitutes)) + " stand(s) in for them";
  return s;
}

std::vector<int> unit_capabilities() { return {CAP_NET_BIND_SERVICE, CAP_NET_RAW}; }
std::vector<int> unit_address_families() { return {AF_INET, AF_INET6, AF_UNIX, AF_NETLINK, AF_PACKET}; }

ServiceSandbox shipped_unit_sandbox() {
  ServiceSandbox s;
  s.capabilities = unit_capabilities();
  s.address_families = unit_address_families();
  s.rtprio = 90;
  s.memlock = -1;
  if (::geteuid() != 0) {
    s.uid = ::getuid();
    s.gid = ::getgid();
    const passwd* pw = ::getpwuid(s.uid);
    s.user = pw != nullptr ? pw->pw_name : std::to_string(s.uid);
    s.capabilities.clear();  // an unprivileged launcher has none to hand on
    return s;
  }
  const passwd* pw = ::getpwnam("cellalign");
  if (pw == nullptr) pw = ::getpwnam("nobody");
  if (pw == nullptr) throw std::runtime_error("service sandbox: neither the user cellalign nor nobody exists");
  s.uid = pw->pw_uid;
  s.gid = pw->pw_gid;
  s.user = pw->pw_name;
  if (!root_may_set_limit(RLIMIT_RTPRIO, limit_of(s.rtprio))) s.substitutes.push_back(CAP_SYS_NICE);
  if (!root_may_set_limit(RLIMIT_MEMLOCK, limit_of(s.memlock))) s.substitutes.push_back(CAP_IPC_LOCK);
  return s;
}

void give_to_service_user(const std::string& directory, const ServiceSandbox& sandbox) {
  namespace fs = std::filesystem;
  std::error_code ec;
  fs::create_directories(directory, ec);
  if (ec) throw std::runtime_error(directory + ": " + ec.message());
  if (::geteuid() != 0) return;
  const auto own = [&](const fs::path& p) {
    if (::lchown(p.c_str(), sandbox.uid, sandbox.gid) != 0)
      throw std::runtime_error(p.string() + ": chown to " + sandbox.user + ": " + std::strerror(errno));
  };
  own(directory);
  for (fs::recursive_directory_iterator it(directory, ec), end; !ec && it != end; it.increment(ec)) own(it->path());
  if (ec) throw std::runtime_error(directory + ": " + ec.message());
}

void let_service_read(const std::string& file, const ServiceSandbox& sandbox) {
  if (::geteuid() != 0) return;
  if (::chown(file.c_str(), static_cast<uid_t>(-1), sandbox.gid) != 0)
    throw std::runtime_error(file + ": chgrp to " + sandbox.user + "'s group: " + std::strerror(errno));
}

SandboxProgram::SandboxProgram(const ServiceSandbox& sandbox) : p_(new PreparedSandbox) {
  PreparedSandbox& p = *p_;
  p.as_root = ::geteuid() == 0;
  p.uid = sandbox.uid;
  p.gid = sandbox.gid;
  p.umask = sandbox.umask;
  p.last_cap = last_capability();
  p.keep_list = sandbox.capabilities;
  for (int c : sandbox.substitutes) p.keep_list.push_back(c);
  for (int c : p.keep_list) p.keep |= std::uint64_t{1} << c;
  bool substitute_rt = false, substitute_lock = false;
  for (int c : sandbox.substitutes) {
    substitute_rt |= c == CAP_SYS_NICE;
    substitute_lock |= c == CAP_IPC_LOCK;
  }
  p.set_rtprio = p.as_root && !substitute_rt;
  p.set_memlock = p.as_root && !substitute_lock;
  p.rtprio = limit_of(sandbox.rtprio);
  p.memlock = limit_of(sandbox.memlock);
  p.filter = address_family_filter(sandbox.address_families);
  p.program.len = static_cast<unsigned short>(p.filter.size());
  p.program.filter = p.filter.data();
}

SandboxProgram::~SandboxProgram() { delete p_; }

void SandboxProgram::apply_in_child() const noexcept {
  const PreparedSandbox& p = *p_;
  ::umask(p.umask);
  if (p.as_root) {
    if (p.set_rtprio && ::setrlimit(RLIMIT_RTPRIO, &p.rtprio) != 0) child_fail("LimitRTPRIO");
    if (p.set_memlock && ::setrlimit(RLIMIT_MEMLOCK, &p.memlock) != 0) child_fail("LimitMEMLOCK");
    for (int c = 0; c <= p.last_cap; ++c)
      if ((p.keep & (std::uint64_t{1} << c)) == 0 && ::prctl(PR_CAPBSET_DROP, c, 0, 0, 0) != 0) child_fail("CapabilityBoundingSet");
    if (::prctl(PR_SET_KEEPCAPS, 1, 0, 0, 0) != 0) child_fail("PR_SET_KEEPCAPS");
    if (::setgroups(0, nullptr) != 0) child_fail("setgroups");
    if (::setresgid(p.gid, p.gid, p.gid) != 0) child_fail("Group=");
    if (::setresuid(p.uid, p.uid, p.uid) != 0) child_fail("User=");
    __user_cap_header_struct header{_LINUX_CAPABILITY_VERSION_3, 0};
    __user_cap_data_struct data[2]{};
    for (int i = 0; i < 2; ++i) {
      const auto bits = static_cast<std::uint32_t>(p.keep >> (32 * i));
      data[i].effective = data[i].permitted = data[i].inheritable = bits;
    }
    if (::syscall(SYS_capset, &header, data) != 0) child_fail("capset");
    for (int c : p.keep_list)
      if (::prctl(PR_CAP_AMBIENT, PR_CAP_AMBIENT_RAISE, c, 0, 0) != 0) child_fail("AmbientCapabilities");
  }
  if (::prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0) child_fail("NoNewPrivileges");
  if (::prctl(PR_SET_SECCOMP, SECCOMP_MODE_FILTER, &p.program) != 0) child_fail("RestrictAddressFamilies");
}

}  // namespace cellalign::cli
