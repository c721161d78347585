// `specstream generate`: writes a synthetic scan of an analytic surface (test data with a
// known truth). Streams in batches, so any point count runs in constant memory; the generator
// parameters go into the file as a comment so `specstream compare` can rebuild the surface.
#include <tbb/global_control.h>

#include <chrono>
#include <cstdio>
#include <memory>
#include <optional>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/synth/generate.hpp"

namespace specstream::cli {
namespace {

struct GenerateOptions {
  std::string shape = "bumpy-torus";
  std::string points = "100k";
  double noise = 0;
  double blur = 0;
  bool colors = false;
  bool intensity = false;
  bool ascii = false;
  uint64_t seed = 1;
  std::string out;
};

void run_generate(const GenerateOptions& o) {
  synth::GenerateParams p;
  const auto shape = synth::parse_shape(o.shape);
  if (!shape) throw UsageError("unknown --shape '" + o.shape + "'");
  p.shape = *shape;
  p.points = parse_count(o.points);
  p.noise = o.noise;
  p.blur = o.blur;
  p.colors = o.colors;
  p.intensity = o.intensity;
  p.seed = o.seed;
  synth::validate(p);
  const bool quiet = global_options().quiet;
  if (p.blur > 0 && !synth::shape_has_detail(p.shape) && !quiet)
    std::fprintf(stderr, "specstream: warning: --blur has no effect on shape '%s'\n",
                 o.shape.c_str());

  std::optional<tbb::global_control> threads;
  if (global_options().threads > 0)
    threads.emplace(tbb::global_control::max_allowed_parallelism, global_options().threads);

  io::WriteOptions wo;
  wo.ascii = o.ascii;
  wo.attributes = synth::generated_attributes(p);
  wo.comments.push_back(synth::generator_comment(p));
  const auto t0 = std::chrono::steady_clock::now();
  auto writer = io::create_point_writer(o.out, wo, p.points);
  synth::generate(p, [&](std::span<const Point> b) { writer->write(b.data(), b.size()); });
  writer->commit();
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (!quiet) {
    const double diag = synth::make_true_surface(p)->diagonal();
    std::fprintf(stderr,
                 "generated %llu points of %s (diagonal %.4g, noise sigma %.4g, blur width %.4g "
                 "model units) -> %s in %.2f s (%.2f M points/s)\n",
                 static_cast<unsigned long long>(p.points), o.shape.c_str(), diag, p.noise * diag,
                 synth::shape_has_detail(p.shape) ? p.blur * diag : 0.0, o.out.c_str(), secs,
                 secs > 0 ? p.points / secs / 1e6 : 0.0);
  }
}

CommandRegistration reg("generate", 10, [](CLI::App& app) {
  auto o = std::make_shared<GenerateOptions>();
  auto* sub = app.add_subcommand(
      "generate", "Write a synthetic scan of an analytic surface (test data with known truth)");
  std::vector<std::string> names;
  for (auto s : synth::all_shapes()) names.emplace_back(synth::shape_name(s));
  sub->add_option("--shape", o->shape, "Surface to sample")
      ->check(CLI::IsMember(names))
      ->capture_default_str();
  sub->add_option("--points", o->points, "Number of points (e.g. 2M, 500k)")->capture_default_str();
  sub->add_option("--noise", o->noise,
                  "Gaussian noise along the exact normal: sigma relative to the bounding-box "
                  "diagonal (0.002 = 0.2%)")
      ->capture_default_str();
  sub->add_option("--blur", o->blur,
                  "Analytic Gaussian blur of the surface detail: width relative to the "
                  "bounding-box diagonal (each sinusoid of frequency f scaled by "
                  "exp(-2 pi^2 f^2 W^2)); normals are those of the blurred surface")
      ->capture_default_str();
  sub->add_flag("--colors", o->colors, "Add an RGB colour derived from the height");
  sub->add_flag("--intensity", o->intensity, "Add an intensity (shading of the exact normal)");
  sub->add_option("--seed", o->seed, "Random seed (same seed, same file)")->capture_default_str();
  sub->add_flag("--ascii", o->ascii, "Write ASCII PLY instead of binary little-endian");
  sub->add_option("--out,-o", o->out, "Output file (.ply or .xyz)")->required();
  sub->footer(
      "Shapes: sphere, torus, bumpy-torus, terrain, plane, flat-curved.\n"
      "Example:\n"
      "  specstream generate --shape bumpy-torus --points 2M --noise 0.002 --seed 1 "
      "--out noisy.ply");
  sub->callback([o] { run_generate(*o); });
});

}  // namespace
}  // namespace specstream::cli
