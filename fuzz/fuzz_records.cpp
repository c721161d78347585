// Fuzz target for the patch record reader: the input is
//   byte 0     mode: bit 0 set = repair the checksums (header, index, every record reachable
//              from the index) so mutations reach the field checks, the LZ4 decoder and the
//              record decoder instead of stopping at a checksum mismatch
//   the rest   a patch record file (docs/patch-record-format.md)
// The file is written to a temporary path, opened, every record is read (twice into one reused
// record, so stale capacity is exercised too) and the file is verified. Only specstream::Error
// may escape the reader; anything else (a crash, a sanitizer report, a giant allocation) is a bug.
#include <unistd.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <string>
#include <vector>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/layout/patch_records.hpp"

namespace {

using namespace specstream;

const std::string& path() {
  static const std::string p = [] {
    const char* base = std::filesystem::is_directory("/dev/shm") ? "/dev/shm" : "/tmp";
    return std::string(base) + "/specstream_fuzz_records_" + std::to_string(::getpid()) + ".rec";
  }();
  return p;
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

// Makes every checksum consistent with the (possibly mutated) bytes, following the spec.
void repair(std::vector<uint8_t>& f) {
  if (f.size() < 64) return;
  const uint64_t file_id = get<uint64_t>(f, 16);
  const uint64_t index_offset = get<uint64_t>(f, 32);
  if (index_offset >= 64 && index_offset <= f.size()) {
    const uint64_t room = (f.size() - index_offset) / 32;
    const uint64_t n = std::min(get<uint64_t>(f, 24), room);
    for (uint64_t i = 0; i < n && i <= 0xFFFFFFFFu; ++i) {
      const size_t e = index_offset + 32 * i;
      const uint64_t off = get<uint64_t>(f, e);
      const uint32_t c = get<uint32_t>(f, e + 8);
      if (off <= f.size() && c <= f.size() - off)
        put<uint64_t>(f, e + 16,
                      xxh64(f.data() + off, c, layout::record_seed(file_id, uint32_t(i))));
    }
    put<uint64_t>(f, 48, xxh64(f.data() + index_offset, n * 32, file_id));
  }
  put<uint64_t>(f, 56, xxh64(f.data(), 56, 0));
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  std::vector<uint8_t> file(data + 1, data + size);
  if (data[0] & 1) repair(file);
  {
    FILE* f = std::fopen(path().c_str(), "wb");
    if (!f) std::abort();
    if (!file.empty() && std::fwrite(file.data(), 1, file.size(), f) != file.size()) std::abort();
    std::fclose(f);
  }
  try {
    layout::PatchRecordReader reader(path());
    layout::PatchRecord rec;
    // Bounded work per input: a crafted count can name millions of (tiny) records.
    const uint32_t n = std::min<uint32_t>(reader.count(), 4096);
    for (int pass = 0; pass < 2; ++pass)
      for (uint32_t i = 0; i < n; ++i) {
        try {
          reader.read(i, rec);
          if (rec.id != i || rec.interior_count() != reader.interior_count(i)) std::abort();
          if (rec.grid.h.size() != rec.grid.size() || rec.weight.h.size() != rec.weight.size())
            std::abort();
        } catch (const FormatError&) {
        }
      }
    if (reader.count() <= 4096) (void)reader.verify();
  } catch (const Error&) {
  }
  return 0;
}
