// cellalign calibrate: the three subcommands on rendered images, their output blocks, and the
// exit codes of bad input (2) and failure to calibrate (1).
#include "cellalign/calibration.hpp"
#include "cellalign/calibration_targets.hpp"
#include "cellalign/daemon/files.hpp"
#include "cellalign/provenance.hpp"
#include "cellalign/render_scenes.hpp"
#include "cellalign/session.hpp"
#include "cli_runner.hpp"

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <chrono>
#include <filesystem>
#include <cstdlib>
#include <fstream>
#include <random>
#include <string>
#include <unistd.h>

namespace cellalign {
namespace {

namespace fs = std::filesystem;
using testing::run_cli;

fs::path temp_dir(const std::string& name) {
  const fs::path d = fs::temp_directory_path() / ("cellalign_test_cli_calibrate_" + name + "_" + std::to_string(getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

// CELLALIGN_KEEP_TEST_FILES=1 keeps the rendered images and files (to run the tool on them by hand).
void remove_dir(const fs::path& d) {
  if (std::getenv("CELLALIGN_KEEP_TEST_FILES") == nullptr) fs::remove_all(d);
}

void write_text(const fs::path& p, const std::string& s) { std::ofstream(p) << s; }

CameraModel small_camera() {
  CameraModel c;
  c.width = 640;
  c.height = 480;
  c.fx = 820.0;
  c.fy = 817.0;
  c.cx = 323.5;
  c.cy = 236.0;
  c.k1 = -0.28;
  c.k2 = 0.12;
  c.p1 = 0.0008;
  c.p2 = -0.0006;
  return c;
}

Transform tilted_board(const BoardModel& b, const Eigen::Vector3d& centre, const Eigen::Vector3d& w) {
  Eigen::Vector3d mid = Eigen::Vector3d::Zero();
  const auto pts = board_points(b);
  for (const auto& p : pts) mid += p;
  mid /= static_cast<double>(pts.size());
  const Eigen::Matrix3d r = so3_exp(w);
  return make_transform(r, centre - r * mid);
}

TEST(CliCalibrate, IntrinsicsFromRenderedChessboards) {
  const fs::path dir = temp_dir("intrinsics");
  const CameraModel truth = small_camera();
  const BoardModel board{BoardKind::chessboard, 9, 6, 15.0};
  const double views[8][6] = {{0, 0, 420, 0, 0, 0},         {-50, -35, 430, 0.5, -0.4, 0.1}, {50, -35, 430, 0.5, 0.4, -0.1},
                              {-50, 35, 430, -0.5, -0.4, 0}, {50, 35, 430, -0.5, 0.4, 0},     {0, 0, 380, 0.6, 0, 0.2},
                              {0, 0, 380, 0, 0.6, -0.2},     {30, -20, 450, -0.3, 0.5, 0}};
  std::string args;
  for (int i = 0; i < 8; ++i) {
    BoardRenderScene s;
    s.camera = truth;
    s.board = board;
    s.camera_from_board = tilted_board(board, {views[i][0], views[i][1], views[i][2]}, {views[i][3], views[i][4], views[i][5]});
    s.seed = 7 + static_cast<std::uint64_t>(i);
    const fs::path p = dir / ("board_" + std::to_string(i) + ".png");
    files::write_grey_png(p, render_board(s).image);
    args += " " + p.string();
  }
  const std::string common = "calibrate intrinsics --board chessboard --cols 9 --rows 6 --pitch 15 --no-k3";
  const testing::CliRun r =
      run_cli(common + args + " --json --out " + (dir / "camera.json").string() + " --overlays " + (dir / "ov").string());
  ASSERT_EQ(r.exit_code, 0) << r.out;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  const CameraModel c = parse_camera_document(j);
  EXPECT_NEAR(c.fx, truth.fx, 0.005 * truth.fx);
  EXPECT_NEAR(c.fy, truth.fy, 0.005 * truth.fy);
  EXPECT_NEAR(c.cx, truth.cx, 3.0);
  EXPECT_NEAR(c.cy, truth.cy, 3.0);
  EXPECT_LT(j["rms_px"].get<double>(), 0.2);
  EXPECT_EQ(j["views"].size(), 8u);
  const nlohmann::json written = parse_json_text(files::read_file_bounded(dir / "camera.json"));
  const CameraModel from_file = parse_camera_document(written);
  EXPECT_EQ(from_file.fx, c.fx);
  // Provenance: when, what, how well, and every image with its SHA-256 (checked with sha256sum).
  const CalibrationProvenance prov = parse_provenance(written["camera"]["provenance"], "camera.provenance");
  const std::optional<std::int64_t> when = parse_utc_date(prov.utc_date);
  ASSERT_TRUE(when.has_value());
  const std::int64_t now = std::chrono::duration_cast<std::chrono::seconds>(std::chrono::system_clock::now().time_since_epoch()).count();
  EXPECT_LE(std::abs(now - *when), 600);
  EXPECT_EQ(prov.method, "zhang");
  EXPECT_NEAR(prov.rms_px, j["rms_px"].get<double>(), 1e-12);
  EXPECT_FALSE(prov.software_version.empty());
  ASSERT_EQ(prov.inputs.size(), 8u);
  for (const ProvenanceInput& in : prov.inputs) {
    FILE* p = popen(("sha256sum " + in.file).c_str(), "r");
    ASSERT_NE(p, nullptr);
    char digest[65] = {};
    ASSERT_EQ(std::fread(digest, 1, 64, p), 64u);
    pclose(p);
    EXPECT_EQ(in.sha256, std::string(digest)) << in.file;
  }
  EXPECT_EQ(j["camera"]["provenance"], written["camera"]["provenance"]);
  for (int i = 0; i < 8; ++i) EXPECT_TRUE(fs::exists(dir / "ov" / ("board_" + std::to_string(i) + "_overlay.png"))) << i;
  EXPECT_EQ(run_cli(common + args).exit_code, 0);  // the human summary

  // Bad input: a frame without the board leaves too few; a missing file; a 1-column board.
  GreyImage blank;
  blank.width = 640;
  blank.height = 480;
  blank.pixels.assign(640 * 480, 120);
  files::write_grey_png(dir / "blank.png", blank);
  const std::string two = " " + (dir / "board_0.png").string() + " " + (dir / "board_1.png").string();
  EXPECT_EQ(run_cli(common + two + " " + (dir / "blank.png").string()).exit_code, 2);
  EXPECT_EQ(run_cli(common + args + " " + (dir / "missing.png").string()).exit_code, 2);
  EXPECT_EQ(run_cli("calibrate intrinsics --board chessboard --cols 1 --rows 6 --pitch 15" + args).exit_code, 2);
  // A blank frame among good ones is skipped (reported), the calibration still succeeds.
  EXPECT_EQ(run_cli(common + args + " " + (dir / "blank.png").string()).exit_code, 0);
  remove_dir(dir);
}

Transform plate_camera_from_flange(const PlateModel& p) {
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const auto& h : p.holes) c += h.flange_mm;
  c /= static_cast<double>(p.holes.size());
  const Eigen::Matrix3d r_fc = so3_exp(Eigen::Vector3d(0.08, -0.05, 0.4)) * Eigen::Vector3d(1, -1, -1).asDiagonal();
  return make_transform(r_fc, c - r_fc.col(2) * 220.0).inverse();
}

// The paper camera's own frames, as a real calibration set has them: whole boards, one partly out
// of view, one with no board. The two are skipped with their outcomes; the camera is calibrated.
TEST(CliCalibrate, IntrinsicsOnFullSizeFramesSkipsPartialAndEmptyOnes) {
  const fs::path dir = temp_dir("full_size");
  const BoardModel board{BoardKind::chessboard, 9, 6, 10.0};
  const double views[6][5] = {{0, 0, 400, 30, 0},    {0, 0, 400, -30, 0},   {0, 0, 410, 0, 30},
                              {0, 0, 410, 0, -30},   {-5, 4, 390, 22, 22},  {6, -3, 420, -22, 22}};
  std::string args;
  for (int i = 0; i < 6; ++i) {
    const RenderedBoard r = render_board(
        paper_board_scene(board, {views[i][0], views[i][1], views[i][2]}, views[i][3], views[i][4], 40 + static_cast<std::uint64_t>(i)));
    ASSERT_TRUE(r.all_in_view) << i;
    const fs::path p = dir / ("board_" + std::to_string(i) + ".png");
    files::write_grey_png(p, r.image);
    args += " " + p.string();
  }
  const RenderedBoard partial = render_board(paper_board_scene(board, {50, 0, 400}, 17, 0, 50));
  ASSERT_FALSE(partial.all_in_view);
  files::write_grey_png(dir / "partial.png", partial.image);
  files::write_grey_png(dir / "hole.png", render_frame(paper_hole_scene(400, 10, 0, {1224, 1025}, 51)).image);
  const testing::CliRun r = run_cli("calibrate intrinsics --board chessboard --cols 9 --rows 6 --pitch 10 --no-k3 --json" + args + " " +
                                    (dir / "partial.png").string() + " " + (dir / "hole.png").string());
  ASSERT_EQ(r.exit_code, 0) << r.out;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["views"].size(), 6u);
  ASSERT_EQ(j["images_skipped"].size(), 2u);
  EXPECT_EQ(j["images_skipped"][0]["image"], (dir / "partial.png").string());
  EXPECT_EQ(j["images_skipped"][0]["outcome"], "partial_board");
  EXPECT_EQ(j["images_skipped"][1]["image"], (dir / "hole.png").string());
  EXPECT_EQ(j["images_skipped"][1]["outcome"], "no_board");
  const CameraModel c = parse_camera_document(j);
  const CameraModel truth = paper_scene_camera();
  EXPECT_NEAR(c.fx, truth.fx, 0.01 * truth.fx);
  EXPECT_NEAR(c.fy, truth.fy, 0.01 * truth.fy);
  EXPECT_LT(j["rms_px"].get<double>(), 0.2);
}

TEST(CliCalibrate, HandEyeFromRenderedPlateWithTheShippedTable2File) {
  const fs::path dir = temp_dir("plate");
  CameraModel cam = paper_scene_camera();  // at half resolution, same field of view
  cam.width /= 2;
  cam.height /= 2;
  cam.fx /= 2;
  cam.fy /= 2;
  cam.cx = (cam.cx + 0.5) / 2 - 0.5;
  cam.cy = (cam.cy + 0.5) / 2 - 0.5;
  write_text(dir / "camera.json", nlohmann::json{{"camera", camera_block(cam)}}.dump());
  const std::string plate_file = std::string(CELLALIGN_TEST_DATA) + "/calibration/paper_table2_plate.json";
  const PlateModel plate = parse_plate_text(files::read_file_bounded(plate_file));
  const Transform truth = plate_camera_from_flange(plate);
  PlateRenderScene s;
  s.camera = cam;
  s.camera_from_flange = truth;
  for (const auto& h : plate.holes) s.holes_flange.push_back(h.flange_mm);
  files::write_grey_png(dir / "plate.png", render_plate(s).image);
  const std::string base = "calibrate hand-eye-plate --camera " + (dir / "camera.json").string() + " ";
  const testing::CliRun r =
      run_cli(base + "--plate " + plate_file + " " + (dir / "plate.png").string() + " --json --out " + (dir / "he.json").string());
  ASSERT_EQ(r.exit_code, 0) << r.out;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  const Eigen::Matrix4d m = matrix_from_json(j["hand_eye"]["camera_from_flange"], "hand_eye.camera_from_flange");
  const Transform got(m);
  EXPECT_LT(rad_to_deg(rotation_angle_between(got.linear(), truth.linear())), 0.1);
  EXPECT_LT((got.translation() - truth.translation()).norm(), 0.5);
  EXPECT_EQ(j["leave_one_out"].size(), 9u);
  for (const auto& row : j["leave_one_out"]) EXPECT_LT(row["error_px"].get<double>(), 0.2);
  // Flat discs (a one-edge ring) are corrected too, by the pole of the plate's vanishing line.
  EXPECT_EQ(j["perspective_correction"]["holes_corrected"], 9);
  const nlohmann::json written = parse_json_text(files::read_file_bounded(dir / "he.json"));
  EXPECT_EQ(written["hand_eye"], j["hand_eye"]);
  // Provenance: the image, the plate file and the camera file, each with its digest.
  const CalibrationProvenance prov = parse_provenance(written["hand_eye"]["provenance"], "hand_eye.provenance");
  EXPECT_EQ(prov.method, "plate");
  ASSERT_EQ(prov.inputs.size(), 3u);
  EXPECT_EQ(prov.inputs[1].file, plate_file);
  EXPECT_EQ(prov.inputs[2].file, (dir / "camera.json").string());
  // The CSV form of Table 2 works the same (its default target is the same 1 mm disc).
  EXPECT_EQ(run_cli(base + "--plate " + std::string(CELLALIGN_TEST_DATA) + "/calibration/paper_table2_plate.csv " +
                    (dir / "plate.png").string())
                .exit_code,
            0);
  // A broken plate file is bad input; a valid file of another pattern fails to match.
  write_text(dir / "broken.json", "{\"format\": \"cellalign.plate/1\", \"holes\": [{\"id\": 1, \"xyz\": [1, 2]}]}");
  EXPECT_EQ(run_cli(base + "--plate " + (dir / "broken.json").string() + " " + (dir / "plate.png").string()).exit_code, 2);
  write_text(dir / "other.csv", "1,0,0,202\n2,6,0,202\n3,12,0,202\n4,0,6,202\n5,6,6,202\n6,12,6,202\n7,0,12,202\n8,6,12,202\n9,14,14,202\n");
  EXPECT_EQ(run_cli(base + "--plate " + (dir / "other.csv").string() + " " + (dir / "plate.png").string()).exit_code, 1);
  EXPECT_EQ(run_cli(base + "--plate " + plate_file + " " + (dir / "nothing.png").string()).exit_code, 2);
  remove_dir(dir);
}

// A plate of drilled holes, as a real plate is: the command corrects every hole for perspective
// from its first solve and says so; the hand-eye is within the plate test's bars of the truth.
TEST(CliCalibrate, HandEyeFromRenderedDrilledPlateCorrectsEachHole) {
  const fs::path dir = temp_dir("drilled");
  const CameraModel cam = paper_scene_camera();
  write_text(dir / "camera.json", nlohmann::json{{"camera", camera_block(cam)}}.dump());
  PlateModel plate = parse_plate_text(files::read_file_bounded(std::string(CELLALIGN_TEST_DATA) + "/calibration/paper_table2_plate.json"));
  DrilledPlateScene s;
  s.camera = cam;
  s.camera_from_flange = plate_camera_from_flange(plate);
  for (const auto& h : plate.holes) s.holes_flange.push_back(h.flange_mm);
  const RenderedDrilledPlate img = render_drilled_plate(s);
  files::write_grey_png(dir / "plate.png", img.image);
  // The plate file of what was drilled: the centres on their plane, holes 1 mm in radius, 1.5 mm deep.
  for (std::size_t k = 0; k < plate.holes.size(); ++k) plate.holes[k].flange_mm = img.holes_flange[k];
  plate.target.kind = TargetModel::Kind::hole;
  plate.target.edge_radii_mm = {s.hole_radius_mm};
  plate.target.plate_thickness_mm = s.plate_thickness_mm;
  write_text(dir / "drilled.json", plate_to_json(plate).dump());
  const testing::CliRun r = run_cli("calibrate hand-eye-plate --camera " + (dir / "camera.json").string() + " --plate " +
                                    (dir / "drilled.json").string() + " " + (dir / "plate.png").string() + " --json");
  ASSERT_EQ(r.exit_code, 0) << r.out;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["perspective_correction"]["holes_seen"], 9);
  EXPECT_EQ(j["perspective_correction"]["holes_corrected"], 9);
  const Transform got(matrix_from_json(j["hand_eye"]["camera_from_flange"], "hand_eye.camera_from_flange"));
  EXPECT_LT(rad_to_deg(rotation_angle_between(got.linear(), s.camera_from_flange.linear())), 0.1);
  EXPECT_LT((got.translation() - s.camera_from_flange.translation()).norm(), 0.5);
  remove_dir(dir);
}

TEST(CliCalibrate, ClassicHandEyeFromRenderedBoardsAndPoses) {
  const fs::path dir = temp_dir("axxb");
  const CameraModel cam = small_camera();
  write_text(dir / "camera.json", nlohmann::json{{"camera", camera_block(cam)}}.dump());
  const BoardModel board{BoardKind::chessboard, 9, 6, 15.0};
  const Transform camera_from_flange = make_transform(so3_exp(Eigen::Vector3d(0.02, -0.03, 0.6)), Eigen::Vector3d(12.0, -30.0, 150.0));
  const Transform base_from_board = make_transform(so3_exp(Eigen::Vector3d(kPi, 0, 0.3)), Eigen::Vector3d(800.0, -200.0, 50.0));
  const double w[6][3] = {{0, 0, 0}, {0.35, 0, 0.1}, {0, 0.35, -0.2}, {-0.3, 0.2, 0.3}, {0.2, -0.3, -0.1}, {-0.2, -0.25, 0.4}};
  nlohmann::json poses = {{"format", "cellalign.poses/1"}, {"euler", "kuka_abc"}, {"poses", nlohmann::json::array()}};
  std::string args;
  for (int i = 0; i < 6; ++i) {
    BoardRenderScene s;
    s.camera = cam;
    s.board = board;
    s.camera_from_board = tilted_board(board, {0, 0, 420}, {w[i][0], w[i][1], w[i][2]});
    s.seed = 50 + static_cast<std::uint64_t>(i);
    const std::string name = "pose_" + std::to_string(i) + ".png";
    files::write_grey_png(dir / name, render_board(s).image);
    const KukaPose k = kuka_from_transform(base_from_board * s.camera_from_board.inverse() * camera_from_flange);
    nlohmann::json entry;
    entry["image"] = name;
    entry["flange_pose"] = {{"x", k.x}, {"y", k.y}, {"z", k.z}, {"a", k.a}, {"b", k.b}, {"c", k.c}};
    poses["poses"].push_back(entry);
    args += " " + (dir / name).string();
  }
  write_text(dir / "poses.json", poses.dump(2));
  const std::string base = "calibrate hand-eye --camera " + (dir / "camera.json").string() +
                           " --board chessboard --cols 9 --rows 6 --pitch 15 --poses ";
  const testing::CliRun r = run_cli(base + (dir / "poses.json").string() + args + " --json");
  ASSERT_EQ(r.exit_code, 0) << r.out;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  const Transform got(matrix_from_json(j["hand_eye"]["camera_from_flange"], "hand_eye.camera_from_flange"));
  EXPECT_LT(rad_to_deg(rotation_angle_between(got.linear(), camera_from_flange.linear())), 0.2);
  EXPECT_LT((got.translation() - camera_from_flange.translation()).norm(), 1.0);
  EXPECT_EQ(j["methods"].size(), 5u);
  const CalibrationProvenance prov = parse_provenance(j["hand_eye"]["provenance"], "hand_eye.provenance");
  EXPECT_EQ(prov.method, "ax_xb");
  EXPECT_EQ(prov.inputs.back().file, (dir / "camera.json").string());
  EXPECT_EQ(prov.inputs[prov.inputs.size() - 2].file, (dir / "poses.json").string());
  // An image without a pose entry is bad input.
  poses["poses"].erase(poses["poses"].begin() + 2);
  write_text(dir / "poses_short.json", poses.dump());
  EXPECT_EQ(run_cli(base + (dir / "poses_short.json").string() + args).exit_code, 2);
  remove_dir(dir);
}

TEST(CliCalibrate, HelpHasAnExample) {
  for (const char* sub : {"intrinsics", "hand-eye-plate", "hand-eye"}) {
    const testing::CliRun r = run_cli(std::string("calibrate ") + sub + " --help");
    EXPECT_EQ(r.exit_code, 0) << sub;
    EXPECT_NE(r.out.find("Example"), std::string::npos) << sub;
  }
}

}  // namespace
}  // namespace cellalign
