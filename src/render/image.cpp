// Image buffer, PNG files (libpng's simplified API: no setjmp, no time chunks, so the same
// image always encodes to the same bytes), the 5x7 font and simple 2-D drawing.
#include <png.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/render/render.hpp"

namespace specstream::render {

Image::Image(int w, int h, Rgb fill) : width(w), height(h), rgb(size_t(w) * h * 3) {
  for (size_t i = 0; i < size_t(w) * h; ++i) {
    rgb[3 * i] = fill.r;
    rgb[3 * i + 1] = fill.g;
    rgb[3 * i + 2] = fill.b;
  }
}

void Image::paste(const Image& src, int x, int y) {
  for (int j = 0; j < src.height; ++j) {
    const int ty = y + j;
    if (ty < 0 || ty >= height) continue;
    for (int i = 0; i < src.width; ++i) set(x + i, ty, src.at(i, j));
  }
}

Image downsample(const Image& img, int factor) {
  if (factor <= 1) return img;
  if (img.width % factor || img.height % factor)
    throw Error("downsample: image size is not a multiple of the factor");
  Image out(img.width / factor, img.height / factor);
  const int f2 = factor * factor;
  for (int y = 0; y < out.height; ++y)
    for (int x = 0; x < out.width; ++x) {
      int sum[3] = {0, 0, 0};
      for (int j = 0; j < factor; ++j)
        for (int i = 0; i < factor; ++i) {
          const Rgb c = img.at(x * factor + i, y * factor + j);
          sum[0] += c.r, sum[1] += c.g, sum[2] += c.b;
        }
      out.set(x, y, {uint8_t((sum[0] + f2 / 2) / f2), uint8_t((sum[1] + f2 / 2) / f2),
                     uint8_t((sum[2] + f2 / 2) / f2)});
    }
  return out;
}

// ---- PNG ---------------------------------------------------------------------------------------

std::vector<uint8_t> encode_png(const Image& img) {
  if (img.width <= 0 || img.height <= 0) throw Error("cannot encode an empty image as PNG");
  png_image image;
  std::memset(&image, 0, sizeof image);
  image.version = PNG_IMAGE_VERSION;
  image.width = png_uint_32(img.width);
  image.height = png_uint_32(img.height);
  image.format = PNG_FORMAT_RGB;
  png_alloc_size_t size = 0;
  if (!png_image_write_to_memory(&image, nullptr, &size, 0, img.rgb.data(), 0, nullptr))
    throw Error(std::string("PNG encoding failed: ") + image.message);
  std::vector<uint8_t> out(size);
  if (!png_image_write_to_memory(&image, out.data(), &size, 0, img.rgb.data(), 0, nullptr))
    throw Error(std::string("PNG encoding failed: ") + image.message);
  out.resize(size);
  return out;
}

void write_png(const std::string& path, const Image& img) {
  const std::vector<uint8_t> bytes = encode_png(img);
  fileio::AtomicFile f(path);
  f.write(bytes.data(), bytes.size());
  f.commit();
}

Image decode_png(const std::vector<uint8_t>& bytes, const std::string& name) {
  png_image image;
  std::memset(&image, 0, sizeof image);
  image.version = PNG_IMAGE_VERSION;
  if (!png_image_begin_read_from_memory(&image, bytes.data(), bytes.size()))
    throw FormatError::in_file(name, std::string("not a readable PNG: ") + image.message);
  image.format = PNG_FORMAT_RGB;
  if (image.width == 0 || image.height == 0 || image.width > 65536 || image.height > 65536) {
    png_image_free(&image);
    throw FormatError::in_file(name, "PNG size out of range");
  }
  Image img;
  img.width = int(image.width);
  img.height = int(image.height);
  img.rgb.resize(PNG_IMAGE_SIZE(image));
  // Background for images with alpha: white, like the renderer's background.
  png_color background{255, 255, 255};
  if (!png_image_finish_read(&image, &background, img.rgb.data(), 0, nullptr)) {
    png_image_free(&image);
    throw FormatError::in_file(name, std::string("PNG decoding failed: ") + image.message);
  }
  return img;
}

Image read_png(const std::string& path) {
  const int fd = fileio::open_for_read(path);
  std::vector<uint8_t> bytes;
  uint8_t buf[1 << 16];
  try {
    while (size_t n = fileio::read_some(fd, buf, sizeof buf, path))
      bytes.insert(bytes.end(), buf, buf + n);
  } catch (...) {
    fileio::close_fd(fd);
    throw;
  }
  fileio::close_fd(fd);
  return decode_png(bytes, path);
}

// ---- font --------------------------------------------------------------------------------------
namespace {

struct Glyph {
  char c;
  uint8_t rows[7];  // 5 bits a row, bit 4 = leftmost column
};

constexpr Glyph kFont[] = {
    {'0', {0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E}},
    {'1', {0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E}},
    {'2', {0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F}},
    {'3', {0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E}},
    {'4', {0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02}},
    {'5', {0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E}},
    {'6', {0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E}},
    {'7', {0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08}},
    {'8', {0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E}},
    {'9', {0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C}},
    {'A', {0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11}},
    {'B', {0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E}},
    {'C', {0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E}},
    {'D', {0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C}},
    {'E', {0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F}},
    {'F', {0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10}},
    {'G', {0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F}},
    {'H', {0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11}},
    {'I', {0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E}},
    {'J', {0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C}},
    {'K', {0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11}},
    {'L', {0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F}},
    {'M', {0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11}},
    {'N', {0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11}},
    {'O', {0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E}},
    {'P', {0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10}},
    {'Q', {0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D}},
    {'R', {0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11}},
    {'S', {0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E}},
    {'T', {0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04}},
    {'U', {0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E}},
    {'V', {0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04}},
    {'W', {0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A}},
    {'X', {0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11}},
    {'Y', {0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04}},
    {'Z', {0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F}},
    {' ', {0, 0, 0, 0, 0, 0, 0}},
    {'.', {0, 0, 0, 0, 0, 0x0C, 0x0C}},
    {',', {0, 0, 0, 0, 0x0C, 0x04, 0x08}},
    {'-', {0, 0, 0, 0x1F, 0, 0, 0}},
    {'+', {0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0}},
    {'%', {0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03}},
    {'=', {0, 0, 0x1F, 0, 0x1F, 0, 0}},
    {':', {0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0}},
    {'/', {0, 0x01, 0x02, 0x04, 0x08, 0x10, 0}},
    {'(', {0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02}},
    {')', {0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08}},
    {'_', {0, 0, 0, 0, 0, 0, 0x1F}},
};
constexpr Glyph kUnknown{'?', {0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F}};

const Glyph& glyph(char c) {
  if (c >= 'a' && c <= 'z') c = char(c - 'a' + 'A');
  for (const Glyph& g : kFont)
    if (g.c == c) return g;
  return kUnknown;
}

}  // namespace

int text_width(const std::string& text, int scale) {
  return text.empty() ? 0 : int(text.size()) * 6 * scale - scale;
}

void draw_text(Image& img, int x, int y, const std::string& text, Rgb color, int scale) {
  for (size_t k = 0; k < text.size(); ++k) {
    const Glyph& g = glyph(text[k]);
    const int gx = x + int(k) * 6 * scale;
    for (int row = 0; row < 7; ++row)
      for (int col = 0; col < 5; ++col)
        if (g.rows[row] & (0x10 >> col))
          fill_rect(img, gx + col * scale, y + row * scale, scale, scale, color);
  }
}

void fill_rect(Image& img, int x, int y, int w, int h, Rgb color) {
  for (int j = std::max(0, y); j < std::min(img.height, y + h); ++j)
    for (int i = std::max(0, x); i < std::min(img.width, x + w); ++i) img.set(i, j, color);
}

void draw_line(Image& img, double x0, double y0, double x1, double y1, Rgb color) {
  const int steps = int(std::ceil(std::max(std::abs(x1 - x0), std::abs(y1 - y0)))) + 1;
  for (int s = 0; s <= steps; ++s) {
    const double t = double(s) / steps;
    img.set(int(std::lround(x0 + t * (x1 - x0))), int(std::lround(y0 + t * (y1 - y0))), color);
  }
}

void draw_circle(Image& img, double cx, double cy, double radius, Rgb color) {
  const int steps = std::max(16, int(2 * M_PI * radius * 1.5));
  for (int s = 0; s < steps; ++s) {
    const double a = 2 * M_PI * s / steps;
    img.set(int(std::lround(cx + radius * std::cos(a))), int(std::lround(cy + radius * std::sin(a))),
            color);
  }
}

std::string format_value(double v) {
  char buf[32];
  const double a = std::abs(v);
  if (a == 0)
    return "0";
  else if (a >= 1e5 || a < 1e-3)
    std::snprintf(buf, sizeof buf, "%.2e", v);
  else if (a >= 100)
    std::snprintf(buf, sizeof buf, "%.0f", v);
  else
    std::snprintf(buf, sizeof buf, "%.3g", v);
  return buf;
}

void draw_colorbar(Image& img, int x, int y, int w, int h, bool diverging,
                   const std::string& left, const std::string& middle, const std::string& right) {
  for (int i = 0; i < w; ++i) {
    const double t = w > 1 ? double(i) / (w - 1) : 0.0;
    const Rgb c = diverging ? diverging_color(2 * t - 1) : sequential_color(t);
    fill_rect(img, x + i, y, 1, h, c);
  }
  const Rgb ink{40, 40, 40};
  const int ty = y + h + 4;
  draw_text(img, x, ty, left, ink);
  draw_text(img, x + (w - text_width(middle)) / 2, ty, middle, ink);
  draw_text(img, x + w - text_width(right), ty, right, ink);
}

}  // namespace specstream::render
