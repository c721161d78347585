// Analytic test surfaces: sampling by area and closest-point queries (see surface.hpp).
#include "specstream/synth/surface.hpp"

#include <algorithm>
#include <cmath>
#include <numbers>

#include "specstream/core/error.hpp"

namespace specstream::synth {
namespace {

constexpr double kPi = std::numbers::pi;
constexpr double kTwoPi = 2.0 * std::numbers::pi;

inline Vec3 add(const Vec3& a, const Vec3& b) {
  return {a[0] + b[0], a[1] + b[1], a[2] + b[2]};
}
inline Vec3 sub(const Vec3& a, const Vec3& b) {
  return {a[0] - b[0], a[1] - b[1], a[2] - b[2]};
}
inline Vec3 scale(const Vec3& a, double s) {
  return {a[0] * s, a[1] * s, a[2] * s};
}
inline double dot(const Vec3& a, const Vec3& b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}
inline double norm(const Vec3& a) {
  return std::sqrt(dot(a, a));
}
inline Vec3 normalized(const Vec3& a) {
  const double l = norm(a);
  return l > 0 ? scale(a, 1.0 / l) : Vec3{0, 0, 1};
}

inline void store(Point& out, const Vec3& x, const Vec3& n) {
  out = Point{};
  for (int k = 0; k < 3; ++k) {
    out.p[k] = x[k];
    out.n[k] = static_cast<float>(n[k]);
  }
}

// One evaluation of a parametric surface X(u, v) with its first derivatives.
struct Patch {
  Vec3 x, xu, xv;
};

// Closest point by minimising E(u,v) = |X(u,v) - p|^2 / 2 with a backtracking line search.
// The first steps are Gauss-Newton (always a descent direction); its fixed points are exactly
// the critical points of E (residual orthogonal to both tangents), so the answer is as accurate
// as the convergence test, however rough the start from the base shape. Gauss-Newton converges
// only linearly (rate ~ distance x curvature) off the surface, so after a few steps the full
// Newton step is used, with the second derivatives of X taken by central differences of the
// analytic tangents (they only steer the step; the fixed point stays exact), falling back to
// Gauss-Newton where that Hessian is not positive definite.
template <class Eval>
bool closest_parameters(const Vec3& p, double& u, double& v, const Eval& eval, double length_scale,
                        Patch& at) {
  at = eval(u, v);
  Vec3 r = sub(at.x, p);
  double e = dot(r, r);
  // A step this small moves the distance by ~step^2 and the closest point by ~step: both far
  // below any use of it.
  const double tol = 1e-12 * length_scale;
  constexpr int kGaussNewtonSteps = 4;
  constexpr double kFd = 1e-5;
  for (int it = 0; it < 100; ++it) {
    const double a = dot(at.xu, at.xu), b = dot(at.xu, at.xv), c = dot(at.xv, at.xv);
    const double gu = dot(at.xu, r), gv = dot(at.xv, r);
    double haa = a, hab = b, hbb = c;
    if (it >= kGaussNewtonSteps) {
      const Patch up = eval(u + kFd, v), um = eval(u - kFd, v);
      const Patch vp = eval(u, v + kFd), vm = eval(u, v - kFd);
      const double s = 0.5 / kFd;
      const double raa = dot(r, sub(up.xu, um.xu)) * s;
      const double rab = dot(r, sub(vp.xu, vm.xu)) * s;
      const double rbb = dot(r, sub(vp.xv, vm.xv)) * s;
      if (a + raa > 0 && (a + raa) * (c + rbb) - (b + rab) * (b + rab) > 0) {
        haa = a + raa;
        hab = b + rab;
        hbb = c + rbb;
      }
    }
    const double det = haa * hbb - hab * hab;
    if (!(det > 0)) return false;
    const double du = -(hbb * gu - hab * gv) / det;
    const double dv = -(haa * gv - hab * gu) / det;
    const double step = std::sqrt(du * du * a + 2 * du * dv * b + dv * dv * c);
    if (step <= tol) return true;
    double t = 1.0;
    bool accepted = false;
    for (int ls = 0; ls < 40; ++ls, t *= 0.5) {
      Patch trial = eval(u + t * du, v + t * dv);
      const Vec3 rt = sub(trial.x, p);
      const double et = dot(rt, rt);
      if (et <= e) {
        u += t * du;
        v += t * dv;
        at = trial;
        r = rt;
        e = et;
        accepted = true;
        break;
      }
    }
    // No decrease at any step length: E is at its minimum to rounding precision.
    if (!accepted) return true;
    if (t * step <= tol) return true;
  }
  return false;
}

// ---- sphere ---------------------------------------------------------------------------------
class Sphere final : public Surface {
 public:
  Sphere() : Surface(0) {}
  Shape shape() const override { return Shape::kSphere; }
  Box3 bounds() const override {
    Box3 b;
    for (int k = 0; k < 3; ++k) {
      b.lo[k] = -kSphereRadius;
      b.hi[k] = kSphereRadius;
    }
    return b;
  }
  void sample(Rng& rng, Point* out, size_t n) const override {
    // Archimedes: z uniform in [-1, 1] and the azimuth uniform is uniform by area.
    for (size_t i = 0; i < n; ++i) {
      const double z = rng.uniform(-1.0, 1.0);
      const double phi = rng.uniform(0.0, kTwoPi);
      const double s = std::sqrt(std::max(0.0, 1.0 - z * z));
      const Vec3 nrm{s * std::cos(phi), s * std::sin(phi), z};
      store(out[i], scale(nrm, kSphereRadius), nrm);
    }
  }
  ClosestPoint closest(const Vec3& p) const override {
    ClosestPoint c;
    const double l = norm(p);
    c.normal = l > 0 ? scale(p, 1.0 / l) : Vec3{0, 0, 1};
    c.point = scale(c.normal, kSphereRadius);
    c.signed_distance = l - kSphereRadius;
    return c;
  }
};

// ---- torus and bumpy torus ----------------------------------------------------------------
// theta runs around the z axis, phi around the tube; outward normal
// N = (cos phi cos theta, cos phi sin theta, sin phi).
class Torus final : public Surface {
 public:
  Torus(bool bumpy, double blur) : Surface(bumpy ? blur : 0), bumpy_(bumpy) {
    if (bumpy_) {
      for (TorusBump b : bumpy_torus_bumps()) {
        nominal_height_ += std::abs(b.amplitude);
        b.amplitude *= blur_attenuation(torus_bump_frequency(b), blur_);
        bumps_.push_back(b);
        phase_cos_.push_back(std::cos(b.phase));
        phase_sin_.push_back(std::sin(b.phase));
        max_m_ = std::max(max_m_, std::abs(b.m));
        max_n_ = std::max(max_n_, std::abs(b.n));
        if (max_m_ > kMaxHarmonic || max_n_ > kMaxHarmonic) throw Error("torus bump too fine");
      }
    }
    double hmax = 0, htheta = 0, hphi = 0;
    for (const auto& b : bumps_) {
      hmax += std::abs(b.amplitude);
      htheta += std::abs(b.amplitude * b.m);
      hphi += std::abs(b.amplitude * b.n);
    }
    const double amax = kTorusMajor + kTorusMinor + hmax, bmax = kTorusMinor + hmax;
    max_area_element_ = std::sqrt(amax * bmax * amax * bmax + amax * hphi * amax * hphi +
                                  bmax * htheta * bmax * htheta);
  }
  Shape shape() const override { return bumpy_ ? Shape::kBumpyTorus : Shape::kTorus; }
  Box3 bounds() const override {
    const double outer = kTorusMajor + kTorusMinor + nominal_height_;
    const double half = kTorusMinor + nominal_height_;
    Box3 b;
    b.lo[0] = b.lo[1] = -outer;
    b.hi[0] = b.hi[1] = outer;
    b.lo[2] = -half;
    b.hi[2] = half;
    return b;
  }

  // Position, tangents and unnormalised normal (whose length is the area element).
  struct Eval {
    Patch patch;
    Vec3 normal;
  };
  Eval eval(double theta, double phi) const {
    const double ct = std::cos(theta), st = std::sin(theta);
    const double cp = std::cos(phi), sp = std::sin(phi);
    const double rho = kTorusMajor + kTorusMinor * cp;
    const Vec3 n{cp * ct, cp * st, sp};
    const Vec3 et{-st, ct, 0};
    const Vec3 ep{-sp * ct, -sp * st, cp};
    // sin and cos of m theta + n phi + phase by angle addition from powers of e^{i theta}
    // and e^{i phi}: a few multiplications instead of two library calls per bump.
    constexpr int kSize = kMaxHarmonic + 1;
    double cm[kSize], sm[kSize], cn[kSize], sn[kSize];
    cm[0] = cn[0] = 1;
    sm[0] = sn[0] = 0;
    for (int k = 1; k <= max_m_; ++k) {
      cm[k] = cm[k - 1] * ct - sm[k - 1] * st;
      sm[k] = sm[k - 1] * ct + cm[k - 1] * st;
    }
    for (int k = 1; k <= max_n_; ++k) {
      cn[k] = cn[k - 1] * cp - sn[k - 1] * sp;
      sn[k] = sn[k - 1] * cp + cn[k - 1] * sp;
    }
    double h = 0, ht = 0, hp = 0;
    for (size_t i = 0; i < bumps_.size(); ++i) {
      const TorusBump& b = bumps_[i];
      const double c1 = cm[std::abs(b.m)], s1 = b.m < 0 ? -sm[-b.m] : sm[b.m];
      const double c2 = cn[std::abs(b.n)], s2 = b.n < 0 ? -sn[-b.n] : sn[b.n];
      const double ca = c1 * c2 - s1 * s2, sa = s1 * c2 + c1 * s2;
      const double s = sa * phase_cos_[i] + ca * phase_sin_[i];
      const double c = ca * phase_cos_[i] - sa * phase_sin_[i];
      h += b.amplitude * s;
      ht += b.amplitude * b.m * c;
      hp += b.amplitude * b.n * c;
    }
    const double a = rho + h * cp, bb = kTorusMinor + h;
    Eval e;
    e.patch.x = {(rho + h * cp) * ct, (rho + h * cp) * st, (kTorusMinor + h) * sp};
    e.patch.xu = add(scale(et, a), scale(n, ht));
    e.patch.xv = add(scale(ep, bb), scale(n, hp));
    // X_theta x X_phi in the right-handed frame (e_theta, e_phi, N).
    e.normal = sub(scale(n, a * bb), add(scale(ep, a * hp), scale(et, bb * ht)));
    return e;
  }

  void sample(Rng& rng, Point* out, size_t n) const override {
    for (size_t i = 0; i < n;) {
      const double theta = rng.uniform(0.0, kTwoPi);
      const double phi = rng.uniform(0.0, kTwoPi);
      const double u = rng.uniform() * max_area_element_;
      const Eval e = eval(theta, phi);
      const double area = norm(e.normal);
      if (u >= area) continue;  // rejection by the area element
      store(out[i++], e.patch.x, scale(e.normal, 1.0 / area));
    }
  }

  ClosestPoint closest(const Vec3& p) const override {
    const double rho = std::hypot(p[0], p[1]);
    double theta = std::atan2(p[1], p[0]);
    double phi = std::atan2(p[2], rho - kTorusMajor);
    ClosestPoint c;
    if (!bumpy_) {
      const Eval e = eval(theta, phi);
      c.point = e.patch.x;
      c.normal = normalized(e.normal);
      c.signed_distance = std::hypot(rho - kTorusMajor, p[2]) - kTorusMinor;
      return c;
    }
    Patch at;
    c.converged = closest_parameters(
        p, theta, phi, [this](double t, double f) { return eval(t, f).patch; }, 1.0, at);
    c.point = at.x;
    c.normal = normalized(eval(theta, phi).normal);
    c.signed_distance = dot(sub(p, c.point), c.normal);
    return c;
  }

 private:
  static constexpr int kMaxHarmonic = 32;
  bool bumpy_;
  std::vector<TorusBump> bumps_;
  std::vector<double> phase_cos_, phase_sin_;
  int max_m_ = 0, max_n_ = 0;
  double nominal_height_ = 0;
  double max_area_element_ = 0;
};

// ---- height fields: plane, terrain, flat-curved -------------------------------------------
struct Hill {
  double cx, cy, amplitude, sigma;
};

const std::vector<Hill>& terrain_hills() {
  static const std::vector<Hill> hills = {{-0.35, 0.25, 0.30, 0.40}, {0.45, -0.40, -0.20, 0.30}};
  return hills;
}
const std::vector<Hill>& flat_curved_hills() {
  static const std::vector<Hill> hills = {{0.6, 0.0, 0.20, 0.25}};
  return hills;
}
// flat-curved: z = s(x) g(x, y), s a C2 smooth step from 0 (x <= kWindowLo) to 1 (x >= kWindowHi).
constexpr double kWindowLo = -0.1, kWindowHi = 0.2;

class HeightField final : public Surface {
 public:
  HeightField(Shape shape, double blur)
      : Surface(shape == Shape::kPlane ? 0 : blur), shape_(shape) {
    std::vector<Wave2> waves;
    std::vector<Hill> hills;
    if (shape == Shape::kTerrain) {
      waves = terrain_waves();
      hills = terrain_hills();
    } else if (shape == Shape::kFlatCurved) {
      waves = flat_curved_waves();
      hills = flat_curved_hills();
      window_ = true;
    }
    double zlo = 0, zhi = 0;
    for (const auto& w : waves) {
      zlo -= std::abs(w.amplitude);
      zhi += std::abs(w.amplitude);
    }
    for (const auto& h : hills) (h.amplitude < 0 ? zlo : zhi) += h.amplitude;
    nominal_zlo_ = std::min(zlo, 0.0);
    nominal_zhi_ = std::max(zhi, 0.0);

    for (auto w : waves) {
      w.amplitude *= blur_attenuation(std::hypot(w.kx, w.ky), blur_);
      waves_.push_back(w);
    }
    for (auto h : hills) {
      const double s2 = h.sigma * h.sigma, w2 = blur_ * blur_;
      h.amplitude *= s2 / (s2 + w2);
      h.sigma = std::sqrt(s2 + w2);
      hills_.push_back(h);
    }
    // Bounds on |g| and |grad g| for the rejection test of area sampling.
    double gmax = 0, slope = 0;
    for (const auto& w : waves_) {
      gmax += std::abs(w.amplitude);
      slope += std::abs(w.amplitude) * kTwoPi * std::hypot(w.kx, w.ky);
    }
    for (const auto& h : hills_) {
      gmax += std::abs(h.amplitude);
      slope += std::abs(h.amplitude) / h.sigma * std::exp(-0.5);
    }
    if (window_) slope += gmax * 1.875 / (kWindowHi - kWindowLo);  // max |s'| = 15/8 / width
    max_area_element_ = std::sqrt(1.0 + slope * slope);
  }

  Shape shape() const override { return shape_; }
  Box3 bounds() const override {
    Box3 b;
    b.lo[0] = b.lo[1] = -kFieldHalfWidth;
    b.hi[0] = b.hi[1] = kFieldHalfWidth;
    b.lo[2] = nominal_zlo_;
    b.hi[2] = nominal_zhi_;
    return b;
  }

  // Height and gradient.
  void eval(double x, double y, double& f, double& fx, double& fy) const {
    f = fx = fy = 0;
    for (const auto& w : waves_) {
      const double arg = kTwoPi * (w.kx * x + w.ky * y) + w.phase;
      const double s = std::sin(arg), c = std::cos(arg);
      f += w.amplitude * s;
      fx += w.amplitude * kTwoPi * w.kx * c;
      fy += w.amplitude * kTwoPi * w.ky * c;
    }
    for (const auto& h : hills_) {
      const double dx = x - h.cx, dy = y - h.cy, is2 = 1.0 / (h.sigma * h.sigma);
      const double g = h.amplitude * std::exp(-0.5 * (dx * dx + dy * dy) * is2);
      f += g;
      fx -= g * dx * is2;
      fy -= g * dy * is2;
    }
    if (window_) {
      const double width = kWindowHi - kWindowLo;
      const double t = std::clamp((x - kWindowLo) / width, 0.0, 1.0);
      const double s = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t);
      const double ds = 30.0 * t * t * (1.0 - t) * (1.0 - t) / width;
      fx = ds * f + s * fx;
      fy = s * fy;
      f = s * f;
    }
  }
  Patch patch(double x, double y) const {
    double f, fx, fy;
    eval(x, y, f, fx, fy);
    return {{x, y, f}, {1, 0, fx}, {0, 1, fy}};
  }

  void sample(Rng& rng, Point* out, size_t n) const override {
    for (size_t i = 0; i < n;) {
      const double x = rng.uniform(-kFieldHalfWidth, kFieldHalfWidth);
      const double y = rng.uniform(-kFieldHalfWidth, kFieldHalfWidth);
      const double u = rng.uniform() * max_area_element_;
      double f, fx, fy;
      eval(x, y, f, fx, fy);
      const double area = std::sqrt(1.0 + fx * fx + fy * fy);
      if (u >= area) continue;  // rejection by the area element
      store(out[i++], {x, y, f}, {-fx / area, -fy / area, 1.0 / area});
    }
  }

  // The height field is analytic beyond the square, so the closest point is taken on its
  // continuation: for points sampled inside the square this is the closest point of the patch.
  ClosestPoint closest(const Vec3& p) const override {
    ClosestPoint c;
    if (shape_ == Shape::kPlane) {
      c.point = {p[0], p[1], 0};
      c.normal = {0, 0, 1};
      c.signed_distance = p[2];
      return c;
    }
    double x = p[0], y = p[1];
    Patch at;
    c.converged = closest_parameters(
        p, x, y, [this](double u, double v) { return patch(u, v); }, 1.0, at);
    c.point = at.x;
    c.normal = normalized({-at.xu[2], -at.xv[2], 1.0});
    c.signed_distance = dot(sub(p, c.point), c.normal);
    return c;
  }

 private:
  Shape shape_;
  bool window_ = false;
  std::vector<Wave2> waves_;
  std::vector<Hill> hills_;
  double nominal_zlo_ = 0, nominal_zhi_ = 0;
  double max_area_element_ = 1;
};

}  // namespace

std::string_view shape_name(Shape shape) {
  switch (shape) {
    case Shape::kSphere:
      return "sphere";
    case Shape::kTorus:
      return "torus";
    case Shape::kBumpyTorus:
      return "bumpy-torus";
    case Shape::kTerrain:
      return "terrain";
    case Shape::kPlane:
      return "plane";
    case Shape::kFlatCurved:
      return "flat-curved";
  }
  return "?";
}

const std::vector<Shape>& all_shapes() {
  static const std::vector<Shape> shapes = {Shape::kSphere,  Shape::kTorus, Shape::kBumpyTorus,
                                            Shape::kTerrain, Shape::kPlane, Shape::kFlatCurved};
  return shapes;
}

std::optional<Shape> parse_shape(std::string_view name) {
  for (Shape s : all_shapes())
    if (shape_name(s) == name) return s;
  return std::nullopt;
}

bool shape_has_detail(Shape shape) {
  return shape == Shape::kBumpyTorus || shape == Shape::kTerrain || shape == Shape::kFlatCurved;
}

double Surface::distance(const Vec3& p) const {
  return std::abs(closest(p).signed_distance);
}

double torus_bump_frequency(const TorusBump& b) {
  return std::hypot(b.m / (kTwoPi * kTorusMajor), b.n / (kTwoPi * kTorusMinor));
}

double blur_attenuation(double f, double w) {
  return std::exp(-2.0 * kPi * kPi * f * f * w * w);
}

// Bump amplitudes are 4%, 3% and 2% of the minor radius: clearly visible above 0.2% noise,
// with curvature radii (>= ~0.1) large enough for unambiguous closest points.
const std::vector<TorusBump>& bumpy_torus_bumps() {
  static const std::vector<TorusBump> bumps = {{4, 2, 0.04 * kTorusMinor, 0.3},
                                               {8, -4, 0.03 * kTorusMinor, 1.7},
                                               {12, 5, 0.02 * kTorusMinor, 4.1}};
  return bumps;
}

// Wavelengths ~1.4, ~0.5 and ~0.2 units with amplitudes falling with frequency, like terrain.
const std::vector<Wave2>& terrain_waves() {
  static const std::vector<Wave2> waves = {
      {0.6, 0.35, 0.08, 0.3}, {1.7, -1.1, 0.015, 1.1}, {3.6, 2.9, 0.004, 2.0}};
  return waves;
}

const std::vector<Wave2>& flat_curved_waves() {
  static const std::vector<Wave2> waves = {{1.0, 0.8, 0.05, 0.4}, {-2.2, 1.9, 0.015, 1.3}};
  return waves;
}

std::unique_ptr<Surface> make_shape(Shape shape, double blur_model_units) {
  switch (shape) {
    case Shape::kSphere:
      return std::make_unique<Sphere>();
    case Shape::kTorus:
      return std::make_unique<Torus>(false, 0.0);
    case Shape::kBumpyTorus:
      return std::make_unique<Torus>(true, blur_model_units);
    case Shape::kTerrain:
    case Shape::kPlane:
    case Shape::kFlatCurved:
      return std::make_unique<HeightField>(shape, blur_model_units);
  }
  return nullptr;
}

}  // namespace specstream::synth
