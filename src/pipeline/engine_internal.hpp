// Pieces the engine's phases share: timing, the private-memory sampler, store range reads, the
// bounded next-use cache and the ordered flow-graph stream. Internal to the pipeline module.
#pragma once

#include <tbb/flow_graph.h>
#include <tbb/info.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <chrono>
#include <condition_variable>
#include <future>
#include <limits>
#include <memory>
#include <mutex>
#include <set>
#include <span>
#include <thread>
#include <unordered_map>
#include <vector>

#include "specstream/blend/blend.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/store/store.hpp"

namespace specstream::pipeline::detail {

using Clock = std::chrono::steady_clock;
inline double seconds_since(Clock::time_point t0) {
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

// Appends points [begin, begin + count) of a store to `out`, chunk by chunk (chunks are full
// but the last, so the chunk of point i is i / chunk_points).
inline void read_range(const store::StoreReader& s, uint64_t begin, uint64_t count,
                       std::vector<Point>& out) {
  if (count == 0) return;
  // One allocation of the exact size, not a doubling series of copies (each a fresh mapping
  // with its page faults, for blocks above the heap's mmap threshold).
  out.reserve(out.size() + count);
  const uint64_t per = s.chunk_points();
  uint64_t i = begin;
  const uint64_t end = begin + count;
  while (i < end) {
    auto chunk = s.chunk(i / per);
    const uint64_t first = chunk->first_point;
    const uint64_t stop = std::min<uint64_t>(end, first + chunk->points.size());
    out.insert(out.end(), chunk->points.begin() + (i - first),
               chunk->points.begin() + (stop - first));
    i = stop;
  }
}

// The points [begin, begin + count) of a store as spans into its decoded chunks, appended to
// `spans` (with the store index of each span's first point in `first`); the chunks are kept
// alive in `held` for as long as the spans are used.
inline void range_spans(const store::StoreReader& s, uint64_t begin, uint64_t count,
                        std::vector<std::shared_ptr<const store::DecodedChunk>>& held,
                        std::vector<std::span<const Point>>& spans, std::vector<uint64_t>& first) {
  const uint64_t per = s.chunk_points();
  uint64_t i = begin;
  const uint64_t end = begin + count;
  while (i < end) {
    auto chunk = s.chunk(i / per);
    const uint64_t f = chunk->first_point;
    const uint64_t stop = std::min<uint64_t>(end, f + chunk->points.size());
    spans.emplace_back(chunk->points.data() + (i - f), size_t(stop - i));
    first.push_back(i);
    held.push_back(std::move(chunk));
    i = stop;
  }
}

// The neighbours whose overlap holds each interior point of a patch (the patch's interior is
// `ranges`, ascending store index ranges; k counts its points across them): for neighbour q,
// the ascending k its overlap ids hold. Every neighbour's ascending ids are walked over the
// ranges once (each id is looked at once, or skipped by a binary search), instead of testing
// every neighbour at every point.
template <class Ranges, class Neighbours>
void build_cover(const Ranges& ranges, const Neighbours& nbs, blend::Cover& cover) {
  cover.clear();
  for (size_t q = 0; q < nbs.size(); ++q) {
    const auto& ids = nbs[q]->overlap_ids;
    auto it = ids.begin();
    uint64_t first = 0;  // the patch's index of the range's first point
    for (const auto& r : ranges) {
      it = std::lower_bound(it, ids.end(), r.begin);
      const uint64_t end = r.begin + r.count;
      for (; it != ids.end() && *it < end; ++it)
        cover.points.push_back(uint32_t(first + (*it - r.begin)));
      first += r.count;
    }
    cover.end_neighbour();
  }
}

// The patches that ask for a patch's surfaces, ascending: the patch and its neighbours (the
// `uses` of a NextUseCache entry), into `a` (whose capacity is reused).
inline void patch_and_neighbours(uint32_t id, const std::vector<uint32_t>& neighbours,
                                 std::vector<uint32_t>& a) {
  a.reserve(neighbours.size() + 1);
  a.assign(neighbours.begin(), neighbours.end());
  a.insert(std::lower_bound(a.begin(), a.end(), id), id);
}

// A free list of objects whose vectors keep their capacity from one use to the next (at most
// `keep` are held): take() gives a held one (as it was given back) or a new one.
template <class T>
class Recycler {
 public:
  explicit Recycler(size_t keep) : keep_(keep) {}
  T take() {
    std::lock_guard lock(mutex_);
    if (free_.empty()) return T{};
    T v = std::move(free_.back());
    free_.pop_back();
    return v;
  }
  void give(T&& v) {
    std::lock_guard lock(mutex_);
    if (free_.size() < keep_) free_.push_back(std::move(v));
  }

 private:
  size_t keep_;
  std::mutex mutex_;
  std::vector<T> free_;
};

// A bounded cache of shared values keyed by patch id that evicts by next use (Belady's rule)
// rather than by last use. Patches ask for values in ascending id order, a few in flight at
// once, and each value arrives with the ascending ids of the patches that will ask for it
// (itself and its neighbours), so the cache knows when each value is wanted next: when it is
// over capacity it drops the value wanted latest, and first of all one nobody wants again. In
// BSP order a patch's neighbours across a high split come much later than it; LRU drops those
// surfaces just before they are wanted, this keeps them. A value one thread is making is waited
// for by another instead of made twice. What is cached changes what is computed, never a result.
template <class Value>
class NextUseCache {
 public:
  using Ptr = std::shared_ptr<const Value>;
  explicit NextUseCache(uint64_t capacity) : capacity_(capacity) {}

  // `now`: the id of the patch asking. make() -> Ptr; uses_of(value) -> the ascending ids of the
  // patches that ask for it; size_of(value) -> its bytes. With `wait` false, a value another
  // thread is making is not waited for: null is returned (the caller asks again later).
  template <class Make, class Uses, class Size>
  Ptr get(uint32_t key, uint32_t now, Make&& make, Uses&& uses_of, Size&& size_of,
          bool wait = true) {
    std::unique_lock lock(mutex_);
    auto it = map_.find(key);
    if (it != map_.end()) {
      Entry& e = it->second;
      if (!e.value) {  // being made by another thread
        if (!wait) return nullptr;
        std::shared_future<Ptr> f = e.pending;
        lock.unlock();
        return f.get();
      }
      reschedule(key, e, now);
      return e.value;
    }
    std::promise<Ptr> promise;
    {
      Entry& e = map_[key];
      e.pending = promise.get_future().share();
    }
    lock.unlock();
    Ptr v;
    try {
      v = make();
    } catch (...) {
      lock.lock();
      map_.erase(key);
      promise.set_exception(std::current_exception());
      throw;
    }
    const uint64_t bytes = size_of(*v);
    const auto& uses = uses_of(*v);
    lock.lock();
    ++made_;
    Entry& e = map_[key];
    e.value = v;
    e.pending = {};
    e.bytes = bytes;
    e.uses = std::span<const uint32_t>(uses.data(), uses.size());
    e.next = next_use(e.uses, now);
    by_next_.insert({e.next, key});
    bytes_ += bytes;
    promise.set_value(v);
    evict(now);
    return v;
  }
  uint64_t made() const {
    std::lock_guard lock(mutex_);
    return made_;
  }

 private:
  static constexpr uint32_t kNever = std::numeric_limits<uint32_t>::max();
  struct Entry {
    Ptr value;  // null while being made
    std::shared_future<Ptr> pending;
    uint64_t bytes = 0;
    uint32_t next = kNever;          // the next patch after `now` that asks for it
    std::span<const uint32_t> uses;  // into *value, which the entry keeps alive
  };
  static uint32_t next_use(std::span<const uint32_t> uses, uint32_t now) {
    auto u = std::upper_bound(uses.begin(), uses.end(), now);
    return u == uses.end() ? kNever : *u;
  }
  void reschedule(uint32_t key, Entry& e, uint32_t now) {
    const uint32_t next = next_use(e.uses, now);
    if (next == e.next) return;
    by_next_.erase({e.next, key});
    e.next = next;
    by_next_.insert({next, key});
  }
  void evict(uint32_t now) {
    // A value whose predicted asker has long gone by without asking (a neighbour list that
    // is not symmetric): schedule it by its next use after now. (A few ids of slack: the
    // patches in flight ask out of order.)
    constexpr uint32_t kSlack = 64;
    while (!by_next_.empty() && by_next_.begin()->first + kSlack < now) {
      const uint32_t key = by_next_.begin()->second;
      reschedule(key, map_.at(key), now);
    }
    while (bytes_ > capacity_ && by_next_.size() > 1) {
      const auto last = std::prev(by_next_.end());
      const uint32_t victim = last->second;
      by_next_.erase(last);
      auto vit = map_.find(victim);
      bytes_ -= vit->second.bytes;
      map_.erase(vit);
    }
  }
  uint64_t capacity_;
  mutable std::mutex mutex_;
  std::unordered_map<uint32_t, Entry> map_;
  std::set<std::pair<uint32_t, uint32_t>> by_next_;  // (next use, key) of the values made
  uint64_t bytes_ = 0;
  uint64_t made_ = 0;
};

inline int worker_threads() {
  return tbb::this_task_arena::max_concurrency();
}

// Runs make(id) for ids first..count-1 in a flow graph (at most `in_flight` at once) and hands
// the results to consume(result) serially in id order. An exception in either cancels the
// graph and is rethrown here.
template <class Result, class Make, class Consume>
void ordered_stream(uint32_t first, uint32_t count, uint32_t in_flight, Make&& make,
                    Consume&& consume) {
  using namespace tbb::flow;
  using Msg = std::shared_ptr<Result>;
  if (first >= count) return;
  graph g;
  uint32_t next = first;
  input_node<uint32_t> source(g, [&](tbb::flow_control& fc) -> uint32_t {
    if (next >= count) {
      fc.stop();
      return 0;
    }
    return next++;
  });
  limiter_node<uint32_t> limiter(g, std::max<uint32_t>(1, in_flight));
  function_node<uint32_t, Msg> work(g, unlimited, [&](uint32_t id) { return make(id); });
  sequencer_node<Msg> order(g, [first](const Msg& m) { return size_t(m->id - first); });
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

}  // namespace specstream::pipeline::detail
