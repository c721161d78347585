// Patch surfaces for the blend's tests: random ones (frames turned a little from the identity
// near the origin, grids of random size and values, weights that go below zero and hit exact
// zeros), and flat ones whose blends are known exactly.
#pragma once

#include <random>

#include "specstream/blend/blend.hpp"

namespace specstream::blend {

// A frame turned from the identity by a small random rotation, near the origin.
inline sda::PatchFrame random_frame(std::mt19937& rng) {
  std::normal_distribution<double> tilt(0.0, 0.2), shift(0.0, 0.3);
  Eigen::Vector3d n(tilt(rng), tilt(rng), 1.0);
  n.normalize();
  Eigen::Vector3d u = Eigen::Vector3d(1, tilt(rng), 0) - n * n.x();
  u.normalize();
  sda::PatchFrame f;
  f.origin = {shift(rng), shift(rng), 0.1 * shift(rng)};
  f.axis_n = n;
  f.axis_u = u;
  f.axis_v = n.cross(u);
  return f;
}

inline void random_grid(std::mt19937& rng, const sda::Rect2& box, int max_side, double lo,
                        double hi, sda::HeightGrid& g) {
  std::uniform_int_distribution<int> side(2, max_side);
  g.set_geometry(box, {side(rng), side(rng)});
  std::uniform_real_distribution<double> value(lo, hi);
  for (float& h : g.h) h = float(value(rng));
}

inline PatchSurface random_surface(std::mt19937& rng) {
  std::uniform_real_distribution<double> half(0.2, 1.0), grow(0.05, 0.3);
  PatchSurface s;
  s.frame = random_frame(rng);
  const double hu = half(rng), hv = half(rng);
  s.interior = {-hu, -hv, hu, hv};
  s.extended = {-hu - grow(rng), -hv - grow(rng), hu + grow(rng), hv + grow(rng)};
  random_grid(rng, s.extended, 40, -0.2, 0.2, s.height);
  // Weights below zero and exact zeros exercise max(0, w) and the skipped contributions.
  random_grid(rng, s.extended, 40, -0.3, 1.0, s.weight);
  for (size_t k = 0; k < s.weight.h.size(); k += 7) s.weight.h[k] = 0.f;
  s.spacing = 0.02;
  return s;
}

// The plane z = height over [-1.2, 1.2]^2 (interior [-1, 1]^2) in the identity frame, with a
// constant weight.
inline PatchSurface flat_surface(float height, float weight) {
  PatchSurface s;
  s.frame = sda::PatchFrame{};
  s.interior = {-1, -1, 1, 1};
  s.extended = {-1.2, -1.2, 1.2, 1.2};
  s.height.set_geometry(s.extended, {8, 8});
  for (float& h : s.height.h) h = height;
  s.weight.set_geometry(s.extended, {8, 8});
  for (float& w : s.weight.h) w = weight;
  s.spacing = 0.01;
  return s;
}

}  // namespace specstream::blend
