// The out-of-core engine: the spectral pipeline over a point store of any size in bounded memory.
//
// Preprocessing (`layout_job`) turns an input store into a job directory:
//   bsp.store/     the input reordered by an out-of-core longest-axis BSP into fixed-size blocks
//   blocks.bin     the top BSP tree above the blocks
//   points.store/  the points again, each block laid out patch by patch (a patch's interior is
//                  one contiguous range; patches in BSP order)
//   patches.rec    one record per patch: frame, boxes, SDA grid, blending function, interior
//                  range, overlap ids, neighbours
//   layout.json    the parameters the layout was made with
// Clustering and merging run inside each block in core; neighbours are found across block
// borders too, so overlaps and blending cross them. The layout depends on the input and the
// layout parameters only, never on the memory budget or the thread count.
//
// Processing (`filter_job`) streams patches through a oneTBB flow graph, one message per patch
// in BSP order behind a limiter: load record -> forward FFT -> filter -> inverse FFT -> blend
// with the neighbours' filtered surfaces (from a bounded cache, or recomputed) -> an ordered
// writer (sequencer). Output point k is point k of points.store. Every cache and the number of
// patches in flight are sized from the memory budget; the bytes written never depend on it.
#pragma once

#include <cstdint>
#include <string>

#include "specstream/pipeline/spectral_model.hpp"

namespace specstream::pipeline {

struct EngineParams {
  SpectralParams spectral;
  uint32_t block_points = 65536;  // points per BSP block (a layout parameter)
  uint64_t memory = 1ull << 30;   // budget for private memory (bytes)
  // Points per journaled unit of a resumable run (import, records and output units; layout
  // units are whole blocks, at least one). Checkpoint spacing only: never changes the output.
  // Every unit costs a few fsyncs in the serial writers that the phase waits for: a journal
  // commit, and the disk taking what the unit wrote. At 1 M they were 19 s of a 200 M point
  // run (221 s under strace; under 1 ms to 19 ms each); at 4 M the run took 195.5 s against
  // 208.3 s at 1 M. A kill redoes at most about a second of work: the slowest phases do
  // 4.5-6 M points a second.
  uint64_t unit_points = 1ull << 22;
};

// How the budget is shared out.
struct MemoryPlan {
  uint64_t chunk_cache = 0;    // decoded store chunks
  uint64_t surface_cache = 0;  // filtered patch surfaces (processing) / records (layout)
  uint64_t bsp_buffers = 0;    // out-of-core BSP passes
  uint32_t in_flight = 0;      // patches in the flow graph at once
};
MemoryPlan plan_memory(uint64_t budget, int threads);

struct LayoutReport {
  uint64_t points = 0;
  uint32_t blocks = 0, patches = 0;
  uint64_t cross_block_pairs = 0;  // neighbour pairs whose patches lie in different blocks
  uint64_t overlap_points = 0;
  double seconds_bsp = 0, seconds_clustering = 0, seconds_merging = 0, seconds_neighbours = 0,
         seconds_records = 0, seconds_total = 0;
  // The BSP phase's stages (wall seconds in this run): streamed splits, distribution into the
  // partition files, the blocks (load, split in core, order, append).
  double seconds_bsp_split = 0, seconds_bsp_distribute = 0, seconds_bsp_blocks = 0;
  // The BSP's work in this run (bsp::BuildStats): sequential passes over the data, extra
  // histogram passes that narrowed a median, nodes split by streaming passes.
  uint32_t bsp_passes = 0;
  uint64_t bsp_refine_passes = 0, bsp_streamed_nodes = 0;
  uint64_t peak_private = 0;  // largest RssAnon seen while it ran (bytes)
  uint64_t peak_private_bsp = 0, peak_private_clustering = 0;  // the same, up to those phases
  uint64_t disk_bytes = 0;                                     // size of the job directory
};

struct FilterReport {
  uint64_t points = 0;
  uint32_t patches = 0;
  uint64_t refitted_normals = 0;
  uint64_t surfaces_computed = 0;  // filtered surfaces made (>= patches; the rest came cached)
  double seconds = 0;
  uint64_t peak_private = 0;
  // Thread seconds per stage (summed over the workers, so they may exceed the wall time), the
  // rows of the paper's Table 1 that processing has: reading records and points, forward DFT,
  // spectral filtering with the inverse DFT, reconstruction (blending at the points), writing.
  double cpu_read = 0, cpu_dft = 0, cpu_filter_inverse = 0, cpu_reconstruction = 0, cpu_write = 0;
  // Over the patches this run filtered: points per patch, the SDA error (RMS over their
  // points) and the Parseval estimate of each patch's change ||x - y||_2 (max, and RMS per
  // grid node), in model units.
  uint32_t patch_points_min = 0, patch_points_median = 0, patch_points_max = 0;
  double sda_rms = 0, parseval_max = 0, parseval_rms = 0;
};

// ---- resumable jobs (`specstream run`, `specstream layout`) ------------------------------
// A job directory holds job.json (input fingerprint + every parameter that decides the bytes
// of the result), a lock, journal.log and ckpt/ (see job.hpp) beside the products of the
// phases: import -> input.store, bsp -> bsp.store + blocks.bin, layout -> points.store (+ the
// per-block patch summaries in layout/), records -> patches.rec, filter -> the output file.
// Every phase journals units as it goes; a killed or interrupted run continues from the last
// journaled unit of the phase it was in, re-checking the checksums of what it reuses.
struct JobSpec {
  std::string input;   // point file (imported first) or point store
  std::string output;  // .ply / .xyz / .las / .store; empty = stop after the patch records
  std::string job_dir;
  std::vector<std::string> filters;  // the filter specs as given (recorded in job.json)
  spectral::FilterChain chain;
  bool ascii = false;
  EngineParams params;
  // Continue: start a new job, or continue the one the directory holds if it is the same job
  // (refused, with what differs, if not). Resume: the same, but the directory must hold a job.
  // Force: discard what the directory holds and start over.
  enum class Mode { Continue, Resume, Force } mode = Mode::Continue;
};

struct PhaseReport {
  std::string name;
  bool skipped = false;       // done by an earlier run (checked, not redone)
  uint64_t resumed_from = 0;  // items (points, blocks, patches) done by earlier runs
  uint64_t items = 0;         // items of the phase in all
  double seconds = 0;         // this run
};

struct RunReport {
  bool resumed = false;  // the job directory held this job already
  bool already_complete = false;
  std::vector<PhaseReport> phases;
  std::vector<std::string> notes;  // what a resume found: damaged checkpoints, redone phases
  uint64_t dropped_points = 0;     // invalid input points the import skipped
  LayoutReport layout;             // this run's share (counts are the job's)
  FilterReport filter;
  uint64_t disk_needed = 0, disk_free = 0;  // estimate for what is left, and free space
  uint64_t peak_private = 0;
  double seconds = 0;
};

// Runs (or continues) a whole job: import if the input is a file, BSP, layout, records,
// then filtering into spec.output. Throws Interrupted on SIGINT/SIGTERM after journaling.
RunReport run_job(const JobSpec& spec);

// Builds the job directory from a point store with normals (replacing an earlier layout).
LayoutReport layout_job(const std::string& input_store, const std::string& job_dir,
                        const EngineParams& params);
bool is_job(const std::string& dir);

// Filters a laid-out job into `output` (.ply / .xyz), streaming.
FilterReport filter_job(const std::string& job_dir, const std::string& output,
                        const spectral::FilterChain& chain, const EngineParams& params,
                        bool ascii = false);

}  // namespace specstream::pipeline
