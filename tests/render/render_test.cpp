// Tests of the render module (splat renderer, PNG, colours, plots), the progress reporter, and
// the render / spectrum subcommands.
#include <gtest/gtest.h>
#include <tbb/global_control.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <thread>

#include "e2e/e2e_support.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/progress.hpp"
#include "specstream/render/render.hpp"
#include "specstream/synth/generate.hpp"

namespace sr = specstream::render;
using specstream::Point;

namespace {

std::vector<Point> sphere(uint64_t n) {
  specstream::synth::GenerateParams g;
  g.shape = specstream::synth::Shape::kSphere;
  g.points = n;
  g.seed = 7;
  return specstream::synth::generate(g);
}

struct Disc {
  double cx = 0, cy = 0, r = 0;
  double fraction = 0;  // non-background pixels / all
};

Disc measure_disc(const sr::Image& img) {
  Disc d;
  double sx = 0, sy = 0;
  size_t n = 0;
  for (int y = 0; y < img.height; ++y)
    for (int x = 0; x < img.width; ++x)
      if (!(img.at(x, y) == sr::kBackground)) sx += x + 0.5, sy += y + 0.5, ++n;
  d.cx = sx / n, d.cy = sy / n;
  d.fraction = double(n) / (double(img.width) * img.height);
  d.r = std::sqrt(double(n) / M_PI);
  return d;
}

double luminance(sr::Rgb c) { return 0.299 * c.r + 0.587 * c.g + 0.114 * c.b; }

// Mean luminance of pixels whose distance from the centre, in disc radii, is in [a, b) and
// whose direction from the centre has a positive dot product with (dx, dy) (0, 0: all).
double ring_mean(const sr::Image& img, const Disc& d, double a, double b, double dx = 0,
                 double dy = 0) {
  double s = 0;
  size_t n = 0;
  for (int y = 0; y < img.height; ++y)
    for (int x = 0; x < img.width; ++x) {
      const double ex = x + 0.5 - d.cx, ey = y + 0.5 - d.cy;
      const double t = std::hypot(ex, ey) / d.r;
      if (t < a || t >= b) continue;
      if ((dx != 0 || dy != 0) && ex * dx + ey * dy <= 0) continue;
      const sr::Rgb c = img.at(x, y);
      if (c == sr::kBackground) continue;
      s += luminance(c);
      ++n;
    }
  return n ? s / n : 0.0;
}

sr::Image render_sphere(const std::vector<Point>& pts, const std::string& view, bool by_normal,
                        int w = 240, int h = 240, bool perspective = false) {
  const auto spacing = sr::local_spacing(pts);
  std::span<const Point> span(pts);
  const auto cam = sr::fit_camera({&span, 1}, sr::parse_view(view, perspective), w, h);
  sr::Image img(w, h);
  sr::RenderParams rp;
  rp.shade = !by_normal;
  const auto colors = by_normal ? sr::colors_by_normal(pts) : std::vector<sr::Rgb>{};
  sr::render_points(pts, colors, spacing, cam, rp, img);
  return img;
}

std::string slurp(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace

TEST(Render, SphereCoversExpectedDiscAndLitSideIsBrighter) {
  const auto pts = sphere(60000);
  const sr::Image img = render_sphere(pts, "front", false);
  const Disc d = measure_disc(img);
  // Margin 6% each side: a disc of diameter 0.88 x 240 covers pi 0.44^2 = 0.608 of the image.
  EXPECT_GT(d.fraction, 0.57);
  EXPECT_LT(d.fraction, 0.66);  // splats reach ~1.5 spacings past the silhouette
  EXPECT_NEAR(d.cx, 120, 2.0);
  EXPECT_NEAR(d.cy, 120, 2.0);
  // No holes: every pixel well inside the disc is covered.
  size_t holes = 0;
  for (int y = 0; y < img.height; ++y)
    for (int x = 0; x < img.width; ++x)
      if (std::hypot(x + 0.5 - d.cx, y + 0.5 - d.cy) < 0.95 * d.r && img.at(x, y) == sr::kBackground)
        ++holes;
  EXPECT_EQ(holes, 0u);
  const double centre = ring_mean(img, d, 0.0, 0.5);
  const double rim = ring_mean(img, d, 0.9, 0.98);
  const double lit = ring_mean(img, d, 0.3, 0.7, -1, -1);   // towards the upper-left light
  const double dark = ring_mean(img, d, 0.3, 0.7, 1, 1);    // away from it
  std::printf("centre %.1f rim %.1f lit %.1f dark %.1f\n", centre, rim, lit, dark);
  EXPECT_GT(centre, rim + 40);
  EXPECT_GT(lit, dark + 40);
}

TEST(Render, NormalColoursPutRedOnPlusXSide) {
  const auto pts = sphere(40000);
  const sr::Image img = render_sphere(pts, "front", true);
  const Disc d = measure_disc(img);
  // Front view: +x is to the right, +y up, +z towards the viewer.
  const sr::Rgb right = img.at(int(d.cx + 0.85 * d.r), int(d.cy));
  const sr::Rgb left = img.at(int(d.cx - 0.85 * d.r), int(d.cy));
  const sr::Rgb top = img.at(int(d.cx), int(d.cy - 0.85 * d.r));
  const sr::Rgb mid = img.at(int(d.cx), int(d.cy));
  EXPECT_GT(right.r, 225);
  EXPECT_LT(left.r, 30);
  EXPECT_GT(right.r, right.g + 80);
  EXPECT_GT(top.g, 225);
  EXPECT_GT(mid.b, 240);
  EXPECT_NEAR(mid.r, 128, 12);
}

TEST(Render, DeterministicBytesAcrossThreadCounts) {
  const auto pts = sphere(30000);
  std::vector<uint8_t> one, many;
  {
    tbb::global_control c(tbb::global_control::max_allowed_parallelism, 1);
    one = sr::encode_png(render_sphere(pts, "auto", false, 200, 150, true));
  }
  many = sr::encode_png(render_sphere(pts, "auto", false, 200, 150, true));
  EXPECT_EQ(one, many);
  const sr::Image back = sr::decode_png(many);
  EXPECT_EQ(back.width, 200);
  EXPECT_EQ(back.height, 150);
  EXPECT_EQ(back.rgb, render_sphere(pts, "auto", false, 200, 150, true).rgb);
}

TEST(Render, LocalSpacingMatchesSampling) {
  // A regular grid of spacing h: the 8-neighbour estimate sqrt(pi/8) r_8 with r_8 = sqrt(2) h
  // is 0.886 h (the density estimate of a lattice is biased by its shape; what matters is
  // that it is proportional to h and independent of the grid's size).
  for (double h : {0.01, 0.1}) {
    std::vector<Point> pts;
    for (int j = 0; j < 100; ++j)
      for (int i = 0; i < 100; ++i) {
        Point p;
        p.p[0] = i * h, p.p[1] = j * h, p.p[2] = 0;
        p.n[2] = 1;
        pts.push_back(p);
      }
    double global = 0;
    const auto s = sr::local_spacing(pts, 8, &global);
    EXPECT_NEAR(global / h, 0.8862, 0.001);
    EXPECT_NEAR(s[5050] / h, 0.8862, 0.001);
  }
  // Random points on the unit sphere: density N / (4 pi); spacing sqrt(4 pi / N).
  const auto pts = sphere(50000);
  double global = 0;
  sr::local_spacing(pts, 8, &global);
  EXPECT_NEAR(global / std::sqrt(4 * M_PI / 50000), 1.0, 0.15);
}

TEST(Render, ViewParsingAndFontAndPlots) {
  EXPECT_THROW(sr::parse_view("diagonal"), specstream::UsageError);
  EXPECT_THROW(sr::parse_view("0,0,0"), specstream::UsageError);
  const auto v = sr::parse_view("1,0,0");
  EXPECT_NEAR(v.direction.x(), 1, 1e-12);
  sr::Image img(60, 20);
  sr::draw_text(img, 1, 1, "99.9%", {0, 0, 0});
  size_t ink = 0;
  for (int y = 0; y < 20; ++y)
    for (int x = 0; x < 60; ++x) ink += img.at(x, y) == sr::Rgb{0, 0, 0};
  EXPECT_GT(ink, 40u);
  EXPECT_EQ(sr::text_width("99.9%"), 29);

  sr::SpectrumPlot plot;
  plot.n = 33;
  plot.df = 1;
  plot.power.assign(33 * 33, 0.f);
  for (int j = 0; j < 33; ++j)
    for (int i = 0; i < 33; ++i)
      plot.power[j * 33 + i] = float(std::exp(-0.05 * ((i - 16) * (i - 16) + (j - 16) * (j - 16))));
  plot.circles = {{4, "50%"}, {8, "90%"}};
  const sr::Image s = sr::draw_spectrum(plot, 300);
  // Brightest at the centre (DC in the middle), darker towards the corners.
  const sr::Rgb c = s.at(s.width / 2, 22 + (s.height - 44) / 2);
  const sr::Rgb corner = s.at(s.width / 2 - 120, 30);
  EXPECT_GT(luminance(c), 240);
  EXPECT_LT(luminance(corner), 30);
}

// ---- progress ---------------------------------------------------------------------------------

TEST(Progress, LogLinesFromManyThreadsAndFinalLine) {
  char* buf = nullptr;
  size_t len = 0;
  FILE* f = open_memstream(&buf, &len);
  {
    specstream::Progress::Style st;
    st.terminal = false;
    st.interval_seconds = 0.0;  // a line at every check, to see the mid-phase format
    st.stream = f;
    specstream::Progress p("phase", 4000000, "points", st);
    std::vector<std::thread> ts;
    for (int t = 0; t < 4; ++t)
      ts.emplace_back([&] {
        for (int i = 0; i < 1000; ++i) p.advance(1000);
      });
    for (auto& t : ts) t.join();
    EXPECT_EQ(p.done(), 4000000u);
    p.finish();
    p.finish();  // once only
  }
  std::fclose(f);
  const std::string out(buf, len);
  free(buf);
  EXPECT_EQ(out.find('\r'), std::string::npos);
  EXPECT_NE(out.find("phase: done (4000000 points in "), std::string::npos);
  EXPECT_NE(out.find("% ("), std::string::npos);
  EXPECT_NE(out.find("/4000000 points, "), std::string::npos);
  // One "done" line, last.
  const auto last = out.rfind("phase: ");
  EXPECT_EQ(out.find("done"), out.rfind("done"));
  EXPECT_EQ(out.substr(last, 12), "phase: done ");
  EXPECT_EQ(out.back(), '\n');
}

TEST(Progress, TerminalBarAndQuietAndStopped) {
  char* buf = nullptr;
  size_t len = 0;
  FILE* f = open_memstream(&buf, &len);
  specstream::Progress::Style st;
  st.terminal = true;
  st.interval_seconds = 0.0;
  st.stream = f;
  {
    specstream::Progress p("bar", 1000, "patches", st);
    for (int i = 0; i < 1000; ++i) p.advance(1);
    p.finish();
  }
  {
    specstream::Progress p("cut", 1000, "points", st);
    p.advance(10);
  }  // destroyed unfinished: "stopped"
  specstream::set_progress_quiet(true);
  {
    specstream::Progress p("silent", 10, "points", st);
    p.advance(10);
    p.finish();
  }
  specstream::set_progress_quiet(false);
  std::fclose(f);
  const std::string out(buf, len);
  free(buf);
  EXPECT_NE(out.find("\rbar ["), std::string::npos);
  EXPECT_NE(out.find("patches/s"), std::string::npos);
  EXPECT_NE(out.find("bar: done (1000 patches"), std::string::npos);
  EXPECT_NE(out.find("cut: stopped (10 points"), std::string::npos);
  EXPECT_EQ(out.find("silent"), std::string::npos);
}

// ---- commands ---------------------------------------------------------------------------------

class RenderCli : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = e2e::temp_dir("render").string();
    auto r = e2e::run("generate --shape bumpy-torus --points 30000 --noise 0.002 -o " + dir_ +
                      "/t.ply");
    ASSERT_EQ(r.exit_code, 0) << r.output;
  }
  static std::string dir_;
};
std::string RenderCli::dir_;

TEST_F(RenderCli, ProgressOnPipeIsLineBasedAndQuietIsSilent) {
  const std::string err = dir_ + "/err.txt";
  const std::string cmd = std::string(SPECSTREAM_CLI) + " render " + dir_ + "/t.ply " + dir_ +
                          "/t.png --width 200 --height 150 2> " + err;
  ASSERT_EQ(std::system(cmd.c_str()), 0) << slurp(err);
  const std::string out = slurp(err);
  EXPECT_EQ(out.find('\r'), std::string::npos) << out;
  EXPECT_EQ(out.find("\033["), std::string::npos) << out;
  EXPECT_NE(out.find("render: done (30000 points in "), std::string::npos) << out;
  EXPECT_EQ(out.back(), '\n');
  const sr::Image img = sr::read_png(dir_ + "/t.png");
  EXPECT_EQ(img.width, 200);
  EXPECT_EQ(img.height, 150);
  const Disc d = measure_disc(img);
  EXPECT_GT(d.fraction, 0.15);
  EXPECT_LT(d.fraction, 0.8);

  auto q = e2e::run("--quiet render " + dir_ + "/t.ply " + dir_ + "/q.png --width 120 --height 90");
  EXPECT_EQ(q.exit_code, 0);
  EXPECT_EQ(q.output, "");
  // Same input, same options: the same bytes.
  auto q2 = e2e::run("--quiet render " + dir_ + "/t.ply " + dir_ + "/q2.png --width 120 --height 90");
  EXPECT_EQ(q2.exit_code, 0);
  EXPECT_EQ(slurp(dir_ + "/q.png"), slurp(dir_ + "/q2.png"));
}

TEST_F(RenderCli, ColourModesAndCompare) {
  for (const char* mode : {"normal", "patch", "density"}) {
    auto r = e2e::run("render " + dir_ + "/t.ply " + dir_ + "/m.png --width 160 --height 120 "
                      "--color " + mode);
    EXPECT_EQ(r.exit_code, 0) << mode << ": " << r.output;
  }
  auto r = e2e::run("render " + dir_ + "/t.ply " + dir_ + "/d.png --width 160 --height 120 "
                    "--color displacement --reference " + dir_ + "/t.ply --compare " + dir_ +
                    "/t.ply");
  EXPECT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("colour range"), std::string::npos) << r.output;
  auto bad = e2e::run("render " + dir_ + "/t.ply " + dir_ + "/d.png --color displacement");
  EXPECT_EQ(bad.exit_code, 2) << bad.output;
  auto view = e2e::run("render " + dir_ + "/t.ply " + dir_ + "/d.png --view 1,2");
  EXPECT_EQ(view.exit_code, 2) << view.output;
}

TEST_F(RenderCli, SpectrumOfAPatchAndAverage) {
  auto r = e2e::run("spectrum " + dir_ + "/t.ply " + dir_ + "/s.png --patch 3 --size 300");
  ASSERT_EQ(r.exit_code, 0) << r.output;
  EXPECT_NE(r.output.find("f_lo\tf_hi\tmean_power\tcumulative"), std::string::npos);
  EXPECT_NE(r.output.find("# 99.9% of the energy below"), std::string::npos) << r.output;
  // The table's last cumulative fraction is 1.
  const auto last_nl = r.output.rfind("\nspectrum:");
  const auto prev = r.output.rfind('\t', last_nl);
  EXPECT_NEAR(std::atof(r.output.c_str() + prev + 1), 1.0, 1e-4);
  const sr::Image img = sr::read_png(dir_ + "/s.png");
  EXPECT_EQ(img.width, 300);
  size_t orange = 0, dark = 0;
  for (int y = 0; y < img.height; ++y)
    for (int x = 0; x < img.width; ++x) {
      const sr::Rgb c = img.at(x, y);
      orange += c == sr::Rgb{230, 80, 20};
      dark += luminance(c) < 40;
    }
  EXPECT_GT(orange, 100u);  // the energy circles
  EXPECT_GT(dark, 1000u);   // the log power image

  auto a = e2e::run("spectrum " + dir_ + "/t.ply " + dir_ + "/a.png --average");
  ASSERT_EQ(a.exit_code, 0) << a.output;
  EXPECT_NE(a.output.find("# average over"), std::string::npos);
  auto bad = e2e::run("spectrum " + dir_ + "/t.ply " + dir_ + "/s.png --patch 999999");
  EXPECT_EQ(bad.exit_code, 2) << bad.output;
}

// A laid-out job's patch records give the same kind of spectra, read one record at a time: the
// whole-model average agrees with the in-memory layout's (the layouts differ a little, so the
// energy frequencies agree within a tolerance, not exactly).
TEST_F(RenderCli, SpectrumOfAJob) {
  auto run = e2e::run("-q run " + dir_ + "/t.ply " + dir_ + "/t-out.ply --job " + dir_ + "/t.job");
  ASSERT_EQ(run.exit_code, 0) << run.output;
  auto frequency = [](const std::string& out, const std::string& level) {
    const auto at = out.find("# " + level + " of the energy below ");
    return at == std::string::npos ? -1.0 : std::atof(out.c_str() + at + level.size() + 22);
  };
  auto job = e2e::run("spectrum " + dir_ + "/t.job " + dir_ + "/j.png --average");
  ASSERT_EQ(job.exit_code, 0) << job.output;
  auto file = e2e::run("spectrum " + dir_ + "/t.ply " + dir_ + "/f.png --average");
  ASSERT_EQ(file.exit_code, 0) << file.output;
  for (const char* level : {"50%", "90%", "98%"}) {
    const double fj = frequency(job.output, level), ff = frequency(file.output, level);
    EXPECT_GT(fj, 0) << job.output;
    EXPECT_NEAR(fj, ff, 0.15 * ff) << level << "\n" << job.output << "\n" << file.output;
  }
  auto patch = e2e::run("spectrum " + dir_ + "/t.job " + dir_ + "/p.png --patch 0");
  ASSERT_EQ(patch.exit_code, 0) << patch.output;
  const auto last_nl = patch.output.rfind("\nspectrum:");
  EXPECT_NEAR(std::atof(patch.output.c_str() + patch.output.rfind('\t', last_nl) + 1), 1.0, 1e-4);
  EXPECT_GT(sr::read_png(dir_ + "/p.png").width, 0);
  auto bad = e2e::run("spectrum " + dir_ + "/t.job " + dir_ + "/p.png --patch 100000");
  EXPECT_EQ(bad.exit_code, 2) << bad.output;
}
