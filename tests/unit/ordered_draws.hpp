#pragma once
// Random vectors drawn in a fixed order. Function arguments are evaluated in an unspecified order
// (gcc goes right to left, clang left to right), so `Eigen::Vector2d(n(rng), n(rng))` gave each
// compiler other data for the same seed, and a test set on one compiler's data could fail on the
// other's (CI's ASan tree is clang's). These draw the last component first: the order gcc, the
// project's compiler, always used, so every seed keeps the data its bars were measured on.
#include <Eigen/Core>

namespace cellalign::test {

template <class Distribution, class Engine>
Eigen::Vector2d draw2(Distribution& d, Engine& rng) {
  const double y = d(rng);
  const double x = d(rng);
  return {x, y};
}

template <class Distribution, class Engine>
Eigen::Vector3d draw3(Distribution& d, Engine& rng) {
  const double z = d(rng);
  const double y = d(rng);
  const double x = d(rng);
  return {x, y, z};
}

}  // namespace cellalign::test
