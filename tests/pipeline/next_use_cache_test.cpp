// The filter's and the job resampler's surface cache (pipeline/engine_internal.hpp): what it
// returns is what make() made for that key; evicting by next use makes each value once where a
// cache of the same size evicting by last use makes many again; a value being made is waited
// for, not made twice (or, asked without waiting, skipped); a failed make reaches every waiter and
// can be retried. And the cover: the neighbours covering each interior point.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <future>
#include <list>
#include <memory>
#include <random>
#include <stdexcept>
#include <thread>
#include <unordered_map>
#include <vector>

#include "pipeline/engine_internal.hpp"

namespace {

using specstream::pipeline::detail::NextUseCache;

struct Value {
  uint32_t key = 0;
  std::vector<uint32_t> asked_by;
};
const std::vector<uint32_t>& asked_by(const Value& v) {
  return v.asked_by;
}
uint64_t one_unit(const Value&) {
  return 1;
}

// Patches on a side x side grid, numbered along the Z (Morton) curve, the order a BSP of a
// flat patch layout gives; neighbours are the 8 around each patch.
struct Grid {
  int side;
  std::vector<std::vector<uint32_t>> neighbours;  // by patch id, ascending
  explicit Grid(int s) : side(s), neighbours(size_t(s) * s) {
    auto morton = [](uint32_t x, uint32_t y) {
      uint32_t id = 0;
      for (int b = 0; b < 16; ++b)
        id |= ((x >> b) & 1u) << (2 * b) | ((y >> b) & 1u) << (2 * b + 1);
      return id;
    };
    for (int y = 0; y < s; ++y)
      for (int x = 0; x < s; ++x)
        for (int dy = -1; dy <= 1; ++dy)
          for (int dx = -1; dx <= 1; ++dx) {
            const int nx = x + dx, ny = y + dy;
            if ((dx || dy) && nx >= 0 && ny >= 0 && nx < s && ny < s)
              neighbours[morton(x, y)].push_back(morton(nx, ny));
          }
    for (auto& n : neighbours) std::sort(n.begin(), n.end());
  }
  std::vector<uint32_t> asked_by(uint32_t id) const {
    std::vector<uint32_t> a = neighbours[id];
    a.insert(std::lower_bound(a.begin(), a.end(), id), id);
    return a;
  }
};

// Every patch in order asks for itself and its neighbours; returns how many values were made.
uint64_t walk_next_use(const Grid& g, uint64_t capacity) {
  NextUseCache<Value> cache(capacity);
  for (uint32_t id = 0; id < g.neighbours.size(); ++id) {
    std::vector<uint32_t> want = g.asked_by(id);
    for (uint32_t k : want) {
      auto v = cache.get(
          k, id,
          [&] {
            return std::make_shared<const Value>(Value{k, g.asked_by(k)});
          },
          asked_by, one_unit);
      EXPECT_EQ(v->key, k);
    }
  }
  return cache.made();
}

// The same walk through a plain LRU cache of the same capacity, for comparison.
uint64_t walk_lru(const Grid& g, uint64_t capacity) {
  std::list<uint32_t> order;
  std::unordered_map<uint32_t, std::list<uint32_t>::iterator> where;
  uint64_t made = 0;
  for (uint32_t id = 0; id < g.neighbours.size(); ++id)
    for (uint32_t k : g.asked_by(id)) {
      auto it = where.find(k);
      if (it != where.end()) {
        order.splice(order.begin(), order, it->second);
        continue;
      }
      ++made;
      order.push_front(k);
      where[k] = order.begin();
      if (order.size() > capacity) {
        where.erase(order.back());
        order.pop_back();
      }
    }
  return made;
}

}  // namespace

TEST(NextUseCache, MakesEachSurfaceOnceWhereLruMakesManyAgain) {
  const Grid g(64);  // 4,096 patches
  // A capacity of 3 rows of the grid: more than the patches a Z-order walk keeps waiting (the
  // frontier of the curve), far fewer than the grid.
  const uint64_t capacity = 3 * 64;
  const uint64_t next_use = walk_next_use(g, capacity), lru = walk_lru(g, capacity);
  std::printf("[ metric ] 4,096 patches, capacity %llu: next use made %llu, LRU made %llu\n",
              (unsigned long long)capacity, (unsigned long long)next_use, (unsigned long long)lru);
  EXPECT_EQ(next_use, 4096u);
  EXPECT_GT(lru, 4096u * 11 / 10);
  // Far too small a cache still works (every value is returned right), only makes more.
  EXPECT_GE(walk_next_use(g, 4), 4096u);
}

TEST(NextUseCache, AValueBeingMadeIsWaitedForNotMadeTwice) {
  NextUseCache<Value> cache(100);
  std::atomic<int> makes{0};
  auto slow = [&] {
    ++makes;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    return std::make_shared<const Value>(Value{7, {7, 8}});
  };
  std::shared_ptr<const Value> a, b;
  std::thread t1([&] { a = cache.get(7, 7, slow, asked_by, one_unit); });
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  std::thread t2([&] { b = cache.get(7, 8, slow, asked_by, one_unit); });
  t1.join();
  t2.join();
  EXPECT_EQ(makes.load(), 1);
  EXPECT_EQ(a.get(), b.get());
  EXPECT_EQ(cache.made(), 1u);
}

// Without waiting, a value being made comes back null (and is not made a second time); one
// already made comes back as it is, and an absent one is made.
TEST(NextUseCache, AskingWithoutWaitingSkipsAValueBeingMade) {
  NextUseCache<Value> cache(100);
  std::atomic<int> makes{0};
  // The make of key 7 stays in progress until released, so the asks below find it being made
  // whatever the scheduling.
  std::promise<void> started, release;
  std::shared_future<void> released = release.get_future().share();
  auto held = [&] {
    ++makes;
    started.set_value();
    released.wait();
    return std::make_shared<const Value>(Value{7, {7, 8}});
  };
  auto quick = [&] {
    ++makes;
    return std::make_shared<const Value>(Value{9, {8, 9}});
  };
  std::shared_ptr<const Value> a;
  std::thread t1([&] { a = cache.get(7, 7, held, asked_by, one_unit); });
  started.get_future().wait();
  // (Asked from another thread, so that a call that did wait fails the test instead of
  // hanging it.)
  auto skipped = std::async(std::launch::async,
                            [&] { return cache.get(7, 8, held, asked_by, one_unit, false); });
  const bool returned = skipped.wait_for(std::chrono::seconds(10)) == std::future_status::ready;
  EXPECT_TRUE(returned) << "the ask without waiting waited for the value being made";
  const auto nine = cache.get(9, 8, quick, asked_by, one_unit, false);
  release.set_value();
  t1.join();
  EXPECT_EQ(skipped.get(), nullptr);
  ASSERT_NE(nine, nullptr);
  EXPECT_EQ(nine->key, 9u);
  const auto seven = cache.get(7, 8, held, asked_by, one_unit, false);
  EXPECT_EQ(seven.get(), a.get());
  EXPECT_EQ(makes.load(), 2);
  EXPECT_EQ(cache.made(), 2u);
}

TEST(NextUseCache, AFailedMakeReachesTheWaiterAndCanBeRetried) {
  NextUseCache<Value> cache(100);
  auto failing = [&]() -> std::shared_ptr<const Value> {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    throw std::runtime_error("record 3: checksum mismatch");
  };
  std::string e1, e2;
  std::thread t1([&] {
    try {
      cache.get(3, 3, failing, asked_by, one_unit);
    } catch (const std::exception& e) {
      e1 = e.what();
    }
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(20));
  std::thread t2([&] {
    try {
      cache.get(3, 4, failing, asked_by, one_unit);
    } catch (const std::exception& e) {
      e2 = e.what();
    }
  });
  t1.join();
  t2.join();
  EXPECT_EQ(e1, "record 3: checksum mismatch");
  EXPECT_EQ(e2, "record 3: checksum mismatch");
  auto v = cache.get(
      3, 4,
      [] {
        return std::make_shared<const Value>(Value{3, {3, 4}});
      },
      asked_by, one_unit);
  EXPECT_EQ(v->key, 3u);
}

// The covering neighbours of every interior point, from the cover, are exactly the neighbours
// whose overlap ids hold the point's store index, in ascending neighbour order, and each
// neighbour's points ascend: for ranges with gaps, ids inside and outside the ranges, and
// many neighbours.
TEST(BuildCover, GivesEveryNeighbourWhoseOverlapHoldsThePoint) {
  struct Neighbour {
    std::vector<uint64_t> overlap_ids;
  };
  struct Range {
    uint64_t begin;
    uint32_t count;
  };
  std::mt19937_64 rng(11);
  for (size_t n_neighbours : {0, 1, 7, 64, 65, 130}) {
    const std::vector<Range> ranges = {{100, 40}, {150, 1}, {400, 300}, {2000, 25}};
    std::vector<std::unique_ptr<Neighbour>> nbs;
    for (size_t q = 0; q < n_neighbours; ++q) {
      auto nb = std::make_unique<Neighbour>();
      for (uint64_t id = 0; id < 2100; ++id)
        if (rng() % 5 == 0) nb->overlap_ids.push_back(id);
      nbs.push_back(std::move(nb));
    }
    specstream::blend::Cover cover;
    specstream::pipeline::detail::build_cover(ranges, nbs, cover);
    ASSERT_EQ(cover.neighbours(), nbs.size());
    for (size_t q = 0; q < nbs.size(); ++q)
      ASSERT_TRUE(std::is_sorted(cover.of(q).begin(), cover.of(q).end())) << q;
    size_t k = 0, held = 0;
    for (const Range& r : ranges)
      for (uint64_t g = r.begin; g < r.begin + r.count; ++g, ++k) {
        std::vector<size_t> expected, got;
        for (size_t q = 0; q < nbs.size(); ++q)
          if (std::binary_search(nbs[q]->overlap_ids.begin(), nbs[q]->overlap_ids.end(), g))
            expected.push_back(q);
        for (size_t q = 0; q < nbs.size(); ++q)
          if (std::binary_search(cover.of(q).begin(), cover.of(q).end(), uint32_t(k)))
            got.push_back(q);
        ASSERT_EQ(got, expected) << "point " << g << " with " << n_neighbours << " neighbours";
        held += got.size();
      }
    if (n_neighbours > 0) {
      EXPECT_GT(held, 0u);
    }
  }
}
