// Out-of-core BSP build: a point store in any order -> a BSP-ordered store whose points are
// grouped into blocks (BSP subtrees of at most BlockParams::block_points points, each one
// contiguous range) + the top tree above the blocks (block_tree.hpp).
//
// Why: the layout and the filtering stages visit a patch together with its neighbours; once
// the points are in BSP order those are a few contiguous ranges, so chunk caches work and I/O
// is sequential. The cloud need not fit in memory: nodes too large for the budget are split by
// streaming passes (a histogram pass along the longest axis to find the median, refined until
// the median's bin fits in memory, then one partitioning pass into two temporary files); a node
// that fits is split in core; a node of at most block_points points is a block, ordered by the
// in-core BSP (bsp::build_bsp) and appended to the output store.
//
// The split of a node is EXACT: its points ordered by (coordinate along the longest axis of
// its tight box, original store index), the first ceil(n/2) go left. So the tree, the output
// store and the tree file depend only on the input points and BlockParams — byte-identical for
// any memory budget (which only decides which nodes are split in core) and any thread count.
//
//   bsp::BlockTree t = bsp::build_blocks(in, "scan.bsp.store", {}, 1ull << 30, "/tmp");
//   bsp::write_block_tree(t, "scan.bsp");
//
// A long build can be made resumable (a job passes a BuildJournal): it then checkpoints at
// the end of every unit (a group of streamed splits; about unit_points points written to the
// partition files, which are fsynced; about unit_points points of blocks appended to the
// output store, and the end of every partition; the commit), polls SIGINT/SIGTERM between
// batches, and a later process continues from the newest usable checkpoint. The result is
// byte-identical to an uninterrupted build's, whatever the kills and the memory budgets.
#pragma once

#include <cstdint>
#include <functional>
#include <string>

#include "specstream/bsp/block_tree.hpp"
#include "specstream/store/store.hpp"

namespace specstream::bsp {

struct BuildStats {
  double seconds = 0;
  double cpu_seconds = 0;  // CPU time of the whole process (all threads) during the build
  // Wall seconds of the three stages in this run: the streamed splits, the distribution into
  // partition files, the blocks (load, split in core, order, append).
  double seconds_split = 0, seconds_distribute = 0, seconds_emit = 0;
  // Sequential passes over the data: points read (input store + temporary files, every pass)
  // divided by the point count, rounded up. An in-core build reads the input once (1) plus
  // the output read-back that computes the final boxes (1).
  uint32_t passes = 0;
  uint64_t bytes_read = 0;         // input store (compressed) + temporary files + output read-back
  uint64_t bytes_written = 0;      // temporary files + output store files
  uint64_t peak_buffer_bytes = 0;  // peak of the buffers accounted against memory_bytes
  uint64_t blocks = 0;
  uint64_t out_of_core_nodes = 0;  // nodes split by streaming passes
  uint64_t refine_passes = 0;      // extra histogram passes (median bin too large to select)
  // Progress in items (a point handled by a streaming pass, or a point of an emitted block):
  // where this run started (non-zero when it resumed) and where it ended.
  uint64_t resumed_from_items = 0;
  uint64_t items = 0;
  uint64_t checkpoints = 0;           // states handed to the journal by this run
  uint64_t rewritten_partitions = 0;  // partition files found damaged and written again
};

// The caller's side of a resumable build: where its state goes. The build hands an opaque,
// self-checked blob to checkpoint() at the end of every unit (a job journals it: temporary,
// fsync, rename, journal line); at its start it calls resume() once, which offers the saved
// states newest first to `try_state` until one call returns without throwing (a state that
// is damaged, or whose files are, throws Error) and says whether one was taken. The partition
// files and the output store's temporary (`<output_store>.partial`) live under fixed names
// so that a later process finds them.
class BuildJournal {
 public:
  virtual ~BuildJournal() = default;
  virtual bool resume(const std::function<void(const std::string& state)>& try_state) = 0;
  virtual void checkpoint(const std::string& state) = 0;
  // Progress (from the calling thread): the build starts or continues at item `from`;
  // `items` are finished (see BuildStats::items). For progress reports and test hooks.
  virtual void started(uint64_t from) { (void)from; }
  virtual void step(uint64_t items) { (void)items; }
  // Something the run's notes should say (a damaged partition file written again).
  virtual void note(const std::string& text) { (void)text; }
};

struct ResumeOptions {
  BuildJournal* journal = nullptr;  // null: not resumable (private temporaries, no fsyncs)
  // A unit ends after about this many points: written to the partition files, or appended to
  // the output store as blocks.
  uint64_t unit_points = 262144;
  // Poll SIGINT/SIGTERM (core/interrupt.hpp) between batches: checkpoint, throw Interrupted.
  bool interruptible = true;
};

// Smallest memory_bytes build_blocks accepts for these parameters and this input.
uint64_t min_memory_bytes(const store::StoreReader& input, const BlockParams& params);

// Reads `input` (any order) and writes `output_store` (a new store; refused if it exists —
// the store writer's rules), points reordered so every block is a contiguous range (block
// boundaries need NOT align with chunks); returns the tree. `memory_bytes` bounds the buffers
// used (histograms, read/partition buffers, the in-core splits and block sort, the output
// writer's batches); below min_memory_bytes it is an Error naming the minimum. `temp_dir`
// holds the temporary partition files (in a private subdirectory, deleted at the end, also
// on error); they need up to 32-40 bytes per point of disk at once.
BlockTree build_blocks(const store::StoreReader& input, const std::string& output_store,
                       const BlockParams& params, uint64_t memory_bytes,
                       const std::string& temp_dir, BuildStats* stats = nullptr);

// The same, resumable when `resume.journal` is set: `work_dir` is then the fixed directory of
// the partition files (cleared when the build starts over, kept on error; the caller removes
// it once it has made the result durable), the output store is written through the fixed
// temporary `<output_store>.partial` and an existing output store is replaced. A resume
// checks what it builds on: the output writer re-verifies its chunks; the partition files are
// checked against their recorded lengths and xxHash64 (a damaged one is written again by one
// pass over the input). Resuming with a smaller memory budget than the partitions were made
// for is refused with an Error (the job then starts the build over).
BlockTree build_blocks(const store::StoreReader& input, const std::string& output_store,
                       const BlockParams& params, uint64_t memory_bytes,
                       const std::string& work_dir, const ResumeOptions& resume,
                       BuildStats* stats = nullptr);

// Throws FormatError naming `tree_name` unless `tree` describes `store` (same store id, point
// count and attributes): a tree must never be applied to another store's points.
void check_tree_matches_store(const BlockTree& tree, const store::StoreReader& store,
                              const std::string& tree_name);

}  // namespace specstream::bsp
