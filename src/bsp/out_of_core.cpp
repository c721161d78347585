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

#include <tbb/parallel_invoke.h>
#include <tbb/task_arena.h>
#include <time.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <limits>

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
  uint64_t io_bytes = 0;      // one read buffer, and each of the two partition write buffers
  uint64_t hist_bytes = 0;    // all histograms, including pending ones on the recursion path
  uint64_t input_bytes = 0;   // the input store's chunk decode buffers
  uint64_t writer_bytes = 0;  // the output store writer's batches
  uint32_t writer_batch = 1;
  uint64_t block_bytes = 0;  // scratch of one block's in-core BSP order
  uint64_t reserved = 0;     // sum of the above
  uint64_t core_bytes = 0;   // in-core node records / selection keys (the rest)
};

uint64_t block_scratch_bytes(const BlockParams& p) {
  const uint64_t bp = p.block_points;
  const uint64_t leaves = bp / std::max<uint32_t>(1, p.order_leaf_points) + 1;
  // Point copy + (index, slot) sort pairs + build_bsp's items (32 B) and order (4 B), its nodes
  // and per-level results.
  return bp * (sizeof(Point) + 16 + 32 + 4) + 2 * leaves * (sizeof(BspNode) + 4 + 128) + (1 << 16);
}

Budget plan_budget(const store::StoreReader& in, const BlockParams& p, uint64_t memory) {
  Budget b;
  b.io_bytes = std::clamp<uint64_t>(memory / 32, 256 << 10, 8 << 20) / sizeof(Rec) * sizeof(Rec);
  // Six per partitioning pass, one per refinement, and one pending per level of the recursion
  // path (the right siblings'): the depth is log2(points / block_points) + 1.
  uint32_t depth = 2;
  for (uint64_t m = std::max<uint32_t>(1, p.block_points); m < in.count(); m *= 2) ++depth;
  b.hist_bytes = (8 + 2 * depth) * Histogram<double>::bytes();
  const uint64_t bpp = store::raw_bytes_per_point(in.attributes());
  b.input_bytes = uint64_t(in.chunk_points()) * (sizeof(Point) + bpp) + (64 << 10);
  const uint64_t raw = uint64_t(p.chunk_points) * bpp;
  // Decoded points, raw chunk bytes, and LZ4's worst-case output (raw + raw/255 + 16).
  const uint64_t slot = uint64_t(p.chunk_points) * sizeof(Point) + 2 * raw + raw / 255 + 16;
  // Two batches (one filling, one compressing); more slots per batch only when they are cheap
  // next to the budget. The batch size never changes the store's bytes.
  const uint64_t max_batch = 2 * uint64_t(std::max(1, tbb::this_task_arena::max_concurrency()));
  b.writer_batch = uint32_t(std::clamp<uint64_t>(memory / 8 / (2 * slot), 1, max_batch));
  b.writer_bytes = 2 * b.writer_batch * slot + (64 << 10);
  b.block_bytes = block_scratch_bytes(p);
  b.reserved = 3 * b.io_bytes + b.hist_bytes + b.input_bytes + b.writer_bytes + b.block_bytes;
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

// The points of one node: the input store (path empty) or a temporary file.
struct Source {
  std::string path;
  uint64_t count = 0;
};

class Builder {
 public:
  Builder(const store::StoreReader& in, const BlockParams& params, const Budget& budget,
          const std::string& temp_dir, store::StoreWriter& out)
      : in_(in), params_(params), budget_(budget), temp_(temp_dir), out_(out) {
    acct_.add(budget.hist_bytes + budget.input_bytes + budget.writer_bytes + budget.block_bytes);
    const size_t io_recs = budget.io_bytes / sizeof(Rec);
    io_.resize(3 * io_recs);
    acct_.add(3 * io_recs * sizeof(Rec));
    read_buf_ = io_.data();
    left_buf_ = io_.data() + io_recs;
    right_buf_ = io_.data() + 2 * io_recs;
    io_recs_ = io_recs;
    pts_.reserve(params.block_points);
    by_index_.reserve(params.block_points);
  }

  void run() {
    const uint64_t n = in_.count();
    if (n == 0) return;
    if (fits_in_core(n)) {
      std::vector<Rec>& recs = load(Source{});
      Box3 box;
      for (const Rec& r : recs) box.add(r.pt.p);
      const int32_t id = add_node(box, 0, n, -1);
      in_core(recs.data(), id);
      return;
    }
    // First pass: the tight box, and a histogram per axis over the manifest bounds (which the
    // decoded positions exceed by rounding at most: the bin function clamps).
    Box3 box;
    Histogram<double> h[3];
    const Box3& mb = in_.bounds();
    for (int k = 0; k < 3; ++k) h[k].reset(mb.lo[k], mb.hi[k]);
    scan(Source{}, [&](const Rec* r, size_t m) {
      for (size_t i = 0; i < m; ++i) {
        box.add(r[i].pt.p);
        for (int k = 0; k < 3; ++k) h[k].add(r[i].pt.p[k]);
      }
    });
    streamed(Source{"", n}, box, std::move(h[box.longest_axis()]), -1, 0);
  }

  BlockTree tree;
  BuildStats stats;
  Accounting acct_;

 private:
  bool fits_in_core(uint64_t n) const { return n * sizeof(Rec) <= budget_.core_bytes; }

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
  template <class Fn>
  void scan(const Source& s, Fn&& fn) {
    stats_points_read_ += s.path.empty() ? in_.count() : s.count;
    if (s.path.empty()) {
      stats.bytes_read += in_.compressed_bytes();
      size_t used = 0;
      in_.for_each_chunk([&](const store::ChunkView& v) {
        for (size_t i = 0; i < v.size; ++i) {
          read_buf_[used].pt = v.points[i];
          read_buf_[used].idx = v.first_point + i;
          if (++used == io_recs_) {
            fn(static_cast<const Rec*>(read_buf_), used);
            used = 0;
          }
        }
      });
      if (used) fn(static_cast<const Rec*>(read_buf_), used);
      return;
    }
    const int fd = fileio::open_for_read(s.path);
    try {
      (void)::posix_fadvise(fd, 0, 0, POSIX_FADV_SEQUENTIAL);
      for (uint64_t done = 0; done < s.count;) {
        const size_t m = size_t(std::min<uint64_t>(io_recs_, s.count - done));
        fileio::pread_all(fd, read_buf_, m * sizeof(Rec), done * sizeof(Rec), s.path);
        stats.bytes_read += m * sizeof(Rec);
        fn(static_cast<const Rec*>(read_buf_), m);
        done += m;
      }
    } catch (...) {
      fileio::close_fd(fd);
      throw;
    }
    fileio::close_fd(fd);
  }

  // The core area: one vector reused for every load and every median interval (so blocks
  // do not each allocate and fault in fresh pages); it only grows, within core_bytes.
  void reserve_core(uint64_t n) {
    if (n <= core_.capacity()) return;
    acct_.sub(core_.capacity() * sizeof(Rec));
    std::vector<Rec>().swap(core_);
    core_.reserve(n);
    acct_.add(core_.capacity() * sizeof(Rec));
  }
  std::vector<Rec>& load(const Source& s) {
    const uint64_t n = s.path.empty() ? in_.count() : s.count;
    reserve_core(n);
    core_.clear();
    scan(s, [&](const Rec* r, size_t m) { core_.insert(core_.end(), r, r + m); });
    if (core_.size() != n) throw Error("internal: node size changed while loading");
    return core_;
  }
  void drop(const Source& s) {
    if (s.path.empty()) return;
    std::error_code ec;
    std::filesystem::remove(s.path, ec);
  }

  // Interval [lo, hi] of (coordinate, index) keys that holds the key of rank k (0-based) of
  // the source's points along `axis`, with `below` points under it and `inside` in it, narrow
  // enough that the records inside fit in the core area. Starts from a histogram of those
  // coordinates; every refinement pass strictly shrinks the interval (its ends are keys that
  // occur, and they fall in different bins), by coordinate and then, when all candidates
  // share one coordinate, by index.
  struct Interval {
    Key lo{}, hi{};
    uint64_t below = 0, inside = 0;
  };
  Interval find_interval(const Source& s, int axis, const Histogram<double>& h, uint64_t k) {
    Interval iv;
    auto from_x_hist = [&](const Histogram<double>& hx, const Key& clip_lo, const Key& clip_hi) {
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
    };
    const Key all_lo{-std::numeric_limits<double>::infinity(), 0};
    const Key all_hi{std::numeric_limits<double>::infinity(), std::numeric_limits<uint64_t>::max()};
    from_x_hist(h, all_lo, all_hi);
    const uint64_t cap = std::max<uint64_t>(budget_.core_bytes / sizeof(Rec), 1);
    while (iv.inside > cap) {
      ++stats.refine_passes;
      const Key lo = iv.lo, hi = iv.hi;
      if (lo.x < hi.x) {
        Histogram<double> hx;
        hx.reset(lo.x, hi.x);
        scan(s, [&](const Rec* r, size_t m) {
          for (size_t i = 0; i < m; ++i) {
            const Key key{r[i].pt.p[axis], r[i].idx};
            if (lo <= key && key <= hi) hx.add(key.x);
          }
        });
        from_x_hist(hx, lo, hi);
      } else {
        // Every candidate has the same coordinate: narrow down by index.
        Histogram<uint64_t> hix;
        hix.reset(lo.idx, std::min<uint64_t>(hi.idx, in_.count() - 1));
        scan(s, [&](const Rec* r, size_t m) {
          for (size_t i = 0; i < m; ++i) {
            const Key key{r[i].pt.p[axis], r[i].idx};
            if (lo <= key && key <= hi) hix.add(key.idx);
          }
        });
        uint64_t cum = 0;
        bool found = false;
        for (uint32_t b = 0; b < kBins && !found; ++b) {
          if (iv.below + cum + hix.count[b] > k) {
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
    return iv;
  }

  // ---- the streamed recursion --------------------------------------------------------------
  int32_t streamed(const Source& s, const Box3& box, Histogram<double> hist, int32_t parent,
                   uint64_t begin) {
    const uint64_t n = s.count;
    const int32_t id = add_node(box, begin, n, parent);
    if (n <= params_.block_points || fits_in_core(n)) {
      std::vector<Rec>& recs = load(s);
      drop(s);
      in_core(recs.data(), id);
      return id;
    }
    ++stats.out_of_core_nodes;
    const int axis = box.longest_axis();
    const uint64_t nl = n - n / 2;
    const Interval iv = find_interval(s, axis, hist, nl - 1);

    // Partitioning pass: keys below the interval go left, above it right, and the records in
    // it (they fit in the core area) are held until the pass ends, then split exactly. Also
    // made: the children's tight boxes and per-axis histograms over this node's box (a child's
    // axis is known only after the pass). The order of a child file does not matter: splits
    // are by key, and a block is sorted by index before it is emitted.
    const std::string lpath = temp_.path() + "/node" + std::to_string(id) + ".L";
    const std::string rpath = temp_.path() + "/node" + std::to_string(id) + ".R";
    Box3 cbox[2];
    Histogram<double> ch[2][3];
    for (auto& side : ch)
      for (int k = 0; k < 3; ++k) side[k].reset(box.lo[k], box.hi[k]);
    uint64_t ccount[2] = {0, 0};
    {
      RecWriter w[2] = {RecWriter(lpath, left_buf_, io_recs_),
                        RecWriter(rpath, right_buf_, io_recs_)};
      const auto put = [&](int side, const Rec& q) {
        w[side].push(q);
        ++ccount[side];
        cbox[side].add(q.pt.p);
        for (int k = 0; k < 3; ++k) ch[side][k].add(q.pt.p[k]);
      };
      reserve_core(iv.inside);
      std::vector<Rec>& mid = core_;
      mid.clear();
      scan(s, [&](const Rec* r, size_t m) {
        for (size_t i = 0; i < m; ++i) {
          const Rec& q = r[i];
          const Key key{q.pt.p[axis], q.idx};
          if (key < iv.lo) {
            put(0, q);
          } else if (iv.hi < key) {
            put(1, q);
          } else {
            if (mid.size() == iv.inside)
              throw Error("internal: median interval count changed between passes");
            mid.push_back(q);
          }
        }
      });
      if (mid.size() != iv.inside)
        throw Error("internal: median interval count changed between passes");
      const uint64_t r = nl - 1 - iv.below;
      std::nth_element(mid.begin(), mid.begin() + ptrdiff_t(r), mid.end(), by_key(axis));
      for (uint64_t i = 0; i < mid.size(); ++i) put(i <= r ? 0 : 1, mid[i]);
      mid.clear();
      w[0].close();
      w[1].close();
      stats.bytes_written += w[0].bytes() + w[1].bytes();
    }
    drop(s);
    if (ccount[0] != nl || ccount[1] != n - nl)
      throw Error("internal: partition counts " + std::to_string(ccount[0]) + " + " +
                  std::to_string(ccount[1]) + " differ from the median split of " +
                  std::to_string(n));
    tree.nodes[size_t(id)].axis = axis;
    tree.nodes[size_t(id)].split = 0.5 * (cbox[0].hi[axis] + cbox[1].lo[axis]);
    Histogram<double> lh = std::move(ch[0][cbox[0].longest_axis()]);
    Histogram<double> rh = std::move(ch[1][cbox[1].longest_axis()]);
    for (auto& side : ch)
      for (auto& hk : side) hk = Histogram<double>{};
    const int32_t l = streamed(Source{lpath, nl}, cbox[0], std::move(lh), id, begin);
    const int32_t r = streamed(Source{rpath, n - nl}, cbox[1], std::move(rh), id, begin + nl);
    tree.nodes[size_t(id)].left = l;
    tree.nodes[size_t(id)].right = r;
    return id;
  }

  // ---- in core ---------------------------------------------------------------------------
  // Node `id` (already added, box set) holds recs[0, n). The shape of its subtree (ranges,
  // links, pre-order ids) depends on n and block_points only, so it is laid out first; then
  // the splits run in parallel on disjoint ranges, each writing only its own nodes (the result
  // cannot depend on scheduling); then the blocks are emitted in order.
  void in_core(Rec* recs, int32_t id) {
    const size_t first = size_t(id);
    skeleton(id);
    split_in_core(recs, tree.nodes[first].begin, id);
    for (size_t i = first; i < tree.nodes.size(); ++i) {
      const BlockNode& d = tree.nodes[i];
      if (d.left < 0) emit_block(recs + (d.begin - tree.nodes[first].begin), d.count(), int32_t(i));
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

  void emit_block(Rec* recs, uint64_t n, int32_t id) {
    // Index order first: the block's content is then the same whichever path produced it.
    // (Sorting 16-byte (index, slot) pairs, then gathering, moves far less than sorting the
    // 56-byte records.)
    by_index_.resize(n);
    for (uint32_t i = 0; i < n; ++i) by_index_[i] = {recs[i].idx, i};
    std::sort(by_index_.begin(), by_index_.end());
    pts_.resize(n);
    for (uint64_t i = 0; i < n; ++i) pts_[i] = recs[by_index_[i].second].pt;
    BspTree t = build_bsp(std::span<const Point>(pts_.data(), n), params_.order_leaf_points);
    // Permute in place: new pts_[j] = old pts_[order[j]] (order is consumed as the marker).
    std::vector<uint32_t>& order = t.order;
    for (uint32_t i = 0; i < n; ++i) {
      if (order[i] == i) continue;
      const Point tmp = pts_[i];
      uint32_t j = i;
      while (true) {
        const uint32_t src = order[j];
        order[j] = j;
        if (src == i) {
          pts_[j] = tmp;
          break;
        }
        pts_[j] = pts_[src];
        j = src;
      }
    }
    out_.append(pts_.data(), n);
    tree.nodes[size_t(id)].block = int32_t(tree.blocks.size());
    tree.blocks.push_back(uint32_t(id));
  }

 public:
  uint64_t stats_points_read_ = 0;

 private:
  const store::StoreReader& in_;
  BlockParams params_;
  Budget budget_;
  TempDir temp_;
  store::StoreWriter& out_;
  std::vector<Rec> io_;
  std::vector<Rec> core_;
  Rec* read_buf_ = nullptr;
  Rec* left_buf_ = nullptr;
  Rec* right_buf_ = nullptr;
  size_t io_recs_ = 0;
  std::vector<Point> pts_;
  std::vector<std::pair<uint64_t, uint32_t>> by_index_;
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
