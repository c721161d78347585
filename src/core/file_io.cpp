#include "specstream/core/file_io.hpp"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <filesystem>
#include <map>
#include <mutex>
#include <thread>
#include <utility>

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

// Names of the ops, in Op order (SPECSTREAM_FAULT and SPECSTREAM_FAULT_COUNTS spell them so).
constexpr const char* kOpNames[FaultState::kOps] = {"open",  "read",   "write",
                                                    "fsync", "rename", "truncate"};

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
  if (s == "short") return kShortTransfer;
  return std::atoi(s.c_str());
}

// SPECSTREAM_FAULT_COUNTS=FILE: at exit, "open N read N ..." of the calls this process made, so
// a sweep knows how far its N goes (a failure some caller tolerates does not end it).
void write_fault_counts() {
  const char* path = std::getenv("SPECSTREAM_FAULT_COUNTS");
  if (!path || !*path) return;
  FaultState& s = faults();
  std::lock_guard lock(s.mutex);
  if (FILE* f = std::fopen(path, "w")) {
    for (int k = 0; k < FaultState::kOps; ++k)
      std::fprintf(f, "%s %llu\n", kOpNames[k], static_cast<unsigned long long>(s.counts[k]));
    std::fclose(f);
  }
}

void load_env_locked(FaultState& s) {
  if (s.env_loaded) return;
  s.env_loaded = true;
  if (const char* c = std::getenv("SPECSTREAM_FAULT_COUNTS"); c && *c) std::atexit(write_fault_counts);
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
  for (int k = 0; k < FaultState::kOps; ++k) {
    if (parts[0] == kOpNames[k]) {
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
  // A persistent EINTR would retry for ever: interruptions are one-shot.
  const bool again = s.persistent[k] && s.err[k] != EINTR;
  if (s.nth[k] != 0 && (n == s.nth[k] || (again && n > s.nth[k]))) return s.err[k];
  return 0;
}

// The byte count a read or write call passes to the kernel: all of `n`, or half of it when a
// short transfer is injected. False when an interruption is injected (the caller retries, as
// after a real EINTR). Any other injected fault is thrown.
bool transfer_size(Op op, size_t& n, const char* what, const std::string& path) {
  const int e = fault_check(op);
  if (e == 0) return true;
  if (e == EINTR) return false;
  if (e == kShortTransfer) {
    n = std::max<size_t>(1, n / 2);
    return true;
  }
  throw IoError(what, path, e);
}

// ---- simulated power loss --------------------------------------------------------------------
// The model's state lives behind one mutex and is touched only while armed; unarmed, every
// wrapper tests g_power_armed once and goes on.
std::atomic<bool> g_power_armed{false};

inline bool power_armed() { return g_power_armed.load(std::memory_order_relaxed); }

enum class PKind { Write, Fsync, Truncate, DirSync, Create, Mkdir, Rename, Unlink };
constexpr int kPKinds = 8;
const char* const kPKindNames[kPKinds] = {"write",  "fsync", "truncate", "fsync-dir",
                                          "create", "mkdir", "rename",   "unlink"};

// What the model knows of one file (by normalised absolute path; moved along with renames).
struct PlFile {
  dev_t dev = 0;
  ino_t ino = 0;
  uint64_t durable_size = 0;  // length at the last fsync (or when first seen)
  // Bytes of [0, durable_size) overwritten or cut off since the last fsync, as they were just
  // before; restored newest first, so the oldest copy (the durable bytes) wins.
  std::vector<std::pair<uint64_t, std::string>> undo;
  // The last operation on the file was this un-fsynced write (the tear candidate).
  bool has_last = false;
  uint64_t last_off = 0, last_len = 0, last_old_size = 0;
  std::string last_old;  // what [last_off, min(last_off + last_len, last_old_size)) held before
  uint64_t unsynced_writes = 0;
};

// A directory operation not yet made durable by an fsync of its directory (both directories
// for a rename).
struct PlDirOp {
  PKind kind = PKind::Create;
  std::string from, to;              // `to` for Create/Mkdir/Unlink is the path itself
  std::string from_dir, to_dir;      // pending until each is fsynced
  bool from_synced = true, to_synced = false;
  std::optional<std::string> saved;  // durable content of a replaced or unlinked file
};

struct PowerState {
  std::mutex mutex;
  PowerLossSpec spec;
  std::string count_file;  // Count mode from the environment: written at exit
  bool tracking = false;   // not Count mode
  uint64_t ops = 0;
  std::array<uint64_t, kPKinds> by_kind{};
  std::map<std::string, PlFile> files;
  std::vector<PlDirOp> pending;
  uint64_t saved_bytes = 0;     // memory held by copies (bounded: kSaveLimit)
  uint64_t unmodelled = 0;      // copies skipped because of the bound
  uint64_t inferred_creates = 0;  // files first seen empty, counted as created (see pl_file)
  std::string last_description;
};

constexpr uint64_t kSaveLimit = uint64_t(512) << 20;

PowerState& power() {
  static PowerState s;
  return s;
}

std::string norm_path(const std::string& p) {
  std::error_code ec;
  std::filesystem::path a = std::filesystem::absolute(p.empty() ? "." : p, ec);
  if (ec) a = p;
  std::string s = a.lexically_normal().string();
  while (s.size() > 1 && s.back() == '/') s.pop_back();
  return s;
}

std::string parent_of(const std::string& norm) {
  const size_t slash = norm.rfind('/');
  if (slash == std::string::npos) return ".";
  if (slash == 0) return "/";
  return norm.substr(0, slash);
}

// Reads [off, off + n) of a file, through `fd` if it is readable, else by opening `path`.
// Short at end of file. Used only while armed.
std::string pl_read(int fd, const std::string& path, uint64_t off, uint64_t n) {
  std::string out(static_cast<size_t>(n), '\0');
  int rfd = fd;
  bool own = false;
  if (rfd >= 0) {
    const int fl = ::fcntl(rfd, F_GETFL);
    if (fl < 0 || (fl & O_ACCMODE) == O_WRONLY) rfd = -1;
  }
  if (rfd < 0) {
    rfd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    own = true;
    if (rfd < 0) return std::string();
  }
  size_t got = 0;
  while (got < n) {
    const ssize_t r = ::pread(rfd, out.data() + got, n - got, static_cast<off_t>(off + got));
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0) break;
    got += static_cast<size_t>(r);
  }
  if (own) ::close(rfd);
  out.resize(got);
  return out;
}

bool pl_stat(int fd, const std::string& path, struct stat& st) {
  if (fd >= 0) return ::fstat(fd, &st) == 0;
  return ::stat(path.c_str(), &st) == 0;
}

// The model's record of `norm`, created on first sight: whatever the file holds then counts
// as durable. A record whose inode is not the file's any more (the file was removed and made
// again by code that bypasses this interface) starts over the same way.
PlFile* pl_file(PowerState& s, int fd, const std::string& norm) {
  struct stat st{};
  if (!pl_stat(fd, norm, st) || !S_ISREG(st.st_mode)) return nullptr;
  auto it = s.files.find(norm);
  if (it != s.files.end() && it->second.dev == st.st_dev && it->second.ino == st.st_ino)
    return &it->second;
  PlFile f;
  f.dev = st.st_dev;
  f.ino = st.st_ino;
  f.durable_size = static_cast<uint64_t>(st.st_size);
  if (st.st_size == 0) {
    // First seen empty: almost surely just created by code that opens files itself (the
    // journal, the BSP partitions). Its name is then as fragile as any other create's.
    PlDirOp op;
    op.kind = PKind::Create;
    op.to = norm;
    op.to_dir = parent_of(norm);
    s.pending.push_back(std::move(op));
    ++s.inferred_creates;
  }
  return &(s.files[norm] = std::move(f));
}

void pl_save_undo(PowerState& s, PlFile& f, int fd, const std::string& norm, uint64_t off,
                  uint64_t end) {
  end = std::min(end, f.durable_size);
  if (off >= end) return;
  if (s.saved_bytes + (end - off) > kSaveLimit) {
    ++s.unmodelled;
    return;
  }
  std::string old = pl_read(fd, norm, off, end - off);
  s.saved_bytes += old.size();
  f.undo.emplace_back(off, std::move(old));
}

// The bytes the file at `norm` would hold after the loss (its durable content); nullopt if it
// cannot be read or is beyond the bound.
std::optional<std::string> pl_durable_content(PowerState& s, const std::string& norm) {
  struct stat st{};
  if (::stat(norm.c_str(), &st) != 0 || !S_ISREG(st.st_mode)) return std::nullopt;
  if (s.saved_bytes + uint64_t(st.st_size) > kSaveLimit) {
    ++s.unmodelled;
    return std::nullopt;
  }
  std::string bytes = pl_read(-1, norm, 0, static_cast<uint64_t>(st.st_size));
  auto it = s.files.find(norm);
  if (it != s.files.end() && it->second.dev == st.st_dev && it->second.ino == st.st_ino) {
    const PlFile& f = it->second;
    bytes.resize(static_cast<size_t>(f.durable_size), '\0');
    for (auto u = f.undo.rbegin(); u != f.undo.rend(); ++u)
      bytes.replace(static_cast<size_t>(u->first), u->second.size(), u->second);
  }
  s.saved_bytes += bytes.size();
  return bytes;
}

uint64_t splitmix64(uint64_t& x) {
  uint64_t z = (x += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

bool pl_write_file(const std::string& path, const std::string& bytes) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return false;
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t w = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) break;
    done += static_cast<size_t>(w);
  }
  ::close(fd);
  return done == bytes.size();
}

// Applies the loss to the disk; returns its description. Called with the lock held.
std::string pl_apply(PowerState& s) {
  const PowerLossMode mode =
      s.spec.mode == PowerLossMode::Count ? PowerLossMode::Drop : s.spec.mode;
  uint64_t rng = s.spec.seed * 0x2545F4914F6CDD1Dull + 1;
  // The file to tear: among those whose last operation is an un-fsynced write still on disk.
  std::string torn;
  uint64_t cut = 0;
  if (mode == PowerLossMode::Tear) {
    std::vector<const std::string*> candidates;
    for (const auto& [p, f] : s.files) {
      struct stat st{};
      if (f.has_last && ::stat(p.c_str(), &st) == 0 && st.st_ino == f.ino) candidates.push_back(&p);
    }
    if (!candidates.empty()) {
      torn = *candidates[splitmix64(rng) % candidates.size()];
      const PlFile& f = s.files[torn];
      // A sector is written whole or not at all: cut at the start of the write, at a 512-byte
      // boundary inside it, or keep it whole.
      std::vector<uint64_t> cuts = {f.last_off};
      for (uint64_t b = (f.last_off / 512 + 1) * 512; b < f.last_off + f.last_len; b += 512)
        cuts.push_back(b);
      cuts.push_back(f.last_off + f.last_len);
      cut = cuts[splitmix64(rng) % cuts.size()];
    }
  }
  uint64_t lost_bytes = 0, files_hit = 0;
  for (auto& [p, f] : s.files) {
    struct stat st{};
    if (::stat(p.c_str(), &st) != 0 || st.st_ino != f.ino || st.st_dev != f.dev) continue;
    const uint64_t size = static_cast<uint64_t>(st.st_size);
    if (p == torn) {
      // Everything but the last write stays; the last write loses [cut, end).
      const uint64_t end = f.last_off + f.last_len;
      const int fd = ::open(p.c_str(), O_WRONLY | O_CLOEXEC);
      if (fd < 0) continue;
      const uint64_t old_end = std::min(end, f.last_old_size);
      if (cut < old_end) {
        const uint64_t from = cut - f.last_off;
        [[maybe_unused]] ssize_t w =
            ::pwrite(fd, f.last_old.data() + from, static_cast<size_t>(old_end - cut),
                     static_cast<off_t>(cut));
      }
      if (end > f.last_old_size) {
        const uint64_t keep = std::max(cut, f.last_old_size);
        [[maybe_unused]] int rc = ::ftruncate(fd, static_cast<off_t>(keep));
      }
      ::close(fd);
      lost_bytes += end - cut;
      ++files_hit;
      continue;
    }
    if (f.undo.empty() && size == f.durable_size) continue;
    const int fd = ::open(p.c_str(), O_WRONLY | O_CLOEXEC);
    if (fd < 0) continue;
    lost_bytes += size > f.durable_size ? size - f.durable_size : 0;
    [[maybe_unused]] int rc = ::ftruncate(fd, static_cast<off_t>(f.durable_size));
    for (auto u = f.undo.rbegin(); u != f.undo.rend(); ++u) {
      [[maybe_unused]] ssize_t w =
          ::pwrite(fd, u->second.data(), u->second.size(), static_cast<off_t>(u->first));
      lost_bytes += u->second.size();
    }
    ::close(fd);
    ++files_hit;
  }
  std::array<uint64_t, kPKinds> undone{};
  uint64_t skipped = 0;
  if (mode == PowerLossMode::Unrename) {
    std::error_code ec;
    for (auto op = s.pending.rbegin(); op != s.pending.rend(); ++op) {
      bool ok = false;
      switch (op->kind) {
        case PKind::Create:
          ok = ::unlink(op->to.c_str()) == 0;
          break;
        case PKind::Mkdir:
          ok = std::filesystem::remove_all(op->to, ec) != static_cast<std::uintmax_t>(-1) && !ec;
          break;
        case PKind::Rename:
          ok = ::rename(op->to.c_str(), op->from.c_str()) == 0;
          if (ok && op->saved) ok = pl_write_file(op->to, *op->saved);
          break;
        case PKind::Unlink:
          ok = op->saved && pl_write_file(op->to, *op->saved);
          break;
        default:
          break;
      }
      if (ok)
        ++undone[static_cast<int>(op->kind)];
      else
        ++skipped;
    }
  }
  std::string d = std::string(mode == PowerLossMode::Drop   ? "drop"
                              : mode == PowerLossMode::Tear ? "tear"
                                                            : "unrename") +
                  ": " + std::to_string(lost_bytes) + " un-fsynced bytes lost in " +
                  std::to_string(files_hit) + " file(s)";
  if (mode == PowerLossMode::Tear) {
    if (torn.empty())
      d += "; nothing to tear";
    else
      d += "; tore '" + torn + "' at byte " + std::to_string(cut) + " of its last write [" +
           std::to_string(s.files[torn].last_off) + ", " +
           std::to_string(s.files[torn].last_off + s.files[torn].last_len) + ")";
  }
  if (mode == PowerLossMode::Unrename) {
    d += "; undid";
    for (int k : {4, 5, 6, 7})
      d += " " + std::to_string(undone[k]) + " " + kPKindNames[k];
    d += " (" + std::to_string(skipped) + " could not be undone)";
  }
  if (s.unmodelled) d += "; " + std::to_string(s.unmodelled) + " copies skipped (size bound)";
  return d;
}

void pl_reset_locked(PowerState& s) {
  s.ops = 0;
  s.by_kind = {};
  s.files.clear();
  s.pending.clear();
  s.saved_bytes = 0;
  s.unmodelled = 0;
  s.inferred_creates = 0;
}

// Counts one mutating operation; at the chosen one, loses power before it runs. Returns false
// in count mode (nothing to track). Called with the lock held.
bool pl_count(PowerState& s, PKind kind, const std::string& path) {
  ++s.ops;
  ++s.by_kind[static_cast<int>(kind)];
  if (s.spec.at_op != 0 && s.ops == s.spec.at_op) {
    std::string d = "simulated power loss before I/O operation " + std::to_string(s.ops) + " (" +
                    kPKindNames[static_cast<int>(kind)] + " '" + path + "'): " + pl_apply(s);
    if (s.spec.exit) {
      d = "specstream: " + d + "\n";
      [[maybe_unused]] ssize_t w = ::write(2, d.data(), d.size());
      ::_exit(137);
    }
    s.last_description = d;
    pl_reset_locked(s);
    s.tracking = false;
    g_power_armed.store(false, std::memory_order_relaxed);
    return false;
  }
  return s.tracking;
}

void pl_write_counts() {
  PowerState& s = power();
  std::lock_guard lock(s.mutex);
  if (s.count_file.empty()) return;
  std::string text = "ops " + std::to_string(s.ops) + "\n";
  for (int k = 0; k < kPKinds; ++k)
    text += std::string(kPKindNames[k]) + " " + std::to_string(s.by_kind[k]) + "\n";
  pl_write_file(s.count_file, text);
}

bool pl_load_env() {
  const char* spec = std::getenv("SPECSTREAM_POWER_LOSS");
  if (!spec || !*spec) return false;
  const std::string text(spec);
  PowerState& s = power();
  if (text.rfind("count:", 0) == 0) {
    s.count_file = text.substr(6);
    s.spec = PowerLossSpec{};
    s.spec.mode = PowerLossMode::Count;
    s.tracking = false;
    std::atexit(pl_write_counts);
  } else {
    const size_t a = text.find(':'), b = a == std::string::npos ? a : text.find(':', a + 1);
    if (b == std::string::npos) return false;
    const std::string mode = text.substr(a + 1, b - a - 1);
    s.spec.at_op = std::strtoull(text.c_str(), nullptr, 10);
    s.spec.seed = std::strtoull(text.c_str() + b + 1, nullptr, 10);
    s.spec.mode = mode == "tear"       ? PowerLossMode::Tear
                  : mode == "unrename" ? PowerLossMode::Unrename
                                       : PowerLossMode::Drop;
    s.tracking = true;
  }
  g_power_armed.store(true, std::memory_order_relaxed);
  return true;
}

[[maybe_unused]] const bool g_power_env = pl_load_env();

// One mutating operation while armed: holds the model's lock from before the system call
// until after it (so no other thread's I/O lands between the bookkeeping and the call, nor
// after a loss), counts it, and updates the model once the call succeeded (done_*()).
// A failed call (an exception) leaves only harmless traces: copies of bytes it did not touch.
class PowerOp {
 public:
  PowerOp() = default;
  explicit operator bool() const { return lock_.owns_lock(); }

  void begin_write(int fd, size_t n, std::optional<uint64_t> offset, const std::string& path) {
    PowerState& s = start();
    const std::string norm = norm_path(path);
    if (!pl_count(s, PKind::Write, norm)) return;
    file_ = pl_file(s, fd, norm);
    if (!file_) return;
    struct stat st{};
    pl_stat(fd, norm, st);
    const uint64_t size = static_cast<uint64_t>(st.st_size);
    if (!offset) {
      const int fl = ::fcntl(fd, F_GETFL);
      const off_t at = (fl >= 0 && (fl & O_APPEND)) ? -1 : ::lseek(fd, 0, SEEK_CUR);
      offset = at < 0 ? size : static_cast<uint64_t>(at);
    }
    off_ = *offset;
    len_ = n;
    old_size_ = size;
    pl_save_undo(s, *file_, fd, norm, off_, off_ + n);
    if (off_ < size) old_ = pl_read(fd, norm, off_, std::min<uint64_t>(off_ + n, size) - off_);
  }
  void done_write() {
    if (!file_) return;
    file_->has_last = true;
    file_->last_off = off_;
    file_->last_len = len_;
    file_->last_old_size = old_size_;
    file_->last_old = std::move(old_);
    ++file_->unsynced_writes;
  }

  void begin_fsync(int fd, const std::string& path) {
    PowerState& s = start();
    const std::string norm = norm_path(path);
    if (!pl_count(s, PKind::Fsync, norm)) return;
    fd_ = fd;
    file_ = pl_file(s, fd, norm);
  }
  void done_fsync() {
    if (!file_) return;
    struct stat st{};
    if (::fstat(fd_, &st) != 0) return;
    PowerState& s = power();
    for (const auto& u : file_->undo) s.saved_bytes -= u.second.size();
    file_->undo.clear();
    file_->durable_size = static_cast<uint64_t>(st.st_size);
    file_->has_last = false;
    file_->last_old.clear();
    file_->unsynced_writes = 0;
  }

  void begin_truncate(int fd, uint64_t size, const std::string& path) {
    PowerState& s = start();
    const std::string norm = norm_path(path);
    if (!pl_count(s, PKind::Truncate, norm)) return;
    file_ = pl_file(s, fd, norm);
    if (!file_) return;
    struct stat st{};
    pl_stat(fd, norm, st);
    pl_save_undo(s, *file_, fd, norm, size, static_cast<uint64_t>(st.st_size));
  }
  void done_truncate() {
    if (!file_) return;
    file_->has_last = false;
    file_->last_old.clear();
  }

  void begin_dir_sync(const std::string& dir) {
    PowerState& s = start();
    norm_ = norm_path(dir);
    tracked_ = pl_count(s, PKind::DirSync, norm_);
  }
  void done_dir_sync() {
    if (!tracked_) return;
    auto& pending = power().pending;
    for (auto& op : pending) {
      if (op.from_dir == norm_) op.from_synced = true;
      if (op.to_dir == norm_) op.to_synced = true;
    }
    pending.erase(std::remove_if(pending.begin(), pending.end(),
                                 [](const PlDirOp& op) { return op.from_synced && op.to_synced; }),
                  pending.end());
  }

  // A file about to be created with O_CREAT | O_TRUNC.
  void begin_create(const std::string& path) {
    PowerState& s = start();
    norm_ = norm_path(path);
    if (!pl_count(s, PKind::Create, norm_)) return;
    tracked_ = true;
    struct stat st{};
    existed_ = ::stat(norm_.c_str(), &st) == 0;
    if (existed_) {
      file_ = pl_file(s, -1, norm_);
      if (file_) pl_save_undo(s, *file_, -1, norm_, 0, file_->durable_size);
    }
  }
  void done_create(int fd) {
    if (!tracked_) return;
    PowerState& s = power();
    if (existed_) {
      if (file_) {
        file_->has_last = false;
        file_->last_old.clear();
      }
      return;
    }
    struct stat st{};
    if (::fstat(fd, &st) != 0) return;
    PlFile f;
    f.dev = st.st_dev;
    f.ino = st.st_ino;
    s.files[norm_] = std::move(f);
    PlDirOp op;
    op.kind = PKind::Create;
    op.to = norm_;
    op.to_dir = parent_of(norm_);
    s.pending.push_back(std::move(op));
  }

  void begin_mkdir(const std::string& norm) {
    PowerState& s = start();
    norm_ = norm;
    tracked_ = pl_count(s, PKind::Mkdir, norm_);
  }
  void done_mkdir() {
    if (!tracked_) return;
    PlDirOp op;
    op.kind = PKind::Mkdir;
    op.to = norm_;
    op.to_dir = parent_of(norm_);
    power().pending.push_back(std::move(op));
  }

  void begin_rename(const std::string& from, const std::string& to) {
    PowerState& s = start();
    norm_ = norm_path(from);
    to_ = norm_path(to);
    if (!pl_count(s, PKind::Rename, norm_)) return;
    tracked_ = true;
    struct stat st{};
    if (::stat(to_.c_str(), &st) == 0 && S_ISREG(st.st_mode)) saved_ = pl_durable_content(s, to_);
  }
  void done_rename() {
    if (!tracked_) return;
    PowerState& s = power();
    // The records move with the file, or with every file under a renamed directory.
    s.files.erase(to_);
    std::vector<std::pair<std::string, PlFile>> moved;
    const std::string prefix = norm_ + "/";
    for (auto it = s.files.begin(); it != s.files.end();) {
      if (it->first == norm_ || it->first.rfind(prefix, 0) == 0) {
        moved.emplace_back(to_ + it->first.substr(norm_.size()), std::move(it->second));
        it = s.files.erase(it);
      } else {
        ++it;
      }
    }
    for (auto& [p, f] : moved) s.files[p] = std::move(f);
    PlDirOp op;
    op.kind = PKind::Rename;
    op.from = norm_;
    op.to = to_;
    op.from_dir = parent_of(norm_);
    op.to_dir = parent_of(to_);
    op.from_synced = false;
    op.saved = std::move(saved_);
    s.pending.push_back(std::move(op));
  }

  void begin_unlink(const std::string& path) {
    PowerState& s = start();
    norm_ = norm_path(path);
    if (!pl_count(s, PKind::Unlink, norm_)) return;
    tracked_ = true;
    saved_ = pl_durable_content(s, norm_);
  }
  void done_unlink() {
    if (!tracked_) return;
    PowerState& s = power();
    s.files.erase(norm_);
    PlDirOp op;
    op.kind = PKind::Unlink;
    op.to = norm_;
    op.to_dir = parent_of(norm_);
    op.saved = std::move(saved_);
    s.pending.push_back(std::move(op));
  }

 private:
  PowerState& start() {
    PowerState& s = power();
    lock_ = std::unique_lock<std::mutex>(s.mutex);
    return s;
  }
  std::unique_lock<std::mutex> lock_;
  PlFile* file_ = nullptr;
  int fd_ = -1;
  uint64_t off_ = 0, len_ = 0, old_size_ = 0;
  std::string old_, norm_, to_;
  std::optional<std::string> saved_;
  bool tracked_ = false, existed_ = false;
};

class FileSource final : public ByteSource {
 public:
  explicit FileSource(const std::string& path) : path_(path), fd_(open_for_read(path)) {
    struct stat st{};
    if (::fstat(fd_, &st) == 0 && S_ISREG(st.st_mode)) size_ = static_cast<uint64_t>(st.st_size);
  }
  ~FileSource() override {
    if (fd_ >= 0) ::close(fd_);
  }
  // Gives up the descriptor (the caller closes it); the source is not read from again.
  int release_fd() { return std::exchange(fd_, -1); }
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

// ---- direct I/O (DirectFileSource, DirectAppender) ------------------------------------------
// O_DIRECT transfers need buffers, offsets and lengths aligned to the device's logical block;
// 4 KiB covers every device here.
constexpr size_t kDirectAlign = 4096;

struct AlignedFree {
  void operator()(char* p) const { std::free(p); }
};
using AlignedBuffer = std::unique_ptr<char, AlignedFree>;

AlignedBuffer aligned_buffer(size_t bytes) {  // (bytes: a multiple of kDirectAlign)
  AlignedBuffer b(static_cast<char*>(std::aligned_alloc(kDirectAlign, bytes)));
  if (!b) throw std::bad_alloc();
  return b;
}

// -1 when the file cannot be opened with O_DIRECT (the caller goes through the page cache).
int open_direct(const std::string& path, int flags) {
  int fd;
  do {
    fd = ::open(path.c_str(), flags | O_CLOEXEC | O_DIRECT);
  } while (fd < 0 && errno == EINTR);
  return fd;
}

// A large regular file, read with O_DIRECT by a background thread one block ahead of the
// parser. Through the page cache, a cold 7.2 GB scan cost the parsing thread 10-12 s of system
// time (against 3 s when cached) and filled the page cache with bytes read once, evicting the
// job's own files; read straight from the device in 4 MiB blocks it is neither. Where the
// file system refuses O_DIRECT reads, and for an unaligned tail, the reads go through the
// page cache instead (the same bytes either way).
class DirectFileSource final : public ByteSource {
 public:
  static constexpr size_t kBlock = size_t(4) << 20;
  static constexpr size_t kAlign = kDirectAlign;

  // Null when the file cannot be opened for direct reads (then FileSource reads it).
  // `plain` gives up its descriptor to the new source (for the reads through the page cache).
  static std::unique_ptr<ByteSource> open(const std::string& path, FileSource& plain) {
    const int fd = open_direct(path, O_RDONLY);
    if (fd < 0) return nullptr;
    const uint64_t size = *plain.size();
    return std::unique_ptr<ByteSource>(new DirectFileSource(path, fd, plain.release_fd(), size));
  }

  ~DirectFileSource() override {
    {
      std::lock_guard lock(mutex_);
      stop_ = true;
    }
    changed_.notify_all();
    if (reader_.joinable()) reader_.join();
    ::close(direct_fd_);
    ::close(buffered_fd_);
  }

  size_t read(void* dst, size_t n) override {
    size_t got = 0;
    char* out = static_cast<char*>(dst);
    while (got < n) {
      if (pos_ == held_bytes_ && !next_block()) break;
      const size_t k = std::min(n - got, held_bytes_ - pos_);
      std::memcpy(out + got, blocks_[held_].data + pos_, k);
      pos_ += k;
      got += k;
    }
    return got;
  }
  const std::string& name() const override { return path_; }
  std::optional<uint64_t> size() const override { return size_; }

 private:
  struct Block {
    char* data = nullptr;
    size_t bytes = 0;
    bool full = false;  // filled by the reader, not yet handed back by the parser
    bool last = false;  // nothing follows (end of file, or the reader's error)
  };

  DirectFileSource(const std::string& path, int direct_fd, int buffered_fd, uint64_t size)
      : path_(path), direct_fd_(direct_fd), buffered_fd_(buffered_fd), size_(size) {
    memory_ = aligned_buffer(2 * kBlock);
    blocks_[0].data = memory_.get();
    blocks_[1].data = memory_.get() + kBlock;
    reader_ = std::thread([this] { read_ahead(); });
  }

  // Hands the block being read back to the reader and waits for the next one; false at the
  // end of the file. The reader's error surfaces after the bytes it read before it.
  bool next_block() {
    std::unique_lock lock(mutex_);
    if (held_ >= 0) {
      Block& done = blocks_[held_];
      ended_ = done.last;
      done.full = false;
      held_ = -1;
      held_bytes_ = pos_ = 0;
      changed_.notify_all();
    }
    while (!ended_) {
      Block& b = blocks_[next_];
      changed_.wait(lock, [&] { return b.full; });
      held_ = next_;
      next_ ^= 1;
      held_bytes_ = b.bytes;
      pos_ = 0;
      if (held_bytes_ > 0) return true;
      // Only the last block can be empty (the end fell on a block boundary, or an error).
      b.full = false;
      held_ = -1;
      ended_ = true;
      changed_.notify_all();
    }
    if (error_) std::rethrow_exception(std::exchange(error_, nullptr));
    return false;
  }

  void read_ahead() {
    uint64_t offset = 0;
    bool direct = true;
    for (int k = 0;; k ^= 1) {
      Block& b = blocks_[k];
      {
        std::unique_lock lock(mutex_);
        changed_.wait(lock, [&] { return stop_ || !b.full; });
        if (stop_) return;
      }
      size_t filled = 0;
      bool end = false;
      std::exception_ptr error;
      try {
        while (filled < kBlock) {
          size_t len = kBlock - filled;
          if (!transfer_size(Op::Read, len, "read", path_)) continue;
          ssize_t r;
          if (direct) {
            len = std::max(kAlign, len / kAlign * kAlign);
            r = ::pread(direct_fd_, b.data + filled, len, off_t(offset));
            if (r < 0 && errno == EINVAL) {
              direct = false;  // the file system takes no direct reads here
              continue;
            }
          } else {
            r = ::pread(buffered_fd_, b.data + filled, len, off_t(offset));
          }
          if (r < 0) {
            if (errno == EINTR) continue;
            throw IoError("read", path_, errno);
          }
          if (r == 0) {
            end = true;
            break;
          }
          filled += size_t(r);
          offset += uint64_t(r);
          if (size_t(r) % kAlign != 0) direct = false;  // unaligned from here on
        }
      } catch (...) {
        error = std::current_exception();
        end = true;
      }
      {
        std::lock_guard lock(mutex_);
        b.bytes = filled;
        b.last = end;
        b.full = true;
        if (error) error_ = error;
      }
      changed_.notify_all();
      if (end) return;
    }
  }

  std::string path_;
  int direct_fd_, buffered_fd_;
  std::optional<uint64_t> size_;
  AlignedBuffer memory_;
  std::array<Block, 2> blocks_;
  std::mutex mutex_;
  std::condition_variable changed_;
  bool stop_ = false;
  std::exception_ptr error_;
  // The parser's side (its thread only, apart from the handshake in next_block).
  int held_ = -1;  // the block being read from
  int next_ = 0;   // the block that comes next
  size_t held_bytes_ = 0, pos_ = 0;
  bool ended_ = false;
  std::thread reader_;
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

void arm_power_loss(const PowerLossSpec& spec) {
  PowerState& s = power();
  std::lock_guard lock(s.mutex);
  pl_reset_locked(s);
  s.spec = spec;
  s.count_file.clear();
  s.tracking = spec.mode != PowerLossMode::Count;
  s.last_description.clear();
  g_power_armed.store(true, std::memory_order_relaxed);
}

void disarm_power_loss() {
  PowerState& s = power();
  std::lock_guard lock(s.mutex);
  pl_reset_locked(s);
  s.spec = PowerLossSpec{};
  s.tracking = false;
  g_power_armed.store(false, std::memory_order_relaxed);
}

uint64_t power_loss_ops() {
  PowerState& s = power();
  std::lock_guard lock(s.mutex);
  return s.ops;
}

std::string power_loss_now() {
  PowerState& s = power();
  std::lock_guard lock(s.mutex);
  std::string d = "simulated power loss now: " + pl_apply(s);
  s.last_description = d;
  pl_reset_locked(s);
  s.tracking = false;
  g_power_armed.store(false, std::memory_order_relaxed);
  return d;
}

std::string last_power_loss() {
  PowerState& s = power();
  std::lock_guard lock(s.mutex);
  return s.last_description;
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

int open_for_write(const std::string& path, int flags, unsigned mode) {
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] {
    // A create (or a truncation of what was there) is a directory or content change the
    // model must see; reopening an existing file to append is neither.
    struct stat st{};
    if ((flags & O_TRUNC) || ::stat(path.c_str(), &st) != 0) pl.emplace().begin_create(path);
  }
  int fd;
  do {
    fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_CLOEXEC | flags, static_cast<mode_t>(mode));
  } while (fd < 0 && errno == EINTR);
  if (fd < 0) throw IoError("create", path, errno);
  if (pl) pl->done_create(fd);
  return fd;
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
  for (;;) {
    size_t len = n;
    if (!transfer_size(Op::Read, len, "read", path)) continue;
    ssize_t r = ::read(fd, dst, len);
    if (r >= 0) return static_cast<size_t>(r);
    if (errno != EINTR) throw IoError("read", path, errno);
  }
}

void write_all(int fd, const void* src, size_t n, const std::string& path) {
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_write(fd, n, std::nullopt, path);
  const char* p = static_cast<const char*>(src);
  while (n > 0) {
    size_t len = n;
    if (!transfer_size(Op::Write, len, "write", path)) continue;
    ssize_t w = ::write(fd, p, len);
    if (w < 0) {
      if (errno == EINTR) continue;
      throw IoError("write", path, errno);
    }
    if (w == 0) throw IoError("write", path, ENOSPC);
    p += w;
    n -= static_cast<size_t>(w);
  }
  if (pl) pl->done_write();
}

void start_writeback(int fd, uint64_t offset, uint64_t n) {
  if (n == 0) return;
  (void)::sync_file_range(fd, static_cast<off_t>(offset), static_cast<off_t>(n),
                          SYNC_FILE_RANGE_WRITE);
}

void pwrite_all(int fd, const void* src, size_t n, uint64_t offset, const std::string& path) {
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_write(fd, n, offset, path);
  const char* p = static_cast<const char*>(src);
  while (n > 0) {
    size_t len = n;
    if (!transfer_size(Op::Write, len, "write", path)) continue;
    ssize_t w = ::pwrite(fd, p, len, static_cast<off_t>(offset));
    if (w < 0) {
      if (errno == EINTR) continue;
      throw IoError("write", path, errno);
    }
    if (w == 0) throw IoError("write", path, ENOSPC);
    p += w;
    n -= static_cast<size_t>(w);
    offset += static_cast<uint64_t>(w);
  }
  if (pl) pl->done_write();
}

void pread_all(int fd, void* dst, size_t n, uint64_t offset, const std::string& path) {
  char* p = static_cast<char*>(dst);
  while (n > 0) {
    size_t len = n;
    if (!transfer_size(Op::Read, len, "read", path)) continue;
    ssize_t r = ::pread(fd, p, len, static_cast<off_t>(offset));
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
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_fsync(fd, path);
  if (int e = fault_check(Op::Fsync)) throw IoError("fsync", path, e);
  if (::fsync(fd) != 0) throw IoError("fsync", path, errno);
  if (pl) pl->done_fsync();
}

void truncate_fd(int fd, uint64_t size, const std::string& path) {
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_truncate(fd, size, path);
  if (int e = fault_check(Op::Truncate)) throw IoError("truncate", path, e);
  int rc;
  do {
    rc = ::ftruncate(fd, static_cast<off_t>(size));
  } while (rc != 0 && errno == EINTR);
  if (rc != 0) throw IoError("truncate", path, errno);
  if (pl) pl->done_truncate();
}

void fsync_dir(const std::string& dir) {
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_dir_sync(dir);
  int fd = ::open(dir.empty() ? "." : dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) throw IoError("open directory", dir, errno);
  int rc = ::fsync(fd);
  int e = errno;
  ::close(fd);
  if (rc != 0 && e != EINVAL) throw IoError("fsync directory", dir, e);
  if (pl) pl->done_dir_sync();
}

void rename_file(const std::string& from, const std::string& to) {
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_rename(from, to);
  if (int e = fault_check(Op::Rename)) throw IoError("rename to '" + to + "'", from, e);
  if (::rename(from.c_str(), to.c_str()) != 0)
    throw IoError("rename to '" + to + "'", from, errno);
  if (pl) pl->done_rename();
}

uint64_t file_size(const std::string& path) {
  struct stat st{};
  if (::stat(path.c_str(), &st) != 0) throw IoError("stat", path, errno);
  return static_cast<uint64_t>(st.st_size);
}

void make_dirs(const std::string& dir) {
  // A new directory's name lives in its parent: until the parent is fsynced, a power loss may
  // take the directory, and everything later made durable inside it, away. So each directory
  // created here is followed by an fsync of its parent (a directory that exists costs one stat).
  std::vector<std::string> missing;
  std::string p = dir.empty() ? "." : dir;
  while (p.size() > 1 && p.back() == '/') p.pop_back();
  for (;;) {
    struct stat st{};
    if (::stat(p.c_str(), &st) == 0) {
      if (!S_ISDIR(st.st_mode)) throw IoError("create directory", dir, ENOTDIR);
      break;
    }
    if (errno != ENOENT) throw IoError("create directory", dir, errno);
    missing.push_back(p);
    std::string up = parent_of(p);
    while (up.size() > 1 && up.back() == '/') up.pop_back();
    p.swap(up);
  }
  for (auto it = missing.rbegin(); it != missing.rend(); ++it) {
    {
      std::optional<PowerOp> pl;
      if (power_armed()) [[unlikely]] pl.emplace().begin_mkdir(norm_path(*it));
      if (::mkdir(it->c_str(), 0777) != 0) {
        if (errno != EEXIST) throw IoError("create directory", *it, errno);
        continue;  // made meanwhile by another process or thread: its creator syncs it
      }
      if (pl) pl->done_mkdir();
    }
    fsync_dir(parent_of(*it));
  }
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

// ---- direct appends -------------------------------------------------------------------------
// An AtomicFile's whole 4 KiB blocks, written with O_DIRECT by a background thread while the
// caller fills the other of two buffers. Through the page cache, every page written is memory
// the kernel takes and fills first: on the benchmark machine `dd` of 7.1 GB spent 7.0 s in the
// kernel that way and 0.6 s with O_DIRECT, and the 200 M re-filter's system time went from
// 15-17 s to 8-9 s with this. The caller does not wait for the device either way.
class DirectAppender {
 public:
  static constexpr size_t kAlign = kDirectAlign;

  // Null when `path` cannot be opened for direct writes (then the page cache takes them).
  static std::unique_ptr<DirectAppender> open(const std::string& path, int buffered_fd,
                                              size_t buffer_bytes) {
    const int fd = open_direct(path, O_WRONLY);
    if (fd < 0) return nullptr;
    const size_t cap = std::max<size_t>(64u << 10, (buffer_bytes + kAlign - 1) / kAlign * kAlign);
    return std::unique_ptr<DirectAppender>(new DirectAppender(path, fd, buffered_fd, cap));
  }

  ~DirectAppender() {
    {
      std::lock_guard lock(mutex_);
      stop_ = true;
    }
    changed_.notify_all();
    if (thread_.joinable()) thread_.join();  // after the write in flight, if any
    ::close(direct_fd_);
  }

  char* buffer() const { return buffers_[current_]; }  // the one the caller fills
  size_t capacity() const { return capacity_; }

  // Hands [buffer(), buffer() + n) (n a multiple of kAlign) to the thread, to be written at
  // `offset` (a multiple of kAlign); returns the buffer to fill next, once the write before is
  // done. A failed write's error is thrown here and by every later call.
  char* submit(size_t n, uint64_t offset) {
    std::unique_lock lock(mutex_);
    changed_.wait(lock, [&] { return !pending_; });
    if (error_) std::rethrow_exception(error_);
    job_ = buffers_[current_];
    job_bytes_ = n;
    job_offset_ = offset;
    pending_ = true;
    current_ ^= 1;
    lock.unlock();
    changed_.notify_all();
    return buffers_[current_];
  }

  // Waits until every byte handed over is written.
  void wait() {
    std::unique_lock lock(mutex_);
    changed_.wait(lock, [&] { return !pending_; });
    if (error_) std::rethrow_exception(error_);
  }

 private:
  DirectAppender(const std::string& path, int direct_fd, int buffered_fd, size_t capacity)
      : path_(path), direct_fd_(direct_fd), buffered_fd_(buffered_fd), capacity_(capacity) {
    try {
      memory_ = aligned_buffer(2 * capacity);
    } catch (...) {
      ::close(direct_fd_);
      throw;
    }
    buffers_[0] = memory_.get();
    buffers_[1] = memory_.get() + capacity;
    thread_ = std::thread([this] { run(); });
  }

  void run() {
    for (;;) {
      std::unique_lock lock(mutex_);
      changed_.wait(lock, [&] { return stop_ || pending_; });
      if (!pending_) return;
      lock.unlock();
      std::exception_ptr error;
      try {
        write_block(job_, job_bytes_, job_offset_);
      } catch (...) {
        error = std::current_exception();
      }
      lock.lock();
      if (error && !error_) error_ = error;
      pending_ = false;
      lock.unlock();
      changed_.notify_all();
    }
  }

  // pwrite_all's loop, through the direct descriptor while the transfer stays aligned (an
  // injected short transfer may leave it unaligned: the rest of the block then goes through
  // the page cache, as does everything once the file system refuses a direct write).
  void write_block(const char* p, size_t n, uint64_t offset) {
    std::optional<PowerOp> pl;
    if (power_armed()) [[unlikely]]
      pl.emplace().begin_write(buffered_fd_, n, offset, path_);
    while (n > 0) {
      size_t len = n;
      if (!transfer_size(Op::Write, len, "write", path_)) continue;
      const bool aligned = offset % kAlign == 0 && reinterpret_cast<uintptr_t>(p) % kAlign == 0;
      ssize_t w;
      if (direct_ && aligned && len >= kAlign) {
        w = ::pwrite(direct_fd_, p, len / kAlign * kAlign, static_cast<off_t>(offset));
        if (w < 0 && errno == EINVAL) {
          direct_ = false;  // the file system takes no direct writes here
          continue;
        }
      } else {
        w = ::pwrite(buffered_fd_, p, len, static_cast<off_t>(offset));
      }
      if (w < 0) {
        if (errno == EINTR) continue;
        throw IoError("write", path_, errno);
      }
      if (w == 0) throw IoError("write", path_, ENOSPC);
      p += w;
      n -= static_cast<size_t>(w);
      offset += static_cast<uint64_t>(w);
    }
    if (pl) pl->done_write();
  }

  std::string path_;
  int direct_fd_, buffered_fd_;  // the second is the AtomicFile's
  size_t capacity_;
  AlignedBuffer memory_;
  std::array<char*, 2> buffers_{};
  int current_ = 0;  // the caller's side
  std::mutex mutex_;
  std::condition_variable changed_;
  bool pending_ = false, stop_ = false;
  const char* job_ = nullptr;
  size_t job_bytes_ = 0;
  uint64_t job_offset_ = 0;
  std::exception_ptr error_;
  bool direct_ = true;  // the thread's
  std::thread thread_;
};

// ---- atomic file ---------------------------------------------------------------------------
AtomicFile::AtomicFile(std::string final_path, size_t buffer_bytes, std::string temp_path)
    : final_path_(std::move(final_path)), temp_path_(std::move(temp_path)), buffer_(buffer_bytes) {
  if (temp_path_.empty()) temp_path_ = final_path_ + ".tmp." + std::to_string(::getpid());
  std::optional<PowerOp> pl;
  if (power_armed()) [[unlikely]] pl.emplace().begin_create(temp_path_);
  if (int e = fault_check(Op::Open)) throw IoError("create", temp_path_, e);
  // Read-write: a checkpoint after a pwrite() may re-read the file to re-hash it.
  do {
    fd_ = ::open(temp_path_.c_str(), O_RDWR | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  } while (fd_ < 0 && errno == EINTR);
  if (fd_ < 0) throw IoError("create", temp_path_, errno);
  if (pl) pl->done_create(fd_);
  durable_.hash = hash_.digest();
}

AtomicFile::~AtomicFile() {
  direct_.reset();  // before its descriptor closes: it may still be writing
  if (fd_ >= 0) ::close(fd_);
  if (!committed_ && !abandoned_) {
    std::optional<PowerOp> pl;
    if (power_armed()) [[unlikely]] pl.emplace().begin_unlink(temp_path_);
    if (::unlink(temp_path_.c_str()) == 0 && pl) pl->done_unlink();
  }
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
  direct_.reset();
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

void AtomicFile::flush() {
  if (direct_) return drain_direct(true);
  if (buffered_ == 0) return;
  write_all(fd_, buffer_.data(), buffered_, temp_path_);
  start_writeback(fd_, size_ - buffered_, buffered_);
  buffered_ = 0;
}

void AtomicFile::allow_direct_io() {
  allow_direct_ = true;
  if (size_ >= kDirectWriteMinBytes && fd_ >= 0 && !committed_ && !abandoned_) start_direct();
}

void AtomicFile::start_direct() {
  allow_direct_ = false;  // one attempt
  flush();                // the file holds [0, size_)
  direct_ = DirectAppender::open(temp_path_, fd_, buffer_.size());
  if (!direct_) return;
  // The buffer starts at a block boundary: the partial block before size_ is read back into it.
  base_ = size_ / DirectAppender::kAlign * DirectAppender::kAlign;
  direct_buffer_ = direct_->buffer();
  buffered_ = static_cast<size_t>(size_ - base_);
  if (buffered_ > 0) pread_all(fd_, direct_buffer_, buffered_, base_, temp_path_);
}

void AtomicFile::append_direct(const char* p, size_t n) {
  const size_t cap = direct_->capacity();
  while (n > 0) {
    const size_t k = std::min(n, cap - buffered_);
    std::memcpy(direct_buffer_ + buffered_, p, k);
    buffered_ += k;
    p += k;
    n -= k;
    if (buffered_ == cap) drain_direct(false);
  }
}

void AtomicFile::drain_direct(bool all) {
  const size_t whole = buffered_ / DirectAppender::kAlign * DirectAppender::kAlign;
  if (whole > 0) {
    char* next = direct_->submit(whole, base_);
    const size_t rest = buffered_ - whole;
    if (rest > 0) std::memcpy(next, direct_buffer_ + whole, rest);
    direct_buffer_ = next;
    base_ += whole;
    buffered_ = rest;
  }
  if (!all) return;
  direct_->wait();
  // The tail stays in the buffer: the direct write of its block rewrites it, whole.
  if (buffered_ > 0) pwrite_all(fd_, direct_buffer_, buffered_, base_, temp_path_);
}

void AtomicFile::write(const void* data, size_t n) {
  const char* p = static_cast<const char*>(data);
  if (allow_direct_ && size_ + n >= kDirectWriteMinBytes) start_direct();
  if (direct_) {
    append_direct(p, n);
  } else if (n >= buffer_.size()) {
    flush();
    write_all(fd_, p, n, temp_path_);
    start_writeback(fd_, size_, n);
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
  if (direct_) {
    if (offset + n > size_) {
      direct_.reset();  // the file holds every byte: appends go through the page cache again
      buffered_ = 0;
    } else if (offset + n > base_) {
      // The pending block holds these bytes too (the header of a small file, say).
      const uint64_t from = std::max(offset, base_);
      std::memcpy(direct_buffer_ + (from - base_), static_cast<const char*>(data) + (from - offset),
                  static_cast<size_t>(offset + n - from));
    }
  }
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
  direct_.reset();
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
  auto plain = std::make_unique<FileSource>(path);
  if (plain->size() && *plain->size() >= kDirectReadMinBytes)
    if (auto direct = DirectFileSource::open(path, *plain)) return direct;
  return plain;
}

std::unique_ptr<ByteSource> memory_source(const void* data, size_t n, std::string name) {
  return std::make_unique<MemorySource>(data, n, std::move(name));
}

}  // namespace specstream::fileio
