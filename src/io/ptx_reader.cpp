// Leica PTX reader (ascii). A file holds one or more scans; each scan is a 10-line header —
//   columns, rows, scanner position (3), scanner axes (3 lines of 3), a 4x4 transform (4 lines
//   of 4, row-vector convention: the 4th row is the translation, the 4th column 0 0 0 1) —
// followed by rows * columns point lines `x y z intensity [r g b]` in the scanner's own frame.
// Points are mapped through the transform; `0 0 0` lines are positions with no return and are
// skipped and counted. Each scan's scanner position (the transform applied to the scanner
// frame's origin) is kept, with the range of returned points it saw, in io::ScanSource.
//
// All point lines of a file must have the same number of values (4, or 7 with colour) so that
// the cloud has one attribute set. Colours are 0..255, or 0..1 when written with a fraction.
#include <cmath>
#include <cstdio>

#include "io/readers.hpp"
#include "specstream/io/scans.hpp"

namespace specstream::io::detail {
namespace {

constexpr uint64_t kMinPointLine = 8;  // "0 0 0 0\n"

uint8_t colour_value(double v) {
  if (!(v > 0)) return 0;
  if (v >= 255) return 255;
  return static_cast<uint8_t>(std::lround(v));
}

class PtxReader final : public PointReader, public ScanSource {
 public:
  PtxReader(std::unique_ptr<InputBuffer> in, const ReadOptions& options)
      : in_(std::move(in)), options_(options) {
    info_.format = "ptx";
    info_.attributes = kAttrIntensity;
    if (!next_header()) throw FormatError::in_file(name(), "file is empty; expected a PTX header");
    // The first point line fixes the column count (and so the attributes) of the file.
    if (!peek_first_point()) return;
    if (columns_ == 7) info_.attributes |= kAttrColor;
  }

  const CloudInfo& info() const override { return info_; }
  uint64_t dropped_points() const override { return dropped_; }
  const std::vector<ScanOrigin>& scans() const override { return scans_; }

  size_t read(Point* out, size_t max) override {
    size_t n = 0;
    while (n < max) {
      bool has_return;
      if (has_pending_) {
        has_pending_ = false;
        out[n] = pending_;
        has_return = pending_has_return_;
      } else {
        if (left_ == 0) {
          if (!next_header()) break;
          continue;
        }
        if (!next_data_line()) truncated();
        split_fields(line_, tok_, false);
        check_columns();
        has_return = parse_point(out[n]);
      }
      if (account(has_return, out[n])) ++n;
    }
    return n;
  }

 private:
  const std::string& name() const { return in_->name(); }
  [[noreturn]] void line_error(const std::string& what) const {
    throw FormatError::at_line(name(), in_->line_number(), what);
  }
  [[noreturn]] void truncated() const {
    const ScanOrigin& s = scans_.back();
    line_error("file ends after " + std::to_string(s.declared - left_) + " of " +
               std::to_string(s.declared) + " point lines of scan " +
               std::to_string(scans_.size()));
  }

  // Next non-blank line into line_; false at the end of input.
  bool next_data_line() {
    for (;;) {
      if (!in_->next_line(line_)) return false;
      if (!trim(line_).empty()) return true;
    }
  }

  double number(std::string_view tok, const char* what) const {
    double d;
    if (!parse_double(tok, d))
      line_error(std::string("expected a number (") + what + "), found " + quote(tok));
    return d;
  }

  // Reads `k` finite numbers from one header line.
  void header_numbers(size_t k, double* out, const char* what) {
    if (!next_data_line())
      line_error(std::string("file ends inside the header of scan ") +
                 std::to_string(scans_.size() + 1) + "; expected " + what);
    split_fields(line_, tok_, false);
    if (tok_.size() != k)
      line_error("expected " + std::to_string(k) + " values (" + what + "), found " +
                 std::to_string(tok_.size()));
    for (size_t i = 0; i < k; ++i) {
      out[i] = number(tok_[i], what);
      if (!std::isfinite(out[i])) line_error(std::string("non-finite value in the ") + what);
    }
  }

  uint64_t header_count(const char* what) {
    split_fields(line_, tok_, false);
    if (tok_.size() != 1)
      line_error(std::string("expected the ") + what + " of scan " +
                 std::to_string(scans_.size() + 1) + " (one integer), found " +
                 std::to_string(tok_.size()) + " values");
    uint64_t v = 0;
    switch (parse_count_token(tok_[0], v)) {
      case 0: break;
      case 2: line_error(std::string("negative ") + what + " " + quote(tok_[0]));
      case 3: line_error(std::string(what) + " " + quote(tok_[0]) + " is too large");
      default:
        line_error(std::string("expected the ") + what + " (an integer), found " + quote(tok_[0]));
    }
    return v;
  }

  // Parses a scan header; false at a clean end of input (no further scan).
  bool next_header() {
    if (!next_data_line()) return false;
    const uint64_t cols = header_count("column count");
    if (!next_data_line())
      line_error("file ends inside the header of scan " + std::to_string(scans_.size() + 1) +
                 "; expected the row count");
    const uint64_t rows = header_count("row count");
    if (cols != 0 && rows > UINT64_MAX / cols)
      line_error("scan of " + std::to_string(rows) + " x " + std::to_string(cols) +
                 " points is too large");
    ScanOrigin s;
    s.declared = rows * cols;
    s.first_point = emitted_;
    header_numbers(3, s.header_position, "scanner position x y z");
    double axes[9];
    for (int r = 0; r < 3; ++r) header_numbers(3, axes + 3 * r, "scanner axis");
    double m[16];
    for (int r = 0; r < 4; ++r) header_numbers(4, m + 4 * r, "transform row of 4 numbers");
    if (m[3] != 0 || m[7] != 0 || m[11] != 0 || m[15] != 1)
      line_error("the transform's last column is (" + fmt(m[3]) + " " + fmt(m[7]) + " " +
                 fmt(m[11]) + " " + fmt(m[15]) + "); expected 0 0 0 1 (a rigid transform with "
                 "the translation in the 4th row)");
    const double det = m[0] * (m[5] * m[10] - m[6] * m[9]) - m[1] * (m[4] * m[10] - m[6] * m[8]) +
                       m[2] * (m[4] * m[9] - m[5] * m[8]);
    if (!(std::fabs(det) > 1e-9))
      line_error("the transform is singular (determinant " + fmt(det) +
                 "); expected a rotation and translation");
    std::copy(m, m + 16, m_);
    for (int a = 0; a < 3; ++a) s.position[a] = m_[12 + a];
    // Each point line takes at least "0 0 0 0\n": a count that cannot fit fails at once.
    if (auto size = in_->size(); size && *size >= in_->offset() &&
                                 s.declared > (*size - in_->offset()) / kMinPointLine)
      line_error("scan " + std::to_string(scans_.size() + 1) + " declares " +
                 std::to_string(rows) + " x " + std::to_string(cols) + " = " +
                 std::to_string(s.declared) + " points but only " +
                 std::to_string(*size - in_->offset()) + " bytes follow");
    left_ = s.declared;
    scans_.push_back(s);
    return true;
  }

  static std::string fmt(double v) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%g", v);
    return buf;
  }

  // Reads ahead to the first point line of the file (across empty scans) and keeps it pending.
  bool peek_first_point() {
    while (left_ == 0)
      if (!next_header()) return false;
    if (!next_data_line()) truncated();
    split_fields(line_, tok_, false);
    if (tok_.size() != 4 && tok_.size() != 7)
      line_error("expected 4 or 7 values on a PTX point line (x y z intensity [r g b]), found " +
                 std::to_string(tok_.size()));
    columns_ = tok_.size();
    pending_has_return_ = parse_point(pending_);
    has_pending_ = true;
    return true;
  }

  void check_columns() const {
    if (tok_.size() != columns_)
      line_error("expected " + std::to_string(columns_) +
                 " values like the first point line (x y z intensity" +
                 (columns_ == 7 ? " r g b" : "") + "), found " + std::to_string(tok_.size()));
  }

  // Parses tok_ into q (transformed); false for an empty return.
  bool parse_point(Point& q) {
    q = Point{};
    double v[3];
    for (int k = 0; k < 3; ++k) v[k] = number(tok_[k], "coordinate");
    q.intensity = static_cast<float>(number(tok_[3], "intensity"));
    if (columns_ == 7) {
      bool fractional = false;
      for (int k = 4; k < 7; ++k)
        if (tok_[k].find_first_of(".eE") != std::string_view::npos) fractional = true;
      for (int k = 0; k < 3; ++k) {
        const double c = number(tok_[4 + k], "colour");
        q.rgb[k] = colour_value(fractional ? c * 255.0 : c);
      }
    }
    if (v[0] == 0 && v[1] == 0 && v[2] == 0) return false;
    for (int a = 0; a < 3; ++a)
      q.p[a] = v[0] * m_[a] + v[1] * m_[4 + a] + v[2] * m_[8 + a] + m_[12 + a];
    return true;
  }

  // Books one point line of the current scan; true if q is returned.
  bool account(bool has_return, Point& q) {
    ScanOrigin& s = scans_.back();
    --left_;
    if (!has_return) {
      ++s.empty_returns;
      return false;
    }
    const Invalid why = check_point(q, false);
    if (why != Invalid::None) {
      if (!options_.drop_invalid) line_error(describe_invalid(q, why));
      ++dropped_;
      return false;
    }
    ++s.points;
    ++emitted_;
    return true;
  }

  std::unique_ptr<InputBuffer> in_;
  ReadOptions options_;
  CloudInfo info_;
  std::vector<ScanOrigin> scans_;
  std::vector<std::string_view> tok_;
  std::string_view line_;
  double m_[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  uint64_t left_ = 0;  // point lines still to read in the current scan
  uint64_t emitted_ = 0, dropped_ = 0;
  size_t columns_ = 0;
  bool has_pending_ = false;
  bool pending_has_return_ = false;
  Point pending_;
};

}  // namespace

std::unique_ptr<PointReader> make_ptx_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options) {
  return std::make_unique<PtxReader>(std::move(in), options);
}

}  // namespace specstream::io::detail
