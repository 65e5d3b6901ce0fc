// The detector's fitted edges as the job, the session's `detection` block and `cellalign detect`
// write them, and as the report reads them back to draw them.
#pragma once

#include <vector>

#include <nlohmann/json.hpp>

#include "cellalign/detection.hpp"

namespace cellalign {

// [{"centre_undistorted_px": [u, v], "semi_major_px", "semi_minor_px", "angle_deg"}, ...],
// outermost first. Throws std::bad_alloc only.
nlohmann::json detection_edges_to_json(const std::vector<Ellipse>& edges);

}  // namespace cellalign
