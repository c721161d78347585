// Simple seeded surface samplers with exact normals for the bsp and layout tests.
#pragma once

#include <cmath>
#include <cstdint>
#include <random>
#include <vector>

#include "specstream/geom/point.hpp"

namespace specstream::samplers {

inline Point make_point(double x, double y, double z, double nx, double ny, double nz) {
  Point q;
  q.p[0] = x;
  q.p[1] = y;
  q.p[2] = z;
  const double l = std::sqrt(nx * nx + ny * ny + nz * nz);
  q.n[0] = float(nx / l);
  q.n[1] = float(ny / l);
  q.n[2] = float(nz / l);
  return q;
}

// Uniform on the sphere of radius r.
inline std::vector<Point> sample_sphere(size_t n, double r, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> g;
  std::vector<Point> pts;
  pts.reserve(n);
  while (pts.size() < n) {
    double x = g(rng), y = g(rng), z = g(rng);
    const double l = std::sqrt(x * x + y * y + z * z);
    if (l < 1e-12) continue;
    x /= l;
    y /= l;
    z /= l;
    pts.push_back(make_point(r * x, r * y, r * z, x, y, z));
  }
  return pts;
}

// Uniform (by area) on the torus with radii R (tube centre) and r (tube), axis z.
inline std::vector<Point> sample_torus(size_t n, double R, double r, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  std::vector<Point> pts;
  pts.reserve(n);
  while (pts.size() < n) {
    const double th = 2 * M_PI * u(rng), ph = 2 * M_PI * u(rng);
    // Area element is proportional to R + r cos(ph): rejection keeps the density uniform.
    if (u(rng) * (R + r) > R + r * std::cos(ph)) continue;
    const double nx = std::cos(ph) * std::cos(th), ny = std::cos(ph) * std::sin(th),
                 nz = std::sin(ph);
    const double cx = R * std::cos(th), cy = R * std::sin(th);
    pts.push_back(make_point(cx + r * nx, cy + r * ny, r * nz, nx, ny, nz));
  }
  return pts;
}

// Height field z = f(x, y) on [x0, x1] x [y0, y1], uniform in (x, y), exact normals.
template <class F, class Fx, class Fy>
std::vector<Point> sample_height(size_t n, double x0, double x1, double y0, double y1, F f, Fx fx,
                                 Fy fy, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> ux(x0, x1), uy(y0, y1);
  std::vector<Point> pts;
  pts.reserve(n);
  for (size_t i = 0; i < n; ++i) {
    const double x = ux(rng), y = uy(rng);
    pts.push_back(make_point(x, y, f(x, y), -fx(x, y), -fy(x, y), 1.0));
  }
  return pts;
}

// Flat for x < 0, bumpy (slopes up to 2, i.e. normals up to 63 degrees off z) for x >= 0, on
// [-1, 1] x [0, 1].
inline std::vector<Point> sample_flat_and_bumpy(size_t n, uint64_t seed) {
  const double a = 0.08, w = 2 * M_PI * 4;
  auto f = [=](double x, double y) { return x < 0 ? 0.0 : a * std::sin(w * x) * std::sin(w * y); };
  auto fx = [=](double x, double y) {
    return x < 0 ? 0.0 : a * w * std::cos(w * x) * std::sin(w * y);
  };
  auto fy = [=](double x, double y) {
    return x < 0 ? 0.0 : a * w * std::sin(w * x) * std::cos(w * y);
  };
  return sample_height(n, -1, 1, 0, 1, f, fx, fy, seed);
}

}  // namespace specstream::samplers
