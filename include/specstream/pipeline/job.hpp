// The job directory of a resumable run: its parameters, the fingerprint of its input, a lock,
// and an append-only journal of completed units.
//
//   job.json      what the job is: input fingerprint, output, layout and filter parameters
//   lock          flock()ed while a process works on the job (holds its pid)
//   journal.log   one line per completed unit, each line with its own checksum
//   ckpt/         the state a phase needs to continue after its last unit (one blob file a
//                 unit; the newest few per phase are kept)
//
// Protocol (invariant 3): a unit's products are written to temporary names, fsynced and
// renamed; then its checkpoint blob is written the same way; then its journal line is
// appended and the journal fsynced. A kill at any moment leaves either the line (the unit is
// done) or no line (the unit is redone). A torn last line fails its checksum and is cut off.
// On resume every checkpoint used is checked against the hash its journal line recorded.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace specstream::pipeline {

// What identifies an input without reading all of it: for a file its size, mtime and the
// xxHash64 of a sample (the first and last MiB and 62 evenly spaced 64 KiB blocks); for a
// store the xxHash64 of its manifest (which holds every chunk's checksum, so the whole content).
struct InputFingerprint {
  std::string path;   // absolute
  std::string kind;   // "file" or "store"
  uint64_t size = 0;
  int64_t mtime_ns = 0;
  uint64_t hash = 0;
  nlohmann::ordered_json to_json() const;
};
InputFingerprint fingerprint_input(const std::string& path);

// Lists what differs between the job a directory was made for and the one asked for now
// ("input size: 1200 bytes in the job, 1300 now"), empty when they are the same job.
std::vector<std::string> job_differences(const nlohmann::json& recorded,
                                         const nlohmann::json& wanted);

// An exclusive lock on the job directory (flock on DIR/lock, released by the kernel when the
// process dies, so a killed holder never leaves a stale lock). Throws Error "job directory
// DIR is in use by another specstream process (pid N)" if it is held.
class JobLock {
 public:
  explicit JobLock(const std::string& job_dir);
  ~JobLock();
  JobLock(const JobLock&) = delete;
  JobLock& operator=(const JobLock&) = delete;

 private:
  int fd_ = -1;
};

struct JournalEntry {
  std::string phase;  // "import", "bsp", "layout", "records", "filter"
  uint64_t unit = 0;  // unit number within the phase; kPhaseDone marks the phase complete
  std::string file;   // checkpoint file, relative to the job directory ("" if none)
  uint64_t bytes = 0;
  uint64_t hash = 0;  // xxh64 of the checkpoint file
};
inline constexpr uint64_t kPhaseDone = ~0ull;

class Journal {
 public:
  // Opens DIR/journal.log (creating it), reads every valid line and cuts off a torn or damaged
  // tail (counted in dropped_lines()).
  explicit Journal(std::string job_dir);
  // Reads DIR/journal.log as it is and changes nothing (creates no file or directory, cuts no
  // tail): for `specstream verify`. record(), record_done() and reset_from() throw Error.
  struct ReadOnly {};
  Journal(std::string job_dir, ReadOnly);
  ~Journal();
  Journal(const Journal&) = delete;
  Journal& operator=(const Journal&) = delete;

  const std::vector<JournalEntry>& entries() const { return entries_; }
  uint64_t dropped_lines() const { return dropped_; }
  // Length of journal.log as read, and of its valid prefix (the lines in entries()); they
  // differ when a torn or damaged tail was found, which begins at byte good_bytes(), on line
  // entries().size() + 1.
  uint64_t read_bytes() const { return read_bytes_; }
  uint64_t good_bytes() const { return good_bytes_; }

  bool phase_done(const std::string& phase) const;
  // The completed units of a phase, oldest first.
  std::vector<JournalEntry> units(const std::string& phase) const;
  // The newest unit of `phase` whose checkpoint file is present and matches its recorded hash,
  // with the blob; older ones are tried when a newer one is damaged (`skipped` counts those).
  struct Loaded {
    JournalEntry entry;
    std::string blob;
    uint32_t skipped_damaged = 0;
  };
  std::optional<Loaded> latest(const std::string& phase) const;
  // Reads and checks one unit's checkpoint (nullopt if missing or damaged).
  std::optional<std::string> load(const JournalEntry& e) const;

  // Writes the checkpoint blob (temp + fsync + rename), appends the line, fsyncs the journal.
  // Keeps the newest `keep` checkpoint files of the phase and deletes older ones.
  void record(const std::string& phase, uint64_t unit, const std::string& blob, int keep = 3);
  void record_done(const std::string& phase, const std::string& blob = "");
  // Forgets a phase and every phase after it in `order` (their units will be redone).
  void reset_from(const std::string& phase, const std::vector<std::string>& order);

  const std::string& dir() const { return dir_; }

 private:
  void append_line(const JournalEntry& e);
  void parse(const std::string& text);  // fills entries_, dropped_, read_bytes_, good_bytes_
  void check_writable() const;
  std::string dir_, path_;
  int fd_ = -1;
  bool read_only_ = false;
  std::vector<JournalEntry> entries_;
  uint64_t dropped_ = 0;
  uint64_t read_bytes_ = 0, good_bytes_ = 0;
};

}  // namespace specstream::pipeline
