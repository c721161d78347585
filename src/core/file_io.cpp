#include "specstream/core/file_io.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <mutex>

#define XXH_STATIC_LINKING_ONLY  // XXH64_state_t's definition, to keep it inside StreamingHash
#include <xxhash.h>

#include <cinttypes>

#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"

namespace specstream::fileio {
namespace {

struct FaultState {
  std::mutex mutex;
  static constexpr int kOps = 6;
  std::array<uint64_t, kOps> counts{};
  std::array<uint64_t, kOps> nth{};  // 0 = not armed
  std::array<int, kOps> err{};
  std::array<bool, kOps> persistent{};
  bool env_loaded = false;
};

FaultState& faults() {
  static FaultState s;
  return s;
}

int parse_errno(const std::string& s) {
  if (s == "ENOSPC") return ENOSPC;
  if (s == "EIO") return EIO;
  if (s == "EDQUOT") return EDQUOT;
  if (s == "EACCES") return EACCES;
  if (s == "EINTR") return EINTR;
  return std::atoi(s.c_str());
}

void load_env_locked(FaultState& s) {
  if (s.env_loaded) return;
  s.env_loaded = true;
  const char* spec = std::getenv("SPECSTREAM_FAULT");
  if (!spec || !*spec) return;
  std::string text(spec);
  std::vector<std::string> parts;
  size_t start = 0;
  for (size_t i = 0; i <= text.size(); ++i) {
    if (i == text.size() || text[i] == ':') {
      parts.push_back(text.substr(start, i - start));
      start = i + 1;
    }
  }
  if (parts.size() < 2) return;
  static const char* names[] = {"open", "read", "write", "fsync", "rename", "truncate"};
  for (int k = 0; k < FaultState::kOps; ++k) {
    if (parts[0] == names[k]) {
      s.nth[k] = std::strtoull(parts[1].c_str(), nullptr, 10);
      s.err[k] = parts.size() > 2 ? parse_errno(parts[2]) : EIO;
      s.persistent[k] = parts.size() > 3 && parts[3] == "persistent";
    }
  }
}

// Counts one call of `op`; returns the errno to fail it with, or 0.
int fault_check(Op op) {
  FaultState& s = faults();
  std::lock_guard lock(s.mutex);
  load_env_locked(s);
  const int k = static_cast<int>(op);
  const uint64_t n = ++s.counts[k];
  if (s.nth[k] != 0 && (n == s.nth[k] || (s.persistent[k] && n > s.nth[k]))) return s.err[k];
  return 0;
}

class FileSource final : public ByteSource {
 public:
  explicit FileSource(const std::string& path) : path_(path), fd_(open_for_read(path)) {
    struct stat st{};
    if (::fstat(fd_, &st) == 0 && S_ISREG(st.st_mode)) size_ = static_cast<uint64_t>(st.st_size);
  }
  ~FileSource() override { ::close(fd_); }
  size_t read(void* dst, size_t n) override {
    size_t got = 0;
    char* out = static_cast<char*>(dst);
    while (got < n) {
      size_t r = read_some(fd_, out + got, n - got, path_);
      if (r == 0) break;
      got += r;
    }
    return got;
  }
  const std::string& name() const override { return path_; }
  std::optional<uint64_t> size() const override { return size_; }

 private:
  std::string path_;
  int fd_;
  std::optional<uint64_t> size_;
};

class MemorySource final : public ByteSource {
 public:
  MemorySource(const void* data, size_t n, std::string name)
      : data_(static_cast<const char*>(data)), size_(n), name_(std::move(name)) {}
  size_t read(void* dst, size_t n) override {
    size_t k = std::min(n, size_ - pos_);
    if (k) std::memcpy(dst, data_ + pos_, k);
    pos_ += k;
    return k;
  }
  const std::string& name() const override { return name_; }
  std::optional<uint64_t> size() const override { return size_; }

 private:
  const char* data_;
  size_t size_;
  size_t pos_ = 0;
  std::string name_;
};

}  // namespace

void arm_fault(Op op, uint64_t nth, int err, bool persistent) {
  FaultState& s = faults();
  std::lock_guard lock(s.mutex);
  s.env_loaded = true;  // an explicit arm replaces whatever the environment said
  s.counts = {};
  s.nth = {};
  const int k = static_cast<int>(op);
  s.nth[k] = nth;
  s.err[k] = err;
  s.persistent[k] = persistent;
}

void disarm_faults() {
  FaultState& s = faults();
  std::lock_guard lock(s.mutex);
  s.env_loaded = true;
  s.counts = {};
  s.nth = {};
}

uint64_t op_count(Op op) {
  FaultState& s = faults();
  std::lock_guard lock(s.mutex);
  return s.counts[static_cast<int>(op)];
}

std::string read_file(const std::string& path) {
  const int fd = open_for_read(path);
  std::string out;
  char buf[1 << 16];
  try {
    while (size_t n = read_some(fd, buf, sizeof buf, path)) out.append(buf, n);
  } catch (...) {
    close_fd(fd);
    throw;
  }
  close_fd(fd);
  return out;
}

int open_for_read(const std::string& path) {
  if (int e = fault_check(Op::Open)) throw IoError("open", path, e);
  int fd;
  do {
    fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  } while (fd < 0 && errno == EINTR);
  if (fd < 0) throw IoError("open", path, errno);
  struct stat st{};
  if (::fstat(fd, &st) == 0 && S_ISDIR(st.st_mode)) {
    ::close(fd);
    throw Error("cannot read '" + path + "': it is a directory, expected a file");
  }
  return fd;
}

void close_fd(int fd) {
  if (fd >= 0) ::close(fd);
}

size_t read_some(int fd, void* dst, size_t n, const std::string& path) {
  if (int e = fault_check(Op::Read)) throw IoError("read", path, e);
  for (;;) {
    ssize_t r = ::read(fd, dst, n);
    if (r >= 0) return static_cast<size_t>(r);
    if (errno != EINTR) throw IoError("read", path, errno);
  }
}

void write_all(int fd, const void* src, size_t n, const std::string& path) {
  const char* p = static_cast<const char*>(src);
  while (n > 0) {
    if (int e = fault_check(Op::Write)) throw IoError("write", path, e);
    ssize_t w = ::write(fd, p, n);
    if (w < 0) {
      if (errno == EINTR) continue;
      throw IoError("write", path, errno);
    }
    if (w == 0) throw IoError("write", path, ENOSPC);
    p += w;
    n -= static_cast<size_t>(w);
  }
}

void pwrite_all(int fd, const void* src, size_t n, uint64_t offset, const std::string& path) {
  const char* p = static_cast<const char*>(src);
  while (n > 0) {
    if (int e = fault_check(Op::Write)) throw IoError("write", path, e);
    ssize_t w = ::pwrite(fd, p, n, static_cast<off_t>(offset));
    if (w < 0) {
      if (errno == EINTR) continue;
      throw IoError("write", path, errno);
    }
    if (w == 0) throw IoError("write", path, ENOSPC);
    p += w;
    n -= static_cast<size_t>(w);
    offset += static_cast<uint64_t>(w);
  }
}

void pread_all(int fd, void* dst, size_t n, uint64_t offset, const std::string& path) {
  char* p = static_cast<char*>(dst);
  while (n > 0) {
    if (int e = fault_check(Op::Read)) throw IoError("read", path, e);
    ssize_t r = ::pread(fd, p, n, static_cast<off_t>(offset));
    if (r < 0) {
      if (errno == EINTR) continue;
      throw IoError("read", path, errno);
    }
    if (r == 0) throw Error("unexpected end of file in '" + path + "' at byte offset " +
                            std::to_string(offset));
    p += r;
    n -= static_cast<size_t>(r);
    offset += static_cast<uint64_t>(r);
  }
}

void fsync_fd(int fd, const std::string& path) {
  // fsync errors are final (never retried): the page cache may already have dropped the data.
  if (int e = fault_check(Op::Fsync)) throw IoError("fsync", path, e);
  if (::fsync(fd) != 0) throw IoError("fsync", path, errno);
}

void truncate_fd(int fd, uint64_t size, const std::string& path) {
  if (int e = fault_check(Op::Truncate)) throw IoError("truncate", path, e);
  int rc;
  do {
    rc = ::ftruncate(fd, static_cast<off_t>(size));
  } while (rc != 0 && errno == EINTR);
  if (rc != 0) throw IoError("truncate", path, errno);
}

void fsync_dir(const std::string& dir) {
  int fd = ::open(dir.empty() ? "." : dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) throw IoError("open directory", dir, errno);
  int rc = ::fsync(fd);
  int e = errno;
  ::close(fd);
  if (rc != 0 && e != EINVAL) throw IoError("fsync directory", dir, e);
}

void rename_file(const std::string& from, const std::string& to) {
  if (int e = fault_check(Op::Rename)) throw IoError("rename to '" + to + "'", from, e);
  if (::rename(from.c_str(), to.c_str()) != 0)
    throw IoError("rename to '" + to + "'", from, errno);
}

uint64_t file_size(const std::string& path) {
  struct stat st{};
  if (::stat(path.c_str(), &st) != 0) throw IoError("stat", path, errno);
  return static_cast<uint64_t>(st.st_size);
}

void make_dirs(const std::string& dir) {
  std::error_code ec;
  std::filesystem::create_directories(dir, ec);
  if (ec) throw IoError("create directory", dir, ec.value());
}

// ---- streaming hash ------------------------------------------------------------------------
static_assert(sizeof(XXH64_state_t) <= 96 && alignof(XXH64_state_t) <= 8,
              "StreamingHash::state_ is too small for this xxHash");

void StreamingHash::reset() {
  XXH64_reset(reinterpret_cast<XXH64_state_t*>(state_), 0);
}

void StreamingHash::update(const void* data, size_t n) {
  if (n) XXH64_update(reinterpret_cast<XXH64_state_t*>(state_), data, n);
}

uint64_t StreamingHash::digest() const {
  return XXH64_digest(reinterpret_cast<const XXH64_state_t*>(state_));
}

namespace {
std::string hex64(uint64_t v) {
  char buf[24];
  std::snprintf(buf, sizeof buf, "%016" PRIx64, v);
  return buf;
}
}  // namespace

// ---- atomic file ---------------------------------------------------------------------------
AtomicFile::AtomicFile(std::string final_path, size_t buffer_bytes, std::string temp_path)
    : final_path_(std::move(final_path)), temp_path_(std::move(temp_path)), buffer_(buffer_bytes) {
  if (temp_path_.empty()) temp_path_ = final_path_ + ".tmp." + std::to_string(::getpid());
  if (int e = fault_check(Op::Open)) throw IoError("create", temp_path_, e);
  // Read-write: a checkpoint after a pwrite() may re-read the file to re-hash it.
  do {
    fd_ = ::open(temp_path_.c_str(), O_RDWR | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  } while (fd_ < 0 && errno == EINTR);
  if (fd_ < 0) throw IoError("create", temp_path_, errno);
  durable_.hash = hash_.digest();
}

AtomicFile::~AtomicFile() {
  if (fd_ >= 0) ::close(fd_);
  if (!committed_ && !abandoned_) ::unlink(temp_path_.c_str());
}

std::unique_ptr<AtomicFile> AtomicFile::reopen(std::string final_path, std::string temp_path,
                                               uint64_t size, size_t buffer_bytes) {
  return reopen_impl(std::move(final_path), std::move(temp_path), size, std::nullopt,
                     buffer_bytes);
}

std::unique_ptr<AtomicFile> AtomicFile::reopen(std::string final_path, std::string temp_path,
                                               const Durable& durable, size_t buffer_bytes) {
  return reopen_impl(std::move(final_path), std::move(temp_path), durable.size, durable.hash,
                     buffer_bytes);
}

std::unique_ptr<AtomicFile> AtomicFile::reopen_impl(std::string final_path,
                                                    std::string temp_path, uint64_t size,
                                                    const std::optional<uint64_t>& hash,
                                                    size_t buffer_bytes) {
  // Built through the private path of the constructor's members: no file is created here.
  std::unique_ptr<AtomicFile> f(new AtomicFile());
  f->final_path_ = std::move(final_path);
  f->temp_path_ = std::move(temp_path);
  f->buffer_.resize(buffer_bytes);
  // Until the checks pass, a failure must not delete the other process's temporary.
  f->abandoned_ = true;
  const std::string& tp = f->temp_path_;
  if (int e = fault_check(Op::Open)) throw IoError("open", tp, e);
  do {
    f->fd_ = ::open(tp.c_str(), O_RDWR | O_CLOEXEC);
  } while (f->fd_ < 0 && errno == EINTR);
  if (f->fd_ < 0) throw IoError("open (to resume)", tp, errno);
  struct stat st{};
  if (::fstat(f->fd_, &st) != 0) throw IoError("stat", tp, errno);
  if (!S_ISREG(st.st_mode))
    throw FormatError::in_file(tp, "cannot resume: the temporary is not a regular file");
  const uint64_t have = static_cast<uint64_t>(st.st_size);
  if (have < size)
    throw FormatError::in_file(tp, "cannot resume: the temporary holds " + std::to_string(have) +
                                       " bytes but the checkpoint recorded " +
                                       std::to_string(size) + " durable bytes (truncated?)");
  if (hash) {
    // Checked before anything is cut off, so a refused temporary stays as it was (an older
    // checkpoint with a shorter durable prefix may still be usable).
    f->hash_file(size);
    const uint64_t now = f->hash_.digest();
    if (now != *hash)
      throw FormatError::in_file(
          tp, "cannot resume: the first " + std::to_string(size) +
                  " bytes of the temporary changed since the checkpoint (xxh64 " + hex64(*hash) +
                  " recorded, " + hex64(now) + " now)");
    f->hash_valid_ = true;
  } else {
    f->hash_valid_ = false;  // nothing known about the prefix; the next checkpoint may re-hash
  }
  if (have > size) truncate_fd(f->fd_, size, tp);
  if (::lseek(f->fd_, static_cast<off_t>(size), SEEK_SET) < 0) throw IoError("seek", tp, errno);
  f->size_ = size;
  f->durable_.size = size;
  f->durable_.hash = hash;
  f->dir_synced_ = true;  // it was found by name: its entry is already there
  f->abandoned_ = false;
  return f;
}

void AtomicFile::hash_file(uint64_t size) {
  // The write buffer is empty whenever this runs (after flush(), or before the first write);
  // a tiny one is not used, so that a 0-byte buffer cannot stall the loop.
  std::vector<char> own;
  if (buffer_.size() < (64u << 10)) own.resize(64u << 10);
  std::vector<char>& buf = own.empty() ? buffer_ : own;
  hash_.reset();
  for (uint64_t at = 0; at < size;) {
    const size_t k = static_cast<size_t>(std::min<uint64_t>(buf.size(), size - at));
    pread_all(fd_, buf.data(), k, at, temp_path_);
    hash_.update(buf.data(), k);
    at += k;
  }
}

uint64_t AtomicFile::checkpoint() {
  if (committed_ || abandoned_ || fd_ < 0)
    throw Error("cannot checkpoint '" + temp_path_ + "': the file is already closed");
  flush();
  if (!hash_valid_ && size_ <= kRehashLimit) {
    hash_file(size_);
    hash_valid_ = true;
  }
  fsync_fd(fd_, temp_path_);
  if (!dir_synced_) {
    const std::string dir = std::filesystem::path(temp_path_).parent_path().string();
    fsync_dir(dir.empty() ? "." : dir);
    dir_synced_ = true;
  }
  durable_.size = size_;
  durable_.hash = hash_valid_ ? std::optional<uint64_t>(hash_.digest()) : std::nullopt;
  return size_;
}

void AtomicFile::abandon() {
  if (committed_) return;
  abandoned_ = true;
  buffered_ = 0;
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

void AtomicFile::flush() {
  if (buffered_ == 0) return;
  write_all(fd_, buffer_.data(), buffered_, temp_path_);
  buffered_ = 0;
}

void AtomicFile::write(const void* data, size_t n) {
  const char* p = static_cast<const char*>(data);
  if (n >= buffer_.size()) {
    flush();
    write_all(fd_, p, n, temp_path_);
  } else {
    if (buffered_ + n > buffer_.size()) flush();
    std::memcpy(buffer_.data() + buffered_, p, n);
    buffered_ += n;
  }
  if (hash_valid_) hash_.update(p, n);  // after the write: a failed one is not hashed
  size_ += n;
}

void AtomicFile::pwrite(const void* data, size_t n, uint64_t offset) {
  flush();
  pwrite_all(fd_, data, n, offset, temp_path_);
  // Bytes written exactly at the end extend the hashed prefix; anything else rewrites bytes
  // already hashed (or leaves a hole), which the streaming hash cannot follow.
  if (offset == size_ && hash_valid_)
    hash_.update(data, n);
  else if (n > 0)
    hash_valid_ = false;
  if (offset + n > size_) size_ = offset + n;
  // Keep the append position at the end of the file.
  if (::lseek(fd_, static_cast<off_t>(size_), SEEK_SET) < 0) throw IoError("seek", temp_path_, errno);
}

void AtomicFile::commit() {
  if (committed_) return;
  if (abandoned_) throw Error("cannot commit '" + temp_path_ + "': the file was abandoned");
  flush();
  fsync_fd(fd_, temp_path_);
  if (::close(fd_) != 0) {
    fd_ = -1;
    throw IoError("close", temp_path_, errno);
  }
  fd_ = -1;
  rename_file(temp_path_, final_path_);
  committed_ = true;
  std::string dir = std::filesystem::path(final_path_).parent_path().string();
  fsync_dir(dir.empty() ? "." : dir);
}

std::string StateOut::seal(const char* kind, uint32_t version) const {
  std::string out(kind, 8);
  out.append(reinterpret_cast<const char*>(&version), 4);
  out += buf_;
  const uint64_t sum = xxh64(out.data(), out.size(), 0x5354415445ull);  // "STATE"
  out.append(reinterpret_cast<const char*>(&sum), 8);
  return out;
}

StateIn::StateIn(const std::string& blob, const char* kind, uint32_t version, std::string what)
    : blob_(blob), what_(std::move(what)) {
  if (blob.size() < 20)
    fail("the state is " + std::to_string(blob.size()) + " bytes, too short to be a checkpoint");
  if (std::memcmp(blob.data(), kind, 8) != 0)
    fail("not a checkpoint of this kind of writer (tag mismatch)");
  uint64_t sum;
  std::memcpy(&sum, blob.data() + blob.size() - 8, 8);
  if (xxh64(blob.data(), blob.size() - 8, 0x5354415445ull) != sum)
    fail("checksum mismatch: the state is damaged or truncated");
  uint32_t v;
  std::memcpy(&v, blob.data() + 8, 4);
  if (v != version)
    fail("version " + std::to_string(v) + " is not supported (expected " +
         std::to_string(version) + ")");
  pos_ = 12;
  end_ = blob.size() - 8;
}

void StateIn::bytes(void* p, size_t n) {
  if (n > end_ - pos_) fail("the state ends early");
  if (n) std::memcpy(p, blob_.data() + pos_, n);  // p may be null for an empty field
  pos_ += n;
}

std::string StateIn::str() {
  const uint64_t n = get<uint64_t>();
  if (n > end_ - pos_) fail("the state ends early");
  std::string s = blob_.substr(pos_, size_t(n));
  pos_ += size_t(n);
  return s;
}

void StateIn::done() const {
  if (pos_ != end_) fail(std::to_string(end_ - pos_) + " unexpected bytes at the end of the state");
}

void StateIn::fail(const std::string& msg) const {
  throw FormatError(what_ + " checkpoint: " + msg);
}

std::unique_ptr<ByteSource> open_file_source(const std::string& path) {
  return std::make_unique<FileSource>(path);
}

std::unique_ptr<ByteSource> memory_source(const void* data, size_t n, std::string name) {
  return std::make_unique<MemorySource>(data, n, std::move(name));
}

}  // namespace specstream::fileio
