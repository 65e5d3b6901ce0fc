// The cellalign command line end to end: simulate, solve, exit codes, the result contract.
#include "cellalign/session.hpp"
#include "cli_runner.hpp"

#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <numeric>
#include <sstream>
#include <string>
#include <sys/wait.h>

namespace fs = std::filesystem;

namespace {

using cellalign::testing::CliRun;
CliRun run(const std::string& args) { return cellalign::testing::run_cli(args); }

fs::path temp_dir(const std::string& name) {
  const fs::path d = fs::temp_directory_path() / ("cellalign_test_cli_" + name + "_" + std::to_string(getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

void write(const fs::path& p, const std::string& text) {
  std::ofstream f(p);
  f << text;
}

}  // namespace

TEST(Cli, SimulateThenSolveMatchesTruth) {
  const fs::path d = temp_dir("solve");
  ASSERT_EQ(run("simulate --out " + d.string() + " --images-per-point 4 --outlier swap --seed 3").exit_code, 0);
  const CliRun r = run("solve " + (d / "session.json").string() + " --json --truth " + (d / "truth.json").string());
  ASSERT_EQ(r.exit_code, 0);
  const nlohmann::json doc = nlohmann::json::parse(r.out);
  const cellalign::ResultSummary s = cellalign::parse_result(doc);
  EXPECT_EQ(s.observations.size(), 24u);
  int rejected = 0;
  for (const auto& o : s.observations) rejected += o.used ? 0 : 1;
  EXPECT_GE(rejected, 1);  // the swapped label
  // Against the simulation's truth: sub-millimetre at the points, as predicted.
  EXPECT_LT(doc["ground_truth"]["point_rms_error_mm"].get<double>(), 0.6);
  EXPECT_LT(doc["ground_truth"]["point_max_error_mm"].get<double>(),
            doc["uncertainty"]["predicted_error_3sigma_mm"].get<double>());
  fs::remove_all(d);
}

TEST(Cli, PaperMethodAndHumanSummary) {
  const fs::path d = temp_dir("paper");
  ASSERT_EQ(run("simulate --out " + d.string() + " --seed 4").exit_code, 0);
  const CliRun human = run("solve " + (d / "session.json").string() + " --method paper");
  EXPECT_EQ(human.exit_code, 0);
  EXPECT_FALSE(human.out.empty());
  const CliRun j = run("solve " + (d / "session.json").string() + " --method paper --json");
  ASSERT_EQ(j.exit_code, 0);
  EXPECT_EQ(nlohmann::json::parse(j.out)["method"], "paper");
  fs::remove_all(d);
}

TEST(Cli, PaperTrimOptions) {
  // 6 points x 4 images, no outlier. --method paper trims 3 of each point's 4 by default; one
  // list keeps floor(0.8 x 24) = 19; --trim 1 turns the paper's trim off (all 24 used).
  const fs::path d = temp_dir("trim");
  ASSERT_EQ(run("simulate --out " + d.string() + " --images-per-point 4 --seed 5").exit_code, 0);
  const auto used_per_point = [&](const std::string& extra) {
    const CliRun r = run("solve " + (d / "session.json").string() + " --method paper --json" + extra);
    EXPECT_EQ(r.exit_code, 0) << extra;
    const nlohmann::json doc = nlohmann::json::parse(r.out);
    std::map<std::string, int> of_point;
    for (const auto& o : doc.at("observations"))
      of_point[o["point"].get<std::string>()] += o["used"].get<bool>() ? 1 : 0;
    std::vector<int> used;
    for (const auto& [id, n] : of_point) used.push_back(n);
    return used;
  };
  const auto total = [](const std::vector<int>& v) { return std::accumulate(v.begin(), v.end(), 0); };
  EXPECT_EQ(used_per_point(""), std::vector<int>(6, 3));
  EXPECT_EQ(used_per_point(" --trim-scope per-point"), std::vector<int>(6, 3));
  EXPECT_EQ(total(used_per_point(" --trim-scope global")), 19);
  EXPECT_EQ(used_per_point(" --trim 1"), std::vector<int>(6, 4));
  EXPECT_EQ(total(used_per_point(" --trim 0.5 --trim-scope global")), 12);
  fs::remove_all(d);
}

TEST(Cli, ExitCodesSeparateBadInputFromFailureToSolve) {
  const fs::path d = temp_dir("codes");
  write(d / "garbage.json", "{ not json");
  EXPECT_EQ(run("solve " + (d / "garbage.json").string()).exit_code, 2);
  EXPECT_EQ(run("solve " + (d / "missing.json").string()).exit_code, 2);
  EXPECT_EQ(run("solve").exit_code, 2);
  EXPECT_EQ(run("frobnicate").exit_code, 2);

  // A valid session whose observations cannot be solved: only two distinct points.
  ASSERT_EQ(run("simulate --out " + d.string() + " --seed 5").exit_code, 0);
  nlohmann::json s = nlohmann::json::parse(std::ifstream(d / "session.json"));
  for (auto& o : s["observations"]) o["point"] = "P1";
  s["observations"][0]["point"] = "P2";
  write(d / "two_points.json", s.dump());
  EXPECT_EQ(run("solve " + (d / "two_points.json").string()).exit_code, 1);
  EXPECT_EQ(run("solve " + (d / "session.json").string() + " --noise 0,0.1,0.02").exit_code, 2);
  fs::remove_all(d);
}

TEST(Cli, HelpHasExamples) {
  for (const char* sub : {"solve", "simulate"}) {
    const CliRun r = run(std::string(sub) + " --help");
    EXPECT_EQ(r.exit_code, 0) << sub;
    EXPECT_NE(r.out.find("Example"), std::string::npos) << sub;
  }
}

TEST(Cli, SimulateFromGeometryFileMatchesBuiltInCell) {
  const fs::path a = temp_dir("geo_a"), b = temp_dir("geo_b");
  ASSERT_EQ(run("simulate --out " + a.string() + " --seed 8 --images-per-point 2").exit_code, 0);
  ASSERT_EQ(run("simulate --out " + b.string() + " --seed 8 --images-per-point 2 --geometry " +
                std::string(CELLALIGN_TEST_DATA) + "/paper_cell_geometry.json")
                .exit_code,
            0);
  const auto sa = nlohmann::json::parse(std::ifstream(a / "session.json"));
  const auto sb = nlohmann::json::parse(std::ifstream(b / "session.json"));
  ASSERT_EQ(sa["observations"].size(), sb["observations"].size());
  for (std::size_t k = 0; k < sa["observations"].size(); ++k)
    for (int i = 0; i < 2; ++i)  // the hand-eye in the file is rounded to 1e-12
      EXPECT_NEAR(sa["observations"][k]["pixel"][i].get<double>(), sb["observations"][k]["pixel"][i].get<double>(), 1e-6);
  // A broken geometry file is bad input.
  const fs::path bad = a / "bad_geometry.json";
  write(bad, R"({"camera": {}})");
  EXPECT_EQ(run("simulate --out " + b.string() + " --geometry " + bad.string()).exit_code, 2);
  fs::remove_all(a);
  fs::remove_all(b);
}
