// Time of detect_board on the paper's camera's own frames (2448 x 2050): whole boards of each
// kind, boards partly out of view, frames with no board. Bar: every frame decided in at most
// 2 s, each with the outcome its scene implies. Every frame is timed `runs` times and every run is
// printed. Exit 1 when a bar is missed.
//   bench_board_detection [runs=3]
#include "cellalign/calibration.hpp"
#include "cellalign/calibration_targets.hpp"
#include "cellalign/render.hpp"
#include "cellalign/render_scenes.hpp"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

using namespace cellalign;

namespace {

constexpr double kBarSeconds = 2.0;

struct Frame {
  std::string name;
  BoardModel board;
  GreyImage image;
  BoardOutcome expected = BoardOutcome::found;
};

Frame board_frame(const std::string& name, const BoardModel& board, const Eigen::Vector3d& centre, double tilt_x, double tilt_y,
                  std::uint64_t seed) {
  const RenderedBoard r = render_board(paper_board_scene(board, centre, tilt_x, tilt_y, seed));
  return {name, board, r.image, r.all_in_view ? BoardOutcome::found : BoardOutcome::partial_board};
}

std::vector<Frame> frames() {
  const BoardModel chess{BoardKind::chessboard, 9, 6, 10.0};
  const BoardModel circles{BoardKind::circles, 7, 5, 12.0};
  const BoardModel acircles{BoardKind::acircles, 4, 9, 8.0};
  std::vector<Frame> f;
  f.push_back(board_frame("chessboard whole, 25 deg", chess, {5, -4, 400}, 25, -10, 1));
  f.push_back(board_frame("chessboard whole, 40 deg", chess, {0, 0, 420}, 0, 40, 2));
  f.push_back(board_frame("chessboard, right third out", chess, {50, 0, 400}, 17, 0, 3));
  f.push_back(board_frame("chessboard, a corner out", chess, {-40, 30, 400}, 10, 10, 4));
  f.push_back(board_frame("circles whole, 30 deg", circles, {0, 0, 400}, 30, 0, 5));
  f.push_back(board_frame("circles, half out", circles, {0, 50, 400}, 0, 10, 6));
  f.push_back(board_frame("acircles whole, 20 deg", acircles, {0, 0, 400}, 0, 20, 7));
  const GreyImage holes = render_frame(paper_hole_scene(400, 10, 0, {1224, 1025}, 8)).image;
  const GreyImage rings = render_frame(paper_ring_scene(400, 25, 30, {900, 1300}, 9)).image;
  for (const BoardModel& b : {chess, circles, acircles}) {
    f.push_back({std::string("no board (a drilled hole), ") + to_string(b.kind), b, holes, BoardOutcome::no_board});
    f.push_back({std::string("no board (a ring target), ") + to_string(b.kind), b, rings, BoardOutcome::no_board});
  }
  return f;
}

// A partly visible circle grid is simply not found: OpenCV's grid finder does not tell the two apart.
bool outcome_ok(const Frame& f, BoardOutcome got) {
  if (f.expected == BoardOutcome::partial_board && f.board.kind != BoardKind::chessboard) return got == BoardOutcome::no_board;
  return got == f.expected;
}

}  // namespace

int main(int argc, char** argv) {
  const int runs = argc > 1 ? std::max(1, std::atoi(argv[1])) : 3;
  const std::vector<Frame> all = frames();
  std::printf("detect_board on 2448 x 2050 frames, %d runs each; bar: every run <= %.1f s with the expected outcome\n", runs,
              kBarSeconds);
  std::printf("%-38s %-14s %-14s %s\n", "frame", "expected", "outcome", "seconds per run");
  bool ok = true;
  double slowest = 0;
  for (const Frame& f : all) {
    std::string times;
    BoardOutcome got = BoardOutcome::found;
    for (int k = 0; k < runs; ++k) {
      const auto t0 = std::chrono::steady_clock::now();
      const BoardDetection d = detect_board(f.image.view(), f.board);
      const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      got = d.outcome;
      slowest = std::max(slowest, s);
      if (s > kBarSeconds) ok = false;
      char buf[32];
      std::snprintf(buf, sizeof buf, "%s%.3f", k ? " " : "", s);
      times += buf;
    }
    const bool right = outcome_ok(f, got);
    if (!right) ok = false;
    std::printf("%-38s %-14s %-14s %s%s\n", f.name.c_str(), to_string(f.expected), to_string(got), times.c_str(),
                right ? "" : "  WRONG OUTCOME");
  }
  std::printf("slowest run %.3f s (bar %.1f s): %s\n", slowest, kBarSeconds, ok ? "PASS" : "FAIL");
  return ok ? 0 : 1;
}
