// The synthetic scan generator (see generate.hpp).
#include "specstream/synth/generate.hpp"

#include <tbb/parallel_pipeline.h>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <sstream>

#include "specstream/core/error.hpp"

namespace specstream::synth {
namespace {

// A height ramp (deep blue, green, brown, white) so colour carries visible structure.
void height_color(double t, uint8_t rgb[3]) {
  static const double stops[4][3] = {{30, 60, 160}, {60, 150, 70}, {140, 100, 60}, {245, 245, 245}};
  t = std::clamp(t, 0.0, 1.0) * 3.0;
  const int i = std::min(2, static_cast<int>(t));
  const double f = t - i;
  for (int k = 0; k < 3; ++k)
    rgb[k] = static_cast<uint8_t>(std::lround(stops[i][k] + f * (stops[i + 1][k] - stops[i][k])));
}

std::string format_double(double v) {
  char buf[64];
  auto res = std::to_chars(buf, buf + sizeof buf, v);
  return std::string(buf, res.ptr);
}

}  // namespace

uint32_t generated_attributes(const GenerateParams& params) {
  return kAttrNormal | (params.colors ? kAttrColor : 0u) | (params.intensity ? kAttrIntensity : 0u);
}

void validate(const GenerateParams& params) {
  if (!std::isfinite(params.noise) || params.noise < 0 || params.noise > 0.1)
    throw UsageError("--noise must be between 0 and 0.1 (relative to the diagonal)");
  if (!std::isfinite(params.blur) || params.blur < 0 || params.blur > 0.1)
    throw UsageError("--blur must be between 0 and 0.1 (relative to the diagonal)");
  if (params.points == 0) throw UsageError("--points must be at least 1");
}

std::unique_ptr<Surface> make_surface(const GenerateParams& params) {
  const double diag = make_shape(params.shape)->diagonal();
  return make_shape(params.shape, params.blur * diag);
}

std::unique_ptr<Surface> make_true_surface(const GenerateParams& params) {
  return make_shape(params.shape);
}

void generate_batch(const Surface& surface, const GenerateParams& params, uint64_t batch,
                    std::vector<Point>& out) {
  const uint64_t first = batch * kGenerateBatch;
  const size_t n =
      first >= params.points
          ? 0
          : static_cast<size_t>(std::min<uint64_t>(kGenerateBatch, params.points - first));
  out.resize(n);
  if (n == 0) return;
  Rng rng = Rng::for_stream(params.seed, batch);
  surface.sample(rng, out.data(), n);
  const Box3 box = surface.bounds();
  const double sigma = params.noise * box.diagonal();
  const double zlo = box.lo[2], zspan = std::max(box.extent(2), 1e-12);
  // Fixed light direction for the intensity: a shaded look that follows the geometry.
  const double light[3] = {0.3, 0.4, 0.866};
  for (auto& q : out) {
    if (params.colors) height_color((q.p[2] - zlo) / zspan, q.rgb);
    if (params.intensity) {
      const double l = q.n[0] * light[0] + q.n[1] * light[1] + q.n[2] * light[2];
      q.intensity = static_cast<float>(0.2 + 0.8 * std::max(0.0, l));
    }
  }
  // Noise last and from its own stream, so the noise-free positions are the same points
  // whatever the noise level (a noisy file and its clean twin correspond point by point).
  if (sigma > 0) {
    Rng noise = Rng::for_stream(params.seed ^ 0x6E6F697365ull, batch);
    for (auto& q : out) {
      const double g = sigma * noise.normal();
      for (int k = 0; k < 3; ++k) q.p[k] += g * q.n[k];
    }
  }
}

void generate(const GenerateParams& params,
              const std::function<void(std::span<const Point>)>& consumer) {
  validate(params);
  const auto surface = make_surface(params);
  const uint64_t batches = (params.points + kGenerateBatch - 1) / kGenerateBatch;
  // A pipeline: batch indices in order -> batches made in parallel -> consumer in order. At
  // most kTokens batches are in flight, and since both ends are serial and in order, batch b
  // is consumed before batch b + kTokens starts, so slot b % kTokens can be reused: bounded
  // memory (kTokens x 3 MiB), no allocation per batch, output independent of thread count,
  // and generation overlaps with the consumer (usually the file writer).
  constexpr size_t kTokens = 8;
  std::vector<std::vector<Point>> slots(kTokens);
  uint64_t next = 0;
  tbb::parallel_pipeline(
      kTokens,
      tbb::make_filter<void, uint64_t>(tbb::filter_mode::serial_in_order,
                                       [&](tbb::flow_control& fc) -> uint64_t {
                                         if (next == batches) {
                                           fc.stop();
                                           return 0;
                                         }
                                         return next++;
                                       }) &
          tbb::make_filter<uint64_t, uint64_t>(tbb::filter_mode::parallel,
                                               [&](uint64_t b) {
                                                 generate_batch(*surface, params, b,
                                                                slots[b % kTokens]);
                                                 return b;
                                               }) &
          tbb::make_filter<uint64_t, void>(tbb::filter_mode::serial_in_order, [&](uint64_t b) {
            consumer(std::span<const Point>(slots[b % kTokens]));
          }));
}

std::vector<Point> generate(const GenerateParams& params) {
  std::vector<Point> all;
  all.reserve(params.points);
  generate(params, [&](std::span<const Point> b) { all.insert(all.end(), b.begin(), b.end()); });
  return all;
}

std::string generator_comment(const GenerateParams& params) {
  std::string s = "specstream-generate shape=";
  s += shape_name(params.shape);
  s += " points=" + std::to_string(params.points);
  s += " noise=" + format_double(params.noise);
  s += " blur=" + format_double(params.blur);
  s += " seed=" + std::to_string(params.seed);
  s += params.colors ? " colors=1" : " colors=0";
  s += params.intensity ? " intensity=1" : " intensity=0";
  return s;
}

std::optional<GenerateParams> parse_generator_comment(const std::vector<std::string>& comments) {
  static const std::string kTag = "specstream-generate";
  for (std::string line : comments) {
    if (line.rfind("comment ", 0) == 0) line = line.substr(8);
    if (line.rfind(kTag, 0) != 0) continue;
    if (line.size() > kTag.size() && line[kTag.size()] != ' ') continue;
    auto bad = [&](const std::string& what) {
      return FormatError("malformed generator comment '" + line + "': " + what);
    };
    GenerateParams p;
    bool have_shape = false, have_points = false;
    std::istringstream in(line.substr(kTag.size()));
    std::string token;
    while (in >> token) {
      const auto eq = token.find('=');
      if (eq == std::string::npos) throw bad("expected key=value, got '" + token + "'");
      const std::string key = token.substr(0, eq), value = token.substr(eq + 1);
      auto as_u64 = [&]() {
        uint64_t v = 0;
        auto r = std::from_chars(value.data(), value.data() + value.size(), v);
        if (r.ec != std::errc() || r.ptr != value.data() + value.size())
          throw bad("bad integer for " + key);
        return v;
      };
      auto as_double = [&]() {
        double v = 0;
        auto r = std::from_chars(value.data(), value.data() + value.size(), v);
        if (r.ec != std::errc() || r.ptr != value.data() + value.size() || !std::isfinite(v))
          throw bad("bad number for " + key);
        return v;
      };
      if (key == "shape") {
        auto s = parse_shape(value);
        if (!s) throw bad("unknown shape '" + value + "'");
        p.shape = *s;
        have_shape = true;
      } else if (key == "points") {
        p.points = as_u64();
        have_points = true;
      } else if (key == "noise") {
        p.noise = as_double();
      } else if (key == "blur") {
        p.blur = as_double();
      } else if (key == "seed") {
        p.seed = as_u64();
      } else if (key == "colors") {
        p.colors = as_u64() != 0;
      } else if (key == "intensity") {
        p.intensity = as_u64() != 0;
      }
      // Unknown keys are ignored so that later versions can add fields.
    }
    if (!have_shape || !have_points) throw bad("needs at least shape= and points=");
    return p;
  }
  return std::nullopt;
}

}  // namespace specstream::synth
