// Smallest enclosing ball of a 3D point set, and the normal cone it gives for unit normals.
//
// The patch layout bounds the spread of a patch's normals (the normal cone condition): a patch
// whose normals fit in a cone of aperture < pi can be written as a height field over a plane.
// The cone is derived from the exact smallest enclosing ball of the normals seen as points on
// the unit sphere: its centre direction is the cone axis. The ball is computed by the
// move-to-front algorithm with pivoting (expected linear time, exact up to rounding; the
// support set has at most 4 points). Scratch memory lives in a MiniballSolver so repeated
// calls allocate nothing once warm.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <span>
#include <vector>

namespace specstream::geom {

struct Ball {
  Eigen::Vector3d centre = Eigen::Vector3d::Zero();
  double squared_radius = -1;  // < 0: empty ball (no points)
  // Indices (into the input span) of the support points: the ball is the smallest ball with
  // these points on its boundary, and contains every input point.
  std::array<uint32_t, 4> support{};
  int support_size = 0;
};

// A cone of directions: every normal n satisfies angle(axis, n) <= half_angle.
// half_angle is in radians; the aperture of the paper is 2 * half_angle.
// half_angle >= pi/2 means the normals do not fit in an open hemisphere around axis (or the
// ball centre was too close to the origin for a direction: axis is then arbitrary, half = pi).
struct NormalCone {
  Eigen::Vector3d axis = Eigen::Vector3d::UnitZ();
  double half_angle = 0;
  double aperture() const { return 2 * half_angle; }
};

// Reusable solver (not thread-safe: one per thread). Points are copied into internal scratch.
class MiniballSolver {
 public:
  Ball solve(std::span<const Eigen::Vector3d> points);
  // Same, but the points at the given indices are tried first; when they are the support of
  // a ball containing all points (e.g. the union of two patches and the supports of their
  // balls), the answer comes after one linear pass. The result is exact either way.
  Ball solve(std::span<const Eigen::Vector3d> points, std::span<const uint32_t> first);

  // Normal cone of unit normals: axis = ball centre / |centre|; half_angle = the largest angle
  // between the axis and any normal, measured directly over the normals (so it is the exact
  // half-angle of the cone around that axis; for sets inside an open hemisphere this axis is
  // also the axis of the narrowest enclosing cone). |centre| < 1e-9 gives half_angle = pi.
  NormalCone cone(std::span<const Eigen::Vector3d> unit_normals);
  NormalCone cone(std::span<const Eigen::Vector3d> unit_normals, std::span<const uint32_t> first,
                  Ball* ball_out = nullptr);

 private:
  std::vector<Eigen::Vector3d> pts_;
  std::vector<int32_t> next_, prev_;
};

// Convenience forms using a thread-local solver.
Ball miniball(std::span<const Eigen::Vector3d> points);
NormalCone normal_cone(std::span<const Eigen::Vector3d> unit_normals);
NormalCone normal_cone(std::span<const Eigen::Vector3f> unit_normals);

// Half-angle of the cone around `axis` (unit) holding every normal: max angle, in radians.
double cone_half_angle(const Eigen::Vector3d& axis, std::span<const Eigen::Vector3d> normals);

// Narrowest cone that contains both cones (as sets of directions). This is an upper bound on
// the cone of the union of two normal sets, exact only when the cones' boundaries are
// attained by the normals in the right places; the layout recomputes union cones exactly
// from the normals and uses this only where a conservative bound is enough.
NormalCone enclosing_cone(const NormalCone& a, const NormalCone& b);

}  // namespace specstream::geom
