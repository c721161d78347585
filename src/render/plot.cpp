// Spectrum pictures: a centred log power image with energy circles, and a 1-D log curve.
#include <algorithm>
#include <cmath>

#include "specstream/core/error.hpp"
#include "specstream/render/render.hpp"

namespace specstream::render {
namespace {

const Rgb kInk{30, 30, 30};
const Rgb kMark{230, 80, 20};

}  // namespace

Image draw_spectrum(const SpectrumPlot& plot, int size) {
  if (plot.n <= 0 || plot.power.size() != size_t(plot.n) * plot.n)
    throw Error("draw_spectrum: power must be n x n");
  size = std::max(size, 96);
  const int top = 22, bottom = 22, side = 10;
  const int area = std::min(size - 2 * side, size - top - bottom);
  Image img(size, area + top + bottom, kBackground);
  const int x0 = (size - area) / 2, y0 = top;
  float pmax = 0;
  for (float p : plot.power)
    if (std::isfinite(p)) pmax = std::max(pmax, p);
  const double lmax = std::log10(std::max(double(pmax), 1e-300));
  const int n = plot.n, half = n / 2;
  for (int py = 0; py < area; ++py)
    for (int px = 0; px < area; ++px) {
      // Pixel centre -> frequency index, nearest coefficient (j axis points up).
      const int i = std::clamp(int(std::floor((px + 0.5) * n / area)), 0, n - 1);
      const int j = std::clamp(n - 1 - int(std::floor((py + 0.5) * n / area)), 0, n - 1);
      const double p = plot.power[size_t(j) * n + i];
      const double v = p > 0 ? std::log10(p) - lmax : -plot.decades;
      const double t = std::clamp(1 + v / plot.decades, 0.0, 1.0);
      const uint8_t g = uint8_t(std::lround(255 * t));
      img.set(x0 + px, y0 + py, {g, g, g});
    }
  // Frequency (0, 0) sits at index (half, half); one index is `area / n` pixels.
  const double px_per_index = double(area) / n;
  const double ccx = x0 + (half + 0.5) * px_per_index, ccy = y0 + (n - half - 0.5) * px_per_index;
  for (size_t c = 0; c < plot.circles.size(); ++c) {
    const double r = plot.circles[c].first / plot.df * px_per_index;
    if (!(r > 0)) continue;
    draw_circle(img, ccx, ccy, r, kMark);
    // Labels on alternating diagonals so neighbouring circles do not overwrite each other.
    const double a = (c % 2 == 0 ? -M_PI / 4 : M_PI / 4 + M_PI / 2) + 0.12 * double(c / 2);
    const std::string& label = plot.circles[c].second;
    const int lx = int(ccx + (r + 3) * std::cos(a)) - (std::cos(a) < 0 ? text_width(label) : 0);
    const int ly = int(ccy + (r + 3) * std::sin(a)) - (std::sin(a) < 0 ? 7 : 0);
    fill_rect(img, lx - 1, ly - 1, text_width(label) + 2, 9, {0, 0, 0});
    draw_text(img, lx, ly, label, {255, 190, 60});
  }
  draw_text(img, x0, 6, plot.title, kInk);
  const std::string note = "FMAX " + format_value(half * plot.df) + " CYCLES/UNIT, " +
                           format_value(plot.decades) + " DECADES";
  draw_text(img, x0, y0 + area + 8, note, kInk);
  return img;
}

Image draw_log_curve(std::span<const double> x, std::span<const double> y,
                     std::span<const std::pair<double, std::string>> marks,
                     const std::string& title, const std::string& x_label, int w, int h) {
  if (x.size() != y.size()) throw Error("draw_log_curve: x and y differ in length");
  w = std::max(w, 160), h = std::max(h, 120);
  Image img(w, h, kBackground);
  const int left = 62, right = 14, top = 24, bottom = 34;
  const int pw = w - left - right, ph = h - top - bottom;
  double xmax = 0, ymin = 1e300, ymax = -1e300;
  for (size_t i = 0; i < x.size(); ++i) {
    xmax = std::max(xmax, x[i]);
    if (y[i] > 0 && std::isfinite(y[i])) {
      ymin = std::min(ymin, std::log10(y[i]));
      ymax = std::max(ymax, std::log10(y[i]));
    }
  }
  if (ymin > ymax) ymin = -1, ymax = 0;
  double lo = std::floor(ymin), hi = std::ceil(ymax);
  if (hi <= lo) hi = lo + 1;
  if (!(xmax > 0)) xmax = 1;
  auto to_px = [&](double xv, double ly) {
    return std::pair<double, double>(left + xv / xmax * pw, top + (hi - ly) / (hi - lo) * ph);
  };
  // Decade grid lines with labels.
  const int step = std::max(1, int((hi - lo) / 8));
  for (double d = lo; d <= hi + 1e-9; d += step) {
    const auto [gx, gy] = to_px(0, d);
    (void)gx;
    draw_line(img, left, gy, left + pw, gy, {225, 225, 225});
    const std::string label = "1E" + std::to_string(int(d));
    draw_text(img, left - 6 - text_width(label), int(gy) - 3, label, kInk);
  }
  for (int k = 0; k <= 4; ++k) {
    const double xv = xmax * k / 4;
    const auto [gx, gy] = to_px(xv, lo);
    (void)gy;
    draw_line(img, gx, top, gx, top + ph, {235, 235, 235});
    const std::string label = format_value(xv);
    draw_text(img, int(gx) - text_width(label) / 2, top + ph + 6, label, kInk);
  }
  draw_line(img, left, top, left, top + ph, kInk);
  draw_line(img, left, top + ph, left + pw, top + ph, kInk);
  for (size_t m = 0; m < marks.size(); ++m) {
    const auto [mx, my] = to_px(marks[m].first, lo);
    (void)my;
    for (int yy = top; yy < top + ph; yy += 6) draw_line(img, mx, yy, mx, yy + 3, kMark);
    draw_text(img, int(mx) + 3, top + 4 + int(m % 3) * 10, marks[m].second, kMark);
  }
  bool have = false;
  double px0 = 0, py0 = 0;
  for (size_t i = 0; i < x.size(); ++i) {
    if (!(y[i] > 0) || !std::isfinite(y[i])) {
      have = false;
      continue;
    }
    const auto [px, py] = to_px(x[i], std::log10(y[i]));
    if (have) {
      draw_line(img, px0, py0, px, py, {20, 70, 170});
      draw_line(img, px0, py0 + 1, px, py + 1, {20, 70, 170});
    }
    px0 = px, py0 = py, have = true;
  }
  draw_text(img, left, 8, title, kInk);
  draw_text(img, left + pw - text_width(x_label), top + ph + 20, x_label, kInk);
  return img;
}

}  // namespace specstream::render
