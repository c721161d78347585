// Height grid sampling and the splat / pull / push scattered data approximation.
#include "specstream/sda/sda.hpp"

#include <algorithm>
#include <cmath>

namespace specstream::sda {

void HeightGrid::set_geometry(const Rect2& box, GridSize size) {
  nu = std::max(1, size.nu);
  nv = std::max(1, size.nv);
  set_cells(box.u0, box.v0, box.width() > 0 ? box.width() / nu : 1.0,
            box.height() > 0 ? box.height() / nv : 1.0);
  h.assign(size_t(nu) * size_t(nv), 0.0f);
}

// The pull filter: a coarse cell I (cell-centred, covering fine cells 2I and 2I+1) gathers fine
// cells 2I-1 .. 2I+2 with the linear B-spline (tent) weights at their distances 1.5, 0.5, 0.5,
// 1.5 fine cells from its centre: 1/4, 3/4, 3/4, 1/4 — the 4x4 tent of cell-centred halving.
// Its weights sum to 2 per axis, so coarse weights accumulate the evidence of the fine cells
// (and are clamped to 1 before they are used again), as in push-pull image reconstruction.
static constexpr double kPullTap[4] = {0.25, 0.75, 0.75, 0.25};

void SdaSolver::fit(std::span<const Eigen::Vector3d> uvh, HeightGrid& grid) {
  const int nu = std::max(1, grid.nu), nv = std::max(1, grid.nv);
  grid.nu = nu;
  grid.nv = nv;
  grid.h.assign(size_t(nu) * nv, 0.0f);

  // Level sizes: halve (rounding up) until 1 x 1.
  int count = 1;
  for (int a = nu, b = nv; a > 1 || b > 1; a = (a + 1) / 2, b = (b + 1) / 2) ++count;
  if (int(levels_.size()) < count) levels_.resize(count);
  {
    int a = nu, b = nv;
    for (int r = 0; r < count; ++r) {
      levels_[r].nu = a;
      levels_[r].nv = b;
      a = (a + 1) / 2;
      b = (b + 1) / 2;
    }
  }

  // Splat: each sample spreads over its 4 surrounding nodes with tent (bilinear) weights.
  Level& L0 = levels_[0];
  L0.w.assign(size_t(nu) * nv, 0.0);
  L0.wh.assign(size_t(nu) * nv, 0.0);
  size_t used = 0;
  for (const auto& s : uvh) {
    if (!s.allFinite()) continue;
    int i, j;
    double fx, fy;
    HeightGrid::locate(s.x(), grid.u0, grid.inv_du, nu, i, fx);
    HeightGrid::locate(s.y(), grid.v0, grid.inv_dv, nv, j, fy);
    const int i1 = std::min(i + 1, nu - 1), j1 = std::min(j + 1, nv - 1);
    const double h = s.z();
    const double w00 = (1 - fx) * (1 - fy), w10 = fx * (1 - fy), w01 = (1 - fx) * fy,
                 w11 = fx * fy;
    const size_t k00 = size_t(j) * nu + i, k10 = size_t(j) * nu + i1, k01 = size_t(j1) * nu + i,
                 k11 = size_t(j1) * nu + i1;
    L0.w[k00] += w00;
    L0.wh[k00] += w00 * h;
    L0.w[k10] += w10;
    L0.wh[k10] += w10 * h;
    L0.w[k01] += w01;
    L0.wh[k01] += w01 * h;
    L0.w[k11] += w11;
    L0.wh[k11] += w11 * h;
    ++used;
  }
  if (used == 0) {
    levels_used_ = 1;
    return;  // nothing known: the flat base plane
  }
  // From here on `wh` holds the normalised height (valid where w > 0).
  auto normalise_and_has_holes = [](Level& L) {
    bool holes = false;
    for (size_t k = 0; k < L.w.size(); ++k) {
      if (L.w[k] > 0)
        L.wh[k] /= L.w[k];
      else
        holes = true;
    }
    return holes;
  };
  bool holes = normalise_and_has_holes(L0);

  // Pull: build coarser levels until one has no holes (the 1 x 1 level never has, since some
  // sample has weight somewhere).
  int top = 0;
  while (holes && top + 1 < count) {
    const Level& F = levels_[top];
    Level& C = levels_[top + 1];
    C.w.assign(size_t(C.nu) * C.nv, 0.0);
    C.wh.assign(size_t(C.nu) * C.nv, 0.0);
    for (int J = 0; J < C.nv; ++J) {
      const bool rows_inside = J >= 1 && 2 * J + 2 < F.nv;
      for (int I = 0; I < C.nu; ++I) {
        double w = 0, wh = 0;
        if (rows_inside && I >= 1 && 2 * I + 2 + 6 < F.nu) {
          // Four interior cells at once, each summing its taps in the order of the one-cell
          // loop below (the same bits): the four sums are independent chains of additions, so
          // they overlap in the pipeline where one cell's 16 dependent additions cannot.
          const double* fw0 = F.w.data() + size_t(2 * J - 1) * F.nu + (2 * I - 1);
          const double* fh0 = F.wh.data() + size_t(2 * J - 1) * F.nu + (2 * I - 1);
          double w4[4] = {0, 0, 0, 0}, wh4[4] = {0, 0, 0, 0};
          for (int b = 0; b < 4; ++b) {
            const double* fw = fw0 + size_t(b) * F.nu;
            const double* fh = fh0 + size_t(b) * F.nu;
            for (int a = 0; a < 4; ++a) {
              for (int q = 0; q < 4; ++q) {
                const double t = kPullTap[a] * kPullTap[b] * std::min(fw[2 * q + a], 1.0);
                w4[q] += t;
                wh4[q] += t * fh[2 * q + a];
              }
            }
          }
          for (int q = 0; q < 4; ++q) {
            C.w[size_t(J) * C.nu + I + q] = w4[q];
            C.wh[size_t(J) * C.nu + I + q] = wh4[q];
          }
          I += 3;
          continue;
        }
        if (rows_inside && I >= 1 && 2 * I + 2 < F.nu) {
          // Every tap is a node, and no tap needs the hole test: a hole (w == 0, wh == +-0)
          // adds a zero to both sums, which leaves them unchanged (neither can be -0, as both
          // start at +0), so this is the loop below without its branches, and the same bits.
          // (The hole test's mispredictions were most of the pull's time.)
          const double* fw0 = F.w.data() + size_t(2 * J - 1) * F.nu + (2 * I - 1);
          const double* fh0 = F.wh.data() + size_t(2 * J - 1) * F.nu + (2 * I - 1);
          for (int b = 0; b < 4; ++b) {
            const double* fw = fw0 + size_t(b) * F.nu;
            const double* fh = fh0 + size_t(b) * F.nu;
            for (int a = 0; a < 4; ++a) {
              const double t = kPullTap[a] * kPullTap[b] * std::min(fw[a], 1.0);
              w += t;
              wh += t * fh[a];
            }
          }
        } else {
          for (int b = 0; b < 4; ++b) {
            const int j = 2 * J - 1 + b;
            if (j < 0 || j >= F.nv) continue;
            for (int a = 0; a < 4; ++a) {
              const int i = 2 * I - 1 + a;
              if (i < 0 || i >= F.nu) continue;
              const size_t k = size_t(j) * F.nu + i;
              const double fw = std::min(F.w[k], 1.0);
              if (fw <= 0) continue;
              const double t = kPullTap[a] * kPullTap[b] * fw;
              w += t;
              wh += t * F.wh[k];
            }
          }
        }
        C.w[size_t(J) * C.nu + I] = w;
        C.wh[size_t(J) * C.nu + I] = wh;
      }
    }
    ++top;
    holes = normalise_and_has_holes(C);
  }
  levels_used_ = top + 1;

  // Push: from the top (complete) level down, each finer cell keeps its own estimate with
  // weight min(w, 1) and takes the rest from the bilinear interpolation of the coarser level.
  for (int r = top - 1; r >= 0; --r) {
    Level& F = levels_[r];
    const Level& C = levels_[r + 1];
    push_i0_.resize(size_t(F.nu));
    push_i1_.resize(size_t(F.nu));
    push_fx_.resize(size_t(F.nu));
    for (int i = 0; i < F.nu; ++i) {
      const double cx = std::clamp((i + 0.5) * 0.5 - 0.5, 0.0, double(C.nu - 1));
      const int I0 = std::min(int(cx), std::max(C.nu - 2, 0));
      push_i0_[i] = I0;
      push_i1_[i] = std::min(I0 + 1, C.nu - 1);
      push_fx_[i] = cx - I0;
    }
    for (int j = 0; j < F.nv; ++j) {
      // Fine node j sits at coarse continuous index (j + 0.5) / 2 - 0.5.
      const double cy = std::clamp((j + 0.5) * 0.5 - 0.5, 0.0, double(C.nv - 1));
      const int J0 = std::min(int(cy), std::max(C.nv - 2, 0));
      const int J1 = std::min(J0 + 1, C.nv - 1);
      const double fy = cy - J0;
      const double* c0 = C.wh.data() + size_t(J0) * C.nu;
      const double* c1 = C.wh.data() + size_t(J1) * C.nu;
      for (int i = 0; i < F.nu; ++i) {
        const int I0 = push_i0_[i], I1 = push_i1_[i];
        const double fx = push_fx_[i];
        const double a = c0[I0] * (1 - fx) + c0[I1] * fx;
        const double b = c1[I0] * (1 - fx) + c1[I1] * fx;
        const double coarse = a * (1 - fy) + b * fy;
        const size_t k = size_t(j) * F.nu + i;
        const double w = std::min(F.w[k], 1.0);
        F.wh[k] = w > 0 ? w * F.wh[k] + (1 - w) * coarse : coarse;
      }
    }
  }
  for (size_t k = 0; k < grid.h.size(); ++k) grid.h[k] = float(L0.wh[k]);
}

}  // namespace specstream::sda
