// `specstream spectrum IN OUT.png --patch ID | --average`: the power spectrum of one patch (a
// centred log power image with circles holding 50% ... 99.9% of the energy) or the radial power
// averaged over every patch, plus the radial table on stdout — the numbers to choose filter
// parameters from (docs/filters.md).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <memory>
#include <optional>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/layout/patch_records.hpp"
#include "specstream/pipeline/engine.hpp"
#include "specstream/pipeline/spectral_model.hpp"
#include "specstream/render/render.hpp"
#include "specstream/spectral/spectral.hpp"
#include "support.hpp"

namespace specstream::cli {
namespace {

struct SpectrumOptions {
  std::string input, output;
  std::optional<uint32_t> patch;
  bool average = false, strict = false;
  int size = 600;
  double decades = 6;
  uint32_t max_patch_points = 4000;
  double max_aperture_deg = 90;
};

constexpr double kLevels[] = {0.5, 0.9, 0.98, 0.999};

std::string level_label(double q) {
  char buf[16];
  const double pct = q * 100;
  std::snprintf(buf, sizeof buf, std::abs(pct - std::round(pct)) < 1e-9 ? "%.0f%%" : "%.1f%%",
                pct);
  return buf;
}

// Frequency below which a fraction q of the energy lies: linear within the annulus where the
// cumulative fraction crosses q.
double frequency_at(const std::vector<double>& f_lo, const std::vector<double>& f_hi,
                    const std::vector<double>& cumulative, double q) {
  double prev = 0;
  for (size_t b = 0; b < cumulative.size(); ++b) {
    if (cumulative[b] >= q) {
      const double t = cumulative[b] > prev ? (q - prev) / (cumulative[b] - prev) : 1.0;
      return f_lo[b] + std::clamp(t, 0.0, 1.0) * (f_hi[b] - f_lo[b]);
    }
    prev = cumulative[b];
  }
  return f_hi.empty() ? 0.0 : f_hi.back();
}

// Power of the full (not half) spectrum at signed indices (k, l), via Hermitian symmetry.
double full_power(const spectral::Spectrum& s, int k, int l) {
  k = ((k % s.nu) + s.nu) % s.nu;
  l = ((l % s.nv) + s.nv) % s.nv;
  if (k > s.nu / 2) {
    k = s.nu - k;
    l = (s.nv - l) % s.nv;
  }
  return std::norm(s.at(k, l));
}

// Where the patches come from: a layout built here in memory from a point file or store, or
// the patch records of a laid-out job directory (`layout`, `run`), read one at a time so that
// even the whole-model average holds one patch in memory.
struct PatchSource {
  uint32_t count = 0;
  // Fills the patch's spectrum, mean point spacing and interior point count.
  std::function<void(uint32_t, spectral::Spectrum&, double&, uint64_t&)> get;
  std::shared_ptr<void> keep;  // what `get` reads from
};

PatchSource open_patches(const SpectrumOptions& o) {
  PatchSource src;
  if (pipeline::is_job(o.input)) {
    const std::string rec = (std::filesystem::path(o.input) / "patches.rec").string();
    if (!std::filesystem::exists(rec))
      throw Error(o.input + ": the job has no patch records yet (run `specstream layout` or "
                            "`specstream run` to the end of its records phase)");
    auto reader = std::make_shared<layout::PatchRecordReader>(rec);
    src.count = reader->count();
    src.keep = reader;
    src.get = [reader](uint32_t id, spectral::Spectrum& s, double& spacing, uint64_t& points) {
      thread_local layout::PatchRecord r;
      reader->read(id, r);
      spectral::FftEngine::instance().forward(r.grid, s, pipeline::SpectralParams{}.boundary);
      spacing = r.spacing;
      points = r.interior_count();
    };
    return src;
  }
  LoadedCloud cloud = load_points(o.input, o.strict);
  if (!(cloud.attributes & kAttrNormal))
    throw Error(o.input + ": the points have no normals; the patch layout needs them");
  if (cloud.points.empty()) throw Error(o.input + ": no valid points");
  pipeline::SpectralParams params;
  params.layout.max_patch_points = o.max_patch_points;
  params.layout.max_aperture = o.max_aperture_deg * M_PI / 180;
  auto model = std::make_shared<pipeline::SpectralModel>(
      pipeline::SpectralModel::build(cloud.points, params));
  src.count = uint32_t(model->patches().size());
  src.keep = model;
  src.get = [model](uint32_t id, spectral::Spectrum& s, double& spacing, uint64_t& points) {
    s = model->patches()[id].spectrum;
    spacing = model->patches()[id].spacing;
    points = model->layout().patches[id].points.size();
  };
  return src;
}

void run_spectrum(const SpectrumOptions& o) {
  ThreadLimit threads;
  if (!o.patch && !o.average) throw UsageError("spectrum: give --patch ID or --average");
  if (o.patch && o.average) throw UsageError("spectrum: --patch and --average exclude each other");
  const PatchSource patches = open_patches(o);
  if (patches.count == 0) throw Error(o.input + ": no patches");

  if (o.patch) {
    if (*o.patch >= patches.count)
      throw UsageError("--patch " + std::to_string(*o.patch) + ": the model has " +
                       std::to_string(patches.count) + " patches (ids 0.." +
                       std::to_string(patches.count - 1) + ")");
    spectral::Spectrum s;
    double spacing = 0;
    uint64_t points = 0;
    patches.get(*o.patch, s, spacing, points);
    const auto bins = spectral::radial_power_spectrum(s);
    std::vector<double> f_lo, f_hi, cum;
    for (const auto& b : bins) f_lo.push_back(b.f_lo), f_hi.push_back(b.f_hi), cum.push_back(b.cumulative);

    // Square plot in frequency space with one step df for both axes (du and dv may differ).
    const double step_u = 1.0 / (s.nu * s.du), step_v = 1.0 / (s.nv * s.dv);
    const double df = std::min(step_u, step_v);
    const double fmax = std::max(0.5 / s.du, 0.5 / s.dv);
    int n = 2 * int(std::ceil(fmax / df)) + 1;
    double plot_df = df;
    if (n > 401) {  // coarser display step for very large grids
      plot_df = 2 * fmax / 400;
      n = 401;
    }
    render::SpectrumPlot plot;
    plot.n = n;
    plot.df = plot_df;
    plot.decades = o.decades;
    plot.power.assign(size_t(n) * n, 0.0f);
    const int half = n / 2;
    for (int j = 0; j < n; ++j)
      for (int i = 0; i < n; ++i) {
        const double fu = (i - half) * plot_df, fv = (j - half) * plot_df;
        const int k = int(std::lround(fu / step_u)), l = int(std::lround(fv / step_v));
        if (2 * std::abs(k) > s.nu || 2 * std::abs(l) > s.nv) continue;
        plot.power[size_t(j) * n + i] = float(full_power(s, k, l));
      }
    for (double q : kLevels) plot.circles.push_back({frequency_at(f_lo, f_hi, cum, q), level_label(q)});
    char title[128];
    std::snprintf(title, sizeof title, "PATCH %u  GRID %dX%d  %u POINTS  LOG POWER", *o.patch,
                  s.grid_nu, s.grid_nv, uint32_t(points));
    plot.title = title;
    render::write_png(o.output, render::draw_spectrum(plot, o.size));

    std::printf("# patch %u: grid %d x %d (transform %d x %d, %s), du %.6g dv %.6g, spacing "
                "%.6g\n",
                *o.patch, s.grid_nu, s.grid_nv, s.nu, s.nv, spectral::boundary_name(s.boundary),
                s.du, s.dv, spacing);
    for (double q : kLevels)
      std::printf("# %s of the energy below %.6g cycles/unit (%.4g cycles/spacing)\n",
                  level_label(q).c_str(), frequency_at(f_lo, f_hi, cum, q),
                  frequency_at(f_lo, f_hi, cum, q) * spacing);
    std::printf("f_lo\tf_hi\tmean_power\tcumulative\n");
    for (const auto& b : bins)
      std::printf("%.6g\t%.6g\t%.6g\t%.6f\n", b.f_lo, b.f_hi, b.mean_power, b.cumulative);
    note("spectrum: wrote " + o.output);
    return;
  }

  // Average over patches in cycles per point spacing (so patches of different sampling agree):
  // each patch's annulus energies are normalised by the patch's non-DC energy, spread over
  // common bins, and summed in patch order.
  constexpr int kBins = 64;
  constexpr double kMaxF = 0.8;  // cycles per spacing; Nyquist is ~0.5 at kappa = 1
  std::vector<double> energy(kBins, 0.0), power(kBins, 0.0), weight(kBins, 0.0);
  uint32_t used = 0;
  spectral::Spectrum s;
  for (uint32_t id = 0; id < patches.count; ++id) {
    double spacing = 0;
    uint64_t points = 0;
    patches.get(id, s, spacing, points);
    const auto bins = spectral::radial_power_spectrum(s);
    double total = 0;
    for (const auto& b : bins) total += b.mean_power * double(b.count);
    if (!(total > 0) || !(spacing > 0)) continue;
    ++used;
    for (const auto& b : bins) {
      const double fc = 0.5 * (b.f_lo + b.f_hi) * spacing;
      const int k = int(fc / kMaxF * kBins);
      if (k < 0 || k >= kBins) continue;
      energy[k] += b.mean_power * double(b.count) / total;
      power[k] += b.mean_power / total;
      weight[k] += 1;
    }
  }
  if (used == 0) throw Error(o.input + ": no patch has a non-flat spectrum");
  double sum = 0;
  for (double e : energy) sum += e;
  std::vector<double> x, y, f_lo, f_hi, cum;
  double run = 0;
  for (int k = 0; k < kBins; ++k) {
    run += energy[k];
    f_lo.push_back(k * kMaxF / kBins), f_hi.push_back((k + 1) * kMaxF / kBins);
    cum.push_back(sum > 0 ? run / sum : 0);
    if (weight[k] > 0) {
      x.push_back((k + 0.5) * kMaxF / kBins);
      y.push_back(power[k] / weight[k]);
    }
  }
  std::vector<std::pair<double, std::string>> marks;
  for (double q : kLevels) marks.push_back({frequency_at(f_lo, f_hi, cum, q), level_label(q)});
  char title[128];
  std::snprintf(title, sizeof title, "MEAN RADIAL POWER OVER %u PATCHES (NORMALISED)", used);
  render::write_png(o.output, render::draw_log_curve(x, y, marks, title, "CYCLES PER SPACING",
                                                     o.size * 4 / 3, o.size));
  std::printf("# average over %u of %u patches; frequencies in cycles per point spacing\n", used,
              patches.count);
  for (const auto& [f, label] : marks)
    std::printf("# %s of the energy below %.4g cycles/spacing\n", label.c_str(), f);
  std::printf("f_lo\tf_hi\tmean_power\tcumulative\n");
  for (int k = 0; k < kBins; ++k)
    if (weight[k] > 0)
      std::printf("%.4g\t%.4g\t%.6g\t%.6f\n", f_lo[k], f_hi[k], power[k] / weight[k], cum[k]);
  note("spectrum: wrote " + o.output);
}

CommandRegistration reg("spectrum", 110, [](CLI::App& app) {
  auto o = std::make_shared<SpectrumOptions>();
  auto* sub = app.add_subcommand("spectrum", "Picture and table of a patch's power spectrum");
  sub->add_option("input", o->input,
                  "Point file with normals, store, or laid-out job directory (its patch records)")
      ->required();
  sub->add_option("output", o->output, "Output picture (.png)")->required();
  sub->add_option("--patch", o->patch, "Patch id (0 .. patches-1)");
  sub->add_flag("--average", o->average, "Radial power averaged over all patches (1-D plot)");
  sub->add_option("--size", o->size, "Picture height in pixels")
      ->capture_default_str()
      ->check(CLI::Range(128, 4096));
  sub->add_option("--decades", o->decades, "Dynamic range of the log power image")
      ->capture_default_str()
      ->check(CLI::Range(1.0, 16.0));
  sub->add_option("--max-patch-points", o->max_patch_points, "Maximum points per patch")
      ->capture_default_str();
  sub->add_option("--max-aperture", o->max_aperture_deg, "Normal cone aperture bound, degrees")
      ->capture_default_str()
      ->check(CLI::Range(1.0, 179.0));
  sub->add_flag("--strict", o->strict, "Reject points with invalid coordinates or normals");
  sub->footer(
      "Prints the radial table (f_lo, f_hi, mean power, cumulative energy fraction) on stdout.\n"
      "Examples:\n"
      "  specstream spectrum scan.ply patch0.png --patch 0\n"
      "  specstream spectrum scan.ply mean.png --average > radial.tsv\n"
      "  specstream spectrum scan.job mean.png --average    # a job made by layout or run");
  sub->callback([o] { run_spectrum(*o); });
});

}  // namespace
}  // namespace specstream::cli
