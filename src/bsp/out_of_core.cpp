// Out-of-core BSP build (see out_of_core.hpp).
//
// The recursion is depth first, left before right, so blocks reach the output store in
// order. Every node is split at the exact median of its (coordinate, original index) keys;
// how that key is found depends on the memory budget (selection in core, or histogram passes
// plus a selection among the points of the median's bin), the key itself does not. The same
// holds for the tight boxes (min/max are exact), so the output is a function of the input.
//
// Temporary partition files hold raw 56-byte records (Point + original index) in input order:
// a partitioning pass reads its node sequentially and appends to two files, so a child file is
// again in ascending index order, and the block emitted from it does not depend on which path
// (streamed or in core) produced it: a block is sorted by index before its in-core BSP anyway.
#include "specstream/bsp/out_of_core.hpp"

#include <fcntl.h>
#include <unistd.h>

#include <tbb/blocked_range.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_invoke.h>
#include <tbb/task_arena.h>
#include <time.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <limits>
#include <memory>

#include "specstream/bsp/bsp_tree.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/units.hpp"

namespace specstream::bsp {
namespace {

struct Rec {
  Point pt;
  uint64_t idx;  // index of the point in the input store: the tie-breaker of every split
};
static_assert(sizeof(Rec) == 56, "temporary record layout");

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
inline auto by_key(int axis) {
  return [axis](const Rec& a, const Rec& b) {
    return a.pt.p[axis] < b.pt.p[axis] || (a.pt.p[axis] == b.pt.p[axis] && a.idx < b.idx);
  };
}

constexpr uint32_t kBins = 2048;
// In-core nodes at least this large split their two children in parallel.
constexpr uint64_t kParallelSplitPoints = 1u << 16;

// Histogram of values in [a, b] with a monotone bin function (so the k-th smallest value lies
// in the bin where the cumulative count passes k) and the exact min/max value per bin (so a
// refinement can restart on an interval whose ends are values that occur).
template <class T>
struct Histogram {
  T a{}, b{};
  double scale = 0;
  std::vector<uint64_t> count;
  std::vector<T> mn, mx;

  void reset(T lo, T hi) {
    a = lo;
    b = hi;
    scale = hi > lo ? double(kBins) / double(hi - lo) : 0.0;
    count.assign(kBins, 0);
    mn.assign(kBins, std::numeric_limits<T>::max());
    mx.assign(kBins, std::numeric_limits<T>::lowest());
  }
  uint32_t bin(T v) const {
    if (!(v > a)) return 0;
    if (v >= b) return kBins - 1;
    // v > a, so t >= 0; an infinite scale (tiny range) saturates to the last bin.
    const double t = double(v - a) * scale;
    return t >= double(kBins - 1) ? kBins - 1 : uint32_t(t);
  }
  void add(T v) {
    const uint32_t i = bin(v);
    ++count[i];
    mn[i] = std::min(mn[i], v);
    mx[i] = std::max(mx[i], v);
  }
  static uint64_t bytes() { return kBins * (sizeof(uint64_t) + 2 * sizeof(T)); }
};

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
  // One worker decodes a chunk (points + raw bytes) and holds a distribution batch slot
  // (points + bucket ids).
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
class TempDir {
 public:
  explicit TempDir(const std::string& parent) {
    static std::atomic<uint64_t> counter{0};
    fileio::make_dirs(parent);
    path_ = (std::filesystem::path(parent) / ("specstream-bsp." + std::to_string(::getpid()) + "." +
                                              std::to_string(counter.fetch_add(1))))
                .string();
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
    fileio::make_dirs(path_);
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  const std::string& path() const { return path_; }

 private:
  std::string path_;
};

// Appends records to a new temporary file through a bounded buffer (plain write(2)).
class RecWriter {
 public:
  RecWriter(std::string path, Rec* buffer, size_t capacity)
      : path_(std::move(path)), buf_(buffer), cap_(capacity) {
    fd_ = ::open(path_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0600);
    if (fd_ < 0) throw IoError("create", path_, errno);
  }
  ~RecWriter() {
    if (fd_ >= 0) ::close(fd_);
  }
  RecWriter(const RecWriter&) = delete;
  RecWriter& operator=(const RecWriter&) = delete;
  void push(const Rec& r) {
    buf_[used_++] = r;
    if (used_ == cap_) flush();
  }
  void close() {
    flush();
    fileio::close_fd(fd_);
    fd_ = -1;
  }
  uint64_t bytes() const { return bytes_; }

 private:
  void flush() {
    if (used_ == 0) return;
    fileio::write_all(fd_, buf_, used_ * sizeof(Rec), path_);
    bytes_ += used_ * sizeof(Rec);
    used_ = 0;
  }
  std::string path_;
  Rec* buf_;
  size_t cap_, used_ = 0;
  int fd_ = -1;
  uint64_t bytes_ = 0;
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
  Histogram<double> h[3];
};

// What one worker gathers in a split pass: per node of the group two sides, and the records
// inside the node's median interval.
struct SplitAcc {
  std::vector<SideAcc> side;
  std::vector<std::vector<Rec>> mid;
};

template <class T>
void merge_hist(Histogram<T>& into, const Histogram<T>& h) {
  for (uint32_t i = 0; i < kBins; ++i) {
    into.count[i] += h.count[i];
    into.mn[i] = std::min(into.mn[i], h.mn[i]);
    into.mx[i] = std::max(into.mx[i], h.mx[i]);
  }
}

// The build. Above the in-core nodes the tree is made level by level: each level's nodes are
// split by READ-ONLY passes over the input store (decoded in parallel; a point finds its node
// by descending the splits made so far), a histogram along the node's axis narrows its median
// to an interval, a split pass collects the records inside the interval (they fit in core),
// selects the exact median among them and gathers the children's counts, boxes and
// histograms. Only when every node of the frontier fits in core is each point written once,
// to its node's bucket file; then the buckets are split in core in depth-first order, which
// emits the blocks in store order. Min/max and counts are exact and merged in a fixed order,
// so the passes' parallelism cannot change the tree.
class Builder {
 public:
  Builder(const store::StoreReader& in, const BlockParams& params, const Budget& budget,
          const std::string& temp_dir, store::StoreWriter& out)
      : in_(in),
        params_(params),
        budget_(budget),
        temp_(temp_dir),
        out_(out),
        arena_(int(std::max<uint32_t>(1, budget.workers))) {
    acct_.add(budget.io_bytes + budget.hist_bytes + budget.input_bytes + budget.writer_bytes +
              budget.block_bytes);
    scratch_.resize(std::max<uint32_t>(1, budget.workers));
  }

  void run() {
    const uint64_t n = in_.count();
    if (n == 0) return;
    if (fits_in_core(n)) {
      reserve_core(n);
      core_.resize(n);
      Rec* recs = core_.data();
      chunk_pass([&](const Point* p, size_t m, uint64_t first) {
        for (size_t i = 0; i < m; ++i) recs[first + i] = Rec{p[i], first + i};
      });
      Box3 box;
      for (const Rec& r : core_) box.add(r.pt.p);
      const int32_t id = add_node(box, 0, n, -1);
      in_core(recs, id);
      return;
    }
    // First pass: the tight box, and a histogram per axis over the manifest bounds (which the
    // decoded positions exceed by rounding at most: the bin function clamps).
    {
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
      chunk_pass([&](const Point* p, size_t m, uint64_t) {
        Acc& a = accs.local();
        for (size_t i = 0; i < m; ++i) {
          a.box.add(p[i].p);
          for (int k = 0; k < 3; ++k) a.h[k].add(p[i].p[k]);
        }
      });
      OpenNode root;
      root.count = n;
      bool first = true;
      Histogram<double> h[3];
      for (Acc& a : accs) {
        root.box.add(a.box);
        for (int k = 0; k < 3; ++k) {
          if (first) h[k] = std::move(a.h[k]);
          else merge_hist(h[k], a.h[k]);
        }
        first = false;
      }
      root.axis = root.box.longest_axis();
      root.hist = std::move(h[root.axis]);
      root.has_hist = true;
      open_.push_back(std::move(root));
    }
    std::vector<uint32_t> level{0};
    while (!level.empty()) {
      std::vector<uint32_t> split;
      for (uint32_t o : level)
        if (!open_[o].terminal) split.push_back(o);
      if (split.empty()) break;
      split_level(split);
      level.clear();
      for (uint32_t o : split) {
        level.push_back(uint32_t(open_[o].child[0]));
        level.push_back(uint32_t(open_[o].child[1]));
      }
    }
    distribute();
    emit(0, -1);
  }

  BlockTree tree;
  BuildStats stats;
  Accounting acct_;
  uint64_t stats_points_read_ = 0;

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

  // ---- passes ----------------------------------------------------------------------------
  // fn(points, n, first_index) for every chunk of the input store, chunks in parallel (in
  // the arena of budget_.workers threads, so the decode buffers stay within the budget).
  template <class Fn>
  void chunk_pass(Fn&& fn) {
    stats_points_read_ += in_.count();
    stats.bytes_read += in_.compressed_bytes();
    tbb::enumerable_thread_specific<std::vector<Point>> bufs;
    arena_.execute([&] {
      tbb::parallel_for(tbb::blocked_range<uint64_t>(0, in_.chunk_count(), 1), [&](auto& r) {
        std::vector<Point>& buf = bufs.local();
        for (uint64_t c = r.begin(); c != r.end(); ++c) {
          in_.decode_chunk(c, buf);
          fn(static_cast<const Point*>(buf.data()), buf.size(), in_.chunk_info(c).first_point);
        }
      });
    });
  }

  // The frontier node a point belongs to: down the splits made so far.
  uint32_t descend(const Point& p, uint64_t idx) const {
    uint32_t o = 0;
    while (open_[o].child[0] >= 0) {
      const OpenNode& d = open_[o];
      o = uint32_t(Key{p.p[d.axis], idx} <= d.split ? d.child[0] : d.child[1]);
    }
    return o;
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
    chunk_pass([&](const Point* p, size_t m, uint64_t first) {
      auto& v = accs.local();
      for (size_t i = 0; i < m; ++i) {
        const uint32_t o = descend(p[i], first + i);
        const int32_t s = slot_[o];
        if (s >= 0) v[size_t(s)].add(p[i].p[open_[o].axis]);
      }
    });
    for (size_t s = 0; s < need.size(); ++s) {
      OpenNode& d = open_[need[s]];
      bool first = true;
      for (auto& v : accs) {
        if (first) d.hist = std::move(v[s]);
        else merge_hist(d.hist, v[s]);
        first = false;
      }
      d.has_hist = true;
    }
  }

  // The interval of the key of rank k from a histogram of coordinates, clipped to [clip_lo,
  // clip_hi] (the interval a refinement started from).
  static void from_x_hist(Interval& iv, const Histogram<double>& hx, uint64_t k,
                          const Key& clip_lo, const Key& clip_hi) {
    uint64_t cum = 0;
    for (uint32_t b = 0; b < kBins; ++b) {
      if (iv.below + cum + hx.count[b] > k) {
        iv.below += cum;
        iv.inside = hx.count[b];
        iv.lo = std::max(Key{hx.mn[b], 0}, clip_lo);
        iv.hi = std::min(Key{hx.mx[b], std::numeric_limits<uint64_t>::max()}, clip_hi);
        return;
      }
      cum += hx.count[b];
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
    chunk_pass([&](const Point* p, size_t m, uint64_t first) {
      Acc& a = accs.local();
      for (size_t i = 0; i < m; ++i) {
        const uint64_t idx = first + i;
        const uint32_t o = descend(p[i], idx);
        const int32_t s = slot_[o];
        if (s < 0) continue;
        const Key key{p[i].p[open_[o].axis], idx};
        const Interval& iv = ivs[size_t(s)];
        if (!(iv.lo <= key && key <= iv.hi)) continue;
        if (by_index(size_t(s))) a.hi[size_t(s)].add(idx);
        else a.hx[size_t(s)].add(key.x);
      }
    });
    for (size_t s = 0; s < which.size(); ++s) {
      Interval& iv = ivs[s];
      const Key lo = iv.lo, hi = iv.hi;
      bool first = true;
      if (!by_index(s)) {
        Histogram<double> hx;
        for (Acc& a : accs) {
          if (first) hx = std::move(a.hx[s]);
          else merge_hist(hx, a.hx[s]);
          first = false;
        }
        from_x_hist(iv, hx, ranks[s], lo, hi);
        continue;
      }
      Histogram<uint64_t> hix;
      for (Acc& a : accs) {
        if (first) hix = std::move(a.hi[s]);
        else merge_hist(hix, a.hi[s]);
        first = false;
      }
      uint64_t cum = 0;
      bool found = false;
      for (uint32_t b = 0; b < kBins && !found; ++b) {
        if (iv.below + cum + hix.count[b] > ranks[s]) {
          iv.below += cum;
          iv.inside = hix.count[b];
          iv.lo = Key{lo.x, hix.mn[b]};
          iv.hi = Key{lo.x, hix.mx[b]};
          found = true;
        }
        cum += hix.count[b];
      }
      if (!found) throw Error("internal: median rank beyond the index histogram count");
    }
  }

  // Splits the nodes of one level, in groups whose accumulators fit the histogram area.
  void split_level(const std::vector<uint32_t>& split) {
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
    for (size_t g0 = 0; g0 < split.size(); g0 += group_size) {
      const std::vector<uint32_t> group(
          split.begin() + ptrdiff_t(g0),
          split.begin() + ptrdiff_t(std::min(split.size(), g0 + group_size)));
      hist_pass(group);
      split_group(group, with_hists);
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

    // The split pass.
    set_slots(group);
    uint64_t inside_total = 0;
    for (const Interval& iv : ivs) inside_total += iv.inside;
    acct_.add(inside_total * sizeof(Rec));
    tbb::enumerable_thread_specific<SplitAcc> accs([&] {
      SplitAcc a;
      a.side.resize(2 * G);
      a.mid.resize(G);
      if (with_hists)
        for (size_t s = 0; s < G; ++s) {
          const Box3& box = open_[group[s]].box;
          for (int side = 0; side < 2; ++side)
            for (int k = 0; k < 3; ++k) a.side[2 * s + side].h[k].reset(box.lo[k], box.hi[k]);
        }
      return a;
    });
    chunk_pass([&](const Point* p, size_t m, uint64_t first) {
      SplitAcc& a = accs.local();
      for (size_t i = 0; i < m; ++i) {
        const uint64_t idx = first + i;
        const uint32_t o = descend(p[i], idx);
        const int32_t s = slot_[o];
        if (s < 0) continue;
        const Key key{p[i].p[open_[o].axis], idx};
        const Interval& iv = ivs[size_t(s)];
        int side;
        if (key < iv.lo) {
          side = 0;
        } else if (iv.hi < key) {
          side = 1;
        } else {
          a.mid[size_t(s)].push_back(Rec{p[i], idx});
          continue;
        }
        SideAcc& sa = a.side[2 * size_t(s) + size_t(side)];
        ++sa.count;
        sa.box.add(p[i].p);
        if (with_hists)
          for (int k = 0; k < 3; ++k) sa.h[k].add(p[i].p[k]);
      }
    });
    for (size_t s = 0; s < G; ++s) {
      const uint32_t o = group[s];
      SideAcc sides[2];
      std::vector<Rec> mid;
      mid.reserve(ivs[s].inside);
      bool first = true;
      for (SplitAcc& a : accs) {
        for (int side = 0; side < 2; ++side) {
          SideAcc& from = a.side[2 * s + size_t(side)];
          SideAcc& into = sides[side];
          into.count += from.count;
          into.box.add(from.box);
          if (with_hists)
            for (int k = 0; k < 3; ++k) {
              if (first) into.h[k] = std::move(from.h[k]);
              else merge_hist(into.h[k], from.h[k]);
            }
        }
        mid.insert(mid.end(), a.mid[s].begin(), a.mid[s].end());
        std::vector<Rec>().swap(a.mid[s]);
        first = false;
      }
      if (mid.size() != ivs[s].inside)
        throw Error("internal: median interval count changed between passes");
      const int axis = open_[o].axis;
      const uint64_t n = open_[o].count, nl = n - n / 2;
      const uint64_t r = ranks[s] - ivs[s].below;
      std::nth_element(mid.begin(), mid.begin() + ptrdiff_t(r), mid.end(), by_key(axis));
      for (uint64_t i = 0; i < mid.size(); ++i) {
        SideAcc& sa = sides[i <= r ? 0 : 1];
        ++sa.count;
        sa.box.add(mid[i].pt.p);
        if (with_hists)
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
        if (with_hists && !c.terminal) {
          c.hist = std::move(sides[side].h[c.axis]);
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
    acct_.sub(inside_total * sizeof(Rec));
  }

  // Writes every point once, to the bucket file of its terminal node (in passes of at most
  // kMaxBuckets files); within a bucket the records are in input order.
  void distribute() {
    std::vector<uint32_t> terms;
    for (uint32_t o = 0; o < open_.size(); ++o)
      if (open_[o].child[0] < 0) terms.push_back(o);
    constexpr size_t kMaxBuckets = 256;
    bucket_.assign(open_.size(), -1);
    const uint64_t workers = std::max<uint32_t>(1, budget_.workers);
    const size_t batch = size_t(2 * workers);
    std::vector<std::vector<Point>> pts(batch);
    std::vector<std::vector<uint32_t>> where(batch);
    for (size_t g0 = 0; g0 < terms.size(); g0 += kMaxBuckets) {
      const size_t G = std::min(kMaxBuckets, terms.size() - g0);
      const size_t cap = std::max<size_t>(64, budget_.io_bytes / G / sizeof(Rec));
      std::vector<Rec> buffers(G * cap);
      std::vector<std::unique_ptr<RecWriter>> w(G);
      std::vector<int32_t> slot(open_.size(), -1);
      for (size_t s = 0; s < G; ++s) {
        const uint32_t o = terms[g0 + s];
        slot[o] = int32_t(s);
        bucket_[o] = int32_t(g0 + s);
        w[s] = std::make_unique<RecWriter>(bucket_path(o), buffers.data() + s * cap, cap);
      }
      stats_points_read_ += in_.count();
      stats.bytes_read += in_.compressed_bytes();
      const uint64_t chunks = in_.chunk_count();
      for (uint64_t c0 = 0; c0 < chunks; c0 += batch) {
        const size_t m = size_t(std::min<uint64_t>(batch, chunks - c0));
        arena_.execute([&] {
          tbb::parallel_for(size_t(0), m, [&](size_t k) {
            in_.decode_chunk(c0 + k, pts[k]);
            const uint64_t first = in_.chunk_info(c0 + k).first_point;
            where[k].resize(pts[k].size());
            for (size_t i = 0; i < pts[k].size(); ++i)
              where[k][i] = descend(pts[k][i], first + i);
          });
        });
        for (size_t k = 0; k < m; ++k) {
          const uint64_t first = in_.chunk_info(c0 + k).first_point;
          for (size_t i = 0; i < pts[k].size(); ++i) {
            const int32_t s = slot[where[k][i]];
            if (s >= 0) w[size_t(s)]->push(Rec{pts[k][i], first + i});
          }
        }
      }
      for (auto& x : w) {
        x->close();
        stats.bytes_written += x->bytes();
      }
    }
  }

  std::string bucket_path(uint32_t o) const {
    return temp_.path() + "/node" + std::to_string(o) + ".bin";
  }

  // Adds the streamed nodes to the tree in depth-first pre-order, splitting each bucket in
  // core as it is reached (so the blocks reach the output store in order).
  int32_t emit(uint32_t o, int32_t parent) {
    const OpenNode d = open_[o];
    const int32_t id = add_node(d.box, d.begin, d.count, parent);
    if (d.child[0] < 0) {
      const std::string path = bucket_path(o);
      reserve_core(d.count);
      core_.resize(d.count);
      const int fd = fileio::open_for_read(path);
      try {
        (void)::posix_fadvise(fd, 0, 0, POSIX_FADV_SEQUENTIAL);
        fileio::pread_all(fd, core_.data(), d.count * sizeof(Rec), 0, path);
      } catch (...) {
        fileio::close_fd(fd);
        throw;
      }
      fileio::close_fd(fd);
      std::error_code ec;
      std::filesystem::remove(path, ec);
      stats_points_read_ += d.count;
      stats.bytes_read += d.count * sizeof(Rec);
      in_core(core_.data(), id);
      return id;
    }
    tree.nodes[size_t(id)].axis = d.axis;
    tree.nodes[size_t(id)].split = d.plane;
    const int32_t l = emit(uint32_t(d.child[0]), id);
    const int32_t r = emit(uint32_t(d.child[1]), id);
    tree.nodes[size_t(id)].left = l;
    tree.nodes[size_t(id)].right = r;
    return id;
  }

  // The core area: one vector reused for every load (so buckets do not each allocate and
  // fault in fresh pages); it only grows, within core_bytes.
  void reserve_core(uint64_t n) {
    if (n <= core_.capacity()) return;
    acct_.sub(core_.capacity() * sizeof(Rec));
    std::vector<Rec>().swap(core_);
    core_.reserve(n);
    acct_.add(core_.capacity() * sizeof(Rec));
  }

  // ---- in core ---------------------------------------------------------------------------
  // Node `id` (already added, box set) holds recs[0, n). The shape of its subtree (ranges,
  // links, pre-order ids) depends on n and block_points only, so it is laid out first; then
  // the splits run in parallel on disjoint ranges, each writing only its own nodes (the result
  // cannot depend on scheduling); then the blocks are ordered, a few in parallel, and
  // appended in order.
  void in_core(Rec* recs, int32_t id) {
    const size_t first = size_t(id);
    skeleton(id);
    const uint64_t base = tree.nodes[first].begin;
    arena_.execute([&] { split_in_core(recs, base, id); });
    std::vector<int32_t> blocks;
    for (size_t i = first; i < tree.nodes.size(); ++i)
      if (tree.nodes[i].left < 0) blocks.push_back(int32_t(i));
    const size_t w = scratch_.size();
    for (size_t b0 = 0; b0 < blocks.size(); b0 += w) {
      const size_t m = std::min(w, blocks.size() - b0);
      arena_.execute([&] {
        tbb::parallel_for(size_t(0), m, [&](size_t k) {
          const BlockNode& d = tree.nodes[size_t(blocks[b0 + k])];
          order_block(recs + (d.begin - base), d.count(), scratch_[k]);
        });
      });
      for (size_t k = 0; k < m; ++k) {
        const int32_t b = blocks[b0 + k];
        out_.append(scratch_[k].pts.data(), scratch_[k].pts.size());
        tree.nodes[size_t(b)].block = int32_t(tree.blocks.size());
        tree.blocks.push_back(uint32_t(b));
      }
    }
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

  // recs[0] is store position `base`.
  void split_in_core(Rec* recs, uint64_t base, int32_t id) {
    BlockNode& d = tree.nodes[size_t(id)];
    if (d.left < 0) return;
    Rec* b = recs + (d.begin - base);
    const uint64_t n = d.count(), nl = n - n / 2;
    const int axis = d.box.longest_axis();
    std::nth_element(b, b + (nl - 1), b + n, by_key(axis));
    Box3 lb, rb;
    for (uint64_t i = 0; i < nl; ++i) lb.add(b[i].pt.p);
    for (uint64_t i = nl; i < n; ++i) rb.add(b[i].pt.p);
    d.axis = axis;
    d.split = 0.5 * (lb.hi[axis] + rb.lo[axis]);
    tree.nodes[size_t(d.left)].box = lb;
    tree.nodes[size_t(d.right)].box = rb;
    const int32_t l = d.left, r = d.right;
    if (n >= kParallelSplitPoints) {
      tbb::parallel_invoke([&] { split_in_core(recs, base, l); },
                           [&] { split_in_core(recs, base, r); });
    } else {
      split_in_core(recs, base, l);
      split_in_core(recs, base, r);
    }
  }

  struct BlockScratch {
    std::vector<std::pair<uint64_t, uint32_t>> by_index;
    std::vector<Point> pts;
  };

  // The block's points in their store order: index order first (so the content is the same
  // whichever path produced the block), then the in-core BSP's leaf order. (Sorting 16-byte
  // (index, slot) pairs, then gathering, moves far less than sorting the 56-byte records.)
  void order_block(const Rec* recs, uint64_t n, BlockScratch& s) const {
    s.by_index.resize(n);
    for (uint32_t i = 0; i < n; ++i) s.by_index[i] = {recs[i].idx, i};
    std::sort(s.by_index.begin(), s.by_index.end());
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
  BlockParams params_;
  Budget budget_;
  TempDir temp_;
  store::StoreWriter& out_;
  tbb::task_arena arena_;
  std::vector<OpenNode> open_;
  std::vector<int32_t> slot_, bucket_;
  std::vector<Rec> core_;
  std::vector<BlockScratch> scratch_;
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
  const auto t0 = std::chrono::steady_clock::now();
  const double cpu0 = process_cpu_seconds();
  const uint64_t need = min_memory_bytes(input, params);
  if (memory_bytes < need)
    throw Error("memory budget " + format_bytes(memory_bytes) + " is too small for the BSP " +
                "block build with " + std::to_string(params.block_points) +
                " points per block: it needs at least " + format_bytes(need));
  const Budget budget = plan_budget(input, params, memory_bytes);

  store::WriterOptions wo;
  wo.chunk_points = params.chunk_points;
  wo.batch_chunks = budget.writer_batch;
  BlockTree tree;
  BuildStats st;
  uint64_t points_read = 0;
  {
    store::StoreWriter writer(output_store, input.attributes(), wo);
    Builder b(input, params, budget, temp_dir, writer);
    b.run();
    const store::WriteSummary sum = writer.commit();
    tree = std::move(b.tree);
    st = b.stats;
    st.peak_buffer_bytes = b.acct_.peak;
    st.bytes_written += sum.file_bytes;
    points_read = b.stats_points_read_;
  }
  tree.points = input.count();
  tree.attributes = input.attributes();
  tree.params = params;
  tree.source_store_id = input.store_id();

  // Boxes from the output as every consumer decodes it (the store rounds positions again);
  // inner boxes are unions, children follow their parent in pre-order.
  store::StoreReader out(output_store);
  tree.store_id = out.store_id();
  if (out.count() != tree.points) throw Error("internal: output store point count differs");
  if (!tree.blocks.empty()) {
    std::vector<Box3> boxes(tree.blocks.size());
    size_t b = 0;
    out.for_each_chunk([&](const store::ChunkView& v) {
      for (size_t i = 0; i < v.size; ++i) {
        const uint64_t g = v.first_point + i;
        while (g >= tree.nodes[tree.blocks[b]].end) ++b;
        boxes[b].add(v.points[i].p);
      }
    });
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
