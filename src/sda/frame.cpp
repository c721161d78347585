// Patch frame, min-area rectangle, box growth and grid sizing.
#include "specstream/sda/sda.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>

namespace specstream::sda {

namespace {

double cross(const Eigen::Vector2d& o, const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
  return (a.x() - o.x()) * (b.y() - o.y()) - (a.y() - o.y()) * (b.x() - o.x());
}

// Andrew's monotone chain; counter-clockwise, no collinear points. Sorting makes the result
// independent of input order.
//
// Before sorting, points strictly inside the polygon of the extreme points along x, y, x + y
// and x - y are dropped (they cannot be hull vertices): a patch's few thousand samples shrink
// to a few hundred candidates. "Strictly" carries a relative margin, so a point that rounding
// could put on either side of a polygon edge is kept and the hull is the one of all points.
void convex_hull(std::span<const Eigen::Vector2d> pts, std::vector<Eigen::Vector2d>& hull) {
  thread_local std::vector<Eigen::Vector2d> p;
  p.clear();
  // Extreme points in the eight directions, in counter-clockwise order around the set.
  Eigen::Vector2d ext[8];
  bool any = false;
  for (const auto& q : pts) {
    if (!std::isfinite(q.x()) || !std::isfinite(q.y())) continue;
    if (!any) {
      for (auto& e : ext) e = q;
      any = true;
      continue;
    }
    if (q.x() < ext[0].x()) ext[0] = q;                          // left
    if (q.x() + q.y() < ext[1].x() + ext[1].y()) ext[1] = q;     // lower left
    if (q.y() < ext[2].y()) ext[2] = q;                          // bottom
    if (q.x() - q.y() > ext[3].x() - ext[3].y()) ext[3] = q;     // lower right
    if (q.x() > ext[4].x()) ext[4] = q;                          // right
    if (q.x() + q.y() > ext[5].x() + ext[5].y()) ext[5] = q;     // upper right
    if (q.y() > ext[6].y()) ext[6] = q;                          // top
    if (q.x() - q.y() < ext[7].x() - ext[7].y()) ext[7] = q;     // upper left
  }
  if (any) {
    const double scale = std::max(ext[4].x() - ext[0].x(), ext[6].y() - ext[2].y());
    // Each edge's margin, once (a square root per edge and point was most of the filter).
    double margin[8];
    bool edge[8];
    for (int k = 0; k < 8; ++k) {
      const double len = (ext[(k + 1) % 8] - ext[k]).norm();
      edge[k] = len > 0;  // a zero-length edge (repeated extreme) gives no constraint
      margin[k] = 1e-9 * len * scale;
    }
    for (const auto& q : pts) {
      if (!std::isfinite(q.x()) || !std::isfinite(q.y())) continue;
      bool inside = scale > 0;
      for (int k = 0; k < 8 && inside; ++k)
        if (edge[k] && cross(ext[k], ext[(k + 1) % 8], q) <= margin[k]) inside = false;
      if (!inside) p.push_back(q);
    }
  }
  std::sort(p.begin(), p.end(), [](const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
    return a.x() < b.x() || (a.x() == b.x() && a.y() < b.y());
  });
  p.erase(std::unique(p.begin(), p.end()), p.end());
  hull.clear();
  if (p.size() < 3) {
    hull = p;
    return;
  }
  hull.resize(2 * p.size());
  size_t k = 0;
  for (size_t i = 0; i < p.size(); ++i) {
    while (k >= 2 && cross(hull[k - 2], hull[k - 1], p[i]) <= 0) --k;
    hull[k++] = p[i];
  }
  for (size_t i = p.size() - 1, t = k + 1; i > 0; --i) {
    while (k >= t && cross(hull[k - 2], hull[k - 1], p[i - 1]) <= 0) --k;
    hull[k++] = p[i - 1];
  }
  hull.resize(k - 1);
}

Rect2 extents(std::span<const Eigen::Vector2d> pts, double c, double s) {
  Rect2 r{std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity(),
          -std::numeric_limits<double>::infinity(), -std::numeric_limits<double>::infinity()};
  for (const auto& p : pts) {
    const double u = c * p.x() + s * p.y();
    const double v = -s * p.x() + c * p.y();
    r.u0 = std::min(r.u0, u);
    r.u1 = std::max(r.u1, u);
    r.v0 = std::min(r.v0, v);
    r.v1 = std::max(r.v1, v);
  }
  return r;
}

}  // namespace

MinAreaRect min_area_rectangle(std::span<const Eigen::Vector2d> points) {
  std::vector<Eigen::Vector2d> hull;
  convex_hull(points, hull);
  MinAreaRect best;
  if (hull.empty()) return best;
  if (hull.size() == 1) {
    best.box = {hull[0].x(), hull[0].y(), hull[0].x(), hull[0].y()};
    return best;
  }
  // The minimum-area rectangle has a side collinear with a hull edge, so trying each edge
  // direction (folded into [0, pi/2): a rectangle at a and a + pi/2 is the same) is exact.
  // O(h^2) on hulls of at most a few hundred vertices beats the bookkeeping of moving calipers
  // in clarity; hulls of patch interiors are small. Ties keep the smallest angle (determinism).
  double best_area = std::numeric_limits<double>::infinity();
  const double half_pi = std::numbers::pi / 2;
  const size_t h = hull.size();
  for (size_t i = 0; i < h; ++i) {
    const Eigen::Vector2d e = hull[(i + 1) % h] - hull[i];
    double a = std::atan2(e.y(), e.x());
    a = std::fmod(a, half_pi);
    if (a < 0) a += half_pi;
    if (a >= half_pi) a = 0;
    const Rect2 r = extents(hull, std::cos(a), std::sin(a));
    const double area = r.width() * r.height();
    if (area < best_area * (1 - 1e-12) || (area <= best_area && a < best.angle)) {
      best_area = area;
      best.angle = a;
      best.box = r;
    }
  }
  return best;
}

PatchFrame make_patch_frame(const Eigen::Vector3d& cone_axis,
                            std::span<const Eigen::Vector3d> interior_world, Rect2& interior_box) {
  PatchFrame f;
  Eigen::Vector3d n = cone_axis;
  if (!n.allFinite() || n.norm() < 1e-12) n = Eigen::Vector3d::UnitZ();
  n.normalize();
  // A deterministic tangent basis: cross with the world axis least aligned with n.
  Eigen::Vector3d ref = Eigen::Vector3d::UnitX();
  const Eigen::Vector3d an = n.cwiseAbs();
  if (an.y() <= an.x() && an.y() <= an.z())
    ref = Eigen::Vector3d::UnitY();
  else if (an.z() <= an.x() && an.z() <= an.y())
    ref = Eigen::Vector3d::UnitZ();
  const Eigen::Vector3d e1 = n.cross(ref).normalized();
  const Eigen::Vector3d e2 = n.cross(e1);

  // Project about the first point so that large world offsets do not cost precision.
  const Eigen::Vector3d base =
      interior_world.empty() ? Eigen::Vector3d::Zero() : interior_world[0];
  std::vector<Eigen::Vector2d> uv;
  uv.reserve(interior_world.size());
  double hsum = 0;
  for (const auto& p : interior_world) {
    const Eigen::Vector3d d = p - base;
    uv.emplace_back(d.dot(e1), d.dot(e2));
    hsum += d.dot(n);
  }
  const MinAreaRect mar = min_area_rectangle(uv);
  const double c = std::cos(mar.angle), s = std::sin(mar.angle);
  Eigen::Vector3d au = c * e1 + s * e2;
  Eigen::Vector3d av = -s * e1 + c * e2;  // = n x au
  Rect2 r = mar.box;
  if (interior_world.empty()) r = {0, 0, 0, 0};
  if (r.height() > r.width()) {
    // Put axis_u along the longer side: rotate the frame by +90 degrees about n.
    const Eigen::Vector3d nu = av, nv = -au;
    au = nu;
    av = nv;
    r = {r.v0, -r.u1, r.v1, -r.u0};
  }
  const double hmean = interior_world.empty() ? 0.0 : hsum / double(interior_world.size());
  f.axis_u = au;
  f.axis_v = av;
  f.axis_n = n;
  f.origin = base + r.u0 * au + r.v0 * av + hmean * n;
  interior_box = {0, 0, r.width(), r.height()};
  return f;
}

Rect2 grow_box(const Rect2& b, double overlap) {
  const double gu = overlap * b.width(), gv = overlap * b.height();
  return {b.u0 - gu, b.v0 - gv, b.u1 + gu, b.v1 + gv};
}

GridSize grid_size(double s1, double s2, size_t n, double kappa) {
  if (!(kappa > 0) || !std::isfinite(kappa)) kappa = 1.0;
  const double cap = std::max(2.0, std::ceil(kappa * kappa * double(n)));
  GridSize g;
  auto clampd = [&](double x) {
    if (!std::isfinite(x)) x = cap;
    return int(std::clamp(std::ceil(x), 2.0, cap));
  };
  if (!(s1 > 0) || !(s2 > 0) || !std::isfinite(s1) || !std::isfinite(s2)) {
    g.nu = g.nv = clampd(kappa * std::sqrt(double(n)));
    return g;
  }
  const double K = kappa * std::sqrt(double(n) / (s1 * s2));
  g.nu = clampd(s1 * K);
  g.nv = clampd(s2 * K);
  return g;
}

}  // namespace specstream::sda
