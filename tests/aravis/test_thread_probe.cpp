// thread_probe: telling a thread asleep in poll(2) from one that is not, through /proc. No
// camera needed. On a kernel that hides both wchan and syscall the probe says `unreadable`, and
// the tests skip (the driver then starts acquisition after the wait limit).
#include "cellalign/aravis/thread_probe.hpp"

#include <gtest/gtest.h>
#include <poll.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <thread>

using namespace std::chrono_literals;
using cellalign::aravis::ThreadWait;
using cellalign::aravis::thread_wait_state;
using cellalign::aravis::wait_until_thread_polls;

TEST(ThreadProbe, AThreadBlockedInPollIsSeenPollingAndABusyOneIsNot) {
  int fds[2];
  ASSERT_EQ(pipe(fds), 0);
  std::atomic<pid_t> poller{0};
  std::atomic<pid_t> spinner{0};
  std::atomic<bool> stop{false};
  std::thread a([&] {
    poller = gettid();
    pollfd p{fds[0], POLLIN, 0};
    poll(&p, 1, 5000);  // woken by the write below
  });
  std::thread b([&] {
    spinner = gettid();
    while (!stop.load()) {
    }
  });
  while (poller.load() == 0 || spinner.load() == 0) std::this_thread::yield();

  const ThreadWait seen = wait_until_thread_polls(poller.load(), 2000ms);
  const ThreadWait busy = thread_wait_state(spinner.load());
  stop = true;
  ASSERT_EQ(write(fds[1], "x", 1), 1);
  a.join();
  b.join();
  close(fds[0]);
  close(fds[1]);
  if (seen == ThreadWait::unreadable) GTEST_SKIP() << "this kernel does not show wchan or syscall";
  EXPECT_EQ(seen, ThreadWait::in_poll);
  EXPECT_EQ(busy, ThreadWait::elsewhere);
}

TEST(ThreadProbe, ASleepThatIsNotPollIsNotTakenForIt) {
  std::atomic<pid_t> sleeper{0};
  std::thread s([&] {
    sleeper = gettid();
    std::this_thread::sleep_for(600ms);
  });
  while (sleeper.load() == 0) std::this_thread::yield();
  const auto t0 = std::chrono::steady_clock::now();
  const ThreadWait state = wait_until_thread_polls(sleeper.load(), 300ms);
  const auto waited = std::chrono::steady_clock::now() - t0;
  s.join();
  if (state == ThreadWait::unreadable) GTEST_SKIP() << "this kernel does not show wchan or syscall";
  EXPECT_EQ(state, ThreadWait::elsewhere);
  EXPECT_GE(waited, 300ms);  // the whole limit was waited, then the caller goes on
}

TEST(ThreadProbe, NoSuchThreadIsUnreadable) {
  EXPECT_EQ(thread_wait_state(0), ThreadWait::unreadable);
  EXPECT_EQ(thread_wait_state(-5), ThreadWait::unreadable);
  EXPECT_EQ(thread_wait_state(0x3fffffff), ThreadWait::unreadable);
}
