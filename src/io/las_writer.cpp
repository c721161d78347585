// LAS writer: LAS 1.2, point data format 2 (with colour) or 0 (without), no VLRs.
//
// LAS stores integer coordinates with a scale and an offset fixed in the header, and both are
// chosen from the bounds of the data — which are known only at the end. So the writer spools
// the points (position, intensity, colour: 32 bytes each) to a spool file "<temporary>.spool"
// beside the output, tracks the bounds, and on commit() writes the header and encodes the
// spool through AtomicFile. Up to kBatch points are kept in memory and never touch the spool,
// so small files are one pass. The spool is removed on commit or destruction; a killed process
// leaves it beside its temporary, which is what makes the writer resumable: a checkpoint
// spills the points held in memory, fsyncs the spool and records the count, the bounds and the
// xxHash64 of the spool's bytes (kept streaming as they are written, so no re-reading); a
// resume re-reads the spool once and refuses one that changed while the job was stopped, which
// would otherwise turn into silently wrong points.
//
// Scale: one scale for all three axes, the smallest power of ten >= extent / 2e9 and at least
// 1e-9 (extent = the largest side of the bounding box), so every coordinate fits an int32 and
// round-trips to within scale / 2. Offset: the minimum corner. Colours are widened to 16 bits
// as v * 257 (so v >> 8 gives v back); intensity is rounded and clamped to 0..65535. The file
// carries no timestamp (creation day and year are 0), so equal inputs give equal bytes.
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>

#include "io/readers.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"

namespace specstream::io::detail {
namespace {

constexpr size_t kBatch = 65536;
constexpr size_t kSpoolRecord = 32;
constexpr size_t kHeaderBytes = 227;

struct SpoolPoint {
  double p[3];
  float intensity;
  uint8_t rgb[3];
  uint8_t pad;
};
static_assert(sizeof(SpoolPoint) == kSpoolRecord);

template <class T>
char* put(char* p, T v) {
  std::memcpy(p, &v, sizeof v);
  return p + sizeof v;
}

class LasWriter final : public PointWriter {
 public:
  LasWriter(const std::string& path, const WriteOptions& options, std::optional<uint64_t> count,
            const std::string* state)
      : file_(path, size_t(1) << 20, options.temp_path), count_(count),
        colour_(options.attributes & kAttrColor), intensity_(options.attributes & kAttrIntensity) {
    if (count && *count > UINT32_MAX)
      throw Error("cannot write '" + path + "': a LAS 1.2 file holds at most 4294967295 points");
    memory_.reserve(count ? std::min<uint64_t>(*count, kBatch) : 1024);
    spool_name_ = file_.temp_path() + ".spool";
    if (state) {
      try {
        resume(*state);
      } catch (...) {
        if (spool_fd_ >= 0) ::close(spool_fd_);
        throw;
      }
    }
  }

  ~LasWriter() override {
    if (spool_fd_ >= 0) ::close(spool_fd_);
    if (spool_named_ && !abandoned_) ::unlink(spool_name_.c_str());
  }

  std::string checkpoint() override {
    const std::string& path = file_.final_path();
    if (failed_) throw Error("cannot checkpoint '" + path + "': an earlier write failed");
    try {
      if (!memory_.empty()) spill();
      if (spool_fd_ >= 0) {
        fileio::fsync_fd(spool_fd_, spool_name_);
        if (!spool_dir_synced_) {  // the spool's name must survive a power loss too
          const size_t slash = spool_name_.find_last_of('/');
          fileio::fsync_dir(slash == std::string::npos ? "." : spool_name_.substr(0, slash + 1));
          spool_dir_synced_ = true;
        }
      }
      fileio::StateOut o;
      o.put<uint64_t>(fingerprint());
      o.put<uint64_t>(written_);
      for (int a = 0; a < 3; ++a) o.put(lo_[a]);
      for (int a = 0; a < 3; ++a) o.put(hi_[a]);
      o.put<uint64_t>(spool_hash_.digest());
      return o.seal(kStateTag, kStateVersion);
    } catch (...) {
      failed_ = true;
      throw;
    }
  }

  void abandon() override {
    failed_ = true;
    abandoned_ = true;
    if (spool_fd_ >= 0) ::close(spool_fd_);
    spool_fd_ = -1;
    file_.abandon();
  }

  void write(const Point* points, size_t n) override {
    const std::string& path = file_.final_path();
    if (failed_) throw Error("cannot write '" + path + "': an earlier write failed");
    if (count_ && written_ + n > *count_)
      throw Error("cannot write '" + path + "': more points than the " +
                  std::to_string(*count_) + " announced");
    if (written_ + n > UINT32_MAX)
      throw Error("cannot write '" + path + "': a LAS 1.2 file holds at most 4294967295 points");
    try {
      for (size_t i = 0; i < n; ++i) {
        const Point& q = points[i];
        if (!finite_position(q))
          throw Error("cannot write '" + path + "': point " + std::to_string(written_ + i) +
                      " has a non-finite position");
        SpoolPoint s{};
        for (int a = 0; a < 3; ++a) {
          s.p[a] = q.p[a];
          lo_[a] = std::min(lo_[a], q.p[a]);
          hi_[a] = std::max(hi_[a], q.p[a]);
        }
        s.intensity = q.intensity;
        std::memcpy(s.rgb, q.rgb, 3);
        memory_.push_back(s);
        if (memory_.size() == kBatch) spill();
      }
      written_ += n;
    } catch (...) {
      failed_ = true;
      throw;
    }
  }

  void commit() override {
    const std::string& path = file_.final_path();
    if (failed_) throw Error("cannot commit '" + path + "': an earlier write failed");
    if (count_ && written_ != *count_)
      throw Error("cannot commit '" + path + "': " + std::to_string(written_) +
                  " points were written but " + std::to_string(*count_) + " were announced");
    try {
      choose_scale();
      write_header();
      std::vector<char> out(kBatch * record_length());
      std::vector<SpoolPoint> chunk;
      for (uint64_t at = 0; at < spooled_; at += kBatch) {
        const size_t k = static_cast<size_t>(std::min<uint64_t>(kBatch, spooled_ - at));
        chunk.resize(k);
        fileio::pread_all(spool_fd_, chunk.data(), k * kSpoolRecord, at * kSpoolRecord,
                          spool_name_);
        encode(chunk.data(), k, out.data());
      }
      encode(memory_.data(), memory_.size(), out.data());
      file_.commit();
      if (spool_named_) ::unlink(spool_name_.c_str());
      spool_named_ = false;
    } catch (...) {
      failed_ = true;
      throw;
    }
  }

 private:
  size_t record_length() const { return colour_ ? 26 : 20; }

  static constexpr const char* kStateTag = "SSLASCK1";
  static constexpr uint32_t kStateVersion = 2;  // 2: with the spool's hash

  uint64_t fingerprint() const {
    const std::string desc = std::string("las") + char('0' + colour_) + char('0' + intensity_) +
                             (count_ ? std::to_string(*count_) : std::string("-"));
    return xxh64(desc.data(), desc.size(), 0);
  }

  void resume(const std::string& state) {
    fileio::StateIn in(state, kStateTag, kStateVersion, "point writer '" + file_.final_path() + "'");
    if (in.get<uint64_t>() != fingerprint())
      in.fail("it was taken by a writer with another format, options or point count");
    written_ = in.get<uint64_t>();
    for (int a = 0; a < 3; ++a) lo_[a] = in.get<double>();
    for (int a = 0; a < 3; ++a) hi_[a] = in.get<double>();
    const uint64_t spool_hash = in.get<uint64_t>();
    in.done();
    if ((count_ && written_ > *count_) || written_ > UINT32_MAX)
      in.fail("more points written than announced");
    spooled_ = written_;
    if (written_ == 0) return;
    do {
      spool_fd_ = ::open(spool_name_.c_str(), O_RDWR | O_CLOEXEC);
    } while (spool_fd_ < 0 && errno == EINTR);
    if (spool_fd_ < 0) throw IoError("open (to resume)", spool_name_, errno);
    spool_named_ = true;
    abandoned_ = true;  // until validated, a failure must not remove the spool
    struct stat st{};
    if (::fstat(spool_fd_, &st) != 0) throw IoError("stat", spool_name_, errno);
    const uint64_t need = spooled_ * kSpoolRecord;
    if (uint64_t(st.st_size) < need)
      throw FormatError::in_file(spool_name_, "cannot resume: the spool holds " +
                                                  std::to_string(st.st_size) + " bytes but the "
                                                  "checkpoint recorded " + std::to_string(need));
    // The spooled points are checked before anything is cut off (a refused spool stays as it
    // was for an older checkpoint). One read of the spool, on resume only.
    std::vector<char> buf(size_t(1) << 20);
    for (uint64_t at = 0; at < need;) {
      const size_t k = static_cast<size_t>(std::min<uint64_t>(buf.size(), need - at));
      fileio::pread_all(spool_fd_, buf.data(), k, at, spool_name_);
      spool_hash_.update(buf.data(), k);
      at += k;
    }
    if (spool_hash_.digest() != spool_hash) {
      char rec[24], now[24];
      std::snprintf(rec, sizeof rec, "%016llx", static_cast<unsigned long long>(spool_hash));
      std::snprintf(now, sizeof now, "%016llx",
                    static_cast<unsigned long long>(spool_hash_.digest()));
      throw FormatError::in_file(spool_name_, "cannot resume: the first " +
                                                  std::to_string(need) + " bytes of the spool "
                                                  "changed since the checkpoint (xxh64 " + rec +
                                                  " recorded, " + now + " now)");
    }
    if (uint64_t(st.st_size) > need) fileio::truncate_fd(spool_fd_, need, spool_name_);
    if (::lseek(spool_fd_, off_t(need), SEEK_SET) < 0) throw IoError("seek", spool_name_, errno);
    abandoned_ = false;
  }

  void spill() {
    if (spool_fd_ < 0) {
      do {
        spool_fd_ = ::open(spool_name_.c_str(), O_RDWR | O_CREAT | O_TRUNC | O_CLOEXEC, 0600);
      } while (spool_fd_ < 0 && errno == EINTR);
      if (spool_fd_ < 0) throw IoError("create", spool_name_, errno);
      spool_named_ = true;
    }
    fileio::write_all(spool_fd_, memory_.data(), memory_.size() * kSpoolRecord, spool_name_);
    spool_hash_.update(memory_.data(), memory_.size() * kSpoolRecord);
    spooled_ += memory_.size();
    memory_.clear();
  }

  void choose_scale() {
    if (written_ == 0) {
      for (int a = 0; a < 3; ++a) lo_[a] = hi_[a] = 0;
    }
    double extent = 0;
    for (int a = 0; a < 3; ++a) extent = std::max(extent, hi_[a] - lo_[a]);
    int exponent = -9;
    while (exponent < 308 && extent / std::pow(10.0, exponent) > 2e9) ++exponent;
    scale_ = std::pow(10.0, exponent);  // the double nearest 10^exponent
    if (!std::isfinite(extent) || !std::isfinite(scale_))
      throw Error("cannot write '" + file_.final_path() + "': the bounding box is too large");
  }

  int32_t quantise(double v, int a) const {
    const double q = std::nearbyint((v - lo_[a]) / scale_);
    return static_cast<int32_t>(std::clamp(q, 0.0, double(INT32_MAX)));
  }

  void write_header() {
    char h[kHeaderBytes] = {};
    std::memcpy(h, "LASF", 4);
    h[24] = 1;
    h[25] = 2;
    std::memcpy(h + 26, "specstream", 10);
    const std::string software = std::string("specstream ") + SPECSTREAM_VERSION;
    std::memcpy(h + 58, software.data(), std::min<size_t>(software.size(), 31));
    put<uint16_t>(h + 94, kHeaderBytes);
    put<uint32_t>(h + 96, kHeaderBytes);
    put<uint32_t>(h + 100, 0);
    put<uint8_t>(h + 104, colour_ ? 2 : 0);
    put<uint16_t>(h + 105, static_cast<uint16_t>(record_length()));
    put<uint32_t>(h + 107, static_cast<uint32_t>(written_));
    put<uint32_t>(h + 111, static_cast<uint32_t>(written_));  // all first returns
    for (int a = 0; a < 3; ++a) {
      put<double>(h + 131 + 8 * a, scale_);
      put<double>(h + 155 + 8 * a, lo_[a]);
      // Bounds of the stored (quantised) coordinates, as readers will decode them.
      put<double>(h + 179 + 16 * a, lo_[a] + quantise(hi_[a], a) * scale_);
      put<double>(h + 187 + 16 * a, lo_[a]);
    }
    file_.write(h, sizeof h);
  }

  void encode(const SpoolPoint* pts, size_t n, char* buf) {
    char* p = buf;
    for (size_t i = 0; i < n; ++i) {
      const SpoolPoint& s = pts[i];
      for (int a = 0; a < 3; ++a) p = put<int32_t>(p, quantise(s.p[a], a));
      const double in = intensity_ && std::isfinite(s.intensity) ? std::nearbyint(s.intensity) : 0;
      p = put<uint16_t>(p, static_cast<uint16_t>(std::clamp(in, 0.0, 65535.0)));
      p = put<uint8_t>(p, 0x09);  // return 1 of 1
      p = put<uint8_t>(p, 0);     // classification: never classified
      p = put<int8_t>(p, 0);      // scan angle rank
      p = put<uint8_t>(p, 0);     // user data
      p = put<uint16_t>(p, 0);    // point source id
      if (colour_)
        for (int c = 0; c < 3; ++c) p = put<uint16_t>(p, static_cast<uint16_t>(s.rgb[c] * 257u));
    }
    file_.write(buf, static_cast<size_t>(p - buf));
  }

  fileio::AtomicFile file_;
  std::optional<uint64_t> count_;
  bool colour_, intensity_;
  uint64_t written_ = 0, spooled_ = 0;
  bool failed_ = false;
  std::vector<SpoolPoint> memory_;
  int spool_fd_ = -1;
  std::string spool_name_;
  bool spool_named_ = false;  // the spool exists under spool_name_ (ours to remove)
  bool abandoned_ = false;
  bool spool_dir_synced_ = false;
  fileio::StreamingHash spool_hash_;  // of the spool's bytes [0, spooled_ * kSpoolRecord)
  double lo_[3] = {HUGE_VAL, HUGE_VAL, HUGE_VAL}, hi_[3] = {-HUGE_VAL, -HUGE_VAL, -HUGE_VAL};
  double scale_ = 1e-9;
};

}  // namespace

std::unique_ptr<PointWriter> make_las_writer(const std::string& path, const WriteOptions& options,
                                             std::optional<uint64_t> count,
                                             const std::string* state) {
  return std::make_unique<LasWriter>(path, options, count, state);
}

}  // namespace specstream::io::detail
