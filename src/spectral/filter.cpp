// Filter parsing and the transfer functions of FilterChain.
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/spectral/spectral.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <optional>
#include <numbers>

namespace specstream::spectral {

// |f| from its components; plain sqrt (the components are never near overflow, and hypot's
// care costs several times more in the per-coefficient loops).
static inline double radius(double a, double b) { return std::sqrt(a * a + b * b); }

std::string filter_syntax_help() {
  return "Filter syntax: NAME[:KEY=VALUE[,KEY=VALUE...]]; chain several with ';' (applied in\n"
         "order, transfer functions multiply). |f| is the spatial frequency on a patch.\n"
         "  identity                        no change (also: none)\n"
         "  lowpass[:cutoff=F|wavelength=L] ideal low-pass: keep |f| <= F (default wavelength=4s)\n"
         "  gaussian[:wavelength=L|cutoff=F|sigma=S]\n"
         "                                  Gaussian low-pass, gain exp(-2 pi^2 S^2 |f|^2); with\n"
         "                                  wavelength/cutoff the gain is 1/2 at that frequency\n"
         "                                  (default wavelength=4s, i.e. S = 0.75s)\n"
         "  bandstop:low=F1,high=F2[,gain=G]  gain G (default 0) for F1 <= |f| <= F2 (also band=F1-F2)\n"
         "  enhance:band=F1-F2[,gain=G]     gain G (default 2) on the band (or low=F1[,high=F2])\n"
         "  wiener[:blur=S][,noise=auto|N][,maxgain=G]\n"
         "                                  least-squares restoration of a Gaussian blur of sigma S\n"
         "                                  (default 1s, 0 = denoise only) under noise of sigma N\n"
         "                                  (default auto: from\n"
         "                                  the highest-frequency annulus); gain capped at G\n"
         "                                  (default 3)\n"
         "Units: lengths (L, S, N) are model units, or Ks = K times the patch's mean point\n"
         "spacing (4s). Frequencies (F) are cycles per model unit, or K/s = K cycles per spacing\n"
         "(0.25/s == wavelength=4s).\n"
         "Examples: gaussian   gaussian:wavelength=0.5   lowpass:cutoff=0.2/s\n"
         "          bandstop:low=0.05,high=0.15   enhance:band=0.1/s-0.3/s,gain=2\n"
         "          wiener:blur=1.5s,noise=auto   \"bandstop:band=0.1-0.2;gaussian:sigma=1s\"";
}

namespace {

[[noreturn]] void fail(const std::string& text, const std::string& why) {
  throw UsageError("bad filter '" + text + "': " + why + "\n" + filter_syntax_help());
}

std::string trim(const std::string& s) {
  size_t a = 0, b = s.size();
  while (a < b && std::isspace(static_cast<unsigned char>(s[a]))) ++a;
  while (b > a && std::isspace(static_cast<unsigned char>(s[b - 1]))) --b;
  return s.substr(a, b - a);
}

std::string lower(std::string s) {
  for (auto& c : s) c = char(std::tolower(static_cast<unsigned char>(c)));
  return s;
}

double parse_number(const std::string& text, const std::string& key, const std::string& v) {
  if (v.empty()) fail(text, key + " has no value");
  char* end = nullptr;
  const double x = std::strtod(v.c_str(), &end);
  if (end != v.c_str() + v.size() || !std::isfinite(x))
    fail(text, key + "=" + v + " is not a number");
  return x;
}

// A length: "0.5" (model units) or "4s" (spacings).
Quantity parse_length(const std::string& text, const std::string& key, const std::string& v) {
  Quantity q;
  std::string num = v;
  if (!num.empty() && (num.back() == 's' || num.back() == 'S')) {
    if (num.size() >= 2 && num[num.size() - 2] == '/')
      fail(text, key + " is a length: give model units (0.5) or spacings (4s), not " + v);
    q.relative = true;
    num.pop_back();
  }
  q.value = parse_number(text, key, num);
  if (!(q.value > 0)) fail(text, key + " must be positive, got " + v);
  return q;
}

// A frequency: "0.2" (cycles per model unit) or "0.25/s" (cycles per spacing).
Quantity parse_frequency(const std::string& text, const std::string& key, const std::string& v) {
  Quantity q;
  std::string num = v;
  if (num.size() >= 2 && num.substr(num.size() - 2) == "/s") {
    q.relative = true;
    num.resize(num.size() - 2);
  } else if (!num.empty() && (num.back() == 's' || num.back() == 'S')) {
    fail(text, key + " is a frequency: give cycles per unit (0.2) or cycles per spacing "
                     "(0.25/s); a length in spacings goes in wavelength=");
  }
  q.value = parse_number(text, key, num);
  if (!(q.value >= 0)) fail(text, key + " must not be negative, got " + v);
  return q;
}

// "F1-F2": split at a '-' that is not an exponent sign.
std::pair<std::string, std::string> split_band(const std::string& text, const std::string& v) {
  for (size_t i = 1; i < v.size(); ++i) {
    if (v[i] == '-' && v[i - 1] != 'e' && v[i - 1] != 'E')
      return {v.substr(0, i), v.substr(i + 1)};
  }
  fail(text, "band=" + v + " must be LOW-HIGH, e.g. band=0.1-0.3");
}

std::string fmt(double x) {
  char b[64];
  std::snprintf(b, sizeof b, "%.9g", x);
  return b;
}
std::string fmt_length(const Quantity& q) { return fmt(q.value) + (q.relative ? "s" : ""); }
std::string fmt_freq(const Quantity& q) { return fmt(q.value) + (q.relative ? "/s" : ""); }

// Gain 1/2 at cut-off fc: exp(-2 pi^2 sigma^2 fc^2) = 1/2.
const double kHalfGainSigmaTimesF = std::sqrt(std::log(2.0) / 2.0) / std::numbers::pi;

}  // namespace

namespace {
FilterSpec parse_plain_filter(const std::string& text);
}  // namespace

double FilterSpec::gaussian_sigma(double spacing) const {
  if (cutoff_is_sigma) return cutoff.length(spacing);
  const double fc = cutoff.frequency(spacing);
  return fc > 0 ? kHalfGainSigmaTimesF / fc : std::numeric_limits<double>::infinity();
}

FilterSpec parse_filter(const std::string& text_in) {
  std::string text = trim(text_in);
  std::optional<Region> region;
  if (const size_t at = text.find('@'); at != std::string::npos) {
    region = parse_region(text.substr(at + 1));
    text = trim(text.substr(0, at));
  }
  FilterSpec f = parse_plain_filter(text);
  if (region) {
    f.region = std::move(region);
    f.text += "@" + f.region->text;
  }
  return f;
}

namespace {

FilterSpec parse_plain_filter(const std::string& text) {
  FilterSpec f;
  const size_t colon = text.find(':');
  const std::string name = lower(trim(text.substr(0, colon)));
  std::vector<std::pair<std::string, std::string>> kv;
  if (colon != std::string::npos) {
    std::string rest = text.substr(colon + 1);
    size_t pos = 0;
    while (pos <= rest.size()) {
      size_t comma = rest.find(',', pos);
      if (comma == std::string::npos) comma = rest.size();
      const std::string item = trim(rest.substr(pos, comma - pos));
      pos = comma + 1;
      if (item.empty()) fail(text, "empty parameter");
      const size_t eq = item.find('=');
      if (eq == std::string::npos) fail(text, "parameter '" + item + "' is not KEY=VALUE");
      const std::string key = lower(trim(item.substr(0, eq)));
      for (const auto& [k, v] : kv)
        if (k == key) fail(text, "parameter " + key + " given twice");
      kv.emplace_back(key, trim(item.substr(eq + 1)));
    }
  }
  auto unknown = [&](const std::string& key) {
    fail(text, "filter '" + name + "' has no parameter '" + key + "'");
  };

  if (name == "identity" || name == "none") {
    f.kind = FilterKind::kIdentity;
    if (!kv.empty()) unknown(kv[0].first);
    f.text = "identity";
  } else if (name == "lowpass" || name == "gaussian") {
    f.kind = name == "lowpass" ? FilterKind::kLowpass : FilterKind::kGaussian;
    f.cutoff = {0.25, true};  // default: wavelength 4 spacings
    int given = 0;
    std::string canon = "wavelength=4s";
    for (const auto& [k, v] : kv) {
      if (k == "cutoff") {
        f.cutoff = parse_frequency(text, k, v);
        if (!(f.cutoff.value > 0)) fail(text, "cutoff must be positive");
        canon = "cutoff=" + fmt_freq(f.cutoff);
      } else if (k == "wavelength") {
        const Quantity L = parse_length(text, k, v);
        f.cutoff = {1.0 / L.value, L.relative};
        canon = "wavelength=" + fmt_length(L);
      } else if (k == "sigma" && f.kind == FilterKind::kGaussian) {
        f.cutoff = parse_length(text, k, v);
        f.cutoff_is_sigma = true;
        canon = "sigma=" + fmt_length(f.cutoff);
      } else {
        unknown(k);
      }
      ++given;
    }
    if (given > 1) fail(text, "give only one of cutoff=, wavelength=" +
                                  std::string(f.kind == FilterKind::kGaussian ? ", sigma=" : ""));
    f.text = name + ":" + canon;
  } else if (name == "bandstop" || name == "enhance") {
    const bool stop = name == "bandstop";
    f.kind = stop ? FilterKind::kBandstop : FilterKind::kEnhance;
    f.gain = stop ? 0.0 : 2.0;
    bool have_low = false, have_high = false;
    for (const auto& [k, v] : kv) {
      if (k == "band") {
        if (have_low || have_high) fail(text, "give band= or low=/high=, not both");
        const auto [a, b] = split_band(text, v);
        f.low = parse_frequency(text, "band", trim(a));
        f.high = parse_frequency(text, "band", trim(b));
        have_low = have_high = true;
      } else if (k == "low") {
        if (have_low) fail(text, "give band= or low=/high=, not both");
        f.low = parse_frequency(text, k, v);
        have_low = true;
      } else if (k == "high") {
        if (have_high) fail(text, "give band= or low=/high=, not both");
        f.high = parse_frequency(text, k, v);
        have_high = true;
      } else if (k == "gain") {
        f.gain = parse_number(text, k, v);
        if (!(f.gain >= 0)) fail(text, "gain must not be negative");
      } else {
        unknown(k);
      }
    }
    if (!have_low) fail(text, name + " needs its band: band=LOW-HIGH or low=LOW[,high=HIGH]");
    if (stop && !have_high) fail(text, "bandstop needs high= (or band=LOW-HIGH)");
    f.high_open = !have_high;
    if (have_high && f.low.relative == f.high.relative && !(f.high.value > f.low.value))
      fail(text, "the band's high edge must be above its low edge");
    f.text = name + ":low=" + fmt_freq(f.low) +
             (f.high_open ? std::string() : ",high=" + fmt_freq(f.high)) + ",gain=" + fmt(f.gain);
  } else if (name == "wiener") {
    f.kind = FilterKind::kWiener;
    f.blur = {1.0, true};
    for (const auto& [k, v] : kv) {
      if (k == "blur") {
        if (v == "0" || v == "0s") {
          f.blur = {0.0, false};  // pure denoising: phi = S / (S + N)
        } else {
          f.blur = parse_length(text, k, v);
        }
      } else if (k == "noise") {
        if (lower(v) == "auto") {
          f.noise_auto = true;
        } else {
          f.noise_auto = false;
          f.noise = parse_length(text, k, v);
        }
      } else if (k == "maxgain") {
        f.max_gain = parse_number(text, k, v);
        if (!(f.max_gain >= 1)) fail(text, "maxgain must be at least 1");
      } else {
        unknown(k);
      }
    }
    f.text = "wiener:blur=" + fmt_length(f.blur) +
             ",noise=" + (f.noise_auto ? std::string("auto") : fmt_length(f.noise)) +
             ",maxgain=" + fmt(f.max_gain);
  } else if (name.empty()) {
    fail(text, "no filter name");
  } else {
    fail(text, "unknown filter '" + name + "'");
  }
  return f;
}

}  // namespace

std::vector<FilterSpec> parse_filter_chain(const std::string& text) {
  std::vector<FilterSpec> out;
  size_t pos = 0;
  while (pos <= text.size()) {
    size_t semi = text.find(';', pos);
    if (semi == std::string::npos) semi = text.size();
    const std::string item = trim(text.substr(pos, semi - pos));
    if (!item.empty()) out.push_back(parse_filter(item));
    pos = semi + 1;
  }
  if (out.empty()) fail(text, "no filter given");
  return out;
}

FilterChain::FilterChain(std::vector<FilterSpec> specs) : specs_(std::move(specs)) {}

bool FilterChain::is_identity() const {
  for (const auto& f : specs_)
    if (f.kind != FilterKind::kIdentity) return false;
  return true;
}

namespace {

double band_gain(const FilterSpec& f, double freq, double spacing) {
  const double lo = f.low.frequency(spacing);
  const double hi = f.high_open ? std::numeric_limits<double>::infinity()
                                : f.high.frequency(spacing);
  return (freq >= lo && freq <= hi) ? f.gain : 1.0;
}

double static_gain(const FilterSpec& f, double freq, double spacing) {
  switch (f.kind) {
    case FilterKind::kIdentity: return 1.0;
    case FilterKind::kLowpass: return freq <= f.cutoff.frequency(spacing) ? 1.0 : 0.0;
    case FilterKind::kGaussian: {
      const double s = f.gaussian_sigma(spacing);
      return std::exp(-2.0 * std::numbers::pi * std::numbers::pi * s * s * freq * freq);
    }
    case FilterKind::kBandstop:
    case FilterKind::kEnhance: return band_gain(f, freq, spacing);
    case FilterKind::kWiener: {
      const double s = f.blur.length(spacing);
      const double r = std::exp(-2.0 * std::numbers::pi * std::numbers::pi * s * s * freq * freq);
      return std::min(f.max_gain, 1.0 / r);
    }
  }
  return 1.0;
}

// Wiener restoration of a Gaussian blur R (paper Eq. 6 in its regularised form):
//   phi = conj(R) |X|^2 / (|R|^2 |X|^2 + |N|^2) = (1/R) * |S|^2 / (|S|^2 + |N|^2),
// with |X|^2 the unblurred and |S|^2 = |R|^2 |X|^2 the blurred signal power. The two forms are
// equal; the first is the one to evaluate because it stays finite where R underflows. The power
// spectra must be estimated from the one observed spectrum, and where |S|^2 << |N|^2 an
// over-estimate of |S|^2 is multiplied by 1/R (large): the restoration then amplifies noise.
// So the estimate is made robust:
//  - |S|^2 per annulus of |f| (not per coefficient), = mean power - |N|^2, minus two standard
//    errors of that mean (a bin of m independent noise coefficients has a mean of relative
//    standard deviation 1/sqrt(m)), clamped at 0: only a significant excess counts as signal;
//  - the implied unblurred power |X|^2 = |S|^2 / R^2 is made non-increasing with |f| (surfaces
//    have decaying spectra; a rising |X|^2 is noise divided by a vanishing R^2);
//  - the gain is capped at max_gain.
void apply_wiener(const FilterSpec& f, Spectrum& s, double du, double dv, double spacing) {
  const double noise = f.noise_auto ? estimate_noise_power(s, du, dv)
                                    : noise_power_of_sigma(s, f.noise.length(spacing));
  // Annuli as wide as the grid's (not the mirror transform's) fundamental frequency: the mirror
  // transform's finer frequency steps carry no extra independent information.
  const double width = std::max(1.0 / (std::max(1, s.grid_nu) * du),
                                1.0 / (std::max(1, s.grid_nv) * dv));
  const int hu = s.half_nu();
  double fmax = 0;
  for (int l = 0; l < s.nv; ++l)
    fmax = std::max(fmax, radius((hu - 1) / (s.nu * du), s.signed_l(l) / (s.nv * dv)));
  const int nb = int(std::floor(fmax / width + 0.5)) + 2;
  // Per-thread scratch, reused: the filter allocates nothing once warm.
  thread_local std::vector<double> pw, cnt;
  pw.assign(nb, 0.0);
  cnt.assign(nb, 0.0);
  const bool mirror = s.copies() > 1;
  for (int l = 0; l < s.nv; ++l) {
    if (mirror && s.nv % 2 == 0 && l == s.nv / 2) continue;  // structural zeros
    const double fl = s.signed_l(l) / (s.nv * dv);
    for (int k = 0; k < hu; ++k) {
      if (mirror && s.nu % 2 == 0 && k == s.nu / 2) continue;
      const int b = int(std::floor(radius(k / (s.nu * du), fl) / width + 0.5));
      pw[b] += s.multiplicity(k) * double(std::norm(s.at(k, l)));
      cnt[b] += s.multiplicity(k);
    }
  }
  const double sb = f.blur.length(spacing);
  const double c2 = 2.0 * std::numbers::pi * std::numbers::pi * sb * sb;
  // Independent coefficients per bin: the full spectrum of a real grid holds each one twice
  // (conjugate pairs), that of a mirror extension four times ((+-k, +-l) are equal in size).
  const double dup = s.copies() > 1 ? 4.0 : 2.0;
  double envelope = std::numeric_limits<double>::infinity();
  for (int b = 0; b < nb; ++b) {
    if (cnt[b] <= 0) {
      pw[b] = 0;
      continue;
    }
    const double mean = pw[b] / cnt[b];
    const double m = std::max(1.0, cnt[b] / dup);
    double sig = std::max(mean - noise * (1.0 + 2.0 / std::sqrt(m)), 0.0);
    if (b > 0) {
      const double fb = b * width;
      const double r2 = std::exp(-2.0 * c2 * fb * fb);
      // Unblurred power estimate, non-increasing; back to blurred power.
      double x = r2 > 0 ? sig / r2 : (sig > 0 ? envelope : 0.0);
      x = std::min(x, envelope);
      envelope = x;
      sig = x * r2;
    }
    pw[b] = sig;  // blurred-signal power estimate at bin centre
  }
  // R is separable like any Gaussian: per-column factors, one exp per row.
  thread_local std::vector<double> rk;
  rk.resize(hu);
  for (int k = 0; k < hu; ++k) {
    const double fk = k / (s.nu * du);
    rk[k] = std::exp(-c2 * fk * fk);
  }
  for (int l = 0; l < s.nv; ++l) {
    const double fl = s.signed_l(l) / (s.nv * dv);
    const double rl = std::exp(-c2 * fl * fl);
    for (int k = 0; k < hu; ++k) {
      const double fr = radius(k / (s.nu * du), fl);
      double phi = 1.0;
      if (!(k == 0 && l == 0)) {
        const double x = fr / width;
        const int b0 = std::min(int(std::floor(x)), nb - 2);
        const double t = x - b0;
        const double sig = pw[b0] * (1 - t) + pw[b0 + 1] * t;
        const double r = rk[k] * rl;
        const double w = (sig + noise) > 0 ? sig / (sig + noise) : 0.0;
        phi = r > 0 ? std::min(f.max_gain, w / r) : (w > 0 ? f.max_gain : 0.0);
      }
      s.at(k, l) *= float(phi);
    }
  }
}

}  // namespace

double FilterChain::transfer(double freq, double spacing) const {
  double g = 1.0;
  for (const auto& f : specs_) g *= static_gain(f, freq, spacing);
  return g;
}

bool FilterChain::has_regions() const {
  for (const auto& f : specs_)
    if (f.region && f.kind != FilterKind::kIdentity) return true;
  return false;
}

void FilterChain::apply(Spectrum& s, double du, double dv, double spacing) const {
  if (s.c.size() != s.coeff_count()) throw Error("filter: spectrum size does not match");
  for (const auto& f : specs_)
    if (!f.region) apply_one(f, s, du, dv, spacing);
}

void FilterChain::reconstruct(const Spectrum& spectrum, const sda::PatchFrame& frame,
                              double spacing, sda::HeightGrid& out, double* change) const {
  thread_local Spectrum filtered, local;
  thread_local sda::HeightGrid edited, original;
  thread_local std::vector<float> weight;
  thread_local std::vector<float> base;
  // Whichever way the call ends, an outlier grid's scratch is not kept (core/memory.hpp).
  struct Trim {
    ~Trim() {
      trim_scratch(filtered.c);
      trim_scratch(local.c);
      trim_scratch(edited.h);
      trim_scratch(original.h);
      trim_scratch(weight);
      trim_scratch(base);
    }
  } trim;
  FftEngine& fft = FftEngine::instance();
  filtered = spectrum;
  apply(filtered, spectrum.du, spectrum.dv, spacing);
  fft.inverse(filtered, out);
  bool edited_any = false;
  if (has_regions()) {
    // Node weights come from the globally filtered surface's world positions; each region's
    // change is taken against that global result, so overlapping regions add. A region that
    // reaches no node of the patch costs nothing more.
    base = out.h;
    for (const auto& f : specs_) {
      if (!f.region || f.kind == FilterKind::kIdentity) continue;
      weight.assign(out.size(), 0.0f);
      bool any = false;
      for (int j = 0; j < out.nv; ++j)
        for (int i = 0; i < out.nu; ++i) {
          const size_t n = size_t(j) * out.nu + i;
          const Eigen::Vector3d x = frame.to_world(out.node_u(i), out.node_v(j), base[n]);
          weight[n] = float(f.region->weight(x, spacing));
          any = any || weight[n] > 0;
        }
      if (!any) continue;
      local = filtered;
      apply_one(f, local, spectrum.du, spectrum.dv, spacing);
      fft.inverse(local, edited);
      for (size_t n = 0; n < out.h.size(); ++n) out.h[n] += weight[n] * (edited.h[n] - base[n]);
      edited_any = true;
    }
  }
  if (!change) return;
  if (!edited_any) {
    *change = parseval_error(spectrum, filtered);
    return;
  }
  fft.inverse(spectrum, original);
  double e = 0;
  for (size_t n = 0; n < out.h.size(); ++n) {
    const double d = double(out.h[n]) - original.h[n];
    e += d * d;
  }
  *change = std::sqrt(e);
}

void FilterChain::apply_one(const FilterSpec& f, Spectrum& s, double du, double dv,
                            double spacing) {
  if (f.kind == FilterKind::kIdentity) return;
  const int hu = s.half_nu();
  {
    if (f.kind == FilterKind::kWiener) {
      apply_wiener(f, s, du, dv, spacing);
      return;
    }
    if (f.kind == FilterKind::kGaussian) {
      // Separable: exp(-c (fk^2 + fl^2)) = exp(-c fk^2) exp(-c fl^2); nu + nv exps, not nu * nv.
      const double sg = f.gaussian_sigma(spacing);
      const double c = 2.0 * std::numbers::pi * std::numbers::pi * sg * sg;
      thread_local std::vector<float> gk;
      gk.resize(hu);
      for (int k = 0; k < hu; ++k) {
        const double fk = k / (s.nu * du);
        gk[k] = float(std::exp(-c * fk * fk));
      }
      for (int l = 0; l < s.nv; ++l) {
        const double fl = s.signed_l(l) / (s.nv * dv);
        const float gl = float(std::exp(-c * fl * fl));
        std::complex<float>* row = s.c.data() + size_t(l) * hu;
        for (int k = 0; k < hu; ++k) row[k] *= gl * gk[k];
      }
      return;
    }
    for (int l = 0; l < s.nv; ++l) {
      const double fl = s.signed_l(l) / (s.nv * dv);
      std::complex<float>* row = s.c.data() + size_t(l) * hu;
      for (int k = 0; k < hu; ++k) {
        const double fr = radius(k / (s.nu * du), fl);
        row[k] *= float(static_gain(f, fr, spacing));
      }
    }
  }
}

}  // namespace specstream::spectral
