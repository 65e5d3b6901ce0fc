// What this host gives the GigE Vision receive path, checked once at start, before the camera is
// opened: which receiver aravis will use (the packet socket needs CAP_NET_RAW and AF_PACKET; the
// UDP socket is what is left), the kernel's receive-buffer ceiling, and the interface towards the
// camera with its MTU and link speed. The daemon logs the line and each warning; the integrator
// guide ("The host") says what a cell PC needs.
//
// Thread context: any thread; reads /proc and /sys, opens and closes one socket. noexcept.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "cellalign/aravis/aravis_camera.hpp"

namespace cellalign {

struct CameraHostReport {
  bool packet_socket = false;       // aravis can open its AF_PACKET receiver
  std::string packet_socket_error;  // why not, when it cannot
  long rmem_max = -1;               // net.core.rmem_max, bytes (-1 unreadable)
  std::string interface;            // towards the camera; empty when the camera is not an IPv4 address here
  int mtu = -1;
  int speed_mbps = -1;              // /sys/class/net/IF/speed (-1 unknown, as on loopback)
  std::uint64_t frame_bytes = 0;    // one frame of the expected size and format
  std::vector<std::string> warnings;
  std::string line() const;  // one line for the log: what was found and what is used
};

CameraHostReport check_camera_host(const AravisCameraOptions& options) noexcept;

}  // namespace cellalign
