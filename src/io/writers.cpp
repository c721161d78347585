// Writers: PLY (binary little-endian, or ascii) and XYZ/PTS/CSV text, all through AtomicFile
// so a file appears complete under its final name or not at all.
//
// PLY with an unknown count: the header gets a fixed-width count field ("element vertex "
// followed by 20 characters: the digits, right-padded with spaces) that commit() patches in
// place with AtomicFile::pwrite. One pass over the data, no spool file; readers accept the
// trailing spaces as whitespace.
//
// Resumable: the body is appended in order and only the header count (unknown-count PLY) is
// patched at the end (in commit(), never before a checkpoint), so a checkpoint is the durable
// length, the xxHash64 of those bytes (AtomicFile's streaming hash) and the count written; a
// resumed writer re-reads and checks the durable prefix once (a temporary damaged while the
// job was stopped is a FormatError naming it), cuts the rest off and appends from there.
#include <unistd.h>

#include <charconv>
#include <cstring>

#include "io/readers.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"

namespace specstream::io {
namespace {

constexpr size_t kBatch = 16384;
constexpr size_t kCountWidth = 20;  // digits of UINT64_MAX

std::string one_line(const std::string& s) {
  std::string r = s;
  for (char& c : r)
    if (c == '\n' || c == '\r') c = ' ';
  return r;
}

template <class T>
inline char* put_number(char* p, T v) {
  return std::to_chars(p, p + 32, v).ptr;  // shortest round-trip form
}

// Shared by the PLY and text writers: the count check, the failure latch, and checkpoints.
// A checkpoint is the durable length of the temporary plus the number of points written; a
// fingerprint of the format, the options and the header binds it to the writer it came from.
class WriterBase : public PointWriter {
 public:
  WriterBase(const std::string& path, const WriteOptions& options, std::optional<uint64_t> count)
      : path_(path), temp_path_(options.temp_path), count_(count) {}

  void write(const Point* points, size_t n) override {
    if (failed_) throw Error("cannot write '" + path_ + "': an earlier write failed");
    if (count_ && written_ + n > *count_)
      throw Error("cannot write '" + path_ + "': more points than the " +
                  std::to_string(*count_) + " announced");
    try {
      encode(points, n);
      written_ += n;
    } catch (...) {
      failed_ = true;
      throw;
    }
  }

  void commit() override {
    if (failed_) throw Error("cannot commit '" + path_ + "': an earlier write failed");
    if (count_ && written_ != *count_)
      throw Error("cannot commit '" + path_ + "': " + std::to_string(written_) +
                  " points were written but " + std::to_string(*count_) + " were announced");
    try {
      finish();
      file_->commit();
    } catch (...) {
      failed_ = true;
      throw;
    }
  }

  std::string checkpoint() override {
    if (failed_) throw Error("cannot checkpoint '" + path_ + "': an earlier write failed");
    try {
      file_->checkpoint();
      const fileio::AtomicFile::Durable& d = file_->durable();
      fileio::StateOut o;
      o.put<uint64_t>(fingerprint_);
      o.put<uint64_t>(written_);
      o.put<uint64_t>(d.size);
      o.put<uint8_t>(d.hash ? 1 : 0);
      o.put<uint64_t>(d.hash.value_or(0));
      return o.seal(kStateTag, kStateVersion);
    } catch (...) {
      failed_ = true;  // a failed fsync is final
      throw;
    }
  }

  void abandon() override {
    failed_ = true;
    file_->abandon();
  }

 protected:
  static constexpr const char* kStateTag = "SSIOWCK1";
  // Version 2 added the hash of the durable bytes (version 1 states are refused: the phase
  // that wrote them starts over).
  static constexpr uint32_t kStateVersion = 2;

  // Called by the derived constructor once it knows its header: a fresh file gets the header,
  // a resumed one (state != nullptr) is reopened at its durable length.
  void start(const std::string& kind, const std::string& header, const std::string* state) {
    std::string desc = kind;
    desc += '\0';
    desc += count_ ? std::to_string(*count_) : std::string("-");
    desc += '\0';
    desc += header;
    fingerprint_ = xxh64(desc.data(), desc.size(), 0);
    if (!state) {
      file_ = std::make_unique<fileio::AtomicFile>(path_, size_t(1) << 20, temp_path_);
      file_->allow_direct_io();  // an output: nothing here reads it back
      if (!header.empty()) file_->write(header.data(), header.size());
      return;
    }
    fileio::StateIn in(*state, kStateTag, kStateVersion, "point writer '" + path_ + "'");
    if (in.get<uint64_t>() != fingerprint_)
      in.fail("it was taken by a writer with another format, options or point count");
    written_ = in.get<uint64_t>();
    fileio::AtomicFile::Durable durable;
    durable.size = in.get<uint64_t>();
    const uint8_t has_hash = in.get<uint8_t>();
    const uint64_t hash = in.get<uint64_t>();
    in.done();
    if (has_hash > 1) in.fail("bad hash flag");
    if (has_hash) durable.hash = hash;
    if (count_ && written_ > *count_) in.fail("more points written than announced");
    if (durable.size < header.size()) in.fail("durable length is shorter than the header");
    const std::string temp =
        temp_path_.empty() ? path_ + ".tmp." + std::to_string(::getpid()) : temp_path_;
    file_ = fileio::AtomicFile::reopen(path_, temp, durable);
    file_->allow_direct_io();
  }

  virtual void encode(const Point* points, size_t n) = 0;
  virtual void finish() {}

  std::string path_, temp_path_;
  std::unique_ptr<fileio::AtomicFile> file_;
  std::optional<uint64_t> count_;
  uint64_t written_ = 0;
  uint64_t fingerprint_ = 0;
  bool failed_ = false;
  std::vector<char> staging_;
};

class PlyWriter final : public WriterBase {
 public:
  PlyWriter(const std::string& path, const WriteOptions& options, std::optional<uint64_t> count,
            const std::string* state)
      : WriterBase(path, options, count), ascii_(options.ascii), attrs_(options.attributes) {
    std::string h = "ply\nformat ";
    h += ascii_ ? "ascii 1.0\n" : "binary_little_endian 1.0\n";
    for (const std::string& c : options.comments) h += "comment " + one_line(c) + "\n";
    h += "element vertex ";
    count_offset_ = h.size();
    if (count) {
      h += std::to_string(*count);
    } else {
      h += "0";
      h.append(kCountWidth - 1, ' ');
    }
    h += "\nproperty double x\nproperty double y\nproperty double z\n";
    record_ = 24;
    if (attrs_ & kAttrNormal) {
      h += "property float nx\nproperty float ny\nproperty float nz\n";
      record_ += 12;
    }
    if (attrs_ & kAttrColor) {
      h += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
      record_ += 3;
    }
    if (attrs_ & kAttrIntensity) {
      h += "property float intensity\n";
      record_ += 4;
    }
    h += "end_header\n";
    start("ply", h, state);
    staging_.resize(ascii_ ? kBatch * 256 : kBatch * record_);
  }

 private:
  void encode(const Point* pts, size_t n) override {
    while (n > 0) {
      const size_t k = std::min(n, kBatch);
      char* p = staging_.data();
      if (ascii_) {
        for (size_t i = 0; i < k; ++i) {
          const Point& q = pts[i];
          for (int c = 0; c < 3; ++c) {
            p = put_number(p, q.p[c]);
            *p++ = ' ';
          }
          if (attrs_ & kAttrNormal)
            for (int c = 0; c < 3; ++c) {
              p = put_number(p, q.n[c]);
              *p++ = ' ';
            }
          if (attrs_ & kAttrColor)
            for (int c = 0; c < 3; ++c) {
              p = put_number(p, unsigned(q.rgb[c]));
              *p++ = ' ';
            }
          if (attrs_ & kAttrIntensity) {
            p = put_number(p, q.intensity);
            *p++ = ' ';
          }
          p[-1] = '\n';
        }
      } else {
        for (size_t i = 0; i < k; ++i) {
          const Point& q = pts[i];
          std::memcpy(p, q.p, 24);
          p += 24;
          if (attrs_ & kAttrNormal) {
            std::memcpy(p, q.n, 12);
            p += 12;
          }
          if (attrs_ & kAttrColor) {
            std::memcpy(p, q.rgb, 3);
            p += 3;
          }
          if (attrs_ & kAttrIntensity) {
            std::memcpy(p, &q.intensity, 4);
            p += 4;
          }
        }
      }
      file_->write(staging_.data(), static_cast<size_t>(p - staging_.data()));
      pts += k;
      n -= k;
    }
  }

  void finish() override {
    if (count_) return;
    std::string digits = std::to_string(written_);
    digits.resize(kCountWidth, ' ');
    file_->pwrite(digits.data(), digits.size(), count_offset_);
  }

  bool ascii_;
  uint32_t attrs_;
  size_t record_ = 0;
  uint64_t count_offset_ = 0;
};

// Text: x y z [nx ny nz [r g b]] with normals, x y z [i] or x y z i r g b without, so that the
// column rule of the reader gives the same layout back (see docs/formats-io.md).
class XyzWriter final : public WriterBase {
 public:
  XyzWriter(const std::string& path, const WriteOptions& options, std::optional<uint64_t> count,
            bool pts, char sep, const std::string* state)
      : WriterBase(path, options, count), sep_(sep) {
    const uint32_t a = options.attributes;
    normals_ = a & kAttrNormal;
    colour_ = a & kAttrColor;
    intensity_ = !normals_ && (a & (kAttrIntensity | kAttrColor));
    std::string h;
    if (pts && count) h += std::to_string(*count) + "\n";
    for (const std::string& c : options.comments) h += "# " + one_line(c) + "\n";
    start(std::string("xyz") + sep + (pts ? "pts" : "") + char('0' + normals_) +
              char('0' + colour_) + char('0' + intensity_),
          h, state);
    staging_.resize(kBatch * 256);
  }

 private:
  void encode(const Point* pts, size_t n) override {
    while (n > 0) {
      const size_t k = std::min(n, kBatch);
      char* p = staging_.data();
      for (size_t i = 0; i < k; ++i) {
        const Point& q = pts[i];
        for (int c = 0; c < 3; ++c) {
          p = put_number(p, q.p[c]);
          *p++ = sep_;
        }
        if (intensity_) {
          p = put_number(p, q.intensity);
          *p++ = sep_;
        }
        if (normals_)
          for (int c = 0; c < 3; ++c) {
            p = put_number(p, q.n[c]);
            *p++ = sep_;
          }
        if (colour_)
          for (int c = 0; c < 3; ++c) {
            p = put_number(p, unsigned(q.rgb[c]));
            *p++ = sep_;
          }
        p[-1] = '\n';
      }
      file_->write(staging_.data(), static_cast<size_t>(p - staging_.data()));
      pts += k;
      n -= k;
    }
  }

  char sep_;
  bool normals_ = false, colour_ = false, intensity_ = false;
};

}  // namespace

namespace {

std::unique_ptr<PointWriter> make_writer(const std::string& path, const WriteOptions& options,
                                         std::optional<uint64_t> count, const std::string* state) {
  if (detail::is_store_path(path)) return detail::make_store_writer(path, options, count, state);
  const std::string fmt = format_from_extension(path);
  if (fmt == "ply") return std::make_unique<PlyWriter>(path, options, count, state);
  if (fmt == "xyz" || fmt == "txt")
    return std::make_unique<XyzWriter>(path, options, count, false, ' ', state);
  if (fmt == "pts") return std::make_unique<XyzWriter>(path, options, count, true, ' ', state);
  if (fmt == "csv") return std::make_unique<XyzWriter>(path, options, count, false, ',', state);
  if (fmt == "las") return detail::make_las_writer(path, options, count, state);
  throw UsageError("cannot write '" + path +
                   "': unknown output format; expected a .ply, .xyz, .pts, .txt, .csv or .las "
                   "name");
}

}  // namespace

std::unique_ptr<PointWriter> create_point_writer(const std::string& path,
                                                 const WriteOptions& options,
                                                 std::optional<uint64_t> count) {
  return make_writer(path, options, count, nullptr);
}

std::unique_ptr<PointWriter> resume_point_writer(const std::string& path,
                                                 const WriteOptions& options,
                                                 std::optional<uint64_t> count,
                                                 const std::string& state) {
  return make_writer(path, options, count, &state);
}

}  // namespace specstream::io
