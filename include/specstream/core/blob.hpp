// Small self-checking binary blobs: the state a job stores at a checkpoint (counts, ids, the
// opaque states of its writers) and the per-unit side files of a job.
//
// A blob is: magic "SSBL", u32 version, u32 kind tag, payload, u64 xxHash64 of everything
// before it. BlobReader checks all of that before handing out a single field and every read
// is bounds-checked, so a torn, truncated or bit-flipped blob is a FormatError naming `what`,
// never a wrong value.
//
//   BlobWriter w(kTag);  w.u64(points);  w.str(writer_state);  std::string b = w.finish();
//   BlobReader r(b, kTag, "job/ckpt/import-3.bin");  uint64_t n = r.u64();  auto s = r.str();
#pragma once

#include <cstdint>
#include <cstring>
#include <string>
#include <type_traits>
#include <vector>

namespace specstream {

class BlobWriter {
 public:
  explicit BlobWriter(uint32_t tag);
  template <class T>
  void pod(const T& v) {
    static_assert(std::is_trivially_copyable_v<T>);
    const auto* p = reinterpret_cast<const char*>(&v);
    data_.append(p, sizeof(T));
  }
  void u32(uint32_t v) { pod(v); }
  void u64(uint64_t v) { pod(v); }
  void f64(double v) { pod(v); }
  void str(const std::string& s);
  template <class T>
  void vec(const std::vector<T>& v) {
    static_assert(std::is_trivially_copyable_v<T>);
    u64(v.size());
    if (!v.empty()) data_.append(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
  }
  std::string finish();  // appends the checksum; the writer is spent

 private:
  std::string data_;
};

// Checks a blob's envelope only (length, magic, version, checksum) and returns its kind tag;
// throws FormatError ("<what>: ...") like BlobReader. For tools that check files whose
// contents they do not decode (`specstream verify`).
uint32_t check_blob_envelope(const std::string& blob, const std::string& what);

class BlobReader {
 public:
  // Throws FormatError ("<what>: ...") if the magic, version, tag or checksum is wrong.
  BlobReader(const std::string& blob, uint32_t tag, std::string what);
  template <class T>
  T pod() {
    static_assert(std::is_trivially_copyable_v<T>);
    T v;
    std::memcpy(&v, take(sizeof(T)), sizeof(T));
    return v;
  }
  uint32_t u32() { return pod<uint32_t>(); }
  uint64_t u64() { return pod<uint64_t>(); }
  double f64() { return pod<double>(); }
  std::string str();
  template <class T>
  std::vector<T> vec() {
    const uint64_t n = u64();
    if (n > remaining() / (sizeof(T) ? sizeof(T) : 1)) fail("array length beyond the blob");
    std::vector<T> v(n);
    if (n) std::memcpy(v.data(), take(n * sizeof(T)), n * sizeof(T));
    return v;
  }
  uint64_t remaining() const { return end_ - pos_; }
  void expect_end();  // throws unless every byte was read

 private:
  const char* take(uint64_t n);
  [[noreturn]] void fail(const std::string& why) const;
  const std::string& blob_;
  std::string what_;
  uint64_t pos_ = 0, end_ = 0;
};

}  // namespace specstream
