// Checksums for persistent files: xxHash64 (the store's chunks, records and manifests); XXH3
// for temporary files.
#pragma once

#include <cstddef>
#include <cstdint>

namespace specstream {

uint64_t xxh64(const void* data, size_t n, uint64_t seed = 0);
// XXH3 (64 bits): for a process's own temporary files, where the format is not persisted and
// the faster hash is the one to pay on every read.
uint64_t xxh3(const void* data, size_t n);

}  // namespace specstream
