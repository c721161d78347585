// Power spectrum, radial power, Parseval error and noise estimates.
#include "specstream/core/error.hpp"
#include "specstream/spectral/spectral.hpp"

#include <algorithm>
#include <cmath>

namespace specstream::spectral {

// |f| from its components; plain sqrt (the components are never near overflow, and hypot's
// care costs several times more in the per-coefficient loops).
static inline double radius(double a, double b) { return std::sqrt(a * a + b * b); }

std::vector<float> power_spectrum(const Spectrum& s) {
  std::vector<float> p(s.c.size());
  for (size_t k = 0; k < s.c.size(); ++k) p[k] = std::norm(s.c[k]);
  return p;
}

double parseval_energy(const Spectrum& s) {
  const int hu = s.half_nu();
  double e = 0;
  for (int l = 0; l < s.nv; ++l)
    for (int k = 0; k < hu; ++k) e += s.multiplicity(k) * double(std::norm(s.at(k, l)));
  return e / (double(s.nu) * s.nv) / s.copies();
}

double parseval_error(const Spectrum& x, const Spectrum& y) {
  if (x.nu != y.nu || x.nv != y.nv || x.boundary != y.boundary || x.c.size() != y.c.size() ||
      x.c.size() != x.coeff_count())
    throw Error("parseval_error: the spectra differ in size or boundary mode");
  const int hu = x.half_nu();
  double e = 0;  // double accumulator: the sum spans many orders of magnitude
  for (int l = 0; l < x.nv; ++l) {
    for (int k = 0; k < hu; ++k) {
      const std::complex<double> a = x.at(k, l), b = y.at(k, l);
      e += x.multiplicity(k) * std::norm(a - b);
    }
  }
  return std::sqrt(e / (double(x.nu) * x.nv) / x.copies());
}

std::vector<RadialBin> radial_power_spectrum(const Spectrum& s) {
  std::vector<RadialBin> bins;
  if (s.c.size() != s.coeff_count() || s.nu < 1 || s.nv < 1) return bins;
  const double fu = 1.0 / (s.nu * s.du), fv = 1.0 / (s.nv * s.dv);
  const double width = std::max(fu, fv);
  double fmax = 0;
  const int hu = s.half_nu();
  for (int l = 0; l < s.nv; ++l)
    for (int k = 0; k < hu; ++k) fmax = std::max(fmax, s.freq(k, l));
  const int nb = std::max(1, int(std::floor(fmax / width + 0.5)) + 1);
  bins.resize(nb);
  std::vector<double> energy(nb, 0.0);
  double total = 0;
  for (int l = 0; l < s.nv; ++l) {
    for (int k = 0; k < hu; ++k) {
      if (k == 0 && l == 0) continue;
      const int b = std::min(nb - 1, int(std::floor(s.freq(k, l) / width + 0.5)));
      const double p = std::norm(std::complex<double>(s.at(k, l)));
      const int m = s.multiplicity(k);
      energy[b] += m * p;
      bins[b].count += m;
      total += m * p;
    }
  }
  double cum = 0;
  for (int b = 0; b < nb; ++b) {
    bins[b].f_lo = std::max(0.0, (b - 0.5) * width);
    bins[b].f_hi = (b + 0.5) * width;
    bins[b].mean_power = bins[b].count ? energy[b] / double(bins[b].count) : 0.0;
    cum += energy[b];
    bins[b].cumulative = total > 0 ? cum / total : 1.0;
  }
  return bins;
}

double estimate_noise_power(const Spectrum& s, double du, double dv) {
  const double fmax = std::min(0.5 / du, 0.5 / dv);
  const double lim = 0.8 * fmax;
  const bool mirror = s.copies() > 1;
  const int hu = s.half_nu();
  double e = 0;
  double n = 0;
  for (int l = 0; l < s.nv; ++l) {
    // The half-sample mirror extension has identically zero Nyquist rows / columns (its DCT
    // form has no such term): counting them would bias the estimate low.
    if (mirror && s.nv % 2 == 0 && l == s.nv / 2) continue;
    const double fl = s.signed_l(l) / (s.nv * dv);
    for (int k = 0; k < hu; ++k) {
      if (mirror && s.nu % 2 == 0 && k == s.nu / 2) continue;
      const double fk = k / (s.nu * du);
      if (radius(fk, fl) < lim) continue;
      const int m = s.multiplicity(k);
      e += m * double(std::norm(s.at(k, l)));
      n += m;
    }
  }
  return n > 0 ? e / n : 0.0;
}

double noise_power_of_sigma(const Spectrum& s, double sigma) {
  // White noise of variance sigma^2 on the grid: every (non-axis) coefficient of the unnormalised
  // transform has expected power sigma^2 * (number of transform samples), mirror or not.
  return sigma * sigma * double(s.nu) * double(s.nv);
}

}  // namespace specstream::spectral
