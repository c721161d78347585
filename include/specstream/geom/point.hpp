// The in-memory point record and attribute flags shared by every module.
//
// Point is a plain AoS record: double-precision position (so readers keep full precision
// until the store decides how to keep it), unit normal, optional colour and intensity.
// Which optional fields are meaningful for a cloud is said by an attribute mask beside it,
// never per point. Blocks of points are std::vector<Point> (or spans of them).
#pragma once

#include <cmath>
#include <cstdint>

namespace specstream {

enum Attribute : uint32_t {
  kAttrNormal = 1u << 0,
  kAttrColor = 1u << 1,
  kAttrIntensity = 1u << 2,
};

struct Point {
  double p[3] = {0, 0, 0};
  float n[3] = {0, 0, 0};
  float intensity = 0;
  uint8_t rgb[3] = {0, 0, 0};
  uint8_t flags = 0;  // per-point scratch bits for algorithms; never persisted
};

// A point's position alone: what passes that look at nothing else decode (a third of a Point's
// bytes to write and read again).
struct PointPosition {
  double p[3] = {0, 0, 0};
};

inline bool finite_position(const Point& q) {
  return std::isfinite(q.p[0]) && std::isfinite(q.p[1]) && std::isfinite(q.p[2]);
}

// A normal is usable when it is finite and not (near) zero; readers normalise usable normals.
inline bool usable_normal(const float n[3]) {
  if (!std::isfinite(n[0]) || !std::isfinite(n[1]) || !std::isfinite(n[2])) return false;
  const double l2 = double(n[0]) * n[0] + double(n[1]) * n[1] + double(n[2]) * n[2];
  return l2 > 1e-12;
}

}  // namespace specstream
