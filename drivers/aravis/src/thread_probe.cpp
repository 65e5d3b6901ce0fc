#include "cellalign/aravis/thread_probe.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <thread>

namespace cellalign::aravis {
namespace {

// Reads a small /proc file into buf (NUL-terminated); false when it cannot be read.
bool read_small(const char* path, char* buf, std::size_t size) noexcept {
  const int fd = ::open(path, O_RDONLY | O_CLOEXEC);
  if (fd < 0) return false;
  const ssize_t n = ::read(fd, buf, size - 1);
  ::close(fd);
  if (n < 0) return false;
  buf[n] = '\0';
  return true;
}

}  // namespace

ThreadWait thread_wait_state(pid_t tid) noexcept {
  if (tid <= 0) return ThreadWait::unreadable;
  char path[64];
  char buf[128];
  // wchan names the kernel function the thread sleeps in: poll_schedule_timeout, do_sys_poll,
  // do_select... "0" when running or when the kernel hides it from this user.
  std::snprintf(path, sizeof path, "/proc/self/task/%d/wchan", static_cast<int>(tid));
  if (read_small(path, buf, sizeof buf) && std::strcmp(buf, "0") != 0 && buf[0] != '\0') {
    return (std::strstr(buf, "poll") != nullptr || std::strstr(buf, "select") != nullptr) ? ThreadWait::in_poll
                                                                                            : ThreadWait::elsewhere;
  }
  // The syscall file: "<nr> args..." while blocked in a system call, "running" otherwise.
  std::snprintf(path, sizeof path, "/proc/self/task/%d/syscall", static_cast<int>(tid));
  if (!read_small(path, buf, sizeof buf)) return ThreadWait::unreadable;
  if (std::strncmp(buf, "running", 7) == 0) return ThreadWait::elsewhere;
  char* end = nullptr;
  const long nr = std::strtol(buf, &end, 10);
  if (end == buf) return ThreadWait::unreadable;
#if defined(__x86_64__)
  constexpr long kPoll = 7, kPpoll = 271;
  return (nr == kPoll || nr == kPpoll) ? ThreadWait::in_poll : ThreadWait::elsewhere;
#elif defined(__aarch64__)
  constexpr long kPpoll = 73;  // arm64 has no poll(2): glibc's poll() is ppoll
  return nr == kPpoll ? ThreadWait::in_poll : ThreadWait::elsewhere;
#else
  (void)nr;
  return ThreadWait::unreadable;
#endif
}

ThreadWait wait_until_thread_polls(pid_t tid, std::chrono::milliseconds limit) noexcept {
  const auto end = std::chrono::steady_clock::now() + limit;
  ThreadWait s = thread_wait_state(tid);
  while (s != ThreadWait::in_poll && std::chrono::steady_clock::now() < end) {
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
    s = thread_wait_state(tid);
  }
  return s;
}

}  // namespace cellalign::aravis
