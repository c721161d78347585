// Regions of interest for local editing: a filter restricted to a sphere or a box in world
// coordinates.
//
// A region gives every world point a weight in [0, 1]: 1 deep inside, 0 outside, and a smooth
// (C1 cubic) ramp over an edge band of width `edge` just inside the boundary. A regional filter
// changes a patch's height grid by weight x (its own effect) at each node, so outside the
// region the surface is the unfiltered reconstruction exactly and the filter fades in across
// the edge band; the patch blending then carries the transition across patch borders.
//
// Text syntax (after '@' in a filter, or as --roi):
//   sphere:X,Y,Z,R[,edge=W]           ball of radius R about (X, Y, Z)
//   box:X0,Y0,Z0,X1,Y1,Z1[,edge=W]    axis-aligned box between two corners
// W is model units, or Ks = K times the patch's mean point spacing; default a quarter of the
// radius (sphere) or of the smallest half-side (box).
#pragma once

#include <Eigen/Core>
#include <string>

namespace specstream::spectral {

struct Region {
  enum class Shape : uint8_t { kSphere, kBox };
  Shape shape = Shape::kSphere;
  Eigen::Vector3d centre = Eigen::Vector3d::Zero();  // sphere
  double radius = 0;                                 // sphere
  Eigen::Vector3d lo = Eigen::Vector3d::Zero(), hi = Eigen::Vector3d::Zero();  // box
  double edge = 0;             // width of the transition band (model units or spacings)
  bool edge_relative = false;  // edge is in mean point spacings
  std::string text;            // canonical text

  // Signed distance to the boundary: negative inside (exact for the sphere and the box).
  double signed_distance(const Eigen::Vector3d& x) const;
  // 0 outside, 1 at depth >= edge, smoothstep between. `spacing` scales a relative edge.
  double weight(const Eigen::Vector3d& x, double spacing) const;
};

// Parses "sphere:..." or "box:...". Throws UsageError naming what is wrong.
Region parse_region(const std::string& text);
std::string region_syntax_help();

}  // namespace specstream::spectral
