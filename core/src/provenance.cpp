// The calibration provenance object (see provenance.hpp).
#include "cellalign/provenance.hpp"

#include "cellalign/session.hpp"

#include <nlohmann/json.hpp>

#include <cctype>
#include <cmath>
#include <cstdio>

namespace cellalign {

namespace {

// Days from 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's days_from_civil).
std::int64_t days_from_civil(std::int64_t y, unsigned m, unsigned d) noexcept {
  y -= m <= 2 ? 1 : 0;
  const std::int64_t era = (y >= 0 ? y : y - 399) / 400;
  const auto yoe = static_cast<unsigned>(y - era * 400);
  const unsigned doy = (153 * (m > 2 ? m - 3 : m + 9) + 2) / 5 + d - 1;
  const unsigned doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
  return era * 146097 + static_cast<std::int64_t>(doe) - 719468;
}

bool leap(std::int64_t y) noexcept { return (y % 4 == 0 && y % 100 != 0) || y % 400 == 0; }

}  // namespace

std::optional<std::int64_t> parse_utc_date(const std::string& t) noexcept {
  // Exactly YYYY-MM-DDTHH:MM:SSZ.
  if (t.size() != 20 || t[4] != '-' || t[7] != '-' || t[10] != 'T' || t[13] != ':' || t[16] != ':' || t[19] != 'Z')
    return std::nullopt;
  for (std::size_t i : {0, 1, 2, 3, 5, 6, 8, 9, 11, 12, 14, 15, 17, 18})
    if (!std::isdigit(static_cast<unsigned char>(t[i]))) return std::nullopt;
  const auto field = [&](std::size_t at, std::size_t n) {
    int v = 0;
    for (std::size_t i = at; i < at + n; ++i) v = v * 10 + (t[i] - '0');
    return v;
  };
  const int y = field(0, 4), mo = field(5, 2), d = field(8, 2), h = field(11, 2), mi = field(14, 2), s = field(17, 2);
  static constexpr int kDays[] = {31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31};
  if (mo < 1 || mo > 12 || d < 1 || h > 23 || mi > 59 || s > 59) return std::nullopt;
  if (d > kDays[mo - 1] + (mo == 2 && leap(y) ? 1 : 0)) return std::nullopt;
  return days_from_civil(y, static_cast<unsigned>(mo), static_cast<unsigned>(d)) * 86400 + std::int64_t{h} * 3600 +
         std::int64_t{mi} * 60 + s;
}

std::string format_utc_date(std::int64_t unix_seconds) {
  // civil_from_days, the inverse of the above.
  const std::int64_t days = (unix_seconds >= 0 ? unix_seconds : unix_seconds - 86399) / 86400;
  const std::int64_t secs = unix_seconds - days * 86400;
  const std::int64_t z = days + 719468;
  const std::int64_t era = (z >= 0 ? z : z - 146096) / 146097;
  const auto doe = static_cast<unsigned>(z - era * 146097);
  const unsigned yoe = (doe - doe / 1460 + doe / 36524 - doe / 146096) / 365;
  const unsigned doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
  const unsigned mp = (5 * doy + 2) / 153;
  const unsigned d = doy - (153 * mp + 2) / 5 + 1;
  const unsigned m = mp < 10 ? mp + 3 : mp - 9;
  const std::int64_t y = static_cast<std::int64_t>(yoe) + era * 400 + (m <= 2 ? 1 : 0);
  char b[96];
  std::snprintf(b, sizeof b, "%04lld-%02u-%02uT%02lld:%02lld:%02lldZ", static_cast<long long>(y), m, d,
                static_cast<long long>(secs / 3600), static_cast<long long>(secs / 60 % 60), static_cast<long long>(secs % 60));
  return b;
}

nlohmann::json provenance_to_json(const CalibrationProvenance& p) {
  nlohmann::json inputs = nlohmann::json::array();
  for (const ProvenanceInput& i : p.inputs) inputs.push_back({{"file", i.file}, {"sha256", i.sha256}});
  return {{"utc_date", p.utc_date}, {"software_version", p.software_version}, {"method", p.method},
          {"rms_px", p.rms_px}, {"inputs", inputs}};
}

CalibrationProvenance parse_provenance(const nlohmann::json& o, const std::string& path) {
  if (!o.is_object()) throw FormatError(path, "expected an object, got " + o.dump());
  CalibrationProvenance p;
  const auto text = [&](const char* key, bool required) -> std::string {
    if (!o.contains(key)) {
      if (required) throw FormatError(path + "." + key, "missing");
      return {};
    }
    if (!o[key].is_string()) throw FormatError(path + "." + key, "expected a string, got " + o[key].dump());
    return o[key].get<std::string>();
  };
  p.utc_date = text("utc_date", true);
  if (!parse_utc_date(p.utc_date))
    throw FormatError(path + ".utc_date", "expected a UTC date YYYY-MM-DDTHH:MM:SSZ, got \"" + p.utc_date + "\"");
  p.software_version = text("software_version", false);
  p.method = text("method", false);
  if (o.contains("rms_px")) {
    if (!o["rms_px"].is_number() || !std::isfinite(o["rms_px"].get<double>()) || o["rms_px"].get<double>() < 0)
      throw FormatError(path + ".rms_px", "expected a number >= 0, got " + o["rms_px"].dump());
    p.rms_px = o["rms_px"].get<double>();
  }
  if (o.contains("inputs")) {
    const nlohmann::json& in = o["inputs"];
    if (!in.is_array()) throw FormatError(path + ".inputs", "expected an array, got " + in.dump());
    for (std::size_t i = 0; i < in.size(); ++i) {
      const std::string at = path + ".inputs[" + std::to_string(i) + "]";
      if (!in[i].is_object() || !in[i].contains("file") || !in[i]["file"].is_string() || !in[i].contains("sha256") ||
          !in[i]["sha256"].is_string())
        throw FormatError(at, "expected {\"file\": string, \"sha256\": string}, got " + in[i].dump());
      const std::string h = in[i]["sha256"].get<std::string>();
      bool hex = h.size() == 64;
      for (char c : h) hex = hex && std::isxdigit(static_cast<unsigned char>(c)) && !std::isupper(static_cast<unsigned char>(c));
      if (!hex) throw FormatError(at + ".sha256", "expected 64 lower-case hex digits, got \"" + h + "\"");
      p.inputs.push_back({in[i]["file"].get<std::string>(), h});
    }
  }
  return p;
}

std::optional<std::int64_t> calibration_age_days(const nlohmann::json& block, std::int64_t now) noexcept {
  try {
    if (!block.is_object() || !block.contains("provenance")) return std::nullopt;
    const nlohmann::json& p = block["provenance"];
    if (!p.is_object() || !p.contains("utc_date") || !p["utc_date"].is_string()) return std::nullopt;
    const std::optional<std::int64_t> t = parse_utc_date(p["utc_date"].get<std::string>());
    if (!t) return std::nullopt;
    const std::int64_t d = now - *t;
    return d >= 0 ? d / 86400 : -((-d + 86399) / 86400);
  } catch (...) {
    return std::nullopt;
  }
}

}  // namespace cellalign
