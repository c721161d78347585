#include "specstream/blend/blend.hpp"

#include "stencil.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

namespace specstream::blend {
namespace {

// Gaussian kernel truncated at 3 sigma, normalised to sum 1.
void make_kernel(double sigma_cells, std::vector<float>& k) {
  const int r = std::max(1, static_cast<int>(std::ceil(3 * sigma_cells)));
  k.resize(2 * r + 1);
  double sum = 0;
  for (int i = -r; i <= r; ++i) {
    double v = sigma_cells > 1e-6 ? std::exp(-0.5 * (i * i) / (sigma_cells * sigma_cells))
                                  : (i == 0 ? 1.0 : 0.0);
    k[i + r] = static_cast<float>(v);
    sum += v;
  }
  for (auto& v : k) v = static_cast<float>(v / sum);
}

// Smooth 0 -> 1 ramp (C1) on t in [0, 1].
inline double smoothstep(double t) {
  t = std::clamp(t, 0.0, 1.0);
  return t * t * (3 - 2 * t);
}

// One patch's surface point and weight at the parameter values of world point q.
struct Contribution {
  Eigen::Vector3d position;
  Eigen::Vector3d normal;
  double weight;
};

// (A zero weight leaves position and normal unset: callers skip such contributions.)
inline Contribution evaluate(const PatchSurface& s, const Eigen::Vector3d& q) {
  const Eigen::Vector3d uvh = s.frame.to_local(q);
  Contribution c;
  c.weight = s.extended.contains(uvh.x(), uvh.y())
                 ? std::max(0.0, s.weight.sample(uvh.x(), uvh.y()))
                 : 0.0;
  if (c.weight <= 0) return c;
  double dhdu = 0, dhdv = 0;
  const double h = s.height.sample(uvh.x(), uvh.y(), &dhdu, &dhdv);
  c.position = s.frame.to_world(uvh.x(), uvh.y(), h);
  c.normal = s.frame.normal_to_world(dhdu, dhdv);
  return c;
}

}  // namespace

void BlendWeightBuilder::build(std::span<const Eigen::Vector2d> interior_uv,
                               const sda::Rect2& interior, const sda::Rect2& extended,
                               double overlap, double spacing, sda::GridSize min_size,
                               sda::HeightGrid& weight) {
  // Overlap width on each side; the grid resolves it with at least four cells.
  const double wu = std::max(overlap * interior.width(), 1e-12);
  const double wv = std::max(overlap * interior.height(), 1e-12);
  sda::GridSize size = min_size;
  size.nu = std::clamp(std::max(size.nu, static_cast<int>(std::ceil(extended.width() / (wu / 4)))),
                       2, 256);
  size.nv = std::clamp(std::max(size.nv, static_cast<int>(std::ceil(extended.height() / (wv / 4)))),
                       2, 256);
  weight.set_geometry(extended, size);
  const int nu = weight.nu, nv = weight.nv;
  mask_.assign(size_t(nu) * nv, 0.f);
  // Indicator of the patch's own region: every cell within one point spacing of an interior
  // sample (so the gaps between samples are filled, but the region keeps the patch's shape).
  const int ru = std::max(0, static_cast<int>(std::floor(spacing / weight.du)));
  const int rv = std::max(0, static_cast<int>(std::floor(spacing / weight.dv)));
  for (const Eigen::Vector2d& p : interior_uv) {
    const int ci = static_cast<int>(std::floor((p.x() - weight.u0) / weight.du));
    const int cj = static_cast<int>(std::floor((p.y() - weight.v0) / weight.dv));
    for (int j = std::max(0, cj - rv); j <= std::min(nv - 1, cj + rv); ++j)
      for (int i = std::max(0, ci - ru); i <= std::min(nu - 1, ci + ru); ++i)
        mask_[size_t(j) * nu + i] = 1.f;
  }
  // Separable Gaussian with sigma = half the overlap width: the weight is ~1/2 at the interior
  // border and has decayed to ~2% at the rim, where the taper takes it to exactly zero.
  make_kernel(0.5 * wu / weight.du, kernel_u_);
  make_kernel(0.5 * wv / weight.dv, kernel_v_);
  const int ku = static_cast<int>(kernel_u_.size() / 2),
            kv = static_cast<int>(kernel_v_.size() / 2);
  // Each output sums its taps in ascending order, as a plain per-cell loop would, but the loops
  // run tap by tap over whole rows (no bounds test inside, so they vectorise across cells).
  tmp_.resize(mask_.size());
  acc_.resize(size_t(nu));
  // The row pass filters a 0/1 mask, so a cell whose whole window is 0 sums to +0 and one
  // whose whole (unclipped) window is 1 sums to the kernel's taps in order, `full`: only the
  // cells near the region's edges, and those whose window the row's ends clip, are summed.
  // (Adding a zero tap leaves a sum unchanged, as no sum here can be -0: the same bits as
  // summing every tap of every cell.)
  double full = 0;
  for (const float k : kernel_u_) full += k * 1.f;
  // Every tap is a multiple of the smallest tap's unit in the last place, 2^(e - 23) for a
  // smallest tap in [2^e, 2^(e+1)); a sum of taps is then a whole multiple of it, and below
  // 2 it is exact in a double when 2^(e - 23) * 2^53 >= 2, i.e. e >= -29. Then every partial
  // sum of the row pass is exact, in whatever order it is taken.
  float smallest = kernel_u_.empty() ? 0.f : kernel_u_[0];
  for (const float k : kernel_u_) smallest = std::min(smallest, k);
  const bool exact_row_sums = prefix_sums_ && smallest >= 0x1p-29f && full < 2.0;
  if (exact_row_sums) {
    cumulative_.resize(kernel_u_.size() + 1);
    cumulative_[0] = 0.0;
    for (size_t t = 0; t < kernel_u_.size(); ++t)
      cumulative_[t + 1] = cumulative_[t] + double(kernel_u_[t]);
  }
  ones_.resize(size_t(nu) + 1);
  partial_.resize(size_t(nu));
  for (int j = 0; j < nv; ++j) {
    const float* row = mask_.data() + size_t(j) * nu;
    float* out = tmp_.data() + size_t(j) * nu;
    ones_[0] = 0;
    for (int i = 0; i < nu; ++i) ones_[i + 1] = ones_[i] + (row[i] != 0.f);
    if (ones_[nu] == 0) {
      std::fill(out, out + nu, 0.f);
      continue;
    }
    bool any_partial = false;
    for (int i = 0; i < nu; ++i) {
      const bool clipped = i < ku || i + ku >= nu;
      const uint32_t covered = clipped ? 0 : ones_[size_t(i + ku) + 1] - ones_[size_t(i - ku)];
      if (!clipped && covered == 0) {
        acc_[i] = 0.0;
        partial_[i] = 0;
      } else if (!clipped && covered == uint32_t(2 * ku + 1)) {
        acc_[i] = full;
        partial_[i] = 0;
      } else {
        acc_[i] = 0.0;
        partial_[i] = 1;
        any_partial = true;
      }
    }
    if (any_partial && exact_row_sums) {
      // A partial cell's sum is the sum of the taps over the covered cells in its window, and
      // every partial sum of taps is exact (see exact_row_sums), so it can be taken run by run
      // of covered cells, as differences of the kernel's prefix sums: the same value, hence
      // the same bits, as adding the taps one by one.
      runs_.clear();
      for (int i = 0; i < nu;) {
        if (row[i] == 0.f) {
          ++i;
          continue;
        }
        int e = i;
        while (e < nu && row[e] != 0.f) ++e;
        runs_.emplace_back(i, e);
        i = e;
      }
      size_t first = 0;  // the first run that ends after the window's start
      for (int i = 0; i < nu; ++i) {
        if (!partial_[i]) continue;
        const int w0 = i - ku, w1 = i + ku + 1;  // the window [w0, w1), before clipping
        while (first < runs_.size() && runs_[first].second <= w0) ++first;
        double sum = 0.0;
        for (size_t r = first; r < runs_.size() && runs_[r].first < w1; ++r) {
          const int s0 = std::max(runs_[r].first, w0), s1 = std::min(runs_[r].second, w1);
          sum += cumulative_[size_t(s1 - w0)] - cumulative_[size_t(s0 - w0)];
        }
        acc_[i] = sum;
      }
      any_partial = false;
    }
    // Each run of partial cells sums its taps in ascending order, tap by tap over the run (no
    // bounds test inside, so the loops vectorise across cells), as a plain per-cell loop would.
    for (int a = 0; any_partial && a < nu;) {
      if (!partial_[a]) {
        ++a;
        continue;
      }
      int b = a;
      while (b < nu && partial_[b]) ++b;
      for (int t = -ku; t <= ku; ++t) {
        const float k = kernel_u_[t + ku];
        const int lo = std::max(a, -t), hi = std::min(b, nu - t);
        for (int i = lo; i < hi; ++i) acc_[i] += k * row[i + t];
      }
      a = b;
    }
    for (int i = 0; i < nu; ++i) out[i] = static_cast<float>(acc_[i]);
  }
  for (int j = 0; j < nv; ++j) {
    std::fill(acc_.begin(), acc_.end(), 0.0);
    for (int t = std::max(-kv, -j); t <= std::min(kv, nv - 1 - j); ++t) {
      const float k = kernel_v_[t + kv];
      const float* row = tmp_.data() + size_t(j + t) * nu;
      for (int i = 0; i < nu; ++i) acc_[i] += k * row[i];
    }
    // Taper: zero at the rim of the extended box, one from half the overlap inwards.
    const double dv_rim = std::min(weight.node_v(j) - extended.v0, extended.v1 - weight.node_v(j));
    const double taper_v = smoothstep(dv_rim / (0.5 * wv));
    for (int i = 0; i < nu; ++i) {
      const double du_rim =
          std::min(weight.node_u(i) - extended.u0, extended.u1 - weight.node_u(i));
      const double taper = smoothstep(du_rim / (0.5 * wu)) * taper_v;
      weight.at(i, j) = static_cast<float>(acc_[i] * taper);
    }
  }
}

BlendedPoint blend_point(const Eigen::Vector3d& x, const PatchSurface& home,
                         std::span<const PatchSurface* const> others, const BlendParams& params) {
  const Eigen::Vector3d uvh = home.frame.to_local(x);
  const double u = uvh.x(), v = uvh.y();
  double dhdu = 0, dhdv = 0;
  const double h = home.height.sample(u, v, &dhdu, &dhdv);
  const Eigen::Vector3d q_home = home.frame.to_world(u, v, h);
  const Eigen::Vector3d n_home = home.frame.normal_to_world(dhdu, dhdv);
  // The home patch always contributes (its weight floored so an interior point is never lost).
  const double w_home = std::max(1e-6, home.weight.sample(u, v));

  BlendedPoint out;
  Eigen::Vector3d psum = w_home * q_home;
  Eigen::Vector3d nsum = w_home * n_home;
  double wsum = w_home;
  // Contributions are few (a handful of neighbours); keep them on the stack.
  constexpr int kMax = 32;
  Eigen::Vector3d normals[kMax];
  double weights[kMax];
  int count = 0;
  normals[count] = n_home;
  weights[count++] = w_home;
  for (const PatchSurface* o : others) {
    // The paper's parameter mapping: the home surface point is projected onto the other
    // patch's base plane and that patch is sampled there.
    Contribution c = evaluate(*o, q_home);
    if (c.weight <= 0) continue;
    if (c.normal.dot(n_home) < 0) c.normal = -c.normal;
    psum += c.weight * c.position;
    nsum += c.weight * c.normal;
    wsum += c.weight;
    if (count < kMax) {
      normals[count] = c.normal;
      weights[count++] = c.weight;
    }
  }
  out.patches = count;
  out.position = psum / wsum;
  out.normal = nsum.normalized();

  // Conservative check: a blended point far from the home surface, or normals that disagree
  // among the patches carrying real weight, mean the blend bent the surface there.
  bool refit = (out.position - q_home).norm() > params.refit_distance * home.spacing;
  // (The cosine is the same for every point of a run: computed once per angle.)
  thread_local double last_angle = std::numeric_limits<double>::quiet_NaN(), last_cos = 1;
  if (!(params.refit_angle_degrees == last_angle)) {
    last_angle = params.refit_angle_degrees;
    last_cos = std::cos(params.refit_angle_degrees * M_PI / 180.0);
  }
  const double cos_limit = last_cos;
  for (int k = 0; k < count && !refit; ++k)
    if (weights[k] > 0.05 * wsum && normals[k].dot(out.normal) < cos_limit) refit = true;
  if (refit && count > 1) {
    // Least-squares tangent plane of the blended surface from four blended samples around
    // (u, v): with a symmetric stencil the plane's normal is the cross product of the two
    // central differences.
    const double d = std::max(home.spacing, 1e-12);
    Eigen::Vector3d p[4];  // at (u + d, v), (u - d, v), (u, v + d), (u, v - d)
    detail::blended_stencil(home, others, u, v, d, p);
    Eigen::Vector3d n = (p[0] - p[1]).cross(p[2] - p[3]);
    if (n.squaredNorm() > 0) {
      n.normalize();
      if (n.dot(out.normal) < 0) n = -n;
      out.normal = n;
      out.refitted = true;
    }
  }
  return out;
}

}  // namespace specstream::blend
