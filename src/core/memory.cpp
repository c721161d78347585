#include "specstream/core/memory.hpp"

#include <algorithm>
#include <climits>
#include <cstdio>
#include <cstring>

#ifdef SPECSTREAM_WITH_JEMALLOC
#include <jemalloc/jemalloc.h>
#elif defined(__GLIBC__)
#include <malloc.h>
#endif

// The glibc tuning below is for glibc's allocator: with jemalloc (SPECSTREAM_WITH_JEMALLOC)
// mallopt would tune an allocator nothing uses.
#if defined(__GLIBC__) && !defined(SPECSTREAM_WITH_JEMALLOC)
#define SPECSTREAM_GLIBC_MALLOC 1
#endif

#ifdef SPECSTREAM_WITH_JEMALLOC
// jemalloc's options for every program that links this file (it reads the symbol when it
// starts; MALLOC_CONF in the environment still adds to it). One arena instead of four per
// CPU: each arena keeps its own freed pages, and with 8 arenas the 2 M point layout under
// --memory 48MiB peaked at 43.6-45.0 MiB (once 61.7 MiB), with one at 41.1-42.7 MiB; two
// threads barely contend for it (the threads' caches serve most blocks), and the 200 M
// re-filter took as long.
extern "C" {
const char* malloc_conf = "narenas:1";
}
#endif

namespace specstream {

MemoryUse read_memory_use() {
  MemoryUse m;
  std::FILE* f = std::fopen("/proc/self/status", "r");
  if (!f) return m;
  char line[256];
  while (std::fgets(line, sizeof line, f)) {
    unsigned long long kb = 0;
    if (std::sscanf(line, "VmHWM: %llu kB", &kb) == 1)
      m.peak_rss = kb * 1024;
    else if (std::sscanf(line, "VmRSS: %llu kB", &kb) == 1)
      m.rss = kb * 1024;
    else if (std::sscanf(line, "RssAnon: %llu kB", &kb) == 1)
      m.rss_anon = kb * 1024;
  }
  std::fclose(f);
  return m;
}

void limit_heap_fragmentation(size_t bytes) {
#ifdef SPECSTREAM_GLIBC_MALLOC
  // (Setting the threshold also switches its dynamic adjustment off.)
  mallopt(M_MMAP_THRESHOLD, static_cast<int>(std::min<size_t>(bytes, INT_MAX)));
#else
  (void)bytes;
#endif
}

RetainedHeapTop::RetainedHeapTop(size_t bytes) {
#ifdef SPECSTREAM_GLIBC_MALLOC
  mallopt(M_TOP_PAD, static_cast<int>(std::min<size_t>(bytes, INT_MAX)));
#else
  (void)bytes;
#endif
}

RetainedHeapTop::~RetainedHeapTop() {
#ifdef SPECSTREAM_GLIBC_MALLOC
  mallopt(M_TOP_PAD, 128 << 10);
#endif
}

void release_free_heap() {
#ifdef SPECSTREAM_WITH_JEMALLOC
  // Every arena's unused dirty pages back to the kernel, now rather than when they decay.
  static_assert(MALLCTL_ARENAS_ALL == 4096, "the name below spells MALLCTL_ARENAS_ALL");
  (void)mallctl("arena.4096.purge", nullptr, nullptr, nullptr, 0);
#elif defined(__GLIBC__)
  malloc_trim(0);
#endif
}

}  // namespace specstream
