// Text readers: XYZ / PTS / TXT / CSV (one point per line, layout chosen from the column count
// of the first data line) and OFF (vertices only; faces are never read).
#include <cmath>
#include <cstdio>

#include "io/readers.hpp"

namespace specstream::io::detail {

std::string describe_invalid(const Point& q, Invalid why) {
  char buf[160];
  if (why == Invalid::Position)
    std::snprintf(buf, sizeof buf, "non-finite position (%g %g %g); expected finite coordinates",
                  q.p[0], q.p[1], q.p[2]);
  else
    std::snprintf(buf, sizeof buf,
                  "unusable normal (%g %g %g), zero or non-finite; expected a non-zero finite "
                  "normal",
                  double(q.n[0]), double(q.n[1]), double(q.n[2]));
  return buf;
}

namespace {

uint8_t text_colour(double v) {
  if (!(v > 0)) return 0;
  if (v >= 255) return 255;
  return static_cast<uint8_t>(std::lround(v));
}

// Strips a `#` comment; returns the data part.
std::string_view strip_comment(std::string_view line) {
  const size_t h = line.find('#');
  return h == std::string_view::npos ? line : line.substr(0, h);
}

// Shared by both text readers: the policy and the bookkeeping of one line-based stream.
class TextReaderBase : public PointReader {
 public:
  TextReaderBase(std::unique_ptr<InputBuffer> in, const ReadOptions& options)
      : in_(std::move(in)), options_(options) {}
  const CloudInfo& info() const override { return info_; }
  uint64_t dropped_points() const override { return dropped_; }

 protected:
  const std::string& name() const { return in_->name(); }
  [[noreturn]] void line_error(const std::string& what) const {
    throw FormatError::at_line(name(), in_->line_number(), what);
  }
  double number(std::string_view tok, const char* what) const {
    double d;
    if (!parse_double(tok, d))
      line_error(std::string("expected a number (") + what + "), found " + quote(tok));
    return d;
  }
  bool accept(Point& q) {
    const Invalid why = check_point(q, info_.attributes & kAttrNormal);
    if (why == Invalid::None) return true;
    if (!options_.drop_invalid) line_error(describe_invalid(q, why));
    ++dropped_;
    return false;
  }

  std::unique_ptr<InputBuffer> in_;
  ReadOptions options_;
  CloudInfo info_;
  uint64_t dropped_ = 0;
  std::vector<std::string_view> tok_;
};

// ---- XYZ / PTS ---------------------------------------------------------------------------
// Column rule (docs/formats-io.md): the first data line fixes the layout for the whole file,
//   3 = x y z, 4 = x y z i, 6 = x y z nx ny nz, 7 = x y z i r g b, 9 = x y z nx ny nz r g b;
// a first data line holding a single integer is a point count (PTS), not a point.
class XyzReader final : public TextReaderBase {
 public:
  XyzReader(std::unique_ptr<InputBuffer> in, const ReadOptions& options, bool pts)
      : TextReaderBase(std::move(in), options) {
    info_.format = pts ? "pts" : "xyz";
    std::string_view line;
    bool leading = true;
    while (in_->next_line(line)) {
      std::string_view t = trim(line);
      if (t.empty()) continue;
      if (t.front() == '#') {
        if (leading) {
          t.remove_prefix(1);
          info_.comments.emplace_back(trim(t));
        }
        continue;
      }
      split_fields(strip_comment(t), tok_, true);
      if (tok_.empty()) continue;
      if (tok_.size() == 1 && !info_.count && !seen_data_) {
        uint64_t c;
        if (parse_count_token(tok_[0], c) == 0) {
          info_.count = c;
          continue;
        }
      }
      leading = false;
      switch (tok_.size()) {
        case 3: break;
        case 4: info_.attributes = kAttrIntensity; break;
        case 6: info_.attributes = kAttrNormal; break;
        case 7: info_.attributes = kAttrIntensity | kAttrColor; break;
        case 9: info_.attributes = kAttrNormal | kAttrColor; break;
        default:
          line_error("expected 3, 4, 6, 7 or 9 columns (x y z [i] [nx ny nz] [r g b]), found " +
                     std::to_string(tok_.size()));
      }
      columns_ = tok_.size();
      seen_data_ = true;
      has_pending_ = parse_fields(pending_);
      break;
    }
  }

  size_t read(Point* out, size_t max) override {
    size_t n = 0;
    if (max == 0) return 0;
    if (has_pending_) {
      out[n++] = pending_;
      has_pending_ = false;
    }
    if (!seen_data_) return n;
    std::string_view line;
    while (n < max && in_->next_line(line)) {
      const std::string_view t = strip_comment(line);
      split_fields(t, tok_, true);
      if (tok_.empty()) continue;
      if (tok_.size() != columns_)
        line_error("expected " + std::to_string(columns_) +
                   " columns like the first data line, found " + std::to_string(tok_.size()));
      if (parse_fields(out[n])) ++n;
    }
    return n;
  }

 private:
  bool parse_fields(Point& q) {
    q = Point{};
    for (int k = 0; k < 3; ++k) q.p[k] = number(tok_[k], "coordinate");
    switch (columns_) {
      case 4: q.intensity = static_cast<float>(number(tok_[3], "intensity")); break;
      case 6:
      case 9:
        for (int k = 0; k < 3; ++k) q.n[k] = static_cast<float>(number(tok_[3 + k], "normal"));
        if (columns_ == 9)
          for (int k = 0; k < 3; ++k) q.rgb[k] = text_colour(number(tok_[6 + k], "colour"));
        break;
      case 7:
        q.intensity = static_cast<float>(number(tok_[3], "intensity"));
        for (int k = 0; k < 3; ++k) q.rgb[k] = text_colour(number(tok_[4 + k], "colour"));
        break;
      default: break;
    }
    return accept(q);
  }

  size_t columns_ = 0;
  bool seen_data_ = false;
  bool has_pending_ = false;
  Point pending_;
};

// ---- OFF ---------------------------------------------------------------------------------
// "[ST][C][N]OFF" then "nv nf ne" (on the same line or the next data line), then nv vertex
// lines: x y z [nx ny nz] [r g b [a]] [s t]. Faces follow and are not read.
class OffReader final : public TextReaderBase {
 public:
  OffReader(std::unique_ptr<InputBuffer> in, const ReadOptions& options)
      : TextReaderBase(std::move(in), options) {
    info_.format = "off";
    std::string_view line;
    // Keyword line (comments and blank lines may precede it).
    for (;;) {
      if (!in_->next_line(line)) {
        if (in_->line_number() == 0) throw FormatError::in_file(name(), "file is empty; expected an OFF header");
        line_error("file ends before the OFF header");
      }
      std::string_view t = trim(line);
      if (t.empty()) continue;
      if (t.front() == '#') {
        t.remove_prefix(1);
        info_.comments.emplace_back(trim(t));
        continue;
      }
      split_fields(strip_comment(t), tok_, false);
      parse_keyword(tok_[0]);
      break;
    }
    if (tok_.size() > 1 && tok_[1] == "BINARY")
      line_error("binary OFF is not supported; expected an ascii OFF file");
    size_t first_count = 1;
    if (tok_.size() == 1) {  // counts on a later line
      first_count = 0;
      for (;;) {
        if (!in_->next_line(line)) line_error("file ends before the OFF vertex/face counts");
        split_fields(strip_comment(line), tok_, false);
        if (!tok_.empty()) break;
      }
    }
    if (tok_.size() - first_count < 2 || tok_.size() - first_count > 3)
      line_error("expected the OFF counts 'vertices faces [edges]', found " +
                 std::to_string(tok_.size() - first_count) + " values");
    uint64_t count = 0;
    switch (parse_count_token(tok_[first_count], count)) {
      case 0: break;
      case 2: line_error("negative vertex count " + quote(tok_[first_count]) + "; expected a count >= 0");
      case 3: line_error("vertex count " + quote(tok_[first_count]) + " is too large");
      default: line_error("expected a vertex count, found " + quote(tok_[first_count]));
    }
    for (size_t k = first_count + 1; k < tok_.size(); ++k) {
      uint64_t dummy;
      if (int rc = parse_count_token(tok_[k], dummy); rc != 0)
        line_error(std::string(rc == 2 ? "negative" : "invalid") + " face/edge count " +
                   quote(tok_[k]) + "; expected a count >= 0");
    }
    // Each vertex line holds at least "0 0 0\n"; a count that cannot fit fails at once.
    if (auto size = in_->size(); size && *size >= in_->offset() &&
                                 count > (*size - in_->offset()) / 6)
      line_error("header declares " + std::to_string(count) + " vertices but only " +
                 std::to_string(*size - in_->offset()) + " bytes follow");
    info_.count = count;
    if (normals_) info_.attributes |= kAttrNormal;
    if (colours_) info_.attributes |= kAttrColor;
  }

  size_t read(Point* out, size_t max) override {
    std::string_view line;
    size_t n = 0;
    const size_t base = 3 + (normals_ ? 3 : 0);
    const size_t tex = texture_ ? 2 : 0;
    while (n < max && read_ < *info_.count) {
      if (!in_->next_line(line))
        line_error("file ends after " + std::to_string(read_) + " of " +
                   std::to_string(*info_.count) + " vertices");
      split_fields(strip_comment(line), tok_, false);
      if (tok_.empty()) continue;
      const size_t c = tok_.size();
      const bool ok = colours_ ? (c == base + 3 + tex || c == base + 4 + tex) : c == base + tex;
      if (!ok)
        line_error("expected " + expected_columns() + " values on an " + keyword_ +
                   " vertex line, found " + std::to_string(c));
      Point& q = out[n];
      q = Point{};
      for (int k = 0; k < 3; ++k) q.p[k] = number(tok_[k], "coordinate");
      if (normals_)
        for (int k = 0; k < 3; ++k) q.n[k] = static_cast<float>(number(tok_[3 + k], "normal"));
      if (colours_) {
        // Integer colours are 0..255, fractional ones 0..1.
        bool fractional = false;
        for (int k = 0; k < 3; ++k)
          if (tok_[base + k].find_first_of(".eE") != std::string_view::npos) fractional = true;
        for (int k = 0; k < 3; ++k) {
          const double v = number(tok_[base + k], "colour");
          q.rgb[k] = text_colour(fractional ? v * 255.0 : v);
        }
      }
      ++read_;
      if (accept(q)) ++n;
    }
    return n;
  }

 private:
  void parse_keyword(std::string_view k) {
    keyword_ = std::string(k);
    std::string_view s = k;
    if (s.substr(0, 2) == "ST") texture_ = true, s.remove_prefix(2);
    if (s.substr(0, 1) == "C") colours_ = true, s.remove_prefix(1);
    if (s.substr(0, 1) == "N") normals_ = true, s.remove_prefix(1);
    if (s != "OFF") {
      if (s == "4OFF" || s == "nOFF")
        line_error("unsupported OFF variant " + quote(k) + "; expected 3-D vertices");
      line_error("expected 'OFF' (or NOFF, COFF, CNOFF, STOFF) on the first line, found " +
                 quote(k));
    }
  }
  std::string expected_columns() const {
    const size_t base = 3 + (normals_ ? 3 : 0) + (texture_ ? 2 : 0);
    if (!colours_) return std::to_string(base);
    return std::to_string(base + 3) + " or " + std::to_string(base + 4);
  }

  std::string keyword_;
  bool normals_ = false, colours_ = false, texture_ = false;
  uint64_t read_ = 0;
};

}  // namespace

std::unique_ptr<PointReader> make_xyz_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options, bool pts) {
  return std::make_unique<XyzReader>(std::move(in), options, pts);
}

std::unique_ptr<PointReader> make_off_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options) {
  return std::make_unique<OffReader>(std::move(in), options);
}

}  // namespace specstream::io::detail
