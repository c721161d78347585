// Tests of out-of-core normals (normals/out_of_core.hpp): normals bit-identical to the in-core
// estimate on the same points (so block borders are invisible; the angular error at borders
// is measured against the interior too), byte-identical output stores across memory budgets and
// thread counts, orientation of closed surfaces cut into many blocks, viewpoint and
// input-normal orientation, and the usage errors.
#include <gtest/gtest.h>
#include <tbb/global_control.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <sstream>

#include "process_temp_dir.hpp"
#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/error.hpp"
#include "specstream/normals/normals.hpp"
#include "specstream/normals/out_of_core.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"

namespace fs = std::filesystem;
using namespace specstream;

namespace {

fs::path temp_dir(const std::string& name) {
  const fs::path d = fs::temp_directory_path() /
                     ("specstream-ooc-normals-" + name + "-" + std::to_string(::getpid()));
  fs::remove_all(d);
  fs::create_directories(d);
  return test_support::remove_if_passed(d);
}

std::vector<Point> generated(synth::Shape shape, uint64_t n, double noise, uint64_t seed = 1) {
  synth::GenerateParams g;
  g.shape = shape;
  g.points = n;
  g.noise = noise;
  g.seed = seed;
  return synth::generate(g);
}

void write_store(const std::string& dir, const std::vector<Point>& pts, uint32_t attributes) {
  store::StoreWriter w(dir, attributes);
  w.append(pts.data(), pts.size());
  w.commit();
}

std::vector<Point> read_store(const std::string& dir) {
  store::StoreReader r(dir);
  std::vector<Point> pts;
  r.for_each_chunk([&](const store::ChunkView& v) { pts.insert(pts.end(), v.points, v.points + v.size); });
  return pts;
}

std::string file_bytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

double angle_deg(const float* a, const float* b, bool unsigned_angle) {
  double d = 0, la = 0, lb = 0;
  for (int k = 0; k < 3; ++k) {
    d += double(a[k]) * b[k];
    la += double(a[k]) * a[k];
    lb += double(b[k]) * b[k];
  }
  d /= std::sqrt(la * lb);
  if (unsigned_angle) d = std::fabs(d);
  return std::acos(std::clamp(d, -1.0, 1.0)) * 180.0 / M_PI;
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
  return v[v.size() / 2];
}

// A generated cloud with a sparse patch beside it (its k-th neighbours lie beyond the first
// halo: the widened-halo path runs) and a few far outliers (beyond any affordable halo: the
// brute-force path runs), as a store; and its BSP-ordered version.
struct Blocks {
  fs::path dir;
  bsp::BlockTree tree;
  std::vector<Point> points;  // the BSP-ordered store's points (exact normals of the shape)
};

Blocks make_blocks(const std::string& name, synth::Shape shape, uint64_t n, double noise,
                   uint32_t block_points, int outliers) {
  Blocks b;
  b.dir = temp_dir(name);
  std::vector<Point> pts = generated(shape, n, noise);
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(-3, 3);
  for (int i = 0; i < outliers; ++i) {
    Point q;
    for (double& c : q.p) c = u(rng);
    q.n[2] = 1;
    pts.push_back(q);
  }
  std::uniform_real_distribution<double> v(-0.5, 0.5);
  for (int i = 0; i < 20 * outliers; ++i) {
    Point q;
    q.p[0] = 3 + v(rng);
    q.p[1] = v(rng);
    q.p[2] = 0.001 * v(rng);
    q.n[2] = 1;
    pts.push_back(q);
  }
  write_store((b.dir / "in.store").string(), pts, kAttrNormal);
  store::StoreReader in((b.dir / "in.store").string());
  bsp::BlockParams bp;
  bp.block_points = block_points;
  bp.chunk_points = 8192;
  b.tree = bsp::build_blocks(in, (b.dir / "bsp.store").string(), bp, 256ull << 20,
                             b.dir.string());
  b.points = read_store((b.dir / "bsp.store").string());
  return b;
}

bool same_up_to_sign(const float* a, const float* b) {
  return (a[0] == b[0] && a[1] == b[1] && a[2] == b[2]) ||
         (a[0] == -b[0] && a[1] == -b[1] && a[2] == -b[2]);
}

}  // namespace

TEST(OutOfCoreNormals, BitIdenticalToInCoreAndBordersInvisible) {
  Blocks b = make_blocks("identical", synth::Shape::kBumpyTorus, 60000, 0.001, 4096, 12);
  ASSERT_GE(b.tree.block_count(), 14u);
  store::StoreReader bsp_store((b.dir / "bsp.store").string());

  for (double radius : {0.0, 0.05}) {
    normals::NormalParams np;
    np.k = 24;
    np.radius = radius;
    np.orient = false;  // the PCA sign as it comes: the bits of the fit alone
    std::vector<Point> ref = b.points;
    normals::NormalStats ref_stats;
    normals::estimate_normals(ref, np, ref_stats);

    normals::OutOfCoreParams p;
    p.normals = np;
    p.temp_dir = b.dir.string();
    const std::string out = (b.dir / ("out-" + std::to_string(radius))).string();
    const normals::OutOfCoreStats st = normals::estimate_normals_blocks(bsp_store, b.tree, out, p);
    const std::vector<Point> got = read_store(out);
    ASSERT_EQ(got.size(), ref.size());
    size_t diff = 0;
    for (size_t i = 0; i < got.size(); ++i)
      if (std::memcmp(got[i].n, ref[i].n, sizeof got[i].n) != 0) ++diff;
    EXPECT_EQ(diff, 0u) << "radius " << radius;
    EXPECT_EQ(st.normals.degenerate, ref_stats.degenerate);
    if (radius == 0) {  // (a radius within the halo needs no fallback)
      EXPECT_GT(st.widened_blocks, 0u);
      EXPECT_GT(st.brute_force_points, 0u);
    }
    std::printf("radius %.2f: %u blocks, halo %.4f, %llu halo points (%.2f per point), %llu "
                "widened blocks, %llu brute-force points\n",
                radius, st.blocks, st.halo_width, (unsigned long long)st.halo_points,
                double(st.halo_points) / got.size(), (unsigned long long)st.widened_blocks,
                (unsigned long long)st.brute_force_points);
  }

  // With propagation the normals are the same up to sign, and the angular error against the
  // exact normals is the same near block borders as elsewhere.
  normals::NormalParams np;
  np.k = 24;
  std::vector<Point> ref = b.points;
  normals::NormalStats ref_stats;
  normals::estimate_normals(ref, np, ref_stats);
  normals::OutOfCoreParams p;
  p.normals = np;
  p.temp_dir = b.dir.string();
  const std::string out = (b.dir / "out-oriented").string();
  const normals::OutOfCoreStats st = normals::estimate_normals_blocks(bsp_store, b.tree, out, p);
  const std::vector<Point> got = read_store(out);
  size_t diff = 0;
  std::vector<double> border, interior;
  const double band = 3 * st.halo_width / 4;
  for (size_t i = 0; i < got.size(); ++i) {
    if (!same_up_to_sign(got[i].n, ref[i].n)) ++diff;
    if (b.points[i].n[2] == 1 && b.points[i].n[0] == 0) continue;  // sparse patch, outliers
    const Box3& box = b.tree.block_node(b.tree.block_of(i)).box;
    double gap = HUGE_VAL;
    for (int a = 0; a < 3; ++a)
      gap = std::min({gap, got[i].p[a] - box.lo[a], box.hi[a] - got[i].p[a]});
    (gap < band ? border : interior).push_back(angle_deg(got[i].n, b.points[i].n, true));
  }
  EXPECT_EQ(diff, 0u);
  const double mb = median(border), mi = median(interior);
  std::printf("propagated: %llu pieces, %llu cross edges, %llu flipped; median error %.3f deg "
              "within %.4f of a block border (%zu points), %.3f deg elsewhere (%zu)\n",
              (unsigned long long)st.pieces, (unsigned long long)st.cross_edges,
              (unsigned long long)st.flipped_pieces, mb, band, border.size(), mi,
              interior.size());
  ASSERT_GT(border.size(), 2000u);
  EXPECT_NEAR(mb, mi, 0.1 * mi);
}

TEST(OutOfCoreNormals, IdenticalForAnyMemoryBudgetAndThreadCount) {
  const fs::path dir = temp_dir("budget");
  const std::vector<Point> pts = generated(synth::Shape::kTorus, 80000, 0.001, 3);
  write_store((dir / "in.store").string(), pts, 0);  // positions only
  uint64_t minimum = 0;
  {
    store::StoreReader in((dir / "in.store").string());
    normals::OutOfCoreParams p;
    p.block_points = 4096;
    minimum = normals::min_normals_memory(in, p);
  }
  std::string first;
  int run = 0;
  for (uint64_t memory : {minimum, uint64_t(1) << 30})
    for (int threads : {1, 2}) {
      tbb::global_control gc(tbb::global_control::max_allowed_parallelism, threads);
      normals::OutOfCoreParams p;
      p.block_points = 4096;
      p.memory = memory;
      p.normals.k = 20;
      const std::string out = (dir / ("out" + std::to_string(run++))).string();
      const normals::OutOfCoreStats st = normals::estimate_normals_store((dir / "in.store").string(), out, p);
      EXPECT_EQ(st.normals.points, pts.size());
      EXPECT_GE(st.blocks, 16u);
      const std::string bytes =
          file_bytes(fs::path(out) / "points.bin") + file_bytes(fs::path(out) / "manifest.bin");
      if (first.empty())
        first = bytes;
      else
        EXPECT_TRUE(bytes == first) << "memory " << memory << ", threads " << threads;
      std::printf("memory %llu MiB, %d threads: %u blocks in flight, peak private %.1f MiB\n",
                  (unsigned long long)(memory >> 20), threads, st.blocks_in_flight,
                  st.peak_private / 1048576.0);
    }
  // No temporary files are left beside the output.
  for (const auto& e : fs::directory_iterator(dir))
    EXPECT_EQ(e.path().filename().string().find("specstream-normals"), std::string::npos)
        << e.path();
}

TEST(OutOfCoreNormals, ClosedSurfacesInManyBlocksAreOrientedOutward) {
  for (synth::Shape shape : {synth::Shape::kSphere, synth::Shape::kTorus}) {
    const fs::path dir = temp_dir("orient");
    synth::GenerateParams g;
    g.shape = shape;
    g.points = 100000;
    g.noise = 0.001;
    const std::vector<Point> pts = synth::generate(g);
    write_store((dir / "in.store").string(), pts, 0);
    normals::OutOfCoreParams p;
    p.block_points = 2048;
    p.normals.k = 48;
    const normals::OutOfCoreStats st =
        normals::estimate_normals_store((dir / "in.store").string(), (dir / "out").string(), p);
    const std::vector<Point> got = read_store((dir / "out").string());
    ASSERT_EQ(got.size(), pts.size());
    const auto surface = synth::make_true_surface(g);
    uint64_t outward = 0;
    std::vector<double> err(got.size());
    for (size_t i = 0; i < got.size(); ++i) {
      const synth::Vec3 q{got[i].p[0], got[i].p[1], got[i].p[2]};
      const synth::Vec3 e = surface->closest(q).normal;
      const float ef[3] = {float(e[0]), float(e[1]), float(e[2])};
      if (angle_deg(got[i].n, ef, false) < 90) ++outward;
      err[i] = angle_deg(got[i].n, ef, true);
    }
    std::sort(err.begin(), err.end());
    const double frac = double(outward) / double(got.size());
    std::printf("%s: %u blocks, %llu pieces (%llu flipped, %llu unconfident), %llu components: "
                "%.4f %% outward, median error %.2f deg, 95th %.2f deg, %llu unconfident "
                "points\n",
                std::string(synth::shape_name(shape)).c_str(), st.blocks,
                (unsigned long long)st.pieces, (unsigned long long)st.flipped_pieces,
                (unsigned long long)st.unconfident_pieces,
                (unsigned long long)st.normals.components, 100 * frac, err[err.size() / 2],
                err[err.size() * 95 / 100], (unsigned long long)st.normals.unconfident);
    EXPECT_GE(st.blocks, 40u);
    EXPECT_GT(st.flipped_pieces, 0u);  // the block pass had work to do
    EXPECT_GE(frac, 0.999);
    EXPECT_LE(err[err.size() / 2], 2.0);
    EXPECT_EQ(st.normals.components, 1u);
  }
}

TEST(OutOfCoreNormals, ViewpointAndInputNormalsOrientEveryPoint) {
  const fs::path dir = temp_dir("view");
  const std::vector<Point> pts = generated(synth::Shape::kSphere, 30000, 0.0005, 5);
  write_store((dir / "in.store").string(), pts, kAttrNormal);  // exact outward normals
  // Towards the centre: every normal inward.
  normals::OutOfCoreParams p;
  p.block_points = 2048;
  p.normals.viewpoint = std::array<double, 3>{0, 0, 0};
  auto st = normals::estimate_normals_store((dir / "in.store").string(), (dir / "v").string(), p);
  EXPECT_EQ(st.normals.by_viewpoint, pts.size());
  uint64_t inward = 0;
  for (const Point& q : read_store((dir / "v").string()))
    if (q.p[0] * q.n[0] + q.p[1] * q.n[1] + q.p[2] * q.n[2] < 0) ++inward;
  EXPECT_EQ(inward, pts.size());
  // Like the stored normals: every normal outward, none unconfident.
  p.normals.viewpoint.reset();
  p.orient_like_input = true;
  st = normals::estimate_normals_store((dir / "in.store").string(), (dir / "h").string(), p);
  EXPECT_EQ(st.normals.unconfident, 0u);
  uint64_t outward = 0;
  for (const Point& q : read_store((dir / "h").string()))
    if (q.p[0] * q.n[0] + q.p[1] * q.n[1] + q.p[2] * q.n[2] > 0) ++outward;
  EXPECT_EQ(outward, pts.size());
}

TEST(OutOfCoreNormals, UsageErrors) {
  const fs::path dir = temp_dir("usage");
  write_store((dir / "in.store").string(), generated(synth::Shape::kPlane, 5000, 0), 0);
  const std::string in = (dir / "in.store").string();
  normals::OutOfCoreParams p;
  p.memory = 1 << 20;
  try {
    normals::estimate_normals_store(in, (dir / "o").string(), p);
    ADD_FAILURE() << "a 1 MiB budget was accepted";
  } catch (const UsageError& e) {
    EXPECT_NE(std::string(e.what()).find("give at least"), std::string::npos) << e.what();
  }
  p.memory = 1 << 30;
  p.orient_like_input = true;
  EXPECT_THROW(normals::estimate_normals_store(in, (dir / "o").string(), p), UsageError);
  p.orient_like_input = false;
  p.normals.views.push_back({0, 10, {0, 0, 0}});
  EXPECT_THROW(normals::estimate_normals_store(in, (dir / "o").string(), p), UsageError);
  p.normals.views.clear();
  p.normals.k = 2;
  EXPECT_THROW(normals::estimate_normals_store(in, (dir / "o").string(), p), UsageError);
  EXPECT_FALSE(fs::exists(dir / "o"));
  // An existing output is refused unless replacing.
  p.normals.k = 16;
  normals::estimate_normals_store(in, (dir / "o").string(), p);
  EXPECT_THROW(normals::estimate_normals_store(in, (dir / "o").string(), p), Error);
  p.replace_existing = true;
  EXPECT_NO_THROW(normals::estimate_normals_store(in, (dir / "o").string(), p));
}
