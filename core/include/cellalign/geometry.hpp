// Rigid transforms and the KUKA X Y Z A B C convention.
//
// Every transform is named a_from_b and maps coordinates of frame b into frame a:
// p_a = a_from_b * p_b. Units are millimetres and, at the interfaces, degrees.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>

namespace cellalign {

using Transform = Eigen::Isometry3d;
using Matrix6d = Eigen::Matrix<double, 6, 6>;
using Vector6d = Eigen::Matrix<double, 6, 1>;

// A pose as the KUKA pendant shows it: position in mm, angles in degrees,
// R = Rz(a) * Ry(b) * Rx(c) with ordinary right-handed elementary rotations.
struct KukaPose {
  double x = 0, y = 0, z = 0;
  double a = 0, b = 0, c = 0;
};

constexpr double kPi = 3.14159265358979323846;
constexpr double deg_to_rad(double deg) noexcept { return deg * (kPi / 180.0); }
constexpr double rad_to_deg(double rad) noexcept { return rad * (180.0 / kPi); }

// Wraps an angle in degrees into (-180, 180].
double wrap_degrees(double deg) noexcept;

Eigen::Matrix3d rotation_from_kuka_abc(double a_deg, double b_deg, double c_deg) noexcept;

// Inverse of rotation_from_kuka_abc, angles wrapped to (-180, 180], b in [-90, 90].
// Near b = +-90 degrees (gimbal lock) only a -+ c is defined; c is then set to 0 and a carries
// the whole rotation about the vertical, so the returned angles always rebuild the matrix.
Eigen::Vector3d kuka_abc_from_rotation(const Eigen::Matrix3d& rotation) noexcept;

Transform transform_from_kuka(const KukaPose& pose) noexcept;
KukaPose kuka_from_transform(const Transform& transform) noexcept;

// Nearest rotation in the Frobenius norm (R = U V^T from the SVD, with det(R) = +1 enforced by
// flipping the singular vector of the smallest singular value).
Eigen::Matrix3d nearest_rotation(const Eigen::Matrix3d& m) noexcept;

// Exponential and logarithm maps of SO(3); rotation vectors in radians.
Eigen::Matrix3d so3_exp(const Eigen::Vector3d& rotation_vector) noexcept;
Eigen::Vector3d so3_log(const Eigen::Matrix3d& rotation) noexcept;

// Angle in radians of the relative rotation between two rotations.
double rotation_angle_between(const Eigen::Matrix3d& r1, const Eigen::Matrix3d& r2) noexcept;

// Builds a transform from a rotation and a translation.
Transform make_transform(const Eigen::Matrix3d& rotation, const Eigen::Vector3d& translation) noexcept;

// True when the 3x3 block is a rotation to `tolerance` (R^T R = I and det = +1) and the
// last row is 0 0 0 1.
bool is_rigid(const Eigen::Matrix4d& m, double tolerance) noexcept;

}  // namespace cellalign
