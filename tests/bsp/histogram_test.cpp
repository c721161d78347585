// The streamed splits' histograms: a bin's pre-image ends hold exactly the values that land in
// the bin, so a median interval taken from counts alone holds exactly its count.
#include "../../src/bsp/histogram.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>

namespace specstream::bsp::detail {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

TEST(BspHistogram, OrderedDoublesKeepTheirOrder) {
  const double xs[] = {-kInf, -1e300, -1.0, -1e-310, -0.0, 1e-310, 1.0, 1e300, kInf};
  for (size_t i = 0; i + 1 < std::size(xs); ++i) {
    EXPECT_LE(ordered(xs[i]), ordered(xs[i + 1])) << xs[i] << " " << xs[i + 1];
    EXPECT_EQ(from_ordered(ordered(xs[i])), xs[i]);
  }
  EXPECT_EQ(ordered(-0.0), ordered(0.0));
  EXPECT_EQ(ordered(std::nextafter(1.0, 2.0)), ordered(1.0) + 1);
  EXPECT_EQ(ordered(std::nextafter(-1.0, -2.0)), ordered(-1.0) - 1);
}

// For ranges of every kind (ordinary, negative, straddling zero, a few ulps wide, one value,
// far from the origin), values of a node inside [lo, hi] binned over its parent's [a, b] (as a
// split pass bins a child's points over the parent's box): a value lands in bin j exactly when
// it lies in bin j's [min, max], and each end is tight (the next double out lands elsewhere).
TEST(BspHistogram, BinEndsHoldExactlyTheBinsValues) {
  std::mt19937_64 rng(17);
  struct Range {
    double a, b, lo, hi;
  };
  const double big = 4.0e6;
  const double one_up = std::nextafter(1.0, 2.0), two_up = std::nextafter(one_up, 2.0);
  const Range ranges[] = {{0.0, 1.0, 0.0, 1.0},
                          {0.0, 1.0, 0.2, 0.55},
                          {-3.5, -1.25, -3.5, -1.25},
                          {-2.0, 7.0, -2.0, 7.0},
                          {-2.0, 7.0, -0.5, 0.5},
                          {1.0, two_up, 1.0, two_up},
                          {5.0, 5.0, 5.0, 5.0},
                          {4.0, 6.0, 5.0, 5.0},
                          {big, big + 1e-3, big, big + 1e-3},
                          {-1e-300, 1e-300, -1e-300, 1e-300}};
  uint64_t checked = 0;
  for (const Range& rg : ranges) {
    SCOPED_TRACE("bins over [" + std::to_string(rg.a) + ", " + std::to_string(rg.b) +
                 "], values in [" + std::to_string(rg.lo) + ", " + std::to_string(rg.hi) + "]");
    CountHistogram h;
    h.reset(rg.a, rg.b);
    std::vector<double> values;
    std::uniform_real_distribution<double> u(0.0, 1.0);
    for (int i = 0; i < 4000; ++i)
      values.push_back(std::clamp(rg.lo + (rg.hi - rg.lo) * u(rng), rg.lo, rg.hi));
    // The ends and their neighbours inside.
    values.push_back(rg.lo);
    values.push_back(rg.hi);
    values.push_back(std::min(std::nextafter(rg.lo, kInf), rg.hi));
    values.push_back(std::max(std::nextafter(rg.hi, -kInf), rg.lo));
    for (double v : values) h.add(v);
    const Histogram<double> out = with_bin_ends(h, rg.lo, rg.hi);
    ASSERT_EQ(out.bins.size(), kBins);
    uint64_t total = 0;
    for (uint32_t j = 0; j < kBins; ++j) {
      total += out.bins[j].count;
      EXPECT_EQ(out.bins[j].count, h.counts[j]);
      const double mn = out.bins[j].mn, mx = out.bins[j].mx;
      if (!(mn <= mx)) {
        EXPECT_EQ(h.counts[j], 0u) << "bin " << j << " has values but no pre-image";
        continue;
      }
      EXPECT_EQ(h.map.bin(mn), j);
      EXPECT_EQ(h.map.bin(mx), j);
      if (mn > rg.lo) {
        EXPECT_LT(h.map.bin(std::nextafter(mn, -kInf)), j);
      }
      if (mx < rg.hi) {
        EXPECT_GT(h.map.bin(std::nextafter(mx, kInf)), j);
      }
    }
    EXPECT_EQ(total, values.size());
    for (double v : values) {
      const uint32_t j = h.map.bin(v);
      for (uint32_t k = 0; k < kBins; ++k)
        ASSERT_EQ(out.bins[k].mn <= v && v <= out.bins[k].mx, k == j) << v << " bin " << k;
      ++checked;
    }
  }
  EXPECT_EQ(checked, std::size(ranges) * 4004u);
}

// Counts merge as the full histogram's do.
TEST(BspHistogram, CountsMergeLikeTheFullHistograms) {
  CountHistogram a, b;
  Histogram<double> fa, fb;
  a.reset(-1, 3);
  b.reset(-1, 3);
  fa.reset(-1, 3);
  fb.reset(-1, 3);
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> u(-1.5, 3.5);
  for (int i = 0; i < 10000; ++i) {
    const double v = u(rng);
    (i % 3 ? a : b).add(v);
    (i % 3 ? fa : fb).add(v);
  }
  merge_hist(a, b);
  merge_hist(fa, fb);
  for (uint32_t j = 0; j < kBins; ++j) EXPECT_EQ(a.counts[j], fa.bins[j].count);
}

}  // namespace
}  // namespace specstream::bsp::detail
