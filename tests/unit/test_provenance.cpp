// The calibration provenance object: dates in and out, ages, and refusals that name the path.
#include "cellalign/provenance.hpp"
#include "cellalign/session.hpp"

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

namespace cellalign {
namespace {

TEST(Provenance, UtcDatesRoundTripAndRefuseAnythingElse) {
  EXPECT_EQ(parse_utc_date("1970-01-01T00:00:00Z"), 0);
  EXPECT_EQ(parse_utc_date("2000-03-01T00:00:00Z"), 951868800);  // after a leap day of a year divisible by 400
  EXPECT_EQ(parse_utc_date("2026-12-20T05:17:04Z"), 1797743824);
  for (std::int64_t t : {0LL, 951782400LL, 1797743824LL, 4102444799LL, -86401LL})
    EXPECT_EQ(parse_utc_date(format_utc_date(t)), t) << t;
  EXPECT_EQ(format_utc_date(1797743824), "2026-12-20T05:17:04Z");
  for (const char* bad : {"2026-12-20", "2026-12-20T05:17:04", "2026-12-20T05:17:04+01:00", "2026-02-29T00:00:00Z",
                          "2026-13-01T00:00:00Z", "2026-12-20T24:00:00Z", "2026-12-2xT05:17:04Z", ""})
    EXPECT_FALSE(parse_utc_date(bad).has_value()) << bad;
  EXPECT_TRUE(parse_utc_date("2028-02-29T00:00:00Z").has_value());
}

TEST(Provenance, AgeInWholeDaysFromTheBlock) {
  const std::int64_t now = *parse_utc_date("2026-12-20T12:00:00Z");
  nlohmann::json block = {{"fx", 1.0}, {"provenance", {{"utc_date", "2026-11-20T12:00:01Z"}}}};
  EXPECT_EQ(calibration_age_days(block, now), 29);
  block["provenance"]["utc_date"] = "2026-11-20T12:00:00Z";
  EXPECT_EQ(calibration_age_days(block, now), 30);
  block["provenance"]["utc_date"] = "2026-12-21T12:00:00Z";
  EXPECT_EQ(calibration_age_days(block, now), -1);  // dated in the future: a clock to check
  block["provenance"]["utc_date"] = "yesterday";
  EXPECT_FALSE(calibration_age_days(block, now).has_value());
  EXPECT_FALSE(calibration_age_days(nlohmann::json{{"fx", 1.0}}, now).has_value());
  EXPECT_FALSE(calibration_age_days(nlohmann::json::array(), now).has_value());
}

TEST(Provenance, ParsesWhatItWritesAndNamesThePathOfBadValues) {
  CalibrationProvenance p;
  p.utc_date = "2026-12-20T05:17:04Z";
  p.software_version = "cellalign 1.0";
  p.method = "zhang";
  p.rms_px = 0.12;
  p.inputs = {{"a.png", std::string(64, 'a')}};
  const CalibrationProvenance back = parse_provenance(provenance_to_json(p), "camera.provenance");
  EXPECT_EQ(back.utc_date, p.utc_date);
  EXPECT_EQ(back.method, "zhang");
  EXPECT_EQ(back.rms_px, 0.12);
  ASSERT_EQ(back.inputs.size(), 1u);
  EXPECT_EQ(back.inputs[0].sha256, p.inputs[0].sha256);
  const auto path_of = [](nlohmann::json j) {
    try {
      parse_provenance(j, "camera.provenance");
    } catch (const FormatError& e) {
      return e.path();
    }
    return std::string("(accepted)");
  };
  nlohmann::json j = provenance_to_json(p);
  j["utc_date"] = "20 Dec 2026";
  EXPECT_EQ(path_of(j), "camera.provenance.utc_date");
  j = provenance_to_json(p);
  j["inputs"][0]["sha256"] = std::string(64, 'A');
  EXPECT_EQ(path_of(j), "camera.provenance.inputs[0].sha256");
  j = provenance_to_json(p);
  j["rms_px"] = -1;
  EXPECT_EQ(path_of(j), "camera.provenance.rms_px");
  j.erase("utc_date");
  EXPECT_EQ(path_of(j), "camera.provenance.utc_date");
  EXPECT_EQ(path_of(nlohmann::json::array()), "camera.provenance");
}

}  // namespace
}  // namespace cellalign
