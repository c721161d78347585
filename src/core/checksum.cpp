#include "specstream/core/checksum.hpp"

#include <xxhash.h>

namespace specstream {

uint64_t xxh64(const void* data, size_t n, uint64_t seed) { return XXH64(data, n, seed); }
uint64_t xxh3(const void* data, size_t n) {
  return XXH3_64bits(data, n);
}

}  // namespace specstream
