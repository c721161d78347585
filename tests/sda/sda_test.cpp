// Tests of the patch frame, min-area rectangle, grid sizing, grid sampling and the SDA solver.
#include "specstream/sda/sda.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <numbers>
#include <random>
#include <thread>
#include <tuple>
#include <vector>

#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
// Counting allocator: lets the tests prove that a warmed-up SdaSolver::fit allocates nothing.
static std::atomic<long> g_allocs{0};
void* operator new(std::size_t n) {
  ++g_allocs;
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }

using namespace specstream::sda;
using Eigen::Vector2d;
using Eigen::Vector3d;

namespace {

constexpr double kPi = std::numbers::pi;

double brute_force_min_area(const std::vector<Vector2d>& pts, double* best_angle) {
  double best = 1e300;
  const int steps = 6000;
  for (int s = 0; s < steps; ++s) {
    const double a = (kPi / 2) * s / steps;
    const double c = std::cos(a), sn = std::sin(a);
    double u0 = 1e300, u1 = -1e300, v0 = 1e300, v1 = -1e300;
    for (const auto& p : pts) {
      const double u = c * p.x() + sn * p.y(), v = -sn * p.x() + c * p.y();
      u0 = std::min(u0, u);
      u1 = std::max(u1, u);
      v0 = std::min(v0, v);
      v1 = std::max(v1, v);
    }
    const double area = (u1 - u0) * (v1 - v0);
    if (area < best) {
      best = area;
      if (best_angle) *best_angle = a;
    }
  }
  return best;
}

}  // namespace

TEST(PatchFrame, RoundTripAndNormals) {
  Rect2 box;
  std::vector<Vector3d> pts;
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> U(-1, 1);
  const Vector3d axis = Vector3d(0.3, -0.5, 0.8).normalized();
  for (int k = 0; k < 200; ++k) pts.emplace_back(1000 + U(rng), -500 + 2 * U(rng), 3 * U(rng));
  const PatchFrame f = make_patch_frame(axis, pts, box);
  EXPECT_NEAR((f.axis_n - axis).norm(), 0, 1e-12);
  EXPECT_NEAR(f.axis_u.dot(f.axis_v), 0, 1e-12);
  EXPECT_NEAR(f.axis_u.norm(), 1, 1e-12);
  EXPECT_NEAR((f.axis_u.cross(f.axis_v) - f.axis_n).norm(), 0, 1e-12);  // right-handed
  EXPECT_EQ(box.u0, 0);
  EXPECT_EQ(box.v0, 0);
  EXPECT_GE(box.width(), box.height());
  double hsum = 0;
  for (const auto& p : pts) {
    const Vector3d l = f.to_local(p);
    EXPECT_GE(l.x(), -1e-9);
    EXPECT_LE(l.x(), box.u1 + 1e-9);
    EXPECT_GE(l.y(), -1e-9);
    EXPECT_LE(l.y(), box.v1 + 1e-9);
    EXPECT_NEAR((f.to_world(l.x(), l.y(), l.z()) - p).norm(), 0, 1e-9);
    hsum += l.z();
  }
  EXPECT_NEAR(hsum / pts.size(), 0, 1e-9);  // base plane through the centroid
  // Height field h = 0.5 u: normal is (-0.5, 0, 1) normalised in local axes.
  const Vector3d n = f.normal_to_world(0.5, 0);
  const Vector3d nl = f.direction_to_local(n);
  EXPECT_NEAR((nl - Vector3d(-0.5, 0, 1).normalized()).norm(), 0, 1e-12);
  // The box touches the points on all four sides (tight).
  double umax = 0, vmax = 0;
  for (const auto& p : pts) {
    umax = std::max(umax, f.to_local(p).x());
    vmax = std::max(vmax, f.to_local(p).y());
  }
  EXPECT_NEAR(umax, box.u1, 1e-9);
  EXPECT_NEAR(vmax, box.v1, 1e-9);
}

TEST(PatchFrame, DegenerateAxisFallsBack) {
  Rect2 box;
  std::vector<Vector3d> pts = {{0, 0, 0}, {1, 0, 0}, {0, 2, 0}};
  const PatchFrame f = make_patch_frame(Vector3d::Zero(), pts, box);
  EXPECT_NEAR((f.axis_n - Vector3d::UnitZ()).norm(), 0, 1e-12);
  const PatchFrame g = make_patch_frame(Vector3d::UnitZ(), {}, box);
  EXPECT_EQ(box.width(), 0);
  EXPECT_TRUE(g.origin.allFinite());
}

TEST(MinAreaRect, KnownRotatedRectangles) {
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> U(0, 1);
  for (double angle : {0.0, 0.1, 0.5, kPi / 4, 1.2, 1.5, 2.0, -0.7}) {
    const double w = 3.0, h = 1.25;
    const double c = std::cos(angle), s = std::sin(angle);
    std::vector<Vector2d> pts;
    auto put = [&](double x, double y) { pts.emplace_back(5 + c * x - s * y, -2 + s * x + c * y); };
    put(0, 0);
    put(w, 0);
    put(0, h);
    put(w, h);
    for (int k = 0; k < 300; ++k) put(w * U(rng), h * U(rng));
    const MinAreaRect r = min_area_rectangle(pts);
    EXPECT_NEAR(r.box.width() * r.box.height(), w * h, 1e-9) << "angle " << angle;
    // The rectangle's side direction equals the input angle modulo pi/2.
    double d = std::fmod(angle - r.angle, kPi / 2);
    if (d < 0) d += kPi / 2;
    EXPECT_LT(std::min(d, kPi / 2 - d), 1e-9) << "angle " << angle;
    const double sides[2] = {std::min(r.box.width(), r.box.height()),
                             std::max(r.box.width(), r.box.height())};
    EXPECT_NEAR(sides[0], h, 1e-9);
    EXPECT_NEAR(sides[1], w, 1e-9);
    // Every point is inside the reported box in the rotated coordinates.
    const double ca = std::cos(r.angle), sa = std::sin(r.angle);
    for (const auto& p : pts) {
      const double u = ca * p.x() + sa * p.y(), v = -sa * p.x() + ca * p.y();
      EXPECT_GE(u, r.box.u0 - 1e-9);
      EXPECT_LE(u, r.box.u1 + 1e-9);
      EXPECT_GE(v, r.box.v0 - 1e-9);
      EXPECT_LE(v, r.box.v1 + 1e-9);
    }
  }
}

TEST(MinAreaRect, RandomSetsMatchBruteForce) {
  std::mt19937_64 rng(3);
  std::normal_distribution<double> N(0, 1);
  for (int trial = 0; trial < 20; ++trial) {
    std::vector<Vector2d> pts;
    const double sx = 0.2 + 2 * std::abs(N(rng)), sy = 0.2 + std::abs(N(rng));
    const double a = N(rng);
    const int n = 5 + trial * 10;
    for (int k = 0; k < n; ++k) {
      const double x = sx * N(rng), y = sy * N(rng);
      pts.emplace_back(std::cos(a) * x - std::sin(a) * y, std::sin(a) * x + std::cos(a) * y);
    }
    const MinAreaRect r = min_area_rectangle(pts);
    const double area = r.box.width() * r.box.height();
    const double brute = brute_force_min_area(pts, nullptr);
    EXPECT_LE(area, brute * (1 + 1e-12)) << trial;  // exact beats any sampled angle
    EXPECT_GE(area, brute * (1 - 2e-3)) << trial;   // and the fine sweep gets close
  }
}

TEST(MinAreaRect, Degenerate) {
  EXPECT_EQ(min_area_rectangle({}).box.width(), 0);
  std::vector<Vector2d> one = {{2, 3}};
  EXPECT_EQ(min_area_rectangle(one).box.u0, 2);
  std::vector<Vector2d> line = {{0, 0}, {1, 1}, {2, 2}, {3, 3}};
  const MinAreaRect r = min_area_rectangle(line);
  EXPECT_NEAR(r.box.width() * r.box.height(), 0, 1e-12);
  EXPECT_NEAR(std::max(r.box.width(), r.box.height()), 3 * std::sqrt(2.0), 1e-12);
  std::vector<Vector2d> nan = {{0, 0}, {NAN, 1}, {1, 0}, {0, 1}};
  EXPECT_NEAR(min_area_rectangle(nan).box.width() * min_area_rectangle(nan).box.height(), 1.0,
              1e-12);
}

TEST(Grid, SizeRule) {
  // s1 = 2, s2 = 1, n = 200, kappa = 1: K = sqrt(100) = 10 -> 20 x 10.
  GridSize g = grid_size(2, 1, 200);
  EXPECT_EQ(g.nu, 20);
  EXPECT_EQ(g.nv, 10);
  g = grid_size(2, 1, 200, 2.0);
  EXPECT_EQ(g.nu, 40);
  EXPECT_EQ(g.nv, 20);
  g = grid_size(2.05, 1, 200);  // ceil
  EXPECT_EQ(g.nu, 21);
  g = grid_size(1, 1, 1);  // at least 2 x 2
  EXPECT_EQ(g.nu, 2);
  EXPECT_EQ(g.nv, 2);
  g = grid_size(1e6, 1e-6, 100);  // a sliver: never more cells per side than samples
  EXPECT_LE(g.nu, 100);
  EXPECT_EQ(g.nv, 2);
  g = grid_size(0, 0, 100);
  EXPECT_EQ(g.nu, 10);
  EXPECT_EQ(g.nv, 10);
  const Rect2 b = grow_box({0, 0, 10, 4}, 0.1);
  EXPECT_DOUBLE_EQ(b.u0, -1);
  EXPECT_DOUBLE_EQ(b.v1, 4.4);
}

TEST(Grid, SampleIsBilinearWithSlopes) {
  HeightGrid g;
  g.set_geometry({-1, 2, 3, 5}, {8, 6});
  EXPECT_DOUBLE_EQ(g.du, 0.5);
  EXPECT_DOUBLE_EQ(g.dv, 0.5);
  auto f = [](double u, double v) { return 0.5 + 0.25 * u - 0.75 * v + 0.125 * u * v; };
  for (int j = 0; j < g.nv; ++j)
    for (int i = 0; i < g.nu; ++i) g.at(i, j) = float(f(g.node_u(i), g.node_v(j)));
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> U(0, 1);
  for (int k = 0; k < 200; ++k) {
    const double u = g.node_u(0) + U(rng) * (g.node_u(7) - g.node_u(0));
    const double v = g.node_v(0) + U(rng) * (g.node_v(5) - g.node_v(0));
    double hu, hv;
    EXPECT_NEAR(g.sample(u, v, &hu, &hv), f(u, v), 1e-5);
    EXPECT_NEAR(hu, 0.25 + 0.125 * v, 1e-5);
    EXPECT_NEAR(hv, -0.75 + 0.125 * u, 1e-5);
  }
  // Clamped outside the node hull.
  EXPECT_NEAR(g.sample(-100, 2.0), g.at(0, 0), 1e-6);
  EXPECT_NEAR(g.sample(100, 100), g.at(7, 5), 1e-6);
}

// sample() multiplies by the inverse cell sizes: set_cells must keep them with du and dv, or a
// grid whose cells were set after set_geometry (a decoded record, an inverse FFT) would be
// sampled with the old spacing.
TEST(Grid, SetCellsKeepsTheInverseCellSizesSampleUses) {
  HeightGrid g;
  g.set_geometry({0, 0, 1, 1}, {4, 4});
  EXPECT_DOUBLE_EQ(g.inv_du, 4.0);
  for (int j = 0; j < 4; ++j)
    for (int i = 0; i < 4; ++i) g.at(i, j) = float(i + 10 * j);
  g.set_cells(-2.0, 1.0, 0.5, 0.25);
  EXPECT_DOUBLE_EQ(g.inv_du, 2.0);
  EXPECT_DOUBLE_EQ(g.inv_dv, 4.0);
  // Node (i, j) is now at (-2 + (i + 0.5) * 0.5, 1 + (j + 0.5) * 0.25).
  double hu = 0, hv = 0;
  EXPECT_DOUBLE_EQ(g.sample(g.node_u(2), g.node_v(1), &hu, &hv), 12.0);
  EXPECT_DOUBLE_EQ(hu, 1.0 / 0.5);
  EXPECT_DOUBLE_EQ(hv, 10.0 / 0.25);
  EXPECT_DOUBLE_EQ(g.sample(-2.0 + 1.25 * 0.5, 1.0 + 2.5 * 0.25), 20.75);  // (i, j) = (0.75, 2)
}

namespace {

struct Surface {
  const char* name;
  double (*h)(double, double);
};
double paraboloid(double u, double v) {
  return 0.3 * ((u - 0.4) * (u - 0.4) + 0.5 * (v - 0.6) * (v - 0.6)) + 0.1 * u;
}
double sinusoid(double u, double v) {
  return 0.02 * std::sin(2 * kPi * 1.5 * u) * std::cos(2 * kPi * v) + 0.05 * v;
}

// RMS of grid.sample(u, v) - h over the samples, relative to the domain diagonal.
double sda_rms_relative(double (*h)(double, double), size_t n, double kappa, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> U(0, 1);
  std::vector<Vector3d> s(n);
  const double w = 1.0, hh = 0.8;
  for (auto& p : s) {
    const double u = w * U(rng), v = hh * U(rng);
    p = {u, v, h(u, v)};
  }
  const Rect2 box{0, 0, w, hh};
  HeightGrid g;
  g.set_geometry(box, grid_size(w, hh, n, kappa));
  SdaSolver solver;
  solver.fit(s, g);
  double e2 = 0;
  for (const auto& p : s) {
    const double d = g.sample(p.x(), p.y()) - p.z();
    e2 += d * d;
  }
  return std::sqrt(e2 / n) / std::hypot(w, hh);
}

}  // namespace

TEST(Sda, AccuracyOnSmoothSurfaces) {
  for (Surface surf : {Surface{"paraboloid", paraboloid}, Surface{"sinusoid", sinusoid}}) {
    for (double kappa : {1.0, 2.0}) {
      const double rel = sda_rms_relative(surf.h, 2500, kappa, 42);
      std::printf("[ figure ] SDA RMS error %s, n=2500, kappa=%.0f: %.4f%% of the diagonal\n",
                  surf.name, kappa, 100 * rel);
      EXPECT_LE(rel, 0.0005) << surf.name << " kappa " << kappa;
    }
  }
}

TEST(Sda, EveryCellFilledOnSparseAndOddGrids) {
  std::mt19937_64 rng(9);
  std::uniform_real_distribution<double> U(0, 1);
  SdaSolver solver;
  for (auto [nu, nv, n] : {std::tuple{37, 23, 5}, std::tuple{2, 2, 1}, std::tuple{129, 3, 2},
                           std::tuple{64, 64, 1}, std::tuple{5, 97, 40}}) {
    std::vector<Vector3d> s;
    for (int k = 0; k < n; ++k) s.emplace_back(U(rng), U(rng), U(rng));
    HeightGrid g;
    g.set_geometry({0, 0, 1, 1}, {nu, nv});
    solver.fit(s, g);
    double lo = 1e9, hi = -1e9;
    for (float x : g.h) {
      ASSERT_TRUE(std::isfinite(x));
      lo = std::min(lo, double(x));
      hi = std::max(hi, double(x));
    }
    // Convex combinations of the samples: never outside their range.
    double slo = 1e9, shi = -1e9;
    for (const auto& p : s) {
      slo = std::min(slo, p.z());
      shi = std::max(shi, p.z());
    }
    EXPECT_GE(lo, slo - 1e-6);
    EXPECT_LE(hi, shi + 1e-6);
    if (n == 1) {
      EXPECT_NEAR(hi - lo, 0, 1e-6);  // one sample: a constant grid
    }
  }
  // No samples (or only non-finite ones): the base plane.
  HeightGrid g;
  g.set_geometry({0, 0, 1, 1}, {10, 10});
  std::vector<Vector3d> bad = {{NAN, 0, 1}, {0.5, 0.5, INFINITY}};
  solver.fit(bad, g);
  for (float x : g.h) EXPECT_EQ(x, 0.0f);
}

TEST(Sda, DenseSamplesReproduceAConstantAndAPlaneClosely) {
  std::mt19937_64 rng(13);
  std::uniform_real_distribution<double> U(0, 1);
  std::vector<Vector3d> s;
  for (int k = 0; k < 4000; ++k) {
    const double u = U(rng), v = U(rng);
    s.emplace_back(u, v, 0.2 + 0.1 * u - 0.3 * v);
  }
  HeightGrid g;
  g.set_geometry({0, 0, 1, 1}, grid_size(1, 1, s.size()));
  SdaSolver solver;
  solver.fit(s, g);
  double maxerr = 0;
  for (int j = 1; j + 1 < g.nv; ++j)
    for (int i = 1; i + 1 < g.nu; ++i) {
      const double e = g.at(i, j) - (0.2 + 0.1 * g.node_u(i) - 0.3 * g.node_v(j));
      maxerr = std::max(maxerr, std::abs(e));
    }
  // Weighted averages of a plane sit on the plane at the weighted sample centroid, at most a
  // cell away from the node: error bounded by slope * cell.
  EXPECT_LT(maxerr, 0.32 * g.du);
}

TEST(Sda, WarmFitAllocatesNothingAndIsDeterministic) {
  std::mt19937_64 rng(17);
  std::uniform_real_distribution<double> U(0, 1);
  std::vector<Vector3d> s;
  for (int k = 0; k < 2500; ++k) {
    const double u = U(rng), v = U(rng);
    s.emplace_back(u, v, paraboloid(u, v));
  }
  HeightGrid g;
  g.set_geometry({0, 0, 1, 1}, {50, 50});
  SdaSolver solver;
  solver.fit(s, g);
  const std::vector<float> first = g.h;
  const long before = g_allocs.load();
  for (int r = 0; r < 5; ++r) solver.fit(s, g);
  EXPECT_EQ(g_allocs.load() - before, 0);
  EXPECT_EQ(g.h, first);

  // Two threads with their own solvers give bit-identical grids.
  std::vector<float> a, b;
  auto run = [&](std::vector<float>& out) {
    SdaSolver sv;
    HeightGrid gg;
    gg.set_geometry({0, 0, 1, 1}, {50, 50});
    for (int r = 0; r < 20; ++r) sv.fit(s, gg);
    out = gg.h;
  };
  std::thread t1(run, std::ref(a)), t2(run, std::ref(b));
  t1.join();
  t2.join();
  EXPECT_EQ(a, first);
  EXPECT_EQ(b, first);
}

namespace {

// The splat / pull / push approximation as plainly stated (every tap bounds- and hole-tested,
// every push weight computed where it is used): the solver's faster loops must give its bits.
std::vector<float> plain_sda(const std::vector<Vector3d>& samples, const HeightGrid& geometry) {
  struct Level {
    int nu, nv;
    std::vector<double> w, wh;
  };
  std::vector<Level> L;
  for (int a = geometry.nu, b = geometry.nv;; a = (a + 1) / 2, b = (b + 1) / 2) {
    L.push_back(
        {a, b, std::vector<double>(size_t(a) * b, 0.0), std::vector<double>(size_t(a) * b, 0.0)});
    if (a == 1 && b == 1) break;
  }
  const int nu = geometry.nu, nv = geometry.nv;
  for (const Vector3d& s : samples) {
    int i, j;
    double fx, fy;
    HeightGrid::locate(s.x(), geometry.u0, geometry.inv_du, nu, i, fx);
    HeightGrid::locate(s.y(), geometry.v0, geometry.inv_dv, nv, j, fy);
    const int i1 = std::min(i + 1, nu - 1), j1 = std::min(j + 1, nv - 1);
    const double w[4] = {(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy};
    const size_t k[4] = {size_t(j) * nu + i, size_t(j) * nu + i1, size_t(j1) * nu + i,
                         size_t(j1) * nu + i1};
    for (int q = 0; q < 4; ++q) {
      L[0].w[k[q]] += w[q];
      L[0].wh[k[q]] += w[q] * s.z();
    }
  }
  auto normalise = [](Level& l) {
    bool holes = false;
    for (size_t k = 0; k < l.w.size(); ++k) {
      if (l.w[k] > 0)
        l.wh[k] /= l.w[k];
      else
        holes = true;
    }
    return holes;
  };
  const double tap[4] = {0.25, 0.75, 0.75, 0.25};
  size_t top = 0;
  for (bool holes = normalise(L[0]); holes && top + 1 < L.size(); holes = normalise(L[++top])) {
    const Level& F = L[top];
    Level& C = L[top + 1];
    for (int J = 0; J < C.nv; ++J)
      for (int I = 0; I < C.nu; ++I) {
        double w = 0, wh = 0;
        for (int b = 0; b < 4; ++b)
          for (int a = 0; a < 4; ++a) {
            const int i = 2 * I - 1 + a, j = 2 * J - 1 + b;
            if (i < 0 || i >= F.nu || j < 0 || j >= F.nv) continue;
            const size_t k = size_t(j) * F.nu + i;
            const double fw = std::min(F.w[k], 1.0);
            if (fw <= 0) continue;
            const double t = tap[a] * tap[b] * fw;
            w += t;
            wh += t * F.wh[k];
          }
        C.w[size_t(J) * C.nu + I] = w;
        C.wh[size_t(J) * C.nu + I] = wh;
      }
  }
  for (size_t r = top; r-- > 0;) {
    Level& F = L[r];
    const Level& C = L[r + 1];
    for (int j = 0; j < F.nv; ++j)
      for (int i = 0; i < F.nu; ++i) {
        const double cy = std::clamp((j + 0.5) * 0.5 - 0.5, 0.0, double(C.nv - 1));
        const int J0 = std::min(int(cy), std::max(C.nv - 2, 0)), J1 = std::min(J0 + 1, C.nv - 1);
        const double cx = std::clamp((i + 0.5) * 0.5 - 0.5, 0.0, double(C.nu - 1));
        const int I0 = std::min(int(cx), std::max(C.nu - 2, 0)), I1 = std::min(I0 + 1, C.nu - 1);
        const double fx = cx - I0, fy = cy - J0;
        auto ch = [&](int I, int J) { return C.wh[size_t(J) * C.nu + I]; };
        const double a = ch(I0, J0) * (1 - fx) + ch(I1, J0) * fx;
        const double b = ch(I0, J1) * (1 - fx) + ch(I1, J1) * fx;
        const double coarse = a * (1 - fy) + b * fy;
        const size_t k = size_t(j) * F.nu + i;
        const double w = std::min(F.w[k], 1.0);
        F.wh[k] = w > 0 ? w * F.wh[k] + (1 - w) * coarse : coarse;
      }
  }
  return std::vector<float>(L[0].wh.begin(), L[0].wh.end());
}

}  // namespace

TEST(Sda, GivesTheBitsOfThePlainStatementOfSplatPullPush) {
  std::mt19937_64 rng(23);
  std::uniform_real_distribution<double> U(0, 1);
  SdaSolver solver;
  int grids = 0;
  // Sparse to dense (pull levels from one to many), odd and even sizes, thin grids, and one
  // a patch of the benchmark has (120 x 112 for about 14,000 samples).
  for (auto [nu, nv, n] : {std::tuple{120, 112, 14000}, std::tuple{120, 112, 1500},
                           std::tuple{37, 23, 5}, std::tuple{37, 23, 900}, std::tuple{13, 11, 60},
                           std::tuple{129, 3, 40}, std::tuple{3, 97, 40}, std::tuple{2, 2, 1},
                           std::tuple{64, 64, 64}, std::tuple{255, 17, 3000}}) {
    std::vector<Vector3d> s;
    for (int k = 0; k < n; ++k) {
      const double u = U(rng), v = U(rng);
      s.emplace_back(u, v, sinusoid(u, v) + 0.01 * U(rng));
    }
    HeightGrid g;
    g.set_geometry({0, 0, 1, 1}, {nu, nv});
    solver.fit(s, g);
    const std::vector<float> want = plain_sda(s, g);
    ASSERT_EQ(g.h.size(), want.size());
    size_t differ = 0;
    for (size_t k = 0; k < want.size(); ++k)
      differ += std::memcmp(&g.h[k], &want[k], sizeof(float)) != 0;
    EXPECT_EQ(differ, 0u) << nu << " x " << nv << ", " << n << " samples";
    ++grids;
  }
  EXPECT_EQ(grids, 10);
}
