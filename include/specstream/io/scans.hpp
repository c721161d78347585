// Scanner positions of range scans, for readers of formats that record them (PTX).
//
// A terrestrial scan is taken from one place, so every point of a scan was seen from its
// scanner: that position is the best viewpoint for orienting the scan's normals. Readers of
// such formats implement ScanSource beside PointReader; `scan_source(reader)` finds it. Each
// scan covers a contiguous range of the points the reader returns, in order:
//
//   auto reader = io::open_point_reader("site.ptx");
//   ... read all points into `pts` ...
//   for (const io::ScanOrigin& s : io::scan_source(*reader)->scans())
//     views.push_back({s.first_point, s.first_point + s.points, s.position});
#pragma once

#include <cstdint>
#include <vector>

#include "specstream/io/point_stream.hpp"

namespace specstream::io {

struct ScanOrigin {
  // Where the scanner stood, in the coordinates of the returned points: the scan's transform
  // applied to the origin of the scanner's own frame (where its points are measured from).
  double position[3] = {0, 0, 0};
  // The "registered scanner position" written in the file's header, as is.
  double header_position[3] = {0, 0, 0};
  uint64_t first_point = 0;    // index of the scan's first returned point in the stream
  uint64_t points = 0;         // points returned for this scan (empty and dropped ones excluded)
  uint64_t empty_returns = 0;  // `0 0 0` lines (no return) skipped
  uint64_t declared = 0;       // rows * columns of the scan's header
};

class ScanSource {
 public:
  virtual ~ScanSource() = default;
  // The scans met so far: complete once read() has returned 0. A scan's entry appears when
  // its header is read, and its `points` grows while its body is read.
  virtual const std::vector<ScanOrigin>& scans() const = 0;
};

// The reader's scan list, or nullptr if its format records no scanner positions.
inline const ScanSource* scan_source(const PointReader& reader) {
  return dynamic_cast<const ScanSource*>(&reader);
}

}  // namespace specstream::io
