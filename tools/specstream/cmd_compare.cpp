// `specstream compare A [B] [--truth FILE] [--json]`: how close is cloud A to cloud B, and to
// the true surface when one of the files was made by `specstream generate`.
//
// A is streamed in batches; B is held in memory as positions (24 bytes a point) and normals
// (12 bytes) in a kd-tree for exact nearest-neighbour queries. The true surface is rebuilt
// from the generator comment of --truth, else of A, else of B; distances to it are exact
// closest-point distances, normal errors are against the exact normals.
#include <tbb/global_control.h>

#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>

#include "command.hpp"
#include "specstream/core/error.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/synth/generate.hpp"
#include "specstream/synth/measure.hpp"

namespace specstream::cli {
namespace {

struct CompareOptions {
  std::string a, b, truth;
  bool json = false;
};

struct CloudSummary {
  std::string path;
  uint64_t points = 0;
  uint64_t dropped = 0;
  bool normals = false;
  Box3 box;
};

nlohmann::json summary_json(const CloudSummary& s) {
  return {{"path", s.path},
          {"points", s.points},
          {"dropped", s.dropped},
          {"normals", s.normals},
          {"diagonal", s.box.diagonal()}};
}

nlohmann::json error_json(const synth::SurfaceError& e, double diag, bool signed_distance) {
  nlohmann::json d = {{"count", e.distance.count},
                      {"rms", e.distance.rms},
                      {"mean", e.distance.mean},
                      {"max", e.distance.max},
                      {"rms_rel", diag > 0 ? e.distance.rms / diag : 0.0},
                      {"max_rel", diag > 0 ? e.distance.max / diag : 0.0}};
  if (signed_distance) d["mean_signed"] = e.distance.mean_signed;
  nlohmann::json j = {{"distance", d}};
  if (e.normal.count > 0)
    j["normal_angle_deg"] = {{"count", e.normal.count},       {"mean", e.normal.mean_deg},
                             {"median", e.normal.median_deg}, {"rms", e.normal.rms_deg},
                             {"max", e.normal.max_deg},       {"flipped", e.normal.flipped}};
  if (signed_distance) j["unconverged"] = e.unconverged;
  return j;
}

nlohmann::json params_json(const synth::GenerateParams& p) {
  return {{"shape", std::string(synth::shape_name(p.shape))},
          {"points", p.points},
          {"noise", p.noise},
          {"blur", p.blur},
          {"seed", p.seed}};
}

std::optional<synth::GenerateParams> truth_from(const io::CloudInfo& info) {
  return synth::parse_generator_comment(info.comments);
}

void print_distance_row(const char* label, const synth::SurfaceError& e, double diag,
                        bool with_bias) {
  std::printf("  %-24s %12.5g %12.5g %12.5g %10.4f%%", label, e.distance.rms, e.distance.mean,
              e.distance.max, diag > 0 ? 100.0 * e.distance.rms / diag : 0.0);
  if (with_bias) std::printf(" %12.4g", e.distance.mean_signed);
  std::printf("\n");
}

void print_angle_row(const char* label, const synth::SurfaceError& e) {
  if (e.normal.count == 0) {
    std::printf("  %-24s (no normals to compare)\n", label);
    return;
  }
  std::printf("  %-24s %9.4f %9.4f %9.4f %9.3f %9llu\n", label, e.normal.mean_deg,
              e.normal.median_deg, e.normal.rms_deg, e.normal.max_deg,
              static_cast<unsigned long long>(e.normal.flipped));
}

void run_compare(const CompareOptions& o) {
  if (o.b.empty() && o.truth.empty())
    throw UsageError("compare needs a second cloud B, or --truth FILE (a generated file)");
  std::optional<tbb::global_control> threads;
  if (global_options().threads > 0)
    threads.emplace(tbb::global_control::max_allowed_parallelism, global_options().threads);

  auto reader_a = io::open_point_reader(o.a);
  CloudSummary sa{o.a, 0, 0, (reader_a->info().attributes & kAttrNormal) != 0, {}};

  // Truth: --truth first, then A's own comment, then B's.
  std::optional<synth::GenerateParams> truth;
  std::string truth_source;
  std::vector<std::string> warnings;
  if (!o.truth.empty()) {
    auto r = io::open_point_reader(o.truth);
    truth = truth_from(r->info());
    if (!truth)
      throw Error("'" + o.truth +
                  "' carries no 'specstream-generate' comment, so its true "
                  "surface is unknown");
    truth_source = o.truth;
  }
  if (!truth && (truth = truth_from(reader_a->info()))) truth_source = o.a;

  // B in memory.
  CloudSummary sb;
  synth::ReferenceCloud ref;
  std::vector<Point> batch(synth::kGenerateBatch);
  if (!o.b.empty()) {
    auto reader_b = io::open_point_reader(o.b);
    sb = {o.b, 0, 0, (reader_b->info().attributes & kAttrNormal) != 0, {}};
    const auto truth_b = truth_from(reader_b->info());
    if (!truth && truth_b) {
      truth = truth_b;
      truth_source = o.b;
    } else if (truth && truth_b &&
               (truth_b->shape != truth->shape || truth_b->blur != truth->blur)) {
      // Same surface is what makes B's truth and A's comparable; say so when it is not.
      warnings.push_back("'" + o.b + "' was generated from another surface (" +
                         synth::generator_comment(*truth_b) + ") than the truth used, from '" +
                         truth_source + "'");
    }
    std::vector<std::array<double, 3>> pos;
    std::vector<std::array<float, 3>> nrm;
    if (reader_b->info().count) pos.reserve(*reader_b->info().count);
    if (sb.normals && reader_b->info().count) nrm.reserve(*reader_b->info().count);
    while (size_t n = reader_b->read(batch.data(), batch.size())) {
      for (size_t i = 0; i < n; ++i) {
        const Point& q = batch[i];
        pos.push_back({q.p[0], q.p[1], q.p[2]});
        if (sb.normals) nrm.push_back({q.n[0], q.n[1], q.n[2]});
        sb.box.add(q.p);
      }
    }
    sb.points = pos.size();
    sb.dropped = reader_b->dropped_points();
    if (pos.empty()) throw Error("'" + o.b + "' holds no points to compare against");
    ref = synth::ReferenceCloud(std::move(pos), std::move(nrm));
  }

  std::unique_ptr<synth::Surface> true_surface, blurred_surface;
  if (truth) {
    true_surface = synth::make_true_surface(*truth);
    if (truth->blur > 0 && synth::shape_has_detail(truth->shape))
      blurred_surface = synth::make_surface(*truth);
  }

  synth::ErrorAccumulator c2c, vs_truth, vs_blurred;
  while (size_t n = reader_a->read(batch.data(), batch.size())) {
    const std::span<const Point> pts(batch.data(), n);
    for (const auto& q : pts) sa.box.add(q.p);
    sa.points += n;
    if (ref.size() > 0) synth::accumulate_cloud_to_cloud(ref, pts, sa.normals, c2c);
    if (true_surface) synth::accumulate_against_surface(*true_surface, pts, sa.normals, vs_truth);
    if (blurred_surface)
      synth::accumulate_against_surface(*blurred_surface, pts, sa.normals, vs_blurred);
  }
  sa.dropped = reader_a->dropped_points();
  if (sa.points == 0) throw Error("'" + o.a + "' holds no points to compare");
  if (truth && vs_truth.result().unconverged > 0)
    warnings.push_back(std::to_string(vs_truth.result().unconverged) +
                       " closest-point iterations did not converge (points far from the "
                       "surface); their distances are the best found");

  // Relative figures use the true surface's nominal diagonal, else B's, else A's box.
  double diag = sa.box.diagonal();
  std::string diag_source = "a";
  if (true_surface) {
    diag = true_surface->diagonal();
    diag_source = "truth";
  } else if (ref.size() > 0) {
    diag = sb.box.diagonal();
    diag_source = "b";
  }

  if (o.json) {
    nlohmann::json j;
    j["a"] = summary_json(sa);
    j["b"] = o.b.empty() ? nlohmann::json(nullptr) : summary_json(sb);
    j["diagonal"] = diag;
    j["diagonal_source"] = diag_source;
    j["cloud_to_cloud"] =
        ref.size() > 0 ? error_json(c2c.result(), diag, false) : nlohmann::json(nullptr);
    if (truth) {
      j["truth"] = error_json(vs_truth.result(), diag, true);
      j["truth"]["source"] = truth_source;
      j["truth"]["params"] = params_json(*truth);
      j["truth"]["comment"] = synth::generator_comment(*truth);
      if (blurred_surface) j["blurred_surface"] = error_json(vs_blurred.result(), diag, true);
    } else {
      j["truth"] = nullptr;
    }
    j["warnings"] = warnings;
    std::printf("%s\n", j.dump(2).c_str());
    return;
  }

  auto describe = [](const char* tag, const CloudSummary& s) {
    std::printf("%s  %s: %llu points%s", tag, s.path.c_str(),
                static_cast<unsigned long long>(s.points), s.normals ? ", normals" : "");
    if (s.dropped)
      std::printf(", %llu invalid dropped", static_cast<unsigned long long>(s.dropped));
    std::printf("\n");
  };
  describe("A", sa);
  if (!o.b.empty()) describe("B", sb);
  if (truth)
    std::printf("truth  %s (from %s)\n", synth::generator_comment(*truth).c_str(),
                truth_source.c_str());
  std::printf("diagonal %.6g (%s)\n\n", diag,
              diag_source == "truth" ? "true surface bounding box"
              : diag_source == "b"   ? "bounding box of B"
                                     : "bounding box of A");
  std::printf("  %-24s %12s %12s %12s %11s %12s\n", "distance", "rms", "mean", "max", "rms/diag",
              truth ? "mean signed" : "");
  if (ref.size() > 0) print_distance_row("A -> nearest of B", c2c.result(), diag, false);
  if (truth) {
    print_distance_row("A -> true surface", vs_truth.result(), diag, true);
    if (blurred_surface)
      print_distance_row("A -> blurred surface", vs_blurred.result(), diag, true);
  }
  if (sa.normals && ((ref.size() > 0 && ref.has_normals()) || truth)) {
    std::printf("\n  %-24s %9s %9s %9s %9s %9s\n", "normal angle (degrees)", "mean", "median",
                "rms", "max", "flipped");
    if (ref.size() > 0 && ref.has_normals()) print_angle_row("A vs nearest of B", c2c.result());
    if (truth) print_angle_row("A vs exact normals", vs_truth.result());
    if (blurred_surface) print_angle_row("A vs blurred normals", vs_blurred.result());
  }
  for (const auto& w : warnings) std::printf("\nwarning: %s\n", w.c_str());
}

CommandRegistration reg("compare", 90, [](CLI::App& app) {
  auto o = std::make_shared<CompareOptions>();
  auto* sub = app.add_subcommand(
      "compare", "Distances from cloud A to cloud B and to the true surface of generated data");
  sub->add_option("A", o->a, "Cloud to measure (streamed)")->required();
  sub->add_option("B", o->b, "Reference cloud (held in memory: ~40 bytes a point)");
  sub->add_option("--truth", o->truth,
                  "A file written by `specstream generate` whose comment names the true surface "
                  "(default: the comment of A, else of B)");
  sub->add_flag("--json", o->json, "Machine-readable output");
  sub->footer(
      "Example:\n"
      "  specstream compare denoised.ply noisy.ply        # noisy.ply made by generate\n"
      "  specstream compare denoised.ply --truth noisy.ply --json");
  sub->callback([o] { run_compare(*o); });
});

}  // namespace
}  // namespace specstream::cli
