#include "specstream/pipeline/engine.hpp"

#include <tbb/enumerable_thread_specific.h>
#include <tbb/flow_graph.h>
#include <tbb/global_control.h>
#include <tbb/info.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <filesystem>
#include <list>
#include <mutex>
#include <nlohmann/json.hpp>
#include <thread>
#include <unordered_map>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/layout/patch_records.hpp"
#include "specstream/pipeline/patch_stages.hpp"
#include "specstream/store/store.hpp"

namespace specstream::pipeline {
namespace fs = std::filesystem;
namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Samples RssAnon (private memory, not mapped file pages) every few milliseconds and keeps the
// largest value: the figure the memory budget is about.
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
  uint64_t peak() const { return peak_.load(); }

 private:
  void run() {
    std::unique_lock lock(mutex_);
    while (!done_) {
      const uint64_t now = read_memory_use().rss_anon;
      if (now > peak_.load()) peak_.store(now);
      cv_.wait_for(lock, std::chrono::milliseconds(5));
    }
    const uint64_t now = read_memory_use().rss_anon;
    if (now > peak_.load()) peak_.store(now);
  }
  std::mutex mutex_;
  std::condition_variable cv_;
  bool done_ = false;
  std::atomic<uint64_t> peak_{0};
  std::thread thread_;
};

std::string job_file(const std::string& job, const char* name) { return (fs::path(job) / name).string(); }

// Reads points [begin, begin + count) of a store into `out` (appending), chunk by chunk.
void read_range(const store::StoreReader& s, uint64_t begin, uint64_t count, std::vector<Point>& out) {
  if (count == 0) return;
  const uint64_t per = s.chunk_points();
  uint64_t i = begin;
  const uint64_t end = begin + count;
  while (i < end) {
    const uint64_t c = i / per;
    auto chunk = s.chunk(c);
    const uint64_t first = chunk->first_point;
    const uint64_t stop = std::min<uint64_t>(end, first + chunk->points.size());
    out.insert(out.end(), chunk->points.begin() + (i - first), chunk->points.begin() + (stop - first));
    i = stop;
  }
}

uint64_t dir_bytes(const std::string& dir) {
  uint64_t total = 0;
  std::error_code ec;
  for (auto& e : fs::recursive_directory_iterator(dir, ec))
    if (e.is_regular_file(ec)) total += e.file_size(ec);
  return total;
}

struct PatchSummary {
  uint64_t begin = 0;
  uint32_t count = 0;
  uint32_t block = 0;
  Box3 box;
  double spacing = 0;
  geom::NormalCone cone;
  std::vector<uint32_t> neighbours;
};

bool boxes_touch(const Box3& a, const Box3& b, double tol) {
  for (int k = 0; k < 3; ++k)
    if (a.lo[k] > b.hi[k] + tol || b.lo[k] > a.hi[k] + tol) return false;
  return true;
}

// Record -> the fields of a PreparedPatch the per-patch stages need.
PreparedPatch prepared_from(const layout::PatchRecord& r) {
  PreparedPatch p;
  p.frame = r.frame;
  p.interior = r.interior;
  p.extended = r.extended;
  p.spacing = r.spacing;
  p.sda_rms = r.sda_rms;
  p.overlap_points = static_cast<uint32_t>(r.overlap_ids.size());
  return p;
}

nlohmann::json layout_params_json(const EngineParams& p) {
  nlohmann::ordered_json j;
  j["format"] = "specstream-job-layout";
  j["version"] = 1;
  j["block_points"] = p.block_points;
  j["leaf_min"] = p.spectral.layout.leaf_min;
  j["leaf_max"] = p.spectral.layout.leaf_max;
  j["max_aperture"] = p.spectral.layout.max_aperture;
  j["max_patch_points"] = p.spectral.layout.max_patch_points;
  j["max_patch_extent"] = p.spectral.layout.max_patch_extent;
  j["overlap"] = p.spectral.overlap;
  j["overlap_cone_widen"] = p.spectral.overlap_cone_widen;
  j["kappa"] = p.spectral.kappa;
  j["boundary"] = spectral::boundary_name(p.spectral.boundary);
  return j;
}

// A bounded LRU cache of shared values keyed by patch id; values are made outside the lock
// (two threads may make the same one: the results are identical, one is kept).
template <class Value>
class LruCache {
 public:
  explicit LruCache(uint64_t capacity) : capacity_(capacity) {}
  template <class Make, class Size>
  std::shared_ptr<const Value> get(uint32_t key, Make&& make, Size&& size_of) {
    {
      std::lock_guard lock(mutex_);
      auto it = map_.find(key);
      if (it != map_.end()) {
        order_.splice(order_.begin(), order_, it->second.where);
        return it->second.value;
      }
    }
    std::shared_ptr<const Value> v = make();
    const uint64_t bytes = size_of(*v);
    std::lock_guard lock(mutex_);
    ++made_;
    auto it = map_.find(key);
    if (it != map_.end()) return it->second.value;
    order_.push_front(key);
    map_.emplace(key, Entry{v, bytes, order_.begin()});
    bytes_ += bytes;
    while (bytes_ > capacity_ && order_.size() > 1) {
      const uint32_t victim = order_.back();
      order_.pop_back();
      auto vit = map_.find(victim);
      bytes_ -= vit->second.bytes;
      map_.erase(vit);
    }
    return v;
  }
  uint64_t made() const {
    std::lock_guard lock(mutex_);
    return made_;
  }

 private:
  struct Entry {
    std::shared_ptr<const Value> value;
    uint64_t bytes;
    std::list<uint32_t>::iterator where;
  };
  uint64_t capacity_;
  mutable std::mutex mutex_;
  std::list<uint32_t> order_;
  std::unordered_map<uint32_t, Entry> map_;
  uint64_t bytes_ = 0;
  uint64_t made_ = 0;
};

int worker_threads() { return tbb::this_task_arena::max_concurrency(); }

// Runs make(id) for ids 0..count-1 in a flow graph (at most `in_flight` at once) and hands
// the results to consume(result) serially in id order.
template <class Result, class Make, class Consume>
void ordered_stream(uint32_t count, uint32_t in_flight, Make&& make, Consume&& consume) {
  using namespace tbb::flow;
  using Msg = std::shared_ptr<Result>;
  graph g;
  uint32_t next = 0;
  input_node<uint32_t> source(g, [&](tbb::flow_control& fc) -> uint32_t {
    if (next >= count) {
      fc.stop();
      return 0;
    }
    return next++;
  });
  limiter_node<uint32_t> limiter(g, std::max<uint32_t>(1, in_flight));
  function_node<uint32_t, Msg> work(g, unlimited, [&](uint32_t id) { return make(id); });
  sequencer_node<Msg> order(g, [](const Msg& m) { return size_t(m->id); });
  function_node<Msg, continue_msg> sink(g, serial, [&](const Msg& m) {
    consume(*m);
    return continue_msg();
  });
  make_edge(source, limiter);
  make_edge(limiter, work);
  make_edge(work, order);
  make_edge(order, sink);
  make_edge(sink, limiter.decrementer());
  source.activate();
  g.wait_for_all();  // rethrows the first exception a body threw, after cancelling the graph
}

}  // namespace

MemoryPlan plan_memory(uint64_t budget, int threads) {
  MemoryPlan m;
  m.chunk_cache = budget / 8;
  m.surface_cache = budget / 8;
  m.bsp_buffers = budget / 3;
  // A patch in flight holds its points and its neighbours' candidate points (about 4 MiB for
  // 4,000-point patches with a dozen neighbours); keep the pipeline full but inside a quarter
  // of the budget.
  const uint64_t per_patch = 4ull << 20;
  m.in_flight = static_cast<uint32_t>(std::clamp<uint64_t>(budget / 4 / per_patch, 2,
                                                           uint64_t(4 * std::max(1, threads))));
  return m;
}

bool is_job(const std::string& dir) {
  return fs::exists(job_file(dir, "layout.json")) && fs::exists(job_file(dir, "patches.rec"));
}

LayoutReport layout_job(const std::string& input_store, const std::string& job_dir,
                        const EngineParams& params) {
  const auto t_start = Clock::now();
  PeakSampler sampler;
  LayoutReport report;
  const MemoryPlan plan = plan_memory(params.memory, worker_threads());
  fileio::make_dirs(job_dir);
  const std::string tmp = job_file(job_dir, "tmp");
  fs::remove_all(tmp);
  fileio::make_dirs(tmp);
  const std::string bsp_store = job_file(job_dir, "bsp.store");
  const std::string points_store = job_file(job_dir, "points.store");
  const std::string records_path = job_file(job_dir, "patches.rec");
  fs::remove(job_file(job_dir, "layout.json"));

  // 1. Out-of-core BSP into fixed-size blocks.
  auto t0 = Clock::now();
  bsp::BlockTree tree;
  {
    store::ReaderOptions ro;
    ro.cache_bytes = std::min<uint64_t>(plan.chunk_cache, 64ull << 20);
    store::StoreReader input(input_store, ro);
    if (!(input.attributes() & kAttrNormal))
      throw Error(input_store + ": the points have no normals; spectral processing needs a "
                  "normal per point");
    if (input.count() == 0) throw Error(input_store + ": the store holds no points");
    bsp::BlockParams bp;
    bp.block_points = params.block_points;
    fs::remove_all(bsp_store);
    tree = bsp::build_blocks(input, bsp_store, bp,
                             std::max(plan.bsp_buffers, bsp::min_memory_bytes(input, bp)), tmp);
  }
  bsp::write_block_tree(tree, job_file(job_dir, "blocks.bin"));
  report.seconds_bsp = seconds_since(t0);
  report.peak_private_bsp = sampler.peak();
  report.points = tree.points;
  report.blocks = tree.block_count();

  // 2. Layout inside each block, points rewritten patch by patch.
  std::vector<PatchSummary> patches;
  std::vector<uint32_t> block_first_patch;
  double spacing_sum = 0;
  uint64_t spacing_n = 0;
  {
    // Blocks are read sequentially: two decoded chunks are all the cache this pass needs.
    store::ReaderOptions ro;
    ro.cache_bytes = std::min<uint64_t>(plan.chunk_cache, 2 * 65536 * sizeof(Point) + 4096);
    // (bsp.store keeps the default 65,536-point chunks: it is read once, in order.)
    store::StoreReader bsp_points(bsp_store, ro);
    fs::remove_all(points_store);
    store::WriterOptions wo;
    wo.store_id = bsp_points.store_id() ^ 0x5bd1e9955bd1e995ull;
    wo.batch_chunks = 1;  // compression runs behind the layout; a deeper queue only costs memory
    // Small chunks: patches read a few thousand points at random places, and every decoded
    // chunk a patch in flight holds counts against the budget whether the cache kept it or not.
    wo.chunk_points = 16384;
    store::StoreWriter writer(points_store, bsp_points.attributes(), wo);
    std::vector<Point> block, ordered;
    uint64_t written = 0;
    for (uint32_t b = 0; b < tree.block_count(); ++b) {
      const bsp::BlockNode& node = tree.block_node(b);
      block.clear();
      read_range(bsp_points, node.begin, node.count(), block);
      layout::PatchLayout lay = layout::build_layout(block, params.spectral.layout);
      report.seconds_clustering += lay.stats.seconds_clustering;
      report.seconds_merging += lay.stats.seconds_merging + lay.stats.seconds_neighbours;
      for (const auto& leaf : lay.leaves) {
        spacing_sum += leaf.spacing;
        ++spacing_n;
      }
      block_first_patch.push_back(static_cast<uint32_t>(patches.size()));
      const uint32_t base = static_cast<uint32_t>(patches.size());
      for (const layout::Patch& p : lay.patches) {
        ordered.clear();
        for (uint32_t i : p.points) ordered.push_back(block[i]);
        writer.append(ordered.data(), ordered.size());
        PatchSummary s;
        s.begin = written;
        s.count = static_cast<uint32_t>(p.points.size());
        s.block = b;
        s.box = p.box;
        s.cone = p.cone;
        for (uint32_t nb : p.neighbours) s.neighbours.push_back(base + nb);
        written += p.points.size();
        patches.push_back(std::move(s));
      }
    }
    block_first_patch.push_back(static_cast<uint32_t>(patches.size()));
    writer.commit();
  }
  fs::remove_all(bsp_store);  // points.store holds the same points in the final order
  report.patches = static_cast<uint32_t>(patches.size());
  report.peak_private_clustering = sampler.peak();

  // 3. Neighbours across block borders: patches of adjacent blocks whose boxes, grown by two
  //    point spacings, touch.
  t0 = Clock::now();
  const double spacing = spacing_n ? spacing_sum / spacing_n : 0.0;
  const double tol = 2.0 * spacing;
  for (auto [a, b] : tree.adjacent_blocks(tol)) {
    for (uint32_t i = block_first_patch[a]; i < block_first_patch[a + 1]; ++i)
      for (uint32_t j = block_first_patch[b]; j < block_first_patch[b + 1]; ++j)
        if (boxes_touch(patches[i].box, patches[j].box, tol)) {
          patches[i].neighbours.push_back(j);
          patches[j].neighbours.push_back(i);
          ++report.cross_block_pairs;
        }
  }
  for (auto& p : patches) {
    std::sort(p.neighbours.begin(), p.neighbours.end());
    p.neighbours.erase(std::unique(p.neighbours.begin(), p.neighbours.end()), p.neighbours.end());
  }
  report.seconds_neighbours = seconds_since(t0);

  // 4. Patch records: SDA and blending function per patch, in a flow graph, written in order.
  t0 = Clock::now();
  {
    store::ReaderOptions ro;
    ro.cache_bytes = plan.chunk_cache;
    store::StoreReader pts(points_store, ro);
    layout::PatchRecordWriter writer(records_path, pts.store_id());
    tbb::enumerable_thread_specific<PatchScratch> scratch;
    struct Made {
      uint32_t id = 0;
      layout::PatchRecord record;
    };
    std::atomic<uint64_t> overlap_total{0};
    ordered_stream<Made>(
        report.patches, plan.in_flight,
        [&](uint32_t id) {
          auto m = std::make_shared<Made>();
          m->id = id;
          const PatchSummary& s = patches[id];
          std::vector<Point> interior, candidates;
          std::vector<uint64_t> candidate_ids;
          read_range(pts, s.begin, s.count, interior);
          for (uint32_t nb : s.neighbours) {
            const size_t before = candidates.size();
            read_range(pts, patches[nb].begin, patches[nb].count, candidates);
            for (size_t k = before; k < candidates.size(); ++k)
              candidate_ids.push_back(patches[nb].begin + (k - before));
          }
          PreparedPatch prep;
          std::vector<uint32_t> picked;
          layout::PatchRecord& r = m->record;
          PatchScratch& sc = scratch.local();
          fit_patch(interior, s.cone, candidates, params.spectral, sc, prep, r.grid, picked);
          build_blend_weights(interior, prep, params.spectral, {r.grid.nu, r.grid.nv}, sc, r.weight);
          r.id = id;
          r.frame = prep.frame;
          r.interior = prep.interior;
          r.extended = prep.extended;
          r.spacing = prep.spacing;
          r.cone = s.cone;
          r.sda_rms = prep.sda_rms;
          r.interior_ranges = {{s.begin, s.count}};
          r.overlap_ids.reserve(picked.size());
          for (uint32_t k : picked) r.overlap_ids.push_back(candidate_ids[k]);
          r.neighbours = s.neighbours;
          overlap_total += picked.size();
          return m;
        },
        [&](const Made& m) { writer.append(m.record); });
    writer.commit();
    report.overlap_points = overlap_total.load();
  }
  report.seconds_records = seconds_since(t0);

  const std::string text = layout_params_json(params).dump(2) + "\n";
  fileio::AtomicFile lj(job_file(job_dir, "layout.json"));
  lj.write(text.data(), text.size());
  lj.commit();
  fs::remove_all(tmp);
  report.peak_private = sampler.stop();
  report.disk_bytes = dir_bytes(job_dir);
  report.seconds_total = seconds_since(t_start);
  return report;
}

FilterReport filter_job(const std::string& job_dir, const std::string& output,
                        const spectral::FilterChain& chain, const EngineParams& params,
                        bool ascii) {
  const auto t_start = Clock::now();
  PeakSampler sampler;
  if (!is_job(job_dir))
    throw Error("'" + job_dir + "' is not a laid-out job directory (run `specstream layout` first)");
  const MemoryPlan plan = plan_memory(params.memory, worker_threads());
  layout::PatchRecordReader records(job_file(job_dir, "patches.rec"));
  store::ReaderOptions ro;
  ro.cache_bytes = plan.chunk_cache;
  store::StoreReader pts(job_file(job_dir, "points.store"), ro);
  if (records.file_id() != pts.store_id())
    throw Error(job_dir + ": patches.rec does not belong to points.store (different ids)");

  // A patch's filtered surface, with the ids of the points its overlap took in.
  struct Surface {
    blend::PatchSurface surface;
    std::vector<uint64_t> overlap_ids;
  };
  LruCache<Surface> surfaces(plan.surface_cache);
  auto make_surface = [&](uint32_t id) {
    auto s = std::make_shared<Surface>();
    layout::PatchRecord r;
    records.read(id, r);
    thread_local spectral::Spectrum spectrum;
    spectral::FftEngine::instance().forward(r.grid, spectrum, params.spectral.boundary);
    filtered_surface(prepared_from(r), spectrum, r.weight, chain, s->surface);
    s->overlap_ids = std::move(r.overlap_ids);
    return std::shared_ptr<const Surface>(std::move(s));
  };
  auto surface_bytes = [](const Surface& s) {
    return sizeof(Surface) + 4 * (s.surface.height.h.capacity() + s.surface.weight.h.capacity()) +
           8 * s.overlap_ids.capacity();
  };

  io::WriteOptions wo;
  wo.ascii = ascii;
  wo.attributes = pts.attributes();
  auto writer = io::create_point_writer(output, wo, pts.count());
  struct Out {
    uint32_t id = 0;
    std::vector<Point> points;
    uint64_t refits = 0;
  };
  FilterReport report;
  report.points = pts.count();
  report.patches = records.count();
  ordered_stream<Out>(
      records.count(), plan.in_flight,
      [&](uint32_t id) {
        auto out = std::make_shared<Out>();
        out->id = id;
        auto home = surfaces.get(id, [&] { return make_surface(id); }, surface_bytes);
        layout::PatchRecord r;
        records.read(id, r);  // for the interior range and the neighbour list
        std::vector<std::shared_ptr<const Surface>> nbs;
        nbs.reserve(r.neighbours.size());
        for (uint32_t nb : r.neighbours)
          nbs.push_back(surfaces.get(nb, [&] { return make_surface(nb); }, surface_bytes));
        for (const auto& range : r.interior_ranges) read_range(pts, range.begin, range.count, out->points);
        // Walk each neighbour's (ascending) overlap ids alongside the (ascending) interior ids.
        std::vector<size_t> cursor(nbs.size(), 0);
        std::vector<const blend::PatchSurface*> others;
        size_t k = 0;
        for (const auto& range : r.interior_ranges)
          for (uint64_t g = range.begin; g < range.begin + range.count; ++g, ++k) {
            others.clear();
            for (size_t q = 0; q < nbs.size(); ++q) {
              const auto& ids = nbs[q]->overlap_ids;
              size_t& c = cursor[q];
              while (c < ids.size() && ids[c] < g) ++c;
              if (c < ids.size() && ids[c] == g) others.push_back(&nbs[q]->surface);
            }
            Point& p = out->points[k];
            const Eigen::Vector3d x(p.p[0], p.p[1], p.p[2]);
            const Eigen::Vector3d n0(p.n[0], p.n[1], p.n[2]);
            blend::BlendedPoint b = blend::blend_point(x, home->surface, others, params.spectral.blend);
            const double sign = b.normal.dot(n0) < 0 ? -1.0 : 1.0;
            for (int a = 0; a < 3; ++a) {
              p.p[a] = b.position[a];
              p.n[a] = static_cast<float>(sign * b.normal[a]);
            }
            out->refits += b.refitted;
          }
        return out;
      },
      [&](const Out& o) {
        writer->write(o.points.data(), o.points.size());
        report.refitted_normals += o.refits;
      });
  writer->commit();
  report.surfaces_computed = surfaces.made();
  report.peak_private = sampler.stop();
  report.seconds = seconds_since(t_start);
  return report;
}

}  // namespace specstream::pipeline
