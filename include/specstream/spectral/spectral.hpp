// Spectral representation of one patch: FFT of its height grid, power spectrum, Parseval error
// and the filters (transfer functions in physical units).
//
// The SDA grid of a patch is not periodic, and a plain DFT treats it as if it were: a height
// jump between opposite edges becomes a discontinuity whose smoothing smears into the borders.
// forward() therefore removes a least-squares plane (kept in the Spectrum, added back by
// inverse()) and transforms the half-sample mirror extension of the residual (a 2N x 2M even
// grid, the DFT form of a DCT-II), which leaves no jump at any edge. The measured border errors
// that chose this default are in docs/filters.md; the other modes stay selectable.
//
// Frequencies: stored coefficient (k, l) of a transform of size tu x tv (r2c half layout, k in
// [0, tu/2], l in [0, tv)) has the physical frequency fk = k / (tu * du), fl = l' / (tv * dv)
// cycles per model unit, l' = l <= tv/2 ? l : l - tv (the aliased signed index), |f| = hypot.
// Filters are parameterised in model units or relative to the patch's mean point spacing, so the
// same filter means the same thing on every patch (each patch scales by its own du, dv).
#pragma once

#include "specstream/sda/sda.hpp"
#include "specstream/spectral/region.hpp"

#include <complex>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

namespace specstream::spectral {

// How forward() treats the non-periodic grid. Stored in the Spectrum; inverse() undoes it.
enum class Boundary : uint8_t {
  kPeriodic = 0,       // plain DFT of the grid as it is (for periodic test signals)
  kDetrend = 1,        // remove a least-squares quadric, DFT of the residual
  kMirror = 2,         // DFT of the 2N x 2M half-sample mirror extension
  kDetrendMirror = 3,  // both (default: lowest border error, see docs/filters.md)
};
constexpr Boundary kDefaultBoundary = Boundary::kDetrendMirror;
const char* boundary_name(Boundary b);

struct Spectrum {
  // Transform size (== grid size, or 2x in each dimension for the mirror modes). c holds the
  // r2c half layout of that size: c[l * (nu/2 + 1) + k], k in [0, nu/2], l in [0, nv).
  int nu = 0, nv = 0;
  std::vector<std::complex<float>> c;
  // Size and spacing of the grid this came from; inverse() restores exactly this geometry.
  int grid_nu = 0, grid_nv = 0;
  double u0 = 0, v0 = 0, du = 1, dv = 1;
  Boundary boundary = Boundary::kPeriodic;
  // Removed least-squares quadric, in node-index units x = i - (grid_nu-1)/2,
  // y = j - (grid_nv-1)/2 about the grid centre:
  //   h_trend = t0 + t1 x + t2 y + t3 (x^2 - mx2) + t4 x y + t5 (y^2 - my2)
  double trend[6] = {0, 0, 0, 0, 0, 0};
  double trend_mx2 = 0, trend_my2 = 0;
  double trend_at(double x, double y) const {
    return trend[0] + trend[1] * x + trend[2] * y + trend[3] * (x * x - trend_mx2) +
           trend[4] * x * y + trend[5] * (y * y - trend_my2);
  }

  int half_nu() const { return nu / 2 + 1; }
  size_t coeff_count() const { return size_t(half_nu()) * size_t(nv); }
  std::complex<float>& at(int k, int l) { return c[size_t(l) * half_nu() + k]; }
  std::complex<float> at(int k, int l) const { return c[size_t(l) * half_nu() + k]; }
  int signed_l(int l) const { return l <= nv / 2 ? l : l - nv; }
  // Physical frequency of stored coefficient (k, l) in cycles per model unit (uses du, dv).
  double freq_u(int k) const { return k / (nu * du); }
  double freq_v(int l) const { return signed_l(l) / (nv * dv); }
  double freq(int k, int l) const;
  // How many full coefficients stored (k, l) stands for in the full spectrum (1 or 2).
  int multiplicity(int k) const { return (k == 0 || (nu % 2 == 0 && k == nu / 2)) ? 1 : 2; }
  // Number of grid copies the transform holds (1, or 4 for mirror modes): energies over the
  // transform divided by this are energies over the grid.
  int copies() const;
};

// FFTW single precision r2c / c2r. Plans are made once per transform size under one mutex
// (FFTW_ESTIMATE, so plans and therefore results never depend on timing), then executed with
// the new-array functions on per-thread aligned buffers: thread-safe, no allocation per call
// once a thread has seen a size (except growing `out.c` the first time).
class FftEngine {
 public:
  static FftEngine& instance();

  void forward(const sda::HeightGrid& grid, Spectrum& out,
               Boundary boundary = kDefaultBoundary);
  // Normalised: inverse(forward(x)) == x to float precision. Sets grid geometry from `in`.
  void inverse(const Spectrum& in, sda::HeightGrid& grid);

  // Number of distinct transform sizes planned so far (for tests of plan reuse).
  size_t plan_count() const;

  FftEngine(const FftEngine&) = delete;
  FftEngine& operator=(const FftEngine&) = delete;

 private:
  FftEngine();
  ~FftEngine();
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// |c|^2 for each stored coefficient (same layout as Spectrum::c).
std::vector<float> power_spectrum(const Spectrum& s);

// Power averaged over annuli of |f| (bin width = the transform's coarser fundamental frequency),
// with the cumulative fraction of the (non-DC) signal energy inside each bin's outer radius —
// the numbers to read filter parameters from (docs/filters.md).
struct RadialBin {
  double f_lo = 0, f_hi = 0;   // cycles per model unit
  double mean_power = 0;       // mean |c|^2 over the full-spectrum coefficients in the annulus
  double cumulative = 0;       // fraction of non-DC energy at |f| < f_hi
  size_t count = 0;            // full-spectrum coefficients in the annulus
};
std::vector<RadialBin> radial_power_spectrum(const Spectrum& s);

// Parseval estimate of || x - y ||_2 (sqrt of the sum of squares over the grid nodes, Eq. 3-4)
// for filtered spectrum `filtered` of `original`. Exact (to float rounding) for filters that keep
// the mirror symmetry, which every FilterChain filter does; the trend is never filtered, so it
// cancels. Throws Error if the two spectra differ in size or boundary mode.
double parseval_error(const Spectrum& original, const Spectrum& filtered);
// Parseval energy sum x^2 over the grid of the stored residual (trend removed).
double parseval_energy(const Spectrum& s);

// ---- Filters -------------------------------------------------------------------------------
//
// Text syntax (filter_syntax_help() has the full help; docs/filters.md the transfer functions):
//   identity
//   lowpass:cutoff=F | lowpass:wavelength=L            ideal low-pass, keeps |f| <= cutoff
//   gaussian | gaussian:wavelength=L | :cutoff=F | :sigma=S   gain 1/2 at the cut-off
//   bandstop:low=F1,high=F2[,gain=G]                   gain G (default 0) for F1 <= |f| <= F2
//   enhance:band=F1-F2,gain=G | enhance:low=F1[,high=F2],gain=G   gain G on the band
//   wiener[:blur=S][,noise=auto|SIGMA][,maxgain=G]      least-squares restoration of a Gaussian blur
// Lengths (wavelength, sigma, blur, noise) are model units, or `Ns` = N x mean point spacing.
// Frequencies (cutoff, low, high, band) are cycles per model unit, or `N/s` = N cycles per
// spacing. Several filters chain with ';' or as repeated --filter options (multiplied).
// FILTER@REGION (region.hpp) applies a filter only inside a sphere or box, fading in over the
// region's edge band: "gaussian:wavelength=8s@sphere:0,0,0.5,0.3;enhance:gain=2@box:...".

// A length or frequency parameter, either absolute (model units) or relative to the spacing.
struct Quantity {
  double value = 0;
  bool relative = false;  // value is in spacings (lengths) or cycles per spacing (frequencies)
  double length(double spacing) const { return relative ? value * spacing : value; }
  double frequency(double spacing) const { return relative ? value / spacing : value; }
};

enum class FilterKind : uint8_t { kIdentity, kLowpass, kGaussian, kBandstop, kEnhance, kWiener };

struct FilterSpec {
  FilterKind kind = FilterKind::kIdentity;
  // lowpass / gaussian: the cut-off frequency (gaussian: where the gain is 1/2).
  Quantity cutoff;
  bool cutoff_is_sigma = false;  // gaussian:sigma=S given: `cutoff` holds the spatial sigma
  // bandstop / enhance: the band [low, high] (high = +inf when open) and its gain.
  Quantity low, high;
  bool high_open = false;
  double gain = 0;
  // wiener: Gaussian blur sigma of the imaging response; noise sigma (model units or `s`), or
  // auto (estimated from the highest-frequency annulus); cap on the restoration gain.
  Quantity blur;
  bool noise_auto = true;
  Quantity noise;
  double max_gain = 3;
  // Local editing: when set, the filter acts only inside this region (see FilterChain).
  std::optional<Region> region;
  std::string text;  // canonical text (with "@region"), for reports and job parameters

  // Gaussian spatial sigma for a patch of this spacing (gaussian kind only).
  double gaussian_sigma(double spacing) const;
};

// Parses one filter ("gaussian:wavelength=4s"). Throws UsageError with filter_syntax_help().
FilterSpec parse_filter(const std::string& text);
// Parses a ';'-separated chain ("bandstop:low=0.1,high=0.2;gaussian").
std::vector<FilterSpec> parse_filter_chain(const std::string& text);
std::string filter_syntax_help();

// Wiener noise estimate from a spectrum: per-coefficient noise power |N|^2 (in the units of
// |c|^2), the mean power of the full-spectrum coefficients with |f| >= 0.8 * f_max where
// f_max = the largest |f| on the u or v axis (min of the two Nyquist frequencies).
double estimate_noise_power(const Spectrum& s, double du, double dv);
// Noise power per coefficient of white noise with standard deviation sigma (model units).
double noise_power_of_sigma(const Spectrum& s, double sigma);

class FilterChain {
 public:
  FilterChain() = default;
  explicit FilterChain(std::vector<FilterSpec> specs);
  // Multiplies the spectrum by the transfer functions of the filters without a region, in
  // order. du, dv are the patch grid spacing (model units; usually s.du, s.dv), `spacing` the
  // patch's mean point spacing (for "s" units). Deterministic; allocates nothing once warm
  // (Wiener keeps per-thread scratch).
  void apply(Spectrum& s, double du, double dv, double spacing) const;
  // The filtered height grid of a patch whose frame is `frame`: inverse(apply(spectrum)), and
  // then for each filter with a region, its own change (that filter applied on top of the
  // global ones, minus the global result) added at every node with the region's weight at the
  // node's world position. A patch no region reaches costs one inverse FFT, as without
  // regions. `change` (optional) receives ||grid - unfiltered grid||_2 over the nodes: the
  // Parseval estimate without regions, the measured difference with them.
  void reconstruct(const Spectrum& spectrum, const sda::PatchFrame& frame, double spacing,
                   sda::HeightGrid& out, double* change = nullptr) const;
  bool has_regions() const;
  // Gain of the non-adaptive filters at |f| (Wiener returns its blur-inverse cap; for plots).
  double transfer(double f, double spacing) const;
  const std::vector<FilterSpec>& specs() const { return specs_; }
  bool is_identity() const;

 private:
  static void apply_one(const FilterSpec& f, Spectrum& s, double du, double dv, double spacing);
  std::vector<FilterSpec> specs_;
};

}  // namespace specstream::spectral
