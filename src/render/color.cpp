// Colour maps and per-point colour arrays.
#include <algorithm>
#include <cmath>

#include "specstream/render/render.hpp"

namespace specstream::render {
namespace {

uint8_t to_byte(double v) { return uint8_t(std::lround(std::clamp(v, 0.0, 1.0) * 255.0)); }

// Piecewise-linear interpolation through control colours at equal spacing.
template <size_t N>
Rgb ramp(const double (&stops)[N][3], double t) {
  t = std::clamp(std::isfinite(t) ? t : 0.0, 0.0, 1.0) * (N - 1);
  const size_t i = std::min<size_t>(size_t(t), N - 2);
  const double f = t - double(i);
  return {to_byte(stops[i][0] + f * (stops[i + 1][0] - stops[i][0])),
          to_byte(stops[i][1] + f * (stops[i + 1][1] - stops[i][1])),
          to_byte(stops[i][2] + f * (stops[i + 1][2] - stops[i][2]))};
}

// HSV (h in [0, 1)) to RGB.
Rgb hsv(double h, double s, double v) {
  h = (h - std::floor(h)) * 6.0;
  const int i = int(h) % 6;
  const double f = h - std::floor(h);
  const double p = v * (1 - s), q = v * (1 - s * f), t = v * (1 - s * (1 - f));
  double r = v, g = t, b = p;
  switch (i) {
    case 0: r = v, g = t, b = p; break;
    case 1: r = q, g = v, b = p; break;
    case 2: r = p, g = v, b = t; break;
    case 3: r = p, g = q, b = v; break;
    case 4: r = t, g = p, b = v; break;
    default: r = v, g = p, b = q; break;
  }
  return {to_byte(r), to_byte(g), to_byte(b)};
}

uint64_t mix64(uint64_t x) {
  x ^= x >> 33;
  x *= 0xff51afd7ed558ccdULL;
  x ^= x >> 33;
  x *= 0xc4ceb9fe1a85ec53ULL;
  x ^= x >> 33;
  return x;
}

}  // namespace

Rgb normal_color(const float n[3]) {
  return {to_byte(0.5 * (n[0] + 1)), to_byte(0.5 * (n[1] + 1)), to_byte(0.5 * (n[2] + 1))};
}

Rgb hashed_color(uint32_t id) {
  // Hue from a hash, so neighbouring ids (usually neighbouring patches) rarely look alike;
  // saturation and value vary a little too, which separates equal hues.
  const uint64_t h = mix64(uint64_t(id) + 0x9e3779b97f4a7c15ULL);
  const double hue = double(h & 0xffff) / 65536.0;
  const double sat = 0.55 + 0.4 * double((h >> 16) & 0xff) / 255.0;
  const double val = 0.75 + 0.25 * double((h >> 24) & 0xff) / 255.0;
  return hsv(hue, sat, val);
}

Rgb diverging_color(double t) {
  // Blue - white - red, darker at the ends so the extremes read on a white background.
  static const double stops[5][3] = {{0.02, 0.19, 0.58},
                                     {0.40, 0.66, 0.92},
                                     {0.97, 0.97, 0.97},
                                     {0.94, 0.45, 0.35},
                                     {0.60, 0.02, 0.10}};
  return ramp(stops, 0.5 * (t + 1));
}

Rgb sequential_color(double t) {
  // Close to the "viridis" ramp: lightness rises monotonically, readable in grey.
  static const double stops[6][3] = {{0.267, 0.005, 0.329}, {0.254, 0.265, 0.530},
                                     {0.164, 0.471, 0.558}, {0.134, 0.659, 0.518},
                                     {0.478, 0.821, 0.318}, {0.993, 0.906, 0.144}};
  return ramp(stops, t);
}

std::vector<Rgb> colors_by_normal(std::span<const Point> points) {
  std::vector<Rgb> c(points.size());
  for (size_t i = 0; i < points.size(); ++i) c[i] = normal_color(points[i].n);
  return c;
}

std::vector<Rgb> colors_by_rgb(std::span<const Point> points) {
  std::vector<Rgb> c(points.size());
  for (size_t i = 0; i < points.size(); ++i)
    c[i] = {points[i].rgb[0], points[i].rgb[1], points[i].rgb[2]};
  return c;
}

std::vector<Rgb> colors_by_id(std::span<const uint32_t> ids) {
  std::vector<Rgb> c(ids.size());
  for (size_t i = 0; i < ids.size(); ++i) c[i] = hashed_color(ids[i]);
  return c;
}

std::vector<Rgb> colors_by_value(std::span<const float> values, double lo, double hi,
                                 bool diverging) {
  std::vector<Rgb> c(values.size());
  const double range = hi > lo ? hi - lo : 1.0;
  for (size_t i = 0; i < values.size(); ++i) {
    const double t = (double(values[i]) - lo) / range;
    c[i] = diverging ? diverging_color(2 * t - 1) : sequential_color(t);
  }
  return c;
}

double quantile(std::span<const float> values, double q) {
  std::vector<float> v;
  v.reserve(values.size());
  for (float x : values)
    if (std::isfinite(x)) v.push_back(x);
  if (v.empty()) return 0.0;
  const size_t k = std::min(v.size() - 1, size_t(std::clamp(q, 0.0, 1.0) * double(v.size() - 1)));
  std::nth_element(v.begin(), v.begin() + k, v.end());
  return v[k];
}

}  // namespace specstream::render
