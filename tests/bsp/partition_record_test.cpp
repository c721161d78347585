// The compact records of the out-of-core BSP's partition files (bsp/partition_record.hpp):
// a position decoded from a store (chunk origin + float offset) is found again as a float
// offset that gives back the same double, at every scale and in the rounding corner cases;
// and every point of a real store, with and without intensity and colour, survives encode and
// decode bit for bit.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>
#include <random>
#include <vector>

#include "bsp/partition_record.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;
using namespace specstream::bsp::detail;
namespace fs = std::filesystem;

namespace {

// p = origin + double(f), as the store's decoder computes it; float_offset must give a g with
// origin + double(g) == p. Returns how many of the cases needed a g other than float(p - o).
uint64_t check_offsets(double origin, const std::vector<float>& fs_, uint64_t& failures) {
  uint64_t other = 0;
  for (float f : fs_) {
    const double p = origin + double(f);
    float g = 0;
    if (!float_offset(p, origin, g) || origin + double(g) != p) {
      ++failures;
      continue;
    }
    other += g != static_cast<float>(p - origin);
  }
  return other;
}

}  // namespace

TEST(PartitionRecord, FloatOffsetGivesBackEveryDecodedPosition) {
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> unit(-1.0, 1.0);
  std::uniform_int_distribution<int> exp_o(-40, 40), exp_ratio(-70, 10);
  uint64_t failures = 0, cases = 0, other = 0;
  std::vector<float> fs_;
  for (int trial = 0; trial < 4000; ++trial) {
    // Origins of every magnitude; offsets from far larger than the origin down to far below
    // its last bit (where origin + f rounds, and p - origin is not f).
    const double origin = std::ldexp(unit(rng), exp_o(rng));
    fs_.clear();
    for (int k = 0; k < 250; ++k) {
      const double scale = std::ldexp(std::fabs(origin) + 1e-300, exp_ratio(rng));
      fs_.push_back(static_cast<float>(unit(rng) * scale));
    }
    // Offsets next to half an ulp of the origin: the ties of the rounding.
    const double half_ulp = 0.5 * (std::nextafter(std::fabs(origin), INFINITY) - std::fabs(origin));
    for (float f : {float(half_ulp), std::nextafter(float(half_ulp), 0.0f),
                    std::nextafter(float(half_ulp), 1.0f), float(-half_ulp), float(3 * half_ulp),
                    0.0f, std::numeric_limits<float>::denorm_min()})
      fs_.push_back(f);
    other += check_offsets(origin, fs_, failures);
    cases += fs_.size();
  }
  EXPECT_EQ(failures, 0u) << "of " << cases;
  // (float(p - origin) itself has always been the answer so far; the neighbours are a net.)
  std::printf("[ offsets  ] %llu cases, %llu needed a neighbour of float(p - origin)\n",
              (unsigned long long)cases, (unsigned long long)other);
}

TEST(PartitionRecord, EveryPointOfAStoreSurvivesEncodeAndDecode) {
  const fs::path dir =
      fs::temp_directory_path() / ("specstream-partition-record-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  for (bool extras : {false, true}) {
    synth::GenerateParams g;
    g.shape = synth::Shape::kBumpyTorus;
    g.points = 50000;
    g.seed = 3;
    g.colors = extras;
    g.intensity = extras;
    g.noise = 0.01;
    std::vector<Point> pts = synth::generate(g);
    // Far from the coordinate origin, where float offsets lose the most.
    for (Point& q : pts) q.p[0] += 12345.678;
    const uint32_t attrs = kAttrNormal | (extras ? (kAttrColor | kAttrIntensity) : 0u);
    const std::string path = (dir / (extras ? "extras.store" : "plain.store")).string();
    store::WriterOptions o;
    o.chunk_points = 4000;
    {
      store::StoreWriter w(path, attrs, o);
      w.append(pts.data(), pts.size());
      w.commit();
    }
    store::StoreReader in(path);
    for (bool wide : {false, true}) {
      SCOPED_TRACE(wide ? "8-byte indices" : "4-byte indices");
      const PartitionCodec codec(in, wide);
      EXPECT_EQ(codec.bytes(), (extras ? 32u : 24u) + (wide ? 8u : 4u));
      std::vector<Point> chunk;
      std::vector<std::byte> rec(codec.bytes());
      uint64_t checked = 0;
      for (uint64_t c = 0; c < in.chunk_count(); ++c) {
        in.decode_chunk(c, chunk);
        const uint64_t first = in.chunk_info(c).first_point;
        EXPECT_EQ(codec.chunk_of(first), c);
        for (size_t i = 0; i < chunk.size(); ++i) {
          const Point& q = chunk[i];
          codec.encode(q, first + i, codec.chunk_of(first + i), rec.data());
          Point back;
          back.flags = 7;
          uint64_t idx = 0;
          codec.decode(rec.data(), back, idx);
          ASSERT_EQ(idx, first + i);
          ASSERT_EQ(std::memcmp(back.p, q.p, sizeof q.p), 0) << "point " << idx;
          ASSERT_EQ(std::memcmp(back.n, q.n, sizeof q.n), 0) << "point " << idx;
          ASSERT_EQ(std::memcmp(&back.intensity, &q.intensity, 4), 0) << "point " << idx;
          ASSERT_EQ(std::memcmp(back.rgb, q.rgb, 3), 0) << "point " << idx;
          ASSERT_EQ(back.flags, 0);
          ++checked;
        }
      }
      EXPECT_EQ(checked, pts.size());
    }
    EXPECT_EQ(PartitionCodec(in).bytes(), extras ? 36u : 28u);  // a store of 2^32 points or fewer
    if (extras) {
      EXPECT_NE(pts[10].intensity, 0.0f);
    }
  }
  fs::remove_all(dir);
}
