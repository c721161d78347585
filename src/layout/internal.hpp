// Internal pieces of the layout build shared between its source files.
#pragma once

#include <sys/mman.h>

#include <Eigen/Core>
#include <cstdint>
#include <span>
#include <vector>

#include "specstream/layout/layout.hpp"

namespace specstream::layout::detail {

// Large arrays that are filled once and then read: asking for transparent huge pages makes
// them fault in 512 times fewer pages (page faults were a quarter of the in-core pipeline's
// time on a virtual machine). Only a hint: where the kernel does not support it, nothing
// changes. The vector is emptied and gets capacity n (reserve_...) or n value-initialised
// elements (resize_...).
template <class T>
void reserve_with_huge_pages(std::vector<T>& v, size_t n) {
  v.clear();
  v.shrink_to_fit();
  v.reserve(n);
#ifdef MADV_HUGEPAGE
  const size_t bytes = n * sizeof(T);
  if (bytes >= (size_t(4) << 20)) {
    const uintptr_t a = (reinterpret_cast<uintptr_t>(v.data()) + 4095) & ~uintptr_t(4095);
    const uintptr_t e = (reinterpret_cast<uintptr_t>(v.data()) + bytes) & ~uintptr_t(4095);
    if (e > a) madvise(reinterpret_cast<void*>(a), e - a, MADV_HUGEPAGE);
  }
#endif
}
template <class T>
void resize_with_huge_pages(std::vector<T>& v, size_t n) {
  reserve_with_huge_pages(v, n);
  v.resize(n);
}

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
