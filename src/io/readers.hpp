// Internal: the format readers and the checks every reader applies to a decoded point.
#pragma once

#include <cmath>
#include <memory>
#include <string>

#include "io/input_buffer.hpp"
#include "specstream/io/point_stream.hpp"

namespace specstream::io::detail {

std::unique_ptr<PointReader> make_ply_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options);
// `pts`: the file came as .pts (only changes CloudInfo::format).
std::unique_ptr<PointReader> make_xyz_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options, bool pts);
std::unique_ptr<PointReader> make_off_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options);
// LAS 1.0-1.4, point data formats 0-3 and 6-8 (las_reader.cpp).
std::unique_ptr<PointReader> make_las_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options);
// Leica PTX, ascii, any number of scans; the reader is also an io::ScanSource (ptx_reader.cpp).
std::unique_ptr<PointReader> make_ptx_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options);
// LAS 1.2 writer, point data format 2 (colour) or 0 (las_writer.cpp). `state`: a checkpoint
// to resume from, or nullptr for a fresh file (the same for every writer below).
std::unique_ptr<PointWriter> make_las_writer(const std::string& path, const WriteOptions& options,
                                             std::optional<uint64_t> count,
                                             const std::string* state);
// A point store as an output (store_writer.cpp): a path whose name ends in ".store".
bool is_store_path(const std::string& path);
std::unique_ptr<PointWriter> make_store_writer(const std::string& path,
                                               const WriteOptions& options,
                                               std::optional<uint64_t> count,
                                               const std::string* state);

enum class Invalid { None, Position, Normal };

// Applies the NaN/normal policy to one decoded point: a non-finite position or (when the cloud
// has normals) an unusable normal makes it invalid; a usable normal is scaled to unit length.
// Normals already unit within float precision are left untouched so round trips stay exact.
inline Invalid check_point(Point& q, bool has_normals) {
  if (!finite_position(q)) return Invalid::Position;
  if (has_normals) {
    if (!usable_normal(q.n)) return Invalid::Normal;
    const double l2 = double(q.n[0]) * q.n[0] + double(q.n[1]) * q.n[1] + double(q.n[2]) * q.n[2];
    if (std::fabs(l2 - 1.0) > 1e-6) {
      const double inv = 1.0 / std::sqrt(l2);
      for (float& c : q.n) c = static_cast<float>(c * inv);
    }
  }
  return Invalid::None;
}

std::string describe_invalid(const Point& q, Invalid why);

}  // namespace specstream::io::detail
