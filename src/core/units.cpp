#include "specstream/core/units.hpp"

#include <cmath>
#include <cstdio>
#include <cstdlib>

#include "specstream/core/error.hpp"

namespace specstream {
namespace {

double parse_number_prefix(const std::string& text, size_t& pos, const char* what) {
  const char* begin = text.c_str();
  char* end = nullptr;
  double v = std::strtod(begin, &end);
  if (end == begin || !std::isfinite(v) || v < 0)
    throw UsageError("invalid " + std::string(what) + " '" + text + "'");
  pos = static_cast<size_t>(end - begin);
  return v;
}

}  // namespace

uint64_t parse_byte_size(const std::string& text) {
  size_t pos = 0;
  double v = parse_number_prefix(text, pos, "size");
  std::string unit = text.substr(pos);
  double mult = 1;
  if (unit.empty() || unit == "B") mult = 1;
  else if (unit == "KiB" || unit == "K" || unit == "k") mult = 1024.0;
  else if (unit == "MiB" || unit == "M") mult = 1024.0 * 1024;
  else if (unit == "GiB" || unit == "G") mult = 1024.0 * 1024 * 1024;
  else if (unit == "TiB" || unit == "T") mult = 1024.0 * 1024 * 1024 * 1024;
  else if (unit == "KB" || unit == "kB") mult = 1e3;
  else if (unit == "MB") mult = 1e6;
  else if (unit == "GB") mult = 1e9;
  else if (unit == "TB") mult = 1e12;
  else
    throw UsageError("invalid size '" + text +
                     "': expected a number with an optional unit (B, KiB, MiB, GiB, KB, MB, GB)");
  return static_cast<uint64_t>(std::llround(v * mult));
}

uint64_t parse_count(const std::string& text) {
  size_t pos = 0;
  double v = parse_number_prefix(text, pos, "count");
  std::string unit = text.substr(pos);
  double mult = 1;
  if (unit.empty()) mult = 1;
  else if (unit == "k" || unit == "K") mult = 1e3;
  else if (unit == "M") mult = 1e6;
  else if (unit == "G") mult = 1e9;
  else
    throw UsageError("invalid count '" + text + "': expected a number with an optional k, M or G");
  return static_cast<uint64_t>(std::llround(v * mult));
}

std::string format_bytes(uint64_t bytes) {
  const char* units[] = {"B", "KiB", "MiB", "GiB", "TiB"};
  double v = static_cast<double>(bytes);
  int u = 0;
  while (v >= 1024 && u < 4) {
    v /= 1024;
    ++u;
  }
  char buf[32];
  std::snprintf(buf, sizeof buf, u == 0 ? "%.0f %s" : "%.1f %s", v, units[u]);
  return buf;
}

}  // namespace specstream
