#include "specstream/resample/resample.hpp"

#include <algorithm>
#include <cmath>

namespace specstream::resample {
namespace {

inline uint64_t mix64(uint64_t z) {
  z += 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

// Uniform in [0, 1) from a hash of (patch, cell): the per-cell dither. A pure function of the
// ids, so the count of a cell never depends on the order cells or patches are visited in.
inline double cell_dither(uint32_t patch, int i, int j) {
  const uint64_t h = mix64(mix64((uint64_t(patch) << 32) ^ uint32_t(i)) ^ (uint64_t(uint32_t(j)) << 7));
  return double(h >> 11) * 0x1.0p-53;
}

class SplitMix {
 public:
  explicit SplitMix(uint64_t seed) : s_(seed) {}
  double uniform() {
    s_ += 0x9E3779B97F4A7C15ull;
    uint64_t z = s_;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return double((z ^ (z >> 31)) >> 11) * 0x1.0p-53;
  }

 private:
  uint64_t s_;
};

inline double torus_d2(double ax, double ay, double bx, double by) {
  double dx = std::abs(ax - bx), dy = std::abs(ay - by);
  dx = std::min(dx, 1.0 - dx);
  dy = std::min(dy, 1.0 - dy);
  return dx * dx + dy * dy;
}

}  // namespace

// ---- Rate choice ----------------------------------------------------------------------------

int SpectrumProfile::bin_of(double f) const {
  if (!(f > 0)) return 0;
  return std::max(1, static_cast<int>(std::ceil(f / bin_width)));
}

SpectrumProfile profile_spectrum(const spectral::Spectrum& s) {
  SpectrumProfile p;
  p.nodes = std::max(1.0, double(s.grid_nu) * s.grid_nv);
  if (s.nu < 1 || s.nv < 1 || s.c.size() != s.coeff_count()) {
    p.bin_width = 1;
    p.energy.assign(1, 0.0);
    p.tail.assign(1, 0.0);
    return p;
  }
  p.bin_width = 0.5 * std::min(1.0 / (s.nu * s.du), 1.0 / (s.nv * s.dv));
  const int hu = s.half_nu();
  double fmax = 0;
  for (int l = 0; l < s.nv; ++l) fmax = std::max(fmax, s.freq(hu - 1, l));
  for (int k = 0; k < hu; ++k) fmax = std::max(fmax, s.freq(k, s.nv / 2));
  p.energy.assign(p.bin_of(fmax) + 2, 0.0);
  // Parseval normalisation of parseval_energy(): energies are sums of squares over the grid.
  const double norm = 1.0 / (double(s.nu) * s.nv * s.copies());
  for (int l = 0; l < s.nv; ++l)
    for (int k = 0; k < hu; ++k) {
      const int b = std::min<int>(p.bin_of(s.freq(k, l)), int(p.energy.size()) - 1);
      p.energy[b] += s.multiplicity(k) * double(std::norm(s.at(k, l))) * norm;
    }
  const size_t nb = p.energy.size();
  p.tail.assign(nb, 0.0);
  for (size_t b = nb - 1; b-- > 0;) p.tail[b] = p.tail[b + 1] + p.energy[b + 1];
  p.signal = p.tail[0];
  return p;
}

PatchRate choose_rate(const SpectrumProfile& profile, double surface_spacing,
                      const RateParams& params, double sda_floor) {
  PatchRate r;
  r.signal = profile.signal;
  const int last = int(profile.energy.size()) - 1;
  const double s = std::max(surface_spacing, 1e-300);
  const double max_iv = params.max_interval > 0 ? params.max_interval * s
                                                : std::numeric_limits<double>::infinity();
  int b = last;
  if (params.factor > 0) {
    r.interval = std::min(s / std::sqrt(params.factor), max_iv);
    // Anti-aliasing: keep only what the new interval resolves, |f| <= 1/(2 interval).
    const double fc = 0.5 / r.interval;
    b = std::min(last, static_cast<int>(std::floor(fc / profile.bin_width)));
  } else {
    const double budget = params.max_error > 0 ? params.max_error * params.max_error * profile.nodes
                                               : std::numeric_limits<double>::infinity();
    const double need = params.keep_power > 0 ? params.keep_power * profile.signal : 0;
    const double floor_energy = sda_floor * sda_floor * profile.nodes;
    for (b = 0; b < last; ++b) {
      const double tail = profile.tail[b];
      const bool error_ok = tail <= budget;
      const bool power_ok = params.keep_power <= 0 || profile.signal - tail >= need * (1 - 1e-12) ||
                            tail <= floor_energy;
      if (error_ok && power_ok) break;
    }
    const double fc = b * profile.bin_width;
    r.interval = fc > 0 ? 0.5 / fc : std::numeric_limits<double>::infinity();
    r.interval = std::clamp(r.interval, std::max(0.0, params.min_interval) * s, max_iv);
  }
  if (b >= last) {
    r.cutoff_bin = -1;
    r.error = 0;
    r.kept = profile.signal;
  } else {
    r.cutoff_bin = b;
    r.cutoff = b * profile.bin_width;
    r.error = std::sqrt(profile.tail[b] / profile.nodes);
    r.kept = profile.signal - profile.tail[b];
  }
  return r;
}

void band_limit(spectral::Spectrum& s, const SpectrumProfile& profile, int cutoff_bin) {
  if (cutoff_bin < 0) return;
  const int hu = s.half_nu();
  for (int l = 0; l < s.nv; ++l)
    for (int k = 0; k < hu; ++k)
      if (profile.bin_of(s.freq(k, l)) > cutoff_bin) s.at(k, l) = 0;
}

// ---- Sample patterns ------------------------------------------------------------------------

SamplePattern::SamplePattern(size_t count, uint64_t seed, int candidates) {
  points_.reserve(count);
  SplitMix rng(seed);
  // Bucket grid on the torus for nearest-point queries, regrown as points are added so it
  // holds ~2 points per bucket: a query then visits a few buckets whatever the count.
  int g = 1;
  std::vector<std::vector<uint32_t>> buckets(1);
  auto bucket_of = [&](double x, double y) {
    const int ci = std::min(g - 1, int(x * g)), cj = std::min(g - 1, int(y * g));
    return size_t(cj) * g + ci;
  };
  auto nearest_d2 = [&](double x, double y) {
    const int ci = std::min(g - 1, int(x * g)), cj = std::min(g - 1, int(y * g));
    double best = 2.0;
    for (int r = 0; r <= g / 2 + 1; ++r) {
      for (int dj = -r; dj <= r; ++dj)
        for (int di = -r; di <= r; di += (std::abs(dj) == r || r == 0) ? 1 : 2 * r) {
          const int bi = ((ci + di) % g + g) % g, bj = ((cj + dj) % g + g) % g;
          for (uint32_t k : buckets[size_t(bj) * g + bi])
            best = std::min(best, torus_d2(x, y, points_[k][0], points_[k][1]));
          if (r == 0) break;
        }
      // Everything in rings > r is at least r buckets away.
      const double reach = double(r) / g;
      if (best <= reach * reach) break;
    }
    return best;
  };
  for (size_t i = 0; i < count; ++i) {
    if (i >= size_t(2) * g * g && g < 1024) {
      g = std::max(1, static_cast<int>(std::sqrt(double(i) / 2)));
      buckets.assign(size_t(g) * g, {});
      for (uint32_t k = 0; k < points_.size(); ++k)
        buckets[bucket_of(points_[k][0], points_[k][1])].push_back(k);
    }
    // Best candidate: of `candidates` uniform candidates, the one farthest from all points so
    // far, i.e. in one of the largest remaining gaps.
    double bx = 0, by = 0, bd = -1;
    const size_t m = size_t(candidates) + i;
    for (size_t c = 0; c < m; ++c) {
      const double x = rng.uniform(), y = rng.uniform();
      const double d = points_.empty() ? 2.0 : nearest_d2(x, y);
      if (d > bd) bd = d, bx = x, by = y;
    }
    buckets[bucket_of(bx, by)].push_back(uint32_t(points_.size()));
    points_.push_back({float(bx), float(by)});
  }
}

const SamplePattern& SamplePattern::standard() {
  static const SamplePattern pattern(1024, 0x5eed5a3b1e5ull);
  return pattern;
}

double SamplePattern::min_distance(size_t n) const {
  n = std::min(n, points_.size());
  double best = 2.0;
  for (size_t a = 0; a < n; ++a)
    for (size_t b = a + 1; b < n; ++b)
      best = std::min(best, torus_d2(points_[a][0], points_[a][1], points_[b][0], points_[b][1]));
  return std::sqrt(best);
}

// ---- Buckets --------------------------------------------------------------------------------

int PointBuckets::cell_of(double x, double x0, int n) const {
  const double c = std::floor((x - x0) / cell_);
  if (!(c >= 0)) return 0;  // also NaN
  return c >= n - 1 ? n - 1 : static_cast<int>(c);
}

void PointBuckets::build(std::span<const Eigen::Vector3d> uvh,
                         std::span<const Eigen::Vector3d> normals, const sda::Rect2& box,
                         double cell) {
  cell_ = std::max(cell, 1e-300);
  u0_ = box.u0;
  v0_ = box.v0;
  nu_ = std::clamp(static_cast<int>(std::ceil(box.width() / cell_)), 1, 4096);
  nv_ = std::clamp(static_cast<int>(std::ceil(box.height() / cell_)), 1, 4096);
  // Very thin or huge boxes: never more cells than the cap.
  cell_ = std::max(cell_, std::max(box.width() / nu_, box.height() / nv_));
  offsets_.assign(size_t(nu_) * nv_ + 1, 0);
  for (const auto& p : uvh)
    ++offsets_[size_t(cell_of(p.y(), v0_, nv_)) * nu_ + cell_of(p.x(), u0_, nu_) + 1];
  for (size_t c = 0; c + 1 < offsets_.size(); ++c) offsets_[c + 1] += offsets_[c];
  ids_.resize(uvh.size());
  uvh_.resize(uvh.size());
  normals_.resize(normals.size() == uvh.size() ? uvh.size() : 0);
  std::vector<uint32_t> fill(offsets_.begin(), offsets_.end() - 1);
  for (size_t k = 0; k < uvh.size(); ++k) {
    const size_t c = size_t(cell_of(uvh[k].y(), v0_, nv_)) * nu_ + cell_of(uvh[k].x(), u0_, nu_);
    uvh_[fill[c]] = Eigen::Vector3f(float(uvh[k].x() - u0_), float(uvh[k].y() - v0_), float(uvh[k].z()));
    if (!normals_.empty()) normals_[fill[c]] = normals[k].cast<float>();
    ids_[fill[c]++] = uint32_t(k);
  }
}

bool PointBuckets::near_data(double u, double v, double h, double radius,
                             double plane_tolerance) const {
  if (nu_ == 0) return false;
  // Outside the box by more than a cell: no.
  if (u < u0_ - cell_ || v < v0_ - cell_ || u > u0_ + (nu_ + 1) * cell_ ||
      v > v0_ + (nv_ + 1) * cell_)
    return false;
  const int ci = static_cast<int>(std::floor((u - u0_) / cell_));
  const int cj = static_cast<int>(std::floor((v - v0_) / cell_));
  const double qu = u - u0_, qv = v - v0_, r2 = radius * radius;
  const int reach = std::max(1, static_cast<int>(std::ceil(radius / cell_)));
  // Over the points within `radius`: their count and the mean and spread of the site's signed
  // distance to their tangent planes. Noise scatters the distances around zero; a site off the
  // surface (an extrapolated fold) shifts their mean.
  size_t count = 0;
  double sum = 0, sum2 = 0;
  for (int j = std::max(0, cj - reach); j <= std::min(nv_ - 1, cj + reach); ++j)
    for (int i = std::max(0, ci - reach); i <= std::min(nu_ - 1, ci + reach); ++i) {
      const size_t c = size_t(j) * nu_ + i;
      for (uint32_t k = offsets_[c]; k < offsets_[c + 1]; ++k) {
        const double du = uvh_[k].x() - qu, dv = uvh_[k].y() - qv, dh = uvh_[k].z() - h;
        if (du * du + dv * dv + dh * dh > r2) continue;
        if (normals_.empty()) return true;
        const Eigen::Vector3f& n = normals_[k];
        const double d = du * n.x() + dv * n.y() + dh * n.z();
        ++count;
        sum += d;
        sum2 += d * d;
      }
    }
  if (count == 0) return false;
  const double mean = sum / count;
  const double var = std::max(0.0, sum2 / count - mean * mean);
  return std::abs(mean) <= plane_tolerance + 3 * std::sqrt(var / count);
}

uint32_t PointBuckets::nearest(double u, double v, double h, double h_tolerance) const {
  if (ids_.empty()) return UINT32_MAX;
  const int ci = cell_of(u, u0_, nu_), cj = cell_of(v, v0_, nv_);
  const double qu = u - u0_, qv = v - v0_;
  // Two searches in one: the nearest within the height tolerance, and the nearest of all.
  double best[2] = {std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity()};
  uint32_t best_id[2] = {UINT32_MAX, UINT32_MAX};
  const int rmax = std::max(nu_, nv_);
  for (int r = 0; r <= rmax; ++r) {
    for (int j = cj - r; j <= cj + r; ++j) {
      if (j < 0 || j >= nv_) continue;
      const bool edge_row = (j == cj - r || j == cj + r);
      for (int i = ci - r; i <= ci + r; i += (edge_row || r == 0) ? 1 : 2 * r) {
        if (i < 0 || i >= nu_) continue;
        const size_t c = size_t(j) * nu_ + i;
        for (uint32_t k = offsets_[c]; k < offsets_[c + 1]; ++k) {
          const double du = uvh_[k].x() - qu, dv = uvh_[k].y() - qv;
          const double d = du * du + dv * dv;
          const uint32_t id = ids_[k];
          for (int t = 0; t < 2; ++t) {
            if (t == 0 && !(std::abs(uvh_[k].z() - h) <= h_tolerance)) continue;
            if (d < best[t] || (d == best[t] && id < best_id[t])) best[t] = d, best_id[t] = id;
          }
        }
      }
    }
    // Points in rings beyond r are at least r cells from the query's cell.
    const double reach = r * cell_;
    if (best_id[0] != UINT32_MAX && best[0] <= reach * reach) break;
    if (r >= 3 && best_id[1] != UINT32_MAX && best[1] <= reach * reach && best_id[0] == UINT32_MAX)
      break;  // nothing in tolerance close by: settle for the nearest of all
  }
  return best_id[0] != UINT32_MAX ? best_id[0] : best_id[1];
}

// ---- Placement ------------------------------------------------------------------------------

SiteCover evaluate_cover(const PatchSampling& ctx, double u, double v,
                         std::span<uint8_t> covering) {
  const blend::PatchSurface& g = *ctx.geometry;
  SiteCover c;
  double hu = 0, hv = 0;
  const double h = g.height.sample(u, v, &hu, &hv);
  c.position = g.frame.to_world(u, v, h);
  c.normal = g.frame.normal_to_world(hu, hv);
  c.area_factor = std::sqrt(1 + hu * hu + hv * hv);
  // A patch is valid where its surface is within its (widened) normal cone, as its overlap
  // points are: beyond, its height field is an extrapolation steeper than any of its samples.
  // It claims only where it is within its own cone (plus a margin): a fold its points do not
  // reach belongs to the patch whose points are there.
  const double cos_axis = c.normal.dot(g.frame.axis_n);
  const bool home_valid = cos_axis >= ctx.cos_overlap;
  c.home_weight = home_valid && g.extended.contains(u, v) ? std::max(0.0, g.weight.sample(u, v))
                                                          : 0.0;
  double wsum = c.home_weight, dsum = c.home_weight * ctx.density;
  bool claimed = c.home_weight >= ctx.min_claim_weight && c.home_weight > 0 &&
                 cos_axis >= ctx.cos_claim;
  for (size_t k = 0; k < ctx.neighbours.size(); ++k) {
    const NeighbourRate& nb = ctx.neighbours[k];
    const blend::PatchSurface& o = *nb.geometry;
    const Eigen::Vector3d l = o.frame.to_local(c.position);
    if (!o.extended.contains(l.x(), l.y())) continue;
    double ou = 0, ov = 0;
    const double oh = o.height.sample(l.x(), l.y(), &ou, &ov);
    // Covering: the neighbour's surface passes through the site (not another sheet projecting
    // onto the same parameters), is valid there, and faces the same way as the home surface.
    if (!(std::abs(oh - l.z()) <= ctx.surface_tolerance)) continue;
    const Eigen::Vector3d on = o.frame.normal_to_world(ou, ov);
    if (on.dot(o.frame.axis_n) < ctx.cos_overlap || on.dot(c.normal) <= 0) continue;
    const double w = o.weight.sample(l.x(), l.y());
    if (!(w > 0)) continue;
    if (size_t(c.count) < covering.size()) covering[c.count++] = uint8_t(k);
    wsum += w;
    dsum += w * nb.density;
    if (w > c.home_weight || (w == c.home_weight && nb.id < ctx.id)) claimed = false;
  }
  c.density = wsum > 0 ? dsum / wsum : ctx.density;
  c.claimed = claimed;
  return c;
}

double blended_density_at(const PatchSampling& ctx, const Eigen::Vector3d& world) {
  const Eigen::Vector3d l = ctx.geometry->frame.to_local(world);
  return evaluate_cover(ctx, l.x(), l.y(), {}).density;
}

double claimed_area(const PatchSampling& ctx, uint64_t points) {
  const blend::PatchSurface& g = *ctx.geometry;
  const double h = std::max(g.spacing, 1e-300);
  const int nu = std::clamp(static_cast<int>(std::ceil(g.extended.width() / h)), 1, 8192);
  const int nv = std::clamp(static_cast<int>(std::ceil(g.extended.height() / h)), 1, 8192);
  const double hu = g.extended.width() / nu, hv = g.extended.height() / nv;
  double area = 0;
  for (int j = 0; j < nv; ++j)
    for (int i = 0; i < nu; ++i) {
      const double u = g.extended.u0 + (i + 0.5) * hu, v = g.extended.v0 + (j + 0.5) * hv;
      const SiteCover c = evaluate_cover(ctx, u, v, {});
      if (c.claimed && site_supported(ctx, c)) area += c.area_factor;
    }
  area *= hu * hv;
  const double fallback = g.spacing * g.spacing * double(points);
  if (!(area > 0.05 * fallback)) area = fallback;
  return area;
}

double search_error_bound(const std::function<double(double)>& estimate,
                          const std::function<uint64_t(double)>& count, double target,
                          double diagonal, double tolerance, int max_passes, uint32_t* passes,
                          uint64_t* count_out) {
  const double diag = std::max(diagonal, 1e-300);
  // Bisection of the estimate on log(bound) for a bound whose estimate is `want`.
  auto solve = [&](double want, double lo, double hi) {
    for (int it = 0; it < 60 && hi / lo > 1 + 1e-9; ++it) {
      const double mid = std::sqrt(lo * hi);
      (estimate(mid) > want ? lo : hi) = mid;
    }
    return std::sqrt(lo * hi);
  };
  const double e_min = diag * 1e-10, e_max = diag;
  double e = solve(target, e_min, e_max);
  // Real counts from here: the count is c(e) ~ k(e) * estimate(e) with k slowly varying, so
  // each pass re-solves the estimate for target / k, inside a bracket that every pass tightens
  // (the count falls as the bound grows).
  double lo = e_min, hi = e_max;  // count(lo) >= target >= count(hi), as far as measured
  double best_e = e, best_gap = 1e300;
  uint64_t best_count = 0;
  uint32_t n_passes = 0;
  for (int pass = 0; pass < max_passes; ++pass) {
    const uint64_t c = count(e);
    ++n_passes;
    const double gap = std::abs(double(c) - target) / target;
    if (gap < best_gap) best_gap = gap, best_e = e, best_count = c;
    if (gap <= tolerance) break;
    (double(c) > target ? lo : hi) = e;
    const double k = c > 0 ? double(c) / std::max(1.0, estimate(e)) : 0.5;
    double next = solve(target / std::max(k, 1e-6), e_min, e_max);
    // Stay strictly inside the bracket; fall back to its geometric middle.
    if (!(next > lo && next < hi) || next == e) next = std::sqrt(lo * hi);
    if (hi / lo < 1 + 1e-12) break;
    e = next;
  }
  if (passes) *passes = n_passes;
  if (count_out) *count_out = best_count;
  return best_e;
}

bool site_supported(const PatchSampling& ctx, const SiteCover& c) {
  if (!ctx.buckets) return true;
  const Eigen::Vector3d l = ctx.geometry->frame.to_local(c.position);
  return ctx.buckets->near_data(l.x(), l.y(), l.z(), ctx.surface_tolerance, ctx.plane_tolerance);
}

namespace {

// Shared walk of place_samples and count_samples: calls keep(u, v) for every kept site.
template <class Keep>
void walk_sites(const PatchSampling& ctx, const SamplePattern& pattern, Keep&& keep) {
  const blend::PatchSurface& g = *ctx.geometry;
  const sda::Rect2& ext = g.extended;
  if (!(ctx.interval > 0) || !std::isfinite(ctx.interval) || !(ext.width() > 0) ||
      !(ext.height() > 0))
    return;
  const double cell = 2 * ctx.interval;
  const int ncu = std::max(1, static_cast<int>(std::ceil(ext.width() / cell)));
  const int ncv = std::max(1, static_cast<int>(std::ceil(ext.height() / cell)));
  const double area = cell * cell;
  for (int j = 0; j < ncv; ++j)
    for (int i = 0; i < ncu; ++i) {
      const double cu = ext.u0 + i * cell, cv = ext.v0 + j * cell;
      // Area-weighted expected count: rate x surface area over the cell, at 2 x 2 points.
      double sum = 0;
      for (int t = 0; t < 4; ++t) {
        const double u = cu + (0.25 + 0.5 * (t & 1)) * cell, v = cv + (0.25 + 0.5 * (t >> 1)) * cell;
        const SiteCover c = evaluate_cover(ctx, u, v, {});
        sum += c.density * c.area_factor;
      }
      const double n = area * sum / 4;
      if (!(n > 0)) continue;
      const double fl = std::floor(n);
      size_t m = size_t(std::min(fl, double(pattern.size()))) + (cell_dither(ctx.id, i, j) < n - fl);
      m = std::min(m, pattern.size());
      for (size_t k = 0; k < m; ++k) {
        const double u = cu + pattern[k][0] * cell, v = cv + pattern[k][1] * cell;
        if (!ext.contains(u, v)) continue;
        const SiteCover c = evaluate_cover(ctx, u, v, {});
        if (!c.claimed) continue;
        if (!site_supported(ctx, c)) continue;
        keep(u, v);
      }
    }
}

}  // namespace

void place_samples(const PatchSampling& ctx, const SamplePattern& pattern,
                   std::vector<Site>& out) {
  walk_sites(ctx, pattern, [&](double u, double v) { out.push_back({u, v}); });
}

uint64_t count_samples(const PatchSampling& ctx, const SamplePattern& pattern) {
  uint64_t n = 0;
  walk_sites(ctx, pattern, [&](double, double) { ++n; });
  return n;
}

// ---- Evaluation -----------------------------------------------------------------------------

uint64_t evaluate_samples(const PatchSampling& ctx, std::span<const Site> sites,
                          std::span<const Point> points, std::span<const uint32_t> patch_points,
                          const blend::BlendParams& blend, std::vector<Point>& out) {
  constexpr size_t kMaxCover = 64;
  uint8_t covering[kMaxCover];
  const blend::PatchSurface* others[kMaxCover];
  uint64_t refitted = 0;
  const blend::PatchSurface& home = ctx.filtered ? *ctx.filtered : *ctx.geometry;
  for (const Site& s : sites) {
    const SiteCover c = evaluate_cover(ctx, s.u, s.v, std::span<uint8_t>(covering, kMaxCover));
    size_t k = 0;
    for (int t = 0; t < c.count; ++t) {
      const NeighbourRate& nb = ctx.neighbours[covering[t]];
      others[k++] = nb.filtered ? nb.filtered : nb.geometry;
    }
    const Eigen::Vector3d x = home.frame.to_world(s.u, s.v, 0.0);
    const blend::BlendedPoint b = blend::blend_point(
        x, home, std::span<const blend::PatchSurface* const>(others, k), blend);
    refitted += b.refitted;
    Point q{};
    for (int a = 0; a < 3; ++a) {
      q.p[a] = b.position[a];
      q.n[a] = static_cast<float>(b.normal[a]);
    }
    const double h = ctx.geometry->frame.to_local(c.position).z();
    const uint32_t near =
        ctx.buckets ? ctx.buckets->nearest(s.u, s.v, h, ctx.surface_tolerance) : UINT32_MAX;
    if (near != UINT32_MAX) {
      const Point& o = points[patch_points[near]];
      // Keep the input's orientation convention and carry its attributes.
      if (b.normal.x() * o.n[0] + b.normal.y() * o.n[1] + b.normal.z() * o.n[2] < 0)
        for (int a = 0; a < 3; ++a) q.n[a] = -q.n[a];
      q.intensity = o.intensity;
      for (int a = 0; a < 3; ++a) q.rgb[a] = o.rgb[a];
    }
    out.push_back(q);
  }
  return refitted;
}

}  // namespace specstream::resample
