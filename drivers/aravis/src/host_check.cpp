#include "cellalign/aravis/host_check.hpp"

#include <arpa/inet.h>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <ifaddrs.h>
#include <linux/if_ether.h>
#include <net/if.h>
#include <netinet/in.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

namespace cellalign {
namespace {

long read_long(const std::string& path) noexcept {
  std::ifstream in(path);
  long v = -1;
  if (!(in >> v)) return -1;
  return v;
}

// The local interface whose IPv4 subnet holds `address`; empty when none does.
std::string interface_towards(const std::string& address) noexcept {
  in_addr camera{};
  if (::inet_pton(AF_INET, address.c_str(), &camera) != 1) return {};
  ifaddrs* list = nullptr;
  if (::getifaddrs(&list) != 0) return {};
  std::string found;
  for (const ifaddrs* i = list; i != nullptr && found.empty(); i = i->ifa_next) {
    if (i->ifa_addr == nullptr || i->ifa_netmask == nullptr || i->ifa_addr->sa_family != AF_INET) continue;
    const auto a = reinterpret_cast<const sockaddr_in*>(i->ifa_addr)->sin_addr.s_addr;
    const auto m = reinterpret_cast<const sockaddr_in*>(i->ifa_netmask)->sin_addr.s_addr;
    if ((a & m) == (camera.s_addr & m)) found = i->ifa_name;
  }
  ::freeifaddrs(list);
  return found;
}

int mtu_of(const std::string& name) noexcept {
  const int fd = ::socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return -1;
  ifreq req{};
  std::snprintf(req.ifr_name, sizeof req.ifr_name, "%s", name.c_str());
  const int r = ::ioctl(fd, SIOCGIFMTU, &req);
  ::close(fd);
  return r == 0 ? req.ifr_mtu : -1;
}

int bytes_per_pixel(const std::string& format) noexcept { return format == "Mono8" ? 1 : 2; }

}  // namespace

CameraHostReport check_camera_host(const AravisCameraOptions& options) noexcept {
  CameraHostReport r;
  try {
    // The same socket aravis' packet receiver opens: it exists exactly when aravis can use it.
    const int fd = ::socket(AF_PACKET, SOCK_RAW | SOCK_CLOEXEC, htons(ETH_P_IP));
    if (fd >= 0) {
      r.packet_socket = true;
      ::close(fd);
    } else {
      r.packet_socket_error = std::strerror(errno);
    }
    r.rmem_max = read_long("/proc/sys/net/core/rmem_max");
    int w = options.expected_width, h = options.expected_height;
    if (options.region) {
      w = options.region->width;
      h = options.region->height;
    }
    r.frame_bytes = static_cast<std::uint64_t>(w > 0 ? w : 0) * static_cast<std::uint64_t>(h > 0 ? h : 0) *
                    static_cast<std::uint64_t>(bytes_per_pixel(options.pixel_format));
    r.interface = interface_towards(options.camera);
    if (!r.interface.empty()) {
      r.mtu = mtu_of(r.interface);
      r.speed_mbps = static_cast<int>(read_long("/sys/class/net/" + r.interface + "/speed"));
    }
    // Without the packet socket aravis receives through a UDP socket whose buffer the link asks
    // to be two frames; the kernel caps the request at net.core.rmem_max (and doubles it for its
    // per-packet overhead), so a ceiling below one frame loses packets of every burst.
    if (!r.packet_socket && r.rmem_max >= 0 && static_cast<std::uint64_t>(r.rmem_max) < r.frame_bytes)
      r.warnings.push_back("net.core.rmem_max is " + std::to_string(r.rmem_max) + " bytes, below one frame (" +
                           std::to_string(r.frame_bytes) + ") for the UDP receiver: raise it (docs/integrator-guide.md, \"The host\")");
    if (r.mtu > 0 && options.packet_size > 0 && options.packet_size > r.mtu)
      r.warnings.push_back("packet_size " + std::to_string(options.packet_size) + " exceeds the MTU " + std::to_string(r.mtu) +
                           " of " + r.interface + ": the camera's packets would be dropped");
    if (r.mtu > 0 && r.mtu < 8000 && r.interface != "lo")
      r.warnings.push_back("MTU " + std::to_string(r.mtu) + " on " + r.interface +
                           ": jumbo frames (9000) cut the packet count per frame about sixfold");
    if (r.speed_mbps > 0 && r.speed_mbps < 1000)
      r.warnings.push_back(r.interface + " links at " + std::to_string(r.speed_mbps) + " Mb/s: a GigE camera needs 1000");
  } catch (...) {
    r.warnings.push_back("host check incomplete (out of memory)");
  }
  return r;
}

std::string CameraHostReport::line() const {
  std::string s = std::string("camera host check: receiver ") +
                  (packet_socket ? "packet socket (AF_PACKET ring)"
                                 : "UDP socket with a two-frame buffer request (no packet socket: " + packet_socket_error +
                                       "; it needs CAP_NET_RAW and AF_PACKET)") +
                  ", net.core.rmem_max " + (rmem_max < 0 ? std::string("unreadable") : std::to_string(rmem_max)) +
                  ", frame " + std::to_string(frame_bytes) + " bytes";
  if (interface.empty()) {
    s += ", interface towards the camera unknown (not an IPv4 address on a local subnet)";
  } else {
    s += ", interface " + interface + " MTU " + std::to_string(mtu);
    s += speed_mbps > 0 ? ", " + std::to_string(speed_mbps) + " Mb/s" : std::string(", speed not reported");
  }
  return s;
}

}  // namespace cellalign
