// cellalignd the way its unit runs it, without systemd: the identity, capabilities, resource
// limits, no_new_privs and address families of systemd/cellalignd.service, applied between
// fork and exec by ChildProcess. `cellalign cell`, the daemon's tests and its benches start the
// daemon through it, so they run the receive paths and permissions the product has in the cell.
//
// Not applied (they need mount namespaces and change no code path the tests exercise): the file
// system protections (ProtectSystem=, PrivateTmp=, ...) and the system-call filter beyond the
// address families. test_service_unit checks that the lists below match the unit file.
#pragma once

#include <string>
#include <sys/types.h>
#include <vector>

namespace cellalign::cli {

struct ServiceSandbox {
  // Used only when the launcher is root: the unit's User=/Group= when that user exists here,
  // else nobody/nogroup. A non-root launcher keeps its own identity (it has no capability).
  uid_t uid = 0;
  gid_t gid = 0;
  std::string user;
  // CapabilityBoundingSet= and AmbientCapabilities= (CAP_* numbers).
  std::vector<int> capabilities;
  // RestrictAddressFamilies= (AF_* numbers): socket() with any other family fails EAFNOSUPPORT.
  std::vector<int> address_families;
  // LimitRTPRIO= and LimitMEMLOCK= (-1 = infinity).
  long rtprio = 90;
  long memlock = -1;
  // Where this machine refuses to raise a limit (no CAP_SYS_RESOURCE in root's bounding set, as
  // in some containers), the capability that gives the same effect stands in for it:
  // CAP_SYS_NICE for SCHED_FIFO up to rtprio, CAP_IPC_LOCK for mlockall. Listed here, and in
  // describe(), so no run hides the substitution.
  std::vector<int> substitutes;
  // UMask=.
  mode_t umask = 027;

  // One line: user, capabilities, families, limits, substitutions.
  std::string describe() const;
};

// The shipped unit's sandbox. Probes whether this machine lets root raise the two limits (in a
// forked child, so the caller's limits stay). Throws std::runtime_error when no unprivileged user
// exists (neither the unit's user nor nobody).
ServiceSandbox shipped_unit_sandbox();

// The unit's CapabilityBoundingSet= (= AmbientCapabilities=) and RestrictAddressFamilies=.
std::vector<int> unit_capabilities();
std::vector<int> unit_address_families();

// Names as the unit file spells them, for test_service_unit and describe().
std::vector<std::string> capability_names(const std::vector<int>& caps);
std::vector<std::string> address_family_names(const std::vector<int>& families);

// Makes `directory` (created when missing) and everything below it owned by the sandbox's user,
// as StateDirectory= does. A non-root caller changes nothing. Throws std::runtime_error.
void give_to_service_user(const std::string& directory, const ServiceSandbox& sandbox);

// Gives a file the service user's group, as an installed config is root:cellalign 0640: the
// daemon reads it through the group. A non-root caller changes nothing. Throws
// std::runtime_error.
void let_service_read(const std::string& file, const ServiceSandbox& sandbox);

// The prepared form ChildProcess applies in the child (no allocation after fork).
struct PreparedSandbox;
class SandboxProgram {
 public:
  explicit SandboxProgram(const ServiceSandbox& sandbox);
  ~SandboxProgram();
  SandboxProgram(const SandboxProgram&) = delete;
  SandboxProgram& operator=(const SandboxProgram&) = delete;
  // In the child, between fork and exec: async-signal-safe system calls only. On failure writes
  // the step to stderr and _exit(126)s.
  void apply_in_child() const noexcept;

 private:
  PreparedSandbox* p_;
};

}  // namespace cellalign::cli
