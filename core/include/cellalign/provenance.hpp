// Where a calibration block came from: the optional `provenance` object inside the session's
// `camera` and `hand_eye` blocks (an extension of the session contract, docs/session-format.md).
// `cellalign calibrate` writes it; cellalignd reads its date for the calibration's age.
#pragma once

#include <nlohmann/json_fwd.hpp>

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

namespace cellalign {

struct ProvenanceInput {
  std::string file;
  std::string sha256;  // 64 lower-case hex digits
};

struct CalibrationProvenance {
  std::string utc_date;  // "2026-12-20T05:17:04Z"
  std::string software_version;
  std::string method;  // e.g. "zhang", "plate", "ax_xb"
  double rms_px = 0.0;
  std::vector<ProvenanceInput> inputs;
};

// Throws only bad_alloc.
nlohmann::json provenance_to_json(const CalibrationProvenance& provenance);

// `path` names the object in messages ("camera.provenance"). Throws FormatError naming the path,
// the value and what was expected.
CalibrationProvenance parse_provenance(const nlohmann::json& object, const std::string& path);

// Seconds since the Unix epoch of "YYYY-MM-DDTHH:MM:SSZ" (UTC; nothing else is accepted), or
// nullopt. Never throws.
std::optional<std::int64_t> parse_utc_date(const std::string& text) noexcept;

// "YYYY-MM-DDTHH:MM:SSZ" of seconds since the epoch. Throws only bad_alloc.
std::string format_utc_date(std::int64_t unix_seconds);

// Whole days from the calibration's date to `now_unix_seconds` (negative when dated in the
// future), or nullopt when the block has no provenance or no valid date. Never throws.
std::optional<std::int64_t> calibration_age_days(const nlohmann::json& block, std::int64_t now_unix_seconds) noexcept;

}  // namespace cellalign
