// Persistence of jobs under the state directory, so nothing is lost across a crash or power cut.
//
//   STATE/machine.json                 the job machine (JobMachine::to_json), atomically replaced
//   STATE/jobs/job-000012/             one directory per job (serial 12)
//       session.json                   cellalign.session/1: the cell template + accepted captures
//       job.json                       the machine as of the job's last change (replay reads it)
//       job_config.json                the configuration the job ran with, cell inline
//       result.json                    cellalign.result/1 of the last SOLVE
//       events.jsonl                   one line per command: request, code, figures
//       frames/capture_003.png         every frame grabbed (accepted or refused)
//       poses/capture_003.jsonl        the pose stream around that capture (docs/pose-log.md)
//
// Every file is written through a temporary file, fsync, rename and fsync of the directory:
// after a crash each file is either its old or its new version. The order is frames and poses,
// then session.json, then job.json, then machine.json; the PLC sees the acknowledgement only
// after all of them. Old job directories beyond keep_jobs are removed.
//
// Thread context: the daemon's worker thread only. No method throws: failures are returned as
// a message (disk full, read-only, permissions) that the caller turns into STORAGE_FAILED.
#pragma once

#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>

#include <nlohmann/json.hpp>

#include "cellalign/image.hpp"

namespace cellalign::daemon {

struct StoreResult {
  std::string error;  // empty: done
  bool ok() const noexcept { return error.empty(); }
};

class JobStore {
 public:
  JobStore(std::filesystem::path state_directory, int keep_jobs) noexcept;

  // Creates the directory tree (mode 0750) and checks that it is writable.
  StoreResult open() noexcept;

  const std::filesystem::path& state_directory() const noexcept { return state_directory_; }
  std::filesystem::path job_directory(std::uint32_t serial) const;  // throws std::bad_alloc only

  // The next free job serial (one more than the largest directory found, at least 1).
  std::uint32_t next_serial() const noexcept;

  StoreResult create_job(std::uint32_t serial) noexcept;
  // `relative` is a path inside the job directory, e.g. "frames/capture_003.png".
  StoreResult write_frame_png(std::uint32_t serial, const std::string& relative, const GreyImage& image) noexcept;
  // A crop for the report (crops/...): compressed harder than a frame (it is small and nobody
  // waits for it), its folder made when a job restored from an older version lacks it.
  StoreResult write_crop_png(std::uint32_t serial, const std::string& relative, const GreyImage& image) noexcept;
  StoreResult write_text(std::uint32_t serial, const std::string& relative, std::string_view text) noexcept;
  StoreResult append_event(std::uint32_t serial, const nlohmann::json& event) noexcept;
  // Writes job.json in the job directory (serial != 0) and machine.json in the state directory.
  StoreResult save_machine(std::uint32_t serial, const nlohmann::json& machine) noexcept;
  // The last machine.json, or nullopt with `error` set when there is none (error empty) or it
  // cannot be read or parsed (error says why; the file is kept for inspection).
  std::optional<nlohmann::json> load_machine(std::string& error) const noexcept;

  // Removes the oldest job directories so that at most keep_jobs remain; never `keep_serial`.
  void prune(std::uint32_t keep_serial) noexcept;

 private:
  std::filesystem::path state_directory_;
  int keep_jobs_;
};

// What the camera link absorbed in one job's captures: the "retriggers", "stream_rebuilds" and
// "resent_packets" the daemon records in each CAPTURE event of events.jsonl. Unreadable lines are
// skipped.
struct CaptureRetryTotals {
  std::uint64_t captures = 0;
  std::uint64_t retriggers = 0;
  std::uint64_t stream_rebuilds = 0;
  std::uint64_t resent_packets = 0;
  // Every retry the link absorbed: a fault that happened to recover (the tests require 0).
  std::uint64_t hidden() const noexcept { return retriggers + stream_rebuilds + resent_packets; }
};
CaptureRetryTotals read_capture_retries(const std::filesystem::path& job_directory) noexcept;

// The directory of the newest job under a state directory (the largest serial); empty when
// there is none. Throws std::bad_alloc only.
std::filesystem::path newest_job_directory(const std::filesystem::path& state_directory);

}  // namespace cellalign::daemon
