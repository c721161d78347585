#include "specstream/core/progress.hpp"

#include <unistd.h>

#include <algorithm>
#include <cmath>

namespace specstream {
namespace {

std::atomic<bool> g_quiet{false};

// "900k", "2.0M", "512": short counts for the bar.
std::string short_count(double v) {
  char buf[32];
  if (v >= 1e9)
    std::snprintf(buf, sizeof buf, "%.1fG", v / 1e9);
  else if (v >= 1e6)
    std::snprintf(buf, sizeof buf, "%.1fM", v / 1e6);
  else if (v >= 1e4)
    std::snprintf(buf, sizeof buf, "%.0fk", v / 1e3);
  else
    std::snprintf(buf, sizeof buf, "%.0f", v);
  return buf;
}

// "1.2 M points/s", "350 k points/s", "12 patches/s".
std::string rate_text(double per_second, const std::string& unit) {
  char buf[64];
  if (per_second >= 1e6)
    std::snprintf(buf, sizeof buf, "%.1f M %s/s", per_second / 1e6, unit.c_str());
  else if (per_second >= 1e4)
    std::snprintf(buf, sizeof buf, "%.0f k %s/s", per_second / 1e3, unit.c_str());
  else
    std::snprintf(buf, sizeof buf, "%.0f %s/s", per_second, unit.c_str());
  return buf;
}

std::string duration_text(double seconds) {
  char buf[48];
  if (seconds < 10)
    std::snprintf(buf, sizeof buf, "%.1f s", seconds);
  else if (seconds < 120)
    std::snprintf(buf, sizeof buf, "%.0f s", seconds);
  else if (seconds < 7200)
    std::snprintf(buf, sizeof buf, "%d min %d s", int(seconds) / 60, int(seconds) % 60);
  else
    std::snprintf(buf, sizeof buf, "%d h %d min", int(seconds) / 3600, int(seconds) / 60 % 60);
  return buf;
}

}  // namespace

void set_progress_quiet(bool quiet) { g_quiet.store(quiet, std::memory_order_relaxed); }
bool progress_quiet() { return g_quiet.load(std::memory_order_relaxed); }

Progress::Progress(std::string phase, uint64_t total_units, std::string unit)
    : Progress(std::move(phase), total_units, std::move(unit), [] {
        Style s;
        s.terminal = isatty(STDERR_FILENO) == 1;
        s.interval_seconds = s.terminal ? 0.1 : 5.0;
        return s;
      }()) {}

Progress::Progress(std::string phase, uint64_t total_units, std::string unit, Style style)
    : phase_(std::move(phase)),
      unit_(std::move(unit)),
      total_(total_units),
      style_(style),
      quiet_(progress_quiet()),
      start_(Clock::now()),
      last_draw_(start_) {
  // Look at the clock at most every 64k units, but at least ~500 times over the phase so a
  // phase counted in big steps (patches) still redraws.
  check_every_ = std::clamp<uint64_t>(total_ / 500, 1, 65536);
  next_check_.store(quiet_ ? UINT64_MAX : check_every_, std::memory_order_relaxed);
}

Progress::~Progress() {
  if (!finished_) {
    std::lock_guard<std::mutex> lock(mutex_);
    if (!finished_ && !quiet_) {
      const double elapsed = std::chrono::duration<double>(Clock::now() - start_).count();
      const uint64_t done = done_.load(std::memory_order_relaxed);
      draw(done, elapsed, true, total_ == 0 || done >= total_);
    }
    finished_ = true;
  }
}

void Progress::resume_from(uint64_t n) {
  before_ = n;
  done_.store(n, std::memory_order_relaxed);
  if (!quiet_) next_check_.store(n + check_every_, std::memory_order_relaxed);
}

void Progress::maybe_report(uint64_t done) {
  std::unique_lock<std::mutex> lock(mutex_, std::try_to_lock);
  if (!lock.owns_lock() || finished_) return;  // another thread is drawing: skip, never wait
  next_check_.store(done + check_every_, std::memory_order_relaxed);
  const auto now = Clock::now();
  if (std::chrono::duration<double>(now - last_draw_).count() < style_.interval_seconds) return;
  last_draw_ = now;
  draw(done, std::chrono::duration<double>(now - start_).count(), false, false);
}

void Progress::finish() {
  std::lock_guard<std::mutex> lock(mutex_);
  if (finished_) return;
  finished_ = true;
  next_check_.store(UINT64_MAX, std::memory_order_relaxed);
  if (quiet_) return;
  const double elapsed = std::chrono::duration<double>(Clock::now() - start_).count();
  draw(done_.load(std::memory_order_relaxed), elapsed, true, true);
}

void Progress::draw(uint64_t done, double elapsed, bool final_line, bool complete) {
  const uint64_t now_done = done > before_ ? done - before_ : 0;  // this run's share
  const double rate = elapsed > 0 ? now_done / elapsed : 0.0;
  const bool known = total_ > 0;
  const double fraction = known ? std::min(1.0, double(done) / double(total_)) : 0.0;
  const double eta = (known && rate > 0 && done < total_) ? (total_ - done) / rate : 0.0;
  std::string line;
  char buf[96];
  if (final_line) {
    std::snprintf(buf, sizeof buf, "%llu", static_cast<unsigned long long>(done));
    line = phase_ + (complete ? ": done (" : ": stopped (") + buf + " " + unit_ + " in " +
           duration_text(elapsed) + (elapsed > 0 ? ", " + rate_text(rate, unit_) : "");
    if (before_) {
      std::snprintf(buf, sizeof buf, "%llu", static_cast<unsigned long long>(before_));
      line += std::string(", ") + buf + " of them done before the resume";
    }
    line += ")";
  } else if (style_.terminal) {
    line = phase_ + " ";
    if (known) {
      constexpr int kWidth = 24;
      const int filled = int(std::floor(fraction * kWidth));
      line += '[';
      line.append(size_t(filled), '#');
      line.append(size_t(kWidth - filled), '.');
      line += ']';
      std::snprintf(buf, sizeof buf, " %3d%%  ", int(fraction * 100));
      line += buf + short_count(double(done)) + "/" + short_count(double(total_));
    } else {
      line += short_count(double(done));
    }
    line += " " + unit_ + "  " + rate_text(rate, unit_);
    if (eta > 0) line += "  ETA " + duration_text(eta);
  } else {
    line = phase_ + ": ";
    if (known) {
      std::snprintf(buf, sizeof buf, "%d%% (%llu/%llu ", int(fraction * 100),
                    static_cast<unsigned long long>(done),
                    static_cast<unsigned long long>(total_));
    } else {
      std::snprintf(buf, sizeof buf, "(%llu ", static_cast<unsigned long long>(done));
    }
    line += buf + unit_ + ", " + rate_text(rate, unit_);
    if (eta > 0) line += ", ETA " + duration_text(eta);
    line += ")";
  }
  if (style_.terminal) {
    // \r + clear-to-end-of-line keeps the bar on one line; the final line ends it.
    std::fprintf(style_.stream, "\r%s\033[K%s", line.c_str(), final_line ? "\n" : "");
  } else {
    std::fprintf(style_.stream, "%s\n", line.c_str());
  }
  std::fflush(style_.stream);
}

}  // namespace specstream
