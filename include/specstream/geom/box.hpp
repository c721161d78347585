// Axis-aligned bounding box in double precision.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

namespace specstream {

struct Box3 {
  double lo[3] = {std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity(),
                  std::numeric_limits<double>::infinity()};
  double hi[3] = {-std::numeric_limits<double>::infinity(),
                  -std::numeric_limits<double>::infinity(),
                  -std::numeric_limits<double>::infinity()};

  bool empty() const { return lo[0] > hi[0]; }
  void add(const double p[3]) {
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], p[k]);
      hi[k] = std::max(hi[k], p[k]);
    }
  }
  void add(const Box3& b) {
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], b.lo[k]);
      hi[k] = std::max(hi[k], b.hi[k]);
    }
  }
  double extent(int k) const { return empty() ? 0.0 : hi[k] - lo[k]; }
  int longest_axis() const {
    int a = 0;
    for (int k = 1; k < 3; ++k)
      if (extent(k) > extent(a)) a = k;
    return a;
  }
  double diagonal() const {
    if (empty()) return 0.0;
    return std::sqrt(extent(0) * extent(0) + extent(1) * extent(1) + extent(2) * extent(2));
  }
};

}  // namespace specstream
