// Tests of the LAS and PTX readers and the LAS writer: round trips within the documented
// scale, hand-built files of every supported LAS version and point format (extra bytes, VLRs,
// 8- and 16-bit colour, 64-bit counts), PTX scans with transforms, empty returns and scanner
// positions, and one test per malformed input asserting the exact message.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <random>

#include "process_temp_dir.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/io/scans.hpp"

namespace fs = std::filesystem;
using namespace specstream;

namespace {

fs::path temp_dir() {
  static fs::path dir = [] {
    fs::path d = fs::temp_directory_path() / ("specstream_las_test." + std::to_string(::getpid()));
    fs::create_directories(d);
    return specstream::test_support::remove_if_passed(d);
  }();
  return dir;
}
std::string tmp(const std::string& name) { return (temp_dir() / name).string(); }

std::string read_file(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

std::vector<Point> read_all(io::PointReader& r, size_t batch = 1000) {
  std::vector<Point> all, buf(batch);
  while (size_t n = r.read(buf.data(), buf.size()))
    all.insert(all.end(), buf.begin(), buf.begin() + n);
  return all;
}

std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  ADD_FAILURE() << "no error thrown";
  return "";
}

// Owns its bytes (so a reader may outlive the string it was made from); `sized` false makes it
// a pipe of unknown size with short refills, so only the streaming checks apply.
class OwnedSource final : public fileio::ByteSource {
 public:
  OwnedSource(std::string bytes, std::string name, bool sized)
      : bytes_(std::move(bytes)), name_(std::move(name)), sized_(sized) {}
  size_t read(void* dst, size_t n) override {
    const size_t k = std::min({n, bytes_.size() - pos_, sized_ ? n : size_t(777)});
    std::memcpy(dst, bytes_.data() + pos_, k);
    pos_ += k;
    return k;
  }
  const std::string& name() const override { return name_; }
  std::optional<uint64_t> size() const override {
    return sized_ ? std::optional<uint64_t>(bytes_.size()) : std::nullopt;
  }

 private:
  std::string bytes_, name_;
  bool sized_;
  size_t pos_ = 0;
};

std::unique_ptr<io::PointReader> reader_on(const std::string& bytes, const std::string& name,
                                           bool sized = true, size_t buffer = 1 << 20,
                                           bool strict = false) {
  io::ReadOptions o;
  o.buffer_bytes = buffer;
  o.drop_invalid = !strict;
  return io::open_point_reader(std::make_unique<OwnedSource>(bytes, name, sized), name, o);
}

// ---- a hand-built LAS file ----------------------------------------------------------------
struct LasPoint {
  int32_t x, y, z;
  uint16_t intensity;
  uint16_t r = 0, g = 0, b = 0;
};

struct LasSpec {
  uint8_t major = 1, minor = 2, format = 2;
  int record_length = -1;   // -1: the format's minimum
  int header_size = -1;     // -1: the version's size
  std::string vlr;          // bytes between the header and the points
  int64_t legacy_count = -1, count64 = -1;  // -1: the number of points
  double scale[3] = {0.01, 0.01, 0.01};
  double offset[3] = {1000, 2000, 300};
  std::vector<LasPoint> points;
  int64_t data_offset = -1;  // -1: header + vlr
};

template <class T>
void put(std::string& s, size_t at, T v) {
  std::memcpy(&s[at], &v, sizeof v);
}

int min_record(int format) {
  switch (format) {
    case 0: return 20;
    case 1: return 28;
    case 2: return 26;
    case 3: return 34;
    case 6: return 30;
    case 7: return 36;
    case 8: return 38;
    default: return 20;
  }
}
int rgb_offset(int format) {
  return format == 2 ? 20 : format == 3 ? 28 : (format == 7 || format == 8) ? 30 : 0;
}

std::string las_bytes(const LasSpec& s) {
  const int hs = s.minor >= 4 ? 375 : s.minor == 3 ? 235 : 227;
  const int header = s.header_size >= 0 ? s.header_size : hs;
  std::string h(std::max(hs, header), '\0');
  std::memcpy(&h[0], "LASF", 4);
  h[24] = static_cast<char>(s.major);
  h[25] = static_cast<char>(s.minor);
  std::memcpy(&h[26], "test-system", 11);
  std::memcpy(&h[58], "hand built", 10);
  const int rec = s.record_length >= 0 ? s.record_length : min_record(s.format & 0x3F);
  const size_t n = s.points.size();
  put<uint16_t>(h, 94, static_cast<uint16_t>(header));
  put<uint32_t>(h, 96, static_cast<uint32_t>(s.data_offset >= 0 ? s.data_offset
                                                                  : int64_t(h.size() + s.vlr.size())));
  put<uint8_t>(h, 104, s.format);
  put<uint16_t>(h, 105, static_cast<uint16_t>(rec));
  put<uint32_t>(h, 107, static_cast<uint32_t>(s.legacy_count >= 0 ? s.legacy_count : int64_t(n)));
  for (int a = 0; a < 3; ++a) {
    put<double>(h, 131 + 8 * a, s.scale[a]);
    put<double>(h, 155 + 8 * a, s.offset[a]);
  }
  if (s.minor >= 4) put<uint64_t>(h, 247, uint64_t(s.count64 >= 0 ? s.count64 : int64_t(n)));
  std::string out = h + s.vlr;
  const int rgb = rgb_offset(s.format & 0x3F);
  for (const LasPoint& p : s.points) {
    std::string r(static_cast<size_t>(std::max(rec, 1)), '\x5A');  // filler in unread fields
    if (rec >= 14) {
      put<int32_t>(r, 0, p.x);
      put<int32_t>(r, 4, p.y);
      put<int32_t>(r, 8, p.z);
      put<uint16_t>(r, 12, p.intensity);
    }
    if (rgb && rec >= rgb + 6) {
      put<uint16_t>(r, rgb, p.r);
      put<uint16_t>(r, rgb + 2, p.g);
      put<uint16_t>(r, rgb + 4, p.b);
    }
    out += r;
  }
  return out;
}

std::vector<LasPoint> some_las_points(size_t n, bool sixteen_bit) {
  std::vector<LasPoint> v;
  std::mt19937 rng(7);
  for (size_t i = 0; i < n; ++i) {
    LasPoint p{int32_t(rng() % 200000) - 100000, int32_t(rng() % 200000), -int32_t(rng() % 5000),
               uint16_t(rng()), 0, 0, 0};
    p.r = uint16_t(sixteen_bit ? rng() : rng() % 256);
    p.g = uint16_t(sixteen_bit ? rng() : rng() % 256);
    p.b = uint16_t(sixteen_bit ? rng() : rng() % 256);
    v.push_back(p);
  }
  return v;
}

void expect_decoded(const std::vector<Point>& got, const LasSpec& s, bool colour, bool shift) {
  ASSERT_EQ(got.size(), s.points.size());
  for (size_t i = 0; i < got.size(); ++i) {
    const LasPoint& p = s.points[i];
        EXPECT_EQ(got[i].p[0], p.x * s.scale[0] + s.offset[0]);
    EXPECT_EQ(got[i].p[1], p.y * s.scale[1] + s.offset[1]);
    EXPECT_EQ(got[i].p[2], p.z * s.scale[2] + s.offset[2]);
    EXPECT_EQ(got[i].intensity, float(p.intensity));
    if (colour) {
      EXPECT_EQ(got[i].rgb[0], shift ? p.r >> 8 : p.r);
      EXPECT_EQ(got[i].rgb[1], shift ? p.g >> 8 : p.g);
      EXPECT_EQ(got[i].rgb[2], shift ? p.b >> 8 : p.b);
    } else {
      EXPECT_EQ(got[i].rgb[0], 0);
    }
  }
}

}  // namespace

// ---- LAS reading --------------------------------------------------------------------------

TEST(LasRead, EveryVersionAndPointFormat) {
  struct Case {
    uint8_t minor, format;
  };
  for (const Case c : {Case{0, 0}, Case{1, 1}, Case{2, 0}, Case{2, 1}, Case{2, 2}, Case{2, 3},
                       Case{3, 3}, Case{4, 6}, Case{4, 7}, Case{4, 8}, Case{4, 2}}) {
    SCOPED_TRACE("LAS 1." + std::to_string(c.minor) + " format " + std::to_string(c.format));
    LasSpec s;
    s.minor = c.minor;
    s.format = c.format;
    s.points = some_las_points(3000, true);
    const bool colour = rgb_offset(c.format) != 0;
    for (bool sized : {true, false}) {
      auto r = reader_on(las_bytes(s), "scan.las", sized, 4096);
      EXPECT_EQ(r->info().format, "las");
      EXPECT_EQ(*r->info().count, 3000u);
      EXPECT_EQ(r->info().attributes, kAttrIntensity | (colour ? kAttrColor : 0u));
      expect_decoded(read_all(*r, 777), s, colour, true);
    }
  }
}

TEST(LasRead, EightBitColoursAreTakenAsIs) {
  LasSpec s;
  s.points = some_las_points(500, false);
  auto r = reader_on(las_bytes(s), "scan.las");
  expect_decoded(read_all(*r), s, true, false);
}

TEST(LasRead, LongerRecordsVlrsAndA64BitCount) {
  LasSpec s;
  s.minor = 4;
  s.format = 7;
  s.record_length = 36 + 13;  // 13 extra bytes per record
  s.vlr = std::string(54 + 100, '\x11');
  s.legacy_count = 0;  // 1.4: the legacy count may be 0, the 64-bit one holds the truth
  s.points = some_las_points(2000, true);
  for (size_t buffer : {size_t(300), size_t(1) << 20}) {
    auto r = reader_on(las_bytes(s), "scan.las", true, buffer);
    EXPECT_EQ(*r->info().count, 2000u);
    expect_decoded(read_all(*r), s, true, true);
  }
  // A longer header (header_size > the version's) is skipped too.
  LasSpec t;
  t.header_size = 300;
  t.points = some_las_points(10, true);
  auto r = reader_on(las_bytes(t), "scan.las");
  expect_decoded(read_all(*r), t, true, true);
}

TEST(LasRead, SniffedWithoutExtensionAndHeaderComments) {
  LasSpec s;
  s.points = some_las_points(5, true);
  const std::string bytes = las_bytes(s);
  auto r = io::open_point_reader(fileio::memory_source(bytes.data(), bytes.size(), "blob"), "");
  EXPECT_EQ(r->info().format, "las");
  ASSERT_EQ(r->info().comments.size(), 3u);
  EXPECT_EQ(r->info().comments[0], "LAS 1.2, point data format 2, 26-byte records");
  EXPECT_EQ(r->info().comments[1], "system: test-system");
  EXPECT_EQ(r->info().comments[2], "software: hand built");
  EXPECT_EQ(read_all(*r).size(), 5u);
}

// ---- LAS writing --------------------------------------------------------------------------

namespace {
std::vector<Point> scan_points(size_t n, double base, double extent, uint32_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(0, extent);
  std::vector<Point> pts(n);
  for (Point& q : pts) {
    q.p[0] = base + u(rng);
    q.p[1] = -base + u(rng) * 0.5;
    q.p[2] = u(rng) * 0.1;
    q.intensity = float(rng() % 65536);
    for (auto& c : q.rgb) c = uint8_t(rng());
  }
  return pts;
}

double header_scale(const std::string& path) {
  const std::string b = read_file(path);
  double s;
  std::memcpy(&s, b.data() + 131, 8);
  return s;
}
}  // namespace

TEST(LasWrite, RoundTripWithinHalfTheScale) {
  struct Case {
    size_t n;
    double base, extent;
    bool colour;
  };
  // Small (in memory only), large (spooled), UTM-like coordinates, a single point.
  for (const Case c : {Case{1000, 0, 2, true}, Case{150000, 0, 10, true},
                       Case{20000, 500000, 1500, false}, Case{1, 3, 0, true}}) {
    SCOPED_TRACE(std::to_string(c.n) + " points, base " + std::to_string(c.base));
    const auto pts = scan_points(c.n, c.base, c.extent, 11);
    const std::string out = tmp("rt.las");
    io::WriteOptions o;
    o.attributes = kAttrIntensity | (c.colour ? kAttrColor : 0u);
    {
      auto w = io::create_point_writer(out, o);  // count unknown
      for (size_t i = 0; i < pts.size(); i += 7000)
        w->write(pts.data() + i, std::min<size_t>(7000, pts.size() - i));
      w->commit();
    }
    const double scale = header_scale(out);
    EXPECT_LE(scale, std::max(1e-9, c.extent / 2e9 * 10));  // the finest power of ten that fits
    EXPECT_GE(scale, 1e-9);
    auto r = io::open_point_reader(out);
    EXPECT_EQ(r->info().attributes, kAttrIntensity | (c.colour ? kAttrColor : 0u));
    const auto got = read_all(*r);
    ASSERT_EQ(got.size(), pts.size());
    double worst = 0;
    for (size_t i = 0; i < pts.size(); ++i) {
      for (int a = 0; a < 3; ++a) worst = std::max(worst, std::fabs(got[i].p[a] - pts[i].p[a]));
      EXPECT_EQ(got[i].intensity, pts[i].intensity);
      if (c.colour) {
        for (int k = 0; k < 3; ++k) EXPECT_EQ(got[i].rgb[k], pts[i].rgb[k]);
      }
    }
    EXPECT_LE(worst, scale / 2 * (1 + 1e-6) + 1e-15 * (c.base + c.extent));
    // Output is a pure function of the points: written again, byte-identical.
    const std::string first = read_file(out);
    {
      auto w = io::create_point_writer(out, o, pts.size());
      w->write(pts.data(), pts.size());
      w->commit();
    }
    EXPECT_EQ(read_file(out), first);
  }
  // No spool file or temporary is left beside the output.
  for (const auto& e : fs::directory_iterator(temp_dir()))
    EXPECT_EQ(e.path().string().find(".spool"), std::string::npos) << e.path();
}

TEST(LasWrite, EmptyAndUncommittedLeaveNoFile) {
  const std::string out = tmp("empty.las");
  {
    auto w = io::create_point_writer(out, {});
    w->commit();
  }
  auto r = io::open_point_reader(out);
  EXPECT_EQ(*r->info().count, 0u);
  EXPECT_TRUE(read_all(*r).empty());
  const std::string gone = tmp("gone.las");
  {
    auto w = io::create_point_writer(gone, {});
    const auto pts = scan_points(100000, 0, 1, 3);
    w->write(pts.data(), pts.size());  // spooled, never committed
  }
  EXPECT_FALSE(fs::exists(gone));
  for (const auto& e : fs::directory_iterator(temp_dir()))
    EXPECT_EQ(e.path().filename().string().rfind("gone.las", 0), std::string::npos) << e.path();
  // Announced count enforced like the other writers.
  auto w = io::create_point_writer(tmp("short.las"), {}, 3);
  const auto pts = scan_points(2, 0, 1, 3);
  w->write(pts.data(), 2);
  EXPECT_EQ(error_of([&] { w->commit(); }),
            "cannot commit '" + tmp("short.las") + "': 2 points were written but 3 were announced");
}

// ---- PTX ----------------------------------------------------------------------------------

namespace {
std::string ptx_header(int cols, int rows, const double pos[3], const double m[16]) {
  std::string h = std::to_string(cols) + "\n" + std::to_string(rows) + "\n";
  char buf[256];
  std::snprintf(buf, sizeof buf, "%.17g %.17g %.17g\n1 0 0\n0 1 0\n0 0 1\n", pos[0], pos[1], pos[2]);
  h += buf;
  for (int r = 0; r < 4; ++r) {
    std::snprintf(buf, sizeof buf, "%.17g %.17g %.17g %.17g\n", m[4 * r], m[4 * r + 1],
                  m[4 * r + 2], m[4 * r + 3]);
    h += buf;
  }
  return h;
}
const double kIdentity[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
// Rotation by 90 degrees about z (row-vector convention: x' = -y, y' = x) and a translation.
const double kTurn[16] = {0, 1, 0, 0, -1, 0, 0, 0, 0, 0, 1, 0, 10, 20, 30, 1};
const double kOrigin[3] = {0, 0, 0};
const double kTurnPos[3] = {10, 20, 30};

std::string two_scans(bool colour) {
  std::string f = ptx_header(2, 3, kOrigin, kIdentity);
  const char* c = colour ? " 10 20 30\n" : "\n";
  f += std::string("1 2 3 0.5") + c + "0 0 0 0.5" + c + "4 5 6 0.25" + c + "0 0 0 0" + c +
       "7 8 9 1" + c + "-1 -2 -3 0.75" + c;
  f += ptx_header(1, 2, kTurnPos, kTurn);
  f += std::string("1 0 0 0.1") + c + "0 2 0 0.2" + c;
  return f;
}
}  // namespace

TEST(Ptx, TwoScansTransformedEmptyReturnsSkippedPositionsKept) {
  for (bool colour : {false, true})
    for (bool sized : {true, false})
      for (size_t buffer : {size_t(256), size_t(1) << 20}) {
        auto r = reader_on(two_scans(colour), "site.ptx", sized, buffer);
        EXPECT_EQ(r->info().format, "ptx");
        EXPECT_EQ(r->info().attributes, kAttrIntensity | (colour ? kAttrColor : 0u));
        const auto pts = read_all(*r, 3);
        ASSERT_EQ(pts.size(), 6u);
        const double want[6][3] = {{1, 2, 3}, {4, 5, 6}, {7, 8, 9}, {-1, -2, -3},
                                   {10, 21, 30}, {8, 20, 30}};
        const float inten[6] = {0.5f, 0.25f, 1.f, 0.75f, 0.1f, 0.2f};
        for (int i = 0; i < 6; ++i) {
          for (int a = 0; a < 3; ++a) EXPECT_DOUBLE_EQ(pts[i].p[a], want[i][a]) << i;
          EXPECT_EQ(pts[i].intensity, inten[i]);
          EXPECT_EQ(pts[i].rgb[2], colour ? 30 : 0);
        }
        const io::ScanSource* scans = io::scan_source(*r);
        ASSERT_NE(scans, nullptr);
        ASSERT_EQ(scans->scans().size(), 2u);
        const io::ScanOrigin& a = scans->scans()[0];
        const io::ScanOrigin& b = scans->scans()[1];
        EXPECT_EQ(a.first_point, 0u);
        EXPECT_EQ(a.points, 4u);
        EXPECT_EQ(a.empty_returns, 2u);
        EXPECT_EQ(a.declared, 6u);
        EXPECT_EQ(b.first_point, 4u);
        EXPECT_EQ(b.points, 2u);
        EXPECT_EQ(b.empty_returns, 0u);
        for (int k = 0; k < 3; ++k) {
          EXPECT_EQ(a.position[k], 0);
          EXPECT_EQ(b.position[k], kTurnPos[k]);
          EXPECT_EQ(b.header_position[k], kTurnPos[k]);
        }
      }
}

TEST(Ptx, OtherReadersHaveNoScans) {
  const std::string xyz = "1 2 3\n";
  auto r = reader_on(xyz, "a.xyz");
  EXPECT_EQ(io::scan_source(*r), nullptr);
}

TEST(Ptx, FractionalColoursAndEmptyScans) {
  std::string f = ptx_header(0, 5, kOrigin, kIdentity);  // an empty scan first
  f += ptx_header(1, 1, kOrigin, kIdentity) + "1 1 1 0.5 0.5 1.0 0.0\n";
  auto r = reader_on(f, "a.ptx");
  const auto pts = read_all(*r);
  ASSERT_EQ(pts.size(), 1u);
  EXPECT_EQ(pts[0].rgb[0], 128);
  EXPECT_EQ(pts[0].rgb[1], 255);
  EXPECT_EQ(io::scan_source(*r)->scans().size(), 2u);
}

// ---- malformed input ----------------------------------------------------------------------

namespace {
struct Bad {
  const char* test_name;
  std::string file;
  std::string content;
  bool sized;
  std::string message;
};
void PrintTo(const Bad& b, std::ostream* os) { *os << b.test_name; }

std::vector<Bad> bad_cases() {
  std::vector<Bad> v;
  LasSpec ok;
  ok.points = some_las_points(4, true);
  const std::string good = las_bytes(ok);  // 227 + 4 * 26 = 331 bytes
  {
    std::string b = good;
    b[3] = 'X';
    v.push_back({"LasBadSignature", "bad.las", b, true,
                 "bad.las: at byte offset 0: expected the LAS signature 'LASF', found 'LASX'"});
  }
  {
    LasSpec s = ok;
    s.major = 2;
    s.minor = 0;
    v.push_back({"LasUnsupportedVersion", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 24: unsupported LAS version 2.0; expected 1.0 to 1.4"});
  }
  v.push_back({"LasTruncatedHeader", "bad.las", good.substr(0, 200), true,
               "bad.las: at byte offset 200: file ends inside the LAS header (200 of at least 227 "
               "bytes)"});
  {
    LasSpec s = ok;
    s.minor = 4;
    s.format = 6;
    v.push_back({"LasTruncated14Header", "bad.las", las_bytes(s).substr(0, 300), true,
                 "bad.las: at byte offset 300: file ends inside the LAS 1.4 header (300 of 375 "
                 "bytes)"});
  }
  {
    LasSpec s = ok;
    s.data_offset = 5000;
    v.push_back({"LasDataOffsetBeyondFile", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 96: offset to point data 5000 lies beyond the end of the "
                 "file (331 bytes)"});
    v.push_back({"LasDataOffsetBeyondPipe", "bad.las", las_bytes(s), false,
                 "bad.las: at byte offset 331: offset to point data 5000 lies beyond the end of "
                 "the file"});
  }
  {
    LasSpec s = ok;
    s.data_offset = 100;
    v.push_back({"LasDataOffsetInsideHeader", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 96: offset to point data 100 lies inside the header (227 "
                 "bytes)"});
  }
  {
    LasSpec s = ok;
    s.header_size = 200;
    v.push_back({"LasHeaderSizeTooSmall", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 94: header size 200 is smaller than the 227 bytes of a "
                 "LAS 1.2 header"});
  }
  {
    LasSpec s = ok;
    s.record_length = 20;
    v.push_back({"LasRecordTooShortForFormat", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 105: point record length 20 is smaller than the 26 "
                 "bytes of point data format 2"});
  }
  {
    LasSpec s = ok;
    s.legacy_count = 10;
    v.push_back({"LasCountLargerThanBody", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 331: file ends after 4 of 10 points (26 bytes each)"});
    s.legacy_count = 4000000000;
    v.push_back({"LasAbsurdCount", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 331: file ends after 4 of 4000000000 points (26 bytes "
                 "each)"});
  }
  {
    LasSpec s = ok;
    s.format = 5;
    v.push_back({"LasWaveformFormat", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 104: unsupported point data format 5; expected 0, 1, 2, "
                 "3, 6, 7 or 8 (waveform formats are not read)"});
    s.format = 11;
    v.push_back({"LasUnknownFormat", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 104: unsupported point data format 11; expected 0, 1, 2, "
                 "3, 6, 7 or 8"});
  }
  {
    LasSpec s = ok;
    s.format = 0x80 | 2;
    v.push_back({"LasCompressionBit", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 104: LAZ (compressed LAS) is not supported; expected an "
                 "uncompressed LAS file (point data format 130 has the compression bit set)"});
    v.push_back({"LazExtension", "scan.laz", good, true,
                 "scan.laz: LAZ (compressed LAS) is not supported; expected an uncompressed .las "
                 "file"});
  }
  v.push_back({"LasTruncatedBodyPipe", "bad.las", good.substr(0, 227 + 2 * 26 + 10), false,
               "bad.las: at byte offset 279: file ends after 2 of 4 points"});
  {
    LasSpec s = ok;
    s.scale[1] = 0;
    v.push_back({"LasZeroScale", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 139: Y scale factor 0.000000 is unusable; expected a "
                 "finite non-zero scale"});
    s.scale[1] = NAN;
    v.push_back({"LasNanScale", "bad.las", las_bytes(s), true,
                 "bad.las: at byte offset 139: Y scale factor nan is unusable; expected a finite "
                 "non-zero scale"});
  }

  // PTX
  const std::string head = ptx_header(1, 2, kOrigin, kIdentity);
  v.push_back({"PtxEmptyFile", "bad.ptx", "", true, "bad.ptx: file is empty; expected a point cloud"});
  v.push_back({"PtxTruncatedHeader", "bad.ptx", "2\n2\n0 0 0\n1 0 0\n", true,
               "bad.ptx:4: file ends inside the header of scan 1; expected scanner axis"});
  v.push_back({"PtxNonNumericCount", "bad.ptx", "two\n2\n", true,
               "bad.ptx:1: expected the column count (an integer), found 'two'"});
  v.push_back({"PtxNonNumericToken", "bad.ptx", head + "1 2 3 0.5\n1 x 3 0.5\n", true,
               "bad.ptx:12: expected a number (coordinate), found 'x'"});
  v.push_back({"PtxMoreDeclaredThanBytes", "bad.ptx", ptx_header(1000, 1000, kOrigin, kIdentity) + "1 2 3 4\n",
               true, "bad.ptx:10: scan 1 declares 1000 x 1000 = 1000000 points but only 8 bytes follow"});
  v.push_back({"PtxFewerLinesThanDeclared", "bad.ptx", head + "1 2 3 0.5\n", false,
               "bad.ptx:11: file ends after 1 of 2 point lines of scan 1"});
  {
    double m[16];
    std::copy(kIdentity, kIdentity + 16, m);
    m[3] = 1;
    v.push_back({"PtxTransformLastColumn", "bad.ptx", ptx_header(1, 1, kOrigin, m) + "1 2 3 4\n", true,
                 "bad.ptx:10: the transform's last column is (1 0 0 1); expected 0 0 0 1 (a rigid "
                 "transform with the translation in the 4th row)"});
    std::copy(kIdentity, kIdentity + 16, m);
    m[10] = 0;
    v.push_back({"PtxTransformSingular", "bad.ptx", ptx_header(1, 1, kOrigin, m) + "1 2 3 4\n", true,
                 "bad.ptx:10: the transform is singular (determinant 0); expected a rotation and "
                 "translation"});
    v.push_back({"PtxTransformRowShort", "bad.ptx",
                 "1\n1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0\n", true,
                 "bad.ptx:8: expected 4 values (transform row of 4 numbers), found 3"});
  }
  v.push_back({"PtxWrongColumnCount", "bad.ptx", head + "1 2 3 0.5\n1 2 3 0.5 9 9 9\n", true,
               "bad.ptx:12: expected 4 values like the first point line (x y z intensity), found 7"});
  v.push_back({"PtxUnsupportedColumnCount", "bad.ptx", head + "1 2 3      \n1 2 3 4\n", true,
               "bad.ptx:11: expected 4 or 7 values on a PTX point line (x y z intensity [r g b]), "
               "found 3"});
  return v;
}

class MalformedLasPtx : public ::testing::TestWithParam<Bad> {};

TEST_P(MalformedLasPtx, GivesOneClearError) {
  const Bad& c = GetParam();
  const auto start = std::chrono::steady_clock::now();
  for (size_t buffer : {size_t(256), size_t(1) << 20}) {
    const std::string msg = error_of([&] {
      auto r = reader_on(c.content, c.file, c.sized, buffer);
      read_all(*r);
    });
    EXPECT_EQ(msg, c.message) << "buffer " << buffer;
  }
  EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count(), 1.0);
}

INSTANTIATE_TEST_SUITE_P(LasPtx, MalformedLasPtx, ::testing::ValuesIn(bad_cases()),
                         [](const auto& info) { return std::string(info.param.test_name); });

}  // namespace

TEST(LasStrict, NonFinitePositionIsAnErrorAtItsRecord) {
  LasSpec s;
  s.offset[0] = 1.7e308;
  s.scale[0] = 1e308;
  s.points = {{0, 0, 0, 1}, {5, 0, 0, 1}};  // the second overflows to +inf
  const std::string b = las_bytes(s);
  EXPECT_EQ(read_all(*reader_on(b, "inf.las")).size(), 1u);
  EXPECT_EQ(error_of([&] { read_all(*reader_on(b, "inf.las", true, 1 << 20, true)); }),
            "inf.las: at byte offset 253: non-finite position (inf 2000 300); expected finite "
            "coordinates");
}
