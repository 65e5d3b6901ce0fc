// The daemon's configuration: the shipped example is valid (for the reader and for the JSON
// schema), and every kind of mistake is refused with the file, the JSON path and the value.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <unistd.h>
#include <vector>

#include "cellalign/daemon/config.hpp"

namespace cellalign::daemon {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

const fs::path kConfigDir = fs::path(CELLALIGN_TEST_DATA) / ".." / ".." / "config";

json example() {
  std::ifstream in(kConfigDir / "cellalign.example.json");
  std::stringstream s;
  s << in.rdbuf();
  json j = json::parse(s.str());
  // Inline the cell so the document stands on its own wherever the test writes it.
  std::ifstream cin(kConfigDir / "cell.example.json");
  std::stringstream c;
  c << cin.rdbuf();
  j.erase("cell_file");
  j["cell"] = json::parse(c.str());
  return j;
}

// The ConfigError of a document, or an empty path when it was accepted.
std::string error_path(const json& doc, std::string* message = nullptr) {
  try {
    parse_config(doc.dump(), "/etc/cellalign/test.json");
    return "";
  } catch (const ConfigError& e) {
    if (message) *message = e.what();
    return e.path().empty() ? "<root>" : e.path();
  }
}

TEST(Config, ShippedExampleIsValid) {
  const DaemonConfig c = load_config(kConfigDir / "cellalign.example.json");
  EXPECT_EQ(c.cell.points.size(), 6u);
  EXPECT_EQ(c.camera.driver, "aravis");
  EXPECT_EQ(c.robot.driver, "rsi");
  // The shipped unit does not expose the PLC port on every interface.
  EXPECT_NE(c.plc.bind_address, "0.0.0.0");
  EXPECT_EQ(c.plc.port, 1502);
  EXPECT_EQ(c.plc.float_word_order, WordOrder::abcd);
  EXPECT_EQ(c.storage.state_directory, fs::path("/var/lib/cellalign"));
  EXPECT_EQ(c.solver.points_of_interest.size(), 1u);
  EXPECT_EQ(c.digest.size(), 16u);
}

TEST(Config, ShippedExampleMatchesTheSchema) {
  if (std::system("/usr/bin/python3 -c 'import jsonschema' 2>/dev/null") != 0) GTEST_SKIP() << "python3-jsonschema absent";
  const std::string cmd = "/usr/bin/python3 -c \"import json,jsonschema; s=json.load(open('" +
                          (kConfigDir / "cellalign.schema.json").string() +
                          "')); jsonschema.Draft202012Validator.check_schema(s); jsonschema.validate(json.load(open('" +
                          (kConfigDir / "cellalign.example.json").string() + "')), s)\"";
  EXPECT_EQ(std::system(cmd.c_str()), 0);
}

TEST(Config, MistakesNameFilePathAndValue) {
  std::string message;
  json j = example();
  j["plc"]["port"] = 70000;
  EXPECT_EQ(error_path(j, &message), "plc.port");
  EXPECT_NE(message.find("/etc/cellalign/test.json"), std::string::npos);
  EXPECT_NE(message.find("70000"), std::string::npos);

  j = example();
  j["plc"]["float_word_order"] = "BADC";
  EXPECT_EQ(error_path(j, &message), "plc.float_word_order");
  EXPECT_NE(message.find("BADC"), std::string::npos);

  j = example();
  j["robot_link"]["stillness"]["window_ms"] = "long";
  EXPECT_EQ(error_path(j), "robot_link.stillness.window_ms");

  j = example();
  j["robot_link"]["flange_from_tool"].erase("c");
  EXPECT_EQ(error_path(j), "robot_link.flange_from_tool.c");

  j = example();
  j["cell"]["camera"]["fx"] = -1;
  EXPECT_EQ(error_path(j), "cell.camera.fx");

  j = example();
  j["cell"]["locating_points"] = json::array();
  EXPECT_EQ(error_path(j), "cell.locating_points");

  j = example();
  j["cell"]["target"]["kind"] = "square";
  EXPECT_EQ(error_path(j), "cell.target.kind");

  j = example();
  j["tolerances"]["fail_predicted_error_mm"] = 0.1;  // below warn
  EXPECT_EQ(error_path(j), "tolerances.fail_predicted_error_mm");

  j = example();
  j["solver"]["noise"]["pixel_sigma_px"] = 0;
  EXPECT_EQ(error_path(j), "solver.noise.pixel_sigma_px");

  j = example();
  j["storage"]["keep_jobs"] = 1.5;
  EXPECT_EQ(error_path(j), "storage.keep_jobs");

  j = example();
  j["colour"] = "blue";
  EXPECT_EQ(error_path(j), "colour");

  j = example();
  j["format"] = "cellalign.config/2";
  EXPECT_EQ(error_path(j), "format");

  j = example();
  j.erase("camera_link");
  EXPECT_EQ(error_path(j), "camera_link");

  j = example();
  j["cell_file"] = "cell.json";  // both cell and cell_file
  EXPECT_EQ(error_path(j), "cell");

  j = example();
  j["tolerances"]["max_calibration_age_days"] = -3;
  EXPECT_EQ(error_path(j), "tolerances.max_calibration_age_days");

  j = example();
  j["cell"]["camera"]["provenance"] = {{"utc_date", "last Tuesday"}};
  EXPECT_EQ(error_path(j, &message), "cell.camera.provenance.utc_date");
  EXPECT_NE(message.find("last Tuesday"), std::string::npos);
}

// The cell's provenance dates are read once, at load; a cell without them has none.
TEST(Config, CalibrationDatesFromTheCellsProvenance) {
  json j = example();
  EXPECT_FALSE(parse_config(j.dump(), "/etc/cellalign/test.json").camera_calibrated_utc.has_value());
  j["cell"]["camera"]["provenance"] = {{"utc_date", "2026-12-01T08:00:00Z"}, {"method", "zhang"}};
  j["tolerances"]["max_calibration_age_days"] = 30;
  const DaemonConfig c = parse_config(j.dump(), "/etc/cellalign/test.json");
  EXPECT_EQ(c.camera_calibrated_utc, 1796112000);
  EXPECT_FALSE(c.hand_eye_calibrated_utc.has_value());
  EXPECT_EQ(c.tolerances.max_calibration_age_days, 30.0);
}

TEST(Config, GarbageIsRefusedWithTheFile) {
  std::string message;
  const std::vector<std::string> texts = {"", "{", "[1,2]", "{\"format\": \"cellalign.config/1\", \"format\": 1}",
                                         "\x01\x02\xff", std::string(100, '[')};
  for (const std::string& text : texts) {
    EXPECT_THROW(parse_config(text, "/etc/cellalign/test.json"), ConfigError) << text;
  }
  try {
    load_config("/nonexistent/cellalign.json");
    FAIL();
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent/cellalign.json"), std::string::npos);
  }
}

TEST(Config, CellFileIsReadRelativeToTheConfig) {
  const fs::path dir = fs::temp_directory_path() / ("cellalign-test-config-" + std::to_string(::getpid()));
  fs::create_directories(dir);
  fs::copy_file(kConfigDir / "cell.example.json", dir / "cell.json", fs::copy_options::overwrite_existing);
  json j = example();
  j.erase("cell");
  j["cell_file"] = "cell.json";
  j["storage"]["state_directory"] = "state";
  std::ofstream(dir / "cellalign.json") << j.dump();
  const DaemonConfig c = load_config(dir / "cellalign.json");
  EXPECT_EQ(c.cell.points.size(), 6u);
  EXPECT_EQ(c.storage.state_directory, dir / "state");
  // A mistake inside the cell file names the cell file.
  std::ofstream(dir / "cell.json") << "{\"format\": \"cellalign.session/1\"}";
  try {
    load_config(dir / "cellalign.json");
    FAIL();
  } catch (const ConfigError& e) {
    EXPECT_NE(std::string(e.what()).find((dir / "cell.json").string()), std::string::npos) << e.what();
  }
  fs::remove_all(dir);
}

}  // namespace
}  // namespace cellalign::daemon
