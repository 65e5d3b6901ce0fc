// The PLC port: the register map of the PLC contract (docs/plc-interface.md), served to the
// PLC by a driver (Modbus TCP). The daemon publishes whole state blocks; the driver calls the
// command handler when the PLC writes a new request_id.
//
// Thread context: start()/stop() from the control thread. publish() from any thread (the new
// block replaces the old one atomically: a read of the state block never mixes two blocks).
// The command handler runs on the driver's thread; it must be quick and not block (queue the
// command and return).
#pragma once

#include <array>
#include <cstdint>
#include <functional>
#include <string>

#include "cellalign/ports/link_state.hpp"
#include "cellalign/ports/plc_register_map.hpp"

namespace cellalign {

using PlcCommandRegisters = std::array<std::uint16_t, kPlcCommandRegisters>;
using PlcStateRegisters = std::array<std::uint16_t, kPlcStateRegisters>;

// The command block as the PLC wrote it, at the moment request_id changed.
struct PlcCommand {
  std::uint16_t command = 0;
  std::uint16_t request_id = 0;
  std::uint16_t point_number = 0;
  std::uint16_t job_number = 0;
  std::uint16_t plc_heartbeat = 0;
  HostTimeNs received_ns = 0;
};

struct PlcServerStatus {
  LinkState state = LinkState::closed;
  std::string description;        // "modbus tcp 127.0.0.1:1502 unit 1"
  int clients = 0;
  std::uint64_t requests = 0;
  std::uint64_t exceptions = 0;   // answered with a Modbus exception
  std::uint64_t refused_connections = 0;  // over the cap or not on the allowlist
  std::uint64_t idle_closed = 0;
  HostTimeNs last_heartbeat_change_ns = 0;  // when the PLC last changed plc_heartbeat
  // Changes every time the link's own thread turns its loop (at least every 100 ms while it
  // runs): the watchdog's proof that the thread is not hung. 0 while no thread runs.
  std::uint64_t loop_turns = 0;
  std::string last_error;
};

class PlcPort {
 public:
  using CommandHandler = std::function<void(const PlcCommand&)>;
  virtual ~PlcPort() = default;
  // Binds and starts serving. False: status().last_error says why (address in use, ...).
  virtual bool start(CommandHandler on_command) noexcept = 0;
  virtual void stop() noexcept = 0;
  virtual void publish(const PlcStateRegisters& state) noexcept = 0;
  virtual PlcStateRegisters published() const noexcept = 0;
  virtual PlcCommandRegisters command_registers() const noexcept = 0;
  virtual PlcServerStatus status() const noexcept = 0;
};

}  // namespace cellalign
