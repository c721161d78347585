// Tests of the FFT engine, Parseval error, boundary handling, filters and their parsing.
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/spectral/spectral.hpp"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <new>
#include <numbers>
#include <random>
#include <thread>

#pragma GCC diagnostic ignored "-Wmismatched-new-delete"
// Counting allocator: proves that warm transforms allocate nothing.
static std::atomic<long> g_allocs{0};
void* operator new(std::size_t n) {
  ++g_allocs;
  if (void* p = std::malloc(n ? n : 1)) return p;
  throw std::bad_alloc();
}
void operator delete(void* p) noexcept { std::free(p); }
void operator delete(void* p, std::size_t) noexcept { std::free(p); }

using namespace specstream;
using namespace specstream::spectral;
using sda::HeightGrid;

namespace {

constexpr double kPi = std::numbers::pi;
constexpr Boundary kAllModes[] = {Boundary::kPeriodic, Boundary::kDetrend, Boundary::kMirror,
                                  Boundary::kDetrendMirror};

HeightGrid make_grid(int nu, int nv, double du, double dv,
                     const std::function<double(double, double)>& f) {
  HeightGrid g;
  g.set_geometry({0, 0, nu * du, nv * dv}, {nu, nv});
  for (int j = 0; j < nv; ++j)
    for (int i = 0; i < nu; ++i) g.at(i, j) = float(f(g.node_u(i), g.node_v(j)));
  return g;
}

double l2_diff(const HeightGrid& a, const HeightGrid& b) {
  double e = 0;
  for (size_t k = 0; k < a.h.size(); ++k) {
    const double d = double(a.h[k]) - double(b.h[k]);
    e += d * d;
  }
  return std::sqrt(e);
}

HeightGrid filtered(const HeightGrid& g, const std::string& filter, double spacing,
                    Boundary mode = kDefaultBoundary, Spectrum* xs = nullptr,
                    Spectrum* ys = nullptr) {
  auto& fft = FftEngine::instance();
  Spectrum s;
  fft.forward(g, s, mode);
  if (xs) *xs = s;
  FilterChain(parse_filter_chain(filter)).apply(s, g.du, g.dv, spacing);
  if (ys) *ys = s;
  HeightGrid out;
  fft.inverse(s, out);
  return out;
}

}  // namespace

TEST(Fft, InverseOfForwardIsIdentity) {
  std::mt19937_64 rng(1);
  std::normal_distribution<double> N(0, 1);
  for (auto [nu, nv] : {std::pair{50, 50}, std::pair{37, 23}, std::pair{2, 2}, std::pair{64, 7},
                        std::pair{1, 9}}) {
    HeightGrid g = make_grid(nu, nv, 0.1, 0.2, [&](double u, double v) {
      return 100 + 3 * u - 2 * v + N(rng);
    });
    for (Boundary b : kAllModes) {
      Spectrum s;
      FftEngine::instance().forward(g, s, b);
      EXPECT_EQ(s.nu, (b == Boundary::kMirror || b == Boundary::kDetrendMirror) ? 2 * nu : nu);
      HeightGrid r;
      FftEngine::instance().inverse(s, r);
      ASSERT_EQ(r.nu, nu);
      ASSERT_EQ(r.nv, nv);
      EXPECT_EQ(r.du, g.du);
      double maxerr = 0;
      for (size_t k = 0; k < g.h.size(); ++k)
        maxerr = std::max(maxerr, std::abs(double(r.h[k]) - g.h[k]));
      // Float transforms of values ~100: a few ulps of 100.
      EXPECT_LT(maxerr, 1e-4) << nu << "x" << nv << " " << boundary_name(b);
    }
  }
}

// The quadric the detrend removes, as a plain loop over the cells states it: the engine sums
// the size-only terms apart (once per size) and must give the same bits.
TEST(Fft, DetrendGivesThePlainLoopsBits) {
  std::mt19937_64 rng(5);
  std::normal_distribution<double> N(0, 1);
  for (int round = 0; round < 2; ++round)  // the second round finds the sizes' sums made
    for (auto [nu, nv] : {std::pair{50, 50}, std::pair{37, 23}, std::pair{2, 2},
                          std::pair{180, 120}, std::pair{1, 9}, std::pair{9, 1}}) {
      HeightGrid g = make_grid(nu, nv, 0.1, 0.2, [&](double u, double v) {
        return 0.3 * u * u - 0.2 * u * v + 0.1 * v + 1e-3 * N(rng);
      });
      const double cx = 0.5 * (nu - 1), cy = 0.5 * (nv - 1);
      double mx2 = 0, my2 = 0;
      for (int i = 0; i < nu; ++i) mx2 += (i - cx) * (i - cx);
      for (int j = 0; j < nv; ++j) my2 += (j - cy) * (j - cy);
      mx2 /= nu;
      my2 /= nv;
      double s0 = 0, sx = 0, sy = 0, sxx = 0, sxy = 0, syy = 0;
      double nxx = 0, nyy = 0, nxy = 0, qxx = 0, qyy = 0;
      for (int j = 0; j < nv; ++j) {
        const double y = j - cy;
        for (int i = 0; i < nu; ++i) {
          const double x = i - cx, h = g.h[size_t(j) * nu + i];
          s0 += h;
          sx += x * h;
          sy += y * h;
          sxx += (x * x - mx2) * h;
          sxy += x * y * h;
          syy += (y * y - my2) * h;
          nxx += x * x;
          nyy += y * y;
          nxy += x * x * y * y;
          qxx += (x * x - mx2) * (x * x - mx2);
          qyy += (y * y - my2) * (y * y - my2);
        }
      }
      const double want[6] = {s0 / (double(nu) * nv),    nxx > 0 ? sx / nxx : 0.0,
                              nyy > 0 ? sy / nyy : 0.0,  qxx > 1e-12 ? sxx / qxx : 0.0,
                              nxy > 0 ? sxy / nxy : 0.0, qyy > 1e-12 ? syy / qyy : 0.0};
      for (Boundary b : {Boundary::kDetrend, Boundary::kDetrendMirror}) {
        Spectrum s;
        FftEngine::instance().forward(g, s, b);
        for (int k = 0; k < 6; ++k)
          EXPECT_EQ(std::memcmp(&s.trend[k], &want[k], sizeof(double)), 0)
              << nu << "x" << nv << " term " << k << ": " << s.trend[k] << " against " << want[k];
        EXPECT_EQ(s.trend_mx2, mx2);
        EXPECT_EQ(s.trend_my2, my2);
      }
    }
}

TEST(Fft, PlansReusedAndThreadsAgree) {
  auto& fft = FftEngine::instance();
  HeightGrid g = make_grid(41, 29, 1, 1, [](double u, double v) {
    return std::sin(0.3 * u) * std::cos(0.2 * v) + 0.01 * u * v;
  });
  Spectrum s;
  fft.forward(g, s);
  const size_t plans = fft.plan_count();
  fft.forward(g, s);
  HeightGrid r;
  fft.inverse(s, r);
  EXPECT_EQ(fft.plan_count(), plans);  // same size: no new plan

  // Warm transforms and filters allocate nothing (buffers, scratch and out.c reused).
  const FilterChain warm(parse_filter_chain("wiener:blur=1s;gaussian;bandstop:band=0.1-0.2"));
  warm.apply(s, g.du, g.dv, 1.0);
  const long before = g_allocs.load();
  for (int k = 0; k < 10; ++k) {
    fft.forward(g, s);
    warm.apply(s, g.du, g.dv, 1.0);
    fft.inverse(s, r);
  }
  EXPECT_EQ(g_allocs.load() - before, 0);

  // Reference results single-threaded, then two threads hammering the cache with many sizes
  // (some new to the cache) must reproduce them bit for bit.
  const FilterChain chain(parse_filter_chain("gaussian:sigma=1.5"));
  std::vector<std::vector<float>> ref;
  std::vector<HeightGrid> inputs;
  for (int n = 0; n < 12; ++n) {
    inputs.push_back(make_grid(20 + 3 * n, 15 + 5 * n, 1, 1, [n](double u, double v) {
      return std::sin(0.1 * n * u + 0.2 * v) + 0.001 * u * u;
    }));
  }
  auto run_one = [&](const HeightGrid& in) {
    Spectrum sp;
    FftEngine::instance().forward(in, sp);
    chain.apply(sp, in.du, in.dv, 1.0);
    HeightGrid out;
    FftEngine::instance().inverse(sp, out);
    return out.h;
  };
  for (int n = 0; n < 6; ++n) ref.push_back(run_one(inputs[n]));
  std::atomic<int> mismatches{0};
  auto hammer = [&](int offset) {
    for (int rep = 0; rep < 30; ++rep) {
      for (int n = 0; n < 12; ++n) {
        const int m = (n + offset + rep) % 12;
        const auto h = run_one(inputs[m]);
        if (m < 6 && h != ref[m]) ++mismatches;
      }
    }
  };
  std::thread t1(hammer, 0), t2(hammer, 5);
  t1.join();
  t2.join();
  EXPECT_EQ(mismatches.load(), 0);
  for (int n = 6; n < 12; ++n) EXPECT_EQ(run_one(inputs[n]), run_one(inputs[n]));
}

// A thread keeps the scratch of the transforms and filters it has run (warm calls allocate
// nothing, above), but not an outlier grid's: after a 400 x 400 patch (mirror spectrum 2.5 MB,
// held twice: the engine's work array and the filter's copy) the thread holds less than 1 MiB
// more than before, and the small patch after it gives the same bits as the one before it.
TEST(Fft, AnOutlierGridsScratchIsNotKept) {
#if (!defined(__GLIBC__) && !defined(SPECSTREAM_WITH_JEMALLOC)) || defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "needs glibc's allocator or jemalloc";
#else
  // (So that what is freed leaves RssAnon at once: glibc maps the big blocks, and jemalloc's
  // free pages are handed back by release_free_heap.)
  limit_heap_fragmentation();
  const FilterChain chain(parse_filter_chain("gaussian"));
  sda::PatchFrame frame;
  auto run = [&](const HeightGrid& g) {
    Spectrum s;
    FftEngine::instance().forward(g, s);
    HeightGrid out;
    chain.reconstruct(s, frame, 1.0, out, nullptr);
    return out.h;
  };
  const HeightGrid small = make_grid(41, 29, 1, 1, [](double u, double v) {
    return std::sin(0.3 * u) * std::cos(0.2 * v) + 0.01 * u * v;
  });
  const HeightGrid big = make_grid(
      400, 400, 1, 1, [](double u, double v) { return std::sin(0.05 * u) * std::cos(0.07 * v); });
  const std::vector<float> before = run(small);
  (void)run(small);
  release_free_heap();
  const uint64_t held = read_memory_use().rss_anon;
  (void)run(big);
  release_free_heap();
  const uint64_t after = read_memory_use().rss_anon;
  EXPECT_LT(after, held + (1u << 20)) << "held " << held << ", after the big grid " << after;
  EXPECT_EQ(run(small), before);
#endif
}

// The choice of the default boundary treatment: Gaussian low-pass of a tilted, off-centre
// curved patch. In the infinite domain the answer is known exactly (a quadratic convolved with a
// Gaussian of sigma s gains a*s^2 per quadratic axis, u^3 gains 3 s^2 u, planes are unchanged),
// so the error of each treatment is measurable in the border band and in the interior. Any pure
// quadratic minus its least-squares plane is even about the grid centre, so for it detrend and
// detrend+mirror coincide; the cubic term tells them apart.
TEST(Boundary, DefaultHasLowestBorderErrorOnCurvedPatch) {
  const int nu = 60, nv = 44;
  const double du = 1.0 / 60, dv = 1.0 / 60;
  const double a = 0.8, b = 0.5;  // curvatures
  const double sigma = 2.5 * du;  // model units
  const std::string f = "gaussian:sigma=" + std::to_string(sigma);
  const int band = 6;  // cells: ~2.4 sigma
  for (double c : {0.0, 0.6}) {
    auto h = [&](double u, double v) {
      return a * (u - 0.3) * (u - 0.3) + b * (v - 0.5) * (v - 0.5) + c * u * u * u + 0.7 * u -
             0.4 * v;
    };
    const HeightGrid g = make_grid(nu, nv, du, dv, h);
    double border_err[4], inner_err[4];
    for (int m = 0; m < 4; ++m) {
      const HeightGrid y = filtered(g, f, du, kAllModes[m]);
      double eb = 0, ei = 0;
      int nb = 0, ni = 0;
      for (int j = 0; j < nv; ++j)
        for (int i = 0; i < nu; ++i) {
          const double u = g.node_u(i);
          const double truth = h(u, g.node_v(j)) + (a + b) * sigma * sigma + 3 * c * sigma * sigma * u;
          const double d = y.at(i, j) - truth;
          const bool border = i < band || j < band || i >= nu - band || j >= nv - band;
          (border ? eb : ei) += d * d;
          (border ? nb : ni) += 1;
        }
      border_err[m] = std::sqrt(eb / nb);
      inner_err[m] = std::sqrt(ei / ni);
      std::printf("[ figure ] gaussian sigma=2.5 cells, tilted paraboloid%s, %-15s border RMS "
                  "%.3e  interior RMS %.3e  (heights span ~1)\n",
                  c ? " + cubic" : "", boundary_name(kAllModes[m]), border_err[m], inner_err[m]);
    }
    const int def = int(kDefaultBoundary);
    for (int m = 0; m < 4; ++m) EXPECT_LE(border_err[def], border_err[m] * 1.0001);
    // Removing the plane and mirroring beats the plain periodic transform by a wide margin.
    EXPECT_LT(border_err[def], 0.1 * border_err[int(Boundary::kPeriodic)]);
  }
}

TEST(Parseval, MatchesSpatialL2ForEveryModeAndFilter) {
  std::mt19937_64 rng(2);
  std::normal_distribution<double> N(0, 1);
  const HeightGrid g = make_grid(50, 38, 0.02, 0.02, [&](double u, double v) {
    return 0.5 * u * u - 0.2 * v + 0.05 * std::sin(20 * u + 7 * v) + 0.003 * N(rng);
  });
  for (const char* f : {"gaussian", "gaussian:sigma=3s", "lowpass:cutoff=0.15/s",
                        "bandstop:low=0.1/s,high=0.3/s", "enhance:band=0.05/s-0.2/s,gain=3",
                        "wiener:blur=1s", "identity"}) {
    for (Boundary b : kAllModes) {
      Spectrum xs, ys;
      const HeightGrid y = filtered(g, f, 0.02, b, &xs, &ys);
      const double direct = l2_diff(g, y);
      const double pars = parseval_error(xs, ys);
      if (std::string(f) == "identity") {
        EXPECT_EQ(pars, 0.0);
        EXPECT_LT(direct, 1e-5);
        continue;
      }
      EXPECT_NEAR(pars / direct, 1.0, 1e-5) << f << " " << boundary_name(b) << " direct "
                                            << direct << " parseval " << pars;
    }
  }
  // Energy: sum of squares of the residual grid.
  Spectrum s;
  FftEngine::instance().forward(g, s, Boundary::kPeriodic);
  double e = 0;
  for (float x : g.h) e += double(x) * x;
  EXPECT_NEAR(parseval_energy(s) / e, 1.0, 1e-5);
}

TEST(Filters, GaussianAttenuatesSinusoidByPredictedFactor) {
  // Periodic grid: 64 x 48 cells of 0.5 units; wavelength 4 units along u (8 periods), 6 units
  // along v (4 periods).
  for (auto [ku, kv, filter, expected] :
       {std::tuple{8, 0, "gaussian:wavelength=4", 0.5},       // gain 1/2 at its wavelength
        std::tuple{8, 0, "gaussian:wavelength=8", 0.0625},    // 2^-(f/fc)^2 = 2^-4
        std::tuple{8, 4, "gaussian:sigma=0.5",
                   std::exp(-2 * kPi * kPi * 0.25 * (1.0 / 16 + 1.0 / 36))},
        std::tuple{8, 0, "gaussian:cutoff=0.5/s", std::pow(2.0, -1.0 / 16)}}) {  // fc = 1/unit
    const int nu = 64, nv = 48;
    const double du = 0.5;
    const HeightGrid g = make_grid(nu, nv, du, du, [&](double u, double v) {
      return std::cos(2 * kPi * (ku * u / (nu * du) + kv * v / (nv * du)));
    });
    const HeightGrid y = filtered(g, filter, du, Boundary::kPeriodic);
    double maxerr = 0;
    for (size_t k = 0; k < g.h.size(); ++k)
      maxerr = std::max(maxerr, std::abs(y.h[k] - expected * g.h[k]));
    EXPECT_LT(maxerr, 1e-3) << filter;
    std::printf("[ figure ] %s on a pure sinusoid: predicted gain %.6f, max deviation %.2e\n",
                filter, expected, maxerr);
  }
}

TEST(Filters, LowpassBandstopEnhanceActOnTheirBands) {
  const int n = 64;
  const double du = 1.0;
  auto wave = [&](int k) {
    return make_grid(n, n, du, du, [&, k](double u, double v) {
      return std::sin(2 * kPi * k * (u + 0.3 * v) / (n * du));
    });
  };
  // k cycles over 64 units: f = k/64 along u... the wave runs diagonally, |f| = k/64 * hypot(1, .3)
  // for integer-periodic v only when 0.3 k is an integer, so use k multiple of 10.
  const HeightGrid lo = wave(10), hi = wave(20);
  const double flo = 10 / 64.0 * std::hypot(1.0, 0.3), fhi = 20 / 64.0 * std::hypot(1.0, 0.3);
  HeightGrid sum = lo;
  for (size_t k = 0; k < sum.h.size(); ++k) sum.h[k] += hi.h[k];
  const double fmid = 0.5 * (flo + fhi);
  char buf[256];
  // Ideal low-pass between the two: only the low wave is left.
  std::snprintf(buf, sizeof buf, "lowpass:cutoff=%.6f", fmid);
  EXPECT_LT(l2_diff(filtered(sum, buf, du, Boundary::kPeriodic), lo), 1e-3);
  // Band-stop around the high one: same.
  std::snprintf(buf, sizeof buf, "bandstop:low=%.6f,high=%.6f", fmid, fhi + 0.01);
  EXPECT_LT(l2_diff(filtered(sum, buf, du, Boundary::kPeriodic), lo), 1e-3);
  // Enhance the high band by 2.5: low wave unchanged, high wave x2.5.
  std::snprintf(buf, sizeof buf, "enhance:band=%.6f-%.6f,gain=2.5", fmid, fhi + 0.01);
  HeightGrid want = lo;
  for (size_t k = 0; k < want.h.size(); ++k) want.h[k] += 2.5f * hi.h[k];
  EXPECT_LT(l2_diff(filtered(sum, buf, du, Boundary::kPeriodic), want), 1e-3);
  // Relative units: the same cut-off given per spacing (spacing 2 units here).
  std::snprintf(buf, sizeof buf, "lowpass:cutoff=%.6f/s", fmid * 2);
  EXPECT_LT(l2_diff(filtered(sum, buf, 2.0, Boundary::kPeriodic), lo), 1e-3);
  // Default mode too (mirror + detrend): the low-pass still leaves essentially the low wave in
  // the interior.
  std::snprintf(buf, sizeof buf, "lowpass:cutoff=%.6f", fmid);
  const HeightGrid y = filtered(sum, buf, du);
  double e = 0;
  int cnt = 0;
  for (int j = 8; j < n - 8; ++j)
    for (int i = 8; i < n - 8; ++i, ++cnt) e += std::pow(y.at(i, j) - lo.at(i, j), 2);
  EXPECT_LT(std::sqrt(e / cnt), 0.05);
}

namespace {

// Band-rich random field on a periodic grid, made in the frequency domain.
HeightGrid random_field(int n, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> N(0, 1);
  HeightGrid g;
  g.set_geometry({0, 0, double(n), double(n)}, {n, n});
  Spectrum s;
  FftEngine::instance().forward(g, s, Boundary::kPeriodic);
  for (int l = 0; l < s.nv; ++l)
    for (int k = 0; k < s.half_nu(); ++k) {
      const double f = s.freq(k, l);
      const double amp = 1.0 / (1.0 + std::pow(f / 0.08, 1.5));
      s.at(k, l) = std::complex<float>(float(amp * N(rng)), float(amp * N(rng)));
    }
  s.at(0, 0) = 0;
  FftEngine::instance().inverse(s, g);
  return g;
}

double rms(const HeightGrid& g) {
  double e = 0;
  for (float x : g.h) e += double(x) * x;
  return std::sqrt(e / g.h.size());
}

}  // namespace

// A patch is a window onto a larger surface: make the truth on a larger periodic grid, blur it
// and add noise there (the imaging system), then cut out a 128 x 128 window and restore it. The
// error is measured over the window's interior (its outer 10% is the patch overlap, which the
// blending weights down) and, for the report, over the whole window.
TEST(Filters, WienerBeatsBestGaussianOnBlurredNoisySignal) {
  const int big = 192, n = 128, off = 32, margin = 13;
  const HeightGrid truth_big = random_field(big, 77);
  const HeightGrid blurred_big =
      filtered(truth_big, "gaussian:sigma=1.5", 1.0, Boundary::kPeriodic);
  auto window = [&](const HeightGrid& g) {
    HeightGrid w;
    w.set_geometry({0, 0, double(n), double(n)}, {n, n});
    for (int j = 0; j < n; ++j)
      for (int i = 0; i < n; ++i) w.at(i, j) = g.at(i + off, j + off);
    return w;
  };
  auto err = [&](const HeightGrid& a, const HeightGrid& b, int m) {
    double e = 0;
    for (int j = m; j < n - m; ++j)
      for (int i = m; i < n - m; ++i) e += std::pow(double(a.at(i, j)) - b.at(i, j), 2);
    return std::sqrt(e);
  };
  const HeightGrid truth = window(truth_big);
  const double signal_rms = rms(truth);
  for (double noise_rel : {0.02, 0.1, 0.5}) {
    for (Boundary mode : {kDefaultBoundary, Boundary::kDetrend}) {
      HeightGrid obs = window(blurred_big);
      std::mt19937_64 rng(78);
      std::normal_distribution<double> N(0, 1);
      const double noise = noise_rel * signal_rms;
      for (auto& x : obs.h) x += float(noise * N(rng));
      double best_gauss = 1e300, best_sigma = 0;
      for (double sg = 0.1; sg <= 4.0; sg += 0.1) {
        char buf[64];
        std::snprintf(buf, sizeof buf, "gaussian:sigma=%.2f", sg);
        const double e = err(filtered(obs, buf, 1.0, mode), truth, margin);
        if (e < best_gauss) {
          best_gauss = e;
          best_sigma = sg;
        }
      }
      const HeightGrid w_auto = filtered(obs, "wiener:blur=1.5s", 1.0, mode);
      char known[96];
      std::snprintf(known, sizeof known, "wiener:blur=1.5s,noise=%.9f", noise);
      const HeightGrid w_known = filtered(obs, known, 1.0, mode);
      const double e_auto = err(w_auto, truth, margin), e_known = err(w_known, truth, margin);
      std::printf("[ figure ] %-14s noise %2.0f%% of signal rms, interior L2 to truth: observed "
                  "%.4f, best gaussian (sigma %.1f) %.4f, wiener auto %.4f, known noise %.4f; "
                  "whole window: observed %.4f wiener auto %.4f\n",
                  boundary_name(mode), 100 * noise_rel, err(obs, truth, margin), best_sigma,
                  best_gauss, e_auto, e_known, err(obs, truth, 0), err(w_auto, truth, 0));
      if (mode == kDefaultBoundary) {
        EXPECT_LT(e_auto, 0.95 * best_gauss) << noise_rel;
        EXPECT_LT(e_known, 0.95 * best_gauss) << noise_rel;
        EXPECT_LT(err(w_auto, truth, 0), err(obs, truth, 0)) << noise_rel;
      }
    }
  }
}

TEST(Filters, NoiseEstimateMatchesWhiteNoise) {
  std::mt19937_64 rng(5);
  std::normal_distribution<double> N(0, 1);
  for (Boundary b : {Boundary::kPeriodic, kDefaultBoundary}) {
    const HeightGrid g = make_grid(64, 48, 0.5, 0.5, [&](double, double) { return 0.1 * N(rng); });
    Spectrum s;
    FftEngine::instance().forward(g, s, b);
    const double est = estimate_noise_power(s, g.du, g.dv);
    const double want = noise_power_of_sigma(s, 0.1);
    EXPECT_NEAR(est / want, 1.0, 0.1) << boundary_name(b);
  }
}

TEST(FilterParse, AcceptsTheSyntaxAndCanonicalises) {
  EXPECT_EQ(parse_filter("gaussian").text, "gaussian:wavelength=4s");
  EXPECT_NEAR(parse_filter("gaussian").gaussian_sigma(1.0), 0.7496, 1e-3);
  EXPECT_EQ(parse_filter("gaussian:wavelength=4s").text, "gaussian:wavelength=4s");
  EXPECT_NEAR(parse_filter("gaussian:sigma=2").gaussian_sigma(123), 2.0, 1e-12);
  EXPECT_NEAR(parse_filter("gaussian:sigma=2s").gaussian_sigma(3), 6.0, 1e-12);
  const FilterSpec lp = parse_filter(" LowPass : cutoff = 0.5 ");
  EXPECT_EQ(lp.kind, FilterKind::kLowpass);
  EXPECT_DOUBLE_EQ(lp.cutoff.frequency(7), 0.5);
  EXPECT_DOUBLE_EQ(parse_filter("lowpass:cutoff=0.25/s").cutoff.frequency(2), 0.125);
  EXPECT_DOUBLE_EQ(parse_filter("lowpass:wavelength=8s").cutoff.frequency(2), 1.0 / 16);
  const FilterSpec bs = parse_filter("bandstop:low=0.1,high=0.2");
  EXPECT_EQ(bs.gain, 0.0);
  EXPECT_DOUBLE_EQ(bs.high.value, 0.2);
  const FilterSpec en = parse_filter("enhance:band=1e-2-3e-1,gain=2");
  EXPECT_DOUBLE_EQ(en.low.value, 0.01);
  EXPECT_DOUBLE_EQ(en.high.value, 0.3);
  EXPECT_FALSE(parse_filter("enhance:low=0.1,gain=3").high.value > 0);
  EXPECT_TRUE(parse_filter("enhance:low=0.1,gain=3").high_open);
  const FilterSpec w = parse_filter("wiener:blur=2s,noise=auto");
  EXPECT_TRUE(w.noise_auto);
  EXPECT_DOUBLE_EQ(w.blur.length(0.5), 1.0);
  EXPECT_FALSE(parse_filter("wiener:noise=0.01").noise_auto);
  EXPECT_EQ(parse_filter_chain("bandstop:band=0.1-0.2; gaussian").size(), 2u);
  // The canonical text parses back to the same filter.
  for (const char* t : {"gaussian:cutoff=0.3/s", "enhance:band=0.1/s-0.3/s,gain=2",
                        "wiener:blur=1.5s,noise=0.002", "lowpass:wavelength=3"}) {
    const FilterSpec a = parse_filter(t);
    EXPECT_EQ(parse_filter(a.text).text, a.text) << t;
  }
}

TEST(FilterParse, ErrorsAreUsageErrorsWithHelp) {
  for (const char* bad :
       {"", "blur", "gaussian:sigma", "gaussian:sigma=-1", "gaussian:sigma=2,cutoff=3",
        "gaussian:cutoff=4s", "gaussian:wavelength=0.2/s", "lowpass:foo=1", "bandstop:low=0.1",
        "bandstop:low=0.3,high=0.2", "enhance:band=0.3", "enhance:gain=2",
        "wiener:maxgain=0.5", "wiener:noise=abc", "gaussian:sigma=nan", "identity:x=1",
        "gaussian:sigma=1,sigma=2"}) {
    try {
      parse_filter_chain(bad);
      ADD_FAILURE() << "accepted '" << bad << "'";
    } catch (const UsageError& e) {
      EXPECT_NE(std::string(e.what()).find("Filter syntax"), std::string::npos) << bad;
    }
  }
  EXPECT_NE(filter_syntax_help().find("wiener"), std::string::npos);
}

TEST(Performance, PatchOf50x50With2500Samples) {
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> U(0, 1);
  std::normal_distribution<double> N(0, 1);
  std::vector<Eigen::Vector3d> pts(2500);
  for (auto& p : pts) {
    const double u = U(rng), v = U(rng);
    p = {u, v, 0.2 * u * u + 0.05 * std::sin(12 * v) + 0.001 * N(rng)};
  }
  sda::SdaSolver solver;
  HeightGrid g, y;
  Spectrum s;
  const FilterChain gauss(parse_filter_chain("gaussian"));
  const FilterChain wiener(parse_filter_chain("wiener:blur=1s"));
  auto& fft = FftEngine::instance();
  const sda::GridSize size = sda::grid_size(1, 1, pts.size());
  ASSERT_EQ(size.nu, 50);
  for (const FilterChain* chain : {&gauss, &wiener}) {
    for (Boundary b : {kDefaultBoundary, Boundary::kDetrend}) {
      using clk = std::chrono::steady_clock;
      double t_sda = 0, t_fwd = 0, t_flt = 0, t_inv = 0;
      // The machine is shared: report the fastest of the repetitions per stage (the cost
      // without interference) beside the mean.
      double m_sda = 1e300, m_fwd = 1e300, m_flt = 1e300, m_inv = 1e300;
      auto once = [&] {
        const auto a = clk::now();
        g.set_geometry({0, 0, 1, 1}, size);
        solver.fit(pts, g);
        const auto b1 = clk::now();
        fft.forward(g, s, b);
        const auto c = clk::now();
        chain->apply(s, g.du, g.dv, 0.02);
        const auto d = clk::now();
        fft.inverse(s, y);
        const auto e = clk::now();
        auto add = [](double& sum, double& mn, clk::duration dt) {
          const double x = std::chrono::duration<double, std::micro>(dt).count();
          sum += x;
          mn = std::min(mn, x);
        };
        add(t_sda, m_sda, b1 - a);
        add(t_fwd, m_fwd, c - b1);
        add(t_flt, m_flt, d - c);
        add(t_inv, m_inv, e - d);
      };
      once();
      t_sda = t_fwd = t_flt = t_inv = 0;
      m_sda = m_fwd = m_flt = m_inv = 1e300;
#if defined(__SANITIZE_ADDRESS__)
      const int reps = 10;  // timing means nothing under the sanitizers; keep the run short
#else
      const int reps = 200;
#endif
      for (int r = 0; r < reps; ++r) once();
      const double us = (t_sda + t_fwd + t_flt + t_inv) / reps;
      std::printf("[ figure ] 50x50 grid, 2500 samples, %s, %s: mean %.1f us per patch; "
                  "fastest %.1f us (SDA %.1f, forward %.1f, filter %.1f, inverse %.1f)\n",
                  chain->specs()[0].text.c_str(), boundary_name(b), us,
                  m_sda + m_fwd + m_flt + m_inv, m_sda, m_fwd, m_flt, m_inv);
      EXPECT_LT(us, 20000.0);  // generous: catches pathologies, not noise (also under ASan)
    }
  }
}
