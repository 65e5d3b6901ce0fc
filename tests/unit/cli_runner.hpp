// Runs the cellalign tool from a test: stdout captured, stderr discarded (tests assert on
// numbers and exit codes, never on messages).
#pragma once

#include <cstdio>
#include <string>
#include <sys/wait.h>

namespace cellalign::testing {

struct CliRun {
  int exit_code = -1;
  std::string out;
};

// `redirect`: what the shell does with the streams; what reaches the pipe is captured.
inline CliRun run_cli_redirected(const std::string& args, const char* redirect) {
  CliRun r;
  FILE* p = popen((std::string(CELLALIGN_CLI) + " " + args + " " + redirect).c_str(), "r");
  if (!p) return r;
  char buf[4096];
  std::size_t n = 0;
  while ((n = fread(buf, 1, sizeof buf, p)) > 0) r.out.append(buf, n);
  const int status = pclose(p);
  r.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  return r;
}

inline CliRun run_cli(const std::string& args) { return run_cli_redirected(args, "2>/dev/null"); }

// The same with stderr captured in `out` and stdout discarded: for checking that a message names
// the files it is about, not its wording.
inline CliRun run_cli_stderr(const std::string& args) { return run_cli_redirected(args, "2>&1 >/dev/null"); }

}  // namespace cellalign::testing
