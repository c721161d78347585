#include "specstream/pipeline/job.hpp"

#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cinttypes>
#include <cstring>
#include <filesystem>
#include <sstream>

#include "specstream/core/bytes.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/store/store.hpp"

namespace specstream::pipeline {
namespace fs = std::filesystem;
namespace {

uint64_t sample_hash(const std::string& path, uint64_t size) {
  constexpr uint64_t kEdge = 1ull << 20, kBlock = 64ull << 10, kBlocks = 62;
  const int fd = fileio::open_for_read(path);
  std::vector<char> buf;
  uint64_t h = 0;
  auto take = [&](uint64_t off, uint64_t n) {
    if (off >= size) return;
    n = std::min(n, size - off);
    buf.resize(n);
    fileio::pread_all(fd, buf.data(), n, off, path);
    h = xxh64(buf.data(), n, h ^ off);
  };
  try {
    if (size <= 2 * kEdge + kBlocks * kBlock) {
      take(0, size);  // small file: the whole content
    } else {
      take(0, kEdge);
      for (uint64_t i = 1; i <= kBlocks; ++i) take(size / (kBlocks + 1) * i, kBlock);
      take(size - kEdge, kEdge);
    }
  } catch (...) {
    fileio::close_fd(fd);
    throw;
  }
  fileio::close_fd(fd);
  return h;
}

std::string line_of(const JournalEntry& e) {
  char buf[96];
  std::string unit = e.unit == kPhaseDone ? "done" : std::to_string(e.unit);
  std::string body = e.phase + " " + unit + " " + (e.file.empty() ? "-" : e.file) + " " +
                     std::to_string(e.bytes) + " ";
  std::snprintf(buf, sizeof buf, "%016" PRIx64, e.hash);
  body += buf;
  std::snprintf(buf, sizeof buf, " %016" PRIx64 "\n", xxh64(body.data(), body.size(), 0x4a4f42));
  return body + buf;
}

// Parses one journal line (without its newline); false if it is malformed or its checksum fails.
bool parse_line(const std::string& line, JournalEntry& e) {
  const size_t last = line.rfind(' ');
  if (last == std::string::npos || line.size() - last != 17) return false;
  const std::string body = line.substr(0, last);
  char* end = nullptr;
  const uint64_t sum = std::strtoull(line.c_str() + last + 1, &end, 16);
  if (end != line.c_str() + line.size()) return false;
  if (sum != xxh64(body.data(), body.size(), 0x4a4f42)) return false;
  std::istringstream in(body);
  std::string unit, file, hash;
  if (!(in >> e.phase >> unit >> file >> e.bytes >> hash)) return false;
  e.unit = unit == "done" ? kPhaseDone : std::strtoull(unit.c_str(), nullptr, 10);
  e.file = file == "-" ? "" : file;
  e.hash = std::strtoull(hash.c_str(), nullptr, 16);
  return true;
}

}  // namespace

nlohmann::ordered_json InputFingerprint::to_json() const {
  nlohmann::ordered_json j;
  j["path"] = path;
  j["kind"] = kind;
  j["size"] = size;
  j["mtime_ns"] = mtime_ns;
  j["hash"] = bytes::hex(hash);
  return j;
}

InputFingerprint fingerprint_input(const std::string& path) {
  InputFingerprint f;
  std::error_code ec;
  f.path = fs::absolute(path, ec).lexically_normal().string();
  if (store::is_store(path)) {
    f.kind = "store";
    const std::string manifest = (fs::path(path) / store::kManifestName).string();
    const std::string body = fileio::read_file(manifest);
    f.size = fileio::file_size((fs::path(path) / store::kPointsName).string());
    f.hash = xxh64(body.data(), body.size(), 0);
    struct stat st;
    if (::stat(manifest.c_str(), &st) == 0)
      f.mtime_ns = int64_t(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec;
    return f;
  }
  struct stat st;
  if (::stat(path.c_str(), &st) != 0) throw IoError("stat", path, errno);
  f.kind = "file";
  f.size = static_cast<uint64_t>(st.st_size);
  f.mtime_ns = int64_t(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec;
  f.hash = sample_hash(path, f.size);
  return f;
}

std::vector<std::string> job_differences(const nlohmann::json& recorded,
                                         const nlohmann::json& wanted) {
  std::vector<std::string> out;
  // Flatten both into "a.b.c" -> value and compare key by key.
  std::vector<std::pair<std::string, std::string>> a, b;
  std::function<void(const nlohmann::json&, const std::string&,
                     std::vector<std::pair<std::string, std::string>>&)>
      flat = [&](const nlohmann::json& j, const std::string& prefix, auto& dst) {
        if (j.is_object()) {
          for (auto it = j.begin(); it != j.end(); ++it)
            flat(it.value(), prefix.empty() ? it.key() : prefix + "." + it.key(), dst);
        } else {
          dst.emplace_back(prefix, j.dump());
        }
      };
  flat(recorded, "", a);
  flat(wanted, "", b);
  auto find = [](const auto& v, const std::string& k) -> const std::string* {
    for (const auto& [key, val] : v)
      if (key == k) return &val;
    return nullptr;
  };
  for (const auto& [k, v] : b) {
    const std::string* old = find(a, k);
    if (!old)
      out.push_back(k + ": not in the job, " + v + " now");
    else if (*old != v)
      out.push_back(k + ": " + *old + " in the job, " + v + " now");
  }
  for (const auto& [k, v] : a)
    if (!find(b, k)) out.push_back(k + ": " + v + " in the job, not given now");
  return out;
}

// ---- lock --------------------------------------------------------------------------------
JobLock::JobLock(const std::string& job_dir) {
  const std::string path = (fs::path(job_dir) / "lock").string();
  fd_ = ::open(path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
  if (fd_ < 0) throw IoError("open", path, errno);
  if (::flock(fd_, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    char buf[32] = {0};
    ssize_t n = ::pread(fd_, buf, sizeof buf - 1, 0);
    ::close(fd_);
    fd_ = -1;
    if (err == EWOULDBLOCK) {
      std::string pid = n > 0 ? std::string(buf, size_t(n)) : "unknown";
      while (!pid.empty() && (pid.back() == '\n' || pid.back() == ' ')) pid.pop_back();
      throw Error("job directory " + job_dir + " is in use by another specstream process (pid " +
                  pid + ")");
    }
    throw IoError("flock", path, err);
  }
  const std::string pid = std::to_string(::getpid()) + "\n";
  if (::ftruncate(fd_, 0) == 0) {
    [[maybe_unused]] ssize_t w = ::pwrite(fd_, pid.data(), pid.size(), 0);
  }
}

JobLock::~JobLock() {
  if (fd_ >= 0) ::close(fd_);  // closing releases the flock
}

// ---- journal -----------------------------------------------------------------------------
void Journal::parse(const std::string& text) {
  uint64_t good = 0;
  size_t pos = 0;
  while (pos < text.size()) {
    const size_t nl = text.find('\n', pos);
    if (nl == std::string::npos) break;  // torn last line
    JournalEntry e;
    if (!parse_line(text.substr(pos, nl - pos), e)) break;
    entries_.push_back(std::move(e));
    pos = nl + 1;
    good = pos;
  }
  for (size_t i = good; i < text.size(); ++i)
    if (text[i] == '\n') ++dropped_;
  if (good < text.size() && dropped_ == 0) dropped_ = 1;
  read_bytes_ = text.size();
  good_bytes_ = good;
}

Journal::Journal(std::string job_dir, ReadOnly) : dir_(std::move(job_dir)), read_only_(true) {
  path_ = (fs::path(dir_) / "journal.log").string();
  if (fs::exists(path_)) parse(fileio::read_file(path_));
}

void Journal::check_writable() const {
  if (read_only_ || fd_ < 0) throw Error(path_ + ": the journal was opened read-only");
}

Journal::Journal(std::string job_dir) : dir_(std::move(job_dir)) {
  path_ = (fs::path(dir_) / "journal.log").string();
  fileio::make_dirs((fs::path(dir_) / "ckpt").string());
  std::string text;
  if (fs::exists(path_)) text = fileio::read_file(path_);
  parse(text);
  const uint64_t good = good_bytes_;
  const bool created = !fs::exists(path_);
  fd_ = fileio::open_for_write(path_, 0, 0644);
  // A new journal's name must be durable before any line in it counts: without this the
  // name became durable only with the next rename in the job directory (the end of the
  // import), and a power loss before that lost the journal and the work it recorded.
  if (created) fileio::fsync_dir(dir_);
  if (good < text.size()) {
    // Cut the damaged tail so new lines follow the last good one.
    if (::ftruncate(fd_, static_cast<off_t>(good)) != 0) throw IoError("truncate", path_, errno);
    fileio::fsync_fd(fd_, path_);
  }
  if (::lseek(fd_, static_cast<off_t>(good), SEEK_SET) < 0) throw IoError("seek", path_, errno);
}

Journal::~Journal() {
  if (fd_ >= 0) ::close(fd_);
}

bool Journal::phase_done(const std::string& phase) const {
  for (const auto& e : entries_)
    if (e.phase == phase && e.unit == kPhaseDone) return true;
  return false;
}

std::vector<JournalEntry> Journal::units(const std::string& phase) const {
  std::vector<JournalEntry> out;
  for (const auto& e : entries_)
    if (e.phase == phase && e.unit != kPhaseDone) out.push_back(e);
  return out;
}

std::optional<std::string> Journal::load(const JournalEntry& e) const {
  if (e.file.empty()) return std::string();
  const std::string path = (fs::path(dir_) / e.file).string();
  std::error_code ec;
  if (!fs::is_regular_file(path, ec)) return std::nullopt;
  std::string blob;
  try {
    blob = fileio::read_file(path);
  } catch (const IoError&) {
    return std::nullopt;
  }
  if (blob.size() != e.bytes || xxh64(blob.data(), blob.size(), 0) != e.hash) return std::nullopt;
  return blob;
}

std::optional<Journal::Loaded> Journal::latest(const std::string& phase) const {
  auto list = units(phase);
  Loaded l;
  for (auto it = list.rbegin(); it != list.rend(); ++it) {
    if (auto blob = load(*it)) {
      l.entry = *it;
      l.blob = std::move(*blob);
      return l;
    }
    ++l.skipped_damaged;
  }
  return std::nullopt;
}

void Journal::append_line(const JournalEntry& e) {
  check_writable();
  const std::string line = line_of(e);
  fileio::write_all(fd_, line.data(), line.size(), path_);
  fileio::fsync_fd(fd_, path_);
  entries_.push_back(e);
}

void Journal::record(const std::string& phase, uint64_t unit, const std::string& blob, int keep) {
  check_writable();
  JournalEntry e;
  e.phase = phase;
  e.unit = unit;
  char name[64];
  std::snprintf(name, sizeof name, "ckpt/%s-%06" PRIu64 ".bin", phase.c_str(), unit);
  e.file = name;
  e.bytes = blob.size();
  e.hash = xxh64(blob.data(), blob.size(), 0);
  {
    fileio::AtomicFile f((fs::path(dir_) / e.file).string());
    f.write(blob.data(), blob.size());
    f.commit();
  }
  append_line(e);
  // Older checkpoints of the phase are only a fallback for a damaged newer one.
  auto list = units(phase);
  if (keep > 0 && list.size() > size_t(keep))
    for (size_t i = 0; i + keep < list.size(); ++i) {
      std::error_code ec;
      fs::remove(fs::path(dir_) / list[i].file, ec);
    }
}

void Journal::record_done(const std::string& phase, const std::string& blob) {
  check_writable();
  JournalEntry e;
  e.phase = phase;
  e.unit = kPhaseDone;
  if (!blob.empty()) {
    e.file = "ckpt/" + phase + "-done.bin";
    e.bytes = blob.size();
    e.hash = xxh64(blob.data(), blob.size(), 0);
    fileio::AtomicFile f((fs::path(dir_) / e.file).string());
    f.write(blob.data(), blob.size());
    f.commit();
  }
  append_line(e);
  // The phase's unit checkpoints are no longer needed.
  for (const auto& u : units(phase)) {
    std::error_code ec;
    fs::remove(fs::path(dir_) / u.file, ec);
  }
}

void Journal::reset_from(const std::string& phase, const std::vector<std::string>& order) {
  check_writable();
  auto at = std::find(order.begin(), order.end(), phase);
  std::vector<std::string> dropped(at, order.end());
  std::vector<JournalEntry> keep;
  for (const auto& e : entries_)
    if (std::find(dropped.begin(), dropped.end(), e.phase) == dropped.end()) keep.push_back(e);
  std::string text;
  for (const auto& e : keep) text += line_of(e);
  ::close(fd_);
  fd_ = -1;
  {
    fileio::AtomicFile f(path_);
    f.write(text.data(), text.size());
    f.commit();
  }
  fd_ = ::open(path_.c_str(), O_WRONLY | O_APPEND | O_CLOEXEC);
  if (fd_ < 0) throw IoError("open", path_, errno);
  entries_ = std::move(keep);
}

}  // namespace specstream::pipeline
