// Patch record file: serialisation, writer and reader (docs/patch-record-format.md).
#include "specstream/layout/patch_records.hpp"

#include <fcntl.h>
#include <lz4.h>
#include <unistd.h>

#include <bit>
#include <cstdio>
#include <cstring>
#include <limits>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/memory.hpp"

namespace specstream::layout {

static_assert(std::endian::native == std::endian::little,
              "the record format is little-endian; this build writes host order");

namespace {

constexpr uint8_t kMagic[8] = {0x89, 'S', 'S', 'R', '\r', '\n', 0x1A, '\n'};
constexpr uint32_t kHeaderBytes = 64;
constexpr uint32_t kEntryBytes = 32;
constexpr uint32_t kFixedBytes = 328;  // fixed part of a decoded record
constexpr uint32_t kGridHeaderBytes = 40;

template <class T>
void put(uint8_t* p, T v) {
  std::memcpy(p, &v, sizeof(T));
}
template <class T>
T get(const uint8_t* p) {
  T v;
  std::memcpy(&v, p, sizeof(T));
  return v;
}

std::string hex(uint64_t v) {
  char buf[24];
  std::snprintf(buf, sizeof buf, "0x%016llx", static_cast<unsigned long long>(v));
  return buf;
}

// ---- varints (unsigned LEB128, canonical) ------------------------------------------------
inline uint8_t* put_varint(uint8_t* p, uint64_t v) {
  while (v >= 0x80) {
    *p++ = uint8_t(v | 0x80);
    v >>= 7;
  }
  *p++ = uint8_t(v);
  return p;
}

// Returns false on a truncated, over-long (> 10 bytes, or > 64 bits) or non-canonical varint.
inline bool get_varint(const uint8_t*& p, const uint8_t* end, uint64_t& v) {
  uint64_t x = 0;
  for (int shift = 0; shift < 64; shift += 7) {
    if (p == end) return false;
    const uint8_t b = *p++;
    if (shift == 63 && b > 1) return false;
    x |= uint64_t(b & 0x7F) << shift;
    if (!(b & 0x80)) {
      if (b == 0 && shift > 0) return false;  // a trailing zero group: not the shortest form
      v = x;
      return true;
    }
  }
  return false;
}

// ---- the fixed part ----------------------------------------------------------------------
void put_vec3(uint8_t*& p, const Eigen::Vector3d& v) {
  for (int k = 0; k < 3; ++k, p += 8) put<double>(p, v[k]);
}
void get_vec3(const uint8_t*& p, Eigen::Vector3d& v) {
  for (int k = 0; k < 3; ++k, p += 8) v[k] = get<double>(p);
}
void put_rect(uint8_t*& p, const sda::Rect2& r) {
  put<double>(p, r.u0), put<double>(p + 8, r.v0), put<double>(p + 16, r.u1);
  put<double>(p + 24, r.v1);
  p += 32;
}
void get_rect(const uint8_t*& p, sda::Rect2& r) {
  r.u0 = get<double>(p), r.v0 = get<double>(p + 8), r.u1 = get<double>(p + 16);
  r.v1 = get<double>(p + 24);
  p += 32;
}
void put_grid_header(uint8_t*& p, const sda::HeightGrid& g) {
  put<uint32_t>(p, uint32_t(g.nu)), put<uint32_t>(p + 4, uint32_t(g.nv));
  put<double>(p + 8, g.u0), put<double>(p + 16, g.v0), put<double>(p + 24, g.du);
  put<double>(p + 32, g.dv);
  p += kGridHeaderBytes;
}

struct Layout {  // sizes of the variable sections of one record
  uint64_t grid_values = 0, weight_values = 0;
  uint32_t range_count = 0, range_bytes = 0, neighbour_count = 0, neighbour_bytes = 0;
  uint64_t overlap_count = 0, overlap_bytes = 0;
};

[[noreturn]] void bad_record(const std::string& path, uint32_t id, const std::string& what) {
  throw Error("patch record writer '" + path + "': record " + std::to_string(id) + ": " + what);
}

void check_grid(const std::string& path, uint32_t id, const char* name, const sda::HeightGrid& g) {
  if (g.nu < 0 || g.nv < 0 || g.nu > kMaxGridSide || g.nv > kMaxGridSide)
    bad_record(path, id,
               std::string(name) + " size " + std::to_string(g.nu) + " x " + std::to_string(g.nv) +
                   " is outside 0 .. " + std::to_string(kMaxGridSide));
  if (g.h.size() != g.size())
    bad_record(path, id,
               std::string(name) + " holds " + std::to_string(g.h.size()) + " values for a " +
                   std::to_string(g.nu) + " x " + std::to_string(g.nv) + " grid");
}

// Serialises `r` into `raw` (resized). Validates the ordering rules the format relies on.
void encode_record(const PatchRecord& r, const std::string& path, std::vector<uint8_t>& raw) {
  check_grid(path, r.id, "grid", r.grid);
  check_grid(path, r.id, "weight", r.weight);
  if (r.interior_ranges.size() > std::numeric_limits<uint32_t>::max() / 2 ||
      r.neighbours.size() > std::numeric_limits<uint32_t>::max() / 8)
    bad_record(path, r.id, "too many ranges or neighbours");
  const uint64_t floats = r.grid.size() + r.weight.size();
  const uint64_t bound = kFixedBytes + 4 * floats + 15 * uint64_t(r.interior_ranges.size()) +
                         10 * uint64_t(r.overlap_ids.size()) + 5 * uint64_t(r.neighbours.size());
  // The exact size is known only after encoding; the bound is at most ~2x it.
  if (kFixedBytes + 4 * floats + 2 * r.interior_ranges.size() + r.overlap_ids.size() +
          r.neighbours.size() >
      kMaxRecordRawBytes)
    bad_record(
        path, r.id,
        "record exceeds the " + std::to_string(kMaxRecordRawBytes) + "-byte limit of the format");
  raw.resize(bound);
  uint8_t* const base = raw.data();

  // Float section: grid values then weight values as one sequence, as 4 byte planes.
  uint8_t* fp = base + kFixedBytes;
  {
    const uint64_t n = floats;
    uint64_t j = 0;
    for (const auto* g : {&r.grid.h, &r.weight.h})
      for (float f : *g) {
        const uint32_t b = std::bit_cast<uint32_t>(f);
        fp[j] = uint8_t(b), fp[n + j] = uint8_t(b >> 8), fp[2 * n + j] = uint8_t(b >> 16);
        fp[3 * n + j] = uint8_t(b >> 24);
        ++j;
      }
  }
  Layout L;
  L.grid_values = r.grid.size(), L.weight_values = r.weight.size();
  uint8_t* p = fp + 4 * floats;

  uint8_t* s = p;
  uint64_t prev_end = 0;
  for (size_t i = 0; i < r.interior_ranges.size(); ++i) {
    const PointRange& q = r.interior_ranges[i];
    if (q.begin < prev_end)
      bad_record(path, r.id,
                 "interior range " + std::to_string(i) + " begins at " + std::to_string(q.begin) +
                     ", before the end " + std::to_string(prev_end) + " of the previous one");
    if (q.count > std::numeric_limits<uint64_t>::max() - q.begin)
      bad_record(path, r.id, "interior range " + std::to_string(i) + " overflows 64 bits");
    p = put_varint(p, q.begin - prev_end);
    p = put_varint(p, q.count);
    prev_end = q.begin + q.count;
  }
  L.range_count = uint32_t(r.interior_ranges.size());
  L.range_bytes = uint32_t(p - s);

  s = p;
  for (size_t i = 0; i < r.overlap_ids.size(); ++i) {
    const uint64_t v = r.overlap_ids[i];
    if (i > 0 && v <= r.overlap_ids[i - 1])
      bad_record(path, r.id,
                 "overlap ids are not strictly ascending at position " + std::to_string(i));
    p = put_varint(p, i == 0 ? v : v - r.overlap_ids[i - 1] - 1);
  }
  L.overlap_count = r.overlap_ids.size();
  L.overlap_bytes = uint64_t(p - s);

  s = p;
  for (size_t i = 0; i < r.neighbours.size(); ++i) {
    const uint32_t v = r.neighbours[i];
    if (i > 0 && v <= r.neighbours[i - 1])
      bad_record(path, r.id,
                 "neighbour ids are not strictly ascending at position " + std::to_string(i));
    p = put_varint(p, i == 0 ? v : v - r.neighbours[i - 1] - 1);
  }
  L.neighbour_count = uint32_t(r.neighbours.size());
  L.neighbour_bytes = uint32_t(p - s);
  const uint64_t size = uint64_t(p - base);
  if (size > kMaxRecordRawBytes)
    bad_record(
        path, r.id,
        "record exceeds the " + std::to_string(kMaxRecordRawBytes) + "-byte limit of the format");

  // Fixed part.
  uint8_t* q = base;
  put<uint32_t>(q, r.id), put<uint32_t>(q + 4, 0);
  q += 8;
  put_vec3(q, r.frame.origin), put_vec3(q, r.frame.axis_u), put_vec3(q, r.frame.axis_v);
  put_vec3(q, r.frame.axis_n);
  put_rect(q, r.interior), put_rect(q, r.extended);
  put<double>(q, r.spacing), q += 8;
  put_vec3(q, r.cone.axis);
  put<double>(q, r.cone.half_angle), q += 8;
  put<double>(q, r.sda_rms), q += 8;
  put_grid_header(q, r.grid), put_grid_header(q, r.weight);
  put<uint32_t>(q, L.range_count), put<uint32_t>(q + 4, L.range_bytes);
  put<uint32_t>(q + 8, L.neighbour_count), put<uint32_t>(q + 12, L.neighbour_bytes);
  put<uint64_t>(q + 16, L.overlap_count), put<uint64_t>(q + 24, L.overlap_bytes);
  q += 32;
  if (q != base + kFixedBytes) std::abort();  // layout constants out of step with the code
  raw.resize(size);
}

// Decodes a record's raw bytes. `fail` names the file, the record and its offset.
template <class Fail>
void decode_record(const uint8_t* raw, uint64_t size, uint32_t id, PatchRecord& r, Fail&& fail) {
  if (size < kFixedBytes)
    fail("decoded size " + std::to_string(size) + " is below the fixed part (" +
         std::to_string(kFixedBytes) + " bytes)");
  const uint8_t* q = raw;
  const uint32_t stored_id = get<uint32_t>(q), flags = get<uint32_t>(q + 4);
  if (stored_id != id) fail("holds record id " + std::to_string(stored_id));
  if (flags != 0) fail("unknown flags " + hex(flags));
  q += 8;
  r.id = id;
  get_vec3(q, r.frame.origin), get_vec3(q, r.frame.axis_u), get_vec3(q, r.frame.axis_v);
  get_vec3(q, r.frame.axis_n);
  get_rect(q, r.interior), get_rect(q, r.extended);
  r.spacing = get<double>(q), q += 8;
  get_vec3(q, r.cone.axis);
  r.cone.half_angle = get<double>(q), q += 8;
  r.sda_rms = get<double>(q), q += 8;
  uint32_t side[4];
  double geo[8];
  for (int g = 0; g < 2; ++g) {
    side[2 * g] = get<uint32_t>(q), side[2 * g + 1] = get<uint32_t>(q + 4);
    for (int k = 0; k < 4; ++k) geo[4 * g + k] = get<double>(q + 8 + 8 * k);
    q += kGridHeaderBytes;
  }
  for (uint32_t s : side)
    if (s > uint32_t(kMaxGridSide))
      fail("grid side " + std::to_string(s) + " exceeds " + std::to_string(kMaxGridSide));
  Layout L;
  L.range_count = get<uint32_t>(q), L.range_bytes = get<uint32_t>(q + 4);
  L.neighbour_count = get<uint32_t>(q + 8), L.neighbour_bytes = get<uint32_t>(q + 12);
  L.overlap_count = get<uint64_t>(q + 16), L.overlap_bytes = get<uint64_t>(q + 24);
  L.grid_values = uint64_t(side[0]) * side[1];
  L.weight_values = uint64_t(side[2]) * side[3];
  // Every length is checked against the decoded size before anything is allocated; the sum
  // cannot overflow (each term < 2^35).
  const uint64_t floats = L.grid_values + L.weight_values;
  const uint64_t expected = kFixedBytes + 4 * floats + uint64_t(L.range_bytes) + L.overlap_bytes +
                            uint64_t(L.neighbour_bytes);
  if (L.overlap_bytes > size || expected != size)
    fail("section sizes (grids " + std::to_string(side[0]) + "x" + std::to_string(side[1]) +
         " and " + std::to_string(side[2]) + "x" + std::to_string(side[3]) + ", ranges " +
         std::to_string(L.range_bytes) + " B, overlap ids " + std::to_string(L.overlap_bytes) +
         " B, neighbours " + std::to_string(L.neighbour_bytes) + " B) do not add up to the " +
         std::to_string(size) + "-byte record");
  if (uint64_t(L.range_count) * 2 > L.range_bytes || L.overlap_count > L.overlap_bytes ||
      L.neighbour_count > L.neighbour_bytes)
    fail("an element count exceeds what its section's bytes can hold");

  r.grid.nu = int(side[0]), r.grid.nv = int(side[1]);
  r.grid.set_cells(geo[0], geo[1], geo[2], geo[3]);
  r.weight.nu = int(side[2]), r.weight.nv = int(side[3]);
  r.weight.set_cells(geo[4], geo[5], geo[6], geo[7]);
  r.grid.h.resize(L.grid_values);
  r.weight.h.resize(L.weight_values);
  {
    const uint8_t* fp = raw + kFixedBytes;
    const uint64_t n = floats;
    uint64_t j = 0;
    for (auto* g : {&r.grid.h, &r.weight.h})
      for (float& f : *g) {
        const uint32_t b = uint32_t(fp[j]) | uint32_t(fp[n + j]) << 8 |
                           uint32_t(fp[2 * n + j]) << 16 | uint32_t(fp[3 * n + j]) << 24;
        f = std::bit_cast<float>(b);
        ++j;
      }
  }
  const uint8_t* p = raw + kFixedBytes + 4 * floats;

  const uint8_t* end = p + L.range_bytes;
  r.interior_ranges.resize(L.range_count);
  uint64_t prev_end = 0;
  for (uint32_t i = 0; i < L.range_count; ++i) {
    uint64_t gap = 0, count = 0;
    if (!get_varint(p, end, gap) || !get_varint(p, end, count))
      fail("interior range " + std::to_string(i) + " is not a valid varint pair");
    if (count > std::numeric_limits<uint32_t>::max() ||
        gap > std::numeric_limits<uint64_t>::max() - prev_end ||
        count > std::numeric_limits<uint64_t>::max() - (prev_end + gap))
      fail("interior range " + std::to_string(i) + " is out of range");
    r.interior_ranges[i] = {prev_end + gap, uint32_t(count)};
    prev_end += gap + count;
  }
  if (p != end) fail("interior range section has trailing bytes");

  end = p + L.overlap_bytes;
  r.overlap_ids.resize(L.overlap_count);
  for (uint64_t i = 0; i < L.overlap_count; ++i) {
    uint64_t d = 0;
    if (!get_varint(p, end, d)) fail("overlap id " + std::to_string(i) + " is not a valid varint");
    if (i == 0) {
      r.overlap_ids[0] = d;
    } else {
      const uint64_t prev = r.overlap_ids[i - 1];
      if (d >= std::numeric_limits<uint64_t>::max() - prev)
        fail("overlap id " + std::to_string(i) + " overflows 64 bits");
      r.overlap_ids[i] = prev + d + 1;
    }
  }
  if (p != end) fail("overlap id section has trailing bytes");

  end = p + L.neighbour_bytes;
  r.neighbours.resize(L.neighbour_count);
  for (uint32_t i = 0; i < L.neighbour_count; ++i) {
    uint64_t d = 0;
    if (!get_varint(p, end, d)) fail("neighbour " + std::to_string(i) + " is not a valid varint");
    const uint64_t v = i == 0 ? d : uint64_t(r.neighbours[i - 1]) + d + 1;
    if (v > std::numeric_limits<uint32_t>::max())
      fail("neighbour " + std::to_string(i) + " exceeds 32 bits");
    r.neighbours[i] = uint32_t(v);
  }
  if (p != end) fail("neighbour section has trailing bytes");
}

// Scratch for a read: one per thread, so concurrent reads share nothing. Kept between reads
// (a record is tens of KiB); released when an outlier record has been read (core/memory.hpp).
struct Scratch {
  std::vector<uint8_t> compressed, raw;
  void trim() {
    trim_scratch(compressed);
    trim_scratch(raw);
  }
};
Scratch& scratch() {
  thread_local Scratch s;
  return s;
}

bool bits_equal(double a, double b) {
  return std::bit_cast<uint64_t>(a) == std::bit_cast<uint64_t>(b);
}
bool bits_equal(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  return bits_equal(a[0], b[0]) && bits_equal(a[1], b[1]) && bits_equal(a[2], b[2]);
}
bool bits_equal(const sda::Rect2& a, const sda::Rect2& b) {
  return bits_equal(a.u0, b.u0) && bits_equal(a.v0, b.v0) && bits_equal(a.u1, b.u1) &&
         bits_equal(a.v1, b.v1);
}
bool bits_equal(const sda::HeightGrid& a, const sda::HeightGrid& b) {
  return a.nu == b.nu && a.nv == b.nv && bits_equal(a.u0, b.u0) && bits_equal(a.v0, b.v0) &&
         bits_equal(a.du, b.du) && bits_equal(a.dv, b.dv) && a.h.size() == b.h.size() &&
         (a.h.empty() || std::memcmp(a.h.data(), b.h.data(), a.h.size() * sizeof(float)) == 0);
}

}  // namespace

uint64_t record_seed(uint64_t file_id, uint32_t id) {
  // An odd multiplier is a bijection mod 2^64: every record of a file gets a distinct seed, and
  // none equals the index seed (file_id itself).
  return file_id + (uint64_t(id) + 1) * 0x9E3779B97F4A7C15ull;
}

uint64_t PatchRecord::interior_count() const {
  uint64_t n = 0;
  for (const PointRange& q : interior_ranges) n += q.count;
  return n;
}

bool identical(const PatchRecord& a, const PatchRecord& b) {
  return a.id == b.id && bits_equal(a.frame.origin, b.frame.origin) &&
         bits_equal(a.frame.axis_u, b.frame.axis_u) && bits_equal(a.frame.axis_v, b.frame.axis_v) &&
         bits_equal(a.frame.axis_n, b.frame.axis_n) && bits_equal(a.interior, b.interior) &&
         bits_equal(a.extended, b.extended) && bits_equal(a.spacing, b.spacing) &&
         bits_equal(a.cone.axis, b.cone.axis) && bits_equal(a.cone.half_angle, b.cone.half_angle) &&
         bits_equal(a.sda_rms, b.sda_rms) && bits_equal(a.grid, b.grid) &&
         bits_equal(a.weight, b.weight) && a.interior_ranges == b.interior_ranges &&
         a.overlap_ids == b.overlap_ids && a.neighbours == b.neighbours;
}

// ---- writer ------------------------------------------------------------------------------
struct PatchRecordWriter::Impl {
  std::string path;
  uint64_t file_id = 0;
  std::unique_ptr<fileio::AtomicFile> file;
  std::vector<uint8_t> index;  // kEntryBytes per record, serialised
  std::vector<uint8_t> raw, compressed;
  uint64_t count = 0;
  bool committed = false;
  bool abandoned = false;

  void check_open(const char* what) const {
    if (committed) throw Error("patch record writer '" + path + "': " + what + " after commit");
    if (abandoned) throw Error("patch record writer '" + path + "': " + what + " after abandon");
  }
};

PatchRecordWriter::PatchRecordWriter() : impl_(std::make_unique<Impl>()) {}

PatchRecordWriter::PatchRecordWriter(std::string path, uint64_t file_id, std::string temp_path)
    : impl_(std::make_unique<Impl>()) {
  Impl& m = *impl_;
  m.path = std::move(path);
  m.file_id = file_id;
  m.file = std::make_unique<fileio::AtomicFile>(m.path, 1 << 20, std::move(temp_path));
  const uint8_t zero[kHeaderBytes] = {};
  m.file->write(zero, kHeaderBytes);  // the header is patched in on commit
}

PatchRecordWriter::~PatchRecordWriter() = default;

void PatchRecordWriter::append(const PatchRecord& r) {
  Impl& m = *impl_;
  m.check_open("append");
  if (r.id != m.count)
    throw Error("patch record writer '" + m.path + "': record id " + std::to_string(r.id) +
                " appended where id " + std::to_string(m.count) +
                " was expected (ids must be 0, 1, 2, ... in order)");
  if (m.count == std::numeric_limits<uint32_t>::max())
    throw Error("patch record writer '" + m.path + "': too many records");
  encode_record(r, m.path, m.raw);
  const int bound = LZ4_compressBound(int(m.raw.size()));
  m.compressed.resize(size_t(bound));
  const int c =
      LZ4_compress_default(reinterpret_cast<const char*>(m.raw.data()),
                           reinterpret_cast<char*>(m.compressed.data()), int(m.raw.size()), bound);
  if (c <= 0) throw Error("patch record writer '" + m.path + "': LZ4 compression failed");
  const uint64_t offset = m.file->size();
  m.file->write(m.compressed.data(), size_t(c));
  uint8_t e[kEntryBytes];
  put<uint64_t>(e, offset);
  put<uint32_t>(e + 8, uint32_t(c));
  put<uint32_t>(e + 12, uint32_t(m.raw.size()));
  put<uint64_t>(e + 16, xxh64(m.compressed.data(), size_t(c), record_seed(m.file_id, r.id)));
  put<uint64_t>(e + 24, r.interior_count());
  m.index.insert(m.index.end(), e, e + kEntryBytes);
  ++m.count;
}

void PatchRecordWriter::commit() {
  Impl& m = *impl_;
  if (m.committed) return;
  m.check_open("commit");
  const uint64_t index_offset = m.file->size();
  if (!m.index.empty()) m.file->write(m.index.data(), m.index.size());
  uint8_t h[kHeaderBytes] = {};
  std::memcpy(h, kMagic, 8);
  put<uint32_t>(h + 8, kPatchRecordVersion);
  put<uint32_t>(h + 12, kHeaderBytes);
  put<uint64_t>(h + 16, m.file_id);
  put<uint64_t>(h + 24, m.count);
  put<uint64_t>(h + 32, index_offset);
  put<uint32_t>(h + 40, kEntryBytes);
  put<uint32_t>(h + 44, 0);
  put<uint64_t>(h + 48, xxh64(m.index.data(), m.index.size(), m.file_id));
  put<uint64_t>(h + 56, xxh64(h, 56, 0));
  m.file->pwrite(h, kHeaderBytes, 0);
  m.file->commit();
  m.committed = true;
  std::vector<uint8_t>().swap(m.raw);
  std::vector<uint8_t>().swap(m.compressed);
}

uint64_t PatchRecordWriter::count() const {
  return impl_->count;
}
uint64_t PatchRecordWriter::bytes_written() const {
  return impl_->file->size();
}

// ---- resumable writing ---------------------------------------------------------------------
namespace {
constexpr const char* kStateTag = "SSPRWCK1";
constexpr uint32_t kStateVersion = 1;
}  // namespace

std::string PatchRecordWriter::checkpoint() {
  Impl& m = *impl_;
  m.check_open("checkpoint");
  const uint64_t durable = m.file->checkpoint();
  fileio::StateOut o;
  o.put<uint64_t>(m.file_id);
  o.put<uint64_t>(durable);
  o.put<uint64_t>(m.count);
  o.bytes(m.index.data(), m.index.size());
  return o.seal(kStateTag, kStateVersion);
}

std::unique_ptr<PatchRecordWriter> PatchRecordWriter::resume(std::string path,
                                                             const std::string& state,
                                                             std::string temp_path) {
  fileio::StateIn in(state, kStateTag, kStateVersion, "patch record writer");
  std::unique_ptr<PatchRecordWriter> w(new PatchRecordWriter());
  Impl& m = *w->impl_;
  m.path = std::move(path);
  m.file_id = in.get<uint64_t>();
  const uint64_t durable = in.get<uint64_t>();
  m.count = in.get<uint64_t>();
  if (m.count > std::numeric_limits<uint32_t>::max()) in.fail("record count exceeds 2^32 - 1");
  if (in.remaining() != m.count * kEntryBytes) in.fail("index size does not match the count");
  m.index.resize(size_t(m.count) * kEntryBytes);
  in.bytes(m.index.data(), m.index.size());
  in.done();
  uint64_t expect = kHeaderBytes;
  for (uint64_t i = 0; i < m.count; ++i) {
    const uint8_t* e = m.index.data() + i * kEntryBytes;
    if (get<uint64_t>(e) != expect) in.fail("record " + std::to_string(i) + " is not contiguous");
    if (get<uint32_t>(e + 12) > kMaxRecordRawBytes)
      in.fail("record " + std::to_string(i) + " is too large");
    expect += get<uint32_t>(e + 8);
  }
  if (expect != durable) in.fail("the records do not end at the durable length");

  if (temp_path.empty()) temp_path = m.path + ".tmp." + std::to_string(::getpid());
  m.file = fileio::AtomicFile::reopen(m.path, temp_path, durable, 1 << 20);
  // Every record before the checkpoint is read back and checked, so damage done while the
  // job was down is found now rather than by the first reader of the finished file.
  try {
    const int fd = fileio::open_for_read(temp_path);
    struct Closer {
      int fd;
      ~Closer() { fileio::close_fd(fd); }
    } closer{fd};
    for (uint64_t i = 0; i < m.count; ++i) {
      const uint8_t* e = m.index.data() + i * kEntryBytes;
      const uint64_t off = get<uint64_t>(e);
      const uint32_t c = get<uint32_t>(e + 8), rs = get<uint32_t>(e + 12);
      m.compressed.resize(c);
      fileio::pread_all(fd, m.compressed.data(), c, off, temp_path);
      const uint64_t stored = get<uint64_t>(e + 16),
                     computed = xxh64(m.compressed.data(), c, record_seed(m.file_id, uint32_t(i)));
      const std::string who = "patch record " + std::to_string(i);
      if (stored != computed)
        throw FormatError::at_offset(temp_path, off,
                                     who + ": checksum mismatch (stored " + hex(stored) +
                                         ", computed " + hex(computed) +
                                         "): the record was damaged after it was written");
      m.raw.resize(rs);
      const int got = LZ4_decompress_safe(reinterpret_cast<const char*>(m.compressed.data()),
                                          reinterpret_cast<char*>(m.raw.data()), int(c), int(rs));
      if (got != int(rs))
        throw FormatError::at_offset(temp_path, off,
                                     who + ": does not decompress to its recorded " +
                                         std::to_string(rs) + " bytes");
    }
  } catch (...) {
    m.file->abandon();  // a failed resume leaves the temporary for a later attempt
    throw;
  }
  return w;
}

void PatchRecordWriter::abandon() {
  Impl& m = *impl_;
  if (m.committed) return;
  if (m.file) m.file->abandon();
  m.abandoned = true;
}
const std::string& PatchRecordWriter::path() const {
  return impl_->path;
}

// ---- reader ------------------------------------------------------------------------------
struct PatchRecordReader::Impl {
  std::string path;
  int fd = -1;
  uint64_t file_id = 0, size = 0;
  uint32_t count = 0;
  std::vector<uint8_t> index;

  ~Impl() {
    if (fd >= 0) ::close(fd);
  }
  [[noreturn]] void fail(uint64_t offset, const std::string& what) const {
    throw FormatError::at_offset(path, offset, what);
  }
  uint64_t offset(uint32_t i) const { return get<uint64_t>(index.data() + size_t(i) * 32); }
  uint32_t csize(uint32_t i) const { return get<uint32_t>(index.data() + size_t(i) * 32 + 8); }
  uint32_t rsize(uint32_t i) const { return get<uint32_t>(index.data() + size_t(i) * 32 + 12); }
  uint64_t sum(uint32_t i) const { return get<uint64_t>(index.data() + size_t(i) * 32 + 16); }
  uint64_t npts(uint32_t i) const { return get<uint64_t>(index.data() + size_t(i) * 32 + 24); }

  void check_id(uint32_t id) const {
    if (id >= count)
      throw Error(path + ": patch record " + std::to_string(id) +
                  " requested, but the file holds " + std::to_string(count) + " records");
  }
  void read(uint32_t id, PatchRecord& out) const;
};

PatchRecordReader::PatchRecordReader(const std::string& path) : impl_(std::make_unique<Impl>()) {
  Impl& m = *impl_;
  m.path = path;
  m.fd = fileio::open_for_read(path);
  m.size = fileio::file_size(path);
  if (m.size < kHeaderBytes)
    m.fail(m.size, "truncated patch record file: " + std::to_string(m.size) +
                       " bytes, too short for the " + std::to_string(kHeaderBytes) +
                       "-byte header");
  uint8_t h[kHeaderBytes];
  fileio::pread_all(m.fd, h, kHeaderBytes, 0, path);
  if (std::memcmp(h, kMagic, 8) != 0) m.fail(0, "bad magic: not a specstream patch record file");
  const uint32_t version = get<uint32_t>(h + 8);
  if (version != kPatchRecordVersion)
    m.fail(8, "unsupported patch record format version " + std::to_string(version) +
                  " (this build reads version " + std::to_string(kPatchRecordVersion) + ")");
  const uint64_t hstored = get<uint64_t>(h + 56), hcomputed = xxh64(h, 56, 0);
  if (hstored != hcomputed)
    m.fail(56, "patch record header checksum mismatch (stored " + hex(hstored) + ", computed " +
                   hex(hcomputed) + "): the header is damaged");
  if (get<uint32_t>(h + 12) != kHeaderBytes) m.fail(12, "header size is not 64");
  if (get<uint32_t>(h + 40) != kEntryBytes) m.fail(40, "index entry size is not 32");
  if (get<uint32_t>(h + 44) != 0) m.fail(44, "unknown flags " + hex(get<uint32_t>(h + 44)));
  m.file_id = get<uint64_t>(h + 16);
  const uint64_t n = get<uint64_t>(h + 24), index_offset = get<uint64_t>(h + 32);
  if (n > std::numeric_limits<uint32_t>::max()) m.fail(24, "record count exceeds 2^32 - 1");
  // Sizes are checked before anything is read or allocated from them.
  if (index_offset < kHeaderBytes || index_offset > m.size ||
      (m.size - index_offset) / kEntryBytes < n)
    m.fail(m.size, "truncated patch record file: " + std::to_string(m.size) + " bytes, but " +
                       std::to_string(n) + " index entries at byte offset " +
                       std::to_string(index_offset) + " need " +
                       std::to_string(index_offset + n * kEntryBytes));
  if (m.size != index_offset + n * kEntryBytes)
    m.fail(index_offset + n * kEntryBytes, std::to_string(m.size - index_offset - n * kEntryBytes) +
                                               " unexpected trailing bytes after the index");
  m.count = uint32_t(n);
  m.index.resize(size_t(n) * kEntryBytes);
  if (n) fileio::pread_all(m.fd, m.index.data(), m.index.size(), index_offset, path);
  const uint64_t istored = get<uint64_t>(h + 48);
  const uint64_t icomputed = xxh64(m.index.data(), m.index.size(), m.file_id);
  if (istored != icomputed)
    m.fail(index_offset, "patch record index checksum mismatch (stored " + hex(istored) +
                             ", computed " + hex(icomputed) + "): the index is damaged");
  // The checksum passed; what follows catches a writer bug or a crafted file.
  uint64_t expect = kHeaderBytes;
  for (uint32_t i = 0; i < m.count; ++i) {
    const uint64_t at = index_offset + uint64_t(i) * kEntryBytes;
    const std::string rec = "index entry of record " + std::to_string(i) + ": ";
    if (m.offset(i) != expect)
      m.fail(at, rec + "offset " + std::to_string(m.offset(i)) + ", expected " +
                     std::to_string(expect) + " (records are contiguous)");
    const uint32_t c = m.csize(i), r = m.rsize(i);
    if (c == 0 || c > index_offset - expect)
      m.fail(at + 8, rec + "compressed size " + std::to_string(c) + " does not fit the file");
    if (r < kFixedBytes || r > kMaxRecordRawBytes || uint64_t(r) > 256ull * c + 64 ||
        c > uint32_t(LZ4_compressBound(int(r))))
      m.fail(at + 12, rec + "decoded size " + std::to_string(r) + " is impossible for " +
                          std::to_string(c) + " compressed bytes");
    expect += c;
  }
  if (expect != index_offset)
    m.fail(index_offset, "records end at byte offset " + std::to_string(expect) +
                             " but the index starts at " + std::to_string(index_offset));
}

PatchRecordReader::~PatchRecordReader() = default;

void PatchRecordReader::Impl::read(uint32_t id, PatchRecord& out) const {
  check_id(id);
  const uint64_t off = offset(id);
  const uint32_t c = csize(id), rs = rsize(id);
  // Built only on failure: a read that succeeds allocates nothing beyond its output.
  auto where = [id] { return "patch record " + std::to_string(id); };
  Scratch& s = scratch();
  s.compressed.resize(c);
  fileio::pread_all(fd, s.compressed.data(), c, off, path);
  const uint64_t stored = sum(id),
                 computed = xxh64(s.compressed.data(), c, record_seed(file_id, id));
  if (stored != computed)
    fail(off, where() + ": checksum mismatch (stored " + hex(stored) + ", computed " +
                  hex(computed) + "): the record is damaged");
  s.raw.resize(rs);
  const int got = LZ4_decompress_safe(reinterpret_cast<const char*>(s.compressed.data()),
                                      reinterpret_cast<char*>(s.raw.data()), int(c), int(rs));
  if (got != int(rs))
    fail(off, where() + ": does not decompress to its recorded " + std::to_string(rs) + " bytes");
  decode_record(s.raw.data(), rs, id, out,
                [&](const std::string& what) { fail(off, where() + ": " + what); });
  if (out.interior_count() != npts(id))
    fail(off, where() + ": holds " + std::to_string(out.interior_count()) +
                  " interior points, the index says " + std::to_string(npts(id)));
  s.trim();
}

uint32_t PatchRecordReader::count() const {
  return impl_->count;
}
uint64_t PatchRecordReader::file_id() const {
  return impl_->file_id;
}
const std::string& PatchRecordReader::path() const {
  return impl_->path;
}
uint64_t PatchRecordReader::file_bytes() const {
  return impl_->size;
}

PatchRecord PatchRecordReader::read(uint32_t id) const {
  PatchRecord r;
  impl_->read(id, r);
  return r;
}
void PatchRecordReader::read(uint32_t id, PatchRecord& out) const {
  impl_->read(id, out);
}

uint64_t PatchRecordReader::record_bytes(uint32_t id) const {
  impl_->check_id(id);
  return impl_->csize(id);
}
uint64_t PatchRecordReader::record_raw_bytes(uint32_t id) const {
  impl_->check_id(id);
  return impl_->rsize(id);
}
uint64_t PatchRecordReader::interior_count(uint32_t id) const {
  impl_->check_id(id);
  return impl_->npts(id);
}

std::vector<PatchRecordReader::Damage> PatchRecordReader::verify() const {
  std::vector<Damage> out;
  PatchRecord r;
  for (uint32_t i = 0; i < impl_->count; ++i) {
    try {
      impl_->read(i, r);
    } catch (const FormatError& e) {
      out.push_back({i, impl_->offset(i), e.what()});
    }
  }
  return out;
}

}  // namespace specstream::layout
