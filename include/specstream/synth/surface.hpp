// Analytic test surfaces: shapes whose true geometry is known in closed form.
//
// Every module's tests need ground truth: a point cloud sampled from a surface whose exact
// position and normal are known everywhere, so that any output cloud can be measured against
// it. A Surface samples itself uniformly by area (with exact unit normals) and answers
// closest-point queries: exact for the sphere, torus and plane, and by converged Newton
// iteration on the surface parameters for the displaced shapes (bumpy torus, terrain,
// flat-curved), accurate to ~1e-9 of the diagonal for points within 3% of the diagonal from
// the surface (tested); farther out a rare point may report converged = false.
//
// The displaced shapes are sums of sinusoids (plus smooth Gaussian hills on the terrain), so a
// Gaussian blur of width W is analytic: a sinusoid of spatial frequency f (cycles per unit
// length) is attenuated by exp(-2 pi^2 f^2 W^2) and a hill of width s becomes one of width
// sqrt(s^2 + W^2) and amplitude scaled by s^2 / (s^2 + W^2). The blurred surface is *defined*
// by these rules (for the height fields it is exactly the 2-D convolution of the height
// function, except that flat-curved's half-plane window is kept unblurred; for the torus the
// frequency of a bump is measured on the tube-centre circle); its normals are exact.
#pragma once

#include <array>
#include <cstddef>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "specstream/geom/box.hpp"
#include "specstream/geom/point.hpp"
#include "specstream/synth/rng.hpp"

namespace specstream::synth {

using Vec3 = std::array<double, 3>;

enum class Shape { kSphere, kTorus, kBumpyTorus, kTerrain, kPlane, kFlatCurved };

// "sphere", "torus", "bumpy-torus", "terrain", "plane", "flat-curved".
std::string_view shape_name(Shape shape);
std::optional<Shape> parse_shape(std::string_view name);
const std::vector<Shape>& all_shapes();

struct ClosestPoint {
  Vec3 point{};   // closest point on the surface
  Vec3 normal{};  // exact unit normal there (the surface's outward / upward orientation)
  double signed_distance = 0;  // (p - point) . normal
  bool converged = true;       // false if the iteration hit its limit (reported, never hidden)
};

class Surface {
 public:
  virtual ~Surface() = default;
  virtual Shape shape() const = 0;
  // Width of the Gaussian blur applied, in model units (0 = the true surface).
  double blur() const { return blur_; }
  // A box that contains the unblurred surface (conservative for the displaced shapes; the
  // same for every blur, so relative parameters keep one meaning). Its diagonal is the unit
  // of every relative parameter (noise, blur) and of relative errors.
  virtual Box3 bounds() const = 0;
  double diagonal() const { return bounds().diagonal(); }

  // Fills out[0..n) with points drawn uniformly by area, with exact unit normals in n[] and
  // all other fields zero. One virtual call per batch; the inner loop is not virtual.
  virtual void sample(Rng& rng, Point* out, size_t n) const = 0;

  virtual ClosestPoint closest(const Vec3& p) const = 0;
  double distance(const Vec3& p) const;  // unsigned
  Vec3 normal_at_closest(const Vec3& p) const { return closest(p).normal; }

 protected:
  explicit Surface(double blur) : blur_(blur) {}
  double blur_;
};

// The surface of `shape`, blurred by a Gaussian of width `blur_model_units` (ignored by the
// sphere, torus and plane, which have no detail to blur).
std::unique_ptr<Surface> make_shape(Shape shape, double blur_model_units = 0);
// Whether a blur changes this shape at all.
bool shape_has_detail(Shape shape);

// ---- Known components, exposed so tests can check the blur rule ----------------------------
// A height-field sinusoid: amplitude * sin(2 pi (kx x + ky y) + phase); k in cycles per unit.
struct Wave2 {
  double kx, ky, amplitude, phase;
};
// A torus bump: amplitude * sin(m theta + n phi + phase), displacing along the torus normal.
struct TorusBump {
  int m, n;
  double amplitude, phase;
};
// Spatial frequency (cycles per unit length) that the blur rule uses for a torus bump.
double torus_bump_frequency(const TorusBump& b);
// Attenuation of a sinusoid of spatial frequency f under a Gaussian blur of width w.
double blur_attenuation(double f, double w);

// Parameters of the fixed shapes (model units).
inline constexpr double kSphereRadius = 1.0;
inline constexpr double kTorusMajor = 1.0;
inline constexpr double kTorusMinor = 0.35;
inline constexpr double kFieldHalfWidth = 1.0;  // height fields live over [-1, 1]^2
const std::vector<TorusBump>& bumpy_torus_bumps();
const std::vector<Wave2>& terrain_waves();
const std::vector<Wave2>& flat_curved_waves();

}  // namespace specstream::synth
