// Tests of the patch record file: bit-exact round trips of random records, the writer's
// ordering rules, determinism, atomic commit under injected faults, and that every kind of
// damage (random bit flips, truncation, moved records, crafted length fields) is a clear
// FormatError naming the file, the record and the offset. Also measures the size of a
// typical record and the time to read one.
#include <gtest/gtest.h>
#include <lz4.h>
#include <tbb/parallel_for.h>
#include <time.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <random>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/layout/patch_records.hpp"
#include "process_temp_dir.hpp"

namespace fs = std::filesystem;
using namespace specstream;
using namespace specstream::layout;

namespace {

std::string temp_root() {
  // Memory-backed when possible: the damage tests rewrite a file many times.
  static const specstream::test_support::ProcessTempDir root("specstream_records_test_");
  return root.path();
}

std::string fresh_dir(const std::string& name) {
  const std::string d = temp_root() + "/" + name;
  fs::remove_all(d);
  fs::create_directories(d);
  return d;
}

std::vector<uint8_t> read_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::vector<uint8_t>(std::istreambuf_iterator<char>(f), {});
}

void write_bytes(const std::string& path, const std::vector<uint8_t>& b, size_t n = SIZE_MAX) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(reinterpret_cast<const char*>(b.data()), std::streamsize(std::min(n, b.size())));
}

template <class T>
T get(const std::vector<uint8_t>& v, size_t at) {
  T x;
  std::memcpy(&x, v.data() + at, sizeof x);
  return x;
}
template <class T>
void put(std::vector<uint8_t>& v, size_t at, T x) {
  std::memcpy(v.data() + at, &x, sizeof x);
}

// Any bit pattern at all, often the awkward ones: NaN payloads, -0, infinities, subnormals.
double wild_double(std::mt19937_64& rng) {
  switch (rng() % 8) {
    case 0:
      return std::bit_cast<double>(rng());
    case 1:
      return -0.0;
    case 2:
      return std::numeric_limits<double>::infinity();
    case 3:
      return std::numeric_limits<double>::denorm_min();
    default:
      return std::uniform_real_distribution<double>(-1e6, 1e6)(rng);
  }
}

void random_grid(std::mt19937_64& rng, sda::HeightGrid& g, int nu, int nv) {
  g.nu = nu, g.nv = nv;
  const double u0 = wild_double(rng), v0 = wild_double(rng), du = wild_double(rng);
  g.set_cells(u0, v0, du, wild_double(rng));
  g.h.resize(size_t(nu) * size_t(nv));
  const bool raw_bits = rng() % 3 == 0;
  for (float& f : g.h)
    f = raw_bits ? std::bit_cast<float>(uint32_t(rng()))
                 : float(std::sin(double(rng() % 1000) * 0.01));
}

PatchRecord random_record(std::mt19937_64& rng, uint32_t id) {
  PatchRecord r;
  r.id = id;
  for (Eigen::Vector3d* v :
       {&r.frame.origin, &r.frame.axis_u, &r.frame.axis_v, &r.frame.axis_n, &r.cone.axis})
    for (int k = 0; k < 3; ++k) (*v)[k] = wild_double(rng);
  r.interior = {wild_double(rng), wild_double(rng), wild_double(rng), wild_double(rng)};
  r.extended = {wild_double(rng), wild_double(rng), wild_double(rng), wild_double(rng)};
  r.spacing = wild_double(rng);
  r.cone.half_angle = wild_double(rng);
  r.sda_rms = wild_double(rng);
  static const int sides[] = {0, 1, 2, 3, 17, 60};
  auto side = [&] { return sides[rng() % 6]; };
  const int gu = side(), gv = gu == 0 ? 0 : std::max(1, side());
  random_grid(rng, r.grid, gu, gv);
  const int wu = side(), wv = wu == 0 ? 0 : std::max(1, side());
  random_grid(rng, r.weight, wu, wv);
  uint64_t at = rng() % 3 == 0 ? (rng() >> 1) : rng() % 100000;  // sometimes near 2^63
  for (size_t i = 0, n = rng() % 6; i < n; ++i) {
    at += rng() % 4 == 0 ? 0 : rng() % 1000;  // touching ranges too
    const uint32_t c = rng() % 5 == 0 ? uint32_t(rng()) : uint32_t(rng() % 500);
    r.interior_ranges.push_back({at, c});
    at += c;
  }
  uint64_t o = rng() % 7 == 0 ? std::numeric_limits<uint64_t>::max() - 5000 : rng() % 1000000;
  for (size_t i = 0, n = rng() % 4 == 0 ? 0 : rng() % 3000; i < n; ++i) {
    r.overlap_ids.push_back(o);
    const uint64_t step = 1 + (rng() % 10 == 0 ? rng() % 100000 : 0);
    if (o > std::numeric_limits<uint64_t>::max() - step) break;  // up to the largest id
    o += step;
  }
  uint64_t nb = rng() % 10 == 0 ? 0xFFFFFFF0u : rng() % 1000;
  for (size_t i = 0, n = rng() % 20; i < n && nb <= 0xFFFFFFFFu; ++i) {
    r.neighbours.push_back(uint32_t(nb));
    nb += 1 + rng() % 50;
  }
  return r;
}

std::vector<PatchRecord> random_records(uint64_t seed, uint32_t n) {
  std::mt19937_64 rng(seed);
  std::vector<PatchRecord> out;
  for (uint32_t i = 0; i < n; ++i) out.push_back(random_record(rng, i));
  return out;
}

void write_file(const std::string& path, const std::vector<PatchRecord>& recs,
                uint64_t file_id = 7) {
  PatchRecordWriter w(path, file_id);
  for (const PatchRecord& r : recs) w.append(r);
  w.commit();
}

// A typical patch of a scan: ~3000 interior points in a few BSP ranges, a 60x60 SDA grid of a
// smooth surface with sensor noise in the low mantissa bits, a 48x48 blending weight (1 in the
// interior, smooth ramps in the overlap), 2000 overlap ids in runs with gaps (they are near the
// patch in BSP order), a dozen neighbours.
PatchRecord typical_record(uint32_t id, std::mt19937_64& rng) {
  PatchRecord r;
  r.id = id;
  r.frame.origin = {12.5 + id, -3.25, 100.0};
  r.interior = {0, 0, 0.6, 0.5};
  r.extended = sda::grow_box(r.interior, 0.1);
  r.spacing = 0.01;
  r.cone.half_angle = 0.4;
  r.sda_rms = 0.0012;
  std::normal_distribution<double> noise(0, 1e-3);
  r.grid.set_geometry(r.extended, {60, 60});
  for (int j = 0; j < 60; ++j)
    for (int i = 0; i < 60; ++i)
      r.grid.at(i, j) = float(0.05 * std::sin(0.1 * i) * std::cos(0.13 * j) + noise(rng));
  r.weight.set_geometry(r.extended, {48, 48});
  auto ramp = [](int i, int n) {
    const double t = std::min(1.0, std::min(i + 0.5, n - i - 0.5) / (0.1 * n));
    return t * t * (3 - 2 * t);
  };
  for (int j = 0; j < 48; ++j)
    for (int i = 0; i < 48; ++i) r.weight.at(i, j) = float(ramp(i, 48) * ramp(j, 48));
  uint64_t at = 1000000 + uint64_t(id) * 5000;
  for (uint32_t c : {1400u, 900u, 700u}) {
    r.interior_ranges.push_back({at, c});
    at += c + 20000;
  }
  uint64_t o = 990000 + uint64_t(id) * 5000;
  for (int i = 0; i < 2000; ++i) {
    r.overlap_ids.push_back(o);
    o += (i % 250 == 249) ? 3000 + rng() % 5000 : 1 + rng() % 3;
  }
  for (uint32_t k = 0; k < 12; ++k) r.neighbours.push_back(id + k + 1);
  return r;
}

// Rewrites a valid file after changing the decoded bytes of record `id` with `mutate`, with all
// checksums made consistent again: the damage then reaches the record decoder.
void rewrite_record(const std::string& path, uint32_t id,
                    const std::function<void(std::vector<uint8_t>&)>& mutate) {
  const std::vector<uint8_t> f = read_bytes(path);
  const uint64_t file_id = get<uint64_t>(f, 16), n = get<uint64_t>(f, 24);
  const uint64_t index_offset = get<uint64_t>(f, 32);
  std::vector<uint8_t> out(f.begin(), f.begin() + 64), index;
  for (uint64_t i = 0; i < n; ++i) {
    const size_t e = index_offset + 32 * i;
    const uint64_t off = get<uint64_t>(f, e);
    uint32_t c = get<uint32_t>(f, e + 8), rs = get<uint32_t>(f, e + 12);
    std::vector<uint8_t> comp(f.begin() + off, f.begin() + off + c);
    if (i == id) {
      std::vector<uint8_t> raw(rs);
      ASSERT_EQ(LZ4_decompress_safe(reinterpret_cast<const char*>(comp.data()),
                                    reinterpret_cast<char*>(raw.data()), int(c), int(rs)),
                int(rs));
      mutate(raw);
      rs = uint32_t(raw.size());
      comp.resize(size_t(LZ4_compressBound(int(rs))));
      c = uint32_t(LZ4_compress_default(reinterpret_cast<const char*>(raw.data()),
                                        reinterpret_cast<char*>(comp.data()), int(rs),
                                        int(comp.size())));
      comp.resize(c);
    }
    std::vector<uint8_t> ent(32);
    put<uint64_t>(ent, 0, out.size());
    put<uint32_t>(ent, 8, c);
    put<uint32_t>(ent, 12, rs);
    put<uint64_t>(ent, 16, xxh64(comp.data(), c, record_seed(file_id, uint32_t(i))));
    put<uint64_t>(ent, 24, get<uint64_t>(f, e + 24));
    index.insert(index.end(), ent.begin(), ent.end());
    out.insert(out.end(), comp.begin(), comp.end());
  }
  put<uint64_t>(out, 32, out.size());
  out.insert(out.end(), index.begin(), index.end());
  put<uint64_t>(out, 48, xxh64(index.data(), index.size(), file_id));
  put<uint64_t>(out, 56, xxh64(out.data(), 56, 0));
  write_bytes(path, out);
}

std::string error_of(const std::function<void()>& fn) {
  try {
    fn();
  } catch (const FormatError& e) {
    return e.what();
  }
  return "";
}

}  // namespace

TEST(PatchRecords, RoundTripIsBitExact) {
  const std::string path = fresh_dir("roundtrip") + "/p.rec";
  const auto recs = random_records(1, 300);
  write_file(path, recs);
  PatchRecordReader r(path);
  ASSERT_EQ(r.count(), 300u);
  EXPECT_EQ(r.file_id(), 7u);
  // Random order, into one reused record (capacity from a larger record must not leak data).
  std::vector<uint32_t> order(300);
  for (uint32_t i = 0; i < 300; ++i) order[i] = (i * 127) % 300;
  PatchRecord out;
  size_t empty_overlaps = 0, tiny_grids = 0;
  for (uint32_t id : order) {
    r.read(id, out);
    ASSERT_TRUE(identical(out, recs[id])) << "record " << id;
    EXPECT_EQ(r.interior_count(id), recs[id].interior_count());
    EXPECT_TRUE(identical(r.read(id), recs[id]));
    empty_overlaps += recs[id].overlap_ids.empty();
    tiny_grids += recs[id].grid.nu <= 2 && recs[id].grid.nu > 0;
  }
  // The sample covers the edge cases it claims to.
  EXPECT_GT(empty_overlaps, 20u);
  EXPECT_GT(tiny_grids, 20u);
  EXPECT_TRUE(r.verify().empty());
  // identical() is not vacuous: one flipped float bit is seen.
  PatchRecord changed = recs[5];
  changed.weight.h.empty() ? changed.sda_rms = -changed.sda_rms + 1 : changed.weight.h[0] += 1;
  EXPECT_FALSE(identical(changed, recs[5]));
}

TEST(PatchRecords, EmptyFileAndDefaultRecord) {
  const std::string dir = fresh_dir("empty");
  write_file(dir + "/none.rec", {});
  PatchRecordReader none(dir + "/none.rec");
  EXPECT_EQ(none.count(), 0u);
  EXPECT_EQ(none.file_bytes(), 64u);
  EXPECT_TRUE(none.verify().empty());
  EXPECT_THROW(none.read(0), Error);

  write_file(dir + "/one.rec", {PatchRecord{}});
  PatchRecordReader one(dir + "/one.rec");
  ASSERT_EQ(one.count(), 1u);
  EXPECT_TRUE(identical(one.read(0), PatchRecord{}));
  EXPECT_THROW(one.read(1), Error);
}

TEST(PatchRecords, WriterRejectsBadRecords) {
  const std::string path = fresh_dir("reject") + "/p.rec";
  PatchRecordWriter w(path);
  PatchRecord r;
  r.id = 1;
  EXPECT_THROW(w.append(r), Error);  // id 0 expected
  r.id = 0;
  r.interior_ranges = {{10, 5}, {12, 3}};  // overlapping ranges
  EXPECT_THROW(w.append(r), Error);
  r.interior_ranges = {{10, 5}, {15, 3}};  // touching is fine
  r.overlap_ids = {4, 4};
  EXPECT_THROW(w.append(r), Error);
  r.overlap_ids = {4, 5};
  r.neighbours = {9, 3};
  EXPECT_THROW(w.append(r), Error);
  r.neighbours = {3, 9};
  r.grid.nu = 3, r.grid.nv = 3, r.grid.h.resize(8);  // h does not match nu * nv
  EXPECT_THROW(w.append(r), Error);
  r.grid.h.resize(9);
  EXPECT_EQ(w.count(), 0u);
  w.append(r);                       // the rejected attempts left nothing behind
  EXPECT_THROW(w.append(r), Error);  // id 0 again
  r.id = 1;
  w.append(r);
  w.commit();
  PatchRecordReader rd(path);
  ASSERT_EQ(rd.count(), 2u);
  EXPECT_EQ(rd.interior_count(1), 8u);
  EXPECT_TRUE(identical(rd.read(1), r));
}

TEST(PatchRecords, DeterministicBytes) {
  const std::string dir = fresh_dir("determinism");
  const auto recs = random_records(2, 60);
  write_file(dir + "/a.rec", recs, 11);
  write_file(dir + "/b.rec", recs, 11);
  write_file(dir + "/c.rec", recs, 12);
  const auto a = read_bytes(dir + "/a.rec");
  EXPECT_EQ(a, read_bytes(dir + "/b.rec"));
  EXPECT_NE(a, read_bytes(dir + "/c.rec"));  // the file id moves every checksum
  EXPECT_EQ(a.size(), read_bytes(dir + "/c.rec").size());
}

TEST(PatchRecords, UncommittedWriterLeavesNothing) {
  const std::string dir = fresh_dir("uncommitted");
  {
    PatchRecordWriter w(dir + "/p.rec");
    for (const auto& r : random_records(3, 10)) w.append(r);
  }
  EXPECT_TRUE(fs::is_empty(dir));
}

TEST(PatchRecords, InjectedFaultsLeaveNothing) {
  const std::string dir = fresh_dir("faults");
  const std::string path = dir + "/p.rec";
  // Enough bytes for several buffer flushes (the file writer buffers 1 MiB).
  std::mt19937_64 rng(4);
  std::vector<PatchRecord> recs;
  for (uint32_t i = 0; i < 120; ++i) recs.push_back(typical_record(i, rng));
  // An older file under the final name must survive every failed rewrite.
  write_file(path, {PatchRecord{}});
  const auto old_bytes = read_bytes(path);

  fileio::disarm_faults();
  write_file(dir + "/count.rec", recs);
  const uint64_t writes = fileio::op_count(fileio::Op::Write);
  fs::remove(dir + "/count.rec");
  ASSERT_GE(writes, 3u);

  struct Case {
    fileio::Op op;
    uint64_t nth;
  };
  std::vector<Case> cases = {{fileio::Op::Fsync, 1}, {fileio::Op::Rename, 1}};
  for (uint64_t n = 1; n <= writes; ++n) cases.push_back({fileio::Op::Write, n});
  for (const Case& c : cases) {
    fileio::arm_fault(c.op, c.nth, ENOSPC);
    std::string what;
    try {
      write_file(path, recs);
    } catch (const IoError& e) {
      what = e.what();
    }
    fileio::disarm_faults();
    EXPECT_NE(what.find(path), std::string::npos)
        << "op " << int(c.op) << " #" << c.nth << ": " << what;
    EXPECT_EQ(read_bytes(path), old_bytes);
    size_t files = 0;
    for (const auto& e : fs::directory_iterator(dir)) files += e.is_regular_file();
    EXPECT_EQ(files, 1u) << "a temporary was left after a failed op " << int(c.op);
  }
  write_file(path, recs);  // and without a fault it works
  EXPECT_EQ(PatchRecordReader(path).count(), 120u);
}

TEST(PatchRecords, EveryBitFlipIsDetected) {
  const std::string dir = fresh_dir("flips");
  const std::string good = dir + "/good.rec", bad = dir + "/bad.rec";
  write_file(good, random_records(5, 12));
  const auto bytes = read_bytes(good);
  const uint64_t index_offset = get<uint64_t>(bytes, 32);
  std::mt19937_64 rng(6);
  int flips = 0, at_open = 0, at_read = 0;
  auto flip_at = [&](size_t pos, int bit) {
    auto b = bytes;
    b[pos] ^= uint8_t(1u << bit);
    write_bytes(bad, b);
    ++flips;
    std::string what;
    try {
      PatchRecordReader r(bad);
      const auto damage = r.verify();
      ASSERT_EQ(damage.size(), 1u) << "flip at byte " << pos << " went unnoticed";
      ASSERT_LT(pos, index_offset);
      // The damaged record is the one holding the byte, and the report says so.
      const uint32_t id = damage[0].record;
      ASSERT_LE(damage[0].offset, pos);
      ASSERT_LT(pos, damage[0].offset + r.record_bytes(id));
      EXPECT_NE(damage[0].message.find("patch record " + std::to_string(id)), std::string::npos);
      EXPECT_NE(damage[0].message.find(bad), std::string::npos);
      EXPECT_NE(damage[0].message.find("offset " + std::to_string(damage[0].offset)),
                std::string::npos);
      EXPECT_NE(error_of([&] { r.read(id); }), "");
      ++at_read;
    } catch (const FormatError& e) {
      EXPECT_NE(std::string(e.what()).find(bad), std::string::npos);
      EXPECT_NE(std::string(e.what()).find("offset"), std::string::npos);
      ++at_open;
    }
  };
  // Every bit of the header, the first and last record bytes and the index; then random ones.
  for (size_t pos = 0; pos < 64; ++pos) flip_at(pos, int(pos % 8));
  for (size_t pos = index_offset; pos < bytes.size(); ++pos) flip_at(pos, int(rng() % 8));
  for (int k = 0; k < 1200; ++k) flip_at(64 + rng() % (index_offset - 64), int(rng() % 8));
  EXPECT_GE(flips, 1000);
  EXPECT_EQ(at_open + at_read, flips);
  EXPECT_GE(at_read, 1200);
  std::cout << "[ flips ] " << flips << " single-bit flips in a " << bytes.size()
            << "-byte file: " << at_open << " refused at open, " << at_read
            << " found by verify()/read()\n";
}

TEST(PatchRecords, TruncationAndTrailingBytes) {
  const std::string dir = fresh_dir("truncate");
  const std::string good = dir + "/good.rec", bad = dir + "/bad.rec";
  write_file(good, random_records(7, 8));
  const auto bytes = read_bytes(good);
  std::vector<size_t> lengths = {
      0, 1, 8, 63, 64, 65, bytes.size() / 2, bytes.size() - 32, bytes.size() - 1};
  for (size_t n : lengths) {
    write_bytes(bad, bytes, n);
    const std::string what = error_of([&] { PatchRecordReader r(bad); });
    EXPECT_NE(what.find(bad), std::string::npos) << "length " << n << ": " << what;
    EXPECT_NE(what.find(n < 64 ? "too short" : "truncated"), std::string::npos) << what;
  }
  auto longer = bytes;
  longer.push_back(0);
  write_bytes(bad, longer);
  EXPECT_NE(error_of([&] { PatchRecordReader r(bad); }).find("trailing"), std::string::npos);
  EXPECT_THROW(PatchRecordReader(dir + "/missing.rec"), IoError);
}

TEST(PatchRecords, MovedRecordsFailTheirChecksum) {
  // Swap records 1 and 2 together with their index entries and re-seal the index and header:
  // only the per-record seed can notice. Also splice a record of another file (other file id).
  const std::string dir = fresh_dir("moved");
  const std::string path = dir + "/p.rec";
  write_file(path, random_records(8, 4));
  auto f = read_bytes(path);
  const uint64_t io = get<uint64_t>(f, 32);
  const uint64_t o1 = get<uint64_t>(f, io + 32), c1 = get<uint32_t>(f, io + 40);
  const uint64_t c2 = get<uint32_t>(f, io + 72);
  std::vector<uint8_t> r1(f.begin() + o1, f.begin() + o1 + c1);
  std::vector<uint8_t> r2(f.begin() + o1 + c1, f.begin() + o1 + c1 + c2);
  std::vector<uint8_t> g(f.begin(), f.begin() + o1);
  g.insert(g.end(), r2.begin(), r2.end());
  g.insert(g.end(), r1.begin(), r1.end());
  g.insert(g.end(), f.begin() + o1 + c1 + c2, f.end());
  std::vector<uint8_t> e1(f.begin() + io + 32, f.begin() + io + 64);
  std::vector<uint8_t> e2(f.begin() + io + 64, f.begin() + io + 96);
  std::copy(e2.begin(), e2.end(), g.begin() + io + 32);
  std::copy(e1.begin(), e1.end(), g.begin() + io + 64);
  put<uint64_t>(g, io + 32, o1);
  put<uint64_t>(g, io + 64, o1 + c2);
  put<uint64_t>(g, 48, xxh64(g.data() + io, g.size() - io, get<uint64_t>(g, 16)));
  put<uint64_t>(g, 56, xxh64(g.data(), 56, 0));
  write_bytes(path, g);
  PatchRecordReader r(path);
  const auto damage = r.verify();
  ASSERT_EQ(damage.size(), 2u);
  EXPECT_EQ(damage[0].record, 1u);
  EXPECT_EQ(damage[1].record, 2u);
  EXPECT_NE(damage[0].message.find("checksum mismatch"), std::string::npos);
  EXPECT_TRUE(identical(r.read(3), random_records(8, 4)[3]));
}

TEST(PatchRecords, CraftedLengthsNeverAllocate) {
  // Records re-sealed with consistent checksums but absurd length fields: each must be a
  // FormatError naming the record, found before any allocation from the bad field (under ASan a
  // multi-GiB allocation would fail the run).
  const std::string dir = fresh_dir("crafted");
  std::mt19937_64 rng(9);
  const PatchRecord base = typical_record(0, rng);
  struct Case {
    const char* name;
    std::function<void(std::vector<uint8_t>&)> mutate;
    const char* expect;
  };
  auto set32 = [](size_t at, uint32_t v) {
    return [=](std::vector<uint8_t>& raw) { put<uint32_t>(raw, at, v); };
  };
  auto set64 = [](size_t at, uint64_t v) {
    return [=](std::vector<uint8_t>& raw) { put<uint64_t>(raw, at, v); };
  };
  const std::vector<Case> cases = {
      {"grid side 2^16 x 2^16", [&](auto& raw) { set32(216, 65536)(raw), set32(220, 65536)(raw); },
       "do not add up"},
      {"grid side beyond the limit", set32(216, 0xFFFFFFFFu), "exceeds"},
      {"weight 1 x 2^16", set32(260, 65536), "do not add up"},
      {"range count 2^31", set32(296, 0x80000000u), "count exceeds"},
      {"range bytes 2^32-1", set32(300, 0xFFFFFFFFu), "do not add up"},
      {"neighbour count huge", set32(304, 0xFFFFFFFFu), "count exceeds"},
      {"overlap count 2^62", set64(312, uint64_t(1) << 62), "count exceeds"},
      {"overlap bytes 2^64-1", set64(320, ~uint64_t(0)), "do not add up"},
      {"overlap bytes shifted",
       [&](auto& raw) {
         put<uint64_t>(raw, 320, get<uint64_t>(raw, 320) - 1);
         put<uint32_t>(raw, 308, get<uint32_t>(raw, 308) + 1);
       },
       "not a valid varint"},
      {"record id", set32(0, 5), "holds record id 5"},
      {"flags", set32(4, 1), "unknown flags"},
      {"non-canonical varint",
       [&](auto& raw) {
         // The last neighbour varint (one byte) becomes 0x80 0x00 (one extra byte).
         raw.back() |= 0x80;
         raw.push_back(0);
         put<uint32_t>(raw, 308, get<uint32_t>(raw, 308) + 1);
       },
       "not a valid varint"},
      {"truncated record", [&](auto& raw) { raw.resize(100); }, "impossible"},
  };
  for (const Case& c : cases) {
    const std::string path = dir + "/p.rec";
    write_file(path, {base, typical_record(1, rng)});
    rewrite_record(path, 0, c.mutate);
    std::string what;
    try {
      PatchRecordReader r(path);
      EXPECT_EQ(r.read(1).grid.h.size(), 3600u);  // the neighbouring record is intact
      what = error_of([&] { r.read(0); });
      EXPECT_EQ(r.verify().size(), 1u) << c.name;
    } catch (const FormatError& e) {
      what = e.what();  // e.g. a raw size the index cannot hold
    }
    EXPECT_NE(what.find(c.expect), std::string::npos) << c.name << ": " << what;
    EXPECT_NE(what.find(path), std::string::npos) << c.name;
  }
  // The rewriting helper itself preserves a valid record.
  const std::string path = dir + "/p.rec";
  write_file(path, {base});
  rewrite_record(path, 0, [](std::vector<uint8_t>&) {});
  EXPECT_TRUE(identical(PatchRecordReader(path).read(0), base));
}

TEST(PatchRecords, ConcurrentReadsAgree) {
  const std::string path = fresh_dir("concurrent") + "/p.rec";
  const auto recs = random_records(10, 200);
  write_file(path, recs);
  PatchRecordReader r(path);
  std::atomic<int> bad{0};
  tbb::parallel_for(0, 2000, [&](int k) {
    const uint32_t id = uint32_t((k * 7919) % 200);
    thread_local PatchRecord out;
    r.read(id, out);
    if (!identical(out, recs[id])) ++bad;
  });
  EXPECT_EQ(bad.load(), 0);
}

TEST(PatchRecords, TypicalRecordSizeAndReadTime) {
  const std::string path = fresh_dir("typical") + "/p.rec";
  constexpr uint32_t kN = 200;
  std::mt19937_64 rng(11);
  std::vector<PatchRecord> recs;
  for (uint32_t i = 0; i < kN; ++i) recs.push_back(typical_record(i, rng));
  write_file(path, recs);
  PatchRecordReader r(path);
  const double per_patch = double(r.file_bytes()) / kN;
  const double raw_per_patch = double(r.record_raw_bytes(0));
  // The points a record describes (interior + overlap), as a store holds them (24 bytes with
  // normals, uncompressed) and as Points in memory.
  const double points = 3000 + 2000;
  const double store_raw = points * 24, in_memory = points * sizeof(specstream::Point);
  // Naive encoding: 8-byte ids, 4-byte floats, 16-byte ranges, 4-byte neighbours.
  const double naive = 328 + 4.0 * (3600 + 2304) + 8 * 2000 + 16 * 3 + 4 * 12;

  PatchRecord out;
  const int reps = 2000;
  // Wall time and this thread's CPU time (the machine may be shared; CPU time is the cost).
  auto cpu_us = [] {
    timespec ts{};
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return ts.tv_sec * 1e6 + ts.tv_nsec * 1e-3;
  };
  const double c0 = cpu_us();
  const auto t0 = std::chrono::steady_clock::now();
  for (int k = 0; k < reps; ++k) r.read(uint32_t(k % kN), out);
  const double us =
      std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t0).count() /
      reps;
  const double cpu = (cpu_us() - c0) / reps;
  ASSERT_TRUE(identical(out, recs[(reps - 1) % kN]));
  std::cout << "[ typical ] 3000 interior pts, 60x60 grid, 48x48 weight, 2000 overlap ids, "
               "12 neighbours\n"
            << "[ typical ] record: " << per_patch << " B/patch in the file (decoded "
            << raw_per_patch << " B, naive " << naive << " B, ratio " << naive / per_patch << ")\n"
            << "[ typical ] file / raw points described: " << per_patch / store_raw
            << " of 24-byte store points, " << per_patch / in_memory << " of "
            << sizeof(specstream::Point) << "-byte Points\n"
            << "[ typical ] read(): " << us << " us wall, " << cpu << " us CPU per record ("
            << per_patch / cpu << " MB/s compressed, " << raw_per_patch / cpu << " MB/s decoded)\n";
  RecordProperty("bytes_per_patch", std::to_string(per_patch));
  RecordProperty("read_us", std::to_string(us));
  RecordProperty("read_cpu_us", std::to_string(cpu));
  // Overlap ids in runs cost ~1 byte each instead of 8; the record is far smaller than the points.
  EXPECT_LT(raw_per_patch, naive - 5 * 2000);
  EXPECT_LT(per_patch, 0.9 * naive);
  EXPECT_LT(per_patch / store_raw, 0.25);
}

TEST(PatchRecords, LargeRecordRoundTrips) {
  // Far beyond a typical patch: a 1500 x 1500 grid (9 MB of floats) and 2 million overlap ids
  // with gaps of many varint lengths, between two small records.
  const std::string path = fresh_dir("large") + "/p.rec";
  std::mt19937_64 rng(12);
  std::vector<PatchRecord> recs = random_records(13, 3);
  PatchRecord& big = recs[1];
  random_grid(rng, big.grid, 1500, 1500);
  big.overlap_ids.clear();
  uint64_t o = 0;
  for (int i = 0; i < 2000000; ++i) {
    big.overlap_ids.push_back(o);
    o += 1 + (rng() >> (20 + rng() % 44));  // gaps of 1 to 2^44: every varint length up to 7
  }
  write_file(path, recs);
  PatchRecordReader r(path);
  PatchRecord out;
  for (uint32_t id : {1u, 0u, 2u, 1u}) {
    r.read(id, out);
    ASSERT_TRUE(identical(out, recs[id])) << id;
  }
  EXPECT_GT(r.record_raw_bytes(1), 9000000u);
  EXPECT_TRUE(r.verify().empty());
}
