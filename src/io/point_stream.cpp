// Format dispatch: by extension, else by sniffing the first bytes.
#include "specstream/io/point_stream.hpp"

#include <algorithm>
#include <cctype>

#include "io/readers.hpp"

namespace specstream::io {

namespace {

std::string lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  return s;
}

}  // namespace

void PointReader::skip(uint64_t n) {
  // Bounded scratch: 4096 points (~200 KiB), whatever n is.
  std::vector<Point> scratch(static_cast<size_t>(std::min<uint64_t>(n, 4096)));
  while (n > 0) {
    const size_t got = read(scratch.data(), static_cast<size_t>(std::min<uint64_t>(n, scratch.size())));
    if (got == 0) return;
    n -= got;
  }
}

std::string format_from_extension(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  const size_t dot = path.find_last_of('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return "";
  const std::string ext = lower(path.substr(dot + 1));
  if (ext == "ply" || ext == "xyz" || ext == "pts" || ext == "txt" || ext == "csv" || ext == "pwn" ||
      ext == "off" || ext == "las" || ext == "laz" || ext == "ptx")
    return ext;
  return "";
}

std::unique_ptr<PointReader> open_point_reader(const std::string& path,
                                               const ReadOptions& options) {
  return open_point_reader(fileio::open_file_source(path), format_from_extension(path), options);
}

std::unique_ptr<PointReader> open_point_reader(std::unique_ptr<fileio::ByteSource> source,
                                               const std::string& format_hint,
                                               const ReadOptions& options) {
  auto in = std::make_unique<detail::InputBuffer>(std::move(source), options.buffer_bytes);
  std::string hint = lower(format_hint);
  if (!hint.empty() && hint.front() == '.') hint.erase(0, 1);
  if (hint != "ply" && hint != "xyz" && hint != "pts" && hint != "txt" && hint != "csv" && hint != "pwn" &&
      hint != "off" && hint != "las" && hint != "laz" && hint != "ptx")
    hint = format_from_extension(hint);
  const size_t avail = in->fill(64);
  if (avail == 0) throw FormatError::in_file(in->name(), "file is empty; expected a point cloud");
  if (hint.empty()) {
    // Sniff: "ply" on the first line, or an OFF keyword ([ST][C][N]OFF) as the first word.
    const std::string_view head(in->data(), avail);
    if (head.substr(0, 3) == "ply" && (avail == 3 || head[3] == '\n' || head[3] == '\r'))
      hint = "ply";
    else if (head.substr(0, 4) == "LASF")
      hint = "las";
    else {
      size_t i = 0;
      while (i < head.size() && std::isalpha(static_cast<unsigned char>(head[i]))) ++i;
      const std::string_view word = head.substr(0, i);
      if (i < head.size() && word.size() >= 3 && word.substr(word.size() - 3) == "OFF" &&
          word.size() <= 7 && (std::isspace(static_cast<unsigned char>(head[i]))))
        hint = "off";
    }
    if (hint.empty())
      throw FormatError::in_file(in->name(),
                                 "unknown format; expected a .ply, .xyz, .pts, .txt, .csv or "
                                 ".off file, or content starting with 'ply' or 'OFF'");
  }
  if (hint == "ply") return detail::make_ply_reader(std::move(in), options);
  if (hint == "off") return detail::make_off_reader(std::move(in), options);
  // A .laz name, or a LAS header with the compression bit (las_reader.cpp), is refused.
  if (hint == "laz")
    throw FormatError::in_file(in->name(), "LAZ (compressed LAS) is not supported; expected an "
                                           "uncompressed .las file");
  if (hint == "las") return detail::make_las_reader(std::move(in), options);
  if (hint == "ptx") return detail::make_ptx_reader(std::move(in), options);
  return detail::make_xyz_reader(std::move(in), options, hint == "pts");
}

}  // namespace specstream::io
