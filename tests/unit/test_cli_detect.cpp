// `cellalign detect` end to end: a rendered ring frame written as a binary PGM, detected through
// the command line; JSON centre against the renderer's truth, exit code 2 for a file that is not
// an image, and the overlay file.
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"
#include "cli_runner.hpp"

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <filesystem>
#include <fstream>
#include <string>
#include <unistd.h>

namespace fs = std::filesystem;

namespace {

using cellalign::testing::CliRun;
CliRun run(const std::string& args) { return cellalign::testing::run_cli(args); }

fs::path temp_dir(const std::string& name) {
  const fs::path d = fs::temp_directory_path() / ("cellalign_test_cli_detect_" + name + "_" + std::to_string(getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

// Binary PGM (P5), written here so the test needs no image codec library.
void write_pgm(const fs::path& p, const cellalign::GreyImage& img) {
  std::ofstream f(p, std::ios::binary);
  f << "P5\n" << img.width << " " << img.height << "\n255\n";
  f.write(reinterpret_cast<const char*>(img.pixels.data()), static_cast<std::streamsize>(img.pixels.size()));
}

struct Frame {
  fs::path file;
  Eigen::Vector2d truth;
};

Frame ring_frame(const fs::path& dir) {
  // The CLI's defaults: the paper's camera for a 2448 x 2050 frame, ring 3/2/1 mm at 220 mm.
  cellalign::RenderScene scene = cellalign::paper_ring_scene(220.0, 15.0, 40.0, Eigen::Vector2d(1100.4, 880.7), 7);
  scene.blur_sigma_px = 1.2;
  scene.noise_grey = 2.0;
  const cellalign::RenderedFrame f = cellalign::render_frame(scene);
  EXPECT_EQ(f.image.bytes_per_pixel, 1);
  Frame out{dir / "ring.pgm", f.true_centre_px};
  write_pgm(out.file, f.image);
  return out;
}

}  // namespace

TEST(CliDetect, JsonCentreMatchesTruth) {
  const fs::path d = temp_dir("json");
  const Frame fr = ring_frame(d);
  const CliRun r = run("detect " + fr.file.string() + " --json");
  ASSERT_EQ(r.exit_code, 0) << r.out;
  const nlohmann::json doc = nlohmann::json::parse(r.out);
  ASSERT_TRUE(doc.is_array());
  ASSERT_EQ(doc.size(), 1u);
  EXPECT_EQ(doc[0]["status"], "ok");
  ASSERT_EQ(doc[0]["targets"].size(), 1u);
  const auto& c = doc[0]["targets"][0]["centre_px"];
  const Eigen::Vector2d centre(c[0].get<double>(), c[1].get<double>());
  const double err = (centre - fr.truth).norm();
  std::printf("CLI detect: centre (%.3f, %.3f), truth (%.3f, %.3f), error %.4f px\n", centre.x(), centre.y(), fr.truth.x(),
              fr.truth.y(), err);
  EXPECT_LT(err, 0.1);
  EXPECT_TRUE(doc[0]["targets"][0]["perspective_corrected"].get<bool>());
  fs::remove_all(d);
}

TEST(CliDetect, GarbageFileIsBadInput) {
  const fs::path d = temp_dir("garbage");
  {
    std::ofstream f(d / "garbage.png", std::ios::binary);
    f << "this is not an image\x01\x02\x03";
  }
  EXPECT_EQ(run("detect " + (d / "garbage.png").string() + " --json").exit_code, 2);
  EXPECT_EQ(run("detect " + (d / "missing.png").string()).exit_code, 2);
  fs::remove_all(d);
}

TEST(CliDetect, OverlayIsWritten) {
  const fs::path d = temp_dir("overlay");
  const Frame fr = ring_frame(d);
  const fs::path overlay = d / "check.png";
  const CliRun r = run("detect " + fr.file.string() + " --overlay " + overlay.string());
  EXPECT_EQ(r.exit_code, 0) << r.out;
  ASSERT_TRUE(fs::exists(overlay));
  EXPECT_GT(fs::file_size(overlay), 1000u);
  fs::remove_all(d);
}
