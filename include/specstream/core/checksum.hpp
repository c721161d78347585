// Checksums for persistent files: xxHash64 (the store's chunks, records and manifests).
#pragma once

#include <cstddef>
#include <cstdint>

namespace specstream {

uint64_t xxh64(const void* data, size_t n, uint64_t seed = 0);

}  // namespace specstream
