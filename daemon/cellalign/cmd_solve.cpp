#include "commands.hpp"
#include "files.hpp"

#include "cellalign/detection.hpp"
#include "cellalign/hole_correction.hpp"
#include "cellalign/target_json.hpp"
#include "cellalign/session.hpp"

#include <chrono>
#include <cmath>
#include <filesystem>
#include <cstdio>
#include <iostream>
#include <sstream>

namespace cellalign::cli {

NoiseModel parse_noise(const std::string& text) {
  NoiseModel n;
  double v[3];
  char tail = 0;
  if (std::sscanf(text.c_str(), "%lf,%lf,%lf%c", &v[0], &v[1], &v[2], &tail) != 3 || !(v[0] > 0) || !(v[1] >= 0) ||
      !(v[2] >= 0) || !std::isfinite(v[0] + v[1] + v[2]))
    throw CLI::ValidationError("--noise", "expected px,mm,deg (e.g. 0.1,0.1,0.02), pixel sigma > 0, got '" + text + "'");
  n.pixel_sigma_px = v[0];
  n.robot_position_sigma_mm = v[1];
  n.robot_orientation_sigma_deg = v[2];
  return n;
}

TruthComparison compare_with_truth(const Transform& estimate, const Transform& truth, const SolveProblem& problem) {
  TruthComparison c;
  c.rotation_deg = rad_to_deg(rotation_angle_between(estimate.linear(), truth.linear()));
  c.translation_mm = (estimate.translation() - truth.translation()).norm();
  double sum = 0.0;
  for (const Eigen::Vector3d& p : problem.points) {
    const double e = (estimate * p - truth * p).norm();
    sum += e * e;
    c.point_max_mm = std::max(c.point_max_mm, e);
  }
  c.point_rms_mm = problem.points.empty() ? 0.0 : std::sqrt(sum / static_cast<double>(problem.points.size()));
  return c;
}

namespace {

struct SolveArgs {
  std::string session;
  bool json = false;
  std::string method = "robust";
  std::string noise = "0.1,0.1,0.02";
  std::string truth;
  std::vector<double> poi;
  double trim = 0.0;  // 0: not given (the method's default: paper 0.8, robust off)
  std::string trim_scope = "per-point";
  std::string out;
};

// Runs the detector on every observation that has an image and no pixel (the session contract:
// "with only image the solve runs detection first"). A detected centre becomes the pixel; the
// detector's report goes into the observation's `detection`; a refusal leaves the pixel empty,
// so the solve sets the observation aside with the detector's reason; so does a file that is there
// but does not decode (a damaged frame). An image file that is not there means the session and
// its folder do not belong together: bad input, listed in `missing` ("observations[3].image
// 'f.png': no such file (...)"), one line per image. Throws FormatError for a bad target block.
std::vector<std::string> detect_missing_pixels(Session& session, const std::filesystem::path& session_dir,
                                               std::vector<std::string>& missing) {
  std::vector<std::string> refused(session.observations.size());
  // Missing files first: the session is refused before any frame is detected.
  for (std::size_t k = 0; k < session.observations.size(); ++k) {
    const Observation& o = session.observations[k];
    if (o.pixel || !o.image) continue;
    std::error_code ec;
    const std::filesystem::path file = session_dir / *o.image;
    if (!std::filesystem::is_regular_file(file, ec))
      missing.push_back("observations[" + std::to_string(k) + "].image '" + *o.image + "': " +
                        (ec && ec != std::errc::no_such_file_or_directory ? ec.message() : std::string("no such file")) + " (" +
                        file.string() + ")");
  }
  if (!missing.empty()) return refused;
  const DetectionOptions options = detection_options_from_session(session);
  const auto started = std::chrono::steady_clock::now();
  for (std::size_t k = 0; k < session.observations.size(); ++k) {
    Observation& o = session.observations[k];
    if (o.pixel || !o.image) continue;
    // Progress on stderr once detection has taken more than a second.
    if (std::chrono::steady_clock::now() - started > std::chrono::seconds(1))
      std::cerr << "\rdetecting " << (k + 1) << " of " << session.observations.size() << std::flush;
    const std::filesystem::path file = session_dir / *o.image;
    try {
      const GreyImage image = read_grey_image(file);
      const DetectionReport r = detect_target(image.view(), options);
      if (r.ok()) {
        const Detection& d = r.targets.front();
        o.pixel = d.centre_px;
        o.detection = {{"status", "ok"}, {"centre_px", {d.centre_px.x(), d.centre_px.y()}}, {"sigma_px", d.sigma_px},
                       {"quality", d.quality}, {"perspective_corrected", d.perspective_corrected}};
        if (!d.note.empty()) o.detection["note"] = d.note;
      } else {
        o.detection = {{"status", to_string(r.status)}, {"reason", r.reason}};
        refused[k] = std::string("detection refused: ") + to_string(r.status) + ": " + r.reason;
      }
    } catch (const std::exception& e) {
      // There but damaged: a bad frame, set aside like a refused one.
      o.detection = {{"status", "bad_image"}, {"reason", e.what()}};
      refused[k] = std::string("image unreadable: ") + e.what();
    }
  }
  if (std::chrono::steady_clock::now() - started > std::chrono::seconds(1)) std::cerr << "\n";
  return refused;
}

void print_human(const SolveReport& r, const SolveProblem& problem, std::ostream& os) {
  char line[256];
  const KukaPose& k = r.base_from_workpiece_kuka;
  os << "base_from_workpiece (method " << (r.method == SolveMethod::paper ? "paper" : "robust") << "): " << r.message
     << "\n";
  std::snprintf(line, sizeof line, "  KUKA frame  X %10.3f  Y %10.3f  Z %10.3f mm   A %9.4f  B %9.4f  C %9.4f deg\n", k.x,
                k.y, k.z, k.a, k.b, k.c);
  os << line;
  const Vector6d& s = r.sigma_kuka;
  std::snprintf(line, sizeof line, "  1 sigma      %10.3f    %10.3f    %10.3f        %9.4f    %9.4f    %9.4f\n", s(0),
                s(1), s(2), s(3), s(4), s(5));
  os << line;
  const Eigen::Matrix4d m = r.base_from_workpiece.matrix();
  for (int i = 0; i < 4; ++i) {
    std::snprintf(line, sizeof line, "  [%11.7f %11.7f %11.7f %11.3f]\n", m(i, 0), m(i, 1), m(i, 2), m(i, 3));
    os << line;
  }
  std::snprintf(line, sizeof line, "  chi2/dof %.2f (%d dof)%s%s\n", r.variance_factor, r.dof,
                r.noise_model_consistent ? "" : "  WARNING: residuals larger than the noise model allows",
                r.covariance_inflated ? " (uncertainty scaled up accordingly)" : "");
  os << line;
  os << "  points (predicted error, 3 sigma):\n";
  for (const PointResult& p : r.points) {
    std::snprintf(line, sizeof line, "    %-8s %6.3f mm   %d image(s)\n", p.id.c_str(), p.three_sigma_mm,
                  p.observations_used);
    os << line;
  }
  for (const PointResult& p : r.points_of_interest) {
    std::snprintf(line, sizeof line, "    %-8s %6.3f mm   (point of interest)\n", p.id.c_str(), p.three_sigma_mm);
    os << line;
  }
  os << "  observations:\n";
  for (const ObservationResult& o : r.observations) {
    const std::size_t pi = problem.observations[o.index].point;
    std::snprintf(line, sizeof line, "    #%-3zu %-8s %s  residual %7.3f px  %5.2f sigma  %6.3f mm%s%s\n", o.index,
                  problem.point_ids[pi].c_str(), o.used ? "used    " : "REJECTED", o.residual_norm_px,
                  o.normalized_residual, o.ray_distance_mm, o.used ? "" : "  ", o.rejection.c_str());
    os << line;
  }
  if (r.guidance) {
    std::snprintf(line, sizeof line, "  guidance: image %s once more: predicted error %.3f -> %.3f mm\n",
                  r.guidance->id.c_str(), r.guidance->predicted_error_now_mm, r.guidance->predicted_error_after_mm);
    os << line;
  }
}

int run_solve(const SolveArgs& a) {
  Session session;
  SolveProblem problem;
  const std::filesystem::path dir = std::filesystem::path(a.session).parent_path();
  std::vector<std::string> refused;
  // The solve problem of the session, with the detector's reasons for what it refused. Throws
  // FormatError (solve_problem_from_session).
  const auto problem_of_session = [&] {
    SolveProblem p = solve_problem_from_session(session);
    for (std::size_t k = 0; k < refused.size() && k < p.observations.size(); ++k)
      if (!refused[k].empty()) p.observations[k].set_aside_reason = refused[k];
    return p;
  };
  std::vector<std::string> missing;
  try {
    session = parse_session_text(read_file_bounded(a.session));
    refused = detect_missing_pixels(session, dir, missing);
    problem = problem_of_session();
  } catch (const std::exception& e) {
    std::cerr << "cellalign solve: " << a.session << ": " << e.what() << "\n";
    return kExitBadInput;
  }
  if (!missing.empty()) {
    for (const std::string& m : missing) std::cerr << "cellalign solve: " << a.session << ": " << m << "\n";
    std::cerr << "cellalign solve: " << missing.size() << " image(s) of the session missing: bad input\n";
    return kExitBadInput;
  }
  SolveOptions options;
  options.method = a.method == "paper" ? SolveMethod::paper : SolveMethod::robust;
  try {
    options.noise = parse_noise(a.noise);
  } catch (const CLI::Error& e) {
    std::cerr << "cellalign solve: " << e.what() << "\n";
    return kExitBadInput;
  }
  if (a.trim > 0.0) options.trim_keep_fraction = a.trim;
  options.trim_scope = a.trim_scope == "global" ? SolveOptions::TrimScope::global : SolveOptions::TrimScope::per_point;
  if (a.poi.size() % 3 != 0) {
    std::cerr << "cellalign solve: --poi takes x,y,z triples\n";
    return kExitBadInput;
  }
  for (std::size_t i = 0; i + 2 < a.poi.size(); i += 3) {
    if (!std::isfinite(a.poi[i] + a.poi[i + 1] + a.poi[i + 2])) {
      std::cerr << "cellalign solve: --poi: expected finite x,y,z\n";
      return kExitBadInput;
    }
    options.points_of_interest.emplace_back(a.poi[i], a.poi[i + 1], a.poi[i + 2]);
  }

  SolveReport report = solve_workpiece_pose(problem, options);
  // Drilled holes with surface normals in the session: detect the images again with each
  // capture's plate normal from this first solve, then solve once more (hole_correction.hpp).
  nlohmann::json hole_correction;
  if (report.ok()) {
    try {
      const DetectionOptions detection = detection_options_from_session(session);
      if (hole_correction_applies(session, detection)) {
        const ObservationImage image_of = [&](std::size_t k) -> std::optional<GreyImage> {
          const Observation& o = session.observations[k];
          if (!o.image) return std::nullopt;
          try {
            return read_grey_image(dir / *o.image);
          } catch (const std::exception&) {
            return std::nullopt;  // counted as no_image, named in the result
          }
        };
        HoleCorrectionOptions hc_options;
        hc_options.detection = detection;
        const HoleCorrectionReport hc = correct_hole_centres(session, problem, report.base_from_workpiece, hc_options, image_of);
        hole_correction = hole_correction_to_json(hc);
        if (hc.corrected > 0) {
          problem = problem_of_session();
          report = solve_workpiece_pose(problem, options);
        }
      }
    } catch (const std::exception& e) {
      std::cerr << "cellalign solve: " << a.session << ": " << e.what() << "\n";
      return kExitBadInput;
    }
  }
  std::optional<TruthComparison> cmp;
  if (!a.truth.empty() && report.ok()) {
    try {
      const nlohmann::json truth = parse_json_text(read_file_bounded(a.truth));
      if (!truth.is_object() || !truth.contains("base_from_workpiece"))
        throw FormatError("base_from_workpiece", "missing (expected the truth.json of cellalign simulate)");
      const Eigen::Matrix4d m = matrix_from_json(truth["base_from_workpiece"], "base_from_workpiece");
      cmp = compare_with_truth(report.base_from_workpiece, Transform(m), problem);
    } catch (const std::exception& e) {
      std::cerr << "cellalign solve: " << a.truth << ": " << e.what() << "\n";
      return kExitBadInput;
    }
  }
  if (!report.ok()) {
    std::cerr << "cellalign solve: " << to_string(report.status) << ": " << report.message << "\n";
    return report.status == SolveStatus::invalid_input ? kExitBadInput : kExitSolveFailed;
  }
  nlohmann::json doc = result_to_json(report, problem);
  if (!hole_correction.is_null()) doc["hole_correction"] = hole_correction;
  if (cmp) {
    doc["ground_truth"] = {{"rotation_error_deg", cmp->rotation_deg},
                           {"translation_error_mm", cmp->translation_mm},
                           {"point_rms_error_mm", cmp->point_rms_mm},
                           {"point_max_error_mm", cmp->point_max_mm}};
  }
  if (!a.out.empty()) {
    try {
      write_file_atomic(a.out, doc.dump(2) + "\n");
    } catch (const std::exception& e) {
      std::cerr << "cellalign solve: " << e.what() << "\n";
      return kExitBadInput;
    }
  }
  if (a.json) {
    std::cout << doc.dump(2) << "\n";
  } else {
    print_human(report, problem, std::cout);
    if (!hole_correction.is_null()) {
      char line[200];
      std::snprintf(line, sizeof line,
                    "  hole centres corrected for perspective (plate normals from a first solve): %zu of %zu, largest shift "
                    "%.3f px\n",
                    hole_correction["corrected"].get<std::size_t>(), session.observations.size(),
                    hole_correction["max_shift_px"].get<double>());
      std::cout << line;
    }
    if (cmp) {
      char line[200];
      std::snprintf(line, sizeof line,
                    "  against ground truth: rotation %.4f deg, translation %.3f mm, point error rms %.3f / max %.3f mm "
                    "(predicted 3 sigma %.3f mm)\n",
                    cmp->rotation_deg, cmp->translation_mm, cmp->point_rms_mm, cmp->point_max_mm, report.predicted_error_mm);
      std::cout << line;
    }
  }
  return kExitOk;
}

}  // namespace

void add_solve_command(CLI::App& app, int& exit_code) {
  auto args = std::make_shared<SolveArgs>();
  CLI::App* cmd = app.add_subcommand("solve", "Solve base_from_workpiece from a session file (cellalign.session/1)");
  cmd->add_option("session", args->session, "session file")->required()->check(CLI::ExistingFile);
  cmd->add_flag("--json", args->json, "print the result document (cellalign.result/1) instead of a summary");
  cmd->add_option("--method", args->method, "robust (default) or paper (the paper's pipeline, for comparison)")
      ->check(CLI::IsMember({"robust", "paper"}));
  cmd->add_option("--noise", args->noise,
                  "noise model px,mm,deg: pixel sigma, robot position sigma per axis, orientation sigma per axis")
      ->capture_default_str();
  cmd->add_option("--truth", args->truth, "ground truth of a simulation (truth.json): prints the true error");
  cmd->add_option("--poi", args->poi, "points of interest x,y,z in the workpiece frame (repeatable)")
      ->delimiter(',');
  cmd->add_option("--trim", args->trim, "keep only this fraction by ray distance; 1 = off (default: 0.8 with --method paper, off with robust)")
      ->check(CLI::Range(0.05, 1.0));
  cmd->add_option("--trim-scope", args->trim_scope,
                  "per-point: keep that fraction of each point's images (3 of 4); global: of all images, sorted in one list")
      ->check(CLI::IsMember({"per-point", "global"}))
      ->capture_default_str();
  cmd->add_option("--out", args->out, "also write the result document to this file (atomically)");
  cmd->footer(
      "Example:\n  cellalign solve job/session.json --noise 0.1,0.1,0.02 --json > result.json\n"
      "Exit codes: 0 solved, 1 no trustworthy solution (reason on stderr), 2 bad input.");
  cmd->callback([args, &exit_code] { exit_code = run_solve(*args); });
}

}  // namespace cellalign::cli
