// StoreWriter: fills batches of chunks, compresses a full batch in parallel in the background
// while the caller fills the next one, and appends the compressed chunks to points.bin in
// chunk order. Every chunk is encoded and compressed independently of the others, so the
// bytes do not depend on the batch size or the thread count.
#include <lz4.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>
#include <tbb/task_group.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cstddef>
#include <cstring>
#include <filesystem>
#include <memory>
#include <mutex>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/store/store.hpp"
#include "store/format.hpp"

namespace specstream::store {

namespace fs = std::filesystem;

namespace {

struct Slot {
  std::vector<Point> points;  // capacity chunk_points, reused
  std::vector<uint8_t> raw, compressed;
  ChunkInfo info;
};

struct Batch {
  std::vector<Slot> slots;
  size_t used = 0;  // slots completely filled (the slot at `used` may be partly filled)
};

// Refuses anything at `dir` that is not a store we may replace (or an empty directory).
void check_target(const std::string& dir, bool replace) {
  std::error_code ec;
  const fs::file_status st = fs::symlink_status(dir, ec);
  if (!fs::exists(st)) return;
  if (!fs::is_directory(st))
    throw Error("cannot create store '" + dir + "': a file of that name exists");
  if (is_store(dir)) {
    if (!replace)
      throw Error("store '" + dir + "' already exists (use --force to replace it)");
    return;
  }
  if (!fs::is_empty(dir, ec))
    throw Error("refusing to write a store into '" + dir +
                "': it is an existing directory that is not a specstream store");
}

// points.bin is written under a fixed name inside the (already unique) temporary directory,
// so that a resumed writer in another process finds it.
std::string points_final(const std::string& temp_dir) {
  return (fs::path(temp_dir) / kPointsName).string();
}
std::string points_temp(const std::string& temp_dir) {
  return (fs::path(temp_dir) / (std::string(kPointsName) + ".tmp")).string();
}

}  // namespace

struct StoreWriter::Impl {
  std::string dir, temp_dir;
  uint32_t attributes;
  WriterOptions options;
  std::unique_ptr<fileio::AtomicFile> points_file;
  Batch batches[2];
  int current = 0;
  tbb::task_group tasks;
  bool in_flight = false;
  bool committed = false;
  bool failed = false;
  bool abandoned = false;
  bool temp_dir_synced = false;
  uint64_t appended = 0;
  // Owned by the (single) background batch task while one is in flight.
  std::vector<ChunkInfo> chunks;
  uint64_t store_id = 0;
  bool have_id = false;
  uint64_t raw_total = 0, compressed_total = 0;
  Box3 bounds;

  // Encodes and compresses the batch's slots in parallel, and writes each to the file in slot
  // order as soon as it and every slot before it are compressed: the writes (a copy of the
  // compressed bytes into the page cache, a sixth of an import's time) then run beside the
  // other slots' compression instead of after all of it. One thread writes at a time; a thread
  // that finds the writer busy goes back to compressing, and the writer takes up the slots that
  // became ready meanwhile (the same bytes in the same order as writing them all afterwards).
  void process(Batch& b) {
    const size_t n = b.used;
    const bool shuffle = options.shuffle;
    std::unique_ptr<std::atomic<bool>[]> ready(new std::atomic<bool>[n]);
    for (size_t s = 0; s < n; ++s) ready[s].store(false, std::memory_order_relaxed);
    std::mutex writing;
    size_t next = 0;  // the first slot not yet written (guarded by `writing`)
    auto write_ready = [&] {
      while (true) {
        size_t k;
        {
          std::unique_lock lock(writing, std::try_to_lock);
          if (!lock.owns_lock()) return;  // the holder re-checks after it lets go
          while (next < n && ready[next].load(std::memory_order_acquire)) write_slot(b, next++);
          k = next;
        }
        // A slot that became ready while this thread held the lock, and whose thread found it
        // held, is this thread's to write (or the next holder's: trying again is harmless).
        if (!(k < n && ready[k].load(std::memory_order_acquire))) return;
      }
    };
    tbb::parallel_for(size_t(0), n, [&](size_t s) {
      Slot& slot = b.slots[s];
      format::encode_raw(slot.points.data(), static_cast<uint32_t>(slot.points.size()),
                         attributes, shuffle, slot.info, slot.raw);
      const int bound = LZ4_compressBound(static_cast<int>(slot.raw.size()));
      if (slot.compressed.size() < size_t(bound)) slot.compressed.resize(size_t(bound));
      const int c = LZ4_compress_default(reinterpret_cast<const char*>(slot.raw.data()),
                                         reinterpret_cast<char*>(slot.compressed.data()),
                                         static_cast<int>(slot.raw.size()), bound);
      if (c <= 0) throw Error("LZ4 compression failed for a chunk of store '" + dir + "'");
      slot.info.compressed_size = static_cast<uint32_t>(c);
      ready[s].store(true, std::memory_order_release);
      write_ready();
    });
    // Every slot is compressed: the ones the threads left are written here.
    std::lock_guard lock(writing);
    while (next < n) write_slot(b, next++);
  }

  // Appends slot s (compressed) to the file as the next chunk. The store's id comes from the
  // first chunk's raw bytes, so the first slot written sets it.
  void write_slot(Batch& b, size_t s) {
    Slot& slot = b.slots[s];
    if (!have_id) {
      store_id = options.store_id;
      if (store_id == 0) store_id = derive_id(slot.raw.data(), slot.raw.size());
      have_id = true;
    }
    ChunkInfo& info = slot.info;
    info.id = chunks.size();
    info.offset = format::kPointsHeaderBytes + compressed_total;
    info.first_point = chunks.empty() ? 0 : chunks.back().first_point + chunks.back().point_count;
    info.checksum =
        xxh64(slot.compressed.data(), info.compressed_size, chunk_seed(store_id, info.id));
    points_file->write(slot.compressed.data(), info.compressed_size);
    compressed_total += info.compressed_size;
    raw_total += info.raw_size;
    bounds.add(info.bounds);
    chunks.push_back(info);
  }

  uint64_t derive_id(const uint8_t* raw, size_t n) const {
    const uint64_t seed = uint64_t(attributes) | uint64_t(options.shuffle) << 8 |
                          uint64_t(options.chunk_points) << 32;
    uint64_t id = xxh64(raw, n, seed);
    return id == 0 ? 1 : id;
  }

  void wait() {
    if (!in_flight) return;
    in_flight = false;
    tasks.wait();  // rethrows the background task's exception
  }

  void allocate_batches() {
    size_t batch = options.batch_chunks;
    if (batch == 0) batch = 2 * size_t(std::max(1, tbb::this_task_arena::max_concurrency()));
    for (Batch& b : batches) {
      b.slots.resize(batch);
      for (Slot& s : b.slots) s.points.reserve(options.chunk_points);
    }
  }

  // Compresses and writes every full chunk appended so far; the partly filled chunk (if any)
  // stays pending, moved to the front of the next batch.
  void drain_full() {
    Batch& b = batches[current];
    if (b.used > 0) {
      const size_t partial = b.used;  // index of the partly filled slot (< slots.size())
      submit();
      // The task reads slots [0, used) of `b` only, so the partial slot is ours to move.
      batches[current].slots[0].points.swap(b.slots[partial].points);
      b.slots[partial].points.clear();
    }
    wait();
  }

  // Hands the current batch to the background and switches to the other one.
  void submit() {
    wait();
    Batch& b = batches[current];
    tasks.run([this, &b] { process(b); });
    in_flight = true;
    current ^= 1;
    Batch& next = batches[current];
    next.used = 0;
    next.slots[0].points.clear();
  }
};

StoreWriter::StoreWriter(std::string dir, uint32_t attributes, const WriterOptions& options)
    : impl_(std::make_unique<Impl>()) {
  Impl& m = *impl_;
  if (dir.empty()) throw UsageError("the store directory name is empty");
  while (dir.size() > 1 && dir.back() == '/') dir.pop_back();
  if (options.chunk_points == 0 || options.chunk_points > kMaxChunkPoints)
    throw UsageError("chunk size must be 1.." + std::to_string(kMaxChunkPoints) + " points, not " +
                     std::to_string(options.chunk_points));
  if (attributes & ~format::kKnownAttributes)
    throw UsageError("unknown attribute bits for a store");
  check_target(dir, options.replace_existing);
  m.dir = dir;
  m.attributes = attributes;
  m.options = options;
  m.temp_dir = options.temp_dir.empty() ? dir + ".tmp." + std::to_string(::getpid())
                                         : options.temp_dir;
  while (m.temp_dir.size() > 1 && m.temp_dir.back() == '/') m.temp_dir.pop_back();
  std::error_code ec;
  // A leftover of a killed process that had our pid, or of an earlier attempt of the job that
  // chose to start afresh rather than resume.
  fs::remove_all(m.temp_dir, ec);
  fileio::make_dirs(m.temp_dir);
  try {
    m.points_file = std::make_unique<fileio::AtomicFile>(points_final(m.temp_dir), size_t(4) << 20,
                                                         points_temp(m.temp_dir));
    uint8_t header[format::kPointsHeaderBytes] = {};  // patched at commit
    m.points_file->write(header, sizeof header);
    m.allocate_batches();
  } catch (...) {
    m.points_file.reset();
    fs::remove_all(m.temp_dir, ec);
    throw;
  }
}

StoreWriter::StoreWriter() : impl_(std::make_unique<Impl>()) {}

StoreWriter::~StoreWriter() {
  Impl& m = *impl_;
  try {
    m.wait();
  } catch (...) {
  }
  if (!m.committed && !m.abandoned) {
    m.points_file.reset();  // removes its temporary
    std::error_code ec;
    fs::remove_all(m.temp_dir, ec);
  }
}

void StoreWriter::append(const Point* points, size_t n) {
  Impl& m = *impl_;
  if (m.committed) throw Error("store '" + m.dir + "': append after commit");
  if (m.abandoned) throw Error("store '" + m.dir + "': append after abandon");
  if (m.failed) throw Error("store '" + m.dir + "': append after a failed write");
  const size_t cap = m.options.chunk_points;
  size_t i = 0;
  while (i < n) {
    Batch& b = m.batches[m.current];
    Slot& slot = b.slots[b.used];
    const size_t take = std::min(n - i, cap - slot.points.size());
    for (size_t j = 0; j < take; ++j) {
      if (!finite_position(points[i + j])) {
        m.failed = true;
        throw Error("store '" + m.dir + "': point " + std::to_string(m.appended + j) +
                    " has a non-finite position");
      }
    }
    slot.points.insert(slot.points.end(), points + i, points + i + take);
    i += take;
    m.appended += take;
    if (slot.points.size() == cap) {
      ++b.used;
      try {
        if (b.used == b.slots.size())
          m.submit();
        else
          b.slots[b.used].points.clear();
      } catch (...) {
        m.failed = true;
        throw;
      }
    }
  }
}

WriteSummary StoreWriter::commit() {
  Impl& m = *impl_;
  if (m.committed) throw Error("store '" + m.dir + "' is already committed");
  if (m.abandoned) throw Error("store '" + m.dir + "': commit after abandon");
  if (m.failed) throw Error("store '" + m.dir + "': cannot commit after a failed write");
  try {
    Batch& b = m.batches[m.current];
    if (b.used < b.slots.size() && !b.slots[b.used].points.empty()) ++b.used;
    if (b.used > 0) m.submit();
    m.wait();
    if (!m.have_id) {  // empty store
      m.store_id = m.options.store_id ? m.options.store_id : m.derive_id(nullptr, 0);
      m.have_id = true;
    }
    uint8_t header[format::kPointsHeaderBytes];
    format::write_points_header(header, m.store_id);
    m.points_file->pwrite(header, sizeof header, 0);
    const uint64_t points_size = m.points_file->size();
    m.points_file->commit();

    format::Manifest man;
    man.store_id = m.store_id;
    man.point_count = m.appended;
    man.attributes = m.attributes;
    man.flags = m.options.shuffle ? format::kFlagShuffle : 0;
    man.chunk_points = m.options.chunk_points;
    man.bounds = m.bounds;
    man.points_file_size = points_size;
    man.raw_total = m.raw_total;
    man.chunks = m.chunks;
    const std::vector<uint8_t> bytes = format::serialize_manifest(man);
    fileio::AtomicFile manifest((fs::path(m.temp_dir) / kManifestName).string());
    manifest.write(bytes.data(), bytes.size());
    manifest.commit();

    // Publish the directory. A replaced store is first moved aside, and moved back if the
    // second rename fails, so the final name never holds a partial store.
    check_target(m.dir, m.options.replace_existing);
    std::error_code ec;
    if (fs::exists(m.dir, ec) && is_store(m.dir)) {
      const std::string old = m.dir + ".old." + std::to_string(::getpid());
      fs::remove_all(old, ec);
      fileio::rename_file(m.dir, old);
      try {
        fileio::rename_file(m.temp_dir, m.dir);
      } catch (...) {
        ::rename(old.c_str(), m.dir.c_str());
        throw;
      }
      fs::remove_all(old, ec);
    } else {
      fileio::rename_file(m.temp_dir, m.dir);
    }
    m.committed = true;
    const std::string parent = fs::path(m.dir).parent_path().string();
    fileio::fsync_dir(parent.empty() ? "." : parent);

    WriteSummary s;
    s.points = m.appended;
    s.chunks = m.chunks.size();
    s.raw_bytes = m.raw_total;
    s.compressed_bytes = m.compressed_total;
    s.file_bytes = points_size + bytes.size();
    return s;
  } catch (...) {
    m.failed = true;
    throw;
  }
}

// ---- resumable writing --------------------------------------------------------------------
namespace {

constexpr const char* kStateTag = "SSSTWCK1";
constexpr uint32_t kStateVersion = 1;
constexpr uint32_t kStateShuffle = 1u << 0;
constexpr uint32_t kStateHaveId = 1u << 1;
// A pending point in the state: every field of Point up to and including `flags`.
constexpr size_t kStatePointBytes = offsetof(Point, flags) + 1;
static_assert(kStatePointBytes == 44);

void put_box(fileio::StateOut& o, const Box3& b) {
  for (int k = 0; k < 3; ++k) o.put(b.lo[k]);
  for (int k = 0; k < 3; ++k) o.put(b.hi[k]);
}
Box3 get_box(fileio::StateIn& in) {
  Box3 b;
  for (int k = 0; k < 3; ++k) b.lo[k] = in.get<double>();
  for (int k = 0; k < 3; ++k) b.hi[k] = in.get<double>();
  return b;
}

}  // namespace

std::string StoreWriter::checkpoint() {
  Impl& m = *impl_;
  if (m.committed) throw Error("store '" + m.dir + "': checkpoint after commit");
  if (m.abandoned) throw Error("store '" + m.dir + "': checkpoint after abandon");
  if (m.failed) throw Error("store '" + m.dir + "': cannot checkpoint after a failed write");
  try {
    m.drain_full();
    const uint64_t durable = m.points_file->checkpoint();
    if (!m.temp_dir_synced) {
      // The temporary directory's own entry, so that the whole of it survives a power loss.
      const std::string parent = fs::path(m.temp_dir).parent_path().string();
      fileio::fsync_dir(parent.empty() ? "." : parent);
      m.temp_dir_synced = true;
    }
    const std::vector<Point>& pending = m.batches[m.current].slots[0].points;
    fileio::StateOut o;
    o.put<uint32_t>(m.attributes);
    o.put<uint32_t>(m.options.chunk_points);
    o.put<uint32_t>((m.options.shuffle ? kStateShuffle : 0) | (m.have_id ? kStateHaveId : 0));
    o.put<uint64_t>(m.options.store_id);
    o.put<uint64_t>(m.store_id);
    o.put<uint64_t>(m.appended);
    o.put<uint64_t>(durable);
    o.put<uint64_t>(m.raw_total);
    o.put<uint64_t>(m.compressed_total);
    put_box(o, m.bounds);
    o.put<uint64_t>(m.chunks.size());
    for (const ChunkInfo& c : m.chunks) {
      o.put(c.offset);
      o.put(c.compressed_size);
      o.put(c.raw_size);
      o.put(c.point_count);
      for (int k = 0; k < 3; ++k) o.put(c.origin[k]);
      put_box(o, c.bounds);
      o.put(c.checksum);
    }
    o.put<uint64_t>(pending.size());
    for (const Point& q : pending) o.bytes(&q, kStatePointBytes);
    return o.seal(kStateTag, kStateVersion);
  } catch (...) {
    m.failed = true;  // a failed fsync is final: the page cache may have dropped the data
    throw;
  }
}

std::unique_ptr<StoreWriter> StoreWriter::resume(std::string dir, const std::string& state,
                                                 const WriterOptions& options) {
  if (dir.empty()) throw UsageError("the store directory name is empty");
  while (dir.size() > 1 && dir.back() == '/') dir.pop_back();
  fileio::StateIn in(state, kStateTag, kStateVersion, "store writer");
  std::unique_ptr<StoreWriter> w(new StoreWriter());
  Impl& m = *w->impl_;
  // Leave the temporary alone until it has been validated: a failed resume must not destroy
  // what a later, corrected attempt could still use.
  m.abandoned = true;
  m.dir = dir;
  m.attributes = in.get<uint32_t>();
  m.options = options;
  m.options.chunk_points = in.get<uint32_t>();
  const uint32_t flags = in.get<uint32_t>();
  m.options.shuffle = flags & kStateShuffle;
  m.have_id = flags & kStateHaveId;
  m.options.store_id = in.get<uint64_t>();
  m.store_id = in.get<uint64_t>();
  m.appended = in.get<uint64_t>();
  const uint64_t durable = in.get<uint64_t>();
  m.raw_total = in.get<uint64_t>();
  m.compressed_total = in.get<uint64_t>();
  m.bounds = get_box(in);
  const uint64_t nchunks = in.get<uint64_t>();
  if (m.attributes & ~format::kKnownAttributes) in.fail("unknown attribute bits");
  if (m.options.chunk_points == 0 || m.options.chunk_points > kMaxChunkPoints)
    in.fail("chunk size " + std::to_string(m.options.chunk_points) + " out of range");
  if (flags & ~(kStateShuffle | kStateHaveId)) in.fail("unknown flags");
  if (nchunks > in.remaining() / 100) in.fail("chunk count larger than the state");
  if (nchunks > 0 && !m.have_id) in.fail("chunks written but no store id");
  m.chunks.resize(size_t(nchunks));
  uint64_t offset = format::kPointsHeaderBytes, first = 0, raw = 0;
  for (uint64_t i = 0; i < nchunks; ++i) {
    ChunkInfo& c = m.chunks[size_t(i)];
    c.id = i;
    c.offset = in.get<uint64_t>();
    c.compressed_size = in.get<uint32_t>();
    c.raw_size = in.get<uint32_t>();
    c.point_count = in.get<uint32_t>();
    for (int k = 0; k < 3; ++k) c.origin[k] = in.get<double>();
    c.bounds = get_box(in);
    c.checksum = in.get<uint64_t>();
    c.first_point = first;
    if (c.offset != offset) in.fail("chunk " + std::to_string(i) + " is not contiguous");
    if (c.point_count != m.options.chunk_points)
      in.fail("chunk " + std::to_string(i) + " is not full");
    offset += c.compressed_size;
    first += c.point_count;
    raw += c.raw_size;
  }
  const uint64_t npending = in.get<uint64_t>();
  if (npending >= m.options.chunk_points) in.fail("more pending points than a chunk holds");
  if (npending * kStatePointBytes != in.remaining()) in.fail("pending points do not match");
  if (offset != durable || offset - format::kPointsHeaderBytes != m.compressed_total ||
      raw != m.raw_total || first + npending != m.appended)
    in.fail("the totals disagree with the chunk directory");
  m.allocate_batches();
  std::vector<Point>& pending = m.batches[0].slots[0].points;
  pending.resize(size_t(npending));
  for (Point& q : pending) {
    q = Point{};
    in.bytes(&q, kStatePointBytes);
  }
  in.done();

  m.temp_dir = options.temp_dir.empty() ? dir + ".tmp." + std::to_string(::getpid())
                                        : options.temp_dir;
  while (m.temp_dir.size() > 1 && m.temp_dir.back() == '/') m.temp_dir.pop_back();
  check_target(dir, options.replace_existing);
  const std::string temp = points_temp(m.temp_dir);
  m.points_file = fileio::AtomicFile::reopen(points_final(m.temp_dir), temp, durable,
                                             size_t(4) << 20);
  // Every unit written before the checkpoint is read back and checked: a chunk damaged on disk
  // while the job was down must be found now, not after the store was published.
  {
    const int fd = fileio::open_for_read(temp);
    try {
      std::vector<uint8_t> bytes, decoded;
      for (const ChunkInfo& c : m.chunks) {
        bytes.resize(c.compressed_size);
        fileio::pread_all(fd, bytes.data(), bytes.size(), c.offset, temp);
        format::check_and_decompress(bytes.data(), c, m.store_id, m.chunks.size(), temp,
                                     decoded);
      }
    } catch (...) {
      fileio::close_fd(fd);
      m.points_file->abandon();
      throw;
    }
    fileio::close_fd(fd);
  }
  m.temp_dir_synced = true;
  m.abandoned = false;
  return w;
}

void StoreWriter::abandon() {
  Impl& m = *impl_;
  if (m.committed) return;
  try {
    m.wait();
  } catch (...) {
  }
  if (m.points_file) m.points_file->abandon();
  m.abandoned = true;
}

uint64_t StoreWriter::count() const { return impl_->appended; }
const std::string& StoreWriter::dir() const { return impl_->dir; }
const std::string& StoreWriter::temp_dir() const { return impl_->temp_dir; }

}  // namespace specstream::store
