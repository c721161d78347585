#include "specstream/pipeline/patch_stages.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

namespace specstream::pipeline {
namespace {

inline Eigen::Vector3d pos(const Point& p) { return {p.p[0], p.p[1], p.p[2]}; }
inline Eigen::Vector3d nrm(const Point& p) { return {p.n[0], p.n[1], p.n[2]}; }

// Mean point spacing of a patch: sqrt(area / n), with the area the patch's points really
// cover rather than their bounding rectangle (an L-shaped patch fills half of it). The area is
// counted on a grid of cells holding about four samples each, where a covered cell is almost
// surely occupied, so the estimate is the same whatever shape the layout gave the patch.
double mean_spacing(std::span<const Eigen::Vector3d> uvh, const sda::Rect2& box,
                    std::vector<uint8_t>& occupancy) {
  const size_t n = uvh.size();
  const double area = box.width() * box.height();
  if (n == 0) return 1e-9;
  if (!(area > 0)) return std::max(1e-9, std::max(box.width(), box.height()) / n);
  const double cell = std::sqrt(4.0 * area / n);
  // At most ~n/4 counting cells, whatever the box's aspect ratio.
  const double max_cells = std::max(1.0, n / 4.0);
  int cu = std::max(1, int(std::min(max_cells, std::ceil(box.width() / cell))));
  int cv = std::max(1, int(std::min(max_cells, std::ceil(box.height() / cell))));
  while (double(cu) * cv > max_cells && (cu > 1 || cv > 1)) (cu >= cv ? cu : cv) = ((cu >= cv ? cu : cv) + 1) / 2;
  const double cw = box.width() / cu, ch = box.height() / cv;
  occupancy.assign(size_t(cu) * cv, 0);
  size_t occupied = 0;
  for (const auto& p : uvh) {
    const int i = std::clamp(int((p.x() - box.u0) / cw), 0, cu - 1);
    const int j = std::clamp(int((p.y() - box.v0) / ch), 0, cv - 1);
    uint8_t& o = occupancy[size_t(j) * cu + i];
    occupied += !o;
    o = 1;
  }
  return std::sqrt(std::min(area, occupied * cw * ch) / n);
}

// Smallest n' >= n whose only prime factors are 2, 3 and 5. Grid sides are rounded up to
// these so that FFTW sees few distinct (and fast) transform sizes: every new size costs a plan
// made under the planner's lock, and a layout of thousands of patches would otherwise plan
// almost once per patch.
int fft_friendly(int n) {
  for (int m = std::max(n, 2);; ++m) {
    int r = m;
    for (int p : {2, 3, 5})
      while (r % p == 0) r /= p;
    if (r == 1) return m;
  }
}

}  // namespace

namespace {

// The body of both fit_patch forms; `candidates` is a list of contiguous ranges whose
// concatenation is the candidate sequence.
void fit_patch_ranges(std::span<const Point> interior, const geom::NormalCone& cone,
                      std::span<const std::span<const Point>> candidates,
                      const SpectralParams& params, PatchScratch& s, PreparedPatch& out,
                      sda::HeightGrid& grid, std::vector<uint32_t>& overlap) {
  s.world.clear();
  for (const Point& p : interior) s.world.push_back(pos(p));
  out.frame = sda::make_patch_frame(cone.axis, s.world, out.interior);
  // A patch whose points are (nearly) collinear, e.g. one scan line, has a degenerate box;
  // give its short side at least the spacing along the long side so grids stay sane.
  const double w = out.interior.width(), h = out.interior.height();
  const double min_side = std::max(1e-9 * std::max(1.0, std::max(w, h)),
                                   std::max(w, h) / std::max<size_t>(1, interior.size()));
  if (w < min_side) {
    out.interior.u0 -= 0.5 * (min_side - w);
    out.interior.u1 = out.interior.u0 + min_side;
  }
  if (h < min_side) {
    out.interior.v0 -= 0.5 * (min_side - h);
    out.interior.v1 = out.interior.v0 + min_side;
  }
  out.extended = sda::grow_box(out.interior, params.overlap);
  s.uvh.clear();
  for (const auto& p : s.world) s.uvh.push_back(out.frame.to_local(p));
  out.spacing = mean_spacing(s.uvh, out.interior, s.occupancy);
  const size_t n_interior = s.uvh.size();
  // Overlap: neighbours' points inside the extended box whose normals pass the cone test
  // widened by overlap_cone_widen (more of the surface around the patch enters its SDA), and
  // whose height could belong to the patch's surface continued into the overlap band: at most
  // the band's width times the steepest slope the widened cone allows (plus a few spacings
  // for noise) beyond the interior's heights. Without the height test, a parallel sheet of the
  // surface above or below the patch (the far side of a torus' hole under a long arc-shaped
  // patch, the other side of a thin ear) passes the box and normal tests and its points are
  // averaged into the grid, pulling the patch's points towards it.
  const double limit = 0.5 * params.layout.max_aperture + params.overlap_cone_widen;
  const double cos_limit = std::cos(std::min(limit, M_PI));
  double h_lo = std::numeric_limits<double>::infinity(), h_hi = -h_lo;
  for (const auto& p : s.uvh) h_lo = std::min(h_lo, p.z()), h_hi = std::max(h_hi, p.z());
  const double band = std::max(out.interior.u0 - out.extended.u0, out.interior.v0 - out.extended.v0);
  const double margin = band * std::tan(std::min(limit, 80.0 * M_PI / 180)) + 4 * out.spacing;
  h_lo -= margin;
  h_hi += margin;
  overlap.clear();
  uint32_t k = 0;
  // (frame.to_local one coordinate at a time, each tested as soon as it is known: most
  // candidates fall outside the box on u or v.)
  const sda::PatchFrame& f = out.frame;
  const sda::Rect2& ext = out.extended;
  for (const std::span<const Point> range : candidates)
    for (const Point& c : range) {
      const uint32_t at = k++;
      const Eigen::Vector3d d = pos(c) - f.origin;
      const double u = d.dot(f.axis_u);
      if (!(u >= ext.u0 && u <= ext.u1)) continue;
      const double v = d.dot(f.axis_v);
      if (!(v >= ext.v0 && v <= ext.v1)) continue;
      const double h = d.dot(f.axis_n);
      if (h >= h_lo && h <= h_hi && nrm(c).dot(f.axis_n) >= cos_limit) {
        overlap.push_back(at);
        s.uvh.emplace_back(u, v, h);
      }
    }
  out.overlap_points = static_cast<uint32_t>(overlap.size());
  sda::GridSize size =
      sda::grid_size(out.extended.width(), out.extended.height(), s.uvh.size(), params.kappa);
  size.nu = fft_friendly(size.nu);
  size.nv = fft_friendly(size.nv);
  grid.set_geometry(out.extended, size);
  s.solver.fit(s.uvh, grid);
  double se = 0;
  for (size_t k = 0; k < n_interior; ++k) {
    const double d = grid.sample(s.uvh[k].x(), s.uvh[k].y()) - s.uvh[k].z();
    se += d * d;
  }
  out.sda_rms = std::sqrt(se / std::max<size_t>(1, n_interior));
}

}  // namespace

void fit_patch(std::span<const Point> interior, const geom::NormalCone& cone,
               std::span<const Point> candidates, const SpectralParams& params, PatchScratch& s,
               PreparedPatch& out, sda::HeightGrid& grid, std::vector<uint32_t>& overlap) {
  const std::span<const Point> one[1] = {candidates};
  fit_patch_ranges(interior, cone, one, params, s, out, grid, overlap);
}

void fit_patch(std::span<const Point> interior, const geom::NormalCone& cone,
               std::span<const std::span<const Point>> candidates, const SpectralParams& params,
               PatchScratch& s, PreparedPatch& out, sda::HeightGrid& grid,
               std::vector<uint32_t>& overlap) {
  fit_patch_ranges(interior, cone, candidates, params, s, out, grid, overlap);
}

void build_blend_weights(std::span<const Point> interior, const PreparedPatch& patch,
                         const SpectralParams& params, sda::GridSize sda_size, PatchScratch& s,
                         sda::HeightGrid& weight) {
  s.uv.clear();
  for (const Point& p : interior) {
    const Eigen::Vector3d l = patch.frame.to_local(pos(p));
    s.uv.emplace_back(l.x(), l.y());
  }
  s.weights.build(s.uv, patch.interior, patch.extended, params.overlap, patch.spacing, sda_size,
                  weight);
}

void filtered_surface(const PreparedPatch& patch, const spectral::Spectrum& spectrum,
                      const sda::HeightGrid& weight, const spectral::FilterChain& chain,
                      blend::PatchSurface& out, double* parseval) {
  chain.reconstruct(spectrum, patch.frame, patch.spacing, out.height, parseval);
  out.frame = patch.frame;
  out.interior = patch.interior;
  out.extended = patch.extended;
  out.weight = weight;
  out.spacing = patch.spacing;
}

}  // namespace specstream::pipeline
