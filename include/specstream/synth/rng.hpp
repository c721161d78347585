// Portable, seedable random numbers for the synthetic-surface generator.
//
// Test data must be byte-identical on every machine and standard library, so nothing here
// uses <random>'s distributions (whose output differs between implementations): the engine
// is xoshiro256** seeded through splitmix64, and the uniform and Gaussian conversions are
// written out. The Gaussian uses the polar method (only sqrt, which IEEE rounds exactly, and
// log) and discards its second variate, so a draw never depends on what was drawn before
// beyond the engine state.
#pragma once

#include <cmath>
#include <cstdint>

namespace specstream::synth {

inline uint64_t splitmix64(uint64_t& state) {
  uint64_t z = (state += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

class Rng {
 public:
  explicit Rng(uint64_t seed) {
    uint64_t s = seed;
    for (auto& w : s_) w = splitmix64(s);
  }
  // An independent stream for (seed, index): used to give every generator batch its own
  // stream, so batches can be made in any order or in parallel with identical output.
  static Rng for_stream(uint64_t seed, uint64_t index) {
    uint64_t s = seed;
    const uint64_t a = splitmix64(s);
    uint64_t t = a ^ (index * 0xD1B54A32D192ED03ull + 0x8CB92BA72F3D8DD7ull);
    return Rng(splitmix64(t));
  }

  uint64_t next() {
    const uint64_t result = rotl(s_[1] * 5, 7) * 9;
    const uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = rotl(s_[3], 45);
    return result;
  }
  // Uniform in [0, 1), 53 random bits.
  double uniform() { return double(next() >> 11) * 0x1.0p-53; }
  // Uniform in [lo, hi).
  double uniform(double lo, double hi) { return lo + (hi - lo) * uniform(); }
  // Standard normal variate (polar method).
  double normal() {
    for (;;) {
      const double u = 2.0 * uniform() - 1.0;
      const double v = 2.0 * uniform() - 1.0;
      const double s = u * u + v * v;
      if (s > 0.0 && s < 1.0) return u * std::sqrt(-2.0 * std::log(s) / s);
    }
  }

 private:
  static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  uint64_t s_[4];
};

}  // namespace specstream::synth
