// Normal estimation and orientation for raw scans (points without normals).
//
// Spectral processing needs a unit normal per point; range scans (LAS, PTX, plain XYZ) come
// without. estimate_normals() fits a plane to the k nearest neighbours of every point (PCA:
// the normal is the eigenvector of the smallest eigenvalue of the neighbourhood covariance)
// and orients the normals:
//   * towards a viewpoint when one is known — the scanner position of the point's scan
//     (ViewRange, e.g. from a PTX file's io::ScanSource) or one global viewpoint;
//   * otherwise consistently over the kNN graph, by a minimum spanning tree on the weights
//     1 - |n_i . n_j| grown from the highest point (largest z, oriented +z) and flipping each
//     new normal to agree with its tree parent; every further connected component starts again
//     from its own highest point.
// Everything is deterministic: the kNN answers are exact with ties broken by index, the
// per-point work is independent (TBB), and the tree is grown sequentially with ties broken by
// point index, so the result does not depend on the thread count.
//
// This is the in-core version: one block, all in memory. estimate_block() is the per-block
// step an out-of-core driver calls on a block plus its halo.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <span>
#include <vector>

#include "specstream/geom/point.hpp"
#include "specstream/normals/knn.hpp"

namespace specstream::normals {

// Points [begin, end) (indices into the span given to estimate_normals) were seen from
// `position`.
struct ViewRange {
  uint64_t begin = 0, end = 0;
  double position[3] = {0, 0, 0};
};

struct NormalParams {
  // Neighbours of the PCA fit, the point itself included (>= 3). 48: the median error at
  // noise sigma = 0.1% of the diagonal is <= 2 degrees on 50k-point generated surfaces
  // (docs/normals.md); clean, detailed scans keep more detail with 16-24.
  uint32_t k = 48;
  double radius = 0;      // > 0: only neighbours within this distance (0 = kNN only)
  uint32_t orient_k = 8;  // neighbours per point in the orientation graph (<= k)
  bool orient = true;     // false: leave the PCA sign (arbitrary)
  std::optional<std::array<double, 3>> viewpoint;  // for points no ViewRange covers
  std::vector<ViewRange> views;                    // per-scan viewpoints, sorted, disjoint
};

struct NormalStats {
  uint64_t points = 0;
  // Fewer than 3 neighbours, or all neighbours at one spot: no plane, the normal is set to
  // +z (and still oriented).
  uint64_t degenerate = 0;
  uint64_t by_viewpoint = 0;    // oriented towards a viewpoint
  uint64_t by_propagation = 0;  // oriented over the spanning tree (component roots included)
  // Orientations that are guesses: towards a viewpoint at a grazing angle (|cos| < 0.05), or
  // propagated across a tree edge whose normals disagree strongly (|n_i . n_j| < 0.5).
  uint64_t unconfident = 0;
  uint64_t components = 0;              // connected components of the orientation graph
  uint64_t minor_component_points = 0;  // points outside the largest component
  double knn_seconds = 0;     // index build
  double pca_seconds = 0;     // neighbour queries + fits
  double orient_seconds = 0;
};

// Estimates and orients the normal of every point of `pts` (fields n[] are overwritten; the
// rest is untouched). Throws UsageError for unusable parameters.
void estimate_normals(std::span<Point> pts, const NormalParams& params, NormalStats& stats);

// Per-block step: unoriented PCA normals for pts[begin, end), using every point of `pts`
// (block + halo, indexed by `index`) as a neighbour candidate. When `neighbours` is not null it
// receives, for each point of [begin, end), its orient_k nearest neighbours (excluding itself;
// missing ones as UINT32_MAX), orient_k entries per point.
void estimate_block(std::span<Point> pts, const KnnIndex& index, size_t begin, size_t end,
                    const NormalParams& params, NormalStats& stats,
                    std::vector<uint32_t>* neighbours = nullptr);

// Orients normals towards `viewpoint` (flips n where n . (viewpoint - p) < 0).
void orient_towards(std::span<Point> pts, const double viewpoint[3], NormalStats& stats);

// Consistent orientation over a kNN graph (orient_k neighbours per point, UINT32_MAX = none),
// as described above. `neighbours` holds orient_k entries per point (estimate_block's output);
// edges are used in both directions.
// When `component` is not null it receives the connected component of every point (0, 1, ...
// in the order the components were grown: component c's root is its highest point).
void orient_by_propagation(std::span<Point> pts, std::span<const uint32_t> neighbours,
                           uint32_t orient_k, NormalStats& stats,
                           std::vector<uint32_t>* component = nullptr);

// ---- building blocks shared with the out-of-core driver (out_of_core.hpp) -----------------
// The PCA fit: unit normal of the neighbourhood pts[idx[0..m)) (nearest first, the point itself
// included) into n; false when there is no plane (m < 3 or no spread). The same floating-point
// operations in the same order for the same neighbours, so any caller gets the same bits.
bool fit_normal(std::span<const Point> pts, const uint32_t* idx, size_t m, float n[3]);

// Signed agreement of normal nb (at a point offset by e from the point of na) with na: the dot
// product, or where that is weak (< 0.5 in magnitude, a crease) the dot product of nb with na
// mirrored in the plane bisecting e, whichever is larger in magnitude (docs/normals.md).
double normal_agreement(const float na[3], const float nb[3], const double e[3]);

}  // namespace specstream::normals
