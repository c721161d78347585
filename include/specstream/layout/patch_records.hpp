// The persisted patch record file: everything the processing stages need about every patch.
//
// Preprocessing (layout, SDA, grids, blending weights) runs once and writes one record per
// patch, in patch-id order, to one file; the processing flow graph then reads records randomly
// by id (a patch and its neighbours), many times, for as many filters as the user runs on the
// same layout. So the file is write-once and append-only, read randomly, and every record is
// independently compressed (LZ4) and checksummed (xxHash64, seeded by the file id and the
// record id, so a record moved or copied from another file fails too). An index at the end
// (offset, sizes, checksum per record) makes a read one pread + one decompression.
//
//   layout::PatchRecordWriter w("job/patches.rec", file_id);
//   for (...) w.append(record);             // ids 0, 1, 2, ... in order
//   w.commit();                             // the file appears atomically under its name
//
//   layout::PatchRecordReader r("job/patches.rec");   // validates header + index
//   layout::PatchRecord rec;
//   r.read(17, rec);                        // thread-safe; reuses rec's vectors
//
// The byte layout is specified in docs/patch-record-format.md. Every field round-trips
// bit-exactly (doubles and floats are stored as their bit patterns).
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "specstream/geom/miniball.hpp"
#include "specstream/sda/sda.hpp"

namespace specstream::layout {

inline constexpr uint32_t kPatchRecordVersion = 1;
// Hard bounds a reader enforces on decoded fields before allocating anything.
inline constexpr uint32_t kMaxRecordRawBytes = 1u << 30;  // 1 GiB decoded per record
inline constexpr int kMaxGridSide = 1 << 16;

// Seed of record `id`'s checksum: binds a record to its file and its position in it. The index
// checksum is seeded by file_id itself (docs/patch-record-format.md).
uint64_t record_seed(uint64_t file_id, uint32_t id);

// A contiguous range of the BSP-ordered point store: [begin, begin + count).
struct PointRange {
  uint64_t begin = 0;
  uint32_t count = 0;
  bool operator==(const PointRange&) const = default;
};

struct PatchRecord {
  uint32_t id = 0;
  sda::PatchFrame frame;
  sda::Rect2 interior, extended;  // in the frame's (u, v)
  double spacing = 0;             // local point spacing, model units
  geom::NormalCone cone;
  double sda_rms = 0;                       // RMS residual of the SDA fit, model units
  sda::HeightGrid grid;                     // the SDA height grid over `extended` (unfiltered)
  sda::HeightGrid weight;                   // the blending function over `extended`
  std::vector<PointRange> interior_ranges;  // the patch's own points, ascending, disjoint
  std::vector<uint64_t> overlap_ids;        // store indices of overlap samples, ascending
  std::vector<uint32_t> neighbours;         // patch ids, ascending

  uint64_t interior_count() const;
};

// Bit-exact equality of every field (floats and doubles compared as bit patterns, so NaN
// payloads and -0.0 count). For tests and for callers that check a re-written file.
bool identical(const PatchRecord& a, const PatchRecord& b);

// Appends records with ids 0, 1, 2, ... in order (throws Error if an id is out of order, or
// if a record breaks a rule of the format: ranges not ascending/disjoint, ids not ascending,
// grid h size != nu * nv, a side beyond kMaxGridSide, ...). Each record is serialised
// little-endian (float arrays byte-shuffled, overlap ids delta + varint encoded), compressed
// with LZ4 and checksummed; the index is written at the end on commit(); the file appears
// atomically on commit() (fileio::AtomicFile). Destroyed without commit(), nothing is left.
// Memory: the current record's buffers plus 32 bytes of index per record.
// Same records + same file_id => byte-identical file.
class PatchRecordWriter {
 public:
  // `temp_path` empty: "<path>.tmp.<pid>"; a resumable job passes a fixed temporary name.
  explicit PatchRecordWriter(std::string path, uint64_t file_id = 0, std::string temp_path = "");
  ~PatchRecordWriter();
  PatchRecordWriter(const PatchRecordWriter&) = delete;
  PatchRecordWriter& operator=(const PatchRecordWriter&) = delete;

  void append(const PatchRecord& r);
  void commit();
  uint64_t count() const;
  uint64_t bytes_written() const;  // header + records so far (the index comes on commit)
  const std::string& path() const;

  // ---- resumable writing (crash safety) ----
  // Flushes and fsyncs the temporary file and returns the writer's state as an opaque,
  // self-checksummed blob: file id, durable length, the index entries so far and the count.
  std::string checkpoint();
  // Continues from a checkpoint blob: validates it (FormatError "patch record writer
  // checkpoint: ..."), reopens `temp_path`, requires it to hold at least the durable length
  // and truncates it to that, re-verifies the checksum of every record up to the checkpoint
  // by reading it (FormatError naming the file, record id and byte offset). Appending the
  // remaining records and commit() gives a file byte-identical to one written in one go.
  static std::unique_ptr<PatchRecordWriter> resume(std::string path, const std::string& state,
                                                   std::string temp_path);
  // Closes the temporary and leaves it in place, as a killed process would (for tests).
  void abandon();

 private:
  PatchRecordWriter();
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Random access by id. Opening validates the header, the file size against the index and the
// index checksum and every index entry (offsets contiguous, sizes bounded); read() validates the
// record's checksum, its exact decompressed size and every length inside it against the bytes
// that remain, before allocating. Errors are FormatError naming the file, the record id and the
// byte offset. All const methods are thread-safe (pread; no shared mutable state).
class PatchRecordReader {
 public:
  explicit PatchRecordReader(const std::string& path);
  ~PatchRecordReader();
  PatchRecordReader(const PatchRecordReader&) = delete;
  PatchRecordReader& operator=(const PatchRecordReader&) = delete;

  uint32_t count() const;
  uint64_t file_id() const;
  const std::string& path() const;
  PatchRecord read(uint32_t id) const;             // decoded record
  void read(uint32_t id, PatchRecord& out) const;  // reuses out's capacity
  uint64_t record_bytes(uint32_t id) const;        // compressed size (for cache accounting)
  uint64_t record_raw_bytes(uint32_t id) const;    // decoded (serialised) size
  uint64_t interior_count(uint32_t id) const;      // from the index, without decoding
  uint64_t file_bytes() const;

  struct Damage {
    uint32_t record;
    uint64_t offset;      // byte offset of the record in the file
    std::string message;  // the full error a read() gives
  };
  std::vector<Damage> verify() const;  // reads every record; reports all damaged ones

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace specstream::layout
