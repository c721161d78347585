// A point store (store::StoreWriter) as an output of io::create_point_writer, for a path whose
// name ends in ".store": commands that write "a point file" can write a store the same way,
// and a resumable job gets the store's checkpoints through the same PointWriter interface.
#include <algorithm>
#include <cctype>

#include "io/readers.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/store/store.hpp"

namespace specstream::io::detail {
namespace {

constexpr const char* kStateTag = "SSIOSCK1";
constexpr uint32_t kStateVersion = 1;

class StorePointWriter final : public PointWriter {
 public:
  StorePointWriter(const std::string& path, const WriteOptions& options,
                   std::optional<uint64_t> count, const std::string* state)
      : path_(path), count_(count),
        attributes_(options.attributes & (kAttrNormal | kAttrColor | kAttrIntensity)) {
    store::WriterOptions wo;
    wo.temp_dir = options.temp_path;
    // Like every other writer, an output replaces what was there (a non-store is refused).
    wo.replace_existing = true;
    if (!state) {
      writer_ = std::make_unique<store::StoreWriter>(path, attributes_, wo);
      return;
    }
    fileio::StateIn in(*state, kStateTag, kStateVersion, "point writer '" + path + "'");
    if (in.get<uint64_t>() != fingerprint())
      in.fail("it was taken by a writer with other options or another point count");
    const std::string inner = in.str();
    in.done();
    writer_ = store::StoreWriter::resume(path, inner, wo);
    if (count_ && writer_->count() > *count_) in.fail("more points written than announced");
  }

  void write(const Point* points, size_t n) override {
    if (count_ && writer_->count() + n > *count_)
      throw Error("cannot write '" + path_ + "': more points than the " +
                  std::to_string(*count_) + " announced");
    writer_->append(points, n);
  }

  void commit() override {
    if (count_ && writer_->count() != *count_)
      throw Error("cannot commit '" + path_ + "': " + std::to_string(writer_->count()) +
                  " points were written but " + std::to_string(*count_) + " were announced");
    writer_->commit();
  }

  std::string checkpoint() override {
    fileio::StateOut o;
    o.put<uint64_t>(fingerprint());
    o.str(writer_->checkpoint());
    return o.seal(kStateTag, kStateVersion);
  }

  void abandon() override { writer_->abandon(); }

 private:
  uint64_t fingerprint() const {
    const std::string desc = "store" + std::to_string(attributes_) + ":" +
                             (count_ ? std::to_string(*count_) : std::string("-"));
    return xxh64(desc.data(), desc.size(), 0);
  }

  std::string path_;
  std::optional<uint64_t> count_;
  uint32_t attributes_;
  std::unique_ptr<store::StoreWriter> writer_;
};

}  // namespace

bool is_store_path(const std::string& path) {
  std::string p = path;
  while (p.size() > 1 && p.back() == '/') p.pop_back();
  if (p.size() < 6) return false;
  std::string ext = p.substr(p.size() - 6);
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return char(std::tolower(c)); });
  return ext == ".store";
}

std::unique_ptr<PointWriter> make_store_writer(const std::string& path,
                                               const WriteOptions& options,
                                               std::optional<uint64_t> count,
                                               const std::string* state) {
  return std::make_unique<StorePointWriter>(path, options, count, state);
}

}  // namespace specstream::io::detail
