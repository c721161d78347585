// The records of the out-of-core BSP build's temporary partition files: one point of the input
// store in 28 bytes (36 when the store has intensity or colour; 4 more each when the store
// holds more than 2^32 points), instead of the 56 bytes of a decoded point and its index.
//
// The partition files are written once and read once per build, and at hundreds of millions
// of points they are the build's largest I/O (11 GB at 200 M points in the 56-byte form,
// beyond what the page cache absorbs, so the distribution pass waited on the disk). A record
// keeps what the store itself keeps: the position as float32 offsets from its input chunk's
// origin (the chunk is the point's index over the store's chunk size), the normal, and the
// optional attributes. Decoding computes origin + double(offset) as the store's decoder does,
// so it gives back the very doubles the passes saw: the tree, and every byte built from the
// records, are the same as with full records.
//
//   bytes  0.. 3  index of the point in the input store (uint32; 0..7, uint64, when the store
//                 holds more than 2^32 points, and every offset below 4 more)
//          4..15  position - chunk origin (3 x float32)
//         16..27  normal (3 x float32)
//         28..31  intensity (float32)             \ only when the store has intensity
//         32..34  colour (3 x uint8), 35: zero      / or colour
//
// (The index took 8 bytes until 2026-12; the distribution pass writes these files at the disk's
// pace, and 4 bytes of 32 are an eighth of its writes.)
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include "specstream/core/error.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/store/store.hpp"

namespace specstream::bsp::detail {

constexpr size_t kPartitionRecordMaxBytes = 40;

inline size_t partition_record_bytes(uint32_t attributes, bool wide_index) {
  return (wide_index ? 8 : 4) + ((attributes & (kAttrIntensity | kAttrColor)) ? 32 : 24);
}
// Whether a store's point indices need 8 bytes.
inline bool needs_wide_index(uint64_t points) {
  return points > (uint64_t(1) << 32);
}

// The float32 offset g from `origin` with origin + double(g) == p exactly, for a p that is
// origin + double(f) for some float f (every position a store decodes is). float(p - origin)
// is f, or (when f is tiny next to p, where p - origin is rounded) a neighbour of f that gives
// p back as well; the neighbours are tried in case of a tie. False when none gives p back
// (a position that did not come from this origin).
inline bool float_offset(double p, double origin, float& g) {
  const float c = static_cast<float>(p - origin);
  if (origin + double(c) == p) {
    g = c;
    return true;
  }
  for (float t : {std::nextafter(c, -INFINITY), std::nextafter(c, INFINITY)})
    if (origin + double(t) == p) {
      g = t;
      return true;
    }
  return false;
}

class PartitionCodec {
 public:
  // `wide_index`: 8-byte indices (what a store of more than 2^32 points needs; a test may ask
  // for them on any store).
  explicit PartitionCodec(const store::StoreReader& in)
      : PartitionCodec(in, needs_wide_index(in.count())) {}
  PartitionCodec(const store::StoreReader& in, bool wide_index)
      : wide_(wide_index),
        at_(wide_index ? 8 : 4),
        bytes_(partition_record_bytes(in.attributes(), wide_index)),
        chunk_points_(std::max<uint64_t>(1, in.chunk_points())) {
    if (!wide_index && needs_wide_index(in.count()))
      throw Error("internal: 4-byte partition indices for a store of " +
                  std::to_string(in.count()) + " points");
    const uint64_t chunks = in.chunk_count();
    origins_.resize(3 * chunks);
    first_.resize(chunks);
    regular_ = true;
    for (uint64_t c = 0; c < chunks; ++c) {
      const store::ChunkInfo& ci = in.chunk_info(c);
      for (int k = 0; k < 3; ++k) origins_[3 * c + size_t(k)] = ci.origin[k];
      first_[c] = ci.first_point;
      regular_ = regular_ && ci.first_point == c * chunk_points_;
    }
  }

  size_t bytes() const { return bytes_; }

  // The chunk of the store that holds point `idx` (clamped to the store's chunks: a damaged
  // file of a build that does not hash its files must not make decode read out of bounds).
  uint64_t chunk_of(uint64_t idx) const {
    if (first_.empty()) return 0;
    if (regular_) return std::min<uint64_t>(idx / chunk_points_, first_.size() - 1);
    const auto it = std::upper_bound(first_.begin(), first_.end(), idx);
    return it == first_.begin() ? 0 : uint64_t(it - first_.begin()) - 1;
  }

  // Point `idx` of chunk `chunk`, as the store decoded it, into bytes() bytes at `out`.
  void encode(const Point& p, uint64_t idx, uint64_t chunk, std::byte* out) const {
    const double* o = &origins_[3 * chunk];
    float rel[3];
    for (int k = 0; k < 3; ++k)
      if (!float_offset(p.p[k], o[k], rel[k]))
        throw Error("internal: point " + std::to_string(idx) +
                    " is not a float offset from its chunk's origin");
    if (wide_) {
      std::memcpy(out, &idx, 8);
    } else {
      const auto narrow = uint32_t(idx);
      std::memcpy(out, &narrow, 4);
    }
    std::memcpy(out + at_, rel, 12);
    std::memcpy(out + at_ + 12, p.n, 12);
    if (bytes_ > at_ + 24) {
      std::memcpy(out + at_ + 24, &p.intensity, 4);
      std::memcpy(out + at_ + 28, p.rgb, 3);
      out[at_ + 31] = std::byte{0};
    }
  }

  // The point and index a record holds (the fields the store lacks are zero, as decoded).
  void decode(const std::byte* in, Point& p, uint64_t& idx) const {
    if (wide_) {
      std::memcpy(&idx, in, 8);
    } else {
      uint32_t narrow;
      std::memcpy(&narrow, in, 4);
      idx = narrow;
    }
    float rel[3];
    std::memcpy(rel, in + at_, 12);
    const double* o = origins_.empty() ? kZero : &origins_[3 * chunk_of(idx)];
    for (int k = 0; k < 3; ++k) p.p[k] = o[k] + double(rel[k]);
    std::memcpy(p.n, in + at_ + 12, 12);
    if (bytes_ > at_ + 24) {
      std::memcpy(&p.intensity, in + at_ + 24, 4);
      std::memcpy(p.rgb, in + at_ + 28, 3);
    } else {
      p.intensity = 0;
      p.rgb[0] = p.rgb[1] = p.rgb[2] = 0;
    }
    p.flags = 0;
  }

 private:
  static constexpr double kZero[3] = {0, 0, 0};
  bool wide_;
  size_t at_;  // where the position starts: after the index
  size_t bytes_;
  uint64_t chunk_points_;
  bool regular_ = true;
  std::vector<double> origins_;  // 3 per chunk
  std::vector<uint64_t> first_;  // first point per chunk
};

}  // namespace specstream::bsp::detail
