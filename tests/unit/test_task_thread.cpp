// TaskThread: the slow work the PLC server thread and the worker hand off (the command log, the
// report). Tasks run in the order posted, a throwing task does not end the thread, a poster never
// waits for a running task, and a stop drops queued tasks only where asked to.
#include "cellalign/daemon/task_thread.hpp"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <future>
#include <mutex>
#include <stdexcept>
#include <thread>
#include <vector>

namespace cellalign::daemon {
namespace {

using namespace std::chrono_literals;

TEST(TaskThread, RunsTasksInTheOrderPosted) {
  std::vector<int> seen;
  std::mutex m;
  {
    TaskThread t("test-order");
    for (int i = 0; i < 200; ++i)
      ASSERT_TRUE(t.post([&, i] {
        std::lock_guard lock(m);
        seen.push_back(i);
      }));
    ASSERT_TRUE(t.wait_idle(5s));
    EXPECT_EQ(t.tasks_run(), 200u);
    EXPECT_TRUE(t.idle());
  }
  ASSERT_EQ(seen.size(), 200u);
  for (int i = 0; i < 200; ++i) EXPECT_EQ(seen[static_cast<std::size_t>(i)], i);
}

TEST(TaskThread, AThrowingTaskIsCountedAndTheNextOneRuns) {
  TaskThread t("test-throw");
  std::atomic<bool> after{false};
  t.post([] { throw std::runtime_error("disk full"); });
  t.post([&] { after = true; });
  ASSERT_TRUE(t.wait_idle(5s));
  EXPECT_TRUE(after.load());
  EXPECT_EQ(t.tasks_failed(), 1u);
  EXPECT_EQ(t.tasks_run(), 2u);
}

// The poster's side of a slow task (an fsync, a report): post() returns at once.
TEST(TaskThread, PostingNeverWaitsForARunningTask) {
  TaskThread t("test-slow");
  std::promise<void> release;
  std::shared_future<void> gate = release.get_future().share();
  t.post([gate] { gate.wait(); });
  const auto t0 = std::chrono::steady_clock::now();
  for (int i = 0; i < 100; ++i) ASSERT_TRUE(t.post([] {}));
  const auto posting = std::chrono::steady_clock::now() - t0;
  EXPECT_FALSE(t.idle());
  EXPECT_FALSE(t.wait_idle(50ms));
  release.set_value();
  ASSERT_TRUE(t.wait_idle(5s));
  EXPECT_EQ(t.tasks_run(), 101u);
  // 100 pushes onto a deque: microseconds; the blocked task would hold them for the 50 ms above.
  EXPECT_LT(std::chrono::duration_cast<std::chrono::milliseconds>(posting).count(), 20);
}

TEST(TaskThread, StopRunsQueuedTasksUnlessTheyMayBeDropped) {
  std::atomic<int> kept{0}, dropped{0};
  for (const bool discard : {false, true}) {
    std::promise<void> release;
    std::shared_future<void> gate = release.get_future().share();
    std::atomic<int>& count = discard ? dropped : kept;
    // The running task is held until the destructor has begun (it waits for that task), so the
    // five queued ones are still queued when the stop decides their fate.
    std::thread releaser([&release] {
      std::this_thread::sleep_for(500ms);
      release.set_value();
    });
    {
      TaskThread t("test-stop", 0, discard);
      std::promise<void> started;
      t.post([&started, gate, &count] {
        started.set_value();
        gate.wait();
        ++count;
      });
      started.get_future().wait();
      for (int i = 0; i < 5; ++i) t.post([&count] { ++count; });
    }
    releaser.join();
  }
  EXPECT_EQ(kept.load(), 6);     // the running task and the five queued
  EXPECT_EQ(dropped.load(), 1);  // the running task only
}

}  // namespace
}  // namespace cellalign::daemon
