// Out-of-core normal estimation and orientation: a point store of any size -> a new store with
// a PCA normal per point, in bounded memory.
//
// The cloud is partitioned by the out-of-core BSP (bsp::build_blocks) into fixed-size blocks.
// Every block is estimated in core over the block PLUS A HALO: the points of the other blocks
// within a halo width h of the block's box. A point's kNN answer over block + halo is provably
// the answer over the whole cloud when its k-th distance is <= h (any point left out is more
// than h away); the few points that fail the test are redone with a halo as wide as their
// k-th distance (an upper bound of the true one), or by a brute-force scan of the chunks in
// reach. So the normals are exactly those of the in-core estimate_normals on the same points
// in the same order (bit for bit: same neighbours, same ties, same fit) — whatever the block
// size, the memory budget or the thread count.
//
// Orientation:
//   * towards `viewpoint`, or towards the input store's own normals (`orient_like_input`:
//     each estimate is flipped to agree with the stored normal, e.g. the direction to the
//     scanner that `import` writes for PTX scans) — per point, in the same pass;
//   * else propagated: inside a block over the spanning tree of the in-core code
//     (orient_by_propagation), which splits the block into connected PIECES each oriented from
//     its own highest point; then the pieces are oriented relative to each other over a
//     maximum spanning tree of the piece graph whose edge P-Q carries the summed agreement of
//     the exact kNN edges between P and Q's points (across block borders), grown from the
//     piece with the highest point of each component (turned to +z, as in core), ties broken
//     by piece id. A piece attached by an edge whose mean agreement is below 0.5 in magnitude
//     is reported unconfident (its points are counted in `unconfident`).
// Every block is a pure function of the input, blocks run in a TBB pipeline and their results
// are written in block order, so the output store is byte-identical for any memory budget or
// thread count. Its points are in BSP block order (the order the spectral pipeline wants).
//
//   normals::OutOfCoreParams p;  p.memory = 512ull << 20;
//   normals::OutOfCoreStats s = normals::estimate_normals_store("raw.store", "n.store", p);
#pragma once

#include <cstdint>
#include <string>

#include <array>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/normals/normals.hpp"
#include "specstream/store/store.hpp"

namespace specstream::normals {

struct OutOfCoreParams {
  // k, radius, orient_k, orient, viewpoint as in core. `views` (index ranges) are refused:
  // the BSP reorders the points; use orient_like_input with per-point view directions.
  NormalParams normals;
  // Flip every estimate to agree with the input's stored normal (the input must have normals;
  // a stored normal is a hint of the side the point was seen from). Overrides propagation.
  bool orient_like_input = false;
  // Points per BSP block. A parameter of the propagated orientation (pieces live in blocks);
  // the PCA normals do not depend on it. Never derived from the memory budget.
  uint32_t block_points = 65536;
  uint64_t memory = 1ull << 30;  // budget for private memory (bytes)
  uint32_t chunk_points = 0;     // of the output store; 0 = the input's
  bool replace_existing = false; // replace an existing store at the output path
  std::string temp_dir;          // temporary files; "" = "<output>.tmp-normals"
};

struct OutOfCoreStats {
  NormalStats normals;           // the in-core counters, for the whole cloud
  uint32_t blocks = 0;
  double halo_width = 0;         // the initial halo (model units)
  uint64_t halo_points = 0;      // halo points gathered, summed over blocks
  uint64_t widened_blocks = 0;   // blocks regathered with a wider halo
  uint64_t brute_force_points = 0;  // points whose neighbours were found by scanning chunks
  uint64_t pieces = 0;           // connected pieces of the in-block orientation graphs
  uint64_t cross_edges = 0;      // kNN edges between blocks (orientation evidence)
  uint64_t flipped_pieces = 0;
  uint64_t unconfident_pieces = 0;
  uint32_t blocks_in_flight = 0;
  double seconds_bsp = 0, seconds_estimate = 0, seconds_orient = 0, seconds_write = 0,
         seconds_total = 0;
  uint64_t peak_private = 0;     // largest RssAnon sampled while it ran (bytes)
};

// Smallest memory budget estimate_normals_* accept for these parameters and this input.
uint64_t min_normals_memory(const store::StoreReader& input, const OutOfCoreParams& params);

// From a store in any order: builds the BSP blocks (temporary), estimates, orients and writes
// `output_store` (points in BSP block order, attributes of the input + normals).
OutOfCoreStats estimate_normals_store(const std::string& input_store,
                                      const std::string& output_store,
                                      const OutOfCoreParams& params);

// The same on a BSP-ordered store and its block tree (bsp::build_blocks' output): point i of
// `output_store` is point i of `bsp_store` with its normal. params.block_points is unused.
OutOfCoreStats estimate_normals_blocks(const store::StoreReader& bsp_store,
                                       const bsp::BlockTree& tree,
                                       const std::string& output_store,
                                       const OutOfCoreParams& params);

// ---- for the commands -----------------------------------------------------------------------
struct HintImport {
  uint64_t points = 0, dropped = 0;
  uint64_t scans = 0;      // scans whose points got view directions
  uint32_t attributes = 0; // of the store written
};
// Streams `reader` into a new store at `store_dir`. With `scan_hints` and a reader that records
// scanner positions (io::ScanSource: PTX), every point's normal is set to the unit direction
// from the point to its scanner (and the store gets normals), so that orient_like_input turns
// every estimate towards its scanner after the BSP has reordered the points.
HintImport import_with_scan_hints(io::PointReader& reader, const std::string& store_dir,
                                  const store::WriterOptions& options, bool scan_hints);

// "x,y,z" -> three finite numbers; UsageError naming --viewpoint otherwise.
std::array<double, 3> parse_viewpoint(const std::string& text);

// One line: points, k, how they were oriented, unconfident, blocks, time, rate, peak memory.
std::string describe(const OutOfCoreStats& stats, uint32_t k);

}  // namespace specstream::normals
