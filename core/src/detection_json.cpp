#include "cellalign/detection_json.hpp"

namespace cellalign {

nlohmann::json detection_edges_to_json(const std::vector<Ellipse>& edges) {
  constexpr double kDegPerRad = 180.0 / 3.14159265358979323846;
  nlohmann::json out = nlohmann::json::array();
  for (const Ellipse& e : edges)
    out.push_back({{"centre_undistorted_px", {e.centre.x(), e.centre.y()}},
                   {"semi_major_px", e.semi_major},
                   {"semi_minor_px", e.semi_minor},
                   {"angle_deg", e.angle_rad * kDegPerRad}});
  return out;
}

}  // namespace cellalign
