// The histograms of the out-of-core BSP build's streamed splits.
//
// A node's median is found from a histogram of its coordinates along its axis: 256 bins of a
// monotone bin function over [a, b], each with its count and the least and greatest value in
// it, so that the bin where the cumulative count passes the median's rank is an interval of
// keys holding exactly that count. A split pass gathers three histograms for each child (its
// axis is the longest of its box, known only after the pass), counts alone (CountHistogram);
// with_bin_ends then gives the child's histogram along its axis the ends of each bin's
// pre-image under the bin function, which serve the median interval as the occurring least
// and greatest values do.
#pragma once

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace specstream::bsp::detail {

constexpr uint32_t kBins = 256;

// Histogram of values in [a, b] with a monotone bin function (so the k-th smallest value lies
// in the bin where the cumulative count passes k) and the exact min/max value per bin (so a
// refinement can restart on an interval whose ends are values that occur). A bin's count, min
// and max sit side by side, so that one add touches one cache line, not three.
template <class T>
struct Histogram {
  struct Bin {
    uint64_t count;
    T mn, mx;
  };
  T a{}, b{};
  double scale = 0;
  std::vector<Bin> bins;

  // The bin function's range, without bins (CountHistogram's is this one).
  void set_range(T lo, T hi) {
    a = lo;
    b = hi;
    scale = hi > lo ? double(kBins) / double(hi - lo) : 0.0;
  }
  void reset(T lo, T hi) {
    set_range(lo, hi);
    bins.assign(kBins, Bin{0, std::numeric_limits<T>::max(), std::numeric_limits<T>::lowest()});
  }
  uint32_t bin(T v) const {
    if (!(v > a)) return 0;
    if (v >= b) return kBins - 1;
    // v > a, so t >= 0; an infinite scale (tiny range) saturates to the last bin.
    const double t = double(v - a) * scale;
    return t >= double(kBins - 1) ? kBins - 1 : uint32_t(t);
  }
  void add(T v) {
    Bin& x = bins[bin(v)];
    ++x.count;
    x.mn = std::min(x.mn, v);
    x.mx = std::max(x.mx, v);
  }
  static uint64_t bytes() { return kBins * sizeof(Bin); }
};
static_assert(sizeof(Histogram<double>::Bin) == sizeof(uint64_t) + 2 * sizeof(double));

// Counts alone, with Histogram<double>'s bin function. With many nodes per pass a worker's
// histograms outgrow the caches; a bin of 8 bytes instead of 24 keeps three times as many of
// them there.
struct CountHistogram {
  Histogram<double> map;  // its a, b and scale give the bin function; its bins stay empty
  std::vector<uint64_t> counts;
  void reset(double lo, double hi) {
    map.set_range(lo, hi);
    counts.assign(kBins, 0);
  }
  void add(double v) { ++counts[map.bin(v)]; }
};

template <class T>
void merge_hist(Histogram<T>& into, const Histogram<T>& h) {
  for (uint32_t i = 0; i < kBins; ++i) {
    auto& x = into.bins[i];
    const auto& y = h.bins[i];
    x.count += y.count;
    x.mn = std::min(x.mn, y.mn);
    x.mx = std::max(x.mx, y.mx);
  }
}
inline void merge_hist(CountHistogram& into, const CountHistogram& h) {
  for (uint32_t i = 0; i < kBins; ++i) into.counts[i] += h.counts[i];
}

// A total order of the doubles as integers (-0 and +0 the same), and back.
inline int64_t ordered(double x) {
  const auto i = std::bit_cast<int64_t>(x);
  return i >= 0 ? i : std::numeric_limits<int64_t>::min() - i;
}
inline double from_ordered(int64_t i) {
  return std::bit_cast<double>(i >= 0 ? i : std::numeric_limits<int64_t>::min() - i);
}

// h as a Histogram<double> whose bins' min and max are the ends of each bin's pre-image under
// the bin function, clipped to [lo, hi] (the node's exact extent along the axis): the values
// of [lo, hi] in [min, max] are exactly those that land in the bin. (The bin function is
// monotone, so a pre-image is an interval; its lower end is found by bisection over the doubles
// of [a, b], outside which every value lands in the first or the last bin.)
inline Histogram<double> with_bin_ends(const CountHistogram& h, double lo, double hi) {
  constexpr double kInf = std::numeric_limits<double>::infinity();
  Histogram<double> out;
  out.a = h.map.a;
  out.b = h.map.b;
  out.scale = h.map.scale;
  out.bins.resize(kBins);
  // first[j]: the least double landing in bin j or above (+inf: none does).
  std::vector<double> first(kBins + 1, kInf);
  first[0] = -kInf;
  const int64_t ia = ordered(h.map.a), ib = ordered(h.map.b);
  for (uint32_t j = 1; j < kBins; ++j) {
    if (ia >= ib || h.map.bin(h.map.b) < j) continue;
    int64_t l = ia, r = ib;  // bin(l) < j <= bin(r)  (bin(a) = 0)
    // (r - l may exceed INT64_MAX when the range straddles zero: the difference is unsigned.)
    while (uint64_t(r) - uint64_t(l) > 1) {
      const int64_t m = int64_t(uint64_t(l) + (uint64_t(r) - uint64_t(l)) / 2);
      (h.map.bin(from_ordered(m)) >= j ? r : l) = m;
    }
    first[j] = from_ordered(r);
  }
  for (uint32_t j = 0; j < kBins; ++j) {
    const double end = first[j + 1] == kInf ? kInf : std::nextafter(first[j + 1], -kInf);
    out.bins[j] = {h.counts[j], std::max(first[j], lo), std::min(end, hi)};
  }
  return out;
}

}  // namespace specstream::bsp::detail
