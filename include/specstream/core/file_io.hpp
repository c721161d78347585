// The one small I/O interface every module uses for files.
//
// All reads and writes of persistent files go through here so that (a) short writes and EINTR
// are handled in one place, (b) errors become IoError naming the operation and the path, and
// (c) tests can make the Nth operation of a kind fail (fault injection) to exercise every error
// path: disk full on the 3rd write, EIO on the first fsync, a failed rename, ...
//
// Outputs appear atomically: AtomicFile writes "<final>.tmp.<pid>", and commit() fsyncs it,
// renames it to its final name and fsyncs the directory. A destroyed, uncommitted AtomicFile
// removes its temporary, so no half-written file is ever left under a final name.
//
// Resumable outputs: a job passes a fixed temporary name, calls checkpoint() at each unit
// boundary (flush + fsync; returns the durable length it journals), and after a kill a new
// process calls AtomicFile::reopen(final, temp, durable) to cut off whatever the killed
// process wrote after its last checkpoint and append from there.
//
// Damage while stopped: a text/PLY body has no checksums of its own, so AtomicFile keeps a
// streaming xxHash64 of every byte appended (O(bytes written), no re-reading) and checkpoint()
// records it beside the durable length (durable()). reopen() given that hash re-reads the
// durable prefix once and refuses a temporary that changed since the checkpoint, so a bit
// flipped in it while the job was stopped is a FormatError naming the file, never a silently
// wrong output. pwrite() into bytes already hashed (header patching) invalidates the streaming
// hash: the next checkpoint() re-hashes the file if it is at most kRehashLimit bytes, else it
// records no hash and a resume skips the check. No writer of this project patches before a
// checkpoint: the PLY writer without a known count patches its header in commit() only, the
// LAS writer writes its file only in commit(), the text writers never patch; the store and
// patch-record writers resume without the hash (their chunks and records carry checksums).
#pragma once

#include <cerrno>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <optional>
#include <string>
#include <vector>

namespace specstream::fileio {

// ---- fault injection -------------------------------------------------------------------
enum class Op { Open, Read, Write, Fsync, Rename, Truncate };

// Arm a fault: the nth call (1-based, counted from now) of `op` fails with `err`; if
// `persistent`, every later call fails too. Also armed from the environment variable
// SPECSTREAM_FAULT="write:3:ENOSPC[:persistent]" (op names: open read write fsync rename
// truncate;
// errno names ENOSPC EIO EDQUOT EACCES, or a number) so end-to-end tests can arm a child.
// Two faults are transient, as the kernel's are, and a correct caller never sees them: EINTR
// (the read or write is interrupted before moving a byte, and retried; always one-shot) and
// kShortTransfer, "short" in the environment (the read or write moves only half the bytes
// asked, at least one; with `persistent`, every later one too). Only read and write take them.
// SPECSTREAM_FAULT_COUNTS=FILE writes the number of calls of each op to FILE at exit.
constexpr int kShortTransfer = -2;
void arm_fault(Op op, uint64_t nth, int err = EIO, bool persistent = false);
void disarm_faults();
// Number of calls of `op` seen since the last arm/disarm (lets tests enumerate sites).
uint64_t op_count(Op op);

// ---- simulated power loss (test only) ----------------------------------------------------
// A SIGKILL loses nothing the kernel already holds; a power failure or kernel crash also loses
// what the kernel had not made durable. This model records, for every file written through
// this interface, its durable state (length at its last fsync, and the old bytes of durable
// regions overwritten or cut off since) and, per directory, the creates / mkdirs / renames /
// unlinks not followed by an fsync of that directory (strict POSIX: fsync of a file does not
// make its name durable). At the chosen mutating operation (write, fsync, truncate, directory
// fsync, create, mkdir, rename, unlink; counted 1, 2, ... in the order they start), before it
// runs, it applies the loss to the files on disk and ends the process with _exit(137), as a
// SIGKILL would:
//   Drop      every un-fsynced write is lost: each file is cut/restored to its durable bytes.
//   Tear      as Drop, except one file (chosen by the seed among those with an un-fsynced last
//             write) keeps its un-fsynced writes, its last one cut at a seeded 512-byte
//             boundary inside it (or kept whole, or lost whole).
//   Unrename  as Drop, and the directory operations not yet made durable are undone, newest
//             first: created files and directories vanish, renames go back (a replaced file
//             returns with its durable bytes), unlinked files return.
// What existed before the process first touched it counts as durable, except a file first
// seen empty: that one counts as just created (code that opens files itself, such as the job
// journal, is seen only through its writes and fsyncs). Removals that bypass this interface
// (std::filesystem::remove) are not seen: such files never come back. Armed from the
// environment:
//   SPECSTREAM_POWER_LOSS=<op>:<drop|tear|unrename>:<seed>   lose power at mutating op <op>
//   SPECSTREAM_POWER_LOSS=count:<file>    only count; at exit write "ops N" and one
//                                          "<kind> N" line per kind to <file>
// Unarmed, each wrapper pays one relaxed load and a branch. Armed, mutating operations are
// serialised (one lock held across the system call) so that no thread's write lands after
// the loss was applied.
enum class PowerLossMode { Count, Drop, Tear, Unrename };
struct PowerLossSpec {
  uint64_t at_op = 0;  // 1-based; 0: never (count only)
  PowerLossMode mode = PowerLossMode::Drop;
  uint64_t seed = 0;
  bool exit = true;    // false (in-process tests): apply the loss, disarm, and carry on
};
// Replaces whatever SPECSTREAM_POWER_LOSS said; clears the recorded state.
void arm_power_loss(const PowerLossSpec& spec);
void disarm_power_loss();
// Mutating operations counted since arm (what PowerLossSpec::at_op numbers).
uint64_t power_loss_ops();
// Applies the loss now (the spec's mode and seed), as at_op would, and disarms; returns the
// one-line description the process would print. For in-process tests of the model.
std::string power_loss_now();
// The description of the last loss applied with exit = false ("" if none).
std::string last_power_loss();

// ---- thin checked wrappers (retry EINTR, loop short writes, throw IoError) ---------------
int open_for_read(const std::string& path);  // refuses directories with a clear error
// Opens `path` for writing, creating it if needed (open(2) with O_WRONLY | O_CREAT | O_CLOEXEC
// | `flags`, e.g. O_TRUNC), for code that keeps its own descriptor (the job journal, the BSP
// partitions): the power-loss model then sees the create when it happens, so a following
// fsync_dir() of the parent makes it durable in the model too. Throws IoError("create").
int open_for_write(const std::string& path, int flags, unsigned mode = 0644);
void close_fd(int fd);
size_t read_some(int fd, void* dst, size_t n, const std::string& path);  // 0 = EOF
void write_all(int fd, const void* src, size_t n, const std::string& path);
void pwrite_all(int fd, const void* src, size_t n, uint64_t offset, const std::string& path);
void pread_all(int fd, void* dst, size_t n, uint64_t offset, const std::string& path);
void fsync_fd(int fd, const std::string& path);
// Asks the kernel to start writing bytes [offset, offset + n) of `fd` to disk now, without
// waiting for it (sync_file_range(2) with SYNC_FILE_RANGE_WRITE). Only a hint: nothing becomes
// durable by it (fsync_fd still does that), and errors are ignored. Writers that fsync at
// every checkpoint call it after each write, so that the disk writes while the process
// computes and the checkpoint's fsync finds little left to do.
void start_writeback(int fd, uint64_t offset, uint64_t n);
// ftruncate(2), retried on EINTR, fault-injectable as Op::Truncate.
void truncate_fd(int fd, uint64_t size, const std::string& path);
void fsync_dir(const std::string& dir);
void rename_file(const std::string& from, const std::string& to);
uint64_t file_size(const std::string& path);
// The whole content of a (small) file: job files, checkpoints, manifests.
std::string read_file(const std::string& path);
// Creates `dir` and its parents if needed, and fsyncs the parent of each directory it creates
// (so the new names survive a power loss); throws IoError if it cannot.
void make_dirs(const std::string& dir);

// ---- streaming checksum ------------------------------------------------------------------
// xxHash64 (seed 0) fed in pieces: digest() equals xxh64() of the concatenated pieces. A plain
// value (no allocation), copyable.
class StreamingHash {
 public:
  StreamingHash() { reset(); }
  void reset();
  void update(const void* data, size_t n);
  uint64_t digest() const;

 private:
  alignas(8) unsigned char state_[96];  // XXH64_state_t (size checked in file_io.cpp)
};

// ---- atomic output file ------------------------------------------------------------------
class DirectAppender;  // (file_io.cpp)

class AtomicFile {
 public:
  // What a checkpoint made durable: the length of the temporary and the xxHash64 of those
  // bytes (nullopt: not known, see the comment at the top; a resume then skips the check).
  struct Durable {
    uint64_t size = 0;
    std::optional<uint64_t> hash;
  };
  // checkpoint() re-hashes a file whose streaming hash a pwrite() invalidated only up to this
  // size (one re-read, after which the streaming hash is valid again).
  static constexpr uint64_t kRehashLimit = uint64_t(8) << 20;

  // `temp_path` empty: "<final>.tmp.<pid>". A resumable job passes a fixed name so that a
  // later process finds the temporary again (AtomicFile::reopen). An existing file there is
  // truncated (a fresh start).
  explicit AtomicFile(std::string final_path, size_t buffer_bytes = 1 << 20,
                      std::string temp_path = "");
  ~AtomicFile();  // removes the temporary unless committed or abandoned

  // Opens the temporary `temp_path` a previous (killed) writer left, checks it holds at least
  // `size` bytes (FormatError naming the file otherwise), truncates it to `size` (dropping
  // whatever was written after the checkpoint) and appends from there.
  static std::unique_ptr<AtomicFile> reopen(std::string final_path, std::string temp_path,
                                            uint64_t size, size_t buffer_bytes = 1 << 20);
  // The same, and when `durable.hash` is set, first re-reads [0, durable.size) and throws
  // FormatError naming the temporary ("... changed since the checkpoint (xxh64 ...)") if its
  // hash differs; the temporary is then left as it was. Cost: one read of the durable prefix.
  static std::unique_ptr<AtomicFile> reopen(std::string final_path, std::string temp_path,
                                            const Durable& durable,
                                            size_t buffer_bytes = 1 << 20);
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;

  // Lets the appends bypass the page cache once the file reaches kDirectWriteMinBytes: from
  // then on whole 4 KiB blocks are written with O_DIRECT by a background thread, one buffer
  // behind the caller, and only an unaligned tail (at a checkpoint, a pwrite() or the commit)
  // goes through the page cache. For large outputs nobody reads back soon; the bytes are the
  // same. Where the file system refuses O_DIRECT, the writes go through the page cache.
  void allow_direct_io();
  void write(const void* data, size_t n);  // appends, buffered
  // Writes at an absolute offset (flushes pending appends first); for patching headers.
  void pwrite(const void* data, size_t n, uint64_t offset);
  uint64_t size() const { return size_; }
  void commit();  // flush, fsync, rename to the final name, fsync the directory
  // Flushes the buffer and fsyncs the temporary (and, the first time, its directory, so the
  // temporary's name survives a power loss too); returns its size, the durable length a job
  // journals and later passes to reopen().
  uint64_t checkpoint();
  // The length and hash the last checkpoint() made durable (size 0, hash of nothing, before
  // the first): what a resumable writer stores in its state for reopen().
  const Durable& durable() const { return durable_; }
  // Closes the file and forgets the temporary WITHOUT removing it: what a killed process
  // leaves behind (tests use it to simulate a kill). Buffered bytes are discarded.
  void abandon();
  bool committed() const { return committed_; }
  const std::string& final_path() const { return final_path_; }
  const std::string& temp_path() const { return temp_path_; }

 private:
  AtomicFile() = default;
  static std::unique_ptr<AtomicFile> reopen_impl(std::string final_path, std::string temp_path,
                                                 uint64_t size, const std::optional<uint64_t>& hash,
                                                 size_t buffer_bytes);
  // Hashes [0, size) of the file as it is on disk (into hash_), through buffer_.
  void hash_file(uint64_t size);
  void flush();
  void start_direct();
  void append_direct(const char* p, size_t n);
  // Hands the buffer's whole blocks to the direct writer; `all`: also waits for them and
  // writes the unaligned tail through the page cache, so that the file holds [0, size_).
  void drain_direct(bool all);
  std::string final_path_, temp_path_;
  int fd_ = -1;
  std::vector<char> buffer_;
  // Pending appends: bytes [size_ - buffered_, size_) in buffer_, not yet written. With the
  // direct writer (direct_ set), the bytes [base_, size_) in direct_buffer_ (base_ a multiple
  // of 4 KiB), of which an unaligned tail may already be in the file through the page cache.
  size_t buffered_ = 0;
  bool allow_direct_ = false;
  std::unique_ptr<DirectAppender> direct_;
  char* direct_buffer_ = nullptr;
  uint64_t base_ = 0;
  uint64_t size_ = 0;
  bool committed_ = false;
  bool abandoned_ = false;
  bool dir_synced_ = false;  // the temporary's directory entry is durable (first checkpoint)
  StreamingHash hash_;       // of bytes [0, size_) while hash_valid_
  bool hash_valid_ = true;
  Durable durable_;
};

// ---- checkpoint state blobs ---------------------------------------------------------------
// Writers' checkpoints (StoreWriter, PatchRecordWriter, io::PointWriter) are opaque byte
// strings a job stores and hands back after a crash. Layout: an 8-byte kind tag, a u32
// version, the payload (fixed-width little-endian fields), and an xxHash64 of everything
// before it, so a truncated, damaged or foreign blob is refused instead of misread.
class StateOut {
 public:
  template <class T>
  void put(T v) {
    bytes(&v, sizeof v);
  }
  void bytes(const void* p, size_t n) {
    if (n) buf_.append(static_cast<const char*>(p), n);  // p may be null for an empty field
  }
  void str(const std::string& s) {
    put<uint64_t>(s.size());
    buf_ += s;
  }
  // Tag (exactly 8 characters) + version + payload + checksum.
  std::string seal(const char* kind, uint32_t version) const;

 private:
  std::string buf_;
};

class StateIn {
 public:
  // Checks length, tag, version and checksum; errors are FormatError "<what> checkpoint: ...".
  StateIn(const std::string& blob, const char* kind, uint32_t version, std::string what);
  template <class T>
  T get() {
    T v;
    bytes(&v, sizeof v);
    return v;
  }
  void bytes(void* p, size_t n);
  std::string str();
  size_t remaining() const { return end_ - pos_; }
  // Throws unless the payload was consumed exactly.
  void done() const;
  [[noreturn]] void fail(const std::string& msg) const;

 private:
  const std::string& blob_;
  std::string what_;
  size_t pos_ = 0, end_ = 0;
};

// ---- byte sources for readers ------------------------------------------------------------
// Readers pull bytes through a ByteSource so the same parser runs on a file or, in fuzz
// targets and tests, on a buffer in memory. One virtual call per buffer refill, not per byte.
class ByteSource {
 public:
  virtual ~ByteSource() = default;
  virtual size_t read(void* dst, size_t n) = 0;  // fewer than n only at end of input
  virtual const std::string& name() const = 0;   // file name used in error messages
  virtual std::optional<uint64_t> size() const = 0;
};

// Regular files of at least kDirectReadMinBytes are read straight from the device (O_DIRECT,
// a background thread one 4 MiB block ahead), smaller ones and other files through the page
// cache; the bytes are the same.
inline constexpr uint64_t kDirectReadMinBytes = uint64_t(32) << 20;
// (AtomicFile::allow_direct_io: appends past this length are written with O_DIRECT.)
inline constexpr uint64_t kDirectWriteMinBytes = uint64_t(32) << 20;
std::unique_ptr<ByteSource> open_file_source(const std::string& path);
std::unique_ptr<ByteSource> memory_source(const void* data, size_t n, std::string name);

}  // namespace specstream::fileio
