// The session and result documents (contract: shared/spec/session-format.md).
//
// Every check throws FormatError(path, "expected <what>, got <value>") or
// FormatError(path, "missing (expected <what>)"), so a hand-written file can be fixed from the
// message alone. Values are shown through a bounded preview: a hostile value (huge string, deep
// array) costs at most ~60 characters of output and no deep recursion.
#include "cellalign/session.hpp"

#include <Eigen/LU>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <limits>
#include <string_view>
#include <unordered_map>
#include <utility>

namespace cellalign {
namespace {

using json = nlohmann::json;

constexpr std::size_t kPreviewChars = 60;
constexpr std::size_t kMaxParserMessage = 240;
// Deeper documents are refused: copying, comparing and dumping nlohmann values recurse, so an
// unbounded depth would let a small file overflow the stack. The session itself needs 4 levels.
constexpr std::size_t kMaxNesting = 64;
constexpr double kRotationTolerance = 1e-6;
// A direction whose norm is this close to 1 is kept as given, so writing a parsed session back
// and reading it again reproduces the same bits (re-normalizing could move the last digit).
constexpr double kUnitNormSlack = 4.0 * std::numeric_limits<double>::epsilon();

// ---------------------------------------------------------------------------------------------
// Messages

// Cuts at a UTF-8 character boundary so what() stays valid text.
void truncate_utf8(std::string& s, std::size_t n) {
  if (s.size() <= n) return;
  while (n > 0 && (static_cast<unsigned char>(s[n]) & 0xC0U) == 0x80U) --n;
  s.resize(n);
}

// Replaces every byte that is not part of a well-formed UTF-8 sequence with '?'.
std::string printable_utf8(const std::string& s) {
  std::string out;
  out.reserve(s.size());
  std::size_t i = 0;
  while (i < s.size()) {
    const auto lead = static_cast<unsigned char>(s[i]);
    std::size_t length = 0;
    if (lead < 0x80U) {
      length = 1;
    } else if (lead >= 0xC2U && lead <= 0xDFU) {
      length = 2;
    } else if (lead >= 0xE0U && lead <= 0xEFU) {
      length = 3;
    } else if (lead >= 0xF0U && lead <= 0xF4U) {
      length = 4;
    }
    bool valid = length > 0 && i + length <= s.size();
    for (std::size_t k = 1; valid && k < length; ++k) {
      valid = (static_cast<unsigned char>(s[i + k]) & 0xC0U) == 0x80U;
    }
    if (valid) {
      out.append(s, i, length);
      i += length;
    } else {
      out += '?';
      ++i;
    }
  }
  return out;
}

std::string quoted_preview(const std::string& s) {
  // Only the head matters (the whole preview is cut at kPreviewChars); `replace` because a value
  // built in code may hold invalid UTF-8 and the default handler would throw from dump().
  const std::string head = s.substr(0, kPreviewChars + 1);
  return json(head).dump(-1, ' ', false, json::error_handler_t::replace);
}

// Appends compact JSON text of `v`, stopping once the output is longer than kPreviewChars. Each
// nesting level adds at least one character, so the recursion is at most ~kPreviewChars deep.
void append_preview(std::string& out, const json& v) {
  if (out.size() > kPreviewChars) return;
  switch (v.type()) {
    case json::value_t::object: {
      out += '{';
      bool first = true;
      for (auto it = v.begin(); it != v.end() && out.size() <= kPreviewChars; ++it) {
        if (!first) out += ',';
        first = false;
        out += quoted_preview(it.key());
        out += ':';
        append_preview(out, it.value());
      }
      out += '}';
      return;
    }
    case json::value_t::array: {
      out += '[';
      bool first = true;
      for (auto it = v.begin(); it != v.end() && out.size() <= kPreviewChars; ++it) {
        if (!first) out += ',';
        first = false;
        append_preview(out, *it);
      }
      out += ']';
      return;
    }
    case json::value_t::string:
      out += quoted_preview(v.get_ref<const std::string&>());
      return;
    case json::value_t::number_float: {
      // dump() would print null for these; they only come from values built in code.
      const double d = v.get<double>();
      if (std::isnan(d)) {
        out += "nan";
      } else if (std::isinf(d)) {
        out += d > 0 ? "inf" : "-inf";
      } else {
        out += v.dump();
      }
      return;
    }
    case json::value_t::binary:
      out += "<binary>";
      return;
    case json::value_t::discarded:
      out += "<discarded>";
      return;
    case json::value_t::null:
    case json::value_t::boolean:
    case json::value_t::number_integer:
    case json::value_t::number_unsigned:
      out += v.dump();
      return;
  }
}

std::string preview(const json& v) {
  std::string out;
  append_preview(out, v);
  if (out.size() > kPreviewChars) {
    truncate_utf8(out, kPreviewChars - 3);
    out += "...";
  }
  return out;
}

std::string short_number(double d) {
  char buffer[32];
  std::snprintf(buffer, sizeof buffer, "%.3g", d);
  return buffer;
}

[[noreturn]] void fail_expected(const std::string& path, std::string_view what, const json& got) {
  throw FormatError(path, "expected " + std::string(what) + ", got " + preview(got));
}

[[noreturn]] void fail_missing(const std::string& path, std::string_view what) {
  throw FormatError(path, "missing (expected " + std::string(what) + ")");
}

void check_count(const json& array, const std::string& path, std::size_t limit) {
  if (array.size() > limit) {
    throw FormatError(path, "expected at most " + std::to_string(limit) + " entries, got " +
                                std::to_string(array.size()));
  }
}

// ---------------------------------------------------------------------------------------------
// Paths and members

std::string member_path(const std::string& parent, std::string_view key) {
  std::string path = parent;
  if (!path.empty()) path += '.';
  path += key;
  return path;
}

std::string element_path(const std::string& parent, std::size_t index) {
  return parent + '[' + std::to_string(index) + ']';
}

const json* find_member(const json& object, const char* key) {
  const auto it = object.find(key);
  return it == object.end() ? nullptr : &*it;
}

const json& required_member(const json& object, const std::string& parent, const char* key,
                            std::string_view what) {
  const json* value = find_member(object, key);
  if (value == nullptr) fail_missing(member_path(parent, key), what);
  return *value;
}

const json& object_member(const json& object, const std::string& parent, const char* key,
                          std::string_view what) {
  const json& value = required_member(object, parent, key, what);
  if (!value.is_object()) fail_expected(member_path(parent, key), what, value);
  return value;
}

const json& array_member(const json& object, const std::string& parent, const char* key,
                         std::string_view what) {
  const json& value = required_member(object, parent, key, what);
  if (!value.is_array()) fail_expected(member_path(parent, key), what, value);
  return value;
}

// Finds a container nested kMaxNesting levels below the root; `suffix` gets its path as
// ".key" / "[i]" components. Recursion stops at that depth, so the stack stays bounded.
bool find_too_deep(const json& value, std::size_t depth, std::string& suffix) {
  if (!value.is_structured()) return false;
  if (depth >= kMaxNesting) return true;
  if (value.is_object()) {
    for (auto it = value.begin(); it != value.end(); ++it) {
      if (find_too_deep(it.value(), depth + 1, suffix)) {
        suffix.insert(0, "." + it.key());
        return true;
      }
    }
  } else {
    std::size_t index = 0;
    for (const json& child : value) {
      if (find_too_deep(child, depth + 1, suffix)) {
        suffix.insert(0, element_path("", index));
        return true;
      }
      ++index;
    }
  }
  return false;
}

void check_nesting(const json& document) {
  std::string path;
  if (find_too_deep(document, 0, path)) {
    if (!path.empty() && path[0] == '.') path.erase(0, 1);
    throw FormatError(path, "expected at most " + std::to_string(kMaxNesting) +
                                " levels of nesting, got more");
  }
}

// ---------------------------------------------------------------------------------------------
// Scalars

double finite_number(const json& value, const std::string& path, std::string_view what = "a number") {
  if (!value.is_number()) fail_expected(path, what, value);
  const double d = value.get<double>();
  if (!std::isfinite(d)) fail_expected(path, "a finite number", value);
  return d;
}

double number_member(const json& object, const std::string& parent, const char* key) {
  return finite_number(required_member(object, parent, key, "a number"), member_path(parent, key));
}

double positive_number_member(const json& object, const std::string& parent, const char* key) {
  constexpr std::string_view what = "a positive number";
  const std::string path = member_path(parent, key);
  const json& value = required_member(object, parent, key, what);
  const double d = finite_number(value, path, what);
  if (!(d > 0.0)) fail_expected(path, what, value);
  return d;
}

// Integers may also be written as integral floats (2448.0); anything else is refused.
std::int64_t integer_value(const json& value, const std::string& path, std::string_view what) {
  if (value.is_number_unsigned()) {
    const auto u = value.get<std::uint64_t>();
    if (u > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
      fail_expected(path, what, value);
    }
    return static_cast<std::int64_t>(u);
  }
  if (value.is_number_integer()) return value.get<std::int64_t>();
  if (value.is_number_float()) {
    const double d = value.get<double>();
    if (std::isfinite(d) && d == std::trunc(d) && std::abs(d) <= 9.0e15) return static_cast<std::int64_t>(d);
  }
  fail_expected(path, what, value);
}

int positive_int_member(const json& object, const std::string& parent, const char* key) {
  constexpr std::string_view what = "a positive integer";
  const std::string path = member_path(parent, key);
  const json& value = required_member(object, parent, key, what);
  const std::int64_t n = integer_value(value, path, what);
  if (n <= 0 || n > std::numeric_limits<int>::max()) fail_expected(path, what, value);
  return static_cast<int>(n);
}

const std::string& string_value(const json& value, const std::string& path, std::string_view what) {
  if (!value.is_string()) fail_expected(path, what, value);
  return value.get_ref<const std::string&>();
}

const std::string& nonempty_string(const json& value, const std::string& path, std::string_view what) {
  const std::string& s = string_value(value, path, what);
  if (s.empty()) fail_expected(path, what, value);
  return s;
}

// The value must equal `expected` exactly (format tags, enumerations).
void require_literal(const json& object, const std::string& parent, const char* key, const char* expected) {
  const std::string path = member_path(parent, key);
  const std::string what = json(expected).dump();
  const json& value = required_member(object, parent, key, what);
  if (!value.is_string() || value.get_ref<const std::string&>() != expected) fail_expected(path, what, value);
}

template <int N>
Eigen::Matrix<double, N, 1> fixed_vector(const json& value, const std::string& path, std::string_view what) {
  if (!value.is_array() || value.size() != static_cast<std::size_t>(N)) fail_expected(path, what, value);
  Eigen::Matrix<double, N, 1> v;
  for (int i = 0; i < N; ++i) {
    const auto index = static_cast<std::size_t>(i);
    v(i) = finite_number(value[index], element_path(path, index));
  }
  return v;
}

// ---------------------------------------------------------------------------------------------
// Composite values

Transform rigid_from_json(const json& value, const std::string& path) {
  const Eigen::Matrix4d m = matrix_from_json(value, path);
  // Exact comparison on purpose: the contract asks for the literal last row 0 0 0 1.
  if (m(3, 0) != 0.0 || m(3, 1) != 0.0 || m(3, 2) != 0.0 || m(3, 3) != 1.0) {
    fail_expected(element_path(path, 3), "[0, 0, 0, 1] (the last row of a rigid transform)", value[3]);
  }
  const Eigen::Matrix3d r = m.topLeftCorner<3, 3>();
  const double error = (r.transpose() * r - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  if (!(error <= kRotationTolerance)) {
    throw FormatError(path, "expected an orthonormal rotation in the upper-left 3x3 (|R^T R - I| <= " +
                                short_number(kRotationTolerance) + "), got |R^T R - I| = " +
                                short_number(error));
  }
  const double det = r.determinant();
  if (!(det > 0.0)) {
    throw FormatError(path, "expected a rotation with determinant +1, got determinant " +
                                short_number(det) + " (a reflection)");
  }
  Transform t = Transform::Identity();
  t.matrix() = m;
  return t;
}

constexpr std::string_view kKukaPoseWhat = "an object {x, y, z, a, b, c} (mm, degrees)";

KukaPose kuka_pose_from_json(const json& value, const std::string& path) {
  if (!value.is_object()) fail_expected(path, kKukaPoseWhat, value);
  KukaPose p;
  p.x = number_member(value, path, "x");
  p.y = number_member(value, path, "y");
  p.z = number_member(value, path, "z");
  p.a = number_member(value, path, "a");
  p.b = number_member(value, path, "b");
  p.c = number_member(value, path, "c");
  return p;
}

json kuka_pose_to_json(const KukaPose& p) {
  return json{{"x", p.x}, {"y", p.y}, {"z", p.z}, {"a", p.a}, {"b", p.b}, {"c", p.c}};
}

json vector_to_json(const Eigen::VectorXd& v) {
  json out = json::array();
  for (Eigen::Index i = 0; i < v.size(); ++i) out.push_back(v(i));
  return out;
}

// ---------------------------------------------------------------------------------------------
// Session sections

CameraModel parse_camera(const json& document) {
  const std::string path = "camera";
  const json& camera = object_member(document, "", "camera",
                                     "an object {width, height, fx, fy, skew, cx, cy, distortion}");
  // Range checks are local (not camera_model_problem) so that every message carries the JSON path.
  CameraModel c;
  c.width = positive_int_member(camera, path, "width");
  c.height = positive_int_member(camera, path, "height");
  c.fx = positive_number_member(camera, path, "fx");
  c.fy = positive_number_member(camera, path, "fy");
  c.skew = number_member(camera, path, "skew");
  c.cx = number_member(camera, path, "cx");
  c.cy = number_member(camera, path, "cy");

  const std::string dpath = member_path(path, "distortion");
  const json& distortion =
      object_member(camera, path, "distortion", "an object {model: \"brown\", k1, k2, p1, p2, k3}");
  require_literal(distortion, dpath, "model", "brown");
  c.k1 = number_member(distortion, dpath, "k1");
  c.k2 = number_member(distortion, dpath, "k2");
  c.p1 = number_member(distortion, dpath, "p1");
  c.p2 = number_member(distortion, dpath, "p2");
  // k3 is optional (0 when absent): many calibrations stop at the 4-parameter model.
  if (const json* k3 = find_member(distortion, "k3")) c.k3 = finite_number(*k3, member_path(dpath, "k3"));
  return c;
}

void parse_hand_eye(const json& document, Session& session) {
  const std::string path = "hand_eye";
  const json& hand_eye = object_member(document, "", "hand_eye",
                                       "an object with \"camera_from_flange\" or \"flange_from_camera\"");
  const json* camera_from_flange = find_member(hand_eye, "camera_from_flange");
  const json* flange_from_camera = find_member(hand_eye, "flange_from_camera");
  if (camera_from_flange != nullptr && flange_from_camera != nullptr) {
    throw FormatError(path, "expected exactly one of \"camera_from_flange\" or \"flange_from_camera\", got both");
  }
  if (camera_from_flange != nullptr) {
    session.camera_from_flange = rigid_from_json(*camera_from_flange, member_path(path, "camera_from_flange"));
    session.hand_eye_as_flange_from_camera = false;
  } else if (flange_from_camera != nullptr) {
    session.camera_from_flange =
        rigid_from_json(*flange_from_camera, member_path(path, "flange_from_camera")).inverse();
    session.hand_eye_as_flange_from_camera = true;
  } else {
    fail_missing(member_path(path, "camera_from_flange"), "a 4x4 matrix, or \"flange_from_camera\" instead");
  }
}

void parse_robot(const json& document, Session& session) {
  const std::string path = "robot";
  const json& robot = object_member(document, "", "robot", "an object {euler: \"kuka_abc\"}");
  require_literal(robot, path, "euler", "kuka_abc");
  session.euler = "kuka_abc";

  const json* axis = find_member(robot, "external_axis");
  if (axis == nullptr) return;
  const std::string apath = member_path(path, "external_axis");
  if (!axis->is_object()) fail_expected(apath, "an object {type: \"linear_rail\", direction, world_from_base_at_zero}", *axis);
  require_literal(*axis, apath, "type", "linear_rail");

  LinearRail rail;
  const std::string dpath = member_path(apath, "direction");
  constexpr std::string_view dwhat = "a non-zero direction [x, y, z]";
  const json& direction = required_member(*axis, apath, "direction", dwhat);
  const Eigen::Vector3d d = fixed_vector<3>(direction, dpath, dwhat);
  const double norm = d.norm();
  if (!(norm > 1e-12) || !std::isfinite(norm)) fail_expected(dpath, dwhat, direction);
  rail.direction = std::abs(norm - 1.0) <= kUnitNormSlack ? d : Eigen::Vector3d(d / norm);
  if (const json* zero = find_member(*axis, "world_from_base_at_zero")) {
    rail.world_from_base_at_zero = rigid_from_json(*zero, member_path(apath, "world_from_base_at_zero"));
  }
  session.rail = rail;
}

void parse_points(const json& document, Session& session) {
  const std::string path = "locating_points";
  const json& points = array_member(document, "", "locating_points", "an array of {id, xyz}");
  check_count(points, path, kMaxLocatingPoints);
  if (points.empty()) fail_expected(path, "at least one locating point", points);

  std::unordered_map<std::string, std::size_t> first_index;
  session.points.reserve(points.size());
  for (std::size_t i = 0; i < points.size(); ++i) {
    const std::string ppath = element_path(path, i);
    const json& point = points[i];
    if (!point.is_object()) fail_expected(ppath, "an object {id, xyz}", point);

    LocatingPoint p;
    const std::string idpath = member_path(ppath, "id");
    p.id = nonempty_string(required_member(point, ppath, "id", "a non-empty string"), idpath, "a non-empty string");
    const auto [it, inserted] = first_index.emplace(p.id, i);
    if (!inserted) {
      throw FormatError(idpath, "expected a unique id, got " + preview(json(p.id)) + " (also " +
                                    element_path(path, it->second) + ")");
    }
    constexpr std::string_view xyz_what = "[x, y, z] (3 numbers, mm)";
    p.xyz = fixed_vector<3>(required_member(point, ppath, "xyz", xyz_what), member_path(ppath, "xyz"), xyz_what);
    if (const json* normal = find_member(point, "normal")) {
      const std::string npath = member_path(ppath, "normal");
      constexpr std::string_view nwhat = "a non-zero surface normal [x, y, z] (workpiece frame)";
      const Eigen::Vector3d n = fixed_vector<3>(*normal, npath, nwhat);
      const double norm = n.norm();
      if (!(norm > 1e-12) || !std::isfinite(norm)) fail_expected(npath, nwhat, *normal);
      p.normal = std::abs(norm - 1.0) <= kUnitNormSlack ? n : Eigen::Vector3d(n / norm);
    }
    session.points.push_back(std::move(p));
  }
}

Observation parse_observation(const json& value, const std::string& path, const Session& session,
                              const std::unordered_map<std::string, std::size_t>& point_index) {
  if (!value.is_object()) fail_expected(path, "an object {point, flange_pose, pixel}", value);
  Observation o;

  constexpr std::string_view point_what = "the id of one of the locating_points";
  const std::string point_path = member_path(path, "point");
  const json& point = required_member(value, path, "point", point_what);
  const auto found = point_index.find(string_value(point, point_path, point_what));
  if (found == point_index.end()) fail_expected(point_path, point_what, point);
  o.point = found->second;

  const json* flange_pose = find_member(value, "flange_pose");
  const json* base_from_flange = find_member(value, "base_from_flange");
  if (flange_pose != nullptr && base_from_flange != nullptr) {
    throw FormatError(path, "expected exactly one of \"flange_pose\" or \"base_from_flange\", got both");
  }
  if (flange_pose != nullptr) {
    o.flange_pose = kuka_pose_from_json(*flange_pose, member_path(path, "flange_pose"));
    o.base_from_flange = transform_from_kuka(*o.flange_pose);
  } else if (base_from_flange != nullptr) {
    o.base_from_flange = rigid_from_json(*base_from_flange, member_path(path, "base_from_flange"));
  } else {
    fail_missing(member_path(path, "flange_pose"), "{x, y, z, a, b, c} or \"base_from_flange\"");
  }

  const json* pixel = find_member(value, "pixel");
  const json* image = find_member(value, "image");
  if (pixel == nullptr && image == nullptr) fail_missing(member_path(path, "pixel"), "[u, v] or \"image\"");
  if (pixel != nullptr) o.pixel = fixed_vector<2>(*pixel, member_path(path, "pixel"), "[u, v] (2 numbers, pixels)");
  if (image != nullptr) {
    constexpr std::string_view what = "a non-empty file path";
    const std::string ipath = member_path(path, "image");
    const std::string& file = nonempty_string(*image, ipath, what);
    // A NUL would silently cut the path when it reaches the C file API.
    if (file.find('\0') != std::string::npos) fail_expected(ipath, "a file path without NUL characters", *image);
    o.image = file;
  }

  if (const json* id = find_member(value, "id")) o.id = string_value(*id, member_path(path, "id"), "a string");
  if (const json* timestamp = find_member(value, "timestamp")) {
    const std::string tpath = member_path(path, "timestamp");
    constexpr std::string_view what = "a string or a number";
    if (timestamp->is_string()) {
      o.timestamp = timestamp->get<std::string>();
    } else if (timestamp->is_number()) {
      finite_number(*timestamp, tpath, what);
      o.timestamp = timestamp->dump();
    } else {
      fail_expected(tpath, what, *timestamp);
    }
  }
  if (const json* detection = find_member(value, "detection")) o.detection = *detection;
  if (const json* weight = find_member(value, "weight")) {
    constexpr std::string_view what = "a positive number";
    const std::string wpath = member_path(path, "weight");
    const double w = finite_number(*weight, wpath, what);
    if (!(w > 0.0)) fail_expected(wpath, what, *weight);
    o.weight = w;
  }

  const std::string epath = member_path(path, "external_axis");
  const json* external_axis = find_member(value, "external_axis");
  if (external_axis != nullptr) {
    if (!session.rail) {
      throw FormatError(epath, "expected no external axis position (robot.external_axis is not given), got " +
                                   preview(*external_axis));
    }
    o.external_axis = finite_number(*external_axis, epath, "a rail position in mm");
  } else if (session.rail) {
    fail_missing(epath, "a rail position in mm, since robot.external_axis is given");
  }
  return o;
}

void parse_observations(const json& document, Session& session) {
  const std::string path = "observations";
  const json& observations = array_member(document, "", "observations", "an array of observations");
  check_count(observations, path, kMaxObservations);

  std::unordered_map<std::string, std::size_t> point_index;
  point_index.reserve(session.points.size());
  for (std::size_t i = 0; i < session.points.size(); ++i) point_index.emplace(session.points[i].id, i);

  session.observations.reserve(observations.size());
  for (std::size_t i = 0; i < observations.size(); ++i) {
    session.observations.push_back(parse_observation(observations[i], element_path(path, i), session, point_index));
  }
}

// ---------------------------------------------------------------------------------------------
// Text parsing: a SAX builder instead of json::parse, so that every syntax error reports its
// byte offset, an out-of-range number (1e400) is reported at its JSON path, duplicate keys
// (which json::parse silently resolves to the last one) are refused, and nesting is bounded
// before any recursive nlohmann operation can see the value.

class DocumentBuilder final : public json::json_sax_t {
 public:
  explicit DocumentBuilder(json& root) : root_(root) {}

  bool null() override { return insert(json(nullptr)); }
  bool boolean(bool value) override { return insert(json(value)); }
  bool number_integer(json::number_integer_t value) override { return insert(json(value)); }
  bool number_unsigned(json::number_unsigned_t value) override { return insert(json(value)); }
  bool number_float(json::number_float_t value, const json::string_t& /*text*/) override {
    return insert(json(value));
  }
  bool string(json::string_t& value) override { return insert(json(std::move(value))); }
  bool binary(json::binary_t& /*value*/) override {
    // The text lexer never produces binary values.
    throw FormatError(current_path(), "expected JSON text, got a binary value");
  }
  bool start_object(std::size_t /*elements*/) override { return open(json::object()); }
  bool key(json::string_t& name) override {
    if (stack_.back()->contains(name)) {
      throw FormatError(member_path(current_path_to_container(), name), "expected each key once, got it twice");
    }
    keys_.back() = std::move(name);
    return true;
  }
  bool end_object() override { return close(); }
  bool start_array(std::size_t /*elements*/) override { return open(json::array()); }
  bool end_array() override { return close(); }
  // nlohmann's `position` counts the bytes read, the offending one included; we report the
  // 0-based offset of that byte (for an overflowing number: of its first digit).
  bool parse_error(std::size_t position, const std::string& last_token, const json::exception& ex) override {
    if (ex.id == 406) {  // number overflow: valid JSON grammar, but no double holds it
      const std::size_t start = position >= last_token.size() ? position - last_token.size() : 0;
      std::string token = last_token;
      if (token.size() > kPreviewChars) {
        truncate_utf8(token, kPreviewChars - 3);
        token += "...";
      }
      throw FormatError(current_path(), "expected a finite number, got " + token +
                                            ", which does not fit in a double (byte offset " +
                                            std::to_string(start) + ")");
    }
    std::string message = ex.what();
    // Drop nlohmann's "[json.exception.parse_error.101] " tag; the rest names line and column.
    if (const auto tag_end = message.find("] "); !message.empty() && message[0] == '[' && tag_end != std::string::npos) {
      message.erase(0, tag_end + 2);
    }
    // The message quotes the input ("last read: '...'"), which may be long or broken UTF-8.
    message = printable_utf8(message);
    if (message.size() > kMaxParserMessage) {
      truncate_utf8(message, kMaxParserMessage);
      message += "...";
    }
    const std::size_t offset = position > 0 ? position - 1 : 0;
    throw FormatError("", "not valid JSON: " + message + " (byte offset " + std::to_string(offset) + ")");
  }

 private:
  bool insert(json&& value) {
    place(std::move(value));
    return true;
  }

  json* place(json&& value) {
    if (stack_.empty()) {
      root_ = std::move(value);
      return &root_;
    }
    json& container = *stack_.back();
    if (container.is_array()) {
      container.push_back(std::move(value));
      return &container.back();
    }
    json& slot = container[keys_.back()];
    slot = std::move(value);
    return &slot;
  }

  bool open(json&& container) {
    if (stack_.size() >= kMaxNesting) {
      throw FormatError(current_path(), "expected at most " + std::to_string(kMaxNesting) +
                                            " levels of nesting, got more");
    }
    stack_.push_back(place(std::move(container)));
    keys_.emplace_back();
    return true;
  }

  bool close() {
    stack_.pop_back();
    keys_.pop_back();
    return true;
  }

  // Path of the innermost open container.
  std::string current_path_to_container() const { return path_of_levels(stack_.size() - 1, false); }
  // Path of the value being read now (not inserted yet).
  std::string current_path() const { return path_of_levels(stack_.size(), true); }

  // The open child of a container is its last element; the value being read is one past it.
  std::string path_of_levels(std::size_t levels, bool pending_value) const {
    std::string path;
    for (std::size_t level = 0; level < levels; ++level) {
      const json& container = *stack_[level];
      if (container.is_array()) {
        const bool next = pending_value && level + 1 == levels;
        const std::size_t index = next || container.empty() ? container.size() : container.size() - 1;
        path = element_path(path, index);
      } else {
        path = member_path(path, keys_[level]);
      }
    }
    return path;
  }

  json& root_;
  std::vector<json*> stack_;  // open containers; stable: a container gets no siblings while open
  std::vector<std::string> keys_;  // per open object, the key being read
};

json parse_text_impl(const std::string& text) {
  json root;
  DocumentBuilder builder(root);
  if (!json::sax_parse(text, &builder, json::input_format_t::json, /*strict=*/true, /*ignore_comments=*/false)) {
    throw FormatError("", "not valid JSON");  // the builder throws first; kept as a safety net
  }
  return root;
}

}  // namespace

// ---------------------------------------------------------------------------------------------

json matrix_to_json(const Eigen::Matrix4d& m) {
  json rows = json::array();
  for (int r = 0; r < 4; ++r) {
    json row = json::array();
    for (int c = 0; c < 4; ++c) row.push_back(m(r, c));
    rows.push_back(std::move(row));
  }
  return rows;
}

Eigen::Matrix4d matrix_from_json(const json& value, const std::string& path) {
  if (!value.is_array() || value.size() != 4) {
    fail_expected(path, "a 4x4 matrix (an array of 4 rows of 4 numbers)", value);
  }
  Eigen::Matrix4d m;
  for (std::size_t r = 0; r < 4; ++r) {
    const std::string rpath = element_path(path, r);
    const json& row = value[r];
    if (!row.is_array() || row.size() != 4) fail_expected(rpath, "a row of 4 numbers", row);
    for (std::size_t c = 0; c < 4; ++c) {
      m(static_cast<Eigen::Index>(r), static_cast<Eigen::Index>(c)) = finite_number(row[c], element_path(rpath, c));
    }
  }
  return m;
}

Session parse_session(const json& document) {
  if (!document.is_object()) {
    fail_expected("", "a JSON object (a cellalign.session/1 document)", document);
  }
  check_nesting(document);
  require_literal(document, "", "format", kSessionFormat);

  Session session;
  session.camera = parse_camera(document);
  parse_hand_eye(document, session);
  parse_robot(document, session);
  parse_points(document, session);
  parse_observations(document, session);

  static constexpr std::string_view known[] = {"format", "camera", "hand_eye", "robot", "locating_points",
                                               "observations"};
  for (auto it = document.begin(); it != document.end(); ++it) {
    bool is_known = false;
    for (const std::string_view k : known) is_known = is_known || it.key() == k;
    if (!is_known) session.extra[it.key()] = it.value();
  }
  return session;
}

json parse_json_text(const std::string& text) { return parse_text_impl(text); }

Session parse_session_text(const std::string& text) { return parse_session(parse_text_impl(text)); }

json session_to_json(const Session& session) {
  json doc = json::object();
  // Extra keys first, so that a known key that ended up in `extra` cannot replace the real one.
  if (session.extra.is_object()) {
    for (auto it = session.extra.begin(); it != session.extra.end(); ++it) doc[it.key()] = it.value();
  }
  doc["format"] = kSessionFormat;

  const CameraModel& c = session.camera;
  doc["camera"] = {
      {"width", c.width}, {"height", c.height}, {"fx", c.fx}, {"fy", c.fy},
      {"skew", c.skew},   {"cx", c.cx},         {"cy", c.cy},
      {"distortion", {{"model", "brown"}, {"k1", c.k1}, {"k2", c.k2}, {"p1", c.p1}, {"p2", c.p2}, {"k3", c.k3}}}};

  if (session.hand_eye_as_flange_from_camera) {
    doc["hand_eye"] = {{"flange_from_camera", matrix_to_json(session.camera_from_flange.inverse().matrix())}};
  } else {
    doc["hand_eye"] = {{"camera_from_flange", matrix_to_json(session.camera_from_flange.matrix())}};
  }

  json robot = {{"euler", session.euler}};
  if (session.rail) {
    robot["external_axis"] = {{"type", "linear_rail"},
                              {"direction", vector_to_json(session.rail->direction)},
                              {"world_from_base_at_zero", matrix_to_json(session.rail->world_from_base_at_zero.matrix())}};
  }
  doc["robot"] = std::move(robot);

  json points = json::array();
  for (const LocatingPoint& p : session.points) {
    json point = {{"id", p.id}, {"xyz", vector_to_json(p.xyz)}};
    if (p.normal) point["normal"] = vector_to_json(*p.normal);
    points.push_back(std::move(point));
  }
  doc["locating_points"] = std::move(points);

  json observations = json::array();
  for (const Observation& o : session.observations) {
    json obs = json::object();
    // An index out of range (a session built in code) is written as the number, which the
    // parser then refuses with its path instead of this function throwing.
    obs["point"] = o.point < session.points.size() ? json(session.points[o.point].id) : json(o.point);
    // flange_pose, when present, is what the file said; base_from_flange was derived from it.
    if (o.flange_pose) {
      obs["flange_pose"] = kuka_pose_to_json(*o.flange_pose);
    } else {
      obs["base_from_flange"] = matrix_to_json(o.base_from_flange.matrix());
    }
    if (o.pixel) obs["pixel"] = vector_to_json(*o.pixel);
    if (o.image) obs["image"] = *o.image;
    if (o.id) obs["id"] = *o.id;
    if (o.timestamp) obs["timestamp"] = *o.timestamp;
    if (!o.detection.is_null()) obs["detection"] = o.detection;
    if (o.weight) obs["weight"] = *o.weight;
    if (o.external_axis) obs["external_axis"] = *o.external_axis;
    observations.push_back(std::move(obs));
  }
  doc["observations"] = std::move(observations);
  return doc;
}

ResultSummary parse_result(const json& document) {
  if (!document.is_object()) {
    fail_expected("", "a JSON object (a cellalign.result/1 document)", document);
  }
  check_nesting(document);
  require_literal(document, "", "format", kResultFormat);

  ResultSummary result;
  result.base_from_workpiece = rigid_from_json(
      required_member(document, "", "base_from_workpiece", "a 4x4 matrix"), "base_from_workpiece");
  result.base_from_workpiece_kuka = kuka_pose_from_json(
      required_member(document, "", "base_from_workpiece_kuka", kKukaPoseWhat), "base_from_workpiece_kuka");

  {
    constexpr std::string_view what = "a non-negative number";
    const json& rms = required_member(document, "", "rms_px", what);
    const double value = finite_number(rms, "rms_px", what);
    if (!(value >= 0.0)) fail_expected("rms_px", what, rms);
    result.rms_px = value;
  }

  const std::string path = "observations";
  const json& observations = array_member(document, "", "observations", "an array of {index, used, residual_px}");
  check_count(observations, path, kMaxObservations);
  result.observations.reserve(observations.size());
  for (std::size_t i = 0; i < observations.size(); ++i) {
    const std::string opath = element_path(path, i);
    const json& value = observations[i];
    if (!value.is_object()) fail_expected(opath, "an object {index, used, residual_px}", value);

    ResultObservation o;
    constexpr std::string_view index_what = "a non-negative integer";
    const json& index = required_member(value, opath, "index", index_what);
    const std::int64_t n = integer_value(index, member_path(opath, "index"), index_what);
    if (n < 0) fail_expected(member_path(opath, "index"), index_what, index);
    o.index = static_cast<std::size_t>(n);

    const json& used = required_member(value, opath, "used", "true or false");
    if (!used.is_boolean()) fail_expected(member_path(opath, "used"), "true or false", used);
    o.used = used.get<bool>();

    o.residual_px = number_member(value, opath, "residual_px");
    result.observations.push_back(o);
  }
  result.document = document;
  return result;
}

}  // namespace cellalign
