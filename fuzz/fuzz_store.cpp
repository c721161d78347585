// Fuzz target for the store reader: the input is a whole store serialised as
//   byte 0        mode: bit 0 set = repair the checksums (manifest trailer, points.bin header,
//                 every chunk's checksum) so mutations reach the field checks and the LZ4
//                 decoder instead of stopping at a checksum mismatch
//   bytes 1..4    manifest length L (little-endian u32, clamped to what is left)
//   L bytes       manifest.bin
//   the rest      points.bin
// Both files are written into a temporary directory, then the store is opened, every chunk is
// read (through the cache and by streaming) and verified. Only specstream::Error may escape.
#include <unistd.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <string>
#include <vector>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/store/store.hpp"

namespace {

using namespace specstream;

const std::string& dir() {
  static const std::string d = [] {
    const char* base = std::filesystem::is_directory("/dev/shm") ? "/dev/shm" : "/tmp";
    std::string p = std::string(base) + "/specstream_fuzz_store_" + std::to_string(::getpid());
    std::filesystem::create_directories(p);
    return p;
  }();
  return d;
}

void put_file(const std::string& path, const uint8_t* data, size_t n) {
  FILE* f = std::fopen(path.c_str(), "wb");
  if (!f) std::abort();
  if (n && std::fwrite(data, 1, n, f) != n) std::abort();
  std::fclose(f);
}

template <class T>
T get(const std::vector<uint8_t>& v, size_t at) {
  T x;
  std::memcpy(&x, v.data() + at, sizeof x);
  return x;
}
template <class T>
void put(std::vector<uint8_t>& v, size_t at, T x) {
  std::memcpy(v.data() + at, &x, sizeof x);
}

// Makes every checksum of the pair consistent, following docs/store-format.md.
void repair(std::vector<uint8_t>& manifest, std::vector<uint8_t>& points) {
  if (manifest.size() < 136) return;
  const uint64_t store_id = get<uint64_t>(manifest, 16);
  if (points.size() >= 32) {
    put<uint64_t>(points, 16, store_id);
    put<uint64_t>(points, 24, xxh64(points.data(), 24, 0));
  }
  const uint64_t room = (manifest.size() - 136) / 104;
  const uint64_t n = std::min(get<uint64_t>(manifest, 40), room);
  for (uint64_t i = 0; i < n; ++i) {
    const size_t e = 128 + i * 104;
    const uint64_t off = get<uint64_t>(manifest, e);
    const uint32_t csize = get<uint32_t>(manifest, e + 8);
    if (off <= points.size() && csize <= points.size() - off)
      put<uint64_t>(manifest, e + 96, xxh64(points.data() + off, csize, store::chunk_seed(store_id, i)));
  }
  const size_t body = manifest.size() - 8;
  put<uint64_t>(manifest, body, xxh64(manifest.data(), body, 0));
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 5) return 0;
  const uint8_t mode = data[0];
  uint32_t len;
  std::memcpy(&len, data + 1, 4);
  len = uint32_t(std::min<size_t>(len, size - 5));
  std::vector<uint8_t> manifest(data + 5, data + 5 + len), points(data + 5 + len, data + size);
  if (mode & 1) repair(manifest, points);
  put_file(dir() + "/manifest.bin", manifest.data(), manifest.size());
  put_file(dir() + "/points.bin", points.data(), points.size());
  try {
    store::StoreReader reader(dir(), store::ReaderOptions{1 << 20});
    for (uint64_t i = 0; i < reader.chunk_count(); ++i) {
      try {
        auto c = reader.chunk(i);
        if (c->points.size() != reader.chunk_info(i).point_count) std::abort();
      } catch (const Error&) {
      }
    }
    uint64_t seen = 0;
    try {
      reader.for_each_chunk([&](const store::ChunkView& v) { seen += v.size; });
      if (seen != reader.count()) std::abort();  // a clean pass must yield every point
    } catch (const Error&) {
    }
    const store::VerifyReport report = reader.verify();
    if (report.chunks_checked != reader.chunk_count()) std::abort();
    (void)store::estimate_spacing(reader, 64);
  } catch (const Error&) {
  }
  return 0;
}
