#include "cellalign/geometry.hpp"

#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <limits>
#include <random>
#include <vector>
#include "ordered_draws.hpp"

namespace cellalign {
namespace {

// Elementary right-handed rotations written out by hand, independent of Eigen's AngleAxis.
Eigen::Matrix3d rot_x(double deg) {
  const double c = std::cos(deg_to_rad(deg));
  const double s = std::sin(deg_to_rad(deg));
  Eigen::Matrix3d r;
  r << 1, 0, 0, 0, c, -s, 0, s, c;
  return r;
}

Eigen::Matrix3d rot_y(double deg) {
  const double c = std::cos(deg_to_rad(deg));
  const double s = std::sin(deg_to_rad(deg));
  Eigen::Matrix3d r;
  r << c, 0, s, 0, 1, 0, -s, 0, c;
  return r;
}

Eigen::Matrix3d rot_z(double deg) {
  const double c = std::cos(deg_to_rad(deg));
  const double s = std::sin(deg_to_rad(deg));
  Eigen::Matrix3d r;
  r << c, -s, 0, s, c, 0, 0, 0, 1;
  return r;
}

double max_abs_diff(const Eigen::Matrix3d& a, const Eigen::Matrix3d& b) { return (a - b).cwiseAbs().maxCoeff(); }

double orthonormality_error(const Eigen::Matrix3d& r) {
  return (r.transpose() * r - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
}

// Angular difference in degrees, insensitive to whole turns.
double angle_diff_deg(double a, double b) { return std::abs(wrap_degrees(a - b)); }

TEST(Geometry, KukaIsRzRyRxOfElementaryRotations) {
  std::mt19937_64 rng(1);
  std::uniform_real_distribution<double> any(-400.0, 400.0);
  std::vector<std::array<double, 3>> cases{{0, 0, 0}, {90, 0, 0}, {0, 90, 0}, {0, 0, 90}, {30, -45, 60}, {-170, 89, 179}};
  for (int i = 0; i < 200; ++i) cases.push_back({any(rng), any(rng), any(rng)});
  for (const auto& [a, b, c] : cases) {
    const Eigen::Matrix3d expected = rot_z(a) * rot_y(b) * rot_x(c);
    EXPECT_LT(max_abs_diff(rotation_from_kuka_abc(a, b, c), expected), 1e-15) << a << " " << b << " " << c;
  }
  // Right-handed: A = 90 turns x into y, B = 90 turns z into x, C = 90 turns y into z.
  EXPECT_LT((rotation_from_kuka_abc(90, 0, 0) * Eigen::Vector3d::UnitX() - Eigen::Vector3d::UnitY()).norm(), 1e-15);
  EXPECT_LT((rotation_from_kuka_abc(0, 90, 0) * Eigen::Vector3d::UnitZ() - Eigen::Vector3d::UnitX()).norm(), 1e-15);
  EXPECT_LT((rotation_from_kuka_abc(0, 0, 90) * Eigen::Vector3d::UnitY() - Eigen::Vector3d::UnitZ()).norm(), 1e-15);
}

TEST(Geometry, KukaRoundTripRandomAngles) {
  std::mt19937_64 rng(2);
  std::uniform_real_distribution<double> ac(-180.0, 180.0);
  std::uniform_real_distribution<double> b_dist(-89.9, 89.9);
  for (int i = 0; i < 10000; ++i) {
    const double a = ac(rng);
    const double b = b_dist(rng);
    const double c = ac(rng);
    const Eigen::Matrix3d r = rotation_from_kuka_abc(a, b, c);
    const Eigen::Vector3d abc = kuka_abc_from_rotation(r);
    EXPECT_LT(max_abs_diff(rotation_from_kuka_abc(abc.x(), abc.y(), abc.z()), r), 1e-14);
    // |b| <= 89.9: cos b >= 1.7e-3, so the angles are recovered to ~1e-13 / cos b.
    EXPECT_LT(angle_diff_deg(abc.x(), a), 1e-9);
    EXPECT_NEAR(abc.y(), b, 1e-9);
    EXPECT_LT(angle_diff_deg(abc.z(), c), 1e-9);
  }
}

TEST(Geometry, KukaRoundTripOutOfRangeAnglesGivesEquivalentWrappedAngles) {
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> any(-1000.0, 1000.0);
  for (int i = 0; i < 2000; ++i) {
    const Eigen::Vector3d drawn = cellalign::test::draw3(any, rng);
    const Eigen::Matrix3d r = rotation_from_kuka_abc(drawn.x(), drawn.y(), drawn.z());
    const Eigen::Vector3d abc = kuka_abc_from_rotation(r);
    EXPECT_GT(abc.x(), -180.0);
    EXPECT_LE(abc.x(), 180.0);
    EXPECT_GE(abc.y(), -90.0);
    EXPECT_LE(abc.y(), 90.0);
    EXPECT_GT(abc.z(), -180.0);
    EXPECT_LE(abc.z(), 180.0);
    EXPECT_LT(max_abs_diff(rotation_from_kuka_abc(abc.x(), abc.y(), abc.z()), r), 1e-13);
  }
  // b = 120 is the same orientation as a + 180, 60, c + 180.
  const Eigen::Vector3d abc = kuka_abc_from_rotation(rotation_from_kuka_abc(10, 120, 20));
  EXPECT_NEAR(abc.x(), -170.0, 1e-12);
  EXPECT_NEAR(abc.y(), 60.0, 1e-12);
  EXPECT_NEAR(abc.z(), -160.0, 1e-12);
}

TEST(Geometry, KukaRoundTripNearAndAtGimbalLock) {
  std::mt19937_64 rng(4);
  std::uniform_real_distribution<double> ac(-180.0, 180.0);
  const std::array<double, 9> offsets{1e-7, 5e-8, 2e-8, 1e-8, 1e-9, 1e-10, 1e-12, 1e-14, 0.0};
  for (const double sign : {1.0, -1.0}) {
    for (const double offset : offsets) {
      for (int i = 0; i < 200; ++i) {
        const double b = sign * (90.0 - offset);
        const double c_deg = ac(rng);  // c first: ordered_draws.hpp says why
        const double a_deg = ac(rng);
        const Eigen::Matrix3d r = rotation_from_kuka_abc(a_deg, b, c_deg);
        const Eigen::Vector3d abc = kuka_abc_from_rotation(r);
        EXPECT_LT(max_abs_diff(rotation_from_kuka_abc(abc.x(), abc.y(), abc.z()), r), 1e-12)
            << "b = " << sign << " * (90 - " << offset << ")";
        EXPECT_NEAR(abc.y(), b, 1e-6);
        EXPECT_LE(std::abs(abc.y()), 90.0);
      }
    }
  }
  // Exactly at the lock c is 0 and a carries a - c (b = +90) or a + c (b = -90).
  const Eigen::Vector3d up = kuka_abc_from_rotation(rotation_from_kuka_abc(50.0, 90.0, 20.0));
  EXPECT_NEAR(up.x(), 30.0, 1e-9);
  EXPECT_NEAR(up.y(), 90.0, 1e-12);
  EXPECT_EQ(up.z(), 0.0);
  const Eigen::Vector3d down = kuka_abc_from_rotation(rotation_from_kuka_abc(50.0, -90.0, 20.0));
  EXPECT_NEAR(down.x(), 70.0, 1e-9);
  EXPECT_NEAR(down.y(), -90.0, 1e-12);
  EXPECT_EQ(down.z(), 0.0);
}

TEST(Geometry, KukaNearGimbalLockRebuildsMatricesWithRoundingNoise) {
  // Matrices that arrive through other arithmetic (here: products of quaternions) carry absolute
  // rounding noise in the entries that are ~cos b near the lock; the angles must still rebuild
  // the matrix, even though a and c separately are then poorly determined.
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> ac(-180.0, 180.0);
  const std::array<double, 7> offsets{1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-11, 0.0};
  for (const double sign : {1.0, -1.0}) {
    for (const double offset : offsets) {
      for (int i = 0; i < 200; ++i) {
        const double a = ac(rng);
        const double b = sign * (90.0 - offset);
        const double c = ac(rng);
        const Eigen::Quaterniond q = Eigen::Quaterniond(Eigen::AngleAxisd(deg_to_rad(a), Eigen::Vector3d::UnitZ())) *
                                     Eigen::Quaterniond(Eigen::AngleAxisd(deg_to_rad(b), Eigen::Vector3d::UnitY())) *
                                     Eigen::Quaterniond(Eigen::AngleAxisd(deg_to_rad(c), Eigen::Vector3d::UnitX()));
        const Eigen::Matrix3d r = q.normalized().toRotationMatrix();
        const Eigen::Vector3d abc = kuka_abc_from_rotation(r);
        EXPECT_LT(max_abs_diff(rotation_from_kuka_abc(abc.x(), abc.y(), abc.z()), r), 1e-12)
            << "b = " << sign << " * (90 - " << offset << ")";
      }
    }
  }
}

TEST(Geometry, WrapDegrees) {
  EXPECT_EQ(wrap_degrees(180.0), 180.0);
  EXPECT_EQ(wrap_degrees(-180.0), 180.0);
  EXPECT_EQ(wrap_degrees(540.0), 180.0);
  EXPECT_EQ(wrap_degrees(-540.0), 180.0);
  EXPECT_EQ(wrap_degrees(-190.0), 170.0);
  EXPECT_EQ(wrap_degrees(190.0), -170.0);
  EXPECT_EQ(wrap_degrees(0.0), 0.0);
  EXPECT_EQ(wrap_degrees(360.0), 0.0);
  EXPECT_EQ(wrap_degrees(-360.0), 0.0);
  EXPECT_EQ(wrap_degrees(720.25), 0.25);
  EXPECT_EQ(wrap_degrees(-179.5), -179.5);
  EXPECT_EQ(wrap_degrees(179.5), 179.5);
  EXPECT_NEAR(wrap_degrees(-180.000001), 179.999999, 1e-9);
  EXPECT_NEAR(wrap_degrees(180.000001), -179.999999, 1e-9);
  EXPECT_NEAR(wrap_degrees(1e6 + 30.0), wrap_degrees(30.0 + 1e6 - 2777.0 * 360.0), 1e-9);
  EXPECT_TRUE(std::isnan(wrap_degrees(std::numeric_limits<double>::quiet_NaN())));
  std::mt19937_64 rng(6);
  std::uniform_real_distribution<double> any(-5000.0, 5000.0);
  for (int i = 0; i < 10000; ++i) {
    const double d = any(rng);
    const double w = wrap_degrees(d);
    EXPECT_GT(w, -180.0);
    EXPECT_LE(w, 180.0);
    const double turns = (d - w) / 360.0;
    EXPECT_NEAR(turns, std::round(turns), 1e-12);
  }
}

TEST(Geometry, NearestRotationFixesReflection) {
  std::mt19937_64 rng(7);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int i = 0; i < 500; ++i) {
    const Eigen::Matrix3d r = so3_exp(cellalign::test::draw3(n, rng));
    // Reflection-contaminated: det < 0, the smallest singular direction reversed.
    const Eigen::Matrix3d m = r * Eigen::Vector3d(2.0, 1.0, -0.5).asDiagonal();
    ASSERT_LT(m.determinant(), 0.0);
    const Eigen::Matrix3d fixed = nearest_rotation(m);
    EXPECT_NEAR(fixed.determinant(), 1.0, 1e-12);
    EXPECT_LT(orthonormality_error(fixed), 1e-12);
    EXPECT_LT(max_abs_diff(fixed, r), 1e-12);

    // Random matrices with negative determinant still give proper rotations.
    Eigen::Matrix3d g;
    g << n(rng), n(rng), n(rng), n(rng), n(rng), n(rng), n(rng), n(rng), n(rng);
    if (g.determinant() > 0.0) g.col(0) *= -1.0;
    const Eigen::Matrix3d gr = nearest_rotation(g);
    EXPECT_NEAR(gr.determinant(), 1.0, 1e-12);
    EXPECT_LT(orthonormality_error(gr), 1e-12);
  }
}

TEST(Geometry, NearestRotationOfNoisyRotationIsCloseAndOptimal) {
  std::mt19937_64 rng(8);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int i = 0; i < 200; ++i) {
    const Eigen::Matrix3d r = so3_exp(cellalign::test::draw3(n, rng));
    EXPECT_LT(max_abs_diff(nearest_rotation(r), r), 1e-14);
    EXPECT_LT(max_abs_diff(nearest_rotation(3.0 * r), r), 1e-14);
    Eigen::Matrix3d noise;
    noise << n(rng), n(rng), n(rng), n(rng), n(rng), n(rng), n(rng), n(rng), n(rng);
    const Eigen::Matrix3d m = r + 1e-3 * noise;
    const Eigen::Matrix3d best = nearest_rotation(m);
    EXPECT_LT(rotation_angle_between(best, r), 5e-3);
    // No small rotation of the result is closer to m.
    const double d0 = (m - best).norm();
    for (int k = 0; k < 20; ++k) {
      const Eigen::Matrix3d other = best * so3_exp(1e-4 * cellalign::test::draw3(n, rng));
      EXPECT_GE((m - other).norm(), d0 - 1e-15);
    }
  }
}

TEST(Geometry, So3ExpLogRoundTrip) {
  std::mt19937_64 rng(9);
  std::normal_distribution<double> n(0.0, 1.0);
  const std::vector<double> angles{1e-300, 1e-20, 1e-15, 1e-13, 0.99e-12, 1.01e-12, 1e-10, 1e-8, 1e-6,
                                   1e-3,   0.1,   1.0,   2.0,   3.0,     kPi - 1e-6, kPi - 1e-9};
  for (const double theta : angles) {
    for (int i = 0; i < 100; ++i) {
      const Eigen::Vector3d axis = cellalign::test::draw3(n, rng).normalized();
      const Eigen::Vector3d w = theta * axis;
      const Eigen::Matrix3d r = so3_exp(w);
      EXPECT_LT(orthonormality_error(r), 4e-15);
      EXPECT_NEAR(r.determinant(), 1.0, 4e-15);
      const Eigen::Vector3d back = so3_log(r);
      // Absolute accuracy at rounding level, and relative accuracy for tiny angles.
      EXPECT_LT((back - w).norm(), 1e-14 + 1e-12 * theta) << "theta " << theta;
      EXPECT_LT(std::abs(back.norm() - theta), 1e-14 + 1e-12 * theta) << "theta " << theta;
    }
  }
  EXPECT_EQ(so3_exp(Eigen::Vector3d::Zero()), Eigen::Matrix3d::Identity());
  EXPECT_EQ(so3_log(Eigen::Matrix3d::Identity()), Eigen::Vector3d::Zero());
}

TEST(Geometry, So3AtPi) {
  // At exactly pi the sign of the axis is arbitrary; the rotation must survive.
  std::mt19937_64 rng(10);
  std::normal_distribution<double> n(0.0, 1.0);
  for (int i = 0; i < 100; ++i) {
    const Eigen::Vector3d axis = cellalign::test::draw3(n, rng).normalized();
    const Eigen::Matrix3d r = so3_exp(kPi * axis);
    const Eigen::Vector3d back = so3_log(r);
    EXPECT_NEAR(back.norm(), kPi, 1e-12);
    EXPECT_LT(std::min((back - kPi * axis).norm(), (back + kPi * axis).norm()), 1e-7);
    EXPECT_LT(max_abs_diff(so3_exp(back), r), 1e-14);
  }
  // Beyond pi the logarithm returns the shorter rotation the other way round.
  const Eigen::Vector3d w = so3_log(so3_exp(Eigen::Vector3d(0, 0, kPi + 0.5)));
  EXPECT_LT((w - Eigen::Vector3d(0, 0, 0.5 - kPi)).norm(), 1e-14);
}

TEST(Geometry, So3ExpMatchesElementaryRotation) {
  EXPECT_LT(max_abs_diff(so3_exp(Eigen::Vector3d(0, 0, deg_to_rad(30))), rot_z(30)), 1e-15);
  EXPECT_LT(max_abs_diff(so3_exp(Eigen::Vector3d(0, deg_to_rad(-70), 0)), rot_y(-70)), 1e-15);
  EXPECT_LT(max_abs_diff(so3_exp(Eigen::Vector3d(deg_to_rad(120), 0, 0)), rot_x(120)), 1e-15);
  const Eigen::Vector3d w(0.3, -0.2, 0.9);
  EXPECT_LT(max_abs_diff(so3_exp(-w), so3_exp(w).transpose()), 1e-15);
}

TEST(Geometry, RotationAngleBetween) {
  EXPECT_NEAR(rotation_angle_between(rot_z(10), rot_z(40)), deg_to_rad(30), 1e-14);
  EXPECT_NEAR(rotation_angle_between(rot_x(-20), rot_x(20)), deg_to_rad(40), 1e-14);
  EXPECT_NEAR(rotation_angle_between(rot_y(5), rot_y(5)), 0.0, 1e-14);
  const Eigen::Matrix3d r = rotation_from_kuka_abc(12, -34, 56);
  EXPECT_NEAR(rotation_angle_between(r, r * so3_exp(Eigen::Vector3d(0.1, 0.2, -0.2))), 0.3, 1e-14);
}

TEST(Geometry, TransformsMapPointsAndRoundTrip) {
  const KukaPose pose{100.0, -200.0, 300.0, 90.0, 0.0, 0.0};
  const Transform t = transform_from_kuka(pose);
  EXPECT_LT((t * Eigen::Vector3d(1, 0, 0) - Eigen::Vector3d(100, -199, 300)).norm(), 1e-12);
  EXPECT_LT((t.inverse() * (t * Eigen::Vector3d(5, 6, 7)) - Eigen::Vector3d(5, 6, 7)).norm(), 1e-12);

  const Transform m = make_transform(rot_y(30), Eigen::Vector3d(1, 2, 3));
  EXPECT_EQ(Eigen::Matrix3d(m.linear()), rot_y(30));
  EXPECT_EQ(m.translation(), Eigen::Vector3d(1, 2, 3));
  EXPECT_EQ(m.matrix().row(3), Eigen::RowVector4d(0, 0, 0, 1));

  const KukaPose back = kuka_from_transform(transform_from_kuka({1.5, 2.5, -3.5, 10.0, 20.0, -30.0}));
  EXPECT_EQ(back.x, 1.5);
  EXPECT_EQ(back.y, 2.5);
  EXPECT_EQ(back.z, -3.5);
  EXPECT_NEAR(back.a, 10.0, 1e-12);
  EXPECT_NEAR(back.b, 20.0, 1e-12);
  EXPECT_NEAR(back.c, -30.0, 1e-12);
}

TEST(Geometry, IsRigid) {
  EXPECT_TRUE(is_rigid(Eigen::Matrix4d::Identity(), 1e-12));
  const Transform t = transform_from_kuka({1059.33, -1170.31, 1173.08, -2.21, -1.85, 87.64});
  EXPECT_TRUE(is_rigid(t.matrix(), 1e-12));

  Eigen::Matrix4d scaled = t.matrix();
  scaled.topLeftCorner<3, 3>() *= 1.0 + 1e-6;
  EXPECT_FALSE(is_rigid(scaled, 1e-9));
  EXPECT_TRUE(is_rigid(scaled, 1e-5));

  Eigen::Matrix4d reflected = t.matrix();
  reflected.col(2).head<3>() *= -1.0;
  EXPECT_FALSE(is_rigid(reflected, 1e-6));

  Eigen::Matrix4d bottom = t.matrix();
  bottom(3, 0) = 1e-3;
  EXPECT_FALSE(is_rigid(bottom, 1e-2));
  bottom = t.matrix();
  bottom(3, 3) = 2.0;
  EXPECT_FALSE(is_rigid(bottom, 1e-2));

  Eigen::Matrix4d with_nan = t.matrix();
  with_nan(0, 3) = std::numeric_limits<double>::quiet_NaN();
  EXPECT_FALSE(is_rigid(with_nan, 1e-2));

  Eigen::Matrix4d sheared = Eigen::Matrix4d::Identity();
  sheared(0, 1) = 1e-4;
  EXPECT_FALSE(is_rigid(sheared, 1e-6));
  EXPECT_TRUE(is_rigid(sheared, 1e-3));
}

// Table 4 of the paper: flange poses (A, B, C in degrees; X, Y, Z in mm). Pose 6 is printed
// with y = +1338.22, a sign typo; -1338.22 fits the other five and the physical check below.
const std::array<KukaPose, 6> kTable4{{
    {1059.33, -1170.31, 1173.08, -2.21, -1.85, 87.64},
    {1012.76, -1349.55, 1452.22, -8.81, -8.57, 110.90},
    {533.75, -1143.72, 1150.89, -3.12, -6.81, 89.25},
    {581.64, -1320.48, 1432.41, -4.81, -6.87, 99.47},
    {134.45, -1133.24, 1143.89, 1.09, 0.23, 88.05},
    {102.64, -1338.22, 1495.01, 2.95, -5.64, 114.04},
}};

TEST(Geometry, PaperTable4PosesRoundTrip) {
  for (const KukaPose& p : kTable4) {
    const Transform t = transform_from_kuka(p);
    EXPECT_TRUE(is_rigid(t.matrix(), 1e-14));
    EXPECT_LT(orthonormality_error(t.linear()), 1e-15);
    EXPECT_NEAR(t.linear().determinant(), 1.0, 1e-15);
    const KukaPose back = kuka_from_transform(t);
    EXPECT_NEAR(back.a, p.a, 1e-9);
    EXPECT_NEAR(back.b, p.b, 1e-9);
    EXPECT_NEAR(back.c, p.c, 1e-9);
    EXPECT_EQ(back.x, p.x);
    EXPECT_EQ(back.y, p.y);
    EXPECT_EQ(back.z, p.z);
  }
}

TEST(Geometry, PaperPointsSeenFromTheFlange) {
  // Reference workpiece frame of the paper (rounded to 3 digits, hence nearest_rotation) and the
  // six reference points of Table 1 in that frame. Pose i of Table 4 is the flange pose from
  // which point i was observed, with the camera looking along flange +z from ~220 mm.
  Eigen::Matrix3d printed;
  printed << -0.0208, 0.0219, -0.999, -0.635, 0.772, 0.0296, 0.772, 0.635, -0.00156;
  const Eigen::Matrix3d r = nearest_rotation(printed);
  EXPECT_LT(max_abs_diff(r, printed), 2e-3);  // rounding only, not a different rotation
  const Transform base_from_workpiece = make_transform(r, Eigen::Vector3d(1543.204, -35.452, 1772.324));
  const std::array<Eigen::Vector3d, 6> points{{{376.748, -1453.768, 432.573},
                                               {668.369, -1432.380, 485.868},
                                               {347.762, -1452.732, 979.239},
                                               {679.321, -1421.106, 932.490},
                                               {349.300, -1456.201, 1395.856},
                                               {693.631, -1429.199, 1404.292}}};
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Transform base_from_flange = transform_from_kuka(kTable4[i]);
    const Eigen::Vector3d in_flange = base_from_flange.inverse() * (base_from_workpiece * points[i]);
    EXPECT_GT(in_flange.z(), 195.0) << "point " << i + 1 << ": " << in_flange.transpose();
    EXPECT_LT(in_flange.z(), 230.0) << "point " << i + 1 << ": " << in_flange.transpose();
    EXPECT_LT(std::abs(in_flange.x()), 50.0) << "point " << i + 1 << ": " << in_flange.transpose();
    EXPECT_LT(std::abs(in_flange.y()), 50.0) << "point " << i + 1 << ": " << in_flange.transpose();
  }
}

}  // namespace
}  // namespace cellalign
