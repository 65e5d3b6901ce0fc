// The receive loop never allocates after start(): this executable interposes malloc and friends
// (glibc's __libc_* underneath) and counts every call in the process while the driver receives,
// answers and rejects datagrams. The test's own thread only sends prepared buffers.
#include "cellalign/kuka_rsi/rsi_pose_source.hpp"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <gtest/gtest.h>

#include <atomic>
#include <cstdlib>
#include <string>
#include <thread>
#include <vector>

namespace {
std::atomic<long> g_allocations{0};
}

// Under ASan or TSan the sanitizer's runtime owns malloc: interposing it as well crashes the
// process before main. There the test skips; the normal build measures the count. gcc says so
// with __SANITIZE_ADDRESS__ / __SANITIZE_THREAD__, clang (CI's ASan tree) with __has_feature.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define CELLALIGN_MALLOC_OWNED_BY_SANITIZER 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define CELLALIGN_MALLOC_OWNED_BY_SANITIZER 1
#endif
#endif
#ifndef CELLALIGN_MALLOC_OWNED_BY_SANITIZER
extern "C" {
void* __libc_malloc(std::size_t);
void* __libc_calloc(std::size_t, std::size_t);
void* __libc_realloc(void*, std::size_t);
void __libc_free(void*);

void* malloc(std::size_t n) noexcept {
  g_allocations.fetch_add(1, std::memory_order_relaxed);
  return __libc_malloc(n);
}
void* calloc(std::size_t n, std::size_t m) noexcept {
  g_allocations.fetch_add(1, std::memory_order_relaxed);
  return __libc_calloc(n, m);
}
void* realloc(void* p, std::size_t n) noexcept {
  g_allocations.fetch_add(1, std::memory_order_relaxed);
  return __libc_realloc(p, n);
}
void free(void* p) noexcept { __libc_free(p); }
}
#endif

namespace cellalign::kuka_rsi {
namespace {

TEST(RsiReceiveLoop, DoesNotAllocate) {
#ifdef CELLALIGN_MALLOC_OWNED_BY_SANITIZER
  GTEST_SKIP() << "built with a sanitizer that owns malloc; the allocation count is measured in the normal build";
#endif
  PoseStore store;
  RsiOptions o;
  o.bind_address = "127.0.0.1";
  o.port = 0;
  o.mode = RsiMode::answer;
  o.receive_buffer_bytes = 4096;
  o.flange_from_tool = transform_from_kuka({0, 0, 200, 0, 10, 0});
  RsiPoseSource rsi(o, store);
  ASSERT_TRUE(rsi.open());
  ASSERT_TRUE(rsi.start());

  const int fd = ::socket(AF_INET, SOCK_DGRAM, 0);
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_port = htons(rsi.bound_port());
  to.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  // Prepared before counting: valid datagrams with increasing IPOC, and every kind of fault.
  std::vector<std::string> datagrams;
  for (int i = 0; i < 200; ++i) {
    datagrams.push_back("<Rob TYPE=\"KUKA\"><RIst X=\"" + std::to_string(500 + i) +
                        ".25\" Y=\"1\" Z=\"800\" A=\"180\" B=\"0\" C=\"180\"/><EIst E1=\"5\" E2=\"6\"/><Delay D=\"0\"/>"
                        "<IPOC>" + std::to_string(1000 + 4 * i) + "</IPOC></Rob>");
    if (i % 20 == 5) datagrams.push_back(datagrams.back().substr(0, 40));           // truncated
    if (i % 20 == 10) datagrams.push_back(std::string(5000, '<'));                  // oversized
    if (i % 20 == 15) datagrams.push_back("<Sen><IPOC>1</IPOC></Sen>");              // wrong root
    if (i % 20 == 16) datagrams.push_back(datagrams.back());                        // duplicate
  }
  std::string many = "<Rob>";
  while (many.size() < 4000) many += "<a/>";
  many += "</Rob>";
  datagrams.push_back(many);  // many nodes
  char reply[512];

  const long before = g_allocations.load();
  for (const std::string& d : datagrams) {
    const std::uint64_t packets = rsi.statistics().packets;  // returns by value, no heap
    ::sendto(fd, d.data(), d.size(), 0, reinterpret_cast<const sockaddr*>(&to), sizeof to);
    for (int spin = 0; spin < 2000 && rsi.statistics().packets == packets; ++spin) ::usleep(100);
    pollfd p{fd, POLLIN, 0};
    if (::poll(&p, 1, 2) > 0) (void)::recv(fd, reply, sizeof reply, 0);
  }
  ::usleep(20000);
  const long during = g_allocations.load() - before;
  const RsiStatistics st = rsi.statistics();
  rsi.stop();
  ::close(fd);

  // The counter is live: this line allocates.
  const std::string probe(100, 'x');
  EXPECT_GT(g_allocations.load() - before, during) << probe.size();
  EXPECT_EQ(during, 0) << "allocations while the driver received " << st.packets << " datagrams";
  EXPECT_EQ(st.packets, datagrams.size());
  EXPECT_EQ(st.accepted, 200u);
  EXPECT_GE(st.malformed, 30u);
  EXPECT_EQ(st.duplicates, 10u);
}

}  // namespace
}  // namespace cellalign::kuka_rsi
