#include "specstream/core/blob.hpp"

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"

namespace specstream {
namespace {
constexpr char kMagic[4] = {'S', 'S', 'B', 'L'};
constexpr uint32_t kVersion = 1;
constexpr size_t kHeader = 12, kTrailer = 8;
}  // namespace

BlobWriter::BlobWriter(uint32_t tag) {
  data_.append(kMagic, 4);
  pod(kVersion);
  pod(tag);
}

void BlobWriter::str(const std::string& s) {
  u64(s.size());
  data_.append(s);
}

std::string BlobWriter::finish() {
  const uint64_t h = xxh64(data_.data(), data_.size(), 0);
  pod(h);
  return std::move(data_);
}

uint32_t check_blob_envelope(const std::string& blob, const std::string& what) {
  auto fail = [&](const std::string& why) { throw FormatError(what + ": " + why); };
  if (blob.size() < kHeader + kTrailer) fail("truncated (" + std::to_string(blob.size()) + " bytes)");
  if (std::memcmp(blob.data(), kMagic, 4) != 0) fail("bad magic");
  uint64_t stored;
  std::memcpy(&stored, blob.data() + blob.size() - kTrailer, 8);
  if (stored != xxh64(blob.data(), blob.size() - kTrailer, 0)) fail("checksum mismatch");
  uint32_t version, tag;
  std::memcpy(&version, blob.data() + 4, 4);
  std::memcpy(&tag, blob.data() + 8, 4);
  if (version != kVersion) fail("unsupported version " + std::to_string(version));
  return tag;
}

BlobReader::BlobReader(const std::string& blob, uint32_t tag, std::string what)
    : blob_(blob), what_(std::move(what)) {
  const uint32_t got_tag = check_blob_envelope(blob, what_);
  if (got_tag != tag) fail("not the expected kind of state (tag " + std::to_string(got_tag) + ")");
  pos_ = kHeader;
  end_ = blob.size() - kTrailer;
}

std::string BlobReader::str() {
  const uint64_t n = u64();
  if (n > remaining()) fail("string length beyond the blob");
  return std::string(take(n), n);
}

const char* BlobReader::take(uint64_t n) {
  if (n > remaining()) fail("truncated field at byte " + std::to_string(pos_));
  const char* p = blob_.data() + pos_;
  pos_ += n;
  return p;
}

void BlobReader::expect_end() {
  if (pos_ != end_) fail(std::to_string(remaining()) + " unexpected trailing bytes");
}

void BlobReader::fail(const std::string& why) const {
  throw FormatError(what_ + ": " + why);
}

}  // namespace specstream
