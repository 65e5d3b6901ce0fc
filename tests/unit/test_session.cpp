// The session and result contract: what parses, what round-trips, and that every refusal names
// the JSON path, the offending value and what was expected.
#include "cellalign/session.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <functional>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

namespace {

using cellalign::FormatError;
using cellalign::KukaPose;
using cellalign::Session;
using cellalign::Transform;
using json = nlohmann::json;

// The example of shared/spec/session-format.md, verbatim.
constexpr const char* kSpecExample = R"({
  "format": "cellalign.session/1",
  "camera": {
    "width": 2448, "height": 2050,
    "fx": 7060.384, "fy": 7058.370, "skew": 0.0, "cx": 1203.062, "cy": 1071.345,
    "distortion": { "model": "brown", "k1": -0.374, "k2": 0.218, "p1": -0.00145, "p2": 0.00129, "k3": 0.0 }
  },
  "hand_eye": { "camera_from_flange": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]] },
  "robot": { "euler": "kuka_abc" },
  "locating_points": [
    { "id": "P1", "xyz": [376.748, -1453.768, 432.573] }
  ],
  "observations": [
    { "point": "P1",
      "flange_pose": { "x": 1059.33, "y": -1170.31, "z": 1173.08, "a": -2.21, "b": -1.85, "c": 87.64 },
      "pixel": [1310.2, 988.7] }
  ]
})";

// The example extended to every optional field: three points, a matrix pose, image-only
// observations, ids, timestamps of both kinds, detector output and weights.
json full_session() {
  return json::parse(R"({
    "format": "cellalign.session/1",
    "camera": {
      "width": 2448, "height": 2050,
      "fx": 7060.384, "fy": 7058.370, "skew": 0.0, "cx": 1203.062, "cy": 1071.345,
      "distortion": { "model": "brown", "k1": -0.374, "k2": 0.218, "p1": -0.00145, "p2": 0.00129, "k3": 0.0 }
    },
    "hand_eye": { "camera_from_flange": [[0,-1,0,12.5],[1,0,0,-3.25],[0,0,1,180],[0,0,0,1]] },
    "robot": { "euler": "kuka_abc" },
    "locating_points": [
      { "id": "P1", "xyz": [376.748, -1453.768, 432.573] },
      { "id": "P2", "xyz": [668.369, -1432.380, 485.868] },
      { "id": "P3", "xyz": [347.762, -1452.732, 979.239] }
    ],
    "observations": [
      { "point": "P1",
        "flange_pose": { "x": 1059.33, "y": -1170.31, "z": 1173.08, "a": -2.21, "b": -1.85, "c": 87.64 },
        "pixel": [1310.2, 988.7] },
      { "point": "P2",
        "base_from_flange": [[0,-1,0,1012.76],[1,0,0,-1349.55],[0,0,1,1452.22],[0,0,0,1]],
        "pixel": [1200.5, 1000.25], "image": "frames/p2.png",
        "id": "obs-2", "timestamp": "2024-05-01T10:00:00Z",
        "detection": { "method": "ellipse", "score": 0.97, "contour": [[1, 2], [3, 4]] },
        "weight": 2.5 },
      { "point": "P3",
        "flange_pose": { "x": 533.75, "y": -1143.72, "z": 1150.89, "a": -3.12, "b": -6.81, "c": 89.25 },
        "image": "frames/p3.pgm", "timestamp": 1714557600.5 }
    ]
  })");
}

json rail_session() {
  json doc = full_session();
  doc["robot"]["external_axis"] = {{"type", "linear_rail"}, {"direction", {2.0, 0.0, 0.0}}};
  for (std::size_t i = 0; i < doc["observations"].size(); ++i) {
    doc["observations"][i]["external_axis"] = 1500.0 + 250.0 * static_cast<double>(i);
  }
  return doc;
}

json valid_result() {
  const Transform t = cellalign::transform_from_kuka({12.0, -1400.0, 900.0, 1.5, -0.5, 90.0});
  json doc = {{"format", "cellalign.result/1"},
              {"base_from_workpiece", cellalign::matrix_to_json(t.matrix())},
              {"base_from_workpiece_kuka", {{"x", 12.0}, {"y", -1400.0}, {"z", 900.0}, {"a", 1.5}, {"b", -0.5}, {"c", 90.0}}},
              {"rms_px", 0.12},
              {"observations", json::array()},
              {"uncertainty", {{"position_mm", {0.1, 0.2, 0.3}}}}};
  doc["observations"].push_back({{"index", 0}, {"used", true}, {"residual_px", 0.1}});
  doc["observations"].push_back({{"index", 1}, {"used", false}, {"residual_px", 31.5}});
  return doc;
}

// Passes when `action` throws a FormatError whose path() is `path` and whose what() contains
// every fragment (the value shown and the expectation).
::testing::AssertionResult FailsAt(const std::function<void()>& action, const std::string& path,
                                   const std::vector<std::string>& fragments) {
  try {
    action();
  } catch (const FormatError& e) {
    const std::string what = e.what();
    if (e.path() != path) {
      return ::testing::AssertionFailure() << "path is \"" << e.path() << "\", expected \"" << path
                                           << "\"; what(): " << what;
    }
    for (const std::string& fragment : fragments) {
      if (what.find(fragment) == std::string::npos) {
        return ::testing::AssertionFailure() << "what() lacks \"" << fragment << "\": " << what;
      }
    }
    if (!path.empty() && what.rfind(path + ": ", 0) != 0) {
      return ::testing::AssertionFailure() << "what() does not start with the path: " << what;
    }
    return ::testing::AssertionSuccess();
  } catch (const std::exception& e) {
    return ::testing::AssertionFailure() << "threw something else: " << e.what();
  }
  return ::testing::AssertionFailure() << "nothing thrown";
}

::testing::AssertionResult SessionFailsAt(const json& doc, const std::string& path,
                                          const std::vector<std::string>& fragments) {
  return FailsAt([&] { cellalign::parse_session(doc); }, path, fragments);
}

::testing::AssertionResult TextFailsAt(const std::string& text, const std::string& path,
                                       const std::vector<std::string>& fragments) {
  return FailsAt([&] { cellalign::parse_session_text(text); }, path, fragments);
}

::testing::AssertionResult ResultFailsAt(const json& doc, const std::string& path,
                                         const std::vector<std::string>& fragments) {
  return FailsAt([&] { cellalign::parse_result(doc); }, path, fragments);
}

bool same_matrix(const Transform& a, const Transform& b) { return a.matrix() == b.matrix(); }

// Field by field, exactly: a round trip must preserve every double bit for bit.
void expect_same_session(const Session& a, const Session& b) {
  const cellalign::CameraModel& ca = a.camera;
  const cellalign::CameraModel& cb = b.camera;
  EXPECT_EQ(ca.width, cb.width);
  EXPECT_EQ(ca.height, cb.height);
  EXPECT_EQ(ca.fx, cb.fx);
  EXPECT_EQ(ca.fy, cb.fy);
  EXPECT_EQ(ca.skew, cb.skew);
  EXPECT_EQ(ca.cx, cb.cx);
  EXPECT_EQ(ca.cy, cb.cy);
  EXPECT_EQ(ca.k1, cb.k1);
  EXPECT_EQ(ca.k2, cb.k2);
  EXPECT_EQ(ca.p1, cb.p1);
  EXPECT_EQ(ca.p2, cb.p2);
  EXPECT_EQ(ca.k3, cb.k3);
  EXPECT_TRUE(same_matrix(a.camera_from_flange, b.camera_from_flange));
  EXPECT_EQ(a.hand_eye_as_flange_from_camera, b.hand_eye_as_flange_from_camera);
  EXPECT_EQ(a.euler, b.euler);
  ASSERT_EQ(a.rail.has_value(), b.rail.has_value());
  if (a.rail) {
    EXPECT_TRUE(a.rail->direction == b.rail->direction);
    EXPECT_TRUE(same_matrix(a.rail->world_from_base_at_zero, b.rail->world_from_base_at_zero));
  }
  ASSERT_EQ(a.points.size(), b.points.size());
  for (std::size_t i = 0; i < a.points.size(); ++i) {
    EXPECT_EQ(a.points[i].id, b.points[i].id);
    EXPECT_TRUE(a.points[i].xyz == b.points[i].xyz) << "point " << i;
  }
  ASSERT_EQ(a.observations.size(), b.observations.size());
  for (std::size_t i = 0; i < a.observations.size(); ++i) {
    SCOPED_TRACE("observation " + std::to_string(i));
    const cellalign::Observation& oa = a.observations[i];
    const cellalign::Observation& ob = b.observations[i];
    EXPECT_EQ(oa.point, ob.point);
    EXPECT_TRUE(same_matrix(oa.base_from_flange, ob.base_from_flange));
    ASSERT_EQ(oa.flange_pose.has_value(), ob.flange_pose.has_value());
    if (oa.flange_pose) {
      EXPECT_EQ(oa.flange_pose->x, ob.flange_pose->x);
      EXPECT_EQ(oa.flange_pose->y, ob.flange_pose->y);
      EXPECT_EQ(oa.flange_pose->z, ob.flange_pose->z);
      EXPECT_EQ(oa.flange_pose->a, ob.flange_pose->a);
      EXPECT_EQ(oa.flange_pose->b, ob.flange_pose->b);
      EXPECT_EQ(oa.flange_pose->c, ob.flange_pose->c);
    }
    ASSERT_EQ(oa.pixel.has_value(), ob.pixel.has_value());
    if (oa.pixel) {
      EXPECT_TRUE(*oa.pixel == *ob.pixel);
    }
    EXPECT_EQ(oa.image, ob.image);
    EXPECT_EQ(oa.id, ob.id);
    EXPECT_EQ(oa.timestamp, ob.timestamp);
    EXPECT_EQ(oa.weight, ob.weight);
    EXPECT_EQ(oa.external_axis, ob.external_axis);
    EXPECT_EQ(oa.detection, ob.detection);
  }
  EXPECT_EQ(a.extra, b.extra);
}

// ---------------------------------------------------------------------------------------------
// Parsing what is valid

TEST(SessionParse, SpecExampleParses) {
  const Session s = cellalign::parse_session_text(kSpecExample);
  EXPECT_EQ(s.camera.width, 2448);
  EXPECT_EQ(s.camera.height, 2050);
  EXPECT_EQ(s.camera.fx, 7060.384);
  EXPECT_EQ(s.camera.fy, 7058.370);
  EXPECT_EQ(s.camera.cx, 1203.062);
  EXPECT_EQ(s.camera.cy, 1071.345);
  EXPECT_EQ(s.camera.k1, -0.374);
  EXPECT_EQ(s.camera.k2, 0.218);
  EXPECT_EQ(s.camera.p1, -0.00145);
  EXPECT_EQ(s.camera.p2, 0.00129);
  EXPECT_EQ(s.camera.k3, 0.0);
  EXPECT_TRUE(s.camera_from_flange.matrix().isIdentity(0.0));
  EXPECT_FALSE(s.hand_eye_as_flange_from_camera);
  EXPECT_EQ(s.euler, "kuka_abc");
  EXPECT_FALSE(s.rail.has_value());
  ASSERT_EQ(s.points.size(), 1u);
  EXPECT_EQ(s.points[0].id, "P1");
  EXPECT_TRUE(s.points[0].xyz == Eigen::Vector3d(376.748, -1453.768, 432.573));
  ASSERT_EQ(s.observations.size(), 1u);
  const cellalign::Observation& o = s.observations[0];
  EXPECT_EQ(o.point, 0u);
  ASSERT_TRUE(o.flange_pose.has_value());
  EXPECT_EQ(o.flange_pose->x, 1059.33);
  EXPECT_EQ(o.flange_pose->c, 87.64);
  const KukaPose expected{1059.33, -1170.31, 1173.08, -2.21, -1.85, 87.64};
  EXPECT_TRUE(same_matrix(o.base_from_flange, cellalign::transform_from_kuka(expected)));
  ASSERT_TRUE(o.pixel.has_value());
  EXPECT_TRUE(*o.pixel == Eigen::Vector2d(1310.2, 988.7));
  EXPECT_FALSE(o.image || o.id || o.timestamp || o.weight || o.external_axis);
  EXPECT_TRUE(o.detection.is_null());
  EXPECT_TRUE(s.extra.empty());
}

TEST(SessionParse, FullSessionParses) {
  const Session s = cellalign::parse_session(full_session());
  ASSERT_EQ(s.points.size(), 3u);
  EXPECT_EQ(s.points[2].id, "P3");
  ASSERT_EQ(s.observations.size(), 3u);

  const cellalign::Observation& matrix_pose = s.observations[1];
  EXPECT_EQ(matrix_pose.point, 1u);
  EXPECT_FALSE(matrix_pose.flange_pose.has_value());
  EXPECT_EQ(matrix_pose.base_from_flange.translation(), Eigen::Vector3d(1012.76, -1349.55, 1452.22));
  EXPECT_EQ(matrix_pose.base_from_flange.linear()(0, 1), -1.0);
  ASSERT_TRUE(matrix_pose.pixel && matrix_pose.image);
  EXPECT_EQ(*matrix_pose.image, "frames/p2.png");
  EXPECT_EQ(matrix_pose.id, "obs-2");
  EXPECT_EQ(matrix_pose.timestamp, "2024-05-01T10:00:00Z");
  EXPECT_EQ(matrix_pose.detection.at("method"), "ellipse");
  EXPECT_EQ(matrix_pose.detection.at("contour"), json::parse("[[1,2],[3,4]]"));
  EXPECT_EQ(matrix_pose.weight, 2.5);

  const cellalign::Observation& image_only = s.observations[2];
  EXPECT_EQ(image_only.point, 2u);
  EXPECT_FALSE(image_only.pixel.has_value());
  EXPECT_EQ(image_only.image, "frames/p3.pgm");
  EXPECT_EQ(image_only.timestamp, "1714557600.5");  // a number is kept as its JSON text

  EXPECT_EQ(s.camera_from_flange.translation(), Eigen::Vector3d(12.5, -3.25, 180.0));
}

TEST(SessionParse, K3IsOptionalAndDefaultsToZero) {
  json doc = full_session();
  doc["camera"]["distortion"].erase("k3");
  EXPECT_EQ(cellalign::parse_session(doc).camera.k3, 0.0);
  doc["camera"]["distortion"]["k3"] = 0.015;
  EXPECT_EQ(cellalign::parse_session(doc).camera.k3, 0.015);
}

TEST(SessionParse, IntegralFloatsAreIntegers) {
  json doc = full_session();
  doc["camera"]["width"] = 2448.0;
  EXPECT_EQ(cellalign::parse_session(doc).camera.width, 2448);
}

TEST(SessionParse, EmptyObservationListIsAccepted) {
  json doc = full_session();
  doc["observations"] = json::array();
  EXPECT_TRUE(cellalign::parse_session(doc).observations.empty());
}

TEST(SessionParse, UnknownTopLevelKeysAreKeptAndInnerOnesIgnored) {
  json doc = full_session();
  doc["note"] = "hand-written at the cell";
  doc["vendor"] = {{"line", 4}, {"station", "B"}};
  doc["camera"]["serial"] = "AB-1234";
  doc["observations"][0]["exposure_us"] = 1200;
  const Session s = cellalign::parse_session(doc);
  EXPECT_EQ(s.extra.size(), 2u);
  EXPECT_EQ(s.extra.at("note"), "hand-written at the cell");
  EXPECT_EQ(s.extra.at("vendor").at("station"), "B");

  const json written = cellalign::session_to_json(s);
  EXPECT_EQ(written.at("note"), doc.at("note"));
  EXPECT_EQ(written.at("vendor"), doc.at("vendor"));
  EXPECT_FALSE(written.at("camera").contains("serial"));
  EXPECT_FALSE(written.at("observations")[0].contains("exposure_us"));
}

TEST(SessionParse, FlangeFromCameraIsInverted) {
  const Transform flange_from_camera = cellalign::transform_from_kuka({10.0, -20.0, 150.0, 30.0, -10.0, 5.0});
  json doc = full_session();
  doc["hand_eye"] = {{"flange_from_camera", cellalign::matrix_to_json(flange_from_camera.matrix())}};
  const Session s = cellalign::parse_session(doc);
  EXPECT_TRUE(s.hand_eye_as_flange_from_camera);
  EXPECT_TRUE((s.camera_from_flange * flange_from_camera).matrix().isIdentity(1e-12));
  const Eigen::Matrix3d r = flange_from_camera.linear();
  EXPECT_TRUE(s.camera_from_flange.linear().isApprox(r.transpose(), 1e-15));
  EXPECT_TRUE(s.camera_from_flange.translation().isApprox(-r.transpose() * flange_from_camera.translation(), 1e-12));

  // Written back in the form it was given.
  const json written = cellalign::session_to_json(s);
  ASSERT_TRUE(written.at("hand_eye").contains("flange_from_camera"));
  EXPECT_FALSE(written.at("hand_eye").contains("camera_from_flange"));
  const Eigen::Matrix4d back = cellalign::matrix_from_json(written["hand_eye"]["flange_from_camera"], "m");
  EXPECT_TRUE(back.isApprox(flange_from_camera.matrix(), 1e-12));
}

// ---------------------------------------------------------------------------------------------
// Round trip

TEST(SessionRoundTrip, SessionSurvivesJsonAndText) {
  json doc = full_session();
  // Doubles without a short decimal form: the writer must keep all 17 digits.
  doc["camera"]["cx"] = 1203.0 + 1.0 / 3.0;
  doc["camera"]["k1"] = 0.1 + 0.2;
  doc["observations"][0]["pixel"] = {1.0 / 3.0, 2000.0 / 3.0};
  doc["observations"][0]["flange_pose"]["a"] = std::nextafter(-2.21, 0.0);
  doc["observations"][1]["weight"] = 1e-300;
  doc["locating_points"][1]["xyz"][0] = std::numeric_limits<double>::min();
  doc["note"] = {{"kept", true}};
  const Session s = cellalign::parse_session(doc);

  const json written = cellalign::session_to_json(s);
  const Session from_json = cellalign::parse_session(written);
  expect_same_session(s, from_json);
  const Session from_text = cellalign::parse_session_text(written.dump());
  expect_same_session(s, from_text);
  const Session from_pretty_text = cellalign::parse_session_text(written.dump(2));
  expect_same_session(s, from_pretty_text);
  // And writing is a fixed point.
  EXPECT_EQ(cellalign::session_to_json(from_text), written);
}

TEST(SessionRoundTrip, WrittenDocumentHasTheContractForm) {
  const json written = cellalign::session_to_json(cellalign::parse_session(full_session()));
  EXPECT_EQ(written.at("format"), "cellalign.session/1");
  EXPECT_EQ(written.at("robot").at("euler"), "kuka_abc");
  EXPECT_EQ(written.at("camera").at("distortion").at("model"), "brown");
  EXPECT_TRUE(written.at("hand_eye").contains("camera_from_flange"));
  const json& obs = written.at("observations");
  EXPECT_TRUE(obs[0].contains("flange_pose"));
  EXPECT_FALSE(obs[0].contains("base_from_flange"));
  EXPECT_TRUE(obs[1].contains("base_from_flange"));
  EXPECT_FALSE(obs[1].contains("flange_pose"));
  EXPECT_EQ(obs[0].at("point"), "P1");
  EXPECT_EQ(obs[1].at("id"), "obs-2");
  EXPECT_EQ(obs[1].at("detection"), full_session()["observations"][1]["detection"]);
  EXPECT_FALSE(obs[0].contains("image"));
  EXPECT_FALSE(obs[0].contains("detection"));
  EXPECT_FALSE(obs[2].contains("pixel"));
}

TEST(SessionRoundTrip, FlangeFromCameraFormIsKept) {
  json doc = full_session();
  doc["hand_eye"] = {{"flange_from_camera",
                      cellalign::matrix_to_json(cellalign::transform_from_kuka({1, 2, 3, 4, 5, 6}).matrix())}};
  const Session s = cellalign::parse_session(doc);
  const Session again = cellalign::parse_session(cellalign::session_to_json(s));
  EXPECT_TRUE(again.hand_eye_as_flange_from_camera);
  // One inversion each way: equal to rounding, not bit for bit (see docs/session-format.md).
  EXPECT_TRUE(again.camera_from_flange.matrix().isApprox(s.camera_from_flange.matrix(), 1e-14));
}

// ---------------------------------------------------------------------------------------------
// Errors name the path, the value and the expectation

TEST(SessionErrors, MessageFormOfTheHeaderExample) {
  json doc = full_session();
  doc["observations"].push_back(doc["observations"][0]);
  doc["observations"][3]["flange_pose"]["b"] = "x";
  try {
    cellalign::parse_session(doc);
    FAIL() << "no error";
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "observations[3].flange_pose.b");
    EXPECT_STREQ(e.what(), "observations[3].flange_pose.b: expected a number, got \"x\"");
  }
}

TEST(SessionErrors, MissingPixelAndImage) {
  json doc = full_session();
  doc["observations"][2].erase("image");
  try {
    cellalign::parse_session(doc);
    FAIL() << "no error";
  } catch (const FormatError& e) {
    EXPECT_EQ(e.path(), "observations[2].pixel");
    EXPECT_STREQ(e.what(), "observations[2].pixel: missing (expected [u, v] or \"image\")");
  }
}

TEST(SessionErrors, WrongTypes) {
  json doc = full_session();
  doc["observations"][0]["flange_pose"]["b"] = "abc";
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose.b", {"expected a number", "got \"abc\""}));

  doc = full_session();
  doc["locating_points"] = {{"id", "P1"}, {"xyz", {1, 2, 3}}};
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points", {"expected an array", "got {\"id\":\"P1\""}));

  doc = full_session();
  doc["observations"][0]["pixel"] = {{"u", 1}, {"v", 2}};
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].pixel", {"expected [u, v]", "got {\"u\":1,\"v\":2}"}));

  doc = full_session();
  doc["observations"][0]["pixel"] = {1.0, 2.0, 3.0};
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].pixel", {"expected [u, v]", "got [1.0,2.0,3.0]"}));

  doc = full_session();
  doc["camera"] = json::array({1, 2});
  EXPECT_TRUE(SessionFailsAt(doc, "camera", {"expected an object", "got [1,2]"}));

  doc = full_session();
  doc["camera"]["width"] = "2448";
  EXPECT_TRUE(SessionFailsAt(doc, "camera.width", {"expected a positive integer", "got \"2448\""}));

  doc = full_session();
  doc["camera"]["height"] = 2050.5;
  EXPECT_TRUE(SessionFailsAt(doc, "camera.height", {"expected a positive integer", "got 2050.5"}));

  doc = full_session();
  doc["camera"]["width"] = 0;
  EXPECT_TRUE(SessionFailsAt(doc, "camera.width", {"expected a positive integer", "got 0"}));

  doc = full_session();
  doc["camera"]["fx"] = -7060.384;
  EXPECT_TRUE(SessionFailsAt(doc, "camera.fx", {"expected a positive number", "got -7060.384"}));

  doc = full_session();
  doc["camera"]["skew"] = nullptr;
  EXPECT_TRUE(SessionFailsAt(doc, "camera.skew", {"expected a number", "got null"}));

  doc = full_session();
  doc["camera"]["distortion"]["model"] = "fisheye";
  EXPECT_TRUE(SessionFailsAt(doc, "camera.distortion.model", {"expected \"brown\"", "got \"fisheye\""}));

  doc = full_session();
  doc["camera"]["distortion"]["k3"] = true;
  EXPECT_TRUE(SessionFailsAt(doc, "camera.distortion.k3", {"expected a number", "got true"}));

  doc = full_session();
  doc["observations"][0]["point"] = 1;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].point", {"expected the id of one of the locating_points", "got 1"}));

  doc = full_session();
  doc["observations"][1]["id"] = 7;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].id", {"expected a string", "got 7"}));

  doc = full_session();
  doc["observations"][1]["timestamp"] = true;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].timestamp", {"expected a string or a number", "got true"}));

  doc = full_session();
  doc["observations"][2]["image"] = "";
  EXPECT_TRUE(SessionFailsAt(doc, "observations[2].image", {"expected a non-empty file path", "got \"\""}));

  doc = full_session();
  doc["observations"][2]["image"] = 3;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[2].image", {"expected a non-empty file path", "got 3"}));

  doc = full_session();
  doc["observations"][2]["image"] = std::string("a.png\0b", 7);
  EXPECT_TRUE(SessionFailsAt(doc, "observations[2].image", {"without NUL"}));

  doc = full_session();
  doc["observations"][0] = "P1";
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0]", {"expected an object", "got \"P1\""}));

  doc = full_session();
  doc["locating_points"][0]["xyz"] = {1.0, 2.0};
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[0].xyz", {"expected [x, y, z]", "got [1.0,2.0]"}));

  doc = full_session();
  doc["locating_points"][0]["xyz"][1] = "y";
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[0].xyz[1]", {"expected a number", "got \"y\""}));

  EXPECT_TRUE(SessionFailsAt(json::array(), "", {"expected a JSON object", "got []"}));
}

TEST(SessionErrors, MissingFields) {
  json doc = full_session();
  doc.erase("format");
  EXPECT_TRUE(SessionFailsAt(doc, "format", {"missing", "\"cellalign.session/1\""}));

  doc = full_session();
  doc["camera"].erase("fx");
  EXPECT_TRUE(SessionFailsAt(doc, "camera.fx", {"missing (expected a positive number)"}));

  doc = full_session();
  doc["camera"].erase("distortion");
  EXPECT_TRUE(SessionFailsAt(doc, "camera.distortion", {"missing", "brown"}));

  doc = full_session();
  doc.erase("hand_eye");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye", {"missing", "camera_from_flange"}));

  doc = full_session();
  doc.erase("robot");
  EXPECT_TRUE(SessionFailsAt(doc, "robot", {"missing", "kuka_abc"}));

  doc = full_session();
  doc["robot"].erase("euler");
  EXPECT_TRUE(SessionFailsAt(doc, "robot.euler", {"missing", "\"kuka_abc\""}));

  doc = full_session();
  doc.erase("locating_points");
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points", {"missing"}));

  doc = full_session();
  doc.erase("observations");
  EXPECT_TRUE(SessionFailsAt(doc, "observations", {"missing"}));

  doc = full_session();
  doc["observations"][1].erase("point");
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].point", {"missing", "locating_points"}));

  doc = full_session();
  doc["observations"][0]["flange_pose"].erase("c");
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose.c", {"missing (expected a number)"}));

  doc = full_session();
  doc["locating_points"][2].erase("id");
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[2].id", {"missing", "non-empty string"}));
}

TEST(SessionErrors, WrongFormatAndEuler) {
  json doc = full_session();
  doc["format"] = "cellalign.session/2";
  EXPECT_TRUE(SessionFailsAt(doc, "format", {"expected \"cellalign.session/1\"", "got \"cellalign.session/2\""}));

  doc = full_session();
  doc["robot"]["euler"] = "zyx";
  EXPECT_TRUE(SessionFailsAt(doc, "robot.euler", {"expected \"kuka_abc\"", "got \"zyx\""}));
}

TEST(SessionErrors, NonFiniteNumbers) {
  // JSON text cannot spell NaN or infinity, but 1e400 overflows a double.
  json doc = full_session();
  doc["observations"][0]["flange_pose"]["x"] = "@HUGE@";
  std::string text = doc.dump();
  text.replace(text.find("\"@HUGE@\""), 8, "1e400");
  EXPECT_TRUE(TextFailsAt(text, "observations[0].flange_pose.x", {"expected a finite number", "1e400", "byte offset"}));

  doc = full_session();
  doc["locating_points"][1]["xyz"][2] = "@HUGE@";
  text = doc.dump();
  text.replace(text.find("\"@HUGE@\""), 8, "-1.5e999");
  EXPECT_TRUE(TextFailsAt(text, "locating_points[1].xyz[2]", {"expected a finite number", "-1.5e999"}));

  // Values built in code can hold them.
  doc = full_session();
  doc["observations"][0]["flange_pose"]["b"] = std::numeric_limits<double>::infinity();
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose.b", {"expected a finite number", "got inf"}));
  doc["observations"][0]["flange_pose"]["b"] = std::numeric_limits<double>::quiet_NaN();
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose.b", {"expected a finite number", "got nan"}));
  doc = full_session();
  doc["hand_eye"]["camera_from_flange"][0][3] = -std::numeric_limits<double>::infinity();
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange[0][3]", {"finite", "got -inf"}));
}

TEST(SessionErrors, LongAndBrokenValuesAreShownShortly) {
  json doc = full_session();
  doc["observations"][0]["flange_pose"]["b"] = std::string(100000, 'x');
  try {
    cellalign::parse_session(doc);
    FAIL() << "no error";
  } catch (const FormatError& e) {
    const std::string what = e.what();
    EXPECT_LT(what.size(), 150u);
    EXPECT_NE(what.find("got \"xxxx"), std::string::npos);
    EXPECT_NE(what.find("..."), std::string::npos);
  }
  // Invalid UTF-8 (possible only in values built in code) must not make the message throw.
  doc["observations"][0]["flange_pose"]["b"] = std::string("\xff\xfe", 2);
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose.b", {"expected a number"}));
  // A big array value is cut too.
  doc["observations"][0]["flange_pose"]["b"] = json(std::vector<double>(100000, 1.5));
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose.b", {"expected a number", "got [1.5,1.5", "..."}));
}

TEST(SessionErrors, UnknownPointId) {
  json doc = full_session();
  doc["observations"][2]["point"] = "P9";
  EXPECT_TRUE(SessionFailsAt(doc, "observations[2].point", {"expected the id of one of the locating_points", "got \"P9\""}));
}

TEST(SessionErrors, HandEyeForms) {
  json doc = full_session();
  doc["hand_eye"]["flange_from_camera"] = doc["hand_eye"]["camera_from_flange"];
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye", {"exactly one of", "got both"}));

  doc = full_session();
  doc["hand_eye"] = json::object();
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange", {"missing", "flange_from_camera"}));

  doc = full_session();
  doc["hand_eye"] = {{"camera_from_flang", doc["hand_eye"]["camera_from_flange"]}};
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange", {"missing"}));

  doc = full_session();
  doc["hand_eye"] = "identity";
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye", {"expected an object", "got \"identity\""}));
}

TEST(SessionErrors, HandEyeMustBeRigid) {
  json doc = full_session();
  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1.001,0,0,0],[0,1.001,0,0],[0,0,1.001,0],[0,0,0,1]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange", {"orthonormal", "0.002"}));

  // Within 1e-6 is accepted as given.
  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1.0000004,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]");
  EXPECT_EQ(cellalign::parse_session(doc).camera_from_flange(0, 0), 1.0000004);

  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1,0,0,0],[0,1,0,0],[0,0,-1,0],[0,0,0,1]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange", {"determinant +1", "got determinant -1", "reflection"}));

  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0.5,1]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange[3]", {"expected [0, 0, 0, 1]", "got [0,0,0.5,1]"}));

  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1.0000001]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange[3]", {"expected [0, 0, 0, 1]"}));

  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1,0,0,0],[0,1,0,0],[0,0,1,0]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange", {"expected a 4x4 matrix", "got [[1,0,0,0]"}));

  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1,0,0,0],[0,1,\"x\",0],[0,0,1,0],[0,0,0,1]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange[1][2]", {"expected a number", "got \"x\""}));

  doc["hand_eye"]["camera_from_flange"] = json::parse("[[1,0,0,0],[0,1,0],[0,0,1,0],[0,0,0,1]]");
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.camera_from_flange[1]", {"expected a row of 4 numbers", "got [0,1,0]"}));

  doc = full_session();
  doc["hand_eye"] = {{"flange_from_camera", json::parse("[[1.001,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]")}};
  EXPECT_TRUE(SessionFailsAt(doc, "hand_eye.flange_from_camera", {"orthonormal"}));
}

TEST(SessionErrors, FlangePoseForms) {
  json doc = full_session();
  doc["observations"][0]["base_from_flange"] = doc["observations"][1]["base_from_flange"];
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0]", {"exactly one of \"flange_pose\" or \"base_from_flange\"", "got both"}));

  doc = full_session();
  doc["observations"][0].erase("flange_pose");
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose", {"missing", "base_from_flange"}));

  doc = full_session();
  doc["observations"][1]["base_from_flange"][0][0] = 2.0;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].base_from_flange", {"orthonormal"}));

  doc = full_session();
  doc["observations"][0]["flange_pose"] = json::array({1, 2, 3, 4, 5, 6});
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].flange_pose", {"expected an object {x, y, z, a, b, c}", "got [1,2,3"}));
}

TEST(SessionErrors, LocatingPoints) {
  json doc = full_session();
  doc["locating_points"] = json::array();
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points", {"expected at least one locating point", "got []"}));

  doc = full_session();
  doc["locating_points"][1]["id"] = "P1";
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[1].id", {"expected a unique id", "got \"P1\"", "locating_points[0]"}));

  doc = full_session();
  doc["locating_points"][0]["id"] = "";
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[0].id", {"expected a non-empty string", "got \"\""}));

  doc = full_session();
  doc["locating_points"][0] = json::array({1, 2, 3});
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[0]", {"expected an object", "got [1,2,3]"}));
}

TEST(SessionErrors, Weight) {
  json doc = full_session();
  doc["observations"][1]["weight"] = 0;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].weight", {"expected a positive number", "got 0"}));
  doc["observations"][1]["weight"] = -1.5;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].weight", {"expected a positive number", "got -1.5"}));
  doc["observations"][1]["weight"] = "2";
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].weight", {"expected a positive number", "got \"2\""}));
}

TEST(SessionErrors, ArraysOverTheLimitAreRefused) {
  // Null elements: the size is refused before any element is looked at.
  json doc = full_session();
  doc["observations"] = json(json::size_type{cellalign::kMaxObservations + 1}, json(nullptr));
  EXPECT_TRUE(SessionFailsAt(doc, "observations", {"expected at most 100000 entries", "got 100001"}));

  doc = full_session();
  doc["locating_points"] = json(json::size_type{cellalign::kMaxLocatingPoints + 1}, json(nullptr));
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points", {"expected at most 10000 entries", "got 10001"}));
}

TEST(SessionParse, ArraysAtTheLimitAreAccepted) {
  json doc = full_session();
  doc["observations"] = json(json::size_type{cellalign::kMaxObservations}, full_session()["observations"][0]);
  json points = json::array();
  for (std::size_t i = 0; i < cellalign::kMaxLocatingPoints; ++i) {
    points.push_back({{"id", i == 0 ? std::string("P1") : "Q" + std::to_string(i)}, {"xyz", {1.0, 2.0, 3.0}}});
  }
  doc["locating_points"] = std::move(points);
  const Session s = cellalign::parse_session(doc);
  EXPECT_EQ(s.observations.size(), cellalign::kMaxObservations);
  EXPECT_EQ(s.points.size(), cellalign::kMaxLocatingPoints);
}

TEST(SessionRail, ParsesNormalizesAndRoundTrips) {
  const Session s = cellalign::parse_session(rail_session());
  ASSERT_TRUE(s.rail.has_value());
  EXPECT_TRUE(s.rail->direction == Eigen::Vector3d::UnitX());
  EXPECT_TRUE(s.rail->world_from_base_at_zero.matrix().isIdentity(0.0));
  EXPECT_EQ(s.observations[2].external_axis, 2000.0);
  expect_same_session(s, cellalign::parse_session_text(cellalign::session_to_json(s).dump()));

  json doc = rail_session();
  const Transform zero = cellalign::transform_from_kuka({-500.0, 20.0, 0.0, 90.0, 0.0, 0.0});
  doc["robot"]["external_axis"]["direction"] = {1.0, 1.0, 0.0};
  doc["robot"]["external_axis"]["world_from_base_at_zero"] = cellalign::matrix_to_json(zero.matrix());
  const Session diagonal = cellalign::parse_session(doc);
  EXPECT_NEAR(diagonal.rail->direction.norm(), 1.0, 1e-15);
  EXPECT_NEAR(diagonal.rail->direction.x(), std::sqrt(0.5), 1e-15);
  EXPECT_TRUE(same_matrix(diagonal.rail->world_from_base_at_zero, zero));
  // A normalized direction is not normalized again, so the round trip is exact.
  expect_same_session(diagonal, cellalign::parse_session_text(cellalign::session_to_json(diagonal).dump()));
  EXPECT_EQ(cellalign::session_to_json(diagonal).at("robot").at("external_axis").at("type"), "linear_rail");
}

TEST(SessionRail, Errors) {
  json doc = full_session();
  doc["observations"][0]["external_axis"] = 1500.0;
  EXPECT_TRUE(SessionFailsAt(doc, "observations[0].external_axis", {"robot.external_axis", "got 1500.0"}));

  doc = rail_session();
  doc["observations"][1].erase("external_axis");
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].external_axis", {"missing", "rail position"}));

  doc = rail_session();
  doc["observations"][1]["external_axis"] = "E1";
  EXPECT_TRUE(SessionFailsAt(doc, "observations[1].external_axis", {"rail position", "got \"E1\""}));

  doc = rail_session();
  doc["robot"]["external_axis"]["type"] = "rotary_table";
  EXPECT_TRUE(SessionFailsAt(doc, "robot.external_axis.type", {"expected \"linear_rail\"", "got \"rotary_table\""}));

  doc = rail_session();
  doc["robot"]["external_axis"]["direction"] = {0.0, 0.0, 0.0};
  EXPECT_TRUE(SessionFailsAt(doc, "robot.external_axis.direction", {"non-zero", "got [0.0,0.0,0.0]"}));

  doc = rail_session();
  doc["robot"]["external_axis"].erase("direction");
  EXPECT_TRUE(SessionFailsAt(doc, "robot.external_axis.direction", {"missing"}));

  doc = rail_session();
  doc["robot"]["external_axis"]["direction"] = {1.0, 0.0};
  EXPECT_TRUE(SessionFailsAt(doc, "robot.external_axis.direction", {"[x, y, z]", "got [1.0,0.0]"}));

  doc = rail_session();
  doc["robot"]["external_axis"]["world_from_base_at_zero"] =
      json::parse("[[1,0,0,0],[0,1,0,0],[0,0,1,0],[1,0,0,1]]");
  EXPECT_TRUE(SessionFailsAt(doc, "robot.external_axis.world_from_base_at_zero[3]", {"[0, 0, 0, 1]"}));

  doc = rail_session();
  doc["robot"]["external_axis"] = "linear_rail";
  EXPECT_TRUE(SessionFailsAt(doc, "robot.external_axis", {"expected an object", "got \"linear_rail\""}));
}

TEST(SessionPointNormal, ParsesNormalizesAndRoundTrips) {
  json doc = full_session();
  doc["locating_points"][0]["normal"] = {0.0, 0.0, 2.0};
  doc["locating_points"][1]["normal"] = {0.0, 0.6, -0.8};
  const Session s = cellalign::parse_session(doc);
  ASSERT_TRUE(s.points[0].normal.has_value());
  EXPECT_TRUE(*s.points[0].normal == Eigen::Vector3d::UnitZ());
  // Already unit: kept exactly (to the last bit of the round trip).
  EXPECT_TRUE(*s.points[1].normal == Eigen::Vector3d(0.0, 0.6, -0.8));
  for (std::size_t i = 2; i < s.points.size(); ++i) EXPECT_FALSE(s.points[i].normal.has_value()) << i;
  const Session back = cellalign::parse_session_text(cellalign::session_to_json(s).dump());
  for (std::size_t i = 0; i < s.points.size(); ++i) {
    ASSERT_EQ(back.points[i].normal.has_value(), s.points[i].normal.has_value()) << i;
    if (s.points[i].normal) {
      EXPECT_TRUE(*back.points[i].normal == *s.points[i].normal) << i;
    }
  }
  EXPECT_FALSE(cellalign::session_to_json(s).at("locating_points").at(2).contains("normal"));
}

TEST(SessionPointNormal, Errors) {
  json doc = full_session();
  doc["locating_points"][1]["normal"] = {0.0, 0.0, 0.0};
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[1].normal", {"non-zero", "got [0.0,0.0,0.0]"}));
  doc["locating_points"][1]["normal"] = {0.0, 1.0};
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[1].normal", {"[x, y, z]", "got [0.0,1.0]"}));
  doc["locating_points"][1]["normal"] = "up";
  EXPECT_TRUE(SessionFailsAt(doc, "locating_points[1].normal", {"got \"up\""}));
}

// ---------------------------------------------------------------------------------------------
// Text

TEST(SessionText, SyntaxErrorsNameTheByteOffset) {
  // 0-based offset of the offending byte; the end of the text for a truncated document.
  EXPECT_TRUE(TextFailsAt("{\"format\": ", "", {"not valid JSON: ", "unexpected end of input", "(byte offset 11)"}));
  EXPECT_TRUE(TextFailsAt("{\"format\": \"cellalign.session/1\",}", "", {"not valid JSON: ", "(byte offset 33)"}));
  EXPECT_TRUE(TextFailsAt("{} trailing", "", {"not valid JSON: ", "expected end of input", "(byte offset 5)"}));
  EXPECT_TRUE(TextFailsAt("", "", {"not valid JSON: ", "(byte offset 0)"}));
  EXPECT_TRUE(TextFailsAt("[1e400]", "[0]", {"expected a finite number, got 1e400", "(byte offset 1)"}));
  EXPECT_TRUE(TextFailsAt("[1, 2]", "", {"expected a JSON object", "got [1,2]"}));

  // The parser quotes the input; broken UTF-8 and long tokens do not end up in what().
  try {
    cellalign::parse_session_text("\"\xff\xfe\"");
    FAIL() << "no error";
  } catch (const FormatError& e) {
    const std::string what = e.what();
    EXPECT_EQ(what.find('\xff'), std::string::npos) << what;
    EXPECT_NE(what.find("(byte offset 1)"), std::string::npos) << what;
  }
  try {
    cellalign::parse_session_text("{\"format\": \"" + std::string(100000, 'a'));  // unterminated
    FAIL() << "no error";
  } catch (const FormatError& e) {
    EXPECT_LT(std::string(e.what()).size(), 400u);
    EXPECT_NE(std::string(e.what()).find("(byte offset 100012)"), std::string::npos) << e.what();
  }
  EXPECT_TRUE(TextFailsAt("{\"format\": " + std::string(400, '7') + "}", "format",
                          {"expected a finite number, got 7777", "...", "(byte offset 11)"}));
}

TEST(SessionText, DuplicateKeysAreRefused) {
  std::string text = full_session().dump();
  text.replace(text.find("\"fx\":"), 5, "\"fx\":1,\"fx\":");
  EXPECT_TRUE(TextFailsAt(text, "camera.fx", {"once", "twice"}));
}

TEST(SessionText, DeepNestingIsRefusedWithoutRecursion) {
  json doc = full_session();
  doc["observations"][0]["detection"] = "@DEEP@";
  std::string text = doc.dump();
  const std::size_t depth = 200000;
  text.replace(text.find("\"@DEEP@\""), 8, std::string(depth, '[') + std::string(depth, ']'));
  // detection is at depth 3 (root, observations, observations[0]); the first container at
  // depth 64 is the one refused.
  std::string too_deep_path = "observations[0].detection";
  for (int i = 3; i < 64; ++i) too_deep_path += "[0]";
  EXPECT_TRUE(TextFailsAt(text, too_deep_path, {"expected at most 64 levels of nesting"}));

  // The same limit for documents built in code.
  json deep = 1;
  for (int i = 0; i < 70; ++i) deep = json::array({deep});
  doc["observations"][0]["detection"] = deep;
  EXPECT_TRUE(SessionFailsAt(doc, too_deep_path, {"expected at most 64 levels of nesting"}));
  // Moderate nesting in detector output is fine.
  json nested = 1;
  for (int i = 0; i < 20; ++i) nested = json::array({nested});
  doc["observations"][0]["detection"] = nested;
  EXPECT_EQ(cellalign::parse_session(doc).observations[0].detection, nested);
}

// ---------------------------------------------------------------------------------------------
// Matrices

TEST(Matrix, RoundTripsAndNamesPath) {
  Eigen::Matrix4d m;
  m << 1.0 / 3.0, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 0.1 + 0.2, 14, 15, 1e-300;
  const json j = cellalign::matrix_to_json(m);
  ASSERT_TRUE(j.is_array());
  ASSERT_EQ(j.size(), 4u);
  EXPECT_EQ(j[1][0], 5.0);  // row-major
  EXPECT_TRUE(cellalign::matrix_from_json(j, "m") == m);
  EXPECT_TRUE(cellalign::matrix_from_json(json::parse(j.dump()), "m") == m);

  EXPECT_TRUE(FailsAt([] { cellalign::matrix_from_json(json(3), "a.b"); }, "a.b", {"expected a 4x4 matrix", "got 3"}));
  json bad = j;
  bad[2] = {1, 2, 3};
  EXPECT_TRUE(FailsAt([&] { cellalign::matrix_from_json(bad, "a.b"); }, "a.b[2]", {"row of 4 numbers", "got [1,2,3]"}));
  bad = j;
  bad[0][3] = nullptr;
  EXPECT_TRUE(FailsAt([&] { cellalign::matrix_from_json(bad, "a.b"); }, "a.b[0][3]", {"expected a number", "got null"}));
}

// ---------------------------------------------------------------------------------------------
// Result

TEST(Result, ParsesRequiredFieldsAndKeepsTheRest) {
  const json doc = valid_result();
  const cellalign::ResultSummary r = cellalign::parse_result(doc);
  EXPECT_TRUE(r.base_from_workpiece.matrix() == cellalign::matrix_from_json(doc["base_from_workpiece"], "m"));
  EXPECT_EQ(r.base_from_workpiece_kuka.y, -1400.0);
  EXPECT_EQ(r.base_from_workpiece_kuka.c, 90.0);
  EXPECT_EQ(r.rms_px, 0.12);
  ASSERT_EQ(r.observations.size(), 2u);
  EXPECT_EQ(r.observations[1].index, 1u);
  EXPECT_FALSE(r.observations[1].used);
  EXPECT_TRUE(r.observations[0].used);
  EXPECT_EQ(r.observations[1].residual_px, 31.5);
  EXPECT_EQ(r.document, doc);
  EXPECT_TRUE(r.document.contains("uncertainty"));
}

TEST(Result, Errors) {
  json doc = valid_result();
  doc["format"] = "cellalign.session/1";
  EXPECT_TRUE(ResultFailsAt(doc, "format", {"expected \"cellalign.result/1\"", "got \"cellalign.session/1\""}));

  doc = valid_result();
  doc.erase("base_from_workpiece");
  EXPECT_TRUE(ResultFailsAt(doc, "base_from_workpiece", {"missing", "4x4"}));

  doc = valid_result();
  doc["base_from_workpiece"][1][1] = 1.001;
  EXPECT_TRUE(ResultFailsAt(doc, "base_from_workpiece", {"orthonormal"}));

  doc = valid_result();
  doc["base_from_workpiece_kuka"].erase("c");
  EXPECT_TRUE(ResultFailsAt(doc, "base_from_workpiece_kuka.c", {"missing", "number"}));

  doc = valid_result();
  doc["rms_px"] = -0.1;
  EXPECT_TRUE(ResultFailsAt(doc, "rms_px", {"expected a non-negative number", "got -0.1"}));
  doc["rms_px"] = "0.1";
  EXPECT_TRUE(ResultFailsAt(doc, "rms_px", {"expected a non-negative number", "got \"0.1\""}));

  doc = valid_result();
  doc["observations"][1]["index"] = -1;
  EXPECT_TRUE(ResultFailsAt(doc, "observations[1].index", {"expected a non-negative integer", "got -1"}));
  doc["observations"][1]["index"] = 1.5;
  EXPECT_TRUE(ResultFailsAt(doc, "observations[1].index", {"expected a non-negative integer", "got 1.5"}));

  doc = valid_result();
  doc["observations"][0]["used"] = "yes";
  EXPECT_TRUE(ResultFailsAt(doc, "observations[0].used", {"expected true or false", "got \"yes\""}));

  doc = valid_result();
  doc["observations"][0].erase("residual_px");
  EXPECT_TRUE(ResultFailsAt(doc, "observations[0].residual_px", {"missing (expected a number)"}));

  doc = valid_result();
  doc["observations"] = {{"index", 0}};
  EXPECT_TRUE(ResultFailsAt(doc, "observations", {"expected an array", "got {\"index\":0}"}));

  doc = valid_result();
  doc["observations"] = json(json::size_type{cellalign::kMaxObservations + 1}, json(nullptr));
  EXPECT_TRUE(ResultFailsAt(doc, "observations", {"at most 100000"}));

  EXPECT_TRUE(ResultFailsAt(json("result"), "", {"expected a JSON object", "got \"result\""}));
}

// ---------------------------------------------------------------------------------------------
// The paper's data

TEST(PaperSession, Parses) {
  std::ifstream file(std::string(CELLALIGN_TEST_DATA) + "/paper_session.json", std::ios::binary);
  ASSERT_TRUE(file) << "cannot open paper_session.json";
  std::ostringstream text;
  text << file.rdbuf();
  const Session s = cellalign::parse_session_text(text.str());
  ASSERT_EQ(s.points.size(), 6u);
  ASSERT_EQ(s.observations.size(), 6u);
  EXPECT_EQ(s.points[5].id, "P6");
  EXPECT_TRUE(s.points[5].xyz == Eigen::Vector3d(693.631, -1429.199, 1404.292));
  ASSERT_TRUE(s.observations[5].flange_pose.has_value());
  EXPECT_EQ(s.observations[5].flange_pose->y, -1338.22);  // the paper prints +1338.22, a sign typo
  EXPECT_EQ(s.observations[5].point, 5u);
  EXPECT_EQ(s.camera.width, 2448);
  EXPECT_EQ(s.camera.fx, 7060.384);
  EXPECT_TRUE(s.extra.contains("provenance"));  // an unknown top-level key, kept
}

}  // namespace
