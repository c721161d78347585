// Pictures of point clouds and spectra: a software splat renderer, colour maps, a tiny bitmap
// font, and PNG files.
//
// Why our own renderer: the pictures in the docs and the `render` command must come out the
// same on every machine (no GPU, no window system), byte for byte, so tests can compare them.
//
// Rendering is two passes over a 64-bit z-buffer. Pass 1 splats every point as a disc of
// radius splat_scale x its local point spacing (projected to pixels) and keeps, per pixel, the
// smallest key (depth bits << 32 | point index) with an atomic min, so the image is the same
// whatever the thread count or scheduling (ties go to the lower index). Pass 2 shades each
// pixel from its winning point: the point's colour times a Lambert term from a light fixed
// to the camera (up-left-front), with the normal turned towards the viewer first so clouds
// with inconsistently oriented normals still shade correctly. No allocation per point.
//
//   auto spacing = render::local_spacing(points);
//   auto camera = render::fit_camera({points}, render::parse_view("auto"), 800, 600);
//   auto colors = render::colors_by_normal(points);
//   render::Image img(800, 600, render::kBackground);
//   render::render_points(points, colors, spacing, camera, {}, img);
//   render::write_png("out.png", img);
#pragma once

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "specstream/core/progress.hpp"
#include "specstream/geom/point.hpp"

namespace specstream::render {

struct Rgb {
  uint8_t r = 0, g = 0, b = 0;
  bool operator==(const Rgb&) const = default;
};
constexpr Rgb kBackground{255, 255, 255};

// 8-bit RGB image, rows top to bottom.
struct Image {
  int width = 0, height = 0;
  std::vector<uint8_t> rgb;

  Image() = default;
  Image(int w, int h, Rgb fill = kBackground);
  Rgb at(int x, int y) const {
    const uint8_t* q = &rgb[(size_t(y) * width + x) * 3];
    return {q[0], q[1], q[2]};
  }
  void set(int x, int y, Rgb c) {
    if (x < 0 || y < 0 || x >= width || y >= height) return;
    uint8_t* q = &rgb[(size_t(y) * width + x) * 3];
    q[0] = c.r, q[1] = c.g, q[2] = c.b;
  }
  // Copies `src` with its top-left corner at (x, y), clipped.
  void paste(const Image& src, int x, int y);
};

// Box-filters an image rendered at `factor` times the size (antialiasing). Width and height
// must be multiples of factor.
Image downsample(const Image& img, int factor);

// ---- PNG (libpng) ----------------------------------------------------------------------------
// Encoding is deterministic (no time or text chunks). write_png commits through AtomicFile.
std::vector<uint8_t> encode_png(const Image& img);
void write_png(const std::string& path, const Image& img);
// Decodes 8-bit RGB/RGBA/grey PNGs (for tests and --compare of pictures). Throws FormatError.
Image decode_png(const std::vector<uint8_t>& bytes, const std::string& name = "png");
Image read_png(const std::string& path);

// ---- camera ----------------------------------------------------------------------------------
enum class ViewKind { kAuto, kFront, kTop, kSide, kDirection };
struct ViewSpec {
  ViewKind kind = ViewKind::kAuto;
  Eigen::Vector3d direction{0, 0, -1};  // kDirection: the direction the camera looks along
  bool perspective = false;
  double fov_degrees = 30;  // perspective: vertical field of view before fitting
};
// "auto", "front" (looks along -z, +y up), "top" (looks along -y, -z up), "side" (looks along
// -x, +y up), or "x,y,z" (the viewing direction). Throws UsageError.
ViewSpec parse_view(const std::string& text, bool perspective = false);

struct Camera {
  Eigen::Vector3d eye = Eigen::Vector3d::Zero();
  Eigen::Vector3d right{1, 0, 0}, up{0, 1, 0}, forward{0, 0, -1};  // orthonormal
  bool perspective = false;
  double focal = 1;       // pixels per model unit (orthographic) or per unit at depth 1
  double cx = 0, cy = 0;  // pixel position of the optical axis
  int width = 0, height = 0;
  double near_depth = 0;  // perspective: points closer than this are not drawn

  // Pixel coordinates (x right, y down) and depth along `forward`; false if behind the camera.
  bool project(const double p[3], double& x, double& y, double& depth) const {
    const Eigen::Vector3d d(p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]);
    depth = d.dot(forward);
    const double a = d.dot(right), b = d.dot(up);
    if (perspective) {
      if (depth <= near_depth) return false;
      x = cx + focal * a / depth;
      y = cy - focal * b / depth;
    } else {
      x = cx + focal * a;
      y = cy - focal * b;
    }
    return true;
  }
  double pixels_per_unit(double depth) const { return perspective ? focal / depth : focal; }
};

// Camera for `view` that frames every point of every cloud (same camera for all, so a
// before/after pair is comparable) in a w x h image with `margin` (fraction) on each side.
// kAuto: a three-quarter view over the principal axes (mostly along the smallest axis, tilted
// towards the other two, the largest axis horizontal): flat scans are seen from their front,
// closed shapes show depth. Throws Error when there are no finite points.
Camera fit_camera(std::span<const std::span<const Point>> clouds, const ViewSpec& view, int w,
                  int h, double margin = 0.06);

// ---- local spacing and density ---------------------------------------------------------------
// Per-point spacing sqrt(1 / density), with the density k / (pi r_k^2) from the distance r_k
// to the k-th nearest neighbour: exact search in a hashed uniform grid (cells ~1.5 r_k of the
// typical density, searched in growing shells of cells; a point with fewer than k neighbours
// within 8 cells gets the median spacing). Parallel, deterministic. Also returns the median
// spacing in *global if given.
std::vector<float> local_spacing(std::span<const Point> points, int k = 8,
                                 double* global = nullptr);
// The same pass, optionally with a normal per point from a plane fit to the point and its k
// neighbours (unoriented; zero where fewer than 2 neighbours were found). Shading with these
// shows the geometry as it is, noise included, whatever normals the file carries.
struct LocalGeometry {
  std::vector<float> spacing;
  std::vector<std::array<float, 3>> normals;  // empty unless asked for
  double global = 0;                          // median spacing
};
LocalGeometry local_geometry(std::span<const Point> points, int k = 8, bool normals = false);

// ---- colours ---------------------------------------------------------------------------------
Rgb normal_color(const float n[3]);  // (n + 1) / 2 as RGB: +x red, +y green, +z blue
Rgb hashed_color(uint32_t id);       // distinct, saturated colours for ids (patches)
Rgb diverging_color(double t);       // t in [-1, 1]: blue - white - red
Rgb sequential_color(double t);      // t in [0, 1]: dark blue - teal - yellow (perceptual)

std::vector<Rgb> colors_by_normal(std::span<const Point> points);
std::vector<Rgb> colors_by_rgb(std::span<const Point> points);
std::vector<Rgb> colors_by_id(std::span<const uint32_t> ids);
// Maps values to colours: diverging (symmetric range [-hi, hi]) or sequential [lo, hi].
std::vector<Rgb> colors_by_value(std::span<const float> values, double lo, double hi,
                                 bool diverging);
// Value at quantile q (0..1) of the finite values (nth_element on a copy).
double quantile(std::span<const float> values, double q);

// ---- rendering -------------------------------------------------------------------------------
struct RenderParams {
  // Disc radius = splat_scale x local spacing. Random (area-uniform) samples leave a fraction
  // exp(-pi scale^2) of the surface uncovered: 4% at 1.0, 0.08% at 1.5.
  double splat_scale = 1.5;
  double min_radius_px = 0.7; // splats never smaller than this (so far views stay solid)
  double max_radius_px = 24;  // nor larger (a stray outlier must not paint the image)
  bool shade = true;          // Lambert shading; off for colour-by-normal pictures
  double ambient = 0.3;
};

// Splats points (colours[i] for point i, or a light grey when empty; spacing[i] from
// local_spacing) into `img` (its size must match the camera's). Points without a usable
// normal are drawn unshaded. Advances `progress` by one unit per point if given.
void render_points(std::span<const Point> points, std::span<const Rgb> colors,
                   std::span<const float> spacing, const Camera& camera,
                   const RenderParams& params, Image& img, Progress* progress = nullptr);

// ---- drawing: text, shapes, legends ----------------------------------------------------------
// A built-in 5x7 font: digits, A-Z (lower case drawn as upper), space and . , - + % = : / ( ) _
// (unknown characters are drawn as a box). `scale` multiplies the pixel size.
void draw_text(Image& img, int x, int y, const std::string& text, Rgb color, int scale = 1);
int text_width(const std::string& text, int scale = 1);
void draw_line(Image& img, double x0, double y0, double x1, double y1, Rgb color);
void draw_circle(Image& img, double cx, double cy, double radius, Rgb color);
void fill_rect(Image& img, int x, int y, int w, int h, Rgb color);
// Horizontal colour bar at (x, y) with the colour map and labels at the ends and middle.
void draw_colorbar(Image& img, int x, int y, int w, int h, bool diverging,
                   const std::string& left, const std::string& middle, const std::string& right);
// Compact number for labels: "0.0012", "-3.5e-05", "120".
std::string format_value(double v);

// ---- spectrum pictures -----------------------------------------------------------------------
// A centred power image: value[j * n + i] is the power at frequency ((i - n/2) * df,
// (j - n/2) * df) (j up), any non-negative scale. Drawn as log power normalised to its maximum
// (black = 1e-`decades` of the max, white = the max) with circles at the given radii
// (frequency units) labelled with their text, and an axis note.
struct SpectrumPlot {
  int n = 0;
  double df = 1;
  std::vector<float> power;
  std::vector<std::pair<double, std::string>> circles;
  double decades = 6;
  std::string title;
};
Image draw_spectrum(const SpectrumPlot& plot, int size);

// A 1-D curve: log10(y) against x, with the x positions of `marks` drawn as labelled vertical
// lines (e.g. the 90% / 99% energy frequencies).
Image draw_log_curve(std::span<const double> x, std::span<const double> y,
                     std::span<const std::pair<double, std::string>> marks,
                     const std::string& title, const std::string& x_label, int w, int h);

}  // namespace specstream::render
