// StoreReader: validates the manifest and the size and header of points.bin with plain reads,
// then maps points.bin read-only. Decoded chunks live in an LRU cache bounded in bytes; the
// mutex guards only the cache map, decoding runs outside it so threads decode in parallel.
#include <tbb/parallel_for.h>

#include <sys/mman.h>
#include <unistd.h>
#include <boost/interprocess/file_mapping.hpp>

#include <algorithm>
#include <boost/interprocess/mapped_region.hpp>
#include <filesystem>
#include <list>
#include <memory>
#include <mutex>
#include <unordered_map>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/store/store.hpp"

#include <algorithm>
#include "store/format.hpp"

namespace specstream::store {

namespace fs = std::filesystem;
namespace bip = boost::interprocess;

namespace {

std::vector<uint8_t> read_whole(const std::string& path, uint64_t limit) {
  const int fd = fileio::open_for_read(path);
  std::vector<uint8_t> data;
  try {
    const uint64_t size = fileio::file_size(path);
    if (size > limit)
      throw FormatError::in_file(path, "store manifest of " + std::to_string(size) +
                                           " bytes is larger than any valid one");
    data.resize(size);
    size_t got = 0;
    while (got < data.size()) {
      const size_t r = fileio::read_some(fd, data.data() + got, data.size() - got, path);
      if (r == 0) break;
      got += r;
    }
    data.resize(got);
  } catch (...) {
    fileio::close_fd(fd);
    throw;
  }
  fileio::close_fd(fd);
  return data;
}

}  // namespace

// Decoded chunks handed back by their last holder, kept for the next miss: a chunk's points
// (a few hundred KiB) are then neither allocated, zero-filled nor faulted in again, which was a
// tenth of the time of a phase that gathers patches at random places. Shared with the deleter
// of every chunk handed out, so a chunk may outlive its reader.
struct ChunkPool {
  static constexpr size_t kMaxFree = 8;
  std::mutex mutex;
  std::vector<std::unique_ptr<DecodedChunk>> free;

  std::unique_ptr<DecodedChunk> take(uint64_t points) {
    {
      std::lock_guard lock(mutex);
      for (size_t k = free.size(); k-- > 0;)
        if (free[k]->points.size() == points) {
          std::unique_ptr<DecodedChunk> d = std::move(free[k]);
          free.erase(free.begin() + std::ptrdiff_t(k));
          return d;
        }
    }
    auto d = std::make_unique<DecodedChunk>();
    d->points.resize(points);
    return d;
  }
  void give_back(DecodedChunk* d) {
    std::unique_ptr<DecodedChunk> owned(d);
    std::lock_guard lock(mutex);
    if (free.size() < kMaxFree) free.push_back(std::move(owned));
  }
};

struct StoreReader::Impl {
  std::shared_ptr<ChunkPool> pool = std::make_shared<ChunkPool>();
  std::string dir, manifest_path, points_path;
  format::Manifest manifest;
  uint64_t compressed_total = 0;
  bip::mapped_region region;
  const uint8_t* base = nullptr;
  uint64_t cache_limit = 0;

  using Entry = std::pair<std::shared_ptr<const DecodedChunk>, std::list<uint64_t>::iterator>;
  mutable std::mutex mutex;
  mutable std::list<uint64_t> lru;  // front = most recently used
  mutable std::unordered_map<uint64_t, Entry> cache;
  mutable CacheStats stats;

  const ChunkInfo& info(uint64_t i) const {
    if (i >= manifest.chunks.size())
      throw Error("store '" + dir + "': chunk " + std::to_string(i) + " does not exist (" +
                  std::to_string(manifest.chunks.size()) + " chunks)");
    return manifest.chunks[i];
  }

  // Chunk i's raw layout in `raw`, checked; its info.
  const ChunkInfo& decompress(uint64_t i, std::vector<uint8_t>& raw) const {
    const ChunkInfo& c = info(i);
    format::check_and_decompress(base + c.offset, c, manifest.store_id, manifest.chunks.size(),
                                 points_path, raw);
    return c;
  }
  bool shuffled() const { return (manifest.flags & format::kFlagShuffle) != 0; }
  void decode(uint64_t i, std::vector<uint8_t>& raw, Point* out) const {
    const ChunkInfo& c = decompress(i, raw);
    format::decode_raw(raw.data(), c, manifest.attributes, shuffled(), out, points_path);
  }
};

// One buffer per thread for the raw bytes of a chunk being decoded, whichever way it is decoded:
// a thread that decodes both positions and whole points holds one chunk's raw bytes, not two.
namespace {
std::vector<uint8_t>& thread_raw() {
  thread_local std::vector<uint8_t> raw;
  return raw;
}
}  // namespace

StoreReader::StoreReader(const std::string& dir, const ReaderOptions& options)
    : impl_(std::make_unique<Impl>()) {
  Impl& m = *impl_;
  m.dir = dir;
  m.cache_limit = options.cache_bytes;
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) {
    if (fs::exists(dir, ec))
      throw Error("'" + dir + "' is not a store: a store is a directory (holding " +
                  std::string(kManifestName) + " and " + kPointsName + ")");
    throw IoError("open store", dir, ENOENT);
  }
  m.manifest_path = (fs::path(dir) / kManifestName).string();
  m.points_path = (fs::path(dir) / kPointsName).string();
  if (!fs::exists(m.manifest_path, ec))
    throw Error("'" + dir + "' is not a specstream store: it has no " + kManifestName);
  const std::vector<uint8_t> bytes = read_whole(m.manifest_path, format::kMaxManifestBytes);
  m.manifest = format::parse_manifest(bytes.data(), bytes.size(), m.manifest_path);
  m.compressed_total = m.manifest.points_file_size - format::kPointsHeaderBytes;

  // Sizes first: mapping a file shorter than the manifest says would fault on access.
  const uint64_t size = fileio::file_size(m.points_path);
  const uint64_t want = m.manifest.points_file_size;
  if (size < want) {
    // Name the first chunk that is not wholly present.
    std::string which;
    for (const ChunkInfo& c : m.manifest.chunks)
      if (c.offset + c.compressed_size > size) {
        which = " (chunk " + std::to_string(c.id) + " at byte offset " + std::to_string(c.offset) +
                " is cut)";
        break;
      }
    throw FormatError::at_offset(m.points_path, size,
                                 "truncated store points file: " + std::to_string(size) +
                                     " bytes, the manifest expects " + std::to_string(want) +
                                     which);
  }
  if (size > want)
    throw FormatError::at_offset(
        m.points_path, want,
        "store points file has " + std::to_string(size - want) + " unexpected trailing bytes");
  {
    uint8_t header[format::kPointsHeaderBytes];
    const int fd = fileio::open_for_read(m.points_path);
    try {
      fileio::pread_all(fd, header, sizeof header, 0, m.points_path);
    } catch (...) {
      fileio::close_fd(fd);
      throw;
    }
    fileio::close_fd(fd);
    format::check_points_header(header, sizeof header, m.manifest.store_id, m.points_path);
  }
  try {
    bip::file_mapping mapping(m.points_path.c_str(), bip::read_only);
    bip::mapped_region region(mapping, bip::read_only, 0, size);
    m.region.swap(region);
  } catch (const bip::interprocess_exception& e) {
    throw Error("cannot map '" + m.points_path + "' read-only: " + e.what());
  }
  m.base = static_cast<const uint8_t*>(m.region.get_address());
}

StoreReader::~StoreReader() = default;

const std::string& StoreReader::dir() const {
  return impl_->dir;
}
uint64_t StoreReader::count() const {
  return impl_->manifest.point_count;
}
uint32_t StoreReader::attributes() const {
  return impl_->manifest.attributes;
}
const Box3& StoreReader::bounds() const {
  return impl_->manifest.bounds;
}
uint64_t StoreReader::store_id() const {
  return impl_->manifest.store_id;
}
uint32_t StoreReader::chunk_points() const {
  return impl_->manifest.chunk_points;
}
bool StoreReader::shuffled() const {
  return impl_->shuffled();
}
uint64_t StoreReader::chunk_count() const {
  return impl_->manifest.chunks.size();
}
const ChunkInfo& StoreReader::chunk_info(uint64_t i) const {
  return impl_->info(i);
}
uint64_t StoreReader::raw_bytes() const {
  return impl_->manifest.raw_total;
}
uint64_t StoreReader::compressed_bytes() const {
  return impl_->compressed_total;
}

std::shared_ptr<const DecodedChunk> StoreReader::chunk(uint64_t i) const {
  Impl& m = *impl_;
  const ChunkInfo& c = m.info(i);
  {
    std::lock_guard lock(m.mutex);
    auto it = m.cache.find(i);
    if (it != m.cache.end()) {
      ++m.stats.hits;
      m.lru.splice(m.lru.begin(), m.lru, it->second.second);
      return it->second.first;
    }
    ++m.stats.misses;
  }
  std::unique_ptr<DecodedChunk> decoded = m.pool->take(c.point_count);
  decoded->id = i;
  decoded->first_point = c.first_point;
  std::vector<uint8_t>& raw = thread_raw();
  m.decode(i, raw, decoded->points.data());  // (every persisted field of every point is written)
  std::shared_ptr<const DecodedChunk> result(
      decoded.release(),
      [pool = m.pool](const DecodedChunk* d) { pool->give_back(const_cast<DecodedChunk*>(d)); });

  const uint64_t bytes = result->bytes();
  std::lock_guard lock(m.mutex);
  auto it = m.cache.find(i);
  if (it != m.cache.end()) return it->second.first;  // another thread decoded it meanwhile
  if (bytes > m.cache_limit) return result;          // would never fit: hand out uncached
  while (m.stats.bytes + bytes > m.cache_limit && !m.lru.empty()) {
    const uint64_t victim = m.lru.back();
    m.lru.pop_back();
    auto v = m.cache.find(victim);
    m.stats.bytes -= v->second.first->bytes();
    m.cache.erase(v);
  }
  m.lru.push_front(i);
  m.cache.emplace(i, Impl::Entry{result, m.lru.begin()});
  m.stats.bytes += bytes;
  m.stats.entries = m.cache.size();
  m.stats.peak_bytes = std::max(m.stats.peak_bytes, m.stats.bytes);
  return result;
}

void StoreReader::decode_chunk(uint64_t i, std::vector<Point>& out) const {
  const ChunkInfo& c = impl_->info(i);
  out.resize(c.point_count);
  std::vector<uint8_t>& raw = thread_raw();
  impl_->decode(i, raw, out.data());
}

void StoreReader::decode_positions(uint64_t i, std::vector<PointPosition>& out) const {
  thread_local std::vector<float> xyz;
  decode_position_offsets(i, xyz);
  positions_from_offsets(impl_->info(i), xyz, out);
}

void StoreReader::positions_from_offsets(const ChunkInfo& info, const std::vector<float>& xyz,
                                         std::vector<PointPosition>& out) {
  const size_t n = info.point_count;
  out.resize(n);
  for (int k = 0; k < 3; ++k) {
    const double o = info.origin[k];
    const float* f = xyz.data() + size_t(k) * n;
    for (size_t j = 0; j < n; ++j) out[j].p[k] = o + double(f[j]);
  }
}

void StoreReader::decode_position_offsets(uint64_t i, std::vector<float>& xyz) const {
  const Impl& m = *impl_;
  std::vector<uint8_t>& raw = thread_raw();
  const ChunkInfo& c = m.decompress(i, raw);
  xyz.resize(size_t(3) * c.point_count);
  format::decode_raw_position_offsets(raw.data(), c, m.manifest.attributes, m.shuffled(),
                                      xyz.data(), m.points_path);
}

void StoreReader::for_each_chunk(const std::function<void(const ChunkView&)>& fn) const {
  std::vector<Point> points;
  std::vector<uint8_t> raw;
  for (const ChunkInfo& c : impl_->manifest.chunks) {
    points.resize(c.point_count);
    impl_->decode(c.id, raw, points.data());
    // A sequential pass never comes back: hand the chunk's mapped file pages back to the
    // kernel now, so a pass over a store of any size keeps a flat resident set (the pages are
    // read again from the file if anyone touches them later).
    const uintptr_t page = static_cast<uintptr_t>(::sysconf(_SC_PAGESIZE));
    const uintptr_t lo = reinterpret_cast<uintptr_t>(impl_->base + c.offset) & ~(page - 1);
    const uintptr_t hi =
        reinterpret_cast<uintptr_t>(impl_->base + c.offset + c.compressed_size) & ~(page - 1);
    if (hi > lo) ::madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_DONTNEED);
    fn(ChunkView{c.id, c.first_point, points.data(), points.size()});
  }
}

VerifyReport StoreReader::verify() const {
  return verify(0, impl_->manifest.chunks.size());
}

VerifyReport StoreReader::verify(uint64_t first, uint64_t end) const {
  const Impl& m = *impl_;
  const size_t n = m.manifest.chunks.size();
  end = std::min<uint64_t>(end, n);
  first = std::min(first, end);
  std::vector<std::string> errors(end - first);
  // Chunks are independent; results are gathered by chunk id, so the report is deterministic.
  tbb::parallel_for(size_t(first), size_t(end), [&](size_t i) {
    std::vector<uint8_t>& raw = thread_raw();
    const ChunkInfo& c = m.manifest.chunks[i];
    try {
      format::check_and_decompress(m.base + c.offset, c, m.manifest.store_id, n, m.points_path,
                                   raw);
    } catch (const FormatError& e) {
      errors[i - first] = e.what();
    }
  });
  VerifyReport report;
  report.chunks_checked = end - first;
  for (size_t i = first; i < end; ++i) {
    report.points_checked += m.manifest.chunks[i].point_count;
    if (!errors[i - first].empty())
      report.damaged.push_back(
          ChunkDamage{m.points_path, i, m.manifest.chunks[i].offset, std::move(errors[i - first])});
  }
  return report;
}

CacheStats StoreReader::cache_stats() const {
  std::lock_guard lock(impl_->mutex);
  CacheStats s = impl_->stats;
  s.entries = impl_->cache.size();
  return s;
}

void StoreReader::clear_cache() const {
  std::lock_guard lock(impl_->mutex);
  impl_->cache.clear();
  impl_->lru.clear();
  impl_->stats.bytes = 0;
  impl_->stats.entries = 0;
}

}  // namespace specstream::store
