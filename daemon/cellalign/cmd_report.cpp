// cellalign report JOBDIR: the self-contained HTML alignment report of a job directory
// (daemon/lib report.hpp), written atomically to JOBDIR/report.html or --out.
#include "commands.hpp"
#include "files.hpp"

#include "cellalign/daemon/report.hpp"

#include <nlohmann/json.hpp>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <memory>

namespace cellalign::cli {
namespace {

struct ReportArgs {
  std::string job;
  std::string out;
  bool json = false;
  int tile_px = 200;
};

int run_report(const ReportArgs& a) {
  const std::filesystem::path job(a.job);
  const std::filesystem::path out = a.out.empty() ? job / "report.html" : std::filesystem::path(a.out);
  daemon::ReportOptions options;
  options.software_version = CELLALIGN_VERSION;
  options.tile_px = a.tile_px;
  // Progress on stderr only when the report takes longer than a second (many captures).
  const auto t0 = std::chrono::steady_clock::now();
  auto last = t0;
  bool printed = false;
  options.progress = [&](std::size_t done, std::size_t total) {
    const auto now = std::chrono::steady_clock::now();
    if (now - t0 < std::chrono::seconds(1) || (now - last < std::chrono::milliseconds(250) && done < total)) return;
    last = now;
    printed = true;
    std::fprintf(stderr, "\rcellalign report: capture %zu of %zu", done, total);
    std::fflush(stderr);
  };
  daemon::AlignmentReport report;
  try {
    report = daemon::make_alignment_report(job, options);
  } catch (const std::exception& e) {
    if (printed) std::fprintf(stderr, "\n");
    std::cerr << "cellalign report: " << e.what() << "\n";
    return kExitBadInput;
  }
  if (printed) std::fprintf(stderr, "\n");
  if (const std::string error = files::try_write_file_atomic(out, report.html); !error.empty()) {
    std::cerr << "cellalign report: " << error << "\n";
    return kExitBadInput;
  }
  for (const std::string& w : report.warnings) std::cerr << "cellalign report: note: " << w << "\n";
  const bool trustworthy = report.status == "ok" && report.verdict != "FAIL" && report.verdict != "NONE";
  if (a.json) {
    const nlohmann::json j = {{"report", out.string()},
                              {"bytes", report.html.size()},
                              {"image_bytes", report.image_bytes},
                              {"status", report.status},
                              {"verdict", report.verdict},
                              {"tiles", report.tiles},
                              {"crops", report.crops},
                              {"crops_at_capture", report.crops_at_capture},
                              {"used", report.used},
                              {"rejected", report.rejected},
                              {"refused_captures", report.refused_captures},
                              {"warnings", report.warnings}};
    std::cout << j.dump(2) << "\n";
  } else {
    std::printf("%s: %.1f kB (%.1f kB images), verdict %s, %zu captures (%zu used, %zu rejected, %zu refused), %zu crops (%zu cut at capture)\n",
                out.c_str(), static_cast<double>(report.html.size()) / 1024.0, static_cast<double>(report.image_bytes) / 1024.0,
                report.verdict.c_str(), report.tiles, report.used, report.rejected, report.refused_captures, report.crops,
                report.crops_at_capture);
  }
  return trustworthy ? kExitOk : kExitSolveFailed;
}

}  // namespace

void add_report_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<ReportArgs>();
  CLI::App* cmd = app.add_subcommand("report", "Write the self-contained HTML alignment report of a job directory");
  cmd->add_option("job", args->job, "job directory (session.json, result.json; frames/, job.json, events.jsonl when present)")
      ->required()
      ->check(CLI::ExistingDirectory);
  cmd->add_option("--out", args->out, "output file (default JOBDIR/report.html), written atomically");
  cmd->add_flag("--json", args->json, "print a JSON summary (file, size, verdict, tiles) instead of one line");
  cmd->add_option("--tile-px", args->tile_px, "displayed size of each capture's crop, px")
      ->check(CLI::Range(64, 800))
      ->capture_default_str();
  cmd->footer(
      "Example:\n  cellalign report /var/lib/cellalign/jobs/job-000012 --out /tmp/job12.html\n"
      "Exit codes: 0 report written, result trustworthy (verdict OK or WARN); 1 report written, but the job has no\n"
      "trustworthy solution (no solution or verdict FAIL); 2 bad input (job directory, session.json or result.json\n"
      "unreadable) or the report could not be written.");
  cmd->callback([args, &exit_code] { exit_code = run_report(*args); });
}

}  // namespace cellalign::cli
