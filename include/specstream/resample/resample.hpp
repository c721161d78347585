// Fourier resampling of one patch: choosing its sampling rate from its spectrum, band-limiting
// it, placing new samples and evaluating them on the blended surface.
//
// Subsampling follows the sampling theorem: a patch is low-pass filtered (an ideal radial
// low-pass) at the lowest cut-off f_c whose Parseval error estimate stays within the bound (or
// that keeps the asked fraction of the signal power), and the band-limited surface is sampled
// with interval 1/(2 f_c). Upsampling uses the same machinery with the interval set from the
// input spacing. So that density changes smoothly across patch borders, the rate is blended
// like positions (weights of the blending functions), discretised per cell of a grid in the
// patch's parameter plane (area weighted), and each cell takes the first n points of one
// tileable progressive Poisson-disk pattern (best-candidate construction): sparser cells hold
// a subset of what denser cells hold, so neighbouring cells of different rate never clump.
// Each sample has one home patch: a patch keeps a candidate only where its own blending weight
// is the largest of the patches covering it and where input data is near, so borders are
// neither doubled nor left empty.
//
// Everything here is a function of one patch plus its neighbours' surfaces (the stages the
// out-of-core engine drives); model_resampler.hpp runs them over an in-memory SpectralModel.
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <functional>
#include <limits>
#include <span>
#include <vector>

#include "specstream/blend/blend.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/sda/sda.hpp"
#include "specstream/spectral/spectral.hpp"

namespace specstream::resample {

// ---- Rate choice ----------------------------------------------------------------------------

// Radial energy profile of a patch spectrum: the Parseval energy (sum of squares over the grid
// nodes) of the coefficients in each annulus of width `bin_width`. Bin b > 0 holds the
// coefficients with (b - 1) w < |f| <= b w, bin 0 the DC term. band_limit() uses the same
// binning, so the error of keeping bins <= b is exactly the energy of the bins above b.
struct SpectrumProfile {
  double bin_width = 0;         // cycles per model unit (half the transform's finer fundamental)
  std::vector<double> energy;   // per bin
  std::vector<double> tail;     // tail[b] = energy of bins > b (tail.back() == 0)
  double signal = 0;            // non-DC energy (sum of energy[1..])
  double nodes = 1;             // grid nodes (the RMS is sqrt(energy / nodes))
  int bin_of(double f) const;   // bin of a frequency
};
SpectrumProfile profile_spectrum(const spectral::Spectrum& s);

// How the rate is chosen. Lengths in model units, spacings in the patch's surface spacing.
struct RateParams {
  // Error-driven subsampling: the cut-off is the lowest for which both hold (each when > 0).
  double max_error = 0;   // Parseval RMS over the patch grid nodes (model units)
  double keep_power = 0;  // fraction of the non-DC signal energy kept, in (0, 1]
  // Uniform resampling instead (when > 0): output density = factor x input density, with an
  // anti-aliasing low-pass at 1/(2 interval) (which does nothing for factor >= 1).
  double factor = 0;
  // Clamps on the interval, in surface spacings of the patch. The lower one only applies to
  // error-driven subsampling (it never makes more points than the input had).
  double min_interval = 1.0;
  double max_interval = 8.0;
};

struct PatchRate {
  int cutoff_bin = -1;  // keep bins <= this; -1 = keep everything (no filtering)
  double cutoff = std::numeric_limits<double>::infinity();  // cycles per model unit
  double interval = 0;  // sampling interval (model units)
  double error = 0;     // Parseval RMS estimate of the band limiting (model units)
  double kept = 0;      // non-DC energy kept (grid units) ...
  double signal = 0;    // ... of this much
  double density() const { return 1.0 / (interval * interval); }  // per unit surface area
};

// `surface_spacing`: mean input point spacing measured on the surface (model units).
// `sda_floor`: with keep_power, power below this RMS (the SDA's own error) is not chased.
PatchRate choose_rate(const SpectrumProfile& profile, double surface_spacing,
                      const RateParams& params, double sda_floor = 0);

// Ideal radial low-pass keeping bins <= cutoff_bin (-1: no change). Keeps the mirror symmetry.
void band_limit(spectral::Spectrum& s, const SpectrumProfile& profile, int cutoff_bin);

// ---- Sample patterns ------------------------------------------------------------------------

// A progressive Poisson-disk point set on the unit torus, made with the best-candidate
// algorithm (each new point is the candidate farthest, in toroidal distance, from all points
// so far). Every prefix is itself a well-spread tileable pattern, so the prefixes form the
// library of patterns at densities 1 .. size() per tile. Deterministic from its seed.
class SamplePattern {
 public:
  SamplePattern(size_t count, uint64_t seed, int candidates = 24);
  static const SamplePattern& standard();  // 1024 points, fixed seed (made once, thread-safe)
  size_t size() const { return points_.size(); }
  const std::array<float, 2>& operator[](size_t i) const { return points_[i]; }
  // Smallest toroidal distance among the first n points (tests).
  double min_distance(size_t n) const;

 private:
  std::vector<std::array<float, 2>> points_;
};

// ---- Per-patch input data -------------------------------------------------------------------

// The input points a patch sees (interior + overlap) bucketed on a grid in its (u, v) plane:
// says whether data lies near a surface point (so samples are never placed beyond the scan's
// edge, across holes, or on a part of the height field that no input point supports, e.g. where
// another sheet of the surface projects onto the same (u, v)) and finds the nearest input point
// (for colour and intensity).
class PointBuckets {
 public:
  // `uvh` of the points in the patch frame (ids are positions in `uvh`), their unit normals in
  // the frame (or none), `box` the region, `cell` ~ the point spacing.
  void build(std::span<const Eigen::Vector3d> uvh, std::span<const Eigen::Vector3d> normals,
             const sda::Rect2& box, double cell);
  // Some point lies within `radius` of (u, v, h) (3-D, in the frame), and (when normals were
  // given) the mean signed distance of (u, v, h) to the tangent planes of the points within
  // `radius` is within `plane_tolerance` plus three standard errors of that mean (noise
  // scatters the distances around zero; a site on an extrapolated fold is off all of them).
  bool near_data(double u, double v, double h, double radius, double plane_tolerance) const;
  // Position in `uvh` of the nearest point in (u, v) (searched over growing rings) among those
  // within h_tolerance in height when any is (else the nearest of all), or UINT32_MAX.
  uint32_t nearest(double u, double v, double h, double h_tolerance) const;
  double cell() const { return cell_; }

 private:
  int cell_of(double x, double x0, int n) const;
  double u0_ = 0, v0_ = 0, cell_ = 1;
  int nu_ = 0, nv_ = 0;
  std::vector<uint32_t> offsets_, ids_;
  std::vector<Eigen::Vector3f> uvh_;      // bucket order, relative to (u0, v0)
  std::vector<Eigen::Vector3f> normals_;  // bucket order (empty: no plane test)
};

// ---- Placement and evaluation -----------------------------------------------------------------

// A neighbour as placement and evaluation see it.
struct NeighbourRate {
  const blend::PatchSurface* geometry = nullptr;  // claim geometry and blending weight
  const blend::PatchSurface* filtered = nullptr;  // band-limited surface (evaluation only)
  double density = 0;
  uint32_t id = 0;
};

struct PatchSampling {
  uint32_t id = 0;
  const blend::PatchSurface* geometry = nullptr;  // claim geometry (smoothed SDA) + weights
  const blend::PatchSurface* filtered = nullptr;  // band-limited surface (evaluation only)
  double density = 0;                             // samples per unit surface area
  double interval = 0;
  std::span<const NeighbourRate> neighbours;      // candidate covering patches
  const PointBuckets* buckets = nullptr;
  double cos_overlap = 0;  // a neighbour covers a site only if its axis is this close to the
                           // site's normal (as overlap points are chosen) ...
  // ... and its surface passes within this distance of the site (model units; other sheets of
  // the surface that project onto the same parameters are not "covering"). Also the radius of
  // the near-data test: a site needs an input point this close.
  double surface_tolerance = 0;
  // The nearby points' tangent planes must pass this close to the site on average (model units):
  // a site on an extrapolated part of the height field lies off all of them.
  double plane_tolerance = std::numeric_limits<double>::infinity();
  // The home claims a site only where its blending weight is at least this: farther than about
  // an overlap width from its own points its surface is an extrapolation, and some other patch
  // owns the data there.
  double min_claim_weight = 0.15;
  // ... and where its surface normal is at least this close to its axis (its own normal cone
  // plus a margin).
  double cos_claim = -1;
};

// What a site knows about the patches covering it.
struct SiteCover {
  Eigen::Vector3d position, normal;  // on the home geometry surface
  double area_factor = 1;            // surface area per unit parameter area
  double home_weight = 0;
  double density = 0;                // blended rate
  bool claimed = false;  // the home's weight is >= min_claim_weight and the largest (ties: id)
  int count = 0;                     // covering neighbours, listed in `covering`
};
// Evaluates the cover at home parameters (u, v); `covering` receives (up to its size) the
// indices into ctx.neighbours of the neighbours covering the site.
SiteCover evaluate_cover(const PatchSampling& ctx, double u, double v,
                         std::span<uint8_t> covering);

// Whether input data supports the home surface at a site: an input point the patch sees lies
// within ctx.surface_tolerance of it in 3-D and the nearby tangent planes pass within
// ctx.plane_tolerance of it on average (so neither the scan's edge nor a hole is filled, and
// a steep or folded part that the height field only extrapolates over is not supported by the
// points of another sheet at the same parameters). True without buckets.
bool site_supported(const PatchSampling& ctx, const SiteCover& cover);

// The surface area a patch owns: its claim (the test placement uses: claimed and supported by
// data) integrated over a lattice of one point spacing of ctx.geometry, with the area factor.
// Claims depend on the surfaces and weights only, never on the rates, so the area is measured
// once with any rates. A patch that owns (almost) nothing (< 5 % of spacing^2 x points) keeps
// spacing^2 x points, so neighbours blending its rate see a sane number.
double claimed_area(const PatchSampling& ctx, uint64_t points);

// The max-error bound whose output count is closest to `target`: bisection of `estimate(e)`
// (a cheap count estimate) on log(e) in [1e-10, 1] x diagonal, then real counts `count(e)`
// (at most max_passes), each re-solving the estimate for target / k with k = count /
// estimate, inside a bracket every count tightens, until the count is within `tolerance`
// (relative). Returns the best bound; *passes and *count_out (if given) the counts made and
// the count at that bound. Both resampling drivers (in memory, out of core) use it.
double search_error_bound(const std::function<double(double)>& estimate,
                          const std::function<uint64_t(double)>& count, double target,
                          double diagonal, double tolerance, int max_passes,
                          uint32_t* passes = nullptr, uint64_t* count_out = nullptr);

// Blended sampling rate at a world point whose home is ctx.id (for coverage measurements).
double blended_density_at(const PatchSampling& ctx, const Eigen::Vector3d& world);

struct Site {
  double u = 0, v = 0;
};
// Places the samples the patch owns. Cells of side 2 * interval over its extended box, each
// with its area-weighted expected count n (rate x area factor at 2 x 2 points), rounded by a
// fixed per-cell dither to floor(n) or floor(n) + 1 pattern points; kept where claimed and near
// data. Deterministic; order is cell row-major, then pattern order.
void place_samples(const PatchSampling& ctx, const SamplePattern& pattern,
                   std::vector<Site>& out);
// Number place_samples would make, without storing them.
uint64_t count_samples(const PatchSampling& ctx, const SamplePattern& pattern);

// Evaluates sites on the blended band-limited surface: position by bilinear evaluation of the
// filtered surface and blending with the covering neighbours' filtered surfaces
// (blend::blend_point), normal from divided differences (blended likewise, refitted where the
// blend bends), colour, intensity and normal orientation from the nearest input point.
// `points` is the input block and `patch_points` the ids (into it) of the points the buckets
// were built from, in the same order. Appends to `out`; returns the number of refitted normals.
uint64_t evaluate_samples(const PatchSampling& ctx, std::span<const Site> sites,
                          std::span<const Point> points, std::span<const uint32_t> patch_points,
                          const blend::BlendParams& blend, std::vector<Point>& out);

}  // namespace specstream::resample
