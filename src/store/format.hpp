// Internal: the byte layout of the store's two files (docs/store-format.md) and the chunk
// codec. Shared by the writer, the reader and the tests; not part of the public API.
#pragma once

#include <bit>
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "specstream/store/store.hpp"

namespace specstream::store::format {

static_assert(std::endian::native == std::endian::little,
              "the store codec copies little-endian fields directly; port it for big-endian");

// First byte non-ASCII, then a name, CR LF, ^Z, LF: catches text-mode transfers and
// truncation to 7 bits, and `file`/`head` show what the file is.
inline constexpr uint8_t kManifestMagic[8] = {0x89, 'S', 'S', 'M', '\r', '\n', 0x1a, '\n'};
inline constexpr uint8_t kPointsMagic[8] = {0x89, 'S', 'S', 'P', '\r', '\n', 0x1a, '\n'};

inline constexpr uint32_t kManifestHeaderBytes = 128;
inline constexpr uint32_t kChunkEntryBytes = 104;
inline constexpr uint32_t kManifestTrailerBytes = 8;
inline constexpr uint32_t kPointsHeaderBytes = 32;
inline constexpr uint32_t kFlagShuffle = 1u << 0;
inline constexpr uint32_t kKnownFlags = kFlagShuffle;
inline constexpr uint32_t kKnownAttributes = kAttrNormal | kAttrColor | kAttrIntensity;
// Refuse to read a manifest larger than this (a 1e11-point store needs ~160 MB).
inline constexpr uint64_t kMaxManifestBytes = 1ull << 30;

struct Manifest {
  uint64_t store_id = 0;
  uint64_t point_count = 0;
  uint32_t attributes = 0;
  uint32_t flags = 0;
  uint32_t chunk_points = kDefaultChunkPoints;
  Box3 bounds;
  uint64_t points_file_size = kPointsHeaderBytes;
  uint64_t raw_total = 0;
  std::vector<ChunkInfo> chunks;  // first_point and id are derived, not stored
};

std::vector<uint8_t> serialize_manifest(const Manifest& m);
// Validates everything that can be checked without points.bin; throws FormatError naming
// `path` and the byte offset of the offending field.
Manifest parse_manifest(const uint8_t* data, size_t size, const std::string& path);

void write_points_header(uint8_t out[kPointsHeaderBytes], uint64_t store_id);
// Checks the header of points.bin against the manifest's store id.
void check_points_header(const uint8_t* data, size_t size, uint64_t store_id,
                         const std::string& path);

// Number of float32 arrays and of u8 arrays in the raw layout.
uint32_t float_arrays(uint32_t attributes);
uint32_t byte_arrays(uint32_t attributes);

// Encodes n points (n >= 1) into the raw layout, byte-plane shuffled if asked. Sets
// info.origin, info.bounds, info.point_count and info.raw_size; `raw` is resized.
void encode_raw(const Point* points, uint32_t n, uint32_t attributes, bool shuffle,
                ChunkInfo& info, std::vector<uint8_t>& raw);
// Decodes the raw layout (exactly info.raw_size bytes) into info.point_count points.
void decode_raw(const uint8_t* raw, const ChunkInfo& info, uint32_t attributes, bool shuffle,
                Point* out, const std::string& path);

// The positions' float32 offsets from info.origin, x[n] then y[n] then z[n]: origin + double(
// offset) is the position decode_raw gives (checked finite the same way).
void decode_raw_position_offsets(const uint8_t* raw, const ChunkInfo& info, uint32_t attributes,
                                 bool shuffle, float* xyz, const std::string& path);

// Verifies the checksum of a chunk's compressed bytes and decompresses them into `raw`
// (resized to exactly info.raw_size), requiring the exact size. Throws FormatError naming
// `path`, the chunk and its offset.
void check_and_decompress(const uint8_t* compressed, const ChunkInfo& info, uint64_t store_id,
                          uint64_t chunk_total, const std::string& path,
                          std::vector<uint8_t>& raw);

}  // namespace specstream::store::format
