// What a locating point looks like: a printed concentric ring target or a drilled hole.
#pragma once

#include <vector>

namespace cellalign {

struct TargetModel {
  enum class Kind { ring, hole };
  enum class Polarity { dark_on_light, light_on_dark, automatic };
  Kind kind = Kind::ring;
  // Ring: radii of the circular edges in mm, outermost first, e.g. a black disc of 3 mm radius
  // with a white ring from 1 to 2 mm: {3.0, 2.0, 1.0}. Hole: one radius (the surface edge).
  std::vector<double> edge_radii_mm = {3.0, 2.0, 1.0};
  Polarity polarity = Polarity::automatic;  // of the outermost region against the background
  double plate_thickness_mm = 3.0;          // hole only: depth of the bore wall
};

}  // namespace cellalign
