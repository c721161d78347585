// Internal pieces of the layout build shared between its source files.
#pragma once

#include <Eigen/Core>
#include <cstdint>
#include <span>
#include <vector>

#include "specstream/core/memory.hpp"
#include "specstream/layout/layout.hpp"

namespace specstream::layout::detail {

struct MergeInput {
  // Group normals of all leaves (leaf l: [group_begin, group_end) of its LeafPatch).
  std::span<const Eigen::Vector3d> group_normals;
  std::span<const Eigen::Vector3d> positions_in_order;  // positions permuted into bsp.order
  std::span<const LeafPatch> leaves;
  std::span<const uint32_t> nb_offsets, nb;  // leaf graph (CSR)
  // First leaf id of each merge block after the first (ascending; empty: one block). Blocks
  // are contiguous leaf ranges: BSP subtrees.
  std::span<const uint32_t> block_starts;
};

struct MergeStats {
  uint32_t merges = 0, rejected = 0;
};

// Returns, per leaf, the id of the patch (= smallest leaf id in it) it ends up in.
std::vector<uint32_t> merge_patches(const MergeInput& in, const LayoutParams& params,
                                    MergeStats& stats);

}  // namespace specstream::layout::detail
