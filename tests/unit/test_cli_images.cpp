// Image-only sessions: frames rendered at the simulated cell's true poses, the session gives
// `image` and no `pixel`, and `cellalign solve` detects every centre before it solves.
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/simulation.hpp"
#include "cli_runner.hpp"

#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sys/wait.h>
#include <unistd.h>

namespace fs = std::filesystem;
using namespace cellalign;

TEST(CliImages, SolveDetectsImageOnlyObservations) {
  const fs::path dir = fs::temp_directory_path() / ("cellalign_test_images_" + std::to_string(getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  SimulationOptions so;
  so.seed = 12;
  SimulatedCell cell = simulate_cell(paper_cell_geometry(), so);
  double worst_detection_px = 0.0;
  for (std::size_t k = 0; k < cell.session.observations.size(); ++k) {
    TargetModel ring;
    ring.kind = TargetModel::Kind::ring;
    ring.edge_radii_mm = {3.0, 2.0, 1.0};
    RenderScene scene = render_scene_for_observation(cell, k, ring);
    scene.blur_sigma_px = 1.0;
    scene.noise_grey = 2.0;
    scene.seed = 100 + k;
    const RenderedFrame frame = render_frame(scene);
    ASSERT_TRUE(frame.centre_in_view);
    worst_detection_px = std::max(worst_detection_px, (frame.true_centre_px - cell.true_pixel[k]).norm());
    const cv::Mat img(frame.image.height, frame.image.width, CV_8U, const_cast<std::uint8_t*>(frame.image.pixels.data()));
    const std::string name = "frame_" + std::to_string(k) + ".png";
    ASSERT_TRUE(cv::imwrite((dir / name).string(), img));
    cell.session.observations[k].image = name;
    cell.session.observations[k].pixel.reset();
  }
  // The renderer's centre is the simulator's true pixel: both project the same point.
  EXPECT_LT(worst_detection_px, 1e-6);
  // One observation points at a file that is not an image: set aside with a reason, not fatal.
  {
    std::ofstream(dir / "broken.png") << "not an image";
    Observation extra = cell.session.observations[0];
    extra.image = "broken.png";
    cell.session.observations.push_back(extra);
  }
  nlohmann::json doc = session_to_json(cell.session);
  doc["target"] = {{"kind", "ring"}, {"edge_radii_mm", {3.0, 2.0, 1.0}}};
  std::ofstream(dir / "session.json") << doc.dump(1);
  std::ofstream(dir / "truth.json") << simulation_truth_to_json(cell).dump(1);

  const cellalign::testing::CliRun r = cellalign::testing::run_cli("solve " + (dir / "session.json").string() + " --json --truth " + (dir / "truth.json").string());
  ASSERT_EQ(r.exit_code, 0);
  const nlohmann::json result = nlohmann::json::parse(r.out);
  const auto& obs = result["observations"];
  ASSERT_EQ(obs.size(), 7u);
  for (std::size_t k = 0; k < 6; ++k) EXPECT_TRUE(obs[k]["used"].get<bool>()) << k;
  EXPECT_FALSE(obs[6]["used"].get<bool>());
  EXPECT_FALSE(obs[6]["rejection"].get<std::string>().empty());
  // Detection adds little to the robot's error: the same few tenths of a mm as from exact pixels.
  EXPECT_LT(result["ground_truth"]["point_rms_error_mm"].get<double>(), 1.5);
  EXPECT_LT(result["rms_px"].get<double>(), 15.0);
  fs::remove_all(dir);
}

// Images named by the session but not in its folder: bad input (exit 2), every one named, even
// when the other observations alone could be solved.
TEST(CliImages, MissingImagesAreBadInputNamingEachFile) {
  const fs::path dir = fs::temp_directory_path() / ("cellalign_test_missing_images_" + std::to_string(getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  SimulationOptions so;
  so.seed = 13;
  so.images_per_point = 2;
  SimulatedCell cell = simulate_cell(paper_cell_geometry(), so);
  for (std::size_t k : {2U, 7U}) {
    cell.session.observations[k].image = "gone_" + std::to_string(k) + ".png";
    cell.session.observations[k].pixel.reset();
  }
  std::ofstream(dir / "session.json") << session_to_json(cell.session).dump(1);
  const std::string cmd = "solve " + (dir / "session.json").string();
  const cellalign::testing::CliRun r = cellalign::testing::run_cli_stderr(cmd);
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.out.find("gone_2.png"), std::string::npos);
  EXPECT_NE(r.out.find("gone_7.png"), std::string::npos);
  // With the two observations taken out, the same session solves (exit 0): the images were the cause.
  cell.session.observations.erase(cell.session.observations.begin() + 7);
  cell.session.observations.erase(cell.session.observations.begin() + 2);
  std::ofstream(dir / "session.json") << session_to_json(cell.session).dump(1);
  EXPECT_EQ(cellalign::testing::run_cli(cmd).exit_code, 0);
  fs::remove_all(dir);
}
