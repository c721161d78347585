// PLY reader: ascii, binary little and big endian. The header is parsed into elements and
// properties; the vertex element gets a per-property offset/type table so that binary records
// are decoded straight from the input buffer, with memcpy fast paths for the common layouts.
// Elements before the vertex element are skipped (list properties included); the reader stops
// after the last vertex and never looks at what follows.
#include <algorithm>
#include <bit>
#include <cmath>
#include <cstring>

#include "io/readers.hpp"

namespace specstream::io::detail {
namespace {

enum class PlyType : uint8_t { Char, UChar, Short, UShort, Int, UInt, Float, Double };

size_t type_size(PlyType t) {
  switch (t) {
    case PlyType::Char: case PlyType::UChar: return 1;
    case PlyType::Short: case PlyType::UShort: return 2;
    case PlyType::Int: case PlyType::UInt: case PlyType::Float: return 4;
    case PlyType::Double: return 8;
  }
  return 0;
}

bool is_integer(PlyType t) { return t != PlyType::Float && t != PlyType::Double; }

bool parse_type(std::string_view s, PlyType& t) {
  static const struct { const char* name; PlyType type; } names[] = {
      {"char", PlyType::Char},     {"int8", PlyType::Char},      {"uchar", PlyType::UChar},
      {"uint8", PlyType::UChar},   {"short", PlyType::Short},    {"int16", PlyType::Short},
      {"ushort", PlyType::UShort}, {"uint16", PlyType::UShort},  {"int", PlyType::Int},
      {"int32", PlyType::Int},     {"uint", PlyType::UInt},      {"uint32", PlyType::UInt},
      {"float", PlyType::Float},   {"float32", PlyType::Float},  {"double", PlyType::Double},
      {"float64", PlyType::Double}};
  for (const auto& n : names) {
    if (s == n.name) {
      t = n.type;
      return true;
    }
  }
  return false;
}

constexpr const char* kTypeList =
    "char uchar short ushort int uint float double (or int8 uint8 int16 uint16 int32 uint32 "
    "float32 float64)";

template <class T>
T load(const char* p, bool swap) {
  if constexpr (sizeof(T) == 1) {
    T v;
    std::memcpy(&v, p, 1);
    return v;
  } else {
    using U = std::conditional_t<sizeof(T) == 2, uint16_t,
                                 std::conditional_t<sizeof(T) == 4, uint32_t, uint64_t>>;
    U u;
    std::memcpy(&u, p, sizeof u);
    if (swap) {
      if constexpr (sizeof(T) == 2) u = __builtin_bswap16(u);
      if constexpr (sizeof(T) == 4) u = __builtin_bswap32(u);
      if constexpr (sizeof(T) == 8) u = __builtin_bswap64(u);
    }
    return std::bit_cast<T>(u);
  }
}

inline double decode(const char* p, PlyType t, bool swap) {
  switch (t) {
    case PlyType::Char: return load<int8_t>(p, swap);
    case PlyType::UChar: return load<uint8_t>(p, swap);
    case PlyType::Short: return load<int16_t>(p, swap);
    case PlyType::UShort: return load<uint16_t>(p, swap);
    case PlyType::Int: return load<int32_t>(p, swap);
    case PlyType::UInt: return load<uint32_t>(p, swap);
    case PlyType::Float: return load<float>(p, swap);
    case PlyType::Double: return load<double>(p, swap);
  }
  return 0;
}

// List counts are integers; a negative one is reported by the caller.
inline int64_t decode_count(const char* p, PlyType t, bool swap) {
  switch (t) {
    case PlyType::Char: return load<int8_t>(p, swap);
    case PlyType::UChar: return load<uint8_t>(p, swap);
    case PlyType::Short: return load<int16_t>(p, swap);
    case PlyType::UShort: return load<uint16_t>(p, swap);
    case PlyType::Int: return load<int32_t>(p, swap);
    case PlyType::UInt: return load<uint32_t>(p, swap);
    default: return -1;
  }
}

enum class Target : uint8_t { None, X, Y, Z, NX, NY, NZ, R, G, B, I };

struct Property {
  std::string name;
  PlyType type = PlyType::Float;
  bool list = false;
  PlyType count_type = PlyType::UChar;
  uint32_t offset = 0;  // binary: byte offset in the vertex record
  Target target = Target::None;
};

struct Element {
  std::string name;
  uint64_t count = 0;
  std::vector<Property> props;
  bool has_list = false;
  uint64_t min_bytes = 0;  // binary bytes per item: exact without lists, a lower bound with
};

// A field of the vertex record that lands in the Point.
struct Field {
  uint32_t offset;
  PlyType type;
  Target target;
};

enum class Fast : uint8_t { None, Double3, Float3 };

constexpr uint64_t kMaxHeaderBytes = 4u << 20;
constexpr uint64_t kMaxRecordBytes = 65536;

class PlyReader final : public PointReader {
 public:
  PlyReader(std::unique_ptr<InputBuffer> in, const ReadOptions& options)
      : in_(std::move(in)), options_(options) {
    parse_header();
  }

  const CloudInfo& info() const override { return info_; }
  uint64_t dropped_points() const override { return dropped_; }

  size_t read(Point* out, size_t max) override {
    if (!started_) {
      started_ = true;
      for (size_t e = 0; e < vertex_index_; ++e) skip_element(elements_[e]);
    }
    if (max == 0) return 0;
    return ascii_ ? read_ascii(out, max) : read_binary(out, max);
  }

 private:
  const std::string& name() const { return in_->name(); }

  [[noreturn]] void header_error(const std::string& what) const {
    throw FormatError::at_line(name(), in_->line_number(), what);
  }

  void parse_header() {
    std::string_view line;
    if (!in_->next_line(line)) throw FormatError::in_file(name(), "file is empty; expected a PLY header");
    if (trim(line) != "ply")
      header_error("expected 'ply' on the first line, found " + quote(line));
    bool have_format = false;
    std::vector<std::string_view> tok;
    for (;;) {
      if (!in_->next_line(line))
        throw FormatError::at_line(name(), in_->line_number(),
                                   "header ends before 'end_header'");
      if (!in_->line_terminated())
        header_error("header is truncated (file ends inside this line); expected 'end_header'");
      if (in_->offset() > kMaxHeaderBytes)
        header_error("header longer than " + std::to_string(kMaxHeaderBytes) +
                     " bytes; expected 'end_header'");
      split_fields(line, tok, false);
      if (tok.empty()) continue;
      const std::string_view key = tok[0];
      if (key == "end_header") break;
      if (key == "comment") {
        std::string_view rest = trim(line);
        rest.remove_prefix(std::min<size_t>(rest.size(), 7));
        info_.comments.emplace_back(trim(rest));
      } else if (key == "obj_info") {
        // Free-form metadata that carries nothing a point cloud needs.
      } else if (key == "format") {
        if (have_format) header_error("second 'format' line");
        if (tok.size() != 3 || (tok[1] != "ascii" && tok[1] != "binary_little_endian" &&
                                tok[1] != "binary_big_endian"))
          header_error("expected 'format ascii 1.0', 'format binary_little_endian 1.0' or "
                       "'format binary_big_endian 1.0', found " + quote(trim(line)));
        double version = 0;
        if (!parse_double(tok[2], version) || version != 1.0)
          header_error("unsupported PLY version " + quote(tok[2]) + "; expected 1.0");
        ascii_ = tok[1] == "ascii";
        big_endian_ = tok[1] == "binary_big_endian";
        have_format = true;
      } else if (key == "element") {
        if (!have_format) header_error("expected a 'format' line before the first 'element'");
        if (tok.size() != 3) header_error("expected 'element <name> <count>', found " + quote(trim(line)));
        Element el;
        el.name = std::string(tok[1]);
        switch (parse_count_token(tok[2], el.count)) {
          case 0: break;
          case 2: header_error("negative count " + quote(tok[2]) + " for element '" + el.name +
                               "'; expected a count >= 0");
          case 3: header_error("count " + quote(tok[2]) + " for element '" + el.name +
                               "' is too large");
          default: header_error("expected a count for element '" + el.name + "', found " +
                                quote(tok[2]));
        }
        if (el.name == "vertex" && has_vertex_) header_error("second 'vertex' element");
        if (el.name == "vertex") {
          has_vertex_ = true;
          vertex_index_ = elements_.size();
        }
        elements_.push_back(std::move(el));
      } else if (key == "property") {
        if (elements_.empty()) header_error("'property' before any 'element'");
        Element& el = elements_.back();
        Property p;
        if (tok.size() >= 2 && tok[1] == "list") {
          if (tok.size() != 5)
            header_error("expected 'property list <count type> <item type> <name>', found " +
                         quote(trim(line)));
          if (!parse_type(tok[2], p.count_type))
            header_error("unknown list count type " + quote(tok[2]) + "; expected one of " +
                         kTypeList);
          if (!is_integer(p.count_type))
            header_error("list count type " + quote(tok[2]) +
                         " is not an integer type; expected uchar, ushort, uint, ...");
          if (!parse_type(tok[3], p.type))
            header_error("unknown property type " + quote(tok[3]) + "; expected one of " +
                         kTypeList);
          p.list = true;
          p.name = std::string(tok[4]);
          if (el.name == "vertex")
            header_error("list property '" + p.name +
                         "' in element 'vertex' is not supported; expected scalar properties");
          el.has_list = true;
          el.min_bytes += type_size(p.count_type);
        } else {
          if (tok.size() != 3)
            header_error("expected 'property <type> <name>', found " + quote(trim(line)));
          if (!parse_type(tok[1], p.type))
            header_error("unknown property type " + quote(tok[1]) + "; expected one of " +
                         kTypeList);
          p.name = std::string(tok[2]);
          p.offset = static_cast<uint32_t>(std::min<uint64_t>(el.min_bytes, UINT32_MAX));
          el.min_bytes += type_size(p.type);
        }
        for (const Property& q : el.props)
          if (q.name == p.name)
            header_error("duplicate property '" + p.name + "' in element '" + el.name + "'");
        if (el.props.size() >= 4096)
          header_error("more than 4096 properties in element '" + el.name + "'");
        el.props.push_back(std::move(p));
      } else {
        header_error("unknown header keyword " + quote(key) +
                     "; expected format, comment, obj_info, element, property or end_header");
      }
    }
    if (!have_format) header_error("no 'format' line in the header");
    if (!has_vertex_) header_error("no 'vertex' element in the header; expected 'element vertex <count>'");
    header_end_ = in_->offset();
    info_.format = ascii_ ? "ply-ascii" : (big_endian_ ? "ply-binary-be" : "ply-binary-le");
    const Element& v = elements_[vertex_index_];
    info_.count = v.count;
    setup_vertex();
    if (size_t bytes = v.min_bytes; !ascii_ && bytes > kMaxRecordBytes)
      header_error("vertex record of " + std::to_string(bytes) + " bytes is too large (limit " +
                   std::to_string(kMaxRecordBytes) + ")");
    check_counts_against_size();
    if (!ascii_) in_->reserve(static_cast<size_t>(record_bytes_));
  }

  void setup_vertex() {
    Element& v = elements_[vertex_index_];
    auto find = [&](std::initializer_list<const char*> names) -> Property* {
      for (const char* n : names)
        for (Property& p : v.props)
          if (p.name == n) return &p;
      return nullptr;
    };
    Property* x = find({"x"});
    Property* y = find({"y"});
    Property* z = find({"z"});
    for (auto [p, n] : {std::pair{x, "x"}, std::pair{y, "y"}, std::pair{z, "z"}})
      if (!p) header_error(std::string("element 'vertex' has no property '") + n +
                           "'; expected x, y and z");
    x->target = Target::X;
    y->target = Target::Y;
    z->target = Target::Z;
    Property* nx = find({"nx", "normal_x"});
    Property* ny = find({"ny", "normal_y"});
    Property* nz = find({"nz", "normal_z"});
    if (nx && ny && nz) {
      nx->target = Target::NX;
      ny->target = Target::NY;
      nz->target = Target::NZ;
      info_.attributes |= kAttrNormal;
    }
    Property* r = find({"red", "diffuse_red"});
    Property* g = find({"green", "diffuse_green"});
    Property* b = find({"blue", "diffuse_blue"});
    if (r && g && b) {
      r->target = Target::R;
      g->target = Target::G;
      b->target = Target::B;
      info_.attributes |= kAttrColor;
    }
    if (Property* i = find({"intensity", "scalar_intensity"})) {
      i->target = Target::I;
      info_.attributes |= kAttrIntensity;
    }
    has_normals_ = info_.attributes & kAttrNormal;
    record_bytes_ = v.min_bytes;
    for (size_t k = 0; k < v.props.size(); ++k) {
      const Property& p = v.props[k];
      if (p.target != Target::None) fields_.push_back({p.offset, p.type, p.target});
      ascii_index_.push_back(static_cast<uint8_t>(p.target));
    }
    swap_ = big_endian_ != (std::endian::native == std::endian::big);
    // memcpy fast paths: a triple stored contiguously in the host's byte order.
    auto triple = [&](Property* a, Property* b2, Property* c) {
      if (!a || swap_) return Fast::None;
      const uint32_t s = static_cast<uint32_t>(type_size(a->type));
      if (b2->type != a->type || c->type != a->type || b2->offset != a->offset + s ||
          c->offset != a->offset + 2 * s)
        return Fast::None;
      return a->type == PlyType::Double ? Fast::Double3
                                        : (a->type == PlyType::Float ? Fast::Float3 : Fast::None);
    };
    pos_fast_ = triple(x, y, z);
    pos_offset_ = x->offset;
    if (has_normals_) {
      normal_fast_ = triple(nx, ny, nz);
      normal_offset_ = nx->offset;
    }
    if (pos_fast_ != Fast::None || normal_fast_ != Fast::None) {
      std::vector<Field> rest;
      for (const Field& f : fields_) {
        const bool pos = f.target == Target::X || f.target == Target::Y || f.target == Target::Z;
        const bool nrm = f.target == Target::NX || f.target == Target::NY || f.target == Target::NZ;
        if ((pos && pos_fast_ != Fast::None) || (nrm && normal_fast_ != Fast::None)) continue;
        rest.push_back(f);
      }
      fields_ = std::move(rest);
    }
  }

  // A header count is never trusted for allocation, and is checked against the bytes that
  // follow the header when the size of the input is known, so a lying header fails at once.
  void check_counts_against_size() {
    const auto size = in_->size();
    if (!size || *size < header_end_) return;
    const uint64_t remaining = *size - header_end_;
    uint64_t needed = 0;  // lower bound of the bytes taken by the elements so far
    bool exact = true;
    for (size_t e = 0; e <= vertex_index_; ++e) {
      const Element& el = elements_[e];
      const uint64_t per = ascii_ ? 2 : el.min_bytes;  // ascii: at least "0\n" per item
      if (per == 0) continue;
      const uint64_t avail = remaining - needed;
      if (el.count > avail / per) {
        if (e == vertex_index_ && exact && !ascii_)
          throw FormatError::at_offset(
              name(), *size,
              "file ends after " + std::to_string(avail / per) + " of " +
                  std::to_string(el.count) + " vertices (" + std::to_string(per) +
                  " bytes each)");
        throw FormatError::at_offset(
            name(), header_end_,
            "header declares " + std::to_string(el.count) + " items of element '" + el.name +
                "' (at least " + std::to_string(per) + " bytes each) but only " +
                std::to_string(avail) + " bytes follow");
      }
      needed += el.count * per;
      if (el.has_list || ascii_) exact = false;
    }
  }

  [[noreturn]] void binary_eof(const Element& el, uint64_t item) const {
    throw FormatError::at_offset(name(), in_->offset(),
                                 "file ends inside element '" + el.name + "' (item " +
                                     std::to_string(item + 1) + " of " +
                                     std::to_string(el.count) + ")");
  }

  void skip_element(const Element& el) {
    if (ascii_) {
      std::string_view line;
      for (uint64_t i = 0; i < el.count;) {
        if (!in_->next_line(line))
          throw FormatError::at_line(name(), in_->line_number(),
                                     "file ends after " + std::to_string(i) + " of " +
                                         std::to_string(el.count) + " items of element '" +
                                         el.name + "'");
        if (!trim(line).empty()) ++i;
      }
      return;
    }
    if (!el.has_list) {
      unsigned __int128 total = static_cast<unsigned __int128>(el.count) * el.min_bytes;
      const uint64_t bytes = total > UINT64_MAX ? UINT64_MAX : static_cast<uint64_t>(total);
      const uint64_t got = in_->skip(bytes);
      if (got < bytes) binary_eof(el, el.min_bytes ? got / el.min_bytes : 0);
      return;
    }
    for (uint64_t i = 0; i < el.count; ++i) {
      for (const Property& p : el.props) {
        if (!p.list) {
          if (in_->skip(type_size(p.type)) < type_size(p.type)) binary_eof(el, i);
          continue;
        }
        const size_t cs = type_size(p.count_type);
        if (in_->fill(cs) < cs) binary_eof(el, i);
        const int64_t n = decode_count(in_->data(), p.count_type, swap_);
        if (n < 0)
          throw FormatError::at_offset(name(), in_->offset(),
                                       "negative list count " + std::to_string(n) +
                                           " in property '" + p.name + "' of element '" +
                                           el.name + "'");
        in_->consume(cs);
        const uint64_t bytes = static_cast<uint64_t>(n) * type_size(p.type);
        if (in_->skip(bytes) < bytes) binary_eof(el, i);
      }
    }
  }

  static uint8_t to_colour(double v, PlyType t) {
    if (!is_integer(t)) v *= 255.0;
    if (!(v > 0)) return 0;  // also NaN
    if (v >= 255) return 255;
    return static_cast<uint8_t>(std::lround(v));
  }

  void assign(Point& q, Target t, double v, PlyType type) const {
    switch (t) {
      case Target::X: q.p[0] = v; break;
      case Target::Y: q.p[1] = v; break;
      case Target::Z: q.p[2] = v; break;
      case Target::NX: q.n[0] = static_cast<float>(v); break;
      case Target::NY: q.n[1] = static_cast<float>(v); break;
      case Target::NZ: q.n[2] = static_cast<float>(v); break;
      case Target::R: q.rgb[0] = to_colour(v, type); break;
      case Target::G: q.rgb[1] = to_colour(v, type); break;
      case Target::B: q.rgb[2] = to_colour(v, type); break;
      case Target::I: q.intensity = static_cast<float>(v); break;
      case Target::None: break;
    }
  }

  void decode_record(const char* rec, Point& q) const {
    q = Point{};
    if (pos_fast_ == Fast::Double3) {
      std::memcpy(q.p, rec + pos_offset_, 24);
    } else if (pos_fast_ == Fast::Float3) {
      float f[3];
      std::memcpy(f, rec + pos_offset_, 12);
      q.p[0] = f[0], q.p[1] = f[1], q.p[2] = f[2];
    }
    if (normal_fast_ == Fast::Float3) {
      std::memcpy(q.n, rec + normal_offset_, 12);
    } else if (normal_fast_ == Fast::Double3) {
      double d[3];
      std::memcpy(d, rec + normal_offset_, 24);
      for (int k = 0; k < 3; ++k) q.n[k] = static_cast<float>(d[k]);
    }
    for (const Field& f : fields_) assign(q, f.target, decode(rec + f.offset, f.type, swap_), f.type);
  }

  // Returns true if the point is kept; throws in strict mode.
  bool accept(Point& q, bool binary, uint64_t where) {
    const Invalid why = check_point(q, has_normals_);
    if (why == Invalid::None) return true;
    if (options_.drop_invalid) {
      ++dropped_;
      return false;
    }
    if (binary) throw FormatError::at_offset(name(), where, describe_invalid(q, why));
    throw FormatError::at_line(name(), where, describe_invalid(q, why));
  }

  size_t read_binary(Point* out, size_t max) {
    const Element& v = elements_[vertex_index_];
    const size_t rec = static_cast<size_t>(record_bytes_);
    size_t n = 0;
    while (n < max && read_ < v.count) {
      if (rec == 0) {  // only possible with no properties, which setup_vertex refuses
        break;
      }
      const uint64_t want = std::min<uint64_t>({max - n, v.count - read_, in_->capacity() / rec});
      const size_t avail = in_->fill(static_cast<size_t>(want) * rec);
      const size_t k = std::min<size_t>(static_cast<size_t>(want), avail / rec);
      if (k == 0)
        throw FormatError::at_offset(name(), in_->offset(),
                                     "file ends after " + std::to_string(read_) + " of " +
                                         std::to_string(v.count) + " vertices");
      const char* base = in_->data();
      for (size_t i = 0; i < k; ++i) {
        Point& q = out[n];
        decode_record(base + i * rec, q);
        if (accept(q, true, in_->offset() + i * rec)) ++n;
      }
      in_->consume(k * rec);
      read_ += k;
    }
    return n;
  }

  size_t read_ascii(Point* out, size_t max) {
    const Element& v = elements_[vertex_index_];
    std::string_view line;
    size_t n = 0;
    while (n < max && read_ < v.count) {
      if (!in_->next_line(line))
        throw FormatError::at_line(name(), in_->line_number(),
                                   "file ends after " + std::to_string(read_) + " of " +
                                       std::to_string(v.count) + " vertices");
      split_fields(line, tok_, false);
      if (tok_.empty()) continue;
      if (tok_.size() != v.props.size())
        throw FormatError::at_line(name(), in_->line_number(),
                                   "expected " + std::to_string(v.props.size()) +
                                       " values (the properties of element 'vertex'), found " +
                                       std::to_string(tok_.size()));
      Point& q = out[n];
      q = Point{};
      for (size_t k = 0; k < tok_.size(); ++k) {
        double d;
        if (!parse_double(tok_[k], d))
          throw FormatError::at_line(name(), in_->line_number(),
                                     "expected a number for property '" + v.props[k].name +
                                         "', found " + quote(tok_[k]));
        assign(q, static_cast<Target>(ascii_index_[k]), d, v.props[k].type);
      }
      ++read_;
      if (accept(q, false, in_->line_number())) ++n;
    }
    return n;
  }

  std::unique_ptr<InputBuffer> in_;
  ReadOptions options_;
  CloudInfo info_;
  std::vector<Element> elements_;
  size_t vertex_index_ = 0;
  bool has_vertex_ = false;
  bool ascii_ = false, big_endian_ = false, swap_ = false, has_normals_ = false;
  bool started_ = false;
  uint64_t header_end_ = 0;
  uint64_t record_bytes_ = 0;
  std::vector<Field> fields_;
  std::vector<uint8_t> ascii_index_;  // ascii: target of the k-th value on a line
  Fast pos_fast_ = Fast::None, normal_fast_ = Fast::None;
  uint32_t pos_offset_ = 0, normal_offset_ = 0;
  uint64_t read_ = 0;
  uint64_t dropped_ = 0;
  std::vector<std::string_view> tok_;
};

}  // namespace

std::unique_ptr<PointReader> make_ply_reader(std::unique_ptr<InputBuffer> in,
                                             const ReadOptions& options) {
  return std::make_unique<PlyReader>(std::move(in), options);
}

}  // namespace specstream::io::detail
