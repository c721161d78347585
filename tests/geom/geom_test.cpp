// Miniball and normal cones against brute force and known configurations.
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <random>

#include "specstream/geom/miniball.hpp"

using Eigen::Vector3d;
using namespace specstream::geom;

namespace {

// Smallest ball with all of `s` (1..4 points) on its boundary, if it exists.
bool circumball(const std::vector<Vector3d>& s, Vector3d& c, double& r2) {
  const Vector3d q0 = s[0];
  const int m = int(s.size()) - 1;
  if (m == 0) {
    c = q0;
    r2 = 0;
    return true;
  }
  // c = q0 + sum_k l_k (s_k - q0), with 2 (s_k - q0) . (c - q0) = |s_k - q0|^2.
  Eigen::MatrixXd A(m, m);
  Eigen::VectorXd b(m);
  for (int i = 0; i < m; ++i) {
    const Vector3d vi = s[i + 1] - q0;
    b(i) = vi.squaredNorm();
    for (int k = 0; k < m; ++k) A(i, k) = 2 * vi.dot(s[k + 1] - q0);
  }
  Eigen::FullPivLU<Eigen::MatrixXd> lu(A);
  if (lu.rank() < m) return false;
  const Eigen::VectorXd l = lu.solve(b);
  c = q0;
  for (int k = 0; k < m; ++k) c += l(k) * (s[k + 1] - q0);
  r2 = (c - q0).squaredNorm();
  return true;
}

double brute_force_radius2(const std::vector<Vector3d>& p) {
  double best = std::numeric_limits<double>::infinity();
  const int n = int(p.size());
  auto try_set = [&](const std::vector<Vector3d>& s) {
    Vector3d c;
    double r2;
    if (!circumball(s, c, r2) || r2 >= best) return;
    for (const auto& q : p)
      if ((q - c).squaredNorm() > r2 * (1 + 1e-12) + 1e-15) return;
    best = r2;
  };
  for (int a = 0; a < n; ++a)
    for (int b = a; b < n; ++b)
      for (int c = b; c < n; ++c)
        for (int d = c; d < n; ++d) {
          std::vector<Vector3d> s{p[a]};
          if (b != a) s.push_back(p[b]);
          if (c != b) s.push_back(p[c]);
          if (d != c) s.push_back(p[d]);
          try_set(s);
        }
  return best;
}

// Narrowest cap holding unit vectors: determined by 2 or 3 of them on its rim.
double brute_force_cap(const std::vector<Vector3d>& n) {
  double best = M_PI;
  auto try_axis = [&](Vector3d axis) {
    axis.normalize();
    double min_dot = 1;
    for (const auto& v : n) min_dot = std::min(min_dot, axis.dot(v));
    best = std::min(best, std::acos(std::clamp(min_dot, -1.0, 1.0)));
  };
  for (size_t a = 0; a < n.size(); ++a)
    for (size_t b = a + 1; b < n.size(); ++b) {
      try_axis(n[a] + n[b]);
      for (size_t c = b + 1; c < n.size(); ++c) {
        Vector3d ax = (n[b] - n[a]).cross(n[c] - n[a]);
        if (ax.norm() < 1e-12) continue;
        if (ax.dot(n[a]) < 0) ax = -ax;
        try_axis(ax);
      }
    }
  return best;
}

Vector3d random_in_cap(std::mt19937_64& rng, const Vector3d& axis, double max_angle) {
  std::uniform_real_distribution<double> u(0, 1);
  const double z = 1 - u(rng) * (1 - std::cos(max_angle));
  const double phi = 2 * M_PI * u(rng);
  const double s = std::sqrt(std::max(0.0, 1 - z * z));
  const Vector3d e1 = axis.unitOrthogonal(), e2 = axis.cross(e1);
  return (z * axis + s * std::cos(phi) * e1 + s * std::sin(phi) * e2).normalized();
}

}  // namespace

TEST(Miniball, MatchesBruteForceOnRandomSets) {
  std::mt19937_64 rng(7);
  std::normal_distribution<double> g;
  MiniballSolver solver;
  for (int trial = 0; trial < 60; ++trial) {
    const int n = 3 + trial % 12;
    std::vector<Vector3d> p(n);
    for (auto& q : p) q = Vector3d(g(rng), g(rng), g(rng) * (trial % 3 == 0 ? 0.01 : 1.0));
    const Ball b = solver.solve(p);
    const double bf = brute_force_radius2(p);
    EXPECT_NEAR(b.squared_radius, bf, 1e-9 * (1 + bf)) << "trial " << trial;
    for (const auto& q : p) EXPECT_LE((q - b.centre).squaredNorm(), b.squared_radius * (1 + 1e-9) + 1e-12);
    ASSERT_GE(b.support_size, 1);
    for (int k = 0; k < b.support_size; ++k)
      EXPECT_NEAR((p[b.support[k]] - b.centre).squaredNorm(), b.squared_radius, 1e-9 * (1 + bf));
  }
}

TEST(Miniball, LargeSetContainsAllAndFirstHintGivesSameBall) {
  std::mt19937_64 rng(11);
  std::normal_distribution<double> g;
  std::vector<Vector3d> p(20000);
  for (auto& q : p) q = Vector3d(g(rng), 2 * g(rng), 0.5 * g(rng));
  MiniballSolver solver;
  const Ball b = solver.solve(p);
  for (const auto& q : p) ASSERT_LE((q - b.centre).squaredNorm(), b.squared_radius * (1 + 1e-12));
  std::vector<uint32_t> first(b.support.begin(), b.support.begin() + b.support_size);
  const Ball b2 = solver.solve(p, first);
  EXPECT_NEAR(b2.squared_radius, b.squared_radius, 1e-12 * b.squared_radius);
  EXPECT_LT((b2.centre - b.centre).norm(), 1e-9);
  // A subset's support set is not enough on its own: hinting a wrong point must not matter.
  const uint32_t wrong[] = {0, 1, 2};
  const Ball b3 = solver.solve(p, wrong);
  EXPECT_NEAR(b3.squared_radius, b.squared_radius, 1e-12 * b.squared_radius);
}

TEST(NormalCone, NarrowestCapMatchesBruteForce) {
  std::mt19937_64 rng(3);
  std::normal_distribution<double> g;
  for (int trial = 0; trial < 80; ++trial) {
    const Vector3d axis = Vector3d(g(rng), g(rng), g(rng)).normalized();
    const double spread = 0.05 + 1.4 * (trial % 10) / 10.0;  // up to ~80 degrees
    std::vector<Vector3d> n(4 + trial % 15);
    for (auto& v : n) v = random_in_cap(rng, axis, spread);
    const NormalCone c = normal_cone(n);
    EXPECT_NEAR(c.half_angle, brute_force_cap(n), 1e-7) << "trial " << trial;
    EXPECT_NEAR(c.half_angle, cone_half_angle(c.axis, n), 1e-12);
  }
}

TEST(NormalCone, CircleAtKnownAngle) {
  std::mt19937_64 rng(5);
  for (double theta : {0.01, 0.3, M_PI / 4, 1.2, 1.5}) {
    std::vector<Vector3d> n;
    for (int k = 0; k < 7; ++k) {
      const double phi = 2 * M_PI * k / 7 + 0.1;
      n.emplace_back(std::sin(theta) * std::cos(phi), std::sin(theta) * std::sin(phi),
                     std::cos(theta));
    }
    for (int k = 0; k < 200; ++k) n.push_back(random_in_cap(rng, Vector3d::UnitZ(), theta * 0.99));
    const NormalCone c = normal_cone(n);
    EXPECT_NEAR(c.half_angle, theta, 1e-9);
    EXPECT_NEAR(c.axis.z(), 1.0, 1e-9);
    // Float input gives the same cone to float precision.
    std::vector<Eigen::Vector3f> nf;
    for (const auto& v : n) nf.push_back(v.cast<float>());
    EXPECT_NEAR(normal_cone(nf).half_angle, theta, 1e-5);
  }
}

TEST(NormalCone, DegenerateConfigurations) {
  const std::vector<Vector3d> one{Vector3d(0, 1, 0)};
  EXPECT_EQ(normal_cone(one).half_angle, 0.0);
  EXPECT_NEAR(normal_cone(one).axis.y(), 1.0, 1e-15);
  const std::vector<Vector3d> same(50, Vector3d(0, 0, -1));
  EXPECT_NEAR(normal_cone(same).half_angle, 0.0, 1e-12);
  const std::vector<Vector3d> opposite{Vector3d(0, 0, 1), Vector3d(0, 0, -1)};
  EXPECT_GE(normal_cone(opposite).half_angle, M_PI / 2);
  const std::vector<Vector3d> octa{Vector3d::UnitX(), -Vector3d::UnitX(), Vector3d::UnitY(),
                                   -Vector3d::UnitY(), Vector3d::UnitZ(), -Vector3d::UnitZ()};
  EXPECT_EQ(normal_cone(octa).half_angle, M_PI);
  // Slightly more than a hemisphere: fails the pi/2 aperture condition whichever axis is found.
  std::vector<Vector3d> wide;
  for (int k = 0; k < 12; ++k) {
    const double phi = 2 * M_PI * k / 12;
    wide.emplace_back(std::cos(phi), std::sin(phi), -0.05);
  }
  wide.emplace_back(0, 0, 1);
  EXPECT_GT(normal_cone(wide).half_angle, M_PI / 2);
  EXPECT_EQ(normal_cone(std::span<const Vector3d>()).half_angle, 0.0);
}

TEST(NormalCone, EnclosingConeContainsBoth) {
  std::mt19937_64 rng(9);
  std::normal_distribution<double> g;
  std::uniform_real_distribution<double> u(0.0, 0.8);
  for (int trial = 0; trial < 200; ++trial) {
    NormalCone a{Vector3d(g(rng), g(rng), g(rng)).normalized(), u(rng)};
    NormalCone b{Vector3d(g(rng), g(rng), g(rng)).normalized(), u(rng)};
    const NormalCone c = enclosing_cone(a, b);
    for (const NormalCone* k : {&a, &b}) {
      const Vector3d e1 = k->axis.unitOrthogonal(), e2 = k->axis.cross(e1);
      for (int s = 0; s < 16; ++s) {
        const double phi = 2 * M_PI * s / 16;
        const Vector3d d = std::cos(k->half_angle) * k->axis +
                           std::sin(k->half_angle) * (std::cos(phi) * e1 + std::sin(phi) * e2);
        EXPECT_LE(std::acos(std::clamp(c.axis.dot(d), -1.0, 1.0)), c.half_angle + 1e-9);
      }
    }
    // Never wider than needed: the larger cone when one holds the other, else (a + b + d) / 2.
    const double d = std::acos(std::clamp(a.axis.dot(b.axis), -1.0, 1.0));
    const double tight = std::max({a.half_angle, b.half_angle,
                                   0.5 * (a.half_angle + b.half_angle + d)});
    EXPECT_LE(c.half_angle, tight + 1e-12);
    if (d + b.half_angle > a.half_angle && d + a.half_angle > b.half_angle) {
      EXPECT_NEAR(c.half_angle, 0.5 * (a.half_angle + b.half_angle + d), 1e-12);
    }
  }
}
