// The end-to-end test harness: the paper's simulated cell on loopback, run through the PLC
// registers as a PLC would.
//
//   paper_cell_frames()  the simulated alignment (the same as `cellalign cell`: seed 7, four
//                        images per point, a 2048 x 1712 region of the paper's sensor) with its
//                        frames rendered once and cached under the build directory, plus one
//                        frame without a target (for TARGET_NOT_FOUND);
//   OwnCell              fake camera, robot simulator and cellalignd started by the test itself,
//                        so it can select frames, move or silence the robot and SIGKILL the
//                        daemon;
//   ExternalCell         `cellalign cell --external-plc`, the product's own simulated cell;
//   PlcClient            a libmodbus client speaking the register map.
//
// Every wait has a timeout; every failure throws std::runtime_error saying what and where.
#pragma once

#include <chrono>
#include <cstdint>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cellalign/daemon/job_store.hpp"
#include "cellalign/geometry.hpp"
#include "cellalign/job.hpp"
#include "cellalign/ports/plc_port.hpp"
#include "cellalign/simulation.hpp"
#include "child_process.hpp"
#include "service_sandbox.hpp"

typedef struct _modbus modbus_t;

namespace cellalign::e2e {

using namespace std::chrono_literals;

// A tool of the product in the build tree's bin/ (CELLALIGN_BIN_DIR).
std::string tool(const std::string& name);
// A free local port (bound once and released). type: SOCK_STREAM or SOCK_DGRAM.
int free_port(int type);
// The camera address to use: `wanted` (127.0.0.x) when an interface carries it, else 127.0.0.1.
// aravis' fake GigE device binds only to an address some interface has (it looks the interface
// up), and a stock loopback carries 127.0.0.1 alone; the e2e tests then share 127.0.0.1 and
// ctest serializes them (RESOURCE_LOCK, tests/daemon/CMakeLists.txt).
std::string usable_camera_address(const std::string& wanted);
// Holds the machine-wide lock of one camera address (GVCP port 3956) for its lifetime, so
// e2e tests of several build trees or ctest runs take turns. Waits up to `timeout`; throws.
class AddressLock {
 public:
  AddressLock(const std::string& address, std::chrono::milliseconds timeout = 400s);
  ~AddressLock();
  AddressLock(const AddressLock&) = delete;
  AddressLock& operator=(const AddressLock&) = delete;

 private:
  int fd_ = -1;
};

// cellalignd as its unit runs it (daemon/cellalign/service_sandbox.hpp): the sandbox, printed
// once, and a start on `config` that first gives `state_directory` to the service user. Throws.
const cli::ServiceSandbox& unit_sandbox();
void start_as_unit(cli::ChildProcess& daemon, const std::filesystem::path& config, const std::filesystem::path& state_directory,
                   const std::filesystem::path& log);

// A fresh empty directory under the build tree for one test.
std::filesystem::path scratch_directory(const std::string& test_name);

// ---- the simulated cell and its frames ---------------------------------------------------

struct CellFrames {
  SimulatedCell cell;
  std::filesystem::path frames_dir;  // frame_000.png .. frame_023.png, frame_024_no_target.png
  std::filesystem::path cell_file;   // the cell template (session without observations, target)
  std::size_t no_target_frame = 0;   // index of the frame without a target
  KukaPose truth;                    // base_from_workpiece as a KUKA frame
};
// The simulated alignment alone (no frames): what `cellalign cell` simulates. Throws.
const SimulatedCell& paper_cell();
// Renders on first use (under a lock, so parallel tests render it once). Throws.
const CellFrames& paper_cell_frames();

// Errors of a published frame against the truth, at the locating points and overall.
struct FrameError {
  double point_max_mm = 0;
  double point_rms_mm = 0;
  double translation_mm = 0;
  double rotation_deg = 0;
};
FrameError frame_error(const KukaPose& published, const SimulatedCell& cell);

// ---- the PLC ------------------------------------------------------------------------------

struct StateBlock {
  PlcStateRegisters r{};
  std::uint16_t state() const { return r[plc::state_reg::kState]; }
  std::uint16_t ack() const { return r[plc::state_reg::kAckRequestId]; }
  std::uint16_t code() const { return r[plc::state_reg::kResultCode]; }
  std::uint16_t job_number() const { return r[plc::state_reg::kJobNumber]; }
  std::uint16_t images() const { return r[plc::state_reg::kImagesInJob]; }
  std::uint16_t points() const { return r[plc::state_reg::kPointsCovered]; }
  std::uint16_t link_flags() const { return r[plc::state_reg::kLinkFlags]; }
  float f32(std::size_t addr) const;  // ABCD
  KukaPose frame() const;             // registers x..c
  std::uint16_t sequence() const { return r[plc::state_reg::kResultSequence]; }
};

class PlcClient {
 public:
  // Connects (retrying until `timeout`). Throws.
  PlcClient(int port, std::chrono::milliseconds timeout = 10s, int unit_id = 1);
  ~PlcClient();
  PlcClient(const PlcClient&) = delete;
  PlcClient& operator=(const PlcClient&) = delete;

  StateBlock state();
  // Writes command and parameters, then request_id (the handshake of the contract); returns
  // the request_id used. Does not wait.
  std::uint16_t send(PlcCommandCode command, std::uint16_t point = 0, std::uint16_t job = 0);
  std::uint16_t send_raw(std::uint16_t command, std::uint16_t point, std::uint16_t job);
  // Writes the command block 0..3 in one request, request_id included (a cyclic PLC's write).
  void write_block(std::uint16_t command, std::uint16_t request_id, std::uint16_t point, std::uint16_t job);
  // Writes only register 1 (request_id) with this value.
  void write_request_id(std::uint16_t id);
  // Waits until ack == id and the state is not BUSY; returns the state block. Throws on timeout.
  StateBlock wait_ack(std::uint16_t id, std::chrono::milliseconds timeout = 30s);
  // send + wait_ack.
  StateBlock run(PlcCommandCode command, std::uint16_t point = 0, std::uint16_t job = 0,
                 std::chrono::milliseconds timeout = 30s);
  // Waits until the state register equals `state`. Throws on timeout.
  StateBlock wait_state(PlcStateValue state, std::chrono::milliseconds timeout);
  // Polls until the link_flags register satisfies `pred`. Throws on timeout.
  StateBlock wait_flags(const std::function<bool(std::uint16_t)>& pred, std::chrono::milliseconds timeout);

  // The next request_id is this + 1 (a PLC keeps its counter across a daemon restart).
  std::uint16_t last_request_id() const { return request_id_; }
  void set_last_request_id(std::uint16_t id) { request_id_ = id; }

 private:
  modbus_t* ctx_ = nullptr;
  std::uint16_t request_id_ = 0;
};

// ---- a cell the test controls ---------------------------------------------------------------

struct OwnCellOptions {
  std::string camera_address;  // 127.0.0.x, one per test
  nlohmann::json config_patch = nlohmann::json::object();  // merged into the daemon config
  // The robot simulator at SCHED_FIFO (as a controller is hard real-time; its own lateness on a
  // loaded machine would otherwise count as missed answers). Needs the permission.
  bool robot_realtime = false;
  // More arguments of the fake camera (e.g. {"--drop-ratio", "1"}: a camera that never sends).
  std::vector<std::string> camera_args = {};
};

class OwnCell {
 public:
  // Starts fake camera, robot simulator (at the first capture pose) and cellalignd, and waits
  // until the daemon is up with both links. Throws with the log's path.
  OwnCell(const std::string& test_name, OwnCellOptions options);
  ~OwnCell();

  int plc_port() const { return plc_port_; }
  const std::filesystem::path& directory() const { return dir_; }
  std::filesystem::path state_directory() const { return dir_ / "state"; }
  const CellFrames& frames() const { return frames_; }

  // Drives the robot to the reported flange pose of observation k (move_ms) and selects frame k.
  void position(std::size_t observation, int move_ms = 150);
  // Only the robot move (returns once the command is accepted, not on arrival when wait=false).
  void move_robot(std::size_t observation, int move_ms, bool wait);
  void select_frame(std::size_t frame);
  void robot_command(const std::string& line);  // jitter / silent
  // The fake camera: killed (SIGKILL, reaped), started again (same address and frames, `args`
  // instead of OwnCellOptions::camera_args), or told a fault (`fault width 1024`: it answers
  // with the line). Each throws when the camera does not do it.
  void kill_camera();
  void start_camera(const std::vector<std::string>& args = {});
  void camera_fault(const std::string& fault);

  void kill_daemon();     // SIGKILL, reaped
  int stop_daemon();      // SIGTERM (as systemd stops it), reaped; its wait status
  const std::filesystem::path daemon_log() const { return dir_ / "cellalignd.log"; }
  void start_daemon();    // on the same config and state directory; waits until up
  bool daemon_running();
  pid_t daemon_pid() const { return daemon_.pid(); }
  // The robot simulator's statistics (its "stats" JSON line: answers on time, late, timeouts).
  // Throws when it does not answer within 5 s.
  nlohmann::json robot_statistics();

  // The observation indices of point p (0-based) in the simulated session.
  std::vector<std::size_t> observations_of_point(std::size_t point) const;

 private:
  void wait_daemon_up(std::chrono::milliseconds timeout);
  const CellFrames& frames_;
  std::vector<std::string> camera_args_;
  std::string address_;
  std::unique_ptr<AddressLock> lock_;
  std::filesystem::path dir_;
  int plc_port_ = 0;
  cli::ChildProcess camera_, robot_, daemon_;
  std::uint64_t moves_ = 0;
};

// ---- the product's simulated cell -----------------------------------------------------------

class ExternalCell {
 public:
  // `cellalign cell --external-plc --port P --camera-address A --out DIR`; reads its JSON line.
  ExternalCell(const std::string& test_name, const std::string& camera_address);
  ~ExternalCell();
  int plc_port() const { return port_; }
  const nlohmann::json& truth_line() const { return line_; }
  KukaPose truth() const;
  const std::filesystem::path& directory() const { return dir_; }

 private:
  std::string address_;
  std::unique_ptr<AddressLock> lock_;
  std::filesystem::path dir_;
  int port_ = 0;
  nlohmann::json line_;
  cli::ChildProcess cell_;
};

// The job of `cellalign cell`: NEW_JOB, every point `rounds` times (round robin), SOLVE. No
// capture is retried: every code other than OK counts in `refused`.
struct JobRun {
  StateBlock after_solve;
  int refused = 0;
  std::vector<double> capture_ms;
  double solve_ms = 0;
};
JobRun run_whole_job(PlcClient& plc, std::uint16_t job_number, std::size_t points, int rounds,
                     OwnCell* cell = nullptr);

// What the camera link absorbed in the captures of every job under `jobs_directory`
// (daemon::read_capture_retries of each). Hidden retries are faults that happened to recover:
// the e2e tests and the soak require 0.
using daemon::CaptureRetryTotals;
CaptureRetryTotals capture_retries(const std::filesystem::path& jobs_directory);

// Runs a shell command with a timeout already in it; returns exit status and output.
int run_shell(const std::string& command, std::string& output);
bool shell_has(const std::string& probe);

}  // namespace cellalign::e2e
