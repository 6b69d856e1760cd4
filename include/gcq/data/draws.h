// The seeded draws every built-in dataset makes. Everything random is drawn from
// std::mt19937_64 (fully specified by the standard) through these, never through
// std::*_distribution (implementation-defined), so a seed gives the same worlds and
// episodes on every platform.
#pragma once
#include <cstdint>
#include <random>

namespace gcq {

// Uniform in [0, n), n >= 1, by rejection: the accepted range [2^64 mod n, 2^64) holds a
// whole number of copies of [0, n).
inline uint64_t draw_below(std::mt19937_64& rng, uint64_t n) {
  const uint64_t threshold = (0 - n) % n;
  for (;;) {
    const uint64_t x = rng();
    if (x >= threshold) return x % n;
  }
}

// Uniform in [0, 1), from the top 53 bits.
inline double draw_unit(std::mt19937_64& rng) { return static_cast<double>(rng() >> 11) * 0x1.0p-53; }

}  // namespace gcq
