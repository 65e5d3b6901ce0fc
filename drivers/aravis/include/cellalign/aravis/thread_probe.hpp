// Whether another thread of this process is asleep in poll(2), read from /proc.
//
// Why: aravis' GigE stream thread, in packet-socket mode (the default when the process may
// open AF_PACKET sockets, e.g. as root or with CAP_NET_RAW), builds its receive ring (a 32 MiB
// mmap with MAP_POPULATE) and socket filter on its own thread after arv_camera_create_stream()
// has returned. Packets the camera sends before that are not in the ring: a frame triggered in
// that window is lost whole and the capture times out. The thread's first sleep in poll() is
// the moment it can receive, so the driver starts acquisition only after seeing it.
#pragma once

#include <sys/types.h>

#include <chrono>

namespace cellalign::aravis {

enum class ThreadWait : unsigned char {
  in_poll,      // /proc says the thread is blocked in poll/ppoll/select
  elsewhere,    // readable, but the thread is running or waiting on something else
  unreadable,   // no such thread, or /proc does not tell (kernel hides wchan): cannot say
};

// One look at /proc/self/task/<tid>/wchan (and /proc/.../syscall when wchan is hidden).
// noexcept: any failure is `unreadable`.
ThreadWait thread_wait_state(pid_t tid) noexcept;

// Polls thread_wait_state every 2 ms until `in_poll` or `limit` has passed. Returns the last
// state seen; when it is `unreadable` for the whole wait the caller cannot know and goes on.
ThreadWait wait_until_thread_polls(pid_t tid, std::chrono::milliseconds limit) noexcept;

}  // namespace cellalign::aravis
