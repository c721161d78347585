// LAS reader (ASPRS LAS 1.0-1.4, uncompressed), point data record formats 0-3 and 6-8.
//
// Only the public header block is parsed; variable-length records are skipped by jumping to
// "offset to point data". Each record is decoded straight out of the input buffer: integer
// X/Y/Z times the header's scale plus its offset, intensity (u16, kept as a float), and RGB
// for formats 2, 3, 7 and 8. A record longer than its format's minimum (extra bytes) is
// honoured: the tail is skipped. LAZ (compressed) files are refused with a clear message.
//
// Colours: LAS stores 16-bit channels, but many writers put 8-bit values in them. The first
// kColourProbe records (a fixed number, so the answer does not depend on buffer sizes) decide:
// if every channel there is < 256 the values are taken as 8-bit, otherwise they are shifted
// right by 8. A later value >= 256 in an 8-bit file is clamped to 255.
#include <cstring>

#include "io/readers.hpp"

namespace specstream::io::detail {
namespace {

constexpr size_t kHeader12 = 227;  // LAS 1.0-1.2 public header block
constexpr size_t kHeader13 = 235;  // + start of waveform data
constexpr size_t kHeader14 = 375;  // + EVLRs, 64-bit point counts
constexpr uint64_t kColourProbe = 65536;
constexpr uint64_t kColourProbeMaxBytes = 4u << 20;

template <class T>
T get(const char* p) {
  T v;
  std::memcpy(&v, p, sizeof v);  // LAS is little-endian, as is every host this builds for
  return v;
}

// Minimum record length and RGB offset (0 = no colour) per point data format.
struct FormatLayout {
  uint16_t min_length;
  uint16_t rgb;
};

bool layout_of(unsigned format, FormatLayout& out) {
  switch (format) {
    case 0: out = {20, 0}; return true;
    case 1: out = {28, 0}; return true;
    case 2: out = {26, 20}; return true;
    case 3: out = {34, 28}; return true;
    case 6: out = {30, 0}; return true;
    case 7: out = {36, 30}; return true;
    case 8: out = {38, 30}; return true;
    default: return false;
  }
}

class LasReader final : public PointReader {
 public:
  LasReader(std::unique_ptr<InputBuffer> in, const ReadOptions& options)
      : in_(std::move(in)), options_(options) {
    parse_header();
  }

  const CloudInfo& info() const override { return info_; }
  uint64_t dropped_points() const override { return dropped_; }

  size_t read(Point* out, size_t max) override {
    size_t n = 0;
    while (n < max && read_ < count_) {
      if (in_->fill(record_) < record_)  // only without a known size (checked up front)
        offset_error(in_->offset(), "file ends after " + std::to_string(read_) + " of " +
                                        std::to_string(count_) + " points");
      // Decode every whole record in the buffer (up to what the caller wants).
      const uint64_t whole = in_->available() / record_;
      const uint64_t k = std::min<uint64_t>({whole, count_ - read_, max - n});
      const char* p = in_->data();
      for (uint64_t r = 0; r < k; ++r, p += record_) {
        Point& q = out[n];
        decode(p, q);
        ++read_;
        const Invalid why = check_point(q, false);
        if (why == Invalid::None) {
          ++n;
          continue;
        }
        if (!options_.drop_invalid)
          offset_error(in_->offset() + r * record_, describe_invalid(q, why));
        ++dropped_;
      }
      in_->consume(static_cast<size_t>(k * record_));
    }
    return n;
  }

 private:
  const std::string& name() const { return in_->name(); }
  [[noreturn]] void offset_error(uint64_t offset, const std::string& what) const {
    throw FormatError::at_offset(name(), offset, what);
  }

  void parse_header() {
    in_->reserve(kHeader14);
    const size_t avail = in_->fill(kHeader14);
    const char* h = in_->data();
    if (avail < 4 || std::memcmp(h, "LASF", 4) != 0)
      offset_error(0, "expected the LAS signature 'LASF', found " +
                          quote(std::string_view(h, std::min<size_t>(avail, 4))));
    if (avail < kHeader12)
      offset_error(avail, "file ends inside the LAS header (" + std::to_string(avail) +
                              " of at least " + std::to_string(kHeader12) + " bytes)");
    const unsigned major = get<uint8_t>(h + 24), minor = get<uint8_t>(h + 25);
    const std::string version = std::to_string(major) + "." + std::to_string(minor);
    if (major != 1 || minor > 4)
      offset_error(24, "unsupported LAS version " + version + "; expected 1.0 to 1.4");
    const size_t need = minor >= 4 ? kHeader14 : minor == 3 ? kHeader13 : kHeader12;
    if (avail < need)
      offset_error(avail, "file ends inside the LAS " + version + " header (" +
                              std::to_string(avail) + " of " + std::to_string(need) + " bytes)");
    const uint16_t header_size = get<uint16_t>(h + 94);
    if (header_size < need)
      offset_error(94, "header size " + std::to_string(header_size) + " is smaller than the " +
                           std::to_string(need) + " bytes of a LAS " + version + " header");
    const uint64_t data_offset = get<uint32_t>(h + 96);
    if (data_offset < header_size)
      offset_error(96, "offset to point data " + std::to_string(data_offset) +
                           " lies inside the header (" + std::to_string(header_size) + " bytes)");
    const unsigned format = get<uint8_t>(h + 104);
    if (format & 0xC0)
      offset_error(104, "LAZ (compressed LAS) is not supported; expected an uncompressed LAS "
                        "file (point data format " + std::to_string(format) + " has the "
                        "compression bit set)");
    FormatLayout layout;
    if (!layout_of(format, layout))
      offset_error(104, "unsupported point data format " + std::to_string(format) +
                            "; expected 0, 1, 2, 3, 6, 7 or 8" +
                            ((format == 4 || format == 5 || format == 9 || format == 10)
                                 ? " (waveform formats are not read)"
                                 : ""));
    record_ = get<uint16_t>(h + 105);
    if (record_ < layout.min_length)
      offset_error(105, "point record length " + std::to_string(record_) + " is smaller than the " +
                            std::to_string(layout.min_length) + " bytes of point data format " +
                            std::to_string(format));
    rgb_ = layout.rgb;
    const uint64_t legacy = get<uint32_t>(h + 107);
    const uint64_t count64 = minor >= 4 ? get<uint64_t>(h + 247) : 0;
    count_ = count64 != 0 ? count64 : legacy;
    static const char* const axis[3] = {"X", "Y", "Z"};
    for (int a = 0; a < 3; ++a) {
      scale_[a] = get<double>(h + 131 + 8 * a);
      offset_[a] = get<double>(h + 155 + 8 * a);
      if (!std::isfinite(scale_[a]) || scale_[a] == 0)
        offset_error(131 + 8 * a, std::string(axis[a]) + " scale factor " +
                                      std::to_string(scale_[a]) +
                                      " is unusable; expected a finite non-zero scale");
      if (!std::isfinite(offset_[a]))
        offset_error(155 + 8 * a, std::string(axis[a]) + " offset is not finite");
    }

    info_.format = "las";
    info_.count = count_;
    info_.attributes = kAttrIntensity | (rgb_ ? kAttrColor : 0u);
    info_.comments.push_back("LAS " + version + ", point data format " + std::to_string(format) +
                             ", " + std::to_string(record_) + "-byte records");
    for (size_t at : {size_t(26), size_t(58)}) {  // system identifier, generating software
      std::string s;
      for (size_t i = 0; i < 32 && h[at + i] != '\0'; ++i)
        s += (static_cast<unsigned char>(h[at + i]) < 32 || h[at + i] == 127) ? '?' : h[at + i];
      const std::string_view t = trim(s);
      if (!t.empty()) info_.comments.push_back((at == 26 ? "system: " : "software: ") +
                                               std::string(t));
    }

    // Counts are checked against the bytes that follow before any point is returned.
    if (auto size = in_->size()) {
      if (data_offset > *size)
        offset_error(96, "offset to point data " + std::to_string(data_offset) +
                             " lies beyond the end of the file (" + std::to_string(*size) +
                             " bytes)");
      const uint64_t room = (*size - data_offset) / record_;
      if (count_ > room)
        offset_error(*size, "file ends after " + std::to_string(room) + " of " +
                                std::to_string(count_) + " points (" + std::to_string(record_) +
                                " bytes each)");
    }
    if (in_->skip(data_offset) < data_offset)
      offset_error(in_->offset(), "offset to point data " + std::to_string(data_offset) +
                                      " lies beyond the end of the file");
    in_->reserve(record_);
    probe_colours();
  }

  void probe_colours() {
    if (!rgb_ || count_ == 0) return;
    uint64_t bytes = std::min<uint64_t>(std::min(count_, kColourProbe) * record_,
                                        std::max<uint64_t>(kColourProbeMaxBytes, record_));
    if (auto size = in_->size(); size && *size >= in_->offset())
      bytes = std::min<uint64_t>(bytes, *size - in_->offset());
    bytes -= bytes % record_;
    if (bytes == 0) return;
    in_->reserve(static_cast<size_t>(bytes));
    const size_t got = in_->fill(static_cast<size_t>(bytes));
    const char* p = in_->data();
    for (size_t r = 0; r + record_ <= got; r += record_)
      for (int c = 0; c < 3; ++c)
        if (get<uint16_t>(p + r + rgb_ + 2 * c) > 255) {
          shift_colour_ = true;
          return;
        }
  }

  void decode(const char* p, Point& q) const {
    q = Point{};
    for (int a = 0; a < 3; ++a) q.p[a] = double(get<int32_t>(p + 4 * a)) * scale_[a] + offset_[a];
    q.intensity = static_cast<float>(get<uint16_t>(p + 12));
    if (rgb_) {
      for (int c = 0; c < 3; ++c) {
        const unsigned v = get<uint16_t>(p + rgb_ + 2 * c);
        q.rgb[c] = static_cast<uint8_t>(shift_colour_ ? v >> 8 : std::min(v, 255u));
      }
    }
  }

  std::unique_ptr<InputBuffer> in_;
  ReadOptions options_;
  CloudInfo info_;
  uint64_t count_ = 0, read_ = 0, dropped_ = 0;
  size_t record_ = 0;
  size_t rgb_ = 0;
  bool shift_colour_ = false;
  double scale_[3] = {1, 1, 1}, offset_[3] = {0, 0, 0};
};

}  // namespace

std::unique_ptr<PointReader> make_las_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options) {
  return std::make_unique<LasReader>(std::move(in), options);
}

}  // namespace specstream::io::detail
