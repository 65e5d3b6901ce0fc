// A thread that runs posted tasks one after another, in the order posted: the slow work the hot
// threads hand off. The controller has two: the command log (the log line and events.jsonl,
// which ends in fdatasync) and the job report (seconds of PNG encoding, at a lower priority).
// post() takes only this object's own mutex, which no task holds while it runs, so a caller
// never waits on the task's I/O.
//
// Thread context: post()/idle()/wait_idle() any thread; tasks on this object's thread.
#pragma once

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <functional>
#include <mutex>
#include <string>
#include <thread>

namespace cellalign::daemon {

class TaskThread {
 public:
  // nice: added to the thread's nice value at start (0 = as the process; 10 = yields to the
  // worker and the links). discard_on_stop: the destructor drops what is still queued (work
  // that can be redone, as a report, must not hold a shutdown) instead of running it.
  explicit TaskThread(std::string name, int nice = 0, bool discard_on_stop = false);
  // Runs (or drops) what is queued, finishes the running task, then joins.
  ~TaskThread();
  TaskThread(const TaskThread&) = delete;
  TaskThread& operator=(const TaskThread&) = delete;

  // Queues a task; false (the task dropped) only when out of memory. A task that throws is
  // counted and the next one runs.
  bool post(std::function<void()> task) noexcept;
  // True when nothing is queued or running.
  bool idle() const noexcept;
  // Waits until idle or the timeout passes; true when idle.
  bool wait_idle(std::chrono::milliseconds timeout) const noexcept;
  std::uint64_t tasks_run() const noexcept;
  std::uint64_t tasks_failed() const noexcept;

 private:
  void run() noexcept;

  std::string name_;
  int nice_;
  bool discard_on_stop_;
  mutable std::mutex mutex_;
  mutable std::condition_variable wake_, done_;
  std::deque<std::function<void()>> queue_;
  bool running_task_ = false;
  bool stopping_ = false;
  std::uint64_t run_ = 0, failed_ = 0;
  std::thread thread_;
};

}  // namespace cellalign::daemon
