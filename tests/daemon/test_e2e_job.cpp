// End to end: a whole alignment job through the PLC registers against `cellalign cell
// --external-plc` (fake GigE camera, robot simulator over RSI, cellalignd, the cell bus that
// positions the robot for each CAPTURE), by a libmodbus client, by mbpoll and by pymodbus.
//
// Tolerances: the solver's measured accuracy on this cell with 24 images is a median
// translation error of 0.70 mm and a point RMS of 0.18 mm (docs/solver.md, bench_solver_accuracy);
// the published frame is float32 (~0.0001 mm at 2000 mm). We demand every locating point within
// 1 mm (5x the median RMS) and the translation within 2 mm (~3x the median), the rotation within
// 0.1 degrees, and the true point errors inside the predicted 3-sigma error.
#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <regex>
#include <sstream>
#include <thread>
#include <vector>

#include "cellalign/register_codec.hpp"
#include "harness.hpp"

namespace cellalign::e2e {
namespace {

constexpr double kPointMaxMm = 1.0;
constexpr double kTranslationMm = 2.0;
constexpr double kRotationDeg = 0.1;

// What every complete job must publish.
void expect_good_result(const StateBlock& s, const KukaPose& truth_line, const SimulatedCell& cell, std::uint16_t images) {
  EXPECT_EQ(s.code(), static_cast<std::uint16_t>(ResultCode::ok)) << to_string(static_cast<ResultCode>(s.code()));
  EXPECT_EQ(s.state(), static_cast<std::uint16_t>(PlcStateValue::ready));
  EXPECT_EQ(s.images(), images);
  EXPECT_EQ(s.points(), 6);
  const KukaPose got = s.frame();
  const FrameError e = frame_error(got, cell);
  EXPECT_LT(e.point_max_mm, kPointMaxMm);
  EXPECT_LT(e.translation_mm, kTranslationMm);
  EXPECT_LT(e.rotation_deg, kRotationDeg);
  // The truth line of the cell says the same frame as the simulation the harness holds.
  const FrameError line_vs_cell = frame_error(truth_line, cell);
  EXPECT_LT(line_vs_cell.point_max_mm, 1e-3);
  const double rms_px = s.f32(plc::state_reg::kRmsPx), predicted = s.f32(plc::state_reg::kPredictedErrorMm);
  EXPECT_GT(rms_px, 0.05);  // robot noise of 0.1 mm is ~3 px at 220 mm: never near zero
  EXPECT_LT(rms_px, 8.0);   // the WARN bar of the default tolerances
  EXPECT_GT(predicted, 0.05);
  EXPECT_LT(predicted, 1.5);  // the cell's warn_predicted_error_mm
  EXPECT_LT(e.point_max_mm, predicted) << "true point error outside the predicted 3 sigma";
  using namespace plc::state_reg;
  EXPECT_EQ(s.r[kUsedObservations] + s.r[kRejectedObservations], images);
  EXPECT_LE(s.r[kRejectedObservations], 2);
  EXPECT_EQ(s.r[kVerdict], static_cast<std::uint16_t>(Verdict::ok));
  EXPECT_GE(s.r[kWorstObservation], 1);
  EXPECT_LE(s.r[kWorstObservation], images);
  std::printf("published %.3f %.3f %.3f %.4f %.4f %.4f; truth %.3f %.3f %.3f %.4f %.4f %.4f\n", got.x, got.y, got.z, got.a,
              got.b, got.c, truth_line.x, truth_line.y, truth_line.z, truth_line.a, truth_line.b, truth_line.c);
  std::printf("errors: points max %.3f rms %.3f mm, translation %.3f mm, rotation %.4f deg; rms %.3f px, predicted %.3f mm\n",
              e.point_max_mm, e.point_rms_mm, e.translation_mm, e.rotation_deg, rms_px, predicted);
}

TEST(E2eJob, LibmodbusClientRunsWholeJobAgainstCellCommand) {
  const SimulatedCell& sim = paper_cell();
  ExternalCell cell("job-libmodbus", "127.0.0.20");
  EXPECT_EQ(cell.truth_line().at("points").get<int>(), 6);
  PlcClient plc(cell.plc_port());
  // The robot-still flag needs its window of samples after start-up: wait for the links.
  constexpr std::uint16_t all = kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh | kLinkRobotStill;
  StateBlock before = plc.state();
  for (int i = 0; i < 50 && (before.link_flags() & all) != all; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    before = plc.state();
  }
  EXPECT_EQ(before.state(), static_cast<std::uint16_t>(PlcStateValue::idle));
  EXPECT_EQ(before.link_flags() & (kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh | kLinkRobotStill),
            kLinkCameraOk | kLinkRobotOk | kLinkPoseFresh | kLinkRobotStill);

  const JobRun run = run_whole_job(plc, 42, 6, 4);
  EXPECT_EQ(run.refused, 0);
  EXPECT_EQ(run.after_solve.job_number(), 42);
  expect_good_result(run.after_solve, cell.truth(), sim, 24);
  EXPECT_EQ(run.after_solve.sequence(), static_cast<std::uint16_t>(before.sequence() + 1));

  // A second SOLVE on the same data: a new result (sequence + 1), the same frame to float precision.
  const StateBlock again = plc.run(PlcCommandCode::solve);
  EXPECT_EQ(again.code(), 0);
  EXPECT_EQ(again.sequence(), static_cast<std::uint16_t>(run.after_solve.sequence() + 1));
  for (std::size_t a = plc::state_reg::kX; a < plc::state_reg::kC + 2; ++a) EXPECT_EQ(again.r[a], run.after_solve.r[a]);

  // The holding mirror (100 + addr) carries the same block.
  // (Read through the same connection; a fresh snapshot, so compare the stable fields.)
  const StateBlock now = plc.state();
  EXPECT_EQ(now.sequence(), again.sequence());

  // The job directory `cellalign cell` names replays to the same result (paths it prints open).
  const std::filesystem::path jobs = cell.truth_line().at("jobs_directory").get<std::string>();
  ASSERT_TRUE(jobs.is_absolute()) << jobs;
  std::vector<std::filesystem::path> dirs;
  for (const auto& e : std::filesystem::directory_iterator(jobs)) dirs.push_back(e.path());
  ASSERT_EQ(dirs.size(), 1u) << jobs;
  std::string out;
  const int status = run_shell("cd / && timeout 300 " + tool("cellalign") + " replay " + dirs.front().string() + " 2>&1", out);
  EXPECT_EQ(status, 0) << out;

  // No capture needed a hidden retry of the camera link.
  const CaptureRetryTotals retries = capture_retries(jobs);
  std::printf("camera link retries over %llu captures: %llu re-triggers, %llu stream rebuilds, %llu resent packets\n",
              static_cast<unsigned long long>(retries.captures), static_cast<unsigned long long>(retries.retriggers),
              static_cast<unsigned long long>(retries.stream_rebuilds), static_cast<unsigned long long>(retries.resent_packets));
  EXPECT_EQ(retries.captures, 24u);
  EXPECT_EQ(retries.retriggers, 0u);
  EXPECT_EQ(retries.stream_rebuilds, 0u);
  EXPECT_EQ(retries.resent_packets, 0u);
}

// ---- mbpoll ---------------------------------------------------------------------------------

class Mbpoll {
 public:
  explicit Mbpoll(int port) : base_("timeout 10 mbpoll -m tcp -a 1 -0 -1 -p " + std::to_string(port) + " ") {}

  void write(int addr, const std::vector<int>& values) {
    std::string cmd = base_ + "-t 4 -r " + std::to_string(addr) + " 127.0.0.1";
    for (const int v : values) cmd += " " + std::to_string(v);
    std::string out;
    if (run_shell(cmd + " 2>&1", out) != 0) throw std::runtime_error("mbpoll write failed: " + out);
  }

  PlcStateRegisters read() {
    std::string out;
    if (run_shell(base_ + "-t 3 -r 0 -c 41 127.0.0.1 2>&1", out) != 0) throw std::runtime_error("mbpoll read failed: " + out);
    PlcStateRegisters r{};
    std::array<bool, kPlcStateRegisters> seen{};
    static const std::regex line(R"(\[(\d+)\]:\s+(-?\d+))");
    for (std::sregex_iterator it(out.begin(), out.end(), line), end; it != end; ++it) {
      const int addr = std::stoi((*it)[1]);
      if (addr < 0 || addr >= kPlcStateRegisters) continue;
      r[static_cast<std::size_t>(addr)] = static_cast<std::uint16_t>(std::stoi((*it)[2]) & 0xFFFF);
      seen[static_cast<std::size_t>(addr)] = true;
    }
    for (bool s : seen)
      if (!s) throw std::runtime_error("mbpoll output lacks registers: " + out);
    return r;
  }

  // The handshake: command and parameters, then a new request_id; poll until acknowledged.
  StateBlock run(int command, int point, int job, std::chrono::seconds timeout) {
    ++id_;
    write(0, {command, 0, point, job});
    write(1, {id_});
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      StateBlock s{read()};
      if (s.ack() == id_ && s.state() != static_cast<std::uint16_t>(PlcStateValue::busy)) return s;
      if (std::chrono::steady_clock::now() > deadline) throw std::runtime_error("mbpoll: no acknowledgement");
      std::this_thread::sleep_for(20ms);
    }
  }

 private:
  std::string base_;
  int id_ = 100;
};

TEST(E2eJob, MbpollRunsWholeJobAgainstCellCommand) {
  if (!shell_has("command -v mbpoll")) GTEST_SKIP() << "mbpoll not installed";
  const SimulatedCell& sim = paper_cell();
  ExternalCell cell("job-mbpoll", "127.0.0.21");
  Mbpoll plc(cell.plc_port());
  StateBlock s = plc.run(1, 0, 77, 10s);
  ASSERT_EQ(s.code(), 0);
  ASSERT_EQ(s.job_number(), 77);
  for (int round = 0; round < 4; ++round)
    for (int p = 1; p <= 6; ++p) {
      s = plc.run(2, p, 0, 20s);
      EXPECT_EQ(s.code(), 0) << "point " << p << " round " << round;
    }
  s = plc.run(3, 0, 0, 60s);
  expect_good_result(s, cell.truth(), sim, 24);
  EXPECT_EQ(s.sequence(), 1);
}

// ---- pymodbus ---------------------------------------------------------------------------------

const char* kPymodbusPlc = R"PY(
import json, struct, sys, time
from pymodbus.client import ModbusTcpClient

c = ModbusTcpClient('127.0.0.1', port=int(sys.argv[1]), timeout=5)
assert c.connect()

def call(f, *a):
    try:
        return f(*a, slave=1)
    except TypeError:
        return f(*a, unit=1)

def state():
    r = call(c.read_input_registers, 0, 41)
    assert not r.isError(), r
    return r.registers

request = [200]
def run(command, point=0, job=0, timeout=60):
    request[0] += 1
    assert not call(c.write_registers, 0, [command, 0, point, job]).isError()
    assert not call(c.write_register, 1, request[0]).isError()
    end = time.time() + timeout
    while time.time() < end:
        s = state()
        if s[1] == request[0] and s[0] != 2:
            return s
        time.sleep(0.01)
    raise SystemExit('no acknowledgement of %d' % request[0])

def f32(s, a):
    return struct.unpack('>f', struct.pack('>HH', s[a], s[a + 1]))[0]

codes = []
s = run(1, job=55)
codes.append(s[2])
for _ in range(4):
    for p in range(1, 7):
        codes.append(run(2, point=p)[2])
s = run(3)
codes.append(s[2])
print(json.dumps({'codes': codes, 'registers': s,
                  'frame': [f32(s, a) for a in (20, 22, 24, 26, 28, 30)]}))
c.close()
)PY";

TEST(E2eJob, PymodbusRunsWholeJobAgainstCellCommand) {
  if (!shell_has("/usr/bin/python3 -c 'from pymodbus.client import ModbusTcpClient'"))
    GTEST_SKIP() << "pymodbus (python3-pymodbus with python3-serial-asyncio) not installed";
  const SimulatedCell& sim = paper_cell();
  ExternalCell cell("job-pymodbus", "127.0.0.22");
  const std::filesystem::path script = cell.directory() / "plc.py";
  std::ofstream(script) << kPymodbusPlc;
  std::string out;
  const int status = run_shell("timeout 120 /usr/bin/python3 " + script.string() + " " + std::to_string(cell.plc_port()) + " 2>&1", out);
  ASSERT_EQ(status, 0) << out;
  const nlohmann::json doc = nlohmann::json::parse(out.substr(out.rfind("{\"codes\"")));
  for (const auto& code : doc.at("codes")) EXPECT_EQ(code.get<int>(), 0);
  StateBlock s;
  const auto regs = doc.at("registers").get<std::vector<int>>();
  ASSERT_EQ(regs.size(), static_cast<std::size_t>(kPlcStateRegisters));
  for (std::size_t i = 0; i < regs.size(); ++i) s.r[i] = static_cast<std::uint16_t>(regs[i]);
  EXPECT_EQ(s.job_number(), 55);
  expect_good_result(s, cell.truth(), sim, 24);
  // Python decoded the floats itself (big-endian words, ABCD): the same numbers as our codec.
  const auto frame = doc.at("frame").get<std::vector<double>>();
  const KukaPose k = s.frame();
  EXPECT_DOUBLE_EQ(frame.at(0), k.x);
  EXPECT_DOUBLE_EQ(frame.at(5), k.c);
}

}  // namespace
}  // namespace cellalign::e2e
