#include "cellalign/job.hpp"

#include <cstdio>

#include <algorithm>
#include <cmath>
#include <set>

#include "cellalign/session.hpp"

namespace cellalign {

const char* to_string(JobOperation op) noexcept {
  switch (op) {
    case JobOperation::none: return "none";
    case JobOperation::new_job: return "NEW_JOB";
    case JobOperation::capture: return "CAPTURE";
    case JobOperation::solve: return "SOLVE";
    case JobOperation::abort_job: return "ABORT_JOB";
  }
  return "unknown";
}

Verdict judge_result(const JobResult& r, const Tolerances& t) noexcept {
  // A number that is not finite can never be trusted: FAIL.
  if (!std::isfinite(r.predicted_error_mm) || !std::isfinite(r.rms_px)) return Verdict::fail;
  if (r.predicted_error_mm > t.fail_predicted_error_mm || r.rms_px > t.fail_rms_px ||
      r.rejected_observations >= t.fail_rejected)
    return Verdict::fail;
  if (r.predicted_error_mm > t.warn_predicted_error_mm || r.rms_px > t.warn_rms_px ||
      r.rejected_observations >= t.warn_rejected)
    return Verdict::warn;
  return Verdict::ok;
}

std::vector<std::string> calibration_age_warnings(const CalibrationAges& ages, const Tolerances& t) {
  std::vector<std::string> out;
  if (!(t.max_calibration_age_days > 0)) return out;
  const auto check = [&](const char* what, const std::optional<std::int64_t>& days) {
    char line[200];
    if (!days)
      std::snprintf(line, sizeof line, "%s calibration of unknown age (no provenance date), max_calibration_age_days %g", what,
                    t.max_calibration_age_days);
    else if (static_cast<double>(*days) > t.max_calibration_age_days)
      std::snprintf(line, sizeof line, "%s calibration %lld days old, max_calibration_age_days %g", what, static_cast<long long>(*days),
                    t.max_calibration_age_days);
    else if (*days < 0)
      std::snprintf(line, sizeof line, "%s calibration dated %lld days in the future (check the clock)", what,
                    static_cast<long long>(-*days));
    else
      return;
    out.emplace_back(line);
  };
  check("camera", ages.camera_days);
  check("hand-eye", ages.hand_eye_days);
  return out;
}

JobMachine::JobMachine(JobMachineOptions options) noexcept : options_(options) {}

void JobMachine::answer(std::uint16_t request_id, ResultCode code) noexcept {
  ack_request_id_ = request_id;
  result_code_ = code;
  error_ = code != ResultCode::ok;
}

CommandDecision JobMachine::on_command(const PlcCommand& c) noexcept {
  CommandDecision d;
  auto refuse = [&](ResultCode code, const char* why) {
    d.start = JobOperation::none;
    d.code = code;
    d.detail = why;
    answer(c.request_id, code);
    return d;
  };
  // A command while busy changes nothing but the acknowledgement of that request.
  if (busy()) return refuse(ResultCode::busy, "an operation is running");
  switch (static_cast<PlcCommandCode>(c.command)) {
    case PlcCommandCode::new_job:
      d.start = JobOperation::new_job;
      d.job_number = c.job_number;
      break;
    case PlcCommandCode::capture:
      if (!has_job_) return refuse(ResultCode::no_job, "CAPTURE without a job");
      if (c.point_number == 0 || c.point_number > options_.point_count)
        return refuse(ResultCode::unknown_point, "point_number outside 1..number of configured points");
      if (captures_.size() >= options_.max_captures) return refuse(ResultCode::bad_command, "job holds the maximum number of captures");
      d.start = JobOperation::capture;
      d.point = static_cast<std::size_t>(c.point_number - 1);
      break;
    case PlcCommandCode::solve:
      if (!has_job_) return refuse(ResultCode::no_job, "SOLVE without a job");
      if (captures_.size() < options_.min_observations || points_covered() < options_.min_points)
        return refuse(ResultCode::not_enough_data, "fewer captures or points than a solve needs");
      d.start = JobOperation::solve;
      break;
    case PlcCommandCode::abort_job:
      if (!has_job_) return refuse(ResultCode::no_job, "ABORT_JOB without a job");
      d.start = JobOperation::abort_job;
      break;
    case PlcCommandCode::clear_error:
      answer(c.request_id, ResultCode::ok);
      d.start = JobOperation::none;
      d.code = ResultCode::ok;
      return d;
    case PlcCommandCode::none:
    default:
      return refuse(ResultCode::bad_command, "command value outside the table");
  }
  operation_ = d.start;
  busy_request_id_ = c.request_id;
  return d;
}

void JobMachine::finish_new_job(ResultCode code, std::uint16_t job_number, std::uint32_t job_serial) noexcept {
  if (operation_ != JobOperation::new_job) return;
  if (code == ResultCode::ok) {
    has_job_ = true;
    job_number_ = job_number;
    job_serial_ = job_serial;
    captures_.clear();
    last_pixel_.reset();
    last_quality_ = 0;
    result_.reset();
    result_current_ = false;
  }
  operation_ = JobOperation::none;
  answer(busy_request_id_, code);
}

void JobMachine::finish_capture(ResultCode code, const std::optional<JobCapture>& accepted,
                                std::optional<Eigen::Vector2d> last_pixel, double last_quality) noexcept {
  if (operation_ != JobOperation::capture) return;
  if (code == ResultCode::ok && accepted) {
    captures_.push_back(*accepted);
    result_current_ = false;
  }
  last_pixel_ = last_pixel;
  last_quality_ = last_quality;
  operation_ = JobOperation::none;
  answer(busy_request_id_, code);
}

void JobMachine::finish_solve(ResultCode code, const std::optional<JobResult>& result) noexcept {
  if (operation_ != JobOperation::solve) return;
  if (result) {
    // A result out of tolerance is still published (verdict FAIL) so the operator sees why.
    result_ = result;
    result_current_ = true;
    ++result_sequence_;
  } else {
    result_.reset();
    result_current_ = false;
  }
  operation_ = JobOperation::none;
  answer(busy_request_id_, code);
}

void JobMachine::finish_abort(ResultCode code) noexcept {
  if (operation_ != JobOperation::abort_job) return;
  if (code == ResultCode::ok) {
    has_job_ = false;
    captures_.clear();
    result_.reset();
    result_current_ = false;
    last_pixel_.reset();
  }
  operation_ = JobOperation::none;
  answer(busy_request_id_, code);
}

std::size_t JobMachine::points_covered() const noexcept {
  std::vector<bool> seen(options_.point_count, false);
  std::size_t n = 0;
  for (const JobCapture& c : captures_)
    if (c.point < seen.size() && !seen[c.point]) {
      seen[c.point] = true;
      ++n;
    }
  return n;
}

PlcStateValue JobMachine::state(bool links_ok) const noexcept {
  if (busy()) return PlcStateValue::busy;
  if (error_) return PlcStateValue::error;
  if (!links_ok) return PlcStateValue::fault;
  if (result_ && result_current_) return PlcStateValue::ready;
  return PlcStateValue::idle;
}

PlcStateRegisters JobMachine::registers(std::uint16_t heartbeat, std::uint16_t link_flags, bool links_ok,
                                        WordOrder order) const noexcept {
  using namespace plc::state_reg;
  PlcStateRegisters r{};
  auto u16 = [](std::size_t v) { return static_cast<std::uint16_t>(std::min<std::size_t>(v, 0xFFFF)); };
  r[kState] = static_cast<std::uint16_t>(state(links_ok));
  r[kAckRequestId] = ack_request_id_;
  r[kResultCode] = static_cast<std::uint16_t>(result_code_);
  r[kHeartbeat] = heartbeat;
  r[kJobNumber] = has_job_ ? job_number_ : 0;
  r[kImagesInJob] = u16(captures_.size());
  r[kPointsCovered] = u16(points_covered());
  r[kLinkFlags] = link_flags;
  const float nan = std::nanf("");
  encode_f32(last_pixel_ ? static_cast<float>(last_pixel_->x()) : nan, order, &r[kLastU]);
  encode_f32(last_pixel_ ? static_cast<float>(last_pixel_->y()) : nan, order, &r[kLastV]);
  r[kLastQuality] = static_cast<std::uint16_t>(std::clamp(std::lround(last_quality_ * 1000.0), 0L, 1000L));
  if (result_) {
    const JobResult& x = *result_;
    const KukaPose& k = x.base_from_workpiece_kuka;
    encode_f32(static_cast<float>(k.x), order, &r[kX]);
    encode_f32(static_cast<float>(k.y), order, &r[kY]);
    encode_f32(static_cast<float>(k.z), order, &r[kZ]);
    encode_f32(static_cast<float>(k.a), order, &r[kA]);
    encode_f32(static_cast<float>(k.b), order, &r[kB]);
    encode_f32(static_cast<float>(k.c), order, &r[kC]);
    encode_f32(static_cast<float>(x.rms_px), order, &r[kRmsPx]);
    encode_f32(static_cast<float>(x.predicted_error_mm), order, &r[kPredictedErrorMm]);
    r[kUsedObservations] = x.used_observations;
    r[kRejectedObservations] = x.rejected_observations;
    r[kVerdict] = static_cast<std::uint16_t>(x.verdict);
    r[kWorstObservation] = x.worst_observation;
  }
  r[kResultSequence] = result_sequence_;
  return r;
}

// ---- persistence -------------------------------------------------------------------------

namespace {

using nlohmann::json;

const json& member(const json& j, const char* key, const std::string& path) {
  if (!j.is_object()) throw FormatError(path, "expected an object, got " + j.dump().substr(0, 60));
  const auto it = j.find(key);
  if (it == j.end()) throw FormatError(path.empty() ? key : path + "." + key, "missing");
  return *it;
}

double number(const json& j, const char* key, const std::string& path) {
  const json& v = member(j, key, path);
  if (!v.is_number()) throw FormatError(path + "." + key, "expected a number, got " + v.dump().substr(0, 60));
  return v.get<double>();
}

template <typename T>
T integer(const json& j, const char* key, const std::string& path, T max) {
  const json& v = member(j, key, path);
  if (!v.is_number_unsigned() || v.get<std::uint64_t>() > static_cast<std::uint64_t>(max))
    throw FormatError(path + "." + key, "expected an integer 0.." + std::to_string(max) + ", got " + v.dump().substr(0, 60));
  return static_cast<T>(v.get<std::uint64_t>());
}

std::string text(const json& j, const char* key, const std::string& path) {
  const json& v = member(j, key, path);
  if (!v.is_string()) throw FormatError(path + "." + key, "expected a string, got " + v.dump().substr(0, 60));
  return v.get<std::string>();
}

}  // namespace

json JobMachine::to_json() const {
  json captures = json::array();
  for (const JobCapture& c : captures_) {
    captures.push_back({{"point", c.point},
                        {"base_from_flange", matrix_to_json(c.base_from_flange.matrix())},
                        {"pixel", {c.pixel.x(), c.pixel.y()}},
                        {"quality", c.quality},
                        {"sigma_px", c.sigma_px},
                        {"frame_file", c.frame_file},
                        {"pose_log_file", c.pose_log_file},
                        {"frame_time_ns", c.frame_time_ns},
                        {"frame_id", c.frame_id},
                        {"request_id", c.request_id},
                        {"camera_link",
                         {{"retriggers", c.retriggers}, {"stream_rebuilds", c.stream_rebuilds}, {"resent_packets", c.resent_packets}}},
                        {"detection", c.detection}});
  }
  json j = {{"format", "cellalign.job/1"},
            {"has_job", has_job_},
            {"job_number", job_number_},
            {"job_serial", job_serial_},
            {"ack_request_id", ack_request_id_},
            {"result_code", static_cast<std::uint16_t>(result_code_)},
            {"error", error_},
            {"result_sequence", result_sequence_},
            {"result_current", result_current_},
            {"last_quality", last_quality_},
            {"captures", captures}};
  j["last_pixel"] = last_pixel_ ? json::array({last_pixel_->x(), last_pixel_->y()}) : json(nullptr);
  if (result_) {
    const JobResult& r = *result_;
    const KukaPose& k = r.base_from_workpiece_kuka;
    j["result"] = {{"kuka", {{"x", k.x}, {"y", k.y}, {"z", k.z}, {"a", k.a}, {"b", k.b}, {"c", k.c}}},
                   {"rms_px", r.rms_px},
                   {"predicted_error_mm", r.predicted_error_mm},
                   {"used_observations", r.used_observations},
                   {"rejected_observations", r.rejected_observations},
                   {"worst_observation", r.worst_observation},
                   {"verdict", static_cast<std::uint16_t>(r.verdict)}};
  } else {
    j["result"] = nullptr;
  }
  return j;
}

void JobMachine::restore(const json& j) {
  const std::string p;  // paths start at the document root
  if (text(j, "format", p) != "cellalign.job/1") throw FormatError("format", "expected \"cellalign.job/1\"");
  JobMachine m(options_);
  const json& has_job = member(j, "has_job", p);
  if (!has_job.is_boolean()) throw FormatError("has_job", "expected true or false");
  m.has_job_ = has_job.get<bool>();
  m.job_number_ = integer<std::uint16_t>(j, "job_number", p, 0xFFFF);
  m.job_serial_ = integer<std::uint32_t>(j, "job_serial", p, 0xFFFFFFFFu);
  m.ack_request_id_ = integer<std::uint16_t>(j, "ack_request_id", p, 0xFFFF);
  m.result_code_ = static_cast<ResultCode>(integer<std::uint16_t>(j, "result_code", p, 15));
  const json& error = member(j, "error", p);
  if (!error.is_boolean()) throw FormatError("error", "expected true or false");
  m.error_ = error.get<bool>();
  m.result_sequence_ = integer<std::uint16_t>(j, "result_sequence", p, 0xFFFF);
  const json& current = member(j, "result_current", p);
  if (!current.is_boolean()) throw FormatError("result_current", "expected true or false");
  m.result_current_ = current.get<bool>();
  m.last_quality_ = number(j, "last_quality", p);
  const json& lp = member(j, "last_pixel", p);
  if (lp.is_array() && lp.size() == 2 && lp[0].is_number() && lp[1].is_number())
    m.last_pixel_ = Eigen::Vector2d(lp[0].get<double>(), lp[1].get<double>());
  else if (!lp.is_null())
    throw FormatError("last_pixel", "expected [u, v] or null");
  const json& captures = member(j, "captures", p);
  if (!captures.is_array() || captures.size() > options_.max_captures)
    throw FormatError("captures", "expected an array of at most " + std::to_string(options_.max_captures) + " captures");
  for (std::size_t i = 0; i < captures.size(); ++i) {
    const std::string cp = "captures[" + std::to_string(i) + "]";
    const json& c = captures[i];
    JobCapture x;
    x.point = integer<std::size_t>(c, "point", cp, options_.point_count == 0 ? 0 : options_.point_count - 1);
    const Eigen::Matrix4d m4 = matrix_from_json(member(c, "base_from_flange", cp), cp + ".base_from_flange");
    if (!is_rigid(m4, 1e-6)) throw FormatError(cp + ".base_from_flange", "expected a rigid transform");
    x.base_from_flange.matrix() = m4;
    const json& px = member(c, "pixel", cp);
    if (!px.is_array() || px.size() != 2 || !px[0].is_number() || !px[1].is_number())
      throw FormatError(cp + ".pixel", "expected [u, v]");
    x.pixel = {px[0].get<double>(), px[1].get<double>()};
    x.quality = number(c, "quality", cp);
    x.sigma_px = number(c, "sigma_px", cp);
    x.frame_file = text(c, "frame_file", cp);
    x.pose_log_file = text(c, "pose_log_file", cp);
    const json& ft = member(c, "frame_time_ns", cp);
    if (!ft.is_number_integer()) throw FormatError(cp + ".frame_time_ns", "expected an integer");
    x.frame_time_ns = ft.get<std::int64_t>();
    x.frame_id = integer<std::uint64_t>(c, "frame_id", cp, ~std::uint64_t{0});
    x.request_id = integer<std::uint16_t>(c, "request_id", cp, 0xFFFF);
    x.detection = member(c, "detection", cp);
    // Hidden retries (optional: jobs recorded before they were counted have none).
    if (const auto link = c.find("camera_link"); link != c.end()) {
      if (!link->is_object()) throw FormatError(cp + ".camera_link", "expected an object");
      const std::string link_path = cp + ".camera_link";
      x.retriggers = integer<std::uint64_t>(*link, "retriggers", link_path, 1'000'000);
      x.stream_rebuilds = integer<std::uint64_t>(*link, "stream_rebuilds", link_path, 1'000'000);
      x.resent_packets = integer<std::uint64_t>(*link, "resent_packets", link_path, ~std::uint64_t{0} >> 1);
    }
    m.captures_.push_back(std::move(x));
  }
  const json& r = member(j, "result", p);
  if (!r.is_null()) {
    JobResult x;
    const json& k = member(r, "kuka", "result");
    x.base_from_workpiece_kuka = {number(k, "x", "result.kuka"), number(k, "y", "result.kuka"),
                                  number(k, "z", "result.kuka"), number(k, "a", "result.kuka"),
                                  number(k, "b", "result.kuka"), number(k, "c", "result.kuka")};
    x.rms_px = number(r, "rms_px", "result");
    x.predicted_error_mm = number(r, "predicted_error_mm", "result");
    x.used_observations = integer<std::uint16_t>(r, "used_observations", "result", 0xFFFF);
    x.rejected_observations = integer<std::uint16_t>(r, "rejected_observations", "result", 0xFFFF);
    x.worst_observation = integer<std::uint16_t>(r, "worst_observation", "result", 0xFFFF);
    x.verdict = static_cast<Verdict>(integer<std::uint16_t>(r, "verdict", "result", 3));
    m.result_ = x;
  }
  *this = std::move(m);
}

}  // namespace cellalign
