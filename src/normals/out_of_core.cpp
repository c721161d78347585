// Out-of-core normal estimation and orientation (see out_of_core.hpp).
//
// Passes over the BSP-ordered store:
//   1. blocks in a TBB pipeline (read ids in order -> estimate in parallel -> write in order):
//      block + halo -> exact kNN -> PCA normals -> orientation (viewpoint / input normals /
//      in-block spanning tree). With a viewpoint the output store is written here; with
//      propagation every point's normal and piece go to a temporary file (raw.bin), and every
//      kNN edge leaving its block to another (edges.bin);
//   2. (propagation) the piece graph from edges.bin and raw.bin, its maximum spanning tree,
//      one flip bit per piece;
//   3. (propagation) the BSP store and raw.bin again, sequentially, flipped -> output store.
#include "specstream/normals/out_of_core.hpp"

#include <fcntl.h>
#include <sys/mman.h>
#include <unistd.h>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_pipeline.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <queue>
#include <thread>
#include <unordered_map>
#include <unordered_set>

#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/core/units.hpp"
#include "specstream/io/scans.hpp"

namespace specstream::normals {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;
double since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

constexpr uint32_t kNone = UINT32_MAX;
constexpr uint32_t kMaxK = 256;
constexpr uint32_t kBspChunkPoints = 8192;  // small chunks: a halo decodes only what it needs

// Samples the private memory (RssAnon) of the process while it lives.
class PeakSampler {
 public:
  PeakSampler() : thread_([this] { run(); }) {}
  ~PeakSampler() { stop(); }
  uint64_t stop() {
    {
      std::lock_guard lock(mutex_);
      done_ = true;
    }
    cv_.notify_all();
    if (thread_.joinable()) thread_.join();
    return peak_.load();
  }

 private:
  void run() {
    std::unique_lock lock(mutex_);
    for (;;) {
      const uint64_t now = read_memory_use().rss_anon;
      if (now > peak_.load()) peak_.store(now);
      if (done_) break;
      cv_.wait_for(lock, std::chrono::milliseconds(10));
    }
  }
  std::mutex mutex_;
  std::condition_variable cv_;
  bool done_ = false;
  std::atomic<uint64_t> peak_{0};
  std::thread thread_;
};

// A private temporary directory, removed (with its contents) on destruction.
class TempDir {
 public:
  explicit TempDir(const std::string& parent, const std::string& tag) {
    path_ = (fs::path(parent) / ("specstream-" + tag + "." + std::to_string(::getpid())))
                .string();
    std::error_code ec;
    fs::remove_all(path_, ec);
    fileio::make_dirs(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  std::string file(const std::string& name) const { return (fs::path(path_) / name).string(); }
  const std::string& path() const { return path_; }

 private:
  std::string path_;
};

// Sequential writer of a temporary binary file through a buffer.
class BufferedOut {
 public:
  explicit BufferedOut(std::string path) : path_(std::move(path)) {
    fd_ = ::open(path_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0600);
    if (fd_ < 0) throw IoError("create", path_, errno);
    buf_.reserve(1 << 20);
  }
  ~BufferedOut() {
    if (fd_ >= 0) ::close(fd_);
  }
  void write(const void* p, size_t n) {
    const char* c = static_cast<const char*>(p);
    if (buf_.size() + n > buf_.capacity()) flush();
    if (n > buf_.capacity()) {
      fileio::write_all(fd_, c, n, path_);
      bytes_ += n;
      return;
    }
    buf_.insert(buf_.end(), c, c + n);
    bytes_ += n;
  }
  void close() {
    flush();
    if (fd_ >= 0) ::close(fd_);
    fd_ = -1;
  }
  uint64_t bytes() const { return bytes_; }

 private:
  void flush() {
    if (!buf_.empty()) fileio::write_all(fd_, buf_.data(), buf_.size(), path_);
    buf_.clear();
  }
  std::string path_;
  int fd_ = -1;
  std::vector<char> buf_;
  uint64_t bytes_ = 0;
};

// A read-only map of a temporary file (its size checked first: no access past the end).
class MappedFile {
 public:
  MappedFile(const std::string& path, uint64_t expected) : size_(expected) {
    if (fileio::file_size(path) != expected)
      throw FormatError(path + ": expected " + std::to_string(expected) + " bytes");
    if (size_ == 0) return;
    const int fd = fileio::open_for_read(path);
    data_ = ::mmap(nullptr, size_, PROT_READ, MAP_PRIVATE, fd, 0);
    ::close(fd);
    if (data_ == MAP_FAILED) {
      data_ = nullptr;
      throw IoError("map", path, errno);
    }
  }
  ~MappedFile() {
    if (data_) ::munmap(data_, size_);
  }
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;
  const void* data() const { return data_; }

 private:
  void* data_ = nullptr;
  uint64_t size_ = 0;
};

// Per point of the store, between passes 1 and 3 (propagation).
struct RawRecord {
  float n[3];
  uint32_t piece;  // global piece id
};
// A kNN edge from a point of one block to a point j of another (propagation evidence).
struct CrossEdge {
  uint64_t j = 0;
  uint32_t piece = 0;  // piece of the edge's own point (local in a job, global on disk)
  uint32_t pad = 0;    // no uninitialised bytes in the file
  float n[3] = {0, 0, 0};  // the own point's normal, oriented within its piece
  float e[3] = {0, 0, 0};  // p_j - p_own
};
static_assert(sizeof(CrossEdge) == 40);
struct PieceInfo {
  double z = 0;       // height of the piece's root (its highest point)
  uint64_t root = 0;  // store index of the root
  uint64_t points = 0;
};

enum class Mode { kPropagate, kViewpoint, kLikeInput, kNone };

struct BlockJob {
  uint32_t block = 0;
  std::vector<Point> own;
  std::vector<uint32_t> piece;  // local piece of every own point (propagation)
  std::vector<PieceInfo> pieces;
  std::vector<CrossEdge> edges;
  NormalStats stats;
  uint64_t halo = 0, brute = 0;
  bool widened = false;
};

// Box grown by h on every side.
Box3 grown(const Box3& b, double h) {
  Box3 g = b;
  for (int a = 0; a < 3; ++a) {
    g.lo[a] -= h;
    g.hi[a] += h;
  }
  return g;
}
bool boxes_meet(const Box3& a, const Box3& b) {
  for (int k = 0; k < 3; ++k)
    if (a.lo[k] > b.hi[k] || b.lo[k] > a.hi[k]) return false;
  return true;
}
bool inside(const Box3& b, const double p[3]) {
  return p[0] >= b.lo[0] && p[0] <= b.hi[0] && p[1] >= b.lo[1] && p[1] <= b.hi[1] &&
         p[2] >= b.lo[2] && p[2] <= b.hi[2];
}

// The cells (of side h) within one cell of any own point of a block: a halo point must lie in
// one. A point two or more cells away on some axis is more than h from every own point, so the
// exactness test (k-th distance <= h) holds as for a box, and the halo hugs the block's points
// rather than its box (a block's box may hold much empty space, or other surfaces).
class CellBand {
 public:
  CellBand(const std::vector<Point>& own, const Box3& box, double h) : h_(h) {
    for (int a = 0; a < 3; ++a) origin_[a] = box.lo[a];
    std::vector<Key> keys;
    keys.reserve(own.size());
    for (const Point& q : own) keys.push_back(key(q.p));
    std::sort(keys.begin(), keys.end());
    keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
    cells_.reserve(keys.size() * 9);
    for (const Key& k : keys)
      for (int64_t dx = -1; dx <= 1; ++dx)
        for (int64_t dy = -1; dy <= 1; ++dy)
          for (int64_t dz = -1; dz <= 1; ++dz) cells_.insert({k.x + dx, k.y + dy, k.z + dz});
  }
  bool contains(const double p[3]) const { return cells_.count(key(p)) != 0; }

 private:
  struct Key {
    int64_t x, y, z;
    bool operator==(const Key&) const = default;
    bool operator<(const Key& o) const {
      return x < o.x || (x == o.x && (y < o.y || (y == o.y && z < o.z)));
    }
  };
  struct Hash {
    size_t operator()(const Key& k) const {
      uint64_t h = uint64_t(k.x) * 0x9e3779b97f4a7c15ull;
      h ^= uint64_t(k.y) + 0x632be59bd9b4e019ull + (h << 6) + (h >> 2);
      h ^= uint64_t(k.z) * 0xc2b2ae3d27d4eb4full + (h << 6) + (h >> 2);
      return size_t(h);
    }
  };
  Key key(const double p[3]) const {
    int64_t c[3];
    for (int a = 0; a < 3; ++a) {
      const double t = std::floor((p[a] - origin_[a]) / h_);
      c[a] = static_cast<int64_t>(std::clamp(t, -4e18, 4e18));
    }
    return {c[0], c[1], c[2]};
  }
  double h_;
  double origin_[3];
  std::unordered_set<Key, Hash> cells_;
};

class Estimator {
 public:
  Estimator(const store::StoreReader& s, const bsp::BlockTree& t, const OutOfCoreParams& p)
      : store_(s), tree_(t), p_(p), np_(p.normals) {
    if (np_.viewpoint)
      mode_ = Mode::kViewpoint;
    else if (!np_.orient)
      mode_ = Mode::kNone;
    else if (p.orient_like_input)
      mode_ = Mode::kLikeInput;
    else
      mode_ = Mode::kPropagate;
    kq_ = mode_ == Mode::kPropagate ? std::max<size_t>(np_.k, size_t(np_.orient_k) + 1) : np_.k;
    // Decoded positions may differ from the chunk bounds (original positions) by the store's
    // rounding bound; grow every chunk test by a margin far above it.
    double scale = 0;
    for (int a = 0; a < 3; ++a)
      scale = std::max({scale, std::fabs(s.bounds().lo[a]), std::fabs(s.bounds().hi[a])});
    margin_ = 1e-6 * s.bounds().diagonal() + 1e-12 * scale;
    slack_ = 8e-16 * (scale + s.bounds().diagonal());
    // Initial halo from the spacing: on a surface sampled with mean nearest-neighbour distance
    // s the k-th neighbour lies near 2 s sqrt(k / pi); one and a half of that.
    const store::SpacingEstimate sp = store::estimate_spacing(s);
    double spacing = sp.mean_nn;
    if (!(spacing > 0)) spacing = 1e-6 * std::max(s.bounds().diagonal(), 1e-300);
    h0_ = 1.5 * 2.0 * spacing * std::sqrt(double(kq_) / M_PI);
    if (np_.radius > 0) h0_ = std::min(h0_, np_.radius * (1 + 1e-9) + slack_);
    for (uint32_t b = 0; b < t.block_count(); ++b) adjacent_.emplace_back();
    for (auto [a, b] : t.adjacent_blocks(h0_ + margin_)) {
      adjacent_[a].push_back(b);
      adjacent_[b].push_back(a);
    }
    for (auto& v : adjacent_) std::sort(v.begin(), v.end());
    halo_cap_ = 4ull * std::max<uint64_t>(t.params.block_points, 1024);
  }

  Mode mode() const { return mode_; }
  double halo_width() const { return h0_; }
  size_t kq() const { return kq_; }
  uint64_t halo_cap() const { return halo_cap_; }

  void run(BlockJob& job) const;

 private:
  // Appends points of store range [begin, end) that lie in `box` (all if null), and their
  // store indices; chunks whose bounds miss the box are not decoded.
  void gather(uint64_t begin, uint64_t end, const Box3* box, std::vector<Point>& out,
              std::vector<uint64_t>* ids, const CellBand* band = nullptr) const;
  // The candidate set of block b: halo of width h (blocks `near`) around `box`, merged with
  // the block's own points in store order. Returns the offset of the own points.
  size_t candidates(const BlockJob& job, const Box3& box, double h,
                    const std::vector<uint32_t>& near, std::vector<Point>& cand,
                    std::vector<uint64_t>& ids) const;

  const store::StoreReader& store_;
  const bsp::BlockTree& tree_;
  const OutOfCoreParams& p_;
  const NormalParams& np_;
  Mode mode_ = Mode::kPropagate;
  size_t kq_ = 0;
  double h0_ = 0, margin_ = 0, slack_ = 0;
  uint64_t halo_cap_ = 0;
  std::vector<std::vector<uint32_t>> adjacent_;
};

void Estimator::gather(uint64_t begin, uint64_t end, const Box3* box, std::vector<Point>& out,
                       std::vector<uint64_t>* ids, const CellBand* band) const {
  if (begin >= end) return;
  const uint64_t cp = store_.chunk_points();
  Box3 test;
  if (box) test = grown(*box, margin_);
  for (uint64_t c = begin / cp; c < store_.chunk_count(); ++c) {
    const store::ChunkInfo& ci = store_.chunk_info(c);
    if (ci.first_point >= end) break;
    if (ci.first_point + ci.point_count <= begin) continue;
    if (box && !boxes_meet(ci.bounds, test)) continue;
    const auto chunk = store_.chunk(c);
    const uint64_t lo = std::max(begin, ci.first_point) - ci.first_point;
    const uint64_t hi = std::min<uint64_t>(end, ci.first_point + ci.point_count) - ci.first_point;
    for (uint64_t i = lo; i < hi; ++i) {
      const Point& q = chunk->points[i];
      if (box && !inside(*box, q.p)) continue;
      if (band && !band->contains(q.p)) continue;
      out.push_back(q);
      if (ids) ids->push_back(ci.first_point + i);
    }
  }
}

size_t Estimator::candidates(const BlockJob& job, const Box3& box, double h,
                             const std::vector<uint32_t>& near, std::vector<Point>& cand,
                             std::vector<uint64_t>& ids) const {
  const bsp::BlockNode& self = tree_.block_node(job.block);
  const Box3 g = grown(box, h);
  // Cells a little larger than h, so rounding in the cell index never excludes a point
  // within h.
  const CellBand band(job.own, box, h * (1 + 1e-9) + 4 * slack_);
  cand.clear();
  ids.clear();
  size_t own_at = 0;
  bool placed = false;
  // `near` is sorted by block id = store order, so cand comes out in store order.
  for (uint32_t b : near) {
    if (!placed && b > job.block) {
      own_at = cand.size();
      cand.insert(cand.end(), job.own.begin(), job.own.end());
      for (uint64_t i = self.begin; i < self.end; ++i) ids.push_back(i);
      placed = true;
    }
    const bsp::BlockNode& nd = tree_.block_node(b);
    gather(nd.begin, nd.end, &g, cand, &ids, &band);
  }
  if (!placed) {
    own_at = cand.size();
    cand.insert(cand.end(), job.own.begin(), job.own.end());
    for (uint64_t i = self.begin; i < self.end; ++i) ids.push_back(i);
  }
  return own_at;
}

void Estimator::run(BlockJob& job) const {
  const bsp::BlockNode& self = tree_.block_node(job.block);
  job.own.clear();
  gather(self.begin, self.end, nullptr, job.own, nullptr);
  const size_t n = job.own.size();
  if (n == 0) return;
  job.stats.points = n;
  Box3 box;
  for (const Point& q : job.own) box.add(q.p);
  std::vector<std::array<float, 3>> hints;
  if (mode_ == Mode::kLikeInput) {
    hints.resize(n);
    for (size_t i = 0; i < n; ++i) std::copy(job.own[i].n, job.own[i].n + 3, hints[i].data());
  }

  const size_t kq = kq_, k = np_.k;
  const uint32_t ok = mode_ == Mode::kPropagate ? np_.orient_k : 0;
  const double radius = np_.radius;
  // Neighbour slots of the orientation graph: < cand.size() index cand, else extra.
  std::vector<uint32_t> nb(n * ok, kNone);
  std::vector<Point> extra;
  std::vector<uint64_t> extra_ids;
  std::vector<uint8_t> done(n, 0);
  std::vector<double> need(n, 0);  // for points not yet exact: the radius that makes them so
  std::atomic<uint64_t> degenerate{0};

  std::vector<Point> cand;
  std::vector<uint64_t> ids;
  const size_t own_at = candidates(job, box, h0_, adjacent_[job.block], cand, ids);
  job.halo = cand.size() - n;
  const bool whole = cand.size() == store_.count();

  // One pass of queries over the candidate set `c` (halo width h) for the points not done.
  // `keep` says whether the neighbour slots may point into `c` (the first candidate set) or
  // must be copied into `extra`.
  std::mutex extra_mutex;
  // With `reach` (per own point, widened pass) a point's own reach replaces h.
  auto query_pass = [&](const std::vector<Point>& c, const std::vector<uint64_t>& cid,
                        size_t at, double h, const std::vector<double>* reach, bool whole_set,
                        bool keep) {
    const KnnIndex index(c);
    tbb::parallel_for(tbb::blocked_range<size_t>(0, c.size(), 1024),
                      [&](const tbb::blocked_range<size_t>& r) {
      std::vector<uint32_t> idx(kq);
      std::vector<double> d2(kq);
      uint64_t bad = 0;
      for (size_t t = r.begin(); t < r.end(); ++t) {
        const uint32_t ci = index.tree_order(t);
        if (ci < at || ci >= at + n) continue;
        const size_t i = ci - at;
        if (done[i]) continue;
        const size_t m = index.query(c[ci].p, kq, radius, idx.data(), d2.data());
        // Every point left out of `c` is farther than hs from this one.
        const double hs = (reach ? (*reach)[i] : h) - slack_;
        const double h2 = hs > 0 ? hs * hs * (1 - 1e-12) : 0;
        const bool exact = whole_set || (radius > 0 && radius <= hs) ||
                           (m == kq && d2[kq - 1] <= h2);
        if (!exact) {
          need[i] = m == kq ? std::sqrt(d2[kq - 1]) : radius > 0 ? radius : HUGE_VAL;
          continue;
        }
        Point& q = job.own[i];
        if (!fit_normal(c, idx.data(), std::min(m, k), q.n)) {
          q.n[0] = q.n[1] = 0;
          q.n[2] = 1;
          ++bad;
        }
        done[i] = 1;
        uint32_t s = 0;
        for (size_t j = 0; j < m && s < ok; ++j) {
          if (idx[j] == ci) continue;
          if (keep) {
            nb[i * ok + s++] = idx[j];
          } else {
            std::lock_guard lock(extra_mutex);
            nb[i * ok + s++] = static_cast<uint32_t>(cand.size() + extra.size());
            extra.push_back(c[idx[j]]);
            extra_ids.push_back(cid[idx[j]]);
          }
        }
      }
      degenerate += bad;
    });
  };
  query_pass(cand, ids, own_at, h0_, nullptr, whole, true);

  std::vector<uint32_t> todo;
  std::vector<uint32_t> widen;  // points with a finite need, by need (then index)
  for (size_t i = 0; i < n; ++i)
    if (!done[i]) {
      todo.push_back(static_cast<uint32_t>(i));
      if (std::isfinite(need[i])) widen.push_back(static_cast<uint32_t>(i));
    }
  if (!widen.empty()) {
    // Wider reach for these points: the k-th distance found bounds the true one, so a point
    // is exact over every point within that distance of it (a box around it of that half
    // width). The candidates: own points + the other blocks' points in any such box. As many
    // points (smallest needs first) as keep the candidates under the cap; far outliers are
    // left to the brute force below.
    std::sort(widen.begin(), widen.end(), [&](uint32_t a, uint32_t b) {
      return need[a] < need[b] || (need[a] == need[b] && a < b);
    });
    std::vector<double> reach(n, 0);
    for (uint32_t i : widen) reach[i] = need[i] * (1 + 1e-9) + 2 * slack_ + 1e-300;
    auto ball = [&](uint32_t i) {
      Box3 b;
      b.add(job.own[i].p);
      return grown(b, reach[i]);
    };
    // Chunks of other blocks meeting the balls of widen[0..m), and the points they hold.
    auto chunks_for = [&](size_t m, uint64_t* bound, std::vector<uint64_t>* list) {
      Box3 all;
      for (size_t s = 0; s < m; ++s) all.add(ball(widen[s]));
      uint64_t count = 0;
      for (uint64_t c = 0; c < store_.chunk_count(); ++c) {
        const store::ChunkInfo& ci = store_.chunk_info(c);
        const Box3 cb = grown(ci.bounds, margin_);
        if (!boxes_meet(cb, all)) continue;
        bool hit = false;
        for (size_t s = 0; s < m && !hit; ++s) hit = boxes_meet(cb, ball(widen[s]));
        if (!hit) continue;
        // Points of the chunk outside this block.
        const uint64_t a = ci.first_point, e = ci.first_point + ci.point_count;
        count += (e - a) - (std::min(e, self.end) > std::max(a, self.begin)
                                ? std::min(e, self.end) - std::max(a, self.begin)
                                : 0);
        if (list) list->push_back(c);
      }
      *bound = count;
    };
    size_t lo = 0, hi = widen.size() + 1;  // largest prefix length that fits
    while (hi - lo > 1) {
      const size_t mid = (lo + hi) / 2;
      uint64_t bound = 0;
      chunks_for(mid, &bound, nullptr);
      if (bound <= halo_cap_) lo = mid; else hi = mid;
    }
    if (lo > 0) {
      const size_t m = lo;
      std::vector<uint64_t> chunks;
      uint64_t bound = 0;
      chunks_for(m, &bound, &chunks);
      // Candidates in store order: other blocks' points in some ball, own points in place.
      std::vector<Point> c2;
      std::vector<uint64_t> id2;
      size_t at2 = SIZE_MAX;
      auto place_own = [&] {
        at2 = c2.size();
        c2.insert(c2.end(), job.own.begin(), job.own.end());
        for (uint64_t i = self.begin; i < self.end; ++i) id2.push_back(i);
      };
      std::vector<Box3> balls;
      for (uint64_t c : chunks) {
        const store::ChunkInfo& ci = store_.chunk_info(c);
        const Box3 cb = grown(ci.bounds, margin_);
        balls.clear();
        for (size_t s = 0; s < m; ++s)
          if (boxes_meet(cb, ball(widen[s]))) balls.push_back(ball(widen[s]));
        const auto chunk = store_.chunk(c);
        for (size_t i = 0; i < chunk->points.size(); ++i) {
          const uint64_t g = ci.first_point + i;
          if (g >= self.begin && g < self.end) continue;
          if (at2 == SIZE_MAX && g >= self.end) place_own();
          const Point& q = chunk->points[i];
          for (const Box3& b : balls)
            if (inside(b, q.p)) {
              c2.push_back(q);
              id2.push_back(g);
              break;
            }
        }
      }
      if (at2 == SIZE_MAX) place_own();
      job.widened = true;
      // Only the widened points are asked; the rest of todo stays for the brute force.
      std::vector<uint8_t> saved(done);
      for (uint32_t i : todo) done[i] = 1;
      for (size_t s = 0; s < m; ++s) done[widen[s]] = 0;
      query_pass(c2, id2, at2, 0, &reach, c2.size() == store_.count(), false);
      for (uint32_t i : todo)
        if (saved[i] == 0 && std::find(widen.begin(), widen.begin() + m, i) == widen.begin() + m)
          done[i] = 0;
      todo.clear();
      for (size_t i = 0; i < n; ++i)
        if (!done[i]) todo.push_back(static_cast<uint32_t>(i));
    }
  }
  if (!todo.empty()) {
    // Brute force, bounded memory: every chunk within a point's k-th distance found so far is
    // scanned, each decoded once for all the points that need it; k-best lists ordered like
    // KnnIndex answers (distance, then store index).
    job.brute = todo.size();
    const size_t t = todo.size();
    std::vector<double> bd2(t * kq);
    std::vector<uint64_t> bid(t * kq);
    std::vector<Point> bpt(t * kq);
    std::vector<uint32_t> cnt(t, 0);
    std::vector<std::pair<uint64_t, uint32_t>> work;  // (chunk, todo slot)
    for (uint32_t s = 0; s < t; ++s) {
      const Point& q = job.own[todo[s]];
      const double r = need[todo[s]];
      Box3 ball;
      for (int a = 0; a < 3; ++a) {
        ball.lo[a] = q.p[a] - r;
        ball.hi[a] = q.p[a] + r;
      }
      ball = grown(ball, margin_);
      for (uint64_t c = 0; c < store_.chunk_count(); ++c)
        if (!std::isfinite(r) || boxes_meet(store_.chunk_info(c).bounds, ball))
          work.emplace_back(c, s);
    }
    std::sort(work.begin(), work.end());
    const double limit = radius > 0 ? radius * radius : HUGE_VAL;
    for (size_t w = 0; w < work.size();) {
      const uint64_t c = work[w].first;
      const auto chunk = store_.chunk(c);
      const uint64_t first = store_.chunk_info(c).first_point;
      size_t w_end = w;
      while (w_end < work.size() && work[w_end].first == c) ++w_end;
      tbb::parallel_for(size_t(w), w_end, [&](size_t wi) {
        const uint32_t s = work[wi].second;
        const double* q = job.own[todo[s]].p;
        double* d2 = &bd2[s * kq];
        uint64_t* id = &bid[s * kq];
        Point* pt = &bpt[s * kq];
        uint32_t& count = cnt[s];
        for (size_t i = 0; i < chunk->points.size(); ++i) {
          const double* p = chunk->points[i].p;
          const double dx = p[0] - q[0], dy = p[1] - q[1], dz = p[2] - q[2];
          const double d = dx * dx + dy * dy + dz * dz;
          if (d > limit) continue;
          const uint64_t g = first + i;
          if (count == kq && (d > d2[kq - 1] || (d == d2[kq - 1] && g > id[kq - 1]))) continue;
          size_t j = count < kq ? count++ : kq - 1;
          while (j > 0 && (d2[j - 1] > d || (d2[j - 1] == d && id[j - 1] > g))) {
            d2[j] = d2[j - 1];
            id[j] = id[j - 1];
            pt[j] = pt[j - 1];
            --j;
          }
          d2[j] = d;
          id[j] = g;
          pt[j] = chunk->points[i];
        }
      });
      w = w_end;
    }
    std::vector<uint32_t> seq(kq);
    for (uint32_t j = 0; j < kq; ++j) seq[j] = j;
    for (uint32_t s = 0; s < t; ++s) {
      const size_t i = todo[s];
      const size_t m = cnt[s];
      Point& q = job.own[i];
      const std::span<const Point> nbh(&bpt[s * kq], m);
      if (!fit_normal(nbh, seq.data(), std::min(m, k), q.n)) {
        q.n[0] = q.n[1] = 0;
        q.n[2] = 1;
        ++degenerate;
      }
      done[i] = 1;
      uint32_t sl = 0;
      const uint64_t self_id = self.begin + i;
      for (size_t j = 0; j < m && sl < ok; ++j) {
        if (bid[s * kq + j] == self_id) continue;
        nb[i * ok + sl++] = static_cast<uint32_t>(cand.size() + extra.size());
        extra.push_back(bpt[s * kq + j]);
        extra_ids.push_back(bid[s * kq + j]);
      }
    }
  }
  job.stats.degenerate = degenerate.load();

  // Orientation.
  switch (mode_) {
    case Mode::kNone:
      return;
    case Mode::kViewpoint:
      orient_towards(job.own, np_.viewpoint->data(), job.stats);
      return;
    case Mode::kLikeInput: {
      uint64_t grazing = 0;
      for (size_t i = 0; i < n; ++i) {
        float* v = job.own[i].n;
        const float* h = hints[i].data();
        const double d = double(v[0]) * h[0] + double(v[1]) * h[1] + double(v[2]) * h[2];
        const double hl = std::sqrt(double(h[0]) * h[0] + double(h[1]) * h[1] + double(h[2]) * h[2]);
        if (d < 0)
          for (int a = 0; a < 3; ++a) v[a] = -v[a];
        if (std::fabs(d) < 0.05 * hl) ++grazing;
      }
      job.stats.by_viewpoint += n;
      job.stats.unconfident += grazing;
      return;
    }
    case Mode::kPropagate:
      break;
  }
  // Store index and position of a neighbour slot.
  auto slot_id = [&](uint32_t ref) {
    return ref < cand.size() ? ids[ref] : extra_ids[ref - cand.size()];
  };
  auto slot_point = [&](uint32_t ref) -> const Point& {
    return ref < cand.size() ? cand[ref] : extra[ref - cand.size()];
  };
  std::vector<uint32_t> graph(n * ok, kNone);
  for (size_t i = 0; i < n; ++i)
    for (uint32_t s = 0; s < ok; ++s) {
      const uint32_t ref = nb[i * ok + s];
      if (ref == kNone) continue;
      const uint64_t g = slot_id(ref);
      if (g >= self.begin && g < self.end) graph[i * ok + s] = static_cast<uint32_t>(g - self.begin);
    }
  NormalStats local;
  orient_by_propagation(job.own, graph, ok, local, &job.piece);
  job.stats.unconfident += local.unconfident;
  job.pieces.assign(local.components, PieceInfo{});
  std::vector<uint8_t> seen(local.components, 0);
  for (size_t i = 0; i < n; ++i) {
    PieceInfo& pc = job.pieces[job.piece[i]];
    const double z = job.own[i].p[2];
    // The root: highest point, ties to the smaller index (as orient_by_propagation chose it).
    if (!seen[job.piece[i]] || z > pc.z) {
      seen[job.piece[i]] = 1;
      pc.z = z;
      pc.root = self.begin + i;
    }
    ++pc.points;
  }
  for (size_t i = 0; i < n; ++i)
    for (uint32_t s = 0; s < ok; ++s) {
      const uint32_t ref = nb[i * ok + s];
      if (ref == kNone || graph[i * ok + s] != kNone) continue;
      CrossEdge e;
      e.j = slot_id(ref);
      e.piece = job.piece[i];
      const Point& pj = slot_point(ref);
      for (int a = 0; a < 3; ++a) {
        e.n[a] = job.own[i].n[a];
        e.e[a] = static_cast<float>(pj.p[a] - job.own[i].p[a]);
      }
      job.edges.push_back(e);
    }
}

void check_params(const OutOfCoreParams& p) {
  const NormalParams& np = p.normals;
  if (np.k < 3 || np.k > kMaxK)
    throw UsageError("normal estimation needs k between 3 and " + std::to_string(kMaxK) +
                     ", got " + std::to_string(np.k));
  if (np.orient_k < 1 || np.orient_k > kMaxK)
    throw UsageError("orient_k must be between 1 and " + std::to_string(kMaxK));
  if (!(np.radius >= 0) || !std::isfinite(np.radius))
    throw UsageError("the neighbour radius must be a finite number >= 0");
  if (np.viewpoint)
    for (double v : *np.viewpoint)
      if (!std::isfinite(v)) throw UsageError("the viewpoint must be finite");
  if (!np.views.empty())
    throw UsageError("out-of-core normals take no view ranges (the points are reordered); "
                     "store view directions as normals and use orient_like_input");
}

// Bytes one block in flight may hold: its points, a halo up to the cap, the kNN index and the
// orientation graph (measured sizes of the structures, rounded up).
uint64_t block_bytes(uint32_t block_points, uint32_t orient_k) {
  const uint64_t b = std::max<uint32_t>(block_points, 1024);
  const uint64_t cand = b * 5;  // own + halo cap (4x)
  const uint64_t per_cand = sizeof(Point) + 8 + 24 + 4 + 8;       // points, ids, index
  const uint64_t per_own = 24ull * orient_k + 64 + sizeof(Point);  // graph, heap, pieces, hints
  return cand * per_cand + b * per_own;
}

uint64_t cache_bytes(uint64_t budget) {
  return std::clamp<uint64_t>(budget / 8, 4ull << 20, 64ull << 20);
}

}  // namespace

uint64_t min_normals_memory(const store::StoreReader& input, const OutOfCoreParams& params) {
  bsp::BlockParams bp;
  bp.block_points = params.block_points;
  bp.chunk_points = kBspChunkPoints;
  const uint64_t blocks = block_bytes(params.block_points, params.normals.orient_k) + (4ull << 20) +
                          (16ull << 20);  // + cache floor + writer batches
  return std::max(bsp::min_memory_bytes(input, bp), blocks);
}

OutOfCoreStats estimate_normals_blocks(const store::StoreReader& bsp_store,
                                       const bsp::BlockTree& tree,
                                       const std::string& output_store,
                                       const OutOfCoreParams& params) {
  check_params(params);
  bsp::check_tree_matches_store(tree, bsp_store, "the block tree");
  if (params.orient_like_input && !(bsp_store.attributes() & kAttrNormal) &&
      !params.normals.viewpoint && params.normals.orient)
    throw UsageError(bsp_store.dir() + ": orienting like the input needs stored normals");
  const auto t_start = Clock::now();
  PeakSampler sampler;
  OutOfCoreStats st;
  st.blocks = tree.block_count();
  const Estimator est(bsp_store, tree, params);
  st.halo_width = est.halo_width();
  const uint64_t per_block = block_bytes(tree.params.block_points, params.normals.orient_k);
  const uint64_t avail = params.memory > cache_bytes(params.memory) + (16ull << 20)
                             ? params.memory - cache_bytes(params.memory) - (16ull << 20)
                             : 0;
  if (avail < per_block)
    throw UsageError("a memory budget of " + format_bytes(params.memory) +
                     " cannot hold one block of " + std::to_string(tree.params.block_points) +
                     " points with its halo; give at least " +
                     format_bytes(per_block + cache_bytes(params.memory) + (16ull << 20)));
  const int threads = tbb::this_task_arena::max_concurrency();
  const uint32_t in_flight = static_cast<uint32_t>(
      std::clamp<uint64_t>(avail / per_block, 1, uint64_t(2 * std::max(1, threads))));
  st.blocks_in_flight = in_flight;

  const std::string parent =
      params.temp_dir.empty() ? fs::absolute(output_store).parent_path().string()
                              : params.temp_dir;
  TempDir tmp(parent, "normals");
  const Mode mode = est.mode();
  const uint32_t attributes = bsp_store.attributes() | kAttrNormal;
  store::WriterOptions wo;
  wo.chunk_points = params.chunk_points ? params.chunk_points : bsp_store.chunk_points();
  wo.replace_existing = params.replace_existing;
  std::unique_ptr<store::StoreWriter> writer;
  std::unique_ptr<BufferedOut> raw, edges;
  if (mode == Mode::kPropagate) {
    raw = std::make_unique<BufferedOut>(tmp.file("raw.bin"));
    edges = std::make_unique<BufferedOut>(tmp.file("edges.bin"));
  } else {
    writer = std::make_unique<store::StoreWriter>(output_store, attributes, wo);
  }

  // Pass 1.
  auto t0 = Clock::now();
  std::vector<PieceInfo> pieces;
  uint32_t next = 0;
  double write_seconds = 0;
  NormalStats& ns = st.normals;
  tbb::parallel_pipeline(
      in_flight,
      tbb::make_filter<void, uint32_t>(tbb::filter_mode::serial_in_order,
                                       [&](tbb::flow_control& fc) -> uint32_t {
                                         if (next >= tree.block_count()) {
                                           fc.stop();
                                           return 0;
                                         }
                                         return next++;
                                       }) &
          tbb::make_filter<uint32_t, std::shared_ptr<BlockJob>>(
              tbb::filter_mode::parallel,
              [&](uint32_t b) {
                auto job = std::make_shared<BlockJob>();
                job->block = b;
                est.run(*job);
                return job;
              }) &
          tbb::make_filter<std::shared_ptr<BlockJob>, void>(
              tbb::filter_mode::serial_in_order, [&](const std::shared_ptr<BlockJob>& job) {
                const auto tw = Clock::now();
                ns.points += job->stats.points;
                ns.degenerate += job->stats.degenerate;
                ns.by_viewpoint += job->stats.by_viewpoint;
                ns.unconfident += job->stats.unconfident;
                st.halo_points += job->halo;
                st.widened_blocks += job->widened;
                st.brute_force_points += job->brute;
                if (writer) {
                  writer->append(job->own.data(), job->own.size());
                } else {
                  const uint32_t base = static_cast<uint32_t>(pieces.size());
                  if (pieces.size() + job->pieces.size() >= kNone)
                    throw Error("too many orientation pieces");
                  pieces.insert(pieces.end(), job->pieces.begin(), job->pieces.end());
                  std::vector<RawRecord> rec(job->own.size());
                  for (size_t i = 0; i < rec.size(); ++i) {
                    std::copy(job->own[i].n, job->own[i].n + 3, rec[i].n);
                    rec[i].piece = base + job->piece[i];
                  }
                  raw->write(rec.data(), rec.size() * sizeof(RawRecord));
                  for (CrossEdge& e : job->edges) e.piece += base;
                  edges->write(job->edges.data(), job->edges.size() * sizeof(CrossEdge));
                  st.cross_edges += job->edges.size();
                }
                write_seconds += since(tw);
              }));
  st.seconds_estimate = since(t0) - write_seconds;
  st.seconds_write = write_seconds;
  if (writer) {
    t0 = Clock::now();
    writer->commit();
    st.seconds_write += since(t0);
    st.peak_private = sampler.stop();
    st.seconds_total = since(t_start);
    return st;
  }
  raw->close();
  edges->close();
  raw.reset();
  edges.reset();

  // Pass 2: piece graph and its maximum spanning tree.
  t0 = Clock::now();
  st.pieces = pieces.size();
  const uint64_t n = bsp_store.count();
  const MappedFile raw_map(tmp.file("raw.bin"), n * sizeof(RawRecord));
  const RawRecord* rr = static_cast<const RawRecord*>(raw_map.data());
  struct Acc {
    double sum = 0;
    uint64_t count = 0;
  };
  std::unordered_map<uint64_t, Acc> acc;
  {
    const std::string path = tmp.file("edges.bin");
    const int fd = fileio::open_for_read(path);
    std::vector<CrossEdge> buf(1 << 14);
    for (;;) {
      const size_t got = fileio::read_some(fd, buf.data(), buf.size() * sizeof(CrossEdge), path);
      if (got == 0) break;
      if (got % sizeof(CrossEdge)) {
        fileio::close_fd(fd);
        throw FormatError(path + ": truncated edge record");
      }
      for (size_t i = 0; i < got / sizeof(CrossEdge); ++i) {
        const CrossEdge& e = buf[i];
        if (e.j >= n) continue;
        const uint32_t q = rr[e.j].piece;
        if (q == e.piece) continue;
        const double ev[3] = {e.e[0], e.e[1], e.e[2]};
        const double a = normal_agreement(e.n, rr[e.j].n, ev);
        const uint64_t key = (uint64_t(std::min(e.piece, q)) << 32) | std::max(e.piece, q);
        Acc& s = acc[key];
        s.sum += a;
        ++s.count;
      }
    }
    fileio::close_fd(fd);
  }
  // Symmetric CSR in key order (deterministic).
  std::vector<std::pair<uint64_t, Acc>> pairs(acc.begin(), acc.end());
  acc.clear();
  std::sort(pairs.begin(), pairs.end(),
            [](const auto& a, const auto& b) { return a.first < b.first; });
  const size_t np = pieces.size();
  std::vector<uint64_t> off(np + 1, 0);
  for (const auto& [key, a] : pairs) {
    ++off[(key >> 32) + 1];
    ++off[(key & 0xffffffffu) + 1];
  }
  for (size_t i = 0; i < np; ++i) off[i + 1] += off[i];
  struct Adj {
    uint32_t to;
    double sum;
    uint64_t count;
  };
  std::vector<Adj> adj(off[np]);
  {
    std::vector<uint64_t> fill(off.begin(), off.end() - 1);
    for (const auto& [key, a] : pairs) {
      const uint32_t p = uint32_t(key >> 32), q = uint32_t(key & 0xffffffffu);
      adj[fill[p]++] = {q, a.sum, a.count};
      adj[fill[q]++] = {p, a.sum, a.count};
    }
  }
  pairs.clear();
  pairs.shrink_to_fit();
  std::vector<uint32_t> order(np);
  for (uint32_t i = 0; i < np; ++i) order[i] = i;
  std::sort(order.begin(), order.end(), [&](uint32_t a, uint32_t b) {
    return pieces[a].z > pieces[b].z || (pieces[a].z == pieces[b].z && pieces[a].root < pieces[b].root);
  });
  std::vector<uint8_t> flip(np, 0), placed(np, 0);
  struct Cand {
    double w;
    uint32_t to, from;
    double sum;
    uint64_t count;
  };
  auto weaker = [](const Cand& a, const Cand& b) {  // priority_queue: top = strongest
    if (a.w != b.w) return a.w < b.w;
    if (a.to != b.to) return a.to > b.to;
    return a.from > b.from;
  };
  std::priority_queue<Cand, std::vector<Cand>, decltype(weaker)> heap(weaker);
  uint64_t largest = 0, unconfident_points = 0;
  for (uint32_t root : order) {
    if (placed[root]) continue;
    ++ns.components;
    uint64_t size = 0;
    placed[root] = 1;
    auto visit = [&](uint32_t p) {
      size += pieces[p].points;
      for (uint64_t e = off[p]; e < off[p + 1]; ++e)
        if (!placed[adj[e].to])
          heap.push({std::fabs(adj[e].sum), adj[e].to, p, adj[e].sum, adj[e].count});
    };
    visit(root);
    while (!heap.empty()) {
      const Cand c = heap.top();
      heap.pop();
      if (placed[c.to]) continue;
      placed[c.to] = 1;
      flip[c.to] = flip[c.from] ^ (c.sum < 0 ? 1 : 0);
      if (std::fabs(c.sum) < 0.5 * double(c.count)) {
        ++st.unconfident_pieces;
        unconfident_points += pieces[c.to].points;
      }
      visit(c.to);
    }
    largest = std::max(largest, size);
  }
  for (uint8_t f : flip) st.flipped_pieces += f;
  ns.by_propagation = ns.points;
  ns.unconfident += unconfident_points;
  ns.minor_component_points = ns.points - largest;
  st.seconds_orient = since(t0);

  // Pass 3: flipped normals into the output store, in order.
  t0 = Clock::now();
  writer = std::make_unique<store::StoreWriter>(output_store, attributes, wo);
  std::vector<Point> out;
  bsp_store.for_each_chunk([&](const store::ChunkView& v) {
    out.assign(v.points, v.points + v.size);
    for (size_t i = 0; i < v.size; ++i) {
      const RawRecord& r = rr[v.first_point + i];
      const float s = flip[r.piece] ? -1.0f : 1.0f;
      for (int a = 0; a < 3; ++a) out[i].n[a] = s * r.n[a];
    }
    writer->append(out.data(), out.size());
  });
  writer->commit();
  st.seconds_write += since(t0);
  st.peak_private = sampler.stop();
  st.seconds_total = since(t_start);
  return st;
}

OutOfCoreStats estimate_normals_store(const std::string& input_store,
                                      const std::string& output_store,
                                      const OutOfCoreParams& params) {
  check_params(params);
  const auto t_start = Clock::now();
  store::ReaderOptions ro;
  ro.cache_bytes = cache_bytes(params.memory);
  const store::StoreReader input(input_store, ro);
  if (input.count() == 0) throw Error(input_store + ": the store holds no points");
  if (params.orient_like_input && !(input.attributes() & kAttrNormal))
    throw UsageError(input_store + ": orienting like the input needs stored normals");
  const uint64_t minimum = min_normals_memory(input, params);
  if (params.memory < minimum)
    throw UsageError("a memory budget of " + format_bytes(params.memory) +
                     " is too small for normals on this store; give at least " +
                     format_bytes(minimum));
  if (store::is_store(output_store) && !params.replace_existing)
    throw Error("'" + output_store + "' exists; remove it or replace it");
  const std::string parent =
      params.temp_dir.empty() ? fs::absolute(output_store).parent_path().string()
                              : params.temp_dir;
  TempDir tmp(parent, "normals-bsp");
  const auto t0 = Clock::now();
  uint64_t bsp_peak = 0;
  bsp::BlockTree tree;
  {
    PeakSampler sampler;
    bsp::BlockParams bp;
    bp.block_points = params.block_points;
    bp.chunk_points = kBspChunkPoints;
    tree = bsp::build_blocks(input, tmp.file("bsp.store"), bp,
                             std::max(params.memory / 3, bsp::min_memory_bytes(input, bp)),
                             tmp.path());
    bsp_peak = sampler.stop();
  }
  input.clear_cache();
  const double bsp_seconds = since(t0);
  const store::StoreReader bsp_points(tmp.file("bsp.store"), ro);
  OutOfCoreParams p = params;
  if (!p.chunk_points) p.chunk_points = input.chunk_points();
  p.temp_dir = tmp.path();
  OutOfCoreStats st = estimate_normals_blocks(bsp_points, tree, output_store, p);
  st.seconds_bsp = bsp_seconds;
  st.peak_private = std::max(st.peak_private, bsp_peak);
  st.seconds_total = since(t_start);
  return st;
}

HintImport import_with_scan_hints(io::PointReader& reader, const std::string& store_dir,
                                  const store::WriterOptions& options, bool scan_hints) {
  HintImport r;
  const io::ScanSource* scans = scan_hints ? io::scan_source(reader) : nullptr;
  r.attributes = reader.info().attributes | (scans ? uint32_t(kAttrNormal) : 0u);
  store::StoreWriter writer(store_dir, r.attributes, options);
  std::vector<Point> batch(1 << 16);
  size_t scan = 0;
  while (size_t n = reader.read(batch.data(), batch.size())) {
    if (scans) {
      const std::vector<io::ScanOrigin>& list = scans->scans();
      for (size_t i = 0; i < n; ++i) {
        const uint64_t g = r.points + i;
        while (scan < list.size() && list[scan].first_point + list[scan].points <= g) ++scan;
        if (scan >= list.size() || g < list[scan].first_point)
          throw Error("scan list of " + reader.info().format + " does not cover point " +
                      std::to_string(g));
        Point& q = batch[i];
        double v[3], l2 = 0;
        for (int a = 0; a < 3; ++a) {
          v[a] = list[scan].position[a] - q.p[a];
          l2 += v[a] * v[a];
        }
        const double l = std::sqrt(l2);
        // A point at the scanner itself has no direction: +z (counted grazing later).
        for (int a = 0; a < 3; ++a) q.n[a] = l > 0 ? static_cast<float>(v[a] / l) : (a == 2);
      }
    }
    writer.append(batch.data(), n);
    r.points += n;
  }
  if (scans)
    for (const io::ScanOrigin& s : scans->scans()) r.scans += s.points > 0;
  r.dropped = reader.dropped_points();
  writer.commit();
  return r;
}

std::array<double, 3> parse_viewpoint(const std::string& text) {
  std::array<double, 3> v{};
  size_t at = 0;
  for (int a = 0; a < 3; ++a) {
    const size_t comma = text.find(',', at);
    const std::string part =
        text.substr(at, comma == std::string::npos ? std::string::npos : comma - at);
    char* end = nullptr;
    v[a] = std::strtod(part.c_str(), &end);
    if (part.empty() || end != part.c_str() + part.size() || !std::isfinite(v[a]) ||
        (a < 2 && comma == std::string::npos) || (a == 2 && comma != std::string::npos))
      throw UsageError("--viewpoint expects three finite numbers 'x,y,z', got '" + text + "'");
    at = comma + 1;
  }
  return v;
}

std::string describe(const OutOfCoreStats& s, uint32_t k) {
  const NormalStats& n = s.normals;
  const double secs = s.seconds_total;
  char line[640];
  std::snprintf(line, sizeof line,
                "normals: %llu points, k=%u: %llu oriented towards a viewpoint or scanner, %llu "
                "by propagation (%llu components, %llu pieces in %u blocks, %llu flipped), %llu "
                "unconfident, %llu degenerate; %.2f s (%.2f M points/s), peak private memory %s",
                (unsigned long long)n.points, k, (unsigned long long)n.by_viewpoint,
                (unsigned long long)n.by_propagation, (unsigned long long)n.components,
                (unsigned long long)s.pieces, s.blocks, (unsigned long long)s.flipped_pieces,
                (unsigned long long)n.unconfident, (unsigned long long)n.degenerate, secs,
                secs > 0 ? double(n.points) / secs / 1e6 : 0.0,
                format_bytes(s.peak_private).c_str());
  return line;
}

}  // namespace specstream::normals
