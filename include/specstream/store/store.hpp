// The point store: a directory holding a cloud in fixed-size, independently LZ4-compressed,
// checksummed chunks, read back through a read-only memory map and a bounded chunk cache.
//
// Why: every later stage (BSP build, layout, filtering) streams or randomly revisits the cloud
// many times; a chunked store makes each visit one index lookup plus one decompression, keeps
// the working set bounded by the cache size, and turns every kind of on-disk damage (bit rot,
// truncation, swapped or foreign chunks) into a clear error naming the file, chunk and offset.
//
//   store::StoreWriter w("scan.store", kAttrNormal);          // writes into scan.store.tmp.<pid>/
//   w.append(points.data(), points.size());                    // any number of times
//   w.commit();                                                // atomically renamed into place
//
//   store::StoreReader r("scan.store");                        // validates before mapping
//   auto c = r.chunk(3);                                       // decoded, cached (LRU)
//   r.for_each_chunk([](const store::ChunkView& v) { ... });  // sequential, no cache churn
//
// The byte layout is specified in docs/store-format.md. Positions are stored as float32
// relative to a per-chunk double origin (the centre of the chunk's bounding box): per axis
// the decoded error is at most 2^-24 * (chunk extent / 2) + 2^-52 * |coordinate|, i.e. under
// 30 micrometres for a chunk spanning 1 km. Normals, colours and intensities are exact.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "specstream/geom/box.hpp"
#include "specstream/geom/point.hpp"

namespace specstream::store {

inline constexpr uint32_t kFormatVersion = 1;
inline constexpr uint32_t kDefaultChunkPoints = 65536;
inline constexpr uint32_t kMaxChunkPoints = 1u << 24;
inline constexpr const char* kManifestName = "manifest.bin";
inline constexpr const char* kPointsName = "points.bin";

// Bytes one point occupies in a chunk's raw (uncompressed) layout for an attribute mask.
uint32_t raw_bytes_per_point(uint32_t attributes);

// True when `dir` is a directory holding a manifest.bin (it may still be damaged).
bool is_store(const std::string& dir);

struct ChunkInfo {
  uint64_t id = 0;
  uint64_t offset = 0;           // byte offset of the compressed bytes in points.bin
  uint32_t compressed_size = 0;  // bytes in points.bin
  uint32_t raw_size = 0;         // bytes after LZ4 decompression
  uint32_t point_count = 0;
  uint64_t first_point = 0;      // index of the chunk's first point in the store
  double origin[3] = {0, 0, 0};  // positions are stored as float32 relative to this
  Box3 bounds;                   // of the original double positions
  uint64_t checksum = 0;         // xxHash64 of the compressed bytes (seed: see chunk_seed)
};

// Seed of a chunk's checksum: binds the chunk to its store and its position in it.
uint64_t chunk_seed(uint64_t store_id, uint64_t chunk_id);

// ---- writer ------------------------------------------------------------------------------
struct WriterOptions {
  uint32_t chunk_points = kDefaultChunkPoints;
  // Byte-plane shuffle of the float arrays before LZ4 (flag in the manifest). Measured on a
  // scan-ordered surface: ratio 1.66 -> 2.83 and faster overall (less for LZ4 to emit/write).
  bool shuffle = true;
  // 0: derive deterministically from the content (xxHash64 of chunk 0's raw bytes), so the
  // same input gives a byte-identical store. Pass a job fingerprint to make it distinct.
  uint64_t store_id = 0;
  // Replace an existing *store* at `dir`. A non-store directory or file is always refused.
  bool replace_existing = false;
  // Chunks compressed per parallel batch; 0 = 2 x the TBB concurrency. Never changes bytes.
  uint32_t batch_chunks = 0;
  // Temporary directory the store is written into; empty = "<dir>.tmp.<pid>". A resumable
  // job passes a fixed name so a later process finds it again (StoreWriter::resume).
  std::string temp_dir = {};
};

struct WriteSummary {
  uint64_t points = 0;
  uint64_t chunks = 0;
  uint64_t raw_bytes = 0;         // sum of chunk raw sizes
  uint64_t compressed_bytes = 0;  // sum of chunk compressed sizes
  uint64_t file_bytes = 0;        // points.bin + manifest.bin
};

// Writes a store into "<dir>.tmp.<pid>/" and renames that directory to `dir` on commit().
// Chunks are compressed in parallel (TBB) in the background while the caller appends, and
// written in order with plain write(2) through fileio; memory is O(batch_chunks) chunks.
// Destroyed without commit(), it removes the temporary directory: nothing is left.
class StoreWriter {
 public:
  StoreWriter(std::string dir, uint32_t attributes, const WriterOptions& options = {});
  ~StoreWriter();
  StoreWriter(const StoreWriter&) = delete;
  StoreWriter& operator=(const StoreWriter&) = delete;

  // Positions must be finite; throws Error otherwise (and when a chunk's coordinates span
  // more than float32 can hold relative to its centre).
  void append(const Point* points, size_t n);
  WriteSummary commit();
  uint64_t count() const;
  const std::string& dir() const;
  const std::string& temp_dir() const;

  // ---- resumable writing (crash safety) ----
  // Waits until every full chunk appended so far is compressed and written, fsyncs
  // points.bin and returns the writer's whole state as an opaque, self-checksummed blob: the
  // options that affect bytes, the attributes, the store id (or that it is not fixed yet),
  // the chunk directory so far, the durable size of points.bin, the count and the raw points
  // of the not-yet-full chunk. Cost: O(chunk directory + one chunk); nothing is reread. A job
  // stores the blob (fsynced) and may later pass it to resume() in another process.
  std::string checkpoint();
  // Continues a writer from a checkpoint blob: validates it (FormatError "store writer
  // checkpoint: ..." if damaged or of another version), reopens options.temp_dir (the same
  // temp_dir the checkpointed writer used), requires points.bin to hold at least the durable
  // size and truncates it to that, re-verifies the checksum of every chunk written up to the
  // checkpoint by reading its compressed bytes (FormatError naming the file, chunk and byte
  // offset), then continues. Appending the rest and commit() gives a store byte-identical to
  // one written in one go. The byte-affecting options (chunk_points, shuffle, store_id) come
  // from the blob; `options` supplies temp_dir, batch_chunks and replace_existing. A resumed
  // writer destroyed without commit() removes the temporary, like any writer.
  static std::unique_ptr<StoreWriter> resume(std::string dir, const std::string& state,
                                             const WriterOptions& options);
  // Stops background work and leaves the temporary directory in place, as a killed process
  // would (tests use it to simulate a kill). The writer is unusable afterwards.
  void abandon();

 private:
  StoreWriter();
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// ---- reader ------------------------------------------------------------------------------
struct ReaderOptions {
  uint64_t cache_bytes = 128ull << 20;  // bound on decoded chunks held by the LRU cache
};

struct DecodedChunk {
  uint64_t id = 0;
  uint64_t first_point = 0;
  std::vector<Point> points;
  uint64_t bytes() const { return sizeof(DecodedChunk) + points.capacity() * sizeof(Point); }
};

struct ChunkView {
  uint64_t id = 0;
  uint64_t first_point = 0;
  const Point* points = nullptr;
  size_t size = 0;
};

struct CacheStats {
  uint64_t bytes = 0;    // decoded bytes held by the cache now (DecodedChunk::bytes())
  uint64_t entries = 0;
  uint64_t peak_bytes = 0;
  uint64_t hits = 0, misses = 0;
};

struct ChunkDamage {
  std::string file;
  uint64_t chunk = 0;
  uint64_t offset = 0;  // byte offset in `file`
  std::string message;  // the full error message a normal read gives
};

struct VerifyReport {
  uint64_t chunks_checked = 0;
  uint64_t points_checked = 0;
  std::vector<ChunkDamage> damaged;
  bool ok() const { return damaged.empty(); }
};

// Opens a store read-only. The manifest is validated completely (magic, version, checksum,
// every field against every other and against the size of points.bin) before points.bin is
// mapped, so a truncated or damaged store is a FormatError, never SIGBUS. (A file truncated
// by another process *while* mapped can still fault; stores are write-once.)
// All const methods are thread-safe.
class StoreReader {
 public:
  explicit StoreReader(const std::string& dir, const ReaderOptions& options = {});
  ~StoreReader();
  StoreReader(const StoreReader&) = delete;
  StoreReader& operator=(const StoreReader&) = delete;

  const std::string& dir() const;
  uint64_t count() const;
  uint32_t attributes() const;
  const Box3& bounds() const;
  uint64_t store_id() const;
  uint32_t chunk_points() const;  // nominal points per chunk (the last may hold fewer)
  bool shuffled() const;
  uint64_t chunk_count() const;
  const ChunkInfo& chunk_info(uint64_t i) const;
  uint64_t raw_bytes() const;         // sum of raw chunk sizes
  uint64_t compressed_bytes() const;  // sum of compressed chunk sizes

  // Decoded chunk through the LRU cache. Throws FormatError (file, chunk, offset) if the
  // chunk fails its checksum or does not decompress to exactly its recorded size.
  std::shared_ptr<const DecodedChunk> chunk(uint64_t i) const;
  // Decodes into `out` (resized), bypassing the cache: for one-pass streaming.
  void decode_chunk(uint64_t i, std::vector<Point>& out) const;
  // The positions alone (the same doubles decode_chunk gives), checked the same way.
  void decode_positions(uint64_t i, std::vector<PointPosition>& out) const;
  // The positions as the chunk keeps them: float32 offsets from chunk_info(i).origin, x[n] then
  // y[n] then z[n] (resized to 3 n); origin + double(offset) is the decoded position.
  void decode_position_offsets(uint64_t i, std::vector<float>& xyz) const;
  // The positions of a chunk's offsets (as decode_position_offsets gives them): origin +
  // double(offset), into `out` (resized to the chunk's point count).
  static void positions_from_offsets(const ChunkInfo& info, const std::vector<float>& xyz,
                                     std::vector<PointPosition>& out);
  // Every chunk in order through one reused buffer (the cache is not touched).
  void for_each_chunk(const std::function<void(const ChunkView&)>& fn) const;
  // Checks and decodes every chunk; reports all damaged ones instead of stopping at the first.
  VerifyReport verify() const;
  // The same for chunks [first, end) only (clamped to the store), e.g. the chunks a change
  // can have touched; chunks_checked and points_checked count just those.
  VerifyReport verify(uint64_t first, uint64_t end) const;

  CacheStats cache_stats() const;
  void clear_cache() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// ---- summaries ---------------------------------------------------------------------------
// Mean nearest-neighbour distance over up to `max_queries` evenly spaced points of the middle
// chunk, searched among all points of that chunk with a uniform grid hash (cell size from
// the chunk's two largest extents, sqrt(e1*e2/n)). Exact for that chunk; it equals the cloud's
// spacing when chunks are spatially coherent (scan order, BSP order) and over-estimates it when
// the points were stored in random order.
struct SpacingEstimate {
  double mean_nn = 0;    // model units; 0 for an empty store or coincident points
  uint64_t chunk = 0;    // the chunk sampled
  uint64_t queries = 0;  // points whose nearest neighbour was found
};
SpacingEstimate estimate_spacing(const StoreReader& reader, size_t max_queries = 2000);

}  // namespace specstream::store
