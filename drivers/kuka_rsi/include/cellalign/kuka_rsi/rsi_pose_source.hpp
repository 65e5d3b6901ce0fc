// KUKA RSI (RobotSensorInterface) over UDP: the daemon is the RSI sensor.
//
// The controller sends a <Rob> datagram every IPO cycle (4 ms, or 12 ms); RsiPoseSource receives
// it, reads RIst (the active TOOL's TCP in the active BASE), EIst/EIPos, Delay and IPOC,
// converts RIst to base_from_flange and pushes it into a PoseStore. In answer mode it replies at
// once to the sender with <Sen Type="..."> echoing the IPOC and zero corrections: the daemon
// never commands motion. In send-only mode (ONLYSEND=TRUE on the controller) it never answers.
//
// Thread context: constructor, open(), start(), stop(), close() from the control thread;
// status(), statistics(), bound_port(), realtime_problem() from any thread. The receive thread
// (started by start()) is the store's single writer; it does not allocate after start().
#pragma once

#include <array>
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <thread>

#include "cellalign/geometry.hpp"
#include "cellalign/ports/pose_port.hpp"

namespace cellalign::kuka_rsi {

enum class RsiMode : std::uint8_t {
  send_only,  // ONLYSEND=TRUE: receive only
  answer,     // reply <Sen> with the IPOC to every datagram
};

struct RsiOptions {
  std::string bind_address = "0.0.0.0";  // IPv4 address to bind
  // The robot controller's IPv4 address: the only sender whose datagrams are taken (others are
  // dropped and counted in `foreign`), so nobody else on the network can inject poses. Empty:
  // the first sender after open() is taken as the controller for the socket's life (the
  // daemon warns at start that it is not configured).
  std::string controller_address;
  std::uint16_t port = 49152;            // 0: ephemeral (tests; bound_port() tells)
  RsiMode mode = RsiMode::answer;
  std::string sen_type = "ImFree";       // the Sen Type the controller's RSI config expects
  // RIst is TOOL in BASE: base_from_flange = world_from_base * RIst * inverse(flange_from_tool).
  // "world" is the robot base frame the store's poses are in (ROBROOT when it is WORLD).
  Transform flange_from_tool = Transform::Identity();
  Transform world_from_base = Transform::Identity();
  int cycle_ms = 4;                      // 4 or 12: the controller's IPO cycle
  double link_timeout_ms = 100;          // no valid datagram for this long: link lost
  bool realtime = false;                 // try SCHED_FIFO + mlockall on the receive thread
  int realtime_priority = 80;            // SCHED_FIFO priority (1..99)
  std::size_t receive_buffer_bytes = 4096;  // larger datagrams are rejected as oversized
};

// What parse_rsi_datagram understood of one <Rob> datagram.
struct RsiDatagram {
  std::array<char, 32> type{};   // the root's Type/TYPE attribute, NUL-terminated (may be empty)
  KukaPose rist;                 // RIst X Y Z (mm) A B C (deg)
  std::array<double, 6> external_axes{};  // EIst or EIPos E1..E6
  std::uint8_t external_axis_count = 0;   // 0 when neither element is present
  std::int64_t delay = -1;       // Delay D (late packets the controller counted); -1 when absent
  std::uint64_t ipoc = 0;
};

enum class RsiParseStatus : std::uint8_t {
  ok,
  empty,
  not_xml,        // the XML parser refused it (garbled, truncated)
  wrong_root,     // well-formed, but the root is not <Rob>
  missing_rist,   // no RIst element, or an attribute of it missing
  bad_number,     // a value that is not a finite number in range (NaN, inf, 1e400, text)
  missing_ipoc,   // no IPOC, or not an unsigned integer
  too_large,      // larger than the parser's buffer
  out_of_memory,  // more XML nodes than the parser's arena holds (hostile input)
};
const char* to_string(RsiParseStatus status) noexcept;

// Parses one datagram. Never throws, never allocates (it copies into a thread-local buffer and
// parses in place with pugixml on a fixed arena). Values are range-checked: positions within
// +-1e6 mm, angles and external axes within +-1e6.
RsiParseStatus parse_rsi_datagram(std::string_view text, RsiDatagram& out) noexcept;

// Writes the answer <Sen Type="type"><EStr></EStr><RKorr X="0.0" .../><IPOC>ipoc</IPOC></Sen>
// into out (NUL-terminated). Returns its length, or 0 when it does not fit.
std::size_t format_rsi_answer(std::string_view sen_type, std::uint64_t ipoc, char* out, std::size_t capacity) noexcept;

// Reply latency histogram: datagram received (kernel timestamp) to reply sent. Fixed bins: 2 us
// wide to 1 ms, 50 us wide to 20 ms, then one overflow bin.
struct RsiLatencyHistogram {
  static constexpr std::size_t kFineBins = 500;    // [0, 1 ms) in 2 us
  static constexpr std::size_t kCoarseBins = 380;  // [1, 20 ms) in 50 us
  static constexpr std::size_t kBins = kFineBins + kCoarseBins + 1;
  std::array<std::uint64_t, kBins> counts{};
  std::uint64_t total = 0;
  std::int64_t max_ns = 0;

  static std::size_t bin_of(std::int64_t ns) noexcept;
  static std::int64_t bin_upper_ns(std::size_t bin) noexcept;  // exclusive upper edge
  // Upper edge of the bin holding quantile q (0..1); max_ns for the overflow bin, 0 when empty.
  std::int64_t quantile_ns(double q) const noexcept;
};

struct RsiStatistics {
  std::uint64_t packets = 0;         // datagrams received (including drained, malformed)
  std::uint64_t accepted = 0;        // parsed and pushed into the store
  std::uint64_t malformed = 0;       // parse failures (not_xml, wrong_root, missing fields, ...)
  std::uint64_t oversized = 0;       // larger than the receive buffer (also counted malformed)
  std::uint64_t drained = 0;         // older datagrams skipped because a newer one was queued
  std::uint64_t foreign = 0;         // datagrams from a sender other than the controller, dropped unread
  std::uint64_t duplicates = 0;      // same IPOC as the last accepted
  std::uint64_t reordered = 0;       // older IPOC than the last accepted
  std::uint64_t ipoc_gaps = 0;       // IPOC jumped by more than one cycle
  std::uint64_t missed_cycles = 0;   // cycles missing inside those gaps
  std::uint64_t resyncs = 0;         // IPOC restarted far back (controller restarted RSI)
  std::uint64_t answers = 0;         // replies sent
  std::uint64_t late_answers = 0;    // replies sent later than one cycle after reception
  std::uint64_t unanswered = 0;      // answer mode: datagrams not answered (drained, send error)
  std::uint64_t send_errors = 0;
  std::uint64_t last_ipoc = 0;
  std::int64_t last_delay = -1;      // the controller's Delay in the last datagram
  RsiParseStatus last_parse_error = RsiParseStatus::ok;
  RsiLatencyHistogram reply_latency;
};

class RsiPoseSource final : public PoseSourcePort {
 public:
  // Throws std::invalid_argument naming the option and value for an unusable configuration.
  RsiPoseSource(const RsiOptions& options, PoseStore& store);
  ~RsiPoseSource() override;
  RsiPoseSource(const RsiPoseSource&) = delete;
  RsiPoseSource& operator=(const RsiPoseSource&) = delete;

  bool open() noexcept override;   // creates and binds the socket
  bool start() noexcept override;  // starts the receive thread (realtime when asked and permitted)
  void stop() noexcept override;   // joins it (the thread polls with a 20 ms timeout)
  void close() noexcept override;
  PoseLinkStatus status() const noexcept override;

  RsiStatistics statistics() const noexcept;
  std::uint16_t bound_port() const noexcept;  // after open(); 0 before
  // Empty when realtime was not asked for or was granted; else why not (for the start-up log).
  // Valid once start() has returned.
  std::string realtime_problem() const;

  // base_from_flange for one RIst with this source's tool and base.
  Transform base_from_flange(const KukaPose& rist) const noexcept;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace cellalign::kuka_rsi
