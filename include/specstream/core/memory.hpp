// Reading this process's memory use from /proc/self/status, for run reports, benchmarks and
// the tests that prove the memory budget holds.
#pragma once

#include <cstdint>

namespace specstream {

struct MemoryUse {
  uint64_t peak_rss = 0;     // VmHWM: high-water mark of resident memory (bytes)
  uint64_t rss = 0;          // VmRSS now
  uint64_t rss_anon = 0;     // RssAnon now: private memory, excluding mapped file pages
};

MemoryUse read_memory_use();

}  // namespace specstream
