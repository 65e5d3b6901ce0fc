// A child process with its stdin and stdout on pipes (the simulated cell's fake camera, robot
// simulator and daemon). The child gets SIGTERM when this process dies, so nothing outlives
// the command.
#pragma once

#include <chrono>
#include <optional>
#include <string>
#include <sys/types.h>
#include <vector>

namespace cellalign::cli {

class SandboxProgram;

class ChildProcess {
 public:
  ChildProcess() = default;
  ~ChildProcess();
  ChildProcess(const ChildProcess&) = delete;
  ChildProcess& operator=(const ChildProcess&) = delete;

  // Starts argv[0] (a path) with the arguments. stdout_to: empty = a pipe we read; else a file
  // the child's stdout and stderr are appended to (logs). `sandbox`: applied in the child before
  // exec (cellalignd as its unit runs it, service_sandbox.hpp). Throws std::runtime_error.
  void start(const std::vector<std::string>& argv, const std::string& log_file = {}, bool pipe_stdout = true,
             const SandboxProgram* sandbox = nullptr);

  // Writes one line to the child's stdin. False when the child is gone.
  bool write_line(const std::string& line) noexcept;
  // Next line from the child's stdout within the timeout (nullopt: timeout or end of stream).
  std::optional<std::string> read_line(std::chrono::milliseconds timeout) noexcept;
  // Reads lines until one starts with `prefix`; returns it, or nullopt on timeout.
  std::optional<std::string> wait_for_line(const std::string& prefix, std::chrono::milliseconds timeout) noexcept;

  bool running() noexcept;
  // SIGTERM, then SIGKILL after `grace`; returns the exit status (as waitpid's), -1 if none.
  int terminate(std::chrono::milliseconds grace = std::chrono::milliseconds(3000)) noexcept;
  pid_t pid() const noexcept { return pid_; }
  const std::string& name() const noexcept { return name_; }

 private:
  pid_t pid_ = -1;
  int stdin_fd_ = -1;
  int stdout_fd_ = -1;
  std::string buffer_;
  std::string name_;
  int status_ = -1;
};

// The directory of the running executable (for its sibling tools).
std::string executable_directory();

// Finds a tool: beside this executable, then in the build tree's bin/, then on PATH.
// Throws std::runtime_error naming the tool when it is nowhere.
std::string find_tool(const std::string& name);

}  // namespace cellalign::cli
