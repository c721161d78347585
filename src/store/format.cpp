#include "store/format.hpp"

#include <lz4.h>

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>

#include "specstream/core/bytes.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"

namespace specstream::store {

uint32_t raw_bytes_per_point(uint32_t attributes) {
  return 4 * format::float_arrays(attributes) + format::byte_arrays(attributes);
}

uint64_t chunk_seed(uint64_t store_id, uint64_t chunk_id) {
  // Multiplication by an odd constant is a bijection mod 2^64: distinct chunk ids of one store
  // get distinct seeds, and the store id moves all of them.
  return store_id + chunk_id * 0x9E3779B97F4A7C15ull;
}

bool is_store(const std::string& dir) {
  std::error_code ec;
  return std::filesystem::is_directory(dir, ec) &&
         std::filesystem::exists(std::filesystem::path(dir) / kManifestName, ec);
}

namespace format {
namespace {

using bytes::get;
using bytes::hex;
using bytes::put;

[[noreturn]] void fail(const std::string& path, uint64_t offset, const std::string& what) {
  throw FormatError::at_offset(path, offset, what);
}

}  // namespace

uint32_t float_arrays(uint32_t a) {
  return 3 + ((a & kAttrNormal) ? 3 : 0) + ((a & kAttrIntensity) ? 1 : 0);
}
uint32_t byte_arrays(uint32_t a) {
  return (a & kAttrColor) ? 3 : 0;
}

// ---- manifest ----------------------------------------------------------------------------
std::vector<uint8_t> serialize_manifest(const Manifest& m) {
  const size_t n = m.chunks.size();
  std::vector<uint8_t> out(kManifestHeaderBytes + n * kChunkEntryBytes + kManifestTrailerBytes);
  std::memcpy(out.data(), kManifestMagic, 8);
  put<uint32_t>(out, 8, kFormatVersion);
  put<uint32_t>(out, 12, kManifestHeaderBytes);
  put<uint64_t>(out, 16, m.store_id);
  put<uint64_t>(out, 24, m.point_count);
  put<uint32_t>(out, 32, m.attributes);
  put<uint32_t>(out, 36, m.flags);
  put<uint64_t>(out, 40, n);
  put<uint32_t>(out, 48, m.chunk_points);
  put<uint32_t>(out, 52, kChunkEntryBytes);
  for (int k = 0; k < 3; ++k) {
    put<double>(out, 56 + 8 * k, m.bounds.lo[k]);
    put<double>(out, 80 + 8 * k, m.bounds.hi[k]);
  }
  put<uint64_t>(out, 104, m.points_file_size);
  put<uint64_t>(out, 112, m.raw_total);
  put<uint64_t>(out, 120, 0);
  for (size_t i = 0; i < n; ++i) {
    const ChunkInfo& c = m.chunks[i];
    const size_t e = kManifestHeaderBytes + i * kChunkEntryBytes;
    put<uint64_t>(out, e + 0, c.offset);
    put<uint32_t>(out, e + 8, c.compressed_size);
    put<uint32_t>(out, e + 12, c.raw_size);
    put<uint32_t>(out, e + 16, c.point_count);
    put<uint32_t>(out, e + 20, 0);
    for (int k = 0; k < 3; ++k) {
      put<double>(out, e + 24 + 8 * k, c.origin[k]);
      put<double>(out, e + 48 + 8 * k, c.bounds.lo[k]);
      put<double>(out, e + 72 + 8 * k, c.bounds.hi[k]);
    }
    put<uint64_t>(out, e + 96, c.checksum);
  }
  const size_t body = out.size() - kManifestTrailerBytes;
  put<uint64_t>(out, body, xxh64(out.data(), body, 0));
  return out;
}

Manifest parse_manifest(const uint8_t* d, size_t size, const std::string& path) {
  if (size < 12)
    fail(path, size,
         "truncated store manifest: " + std::to_string(size) +
             " bytes, too short for the magic and version");
  if (std::memcmp(d, kManifestMagic, 8) != 0)
    fail(path, 0, "bad magic: not a specstream store manifest");
  const uint32_t version = get<uint32_t>(d, 8);
  if (version != kFormatVersion)
    fail(path, 8,
         "unsupported store format version " + std::to_string(version) +
             " (this build reads version " + std::to_string(kFormatVersion) + ")");
  const uint64_t min_size = kManifestHeaderBytes + kManifestTrailerBytes;
  if (size < min_size)
    fail(path, size,
         "truncated store manifest: " + std::to_string(size) + " bytes, expected at least " +
             std::to_string(min_size));
  const uint64_t n = get<uint64_t>(d, 40);
  // Compare without overflow: n is untrusted until the checksum passes.
  const uint64_t max_n = (size - min_size) / kChunkEntryBytes;
  const uint64_t expected = n <= max_n ? min_size + n * kChunkEntryBytes : 0;
  if (n > max_n || expected != size) {
    if (n > max_n)
      fail(path, size,
           "truncated store manifest: it declares " + std::to_string(n) +
               " chunks but has room for " + std::to_string(max_n) + " (" + std::to_string(size) +
               " bytes)");
    fail(path, expected,
         "store manifest has " + std::to_string(size - expected) +
             " unexpected trailing bytes after " + std::to_string(n) + " chunks");
  }
  const uint64_t stored = get<uint64_t>(d, size - kManifestTrailerBytes);
  const uint64_t computed = xxh64(d, size - kManifestTrailerBytes, 0);
  if (stored != computed)
    fail(path, size - kManifestTrailerBytes,
         "store manifest checksum mismatch (stored " + hex(stored) + ", computed " + hex(computed) +
             "): the manifest is damaged");

  // The checksum passed; the remaining checks catch a writer bug or a crafted file.
  Manifest m;
  if (get<uint32_t>(d, 12) != kManifestHeaderBytes)
    fail(path, 12,
         "manifest header size " + std::to_string(get<uint32_t>(d, 12)) + " is not " +
             std::to_string(kManifestHeaderBytes));
  if (get<uint32_t>(d, 52) != kChunkEntryBytes)
    fail(path, 52,
         "manifest chunk entry size " + std::to_string(get<uint32_t>(d, 52)) + " is not " +
             std::to_string(kChunkEntryBytes));
  m.store_id = get<uint64_t>(d, 16);
  m.point_count = get<uint64_t>(d, 24);
  m.attributes = get<uint32_t>(d, 32);
  m.flags = get<uint32_t>(d, 36);
  m.chunk_points = get<uint32_t>(d, 48);
  if (m.attributes & ~kKnownAttributes)
    fail(path, 32, "unknown attribute bits " + hex(m.attributes & ~kKnownAttributes));
  if (m.flags & ~kKnownFlags) fail(path, 36, "unknown flag bits " + hex(m.flags & ~kKnownFlags));
  if (m.chunk_points == 0 || m.chunk_points > kMaxChunkPoints)
    fail(path, 48,
         "chunk size " + std::to_string(m.chunk_points) + " points is out of range 1.." +
             std::to_string(kMaxChunkPoints));
  for (int k = 0; k < 3; ++k) {
    m.bounds.lo[k] = get<double>(d, 56 + 8 * k);
    m.bounds.hi[k] = get<double>(d, 80 + 8 * k);
  }
  m.points_file_size = get<uint64_t>(d, 104);
  m.raw_total = get<uint64_t>(d, 112);
  if (get<uint64_t>(d, 120) != 0) fail(path, 120, "reserved manifest field is not zero");

  const uint32_t bpp = raw_bytes_per_point(m.attributes);
  m.chunks.resize(n);
  uint64_t offset = kPointsHeaderBytes, points = 0, raw = 0;
  Box3 all;
  for (uint64_t i = 0; i < n; ++i) {
    ChunkInfo& c = m.chunks[i];
    const size_t e = kManifestHeaderBytes + i * kChunkEntryBytes;
    const std::string who = "chunk " + std::to_string(i) + ": ";
    c.id = i;
    c.first_point = points;
    c.offset = get<uint64_t>(d, e);
    c.compressed_size = get<uint32_t>(d, e + 8);
    c.raw_size = get<uint32_t>(d, e + 12);
    c.point_count = get<uint32_t>(d, e + 16);
    if (get<uint32_t>(d, e + 20) != 0) fail(path, e + 20, who + "reserved field is not zero");
    for (int k = 0; k < 3; ++k) {
      c.origin[k] = get<double>(d, e + 24 + 8 * k);
      c.bounds.lo[k] = get<double>(d, e + 48 + 8 * k);
      c.bounds.hi[k] = get<double>(d, e + 72 + 8 * k);
    }
    c.checksum = get<uint64_t>(d, e + 96);
    if (c.offset != offset)
      fail(path, e,
           who + "offset " + std::to_string(c.offset) + " is not " + std::to_string(offset) +
               " (chunks are contiguous and in order)");
    if (c.point_count == 0 || c.point_count > m.chunk_points)
      fail(path, e + 16,
           who + "point count " + std::to_string(c.point_count) + " is out of range 1.." +
               std::to_string(m.chunk_points));
    if (uint64_t(c.raw_size) != uint64_t(c.point_count) * bpp)
      fail(path, e + 12,
           who + "raw size " + std::to_string(c.raw_size) + " is not " +
               std::to_string(c.point_count) + " points x " + std::to_string(bpp) + " bytes");
    // LZ4 expands at most ~255x (each extra match-length byte adds 255 bytes): a larger raw
    // size is impossible, and refusing it bounds what a crafted manifest makes us allocate.
    if (c.compressed_size == 0 ||
        c.compressed_size > uint32_t(LZ4_compressBound(static_cast<int>(c.raw_size))) ||
        uint64_t(c.raw_size) > 256ull * c.compressed_size + 64)
      fail(path, e + 8,
           who + "compressed size " + std::to_string(c.compressed_size) + " is impossible for " +
               std::to_string(c.raw_size) + " raw bytes");
    for (int k = 0; k < 3; ++k) {
      if (!std::isfinite(c.origin[k]) || !std::isfinite(c.bounds.lo[k]) ||
          !std::isfinite(c.bounds.hi[k]) || c.bounds.lo[k] > c.bounds.hi[k])
        fail(path, e + 24, who + "origin or bounds are not finite and ordered");
    }
    all.add(c.bounds);
    offset += c.compressed_size;
    points += c.point_count;
    raw += c.raw_size;
  }
  if (points != m.point_count)
    fail(path, 24,
         "point count " + std::to_string(m.point_count) + " is not the sum over chunks (" +
             std::to_string(points) + ")");
  if (raw != m.raw_total)
    fail(path, 112,
         "raw byte total " + std::to_string(m.raw_total) + " is not the sum over chunks (" +
             std::to_string(raw) + ")");
  if (offset != m.points_file_size)
    fail(path, 104,
         "points file size " + std::to_string(m.points_file_size) +
             " is not the header plus all chunks (" + std::to_string(offset) + ")");
  for (int k = 0; k < 3; ++k) {
    // Exact comparison: the union of doubles is exact. An empty store has the empty box.
    if (!(m.bounds.lo[k] == all.lo[k] && m.bounds.hi[k] == all.hi[k]))
      fail(path, 56, "store bounds are not the union of the chunk bounds");
  }
  return m;
}

// ---- points.bin header -------------------------------------------------------------------
void write_points_header(uint8_t out[kPointsHeaderBytes], uint64_t store_id) {
  std::memcpy(out, kPointsMagic, 8);
  const uint32_t version = kFormatVersion, header = kPointsHeaderBytes;
  std::memcpy(out + 8, &version, 4);
  std::memcpy(out + 12, &header, 4);
  std::memcpy(out + 16, &store_id, 8);
  const uint64_t sum = xxh64(out, 24, 0);
  std::memcpy(out + 24, &sum, 8);
}

void check_points_header(const uint8_t* d, size_t size, uint64_t store_id,
                         const std::string& path) {
  if (size < kPointsHeaderBytes)
    fail(path, size,
         "truncated points file: " + std::to_string(size) + " bytes, shorter than its " +
             std::to_string(kPointsHeaderBytes) + "-byte header");
  if (std::memcmp(d, kPointsMagic, 8) != 0)
    fail(path, 0, "bad magic: not a specstream store points file");
  const uint32_t version = get<uint32_t>(d, 8);
  if (version != kFormatVersion)
    fail(path, 8,
         "unsupported store format version " + std::to_string(version) +
             " (this build reads version " + std::to_string(kFormatVersion) + ")");
  const uint64_t stored = get<uint64_t>(d, 24), computed = xxh64(d, 24, 0);
  if (stored != computed)
    fail(path, 24,
         "points file header checksum mismatch (stored " + hex(stored) + ", computed " +
             hex(computed) + ")");
  if (get<uint32_t>(d, 12) != kPointsHeaderBytes)
    fail(path, 12, "points file header size is not " + std::to_string(kPointsHeaderBytes));
  if (get<uint64_t>(d, 16) != store_id)
    fail(path, 16,
         "points file belongs to another store (id " + hex(get<uint64_t>(d, 16)) +
             ", the manifest says " + hex(store_id) + ")");
}

// ---- chunk codec -------------------------------------------------------------------------
namespace {

// Writes float array `a` (n values) of the float section; shuffled: byte b of value j of
// array a goes to plane b at index a*n + j, the planes being F = n*arrays bytes long.
struct FloatSink {
  uint8_t* base;
  size_t n, plane;
  bool shuffle;
  void put(uint32_t a, size_t j, float v) const {
    if (!shuffle) {
      std::memcpy(base + 4 * (a * n + j), &v, 4);
      return;
    }
    uint32_t u;
    std::memcpy(&u, &v, 4);
    const size_t at = a * n + j;
    base[at] = uint8_t(u);
    base[plane + at] = uint8_t(u >> 8);
    base[2 * plane + at] = uint8_t(u >> 16);
    base[3 * plane + at] = uint8_t(u >> 24);
  }
};

}  // namespace

void encode_raw(const Point* pts, uint32_t n, uint32_t attributes, bool shuffle, ChunkInfo& info,
                std::vector<uint8_t>& raw) {
  Box3 box;
  for (uint32_t j = 0; j < n; ++j) box.add(pts[j].p);
  double origin[3];
  for (int k = 0; k < 3; ++k) origin[k] = box.lo[k] + 0.5 * (box.hi[k] - box.lo[k]);
  const uint32_t fa = float_arrays(attributes);
  const size_t float_bytes = size_t(4) * fa * n;
  raw.resize(float_bytes + size_t(byte_arrays(attributes)) * n);
  FloatSink sink{raw.data(), n, size_t(fa) * n, shuffle};
  uint8_t* colour = raw.data() + float_bytes;
  // In blocks, like decode_raw: each block's points are read from the cache by every array.
  constexpr uint32_t kBlock = 1024;
  for (uint32_t j0 = 0; j0 < n; j0 += kBlock) {
    const uint32_t j1 = std::min(n, j0 + kBlock);
    for (uint32_t j = j0; j < j1; ++j) {
      const Point& q = pts[j];
      for (int k = 0; k < 3; ++k) {
        const double rel = q.p[k] - origin[k];
        if (!(std::fabs(rel) <= FLT_MAX))
          throw Error("cannot store point coordinates spanning " + std::to_string(box.extent(k)) +
                      " units in one chunk: float32 offsets from the chunk centre overflow");
        sink.put(uint32_t(k), j, static_cast<float>(rel));
      }
    }
    uint32_t a = 3;
    if (attributes & kAttrNormal) {
      for (int k = 0; k < 3; ++k)
        for (uint32_t j = j0; j < j1; ++j) sink.put(a + uint32_t(k), j, pts[j].n[k]);
      a += 3;
    }
    if (attributes & kAttrIntensity) {
      for (uint32_t j = j0; j < j1; ++j) sink.put(a, j, pts[j].intensity);
      ++a;
    }
    if (attributes & kAttrColor)
      for (int k = 0; k < 3; ++k)
        for (uint32_t j = j0; j < j1; ++j) colour[size_t(k) * n + j] = pts[j].rgb[k];
  }
  for (int k = 0; k < 3; ++k) info.origin[k] = origin[k];
  info.bounds = box;
  info.point_count = n;
  info.raw_size = static_cast<uint32_t>(raw.size());
}

namespace {

// Float array `array`'s values for points [j0, j0 + m) of a chunk of n points, m <= kDecodeBlock,
// from the raw layout (byte-plane shuffled or not; `plane` bytes per byte plane) into `vals`.
// A loop the compiler vectorises (four byte planes -> floats).
constexpr size_t kDecodeBlock = 1024;
void gather_floats(const uint8_t* raw, size_t n, size_t plane, bool shuffle, uint32_t array,
                   size_t j0, size_t m, float* vals) {
  const size_t at = size_t(array) * n + j0;
  if (!shuffle) {
    std::memcpy(vals, raw + 4 * at, 4 * m);
    return;
  }
  uint32_t u[kDecodeBlock];
  const uint8_t *b0 = raw + at, *b1 = b0 + plane, *b2 = b1 + plane, *b3 = b2 + plane;
  for (size_t j = 0; j < m; ++j)
    u[j] = uint32_t(b0[j]) | uint32_t(b1[j]) << 8 | uint32_t(b2[j]) << 16 | uint32_t(b3[j]) << 24;
  std::memcpy(vals, u, 4 * m);
}

[[noreturn]] void fail_non_finite(const std::string& path, const ChunkInfo& info, size_t j) {
  // Only a crafted chunk (valid checksum) can get here.
  fail(path, info.offset,
       "chunk " + std::to_string(info.id) + ": point " + std::to_string(j) +
           " decodes to a non-finite position");
}

}  // namespace

void decode_raw_position_offsets(const uint8_t* raw, const ChunkInfo& info, uint32_t attributes,
                                 bool shuffle, float* xyz, const std::string& path) {
  const size_t n = info.point_count;
  const size_t plane = size_t(float_arrays(attributes)) * n;
  for (size_t j0 = 0; j0 < n; j0 += kDecodeBlock) {
    const size_t m = std::min(n - j0, kDecodeBlock);
    for (uint32_t k = 0; k < 3; ++k)
      gather_floats(raw, n, plane, shuffle, k, j0, m, xyz + k * n + j0);
    for (size_t j = j0; j < j0 + m; ++j)
      if (!(std::isfinite(info.origin[0] + double(xyz[j])) &&
            std::isfinite(info.origin[1] + double(xyz[n + j])) &&
            std::isfinite(info.origin[2] + double(xyz[2 * n + j]))))
        fail_non_finite(path, info, j);
  }
}

void decode_raw(const uint8_t* raw, const ChunkInfo& info, uint32_t attributes, bool shuffle,
                Point* out, const std::string& path) {
  const size_t n = info.point_count;
  const uint32_t fa = float_arrays(attributes);
  const size_t plane = size_t(fa) * n;  // bytes per byte plane of the shuffled floats
  const uint8_t* colour = raw + size_t(4) * fa * n;
  // In blocks of points whose output stays in the cache while every attribute array is read
  // into it (a whole chunk's points are megabytes: one sweep over them per attribute missed
  // the cache on every point). Each array's block is first gathered into a small buffer, then
  // spread over the points.
  constexpr size_t kBlock = kDecodeBlock;
  float vals[kBlock];
  auto gather = [&](uint32_t array, size_t j0, size_t m) {
    gather_floats(raw, n, plane, shuffle, array, j0, m, vals);
  };
  for (size_t j0 = 0; j0 < n; j0 += kBlock) {
    const size_t m = std::min(n - j0, kBlock);
    Point* q = out + j0;
    for (size_t j = 0; j < m; ++j) {
      q[j].n[0] = q[j].n[1] = q[j].n[2] = 0;
      q[j].intensity = 0;
      q[j].rgb[0] = q[j].rgb[1] = q[j].rgb[2] = 0;
      q[j].flags = 0;
    }
    for (uint32_t k = 0; k < 3; ++k) {
      gather(k, j0, m);
      for (size_t j = 0; j < m; ++j) q[j].p[k] = info.origin[k] + double(vals[j]);
    }
    for (size_t j = 0; j < m; ++j)
      if (!finite_position(q[j])) fail_non_finite(path, info, j0 + j);
    uint32_t a = 3;
    if (attributes & kAttrNormal) {
      for (uint32_t k = 0; k < 3; ++k) {
        gather(a + k, j0, m);
        for (size_t j = 0; j < m; ++j) q[j].n[k] = vals[j];
      }
      a += 3;
    }
    if (attributes & kAttrIntensity) {
      gather(a, j0, m);
      for (size_t j = 0; j < m; ++j) q[j].intensity = vals[j];
      ++a;
    }
    if (attributes & kAttrColor)
      for (int k = 0; k < 3; ++k)
        for (size_t j = 0; j < m; ++j) q[j].rgb[k] = colour[size_t(k) * n + j0 + j];
  }
}

void check_and_decompress(const uint8_t* compressed, const ChunkInfo& info, uint64_t store_id,
                          uint64_t chunk_total, const std::string& path,
                          std::vector<uint8_t>& raw) {
  const std::string who =
      "chunk " + std::to_string(info.id) + " of " + std::to_string(chunk_total) + ": ";
  const uint64_t computed = xxh64(compressed, info.compressed_size, chunk_seed(store_id, info.id));
  if (computed != info.checksum)
    fail(path, info.offset,
         who + "checksum mismatch (recorded " + hex(info.checksum) + ", computed " + hex(computed) +
             "): the chunk is damaged, misplaced or from another store");
  raw.resize(info.raw_size);
  const int got = LZ4_decompress_safe(
      reinterpret_cast<const char*>(compressed), reinterpret_cast<char*>(raw.data()),
      static_cast<int>(info.compressed_size), static_cast<int>(info.raw_size));
  if (got < 0) fail(path, info.offset, who + "LZ4 data is malformed");
  if (uint32_t(got) != info.raw_size)
    fail(path, info.offset,
         who + "decompressed to " + std::to_string(got) + " bytes, expected " +
             std::to_string(info.raw_size));
}

}  // namespace format
}  // namespace specstream::store
