// The RSI driver over loopback with the real protocol: against the robot simulator in both
// modes, and against faults sent by the test from a raw UDP socket.
#include "cellalign/kuka_rsi/rsi_pose_source.hpp"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <stdlib.h>
#include <sys/wait.h>
#include <sys/socket.h>
#include <unistd.h>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <cmath>
#include <functional>
#include <string>
#include <thread>
#include <vector>

#include "sim_process.hpp"

namespace cellalign::kuka_rsi {
namespace {

using testing::now_ns;
using testing::SimProcess;

constexpr double kPosTolMm = 0.01;    // the simulator prints 4 decimals; a 250 mm tool arm
constexpr double kRotTolDeg = 1e-3;

// Waits up to timeout_ms for pred; the wait is the only timing in these tests.
bool eventually(const std::function<bool()>& pred, int timeout_ms = 3000) {
  const std::int64_t end = now_ns() + static_cast<std::int64_t>(timeout_ms) * 1'000'000;
  while (now_ns() < end) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  return pred();
}

Transform tool() { return transform_from_kuka({12.5, -3.0, 245.0, 0.0, 15.0, 0.0}); }
Transform base() { return transform_from_kuka({1500.0, -400.0, 200.0, 90.0, 0.0, 0.0}); }

RsiOptions options(RsiMode mode) {
  RsiOptions o;
  o.bind_address = "127.0.0.1";
  o.port = 0;
  o.mode = mode;
  o.flange_from_tool = tool();
  o.world_from_base = base();
  return o;
}

Transform expected_base_from_flange(const KukaPose& rist) { return base() * transform_from_kuka(rist) * tool().inverse(); }

void expect_pose(const PoseSample& s, const Transform& expected) {
  EXPECT_NEAR((s.position - expected.translation()).norm(), 0.0, kPosTolMm);
  EXPECT_NEAR(rad_to_deg(rotation_angle_between(s.orientation.toRotationMatrix(), expected.linear())), 0.0, kRotTolDeg);
}

std::string target_of(const RsiPoseSource& rsi) { return "127.0.0.1:" + std::to_string(rsi.bound_port()); }

TEST(RsiLoopback, SendOnlyPosesArriveConvertedWithToolAndBase) {
  PoseStore store;
  RsiPoseSource rsi(options(RsiMode::send_only), store);
  ASSERT_TRUE(rsi.open()) << rsi.status().last_error;
  ASSERT_TRUE(rsi.start());
  EXPECT_EQ(rsi.status().state, LinkState::connecting);
  const KukaPose start{800, 100, 900, 170, -10, 175};
  SimProcess sim({"--target", target_of(rsi), "--start", "800,100,900,170,-10,175", "--eist", "1250.5,-3"});
  ASSERT_TRUE(sim.started());
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(eventually([&] { return store.samples_pushed() >= 10; }));
  auto latest = store.latest();
  ASSERT_TRUE(latest);
  expect_pose(*latest, expected_base_from_flange(start));
  EXPECT_EQ(latest->external_axis_count, 2);
  EXPECT_NEAR(latest->external_axes[0], 1250.5, 1e-9);
  EXPECT_NEAR(latest->external_axes[1], -3.0, 1e-9);
  EXPECT_TRUE(store.fresh(now_ns(), 100));
  EXPECT_EQ(rsi.status().state, LinkState::up);

  // A move: the pose follows and is still at the end.
  ASSERT_TRUE(sim.send("move 900 -50 950 -170 5 -178 200"));
  ASSERT_TRUE(sim.wait_for("arrived 1", 5000));
  ASSERT_TRUE(eventually([&] { return store.stillness(now_ns(), {}).still; }));
  latest = store.latest();
  ASSERT_TRUE(latest);
  expect_pose(*latest, expected_base_from_flange({900, -50, 950, -170, 5, -178}));

  const RsiStatistics st = rsi.statistics();
  EXPECT_EQ(st.answers, 0u);
  EXPECT_EQ(st.malformed, 0u);
  EXPECT_GT(st.accepted, 50u);
  EXPECT_EQ(st.duplicates + st.reordered, 0u);
  const auto json = sim.quit(3000);
  ASSERT_TRUE(json);
  const auto j = nlohmann::json::parse(*json);
  EXPECT_GT(j.at("sent").get<int>(), 50);
  EXPECT_EQ(j.at("arrived").get<int>(), 1);
  rsi.stop();
  EXPECT_EQ(rsi.status().state, LinkState::connecting);  // open, not started
  rsi.close();
  EXPECT_EQ(rsi.status().state, LinkState::closed);
}

TEST(RsiLoopback, AnswerModeEchoesIpocBeforeTheNextCycle) {
  PoseStore store;
  // As in the cell: the receive thread real-time (the shipped config's realtime: true) and the
  // controller hard real-time (the simulator at SCHED_FIFO), where this machine permits it.
  RsiOptions o = options(RsiMode::answer);
  o.realtime = true;
  RsiPoseSource rsi(o, store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  SimProcess sim({"--target", target_of(rsi), "--expect-answers", "--ipoc-start", "4208275520", "--realtime"});
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(eventually([&] { return rsi.statistics().answers >= 250; }, 10000));  // ~1 s
  sim.send("stats");
  const auto line = sim.wait_for("{", 3000);
  ASSERT_TRUE(line);
  const auto j = nlohmann::json::parse(*line);
  const auto sent = j.at("sent").get<double>();
  // Every cycle is either answered in time or a timeout (the last may be in flight), and at
  // least 95 % in time (the controller stops RSI after its Timeout count of late cycles).
  const auto on_time = j.at("answers_on_time").get<double>();
  const auto timeouts = j.at("timeouts").get<double>();
  std::printf("RSI answer mode: %.0f of %.0f cycles answered in time (%.2f %%), receive thread %s\n", on_time, sent,
              100.0 * on_time / sent, rsi.status().realtime ? "SCHED_FIFO" : "not real-time");
  EXPECT_GE(on_time, 0.95 * sent);
  EXPECT_NEAR(on_time + timeouts, sent, 1.0);
  EXPECT_EQ(j.at("ipoc_mismatches").get<int>(), 0);
  EXPECT_EQ(j.at("malformed_answers").get<int>(), 0);
  const RsiStatistics st = rsi.statistics();
  EXPECT_EQ(st.malformed, 0u);
  EXPECT_GE(st.last_ipoc, 4208275520u);
  EXPECT_EQ((st.last_ipoc - 4208275520u) % 4, 0u);
  EXPECT_GE(st.reply_latency.total, 250u);
  EXPECT_EQ(store.latest()->sequence, st.last_ipoc);
}

TEST(RsiLoopback, SilentRobotGoesStaleThenRecoversWithAGap) {
  PoseStore store;
  RsiOptions o = options(RsiMode::answer);
  o.link_timeout_ms = 100;
  RsiPoseSource rsi(o, store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  SimProcess sim({"--target", target_of(rsi), "--expect-answers"});
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(eventually([&] { return rsi.status().state == LinkState::up; }));
  sim.send("silent on");
  ASSERT_TRUE(eventually([&] { return !store.fresh(now_ns(), 50); }));
  ASSERT_TRUE(eventually([&] { return rsi.status().state == LinkState::lost; }));
  EXPECT_FALSE(rsi.status().last_error.empty());
  EXPECT_FALSE(store.stillness(now_ns(), {}).enough_history);
  const std::uint64_t gaps_before = rsi.statistics().ipoc_gaps;
  sim.send("silent off");
  ASSERT_TRUE(eventually([&] { return store.fresh(now_ns(), 50) && rsi.status().state == LinkState::up; }));
  EXPECT_GE(rsi.statistics().ipoc_gaps, gaps_before + 1);  // more only if the simulator skipped cycles
  EXPECT_GT(rsi.statistics().missed_cycles, 10u);
}

TEST(RsiLoopback, JitteringRobotIsNotStill) {
  PoseStore store;
  RsiPoseSource rsi(options(RsiMode::send_only), store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  SimProcess sim({"--target", target_of(rsi)});
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(eventually([&] { return store.stillness(now_ns(), {}).still; }));
  sim.send("jitter 0.2 0.05");
  ASSERT_TRUE(eventually([&] {
    const StillnessReport r = store.stillness(now_ns(), {});
    return r.enough_history && !r.still && r.translation_mm > 0.1;
  }));
  sim.send("jitter 0 0");
  ASSERT_TRUE(eventually([&] { return store.stillness(now_ns(), {}).still; }));
}

TEST(RsiLoopback, TrajectoryAt12MsAndStatisticsOnSigterm) {
  PoseStore store;
  RsiOptions o = options(RsiMode::answer);
  o.cycle_ms = 12;
  RsiPoseSource rsi(o, store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  char path[] = "/tmp/cellalign-rsi-trajectory-XXXXXX";
  const int fd = mkstemp(path);
  ASSERT_GE(fd, 0);
  const std::string trajectory =
      R"([{"x": 700, "y": 0, "z": 900, "a": 180, "b": 0, "c": 180, "move_ms": 150, "dwell_ms": 100},
          {"x": 720, "y": 30, "z": 880, "a": 175, "b": 2, "c": -179, "move_ms": 150}])";
  ASSERT_EQ(::write(fd, trajectory.data(), trajectory.size()), static_cast<ssize_t>(trajectory.size()));
  ::close(fd);
  SimProcess sim({"--target", target_of(rsi), "--cycle-ms", "12", "--expect-answers", "--trajectory", path});
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(sim.wait_for("arrived 1", 5000));
  ASSERT_TRUE(sim.wait_for("arrived 2", 5000));
  ASSERT_TRUE(sim.send("move 1 2 3"));  // bad command: an error line, the simulator carries on
  const auto error = sim.wait_for("error", 3000);
  EXPECT_TRUE(error.has_value());
  ASSERT_TRUE(eventually([&] {
    const auto s = store.latest();
    return s && (s->position - expected_base_from_flange({720, 30, 880, 175, 2, -179}).translation()).norm() < kPosTolMm;
  }));
  expect_pose(*store.latest(), expected_base_from_flange({720, 30, 880, 175, 2, -179}));
  ::unlink(path);
  // SIGTERM: the statistics line, then exit 0.
  ::kill(sim.pid(), SIGTERM);
  const auto json = sim.wait_for("{", 3000);
  ASSERT_TRUE(json);
  const auto j = nlohmann::json::parse(*json);
  const RsiStatistics st = rsi.statistics();
  // IPOC gaps only where the simulator itself skipped cycles (descheduled on a loaded machine).
  EXPECT_LE(st.ipoc_gaps, j.at("overruns").get<std::uint64_t>());
  EXPECT_GT(st.answers, 10u);
  EXPECT_EQ(j.at("cycle_ms").get<int>(), 12);
  EXPECT_EQ(j.at("arrived").get<int>(), 2);
  EXPECT_EQ(j.at("ipoc_mismatches").get<int>(), 0);
  ASSERT_TRUE(sim.wait_exit(3000));
  EXPECT_TRUE(WIFEXITED(sim.exit_status()) && WEXITSTATUS(sim.exit_status()) == 0);
}

// A sensor that never answers while the controller expects answers: the controller counts
// timeouts and stops RSI after --max-late successive ones; the pose then goes stale.
TEST(RsiLoopback, ControllerStopsAfterSuccessiveTimeouts) {
  PoseStore store;
  RsiPoseSource rsi(options(RsiMode::send_only), store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  SimProcess sim({"--target", target_of(rsi), "--expect-answers", "--max-late", "5"});
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(eventually([&] { return rsi.statistics().packets >= 5; }));  // some may be drained
  ASSERT_TRUE(eventually([&] { return rsi.status().state == LinkState::lost; }));
  const auto json = sim.quit(3000);
  ASSERT_TRUE(json);
  const auto j = nlohmann::json::parse(*json);
  EXPECT_TRUE(j.at("stopped_by_timeout").get<bool>());
  EXPECT_EQ(j.at("timeouts").get<int>(), 5);
  EXPECT_EQ(j.at("sent").get<int>(), 5);
  EXPECT_EQ(rsi.statistics().answers, 0u);
}

// A raw UDP peer playing a misbehaving controller.
class RawPeer {
 public:
  // `from`: the source address (any 127.0.0.0/8 address is local on Linux' loopback).
  explicit RawPeer(const char* from = "127.0.0.1") {
    fd_ = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    ::inet_pton(AF_INET, from, &a.sin_addr);
    bound_ = ::bind(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
  }
  bool bound() const { return bound_; }
  ~RawPeer() { ::close(fd_); }
  void send(std::uint16_t port, const std::string& payload) {
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_port = htons(port);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    ::sendto(fd_, payload.data(), payload.size(), 0, reinterpret_cast<sockaddr*>(&a), sizeof a);
  }
  std::optional<std::string> receive(int timeout_ms) {
    pollfd p{fd_, POLLIN, 0};
    if (::poll(&p, 1, timeout_ms) <= 0) return std::nullopt;
    char buf[2048];
    const ssize_t n = ::recv(fd_, buf, sizeof buf, 0);
    if (n < 0) return std::nullopt;
    return std::string(buf, static_cast<std::size_t>(n));
  }

 private:
  int fd_ = -1;
  bool bound_ = false;
};

std::string rob(std::uint64_t ipoc, double x = 500) {
  return "<Rob TYPE=\"KUKA\"><RIst X=\"" + std::to_string(x) +
         "\" Y=\"0\" Z=\"800\" A=\"180\" B=\"0\" C=\"180\"/><Delay D=\"0\"/><IPOC>" + std::to_string(ipoc) +
         "</IPOC></Rob>";
}

class RsiFaults : public ::testing::Test {
 protected:
  void SetUp() override {
    RsiOptions o = options(RsiMode::answer);
    o.receive_buffer_bytes = 4096;
    rsi_ = std::make_unique<RsiPoseSource>(o, store_);
    ASSERT_TRUE(rsi_->open());
    ASSERT_TRUE(rsi_->start());
  }
  // Sends one datagram and waits until the driver has taken it.
  void deliver(const std::string& payload) {
    const std::uint64_t before = rsi_->statistics().packets;
    peer_.send(rsi_->bound_port(), payload);
    ASSERT_TRUE(eventually([&] { return rsi_->statistics().packets > before; }));
    std::this_thread::sleep_for(std::chrono::milliseconds(2));  // let the handler finish
  }
  std::string expect_answer(std::uint64_t ipoc) {
    const auto a = peer_.receive(1000);
    EXPECT_TRUE(a.has_value());
    if (!a) return {};
    EXPECT_NE(a->find("<IPOC>" + std::to_string(ipoc) + "</IPOC>"), std::string::npos) << *a;
    return *a;
  }
  void expect_no_answer() { EXPECT_FALSE(peer_.receive(30).has_value()); }

  PoseStore store_;
  std::unique_ptr<RsiPoseSource> rsi_;
  RawPeer peer_;
};

TEST_F(RsiFaults, EachFaultIsCountedAndTheLinkCarriesOn) {
  for (std::uint64_t ipoc : {100u, 104u, 108u}) {
    deliver(rob(ipoc));
    const std::string a = expect_answer(ipoc);
    EXPECT_EQ(a.rfind("<Sen Type=\"ImFree\">", 0), 0u) << a;
  }
  RsiStatistics st = rsi_->statistics();
  EXPECT_EQ(st.accepted, 3u);
  EXPECT_EQ(st.ipoc_gaps, 0u);

  // Dropped: 112 never comes.
  deliver(rob(116));
  expect_answer(116);
  st = rsi_->statistics();
  EXPECT_EQ(st.ipoc_gaps, 1u);
  EXPECT_EQ(st.missed_cycles, 1u);

  // Duplicated.
  deliver(rob(116));
  expect_no_answer();
  EXPECT_EQ(rsi_->statistics().duplicates, 1u);

  // Reordered: 124 overtakes 120.
  deliver(rob(124));
  expect_answer(124);
  deliver(rob(120));
  expect_no_answer();
  st = rsi_->statistics();
  EXPECT_EQ(st.reordered, 1u);
  EXPECT_EQ(st.ipoc_gaps, 2u);
  EXPECT_EQ(store_.latest()->sequence, 124u);

  // Truncated, oversized, garbled, wrong root, NaN: malformed, unanswered, nothing pushed.
  const std::uint64_t pushed = store_.samples_pushed();
  const std::string good = rob(128);
  deliver(good.substr(0, good.size() / 2));
  expect_no_answer();
  EXPECT_EQ(rsi_->statistics().last_parse_error, RsiParseStatus::not_xml);
  std::string huge = "<Rob TYPE=\"KUKA\">" + std::string(8000, ' ') + good.substr(17);
  deliver(huge);
  expect_no_answer();
  EXPECT_EQ(rsi_->statistics().oversized, 1u);
  EXPECT_EQ(rsi_->statistics().last_parse_error, RsiParseStatus::too_large);
  deliver(std::string("\x00\xff<<Rob>>&&\x01garbage", 20));
  expect_no_answer();
  deliver("<Sen Type=\"ImFree\"><EStr/><IPOC>128</IPOC></Sen>");
  expect_no_answer();
  EXPECT_EQ(rsi_->statistics().last_parse_error, RsiParseStatus::wrong_root);
  deliver("<Rob TYPE=\"KUKA\"><RIst X=\"NaN\" Y=\"0\" Z=\"0\" A=\"0\" B=\"0\" C=\"0\"/><IPOC>128</IPOC></Rob>");
  expect_no_answer();
  EXPECT_EQ(rsi_->statistics().last_parse_error, RsiParseStatus::bad_number);
  st = rsi_->statistics();
  EXPECT_EQ(st.malformed, 5u);
  EXPECT_EQ(store_.samples_pushed(), pushed);
  const PoseLinkStatus status = rsi_->status();
  EXPECT_EQ(status.malformed, 5u);
  EXPECT_NE(status.last_error.find("bad_number"), std::string::npos) << status.last_error;

  // Still working afterwards.
  deliver(rob(128, 510));
  expect_answer(128);
  EXPECT_EQ(store_.latest()->sequence, 128u);
  expect_pose(*store_.latest(), expected_base_from_flange({510, 0, 800, 180, 0, 180}));
  EXPECT_EQ(rsi_->statistics().malformed, 5u);
}

TEST_F(RsiFaults, ControllerRestartResynchronises) {
  deliver(rob(5'000'000));
  expect_answer(5'000'000);
  deliver(rob(1000));  // far back: RSI was restarted
  expect_answer(1000);
  EXPECT_EQ(rsi_->statistics().resyncs, 1u);
  EXPECT_EQ(rsi_->statistics().reordered, 0u);
}

TEST_F(RsiFaults, ABurstIsDrainedToTheNewest) {
  // Stop the thread, queue a burst in the socket, restart: only the newest is acted on.
  rsi_->stop();
  for (std::uint64_t i = 0; i < 10; ++i) peer_.send(rsi_->bound_port(), rob(200 + 4 * i, 600 + static_cast<double>(i)));
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  ASSERT_TRUE(rsi_->start());
  ASSERT_TRUE(eventually([&] { return rsi_->statistics().packets >= 10; }));
  ASSERT_TRUE(eventually([&] { return rsi_->statistics().accepted >= 1; }));
  const RsiStatistics st = rsi_->statistics();
  EXPECT_EQ(st.drained, 9u);
  EXPECT_EQ(st.accepted, 1u);
  EXPECT_EQ(st.unanswered, 9u);
  EXPECT_EQ(store_.latest()->sequence, 236u);
  expect_answer(236);
}

TEST(RsiLifecycle, StopJoinsQuicklyAndOptionsAreChecked) {
  PoseStore store;
  RsiPoseSource rsi(options(RsiMode::answer), store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  EXPECT_TRUE(rsi.realtime_problem().empty());  // not asked for
  EXPECT_FALSE(rsi.status().realtime);
  const std::int64_t t0 = now_ns();
  rsi.stop();
  const double stop_ms = static_cast<double>(now_ns() - t0) * 1e-6;
  EXPECT_LT(stop_ms, 100.0);

  RsiOptions bad = options(RsiMode::answer);
  bad.cycle_ms = 5;
  EXPECT_THROW(RsiPoseSource(bad, store), std::invalid_argument);
  bad = options(RsiMode::answer);
  bad.bind_address = "not-an-address";
  EXPECT_THROW(RsiPoseSource(bad, store), std::invalid_argument);
  bad = options(RsiMode::answer);
  bad.sen_type = "Im\"Free";
  EXPECT_THROW(RsiPoseSource(bad, store), std::invalid_argument);
  bad = options(RsiMode::answer);
  bad.flange_from_tool.linear() *= 2.0;
  EXPECT_THROW(RsiPoseSource(bad, store), std::invalid_argument);
}

TEST(RsiLifecycle, PortInUseIsAnOpenErrorNotACrash) {
  PoseStore store;
  RsiPoseSource first(options(RsiMode::answer), store);
  ASSERT_TRUE(first.open());
  RsiOptions o = options(RsiMode::answer);
  o.port = first.bound_port();
  PoseStore other;
  RsiPoseSource second(o, other);
  EXPECT_FALSE(second.open());
  EXPECT_NE(second.status().last_error.find("bind"), std::string::npos) << second.status().last_error;
  EXPECT_EQ(second.status().state, LinkState::closed);
  EXPECT_FALSE(second.start());
}

TEST(RsiLifecycle, RealtimeIsReportedEitherWay) {
  PoseStore store;
  RsiOptions o = options(RsiMode::answer);
  o.realtime = true;
  o.realtime_priority = 10;
  RsiPoseSource rsi(o, store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  // Granted (root with CAP_SYS_NICE) or a reason: exactly one of the two.
  EXPECT_NE(rsi.status().realtime, !rsi.realtime_problem().empty()) << rsi.realtime_problem();
  rsi.stop();
}

}  // namespace
}  // namespace cellalign::kuka_rsi

namespace cellalign::kuka_rsi {
namespace {

// Poses from anyone but the controller never reach the store: the robot (the simulator, from
// 127.0.0.1) streams while an injector on 127.0.0.2 sends far-ahead IPOCs with another pose.
void expect_injection_refused(RsiOptions o) {
  PoseStore store;
  RsiPoseSource rsi(o, store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());
  SimProcess sim({"--target", target_of(rsi), "--start", "800,100,900,170,-10,175"});
  ASSERT_TRUE(sim.wait_for("ready", 5000));
  ASSERT_TRUE(eventually([&] { return store.samples_pushed() >= 10; }));
  RawPeer injector("127.0.0.2");
  ASSERT_TRUE(injector.bound()) << "cannot bind 127.0.0.2 on this loopback";
  constexpr int kInjected = 200;
  for (int i = 0; i < kInjected; ++i) {
    injector.send(rsi.bound_port(), rob(4'000'000'000ull + 4ull * static_cast<std::uint64_t>(i), 1234.5));
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  ASSERT_TRUE(eventually([&] { return rsi.statistics().foreign >= kInjected; }));
  const std::uint64_t pushed = store.samples_pushed();
  ASSERT_TRUE(eventually([&] { return store.samples_pushed() > pushed + 10; }));  // the robot goes on
  // Every sample in the store is the robot's pose (the injected one is 734 mm away in X).
  const Transform expected = expected_base_from_flange({800, 100, 900, 170, -10, 175});
  std::vector<PoseSample> samples;
  ASSERT_GT(store.samples_between(0, now_ns(), samples), 10u);
  for (const PoseSample& sample : samples) expect_pose(sample, expected);
  const RsiStatistics st = rsi.statistics();
  EXPECT_EQ(st.foreign, static_cast<std::uint64_t>(kInjected));
  EXPECT_EQ(st.resyncs, 0u);
  EXPECT_LT(st.last_ipoc, 4'000'000'000ull);
  sim.quit(3000);
}

TEST(RsiSender, OnlyTheConfiguredControllerIsAccepted) {
  RsiOptions o = options(RsiMode::send_only);
  o.controller_address = "127.0.0.1";
  expect_injection_refused(o);
}

TEST(RsiSender, WithoutAConfiguredAddressTheFirstSenderIsTheController) {
  expect_injection_refused(options(RsiMode::send_only));
}

TEST(RsiSender, AControllerAddressThatIsNotIpv4IsRefused) {
  PoseStore store;
  RsiOptions o = options(RsiMode::send_only);
  o.controller_address = "robot.local";
  EXPECT_THROW(RsiPoseSource(o, store), std::invalid_argument);
}

}  // namespace
}  // namespace cellalign::kuka_rsi
