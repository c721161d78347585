// The top tree of the out-of-core BSP build: the longest-axis median splits above the blocks,
// and the blocks themselves (BSP subtrees of at most `block_points` points, each a contiguous
// range of the BSP-ordered store), persisted beside that store.
//
// Why a separate, small tree: the layout merges patches within one block in core, and needs
// to know which blocks touch (so overlaps and blending cross block borders) without reading
// any points; the top tree answers that from boxes and split planes alone. It is a few hundred
// bytes per block, so it is always read whole. The byte layout is docs/bsp-format.md.
//
//   BlockTree t = read_block_tree("scan.bsp");          // FormatError on any damage
//   for (uint32_t b = 0; b < t.blocks.size(); ++b) {
//     const BlockNode& leaf = t.nodes[t.blocks[b]];     // points [leaf.begin, leaf.end)
//   }
//   auto pairs = t.adjacent_blocks(4 * spacing);        // (a, b), a < b, sorted
#pragma once

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "specstream/geom/box.hpp"

namespace specstream::bsp {

inline constexpr uint32_t kBlockTreeVersion = 1;

struct BlockParams {
  // A block (BSP subtree) holds at most this many points. A LAYOUT parameter: the result
  // depends on it (and on the input), never on the memory budget or the thread count.
  uint32_t block_points = 262144;
  uint32_t chunk_points = 65536;  // chunk size of the output store
  // Leaf size of the in-core BSP (bsp::build_bsp) whose leaf order is the order of a block's
  // points in the output store (so the in-core layout of a block reads them in BSP order too).
  uint32_t order_leaf_points = 128;
};

struct BlockNode {  // node of the top tree (above the blocks)
  // Tight box of the node's points as decoded from the OUTPUT store (what every consumer
  // reads); an inner node's box is the union of its children's.
  Box3 box;
  int32_t axis = -1;  // split axis 0..2; -1 for a block (leaf of the top tree)
  // Split plane coordinate, midway between the largest left and the smallest right coordinate
  // along `axis` of the positions the build read (the input store's). The output store rounds
  // positions again (docs/store-format.md §3.3), so a point may cross the plane by at most
  // that rounding bound; a left box's hi[axis] is <= split and a right box's lo[axis] >= split
  // up to it.
  double split = 0;
  uint64_t begin = 0, end = 0;  // point range [begin, end) in the BSP-ordered store
  int32_t left = -1, right = -1, parent = -1;
  int32_t block = -1;  // block id for leaves (blocks numbered in store order), -1 otherwise
  bool is_block() const { return axis < 0; }
  uint64_t count() const { return end - begin; }
};

struct BlockTree {
  // Nodes in depth-first pre-order (node 0 = root; a node's left child is the next node).
  // Empty for an empty store.
  std::vector<BlockNode> nodes;
  // Node id of each block, in store order: block b covers nodes[blocks[b]].begin..end, the
  // ranges are contiguous and ascending and together cover [0, points).
  std::vector<uint32_t> blocks;
  uint64_t points = 0;
  uint32_t attributes = 0;
  BlockParams params;
  uint64_t store_id = 0;         // store_id of the BSP-ordered store this tree describes
  uint64_t source_store_id = 0;  // store_id of the input store it was built from

  uint32_t block_count() const { return uint32_t(blocks.size()); }
  const BlockNode& block_node(uint32_t b) const { return nodes[blocks[b]]; }
  // Block holding store point `index` (< points), by binary search.
  uint32_t block_of(uint64_t index) const;

  // Adjacent block pairs (a < b), sorted: the pairs whose boxes are within `tolerance` model
  // units of each other along every axis (the boxes, one grown by `tolerance`, touch or
  // overlap). Any two points of different blocks closer than `tolerance` make their blocks a
  // pair. Found by descending both sides of each split plane, pruning subtrees whose boxes are
  // farther than `tolerance` from the other side: O(pairs * depth), no points read.
  std::vector<std::pair<uint32_t, uint32_t>> adjacent_blocks(double tolerance) const;
};

// Checks every structural rule of docs/bsp-format.md §3 (ranges, links, block numbering,
// boxes, sizes); throws FormatError naming `name` on the first violation.
void validate_block_tree(const BlockTree& tree, const std::string& name);

// Atomic (temporary, fsync, rename) file with magic, version, little-endian fields and an
// xxHash64 trailer (docs/bsp-format.md).
void write_block_tree(const BlockTree& tree, const std::string& path);
// Throws FormatError (file, byte offset, what) on a bad magic or version, truncation,
// trailing bytes, a checksum mismatch or a structurally invalid tree; IoError if unreadable.
BlockTree read_block_tree(const std::string& path);

}  // namespace specstream::bsp
