// Tests of the io module: exact round trips, every PLY scalar type and property order, skipped
// elements with lists, the text formats, the NaN/normal policy, and one test per malformed
// input class asserting the exact message (file + line or byte offset + what was expected).
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <bit>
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

namespace fs = std::filesystem;
using namespace specstream;

namespace {

fs::path temp_dir() {
  static fs::path dir = [] {
    fs::path d = fs::temp_directory_path() / ("specstream_io_test." + std::to_string(::getpid()));
    fs::create_directories(d);
    return specstream::test_support::remove_if_passed(d);
  }();
  return dir;
}

std::string tmp(const std::string& name) { return (temp_dir() / name).string(); }

void write_file(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

std::string read_file(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

std::vector<Point> read_all(io::PointReader& r, size_t batch = 1000) {
  std::vector<Point> all, buf(batch);
  while (size_t n = r.read(buf.data(), buf.size())) all.insert(all.end(), buf.begin(), buf.begin() + n);
  return all;
}

std::unique_ptr<io::PointReader> mem_reader(const std::string& bytes, const std::string& name,
                                            bool strict = false) {
  io::ReadOptions o;
  o.drop_invalid = !strict;
  return io::open_point_reader(fileio::memory_source(bytes.data(), bytes.size(), name), name, o);
}

std::vector<Point> read_mem(const std::string& bytes, const std::string& name, bool strict = false) {
  auto r = mem_reader(bytes, name, strict);
  return read_all(*r);
}

// Runs `f`, which must throw a specstream::Error; returns its message.
std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  ADD_FAILURE() << "no error thrown";
  return "";
}

// A byte source that does not know its size (a pipe), so only the streaming checks apply.
class UnsizedSource final : public fileio::ByteSource {
 public:
  UnsizedSource(std::string bytes, std::string name)
      : inner_(fileio::memory_source(nullptr, 0, "")), bytes_(std::move(bytes)), name_(std::move(name)) {
    inner_ = fileio::memory_source(bytes_.data(), bytes_.size(), name_);
  }
  size_t read(void* dst, size_t n) override { return inner_->read(dst, n); }
  const std::string& name() const override { return name_; }
  std::optional<uint64_t> size() const override { return std::nullopt; }

 private:
  std::unique_ptr<fileio::ByteSource> inner_;
  std::string bytes_, name_;
};

// Little helper to build binary bodies in either byte order.
struct Bin {
  std::string s;
  bool be = false;
  template <class T>
  Bin& put(T v) {
    char b[sizeof(T)];
    std::memcpy(b, &v, sizeof v);
    if (be) std::reverse(b, b + sizeof v);
    s.append(b, sizeof v);
    return *this;
  }
};

std::vector<Point> random_points(size_t n, uint32_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-1e3, 1e3);
  std::vector<Point> pts(n);
  for (Point& q : pts) {
    for (double& c : q.p) c = u(rng) * std::pow(10.0, double(rng() % 7) - 3);
    float n3[3];
    double l = 0;
    for (float& c : n3) c = float(u(rng)), l += double(c) * c;
    for (int k = 0; k < 3; ++k) q.n[k] = float(n3[k] / std::sqrt(l));
    for (uint8_t& c : q.rgb) c = uint8_t(rng());
    q.intensity = float(u(rng));
  }
  return pts;
}

void expect_same(const std::vector<Point>& a, const std::vector<Point>& b, uint32_t attrs) {
  ASSERT_EQ(a.size(), b.size());
  for (size_t i = 0; i < a.size(); ++i) {
    for (int k = 0; k < 3; ++k) ASSERT_EQ(a[i].p[k], b[i].p[k]) << "point " << i;
    if (attrs & kAttrNormal) {
      for (int k = 0; k < 3; ++k) ASSERT_EQ(a[i].n[k], b[i].n[k]) << "point " << i;
    }
    if (attrs & kAttrColor) {
      for (int k = 0; k < 3; ++k) ASSERT_EQ(a[i].rgb[k], b[i].rgb[k]) << "point " << i;
    }
    if (attrs & kAttrIntensity) {
      ASSERT_EQ(a[i].intensity, b[i].intensity) << "point " << i;
    }
  }
}

constexpr uint32_t kAll = kAttrNormal | kAttrColor | kAttrIntensity;

void write_points(const std::string& path, const std::vector<Point>& pts, io::WriteOptions o,
                  std::optional<uint64_t> count) {
  auto w = io::create_point_writer(path, o, count);
  // Uneven batches exercise the writer's staging.
  size_t i = 0, step = 1;
  while (i < pts.size()) {
    const size_t k = std::min(step, pts.size() - i);
    w->write(pts.data() + i, k);
    i += k;
    step = step * 3 + 1;
  }
  w->commit();
}

// ---- round trips --------------------------------------------------------------------------

TEST(PlyRoundTrip, BinaryLittleEndianExact) {
  const auto pts = random_points(50000, 1);
  io::WriteOptions o;
  o.attributes = kAll;
  o.comments = {"made by io_test", "second"};
  const std::string path = tmp("rt_le.ply");
  write_points(path, pts, o, pts.size());
  EXPECT_EQ(fs::file_size(path), read_file(path).find("end_header\n") + 11 + 43 * pts.size());
  auto r = io::open_point_reader(path);
  EXPECT_EQ(r->info().format, "ply-binary-le");
  EXPECT_EQ(r->info().count, pts.size());
  EXPECT_EQ(r->info().attributes, kAll);
  EXPECT_EQ(r->info().comments, o.comments);
  expect_same(read_all(*r, 777), pts, kAll);
  EXPECT_EQ(r->dropped_points(), 0u);
  for (const auto& e : fs::directory_iterator(temp_dir()))
    EXPECT_EQ(e.path().string().find(".tmp."), std::string::npos) << e.path();
}

TEST(PlyRoundTrip, AsciiExact) {
  const auto pts = random_points(5000, 2);
  io::WriteOptions o;
  o.ascii = true;
  o.attributes = kAll;
  const std::string path = tmp("rt_ascii.ply");
  write_points(path, pts, o, pts.size());
  auto r = io::open_point_reader(path);
  EXPECT_EQ(r->info().format, "ply-ascii");
  expect_same(read_all(*r), pts, kAll);
}

TEST(PlyRoundTrip, UnknownCountIsPatchedIntoPaddedField) {
  const auto pts = random_points(1234, 3);
  for (bool ascii : {false, true}) {
    io::WriteOptions o;
    o.ascii = ascii;
    o.attributes = kAttrNormal;
    const std::string path = tmp(ascii ? "rt_nocount_a.ply" : "rt_nocount.ply");
    write_points(path, pts, o, std::nullopt);
    EXPECT_NE(read_file(path).find("element vertex 1234                \n"), std::string::npos);
    auto r = io::open_point_reader(path);
    EXPECT_EQ(r->info().count, 1234u);
    EXPECT_EQ(r->info().attributes, kAttrNormal);
    expect_same(read_all(*r), pts, kAttrNormal);
  }
}

TEST(PlyRoundTrip, PositionsOnlyAndEmpty) {
  const std::string path = tmp("rt_empty.ply");
  write_points(path, {}, {}, 0);
  auto r = io::open_point_reader(path);
  EXPECT_EQ(r->info().count, 0u);
  EXPECT_EQ(r->info().attributes, 0u);
  EXPECT_TRUE(read_all(*r).empty());
}

TEST(XyzRoundTrip, AllAttributeCombinationsExact) {
  const auto pts = random_points(3000, 4);
  const std::vector<std::pair<uint32_t, uint32_t>> cases = {  // written attrs -> read attrs
      {0, 0},
      {kAttrIntensity, kAttrIntensity},
      {kAttrNormal, kAttrNormal},
      {kAttrColor, kAttrColor | kAttrIntensity},
      {kAttrIntensity | kAttrColor, kAttrIntensity | kAttrColor},
      {kAttrNormal | kAttrColor, kAttrNormal | kAttrColor}};
  for (const char* ext : {".xyz", ".csv", ".pts", ".txt"}) {
    for (auto [w, rattr] : cases) {
      io::WriteOptions o;
      o.attributes = w;
      o.comments = {"c1"};
      const std::string path = tmp(std::string("rt") + std::to_string(w) + ext);
      write_points(path, pts, o, pts.size());
      auto r = io::open_point_reader(path);
      EXPECT_EQ(r->info().attributes, rattr) << path;
      EXPECT_EQ(r->info().comments, std::vector<std::string>{"c1"}) << path;
      if (std::string(ext) == ".pts") {
        EXPECT_EQ(r->info().count, pts.size());
      }
      // Colour without normals is written as x y z i r g b: the intensity column then holds
      // the point's intensity, which these points have, so every read attribute compares.
      expect_same(read_all(*r), pts, rattr);
    }
  }
}

// ---- PLY variants -------------------------------------------------------------------------

TEST(Ply, BigEndianHandWritten) {
  std::string h =
      "ply\r\nformat binary_big_endian 1.0\r\ncomment written by hand\r\nobj_info ignored\r\n"
      "element vertex 2\r\nproperty float x\r\nproperty double y\r\nproperty int z\r\n"
      "property uchar red\r\nproperty uchar green\r\nproperty uchar blue\r\n"
      "property float scalar_intensity\r\nend_header\r\n";
  Bin b;
  b.be = true;
  b.put(1.5f).put(-2.25).put(int32_t(-7)).put(uint8_t(1)).put(uint8_t(2)).put(uint8_t(255)).put(0.5f);
  b.put(3.0f).put(1e300).put(int32_t(123456789)).put(uint8_t(0)).put(uint8_t(0)).put(uint8_t(0)).put(-1.f);
  auto r = mem_reader(h + b.s, "be.ply");
  EXPECT_EQ(r->info().format, "ply-binary-be");
  EXPECT_EQ(r->info().attributes, kAttrColor | kAttrIntensity);
  EXPECT_EQ(r->info().comments, std::vector<std::string>{"written by hand"});
  auto pts = read_all(*r);
  ASSERT_EQ(pts.size(), 2u);
  EXPECT_EQ(pts[0].p[0], 1.5);
  EXPECT_EQ(pts[0].p[1], -2.25);
  EXPECT_EQ(pts[0].p[2], -7);
  EXPECT_EQ(pts[0].rgb[2], 255);
  EXPECT_EQ(pts[0].intensity, 0.5f);
  EXPECT_EQ(pts[1].p[1], 1e300);
  EXPECT_EQ(pts[1].p[2], 123456789);
}

struct TypeCase {
  const char* name;
  const char* alias;
  double value;  // representable in the type
};
const TypeCase kTypes[] = {{"char", "int8", -100},       {"uchar", "uint8", 200},
                           {"short", "int16", -30000},   {"ushort", "uint16", 60000},
                           {"int", "int32", -2000000000}, {"uint", "uint32", 4000000000.0},
                           {"float", "float32", 0.15625}, {"double", "float64", 1.0 / 3}};

void put_typed(Bin& b, const std::string& type, double v) {
  if (type == "char" || type == "int8") b.put(int8_t(v));
  else if (type == "uchar" || type == "uint8") b.put(uint8_t(v));
  else if (type == "short" || type == "int16") b.put(int16_t(v));
  else if (type == "ushort" || type == "uint16") b.put(uint16_t(v));
  else if (type == "int" || type == "int32") b.put(int32_t(v));
  else if (type == "uint" || type == "uint32") b.put(uint32_t(v));
  else if (type == "float" || type == "float32") b.put(float(v));
  else b.put(v);
}

std::string ascii_typed(double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.17g", v);
  return buf;
}

// x, y, z and nx, ny, nz and intensity take every scalar type (both spellings), in shuffled
// property orders among extra properties of every type, in all three encodings.
TEST(Ply, AllScalarTypesInShuffledOrders) {
  std::mt19937 rng(7);
  const char* targets[] = {"x", "y", "z", "intensity"};
  int files = 0;
  for (const char* fmt : {"ascii", "binary_little_endian", "binary_big_endian"}) {
    for (const TypeCase& t : kTypes) {
      for (int alias = 0; alias < 2; ++alias) {
        const std::string type = alias ? t.alias : t.name;
        struct Prop { std::string type, name; double value; };
        std::vector<Prop> props;
        for (int k = 0; k < 4; ++k) props.push_back({type, targets[k], t.value * (k % 2 ? 1 : 1)});
        for (const TypeCase& e : kTypes) props.push_back({e.name, std::string("extra_") + e.name, e.value});
        std::shuffle(props.begin(), props.end(), rng);
        std::string h = std::string("ply\nformat ") + fmt + " 1.0\nelement vertex 3\n";
        for (const Prop& p : props) h += "property " + p.type + " " + p.name + "\n";
        h += "end_header\n";
        Bin b;
        b.be = std::string(fmt) == "binary_big_endian";
        std::string text;
        for (int i = 0; i < 3; ++i) {
          for (const Prop& p : props) {
            put_typed(b, p.type, p.value);
            text += ascii_typed(p.value) + " ";
          }
          text += "\n";
        }
        auto pts = read_mem(h + (std::string(fmt) == "ascii" ? text : b.s), "types.ply");
        ASSERT_EQ(pts.size(), 3u) << fmt << " " << type;
        const double expect = type == "float" || type == "float32" ? double(float(t.value)) : t.value;
        for (const Point& q : pts) {
          EXPECT_EQ(q.p[0], expect) << fmt << " " << type;
          EXPECT_EQ(q.p[1], expect) << fmt << " " << type;
          EXPECT_EQ(q.p[2], expect) << fmt << " " << type;
          EXPECT_EQ(q.intensity, float(t.value)) << fmt << " " << type;
        }
        ++files;
      }
    }
  }
  EXPECT_EQ(files, 48);
}

TEST(Ply, FloatColoursAreScaledAndNormalsNormalised) {
  std::string h =
      "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
      "property float z\nproperty double nx\nproperty double ny\nproperty double nz\n"
      "property float red\nproperty float green\nproperty float blue\nend_header\n";
  Bin b;
  b.put(1.f).put(2.f).put(3.f).put(0.0).put(3.0).put(4.0).put(1.f).put(0.5f).put(0.f);
  auto pts = read_mem(h + b.s, "c.ply");
  ASSERT_EQ(pts.size(), 1u);
  EXPECT_EQ(pts[0].rgb[0], 255);
  EXPECT_EQ(pts[0].rgb[1], 128);
  EXPECT_EQ(pts[0].rgb[2], 0);
  EXPECT_FLOAT_EQ(pts[0].n[1], 0.6f);
  EXPECT_FLOAT_EQ(pts[0].n[2], 0.8f);
}

// Faces and edges before and after the vertex element, with list properties of every count
// type, are skipped; the vertices come out right in all encodings.
TEST(Ply, ElementsBeforeAndAfterVertexWithListsAreSkipped) {
  for (const char* fmt : {"ascii", "binary_little_endian", "binary_big_endian"}) {
    const bool ascii = std::string(fmt) == "ascii";
    std::string h = std::string("ply\nformat ") + fmt + " 1.0\n"
        "element face 2\nproperty uchar flags\nproperty list uchar int vertex_indices\n"
        "property list uint double weights\n"
        "element material 1\nproperty list ushort char name\nproperty list char short other\n"
        "element vertex 2\nproperty double x\nproperty double y\nproperty double z\n"
        "element edge 1\nproperty list int int ends\nend_header\n";
    Bin b;
    b.be = std::string(fmt) == "binary_big_endian";
    std::string text;
    // face 0: 3 indices, 2 weights; face 1: 0 indices, 1 weight
    b.put(uint8_t(9)).put(uint8_t(3)).put(int32_t(0)).put(int32_t(1)).put(int32_t(2));
    b.put(uint32_t(2)).put(0.5).put(0.25);
    b.put(uint8_t(1)).put(uint8_t(0)).put(uint32_t(1)).put(1.0);
    text += "9 3 0 1 2 2 0.5 0.25\n1 0 1 1\n";
    b.put(uint16_t(3)).put('a').put('b').put('c').put(int8_t(1)).put(int16_t(5));
    text += "3 97 98 99 1 5\n";
    b.put(1.0).put(2.0).put(3.0).put(4.0).put(5.0).put(6.0);
    text += "1 2 3\n4 5 6\n";
    b.put(int32_t(2)).put(int32_t(0)).put(int32_t(1));
    text += "2 0 1\n";
    auto pts = read_mem(h + (ascii ? text : b.s), "faces.ply");
    ASSERT_EQ(pts.size(), 2u) << fmt;
    EXPECT_EQ(pts[0].p[0], 1.0);
    EXPECT_EQ(pts[1].p[2], 6.0);
  }
}

// More data than the header declares (a heap overflow in some readers): the reader returns
// exactly the declared vertices and never looks past them.
TEST(Ply, TrailingDataAfterVerticesIsIgnored) {
  std::string h = "ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n"
                  "property float y\nproperty float z\nend_header\n";
  Bin b;
  for (int i = 0; i < 5 * 3; ++i) b.put(float(i));
  auto r = mem_reader(h + b.s + "garbage", "more.ply");
  auto pts = read_all(*r);
  ASSERT_EQ(pts.size(), 2u);
  EXPECT_EQ(pts[1].p[2], 5.0);
}

TEST(Ply, HeaderLongerThanLimit) {
  std::string h = "ply\nformat ascii 1.0\n";
  while (h.size() < (4u << 20) + 100) h += "comment " + std::string(100, 'c') + "\n";
  const std::string msg = error_of([&] { mem_reader(h, "long.ply"); });
  EXPECT_NE(msg.find("long.ply:"), std::string::npos) << msg;
  EXPECT_NE(msg.find(": header longer than 4194304 bytes; expected 'end_header'"),
            std::string::npos) << msg;
}

TEST(Ply, SniffedFromContentWithoutExtension) {
  std::string f = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                  "property float z\nend_header\n1 2 3\n";
  const std::string path = tmp("noext.dat");
  write_file(path, f);
  auto r = io::open_point_reader(path);
  EXPECT_EQ(read_all(*r).size(), 1u);
  write_file(tmp("off.bin"), "OFF\n1 0 0\n1 2 3\n");
  EXPECT_EQ(io::open_point_reader(tmp("off.bin"))->info().format, "off");
}

// ---- text formats -------------------------------------------------------------------------

TEST(Xyz, ColumnLayouts) {
  struct Case {
    std::string text;
    uint32_t attrs;
    Point expect;
  };
  Point p3;
  p3.p[0] = 1, p3.p[1] = 2, p3.p[2] = 3;
  Point p4 = p3;
  p4.intensity = -5;
  Point p6 = p3;
  p6.n[0] = 0, p6.n[1] = 0, p6.n[2] = 1;
  Point p7 = p4;
  p7.rgb[0] = 10, p7.rgb[1] = 20, p7.rgb[2] = 255;
  Point p9 = p6;
  p9.rgb[0] = 10, p9.rgb[1] = 20, p9.rgb[2] = 255;
  const std::vector<Case> cases = {
      {"1 2 3\n1 2 3\n", 0, p3},
      {"1\t2\t3\r\n1,2,3\r\n", 0, p3},
      {"# scan of a part\n#second\n\n1, 2, 3\n  1 2 3  # trailing\n\n", 0, p3},
      {"2\n1 2 3 -5\n1 2 3 -5\n", kAttrIntensity, p4},
      {"1 2 3 0 0 1\n1 2 3 0 0 2\n", kAttrNormal, p6},
      {"1 2 3 -5 10 20 255\n1 2 3 -5 10 20 300\n", kAttrIntensity | kAttrColor, p7},
      {"1 2 3 0 0 1 10 20 255\n+1 2e0 3 0 0 1 10 20 255\n", kAttrNormal | kAttrColor, p9},
  };
  for (const Case& c : cases) {
    auto r = mem_reader(c.text, "t.xyz");
    EXPECT_EQ(r->info().attributes, c.attrs) << c.text;
    auto pts = read_all(*r);
    ASSERT_EQ(pts.size(), 2u) << c.text;
    expect_same(pts, {c.expect, c.expect}, c.attrs);
  }
  auto r = mem_reader("# scan of a part\n#second\n1 2 3\n", "t.txt");
  EXPECT_EQ(r->info().comments, (std::vector<std::string>{"scan of a part", "second"}));
  r = mem_reader("2\n1 2 3 -5\n1 2 3 -5\n", "t.pts");
  EXPECT_EQ(r->info().count, 2u);
  EXPECT_EQ(r->info().format, "pts");
}

TEST(Off, VariantsAndCountsOnNextLine) {
  auto pts = read_mem("# comment\nOFF\n# another\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "a.off");
  ASSERT_EQ(pts.size(), 3u);
  EXPECT_EQ(pts[1].p[0], 1);
  auto r = mem_reader("NOFF 2 0 0\n1 2 3 0 0 2\n4 5 6 1 0 0\n", "b.off");
  EXPECT_EQ(r->info().attributes, kAttrNormal);
  pts = read_all(*r);
  ASSERT_EQ(pts.size(), 2u);
  EXPECT_EQ(pts[0].n[2], 1.0f);
  r = mem_reader("COFF\n2 1\n1 2 3 255 0 0 255\n4 5 6 1.0 0.5 0.0\n3 0 1 x garbage\n", "c.off");
  EXPECT_EQ(r->info().attributes, kAttrColor);
  pts = read_all(*r);
  ASSERT_EQ(pts.size(), 2u);
  EXPECT_EQ(pts[0].rgb[0], 255);
  EXPECT_EQ(pts[1].rgb[1], 128);
  EXPECT_EQ(r->info().count, 2u);
}

// ---- NaN / normal policy ------------------------------------------------------------------

TEST(Policy, NonFinitePositionsAndBadNormalsDroppedAndCounted) {
  std::string h =
      "ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
      "property float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n";
  const float nan = std::nanf(""), inf = INFINITY;
  Bin b;
  b.put(1.f).put(2.f).put(3.f).put(0.f).put(0.f).put(2.f);    // ok, normal scaled
  b.put(nan).put(2.f).put(3.f).put(0.f).put(0.f).put(1.f);    // NaN x
  b.put(1.f).put(-inf).put(3.f).put(0.f).put(0.f).put(1.f);   // -Inf y
  b.put(1.f).put(2.f).put(3.f).put(0.f).put(0.f).put(0.f);    // zero normal
  b.put(1.f).put(2.f).put(3.f).put(nan).put(0.f).put(1.f);    // NaN normal
  auto r = mem_reader(h + b.s, "nan.ply");
  auto pts = read_all(*r);
  ASSERT_EQ(pts.size(), 1u);
  EXPECT_EQ(pts[0].n[2], 1.0f);
  EXPECT_EQ(r->dropped_points(), 4u);

  auto t = mem_reader("1 2 3\nnan 2 3\n1 inf 3\n4 5 6\n1e999 1 1\n", "nan.xyz");
  EXPECT_EQ(read_all(*t).size(), 2u);
  EXPECT_EQ(t->dropped_points(), 3u);
}

// ---- malformed inputs ---------------------------------------------------------------------

std::string ply_head(const std::string& format, const std::string& rest) {
  return "ply\nformat " + format + " 1.0\n" + rest;
}
const std::string kXyzFloat = "property float x\nproperty float y\nproperty float z\n";

struct Bad {
  const char* test_name;
  std::string file;      // name used for the source (chooses the format)
  std::string content;
  bool strict;
  bool sized;            // false: a source without a known size (pipe)
  std::string message;   // the exact message
};

std::string body_floats(int n) {
  Bin b;
  for (int i = 0; i < n; ++i) b.put(float(i));
  return b.s;
}

std::vector<Bad> bad_cases() {
  const std::string le = "binary_little_endian";
  const std::string h10 = ply_head(le, "element vertex 10\n" + kXyzFloat + "end_header\n");
  const std::string h3a = ply_head("ascii", "element vertex 3\n" + kXyzFloat + "end_header\n");
  Bin neg_list;
  neg_list.put(int32_t(-1));
  Bin huge_list;
  huge_list.put(uint32_t(0xFFFFFFFFu)).put(1.0);
  Bin nan_body;
  nan_body.put(1.f).put(2.f).put(3.f).put(1.f).put(std::nanf("")).put(3.f);
  return {
      {"EmptyFile", "bad.ply", "", false, true, "bad.ply: file is empty; expected a point cloud"},
      {"EmptyPipe", "bad.ply", "", false, false, "bad.ply: file is empty; expected a point cloud"},
      {"TruncatedHeader", "bad.ply", "ply\nformat ascii 1.0\nelement vert", false, true,
       "bad.ply:3: header is truncated (file ends inside this line); expected 'end_header'"},
      {"HeaderNeverTerminated", "bad.ply",
       ply_head(le, "element vertex 1\n" + kXyzFloat), false, true,
       "bad.ply:6: header ends before 'end_header'"},
      {"HeaderRunsIntoBinary", "bad.ply",
       ply_head(le, "element vertex 1\n" + kXyzFloat) + std::string("\x01\x02 zz\n", 6), false, true,
       "bad.ply:7: unknown header keyword '?" "?'; expected format, comment, obj_info, element, "
       "property or end_header"},
      {"HeaderLineLongerThanBuffer", "bad.ply",
       "ply\nformat ascii 1.0\ncomment " + std::string(1100000, 'a'), false, true,
       "bad.ply:3: line longer than 1048576 bytes; expected a text line"},
      {"UnknownFormat", "bad.dat", "hello world\n1 2 3\n", false, true,
       "bad.dat: unknown format; expected a .ply, .xyz, .pts, .txt, .csv or .off file, or content "
       "starting with 'ply' or 'OFF'"},
      {"NotPlyMagic", "bad.ply", "PLY\nformat ascii 1.0\n", false, true,
       "bad.ply:1: expected 'ply' on the first line, found 'PLY'"},
      {"MissingVertexElement", "bad.ply",
       ply_head("ascii", "element face 0\nproperty list uchar int vertex_indices\nend_header\n"),
       false, true,
       "bad.ply:5: no 'vertex' element in the header; expected 'element vertex <count>'"},
      {"MissingY", "bad.ply",
       ply_head("ascii", "element vertex 1\nproperty float x\nproperty float z\nend_header\n1 2\n"),
       false, true, "bad.ply:6: element 'vertex' has no property 'y'; expected x, y and z"},
      {"CountLargerThanBodyBinary", "bad.ply", h10 + body_floats(6), false, true,
       "bad.ply: at byte offset " + std::to_string(h10.size() + 24) +
           ": file ends after 2 of 10 vertices (12 bytes each)"},
      {"CountLargerThanBodyBinaryPipe", "bad.ply", h10 + body_floats(6), false, false,
       "bad.ply: at byte offset " + std::to_string(h10.size() + 24) +
           ": file ends after 2 of 10 vertices"},
      {"TruncatedBinaryRecord", "bad.ply", h10 + body_floats(7), false, false,
       "bad.ply: at byte offset " + std::to_string(h10.size() + 24) +
           ": file ends after 2 of 10 vertices"},
      {"CountLargerThanBodyAscii", "bad.ply", h3a + "1 2 3\n4 5 6\n", false, true,
       "bad.ply:9: file ends after 2 of 3 vertices"},
      {"FewerLinesThanDeclaredAsciiPipe", "bad.ply", h3a + "1 2 3\n", false, false,
       "bad.ply:8: file ends after 1 of 3 vertices"},
      {"NegativeCount", "bad.ply", ply_head("ascii", "element vertex -5\n"), false, true,
       "bad.ply:3: negative count '-5' for element 'vertex'; expected a count >= 0"},
      {"CountNotANumber", "bad.ply", ply_head("ascii", "element vertex many\n"), false, true,
       "bad.ply:3: expected a count for element 'vertex', found 'many'"},
      {"CountOverflowsUint64", "bad.ply", ply_head("ascii", "element vertex 99999999999999999999999\n"),
       false, true, "bad.ply:3: count '99999999999999999999999' for element 'vertex' is too large"},
      {"AbsurdCountBinary", "bad.ply",
       ply_head(le, "element vertex 1000000000000000\n" + kXyzFloat + "end_header\n") +
           body_floats(3),
       false, true,
       "bad.ply: at byte offset 142: file ends after 1 of 1000000000000000 vertices (12 bytes "
       "each)"},
      {"AbsurdCountAscii", "bad.ply",
       ply_head("ascii", "element vertex 1000000000000000\n" + kXyzFloat + "end_header\n1 2 3\n"),
       false, true,
       "bad.ply: at byte offset 115: header declares 1000000000000000 items of element 'vertex' "
       "(at least 2 bytes each) but only 6 bytes follow"},
      {"AbsurdFaceCountBeforeVertex", "bad.ply",
       ply_head(le, "element face 1000000000000000\nproperty list uchar int vertex_indices\n"
                    "element vertex 1\n" + kXyzFloat + "end_header\n") + body_floats(3),
       false, true,
       "bad.ply: at byte offset 184: header declares 1000000000000000 items of element 'face' (at "
       "least 1 bytes each) but only 12 bytes follow"},
      {"WrongFormatLine", "bad.ply", "ply\nformat binary 1.0\n", false, true,
       "bad.ply:2: expected 'format ascii 1.0', 'format binary_little_endian 1.0' or 'format "
       "binary_big_endian 1.0', found 'format binary 1.0'"},
      {"UnsupportedVersion", "bad.ply", "ply\nformat ascii 2.0\n", false, true,
       "bad.ply:2: unsupported PLY version '2.0'; expected 1.0"},
      {"ElementBeforeFormat", "bad.ply", "ply\nelement vertex 1\n", false, true,
       "bad.ply:2: expected a 'format' line before the first 'element'"},
      {"PropertyBeforeElement", "bad.ply", ply_head("ascii", "property float x\n"), false, true,
       "bad.ply:3: 'property' before any 'element'"},
      {"ListPropertyInVertex", "bad.ply",
       ply_head("ascii", "element vertex 1\nproperty list uchar float x\n"), false, true,
       "bad.ply:4: list property 'x' in element 'vertex' is not supported; expected scalar "
       "properties"},
      {"UnknownScalarType", "bad.ply", ply_head("ascii", "element vertex 1\nproperty int64 x\n"),
       false, true,
       "bad.ply:4: unknown property type 'int64'; expected one of char uchar short ushort int "
       "uint float double (or int8 uint8 int16 uint16 int32 uint32 float32 float64)"},
      {"DuplicateProperty", "bad.ply",
       ply_head("ascii", "element vertex 1\nproperty float x\nproperty double x\n"), false, true,
       "bad.ply:5: duplicate property 'x' in element 'vertex'"},
      {"ListCountTypeFloat", "bad.ply",
       ply_head(le, "element face 1\nproperty list float int vertex_indices\n"), false, true,
       "bad.ply:4: list count type 'float' is not an integer type; expected uchar, ushort, uint, "
       "..."},
      {"NegativeListCount", "bad.ply",
       ply_head(le, "element face 1\nproperty list int int vertex_indices\nelement vertex 0\n" +
                        kXyzFloat + "end_header\n") + neg_list.s,
       false, true,
       "bad.ply: at byte offset 167: negative list count -1 in property 'vertex_indices' of "
       "element 'face'"},
      {"HugeListCountInSmallFile", "bad.ply",
       ply_head(le, "element face 1\nproperty list uint double w\nelement vertex 0\n" + kXyzFloat +
                        "end_header\n") + huge_list.s,
       false, true, "bad.ply: at byte offset 170: file ends inside element 'face' (item 1 of 1)"},
      {"NonNumericToken", "bad.ply", h3a + "1 abc 3\n", false, true,
       "bad.ply:8: expected a number for property 'y', found 'abc'"},
      {"AsciiPlyTooManyValues", "bad.ply", h3a + "1 2 3 4\n", false, true,
       "bad.ply:8: expected 3 values (the properties of element 'vertex'), found 4"},
      {"XyzWrongColumnCount", "bad.xyz", "1 2 3\n4 5 6\n\n7 8\n", false, true,
       "bad.xyz:4: expected 3 columns like the first data line, found 2"},
      {"XyzUnsupportedFirstLine", "bad.xyz", "# c\n1 2 3 4 5\n", false, true,
       "bad.xyz:2: expected 3, 4, 6, 7 or 9 columns (x y z [i] [nx ny nz] [r g b]), found 5"},
      {"XyzNonNumeric", "bad.xyz", "1 2 3\n1 2 x3\n", false, true,
       "bad.xyz:2: expected a number (coordinate), found 'x3'"},
      {"NanStrictText", "bad.xyz", "1 2 3\nnan 2 3\n", true, true,
       "bad.xyz:2: non-finite position (nan 2 3); expected finite coordinates"},
      {"InfStrictAsciiPly", "bad.ply", h3a + "1 2 3\n1 -inf 3\n", true, true,
       "bad.ply:9: non-finite position (1 -inf 3); expected finite coordinates"},
      {"NanStrictBinary", "bad.ply",
       ply_head(le, "element vertex 2\n" + kXyzFloat + "end_header\n") + nan_body.s, true, true,
       "bad.ply: at byte offset 127: non-finite position (1 nan 3); expected finite coordinates"},
      {"ZeroNormalStrict", "bad.xyz", "1 2 3 0 0 1\n1 2 3 0 0 0\n", true, true,
       "bad.xyz:2: unusable normal (0 0 0), zero or non-finite; expected a non-zero finite "
       "normal"},
      {"NonFiniteNormalStrict", "bad.xyz", "1 2 3 0 inf 1\n", true, true,
       "bad.xyz:1: unusable normal (0 inf 1), zero or non-finite; expected a non-zero finite "
       "normal"},
      {"OffMissingCounts", "bad.off", "OFF\n", false, true,
       "bad.off:1: file ends before the OFF vertex/face counts"},
      {"OffNegativeCount", "bad.off", "OFF\n-3 0 0\n", false, true,
       "bad.off:2: negative vertex count '-3'; expected a count >= 0"},
      {"OffAbsurdCount", "bad.off", "OFF 1000000000000 0 0\n1 2 3\n", false, true,
       "bad.off:1: header declares 1000000000000 vertices but only 6 bytes follow"},
      {"OffFewerVertices", "bad.off", "OFF\n3 0 0\n1.000000 2.000000 3.000000\n", false, true,
       "bad.off:3: file ends after 1 of 3 vertices"},
      {"OffWrongColumns", "bad.off", "NOFF\n1 0 0\n1 2 3\n", false, true,
       "bad.off:3: expected 6 values on an NOFF vertex line, found 3"},
      {"OffWrongKeyword", "bad.off", "OFFX\n1 0 0\n", false, true,
       "bad.off:1: expected 'OFF' (or NOFF, COFF, CNOFF, STOFF) on the first line, found 'OFFX'"},
  };
}

void PrintTo(const Bad& b, std::ostream* os) { *os << b.test_name; }

class Malformed : public ::testing::TestWithParam<Bad> {};

TEST_P(Malformed, GivesOneClearError) {
  const Bad& c = GetParam();
  const auto start = std::chrono::steady_clock::now();
  const std::string msg = error_of([&] {
    io::ReadOptions o;
    o.drop_invalid = !c.strict;
    std::unique_ptr<fileio::ByteSource> src =
        c.sized ? fileio::memory_source(c.content.data(), c.content.size(), c.file)
                : std::make_unique<UnsizedSource>(c.content, c.file);
    auto r = io::open_point_reader(std::move(src), c.file, o);
    read_all(*r);
  });
  EXPECT_EQ(msg, c.message);
  EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count(), 1.0);
}

INSTANTIATE_TEST_SUITE_P(Io, Malformed, ::testing::ValuesIn(bad_cases()),
                         [](const auto& info) { return std::string(info.param.test_name); });

// ---- file-system level failures -----------------------------------------------------------

TEST(MalformedFs, DirectoryAsInput) {
  const std::string d = tmp("a_directory.ply");
  fs::create_directories(d);
  EXPECT_EQ(error_of([&] { io::open_point_reader(d); }),
            "cannot read '" + d + "': it is a directory, expected a file");
}

TEST(MalformedFs, MissingPath) {
  const std::string p = tmp("does_not_exist.ply");
  EXPECT_EQ(error_of([&] { io::open_point_reader(p); }),
            "cannot open '" + p + "': No such file or directory");
}

TEST(MalformedFs, OutputDirectoryNotWritable) {
  // The tests may run as root, for whom permission bits do not apply: a path below a regular
  // file cannot be created by anyone.
  const std::string file = tmp("plain_file");
  write_file(file, "x");
  const std::string out = file + "/out.ply";
  EXPECT_EQ(error_of([&] { io::create_point_writer(out, {}, 1); }),
            "cannot create '" + out + ".tmp." + std::to_string(::getpid()) +
                "': Not a directory");
}

TEST(MalformedFs, DiskFullWhileWritingLeavesNothing) {
  const auto pts = random_points(100000, 5);  // > 1 MiB, so writes happen before commit
  for (uint64_t nth : {1, 2, 3}) {
    for (const char* name : {"full.ply", "full.xyz"}) {
      const std::string out = tmp(name);
      std::string msg;
      {
        auto w = io::create_point_writer(out, {}, pts.size());
        fileio::arm_fault(fileio::Op::Write, nth, ENOSPC);
        msg = error_of([&] {
          w->write(pts.data(), pts.size());
          w->commit();
        });
        fileio::disarm_faults();
        EXPECT_EQ(error_of([&] { w->commit(); }),
                  "cannot commit '" + out + "': an earlier write failed");
      }
      EXPECT_EQ(msg, "cannot write '" + out + ".tmp." + std::to_string(::getpid()) +
                         "': No space left on device");
      EXPECT_FALSE(fs::exists(out));
      EXPECT_FALSE(fs::exists(out + ".tmp." + std::to_string(::getpid())));
    }
  }
}

TEST(MalformedFs, CommitRefusesWrongCount) {
  const auto pts = random_points(10, 6);
  const std::string out = tmp("short.ply");
  {
    auto w = io::create_point_writer(out, {}, 11);
    w->write(pts.data(), 10);
    EXPECT_EQ(error_of([&] { w->commit(); }),
              "cannot commit '" + out + "': 10 points were written but 11 were announced");
    EXPECT_EQ(error_of([&] { w->write(pts.data(), 2); }),
              "cannot write '" + out + "': more points than the 11 announced");
  }
  EXPECT_FALSE(fs::exists(out));
  EXPECT_EQ(error_of([&] { io::create_point_writer(tmp("x.abc"), {}, 1); }),
            "cannot write '" + tmp("x.abc") +
                "': unknown output format; expected a .ply, .xyz, .pts, .txt, .csv or .las name");
}

// Bounded memory: a reader never allocates by header count, and its working set is the buffer.
TEST(Streaming, ReadsFromAPipeInBatchesAcrossBufferRefills) {
  const auto pts = random_points(70000, 8);  // 3 MB: several buffer refills, records straddle
  io::WriteOptions o;
  o.attributes = kAll;
  const std::string path = tmp("stream.ply");
  write_points(path, pts, o, pts.size());
  auto bytes = read_file(path);
  auto r = io::open_point_reader(std::make_unique<UnsizedSource>(bytes, "pipe"), "ply");
  expect_same(read_all(*r, 4099), pts, kAll);
}

}  // namespace
