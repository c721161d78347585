// FFTW plan cache and the forward / inverse transforms of a height grid.
#include "specstream/core/error.hpp"
#include "specstream/core/memory.hpp"
#include "specstream/spectral/spectral.hpp"

#include <fftw3.h>

#include <array>
#include <cmath>
#include <cstring>
#include <map>
#include <mutex>
#include <utility>

namespace specstream::spectral {

// |f| from its components; plain sqrt (the components are never near overflow, and hypot's
// care costs several times more in the per-coefficient loops).
static inline double radius(double a, double b) { return std::sqrt(a * a + b * b); }

static_assert(sizeof(std::complex<float>) == sizeof(fftwf_complex));

const char* boundary_name(Boundary b) {
  switch (b) {
    case Boundary::kPeriodic: return "periodic";
    case Boundary::kDetrend: return "detrend";
    case Boundary::kMirror: return "mirror";
    case Boundary::kDetrendMirror: return "detrend+mirror";
  }
  return "?";
}

double Spectrum::freq(int k, int l) const { return radius(freq_u(k), freq_v(l)); }

int Spectrum::copies() const {
  return (boundary == Boundary::kMirror || boundary == Boundary::kDetrendMirror) ? 4 : 1;
}

namespace {

// Per-thread aligned work arrays. Allocated with fftwf_alloc_* (SIMD alignment, the same as the
// arrays the plans were made on, which the new-array execute functions require), grown on demand
// and then reused, so a thread that has seen its largest size allocates nothing more.
// `cplx` holds a whole half spectrum; `row` / `row_c` one row (real / its half spectrum),
// `col` one column of complex coefficients.
struct Buffers {
  float* row = nullptr;
  fftwf_complex* row_c = nullptr;
  fftwf_complex* col = nullptr;
  fftwf_complex* cplx = nullptr;
  size_t row_cap = 0, col_cap = 0, cplx_cap = 0;
  // The detrend's per-column factors.
  std::vector<double> tx, tqx;
  void reserve_terms(int nu) {
    tx.resize(size_t(nu));
    tqx.resize(size_t(nu));
  }
  void reserve(int tu, int tv) {
    const size_t ncu = size_t(tu / 2 + 1);
    if (size_t(tu) > row_cap) {
      if (row) fftwf_free(row);
      if (row_c) fftwf_free(row_c);
      row = fftwf_alloc_real(tu);
      row_c = fftwf_alloc_complex(ncu);
      row_cap = tu;
    }
    if (size_t(tv) > col_cap) {
      if (col) fftwf_free(col);
      col = fftwf_alloc_complex(tv);
      col_cap = tv;
    }
    if (ncu * tv > cplx_cap) {
      if (cplx) fftwf_free(cplx);
      cplx = fftwf_alloc_complex(ncu * tv);
      cplx_cap = ncu * tv;
    }
    if (!row || !row_c || !col || !cplx) throw Error("FFT: out of memory for work arrays");
  }
  // After a transform: a half spectrum larger than the scratch a thread keeps (an outlier
  // grid's) is given back (core/memory.hpp, trim_scratch); the row and column arrays are small.
  void trim() {
    if (cplx_cap * sizeof(fftwf_complex) > kScratchKeepBytes) {
      fftwf_free(cplx);
      cplx = nullptr;
      cplx_cap = 0;
    }
  }
  ~Buffers() {
    for (void* p : {static_cast<void*>(row), static_cast<void*>(row_c), static_cast<void*>(col),
                    static_cast<void*>(cplx)})
      if (p) fftwf_free(p);
  }
};

Buffers& thread_buffers() {
  thread_local Buffers b;
  return b;
}

// The detrend's sums that depend on the grid's size only, each in the order of a plain loop
// over the cells (j, then i): the same bits as summing them beside the heights' sums.
struct GridSums {
  double cx, cy, mx2, my2, nxx, nyy, nxy, qxx, qyy;
};

const GridSums& grid_sums(int nu, int nv) {
  thread_local std::map<std::pair<int, int>, GridSums> cache;
  auto [it, fresh] = cache.try_emplace({nu, nv});
  GridSums& g = it->second;
  if (!fresh) return g;
  g.cx = 0.5 * (nu - 1);
  g.cy = 0.5 * (nv - 1);
  double mx2 = 0, my2 = 0;
  for (int i = 0; i < nu; ++i) mx2 += (i - g.cx) * (i - g.cx);
  for (int j = 0; j < nv; ++j) my2 += (j - g.cy) * (j - g.cy);
  mx2 /= nu;
  my2 /= nv;
  double nxx = 0, nyy = 0, nxy = 0, qxx = 0, qyy = 0;
  for (int j = 0; j < nv; ++j) {
    const double y = j - g.cy;
    for (int i = 0; i < nu; ++i) {
      const double x = i - g.cx;
      nxx += x * x;
      nyy += y * y;
      nxy += x * x * y * y;
      qxx += (x * x - mx2) * (x * x - mx2);
      qyy += (y * y - my2) * (y * y - my2);
    }
  }
  g = GridSums{g.cx, g.cy, mx2, my2, nxx, nyy, nxy, qxx, qyy};
  return g;
}

bool is_mirror(Boundary b) { return b == Boundary::kMirror || b == Boundary::kDetrendMirror; }
bool is_detrend(Boundary b) { return b == Boundary::kDetrend || b == Boundary::kDetrendMirror; }

}  // namespace

// A 2D transform is done as 1D transforms: rows (r2c / c2r of length tu), then columns (c2c of
// length tv, each copied into an aligned buffer). Plans are then keyed by one length, and the
// few dozen lengths that grid sizes of the form 2^a 3^b 5^c give are planned once; 2D plans
// were keyed by (tu, tv), hundreds of pairs on a large layout, each planned under the lock
// while the other threads waited (planning was 80% of the forward-transform stage).
struct FftEngine::Impl {
  enum Kind : int { kR2C, kC2R, kForward, kBackward };
  mutable std::mutex mutex;
  // All four plans of a length are made together (an inverse after a forward plans nothing).
  // Map nodes are stable and plans live until the engine dies (process exit).
  std::map<int, std::array<fftwf_plan, 4>> plans;

  fftwf_plan get(Kind kind, int n) {
    std::lock_guard<std::mutex> lock(mutex);  // the FFTW planner is not thread-safe
    auto it = plans.find(n);
    if (it != plans.end()) return it->second[kind];
    // Planned on fresh aligned arrays (FFTW_ESTIMATE does not touch them); the per-thread
    // buffers the plans are executed on come from the same allocator, so their alignment
    // matches, as the new-array execute functions require.
    float* r = fftwf_alloc_real(n);
    fftwf_complex* c = fftwf_alloc_complex(n);
    if (!r || !c) {
      if (r) fftwf_free(r);
      if (c) fftwf_free(c);
      throw Error("FFT: out of memory while planning");
    }
    std::array<fftwf_plan, 4> p;
    p[kR2C] = fftwf_plan_dft_r2c_1d(n, r, c, FFTW_ESTIMATE);
    p[kC2R] = fftwf_plan_dft_c2r_1d(n, c, r, FFTW_ESTIMATE);
    p[kForward] = fftwf_plan_dft_1d(n, c, c, FFTW_FORWARD, FFTW_ESTIMATE);
    p[kBackward] = fftwf_plan_dft_1d(n, c, c, FFTW_BACKWARD, FFTW_ESTIMATE);
    fftwf_free(r);
    fftwf_free(c);
    for (fftwf_plan q : p)
      if (!q) throw Error("FFT: could not plan a transform of this size");
    return plans.emplace(n, p).first->second[kind];
  }

  ~Impl() {
    for (auto& [n, p] : plans)
      for (fftwf_plan q : p) fftwf_destroy_plan(q);
  }
};

FftEngine::FftEngine() : impl_(std::make_unique<Impl>()) {}
FftEngine::~FftEngine() = default;

FftEngine& FftEngine::instance() {
  static FftEngine engine;
  return engine;
}

size_t FftEngine::plan_count() const {
  std::lock_guard<std::mutex> lock(impl_->mutex);
  return impl_->plans.size();
}

void FftEngine::forward(const sda::HeightGrid& grid, Spectrum& out, Boundary boundary) {
  const int nu = grid.nu, nv = grid.nv;
  if (nu < 1 || nv < 1 || grid.h.size() != size_t(nu) * nv)
    throw Error("FFT: height grid is empty or its size does not match nu x nv");
  out.grid_nu = nu;
  out.grid_nv = nv;
  out.u0 = grid.u0;
  out.v0 = grid.v0;
  out.du = grid.du;
  out.dv = grid.dv;
  out.boundary = boundary;
  for (double& t : out.trend) t = 0;
  if (is_detrend(boundary)) {
    // Least-squares quadric in centred index coordinates. On a full grid the basis functions
    // 1, x, y, x^2 - <x^2>, xy, y^2 - <y^2> are mutually orthogonal, so the fit is six
    // independent sums. Removing the quadric (not just a plane) takes the patch's bending out
    // of the spectrum: what is transformed and filtered is the detail on the curved base
    // shape, so restoring filters never amplify the base curvature and the mirror extension
    // has smaller slope kinks at the edges.
    const GridSums& g = grid_sums(nu, nv);
    const double mx2 = g.mx2, my2 = g.my2;
    // The per-column and per-row factors, as the sums' terms compute them.
    Buffers& buf = thread_buffers();
    buf.reserve_terms(nu);
    for (int i = 0; i < nu; ++i) {
      const double x = i - g.cx;
      buf.tx[i] = x;
      buf.tqx[i] = x * x - mx2;
    }
    // Six chains of additions, each in the order of a plain loop over the cells (j, then i).
    double s0 = 0, sx = 0, sy = 0, sxx = 0, sxy = 0, syy = 0;
    for (int j = 0; j < nv; ++j) {
      const double y = j - g.cy, qy = y * y - my2;
      const float* row = grid.h.data() + size_t(j) * nu;
      for (int i = 0; i < nu; ++i) {
        const double x = buf.tx[i], h = row[i];
        s0 += h;
        sx += x * h;
        sy += y * h;
        sxx += buf.tqx[i] * h;
        sxy += x * y * h;
        syy += qy * h;
      }
    }
    const double nxx = g.nxx, nyy = g.nyy, nxy = g.nxy, qxx = g.qxx, qyy = g.qyy;
    out.trend[0] = s0 / (double(nu) * nv);
    out.trend[1] = nxx > 0 ? sx / nxx : 0.0;
    out.trend[2] = nyy > 0 ? sy / nyy : 0.0;
    out.trend[3] = qxx > 1e-12 ? sxx / qxx : 0.0;
    out.trend[4] = nxy > 0 ? sxy / nxy : 0.0;
    out.trend[5] = qyy > 1e-12 ? syy / qyy : 0.0;
    out.trend_mx2 = mx2;
    out.trend_my2 = my2;
  }
  const int tu = is_mirror(boundary) ? 2 * nu : nu;
  const int tv = is_mirror(boundary) ? 2 * nv : nv;
  out.nu = tu;
  out.nv = tv;
  const int ncu = tu / 2 + 1;
  const fftwf_plan rows = impl_->get(Impl::kR2C, tu);
  const fftwf_plan cols = impl_->get(Impl::kForward, tv);
  Buffers& buf = thread_buffers();
  buf.reserve(tu, tv);

  // Rows: the mirrored rows j >= nv repeat rows 2 nv - 1 - j, so their transforms are copies.
  const double cx = 0.5 * (nu - 1), cy = 0.5 * (nv - 1);
  const size_t row_bytes = size_t(ncu) * sizeof(fftwf_complex);
  for (int j = 0; j < tv; ++j) {
    fftwf_complex* dst = buf.cplx + size_t(j) * ncu;
    if (j >= nv) {
      std::memcpy(static_cast<void*>(dst), buf.cplx + size_t(2 * nv - 1 - j) * ncu, row_bytes);
      continue;
    }
    const float* src = grid.h.data() + size_t(j) * nu;
    for (int i = 0; i < nu; ++i) buf.row[i] = float(src[i] - out.trend_at(i - cx, j - cy));
    // The mirrored half repeats the row's values (a half-sample mirror about the box edge).
    for (int i = nu; i < tu; ++i) buf.row[i] = buf.row[2 * nu - 1 - i];
    fftwf_execute_dft_r2c(rows, buf.row, buf.row_c);
    std::memcpy(static_cast<void*>(dst), buf.row_c, row_bytes);
  }
  // Columns.
  const size_t nc = size_t(ncu) * tv;
  out.c.resize(nc);
  auto* oc = reinterpret_cast<fftwf_complex*>(out.c.data());
  for (int k = 0; k < ncu; ++k) {
    for (int j = 0; j < tv; ++j) {
      buf.col[j][0] = buf.cplx[size_t(j) * ncu + k][0];
      buf.col[j][1] = buf.cplx[size_t(j) * ncu + k][1];
    }
    fftwf_execute_dft(cols, buf.col, buf.col);
    for (int j = 0; j < tv; ++j) {
      oc[size_t(j) * ncu + k][0] = buf.col[j][0];
      oc[size_t(j) * ncu + k][1] = buf.col[j][1];
    }
  }
  buf.trim();
}

void FftEngine::inverse(const Spectrum& in, sda::HeightGrid& grid) {
  const int tu = in.nu, tv = in.nv;
  const int nu = in.grid_nu, nv = in.grid_nv;
  if (tu < 1 || tv < 1 || nu < 1 || nv < 1 || nu > tu || nv > tv ||
      in.c.size() != in.coeff_count())
    throw Error("FFT: spectrum is empty or its size does not match its dimensions");
  const int ncu = tu / 2 + 1;
  const fftwf_plan cols = impl_->get(Impl::kBackward, tv);
  const fftwf_plan rows = impl_->get(Impl::kC2R, tu);
  Buffers& buf = thread_buffers();
  buf.reserve(tu, tv);
  const auto* ic = reinterpret_cast<const fftwf_complex*>(in.c.data());
  // Columns; only the rows of the grid itself (j < nv) are needed afterwards.
  for (int k = 0; k < ncu; ++k) {
    for (int j = 0; j < tv; ++j) {
      buf.col[j][0] = ic[size_t(j) * ncu + k][0];
      buf.col[j][1] = ic[size_t(j) * ncu + k][1];
    }
    fftwf_execute_dft(cols, buf.col, buf.col);
    for (int j = 0; j < nv; ++j) {
      buf.cplx[size_t(j) * ncu + k][0] = buf.col[j][0];
      buf.cplx[size_t(j) * ncu + k][1] = buf.col[j][1];
    }
  }

  grid.nu = nu;
  grid.nv = nv;
  grid.set_cells(in.u0, in.v0, in.du, in.dv);
  grid.h.resize(size_t(nu) * nv);
  const double scale = 1.0 / (double(tu) * tv);
  const double cx = 0.5 * (nu - 1), cy = 0.5 * (nv - 1);
  for (int j = 0; j < nv; ++j) {
    // c2r destroys its input: transform a copy of the row.
    std::memcpy(static_cast<void*>(buf.row_c), buf.cplx + size_t(j) * ncu,
                size_t(ncu) * sizeof(fftwf_complex));
    fftwf_execute_dft_c2r(rows, buf.row_c, buf.row);
    float* dst = grid.h.data() + size_t(j) * nu;
    for (int i = 0; i < nu; ++i) dst[i] = float(buf.row[i] * scale + in.trend_at(i - cx, j - cy));
  }
  buf.trim();
}

}  // namespace specstream::spectral
