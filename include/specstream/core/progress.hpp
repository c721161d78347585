// Progress reporting for long phases of a command (reading, layout, filtering, rendering).
//
// One Progress object per phase. Worker threads call advance(n) as they finish work; the
// reporter itself never starts a thread: whichever caller notices that it is time to redraw
// does it (one thread at a time, through try_lock, so no caller ever waits for another), and
// the time is only looked at every `check_every` units so advance() costs one atomic add on
// the fast path.
//
//   On a terminal (stderr is a tty): a single bar line, redrawn at most ~10 times a second
//     render [##########..........]  45%  900k/2.0M points  1.2 M points/s  ETA 1 s
//   Otherwise (a log file, a pipe, a CI job): one plain line every few seconds and a final one
//     render: 45% (900000/2000000 points, 1.2 M points/s, ETA 1 s)
//     render: done (2000000 points in 1.7 s, 1.2 M points/s)
//
// set_progress_quiet(true) (what `--quiet` sets) silences every reporter. Output carries
// timing, so it goes to stderr only and never into a result file.
//
// How to use it in a command:
//
//   specstream::set_progress_quiet(global_options().quiet);   // once, in the command
//   specstream::Progress progress("filter", points.size());
//   tbb::parallel_for(range, [&](auto r) { ...work...; progress.advance(r.size()); });
//   progress.finish();                                          // prints the final line
//
// The destructor finishes a reporter that was not finished, but says "stopped" instead of
// "done" when the count did not reach the total (an exception unwound the phase), so that an
// error message is not preceded by a claim of success.
#pragma once

#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <mutex>
#include <string>

namespace specstream {

// Global switch: when true no Progress prints anything. Thread-safe.
void set_progress_quiet(bool quiet);
bool progress_quiet();

class Progress {
 public:
  // `total_units` may be 0 (unknown total: no percentage, no ETA). `unit` names the units in
  // the output ("points", "patches", "bytes").
  Progress(std::string phase, uint64_t total_units, std::string unit = "points");
  ~Progress();
  Progress(const Progress&) = delete;
  Progress& operator=(const Progress&) = delete;

  // Thread-safe. Counts n more units done; redraws if it is time to.
  void advance(uint64_t n) {
    const uint64_t done = done_.fetch_add(n, std::memory_order_relaxed) + n;
    if (done >= next_check_.load(std::memory_order_relaxed)) maybe_report(done);
  }
  // Prints the final line (once). Call from one thread after the work is complete.
  void finish();

  uint64_t done() const { return done_.load(std::memory_order_relaxed); }

  // A resumed phase: `n` units were done by earlier runs. They count towards the percentage
  // and the totals, not towards the rate or the ETA, and the final line says how many there
  // were. Call before any advance().
  void resume_from(uint64_t n);

  // Where the output goes and how it looks; the defaults come from isatty(2). For tests.
  struct Style {
    bool terminal = false;
    double interval_seconds = 5.0;  // between lines (log) or redraws (terminal: 0.1)
    FILE* stream = stderr;
  };
  Progress(std::string phase, uint64_t total_units, std::string unit, Style style);

 private:
  using Clock = std::chrono::steady_clock;
  void maybe_report(uint64_t done);
  void draw(uint64_t done, double elapsed, bool final_line, bool complete);

  std::string phase_, unit_;
  uint64_t total_ = 0;
  uint64_t check_every_ = 1;
  Style style_;
  bool quiet_ = false;
  std::atomic<uint64_t> done_{0};
  uint64_t before_ = 0;  // done by earlier runs (resume)
  std::atomic<uint64_t> next_check_{0};
  std::mutex mutex_;  // held by the one thread drawing
  Clock::time_point start_, last_draw_;
  bool finished_ = false;
};

}  // namespace specstream
