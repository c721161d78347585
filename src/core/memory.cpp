#include "specstream/core/memory.hpp"

#include <algorithm>
#include <climits>
#include <cstdio>
#include <cstring>

#ifdef __GLIBC__
#include <malloc.h>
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
#ifdef __GLIBC__
  // (Setting the threshold also switches its dynamic adjustment off.)
  mallopt(M_MMAP_THRESHOLD, static_cast<int>(std::min<size_t>(bytes, INT_MAX)));
#else
  (void)bytes;
#endif
}

RetainedHeapTop::RetainedHeapTop(size_t bytes) {
#ifdef __GLIBC__
  mallopt(M_TOP_PAD, static_cast<int>(std::min<size_t>(bytes, INT_MAX)));
#else
  (void)bytes;
#endif
}

RetainedHeapTop::~RetainedHeapTop() {
#ifdef __GLIBC__
  mallopt(M_TOP_PAD, 128 << 10);
#endif
}

void release_free_heap() {
#ifdef __GLIBC__
  malloc_trim(0);
#endif
}

}  // namespace specstream
