#include "cellalign/daemon/task_thread.hpp"

#include <cerrno>
#include <pthread.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

namespace cellalign::daemon {

TaskThread::TaskThread(std::string name, int nice, bool discard_on_stop)
    : name_(std::move(name)), nice_(nice), discard_on_stop_(discard_on_stop) {
  thread_ = std::thread([this] { run(); });
}

TaskThread::~TaskThread() {
  {
    std::lock_guard lock(mutex_);
    stopping_ = true;
    if (discard_on_stop_) queue_.clear();
  }
  wake_.notify_all();
  if (thread_.joinable()) thread_.join();
}

bool TaskThread::post(std::function<void()> task) noexcept {
  try {
    {
      std::lock_guard lock(mutex_);
      queue_.push_back(std::move(task));
    }
    wake_.notify_one();
    return true;
  } catch (...) {
    return false;
  }
}

bool TaskThread::idle() const noexcept {
  std::lock_guard lock(mutex_);
  return queue_.empty() && !running_task_;
}

bool TaskThread::wait_idle(std::chrono::milliseconds timeout) const noexcept {
  std::unique_lock lock(mutex_);
  return done_.wait_for(lock, timeout, [&] { return queue_.empty() && !running_task_; });
}

std::uint64_t TaskThread::tasks_run() const noexcept {
  std::lock_guard lock(mutex_);
  return run_;
}

std::uint64_t TaskThread::tasks_failed() const noexcept {
  std::lock_guard lock(mutex_);
  return failed_;
}

void TaskThread::run() noexcept {
  (void)::pthread_setname_np(::pthread_self(), name_.substr(0, 15).c_str());
  // Linux gives each thread its own nice value (setpriority on the thread id).
  if (nice_ != 0) {
    const auto tid = static_cast<id_t>(::syscall(SYS_gettid));
    errno = 0;
    const int current = ::getpriority(PRIO_PROCESS, tid);
    if (errno == 0) (void)::setpriority(PRIO_PROCESS, tid, current + nice_);
  }
  for (;;) {
    std::function<void()> task;
    {
      std::unique_lock lock(mutex_);
      wake_.wait(lock, [&] { return stopping_ || !queue_.empty(); });
      if (queue_.empty()) {
        done_.notify_all();
        if (stopping_) return;
        continue;
      }
      task = std::move(queue_.front());
      queue_.pop_front();
      running_task_ = true;
    }
    bool ok = true;
    try {
      task();
    } catch (...) {
      ok = false;
    }
    {
      std::lock_guard lock(mutex_);
      running_task_ = false;
      ++run_;
      if (!ok) ++failed_;
    }
    done_.notify_all();
  }
}

}  // namespace cellalign::daemon
