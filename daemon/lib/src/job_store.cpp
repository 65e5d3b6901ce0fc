#include "cellalign/daemon/job_store.hpp"

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fcntl.h>
#include <fstream>
#include <string>
#include <sys/stat.h>
#include <unistd.h>
#include <vector>

#include "cellalign/daemon/files.hpp"
#include "cellalign/session.hpp"

namespace cellalign::daemon {
namespace fs = std::filesystem;

namespace {

std::string job_dir_name(std::uint32_t serial) {
  char name[32];
  std::snprintf(name, sizeof name, "job-%06u", serial);
  return name;
}

// Serial of a directory named job-NNNNNN, 0 otherwise.
std::uint32_t serial_of(const fs::path& p) {
  const std::string n = p.filename().string();
  if (n.size() < 5 || n.compare(0, 4, "job-") != 0) return 0;
  std::uint64_t v = 0;
  for (std::size_t i = 4; i < n.size(); ++i) {
    if (n[i] < '0' || n[i] > '9') return 0;
    v = v * 10 + static_cast<std::uint64_t>(n[i] - '0');
    if (v > 0xFFFFFFFFull) return 0;
  }
  return static_cast<std::uint32_t>(v);
}

StoreResult make_dir(const fs::path& p) {
  std::error_code ec;
  fs::create_directories(p, ec);
  if (ec) return {p.string() + ": cannot create directory: " + ec.message()};
  // No world access: jobs hold production data.
  if (::chmod(p.c_str(), 0750) != 0) return {p.string() + ": cannot set mode 0750: " + std::strerror(errno)};
  return {};
}

}  // namespace

JobStore::JobStore(fs::path state_directory, int keep_jobs) noexcept
    : state_directory_(std::move(state_directory)), keep_jobs_(std::max(1, keep_jobs)) {}

fs::path JobStore::job_directory(std::uint32_t serial) const { return state_directory_ / "jobs" / job_dir_name(serial); }

StoreResult JobStore::open() noexcept {
  try {
    if (StoreResult r = make_dir(state_directory_); !r.ok()) return r;
    if (StoreResult r = make_dir(state_directory_ / "jobs"); !r.ok()) return r;
    // Prove it is writable now rather than at the first capture.
    const std::string probe = files::try_write_file_atomic(state_directory_ / ".write-test", "ok\n");
    if (!probe.empty()) return {probe};
    std::error_code ec;
    fs::remove(state_directory_ / ".write-test", ec);
    return {};
  } catch (const std::exception& e) {
    return {std::string("state directory: ") + e.what()};
  }
}

CaptureRetryTotals read_capture_retries(const fs::path& job_directory) noexcept {
  CaptureRetryTotals t;
  try {
    std::ifstream in(job_directory / "events.jsonl");
    for (std::string line; std::getline(in, line);) {
      const nlohmann::json e = nlohmann::json::parse(line, nullptr, false);
      if (!e.is_object() || e.value("operation", "") != "CAPTURE") continue;
      ++t.captures;
      t.retriggers += e.value("retriggers", std::uint64_t{0});
      t.stream_rebuilds += e.value("stream_rebuilds", std::uint64_t{0});
      t.resent_packets += e.value("resent_packets", std::uint64_t{0});
    }
  } catch (...) {
    // A line that is not what the daemon writes (a type clash) ends the count there.
  }
  return t;
}

fs::path newest_job_directory(const fs::path& state_directory) {
  const JobStore store(state_directory, 1);
  const std::uint32_t next = store.next_serial();
  return next > 1 ? store.job_directory(next - 1) : fs::path();
}

std::uint32_t JobStore::next_serial() const noexcept {
  std::uint32_t max = 0;
  std::error_code ec;
  for (fs::directory_iterator it(state_directory_ / "jobs", ec), end; !ec && it != end; it.increment(ec))
    max = std::max(max, serial_of(it->path()));
  return max == 0xFFFFFFFFu ? 1 : max + 1;
}

StoreResult JobStore::create_job(std::uint32_t serial) noexcept {
  try {
    const fs::path dir = job_directory(serial);
    for (const fs::path& p : {dir, dir / "frames", dir / "poses", dir / "crops"})
      if (StoreResult r = make_dir(p); !r.ok()) return r;
    return {};
  } catch (const std::exception& e) {
    return {std::string("create job: ") + e.what()};
  }
}

StoreResult JobStore::write_frame_png(std::uint32_t serial, const std::string& relative, const GreyImage& image) noexcept {
  try {
    // Compression 1: a few tens of ms for 3.5 MB, since it sits between CAPTURE and its ack.
    const std::vector<std::uint8_t> png = files::encode_grey_png(image, 1);
    return {files::try_write_file_atomic(job_directory(serial) / relative,
                                         std::string_view(reinterpret_cast<const char*>(png.data()), png.size()))};
  } catch (const std::exception& e) {
    return {relative + ": " + e.what()};
  }
}

StoreResult JobStore::write_crop_png(std::uint32_t serial, const std::string& relative, const GreyImage& image) noexcept {
  try {
    const fs::path job = job_directory(serial);
    const fs::path p = job / relative;
    // Only inside a job that still exists: a crop queued behind a prune must not recreate it.
    std::error_code ec;
    if (!fs::is_directory(job, ec)) return {job.string() + ": the job directory is gone"};
    if (!fs::is_directory(p.parent_path(), ec)) {
      fs::create_directory(p.parent_path(), ec);
      if (ec) return {p.parent_path().string() + ": cannot create directory: " + ec.message()};
      ::chmod(p.parent_path().c_str(), 0750);
    }
    const std::vector<std::uint8_t> png = files::encode_grey_png(image, 6);
    return {files::try_write_file_atomic(p, std::string_view(reinterpret_cast<const char*>(png.data()), png.size()))};
  } catch (const std::exception& e) {
    return {relative + ": " + e.what()};
  }
}

StoreResult JobStore::write_text(std::uint32_t serial, const std::string& relative, std::string_view text) noexcept {
  try {
    return {files::try_write_file_atomic(job_directory(serial) / relative, text)};
  } catch (const std::exception& e) {
    return {relative + ": " + e.what()};
  }
}

StoreResult JobStore::append_event(std::uint32_t serial, const nlohmann::json& event) noexcept {
  try {
    const fs::path p = job_directory(serial) / "events.jsonl";
    const std::string line = event.dump() + "\n";
    const int fd = ::open(p.c_str(), O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0640);
    if (fd < 0) return {p.string() + ": cannot open: " + std::strerror(errno)};
    std::size_t done = 0;
    while (done < line.size()) {
      const ssize_t n = ::write(fd, line.data() + done, line.size() - done);
      if (n < 0 && errno == EINTR) continue;
      if (n < 0) {
        const int error = errno;
        ::close(fd);
        return {p.string() + ": write failed: " + std::strerror(error)};
      }
      done += static_cast<std::size_t>(n);
    }
    const int synced = ::fdatasync(fd);
    const int error = errno;
    ::close(fd);
    if (synced != 0) return {p.string() + ": fdatasync failed: " + std::strerror(error)};
    return {};
  } catch (const std::exception& e) {
    return {std::string("event log: ") + e.what()};
  }
}

StoreResult JobStore::save_machine(std::uint32_t serial, const nlohmann::json& machine) noexcept {
  try {
    const std::string text = machine.dump(1);
    if (serial != 0) {
      const std::string e = files::try_write_file_atomic(job_directory(serial) / "job.json", text);
      if (!e.empty()) return {e};
    }
    return {files::try_write_file_atomic(state_directory_ / "machine.json", text)};
  } catch (const std::exception& e) {
    return {std::string("machine state: ") + e.what()};
  }
}

std::optional<nlohmann::json> JobStore::load_machine(std::string& error) const noexcept {
  error.clear();
  try {
    const fs::path p = state_directory_ / "machine.json";
    std::error_code ec;
    if (!fs::exists(p, ec)) return std::nullopt;
    return parse_json_text(files::read_file_bounded(p, 64u << 20));
  } catch (const std::exception& e) {
    error = std::string("machine.json: ") + e.what();
    return std::nullopt;
  }
}

void JobStore::prune(std::uint32_t keep_serial) noexcept {
  try {
    std::vector<std::uint32_t> serials;
    std::error_code ec;
    for (fs::directory_iterator it(state_directory_ / "jobs", ec), end; !ec && it != end; it.increment(ec))
      if (const std::uint32_t s = serial_of(it->path()); s != 0) serials.push_back(s);
    std::sort(serials.begin(), serials.end());
    std::size_t excess = serials.size() > static_cast<std::size_t>(keep_jobs_) ? serials.size() - static_cast<std::size_t>(keep_jobs_) : 0;
    for (std::size_t i = 0; i < serials.size() && excess > 0; ++i) {
      if (serials[i] == keep_serial) continue;
      fs::remove_all(job_directory(serials[i]), ec);
      --excess;
    }
  } catch (...) {
    // Pruning is housekeeping: a failure leaves an extra directory, never loses the current job.
  }
}

}  // namespace cellalign::daemon
