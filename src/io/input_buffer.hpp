// Buffered, bounded input for the readers: one large buffer refilled from a ByteSource (one
// virtual call per refill), with line and record access on top. Readers parse straight out of
// the buffer, so no file is ever held whole in memory and no per-point allocation happens.
#pragma once

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "specstream/core/error.hpp"
#include "specstream/core/file_io.hpp"

namespace specstream::io::detail {

inline constexpr size_t kBufferBytes = size_t(1) << 20;

class InputBuffer {
 public:
  // The buffer holds `capacity` bytes, or the whole input plus one byte when that is smaller
  // (a small file needs no large buffer); never fewer than 256.
  explicit InputBuffer(std::unique_ptr<fileio::ByteSource> source,
                       size_t capacity = kBufferBytes)
      : source_(std::move(source)) {
    if (auto n = source_->size(); n && *n < capacity) capacity = static_cast<size_t>(*n) + 1;
    capacity_ = std::max<size_t>(capacity, 256);
    buf_.reset(new char[capacity_]);  // not zero-filled: only bytes read are ever looked at
  }

  // Grows the buffer to hold at least `n` bytes (e.g. one whole binary record).
  void reserve(size_t n) {
    if (n <= capacity_) return;
    std::unique_ptr<char[]> bigger(new char[n]);
    if (end_ > pos_) std::memcpy(bigger.get(), buf_.get() + pos_, end_ - pos_);
    base_ += pos_;
    end_ -= pos_;
    pos_ = 0;
    buf_ = std::move(bigger);
    capacity_ = n;
  }

  const std::string& name() const { return source_->name(); }
  std::optional<uint64_t> size() const { return source_->size(); }

  // Makes at least `n` (≤ capacity) bytes available at data() unless the input ends first;
  // returns available().
  size_t fill(size_t n) {
    if (end_ - pos_ >= n) return end_ - pos_;
    if (n > capacity_) n = capacity_;
    compact();
    while (end_ < n && !eof_) {
      const size_t got = source_->read(buf_.get() + end_, capacity_ - end_);
      if (got == 0) eof_ = true;
      end_ += got;
    }
    return end_ - pos_;
  }
  const char* data() const { return buf_.get() + pos_; }
  size_t available() const { return end_ - pos_; }
  size_t capacity() const { return capacity_; }
  void consume(size_t n) { pos_ += n; }
  uint64_t offset() const { return base_ + pos_; }  // file offset of data()
  bool at_end() { return fill(1) == 0; }

  // Skips `n` bytes; returns how many were skipped (fewer only at the end of input).
  uint64_t skip(uint64_t n) {
    uint64_t done = 0;
    while (done < n) {
      if (available() == 0 && fill(1) == 0) break;
      const uint64_t k = std::min<uint64_t>(available(), n - done);
      pos_ += static_cast<size_t>(k);
      done += k;
    }
    return done;
  }

  // Next line without its terminator ("\n" or "\r\n"); false at the end of input. The view is
  // valid until the next call. A line longer than the buffer is a FormatError.
  bool next_line(std::string_view& line) {
    size_t scanned = 0;
    for (;;) {
      const char* start = buf_.get() + pos_;
      const size_t avail = end_ - pos_;
      const void* nl = avail > scanned ? std::memchr(start + scanned, '\n', avail - scanned)
                                       : nullptr;
      if (nl) {
        const size_t len = static_cast<size_t>(static_cast<const char*>(nl) - start);
        line = std::string_view(start, len);
        pos_ += len + 1;
        terminated_ = true;
        break;
      }
      scanned = avail;
      if (eof_ || (pos_ == 0 && end_ == capacity_)) {
        if (!eof_) {
          throw FormatError::at_line(name(), line_ + 1,
                                     "line longer than " + std::to_string(capacity_) +
                                         " bytes; expected a text line");
        }
        if (avail == 0) return false;
        line = std::string_view(start, avail);
        pos_ = end_;
        terminated_ = false;
        break;
      }
      fill(avail + 1);
    }
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    ++line_;
    return true;
  }
  uint64_t line_number() const { return line_; }  // number of the line last returned
  // False when the line last returned ran into the end of input without a newline.
  bool line_terminated() const { return terminated_; }

 private:
  void compact() {
    if (pos_ == 0) return;
    const size_t avail = end_ - pos_;
    if (avail) std::memmove(buf_.get(), buf_.get() + pos_, avail);
    base_ += pos_;
    pos_ = 0;
    end_ = avail;
  }

  std::unique_ptr<fileio::ByteSource> source_;
  std::unique_ptr<char[]> buf_;
  size_t capacity_ = 0;
  size_t pos_ = 0, end_ = 0;
  uint64_t base_ = 0;
  uint64_t line_ = 0;
  bool eof_ = false;
  bool terminated_ = true;
};

// ---- text helpers ----------------------------------------------------------------------

inline bool is_space(char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\f' || c == '\v'; }

// Splits `text` at runs of whitespace (and commas when `commas`) into `out` (cleared first;
// its capacity is reused, so steady-state parsing allocates nothing).
inline void split_fields(std::string_view text, std::vector<std::string_view>& out, bool commas) {
  out.clear();
  size_t i = 0;
  const size_t n = text.size();
  while (i < n) {
    while (i < n && (is_space(text[i]) || (commas && text[i] == ','))) ++i;
    if (i >= n) break;
    size_t j = i;
    while (j < n && !is_space(text[j]) && !(commas && text[j] == ',')) ++j;
    out.push_back(text.substr(i, j - i));
    i = j;
  }
}

inline std::string_view trim(std::string_view s) {
  while (!s.empty() && is_space(s.front())) s.remove_prefix(1);
  while (!s.empty() && is_space(s.back())) s.remove_suffix(1);
  return s;
}

// Parses a whole token as a double (accepts a leading '+', "nan", "inf"); false otherwise.
inline bool parse_double(std::string_view tok, double& out) {
  const char* b = tok.data();
  const char* e = b + tok.size();
  if (b != e && *b == '+') ++b;
  if (b == e) return false;
  auto [p, ec] = std::from_chars(b, e, out);
  if (ec == std::errc::result_out_of_range) {
    // Overflowing literals such as 1e999 read as ±inf (then handled by the NaN/Inf policy);
    // underflows as 0.
    const bool neg = *b == '-';
    bool tiny = false;
    for (const char* s = b; s < e; ++s)
      if ((*s == 'e' || *s == 'E') && s + 1 < e && s[1] == '-') tiny = true;
    out = tiny ? 0.0 : (neg ? -HUGE_VAL : HUGE_VAL);
    return p == e;
  }
  return ec == std::errc() && p == e;
}

// Parses a whole token as an unsigned count. Returns 0 ok, 1 not a number, 2 negative,
// 3 too large.
inline int parse_count_token(std::string_view tok, uint64_t& out) {
  if (tok.empty()) return 1;
  if (tok.front() == '-') {
    uint64_t dummy;
    auto [p, ec] = std::from_chars(tok.data() + 1, tok.data() + tok.size(), dummy);
    if (p == tok.data() + tok.size() && (ec == std::errc() || ec == std::errc::result_out_of_range))
      return 2;
    return 1;
  }
  const char* b = tok.data() + (tok.front() == '+' ? 1 : 0);
  auto [p, ec] = std::from_chars(b, tok.data() + tok.size(), out);
  if (p != tok.data() + tok.size() || b == tok.data() + tok.size()) return 1;
  if (ec == std::errc::result_out_of_range) return 3;
  return ec == std::errc() ? 0 : 1;
}

// Quotes a token for an error message, shortened so a binary blob cannot flood the terminal.
inline std::string quote(std::string_view tok) {
  std::string s;
  for (char c : tok.substr(0, 40)) s += (static_cast<unsigned char>(c) < 32 || c == 127) ? '?' : c;
  if (tok.size() > 40) s += "...";
  return "'" + s + "'";
}

}  // namespace specstream::io::detail
