// Out-of-core BSP build (see out_of_core.hpp).
//
// The recursion is depth first, left before right, so blocks reach the output store in
// order. Every node is split at the exact median of its (coordinate, original index) keys;
// how that key is found depends on the memory budget (selection in core, or histogram passes
// plus a selection among the points of the median's bin), the key itself does not. The same
// holds for the tight boxes (min/max are exact), so the output is a function of the input.
//
// Temporary partition files hold compact records (partition_record.hpp: the point as the
// input store keeps it and its index, 28 or 36 bytes); in core a record is the decoded point
// and its index (56 bytes). The distribution pass appends every point to its terminal's file,
// chunk by chunk in the order the workers finish them; the block emitted from a file does not
// depend on that order, nor on which path (streamed or in core) produced it: a block is sorted
// by index before its in-core BSP anyway.
#include "specstream/bsp/out_of_core.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_invoke.h>
#include <tbb/task_arena.h>
#include <tbb/task_group.h>
#include <time.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstring>
#include <filesystem>
#include <limits>
#include <memory>
#include <mutex>
#include <span>
#include <type_traits>

#include "histogram.hpp"
#include "partition_record.hpp"
#include "specstream/bsp/bsp_tree.hpp"
#include "specstream/core/blob.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/interrupt.hpp"
#include "specstream/core/units.hpp"

namespace specstream::bsp {
namespace {

using detail::CountHistogram;
using detail::Histogram;
using detail::kBins;
using detail::merge_hist;
using detail::with_bin_ends;

struct Rec {
  Point pt;
  uint64_t idx;  // index of the point in the input store: the tie-breaker of every split
};
static_assert(sizeof(Rec) == 56, "temporary record layout");
static_assert(detail::kPartitionRecordMaxBytes <= sizeof(Point),
              "a chunk's partition records take no more room than its points");
static_assert(std::is_trivially_copyable_v<Rec>, "records are read and written as bytes");

// A point inside a median interval as a split pass keeps it: the split needs its position and
// index only.
struct PosRec {
  PointPosition pt;
  uint64_t idx;
};
static_assert(sizeof(PosRec) == 32);

struct Key {
  double x;
  uint64_t idx;
};
inline bool operator<(const Key& a, const Key& b) {
  return a.x < b.x || (a.x == b.x && a.idx < b.idx);
}
inline bool operator<=(const Key& a, const Key& b) {
  return !(b < a);
}
// a < b (b comes after a), without branches; the same order as operator<.
inline bool after(const Key& a, const Key& b) {
  return (b.x > a.x) | ((b.x == a.x) & (b.idx > a.idx));
}
inline auto by_key(int axis) {
  return [axis](const auto& a, const auto& b) {
    return a.pt.p[axis] < b.pt.p[axis] || (a.pt.p[axis] == b.pt.p[axis] && a.idx < b.idx);
  };
}

// In-core nodes at least this large split their two children in parallel.
constexpr uint64_t kParallelSplitPoints = 1u << 16;

// Running account of the buffers charged against memory_bytes.
struct Accounting {
  uint64_t current = 0, peak = 0;
  void add(uint64_t b) {
    current += b;
    peak = std::max(peak, current);
  }
  void sub(uint64_t b) { current -= std::min(current, b); }
};

struct Budget {
  uint32_t workers = 1;       // threads the passes and the block orderings use at once
  uint64_t io_bytes = 0;      // the bucket files' write buffers, all together
  uint64_t hist_bytes = 0;    // node histograms and the workers' pass accumulators
  uint64_t input_bytes = 0;   // chunk decode buffers and distribution batches, all workers
  uint64_t writer_bytes = 0;  // the output store writer's batches
  uint32_t writer_batch = 1;
  uint64_t block_bytes = 0;  // scratch of the block orderings, all workers
  uint64_t reserved = 0;     // sum of the above
  uint64_t core_bytes = 0;   // in-core node records / median interval records (the rest)
};

uint64_t block_scratch_bytes(const BlockParams& p) {
  const uint64_t bp = p.block_points;
  const uint64_t leaves = bp / std::max<uint32_t>(1, p.order_leaf_points) + 1;
  // Point copy + (index, slot) sort pairs + build_bsp's items (32 B) and order (4 B), its nodes
  // and per-level results.
  return bp * (sizeof(Point) + 16 + 32 + 4) + 2 * leaves * (sizeof(BspNode) + 4 + 128) + (1 << 16);
}

constexpr uint64_t kHistBytes = kBins * (sizeof(uint64_t) + 2 * sizeof(double));

// The minimum of every part is what one worker needs; what the budget has beyond the minimum
// (and one block in core) buys more workers, then larger histogram, buffer and writer areas.
// None of it changes a byte of the output.
Budget plan_budget(const store::StoreReader& in, const BlockParams& p, uint64_t memory) {
  Budget b;
  const uint64_t bpp = store::raw_bytes_per_point(in.attributes());
  // One worker decodes a chunk (points + raw bytes) and, in the distribution, holds its
  // points' partition records grouped by file (at most a point's size each) and nodes.
  const uint64_t per_worker_input =
      uint64_t(in.chunk_points()) * (2 * sizeof(Point) + bpp + 4) + (64 << 10);
  // Per worker: the chunk buffers, a block ordering's scratch, one node's split accumulators.
  const uint64_t per_worker = per_worker_input + block_scratch_bytes(p) + 7 * kHistBytes;
  const uint64_t raw = uint64_t(p.chunk_points) * bpp;
  // Decoded points, raw chunk bytes, and LZ4's worst-case output (raw + raw/255 + 16).
  const uint64_t slot = uint64_t(p.chunk_points) * sizeof(Point) + 2 * raw + raw / 255 + 16;
  auto total = [&] {
    b.input_bytes = b.workers * per_worker_input;
    b.block_bytes = b.workers * block_scratch_bytes(p);
    b.writer_bytes = 2 * b.writer_batch * slot + (64 << 10);
    b.reserved = b.io_bytes + b.hist_bytes + b.input_bytes + b.writer_bytes + b.block_bytes;
    return b.reserved;
  };
  b.io_bytes = 768 << 10;
  b.hist_bytes = (4 + 7) * kHistBytes;
  const uint64_t base = total() + uint64_t(p.block_points) * sizeof(Rec);
  const uint64_t spare = memory > base ? memory - base : 0;
  const uint32_t threads = uint32_t(std::max(1, tbb::this_task_arena::max_concurrency()));
  b.workers = uint32_t(std::clamp<uint64_t>(1 + spare / 4 / per_worker, 1, threads));
  b.hist_bytes += std::min<uint64_t>(64 << 20, spare / 16);
  b.io_bytes += std::min<uint64_t>(24 << 20, spare / 32);
  // Two batches (one filling, one compressing); more slots per batch only when they are cheap
  // next to the budget. The batch size never changes the store's bytes.
  b.writer_batch = uint32_t(std::clamp<uint64_t>(spare / 8 / (2 * slot), 1, 2 * threads));
  total();
  b.core_bytes = memory > b.reserved ? memory - b.reserved : 0;
  return b;
}

// A private directory under temp_dir, removed with everything in it on destruction.
// Where the partition files live. Without a journal: a private directory under temp_dir,
// removed with everything in it on destruction (also on error). With one: the caller's fixed
// directory, kept on error, so that a later process finds the files again.
class WorkDir {
 public:
  WorkDir(const std::string& parent, bool fixed) : fixed_(fixed) {
    fileio::make_dirs(parent);
    if (fixed) {
      path_ = parent;
      return;
    }
    static std::atomic<uint64_t> counter{0};
    path_ = (std::filesystem::path(parent) / ("specstream-bsp." + std::to_string(::getpid()) + "." +
                                              std::to_string(counter.fetch_add(1))))
                .string();
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
    fileio::make_dirs(path_);
  }
  ~WorkDir() {
    if (fixed_) return;
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  WorkDir(const WorkDir&) = delete;
  WorkDir& operator=(const WorkDir&) = delete;
  const std::string& path() const { return path_; }
  // Removes every file in the directory (a fresh start of a resumable build).
  void clear() const {
    std::error_code ec;
    std::vector<std::filesystem::path> old;
    for (const auto& e : std::filesystem::directory_iterator(path_, ec)) old.push_back(e.path());
    for (const auto& p : old) std::filesystem::remove_all(p, ec);
  }

 private:
  std::string path_;
  bool fixed_;
};

// Hashes the first `size` bytes of `path` into `h`; false when the file is missing or shorter.
bool hash_prefix(const std::string& path, uint64_t size, fileio::StreamingHash& h) {
  h.reset();
  std::error_code ec;
  const auto have = std::filesystem::file_size(path, ec);
  if (ec || have < size) return false;
  if (size == 0) return true;
  const int fd = fileio::open_for_read(path);
  try {
    std::vector<char> buf(size_t(std::min<uint64_t>(size, 1 << 20)));
    for (uint64_t off = 0; off < size;) {
      const size_t m = size_t(std::min<uint64_t>(buf.size(), size - off));
      fileio::pread_all(fd, buf.data(), m, off, path);
      h.update(buf.data(), m);
      off += m;
    }
  } catch (...) {
    fileio::close_fd(fd);
    throw;
  }
  fileio::close_fd(fd);
  return true;
}

// Appends partition records (`record` bytes each) to a temporary partition file through a
// bounded buffer (plain write(2)), keeping the xxHash64 of everything in the file. A writer
// whose file is fsynced at checkpoints (`writeback`) starts the disk writing each buffer as it
// is written, so that a checkpoint's fsync finds little left to write. A resumed writer
// continues a file that a killed process left: cut back to the length its checkpoint recorded (the
// caller has checked that prefix against the recorded hash, which it passes in).
class RecWriter {
 public:
  RecWriter(std::string path, std::byte* buffer, size_t capacity_records, size_t record,
            bool writeback, uint64_t keep_bytes = 0,
            const fileio::StreamingHash* prefix_hash = nullptr)
      : path_(std::move(path)),
        buf_(buffer),
        cap_(capacity_records * record),
        rec_(record),
        writeback_(writeback) {
    const int trunc = keep_bytes == 0 ? O_TRUNC : 0;
    fd_ = fileio::open_for_write(path_, trunc, 0600);
    // The file's name must be durable before a journaled unit names it (an fsync of the file
    // alone does not make its directory entry durable); a few partition files per pass.
    if (keep_bytes == 0) fileio::fsync_dir(std::filesystem::path(path_).parent_path().string());
    if (keep_bytes > 0) {
      fileio::truncate_fd(fd_, keep_bytes, path_);
      if (::lseek(fd_, off_t(keep_bytes), SEEK_SET) < 0) {
        const int e = errno;
        ::close(fd_);
        fd_ = -1;
        throw IoError("seek", path_, e);
      }
      size_ = keep_bytes;
      if (prefix_hash) hash_ = *prefix_hash;
    }
  }
  ~RecWriter() {
    if (fd_ >= 0) ::close(fd_);
  }
  RecWriter(const RecWriter&) = delete;
  RecWriter& operator=(const RecWriter&) = delete;
  // Appends k records (k * record bytes from r).
  void push(const std::byte* r, size_t k) {
    size_t bytes = k * rec_;
    while (bytes > 0) {
      const size_t part = std::min(bytes, cap_ - used_);
      std::memcpy(buf_ + used_, r, part);
      used_ += part;
      r += part;
      bytes -= part;
      if (used_ == cap_) flush();
    }
  }
  // Everything pushed so far is written and (durable) fsynced.
  void sync(bool durable) {
    flush();
    if (durable) fileio::fsync_fd(fd_, path_);
  }
  void close(bool durable) {
    sync(durable);
    fileio::close_fd(fd_);
    fd_ = -1;
  }
  uint64_t size() const { return size_; }        // bytes in the file (after a flush)
  uint64_t written() const { return written_; }  // bytes this writer wrote
  uint64_t digest() const { return hash_.digest(); }

 private:
  void flush() {
    if (used_ == 0) return;
    fileio::write_all(fd_, buf_, used_, path_);
    if (writeback_) fileio::start_writeback(fd_, size_, used_);
    hash_.update(buf_, used_);
    size_ += used_;
    written_ += used_;
    used_ = 0;
  }
  std::string path_;
  std::byte* buf_;
  size_t cap_, rec_, used_ = 0;  // (bytes)
  bool writeback_;
  int fd_ = -1;
  uint64_t size_ = 0, written_ = 0;
  fileio::StreamingHash hash_;
};

// A copy of the input's positions as its chunks keep them (float32 offsets from the chunk's
// origin, x[n] y[n] z[n], 12 bytes a point, uncompressed), written by the first split pass of
// a process and read by the passes after it. From the input store a pass pays, per chunk, an
// xxHash64 of all its compressed attributes, an LZ4 decompression and a byte-plane unshuffle;
// from the copy, a read of the positions alone and their XXH3. A chunk's bytes sit at 12 times
// its first point's index, so the workers write and read chunks in any order. The copy belongs
// to the process (a resumed build makes its own): nothing is journaled about it.
class PositionCopy {
 public:
  ~PositionCopy() { close(); }
  void create(const std::string& path, uint64_t chunks) {
    close();
    path_ = path;
    fd_ = fileio::open_for_write(path_, O_TRUNC, 0600);
    hash_.assign(chunks, 0);
    ready_ = false;
  }
  bool writing() const { return fd_ >= 0 && !ready_; }
  bool ready() const { return ready_; }
  // Every chunk is written: from now on the passes read.
  void finish() {
    if (fd_ < 0) return;
    fileio::close_fd(fd_);
    fd_ = fileio::open_for_read(path_);
    ready_ = true;
  }
  void write(uint64_t chunk, uint64_t first_point, const std::vector<float>& xyz) {
    fileio::pwrite_all(fd_, xyz.data(), xyz.size() * sizeof(float), first_point * kBytes, path_);
    hash_[chunk] = xxh3(xyz.data(), xyz.size() * sizeof(float));
  }
  void read(uint64_t chunk, uint64_t first_point, size_t n, std::vector<float>& xyz) const {
    xyz.resize(3 * n);
    fileio::pread_all(fd_, xyz.data(), xyz.size() * sizeof(float), first_point * kBytes, path_);
    if (xxh3(xyz.data(), xyz.size() * sizeof(float)) != hash_[chunk])
      throw Error(path_ + ": the positions of chunk " + std::to_string(chunk) +
                  " read back differ from those written (a disk or memory fault)");
  }
  // Closes and deletes the file.
  void close() {
    if (fd_ < 0) return;
    ::close(fd_);
    fd_ = -1;
    ready_ = false;
    std::error_code ec;
    std::filesystem::remove(path_, ec);
  }
  static constexpr uint64_t kBytes = 3 * sizeof(float);

 private:
  std::string path_;
  int fd_ = -1;
  bool ready_ = false;
  std::vector<uint64_t> hash_;
};

// A node of the streamed part of the top tree: split by passes over the input store, or
// (terminal) a bucket file of its records that is split in core.
struct OpenNode {
  Box3 box;
  uint64_t begin = 0, count = 0;
  int axis = 0;
  Key split{};  // once split: a point goes left iff its key <= split
  double plane = 0;
  int32_t child[2] = {-1, -1};
  bool terminal = false;
  bool has_hist = false;
  Histogram<double> hist;  // coordinates along `axis`, until the node is split
};

struct Interval {
  Key lo{}, hi{};
  uint64_t below = 0, inside = 0;
};

struct SideAcc {
  uint64_t count = 0;
  Box3 box;
  CountHistogram h[3];
};

// What one worker gathers in a split pass: per node of the group two sides. (The records
// inside the nodes' median intervals go to one shared area.)
struct SplitAcc {
  std::vector<SideAcc> side;
};

// Stages of a build, in order; a checkpoint records the stage it was made in.
enum Stage : uint32_t { kSplit = 1, kDistribute = 2, kEmit = 3, kCommitted = 4 };
constexpr uint32_t kTagState = 0x50534242;  // "BBSP"
constexpr uint32_t kStateFormat = 1;
// Partition files written by one distribution pass at most.
constexpr size_t kMaxBuckets = 256;

// A terminal node's partition file: its records, `bytes` long, xxHash64 `hash`
// (of those bytes, as written).
struct Bucket {
  uint32_t node = 0;  // in open_
  uint64_t bytes = 0;
  uint64_t hash = 0;
};

// A terminal node in depth-first order: its open node and its node in the block tree.
struct Terminal {
  uint32_t open = 0;
  int32_t node = 0;
};

// The build. Above the in-core nodes the tree is made level by level: each level's nodes are
// split by READ-ONLY passes over the input store (decoded in parallel; a point finds its node
// by descending the splits made so far), a histogram along the node's axis narrows its median
// to an interval, a split pass collects the records inside the interval (they fit in core),
// selects the exact median among them and gathers the children's counts, boxes and
// histograms. Only when every node of the frontier fits in core is each point written once,
// to its node's bucket file; then the buckets are split in core in depth-first order, which
// emits the blocks in store order. Min/max and counts are exact and merged in a fixed order,
// so the passes' parallelism cannot change the tree.
//
// Units (a resumable build checkpoints at the end of each): a group of nodes split by
// streaming passes; unit_points input points written to the partition files by the
// distribution pass (all its files fsynced, their lengths and hashes recorded); the blocks of
// about unit_points points appended to the output store, and the end of every terminal node
// (the output writer's checkpoint); the commit of the output store.
class Builder {
 public:
  Builder(const store::StoreReader& in, const std::string& output, const BlockParams& params,
          const Budget& budget, const std::string& temp_dir, const ResumeOptions& ro)
      : in_(in),
        codec_(in),
        output_(output),
        params_(params),
        budget_(budget),
        ro_(ro),
        journaled_(ro.journal != nullptr),
        temp_(temp_dir, ro.journal != nullptr),
        arena_(int(std::max<uint32_t>(1, budget.workers))) {
    acct_.add(budget.io_bytes + budget.hist_bytes + budget.input_bytes + budget.writer_bytes +
              budget.block_bytes);
    scratch_.resize(std::max<uint32_t>(1, budget.workers));
    wo_.chunk_points = params.chunk_points;
    wo_.batch_chunks = budget.writer_batch;
    if (journaled_) {
      // A fixed name a later process finds; the job owns the output path.
      wo_.temp_dir = output + ".partial";
      wo_.replace_existing = true;
    }
  }

  // In a journaled build a writer unwound by an error keeps its temporary, as a killed
  // process would, so that the resume continues from its last checkpoint.
  ~Builder() {
    if (journaled_ && out_) {
      try {
        out_->abandon();
      } catch (...) {
      }
    }
  }

  void run() {
    const uint64_t n = in_.count();
    if (n == 0) return;
    bool resumed = false;
    if (journaled_)
      resumed = ro_.journal->resume([&](const std::string& state) { load_state(state); });
    if (!resumed) {
      reset_state();
      if (journaled_) {
        temp_.clear();
        std::error_code ec;
        std::filesystem::remove_all(wo_.temp_dir, ec);
      }
    }
    resumed_from = items_;
    if (journaled_) ro_.journal->started(items_);
    auto t = std::chrono::steady_clock::now();
    auto lap = [&t](double& into) {
      const auto now = std::chrono::steady_clock::now();
      into += std::chrono::duration<double>(now - t).count();
      t = now;
    };
    if (stage_ == kSplit) split_stage();
    lap(stats.seconds_split);
    if (stage_ == kDistribute) distribute_stage();
    lap(stats.seconds_distribute);
    if (stage_ == kEmit) emit_stage();
    lap(stats.seconds_emit);
    // kCommitted: the output store is complete; the caller reads its boxes back.
    remove_buckets(dfs_.size());
  }

  BlockTree tree;
  BuildStats stats;
  Accounting acct_;
  uint64_t stats_points_read_ = 0;
  uint64_t resumed_from = 0;  // items
  uint64_t items() const { return items_; }
  store::WriteSummary summary;

 private:
  bool fits_in_core(uint64_t n) const { return n * sizeof(Rec) <= budget_.core_bytes; }
  bool is_terminal(uint64_t n) const { return n <= params_.block_points || fits_in_core(n); }
  uint64_t core_cap() const { return std::max<uint64_t>(budget_.core_bytes / sizeof(Rec), 1); }

  int32_t add_node(const Box3& box, uint64_t begin, uint64_t n, int32_t parent) {
    BlockNode d;
    d.box = box;
    d.begin = begin;
    d.end = begin + n;
    d.parent = parent;
    tree.nodes.push_back(d);
    if (tree.nodes.size() > uint64_t(std::numeric_limits<int32_t>::max()))
      throw Error("block tree too large");
    return int32_t(tree.nodes.size() - 1);
  }

  // ---- progress, interrupts, checkpoints ---------------------------------------------------
  void step() {
    if (journaled_) ro_.journal->step(items_);
  }
  bool interrupted() const { return ro_.interruptible && interrupt_signal() != 0; }
  void poll() {
    if (ro_.interruptible) throw_if_interrupted();
  }

  void reset_state() {
    stage_ = kSplit;
    items_ = 0;
    open_.clear();
    level_.clear();
    level_pos_ = 0;
    buckets_.clear();
    dist_group_ = dist_chunk_ = 0;
    term_ = blocks_done_ = 0;
    tree = BlockTree{};
    dfs_.clear();
  }

  void checkpoint() {
    if (!journaled_) return;
    BlobWriter w(kTagState);
    w.u32(kStateFormat);
    w.u64(in_.store_id());
    w.u64(in_.count());
    w.u32(in_.attributes());
    w.u32(params_.block_points);
    w.u32(params_.chunk_points);
    w.u32(params_.order_leaf_points);
    w.u32(stage_);
    w.u64(items_);
    w.u64(open_.size());
    for (const OpenNode& d : open_) {
      w.pod(d.box);
      w.u64(d.begin);
      w.u64(d.count);
      w.u32(uint32_t(d.axis));
      w.f64(d.split.x);
      w.u64(d.split.idx);
      w.f64(d.plane);
      w.u32(uint32_t(d.child[0]));
      w.u32(uint32_t(d.child[1]));
      w.u32(d.terminal ? 1 : 0);
      // A frontier node's histogram (6 KiB) saves its resume a pass over the input.
      w.u32(d.has_hist ? 1 : 0);
      if (d.has_hist) {
        w.f64(d.hist.a);
        w.f64(d.hist.b);
        w.f64(d.hist.scale);
        // (Stored as three arrays, count, min, max: the state format predates the bins'
        // interleaving.)
        std::vector<uint64_t> count(kBins);
        std::vector<double> mn(kBins), mx(kBins);
        for (uint32_t b = 0; b < kBins; ++b) {
          count[b] = d.hist.bins[b].count;
          mn[b] = d.hist.bins[b].mn;
          mx[b] = d.hist.bins[b].mx;
        }
        w.vec(count);
        w.vec(mn);
        w.vec(mx);
      }
    }
    w.vec(level_);
    w.u64(level_pos_);
    w.u64(buckets_.size());
    for (const Bucket& b : buckets_) {
      w.u32(b.node);
      w.u64(b.bytes);
      w.u64(b.hash);
    }
    w.u64(dist_group_);
    w.u64(dist_chunk_);
    w.u64(term_);
    w.u64(blocks_done_);
    // The split planes of the in-core nodes made so far (everything else follows from open_).
    w.u64(tree.nodes.size());
    for (const BlockNode& d : tree.nodes) {
      w.u32(uint32_t(d.axis));
      w.f64(d.split);
    }
    w.str(stage_ == kEmit && out_ ? out_->checkpoint() : std::string());
    ro_.journal->checkpoint(w.finish());
    ++checkpoints_;
    recent_terms_.push_back(term_);
    if (recent_terms_.size() > 3) recent_terms_.erase(recent_terms_.begin());
    // A partition file is deleted once none of the three newest checkpoints (those a resume
    // tries) is before the end of its node.
    if (stage_ == kEmit || stage_ == kCommitted)
      remove_buckets(*std::min_element(recent_terms_.begin(), recent_terms_.end()));
  }

  // Restores the state of a checkpoint; throws FormatError / Error when it, or a file it
  // needs, is damaged or missing (the caller then tries an older one). Nothing it does harms
  // an older checkpoint: files are only cut back to lengths no older checkpoint exceeds.
  void load_state(const std::string& blob) {
    reset_state();
    const std::string what = "bsp checkpoint";
    BlobReader r(blob, kTagState, what);
    if (r.u32() != kStateFormat) throw FormatError(what + ": another format version");
    const uint64_t sid = r.u64(), cnt = r.u64();
    const uint32_t attr = r.u32(), bp = r.u32(), cp = r.u32(), lp = r.u32();
    if (sid != in_.store_id() || cnt != in_.count() || attr != in_.attributes() ||
        bp != params_.block_points || cp != params_.chunk_points || lp != params_.order_leaf_points)
      throw FormatError(what + ": made for another input store or other block parameters");
    const uint32_t stage = r.u32();
    if (stage < kSplit || stage > kCommitted) throw FormatError(what + ": unknown stage");
    const uint64_t items = r.u64();
    const uint64_t nopen = r.u64();
    if (nopen > r.remaining() / 100) throw FormatError(what + ": node count beyond the blob");
    std::vector<OpenNode> open(nopen);
    for (uint64_t i = 0; i < nopen; ++i) {
      OpenNode& d = open[i];
      d.box = r.pod<Box3>();
      d.begin = r.u64();
      d.count = r.u64();
      d.axis = int(r.u32());
      d.split.x = r.f64();
      d.split.idx = r.u64();
      d.plane = r.f64();
      d.child[0] = int32_t(r.u32());
      d.child[1] = int32_t(r.u32());
      d.terminal = r.u32() != 0;
      d.has_hist = r.u32() != 0;
      if (d.has_hist) {
        d.hist.a = r.f64();
        d.hist.b = r.f64();
        d.hist.scale = r.f64();
        const std::vector<uint64_t> count = r.vec<uint64_t>();
        const std::vector<double> mn = r.vec<double>();
        const std::vector<double> mx = r.vec<double>();
        if (count.size() != kBins || mn.size() != kBins || mx.size() != kBins)
          throw FormatError(what + ": bad histogram");
        d.hist.bins.resize(kBins);
        for (uint32_t b = 0; b < kBins; ++b) d.hist.bins[b] = {count[b], mn[b], mx[b]};
      }
    }
    // Structure: the root holds every point, children follow their parent and split its
    // range, terminals are leaves. (A blob passed its checksum; this guards the logic.)
    if (!open.empty() && (open[0].begin != 0 || open[0].count != in_.count()))
      throw FormatError(what + ": root does not hold the input");
    for (uint64_t i = 0; i < nopen; ++i) {
      const OpenNode& d = open[i];
      if (d.axis < 0 || d.axis > 2) throw FormatError(what + ": bad axis");
      if ((d.child[0] < 0) != (d.child[1] < 0)) throw FormatError(what + ": bad links");
      if (d.child[0] < 0) continue;
      if (d.terminal) throw FormatError(what + ": a terminal node is split");
      for (int32_t c : d.child)
        if (uint64_t(c) <= i || uint64_t(c) >= nopen) throw FormatError(what + ": bad links");
      const OpenNode& l = open[size_t(d.child[0])];
      const OpenNode& rr = open[size_t(d.child[1])];
      if (l.begin != d.begin || l.count != d.count - d.count / 2 || rr.begin != d.begin + l.count ||
          rr.count != d.count / 2)
        throw FormatError(what + ": child ranges do not split their parent");
    }
    std::vector<uint32_t> level = r.vec<uint32_t>();
    const uint64_t level_pos = r.u64();
    for (uint32_t o : level)
      if (o >= nopen) throw FormatError(what + ": bad level");
    if (level_pos > level.size()) throw FormatError(what + ": bad level position");
    const uint64_t nb = r.u64();
    if (nb > r.remaining() / 20) throw FormatError(what + ": bucket count beyond the blob");
    std::vector<Bucket> buckets(nb);
    for (Bucket& b : buckets) {
      b.node = r.u32();
      b.bytes = r.u64();
      b.hash = r.u64();
      if (b.node >= nopen || open[b.node].child[0] >= 0 ||
          b.bytes > open[b.node].count * codec_.bytes())
        throw FormatError(what + ": bad partition entry");
    }
    const uint64_t dist_group = r.u64(), dist_chunk = r.u64();
    const uint64_t term = r.u64(), blocks_done = r.u64();
    const uint64_t nnodes = r.u64();
    if (nnodes > r.remaining() / 12) throw FormatError(what + ": tree size beyond the blob");
    std::vector<std::pair<int32_t, double>> planes(nnodes);
    for (auto& p : planes) {
      p.first = int32_t(r.u32());
      p.second = r.f64();
    }
    const std::string writer_state = r.str();
    r.expect_end();

    stage_ = Stage(stage);
    items_ = items;
    open_ = std::move(open);
    level_ = std::move(level);
    level_pos_ = level_pos;
    buckets_ = std::move(buckets);
    dist_group_ = dist_group;
    dist_chunk_ = dist_chunk;
    term_ = term;
    blocks_done_ = blocks_done;

    if (stage_ == kSplit) {
      // The budget may differ from the checkpointing run's: which nodes are terminal
      // follows this one (a node split further than needed changes nothing in the output).
      for (OpenNode& d : open_)
        if (d.child[0] < 0) d.terminal = is_terminal(d.count);
      return;
    }
    // From the distribution on, the terminals are fixed: they must fit this budget.
    for (size_t i = 0; i < open_.size(); ++i)
      if (open_[i].child[0] < 0 && !is_terminal(open_[i].count))
        throw Error(what + ": its partitions need more memory than this budget (" +
                    format_bytes(budget_.core_bytes) + " of records) holds");
    if (open_.empty()) throw FormatError(what + ": no tree");
    if (buckets_.size() != count_leaves() && !(open_.size() == 1 && buckets_.empty()))
      throw FormatError(what + ": partition list does not match the tree");
    if (stage_ == kDistribute) {
      if (dist_group_ >= buckets_.size() || dist_chunk_ > in_.chunk_count())
        throw FormatError(what + ": distribution position out of range");
      check_group_files();
      return;
    }
    build_skeleton();
    if (planes.size() != tree.nodes.size())
      throw FormatError(what + ": tree size differs from its skeleton");
    for (size_t i = 0; i < planes.size(); ++i) {
      tree.nodes[i].axis = planes[i].first;
      tree.nodes[i].split = planes[i].second;
    }
    if (term_ > dfs_.size() || blocks_done_ > tree.blocks.size())
      throw FormatError(what + ": emission position out of range");
    if (stage_ == kCommitted) {
      store::StoreReader check(output_);  // the committed store (validated manifest)
      if (check.count() != in_.count()) throw FormatError(output_ + ": point count differs");
      return;
    }
    if (term_ < dfs_.size()) {
      const BlockNode& t = tree.nodes[size_t(dfs_[term_].node)];
      const uint64_t at = point_of_block(blocks_done_);
      if (at < t.begin || at >= t.end) throw FormatError(what + ": emission position mismatch");
    } else if (blocks_done_ != tree.blocks.size()) {
      throw FormatError(what + ": emission position mismatch");
    }
    // Last: the writer (it re-verifies its chunks). A resumed writer that is destroyed
    // removes its temporary, so nothing may fail after it.
    out_ = store::StoreWriter::resume(output_, writer_state, wo_);
    if (out_->count() != point_of_block(blocks_done_)) {
      out_->abandon();
      out_.reset();
      throw FormatError(what + ": the output holds another number of points");
    }
    recent_terms_.assign(1, term_);
  }

  uint64_t count_leaves() const {
    uint64_t k = 0;
    for (const OpenNode& d : open_) k += d.child[0] < 0;
    return k;
  }
  uint64_t point_of_block(uint64_t b) const {
    return b < tree.blocks.size() ? tree.nodes[tree.blocks[b]].begin : in_.count();
  }

  // The partition files of the distribution group in progress, against their checkpointed
  // lengths and hashes. A damaged one restarts the group's pass from its first chunk.
  void check_group_files() {
    group_hash_.assign(std::min(kMaxBuckets, buckets_.size() - dist_group_),
                       fileio::StreamingHash{});
    if (dist_chunk_ == 0) return;
    for (size_t s = 0; s < group_hash_.size(); ++s) {
      const Bucket& b = buckets_[dist_group_ + s];
      const std::string path = bucket_path(b.node);
      if (!hash_prefix(path, b.bytes, group_hash_[s]) || group_hash_[s].digest() != b.hash) {
        if (ro_.journal)
          ro_.journal->note("bsp: partition file " + path +
                            " is shorter than or differs from its checkpoint; its distribution"
                            " pass is redone");
        for (size_t k = 0; k < group_hash_.size(); ++k) {
          buckets_[dist_group_ + k].bytes = 0;
          buckets_[dist_group_ + k].hash = fileio::StreamingHash{}.digest();
          group_hash_[k].reset();
        }
        dist_chunk_ = 0;
        return;
      }
    }
  }

  // ---- passes ----------------------------------------------------------------------------
  // fn(points, n, first_index) for every chunk of the input store, chunks in parallel (in
  // the arena of budget_.workers threads, so the decode buffers stay within the budget), in
  // batches: between two, the pass reports progress and polls for an interrupt.
  // The passes that split look at positions only (PointPosition: half the bytes of a Point to
  // write and read again), from the position copy once a pass has written it; the
  // whole-input terminal needs whole points.
  void decode(uint64_t c, std::vector<Point>& buf) { in_.decode_chunk(c, buf); }
  void decode(uint64_t c, std::vector<PointPosition>& buf) {
    thread_local std::vector<float> xyz;
    const store::ChunkInfo& info = in_.chunk_info(c);
    if (copy_.ready()) {
      copy_.read(c, info.first_point, info.point_count, xyz);
    } else {
      in_.decode_position_offsets(c, xyz);
      if (copy_.writing()) copy_.write(c, info.first_point, xyz);
    }
    store::StoreReader::positions_from_offsets(info, xyz, buf);
  }
  template <class P = PointPosition, class Fn>
  void chunk_pass(Fn&& fn, bool count_items = true) {
    stats_points_read_ += in_.count();
    constexpr bool positions = std::is_same_v<P, PointPosition>;
    if (positions && !copy_.ready() && stage_ == kSplit)
      copy_.create(temp_.path() + "/positions.bin", in_.chunk_count());
    stats.bytes_read +=
        positions && copy_.ready() ? in_.count() * PositionCopy::kBytes : in_.compressed_bytes();
    tbb::enumerable_thread_specific<std::vector<P>> bufs;
    const uint64_t chunks = in_.chunk_count();
    const uint64_t batch = std::max<uint64_t>(8, 4 * uint64_t(budget_.workers));
    for (uint64_t c0 = 0; c0 < chunks; c0 += batch) {
      const uint64_t c1 = std::min(chunks, c0 + batch);
      arena_.execute([&] {
        tbb::parallel_for(tbb::blocked_range<uint64_t>(c0, c1, 1), [&](auto& r) {
          std::vector<P>& buf = bufs.local();
          for (uint64_t c = r.begin(); c != r.end(); ++c) {
            decode(c, buf);
            fn(static_cast<const P*>(buf.data()), buf.size(), in_.chunk_info(c).first_point);
          }
        });
      });
      if (count_items) {
        items_ += chunk_first(c1) - chunk_first(c0);
        step();
      }
      poll();
    }
    if (positions && copy_.writing()) copy_.finish();
  }
  uint64_t chunk_first(uint64_t c) const {
    return c < in_.chunk_count() ? in_.chunk_info(c).first_point : in_.count();
  }

  // The splits made so far, packed for descend_all (rebuilt before every pass).
  struct DescentNode {
    Key split;
    int32_t child[2];
    int32_t axis;
  };
  void refresh_descent() {
    descent_.resize(open_.size());
    for (size_t o = 0; o < open_.size(); ++o) {
      const OpenNode& d = open_[o];
      descent_[o] = DescentNode{d.split, {d.child[0], d.child[1]}, d.axis};
    }
  }

  // The frontier node of each point p[i] (index first + i): down the splits made so far.
  // Points go down in groups of kLanes, a level at a time for the whole group: one point's
  // path is a chain of dependent loads and compares, and sixteen independent chains keep the
  // core busy where one left it waiting (it was 85 % of the distribution's per-chunk loop).
  // (Which side a point falls on is a coin toss per level: the comparison is made without
  // branches, which the branch predictor would get wrong half the time.)
  template <class P>
  void descend_all(const P* p, size_t m, uint64_t first, uint32_t* out) const {
    constexpr size_t kLanes = 16;
    const DescentNode* nodes = descent_.data();
    for (size_t i0 = 0; i0 < m; i0 += kLanes) {
      const size_t lanes = std::min(kLanes, m - i0);
      uint32_t o[kLanes] = {};
      for (bool moved = true; moved;) {
        moved = false;
        for (size_t j = 0; j < lanes; ++j) {
          const DescentNode& d = nodes[o[j]];
          if (d.child[0] < 0) continue;
          const Key key{p[i0 + j].p[d.axis], first + i0 + j};
          o[j] = uint32_t(d.child[size_t(after(d.split, key))]);
          moved = true;
        }
      }
      std::memcpy(out + i0, o, lanes * sizeof(uint32_t));
    }
  }

  // chunk_pass with each point's frontier node: fn(points, n, first_index, nodes).
  template <class Fn>
  void node_pass(Fn&& fn) {
    refresh_descent();
    tbb::enumerable_thread_specific<std::vector<uint32_t>> bufs;
    chunk_pass([&](const PointPosition* p, size_t m, uint64_t first) {
      std::vector<uint32_t>& nodes = bufs.local();
      nodes.resize(m);
      descend_all(p, m, first, nodes.data());
      fn(p, m, first, static_cast<const uint32_t*>(nodes.data()));
    });
  }

  // The group's slot of each open node (-1: not in the group).
  void set_slots(const std::vector<uint32_t>& group) {
    slot_.assign(open_.size(), -1);
    for (size_t s = 0; s < group.size(); ++s) slot_[group[s]] = int32_t(s);
  }

  // Histograms along their axes for the nodes of `group` that have none (one pass).
  void hist_pass(const std::vector<uint32_t>& group) {
    std::vector<uint32_t> need;
    for (uint32_t o : group)
      if (!open_[o].has_hist) need.push_back(o);
    if (need.empty()) return;
    set_slots(need);
    tbb::enumerable_thread_specific<std::vector<Histogram<double>>> accs([&] {
      std::vector<Histogram<double>> v(need.size());
      for (size_t s = 0; s < need.size(); ++s) {
        const OpenNode& d = open_[need[s]];
        v[s].reset(d.box.lo[d.axis], d.box.hi[d.axis]);
      }
      return v;
    });
    node_pass([&](const PointPosition* p, size_t m, uint64_t, const uint32_t* nodes) {
      auto& v = accs.local();
      for (size_t i = 0; i < m; ++i) {
        const uint32_t o = nodes[i];
        const int32_t s = slot_[o];
        if (s >= 0) v[size_t(s)].add(p[i].p[open_[o].axis]);
      }
    });
    for (size_t s = 0; s < need.size(); ++s) {
      OpenNode& d = open_[need[s]];
      bool first = true;
      for (auto& v : accs) {
        if (first)
          d.hist = std::move(v[s]);
        else
          merge_hist(d.hist, v[s]);
        first = false;
      }
      d.has_hist = true;
    }
  }

  // The interval of the key of rank k from a histogram of coordinates, clipped to [clip_lo,
  // clip_hi] (the interval a refinement started from).
  static void from_x_hist(Interval& iv, const Histogram<double>& hx, uint64_t k, const Key& clip_lo,
                          const Key& clip_hi) {
    uint64_t cum = 0;
    for (uint32_t b = 0; b < kBins; ++b) {
      if (iv.below + cum + hx.bins[b].count > k) {
        iv.below += cum;
        iv.inside = hx.bins[b].count;
        iv.lo = std::max(Key{hx.bins[b].mn, 0}, clip_lo);
        iv.hi = std::min(Key{hx.bins[b].mx, std::numeric_limits<uint64_t>::max()}, clip_hi);
        return;
      }
      cum += hx.bins[b].count;
    }
    throw Error("internal: median rank beyond the histogram count");
  }

  // Narrows the intervals of the nodes in `which` by one refinement pass each (in one pass):
  // every refinement strictly shrinks the interval (its ends are keys that occur, and they
  // fall in different bins), by coordinate and then, when all candidates share one coordinate,
  // by index.
  void refine(const std::vector<uint32_t>& which, std::vector<Interval>& ivs,
              const std::vector<uint64_t>& ranks) {
    ++stats.refine_passes;
    set_slots(which);
    struct Acc {
      std::vector<Histogram<double>> hx;
      std::vector<Histogram<uint64_t>> hi;
    };
    auto by_index = [&](size_t s) { return !(ivs[s].lo.x < ivs[s].hi.x); };
    tbb::enumerable_thread_specific<Acc> accs([&] {
      Acc a;
      a.hx.resize(which.size());
      a.hi.resize(which.size());
      for (size_t s = 0; s < which.size(); ++s) {
        if (by_index(s))
          a.hi[s].reset(ivs[s].lo.idx, std::min<uint64_t>(ivs[s].hi.idx, in_.count() - 1));
        else
          a.hx[s].reset(ivs[s].lo.x, ivs[s].hi.x);
      }
      return a;
    });
    node_pass([&](const PointPosition* p, size_t m, uint64_t first, const uint32_t* nodes) {
      Acc& a = accs.local();
      for (size_t i = 0; i < m; ++i) {
        const uint64_t idx = first + i;
        const uint32_t o = nodes[i];
        const int32_t s = slot_[o];
        if (s < 0) continue;
        const Key key{p[i].p[open_[o].axis], idx};
        const Interval& iv = ivs[size_t(s)];
        if (!(iv.lo <= key && key <= iv.hi)) continue;
        if (by_index(size_t(s)))
          a.hi[size_t(s)].add(idx);
        else
          a.hx[size_t(s)].add(key.x);
      }
    });
    for (size_t s = 0; s < which.size(); ++s) {
      Interval& iv = ivs[s];
      const Key lo = iv.lo, hi = iv.hi;
      bool first = true;
      if (!by_index(s)) {
        Histogram<double> hx;
        for (Acc& a : accs) {
          if (first)
            hx = std::move(a.hx[s]);
          else
            merge_hist(hx, a.hx[s]);
          first = false;
        }
        from_x_hist(iv, hx, ranks[s], lo, hi);
        continue;
      }
      Histogram<uint64_t> hix;
      for (Acc& a : accs) {
        if (first)
          hix = std::move(a.hi[s]);
        else
          merge_hist(hix, a.hi[s]);
        first = false;
      }
      uint64_t cum = 0;
      bool found = false;
      for (uint32_t b = 0; b < kBins && !found; ++b) {
        if (iv.below + cum + hix.bins[b].count > ranks[s]) {
          iv.below += cum;
          iv.inside = hix.bins[b].count;
          iv.lo = Key{lo.x, hix.bins[b].mn};
          iv.hi = Key{lo.x, hix.bins[b].mx};
          found = true;
        }
        cum += hix.bins[b].count;
      }
      if (!found) throw Error("internal: median rank beyond the index histogram count");
    }
  }

  // Splits the nodes of one level, in groups whose accumulators fit the histogram area.
  // Splits the nodes of the level in progress (level_), from level_pos_ on, in groups whose
  // accumulators fit the histogram area; each group is a unit.
  void split_level() {
    const std::vector<uint32_t>& split = level_;
    const uint64_t workers = std::max<uint32_t>(1, budget_.workers);
    // The children's histograms (kept for the next level) are made in the split pass when
    // the whole level's fit in half the area; otherwise the next level makes them in a pass.
    const bool with_hists = 2 * split.size() * kHistBytes <= budget_.hist_bytes / 2;
    const uint64_t per_node =
        with_hists ? workers * 6 * kHistBytes + 3 * kHistBytes : (workers + 1) * kHistBytes;
    const uint64_t area = with_hists ? budget_.hist_bytes / 2 : budget_.hist_bytes;
    // At most core_cap() nodes a group, so that one record inside each interval fits.
    const size_t group_size =
        size_t(std::clamp<uint64_t>(area / per_node, 1, std::max<uint64_t>(1, core_cap())));
    while (level_pos_ < split.size()) {
      const size_t g0 = level_pos_, g1 = std::min(split.size(), g0 + group_size);
      std::vector<uint32_t> group;
      for (size_t i = g0; i < g1; ++i)  // (a resume with a larger budget may find terminals)
        if (open_[split[i]].child[0] < 0 && !open_[split[i]].terminal) group.push_back(split[i]);
      if (!group.empty()) {
        hist_pass(group);
        split_group(group, with_hists);
      }
      level_pos_ = g1;
      checkpoint();  // a unit: this group's nodes are split
    }
  }

  void split_group(const std::vector<uint32_t>& group, bool with_hists) {
    const size_t G = group.size();
    std::vector<Interval> ivs(G);
    std::vector<uint64_t> ranks(G);
    const Key all_lo{-std::numeric_limits<double>::infinity(), 0};
    const Key all_hi{std::numeric_limits<double>::infinity(), std::numeric_limits<uint64_t>::max()};
    for (size_t s = 0; s < G; ++s) {
      OpenNode& d = open_[group[s]];
      const uint64_t nl = d.count - d.count / 2;
      ranks[s] = nl - 1;
      from_x_hist(ivs[s], d.hist, ranks[s], all_lo, all_hi);
      d.hist = Histogram<double>{};
      d.has_hist = false;
      ++stats.out_of_core_nodes;
    }
    // The records inside the intervals are held in core together: narrow until they fit.
    const uint64_t cap = core_cap();
    while (true) {
      uint64_t sum = 0;
      for (const Interval& iv : ivs) sum += iv.inside;
      if (sum <= cap) break;
      const uint64_t each = std::max<uint64_t>(1, cap / G);
      std::vector<uint32_t> which;
      std::vector<Interval> sub;
      std::vector<uint64_t> sub_ranks;
      std::vector<size_t> at;
      for (size_t s = 0; s < G; ++s)
        if (ivs[s].inside > each) {
          which.push_back(group[s]);
          sub.push_back(ivs[s]);
          sub_ranks.push_back(ranks[s]);
          at.push_back(s);
        }
      if (which.empty()) throw Error("internal: median intervals cannot be narrowed");
      refine(which, sub, sub_ranks);
      for (size_t i = 0; i < at.size(); ++i) ivs[at[i]] = sub[i];
    }

    // The split pass. The records inside the intervals go to one area sized by the counts
    // the histograms gave, node by node; the workers claim slots in it, so the order within a
    // node depends on the scheduling, but nothing taken from it does (the selection of the
    // median key, which records lie at or below it, their count, boxes and histograms).
    // (Per-worker vectors grown by doubling, then merged, held three times as much at the end
    // of the pass, and left the allocator's per-thread arenas holding it afterwards.)
    set_slots(group);
    std::vector<uint64_t> mid_at(G + 1, 0);
    for (size_t s = 0; s < G; ++s) mid_at[s + 1] = mid_at[s] + ivs[s].inside;
    const uint64_t inside_total = mid_at[G];
    acct_.add(inside_total * sizeof(PosRec));
    std::vector<PosRec> mid_area(inside_total);
    std::unique_ptr<std::atomic<uint64_t>[]> mid_fill(new std::atomic<uint64_t>[G]);
    for (size_t s = 0; s < G; ++s) mid_fill[s].store(0, std::memory_order_relaxed);
    // Histograms only for the children that will be split by streaming passes (their counts
    // are known before the pass): the last streamed level's children are all terminal, and
    // its pass then adds each point to no histogram instead of three.
    std::vector<uint8_t> hist_of(2 * G, 0);
    for (size_t s = 0; s < G; ++s) {
      const uint64_t n = open_[group[s]].count, nl = n - n / 2;
      hist_of[2 * s] = with_hists && !is_terminal(nl);
      hist_of[2 * s + 1] = with_hists && !is_terminal(n - nl);
    }
    tbb::enumerable_thread_specific<SplitAcc> accs([&] {
      SplitAcc a;
      a.side.resize(2 * G);
      for (size_t s = 0; s < G; ++s) {
        const Box3& box = open_[group[s]].box;
        for (int side = 0; side < 2; ++side)
          if (hist_of[2 * s + size_t(side)])
            for (int k = 0; k < 3; ++k) a.side[2 * s + side].h[k].reset(box.lo[k], box.hi[k]);
      }
      return a;
    });
    node_pass([&](const PointPosition* p, size_t m, uint64_t first, const uint32_t* nodes) {
      SplitAcc& a = accs.local();
      for (size_t i = 0; i < m; ++i) {
        const uint64_t idx = first + i;
        const uint32_t o = nodes[i];
        const int32_t s = slot_[o];
        if (s < 0) continue;
        const Key key{p[i].p[open_[o].axis], idx};
        const Interval& iv = ivs[size_t(s)];
        const bool right = after(iv.hi, key);
        if (!(right | after(key, iv.lo))) {  // inside the interval (few points)
          const uint64_t at = mid_fill[size_t(s)].fetch_add(1, std::memory_order_relaxed);
          if (at < iv.inside) mid_area[mid_at[size_t(s)] + at] = PosRec{p[i], idx};
          continue;
        }
        const size_t side = 2 * size_t(s) + size_t(right);
        SideAcc& sa = a.side[side];
        ++sa.count;
        sa.box.add(p[i].p);
        if (hist_of[side])
          for (int k = 0; k < 3; ++k) sa.h[k].add(p[i].p[k]);
      }
    });
    for (size_t s = 0; s < G; ++s) {
      const uint32_t o = group[s];
      SideAcc sides[2];
      bool first = true;
      for (SplitAcc& a : accs) {
        for (int side = 0; side < 2; ++side) {
          SideAcc& from = a.side[2 * s + size_t(side)];
          SideAcc& into = sides[side];
          into.count += from.count;
          into.box.add(from.box);
          if (hist_of[2 * s + size_t(side)])
            for (int k = 0; k < 3; ++k) {
              if (first)
                into.h[k] = std::move(from.h[k]);
              else
                merge_hist(into.h[k], from.h[k]);
            }
        }
        first = false;
      }
      if (mid_fill[s].load(std::memory_order_relaxed) != ivs[s].inside)
        throw Error("internal: median interval count changed between passes");
      const std::span<PosRec> mid(mid_area.data() + mid_at[s], ivs[s].inside);
      const int axis = open_[o].axis;
      const uint64_t n = open_[o].count, nl = n - n / 2;
      const uint64_t r = ranks[s] - ivs[s].below;
      std::nth_element(mid.begin(), mid.begin() + ptrdiff_t(r), mid.end(), by_key(axis));
      for (uint64_t i = 0; i < mid.size(); ++i) {
        const int side = i <= r ? 0 : 1;
        SideAcc& sa = sides[side];
        ++sa.count;
        sa.box.add(mid[i].pt.p);
        if (hist_of[2 * s + size_t(side)])
          for (int k = 0; k < 3; ++k) sa.h[k].add(mid[i].pt.p[k]);
      }
      if (sides[0].count != nl || sides[1].count != n - nl)
        throw Error("internal: partition counts " + std::to_string(sides[0].count) + " + " +
                    std::to_string(sides[1].count) + " differ from the median split of " +
                    std::to_string(n));
      const Key split{mid[r].pt.p[axis], mid[r].idx};
      const uint64_t begin = open_[o].begin;
      for (int side = 0; side < 2; ++side) {
        OpenNode c;
        c.box = sides[side].box;
        c.begin = side == 0 ? begin : begin + nl;
        c.count = sides[side].count;
        c.axis = c.box.longest_axis();
        c.terminal = is_terminal(c.count);
        if (hist_of[2 * s + size_t(side)] && !c.terminal) {
          c.hist = with_bin_ends(sides[side].h[c.axis], c.box.lo[c.axis], c.box.hi[c.axis]);
          c.has_hist = true;
        }
        open_.push_back(std::move(c));
      }
      OpenNode& d = open_[o];  // (push_back may have moved it)
      d.split = split;
      d.plane = 0.5 * (sides[0].box.hi[axis] + sides[1].box.lo[axis]);
      d.child[0] = int32_t(open_.size() - 2);
      d.child[1] = int32_t(open_.size() - 1);
    }
    acct_.sub(inside_total * sizeof(PosRec));
  }

  // ---- stage 1: the streamed splits ------------------------------------------------------
  void split_stage() {
    const uint64_t n = in_.count();
    if (open_.empty()) {
      if (fits_in_core(n)) {
        // The whole input is one terminal node, read from the input store itself.
        OpenNode root;
        root.count = n;
        root.terminal = true;
        open_.push_back(std::move(root));
      } else {
        first_pass();
      }
    }
    while (true) {
      if (level_pos_ >= level_.size()) {
        // The next level: the leaves still too large (the children of the last level, in
        // the order it made them; after a resume with a smaller budget, others too).
        level_.clear();
        level_pos_ = 0;
        for (uint32_t o = 0; o < open_.size(); ++o)
          if (open_[o].child[0] < 0 && !open_[o].terminal) level_.push_back(o);
        if (level_.empty()) break;
      }
      split_level();
    }
    copy_.close();
    if (open_.size() == 1) {
      start_emit();
      return;
    }
    for (uint32_t o = 0; o < open_.size(); ++o)
      if (open_[o].child[0] < 0) buckets_.push_back(Bucket{o, 0, fileio::StreamingHash{}.digest()});
    stage_ = kDistribute;
    dist_group_ = dist_chunk_ = 0;
    group_hash_.assign(std::min(kMaxBuckets, buckets_.size()), fileio::StreamingHash{});
  }

  // The tight box, and a histogram per axis over the manifest bounds (which the decoded
  // positions exceed by rounding at most: the bin function clamps).
  void first_pass() {
    struct Acc {
      Box3 box;
      Histogram<double> h[3];
    };
    const Box3& mb = in_.bounds();
    tbb::enumerable_thread_specific<Acc> accs([&] {
      Acc a;
      for (int k = 0; k < 3; ++k) a.h[k].reset(mb.lo[k], mb.hi[k]);
      return a;
    });
    chunk_pass([&](const PointPosition* p, size_t m, uint64_t) {
      Acc& a = accs.local();
      for (size_t i = 0; i < m; ++i) {
        a.box.add(p[i].p);
        for (int k = 0; k < 3; ++k) a.h[k].add(p[i].p[k]);
      }
    });
    OpenNode root;
    root.count = in_.count();
    bool first = true;
    Histogram<double> h[3];
    for (Acc& a : accs) {
      root.box.add(a.box);
      for (int k = 0; k < 3; ++k) {
        if (first)
          h[k] = std::move(a.h[k]);
        else
          merge_hist(h[k], a.h[k]);
      }
      first = false;
    }
    root.axis = root.box.longest_axis();
    root.hist = std::move(h[root.axis]);
    root.has_hist = true;
    open_.push_back(std::move(root));
  }

  // ---- stage 2: the distribution ---------------------------------------------------------
  // Writes every point once, to the bucket file of its terminal node (in passes of at most
  // kMaxBuckets files).
  void distribute_stage() {
    while (dist_group_ < buckets_.size()) {
      const size_t G = std::min(kMaxBuckets, buckets_.size() - dist_group_);
      distribute_pass(dist_group_, G, dist_chunk_, true);
      dist_group_ += G;
      dist_chunk_ = 0;
      if (dist_group_ < buckets_.size()) {
        group_hash_.assign(std::min(kMaxBuckets, buckets_.size() - dist_group_),
                           fileio::StreamingHash{});
        checkpoint();
        poll();
      }
    }
    start_emit();
  }

  // One pass over the input from chunk `from`, appending to the files of buckets_[first,
  // first + G). With `units` the files continue from their checkpointed lengths (group_hash_
  // holds the hashes of those prefixes) and every unit_points input points the files are
  // fsynced and the state journaled; without, the files are written anew (a damaged file
  // made again).
  //
  // The workers do everything for their chunks: decode, descend, encode the records grouped
  // by file, and append each group to its file under the file's lock (the write's copy into
  // the page cache then runs on every core; one thread appending all of them was the pass's
  // limit). The chunks' groups reach a file in whichever order the workers finish; nothing
  // depends on the order of the records in a file (a block is sorted by index before it is
  // ordered), and a checkpoint is taken between batches, when every chunk before it is in.
  void distribute_pass(size_t first, size_t G, uint64_t from, bool units) {
    const size_t R = codec_.bytes();
    const size_t cap = std::max<size_t>(64, budget_.io_bytes / G / R);
    std::vector<std::byte> buffers(G * cap * R);
    std::vector<std::unique_ptr<RecWriter>> w(G);
    std::unique_ptr<std::mutex[]> locks(new std::mutex[G]);
    std::vector<int32_t> slot(open_.size(), -1);
    for (size_t s = 0; s < G; ++s) {
      const Bucket& b = buckets_[first + s];
      slot[b.node] = int32_t(s);
      const bool cont = units && from > 0;
      w[s] = std::make_unique<RecWriter>(bucket_path(b.node), buffers.data() + s * cap * R, cap, R,
                                         journaled_, cont ? b.bytes : 0,
                                         cont ? &group_hash_[s] : nullptr);
    }
    auto record = [&] {
      for (size_t s = 0; s < G; ++s) {
        buckets_[first + s].bytes = w[s]->size();
        buckets_[first + s].hash = w[s]->digest();
      }
    };
    refresh_descent();
    const uint64_t chunks = in_.chunk_count();
    // A checkpoint fsyncs all G files: with many, the unit grows so that the fsyncs stay
    // a small cost per point.
    const uint64_t unit = std::max<uint64_t>(1, ro_.unit_points) * std::max<uint64_t>(1, G / 8);
    uint64_t since = 0;
    stats_points_read_ += chunk_first(chunks) - chunk_first(from);
    // Per worker: the decoded chunk (whose points are then encoded, grouped by file, into
    // `grouped`: at most 40 of their 48 bytes), the points' nodes and the groups' starts.
    struct Scratch {
      std::vector<Point> pts;
      std::vector<uint32_t> where, start, fill;
      std::vector<std::byte> grouped;
    };
    tbb::enumerable_thread_specific<Scratch> scratch;
    auto distribute_chunk = [&](uint64_t c) {
      Scratch& sc = scratch.local();
      in_.decode_chunk(c, sc.pts);
      stats_bytes_read_.fetch_add(in_.chunk_info(c).compressed_size);
      const uint64_t first_point = in_.chunk_info(c).first_point;
      const uint64_t chunk = codec_.chunk_of(first_point);
      const size_t m = sc.pts.size();
      sc.where.resize(m);
      descend_all(sc.pts.data(), m, first_point, sc.where.data());
      sc.start.assign(G + 1, 0);
      for (size_t i = 0; i < m; ++i)
        if (const int32_t sl = slot[sc.where[i]]; sl >= 0) ++sc.start[size_t(sl) + 1];
      for (size_t g = 0; g < G; ++g) sc.start[g + 1] += sc.start[g];
      sc.fill.assign(sc.start.begin(), sc.start.end() - 1);
      sc.grouped.resize(size_t(sc.start[G]) * R);
      for (size_t i = 0; i < m; ++i)
        if (const int32_t sl = slot[sc.where[i]]; sl >= 0)
          codec_.encode(sc.pts[i], first_point + i, chunk,
                        sc.grouped.data() + size_t(sc.fill[size_t(sl)]++) * R);
      for (size_t g = 0; g < G; ++g)
        if (const uint32_t k = sc.start[g + 1] - sc.start[g]; k > 0) {
          const std::lock_guard<std::mutex> hold(locks[g]);
          w[g]->push(sc.grouped.data() + size_t(sc.start[g]) * R, k);
        }
    };
    const uint64_t batch =
        std::max<uint64_t>(8, 4 * uint64_t(std::max<uint32_t>(1, budget_.workers)));
    for (uint64_t c0 = from; c0 < chunks; c0 += batch) {
      const uint64_t c1 = std::min(chunks, c0 + batch);
      arena_.execute([&] {
        tbb::parallel_for(tbb::blocked_range<uint64_t>(c0, c1, 1), [&](const auto& r) {
          for (uint64_t c = r.begin(); c != r.end(); ++c) distribute_chunk(c);
        });
      });
      if (!units) continue;
      const uint64_t done = chunk_first(c1) - chunk_first(c0);
      items_ += done;
      since += done;
      step();
      const bool stop = interrupted();
      if (c1 < chunks && (since >= unit || stop)) {
        for (auto& x : w) x->sync(journaled_);
        record();
        dist_chunk_ = c1;
        checkpoint();
        since = 0;
        if (stop) poll();
      }
    }
    for (auto& x : w) {
      x->close(journaled_);
      stats.bytes_written += x->written();
    }
    record();
  }

  std::string bucket_path(uint32_t o) const {
    return temp_.path() + "/node" + std::to_string(o) + ".bin";
  }

  // Deletes the partition files of the terminals before dfs position `t`.
  void remove_buckets(size_t t) {
    for (; removed_ < std::min(t, dfs_.size()); ++removed_) {
      if (open_.size() == 1) continue;  // the input store was the source
      std::error_code ec;
      std::filesystem::remove(bucket_path(dfs_[removed_].open), ec);
    }
  }

  // ---- stage 3: the blocks ---------------------------------------------------------------
  void start_emit() {
    stage_ = kEmit;
    term_ = blocks_done_ = 0;
    build_skeleton();
    std::error_code ec;
    if (journaled_) std::filesystem::remove_all(wo_.temp_dir, ec);
    out_ = std::make_unique<store::StoreWriter>(output_, in_.attributes(), wo_);
    checkpoint();
    poll();
  }

  // The whole tree's nodes in depth-first pre-order: the streamed nodes (with their planes),
  // and below each terminal the shape of its in-core subtree, which depends on its point
  // count and block_points only. The in-core splits fill in the axes and planes later.
  void build_skeleton() {
    tree.nodes.clear();
    tree.blocks.clear();
    dfs_.clear();
    removed_ = 0;
    skeleton_open(0, -1);
    for (size_t i = 0; i < tree.nodes.size(); ++i)
      if (tree.nodes[i].count() <= params_.block_points) {
        tree.nodes[i].block = int32_t(tree.blocks.size());
        tree.blocks.push_back(uint32_t(i));
      }
  }
  int32_t skeleton_open(uint32_t o, int32_t parent) {
    const OpenNode& d = open_[o];
    const int32_t id = add_node(d.box, d.begin, d.count, parent);
    if (d.child[0] < 0) {
      dfs_.push_back(Terminal{o, id});
      skeleton(id);
      return id;
    }
    tree.nodes[size_t(id)].axis = d.axis;
    tree.nodes[size_t(id)].split = d.plane;
    const int32_t l = skeleton_open(uint32_t(d.child[0]), id);
    const int32_t r = skeleton_open(uint32_t(d.child[1]), id);
    tree.nodes[size_t(id)].left = l;
    tree.nodes[size_t(id)].right = r;
    return id;
  }
  void skeleton(int32_t id) {
    const uint64_t n = tree.nodes[size_t(id)].count();
    if (n <= params_.block_points) return;
    const uint64_t begin = tree.nodes[size_t(id)].begin, nl = n - n / 2;
    const int32_t l = add_node(Box3{}, begin, nl, id);
    tree.nodes[size_t(id)].left = l;
    skeleton(l);
    const int32_t r = add_node(Box3{}, begin + nl, n - nl, id);
    tree.nodes[size_t(id)].right = r;
    skeleton(r);
  }

  void emit_stage() {
    for (; term_ < dfs_.size();) {
      if (term_ + 1 < dfs_.size()) prefetch(dfs_[term_ + 1]);
      emit_terminal(dfs_[term_]);
      ++term_;
      if (term_ < dfs_.size()) {
        checkpoint();
        poll();
      }
    }
    summary = out_->commit();
    out_.reset();
    stage_ = kCommitted;
    checkpoint();
  }

  // Asks the kernel to read the next terminal's partition file while this one is ordered
  // (its pages may have left the page cache since the distribution wrote them).
  void prefetch(const Terminal& t) const {
    if (open_.size() == 1) return;
    const int fd = ::open(bucket_path(t.open).c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) return;  // (load_terminal reports a missing file)
    (void)::posix_fadvise(fd, 0, 0, POSIX_FADV_WILLNEED);
    ::close(fd);
  }

  // Reads a terminal's records into the core area: the input store itself when it is the
  // only node, else its partition file, checked against the length and hash the
  // distribution recorded (a damaged or missing file is written again by one pass).
  void load_terminal(const Terminal& t) {
    const OpenNode& d = open_[t.open];
    reserve_core(d.count);
    core_.resize(d.count);  // (no fill: every record is read or made below)
    if (open_.size() == 1) {
      Rec* recs = core_.data();
      chunk_pass<Point>(
          [&](const Point* p, size_t m, uint64_t first) {
            for (size_t i = 0; i < m; ++i) recs[first + i] = Rec{p[i], first + i};
          },
          false);
      return;
    }
    size_t bi = 0;
    while (bi < buckets_.size() && buckets_[bi].node != t.open) ++bi;
    if (bi == buckets_.size()) throw Error("internal: terminal without a partition file");
    const std::string path = bucket_path(t.open);
    for (int attempt = 0;; ++attempt) {
      // The file is read into the tail of the records' area and decoded forward from there
      // (decode_in_place): the 56-byte records it becomes never overtake the compact ones
      // still to be read.
      const uint64_t bytes = d.count * codec_.bytes();
      std::byte* const tail =
          reinterpret_cast<std::byte*>(core_.data()) + (d.count * sizeof(Rec) - bytes);
      bool ok = false;
      std::error_code ec;
      if (buckets_[bi].bytes == bytes && std::filesystem::file_size(path, ec) == bytes && !ec) {
        const int fd = fileio::open_for_read(path);
        try {
          (void)::posix_fadvise(fd, 0, 0, POSIX_FADV_SEQUENTIAL);
          // In pieces on every worker: copying hundreds of MiB out of the page cache (and
          // faulting the core area in) on one thread left the other cores idle.
          constexpr uint64_t kPiece = 8ull << 20;
          std::byte* const dst = tail;
          arena_.execute([&] {
            tbb::parallel_for(uint64_t(0), (bytes + kPiece - 1) / kPiece, [&](uint64_t k) {
              const uint64_t off = k * kPiece;
              fileio::pread_all(fd, dst + off, size_t(std::min(kPiece, bytes - off)), off, path);
            });
          });
        } catch (...) {
          fileio::close_fd(fd);
          throw;
        }
        fileio::close_fd(fd);
        stats_points_read_ += d.count;
        stats.bytes_read += bytes;
        ok = !journaled_ || xxh64(tail, bytes, 0) == buckets_[bi].hash;
      }
      if (ok) {
        decode_in_place(tail, d.count);
        return;
      }
      if (attempt > 0) throw Error(path + ": partition file written again is still unreadable");
      if (ro_.journal)
        ro_.journal->note("bsp: partition file " + path +
                          " is missing or differs from its checkpoint; it is written again");
      // Its unit again: one pass over the input writing this file only (its padding bytes
      // may differ, so its new hash is taken as it is).
      distribute_pass(bi, 1, 0, false);
      ++rewritten_buckets_;
    }
  }

  // Decodes the n compact records at `src` (the tail of the core area) into the core area's
  // first n records. Record i's 56 bytes end at or before the start of compact record j's as
  // long as 56 (i + 1) <= tail offset + R j, so the records are decoded in waves: each wave
  // (in parallel) takes every record whose destination lies below the first compact record
  // not yet decoded. A wave takes (56 - R) / 56 of what is left (some 10-20 waves for
  // millions of records, the last few thousand one by one).
  void decode_in_place(const std::byte* src, uint64_t n) {
    const uint64_t R = codec_.bytes();
    const uint64_t T = n * (sizeof(Rec) - R);  // the tail's offset in the area
    Rec* dst = core_.data();
    auto decode_one = [&](uint64_t i) {
      std::byte one[detail::kPartitionRecordMaxBytes];
      std::memcpy(one, src + i * R, R);  // (the last record's destination overlaps it)
      Rec r;
      codec_.decode(one, r.pt, r.idx);
      std::memcpy(static_cast<void*>(dst + i), &r, sizeof(Rec));
    };
    uint64_t done = 0;
    while (done < n) {
      uint64_t end = std::min<uint64_t>(n, (T + R * done) / sizeof(Rec));
      if (end <= done) {
        decode_one(done++);
        continue;
      }
      if (end - done < (1u << 14)) {
        for (uint64_t i = done; i < end; ++i) decode_one(i);
      } else {
        arena_.execute([&] {
          tbb::parallel_for(tbb::blocked_range<uint64_t>(done, end, 1u << 13), [&](const auto& r) {
            for (uint64_t i = r.begin(); i != r.end(); ++i) decode_one(i);
          });
        });
      }
      done = end;
    }
  }

  void emit_terminal(const Terminal& t) {
    load_terminal(t);
    Rec* recs = core_.data();
    const uint64_t n = core_.size();
    Box3 box;
    for (uint64_t i = 0; i < n; ++i) box.add(recs[i].pt.p);
    tree.nodes[size_t(t.node)].box = box;
    // A resumed terminal: the subtrees whose blocks are all in the output are not split again.
    const uint64_t done_end = point_of_block(blocks_done_);
    const uint64_t base = tree.nodes[size_t(t.node)].begin;
    arena_.execute([&] { split_in_core(recs, base, t.node, done_end); });
    const uint64_t end = tree.nodes[size_t(t.node)].end;
    uint64_t b1 = blocks_done_;
    while (b1 < tree.blocks.size() && tree.nodes[tree.blocks[b1]].begin < end) ++b1;
    const size_t w = scratch_.size();
    const uint64_t unit = std::max<uint64_t>(1, ro_.unit_points);
    uint64_t since = 0;
    for (uint64_t b0 = blocks_done_; b0 < b1; b0 += w) {
      const size_t m = size_t(std::min<uint64_t>(w, b1 - b0));
      arena_.execute([&] {
        tbb::parallel_for(size_t(0), m, [&](size_t k) {
          const BlockNode& d = tree.nodes[tree.blocks[b0 + k]];
          order_block(recs + (d.begin - base), d.count(), scratch_[k]);
        });
      });
      for (size_t k = 0; k < m; ++k) {
        out_->append(scratch_[k].pts.data(), scratch_[k].pts.size());
        ++blocks_done_;
        items_ += scratch_[k].pts.size();
        since += scratch_[k].pts.size();
        step();
      }
      const bool stop = interrupted();
      if (blocks_done_ < b1 && (since >= unit || stop)) {
        checkpoint();
        since = 0;
        if (stop) poll();
      }
    }
  }

  // The core area: one vector reused for every load (so buckets do not each allocate and
  // fault in fresh pages); it only grows, within core_bytes.
  void reserve_core(uint64_t n) {
    if (n <= core_.capacity()) return;
    acct_.sub(core_.capacity() * sizeof(Rec));
    core_.reserve(n);
    acct_.add(core_.capacity() * sizeof(Rec));
  }

  // Records' storage that is never zero-filled: a terminal's records are read over it at
  // once, and filling hundreds of MiB first (and faulting every page in for it) was a third
  // of the time the build spent loading terminals. Rec is an implicit-lifetime aggregate of
  // trivially copyable fields, so bytes read into the storage are its records.
  class CoreArea {
   public:
    void reserve(uint64_t n) {
      if (n <= cap_) return;
      mem_.reset();
      mem_.reset(new std::byte[n * sizeof(Rec)]);  // default-initialised: no fill
      cap_ = n;
      n_ = 0;
    }
    void resize(uint64_t n) {
      if (n > cap_)
        throw Error("internal: core area of " + std::to_string(cap_) + " records asked for " +
                    std::to_string(n));
      n_ = n;
    }
    Rec* data() { return reinterpret_cast<Rec*>(mem_.get()); }
    uint64_t size() const { return n_; }
    uint64_t capacity() const { return cap_; }

   private:
    std::unique_ptr<std::byte[]> mem_;
    uint64_t cap_ = 0, n_ = 0;
  };

  // Puts the nl records of smallest key (coordinate along `axis`, then index) first. Which
  // records go first is exact; how each side is arranged does not matter to anything built
  // from it (a block is put in index order before it is ordered, boxes are minima and maxima,
  // every split below takes the exact median of its side again). Large nodes use a count of
  // the coordinates in bins over [lo, hi], a selection among the keys of the median's bin only,
  // and one partition of the records: a selection over the 56-byte records themselves moved
  // them several times over.
  static void median_partition(Rec* b, uint64_t n, uint64_t nl, int axis, double lo, double hi) {
    constexpr uint64_t kMinBinned = 1u << 15;
    constexpr uint32_t kSplitBins = 4096;
    if (n < kMinBinned || !(hi > lo)) {
      std::nth_element(b, b + (nl - 1), b + n, by_key(axis));
      return;
    }
    const double scale = double(kSplitBins) / (hi - lo);
    auto bin_of = [&](double x) {
      const double t = (x - lo) * scale;
      return t >= double(kSplitBins - 1) ? kSplitBins - 1 : (t > 0 ? uint32_t(t) : 0u);
    };
    std::vector<uint64_t> count(kSplitBins, 0);
    for (uint64_t i = 0; i < n; ++i) ++count[bin_of(b[i].pt.p[axis])];
    const uint64_t rank = nl - 1;  // of the last record that goes first
    uint32_t k = 0;
    uint64_t below = 0;
    while (below + count[k] <= rank) below += count[k++];
    // A bin holding much of the node (coincident coordinates): select among the records.
    if (count[k] > n / 16) {
      std::nth_element(b, b + (nl - 1), b + n, by_key(axis));
      return;
    }
    std::vector<Key> keys;
    keys.reserve(count[k]);
    for (uint64_t i = 0; i < n; ++i)
      if (bin_of(b[i].pt.p[axis]) == k) keys.push_back(Key{b[i].pt.p[axis], b[i].idx});
    std::nth_element(keys.begin(), keys.begin() + ptrdiff_t(rank - below), keys.end());
    const Key m = keys[rank - below];
    Rec* mid = std::partition(b, b + n, [&](const Rec& r) {
      return !after(m, Key{r.pt.p[axis], r.idx});  // key <= m
    });
    if (uint64_t(mid - b) != nl) throw Error("internal: in-core median partition is off");
  }

  // ---- in core ---------------------------------------------------------------------------
  // Node `id` (box set) holds recs[0, n) (recs[0] is store position `base`). The shape of its
  // subtree is laid out already; the splits run in parallel on disjoint ranges, each writing
  // only its own nodes (the result cannot depend on scheduling). A subtree that ends at or
  // before `done_end` (its blocks are in the output: a resumed terminal) is not split again.
  void split_in_core(Rec* recs, uint64_t base, int32_t id, uint64_t done_end) {
    BlockNode& d = tree.nodes[size_t(id)];
    if (d.left < 0 || d.end <= done_end) return;
    Rec* b = recs + (d.begin - base);
    const uint64_t n = d.count(), nl = n - n / 2;
    if (n >= kParallelSplitPoints) poll();
    const int axis = d.box.longest_axis();
    median_partition(b, n, nl, axis, d.box.lo[axis], d.box.hi[axis]);
    Box3 lb, rb;
    for (uint64_t i = 0; i < nl; ++i) lb.add(b[i].pt.p);
    for (uint64_t i = nl; i < n; ++i) rb.add(b[i].pt.p);
    d.axis = axis;
    d.split = 0.5 * (lb.hi[axis] + rb.lo[axis]);
    tree.nodes[size_t(d.left)].box = lb;
    tree.nodes[size_t(d.right)].box = rb;
    const int32_t l = d.left, r = d.right;
    if (n >= kParallelSplitPoints) {
      tbb::parallel_invoke([&] { split_in_core(recs, base, l, done_end); },
                           [&] { split_in_core(recs, base, r, done_end); });
    } else {
      split_in_core(recs, base, l, done_end);
      split_in_core(recs, base, r, done_end);
    }
  }

  struct BlockScratch {
    std::vector<std::pair<uint64_t, uint32_t>> by_index, tmp;
    std::vector<Point> pts;
  };

  // Sorts (index, slot) pairs by index (the indices are distinct, so this is the one order a
  // comparison sort gives too): least significant digit first, 11 bits a pass, as many passes
  // as the largest index needs (three up to 2^33 points). A comparison sort of a block's pairs
  // was a sixth of the block ordering's time.
  static void sort_by_index(std::vector<std::pair<uint64_t, uint32_t>>& v,
                            std::vector<std::pair<uint64_t, uint32_t>>& tmp) {
    constexpr int kDigitBits = 11;
    constexpr size_t kDigits = size_t(1) << kDigitBits;
    uint64_t largest = 0;
    for (const auto& e : v) largest = std::max(largest, e.first);
    tmp.resize(v.size());
    uint32_t count[kDigits];
    for (int shift = 0; shift < 64 && (shift == 0 || (largest >> shift) != 0);
         shift += kDigitBits) {
      std::fill(std::begin(count), std::end(count), 0u);
      for (const auto& e : v) ++count[(e.first >> shift) & (kDigits - 1)];
      uint32_t sum = 0;
      for (uint32_t& c : count) {
        const uint32_t here = c;
        c = sum;
        sum += here;
      }
      for (const auto& e : v) tmp[count[(e.first >> shift) & (kDigits - 1)]++] = e;
      v.swap(tmp);
    }
  }

  // The block's points in their store order: index order first (so the content is the same
  // whichever path produced the block), then the in-core BSP's leaf order. (Sorting 16-byte
  // (index, slot) pairs, then gathering, moves far less than sorting the 56-byte records.)
  void order_block(const Rec* recs, uint64_t n, BlockScratch& s) const {
    s.by_index.resize(n);
    for (uint32_t i = 0; i < n; ++i) s.by_index[i] = {recs[i].idx, i};
    sort_by_index(s.by_index, s.tmp);
    s.pts.resize(n);
    for (uint64_t i = 0; i < n; ++i) s.pts[i] = recs[s.by_index[i].second].pt;
    BspTree t = build_bsp(std::span<const Point>(s.pts.data(), n), params_.order_leaf_points);
    // Permute in place: new pts[j] = old pts[order[j]] (order is consumed as the marker).
    std::vector<uint32_t>& order = t.order;
    for (uint32_t i = 0; i < n; ++i) {
      if (order[i] == i) continue;
      const Point tmp = s.pts[i];
      uint32_t j = i;
      while (true) {
        const uint32_t src = order[j];
        order[j] = j;
        if (src == i) {
          s.pts[j] = tmp;
          break;
        }
        s.pts[j] = s.pts[src];
        j = src;
      }
    }
  }

  const store::StoreReader& in_;
  const detail::PartitionCodec codec_;  // the partition files' records
  std::string output_;
  BlockParams params_;
  Budget budget_;
  ResumeOptions ro_;
  bool journaled_;
  WorkDir temp_;
  store::WriterOptions wo_;
  std::unique_ptr<store::StoreWriter> out_;
  tbb::task_arena arena_;
  std::vector<OpenNode> open_;
  std::vector<DescentNode> descent_;
  std::vector<int32_t> slot_;
  CoreArea core_;
  std::vector<BlockScratch> scratch_;
  // The state a checkpoint records.
  Stage stage_ = kSplit;
  uint64_t items_ = 0;
  PositionCopy copy_;
  std::vector<uint32_t> level_;  // the nodes of the level being split by streaming passes
  uint64_t level_pos_ = 0;       // its first node not yet split (a group starts there)
  std::vector<Bucket> buckets_;  // the terminals' partition files, in open_ order
  uint64_t dist_group_ = 0, dist_chunk_ = 0;  // distribution: first bucket of the pass, chunk
  uint64_t term_ = 0, blocks_done_ = 0;       // emission: terminal in dfs_, blocks appended
  // Derived.
  std::vector<Terminal> dfs_;  // terminals in depth-first order (the order of their blocks)
  std::vector<fileio::StreamingHash> group_hash_;
  std::vector<uint64_t> recent_terms_;
  size_t removed_ = 0;
  uint64_t checkpoints_ = 0;

 public:
  std::atomic<uint64_t> stats_bytes_read_{0};
  uint64_t rewritten_buckets_ = 0;
  uint64_t checkpoint_count() const { return checkpoints_; }
};

double process_cpu_seconds() {
  timespec ts{};
  ::clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return double(ts.tv_sec) + 1e-9 * double(ts.tv_nsec);
}

void check_params(const BlockParams& p) {
  if (p.block_points == 0) throw UsageError("block_points must be at least 1");
  if (p.block_points > (1u << 30)) throw UsageError("block_points must be at most 2^30");
  if (p.chunk_points == 0 || p.chunk_points > store::kMaxChunkPoints)
    throw UsageError("chunk_points must be in 1..2^24");
  if (p.order_leaf_points == 0) throw UsageError("order_leaf_points must be at least 1");
}

}  // namespace

uint64_t min_memory_bytes(const store::StoreReader& input, const BlockParams& params) {
  check_params(params);
  // The reserved parts barely depend on the budget (io buffers and writer batches grow with
  // it, from their minimum); the core area must hold one block's records.
  const Budget b = plan_budget(input, params, 0);
  return b.reserved + uint64_t(params.block_points) * sizeof(Rec);
}

void check_tree_matches_store(const BlockTree& tree, const store::StoreReader& store,
                              const std::string& tree_name) {
  if (tree.store_id != store.store_id() || tree.points != store.count() ||
      tree.attributes != store.attributes())
    throw FormatError::in_file(
        tree_name, "block tree does not belong to store '" + store.dir() + "' (tree: id " +
                       std::to_string(tree.store_id) + ", " + std::to_string(tree.points) +
                       " points; store: id " + std::to_string(store.store_id()) + ", " +
                       std::to_string(store.count()) + " points)");
}
BlockTree build_blocks(const store::StoreReader& input, const std::string& output_store,
                       const BlockParams& params, uint64_t memory_bytes,
                       const std::string& temp_dir, BuildStats* stats) {
  ResumeOptions ro;
  ro.interruptible = false;
  return build_blocks(input, output_store, params, memory_bytes, temp_dir, ro, stats);
}

BlockTree build_blocks(const store::StoreReader& input, const std::string& output_store,
                       const BlockParams& params, uint64_t memory_bytes,
                       const std::string& work_dir, const ResumeOptions& resume,
                       BuildStats* stats) {
  const auto t0 = std::chrono::steady_clock::now();
  const double cpu0 = process_cpu_seconds();
  const uint64_t need = min_memory_bytes(input, params);
  if (memory_bytes < need)
    throw Error("memory budget " + format_bytes(memory_bytes) + " is too small for the BSP " +
                "block build with " + std::to_string(params.block_points) +
                " points per block: it needs at least " + format_bytes(need));
  const Budget budget = plan_budget(input, params, memory_bytes);

  BlockTree tree;
  BuildStats st;
  uint64_t points_read = 0;
  {
    Builder b(input, output_store, params, budget, work_dir, resume);
    if (input.count() == 0) {
      // Nothing to split: an empty output store (the writer's rules for an existing one).
      store::WriterOptions wo;
      wo.chunk_points = params.chunk_points;
      wo.replace_existing = resume.journal != nullptr;
      store::StoreWriter w(output_store, input.attributes(), wo);
      st.bytes_written += w.commit().file_bytes;
    } else {
      b.run();
    }
    tree = std::move(b.tree);
    st.bytes_written += b.stats.bytes_written + b.summary.file_bytes;
    st.bytes_read = b.stats.bytes_read + b.stats_bytes_read_.load();
    st.out_of_core_nodes = b.stats.out_of_core_nodes;
    st.refine_passes = b.stats.refine_passes;
    st.seconds_split = b.stats.seconds_split;
    st.seconds_distribute = b.stats.seconds_distribute;
    st.seconds_emit = b.stats.seconds_emit;
    st.peak_buffer_bytes = b.acct_.peak;
    st.resumed_from_items = b.resumed_from;
    st.items = b.items();
    st.checkpoints = b.checkpoint_count();
    st.rewritten_partitions = b.rewritten_buckets_;
    points_read = b.stats_points_read_;
  }
  tree.points = input.count();
  tree.attributes = input.attributes();
  tree.params = params;
  tree.source_store_id = input.store_id();

  // Boxes from the output as every consumer decodes it (the store rounds positions again);
  // inner boxes are unions, children follow their parent in pre-order. The chunks are
  // decoded on every worker (one thread took 4 s at 200 M points, with the other core idle);
  // min and max do not depend on the order in which the workers' boxes are merged.
  store::StoreReader out(output_store);
  tree.store_id = out.store_id();
  if (out.count() != tree.points) throw Error("internal: output store point count differs");
  if (!tree.blocks.empty()) {
    std::vector<uint64_t> block_end(tree.blocks.size());
    for (size_t k = 0; k < block_end.size(); ++k) block_end[k] = tree.nodes[tree.blocks[k]].end;
    struct Local {
      std::vector<Box3> boxes;
      std::vector<PointPosition> pts;
    };
    tbb::enumerable_thread_specific<Local> locals([&] {
      return Local{std::vector<Box3>(block_end.size()), {}};
    });
    tbb::task_arena arena(int(std::max<uint32_t>(1, budget.workers)));
    arena.execute([&] {
      tbb::parallel_for(uint64_t(0), out.chunk_count(), [&](uint64_t c) {
        Local& l = locals.local();
        out.decode_positions(c, l.pts);
        const uint64_t first = out.chunk_info(c).first_point;
        size_t b =
            size_t(std::upper_bound(block_end.begin(), block_end.end(), first) - block_end.begin());
        for (size_t i = 0; i < l.pts.size(); ++i) {
          while (first + i >= block_end[b]) ++b;
          l.boxes[b].add(l.pts[i].p);
        }
      });
    });
    std::vector<Box3> boxes(block_end.size());
    for (const Local& l : locals)
      for (size_t k = 0; k < boxes.size(); ++k) boxes[k].add(l.boxes[k]);
    st.bytes_read += out.compressed_bytes();
    points_read += out.count();
    for (size_t k = 0; k < boxes.size(); ++k) tree.nodes[tree.blocks[k]].box = boxes[k];
    for (size_t i = tree.nodes.size(); i-- > 0;) {
      BlockNode& d = tree.nodes[i];
      if (d.is_block()) continue;
      d.box = tree.nodes[size_t(d.left)].box;
      d.box.add(tree.nodes[size_t(d.right)].box);
    }
  }
  validate_block_tree(tree, output_store + " (block tree)");

  st.blocks = tree.blocks.size();
  st.passes = tree.points ? uint32_t((points_read + tree.points - 1) / tree.points) : 0;
  st.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  st.cpu_seconds = process_cpu_seconds() - cpu0;
  if (stats) *stats = st;
  return tree;
}

}  // namespace specstream::bsp
