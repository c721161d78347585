// Internal pieces of the layout build shared between its source files.
#pragma once

#include "specstream/core/memory.hpp"
#include <sys/mman.h>

#include <Eigen/Core>
#include <cstdint>
#include <span>
#include <vector>

#include "specstream/layout/layout.hpp"

namespace specstream::layout::detail {


struct MergeInput {
  std::span<const Eigen::Vector3d> normals_in_order;  // normals permuted into bsp.order
  std::span<const Eigen::Vector3d> positions_in_order;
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
