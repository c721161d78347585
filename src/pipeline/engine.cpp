#include "specstream/pipeline/engine.hpp"

#include <fcntl.h>
#include <sys/statvfs.h>
#include <unistd.h>

#include <tbb/enumerable_thread_specific.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <filesystem>
#include <limits>
#include <nlohmann/json.hpp>
#include <span>

#include "engine_internal.hpp"
#include "specstream/bsp/block_tree.hpp"
#include "specstream/bsp/out_of_core.hpp"
#include "specstream/core/blob.hpp"
#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"
#include "specstream/core/interrupt.hpp"
#include "specstream/core/progress.hpp"
#include "specstream/io/point_stream.hpp"
#include "specstream/layout/patch_records.hpp"
#include "specstream/pipeline/job.hpp"
#include "specstream/pipeline/patch_stages.hpp"
#include "specstream/store/store.hpp"

namespace specstream::pipeline {
namespace fs = std::filesystem;
using detail::Clock;
using detail::ordered_stream;
using detail::range_spans;
using detail::read_range;
using detail::seconds_since;

namespace {

constexpr uint32_t kTagImport = 0x54504d49;      // "IMPT"
constexpr uint32_t kTagLayout = 0x5459414c;      // "LAYT"
constexpr uint32_t kTagSummary = 0x4d555350;     // "PSUM"
constexpr uint32_t kTagRecords = 0x53434552;     // "RECS"
constexpr uint32_t kTagFilter = 0x544c4946;      // "FILT"
constexpr uint32_t kTagLayoutDone = 0x44594c4c;  // "LLYD"
const std::vector<std::string> kPhases = {"import", "bsp", "layout", "records", "filter"};

std::string job_file(const std::string& job, const std::string& name) {
  return (fs::path(job) / name).string();
}

uint64_t dir_bytes(const std::string& dir) {
  uint64_t total = 0;
  std::error_code ec;
  for (auto& e : fs::recursive_directory_iterator(dir, ec))
    if (e.is_regular_file(ec)) total += e.file_size(ec);
  return total;
}

void remove_path(const std::string& p) {
  std::error_code ec;
  fs::remove_all(p, ec);
}

// Temporaries a killed process left (the default "<name>.tmp.<pid>" names), anywhere in the
// job directory (checkpoints in ckpt/, layout summaries, store manifests); the job lock is
// held, so no live process owns them.
uint64_t remove_stale_temporaries(const std::string& dir) {
  std::error_code ec;
  std::vector<fs::path> stale;
  for (auto it = fs::recursive_directory_iterator(dir, ec); !ec && it != fs::end(it);
       it.increment(ec))
    if (it->path().filename().string().find(".tmp.") != std::string::npos) {
      stale.push_back(it->path());
      if (it->is_directory(ec)) it.disable_recursion_pending();
    }
  for (auto& p : stale) fs::remove_all(p, ec);
  return stale.size();
}

// A leaf patch of a patch that lies near its block's border: its box and its neighbour margin
// (neighbour_tolerance local spacings, as the in-block neighbour test uses). Cross-block
// neighbours are found between these, not between whole-patch boxes: a merged patch can be a
// long arc whose box spans empty space (a C around the hole of a torus), and a whole-box test
// then pairs it with patches its points never come near. Every patch of the job keeps its
// border leaves in memory until the blocks are linked, so they are compact: the box as float
// offsets from the patch box's lo corner, rounded outwards (exact to ~1e-7 of the patch's
// extent, whatever the magnitude of the coordinates), and the margin rounded up.
struct BorderLeaf {
  float lo[3], hi[3];
  float margin;
};

float float_down(double x) {
  float f = static_cast<float>(x);
  return double(f) > x ? std::nextafter(f, -std::numeric_limits<float>::infinity()) : f;
}
float float_up(double x) {
  float f = static_cast<float>(x);
  return double(f) < x ? std::nextafter(f, std::numeric_limits<float>::infinity()) : f;
}

// A border leaf is kept when its box is within this many of its own margins of a split plane
// that bounds its block. Two leaves of different blocks are then paired when, on every axis,
// their gap is <= min(m_a + m_b, kBorderReach * min(m_a, m_b)): the in-block rule whenever the
// two spacings differ by less than a factor kBorderReach - 1, and never a pair whose leaves
// were not kept (the gap of a pair is at least each leaf's distance to the plane between them).
constexpr double kBorderReach = 4.0;
// Summary payload marker after (first block, block count): refuses summaries of the format
// before border leaves, so that a resumed older job redoes its layout instead of misreading.
constexpr uint32_t kSummaryFormat = 0x32555350;  // "PSU2"

struct PatchSummary {
  uint64_t begin = 0;
  uint32_t count = 0;
  uint32_t block = 0;
  Box3 box;
  geom::NormalCone cone;
  std::vector<uint32_t> neighbours;
  std::vector<BorderLeaf> border;  // in leaf order; empty when no leaf is near the border
};

bool boxes_touch(const Box3& a, const Box3& b, double tol) {
  for (int k = 0; k < 3; ++k)
    if (a.lo[k] > b.hi[k] + tol || b.lo[k] > a.hi[k] + tol) return false;
  return true;
}

Box3 leaf_box(const BorderLeaf& l, const Box3& patch_box) {
  Box3 b;
  for (int k = 0; k < 3; ++k) {
    b.lo[k] = patch_box.lo[k] + double(l.lo[k]);
    b.hi[k] = patch_box.lo[k] + double(l.hi[k]);
  }
  return b;
}

// Whether some border leaf of patch a and some of patch b pass the cross-block rule.
bool borders_touch(const PatchSummary& a, const PatchSummary& b) {
  for (const BorderLeaf& x : a.border) {
    const Box3 bx = leaf_box(x, a.box);
    for (const BorderLeaf& y : b.border) {
      const double mx = x.margin, my = y.margin;
      const double tol = std::min(mx + my, kBorderReach * std::min(mx, my));
      if (boxes_touch(bx, leaf_box(y, b.box), tol)) return true;
    }
  }
  return false;
}

// The split planes of the top tree that bound block b's cell: its points lie on one side of
// each (up to the store's position rounding).
struct CellPlane {
  int axis = 0;
  double split = 0;
  bool below = false;  // the block lies at coordinates <= split
};
std::vector<CellPlane> cell_planes(const bsp::BlockTree& tree, uint32_t b) {
  std::vector<CellPlane> planes;
  int32_t child = int32_t(tree.blocks[b]);
  for (int32_t up = tree.nodes[size_t(child)].parent; up >= 0;
       child = up, up = tree.nodes[size_t(up)].parent) {
    const bsp::BlockNode& n = tree.nodes[size_t(up)];
    planes.push_back({n.axis, n.split, n.left == child});
  }
  return planes;
}

// The leaves of `leaf_ids` within kBorderReach margins of a plane bounding the block, relative
// to `patch_box` (the box of the patch they make up).
std::vector<BorderLeaf> border_leaves(std::span<const uint32_t> leaf_ids,
                                      std::span<const layout::LeafPatch> leaves,
                                      std::span<const CellPlane> planes, const Box3& block_box,
                                      const Box3& patch_box, double tolerance) {
  std::vector<BorderLeaf> out;
  for (uint32_t l : leaf_ids) {
    const layout::LeafPatch& leaf = leaves[l];
    const double m = tolerance * leaf.spacing;
    for (const CellPlane& pl : planes) {
      const int a = pl.axis;
      // Slack for the rounding of positions between the stores (docs/store-format.md 3.3).
      const double slack = 1e-6 * (std::fabs(pl.split) + (block_box.hi[a] - block_box.lo[a]));
      const double d = pl.below ? pl.split - leaf.box.hi[a] : leaf.box.lo[a] - pl.split;
      if (d <= kBorderReach * m + slack) {
        BorderLeaf bl;
        for (int k = 0; k < 3; ++k) {
          bl.lo[k] = float_down(leaf.box.lo[k] - patch_box.lo[k]);
          bl.hi[k] = float_up(leaf.box.hi[k] - patch_box.lo[k]);
        }
        bl.margin = float_up(m);
        out.push_back(bl);
        break;
      }
    }
  }
  return out;
}

PreparedPatch prepared_from(const layout::PatchRecord& r) {
  PreparedPatch p;
  p.frame = r.frame;
  p.interior = r.interior;
  p.extended = r.extended;
  p.spacing = r.spacing;
  p.sda_rms = r.sda_rms;
  p.overlap_points = static_cast<uint32_t>(r.overlap_ids.size());
  return p;
}

nlohmann::ordered_json layout_params_json(const EngineParams& p) {
  nlohmann::ordered_json j;
  j["format"] = "specstream-job-layout";
  j["version"] = 1;
  j["block_points"] = p.block_points;
  j["leaf_min"] = p.spectral.layout.leaf_min;
  j["leaf_max"] = p.spectral.layout.leaf_max;
  j["max_aperture"] = p.spectral.layout.max_aperture;
  j["max_patch_points"] = p.spectral.layout.max_patch_points;
  j["max_patch_extent"] = p.spectral.layout.max_patch_extent;
  j["overlap"] = p.spectral.overlap;
  j["overlap_cone_widen"] = p.spectral.overlap_cone_widen;
  j["kappa"] = p.spectral.kappa;
  j["boundary"] = spectral::boundary_name(p.spectral.boundary);
  return j;
}

// Test hooks, from the environment: SPECSTREAM_TRACE=FILE keeps "<phase> <items>" of the
// newest item a phase finished in FILE (one pwrite, no fsync: it survives SIGKILL, which is
// what the crash tests need to measure the work a kill cost), and SPECSTREAM_KILL_AT=PHASE:N
// raises SIGKILL once the phase has finished N items (whitebox kill points).
class Hooks {
 public:
  Hooks() {
    if (const char* t = std::getenv("SPECSTREAM_TRACE"); t && *t)
      fd_ = ::open(t, O_WRONLY | O_CREAT | O_CLOEXEC, 0644);
    if (const char* t = std::getenv("SPECSTREAM_RESUME_LOG"); t && *t)
      log_fd_ = ::open(t, O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0644);
    if (const char* k = std::getenv("SPECSTREAM_KILL_AT"); k && *k) {
      std::string s(k);
      const size_t colon = s.find(':');
      if (colon != std::string::npos) {
        kill_phase_ = s.substr(0, colon);
        kill_at_ = std::strtoull(s.c_str() + colon + 1, nullptr, 10);
      }
    }
  }
  ~Hooks() {
    if (fd_ >= 0) ::close(fd_);
    if (log_fd_ >= 0) ::close(log_fd_);
  }
  // A phase starts (or continues) at item `from`: one line "<phase> <from>" appended to
  // SPECSTREAM_RESUME_LOG, so a test can measure the work a kill cost.
  void start(const std::string& phase, uint64_t from) {
    if (log_fd_ < 0) return;
    const std::string line = phase + " " + std::to_string(from) + "\n";
    [[maybe_unused]] ssize_t w = ::write(log_fd_, line.data(), line.size());
  }
  void step(const std::string& phase, uint64_t items) {
    if (fd_ >= 0) {
      char buf[64];
      std::memset(buf, ' ', sizeof buf);
      const int n = std::snprintf(buf, sizeof buf, "%s %llu", phase.c_str(),
                                  static_cast<unsigned long long>(items));
      buf[n] = ' ';
      buf[63] = '\n';
      [[maybe_unused]] ssize_t w = ::pwrite(fd_, buf, sizeof buf, 0);
    }
    if (!kill_phase_.empty() && phase == kill_phase_ && items >= kill_at_) ::raise(SIGKILL);
  }

 private:
  int fd_ = -1, log_fd_ = -1;
  std::string kill_phase_;
  uint64_t kill_at_ = 0;
};

// What every phase gets: where, with what budget, and the journal (null for the commands that
// are not resumable: `filter JOB OUT` on an existing layout).
struct Ctx {
  std::string dir;
  EngineParams params;
  MemoryPlan plan;
  Journal* journal = nullptr;
  detail::PeakSampler* sampler = nullptr;
  std::vector<std::string>* notes = nullptr;
  Hooks hooks;
  void note(const std::string& s) {
    if (notes) notes->push_back(s);
  }
};

// Tries the newest few checkpoints of a phase, newest first; `resume` throws FormatError when
// the state (or what it points at) is damaged, and an older checkpoint is tried.
template <class Resume>
bool resume_phase(Ctx& c, const std::string& phase, int tries, Resume&& resume) {
  if (!c.journal) return false;
  auto list = c.journal->units(phase);
  int tried = 0;
  for (auto it = list.rbegin(); it != list.rend() && tried < tries; ++it, ++tried) {
    auto blob = c.journal->load(*it);
    if (!blob) {
      c.note(phase + ": checkpoint " + it->file + " is missing or damaged; trying an older one");
      continue;
    }
    try {
      resume(*blob, *it);
      return true;
    } catch (const Interrupted&) {
      throw;
    } catch (const Error& e) {
      // Damaged or missing state (a temporary an earlier failure removed, a flipped bit):
      // an older checkpoint, or the phase from its start.
      c.note(phase + ": cannot continue from unit " + std::to_string(it->unit) + ": " + e.what());
    }
  }
  if (!list.empty()) c.note(phase + ": no usable checkpoint; the phase starts over");
  return false;
}

// In a journaled run a writer that is unwound by an error keeps its temporary (as a killed
// process would), so the resume continues from its last checkpoint instead of redoing the
// phase; without a journal the writer's destructor removes it as usual.
template <class Writer>
class KeepOnError {
 public:
  KeepOnError(const Ctx& c, std::unique_ptr<Writer>& w)
      : writer_(w), keep_(c.journal != nullptr), exceptions_(std::uncaught_exceptions()) {}
  ~KeepOnError() {
    if (keep_ && writer_ && std::uncaught_exceptions() > exceptions_) {
      try {
        writer_->abandon();
      } catch (...) {
      }
    }
  }

 private:
  std::unique_ptr<Writer>& writer_;
  bool keep_;
  int exceptions_;
};

// ---- import --------------------------------------------------------------------------------
uint64_t phase_import(Ctx& c, const std::string& input, const std::string& store_dir,
                      PhaseReport& pr) {
  const std::string partial = store_dir + ".partial";
  auto reader = io::open_point_reader(input);
  store::WriterOptions wo;
  wo.temp_dir = partial;
  std::unique_ptr<store::StoreWriter> writer;
  uint64_t consumed = 0, unit = 0;
  resume_phase(c, "import", 3, [&](const std::string& blob, const JournalEntry& e) {
    BlobReader r(blob, kTagImport, job_file(c.dir, e.file));
    const uint64_t n = r.u64();
    const std::string ws = r.str();
    r.expect_end();
    writer = store::StoreWriter::resume(store_dir, ws, wo);
    consumed = n;
    unit = e.unit + 1;
  });
  if (writer) {
    reader->skip(consumed);
    pr.resumed_from = consumed;
  } else {
    remove_path(partial);
    remove_path(store_dir);
    writer = std::make_unique<store::StoreWriter>(store_dir, reader->info().attributes, wo);
  }
  KeepOnError keep(c, writer);
  c.hooks.start("import", consumed);
  Progress progress("import", reader->info().count.value_or(0), "points");
  progress.resume_from(consumed);
  const uint64_t per_unit = std::max<uint64_t>(1, c.params.unit_points);
  uint64_t next_unit_end = (consumed / per_unit + 1) * per_unit;
  auto checkpoint = [&] {
    BlobWriter w(kTagImport);
    w.u64(consumed);
    w.str(writer->checkpoint());
    c.journal->record("import", unit++, w.finish());
  };
  std::vector<Point> batch(65536);
  while (size_t n = reader->read(batch.data(), batch.size())) {
    writer->append(batch.data(), n);
    consumed += n;
    progress.advance(n);
    c.hooks.step("import", consumed);
    if (consumed >= next_unit_end) {
      checkpoint();
      next_unit_end = (consumed / per_unit + 1) * per_unit;
    }
    if (interrupt_signal()) {
      checkpoint();
      throw_if_interrupted();
    }
  }
  writer->commit();
  progress.finish();
  pr.items = consumed;
  c.journal->record_done("import");
  return reader->dropped_points();
}

// ---- bsp -------------------------------------------------------------------------------------
// The out-of-core BSP build journals its own units (bsp/out_of_core.hpp): this is the job's side
// of it. Its partition files live in bsp.partitions/ and its output store's temporary is
// bsp.store.partial, fixed names a later process finds.
class BspJournal : public bsp::BuildJournal {
 public:
  explicit BspJournal(Ctx& c) : c_(c) {}
  bool resume(const std::function<void(const std::string&)>& try_state) override {
    return resume_phase(c_, "bsp", 3, [&](const std::string& blob, const JournalEntry& e) {
      try_state(blob);
      unit_ = e.unit + 1;
    });
  }
  void checkpoint(const std::string& state) override { c_.journal->record("bsp", unit_++, state); }
  void started(uint64_t from) override { c_.hooks.start("bsp", from); }
  void step(uint64_t items) override { c_.hooks.step("bsp", items); }
  void note(const std::string& text) override { c_.note(text); }

 private:
  Ctx& c_;
  uint64_t unit_ = 0;
};

bsp::BlockTree phase_bsp(Ctx& c, const std::string& input_store, LayoutReport& report,
                         PhaseReport& pr) {
  const std::string bsp_store = job_file(c.dir, "bsp.store");
  const std::string parts = job_file(c.dir, "bsp.partitions");
  remove_path(job_file(c.dir, "tmp"));  // the private temporaries of an older version
  if (!c.journal) remove_path(bsp_store);
  bsp::BlockTree tree;
  bsp::BuildStats st;
  {
    store::ReaderOptions ro;
    ro.cache_bytes = std::min<uint64_t>(c.plan.chunk_cache, 64ull << 20);
    store::StoreReader input(input_store, ro);
    if (!(input.attributes() & kAttrNormal))
      throw Error(input_store +
                  ": the points have no normals; spectral processing needs a "
                  "normal per point (`specstream import --estimate-normals` makes them)");
    if (input.count() == 0) throw Error(input_store + ": the store holds no points");
    bsp::BlockParams bp;
    bp.block_points = c.params.block_points;
    const uint64_t memory = std::max(c.plan.bsp_buffers, bsp::min_memory_bytes(input, bp));
    if (c.journal) {
      BspJournal journal(c);
      bsp::ResumeOptions ro2;
      ro2.journal = &journal;
      ro2.unit_points = std::max<uint64_t>(1, c.params.unit_points);
      tree = bsp::build_blocks(input, bsp_store, bp, memory, parts, ro2, &st);
    } else {
      c.hooks.start("bsp", 0);
      tree = bsp::build_blocks(input, bsp_store, bp, memory, job_file(c.dir, "tmp"), &st);
    }
  }
  bsp::write_block_tree(tree, job_file(c.dir, "blocks.bin"));
  remove_path(parts);
  remove_path(job_file(c.dir, "tmp"));
  if (c.journal) c.journal->record_done("bsp");
  c.hooks.step("bsp", st.items + 1);
  pr.items = st.items;
  pr.resumed_from = st.resumed_from_items;
  report.points = tree.points;
  report.blocks = tree.block_count();
  report.seconds_bsp_split = st.seconds_split;
  report.seconds_bsp_distribute = st.seconds_distribute;
  report.seconds_bsp_blocks = st.seconds_emit;
  report.bsp_passes = st.passes;
  report.bsp_refine_passes = st.refine_passes;
  report.bsp_streamed_nodes = st.out_of_core_nodes;
  return tree;
}

// ---- layout ----------------------------------------------------------------------------------
struct LayoutState {
  std::vector<PatchSummary> patches;
  std::vector<uint32_t> block_first_patch;  // per block, then the total
  double spacing_sum = 0;
  uint64_t spacing_n = 0;
};

std::string summary_name(uint32_t first_block) {
  char buf[48];
  std::snprintf(buf, sizeof buf, "layout/summary-%06u.bin", first_block);
  return buf;
}

// The patch summaries of blocks [first, first + n): what the later phases need of the layout.
std::string encode_summaries(const LayoutState& s, uint32_t first, uint32_t n) {
  BlobWriter w(kTagSummary);
  w.u32(first);
  w.u32(n);
  w.u32(kSummaryFormat);
  const uint32_t p0 = s.block_first_patch[first];
  const uint32_t p1 = first + n < s.block_first_patch.size()
                          ? s.block_first_patch[first + n]
                          : static_cast<uint32_t>(s.patches.size());
  w.u32(p0);
  w.u32(p1 - p0);
  for (uint32_t b = first; b < first + n; ++b) w.u32(s.block_first_patch[b]);
  for (uint32_t i = p0; i < p1; ++i) {
    const PatchSummary& p = s.patches[i];
    w.u64(p.begin);
    w.u32(p.count);
    w.u32(p.block);
    w.pod(p.box);
    w.f64(p.cone.axis.x());
    w.f64(p.cone.axis.y());
    w.f64(p.cone.axis.z());
    w.f64(p.cone.half_angle);
    w.vec(p.neighbours);
    w.vec(p.border);
  }
  return w.finish();
}

// Appends the summaries of one file; returns the number of blocks it held.
uint32_t decode_summaries(const std::string& blob, const std::string& what, uint32_t first,
                          LayoutState& s) {
  BlobReader r(blob, kTagSummary, what);
  if (r.u32() != first) throw FormatError(what + ": summary of other blocks");
  const uint32_t n = r.u32();
  if (r.u32() != kSummaryFormat)
    throw FormatError(what + ": patch summary of an older format (no border leaves)");
  const uint32_t p0 = r.u32(), np = r.u32();
  if (p0 != s.patches.size()) throw FormatError(what + ": patch ids do not follow on");
  for (uint32_t b = 0; b < n; ++b) s.block_first_patch.push_back(r.u32());
  for (uint32_t i = 0; i < np; ++i) {
    PatchSummary p;
    p.begin = r.u64();
    p.count = r.u32();
    p.block = r.u32();
    p.box = r.pod<Box3>();
    const double x = r.f64(), y = r.f64(), z = r.f64();
    p.cone.axis = Eigen::Vector3d(x, y, z);
    p.cone.half_angle = r.f64();
    p.neighbours = r.vec<uint32_t>();
    p.border = r.vec<BorderLeaf>();
    s.patches.push_back(std::move(p));
  }
  r.expect_end();
  return n;
}

void write_file_atomic(const std::string& path, const std::string& bytes) {
  fileio::AtomicFile f(path);
  f.write(bytes.data(), bytes.size());
  f.commit();
}

// Reads the summary files covering blocks [0, blocks); FormatError if one is missing/damaged.
LayoutState load_summaries(const std::string& dir, uint32_t blocks) {
  LayoutState s;
  uint32_t b = 0;
  while (b < blocks) {
    const std::string path = job_file(dir, summary_name(b));
    if (!fs::exists(path)) throw FormatError(path + ": missing");
    const uint32_t n = decode_summaries(fileio::read_file(path), path, b, s);
    if (n == 0) throw FormatError(path + ": holds no blocks");
    b += n;
  }
  if (b != blocks)
    throw FormatError(dir + "/layout: summaries cover " + std::to_string(b) + " blocks, not " +
                      std::to_string(blocks));
  s.block_first_patch.push_back(static_cast<uint32_t>(s.patches.size()));
  return s;
}

// The layout of a finished layout phase: the summaries and the spacing of its done blob.
LayoutState load_layout_state(const std::string& dir, const Journal& journal, uint32_t blocks) {
  LayoutState st = load_summaries(dir, blocks);
  const JournalEntry* done = nullptr;
  for (const auto& e : journal.entries())
    if (e.phase == "layout" && e.unit == kPhaseDone) done = &e;
  auto blob = done ? journal.load(*done) : std::nullopt;
  if (!blob) throw FormatError(job_file(dir, "ckpt/layout-done.bin") + ": missing or damaged");
  BlobReader r(*blob, kTagLayoutDone, job_file(dir, done->file));
  st.spacing_sum = r.f64();
  st.spacing_n = r.u64();
  r.expect_end();
  return st;
}

uint32_t blocks_in_flight(const EngineParams& p) {
  // A block in flight holds its points twice (as read, and in patch order) plus the layout's
  // own arrays: about 200 bytes a point.
  const uint64_t per_block = uint64_t(p.block_points) * 200;
  return static_cast<uint32_t>(std::clamp<uint64_t>(p.memory / 4 / std::max<uint64_t>(1, per_block),
                                                    1, detail::worker_threads() + 1));
}

LayoutState phase_layout(Ctx& c, const bsp::BlockTree& tree, LayoutReport& report,
                         PhaseReport& pr) {
  // Each block's arrays are allocated and freed on every thread (core/memory.hpp): a
  // sixteenth of the budget, at most 64 MiB (the size of a thread's heap), stays with them.
  // In a whole run the phases before had already raised glibc's own thresholds that far; a
  // job resumed at its layout started from the defaults and faulted its pages in again block
  // after block (20 M points: layout phase 7.5 s with 0.52-0.57 M page faults, 5.0 s with
  // 0.03-0.05 M with this; a whole run is the same, 18.8 / 18.5 s).
  const RetainedHeapTop retained(size_t(std::min<uint64_t>(c.params.memory / 16, 64ull << 20)));
  const std::string bsp_store = job_file(c.dir, "bsp.store");
  const std::string points_store = job_file(c.dir, "points.store");
  const std::string partial = points_store + ".partial";
  fileio::make_dirs(job_file(c.dir, "layout"));
  const uint32_t nblocks = tree.block_count();

  store::ReaderOptions ro;
  const uint32_t flight = blocks_in_flight(c.params);
  ro.cache_bytes =
      std::min<uint64_t>(c.plan.chunk_cache, uint64_t(flight + 1) * 65536 * sizeof(Point) + 4096);
  store::StoreReader bsp_points(bsp_store, ro);
  bsp::check_tree_matches_store(tree, bsp_points, job_file(c.dir, "blocks.bin"));
  store::WriterOptions wo;
  wo.store_id = bsp_points.store_id() ^ 0x5bd1e9955bd1e995ull;
  wo.batch_chunks = 1;  // compression runs behind the layout; a deeper queue only costs memory
  // Small chunks: patches read a few thousand points at random places, and every decoded
  // chunk a patch in flight holds counts against the budget whether the cache kept it or not.
  wo.chunk_points = 16384;
  wo.temp_dir = partial;

  LayoutState st;
  std::unique_ptr<store::StoreWriter> writer;
  uint32_t next_block = 0;
  uint64_t written = 0, unit = 0;
  resume_phase(c, "layout", 3, [&](const std::string& blob, const JournalEntry& e) {
    BlobReader r(blob, kTagLayout, job_file(c.dir, e.file));
    const uint32_t nb = r.u32();
    const uint64_t w = r.u64();
    const double ss = r.f64();
    const uint64_t sn = r.u64();
    const std::string ws = r.str();
    r.expect_end();
    LayoutState loaded = load_summaries(c.dir, nb);
    loaded.block_first_patch.pop_back();
    writer = store::StoreWriter::resume(points_store, ws, wo);
    st = std::move(loaded);
    st.spacing_sum = ss;
    st.spacing_n = sn;
    next_block = nb;
    written = w;
    unit = e.unit + 1;
  });
  if (!writer) {
    remove_path(partial);
    remove_path(points_store);
    remove_path(job_file(c.dir, "layout"));
    fileio::make_dirs(job_file(c.dir, "layout"));
    writer = std::make_unique<store::StoreWriter>(points_store, bsp_points.attributes(), wo);
  }
  KeepOnError keep(c, writer);
  pr.resumed_from = next_block;
  pr.items = nblocks;
  c.hooks.start("layout", next_block);
  uint32_t unit_first_block = next_block;
  auto checkpoint = [&](uint32_t blocks_done) {
    if (!c.journal) return;
    if (blocks_done > unit_first_block)
      write_file_atomic(job_file(c.dir, summary_name(unit_first_block)),
                        encode_summaries(st, unit_first_block, blocks_done - unit_first_block));
    BlobWriter w(kTagLayout);
    w.u32(blocks_done);
    w.u64(written);
    w.f64(st.spacing_sum);
    w.u64(st.spacing_n);
    w.str(writer->checkpoint());
    c.journal->record("layout", unit++, w.finish());
    unit_first_block = blocks_done;
  };

  const uint32_t unit_blocks =
      static_cast<uint32_t>(std::max<uint64_t>(1, c.params.unit_points / c.params.block_points));
  struct Made {
    uint32_t id = 0;
    std::vector<Point> ordered;
    std::vector<PatchSummary> patches;  // block-local patch ids in neighbours, begin relative
    double spacing_sum = 0;
    uint64_t spacing_n = 0;
    double seconds_clustering = 0, seconds_merging = 0;
  };
  Progress progress("layout", tree.points, "points");
  progress.resume_from(next_block < nblocks ? tree.block_node(next_block).begin : tree.points);
  ordered_stream<Made>(
      next_block, nblocks, flight,
      [&](uint32_t b) {
        auto m = std::make_shared<Made>();
        m->id = b;
        const bsp::BlockNode& node = tree.block_node(b);
        std::vector<Point> block;
        block.reserve(node.count());
        read_range(bsp_points, node.begin, node.count(), block);
        layout::PatchLayout lay = layout::build_layout(block, c.params.spectral.layout);
        m->seconds_clustering = lay.stats.seconds_clustering;
        m->seconds_merging = lay.stats.seconds_merging + lay.stats.seconds_neighbours;
        for (const auto& leaf : lay.leaves) {
          m->spacing_sum += leaf.spacing;
          ++m->spacing_n;
        }
        m->ordered.reserve(block.size());
        const std::vector<CellPlane> planes = cell_planes(tree, b);
        uint64_t local = 0;
        for (const layout::Patch& p : lay.patches) {
          for (uint32_t i : p.points) m->ordered.push_back(block[i]);
          PatchSummary s;
          s.begin = local;
          s.count = static_cast<uint32_t>(p.points.size());
          s.block = b;
          s.box = p.box;
          s.cone = p.cone;
          s.neighbours = p.neighbours;
          s.border = border_leaves(p.leaves, lay.leaves, planes, node.box, p.box,
                                   c.params.spectral.layout.neighbour_tolerance);
          local += p.points.size();
          m->patches.push_back(std::move(s));
        }
        return m;
      },
      [&](Made& m) {
        const uint32_t base = static_cast<uint32_t>(st.patches.size());
        st.block_first_patch.push_back(base);
        for (PatchSummary& s : m.patches) {
          s.begin += written;
          for (uint32_t& nb : s.neighbours) nb += base;
          st.patches.push_back(std::move(s));
        }
        writer->append(m.ordered.data(), m.ordered.size());
        written += m.ordered.size();
        st.spacing_sum += m.spacing_sum;
        st.spacing_n += m.spacing_n;
        report.seconds_clustering += m.seconds_clustering;
        report.seconds_merging += m.seconds_merging;
        progress.advance(m.ordered.size());
        const uint32_t done = m.id + 1;
        c.hooks.step("layout", done);
        if (done < nblocks && (done % unit_blocks == 0 || interrupt_signal())) checkpoint(done);
        throw_if_interrupted();
      });
  if (c.journal && nblocks > unit_first_block)
    write_file_atomic(job_file(c.dir, summary_name(unit_first_block)),
                      encode_summaries(st, unit_first_block, nblocks - unit_first_block));
  writer->commit();
  progress.finish();
  st.block_first_patch.push_back(static_cast<uint32_t>(st.patches.size()));
  if (c.journal) {
    // The mean leaf spacing of the layout, beside the summaries. (It once decided the
    // cross-block neighbour tolerance; the border leaves carry their own margins now, and it
    // stays in the done blob as a record of the layout.)
    BlobWriter w(kTagLayoutDone);
    w.f64(st.spacing_sum);
    w.u64(st.spacing_n);
    c.journal->record_done("layout", w.finish());
  }
  remove_path(bsp_store);  // points.store holds the same points in the final order
  return st;
}

// Neighbours across block borders: patches of adjacent blocks with a pair of border leaves
// that pass the cross-block rule (see kBorderReach), the leaf-level test the in-block layout
// makes. Whole-patch boxes only prune. Cheap, so it is recomputed rather than journaled; the
// border leaves are dropped afterwards.
uint64_t link_blocks(const bsp::BlockTree& tree, LayoutState& st) {
  auto& patches = st.patches;
  std::vector<double> reach(patches.size(), 0.0);  // largest border margin of each patch
  double widest = 0;
  for (size_t i = 0; i < patches.size(); ++i) {
    for (const BorderLeaf& l : patches[i].border) reach[i] = std::max<double>(reach[i], l.margin);
    widest = std::max(widest, reach[i]);
  }
  uint64_t pairs = 0;
  const auto& first = st.block_first_patch;
  for (auto [a, b] : tree.adjacent_blocks(2.0 * widest)) {
    for (uint32_t i = first[a]; i < first[a + 1]; ++i) {
      if (patches[i].border.empty()) continue;
      for (uint32_t j = first[b]; j < first[b + 1]; ++j)
        if (!patches[j].border.empty() &&
            boxes_touch(patches[i].box, patches[j].box, reach[i] + reach[j]) &&
            borders_touch(patches[i], patches[j])) {
          patches[i].neighbours.push_back(j);
          patches[j].neighbours.push_back(i);
          ++pairs;
        }
    }
  }
  for (auto& p : patches) {
    std::vector<BorderLeaf>().swap(p.border);
    std::sort(p.neighbours.begin(), p.neighbours.end());
    p.neighbours.erase(std::unique(p.neighbours.begin(), p.neighbours.end()), p.neighbours.end());
  }
  return pairs;
}

// True when patch i ends a unit: its points cross a multiple of unit_points.
bool ends_unit(uint64_t begin, uint64_t count, uint64_t per_unit) {
  return (begin + count) / per_unit > begin / per_unit;
}

// ---- records ---------------------------------------------------------------------------------
void phase_records(Ctx& c, const LayoutState& st, LayoutReport& report, PhaseReport& pr) {
  const std::string records_path = job_file(c.dir, "patches.rec");
  const std::string partial = records_path + ".partial";
  const auto& patches = st.patches;
  const uint32_t count = static_cast<uint32_t>(patches.size());
  store::ReaderOptions ro;
  ro.cache_bytes = c.plan.chunk_cache;
  store::StoreReader pts(job_file(c.dir, "points.store"), ro);

  std::unique_ptr<layout::PatchRecordWriter> writer;
  uint32_t next = 0;
  uint64_t overlap_total = 0, unit = 0;
  resume_phase(c, "records", 3, [&](const std::string& blob, const JournalEntry& e) {
    BlobReader r(blob, kTagRecords, job_file(c.dir, e.file));
    const uint32_t n = r.u32();
    const uint64_t ov = r.u64();
    const std::string ws = r.str();
    r.expect_end();
    if (n > count) throw FormatError(job_file(c.dir, e.file) + ": more patches than the layout");
    writer = layout::PatchRecordWriter::resume(records_path, ws, partial);
    next = n;
    overlap_total = ov;
    unit = e.unit + 1;
  });
  if (!writer) {
    remove_path(partial);
    remove_path(records_path);
    writer = std::make_unique<layout::PatchRecordWriter>(records_path, pts.store_id(), partial);
  }
  KeepOnError keep(c, writer);
  pr.resumed_from = next;
  pr.items = count;
  c.hooks.start("records", next);
  auto checkpoint = [&](uint32_t done) {
    if (!c.journal) return;
    BlobWriter w(kTagRecords);
    w.u32(done);
    w.u64(overlap_total);
    w.str(writer->checkpoint());
    c.journal->record("records", unit++, w.finish());
  };
  tbb::enumerable_thread_specific<PatchScratch> scratch;
  // Per-thread buffers of the gather, reused from patch to patch (no per-patch allocation).
  struct RecordScratch {
    std::vector<Point> interior;
    std::vector<std::shared_ptr<const store::DecodedChunk>> held;
    std::vector<std::span<const Point>> spans;
    std::vector<uint64_t> span_first;
    std::vector<uint32_t> picked;
  };
  tbb::enumerable_thread_specific<RecordScratch> record_scratch;
  struct Made {
    uint32_t id = 0;
    layout::PatchRecord record;
  };
  Progress progress("records", count, "patches");
  progress.resume_from(next);
  const uint64_t per_unit = std::max<uint64_t>(1, c.params.unit_points);
  ordered_stream<Made>(
      next, count, c.plan.in_flight,
      [&](uint32_t id) {
        auto m = std::make_shared<Made>();
        m->id = id;
        const PatchSummary& s = patches[id];
        RecordScratch& rs = record_scratch.local();
        rs.interior.clear();
        read_range(pts, s.begin, s.count, rs.interior);
        // The neighbours' points are not copied: the candidates are spans into the decoded
        // chunks (held until the fit is done), each with the store index of its first point.
        rs.held.clear();
        rs.spans.clear();
        rs.span_first.clear();
        for (uint32_t nb : s.neighbours)
          range_spans(pts, patches[nb].begin, patches[nb].count, rs.held, rs.spans, rs.span_first);
        PreparedPatch prep;
        std::vector<uint32_t>& picked = rs.picked;
        layout::PatchRecord& r = m->record;
        PatchScratch& sc = scratch.local();
        fit_patch(rs.interior, s.cone, std::span<const std::span<const Point>>(rs.spans),
                  c.params.spectral, sc, prep, r.grid, picked);
        build_blend_weights(rs.interior, prep, c.params.spectral, {r.grid.nu, r.grid.nv}, sc,
                            r.weight);
        r.id = id;
        r.frame = prep.frame;
        r.interior = prep.interior;
        r.extended = prep.extended;
        r.spacing = prep.spacing;
        r.cone = s.cone;
        r.sda_rms = prep.sda_rms;
        r.interior_ranges = {{s.begin, s.count}};
        r.overlap_ids.reserve(picked.size());
        {
          // picked is ascending over the concatenated spans: walk them alongside.
          size_t span = 0;
          uint64_t span_start = 0;  // index in the concatenation of spans[span]'s first point
          for (uint32_t k : picked) {
            while (k >= span_start + rs.spans[span].size()) span_start += rs.spans[span++].size();
            r.overlap_ids.push_back(rs.span_first[span] + (k - span_start));
          }
        }
        rs.held.clear();
        r.neighbours = s.neighbours;
        return m;
      },
      [&](const Made& m) {
        writer->append(m.record);
        overlap_total += m.record.overlap_ids.size();
        progress.advance(1);
        const uint32_t done = m.id + 1;
        c.hooks.step("records", done);
        const PatchSummary& s = patches[m.id];
        if (done < count && (ends_unit(s.begin, s.count, per_unit) || interrupt_signal()))
          checkpoint(done);
        throw_if_interrupted();
      });
  writer->commit();
  progress.finish();
  report.overlap_points = overlap_total;
  if (c.journal) c.journal->record_done("records");
}

// ---- filter ----------------------------------------------------------------------------------
FilterReport phase_filter(Ctx& c, const std::string& output, const spectral::FilterChain& chain,
                          bool ascii, PhaseReport* pr) {
  // Its cached blocks of mixed sizes and lifetimes would fragment the heap, and what the
  // phases before it (in a whole run) left free there would stay resident under its own peak
  // (core/memory.hpp).
  release_free_heap();
  limit_heap_fragmentation();
  layout::PatchRecordReader records(job_file(c.dir, "patches.rec"));
  store::ReaderOptions ro;
  ro.cache_bytes = c.plan.chunk_cache;
  store::StoreReader pts(job_file(c.dir, "points.store"), ro);
  if (records.file_id() != pts.store_id())
    throw Error(c.dir + ": patches.rec does not belong to points.store (different ids)");
  const uint32_t count = records.count();

  // A patch's filtered surface, with the ids of the points its overlap took in, and what the
  // patch needs of its record when its own turn comes: a surface made earlier for a neighbour
  // spares the patch a second read and decompression of its record.
  struct Surface {
    blend::PatchSurface surface;
    std::vector<uint64_t> overlap_ids;
    std::vector<uint32_t> asked_by;  // the patches that need it: itself and its neighbours
    std::vector<uint32_t> neighbours;
    std::vector<layout::PointRange> interior_ranges;
    double sda_rms = 0;
  };
  // Records are read into recycled objects whose vectors keep their capacity: under the
  // phase's 64 KiB mmap threshold a fresh grid or id list of a large patch is a fresh mapping,
  // zeroed, faulted in page by page and unmapped with a TLB shootdown. (Recycling the cached
  // surfaces too was tried: their capacities grow to the largest patch's, the cache, which
  // counts capacity, holds fewer of them, and 16 % more surfaces were made again.) Scratch
  // above kScratchKeepBytes is not kept.
  detail::Recycler<layout::PatchRecord> record_pool(size_t(c.plan.in_flight) + 2);
  detail::NextUseCache<Surface> surfaces(c.plan.surface_cache);
  auto asked_by = [](const Surface& s) -> const std::vector<uint32_t>& { return s.asked_by; };
  // Stage times (thread nanoseconds) and per-patch figures for the report. A surface's
  // Parseval estimate is the same whichever time it is made, so keeping the last one per
  // patch id is deterministic whatever the cache did.
  std::atomic<uint64_t> ns_read{0}, ns_dft{0}, ns_filter{0}, ns_blend{0}, ns_write{0};
  auto ns_since = [](Clock::time_point t0) {
    return uint64_t(
        std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now() - t0).count());
  };
  std::vector<float> parseval(count, -1.0f);
  std::vector<uint32_t> grid_nodes(count, 0);
  auto surface_from = [&](const layout::PatchRecord& r) {
    auto s = std::make_shared<Surface>();
    thread_local spectral::Spectrum spectrum;
    auto t0 = Clock::now();
    spectral::FftEngine::instance().forward(r.grid, spectrum, c.params.spectral.boundary);
    ns_dft += ns_since(t0);
    t0 = Clock::now();
    double change = 0;
    filtered_surface(prepared_from(r), spectrum, r.weight, chain, s->surface, &change);
    trim_scratch(spectrum.c);
    ns_filter += ns_since(t0);
    parseval[r.id] = float(change);
    grid_nodes[r.id] = uint32_t(r.grid.size());
    s->overlap_ids.assign(r.overlap_ids.begin(), r.overlap_ids.end());
    detail::patch_and_neighbours(r.id, r.neighbours, s->asked_by);
    s->neighbours.assign(r.neighbours.begin(), r.neighbours.end());
    s->interior_ranges.assign(r.interior_ranges.begin(), r.interior_ranges.end());
    s->sda_rms = r.sda_rms;
    return std::shared_ptr<const Surface>(std::move(s));
  };
  auto make_surface = [&](uint32_t id) {
    layout::PatchRecord r = record_pool.take();
    const auto t0 = Clock::now();
    records.read(id, r);
    ns_read += ns_since(t0);
    auto s = surface_from(r);
    trim_scratch(r.grid.h);
    trim_scratch(r.weight.h);
    trim_scratch(r.overlap_ids);
    record_pool.give(std::move(r));
    return s;
  };
  auto surface_bytes = [](const Surface& s) {
    return sizeof(Surface) + 4 * (s.surface.height.h.capacity() + s.surface.weight.h.capacity()) +
           8 * s.overlap_ids.capacity() + 4 * (s.asked_by.capacity() + s.neighbours.capacity()) +
           sizeof(layout::PointRange) * s.interior_ranges.capacity();
  };

  io::WriteOptions wo;
  wo.ascii = ascii;
  wo.attributes = pts.attributes();
  const bool resumable = c.journal != nullptr;
  if (resumable) wo.temp_path = output + ".partial";
  std::unique_ptr<io::PointWriter> writer;
  FilterReport report;
  report.points = pts.count();
  report.patches = count;
  uint32_t next = 0;
  uint64_t unit = 0;
  resume_phase(c, "filter", 3, [&](const std::string& blob, const JournalEntry& e) {
    BlobReader r(blob, kTagFilter, job_file(c.dir, e.file));
    const uint32_t n = r.u32();
    const uint64_t refits = r.u64();
    const std::string ws = r.str();
    r.expect_end();
    if (n > count) throw FormatError(job_file(c.dir, e.file) + ": more patches than the records");
    writer = io::resume_point_writer(output, wo, pts.count(), ws);
    next = n;
    report.refitted_normals = refits;
    unit = e.unit + 1;
  });
  if (!writer) {
    if (resumable) remove_path(wo.temp_path);
    writer = io::create_point_writer(output, wo, pts.count());
  }
  KeepOnError keep(c, writer);
  if (pr) {
    pr->resumed_from = next;
    pr->items = count;
  }
  c.hooks.start("filter", next);
  auto checkpoint = [&](uint32_t done) {
    if (!c.journal) return;
    BlobWriter w(kTagFilter);
    w.u32(done);
    w.u64(report.refitted_normals);
    w.str(writer->checkpoint());
    c.journal->record("filter", unit++, w.finish());
  };
  // A patch's output points live in buffers recycled from patch to patch (at most one per
  // patch in flight is kept): a fresh buffer of ~150 KB would be a fresh mapping, faulted in
  // page by page, under the heap limit above.
  using BufferPool = detail::Recycler<std::vector<Point>>;
  BufferPool buffers(size_t(c.plan.in_flight) + 2);
  struct Out {
    uint32_t id = 0;
    std::vector<Point> points;
    uint64_t refits = 0;
    uint64_t end = 0;  // store index after the patch's last point
    double sda_rms = 0;
    BufferPool* pool = nullptr;
    ~Out() {
      if (pool) pool->give(std::move(points));
    }
  };
  Progress progress("filter", pts.count(), "points");
  if (next > 0) {
    layout::PatchRecord r;
    records.read(next - 1, r);
    const auto& last = r.interior_ranges.back();
    progress.resume_from(last.begin + last.count);
  }
  const uint64_t per_unit = std::max<uint64_t>(1, c.params.unit_points);
  std::vector<uint32_t> patch_sizes;  // of the patches written in this run, in order
  double sda_se = 0;
  // Per thread: the blender's scratch, and a patch's points and results as it blends them
  // (taken after the surface waits, so no other patch's task can run on the thread meanwhile).
  struct Blend {
    blend::PatchBlender blender;
    blend::Cover cover;
    std::vector<const blend::PatchSurface*> others;
    std::vector<Eigen::Vector3d> x;
    std::vector<blend::BlendedPoint> blended;
  };
  tbb::enumerable_thread_specific<Blend> blend_scratch;
  ordered_stream<Out>(
      next, count, c.plan.in_flight,
      [&](uint32_t id) {
        auto out = std::make_shared<Out>();
        out->id = id;
        out->points = buffers.take();
        out->points.clear();
        out->pool = &buffers;
        // (The patch's record is read only when its surface is not cached.) The patches in
        // flight are mostly neighbours of one another, so a surface this one needs is often
        // being made by another thread: it is waited for last, after every surface this
        // thread can make or find meanwhile (waiting first left a core idle for 7 % of the
        // phase at 200 M points).
        auto home = surfaces.get(
            id, id, [&] { return make_surface(id); }, asked_by, surface_bytes);
        out->sda_rms = home->sda_rms;
        std::vector<std::shared_ptr<const Surface>> nbs;
        const std::vector<uint32_t>& nb_ids = home->neighbours;
        nbs.reserve(nb_ids.size());
        bool deferred = false;
        for (uint32_t nb : nb_ids) {
          nbs.push_back(surfaces.get(
              nb, id, [&] { return make_surface(nb); }, asked_by, surface_bytes, false));
          deferred |= !nbs.back();
        }
        if (deferred)
          for (size_t k = 0; k < nb_ids.size(); ++k)
            if (!nbs[k])
              nbs[k] = surfaces.get(
                  nb_ids[k], id, [&] { return make_surface(nb_ids[k]); }, asked_by, surface_bytes);
        auto t0 = Clock::now();
        const auto& ranges = home->interior_ranges;
        for (const auto& range : ranges) read_range(pts, range.begin, range.count, out->points);
        ns_read += ns_since(t0);
        t0 = Clock::now();
        out->end = ranges.back().begin + ranges.back().count;
        Blend& bl = blend_scratch.local();
        detail::build_cover(ranges, nbs, bl.cover);
        bl.others.clear();
        for (const auto& nb : nbs) bl.others.push_back(&nb->surface);
        const size_t n = out->points.size();
        bl.x.resize(n);
        for (size_t k = 0; k < n; ++k) {
          const Point& p = out->points[k];
          bl.x[k] = Eigen::Vector3d(p.p[0], p.p[1], p.p[2]);
        }
        bl.blended.resize(n);
        bl.blender.blend(bl.x, home->surface, bl.others, bl.cover, c.params.spectral.blend,
                         bl.blended);
        for (size_t k = 0; k < n; ++k) {
          Point& p = out->points[k];
          const blend::BlendedPoint& b = bl.blended[k];
          const Eigen::Vector3d n0(p.n[0], p.n[1], p.n[2]);
          const double sign = b.normal.dot(n0) < 0 ? -1.0 : 1.0;
          for (int a = 0; a < 3; ++a) {
            p.p[a] = b.position[a];
            p.n[a] = static_cast<float>(sign * b.normal[a]);
          }
          out->refits += b.refitted;
        }
        ns_blend += ns_since(t0);
        return out;
      },
      [&](const Out& o) {
        const auto t0 = Clock::now();
        writer->write(o.points.data(), o.points.size());
        ns_write += ns_since(t0);
        patch_sizes.push_back(uint32_t(o.points.size()));
        sda_se += o.sda_rms * o.sda_rms * double(o.points.size());
        report.refitted_normals += o.refits;
        progress.advance(o.points.size());
        const uint32_t done = o.id + 1;
        c.hooks.step("filter", done);
        const uint64_t begin = o.end - o.points.size();
        if (done < count && (ends_unit(begin, o.points.size(), per_unit) || interrupt_signal()))
          checkpoint(done);
        throw_if_interrupted();
      });
  const auto t_commit = Clock::now();
  writer->commit();
  ns_write += ns_since(t_commit);
  progress.finish();
  report.surfaces_computed = surfaces.made();
  report.cpu_read = ns_read * 1e-9;
  report.cpu_dft = ns_dft * 1e-9;
  report.cpu_filter_inverse = ns_filter * 1e-9;
  report.cpu_reconstruction = ns_blend * 1e-9;
  report.cpu_write = ns_write * 1e-9;
  if (!patch_sizes.empty()) {
    uint64_t n = 0;
    for (uint32_t v : patch_sizes) n += v;
    report.sda_rms = std::sqrt(sda_se / double(n));
    std::sort(patch_sizes.begin(), patch_sizes.end());
    report.patch_points_min = patch_sizes.front();
    report.patch_points_median = patch_sizes[patch_sizes.size() / 2];
    report.patch_points_max = patch_sizes.back();
  }
  double pe = 0;
  uint64_t nodes = 0;
  for (uint32_t id = next; id < count; ++id) {
    if (parseval[id] < 0) continue;
    report.parseval_max = std::max(report.parseval_max, double(parseval[id]));
    pe += double(parseval[id]) * parseval[id];
    nodes += grid_nodes[id];
  }
  if (nodes > 0) report.parseval_rms = std::sqrt(pe / double(nodes));
  if (c.journal) c.journal->record_done("filter");
  return report;
}

// ---- job directory ---------------------------------------------------------------------------
bool looks_like_job(const std::string& dir) {
  for (const char* f : {"job.json", "journal.log", "layout.json", "patches.rec", "lock"})
    if (fs::exists(fs::path(dir) / f)) return true;
  return false;
}

void clear_job_dir(const std::string& dir) {
  std::error_code ec;
  std::vector<fs::path> victims;
  for (auto& e : fs::directory_iterator(dir, ec))
    if (e.path().filename() != "lock") victims.push_back(e.path());
  for (auto& p : victims) fs::remove_all(p, ec);
}

nlohmann::ordered_json job_json(const JobSpec& spec, const InputFingerprint& fp) {
  nlohmann::ordered_json j;
  j["format"] = "specstream-job";
  j["version"] = 1;
  nlohmann::ordered_json job;
  job["input"] = fp.to_json();
  job["layout"] = layout_params_json(spec.params);
  if (!spec.output.empty()) {
    std::error_code ec;
    job["output"] = {{"path", fs::absolute(spec.output, ec).lexically_normal().string()},
                     {"ascii", spec.ascii}};
    job["filters"] = spec.filters;
  }
  j["job"] = job;
  return j;
}

// Rough bytes each remaining phase leaves on disk per point (measured on generated scans:
// stores ~13-20 B/point compressed, BSP partition files 28-36 B/point at the widest moment,
// patch records ~25 B/point, binary PLY with normals 36 B/point).
uint64_t disk_estimate(uint64_t points, const Journal& j, bool file_input, bool output) {
  double per = 0;
  if (file_input && !j.phase_done("import")) per += 20;
  if (!j.phase_done("bsp")) per += 20 + 40;
  if (!j.phase_done("layout")) per += 20;
  if (!j.phase_done("records")) per += 30;
  if (output && !j.phase_done("filter")) per += 40;
  return static_cast<uint64_t>(per * double(points));
}

uint64_t free_bytes(const std::string& dir) {
  struct statvfs sv;
  if (::statvfs(dir.c_str(), &sv) != 0) return UINT64_MAX;
  return uint64_t(sv.f_bavail) * sv.f_frsize;
}

// A guess at the point count before import (from the declared count, else the file size).
uint64_t expected_points(const std::string& input) {
  if (store::is_store(input)) return store::StoreReader(input).count();
  try {
    auto r = io::open_point_reader(input);
    if (r->info().count) return *r->info().count;
  } catch (const Error&) {
  }
  return fileio::file_size(input) / 24;
}

}  // namespace

MemoryPlan plan_memory(uint64_t budget, int threads) {
  MemoryPlan m;
  m.chunk_cache = budget / 8;
  m.surface_cache = budget / 8;
  // The BSP build runs alone (no cache of the later phases is alive yet), but its in-core area
  // holds one terminal of the streamed splits, N / 2^k points, between half the area and all
  // of it depending on N: a quarter of the budget keeps that below the filter phase's use at
  // every size (half made it the run's peak, 340 MiB at 20 M and 414 MiB at 200 M).
  m.bsp_buffers = budget / 4;
  // A patch in flight holds its points and its neighbours' candidate points (about 4 MiB for
  // 4,000-point patches with a dozen neighbours); keep the pipeline full but inside a quarter
  // of the budget.
  const uint64_t per_patch = 4ull << 20;
  m.in_flight = static_cast<uint32_t>(
      std::clamp<uint64_t>(budget / 4 / per_patch, 2, uint64_t(4 * std::max(1, threads))));
  return m;
}

bool is_job(const std::string& dir) {
  return fs::exists(job_file(dir, "layout.json")) && fs::exists(job_file(dir, "patches.rec"));
}

RunReport run_job(const JobSpec& spec) {
  const auto t_start = Clock::now();
  detail::PeakSampler sampler;
  RunReport rep;
  if (spec.job_dir.empty()) throw UsageError("a job needs a job directory");
  std::error_code ec;
  if (fs::exists(spec.job_dir, ec) && !fs::is_directory(spec.job_dir, ec))
    throw UsageError("--job " + spec.job_dir + " is a file, not a directory");
  const bool existed = fs::exists(spec.job_dir, ec) && !fs::is_empty(spec.job_dir, ec);
  if (existed && !looks_like_job(spec.job_dir))
    throw UsageError("--job " + spec.job_dir +
                     " is a directory that is not a specstream job; give a new or empty one");
  fileio::make_dirs(spec.job_dir);
  JobLock lock(spec.job_dir);

  const InputFingerprint fp = fingerprint_input(spec.input);
  const nlohmann::ordered_json wanted = job_json(spec, fp);
  const std::string job_json_path = job_file(spec.job_dir, "job.json");
  if (spec.mode == JobSpec::Mode::Force) clear_job_dir(spec.job_dir);
  if (fs::exists(job_json_path)) {
    nlohmann::json recorded;
    try {
      recorded = nlohmann::json::parse(fileio::read_file(job_json_path));
    } catch (const nlohmann::json::exception& e) {
      throw Error(job_json_path + ": damaged (" + e.what() +
                  "); add --force to discard the job and start over");
    }
    auto diffs = job_differences(recorded.value("job", nlohmann::json::object()),
                                 nlohmann::json(wanted["job"]));
    if (!diffs.empty()) {
      std::string msg = "job directory " + spec.job_dir + " holds a different job:";
      for (const auto& d : diffs) msg += "\n  " + d;
      msg += "\nadd --force to discard it and start over, or give another --job directory";
      throw Error(msg);
    }
    rep.resumed = true;
  } else {
    if (spec.mode == JobSpec::Mode::Resume)
      throw Error("nothing to resume: " + spec.job_dir + " holds no job (run without --resume)");
    clear_job_dir(spec.job_dir);  // leftovers of a job that never got as far as job.json
    write_file_atomic(job_json_path, wanted.dump(2) + "\n");
  }
  if (const uint64_t n = remove_stale_temporaries(spec.job_dir))
    rep.notes.push_back("removed " + std::to_string(n) +
                        " temporary file(s) a killed run left in the job directory");

  Journal journal(spec.job_dir);
  if (journal.dropped_lines())
    rep.notes.push_back("journal: a torn or damaged tail of " +
                        std::to_string(journal.dropped_lines()) + " line(s) was cut off");
  Ctx c;
  c.dir = spec.job_dir;
  c.params = spec.params;
  c.plan = plan_memory(spec.params.memory, detail::worker_threads());
  c.journal = &journal;
  c.sampler = &sampler;
  c.notes = &rep.notes;

  const bool file_input = !store::is_store(spec.input);
  const bool want_output = !spec.output.empty();
  const std::string input_store = file_input ? job_file(c.dir, "input.store") : spec.input;

  if (want_output && journal.phase_done("filter")) {
    if (fs::exists(spec.output)) {
      rep.already_complete = true;
      rep.seconds = seconds_since(t_start);
      rep.peak_private = sampler.stop();
      return rep;
    }
    c.note("filter: " + spec.output + " is gone; writing it again");
    journal.reset_from("filter", kPhases);
  }

  // On resume, re-check what earlier runs finished before building on it.
  if (rep.resumed) {
    auto store_ok = [&](const std::string& dir) {
      try {
        store::StoreReader s(dir);
        auto v = s.verify();
        if (v.ok()) return true;
        c.note(dir + ": " + v.damaged.front().message);
      } catch (const Error& e) {
        c.note(e.what());
      }
      return false;
    };
    if (journal.phase_done("records")) {
      bool ok = false;
      try {
        ok = layout::PatchRecordReader(job_file(c.dir, "patches.rec")).verify().empty();
      } catch (const Error& e) {
        c.note(e.what());
      }
      if (!ok) {
        c.note("records: patches.rec is damaged; the records are made again");
        journal.reset_from("records", kPhases);
      }
    }
    if (journal.phase_done("layout")) {
      try {
        load_layout_state(c.dir, journal,
                          bsp::read_block_tree(job_file(c.dir, "blocks.bin")).block_count());
      } catch (const Error& e) {
        c.note(std::string(e.what()) + "; the layout is made again");
        journal.reset_from("layout", kPhases);
      }
    }
    if (journal.phase_done("bsp")) {
      try {
        bsp::read_block_tree(job_file(c.dir, "blocks.bin"));
      } catch (const Error& e) {
        c.note(std::string(e.what()) + "; the BSP is built again");
        journal.reset_from("bsp", kPhases);
      }
    }
    if (journal.phase_done("layout") && !store_ok(job_file(c.dir, "points.store"))) {
      c.note("layout: points.store is damaged; the layout is made again");
      journal.reset_from("layout", kPhases);
    }
    if (journal.phase_done("bsp") && !journal.phase_done("layout") &&
        !store_ok(job_file(c.dir, "bsp.store"))) {
      c.note("bsp: bsp.store is missing or damaged; the BSP is built again");
      journal.reset_from("bsp", kPhases);
    }
    if (!journal.phase_done("bsp") && file_input && journal.phase_done("import") &&
        !store_ok(input_store)) {
      c.note("import: input.store is damaged; the input is imported again");
      journal.reset_from("import", kPhases);
    }
  }

  // Disk needed for what is left, against what is free.
  {
    const uint64_t n =
        expected_points(journal.phase_done("import") || !file_input ? input_store : spec.input);
    rep.disk_needed = disk_estimate(n, journal, file_input, want_output);
    rep.disk_free = free_bytes(c.dir);
    if (rep.disk_needed > rep.disk_free)
      throw Error("not enough disk space in " + c.dir + ": the job needs about " +
                  std::to_string(rep.disk_needed >> 20) + " MiB more, " +
                  std::to_string(rep.disk_free >> 20) + " MiB are free");
  }

  auto phase = [&](const std::string& name) -> PhaseReport& {
    rep.phases.push_back(PhaseReport{});
    rep.phases.back().name = name;
    return rep.phases.back();
  };

  // 1. import
  if (file_input) {
    PhaseReport& pr = phase("import");
    if (journal.phase_done("import")) {
      pr.skipped = true;
    } else if (!journal.units("import").size() && store::is_store(input_store)) {
      journal.record_done("import");  // committed just before a kill
      pr.skipped = true;
    } else {
      const auto t0 = Clock::now();
      rep.dropped_points = phase_import(c, spec.input, input_store, pr);
      pr.seconds = seconds_since(t0);
    }
  }
  throw_if_interrupted();

  // 2. BSP blocks
  bsp::BlockTree tree;
  {
    PhaseReport& pr = phase("bsp");
    if (journal.phase_done("bsp")) {
      pr.skipped = true;
      tree = bsp::read_block_tree(job_file(c.dir, "blocks.bin"));
    } else {
      const auto t0 = Clock::now();
      tree = phase_bsp(c, input_store, rep.layout, pr);
      pr.seconds = seconds_since(t0);
      rep.layout.seconds_bsp = pr.seconds;
      rep.layout.peak_private_bsp = sampler.peak();
    }
    rep.layout.points = tree.points;
    rep.layout.blocks = tree.block_count();
  }
  throw_if_interrupted();

  // 3. layout inside blocks
  LayoutState st;
  {
    PhaseReport& pr = phase("layout");
    if (journal.phase_done("layout")) {
      pr.skipped = true;
      pr.items = tree.block_count();
      st = load_layout_state(c.dir, journal, tree.block_count());
    } else {
      const auto t0 = Clock::now();
      st = phase_layout(c, tree, rep.layout, pr);
      pr.seconds = seconds_since(t0);
      rep.layout.peak_private_clustering = sampler.peak();
    }
  }
  const auto t_nb = Clock::now();
  rep.layout.cross_block_pairs = link_blocks(tree, st);
  rep.layout.seconds_neighbours = seconds_since(t_nb);
  rep.layout.patches = static_cast<uint32_t>(st.patches.size());
  throw_if_interrupted();

  // 4. patch records
  {
    PhaseReport& pr = phase("records");
    if (journal.phase_done("records")) {
      pr.skipped = true;
      pr.items = rep.layout.patches;
    } else {
      const auto t0 = Clock::now();
      phase_records(c, st, rep.layout, pr);
      pr.seconds = seconds_since(t0);
      rep.layout.seconds_records = pr.seconds;
    }
  }
  st = LayoutState();  // the summaries are not needed any more
  if (!fs::exists(job_file(c.dir, "layout.json")))
    write_file_atomic(job_file(c.dir, "layout.json"), layout_params_json(c.params).dump(2) + "\n");
  throw_if_interrupted();

  // 5. filter
  if (want_output) {
    PhaseReport& pr = phase("filter");
    const auto t0 = Clock::now();
    rep.filter = phase_filter(c, spec.output, spec.chain, spec.ascii, &pr);
    pr.seconds = seconds_since(t0);
    rep.filter.seconds = pr.seconds;
    if (file_input) remove_path(input_store);  // the job keeps points.store for re-filtering
  }
  rep.layout.disk_bytes = dir_bytes(c.dir);
  rep.peak_private = sampler.stop();
  rep.filter.peak_private = rep.peak_private;
  rep.layout.peak_private = rep.peak_private;
  rep.seconds = seconds_since(t_start);
  rep.layout.seconds_total = 0;
  for (const auto& p : rep.phases)
    if (p.name != "filter" && p.name != "import") rep.layout.seconds_total += p.seconds;
  return rep;
}

LayoutReport layout_job(const std::string& input_store, const std::string& job_dir,
                        const EngineParams& params) {
  JobSpec spec;
  spec.input = input_store;
  spec.job_dir = job_dir;
  spec.params = params;
  spec.mode = JobSpec::Mode::Force;  // `layout` always lays out anew
  RunReport r = run_job(spec);
  r.layout.seconds_total = r.seconds;
  r.layout.peak_private = r.peak_private;
  return r.layout;
}

FilterReport filter_job(const std::string& job_dir, const std::string& output,
                        const spectral::FilterChain& chain, const EngineParams& params,
                        bool ascii) {
  const auto t_start = Clock::now();
  detail::PeakSampler sampler;
  if (!is_job(job_dir))
    throw Error("'" + job_dir +
                "' is not a laid-out job directory (run `specstream layout` first)");
  Ctx c;
  c.dir = job_dir;
  c.params = params;
  c.plan = plan_memory(params.memory, detail::worker_threads());
  c.sampler = &sampler;
  FilterReport report = phase_filter(c, output, chain, ascii, nullptr);
  report.peak_private = sampler.stop();
  report.seconds = seconds_since(t_start);
  return report;
}

}  // namespace specstream::pipeline
