// FFTW plan cache and the forward / inverse transforms of a height grid.
#include "specstream/core/error.hpp"
#include "specstream/spectral/spectral.hpp"

#include <fftw3.h>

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

struct PlanPair {
  fftwf_plan r2c = nullptr;
  fftwf_plan c2r = nullptr;
};

// Per-thread aligned work arrays. Allocated with fftwf_alloc_* (SIMD alignment, the same as the
// arrays the plans were made on, which the new-array execute functions require), grown on demand
// and then reused, so a thread that has seen its largest size allocates nothing more.
struct Buffers {
  float* real = nullptr;
  fftwf_complex* cplx = nullptr;
  size_t real_cap = 0, cplx_cap = 0;
  void reserve(size_t nr, size_t nc) {
    if (nr > real_cap) {
      if (real) fftwf_free(real);
      real = fftwf_alloc_real(nr);
      real_cap = nr;
    }
    if (nc > cplx_cap) {
      if (cplx) fftwf_free(cplx);
      cplx = fftwf_alloc_complex(nc);
      cplx_cap = nc;
    }
    if (!real || !cplx) throw Error("FFT: out of memory for work arrays");
  }
  ~Buffers() {
    if (real) fftwf_free(real);
    if (cplx) fftwf_free(cplx);
  }
};

Buffers& thread_buffers() {
  thread_local Buffers b;
  return b;
}

bool is_mirror(Boundary b) { return b == Boundary::kMirror || b == Boundary::kDetrendMirror; }
bool is_detrend(Boundary b) { return b == Boundary::kDetrend || b == Boundary::kDetrendMirror; }

}  // namespace

struct FftEngine::Impl {
  mutable std::mutex mutex;
  // Plans live until the engine dies (process exit); map nodes are stable, so the pointers handed
  // out stay valid while other sizes are added.
  std::map<std::pair<int, int>, PlanPair> plans;

  const PlanPair& get(int tu, int tv) {
    std::lock_guard<std::mutex> lock(mutex);  // the FFTW planner is not thread-safe
    auto it = plans.find({tu, tv});
    if (it != plans.end()) return it->second;
    const size_t nr = size_t(tu) * tv, nc = size_t(tu / 2 + 1) * tv;
    float* r = fftwf_alloc_real(nr);
    fftwf_complex* c = fftwf_alloc_complex(nc);
    if (!r || !c) {
      if (r) fftwf_free(r);
      if (c) fftwf_free(c);
      throw Error("FFT: out of memory while planning");
    }
    PlanPair p;
    // Dims (tv, tu): the last is the fastest, matching HeightGrid's h[j * nu + i].
    p.r2c = fftwf_plan_dft_r2c_2d(tv, tu, r, c, FFTW_ESTIMATE);
    p.c2r = fftwf_plan_dft_c2r_2d(tv, tu, c, r, FFTW_ESTIMATE);
    fftwf_free(r);
    fftwf_free(c);
    if (!p.r2c || !p.c2r) throw Error("FFT: could not plan a transform of this size");
    return plans.emplace(std::make_pair(tu, tv), p).first->second;
  }

  ~Impl() {
    for (auto& [key, p] : plans) {
      fftwf_destroy_plan(p.r2c);
      fftwf_destroy_plan(p.c2r);
    }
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
    const double cx = 0.5 * (nu - 1), cy = 0.5 * (nv - 1);
    double mx2 = 0, my2 = 0;
    for (int i = 0; i < nu; ++i) mx2 += (i - cx) * (i - cx);
    for (int j = 0; j < nv; ++j) my2 += (j - cy) * (j - cy);
    mx2 /= nu;
    my2 /= nv;
    double s0 = 0, sx = 0, sy = 0, sxx = 0, sxy = 0, syy = 0;
    double nxx = 0, nyy = 0, nxy = 0, qxx = 0, qyy = 0;
    for (int j = 0; j < nv; ++j) {
      const double y = j - cy;
      for (int i = 0; i < nu; ++i) {
        const double x = i - cx, h = grid.h[size_t(j) * nu + i];
        s0 += h;
        sx += x * h;
        sy += y * h;
        sxx += (x * x - mx2) * h;
        sxy += x * y * h;
        syy += (y * y - my2) * h;
        nxx += x * x;
        nyy += y * y;
        nxy += x * x * y * y;
        qxx += (x * x - mx2) * (x * x - mx2);
        qyy += (y * y - my2) * (y * y - my2);
      }
    }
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
  const PlanPair& plans = impl_->get(tu, tv);
  Buffers& buf = thread_buffers();
  const size_t nc = size_t(tu / 2 + 1) * tv;
  buf.reserve(size_t(tu) * tv, nc);

  const double cx = 0.5 * (nu - 1), cy = 0.5 * (nv - 1);
  for (int j = 0; j < tv; ++j) {
    const int js = j < nv ? j : 2 * nv - 1 - j;  // half-sample mirror about the box edge
    float* row = buf.real + size_t(j) * tu;
    const float* src = grid.h.data() + size_t(js) * nu;
    for (int i = 0; i < tu; ++i) {
      const int is = i < nu ? i : 2 * nu - 1 - i;
      row[i] = float(src[is] - out.trend_at(is - cx, js - cy));
    }
  }
  fftwf_execute_dft_r2c(plans.r2c, buf.real, buf.cplx);
  out.c.resize(nc);
  std::memcpy(static_cast<void*>(out.c.data()), buf.cplx, nc * sizeof(fftwf_complex));
}

void FftEngine::inverse(const Spectrum& in, sda::HeightGrid& grid) {
  const int tu = in.nu, tv = in.nv;
  const int nu = in.grid_nu, nv = in.grid_nv;
  if (tu < 1 || tv < 1 || nu < 1 || nv < 1 || nu > tu || nv > tv ||
      in.c.size() != in.coeff_count())
    throw Error("FFT: spectrum is empty or its size does not match its dimensions");
  const PlanPair& plans = impl_->get(tu, tv);
  Buffers& buf = thread_buffers();
  const size_t nc = in.coeff_count();
  buf.reserve(size_t(tu) * tv, nc);
  // c2r destroys its input: transform a copy.
  std::memcpy(static_cast<void*>(buf.cplx), in.c.data(), nc * sizeof(fftwf_complex));
  fftwf_execute_dft_c2r(plans.c2r, buf.cplx, buf.real);

  grid.nu = nu;
  grid.nv = nv;
  grid.u0 = in.u0;
  grid.v0 = in.v0;
  grid.du = in.du;
  grid.dv = in.dv;
  grid.h.resize(size_t(nu) * nv);
  const double scale = 1.0 / (double(tu) * tv);
  const double cx = 0.5 * (nu - 1), cy = 0.5 * (nv - 1);
  for (int j = 0; j < nv; ++j) {
    const float* row = buf.real + size_t(j) * tu;
    float* dst = grid.h.data() + size_t(j) * nu;
    for (int i = 0; i < nu; ++i) dst[i] = float(row[i] * scale + in.trend_at(i - cx, j - cy));
  }
}

}  // namespace specstream::spectral
