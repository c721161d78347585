// Out-of-core BSP build: a point store in any order -> a BSP-ordered store whose points are
// grouped into blocks (BSP subtrees of at most BlockParams::block_points points, each one
// contiguous range) + the top tree above the blocks (block_tree.hpp).
//
// Why: the layout and the filtering stages visit a patch together with its neighbours; once
// the points are in BSP order those are a few contiguous ranges, so chunk caches work and I/O
// is sequential. The cloud need not fit in memory: nodes too large for the budget are split by
// streaming passes (a histogram pass along the longest axis to find the median, refined until
// the median's bin fits in memory, then one partitioning pass into two temporary files); a node
// that fits is split in core; a node of at most block_points points is a block, ordered by the
// in-core BSP (bsp::build_bsp) and appended to the output store.
//
// The split of a node is EXACT: its points ordered by (coordinate along the longest axis of
// its tight box, original store index), the first ceil(n/2) go left. So the tree, the output
// store and the tree file depend only on the input points and BlockParams — byte-identical for
// any memory budget (which only decides which nodes are split in core) and any thread count.
//
//   bsp::BlockTree t = bsp::build_blocks(in, "scan.bsp.store", {}, 1ull << 30, "/tmp");
//   bsp::write_block_tree(t, "scan.bsp");
#pragma once

#include <cstdint>
#include <string>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/store/store.hpp"

namespace specstream::bsp {

struct BuildStats {
  double seconds = 0;
  double cpu_seconds = 0;  // CPU time of the whole process (all threads) during the build
  // Sequential passes over the data: points read (input store + temporary files, every pass)
  // divided by the point count, rounded up. An in-core build reads the input once (1) plus
  // the output read-back that computes the final boxes (1).
  uint32_t passes = 0;
  uint64_t bytes_read = 0;         // input store (compressed) + temporary files + output read-back
  uint64_t bytes_written = 0;      // temporary files + output store files
  uint64_t peak_buffer_bytes = 0;  // peak of the buffers accounted against memory_bytes
  uint64_t blocks = 0;
  uint64_t out_of_core_nodes = 0;  // nodes split by streaming passes
  uint64_t refine_passes = 0;      // extra histogram passes (median bin too large to select)
};

// Smallest memory_bytes build_blocks accepts for these parameters and this input.
uint64_t min_memory_bytes(const store::StoreReader& input, const BlockParams& params);

// Reads `input` (any order) and writes `output_store` (a new store; refused if it exists —
// the store writer's rules), points reordered so every block is a contiguous range (block
// boundaries need NOT align with chunks); returns the tree. `memory_bytes` bounds the buffers
// used (histograms, read/partition buffers, the in-core splits and block sort, the output
// writer's batches); below min_memory_bytes it is an Error naming the minimum. `temp_dir`
// holds the temporary partition files (in a private subdirectory, deleted at the end, also
// on error); they need up to ~56 bytes per point of disk at once.
BlockTree build_blocks(const store::StoreReader& input, const std::string& output_store,
                       const BlockParams& params, uint64_t memory_bytes,
                       const std::string& temp_dir, BuildStats* stats = nullptr);

// Throws FormatError naming `tree_name` unless `tree` describes `store` (same store id, point
// count and attributes): a tree must never be applied to another store's points.
void check_tree_matches_store(const BlockTree& tree, const store::StoreReader& store,
                              const std::string& tree_name);

}  // namespace specstream::bsp
