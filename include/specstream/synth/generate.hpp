// The synthetic scan generator: area-uniform samples of an analytic surface, with optional
// Gaussian noise along the exact normal, analytic blur, colour and intensity.
//
// Output is a pure function of GenerateParams: points are made in fixed batches of
// kGenerateBatch, batch b drawing from its own random stream Rng::for_stream(seed, b), so the
// result is byte-identical whatever the thread count, and any file can be regenerated (or its
// true surface rebuilt) from the parameters alone. The generator writes them into its output
// as one comment line, `specstream-generate shape=... points=... noise=... blur=... seed=...`,
// which parse_generator_comment() reads back.
//
// Units: `noise` (standard deviation) and `blur` (Gaussian width) are relative to the nominal
// bounding-box diagonal of the unblurred shape (Surface::diagonal()), e.g. noise=0.002 is 0.2%.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "specstream/geom/point.hpp"
#include "specstream/synth/surface.hpp"

namespace specstream::synth {

inline constexpr size_t kGenerateBatch = 65536;

struct GenerateParams {
  Shape shape = Shape::kSphere;
  uint64_t points = 100000;
  double noise = 0;  // sigma, relative to the diagonal
  double blur = 0;   // Gaussian width, relative to the diagonal
  bool colors = false;
  bool intensity = false;
  uint64_t seed = 1;
  bool operator==(const GenerateParams&) const = default;
};

// Attribute mask of generated points: normals always, colour and intensity when asked.
uint32_t generated_attributes(const GenerateParams& params);

// The surface the points are sampled from (blurred by params.blur), and the true one.
std::unique_ptr<Surface> make_surface(const GenerateParams& params);
std::unique_ptr<Surface> make_true_surface(const GenerateParams& params);

// Fills `out` with the points of batch `batch` (kGenerateBatch points, fewer for the last).
// Throws UsageError for invalid parameters.
void generate_batch(const Surface& surface, const GenerateParams& params, uint64_t batch,
                    std::vector<Point>& out);

// Streams all points, in order, to `consumer` in batches of at most kGenerateBatch. Batches are
// made in parallel (a TBB pipeline in the current arena, at most 8 batches in flight, ~25 MiB)
// while the consumer runs on earlier ones; the consumer is called serially, in batch order.
void generate(const GenerateParams& params,
              const std::function<void(std::span<const Point>)>& consumer);
// All points in memory (tests).
std::vector<Point> generate(const GenerateParams& params);

// "specstream-generate shape=bumpy-torus points=200000 noise=0.002 blur=0 seed=1 colors=0
// intensity=0" (numbers in shortest round-trip form, so parsing gives back equal params).
std::string generator_comment(const GenerateParams& params);
// Finds and parses the generator comment among a file's comments (with or without a leading
// "comment "). nullopt if there is none; FormatError if one is present but malformed.
std::optional<GenerateParams> parse_generator_comment(const std::vector<std::string>& comments);

// Throws UsageError unless the parameters are usable (finite, non-negative, sane ranges).
void validate(const GenerateParams& params);

}  // namespace specstream::synth
