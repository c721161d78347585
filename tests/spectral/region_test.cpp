// Tests of regions of interest: parsing, weights, and regional filtering of a patch grid
// (outside the region the grid is the unfiltered one, deep inside it is the filtered one).
#include "specstream/core/error.hpp"
#include "specstream/spectral/region.hpp"
#include "specstream/spectral/spectral.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

using namespace specstream;
using namespace specstream::spectral;

namespace {

std::string usage_message(const std::string& text) {
  try {
    parse_region(text);
  } catch (const UsageError& e) {
    std::string m = e.what();
    return m.substr(0, m.find('\n'));
  }
  return "";
}

// A 48 x 48 noisy grid over [0, 1]^2 in the identity frame (world = (u, v, h)).
sda::HeightGrid noisy_grid() {
  sda::HeightGrid g;
  g.set_geometry({0, 0, 1, 1}, {48, 48});
  std::mt19937 rng(7);
  std::normal_distribution<float> n(0.f, 0.01f);
  for (int j = 0; j < g.nv; ++j)
    for (int i = 0; i < g.nu; ++i)
      g.at(i, j) = float(0.05 * std::sin(6 * g.node_u(i)) * std::cos(4 * g.node_v(j))) + n(rng);
  return g;
}

}  // namespace

TEST(Region, ParsesSpheresAndBoxesToCanonicalText) {
  const Region s = parse_region(" sphere: 1, 2.5, -3, 0.5 ");
  EXPECT_EQ(s.shape, Region::Shape::kSphere);
  EXPECT_EQ(s.radius, 0.5);
  EXPECT_EQ(s.edge, 0.125);  // R / 4
  EXPECT_EQ(s.text, "sphere:1,2.5,-3,0.5,edge=0.125");
  EXPECT_EQ(parse_region(s.text).text, s.text);
  const Region b = parse_region("box:1,1,1,0,-1,3,edge=2s");
  EXPECT_EQ(b.shape, Region::Shape::kBox);
  EXPECT_TRUE(b.edge_relative);
  EXPECT_EQ(b.text, "box:0,-1,1,1,1,3,edge=2s");  // corners ordered
  EXPECT_EQ(parse_region("box:0,0,0,2,4,8").edge, 0.25);  // a quarter of the smallest half-side
}

TEST(Region, BadTextNamesWhatIsWrong) {
  EXPECT_EQ(usage_message("sphere:0,0,0"),
            "bad region 'sphere:0,0,0': a sphere takes 4 numbers X,Y,Z,R, got 3");
  EXPECT_EQ(usage_message("sphere:0,0,0,-1"),
            "bad region 'sphere:0,0,0,-1': the radius must be positive");
  EXPECT_EQ(usage_message("box:0,0,0,1,1,0"), "bad region 'box:0,0,0,1,1,0': the box has no volume");
  EXPECT_EQ(usage_message("cube:0,0,0,1"), "bad region 'cube:0,0,0,1': unknown shape 'cube' (sphere or box)");
  EXPECT_EQ(usage_message("sphere:0,0,x,1"), "bad region 'sphere:0,0,x,1': 'x' is not a number");
  EXPECT_EQ(usage_message("sphere"),
            "bad region 'sphere': give a shape and its numbers, e.g. sphere:0,0,0,1");
  EXPECT_THROW(parse_filter("gaussian@sphere:0,0"), UsageError);
}

TEST(Region, WeightIsZeroOutsideOneDeepInsideAndSmoothBetween) {
  const Region s = parse_region("sphere:0,0,0,1,edge=0.2");
  EXPECT_EQ(s.weight({1.01, 0, 0}, 1), 0.0);
  EXPECT_EQ(s.weight({1.0, 0, 0}, 1), 0.0);
  EXPECT_EQ(s.weight({0, 0.79, 0}, 1), 1.0);
  EXPECT_NEAR(s.weight({0, 0, 0.9}, 1), 0.5, 1e-12);  // halfway through the band
  double prev = 0;
  for (double r = 1.0; r >= 0.75; r -= 0.01) {  // monotone across the band
    const double w = s.weight({r, 0, 0}, 1);
    EXPECT_GE(w, prev);
    prev = w;
  }
  const Region b = parse_region("box:0,0,0,2,2,2,edge=0.5");
  EXPECT_NEAR(b.signed_distance({1, 1, 1}), -1, 1e-12);
  EXPECT_NEAR(b.signed_distance({3, 1, 1}), 1, 1e-12);
  EXPECT_NEAR(b.signed_distance({3, 3, 1}), std::sqrt(2.0), 1e-12);
  EXPECT_EQ(b.weight({1, 1, 1}, 1), 1.0);
  EXPECT_EQ(b.weight({2.2, 1, 1}, 1), 0.0);
  EXPECT_NEAR(b.weight({1.75, 1, 1}, 1), 0.5, 1e-12);
  // A relative edge scales with the spacing it is given.
  const Region rel = parse_region("sphere:0,0,0,1,edge=2s");
  EXPECT_NEAR(rel.weight({0.9, 0, 0}, 0.1), 0.5, 1e-12);
  EXPECT_EQ(rel.weight({0.7, 0, 0}, 0.1), 1.0);
}

TEST(Region, FilterTextCarriesTheRegion) {
  const FilterSpec f = parse_filter("gaussian:wavelength=8s @ sphere:0,0,0,2");
  ASSERT_TRUE(f.region.has_value());
  EXPECT_EQ(f.text, "gaussian:wavelength=8s@sphere:0,0,0,2,edge=0.5");
  EXPECT_EQ(parse_filter(f.text).text, f.text);
  const auto chain = parse_filter_chain("gaussian@box:0,0,0,1,1,1;enhance:low=0.1,gain=2");
  ASSERT_EQ(chain.size(), 2u);
  EXPECT_TRUE(chain[0].region.has_value());
  EXPECT_FALSE(chain[1].region.has_value());
  EXPECT_TRUE(FilterChain(chain).has_regions());
  EXPECT_FALSE(FilterChain({parse_filter("identity@sphere:0,0,0,1")}).has_regions());
}

// The regional result is the unfiltered grid where the weight is 0, the filtered grid where
// it is 1, and their weighted mix between; the reported change is the measured one.
TEST(Region, RegionalReconstructionMixesByTheNodeWeights) {
  const sda::HeightGrid grid = noisy_grid();
  Spectrum s;
  FftEngine::instance().forward(grid, s);
  const sda::PatchFrame frame;  // identity: world = (u, v, h)
  const double spacing = 1.0 / 48;
  const std::string region = "sphere:0.3,0.5,0,0.25,edge=0.1";
  sda::HeightGrid plain, everywhere, local;
  FilterChain({parse_filter("identity")}).reconstruct(s, frame, spacing, plain);
  const FilterChain smooth({parse_filter("gaussian:sigma=3s")});
  smooth.reconstruct(s, frame, spacing, everywhere);
  double change = -1;
  const FilterChain roi({parse_filter("gaussian:sigma=3s@" + region)});
  roi.reconstruct(s, frame, spacing, local, &change);
  const Region r = parse_region(region);
  int outside = 0, inside = 0;
  double e2 = 0;
  for (int j = 0; j < grid.nv; ++j)
    for (int i = 0; i < grid.nu; ++i) {
      const double w = r.weight({grid.node_u(i), grid.node_v(j), plain.at(i, j)}, spacing);
      const double expect = plain.at(i, j) + w * (everywhere.at(i, j) - plain.at(i, j));
      EXPECT_NEAR(local.at(i, j), expect, 1e-6) << i << "," << j;
      if (w == 0) {
        ++outside;
        EXPECT_EQ(local.at(i, j), plain.at(i, j));  // bit for bit
      }
      if (w == 1) ++inside;
      const double d = double(local.at(i, j)) - plain.at(i, j);
      e2 += d * d;
    }
  EXPECT_GT(outside, 1000);
  EXPECT_GT(inside, 100);
  EXPECT_NEAR(change, std::sqrt(e2), 1e-4 * std::sqrt(e2) + 1e-7);
  EXPECT_GT(change, 0.01);
  // A region that misses the patch leaves the grid as the global filters make it.
  const FilterChain far({parse_filter("gaussian:sigma=3s@sphere:5,5,5,1"),
                         parse_filter("enhance:low=4,gain=1.5")});
  const FilterChain global({parse_filter("enhance:low=4,gain=1.5")});
  sda::HeightGrid a, b;
  double ca = 0, cb = 0;
  far.reconstruct(s, frame, spacing, a, &ca);
  global.reconstruct(s, frame, spacing, b, &cb);
  EXPECT_EQ(a.h, b.h);
  EXPECT_EQ(ca, cb);
}

// Two regions with two filters (smooth one, enhance the other) each act in their own region.
TEST(Region, TwoRegionsTwoFilters) {
  const sda::HeightGrid grid = noisy_grid();
  Spectrum s;
  FftEngine::instance().forward(grid, s);
  const sda::PatchFrame frame;
  const double spacing = 1.0 / 48;
  const FilterChain both({parse_filter("gaussian:sigma=3s@box:0,0,-1,0.4,1,1"),
                          parse_filter("enhance:low=0.2/s,gain=3@box:0.6,0,-1,1,1,1")});
  sda::HeightGrid plain, out;
  FilterChain({parse_filter("identity")}).reconstruct(s, frame, spacing, plain);
  both.reconstruct(s, frame, spacing, out);
  // Roughness (mean squared difference of neighbouring nodes along u) per third of the grid.
  auto rough = [&](const sda::HeightGrid& g, double u0, double u1) {
    double e = 0;
    int n = 0;
    for (int j = 2; j < g.nv - 2; ++j)
      for (int i = 0; i + 1 < g.nu; ++i)
        if (g.node_u(i) > u0 && g.node_u(i + 1) < u1) {
          const double d = g.at(i + 1, j) - g.at(i, j);
          e += d * d;
          ++n;
        }
    return e / n;
  };
  EXPECT_LT(rough(out, 0.05, 0.3), 0.3 * rough(plain, 0.05, 0.3));   // smoothed
  EXPECT_GT(rough(out, 0.7, 0.95), 1.5 * rough(plain, 0.7, 0.95));   // enhanced
  for (int j = 0; j < grid.nv; ++j)
    for (int i = 0; i < grid.nu; ++i) {
      if (grid.node_u(i) > 0.41 && grid.node_u(i) < 0.59) {
        EXPECT_EQ(out.at(i, j), plain.at(i, j));  // between the boxes: untouched
      }
    }
}
