// Tests of the chunked point store: round trips within the documented float rule, chunk
// boundaries, the LRU bound, determinism, and that every kind of damage (bit flips,
// truncations, swapped and foreign chunks, failed writes) is a clear error.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>
#include <unistd.h>

#include <atomic>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>

#include "process_temp_dir.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/store/store.hpp"
#include "store/format.hpp"

namespace fs = std::filesystem;
using namespace specstream;
using namespace specstream::store;

namespace {

constexpr uint32_t kAll = kAttrNormal | kAttrColor | kAttrIntensity;

std::string temp_root() {
  static const std::string root = [] {
    std::string r =
        (fs::temp_directory_path() / ("specstream_store_test_" + std::to_string(::getpid())))
            .string();
    fs::remove_all(r);
    fs::create_directories(r);
    specstream::test_support::remove_if_passed(r);
    return r;
  }();
  return root;
}

std::string fresh(const std::string& name) {
  const std::string p = temp_root() + "/" + name;
  fs::remove_all(p);
  return p;
}

// A wavy 1 km x 1 km surface far from the coordinate origin (like projected scan
// coordinates), with unit normals, colours and intensities.
std::vector<Point> make_points(size_t n, uint64_t seed, double extent = 1000.0) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  std::vector<Point> pts(n);
  for (size_t i = 0; i < n; ++i) {
    Point& q = pts[i];
    const double x = u(rng) * extent, y = u(rng) * extent;
    q.p[0] = 512345.678 + x;
    q.p[1] = 4012345.125 + y;
    q.p[2] = 250.0 + 3.0 * std::sin(x * 0.05) * std::cos(y * 0.03);
    float nx = float(u(rng) - 0.5), ny = float(u(rng) - 0.5), nz = 1.0f;
    const float l = std::sqrt(nx * nx + ny * ny + nz * nz);
    q.n[0] = nx / l;
    q.n[1] = ny / l;
    q.n[2] = nz / l;
    q.intensity = float(u(rng) * 4000.0);
    for (int k = 0; k < 3; ++k) q.rgb[k] = uint8_t(rng() & 0xff);
  }
  return pts;
}

// A scan-ordered surface: points along rows, as a scanner or a BSP-ordered store delivers.
std::vector<Point> make_scan(size_t n, double spacing) {
  std::vector<Point> pts(n);
  const size_t row = 2000;
  for (size_t i = 0; i < n; ++i) {
    Point& q = pts[i];
    const double x = double(i % row) * spacing, y = double(i / row) * spacing;
    q.p[0] = 1000.0 + x;
    q.p[1] = 2000.0 + y;
    q.p[2] = 10.0 + 0.2 * std::sin(x * 3.0) * std::cos(y * 2.0);
    const double gx = -0.6 * std::cos(x * 3.0) * std::cos(y * 2.0);
    const double gy = 0.4 * std::sin(x * 3.0) * std::sin(y * 2.0);
    const double l = std::sqrt(gx * gx + gy * gy + 1.0);
    q.n[0] = float(-gx / l);
    q.n[1] = float(-gy / l);
    q.n[2] = float(1.0 / l);
    q.intensity = float(100 + (i % 37));
    q.rgb[0] = uint8_t(i % 251);
    q.rgb[1] = uint8_t(128 + (i % 17));
    q.rgb[2] = 200;
  }
  return pts;
}

WriteSummary write_store(const std::string& dir, const std::vector<Point>& pts, uint32_t attrs,
                         WriterOptions opt = {}, size_t piece = 1000) {
  StoreWriter w(dir, attrs, opt);
  for (size_t i = 0; i < pts.size(); i += piece)
    w.append(pts.data() + i, std::min(piece, pts.size() - i));
  return w.commit();
}

std::vector<uint8_t> slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::vector<uint8_t>((std::istreambuf_iterator<char>(f)), {});
}

// Rewrites a file in place (no O_TRUNC: ext4 flushes a file truncated to zero on close,
// which would make a thousand rewrites take seconds).
void spit(const std::string& path, const std::vector<uint8_t>& data) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_CLOEXEC, 0644);
  ASSERT_GE(fd, 0) << path;
  ASSERT_EQ(::pwrite(fd, data.data(), data.size(), 0), ssize_t(data.size()));
  ASSERT_EQ(::ftruncate(fd, off_t(data.size())), 0);
  ::close(fd);
}

// The documented bound on a decoded coordinate (docs/store-format.md, "Positions").
double position_bound(const ChunkInfo& c, int k, double v) {
  return std::ldexp(0.5 * (c.bounds.hi[k] - c.bounds.lo[k]), -24) + std::ldexp(std::fabs(v), -52);
}

struct Compare {
  double max_pos_error = 0;
  size_t count = 0;
};

// Reads the store back by every route and checks it against `pts`.
Compare check_round_trip(const std::string& dir, const std::vector<Point>& pts, uint32_t attrs) {
  StoreReader r(dir);
  Compare cmp;
  EXPECT_EQ(r.count(), pts.size());
  EXPECT_EQ(r.attributes(), attrs);
  uint64_t seen = 0;
  r.for_each_chunk([&](const ChunkView& v) {
    EXPECT_EQ(v.first_point, seen);
    const ChunkInfo& c = r.chunk_info(v.id);
    for (size_t j = 0; j < v.size; ++j) {
      const Point& a = pts[seen + j];
      const Point& b = v.points[j];
      for (int k = 0; k < 3; ++k) {
        const double err = std::fabs(a.p[k] - b.p[k]);
        cmp.max_pos_error = std::max(cmp.max_pos_error, err);
        EXPECT_LE(err, position_bound(c, k, a.p[k])) << "point " << seen + j;
        EXPECT_GE(a.p[k], c.bounds.lo[k]);
        EXPECT_LE(a.p[k], c.bounds.hi[k]);
      }
      for (int k = 0; k < 3; ++k) {
        EXPECT_EQ(b.n[k], (attrs & kAttrNormal) ? a.n[k] : 0.0f);
        EXPECT_EQ(b.rgb[k], (attrs & kAttrColor) ? a.rgb[k] : 0);
      }
      EXPECT_EQ(b.intensity, (attrs & kAttrIntensity) ? a.intensity : 0.0f);
    }
    seen += v.size;
  });
  EXPECT_EQ(seen, pts.size());
  cmp.count = seen;
  Box3 box;
  for (const Point& q : pts) box.add(q.p);
  for (int k = 0; k < 3; ++k) {
    EXPECT_EQ(r.bounds().lo[k], box.lo[k]);
    EXPECT_EQ(r.bounds().hi[k], box.hi[k]);
  }
  EXPECT_TRUE(r.verify().ok());
  return cmp;
}

// Opens the store and reads every chunk; returns the error message, or "" if all went well.
std::string read_everything(const std::string& dir) {
  try {
    StoreReader r(dir, ReaderOptions{1 << 20});
    for (uint64_t i = 0; i < r.chunk_count(); ++i) r.chunk(i);
    return "";
  } catch (const Error& e) {
    return e.what();
  }
}

// Opens the store and verifies it; "" if it opened and verified clean.
std::string verify_everything(const std::string& dir) {
  try {
    StoreReader r(dir);
    const VerifyReport rep = r.verify();
    if (rep.ok()) return "";
    return rep.damaged.front().message;
  } catch (const Error& e) {
    return e.what();
  }
}

}  // namespace

TEST(StoreFormat, BytesPerPoint) {
  EXPECT_EQ(raw_bytes_per_point(0), 12u);
  EXPECT_EQ(raw_bytes_per_point(kAttrNormal), 24u);
  EXPECT_EQ(raw_bytes_per_point(kAll), 31u);
  EXPECT_NE(chunk_seed(1, 0), chunk_seed(1, 1));
  EXPECT_NE(chunk_seed(1, 0), chunk_seed(2, 0));
}

TEST(StoreRoundTrip, ChunkBoundariesAndAttributes) {
  // Tiny chunks of 7 points: counts below, at, just above, and at multiples of the chunk size.
  for (uint32_t attrs : {0u, uint32_t(kAttrNormal), uint32_t(kAttrNormal | kAttrColor), kAll}) {
    for (size_t n : {size_t(0), size_t(1), size_t(6), size_t(7), size_t(8), size_t(49), size_t(700),
                     size_t(1001)}) {
      for (size_t piece : {size_t(1), size_t(5), size_t(1000)}) {
        SCOPED_TRACE("attrs " + std::to_string(attrs) + " n " + std::to_string(n) + " piece " +
                     std::to_string(piece));
        const auto pts = make_points(n, n * 31 + attrs);
        const std::string dir = fresh("rt");
        WriterOptions opt;
        opt.chunk_points = 7;
        opt.batch_chunks = 3;
        const WriteSummary s = write_store(dir, pts, attrs, opt, piece);
        EXPECT_EQ(s.points, n);
        EXPECT_EQ(s.chunks, (n + 6) / 7);
        StoreReader r(dir);
        ASSERT_EQ(r.chunk_count(), (n + 6) / 7);
        for (uint64_t i = 0; i < r.chunk_count(); ++i)
          EXPECT_EQ(r.chunk_info(i).point_count, i + 1 < r.chunk_count() ? 7u : n - 7 * i);
        check_round_trip(dir, pts, attrs);
      }
    }
  }
}

// The positions-only decodes give exactly the doubles of the whole decode, for every layout.
TEST(StoreRoundTrip, PositionsAloneAreTheDecodedPositions) {
  for (uint32_t attrs : {0u, uint32_t(kAttrNormal), uint32_t(kAttrNormal | kAttrColor), kAll}) {
    for (bool shuffle : {false, true}) {
      SCOPED_TRACE("attrs " + std::to_string(attrs) + " shuffle " + std::to_string(shuffle));
      const auto pts = make_points(5000, attrs + 3);
      const std::string dir = fresh("pos");
      WriterOptions opt;
      opt.chunk_points = 1500;  // the last chunk part-filled
      opt.shuffle = shuffle;
      write_store(dir, pts, attrs, opt);
      StoreReader r(dir);
      std::vector<Point> whole;
      std::vector<PointPosition> alone;
      std::vector<float> offsets;
      uint64_t compared = 0;
      for (uint64_t c = 0; c < r.chunk_count(); ++c) {
        r.decode_chunk(c, whole);
        r.decode_positions(c, alone);
        r.decode_position_offsets(c, offsets);
        const size_t n = whole.size();
        ASSERT_EQ(alone.size(), n);
        ASSERT_EQ(offsets.size(), 3 * n);
        for (size_t j = 0; j < n; ++j)
          for (int k = 0; k < 3; ++k) {
            ASSERT_EQ(std::bit_cast<uint64_t>(alone[j].p[k]),
                      std::bit_cast<uint64_t>(whole[j].p[k]));
            const double from_offset =
                r.chunk_info(c).origin[k] + double(offsets[size_t(k) * n + j]);
            ASSERT_EQ(std::bit_cast<uint64_t>(from_offset), std::bit_cast<uint64_t>(whole[j].p[k]));
            ++compared;
          }
      }
      EXPECT_EQ(compared, 3u * pts.size());
    }
  }
}

TEST(StoreRoundTrip, KilometreScanKeepsSubMillimetre) {
  // 200k points over 1 km x 1 km at projected coordinates (~4e6): chunks span the whole km.
  const auto pts = make_points(200000, 7);
  const std::string dir = fresh("km");
  const WriteSummary s = write_store(dir, pts, kAll, {}, 65536);
  EXPECT_EQ(s.chunks, 4u);  // 65,536-point default chunks
  const Compare c = check_round_trip(dir, pts, kAll);
  std::printf("[ metric ] 1 km scan: max position error %.3g m (bound 2^-24*500 m = %.3g m)\n",
              c.max_pos_error, std::ldexp(500.0, -24));
  EXPECT_LT(c.max_pos_error, 1e-4);
}

TEST(StoreRoundTrip, RandomAccessAndShuffleRatio) {
  const auto pts = make_scan(100000, 0.01);
  double ratio[2];
  for (int shuffle = 0; shuffle < 2; ++shuffle) {
    const std::string dir = fresh("ra" + std::to_string(shuffle));
    WriterOptions opt;
    opt.chunk_points = 4096;
    opt.shuffle = shuffle != 0;
    const WriteSummary s = write_store(dir, pts, kAll, opt);
    ratio[shuffle] = double(s.raw_bytes) / double(s.compressed_bytes);
    StoreReader r(dir);
    EXPECT_EQ(r.shuffled(), shuffle != 0);
    std::mt19937 rng(5);
    for (int t = 0; t < 50; ++t) {
      const uint64_t i = rng() % r.chunk_count();
      auto c = r.chunk(i);
      ASSERT_EQ(c->id, i);
      ASSERT_EQ(c->first_point, i * 4096);
      for (size_t j = 0; j < c->points.size(); ++j) {
        ASSERT_EQ(c->points[j].n[2], pts[c->first_point + j].n[2]);
        ASSERT_EQ(c->points[j].rgb[0], pts[c->first_point + j].rgb[0]);
        ASSERT_NEAR(c->points[j].p[0], pts[c->first_point + j].p[0], 1e-6);
      }
    }
    EXPECT_THROW(r.chunk(r.chunk_count()), Error);
  }
  std::printf("[ metric ] compression ratio on a scanned surface: plain %.2f, shuffled %.2f\n",
              ratio[0], ratio[1]);
  EXPECT_GT(ratio[1], ratio[0]);
}

TEST(StoreCache, LruBoundRespected) {
  const auto pts = make_points(20 * 1000, 3);
  const std::string dir = fresh("lru");
  WriterOptions opt;
  opt.chunk_points = 1000;
  write_store(dir, pts, kAll, opt);
  DecodedChunk probe;
  probe.points.resize(1000);
  const uint64_t one = probe.bytes();
  const uint64_t limit = one * 7 / 2;  // room for 3 chunks, not 4
  StoreReader r(dir, ReaderOptions{limit});
  std::mt19937 rng(11);
  std::set<uint64_t> recent;
  for (int t = 0; t < 500; ++t) {
    const uint64_t i = rng() % 20;
    auto c = r.chunk(i);
    ASSERT_EQ(c->points.size(), 1000u);
    const CacheStats s = r.cache_stats();
    ASSERT_LE(s.bytes, limit);
    ASSERT_LE(s.entries, 3u);
  }
  // The most recently used chunk is a hit; the LRU one is evicted first.
  r.clear_cache();
  const CacheStats before = r.cache_stats();
  r.chunk(0), r.chunk(1), r.chunk(2);
  r.chunk(0);
  r.chunk(3);  // evicts 1, the least recently used
  r.chunk(0), r.chunk(2);
  const CacheStats after = r.cache_stats();
  EXPECT_EQ(after.hits - before.hits, 3u);
  r.chunk(1);
  EXPECT_EQ(r.cache_stats().misses, after.misses + 1);
  EXPECT_LE(r.cache_stats().peak_bytes, limit);
  std::printf("[ metric ] LRU: limit %llu B, peak %llu B, %llu hits / %llu misses\n",
              (unsigned long long)limit, (unsigned long long)r.cache_stats().peak_bytes,
              (unsigned long long)r.cache_stats().hits, (unsigned long long)r.cache_stats().misses);
  // A cache smaller than one chunk still serves chunks (uncached).
  StoreReader tiny(dir, ReaderOptions{100});
  EXPECT_EQ(tiny.chunk(4)->points.size(), 1000u);
  EXPECT_EQ(tiny.cache_stats().bytes, 0u);
}

TEST(StoreCache, ConcurrentReadersSeeCorrectChunks) {
  const auto pts = make_points(40 * 500, 21);
  const std::string dir = fresh("concurrent");
  WriterOptions opt;
  opt.chunk_points = 500;
  write_store(dir, pts, kAll, opt);
  DecodedChunk probe;
  probe.points.resize(500);
  const uint64_t limit = probe.bytes() * 5;  // constant eviction under contention
  StoreReader r(dir, ReaderOptions{limit});
  std::atomic<int> bad{0};
  tbb::task_arena arena(4);
  arena.execute([&] {
    tbb::parallel_for(0, 4000, [&](int t) {
      const uint64_t i = (uint64_t(t) * 2654435761u) % 40;
      auto c = r.chunk(i);
      const Point& a = c->points[uint64_t(t) % 500];
      const Point& b = pts[i * 500 + uint64_t(t) % 500];
      if (a.n[0] != b.n[0] || a.rgb[1] != b.rgb[1] || std::fabs(a.p[2] - b.p[2]) > 1e-6) ++bad;
    });
  });
  EXPECT_EQ(bad.load(), 0);
  EXPECT_LE(r.cache_stats().peak_bytes, limit);
  EXPECT_EQ(r.cache_stats().hits + r.cache_stats().misses, 4000u);
}

TEST(StoreWriter, DeterministicWhateverThreadsAndBatches) {
  const auto pts = make_points(30000, 9);
  std::vector<uint8_t> ref_points, ref_manifest;
  int variant = 0;
  for (int threads : {1, 2}) {
    for (uint32_t batch : {1u, 5u, 0u}) {
      const std::string dir = fresh("det" + std::to_string(variant++));
      tbb::task_arena arena(threads);
      arena.execute([&] {
        WriterOptions opt;
        opt.chunk_points = 1024;
        opt.batch_chunks = batch;
        write_store(dir, pts, kAll, opt, 777);
      });
      const auto p = slurp(dir + "/points.bin"), m = slurp(dir + "/manifest.bin");
      if (ref_points.empty()) {
        ref_points = p;
        ref_manifest = m;
      } else {
        EXPECT_EQ(p, ref_points) << threads << " threads, batch " << batch;
        EXPECT_EQ(m, ref_manifest) << threads << " threads, batch " << batch;
      }
    }
  }
  // Different content gives a different store id.
  const std::string other = fresh("det_other");
  WriterOptions opt;
  opt.chunk_points = 1024;
  write_store(other, make_points(30000, 10), kAll, opt);
  EXPECT_NE(StoreReader(other).store_id(), StoreReader(temp_root() + "/det0").store_id());
}

TEST(StoreWriter, UncommittedLeavesNothing) {
  const std::string dir = fresh("uncommitted");
  std::string temp;
  {
    StoreWriter w(dir, kAll, WriterOptions{.chunk_points = 100});
    const auto pts = make_points(5000, 1);
    w.append(pts.data(), pts.size());
    temp = w.temp_dir();
    EXPECT_TRUE(fs::exists(temp));
  }
  EXPECT_FALSE(fs::exists(dir));
  EXPECT_FALSE(fs::exists(temp));
}

TEST(StoreWriter, RefusesNonStoresAndReplacesOnlyWhenAsked) {
  const auto pts = make_points(100, 1);
  const std::string plain = fresh("plain_dir");
  fs::create_directories(plain);
  spit(plain + "/precious.txt", {1, 2, 3});
  EXPECT_THROW(StoreWriter(plain, kAll, WriterOptions{.replace_existing = true}), Error);
  EXPECT_TRUE(fs::exists(plain + "/precious.txt"));
  const std::string file = fresh("plain_file");
  spit(file, {1});
  EXPECT_THROW(StoreWriter(file, kAll), Error);

  const std::string dir = fresh("replace");
  write_store(dir, pts, kAll);
  EXPECT_THROW(write_store(dir, make_points(50, 2), kAll), Error);
  EXPECT_EQ(StoreReader(dir).count(), 100u);
  write_store(dir, make_points(50, 2), kAll, WriterOptions{.replace_existing = true});
  EXPECT_EQ(StoreReader(dir).count(), 50u);
  EXPECT_FALSE(fs::exists(dir + ".old." + std::to_string(::getpid())));
  EXPECT_THROW(StoreWriter(dir, kAll, WriterOptions{.chunk_points = 0}), UsageError);

  std::vector<Point> bad = make_points(10, 3);
  bad[4].p[1] = std::nan("");
  StoreWriter w(fresh("nan"), kAll);
  try {
    w.append(bad.data(), bad.size());
    FAIL() << "non-finite position accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("point 4"), std::string::npos) << e.what();
  }
}

// ---- integrity -----------------------------------------------------------------------------

// SPECSTREAM_STORE_FLIPS=all makes EveryRandomBitFlipIsDetected flip every bit of both files
// instead of 1,200 seeded ones (the reliability plan's R10); "all:N" does so on a store of N
// points (the plan's long size: about 36,000 points make a 1 MiB store). "all:N:local" checks
// a flip inside a chunk's bytes by opening the store and reading and verifying that chunk
// alone (every 1,000th such flip reads and verifies the whole store): a chunk's read and its
// check use only its own bytes and its manifest entry, both unchanged for every other chunk,
// and a whole-store read per flip costs the square of the store's size (a day at 1 MiB).
struct FlipPlan {
  bool exhaustive = false;
  bool chunk_local = false;
  size_t points = 3000;
};
FlipPlan flip_plan() {
  FlipPlan plan;
  const char* e = std::getenv("SPECSTREAM_STORE_FLIPS");
  if (!e || std::string(e).rfind("all", 0) != 0) return plan;
  plan.exhaustive = true;
  if (const char* colon = std::strchr(e, ':')) {
    plan.points = std::strtoull(colon + 1, nullptr, 10);
    plan.chunk_local = std::strstr(colon, ":local") != nullptr;
  }
  return plan;
}

// Opens the store and reads, then verifies, chunk `c` alone; "" if both succeeded.
std::string read_one_chunk(const std::string& dir, uint64_t c) {
  try {
    StoreReader r(dir, ReaderOptions{1 << 20});
    r.chunk(c);
    return "";
  } catch (const Error& e) {
    return e.what();
  }
}
std::string verify_one_chunk(const std::string& dir, uint64_t c) {
  try {
    StoreReader r(dir);
    const VerifyReport rep = r.verify(c, c + 1);
    if (rep.ok()) return "";
    return rep.damaged.front().message;
  } catch (const Error& e) {
    return e.what();
  }
}

class StoreIntegrity : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fresh("integrity");
    WriterOptions opt;
    opt.chunk_points = 500;
    write_store(dir_, make_points(flip_plan().points, 42), kAll, opt);
    points_ = slurp(dir_ + "/points.bin");
    manifest_ = slurp(dir_ + "/manifest.bin");
  }
  void restore() {
    spit(dir_ + "/points.bin", points_);
    spit(dir_ + "/manifest.bin", manifest_);
  }
  std::string dir_;
  std::vector<uint8_t> points_, manifest_;
};

TEST_F(StoreIntegrity, EveryRandomBitFlipIsDetected) {
  ASSERT_EQ(read_everything(dir_), "");
  std::mt19937_64 rng(2024);
  const FlipPlan plan = flip_plan();
  uint64_t tried = 0, by_read = 0, by_verify = 0, chunk_local = 0;
  // Which chunk each byte of points.bin belongs to (-1: the header, or between chunks).
  std::vector<int64_t> chunk_at(points_.size(), -1);
  {
    StoreReader clean(dir_);
    for (uint64_t c = 0; c < clean.chunk_count(); ++c) {
      const ChunkInfo& ci = clean.chunk_info(c);
      ASSERT_LE(ci.offset + ci.compressed_size, points_.size());
      for (uint64_t b = ci.offset; b < ci.offset + ci.compressed_size; ++b) {
        ASSERT_EQ(chunk_at[b], -1) << "chunks " << chunk_at[b] << " and " << c << " overlap";
        chunk_at[b] = int64_t(c);
      }
    }
  }
  for (int file = 0; file < 2; ++file) {
    const std::string name = file == 0 ? "points.bin" : "manifest.bin";
    const std::vector<uint8_t>& orig = file == 0 ? points_ : manifest_;
    const uint64_t flips = plan.exhaustive ? uint64_t(orig.size()) * 8 : 600;
    const std::string path = dir_ + "/" + name;
    // One byte written in place and put back: a whole-file copy per flip would cost more
    // than the reads being tested on the long size.
    const int fd = ::open(path.c_str(), O_WRONLY | O_CLOEXEC);
    ASSERT_GE(fd, 0) << path;
    const auto put = [&](size_t at, uint8_t v) { ASSERT_EQ(::pwrite(fd, &v, 1, off_t(at)), 1); };
    for (uint64_t t = 0; t < flips; ++t) {
      const size_t at = plan.exhaustive ? size_t(t / 8) : size_t(rng() % orig.size());
      put(at, uint8_t(orig[at] ^ uint8_t(1u << (plan.exhaustive ? t % 8 : rng() % 8))));
      ++tried;
      const int64_t c = file == 0 ? chunk_at[at] : -1;
      const bool local = plan.chunk_local && c >= 0 && t % 1000 != 0;
      chunk_local += local;
      const std::string e1 = local ? read_one_chunk(dir_, uint64_t(c)) : read_everything(dir_);
      const std::string e2 = local ? verify_one_chunk(dir_, uint64_t(c)) : verify_everything(dir_);
      if (!e1.empty()) ++by_read;
      if (!e2.empty()) ++by_verify;
      ASSERT_FALSE(e1.empty()) << name << " byte " << at << " flip not detected by reads";
      ASSERT_FALSE(e2.empty()) << name << " byte " << at << " flip not detected by verify";
      EXPECT_NE(e1.find(name), std::string::npos) << e1;
      EXPECT_NE(e1.find("offset"), std::string::npos) << e1;
      if (file == 0 && at >= format::kPointsHeaderBytes) {
        EXPECT_NE(e1.find("chunk "), std::string::npos) << e1;
      }
      put(at, orig[at]);
    }
    ::close(fd);
  }
  std::printf(
      "[ metric ] bit flips (%s, points.bin %zu B, manifest.bin %zu B): %llu tried, "
      "%llu detected by reads, %llu by verify (%llu checked on their chunk alone)\n",
      plan.exhaustive ? "every bit" : "seeded", points_.size(), manifest_.size(),
      (unsigned long long)tried, (unsigned long long)by_read, (unsigned long long)by_verify,
      (unsigned long long)chunk_local);
  EXPECT_EQ(by_read, tried);
  EXPECT_EQ(by_verify, tried);
}

TEST_F(StoreIntegrity, EveryZeroedPageIsDetected) {
  int blocks = 0;
  for (int file = 0; file < 2; ++file) {
    const std::string name = file == 0 ? "points.bin" : "manifest.bin";
    const std::vector<uint8_t>& orig = file == 0 ? points_ : manifest_;
    for (size_t at = 0; at < orig.size(); at += 4096) {
      std::vector<uint8_t> bytes = orig;
      std::fill(bytes.begin() + long(at), bytes.begin() + long(std::min(at + 4096, bytes.size())),
                0);
      spit(dir_ + "/" + name, bytes);
      ++blocks;
      EXPECT_FALSE(read_everything(dir_).empty()) << name << " block at " << at;
      EXPECT_FALSE(verify_everything(dir_).empty()) << name << " block at " << at;
      spit(dir_ + "/" + name, orig);
    }
  }
  std::printf("[ metric ] zeroed 4 KiB blocks: %d, all detected\n", blocks);
}

TEST_F(StoreIntegrity, VerifyReportsEveryDamagedChunk) {
  StoreReader clean(dir_);
  std::vector<uint8_t> bytes = points_;
  for (uint64_t c : {1u, 3u, 5u}) bytes[clean.chunk_info(c).offset + 10] ^= 0x40;
  spit(dir_ + "/points.bin", bytes);
  StoreReader r(dir_);
  const VerifyReport rep = r.verify();
  ASSERT_EQ(rep.damaged.size(), 3u);
  uint64_t want[] = {1, 3, 5};
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(rep.damaged[i].chunk, want[i]);
    EXPECT_EQ(rep.damaged[i].offset, clean.chunk_info(want[i]).offset);
    EXPECT_NE(rep.damaged[i].file.find("points.bin"), std::string::npos);
    EXPECT_NE(rep.damaged[i].message.find("chunk " + std::to_string(want[i])), std::string::npos);
    EXPECT_NE(
        rep.damaged[i].message.find("offset " + std::to_string(clean.chunk_info(want[i]).offset)),
        std::string::npos)
        << rep.damaged[i].message;
  }
  EXPECT_NO_THROW(r.chunk(0));
  EXPECT_THROW(r.chunk(1), FormatError);
}

TEST_F(StoreIntegrity, EveryTruncationIsAClearError) {
  std::mt19937_64 rng(7);
  int tried = 0;
  for (int file = 0; file < 2; ++file) {
    const std::string name = file == 0 ? "points.bin" : "manifest.bin";
    const std::vector<uint8_t>& orig = file == 0 ? points_ : manifest_;
    for (int t = 0; t < 100; ++t) {
      // Evenly spread lengths plus the first bytes, where headers are.
      const size_t len = t < 20 ? size_t(t) : (orig.size() * size_t(t - 20)) / 80;
      ASSERT_LT(len, orig.size());
      spit(dir_ + "/" + name, std::vector<uint8_t>(orig.begin(), orig.begin() + long(len)));
      const std::string e = read_everything(dir_);
      ++tried;
      ASSERT_FALSE(e.empty()) << name << " truncated to " << len;
      EXPECT_NE(e.find(name), std::string::npos) << e;
      EXPECT_FALSE(verify_everything(dir_).empty());
      spit(dir_ + "/" + name, orig);
    }
  }
  std::printf("[ metric ] truncations: %d lengths, all refused\n", tried);
  // Extra bytes are refused too.
  std::vector<uint8_t> longer = points_;
  longer.push_back(0);
  spit(dir_ + "/points.bin", longer);
  EXPECT_NE(read_everything(dir_).find("trailing"), std::string::npos);
  restore();
  fs::remove(dir_ + "/points.bin");
  EXPECT_FALSE(read_everything(dir_).empty());
}

TEST_F(StoreIntegrity, SwappedChunksAreDetected) {
  StoreReader clean(dir_);
  const ChunkInfo a = clean.chunk_info(1), b = clean.chunk_info(2);
  // 1) The bytes of chunks 1 and 2 exchanged in points.bin, manifest untouched.
  std::vector<uint8_t> bytes = points_;
  std::vector<uint8_t> region;
  region.insert(region.end(), points_.begin() + long(b.offset),
                points_.begin() + long(b.offset + b.compressed_size));
  region.insert(region.end(), points_.begin() + long(a.offset),
                points_.begin() + long(a.offset + a.compressed_size));
  std::copy(region.begin(), region.end(), bytes.begin() + long(a.offset));
  spit(dir_ + "/points.bin", bytes);
  EXPECT_NE(read_everything(dir_).find("chunk 1"), std::string::npos) << read_everything(dir_);
  EXPECT_EQ(StoreReader(dir_).verify().damaged.size(), 2u);
  // 2) Also the manifest entries exchanged (with consistent offsets and a valid manifest
  //    checksum): only the chunk-id seed of the checksum can tell.
  format::Manifest m = format::parse_manifest(manifest_.data(), manifest_.size(), "m");
  std::swap(m.chunks[1], m.chunks[2]);
  m.chunks[1].offset = a.offset;
  m.chunks[2].offset = a.offset + b.compressed_size;
  spit(dir_ + "/manifest.bin", format::serialize_manifest(m));
  const std::string e = read_everything(dir_);
  EXPECT_NE(e.find("checksum mismatch"), std::string::npos) << e;
  EXPECT_EQ(StoreReader(dir_).verify().damaged.size(), 2u);
}

TEST_F(StoreIntegrity, ForeignChunkIsDetected) {
  // Another store of the same shape; its chunk 1 (bytes and manifest entry) transplanted.
  const std::string other = fresh("integrity_other");
  WriterOptions opt;
  opt.chunk_points = 500;
  write_store(other, make_points(3000, 43), kAll, opt);
  const auto other_points = slurp(other + "/points.bin");
  const auto other_manifest = slurp(other + "/manifest.bin");
  format::Manifest mine = format::parse_manifest(manifest_.data(), manifest_.size(), "m");
  const format::Manifest theirs =
      format::parse_manifest(other_manifest.data(), other_manifest.size(), "m");
  ASSERT_NE(mine.store_id, theirs.store_id);
  std::vector<uint8_t> bytes(points_.begin(), points_.begin() + format::kPointsHeaderBytes);
  for (size_t i = 0; i < mine.chunks.size(); ++i) {
    const bool foreign = i == 1;
    ChunkInfo c = foreign ? theirs.chunks[i] : mine.chunks[i];
    const auto& src = foreign ? other_points : points_;
    const uint64_t at = bytes.size();
    bytes.insert(bytes.end(), src.begin() + long(c.offset),
                 src.begin() + long(c.offset + c.compressed_size));
    c.offset = at;
    mine.chunks[i] = c;
  }
  mine.points_file_size = bytes.size();
  mine.bounds = Box3{};
  mine.raw_total = 0;
  for (const ChunkInfo& c : mine.chunks) {
    mine.bounds.add(c.bounds);
    mine.raw_total += c.raw_size;
  }
  spit(dir_ + "/points.bin", bytes);
  spit(dir_ + "/manifest.bin", format::serialize_manifest(mine));
  StoreReader r(dir_);  // the manifest itself is consistent
  EXPECT_NO_THROW(r.chunk(0));
  try {
    r.chunk(1);
    FAIL() << "foreign chunk accepted";
  } catch (const FormatError& e) {
    EXPECT_NE(std::string(e.what()).find("chunk 1 of 6"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("another store"), std::string::npos) << e.what();
  }
  const VerifyReport rep = r.verify();
  ASSERT_EQ(rep.damaged.size(), 1u);
  EXPECT_EQ(rep.damaged[0].chunk, 1u);
  // And a whole points.bin from the other store is refused at open (header store id).
  spit(dir_ + "/points.bin", other_points);
  spit(dir_ + "/manifest.bin", manifest_);
  EXPECT_FALSE(read_everything(dir_).empty());
}

TEST(StoreFaults, FailedWriteFsyncRenameLeavesNothing) {
  // ~6 MB of chunks: several writes happen in the background compression task.
  const auto pts = make_points(200000, 5);
  WriterOptions opt;
  opt.chunk_points = 10000;
  opt.batch_chunks = 2;
  // Count the calls of each kind one full write makes, then fail each of them in turn.
  fileio::disarm_faults();
  write_store(fresh("faults_dry"), pts, kAll, opt);
  const uint64_t counts[3] = {fileio::op_count(fileio::Op::Write),
                              fileio::op_count(fileio::Op::Fsync),
                              fileio::op_count(fileio::Op::Rename)};
  const fileio::Op ops[3] = {fileio::Op::Write, fileio::Op::Fsync, fileio::Op::Rename};
  const char* names[3] = {"write", "fsync", "rename"};
  int failures = 0;
  for (int o = 0; o < 3; ++o) {
    ASSERT_GT(counts[o], 0u);
    for (bool replace : {false, true}) {
      // Replacing a store renames the old one aside first: one more rename site.
      const uint64_t sites = counts[o] + (replace && ops[o] == fileio::Op::Rename ? 1 : 0);
      for (uint64_t nth = 1; nth <= sites; ++nth) {
        SCOPED_TRACE(std::string(names[o]) + " #" + std::to_string(nth) +
                     (replace ? " (replacing)" : ""));
        const std::string dir = fresh("faults");
        if (replace) write_store(dir, make_points(10, 1), kAll);
        WriterOptions o2 = opt;
        o2.replace_existing = replace;
        std::string temp;
        fileio::arm_fault(ops[o], nth, ENOSPC);
        try {
          StoreWriter w(dir, kAll, o2);
          temp = w.temp_dir();
          for (size_t i = 0; i < pts.size(); i += 30000)
            w.append(pts.data() + i, std::min<size_t>(30000, pts.size() - i));
          w.commit();
          ADD_FAILURE() << "no error";
        } catch (const IoError& e) {
          ++failures;
          EXPECT_EQ(e.error_number(), ENOSPC);
          EXPECT_NE(std::string(e.what()).find(dir), std::string::npos) << e.what();
        }
        fileio::disarm_faults();
        EXPECT_FALSE(fs::exists(temp)) << temp;
        if (replace) {
          EXPECT_EQ(StoreReader(dir).count(), 10u);  // the old store is intact
        } else {
          EXPECT_FALSE(fs::exists(dir));
        }
      }
    }
  }
  std::printf(
      "[ metric ] fault injection: %d failed writes/fsyncs/renames (%llu/%llu/%llu sites), "
      "all clean\n",
      failures, (unsigned long long)counts[0], (unsigned long long)counts[1],
      (unsigned long long)counts[2]);
}

// Run with --gtest_also_run_disabled_tests: throughput on 20 M generated points, with and
// without the byte shuffle.
TEST(StoreBenchmark, DISABLED_Throughput20M) {
  const size_t n = 20'000'000, batch = 1 << 20;
  const auto pts = make_scan(batch, 0.002);
  for (bool shuffle : {true, false}) {
    const std::string dir = fresh("bench");
    auto t0 = std::chrono::steady_clock::now();
    WriterOptions opt;
    opt.shuffle = shuffle;
    StoreWriter w(dir, kAttrNormal | kAttrColor, opt);
    for (size_t i = 0; i < n; i += batch) w.append(pts.data(), std::min(batch, n - i));
    const WriteSummary s = w.commit();
    auto t1 = std::chrono::steady_clock::now();
    StoreReader r(dir);
    double sum = 0;
    r.for_each_chunk([&](const ChunkView& v) { sum += v.points[v.size - 1].p[0]; });
    auto t2 = std::chrono::steady_clock::now();
    const double tw = std::chrono::duration<double>(t1 - t0).count();
    const double tr = std::chrono::duration<double>(t2 - t1).count();
    std::printf(
        "[ metric ] shuffle %d: append+commit %.1f M points/s (%.2f s), ratio %.2f; "
        "sequential read %.1f M points/s (%.2f s) [%g]\n",
        int(shuffle), n / tw / 1e6, tw, double(s.raw_bytes) / s.compressed_bytes, n / tr / 1e6, tr,
        sum);
    fs::remove_all(dir);
  }
}
