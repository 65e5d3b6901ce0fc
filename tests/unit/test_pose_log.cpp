#include "cellalign/pose_log.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <random>
#include <string>

#include "cellalign/geometry.hpp"
#include "ordered_draws.hpp"

namespace cellalign {
namespace {

PoseSample random_sample(std::mt19937_64& rng, HostTimeNs t, std::uint64_t seq) {
  std::uniform_real_distribution<double> pos(-3000.0, 3000.0);
  std::uniform_real_distribution<double> ang(-180.0, 180.0);
  std::uniform_real_distribution<double> tilt(-90.0, 90.0);
  PoseSample s;
  s.host_time_ns = t;
  s.sequence = seq;
  s.position = cellalign::test::draw3(pos, rng);
  const double c_deg = ang(rng);  // c first: ordered_draws.hpp says why
  const double b_deg = tilt(rng);
  const double a_deg = ang(rng);
  s.orientation = Eigen::Quaterniond(rotation_from_kuka_abc(a_deg, b_deg, c_deg));
  return s;
}

void expect_identical(const PoseSample& a, const PoseSample& b) {
  EXPECT_EQ(a.host_time_ns, b.host_time_ns);
  EXPECT_EQ(a.sequence, b.sequence);
  for (int i = 0; i < 3; ++i) EXPECT_EQ(a.position[i], b.position[i]) << i;  // bit-identical
  EXPECT_EQ(a.orientation.w(), b.orientation.w());
  EXPECT_EQ(a.orientation.x(), b.orientation.x());
  EXPECT_EQ(a.orientation.y(), b.orientation.y());
  EXPECT_EQ(a.orientation.z(), b.orientation.z());
  ASSERT_EQ(a.external_axis_count, b.external_axis_count);
  for (std::size_t i = 0; i < a.external_axis_count; ++i) EXPECT_EQ(a.external_axes[i], b.external_axes[i]);
}

// Removes the "q" field so the orientation must come from a b c.
std::string strip_quaternion(const std::string& line) {
  const auto begin = line.find(",\"q\":[");
  const auto end = line.find(']', begin);
  return line.substr(0, begin) + line.substr(end + 1);
}

TEST(PoseLog, RoundTripIsExact) {
  std::mt19937_64 rng(11);
  std::string text;
  std::vector<PoseSample> written;
  for (int i = 0; i < 2000; ++i) {
    PoseSample s = random_sample(rng, 1'000'000'000LL + 4'000'000LL * i, static_cast<std::uint64_t>(i));
    if (i % 3 == 0) {
      s.external_axis_count = static_cast<std::uint8_t>(1 + i % kMaxExternalAxes);
      for (std::size_t k = 0; k < s.external_axis_count; ++k) s.external_axes[k] = std::ldexp(static_cast<double>(rng() % 100000), -7) - 300.0;
    }
    char buffer[kPoseLogMaxLineBytes];
    const std::size_t n = format_pose_log_line(s, buffer, sizeof buffer);
    ASSERT_GT(n, 0u);
    ASSERT_EQ(buffer[n - 1], '\n');
    text.append(buffer, n);
    written.push_back(s);
  }
  const PoseLogReport report = parse_pose_log(text);
  EXPECT_TRUE(report.ok());
  ASSERT_EQ(report.samples.size(), written.size());
  for (std::size_t i = 0; i < written.size(); ++i) expect_identical(written[i], report.samples[i]);
}

TEST(PoseLog, OrientationThroughKukaAnglesReproducesRotation) {
  std::mt19937_64 rng(5);
  double worst = 0;
  std::vector<PoseSample> samples;
  for (int i = 0; i < 5000; ++i) samples.push_back(random_sample(rng, i, static_cast<std::uint64_t>(i)));
  // Near and at the gimbal lock as well.
  for (double b : {90.0, -90.0, 89.9999999, -89.9999999}) {
    PoseSample s;
    s.orientation = Eigen::Quaterniond(rotation_from_kuka_abc(37.0, b, -12.0));
    samples.push_back(s);
  }
  for (const PoseSample& s : samples) {
    const std::string line = strip_quaternion(format_pose_log_line(s));
    ASSERT_EQ(line.find("\"q\""), std::string::npos);
    const PoseLogReport r = parse_pose_log(line);
    ASSERT_TRUE(r.ok()) << line << (r.errors.empty() ? "" : r.errors[0].message);
    ASSERT_EQ(r.samples.size(), 1u);
    for (int k = 0; k < 3; ++k) EXPECT_EQ(r.samples[0].position[k], s.position[k]);
    const double diff = (r.samples[0].orientation.toRotationMatrix() - s.orientation.toRotationMatrix()).cwiseAbs().maxCoeff();
    worst = std::max(worst, diff);
  }
  EXPECT_LT(worst, 1e-12);
  std::printf("worst rotation matrix entry error through a b c: %.3g\n", worst);
}

TEST(PoseLog, LineIsDocumentedShape) {
  PoseSample s;
  s.host_time_ns = 42;
  s.sequence = 7;
  s.position = Eigen::Vector3d(1.5, -2, 0.1);
  s.orientation = Eigen::Quaterniond::Identity();
  EXPECT_EQ(format_pose_log_line(s),
            "{\"t_ns\":42,\"seq\":7,\"x\":1.5,\"y\":-2,\"z\":0.1,\"a\":0,\"b\":0,\"c\":0,\"q\":[1,0,0,0]}\n");
  s.external_axis_count = 2;
  s.external_axes[0] = 100.25;
  s.external_axes[1] = -3;
  EXPECT_EQ(format_pose_log_line(s),
            "{\"t_ns\":42,\"seq\":7,\"x\":1.5,\"y\":-2,\"z\":0.1,\"a\":0,\"b\":0,\"c\":0,\"q\":[1,0,0,0],\"e\":[100.25,-3]}\n");
}

TEST(PoseLog, DocumentedExampleLineIsWhatTheFormatterWrites) {
  // The example in docs/pose-log.md.
  const std::string doc = R"({"t_ns":81234567890123,"seq":1042,"x":1503.25,"y":-212.0625,"z":812.5,"a":9.999999999999991,"b":89,"c":-170,"q":[-0.0010715121301026107,0.7131567039899671,0.0010715121301026402,-0.7010030094640654],"e":[2500.5]})";
  PoseSample s;
  s.host_time_ns = 81234567890123;
  s.sequence = 1042;
  s.position = Eigen::Vector3d(1503.25, -212.0625, 812.5);
  s.orientation = Eigen::Quaterniond(rotation_from_kuka_abc(10, 89, -170));
  s.external_axis_count = 1;
  s.external_axes[0] = 2500.5;
  EXPECT_EQ(format_pose_log_line(s), doc + "\n");
  const PoseLogReport r = parse_pose_log(doc);
  ASSERT_TRUE(r.ok());
  expect_identical(r.samples.at(0), s);
}

TEST(PoseLog, FormatRefusesWhatDoesNotFitOrIsNotFinite) {
  PoseSample s;
  s.host_time_ns = std::numeric_limits<HostTimeNs>::max();
  s.sequence = std::numeric_limits<std::uint64_t>::max();
  s.position = Eigen::Vector3d(-1.2345678901234567e-300, -1.2345678901234567e-300, -1.2345678901234567e-300);
  s.orientation = Eigen::Quaterniond(rotation_from_kuka_abc(-123.45678901234567, 1e-300, -1.2345678901234567e-200));
  s.external_axis_count = kMaxExternalAxes;
  s.external_axes.fill(-1.2345678901234567e-300);
  const std::string full = format_pose_log_line(s);
  ASSERT_FALSE(full.empty());
  EXPECT_LE(full.size(), kPoseLogMaxLineBytes);
  char buffer[kPoseLogMaxLineBytes];
  std::memset(buffer, 'Z', sizeof buffer);
  EXPECT_EQ(format_pose_log_line(s, buffer, full.size() - 1), 0u);
  EXPECT_EQ(format_pose_log_line(s, buffer, full.size()), full.size());
  EXPECT_EQ(format_pose_log_line(s, nullptr, 100), 0u);
  EXPECT_EQ(format_pose_log_line(s, buffer, 0), 0u);

  PoseSample bad = s;
  bad.position.x() = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(format_pose_log_line(bad, buffer, sizeof buffer), 0u);
  bad = s;
  bad.external_axes[2] = std::numeric_limits<double>::infinity();
  EXPECT_EQ(format_pose_log_line(bad, buffer, sizeof buffer), 0u);
  bad = s;
  bad.host_time_ns = -1;
  EXPECT_EQ(format_pose_log_line(bad, buffer, sizeof buffer), 0u);
  bad = s;
  bad.external_axis_count = kMaxExternalAxes + 1;
  EXPECT_EQ(format_pose_log_line(bad, buffer, sizeof buffer), 0u);
}

TEST(PoseLog, BadLinesAreReportedWithTheirNumbersAndTheRestIsRead) {
  const std::string good1 = "{\"t_ns\":100,\"seq\":1,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":30}";
  const std::string good2 = "{\"t_ns\":200,\"seq\":2,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":30,\"e\":[5]}\r";
  const std::vector<std::string> bad = {
      "not json",                                                                       // 3
      "[1,2,3]",                                                                        // 4
      "{\"t_ns\":300,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20}",             // 5 missing c
      "{\"t_ns\":300,\"seq\":3,\"x\":\"1\",\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",  // 6 string
      "{\"t_ns\":300,\"seq\":3,\"x\":NaN,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",    // 7 NaN
      "{\"t_ns\":300,\"seq\":3,\"x\":1e999,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",  // 8 inf
      "{\"t_ns\":300.5,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",    // 9 t float
      "{\"t_ns\":-5,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",       // 10 negative
      "{\"t_ns\":300,\"seq\":-3,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",     // 11 seq
      "{\"t_ns\":150,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0}",      // 12 backwards
      "{\"t_ns\":300,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":0,\"e\":[1,2,3,4,5,6,7]}",  // 13
      "{\"t_ns\":300,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":0,\"b\":0,\"c\":0,\"q\":[2,0,0,0]}",       // 14 norm
      "{\"t_ns\":300,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":90,\"b\":0,\"c\":0,\"q\":[1,0,0,0]}",      // 15 disagree
      "{\"t_ns\":300,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":0,\"b\":0,\"c\":0,\"e\":[true]}",          // 16
      "{\"t_ns\":18446744073709551615,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":0,\"b\":0,\"c\":0}",      // 17
      "{\"t_ns\":300,\"seq\":3,\"x\":1,\"y\":2,\"z\":3,\"a\":0,\"b\":0,\"c\":0",                        // 18 truncated
  };
  std::string text = good1 + "\n" + good2 + "\n";
  for (const std::string& b : bad) text += b + "\n";
  text += "\n   \n";  // blank lines are fine
  text += "{\"t_ns\":400,\"seq\":4,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":30,\"extra\":{\"k\":1}}";  // no newline at end
  const PoseLogReport r = parse_pose_log(text);
  EXPECT_FALSE(r.ok());
  ASSERT_EQ(r.samples.size(), 3u);
  EXPECT_EQ(r.samples[0].host_time_ns, 100);
  EXPECT_EQ(r.samples[1].external_axis_count, 1);
  EXPECT_EQ(r.samples[1].external_axes[0], 5.0);
  EXPECT_EQ(r.samples[2].sequence, 4u);
  ASSERT_EQ(r.error_count, bad.size());
  ASSERT_EQ(r.errors.size(), bad.size());
  for (std::size_t i = 0; i < bad.size(); ++i) {
    EXPECT_EQ(r.errors[i].line, i + 3) << r.errors[i].message;
    EXPECT_FALSE(r.errors[i].message.empty());
  }
  const Eigen::Matrix3d expected = rotation_from_kuka_abc(10, 20, 30);
  EXPECT_LT((r.samples[0].orientation.toRotationMatrix() - expected).cwiseAbs().maxCoeff(), 1e-15);
}

TEST(PoseLog, LimitsOnLineLengthLineCountAndStoredErrors) {
  const std::string good = "{\"t_ns\":100,\"seq\":1,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":30}\n";
  PoseLogOptions options;
  options.max_line_bytes = good.size() - 2;
  PoseLogReport r = parse_pose_log(good, options);
  EXPECT_EQ(r.samples.size(), 0u);
  EXPECT_EQ(r.error_count, 1u);

  options = {};
  options.max_lines = 3;
  std::string text;
  for (int i = 0; i < 10; ++i) text += good;
  r = parse_pose_log(text, options);
  EXPECT_EQ(r.samples.size(), 3u);
  EXPECT_TRUE(r.truncated);
  EXPECT_FALSE(r.ok());

  options = {};
  options.max_errors = 2;
  r = parse_pose_log("x\nx\nx\nx\n" + good, options);
  EXPECT_EQ(r.error_count, 4u);
  EXPECT_EQ(r.errors.size(), 2u);
  EXPECT_EQ(r.samples.size(), 1u);

  options = {};
  options.require_non_decreasing_time = false;
  r = parse_pose_log("{\"t_ns\":200,\"seq\":1,\"x\":1,\"y\":2,\"z\":3,\"a\":0,\"b\":0,\"c\":0}\n" + good, options);
  EXPECT_TRUE(r.ok());
  EXPECT_EQ(r.samples.size(), 2u);

  r = parse_pose_log("");
  EXPECT_TRUE(r.ok());
  EXPECT_TRUE(r.samples.empty());
}

TEST(PoseLog, HostileInputNeverCrashes) {
  std::mt19937_64 rng(3);
  const std::string good = "{\"t_ns\":100,\"seq\":1,\"x\":1,\"y\":2,\"z\":3,\"a\":10,\"b\":20,\"c\":30,\"e\":[1,2]}\n";
  for (int i = 0; i < 3000; ++i) {
    std::string text = good + good;
    const int edits = 1 + static_cast<int>(rng() % 6);
    for (int k = 0; k < edits; ++k) text[rng() % text.size()] = static_cast<char>(rng() % 256);
    const PoseLogReport r = parse_pose_log(text);
    EXPECT_LE(r.samples.size(), 2u);
    for (const PoseSample& s : r.samples) {
      EXPECT_TRUE(s.position.allFinite());
      EXPECT_TRUE(s.orientation.coeffs().allFinite());
    }
  }
  // Deep nesting within the line limit.
  const std::string deep = std::string(2000, '[') + std::string(2000, ']');
  const PoseLogReport r = parse_pose_log(deep);
  EXPECT_EQ(r.error_count, 1u);
}

}  // namespace
}  // namespace cellalign
