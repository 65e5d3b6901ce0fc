// The alignment report: one self-contained HTML file (no network access when opened, images
// embedded as data: URIs, figures as inline SVG) that shows an operator at a glance whether to
// trust a job's result:
//   - verdict, result frame (matrix and KUKA X Y Z A B C with 1 sigma), predicted error per
//     locating point and point of interest, guidance;
//   - one tile per capture: a crop of the frame around the target with the fitted edge
//     ellipses, the detected centre and the reprojection of the solved point, the residual in
//     px and mm, used or rejected and why (captures refused by the daemon too, from events.jsonl);
//   - an SVG residual chart per observation and an SVG top view of the workpiece points with
//     their uncertainty ellipses;
//   - the inputs (camera, hand-eye and target blocks, calibration metadata when the cell has
//     any, config digest, software version) and the job's command log.
//
// Reads the job directory a daemon job leaves (job_store.hpp): session.json and result.json
// are required; job.json, job_config.json, events.jsonl and the frames are used when present
// (a missing or unreadable frame gives a tile without a crop, with the reason).
//
// Thread context: any thread; no shared state. Cost: one PNG decode (and, when the detection
// report holds no edges, one detector run in a region around the known centre) per capture.
#pragma once

#include <cstddef>
#include <filesystem>
#include <functional>
#include <string>
#include <vector>

namespace cellalign::daemon {

struct ReportOptions {
  std::string software_version;   // shown under Inputs (e.g. CELLALIGN_VERSION); empty: "unknown"
  std::string generated_at;       // shown in the header; empty: the current UTC time
  int tile_px = 200;              // displayed crop size (square), 64..800
  bool redetect_edges = true;     // run the detector on the crop when the report has no ellipse
  std::size_t max_crops = 400;    // captures beyond this get a tile without an image (size bound)
  // Called after each tile with (done, total); for progress output. May be empty.
  std::function<void(std::size_t, std::size_t)> progress;
};

struct AlignmentReport {
  std::string html;
  std::string status;             // result.json "status" ("ok", ...)
  std::string verdict;            // OK | WARN | FAIL | NONE (no solution)
  std::size_t tiles = 0;          // one per capture (accepted and refused)
  std::size_t crops = 0;          // tiles with an embedded image
  std::size_t crops_at_capture = 0;  // of them, drawn from the crop cut at capture (no frame decoded)
  std::size_t used = 0, rejected = 0, refused_captures = 0;
  std::size_t image_bytes = 0;    // embedded image bytes (before base64)
  std::vector<std::string> warnings;  // missing frames, unreadable optional files, ...
};

// Builds the report. Throws std::runtime_error naming the file when session.json or
// result.json cannot be read or parsed (or `job_directory` is not a directory).
AlignmentReport make_alignment_report(const std::filesystem::path& job_directory, const ReportOptions& options);

// The HTML of make_alignment_report. Throws std::runtime_error naming the file.
std::string alignment_report_html(const std::filesystem::path& job_directory, const ReportOptions& options);

// Writes JOBDIR/report.html atomically (temporary file, fsync, rename). Never throws: returns
// "" on success, else the reason (for the daemon's log after a SOLVE).
std::string write_alignment_report(const std::filesystem::path& job_directory, const ReportOptions& options) noexcept;

}  // namespace cellalign::daemon
