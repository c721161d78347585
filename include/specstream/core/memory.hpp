// Reading this process's memory use from /proc/self/status, for run reports, benchmarks and
// the tests that prove the memory budget holds; and the heap's tuning.
//
// The programs built here allocate with jemalloc (CMake option SPECSTREAM_JEMALLOC, on except
// under the sanitizers; SPECSTREAM_WITH_JEMALLOC is then defined). Its size classes keep the
// heap from fragmenting and it keeps freed pages for the next block of their size, so the
// glibc tuning below (limit_heap_fragmentation, RetainedHeapTop) does nothing there, and
// release_free_heap purges jemalloc's free pages instead. Against glibc with that tuning, the
// 200 M re-filter took 42-44 s instead of 48-50 s (on a virtual machine where a page
// fault costs ~10 us: 0.21 M faults instead of 0.8 M), and its peak RssAnon was 345-357 MiB
// instead of 316 MiB. jemalloc's options are in memory.cpp.
#pragma once

#include <sys/mman.h>

#include <cstddef>
#include <cstdint>
#include <vector>

namespace specstream {

struct MemoryUse {
  uint64_t peak_rss = 0;  // VmHWM: high-water mark of resident memory (bytes)
  uint64_t rss = 0;       // VmRSS now
  uint64_t rss_anon = 0;  // RssAnon now: private memory, excluding mapped file pages
};

MemoryUse read_memory_use();

// Serves every heap block of at least `bytes` straight from the kernel (mmap) and hands it
// back on free, where the C library allows it (glibc's allocator; elsewhere nothing
// changes). glibc's default raises that threshold whenever such a block is freed, after
// which blocks of tens and hundreds of KiB come from the heap's arenas; in the filter phase
// (decoded records, patch surfaces, a patch's points, cached for different lengths of time)
// they leave holes there that a long run never gives back: at 200 M points its RssAnon was
// 340 MiB against a 304 MiB heap peak, 322 MiB with this. Process-wide and not undone (glibc
// has no way back to the adaptive threshold). Not for phases that allocate large short-lived
// arrays over and over: each mapping is faulted in afresh, which more than doubled the layout
// phase's CPU time.
void limit_heap_fragmentation(size_t bytes = size_t(64) << 10);

// While it lives, every heap arena keeps up to `bytes` of free memory at its top instead of
// handing it back to the kernel whenever a free leaves more than that there (glibc's
// M_TOP_PAD; elsewhere nothing happens); then the default (128 KiB) again. For a phase whose
// workers allocate and free tens of MiB per unit of work (the layout's blocks) in a process
// that starts with it (a resumed job): glibc raises its trim threshold only after it has freed
// large mapped blocks, and until then each thread's arena shrank after every block and the
// next block faulted the same pages in again. Setting it also stops glibc's adaptive mmap
// threshold where it stands, as limit_heap_fragmentation does.
class RetainedHeapTop {
 public:
  explicit RetainedHeapTop(size_t bytes);
  ~RetainedHeapTop();
  RetainedHeapTop(const RetainedHeapTop&) = delete;
  RetainedHeapTop& operator=(const RetainedHeapTop&) = delete;
};

// Hands the whole free pages inside the heap's arenas back to the kernel (jemalloc's purge of
// every arena, glibc's malloc_trim; elsewhere nothing happens). For a phase boundary: what the
// phase before left free (holes between blocks that are still in use, which the heap cannot give
// back by itself) would otherwise stay resident under the next phase's own peak.
void release_free_heap();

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
// Per-thread scratch that is kept from call to call grows to the largest input a thread has
// met. In a long run the largest inputs are rare outliers (at 200 M points a few dozen patch
// grids of 100,000-260,000 cells against a median of a few thousand), and a scratch array
// that kept their size would hold it on every thread for the rest of the run, so the run's
// peak would grow with its length. Scratch above `keep_bytes` is given back after use;
// below it, it is kept (nothing is allocated per call).
inline constexpr size_t kScratchKeepBytes = size_t(1) << 20;
template <class T>
void trim_scratch(std::vector<T>& v, size_t keep_bytes = kScratchKeepBytes) {
  if (v.capacity() * sizeof(T) > keep_bytes) std::vector<T>().swap(v);
}

template <class T>
void resize_with_huge_pages(std::vector<T>& v, size_t n) {
  reserve_with_huge_pages(v, n);
  v.resize(n);
}

}  // namespace specstream
