// Region parsing and weights (see region.hpp).
#include "specstream/spectral/region.hpp"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

#include "specstream/core/error.hpp"

namespace specstream::spectral {

std::string region_syntax_help() {
  return "Region syntax:\n"
         "  sphere:X,Y,Z,R[,edge=W]           ball of radius R about (X, Y, Z)\n"
         "  box:X0,Y0,Z0,X1,Y1,Z1[,edge=W]    axis-aligned box between two corners\n"
         "The filter fades in over a band of width W just inside the boundary (model units, or\n"
         "Ks = K mean point spacings; default R/4, or a quarter of the box's smallest half-side).\n"
         "Examples: sphere:0.1,0,0.3,0.25   box:-1,-1,0,1,1,0.5,edge=4s";
}

namespace {

[[noreturn]] void fail(const std::string& text, const std::string& why) {
  throw UsageError("bad region '" + text + "': " + why + "\n" + region_syntax_help());
}

std::string fmt(double x) {
  char b[64];
  std::snprintf(b, sizeof b, "%.9g", x);
  return b;
}

double number(const std::string& text, const std::string& v) {
  char* end = nullptr;
  const double x = std::strtod(v.c_str(), &end);
  if (v.empty() || end != v.c_str() + v.size() || !std::isfinite(x))
    fail(text, "'" + v + "' is not a number");
  return x;
}

}  // namespace

double Region::signed_distance(const Eigen::Vector3d& x) const {
  if (shape == Shape::kSphere) return (x - centre).norm() - radius;
  const Eigen::Vector3d c = 0.5 * (lo + hi), h = 0.5 * (hi - lo);
  const Eigen::Vector3d q = (x - c).cwiseAbs() - h;
  const double outside = q.cwiseMax(0.0).norm();
  const double inside = std::min(q.maxCoeff(), 0.0);
  return outside + inside;
}

double Region::weight(const Eigen::Vector3d& x, double spacing) const {
  const double d = -signed_distance(x);  // depth inside
  if (d <= 0) return 0;
  const double e = edge_relative ? edge * spacing : edge;
  if (!(e > 0) || d >= e) return 1;
  const double t = d / e;
  return t * t * (3 - 2 * t);
}

Region parse_region(const std::string& text_in) {
  std::string text = text_in;
  while (!text.empty() && std::isspace(static_cast<unsigned char>(text.back()))) text.pop_back();
  while (!text.empty() && std::isspace(static_cast<unsigned char>(text.front()))) text.erase(0, 1);
  const size_t colon = text.find(':');
  if (colon == std::string::npos) fail(text, "give a shape and its numbers, e.g. sphere:0,0,0,1");
  std::string name = text.substr(0, colon);
  for (auto& c : name) c = char(std::tolower(static_cast<unsigned char>(c)));
  std::vector<double> nums;
  Region r;
  bool have_edge = false;
  const std::string rest = text.substr(colon + 1);
  size_t pos = 0;
  while (pos <= rest.size()) {
    size_t comma = rest.find(',', pos);
    if (comma == std::string::npos) comma = rest.size();
    std::string item = rest.substr(pos, comma - pos);
    item.erase(std::remove_if(item.begin(), item.end(),
                              [](unsigned char c) { return std::isspace(c); }),
               item.end());
    pos = comma + 1;
    if (item.rfind("edge=", 0) == 0) {
      std::string v = item.substr(5);
      if (!v.empty() && (v.back() == 's' || v.back() == 'S')) {
        r.edge_relative = true;
        v.pop_back();
      }
      r.edge = number(text, v);
      if (!(r.edge > 0)) fail(text, "edge must be positive");
      have_edge = true;
      continue;
    }
    if (have_edge) fail(text, "edge= comes after the numbers");
    nums.push_back(number(text, item));
  }
  if (name == "sphere") {
    if (nums.size() != 4) fail(text, "a sphere takes 4 numbers X,Y,Z,R, got " +
                                          std::to_string(nums.size()));
    r.shape = Region::Shape::kSphere;
    r.centre = {nums[0], nums[1], nums[2]};
    r.radius = nums[3];
    if (!(r.radius > 0)) fail(text, "the radius must be positive");
    if (!have_edge) r.edge = r.radius / 4;
  } else if (name == "box") {
    if (nums.size() != 6) fail(text, "a box takes 6 numbers X0,Y0,Z0,X1,Y1,Z1, got " +
                                       std::to_string(nums.size()));
    r.shape = Region::Shape::kBox;
    for (int a = 0; a < 3; ++a) {
      r.lo[a] = std::min(nums[a], nums[a + 3]);
      r.hi[a] = std::max(nums[a], nums[a + 3]);
    }
    const double smallest_half = 0.5 * (r.hi - r.lo).minCoeff();
    if (!(smallest_half > 0)) fail(text, "the box has no volume");
    nums = {r.lo[0], r.lo[1], r.lo[2], r.hi[0], r.hi[1], r.hi[2]};
    if (!have_edge) r.edge = smallest_half / 4;
  } else {
    fail(text, "unknown shape '" + name + "' (sphere or box)");
  }
  std::string t = name + ":";
  for (size_t i = 0; i < nums.size(); ++i) {
    // (Appended in two steps: GCC 12 warns falsely (-Wrestrict) on `const char* + string`.)
    if (i) t += ',';
    t += fmt(nums[i]);
  }
  t += ",edge=" + fmt(r.edge) + (r.edge_relative ? "s" : "");
  r.text = t;
  return r;
}

}  // namespace specstream::spectral
