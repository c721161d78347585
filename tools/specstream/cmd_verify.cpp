// `specstream verify STORE|JOB|FILE`: checks every checksum a store, a job directory or a point
// file carries and reports what is damaged, changing nothing.
//
// A store: every chunk (StoreReader::verify). A job directory: job.json and layout.json parse,
// every line of journal.log passes its checksum (a torn or damaged tail is reported with its
// line), every checkpoint file a journal line names and that still exists matches the size and
// xxh64 the line recorded, every layout summary is a valid blob of its kind and names the
// blocks its file name says, blocks.bin, the stores and patches.rec pass their own checks,
// the tree matches bsp.store and patches.rec belongs to points.store, and the products the
// journal says are finished exist. A point file: read completely in strict mode; plain point
// formats carry no checksums, so that is all that can be said.
//
// Exit code: 0 when nothing is damaged, 1 when something is (one line per damage naming the
// file and the chunk, record, byte offset or line; then the summary as the error line), 2 for
// a path that is none of the three.
#include <algorithm>
#include <cinttypes>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "command.hpp"
#include "specstream/bsp/block_tree.hpp"
#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/blob.hpp"
#include "specstream/core/checksum.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/layout/patch_records.hpp"
#include "specstream/pipeline/job.hpp"
#include "specstream/store/store.hpp"

namespace specstream::cli {
namespace {

namespace fs = std::filesystem;
using nlohmann::ordered_json;

// The kind tag of the per-block patch summaries (layout/summary-NNNNNN.bin); the same value as
// the engine's, which writes them.
constexpr uint32_t kTagSummary = 0x4d555350;  // "PSUM"
// The kind tag of the engine's filter checkpoints (u32 patches done, u64 refits, the output
// writer's state), and the tags of the writer states whose durable bytes carry a hash.
constexpr uint32_t kTagFilter = 0x544c4946;  // "FILT"
constexpr const char* kTextWriterState = "SSIOWCK1";  // PLY / XYZ: version 2 has the hash
constexpr const char* kLasWriterState = "SSLASCK1";   // LAS spool: version 2 has the hash
const std::vector<std::string> kPhases = {"import", "bsp", "layout", "records", "filter"};

struct VerifyOptions {
  std::string path;
  bool json = false;
};

struct Damage {
  std::string file;
  std::string where;  // "line 12, byte offset 880", "" when the message says where
  std::string message;
  ordered_json at = ordered_json::object();  // the same place as fields, for --json
};

struct Report {
  std::string path, kind;
  std::vector<std::string> checked;  // one line per check that passed
  std::vector<std::string> warnings;
  std::vector<Damage> damage;
  ordered_json details = ordered_json::object();

  void ok(const std::string& line) { checked.push_back(line); }
  void bad(std::string file, std::string where, std::string message,
           ordered_json at = ordered_json::object()) {
    // Most messages already start with the file name; say it once.
    for (const std::string& prefix : {file + ": ", file + ":"})
      if (message.rfind(prefix, 0) == 0) {
        message = message.substr(prefix.size());
        break;
      }
    damage.push_back({std::move(file), std::move(where), std::move(message), std::move(at)});
  }
};

std::string hex(uint64_t v) {
  char buf[24];
  std::snprintf(buf, sizeof buf, "%016" PRIx64, v);
  return buf;
}

std::string count_text(uint64_t n, const char* one, const char* many) {
  return std::to_string(n) + " " + (n == 1 ? one : many);
}

// ---- store ---------------------------------------------------------------------------------
// Verifies a store; the reader is returned for the agreement checks (null if it cannot open).
std::unique_ptr<store::StoreReader> verify_store(const std::string& dir, const std::string& label,
                                                 Report& rep) {
  std::unique_ptr<store::StoreReader> reader;
  try {
    reader = std::make_unique<store::StoreReader>(dir);
  } catch (const Error& e) {
    rep.bad((fs::path(dir) / store::kManifestName).string(), "", e.what());
    return nullptr;
  }
  const store::VerifyReport v = reader->verify();
  for (const auto& d : v.damaged)  // the message names the chunk and its byte offset
    rep.bad(d.file, "", d.message, {{"chunk", d.chunk}, {"byte_offset", d.offset}});
  if (v.ok())
    rep.ok(label + ": " + count_text(v.chunks_checked, "chunk", "chunks") + ", " +
           count_text(v.points_checked, "point", "points") + " checked");
  rep.details[label] = {{"chunks_checked", v.chunks_checked},
                        {"points_checked", v.points_checked},
                        {"damaged_chunks", v.damaged.size()},
                        {"store_id", hex(reader->store_id())}};
  return reader;
}

// ---- job directory ---------------------------------------------------------------------------
std::optional<nlohmann::json> verify_json_file(const std::string& path, const std::string& name,
                                               Report& rep) {
  if (!fs::exists(path)) return std::nullopt;
  try {
    nlohmann::json j = nlohmann::json::parse(fileio::read_file(path));
    rep.ok(name + ": parses");
    return j;
  } catch (const nlohmann::json::exception& e) {
    rep.bad(path, "", std::string("does not parse as JSON (") + e.what() + ")");
  } catch (const Error& e) {
    rep.bad(path, "", e.what());
  }
  return std::nullopt;
}

void verify_journal(const pipeline::Journal& journal, const std::string& dir, Report& rep) {
  const std::string path = (fs::path(dir) / "journal.log").string();
  const auto& entries = journal.entries();
  if (journal.read_bytes() > journal.good_bytes()) {
    // Why the tail failed: a last line without its newline is a torn append (a kill while the
    // line was written); anything else is damage (a checksum that does not match).
    const std::string text = fileio::read_file(path);
    const uint64_t at = journal.good_bytes();
    const bool torn = at <= text.size() && text.find('\n', at) == std::string::npos;
    std::string msg = torn ? "torn last line (no end of line: the run was stopped while "
                             "appending it)"
                           : "line fails its checksum or is malformed";
    const uint64_t dropped = journal.dropped_lines();
    msg += "; a resume cuts off " + count_text(dropped, "line", "lines") + " from here on (" +
           std::to_string(text.size() - at) + " bytes)";
    rep.bad(path, "line " + std::to_string(entries.size() + 1) + ", byte offset " +
                      std::to_string(at),
            msg, {{"line", entries.size() + 1}, {"byte_offset", at}});
  } else {
    rep.ok("journal.log: " + count_text(entries.size(), "line", "lines") +
           ", each passes its checksum");
  }
  rep.details["journal"] = {{"lines", entries.size()},
                            {"bytes", journal.read_bytes()},
                            {"good_bytes", journal.good_bytes()},
                            {"dropped_lines", journal.dropped_lines()}};
}

// Every checkpoint file a journal line names: present ones must match the line; absent ones
// are the older checkpoints a phase deletes as it goes (or a finished phase's units), except
// the newest of an unfinished phase, which a resume wants.
void verify_checkpoints(const pipeline::Journal& journal, const std::string& dir, Report& rep) {
  const auto& entries = journal.entries();
  uint64_t checked = 0, absent = 0;
  std::map<std::string, size_t> newest;  // phase -> index of its newest unit line
  for (size_t i = 0; i < entries.size(); ++i) {
    const pipeline::JournalEntry& e = entries[i];
    if (e.unit != pipeline::kPhaseDone) newest[e.phase] = i;
    if (e.file.empty()) continue;
    const std::string path = (fs::path(dir) / e.file).string();
    std::error_code ec;
    if (!fs::is_regular_file(path, ec)) {
      ++absent;
      continue;
    }
    ++checked;
    const std::string line = "journal line " + std::to_string(i + 1);
    std::string bytes;
    try {
      bytes = fileio::read_file(path);
    } catch (const Error& ex) {
      rep.bad(path, "", ex.what());
      continue;
    }
    if (bytes.size() != e.bytes) {
      rep.bad(path, "", std::to_string(bytes.size()) + " bytes, but " + line + " recorded " +
                            std::to_string(e.bytes));
      continue;
    }
    const uint64_t h = xxh64(bytes.data(), bytes.size(), 0);
    if (h != e.hash) {
      rep.bad(path, "", "xxh64 " + hex(h) + ", but " + line + " recorded " + hex(e.hash));
      continue;
    }
    try {
      check_blob_envelope(bytes, path);
    } catch (const FormatError& ex) {
      rep.bad(path, "", ex.what());
    }
  }
  // (Not said of a journal with a damaged tail: its valid prefix is not the job's real state.)
  for (const auto& [phase, i] : newest) {
    if (journal.phase_done(phase) || journal.read_bytes() > journal.good_bytes()) continue;
    const pipeline::JournalEntry& e = entries[i];
    std::error_code ec;
    if (!e.file.empty() && !fs::is_regular_file(fs::path(dir) / e.file, ec))
      rep.warnings.push_back(e.file + " (the newest checkpoint of the unfinished " + phase +
                             " phase) is missing: a resume falls back to an older one");
  }
  // Files in ckpt/ no journal line names: written just before a kill, before their line.
  uint64_t unnamed = 0;
  std::error_code ec;
  for (const auto& f : fs::directory_iterator(fs::path(dir) / "ckpt", ec)) {
    const std::string rel = "ckpt/" + f.path().filename().string();
    bool named = false;
    for (const auto& e : entries) named = named || e.file == rel;
    if (!named) ++unnamed;
  }
  rep.ok("ckpt/: " + count_text(checked, "checkpoint file", "checkpoint files") +
         " checked against the journal (" + count_text(absent, "older one", "older ones") +
         " deleted as usual, " + std::to_string(unnamed) + " not journaled)");
  rep.details["checkpoints"] = {{"checked", checked}, {"deleted", absent}, {"not_journaled", unnamed}};
}

// layout/summary-NNNNNN.bin: valid blobs of the summary kind, each starting at the block its
// name says; when the layout is finished they must cover every block.
void verify_summaries(const std::string& dir, bool layout_done,
                      const std::optional<uint32_t>& blocks, Report& rep) {
  const fs::path ldir = fs::path(dir) / "layout";
  std::error_code ec;
  if (!fs::is_directory(ldir, ec)) {
    if (layout_done) rep.bad(ldir.string(), "", "missing, but the journal says the layout is done");
    return;
  }
  std::map<uint32_t, uint32_t> cover;  // first block -> blocks held
  uint64_t files = 0, bad = 0;
  std::vector<fs::path> paths;
  for (const auto& f : fs::directory_iterator(ldir, ec)) paths.push_back(f.path());
  std::sort(paths.begin(), paths.end());
  for (const fs::path& p : paths) {
    const std::string name = p.filename().string();
    if (name.rfind("summary-", 0) != 0 || p.extension() != ".bin") continue;
    ++files;
    const std::string path = p.string();
    try {
      const std::string bytes = fileio::read_file(path);
      const uint32_t tag = check_blob_envelope(bytes, path);
      if (tag != kTagSummary)
        throw FormatError(path + ": not a patch summary (kind tag " + hex(tag).substr(8) + ")");
      BlobReader r(bytes, kTagSummary, path);
      const uint32_t first = r.u32(), n = r.u32();
      const uint32_t named = static_cast<uint32_t>(std::stoul(name.substr(8)));
      if (first != named)
        throw FormatError(path + ": holds the summaries of blocks from " + std::to_string(first) +
                          ", not " + std::to_string(named));
      cover[first] = n;
    } catch (const Error& e) {
      ++bad;
      rep.bad(path, "", e.what());
    } catch (const std::exception& e) {  // std::stoul on a strange name
      ++bad;
      rep.bad(path, "", std::string("unexpected file name (") + e.what() + ")");
    }
  }
  if (layout_done && blocks && bad == 0) {
    uint32_t b = 0;
    while (b < *blocks) {
      auto it = cover.find(b);
      if (it == cover.end() || it->second == 0) {
        char name[48];
        std::snprintf(name, sizeof name, "summary-%06u.bin", b);
        rep.bad((ldir / name).string(), "",
                "missing: no summary holds block " + std::to_string(b) + " of " +
                    std::to_string(*blocks));
        break;
      }
      b += it->second;
    }
  }
  if (bad == 0) rep.ok("layout/: " + count_text(files, "summary file", "summary files") + " valid");
  rep.details["summaries"] = {{"files", files}, {"damaged", bad}};
}

void verify_records(const std::string& path, const store::StoreReader* points, Report& rep) {
  std::unique_ptr<layout::PatchRecordReader> rec;
  try {
    rec = std::make_unique<layout::PatchRecordReader>(path);
  } catch (const Error& e) {
    rep.bad(path, "", e.what());
    return;
  }
  const auto damaged = rec->verify();
  for (const auto& d : damaged)  // the message names the record and its byte offset
    rep.bad(path, "", d.message, {{"record", d.record}, {"byte_offset", d.offset}});
  if (damaged.empty())
    rep.ok("patches.rec: " + count_text(rec->count(), "record", "records") + " checked");
  rep.details["patches.rec"] = {{"records", rec->count()}, {"damaged_records", damaged.size()}};
  if (points) {
    if (rec->file_id() != points->store_id())
      rep.bad(path, "", "does not belong to points.store (file id " + hex(rec->file_id()) +
                            ", the store's id " + hex(points->store_id()) + ")");
    else
      rep.ok("patches.rec belongs to points.store (id " + hex(points->store_id()) + ")");
  }
}

// ---- partial output ------------------------------------------------------------------------
// What a filter checkpoint says is durable in the output's temporary: the file, its length and
// the xxh64 of those bytes; nullopt when its writer keeps no such hash (a store output, which
// its own chunk checksums cover) or the hash is not known. Throws FormatError for a state of
// an unknown format or version.
struct DurablePrefix {
  std::string file;
  uint64_t size = 0, hash = 0;
};

std::optional<DurablePrefix> durable_prefix(const std::string& blob, const std::string& what,
                                            const std::string& temp) {
  BlobReader r(blob, kTagFilter, what);
  r.u32();
  r.u64();
  const std::string ws = r.str();
  r.expect_end();
  if (ws.compare(0, 8, kTextWriterState) == 0) {
    fileio::StateIn in(ws, kTextWriterState, 2, what);
    in.get<uint64_t>();  // fingerprint
    in.get<uint64_t>();  // points written
    DurablePrefix d{temp, in.get<uint64_t>(), 0};
    const uint8_t has_hash = in.get<uint8_t>();
    d.hash = in.get<uint64_t>();
    in.done();
    if (!has_hash) return std::nullopt;
    return d;
  }
  if (ws.compare(0, 8, kLasWriterState) == 0) {
    fileio::StateIn in(ws, kLasWriterState, 2, what);
    in.get<uint64_t>();  // fingerprint
    const uint64_t written = in.get<uint64_t>();
    for (int k = 0; k < 6; ++k) in.get<double>();  // bounds
    DurablePrefix d{temp + ".spool", written * 32, in.get<uint64_t>()};
    in.done();
    return d;
  }
  return std::nullopt;
}

// xxh64 of the first `size` bytes of a file (nullopt if it is shorter).
std::optional<uint64_t> prefix_hash(const std::string& path, uint64_t size) {
  const int fd = fileio::open_for_read(path);
  fileio::StreamingHash h;
  std::vector<char> buf(size_t(1) << 20);
  uint64_t got = 0;
  try {
    while (got < size) {
      const size_t want = static_cast<size_t>(std::min<uint64_t>(buf.size(), size - got));
      const size_t n = fileio::read_some(fd, buf.data(), want, path);
      if (n == 0) break;
      h.update(buf.data(), n);
      got += n;
    }
  } catch (...) {
    fileio::close_fd(fd);
    throw;
  }
  fileio::close_fd(fd);
  if (got < size) return std::nullopt;
  return h.digest();
}

// An unfinished filter phase: the output's temporary must still hold the bytes its newest
// usable checkpoint recorded (a PLY or text body has no checksums of its own; this is the
// check a resume makes).
void verify_partial_output(const pipeline::Journal& journal, const std::string& dir,
                           const std::string& output, Report& rep) {
  if (output.empty() || journal.phase_done("filter")) return;
  const auto units = journal.units("filter");
  if (units.empty()) return;
  const std::string temp = output + ".partial";
  std::optional<uint64_t> usable;  // the newest unit whose prefix matches
  std::string first_problem, problem_file;
  bool checked = false;
  for (auto it = units.rbegin(); it != units.rend(); ++it) {
    auto blob = journal.load(*it);
    if (!blob) continue;  // deleted as usual, or damaged (reported with the checkpoints)
    const std::string what = (fs::path(dir) / it->file).string();
    std::optional<DurablePrefix> d;
    try {
      d = durable_prefix(*blob, what, temp);
    } catch (const FormatError& e) {
      rep.warnings.push_back("cannot check " + temp + " against " + it->file + ": " + e.what());
      return;
    }
    if (!d || d->size == 0) return;  // nothing to check (a store output, no hash, no bytes)
    checked = true;
    std::error_code ec;
    std::string problem;
    if (!fs::is_regular_file(d->file, ec)) {
      problem = "missing";
    } else if (auto h = prefix_hash(d->file, d->size); !h) {
      problem = "holds fewer than the " + std::to_string(d->size) + " bytes checkpoint " +
                it->file + " recorded";
    } else if (*h != d->hash) {
      problem = "the first " + std::to_string(d->size) + " bytes changed since checkpoint " +
                it->file + " (xxh64 " + hex(d->hash) + " recorded, " + hex(*h) + " now)";
    }
    if (problem.empty()) {
      usable = it->unit;
      if (first_problem.empty()) {
        rep.ok(fs::path(d->file).filename().string() + ": the " + std::to_string(d->size) +
               " bytes checkpoint " + it->file + " made durable are unchanged");
        return;
      }
      break;
    }
    if (first_problem.empty()) {
      first_problem = problem;
      problem_file = d->file;
    }
    if (problem == "missing") break;
  }
  if (!checked || first_problem.empty()) return;
  rep.bad(problem_file, "", first_problem + "; a resume " +
                        (usable ? "continues from the older filter unit " + std::to_string(*usable)
                                : std::string("starts the filter phase over")));
}

void verify_job(const std::string& dir, Report& rep) {
  rep.kind = "job";
  auto path_of = [&](const std::string& name) { return (fs::path(dir) / name).string(); };
  std::error_code ec;

  // Hold the job's lock while checking, so no run changes files under us; a run holding it
  // makes the results unreliable, which is said (verify still reads).
  std::unique_ptr<pipeline::JobLock> lock;
  if (fs::exists(path_of("lock"), ec)) {
    try {
      lock = std::make_unique<pipeline::JobLock>(dir);
    } catch (const Error& e) {
      rep.warnings.push_back(std::string(e.what()) +
                             ": files may change while they are checked");
    }
  }

  const auto job = verify_json_file(path_of("job.json"), "job.json", rep);
  if (!fs::exists(path_of("job.json"), ec))
    rep.warnings.push_back("no job.json (a directory made by an older `specstream layout`?)");
  verify_json_file(path_of("layout.json"), "layout.json", rep);
  std::string input_kind, output;
  if (job) {
    try {
      input_kind = job->at("job").at("input").value("kind", "");
      if (job->at("job").contains("output"))
        output = job->at("job").at("output").value("path", "");
    } catch (const nlohmann::json::exception& e) {
      rep.bad(path_of("job.json"), "", std::string("lacks a field a run needs (") + e.what() + ")");
    }
  }

  pipeline::Journal journal(dir, pipeline::Journal::ReadOnly{});
  const bool have_journal = fs::exists(path_of("journal.log"), ec);
  if (have_journal) {
    verify_journal(journal, dir, rep);
    verify_checkpoints(journal, dir, rep);
  } else if (job) {
    rep.warnings.push_back("no journal.log: nothing of the job was done yet");
  }
  auto done = [&](const std::string& phase) { return journal.phase_done(phase); };
  auto expect = [&](const std::string& name, const std::string& phase) {
    if (!fs::exists(path_of(name), ec))
      rep.bad(path_of(name), "", "missing, but the journal says the " + phase + " phase is done");
  };

  // BSP tree.
  std::optional<bsp::BlockTree> tree;
  if (fs::exists(path_of("blocks.bin"), ec)) {
    try {
      tree = bsp::read_block_tree(path_of("blocks.bin"));
      rep.ok("blocks.bin: " + count_text(tree->block_count(), "block", "blocks") + ", " +
             count_text(tree->points, "point", "points") + ", checksum and structure valid");
    } catch (const Error& e) {
      rep.bad(path_of("blocks.bin"), "", e.what());
    }
  } else if (done("bsp")) {
    expect("blocks.bin", "bsp");
  }

  // Stores: what each phase produced (the engine removes input.store after the filter phase
  // and bsp.store after the layout phase).
  std::map<std::string, std::unique_ptr<store::StoreReader>> stores;
  for (const char* name : {"input.store", "bsp.store", "points.store"}) {
    if (store::is_store(path_of(name))) stores[name] = verify_store(path_of(name), name, rep);
  }
  if (done("import") && !done("bsp") && input_kind == "file" && !stores.count("input.store"))
    expect("input.store/manifest.bin", "import");
  if (done("bsp") && !done("layout") && !stores.count("bsp.store"))
    expect("bsp.store/manifest.bin", "bsp");
  if (done("layout") && !stores.count("points.store")) expect("points.store/manifest.bin", "layout");
  if (tree && stores.count("bsp.store") && stores["bsp.store"]) {
    try {
      bsp::check_tree_matches_store(*tree, *stores["bsp.store"], path_of("blocks.bin"));
      rep.ok("blocks.bin describes bsp.store");
    } catch (const Error& e) {
      rep.bad(path_of("blocks.bin"), "", e.what());
    }
  }

  verify_summaries(dir, done("layout"),
                   tree ? std::optional<uint32_t>(tree->block_count()) : std::nullopt, rep);

  if (fs::exists(path_of("patches.rec"), ec)) {
    const store::StoreReader* pts =
        stores.count("points.store") ? stores["points.store"].get() : nullptr;
    verify_records(path_of("patches.rec"), pts, rep);
  } else if (done("records")) {
    expect("patches.rec", "records");
  }

  if (have_journal) verify_partial_output(journal, dir, output, rep);

  // The job's state per the journal.
  ordered_json state = ordered_json::object();
  std::string line;
  for (const std::string& phase : kPhases) {
    if (phase == "import" && input_kind == "store") continue;
    if (phase == "filter" && output.empty() && job) continue;  // a `layout` job
    std::string s;
    if (done(phase)) {
      s = "done";
    } else {
      const auto units = journal.units(phase);
      s = units.empty() ? "not started" : "unit " + std::to_string(units.back().unit) + " done";
    }
    state[phase] = s;
    line += (line.empty() ? "" : ", ") + phase + " " + s;
  }
  if (!output.empty()) {
    const bool exists = fs::exists(output, ec);
    state["output"] = {{"path", output}, {"exists", exists}};
    if (done("filter") && !exists)
      rep.warnings.push_back(output + " is gone although the job finished; a run writes it again");
  }
  if (journal.read_bytes() > journal.good_bytes())
    line += " (the valid lines only: what a resume would continue from)";
  rep.details["state"] = state;
  rep.details["state_line"] = line;
}

// ---- point file ------------------------------------------------------------------------------
void verify_file(const std::string& path, Report& rep) {
  rep.kind = "file";
  io::ReadOptions ro;
  ro.drop_invalid = false;  // strict: an invalid point is an error, not a silent drop
  uint64_t count = 0;
  std::string format;
  try {
    auto reader = io::open_point_reader(path, ro);
    format = reader->info().format;
    std::vector<Point> batch(1 << 16);
    while (size_t n = reader->read(batch.data(), batch.size())) count += n;
    if (reader->info().count && *reader->info().count != count)
      throw FormatError::in_file(path, "declares " + std::to_string(*reader->info().count) +
                                           " points but holds " + std::to_string(count));
    rep.ok(path + " (" + format + "): no checksums in this format; parsed " +
           count_text(count, "point", "points"));
  } catch (const FormatError& e) {
    rep.bad(path, "", e.what(), {{"points_before", count}});
  }
  rep.details["format"] = format;
  rep.details["points"] = count;
  rep.details["checksums"] = false;
}

// ---- command ---------------------------------------------------------------------------------
bool is_job_dir(const std::string& dir) {
  return fs::exists(fs::path(dir) / "job.json") || fs::exists(fs::path(dir) / "layout.json");
}

void run_verify(const VerifyOptions& o) {
  std::error_code ec;
  if (!fs::exists(o.path, ec)) throw UsageError("verify: no such file or directory: " + o.path);
  Report rep;
  rep.path = o.path;
  if (fs::is_directory(o.path, ec)) {
    if (store::is_store(o.path)) {
      rep.kind = "store";
      verify_store(o.path, "store", rep);
    } else if (is_job_dir(o.path)) {
      verify_job(o.path, rep);
    } else {
      throw UsageError("verify: " + o.path +
                       " is a directory but neither a point store (no manifest.bin) nor a job "
                       "directory (no job.json or layout.json)");
    }
  } else {
    verify_file(o.path, rep);
  }

  const std::string summary =
      rep.damage.empty()
          ? "ok: " + rep.path + " (" + rep.kind + "): " +
                count_text(rep.checked.size(), "check", "checks") + " passed, nothing damaged"
          : rep.path + " (" + rep.kind + "): " +
                count_text(rep.damage.size(), "damaged item", "damaged items") + " found";
  if (o.json) {
    ordered_json j;
    j["path"] = rep.path;
    j["kind"] = rep.kind;
    j["ok"] = rep.damage.empty();
    j["checked"] = rep.checked;
    ordered_json damage = ordered_json::array();
    for (const auto& d : rep.damage)
      damage.push_back({{"file", d.file}, {"where", d.where}, {"at", d.at}, {"message", d.message}});
    j["damage"] = damage;
    j["warnings"] = rep.warnings;
    j["details"] = rep.details;
    j["summary"] = summary;
    std::cout << j.dump(2) << "\n";
  } else {
    for (const auto& c : rep.checked) std::cout << "ok       " << c << "\n";
    for (const auto& w : rep.warnings) std::cout << "warning  " << w << "\n";
    if (rep.details.contains("state_line"))
      std::cout << "state    " << rep.details["state_line"].get<std::string>() << "\n";
    for (const auto& d : rep.damage)
      std::cout << "DAMAGED  " << d.file << (d.where.empty() ? "" : " (" + d.where + ")") << ": "
                << d.message << "\n";
    if (rep.damage.empty()) std::cout << summary << "\n";
  }
  std::cout.flush();
  // The summary of a damaged item is the error line main() prints, with exit code 1.
  if (!rep.damage.empty()) throw Error(summary);
}

CommandRegistration reg("verify", 100, [](CLI::App& app) {
  auto o = std::make_shared<VerifyOptions>();
  auto* sub = app.add_subcommand(
      "verify", "Check every checksum of a store, a job directory or a point file");
  sub->add_option("path", o->path, "Point store, job directory or point file")->required();
  sub->add_flag("--json", o->json, "Machine-readable report on stdout");
  sub->footer(
      "Exit code 0 when nothing is damaged, 1 when something is (one line per damaged item),\n"
      "2 for a bad argument. Nothing is changed: a damaged job is repaired by resuming it.\n"
      "Examples:\n"
      "  specstream verify scan.store\n"
      "  specstream verify out.ply.job            # after a crash, before --resume\n"
      "  specstream verify scan.ply --json        # strict full read (no checksums in PLY)");
  sub->callback([o] { run_verify(*o); });
});

}  // namespace
}  // namespace specstream::cli
