// Out-of-core BSP block build: every point exactly once, block and tree invariants, exact
// median splits, byte-identical output for any memory budget and thread count, bounded
// memory, adjacency against brute force, and the persisted tree's damage detection.
#include <gtest/gtest.h>
#include <malloc.h>
#include <unistd.h>

#include <tbb/global_control.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <set>
#include <thread>
#include <unordered_map>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/store/store.hpp"
#include "specstream/synth/generate.hpp"

using namespace specstream;
using namespace specstream::bsp;
namespace fs = std::filesystem;

#if defined(__SANITIZE_ADDRESS__)
#define OOC_SANITIZED 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define OOC_SANITIZED 1
#endif
#endif
#ifndef OOC_SANITIZED
#define OOC_SANITIZED 0
#endif

namespace {

constexpr uint64_t kMiB = 1ull << 20;

// A scratch directory under the system temp dir, removed with its contents at scope exit.
struct Scratch {
  fs::path path;
  explicit Scratch(const std::string& name)
      : path(fs::temp_directory_path() /
             ("specstream_ooc_" + name + "_" + std::to_string(::getpid()))) {
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~Scratch() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
};

// Positions on a 2^-12 grid: the store's float offsets from any chunk origin (itself on the
// 2^-13 grid) are then exact, so positions survive both stores bit for bit (and the grid makes
// many coordinate ties, which only the index tie-break resolves).
std::vector<Point> quantized_cloud(synth::Shape shape, uint64_t n, uint64_t seed,
                                   bool colors = false) {
  synth::GenerateParams g;
  g.shape = shape;
  g.points = n;
  g.seed = seed;
  g.colors = colors;
  g.intensity = colors;
  std::vector<Point> pts = synth::generate(g);
  for (Point& q : pts)
    for (double& c : q.p) c = std::round(c * 4096.0) / 4096.0 + 0.0;  // no -0: decodes as +0
  return pts;
}

void write_store(const std::string& dir, const std::vector<Point>& pts, uint32_t attributes,
                 uint32_t chunk_points) {
  store::WriterOptions o;
  o.chunk_points = chunk_points;
  store::StoreWriter w(dir, attributes, o);
  w.append(pts.data(), pts.size());
  w.commit();
}

std::vector<Point> read_store(const store::StoreReader& r) {
  std::vector<Point> out;
  out.reserve(r.count());
  r.for_each_chunk(
      [&](const store::ChunkView& v) { out.insert(out.end(), v.points, v.points + v.size); });
  return out;
}

// Hash of the persisted fields of a point (not padding, not the scratch flags).
uint64_t point_hash(const Point& q) {
  unsigned char b[43];
  std::memcpy(b, q.p, 24);
  std::memcpy(b + 24, q.n, 12);
  std::memcpy(b + 36, &q.intensity, 4);
  std::memcpy(b + 40, q.rgb, 3);
  return xxh64(b, sizeof b, 0);
}

// Order-independent: sum (mod 2^64) and xor of the point hashes, and the count.
struct MultisetHash {
  uint64_t sum = 0, x = 0, n = 0;
  void add(const Point& q) {
    const uint64_t h = point_hash(q);
    sum += h;
    x ^= h * 0x9E3779B97F4A7C15ull;
    ++n;
  }
  bool operator==(const MultisetHash&) const = default;
};

std::string read_file_bytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

bool box_contains(const Box3& outer, const Box3& inner) {
  for (int k = 0; k < 3; ++k)
    if (inner.lo[k] < outer.lo[k] || inner.hi[k] > outer.hi[k]) return false;
  return true;
}

// The invariants every built tree must satisfy against the output store's points; `eps` is
// how far a point may cross a split plane (0 for grid-quantized positions).
void check_tree(const BlockTree& t, const std::vector<Point>& out, uint32_t block_points,
                double eps) {
  ASSERT_EQ(t.points, out.size());
  if (out.empty()) {
    EXPECT_TRUE(t.nodes.empty());
    return;
  }
  // Blocks: contiguous, ascending, cover everything, at most block_points, tight boxes.
  uint64_t expect = 0;
  for (uint32_t b = 0; b < t.block_count(); ++b) {
    const BlockNode& d = t.block_node(b);
    ASSERT_TRUE(d.is_block());
    ASSERT_EQ(d.block, int32_t(b));
    ASSERT_EQ(d.begin, expect);
    ASSERT_GE(d.count(), 1u);
    ASSERT_LE(d.count(), block_points);
    expect = d.end;
    Box3 tight;
    for (uint64_t i = d.begin; i < d.end; ++i) tight.add(out[i].p);
    for (int k = 0; k < 3; ++k) {
      ASSERT_EQ(tight.lo[k], d.box.lo[k]) << "block " << b;
      ASSERT_EQ(tight.hi[k], d.box.hi[k]) << "block " << b;
    }
    EXPECT_EQ(t.block_of(d.begin), b);
    EXPECT_EQ(t.block_of(d.end - 1), b);
  }
  ASSERT_EQ(expect, t.points);
  // Inner nodes: median split, children nest, the plane separates them.
  for (size_t i = 0; i < t.nodes.size(); ++i) {
    const BlockNode& d = t.nodes[i];
    if (d.is_block()) continue;
    const BlockNode& l = t.nodes[size_t(d.left)];
    const BlockNode& r = t.nodes[size_t(d.right)];
    ASSERT_GT(d.count(), block_points);
    ASSERT_EQ(l.count(), d.count() - d.count() / 2);
    ASSERT_TRUE(box_contains(d.box, l.box));
    ASSERT_TRUE(box_contains(d.box, r.box));
    // Longest axis of the node's box (up to the output rounding when eps > 0).
    if (eps == 0) {
      ASSERT_EQ(d.axis, d.box.longest_axis()) << "node " << i;
    }
    for (uint64_t j = l.begin; j < l.end; ++j) ASSERT_LE(out[j].p[d.axis], d.split + eps);
    for (uint64_t j = r.begin; j < r.end; ++j) ASSERT_GE(out[j].p[d.axis], d.split - eps);
  }
}

struct Built {
  BlockTree tree;
  BuildStats stats;
  std::string store_dir, tree_file;
};

Built build(const std::string& input, const fs::path& dir, const std::string& name,
            const BlockParams& bp, uint64_t memory) {
  Built b;
  b.store_dir = (dir / (name + ".store")).string();
  b.tree_file = (dir / (name + ".bsp")).string();
  store::StoreReader in(input);
  b.tree = build_blocks(in, b.store_dir, bp, memory, (dir / "tmp").string(), &b.stats);
  write_block_tree(b.tree, b.tree_file);
  return b;
}

// Peak RssAnon sampled every millisecond while `fn` runs.
template <class Fn>
uint64_t peak_anon_during(Fn&& fn) {
  std::atomic<bool> done{false};
  std::atomic<uint64_t> peak{read_memory_use().rss_anon};
  std::thread sampler([&] {
    while (!done.load()) {
      const uint64_t a = read_memory_use().rss_anon;
      uint64_t p = peak.load();
      while (a > p && !peak.compare_exchange_weak(p, a)) {
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
  });
  try {
    fn();
  } catch (...) {
    done = true;
    sampler.join();
    throw;
  }
  done = true;
  sampler.join();
  return peak.load();
}

}  // namespace

// Every point exactly once and all tree invariants, with the budget at its minimum so every
// node above the blocks is split by streaming passes.
TEST(OutOfCoreBsp, StreamedBuildKeepsEveryPointAndInvariants) {
  const Scratch scratch("invariants");
  const fs::path& dir = scratch.path;
  const std::vector<Point> pts = quantized_cloud(synth::Shape::kBumpyTorus, 120000, 7, true);
  const uint32_t attrs = kAttrNormal | kAttrColor | kAttrIntensity;
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, attrs, 10000);

  BlockParams bp;
  bp.block_points = 3000;
  bp.chunk_points = 4096;
  store::StoreReader in(input);
  const uint64_t need = min_memory_bytes(in, bp);
  const Built b = build(input, dir, "min", bp, need);
  store::StoreReader out(b.store_dir);
  EXPECT_EQ(out.attributes(), attrs);
  EXPECT_EQ(out.chunk_points(), 4096u);
  EXPECT_EQ(b.tree.store_id, out.store_id());
  EXPECT_EQ(b.tree.source_store_id, in.store_id());
  const std::vector<Point> got = read_store(out);
  MultisetHash hin, hout;
  for (const Point& q : pts) hin.add(q);
  for (const Point& q : got) hout.add(q);
  EXPECT_EQ(hin, hout) << "the output is not a permutation of the input";
  check_tree(b.tree, got, bp.block_points, 0.0);
  // 120000 / 2^6 = 1875 points per block: 64 blocks, 127 nodes, all inner ones streamed.
  EXPECT_EQ(b.tree.block_count(), 64u);
  EXPECT_EQ(b.stats.out_of_core_nodes, 63u);
  EXPECT_LE(b.stats.peak_buffer_bytes, need);
  std::printf(
      "[ stats    ] %u passes, %llu MB read, %llu MB written, peak buffers %.1f MiB "
      "(budget %.1f MiB)\n",
      b.stats.passes, (unsigned long long)(b.stats.bytes_read >> 20),
      (unsigned long long)(b.stats.bytes_written >> 20), double(b.stats.peak_buffer_bytes) / kMiB,
      double(need) / kMiB);
  // Temporary files are gone.
  EXPECT_TRUE(fs::is_empty(dir / "tmp"));
}

// The median is exact: for the in-core build and the streamed build alike, the left child is
// exactly the ceil(n/2) smallest (coordinate, input index) keys — checked against a
// brute-force sort of the input for the root.
TEST(OutOfCoreBsp, RootSplitIsTheExactMedianWithIndexTieBreak) {
  const Scratch scratch("median");
  const fs::path& dir = scratch.path;
  // Heavy ties: coordinates on a coarse grid.
  std::vector<Point> pts = quantized_cloud(synth::Shape::kPlane, 40001, 3);
  for (Point& q : pts)
    for (double& c : q.p) c = std::round(c * 16.0) / 16.0 + 0.0;
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, kAttrNormal, 4096);
  BlockParams bp;
  bp.block_points = 1000;
  bp.chunk_points = 1000;
  store::StoreReader in(input);
  for (const uint64_t memory : {min_memory_bytes(in, bp), uint64_t(512) * kMiB}) {
    const Built b = build(input, dir, "m" + std::to_string(memory), bp, memory);
    const BlockNode& root = b.tree.nodes[0];
    const int axis = root.axis;
    std::vector<std::pair<double, uint64_t>> keys(pts.size());
    for (size_t i = 0; i < pts.size(); ++i) keys[i] = {pts[i].p[axis], i};
    std::sort(keys.begin(), keys.end());
    const size_t nl = pts.size() - pts.size() / 2;
    std::multiset<uint64_t> expect_left;
    for (size_t i = 0; i < nl; ++i) expect_left.insert(point_hash(pts[keys[i].second]));
    store::StoreReader out(b.store_dir);
    const std::vector<Point> got = read_store(out);
    std::multiset<uint64_t> left;
    for (size_t i = 0; i < nl; ++i) left.insert(point_hash(got[i]));
    EXPECT_TRUE(left == expect_left) << "memory " << memory;
    EXPECT_EQ(root.split, 0.5 * (keys[nl - 1].first + keys[nl].first));
    check_tree(b.tree, got, bp.block_points, 0.0);
  }
}

// Duplicates beyond what the selection may hold: the median's bin is refined by coordinate
// histograms and then by index histograms, and the result is still the same as in core.
TEST(OutOfCoreBsp, CoincidentPointsForceRefinementAndStayDeterministic) {
  const Scratch scratch("dups");
  const fs::path& dir = scratch.path;
  // (40,000: the in-core root is large enough to be split by binned selection, and half its
  // points in one bin send it to the selection over the records.)
  std::vector<Point> pts = quantized_cloud(synth::Shape::kSphere, 40000, 11);
  // Half the points on one spot near the middle of the longest axis.
  for (size_t i = 0; i < pts.size(); i += 2) {
    pts[i].p[0] = 0.0;
    pts[i].p[1] = 0.125;
    pts[i].p[2] = -0.25;
  }
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, kAttrNormal, 2048);
  BlockParams bp;
  bp.block_points = 256;
  bp.chunk_points = 512;
  store::StoreReader in(input);
  const Built small = build(input, dir, "small", bp, min_memory_bytes(in, bp));
  const Built big = build(input, dir, "big", bp, 256 * kMiB);
  EXPECT_GT(small.stats.refine_passes, 0u);
  EXPECT_EQ(big.stats.out_of_core_nodes, 0u);
  EXPECT_EQ(read_file_bytes(fs::path(small.store_dir) / "points.bin"),
            read_file_bytes(fs::path(big.store_dir) / "points.bin"));
  EXPECT_EQ(read_file_bytes(small.tree_file), read_file_bytes(big.tree_file));
  store::StoreReader out(small.store_dir);
  const std::vector<Point> got = read_store(out);
  check_tree(small.tree, got, bp.block_points, 0.0);
  MultisetHash hin, hout;
  for (const Point& q : pts) hin.add(q);
  for (const Point& q : got) hout.add(q);
  EXPECT_EQ(hin, hout);
  std::printf("[ refine   ] %llu refinement passes over %llu streamed nodes\n",
              (unsigned long long)small.stats.refine_passes,
              (unsigned long long)small.stats.out_of_core_nodes);
}

// Byte-identical output store and tree file for 16 MiB and 1 GiB and for 1 and 2 threads,
// on unquantized positions (the general case).
TEST(OutOfCoreBsp, ByteIdenticalForAnyBudgetAndThreadCount) {
  const Scratch scratch("determinism");
  const fs::path& dir = scratch.path;
  synth::GenerateParams g;
  g.shape = synth::Shape::kTerrain;
  g.points = 300000;
  g.seed = 5;
  const std::vector<Point> pts = synth::generate(g);
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, kAttrNormal, 16384);
  BlockParams bp;
  bp.block_points = 8192;
  bp.chunk_points = 16384;
  std::vector<Built> runs;
  runs.push_back(build(input, dir, "m16", bp, 16 * kMiB));
  runs.push_back(build(input, dir, "m1g", bp, 1024 * kMiB));
  {
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    runs.push_back(build(input, dir, "m16t1", bp, 16 * kMiB));
  }
  {
    store::StoreReader in(input);
    runs.push_back(build(input, dir, "mmin", bp, min_memory_bytes(in, bp)));
  }
  EXPECT_GT(runs[3].stats.out_of_core_nodes, runs[0].stats.out_of_core_nodes);
  EXPECT_GT(runs[0].stats.out_of_core_nodes, 0u);
  EXPECT_EQ(runs[1].stats.out_of_core_nodes, 0u);
  const std::string pts0 = read_file_bytes(fs::path(runs[0].store_dir) / "points.bin");
  const std::string man0 = read_file_bytes(fs::path(runs[0].store_dir) / "manifest.bin");
  const std::string tree0 = read_file_bytes(runs[0].tree_file);
  for (size_t i = 1; i < runs.size(); ++i) {
    EXPECT_TRUE(pts0 == read_file_bytes(fs::path(runs[i].store_dir) / "points.bin")) << i;
    EXPECT_TRUE(man0 == read_file_bytes(fs::path(runs[i].store_dir) / "manifest.bin")) << i;
    EXPECT_TRUE(tree0 == read_file_bytes(runs[i].tree_file)) << i;
  }
  // Invariants, with points allowed to cross a plane by the store's rounding bound.
  store::StoreReader out(runs[0].store_dir);
  const std::vector<Point> got = read_store(out);
  const double eps = 1e-6 * runs[0].tree.nodes[0].box.diagonal();
  check_tree(runs[0].tree, got, bp.block_points, eps);
  std::printf(
      "[ stats    ] 16 MiB: %u passes, %llu streamed nodes, peak buffers %.1f MiB; "
      "1 GiB: %u passes; minimum %.1f MiB: %u passes, %llu streamed nodes\n",
      runs[0].stats.passes, (unsigned long long)runs[0].stats.out_of_core_nodes,
      double(runs[0].stats.peak_buffer_bytes) / kMiB, runs[1].stats.passes,
      double(runs[3].stats.peak_buffer_bytes) / kMiB, runs[3].stats.passes,
      (unsigned long long)runs[3].stats.out_of_core_nodes);
}

// Peak private memory during a streamed build from a 2 M point store with a 32 MiB budget
// stays within the budget plus a small slack (it would need ~110 MiB in core).
TEST(OutOfCoreBsp, MemoryBoundedByBudget) {
  const Scratch scratch("memory");
  const fs::path& dir = scratch.path;
  const std::string input = (dir / "in.store").string();
  const uint64_t n = OOC_SANITIZED ? 400000 : 2000000;
  {
    synth::GenerateParams g;
    g.shape = synth::Shape::kBumpyTorus;
    g.points = n;
    g.seed = 9;
    store::StoreWriter w(input, kAttrNormal);
    synth::generate(g, [&](std::span<const Point> s) { w.append(s.data(), s.size()); });
    w.commit();
  }
  ::malloc_trim(0);
  BlockParams bp;
  bp.block_points = 65536;
  const uint64_t budget = 32 * kMiB;
  store::StoreReader in(input);
  BuildStats st;
  const uint64_t base = read_memory_use().rss_anon;
  const uint64_t peak = peak_anon_during([&] {
    build_blocks(in, (dir / "out.store").string(), bp, budget, (dir / "tmp").string(), &st);
  });
  const double growth = double(peak > base ? peak - base : 0) / kMiB;
  std::printf(
      "[ memory   ] %llu points: RssAnon growth %.1f MiB (budget 32 MiB, accounted "
      "peak %.1f MiB), %.2f s = %.2f M points/s (CPU %.2f s), %u passes\n",
      (unsigned long long)n, growth, double(st.peak_buffer_bytes) / kMiB, st.seconds,
      double(n) / st.seconds * 1e-6, st.cpu_seconds, st.passes);
  EXPECT_GT(st.out_of_core_nodes, 0u);
  EXPECT_LE(st.peak_buffer_bytes, budget);
  if (!OOC_SANITIZED) {
    EXPECT_LE(growth, 32.0 + 8.0);
  }
}

// Blocks whose point sets come within `tol` are reported adjacent (checked against a grid
// search over all points), and the report is exactly the box test (checked over all pairs).
TEST(OutOfCoreBsp, AdjacentBlocksMatchBruteForce) {
  const Scratch scratch("adjacent");
  const fs::path& dir = scratch.path;
  const std::vector<Point> pts = quantized_cloud(synth::Shape::kTorus, 24000, 21);
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, kAttrNormal, 8192);
  BlockParams bp;
  bp.block_points = 800;
  bp.chunk_points = 1024;
  const Built b = build(input, dir, "adj", bp, 64 * kMiB);
  store::StoreReader out(b.store_dir);
  const std::vector<Point> got = read_store(out);
  const BlockTree& t = b.tree;
  const double diag = t.nodes[0].box.diagonal();
  for (const double tol : {0.0, 0.004 * diag, 0.02 * diag}) {
    const auto pairs = t.adjacent_blocks(tol);
    ASSERT_TRUE(std::is_sorted(pairs.begin(), pairs.end()));
    std::set<std::pair<uint32_t, uint32_t>> reported(pairs.begin(), pairs.end());
    ASSERT_EQ(reported.size(), pairs.size()) << "duplicate pairs";
    // Exactly the box test over all block pairs.
    std::set<std::pair<uint32_t, uint32_t>> boxes_near;
    for (uint32_t a = 0; a < t.block_count(); ++a)
      for (uint32_t c = a + 1; c < t.block_count(); ++c) {
        const Box3& x = t.block_node(a).box;
        const Box3& y = t.block_node(c).box;
        bool near = true;
        for (int k = 0; k < 3; ++k)
          near = near && x.lo[k] - y.hi[k] <= tol && y.lo[k] - x.hi[k] <= tol;
        if (near) boxes_near.insert({a, c});
      }
    EXPECT_TRUE(reported == boxes_near) << "tol " << tol;
    // Point pairs closer than tol (grid of cell tol) -> their blocks must be reported.
    std::set<std::pair<uint32_t, uint32_t>> close;
    if (tol > 0) {
      std::unordered_map<uint64_t, std::vector<uint32_t>> grid;
      auto cell = [&](const double* p, int dx, int dy, int dz) {
        const auto c = [&](int k, int d) {
          return uint64_t(int64_t(std::floor((p[k] - t.nodes[0].box.lo[k]) / tol)) + d + 1);
        };
        return c(0, dx) | c(1, dy) << 21 | c(2, dz) << 42;
      };
      for (uint32_t i = 0; i < got.size(); ++i) grid[cell(got[i].p, 0, 0, 0)].push_back(i);
      std::vector<uint32_t> block_of(got.size());
      for (uint32_t bl = 0; bl < t.block_count(); ++bl)
        for (uint64_t i = t.block_node(bl).begin; i < t.block_node(bl).end; ++i) block_of[i] = bl;
      for (uint32_t i = 0; i < got.size(); ++i)
        for (int dx = -1; dx <= 1; ++dx)
          for (int dy = -1; dy <= 1; ++dy)
            for (int dz = -1; dz <= 1; ++dz) {
              auto it = grid.find(cell(got[i].p, dx, dy, dz));
              if (it == grid.end()) continue;
              for (uint32_t j : it->second) {
                if (block_of[j] <= block_of[i]) continue;
                double d2 = 0;
                for (int k = 0; k < 3; ++k)
                  d2 += (got[i].p[k] - got[j].p[k]) * (got[i].p[k] - got[j].p[k]);
                if (d2 <= tol * tol) close.insert({block_of[i], block_of[j]});
              }
            }
      for (const auto& pr : close)
        EXPECT_TRUE(reported.count(pr))
            << "blocks " << pr.first << "," << pr.second << " have points within " << tol;
      EXPECT_GT(close.size(), t.block_count() / 2) << "a surface's blocks touch their neighbours";
    }
    std::printf(
        "[ adjacent ] %u blocks, tol %.4g: %zu pairs reported, %zu with points that "
        "close\n",
        t.block_count(), tol, pairs.size(), close.size());
  }
}

// The tree file: round trip, and every damage is a FormatError (bit flips, truncation, a
// structurally wrong tree with a repaired checksum).
TEST(OutOfCoreBsp, TreeFileRoundTripAndDamage) {
  const Scratch scratch("treefile");
  const fs::path& dir = scratch.path;
  const std::vector<Point> pts = quantized_cloud(synth::Shape::kSphere, 20000, 2);
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, kAttrNormal, 4096);
  BlockParams bp;
  bp.block_points = 1500;
  bp.chunk_points = 2048;
  const Built b = build(input, dir, "t", bp, 64 * kMiB);
  const BlockTree r = read_block_tree(b.tree_file);
  EXPECT_NO_THROW(check_tree_matches_store(r, store::StoreReader(b.store_dir), b.tree_file));
  EXPECT_THROW(check_tree_matches_store(r, store::StoreReader(input), b.tree_file), FormatError);
  ASSERT_EQ(r.nodes.size(), b.tree.nodes.size());
  ASSERT_EQ(r.blocks, b.tree.blocks);
  EXPECT_EQ(r.points, b.tree.points);
  EXPECT_EQ(r.store_id, b.tree.store_id);
  EXPECT_EQ(r.params.block_points, 1500u);
  EXPECT_EQ(r.params.chunk_points, 2048u);
  for (size_t i = 0; i < r.nodes.size(); ++i) {
    EXPECT_EQ(std::memcmp(&r.nodes[i].box, &b.tree.nodes[i].box, sizeof(Box3)), 0);
    EXPECT_EQ(r.nodes[i].split, b.tree.nodes[i].split);
    EXPECT_EQ(r.nodes[i].left, b.tree.nodes[i].left);
    EXPECT_EQ(r.nodes[i].begin, b.tree.nodes[i].begin);
  }
  const std::string good = read_file_bytes(b.tree_file);
  const std::string bad = (dir / "bad.bsp").string();
  auto write_bytes = [&](const std::string& bytes) {
    std::ofstream f(bad, std::ios::binary | std::ios::trunc);
    f.write(bytes.data(), std::streamsize(bytes.size()));
  };
  std::mt19937_64 rng(17);
  int rejected = 0;
  const int flips = 300;
  for (int i = 0; i < flips; ++i) {
    std::string s = good;
    const size_t bit = rng() % (s.size() * 8);
    s[bit / 8] = char(s[bit / 8] ^ (1 << (bit % 8)));
    write_bytes(s);
    try {
      read_block_tree(bad);
    } catch (const FormatError& e) {
      ++rejected;
      EXPECT_NE(std::string(e.what()).find("bad.bsp"), std::string::npos) << e.what();
    }
  }
  EXPECT_EQ(rejected, flips);
  for (size_t len : {size_t(0), size_t(7), size_t(12), size_t(79), good.size() / 2, good.size() - 9,
                     good.size() - 1}) {
    write_bytes(good.substr(0, len));
    EXPECT_THROW(read_block_tree(bad), FormatError) << "length " << len;
  }
  write_bytes(good + "x");
  EXPECT_THROW(read_block_tree(bad), FormatError);
  // Structural damage under a valid checksum: a node range moved by one, a child link broken.
  auto with_checksum = [&](std::string s) {
    const uint64_t h = xxh64(s.data(), s.size() - 8, 0);
    std::memcpy(s.data() + s.size() - 8, &h, 8);
    return s;
  };
  {
    std::string s = good;
    uint64_t begin;
    std::memcpy(&begin, s.data() + 72 + 96 * 2 + 56, 8);  // node 2's begin
    ++begin;
    std::memcpy(s.data() + 72 + 96 * 2 + 56, &begin, 8);
    write_bytes(with_checksum(s));
    EXPECT_THROW(read_block_tree(bad), FormatError);
    write_bytes(with_checksum(good));
    EXPECT_NO_THROW(read_block_tree(bad));
  }
  {
    std::string s = good;
    const int32_t wrong = 0;
    std::memcpy(s.data() + 72 + 80, &wrong, 4);  // root's right child -> itself
    write_bytes(with_checksum(s));
    try {
      read_block_tree(bad);
      ADD_FAILURE() << "broken link accepted";
    } catch (const FormatError& e) {
      EXPECT_NE(std::string(e.what()).find("node 0"), std::string::npos) << e.what();
    }
  }
}

// Degenerate inputs: an empty store, a single point, all points identical, block_points 1.
TEST(OutOfCoreBsp, DegenerateInputs) {
  const Scratch scratch("degenerate");
  const fs::path& dir = scratch.path;
  BlockParams bp;
  bp.block_points = 4;
  bp.chunk_points = 16;
  {
    const std::string input = (dir / "empty_in.store").string();
    write_store(input, {}, kAttrNormal, 16);
    const Built b = build(input, dir, "empty", bp, 64 * kMiB);
    EXPECT_TRUE(b.tree.nodes.empty());
    EXPECT_EQ(store::StoreReader(b.store_dir).count(), 0u);
    EXPECT_TRUE(read_block_tree(b.tree_file).nodes.empty());
    EXPECT_TRUE(b.tree.adjacent_blocks(1.0).empty());
  }
  {
    std::vector<Point> same(1000);
    for (size_t i = 0; i < same.size(); ++i) {
      same[i].p[0] = 1.5;
      same[i].n[2] = 1;
      same[i].intensity = float(i);  // distinguishable, so the multiset check means something
    }
    const std::string input = (dir / "same_in.store").string();
    write_store(input, same, kAttrNormal | kAttrIntensity, 100);
    store::StoreReader in(input);
    const Built b = build(input, dir, "same", bp, min_memory_bytes(in, bp));
    const std::vector<Point> got = read_store(store::StoreReader(b.store_dir));
    check_tree(b.tree, got, bp.block_points, 0.0);
    MultisetHash hin, hout;
    for (const Point& q : same) hin.add(q);
    for (const Point& q : got) hout.add(q);
    EXPECT_EQ(hin, hout);
    // 1000 -> blocks of 3 or 4 points.
    EXPECT_EQ(b.tree.block_count(), 256u);
    // Every block touches every other: all boxes are the same point.
    EXPECT_EQ(b.tree.adjacent_blocks(0.0).size(), 256u * 255u / 2);
  }
  {
    const std::vector<Point> pts = quantized_cloud(synth::Shape::kPlane, 500, 4);
    const std::string input = (dir / "one_in.store").string();
    write_store(input, pts, kAttrNormal, 64);
    BlockParams one;
    one.block_points = 1;
    one.chunk_points = 7;
    const Built b = build(input, dir, "one", one, 64 * kMiB);
    EXPECT_EQ(b.tree.block_count(), 500u);
    EXPECT_EQ(b.tree.nodes.size(), 999u);
    check_tree(b.tree, read_store(store::StoreReader(b.store_dir)), 1, 0.0);
  }
}

// Refusals and clean-up: a budget below the minimum, an existing output, and a disk error in
// the middle of a streamed pass leave no output and no temporary files.
TEST(OutOfCoreBsp, ErrorsLeaveNothingBehind) {
  const Scratch scratch("errors");
  const fs::path& dir = scratch.path;
  const std::vector<Point> pts = quantized_cloud(synth::Shape::kSphere, 50000, 8);
  const std::string input = (dir / "in.store").string();
  write_store(input, pts, kAttrNormal, 4096);
  store::StoreReader in(input);
  BlockParams bp;
  bp.block_points = 2000;
  bp.chunk_points = 2048;
  const uint64_t need = min_memory_bytes(in, bp);
  const std::string out = (dir / "out.store").string();
  const std::string tmp = (dir / "tmp").string();
  try {
    build_blocks(in, out, bp, need - 1, tmp);
    ADD_FAILURE() << "budget below the minimum accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("at least"), std::string::npos) << e.what();
  }
  EXPECT_FALSE(fs::exists(out));
  EXPECT_THROW(build_blocks(in, input, bp, need, tmp), Error);  // output exists
  for (const uint64_t nth : {1u, 5u, 40u}) {
    fileio::arm_fault(fileio::Op::Write, nth, ENOSPC);
    EXPECT_THROW(build_blocks(in, out, bp, need, tmp), IoError) << "write " << nth;
    fileio::disarm_faults();
    EXPECT_FALSE(fs::exists(out));
    EXPECT_TRUE(fs::is_empty(tmp));
    for (const auto& e : fs::directory_iterator(dir)) {
      const std::string name = e.path().filename().string();
      EXPECT_TRUE(name == "in.store" || name == "tmp") << "left behind: " << name;
    }
  }
  EXPECT_NO_THROW(build_blocks(in, out, bp, need, tmp));
}

// 10 M points, disabled by default: run with --gtest_also_run_disabled_tests.
TEST(OutOfCoreBsp, DISABLED_Throughput10M) {
  const Scratch scratch("bench");
  const fs::path& dir = scratch.path;
  const std::string input = (dir / "in.store").string();
  const uint64_t n = 10000000;
  {
    synth::GenerateParams g;
    g.shape = synth::Shape::kBumpyTorus;
    g.points = n;
    g.seed = 1;
    store::StoreWriter w(input, kAttrNormal);
    synth::generate(g, [&](std::span<const Point> s) { w.append(s.data(), s.size()); });
    w.commit();
  }
  ::malloc_trim(0);
  store::StoreReader in(input);
  for (const uint64_t budget : {256 * kMiB, 2048 * kMiB}) {
    BlockParams bp;
    BuildStats st;
    const std::string out = (dir / ("out" + std::to_string(budget >> 20) + ".store")).string();
    const uint64_t base = read_memory_use().rss_anon;
    const uint64_t peak =
        peak_anon_during([&] { build_blocks(in, out, bp, budget, (dir / "tmp").string(), &st); });
    std::printf(
        "[ bench    ] %llu points, budget %llu MiB: %.2f s = %.2f M points/s (CPU %.2f s), "
        "%u passes, "
        "%.0f MB read, %.0f MB written, %llu streamed nodes, peak RssAnon +%.0f MiB, "
        "accounted %.0f MiB\n",
        (unsigned long long)n, (unsigned long long)(budget >> 20), st.seconds,
        double(n) / st.seconds * 1e-6, st.cpu_seconds, st.passes, double(st.bytes_read) * 1e-6,
        double(st.bytes_written) * 1e-6, (unsigned long long)st.out_of_core_nodes,
        double(peak - base) / kMiB, double(st.peak_buffer_bytes) / kMiB);
    fs::remove_all(out);
  }
}
