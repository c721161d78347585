// Streaming point readers and writers: the interface every file format implements.
//
// A reader yields points in batches (one virtual call per batch, never per point) and never
// holds the whole file. A writer appends batches and makes its file appear atomically on
// commit(); destroyed without commit(), it leaves nothing behind (see core/file_io.hpp).
//
//   auto reader = io::open_point_reader("scan.ply");
//   std::vector<Point> batch(65536);
//   while (size_t n = reader->read(batch.data(), batch.size())) { ... }
//
// Formats are chosen by extension (.ply, .xyz/.pts/.txt, .off) or sniffed from the content.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "specstream/core/file_io.hpp"
#include "specstream/geom/point.hpp"

namespace specstream::io {

struct CloudInfo {
  std::string format;              // "ply-ascii", "ply-binary-le", "ply-binary-be", "xyz", "off"
  std::optional<uint64_t> count;   // declared point count where the format states one
  uint32_t attributes = 0;         // Attribute mask of fields present in the file
  std::vector<std::string> comments;  // PLY `comment` lines / leading `#` lines of text files
};

// What readers do with points whose position is NaN/Inf, or whose normal is zero/non-finite.
struct ReadOptions {
  bool drop_invalid = true;  // true: drop and count them; false: throw FormatError at the first
  // Size of the reader's input buffer (the reader's whole working set besides the caller's
  // batch); also the longest accepted text line. Small inputs get a buffer just their size.
  size_t buffer_bytes = size_t(1) << 20;
};

class PointReader {
 public:
  virtual ~PointReader() = default;
  virtual const CloudInfo& info() const = 0;
  // Reads up to `max` points into `out`; returns how many; 0 means end of input.
  // Throws FormatError (file + line or byte offset + what was expected) on malformed input.
  virtual size_t read(Point* out, size_t max) = 0;
  // Points skipped so far because of non-finite positions or unusable normals.
  virtual uint64_t dropped_points() const = 0;
  // Skips the next n points as read() would return them (so dropped invalid points are not
  // counted in n), e.g. to continue an import after a resume. Stops early at end of input.
  // Default: reads into a bounded scratch buffer and discards; binary formats whose point
  // offsets are computable may seek instead.
  virtual void skip(uint64_t n);
};

std::unique_ptr<PointReader> open_point_reader(const std::string& path,
                                               const ReadOptions& options = {});
// Same, on an arbitrary byte source (fuzz targets, tests); `format_hint` as by extension.
std::unique_ptr<PointReader> open_point_reader(std::unique_ptr<fileio::ByteSource> source,
                                               const std::string& format_hint,
                                               const ReadOptions& options = {});

// The format named by a path's extension, lower case: "ply", "xyz", "pts", "txt", "csv", "off",
// or "" when the extension is none of these.
std::string format_from_extension(const std::string& path);

struct WriteOptions {
  bool ascii = false;       // PLY: ascii instead of binary little-endian
  uint32_t attributes = 0;  // which optional fields to write (normals, colour, intensity)
  std::vector<std::string> comments;  // written as PLY `comment` lines / `#` lines in XYZ
  // Temporary name the file (or, for a .store, directory) is written under before commit();
  // empty = the default "<path>.tmp.<pid>". A resumable job passes a fixed name.
  std::string temp_path = {};
};

class PointWriter {
 public:
  virtual ~PointWriter() = default;
  virtual void write(const Point* points, size_t n) = 0;
  // Finishes the file and renames it into place. Throws if the number of points written
  // differs from the count announced at creation (when one was given).
  virtual void commit() = 0;
  // Makes everything written so far durable (flush + fsync) and returns the writer's state as
  // an opaque, self-checksummed blob for resume_point_writer(). Throws Error for a writer that
  // cannot resume (PLY without a known count spools its body).
  virtual std::string checkpoint() = 0;
  // Closes the output and leaves its temporary in place, as a killed process would (tests).
  virtual void abandon() = 0;
};

// `count`: the number of points that will be written, if known (PLY needs it in its header;
// without it the PLY writer spools the body to a temporary file first).
// A path ending in ".store" writes a point store (store::StoreWriter, default options).
std::unique_ptr<PointWriter> create_point_writer(const std::string& path,
                                                 const WriteOptions& options,
                                                 std::optional<uint64_t> count = std::nullopt);

// Continues a writer from a checkpoint() blob taken by a writer created with the same path,
// options (including temp_path) and count, in this or an earlier (killed) process. What was
// written after the checkpoint is cut off; writing the rest and commit() gives a file
// byte-identical to an uninterrupted write. Throws FormatError for a damaged blob or
// temporary, Error for a writer that cannot resume.
std::unique_ptr<PointWriter> resume_point_writer(const std::string& path,
                                                 const WriteOptions& options,
                                                 std::optional<uint64_t> count,
                                                 const std::string& state);

}  // namespace specstream::io
