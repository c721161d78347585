// Scattered data approximation: one patch's irregular samples -> a regular height grid.
//
// A patch is a set of points whose normals fit in a cone, so it is a height field over the
// plane perpendicular to the cone axis (its base plane). This module holds the local frame of
// that height field (PatchFrame), the smallest-area rectangle that aligns the grid with the
// points, the grid sizing rule, the grid itself (HeightGrid, the thing the spectral module
// transforms) and the splat / pull / push solver that fills every grid cell from the samples.
// Everything here is pure computation on one patch: no file I/O, no global state.
#pragma once

#include <Eigen/Core>
#include <Eigen/Geometry>

#include <algorithm>
#include <cstddef>
#include <span>
#include <vector>

namespace specstream::sda {

// Local frame of a patch: world = origin + u*axis_u + v*axis_v + h*axis_n.
// The axes are orthonormal and right-handed (axis_u x axis_v = axis_n).
struct PatchFrame {
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  Eigen::Vector3d axis_u = Eigen::Vector3d::UnitX();
  Eigen::Vector3d axis_v = Eigen::Vector3d::UnitY();
  Eigen::Vector3d axis_n = Eigen::Vector3d::UnitZ();

  // (Inline: the blend and the overlap gather call these several times per point.)
  Eigen::Vector3d to_local(const Eigen::Vector3d& world) const {  // (u, v, h)
    const Eigen::Vector3d d = world - origin;
    return {d.dot(axis_u), d.dot(axis_v), d.dot(axis_n)};
  }
  Eigen::Vector3d to_world(double u, double v, double h) const {
    return origin + u * axis_u + v * axis_v + h * axis_n;
  }
  // Unit normal (world) of the height field with slopes dh/du, dh/dv at a point. The surface
  // (u, v, h(u, v)) has tangents (1, 0, h_u) and (0, 1, h_v); their cross product is
  // (-h_u, -h_v, 1), pointing to the +axis_n side like the patch's normals.
  Eigen::Vector3d normal_to_world(double dhdu, double dhdv) const {
    Eigen::Vector3d n = -dhdu * axis_u - dhdv * axis_v + axis_n;
    return n.normalized();
  }
  // A world direction expressed in the local axes (no translation).
  Eigen::Vector3d direction_to_local(const Eigen::Vector3d& d) const {
    return {d.dot(axis_u), d.dot(axis_v), d.dot(axis_n)};
  }
};

// Axis-aligned rectangle in (u, v).
struct Rect2 {
  double u0 = 0, v0 = 0, u1 = 0, v1 = 0;
  double width() const { return u1 - u0; }
  double height() const { return v1 - v0; }
  bool contains(double u, double v) const { return u >= u0 && u <= u1 && v >= v0 && v <= v1; }
};

// Smallest-area enclosing rectangle of 2D points (convex hull + rotating calipers).
// `box` is in the coordinates rotated by -angle, i.e. of p' = (cos a * x + sin a * y,
// -sin a * x + cos a * y); `angle` is the direction of the box's first side, in [0, pi/2).
// Degenerate input (0 points, 1 point, collinear points) gives a zero-area box; never throws.
struct MinAreaRect {
  double angle = 0;
  Rect2 box;
};
MinAreaRect min_area_rectangle(std::span<const Eigen::Vector2d> points);

// Frame from the normal-cone axis and the interior points: axis_n = cone axis (normalised);
// axis_u / axis_v along the sides of the min-area rectangle of the projected interior points,
// axis_u along the longer side; origin such that the interior box is [0, s1] x [0, s2] in (u, v)
// and h = 0 is the plane through the interior centroid. Writes the interior box.
// A degenerate cone axis (zero or non-finite) falls back to +Z.
PatchFrame make_patch_frame(const Eigen::Vector3d& cone_axis,
                            std::span<const Eigen::Vector3d> interior_world, Rect2& interior_box);

// Extended box: grown by `overlap` (0.1 = 10%) of the interior size on every side.
Rect2 grow_box(const Rect2& box, double overlap);

// Grid size N = ceil(s1*K), M = ceil(s2*K), K = kappa*sqrt(n/(s1*s2)) (paper's rule), with
// s1, s2 the sides of the box the grid covers (the extended box) and n the number of samples in
// it (interior + overlap). Each side is at least 2 and at most max(2, ceil(kappa^2 * n)) (a thin
// sliver never gets more cells along its length than samples); a zero-area box gives a
// square-ish grid from n alone.
struct GridSize {
  int nu = 2, nv = 2;
};
GridSize grid_size(double s1, double s2, size_t n, double kappa = 1.0);

// Regular height grid covering a Rect2 with CELL-CENTRED nodes:
//   node (i, j) is at u = u0 + (i + 0.5) * du, v = v0 + (j + 0.5) * dv,  i < nu, j < nv,
// with du = width / nu, dv = height / nv, so the nodes tile the box exactly and a mirror
// extension about the box edges is a half-sample symmetric one.
// Storage is row-major with i (u) fastest: h[j * nu + i]. The FFT uses dims (nv, nu) so this is
// FFTW's native layout.
struct HeightGrid {
  int nu = 0, nv = 0;
  double u0 = 0, v0 = 0, du = 1, dv = 1;
  // 1 / du and 1 / dv: sample() multiplies by them (the blend samples grids several times per
  // point, and a division per axis and sample was a measurable share of it). set_geometry and
  // set_cells keep them; code that writes du or dv must go through set_cells.
  double inv_du = 1, inv_dv = 1;
  std::vector<float> h;  // nu * nv

  void set_cells(double origin_u, double origin_v, double cell_u, double cell_v) {
    u0 = origin_u;
    v0 = origin_v;
    du = cell_u;
    dv = cell_v;
    inv_du = 1.0 / du;
    inv_dv = 1.0 / dv;
  }

  // Sets the geometry to cover `box` with `size` cells and zero-fills h (keeps capacity).
  void set_geometry(const Rect2& box, GridSize size);
  Rect2 box() const { return {u0, v0, u0 + nu * du, v0 + nv * dv}; }
  double node_u(int i) const { return u0 + (i + 0.5) * du; }
  double node_v(int j) const { return v0 + (j + 0.5) * dv; }
  size_t size() const { return size_t(nu) * size_t(nv); }

  float& at(int i, int j) { return h[size_t(j) * nu + i]; }
  float at(int i, int j) const { return h[size_t(j) * nu + i]; }

  // Bilinear height between the four surrounding nodes at (u, v), and the slopes of that
  // bilinear patch (first-order divided differences of the node values, interpolated along the
  // other axis). (u, v) outside the node hull [node_u(0), node_u(nu-1)] x [...] is clamped onto
  // it, so the height extends constantly beyond the outer nodes and the slopes are those of the
  // nearest cell. Requires nu, nv >= 2.
  double sample(double u, double v, double* dhdu = nullptr, double* dhdv = nullptr) const {
    int i, j;
    double fx, fy;
    locate(u, u0, inv_du, nu, i, fx);
    locate(v, v0, inv_dv, nv, j, fy);
    const int i1 = std::min(i + 1, nu - 1), j1 = std::min(j + 1, nv - 1);
    const double h00 = at(i, j), h10 = at(i1, j), h01 = at(i, j1), h11 = at(i1, j1);
    const double a = h00 + fx * (h10 - h00);
    const double b = h01 + fx * (h11 - h01);
    if (dhdu) *dhdu = nu < 2 ? 0.0 : ((1 - fy) * (h10 - h00) + fy * (h11 - h01)) * inv_du;
    if (dhdv) *dhdv = nv < 2 ? 0.0 : (b - a) * inv_dv;
    return a + fy * (b - a);
  }

  // Continuous node index of coordinate t on an axis of n cell-centred nodes, clamped to the
  // node hull, split into a cell index (so that i and i + 1 are nodes) and a fraction in [0, 1].
  static void locate(double t, double t0, double inv_dt, int n, int& i, double& f) {
    double x = (t - t0) * inv_dt - 0.5;
    if (!(x > 0)) x = 0;  // also catches NaN
    if (x > n - 1) x = n - 1;
    if (n < 2) {
      i = 0;
      f = 0;
      return;
    }
    i = std::min(int(x), n - 2);
    f = x - i;
  }
};

// Scattered data approximation (linear B-spline splat, pull, push) of local (u, v, h) samples
// onto `grid` (whose geometry is already set; its h is overwritten). Every cell gets a finite
// value, even for grids far sparser than one sample per cell and any (non-power-of-two) size;
// with no samples at all the grid is 0. Samples with non-finite coordinates are skipped.
// Samples outside the grid box still splat onto the nearest nodes (their tent is clamped), so
// the caller need not pre-filter the overlap points exactly.
//
// Scratch (the pyramid) is kept in the solver and reused: after the first call at a given grid
// size, fit() allocates nothing. One solver per thread.
class SdaSolver {
 public:
  void fit(std::span<const Eigen::Vector3d> uvh, HeightGrid& grid);

  // Number of pyramid levels used by the last fit (1 = the grid itself).
  int levels_used() const { return levels_used_; }

 private:
  struct Level {
    int nu = 0, nv = 0;
    std::vector<double> w;   // accumulated weight (clamped to <= 1 where the solver says)
    std::vector<double> wh;  // weight * height, then height after normalisation
  };
  std::vector<Level> levels_;
  int levels_used_ = 0;
  // The push's coarse columns and weight for each fine column of a level (the same for every
  // row, so found once per level).
  std::vector<int> push_i0_, push_i1_;
  std::vector<double> push_fx_;
};

}  // namespace specstream::sda
