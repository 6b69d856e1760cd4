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

// The random walks' next intended action, of `actions` with 0 the stay: stay with
// probability stay_prob; else repeat `previous` with probability momentum when it is a move
// and open(previous); else any of the others, blocked or not.
template <class Open>
int draw_walk_action(std::mt19937_64& rng, double stay_prob, double momentum, int previous, int actions, Open open) {
  if (draw_unit(rng) < stay_prob) return 0;
  if (momentum > 0 && previous != 0 && open(previous) && draw_unit(rng) < momentum) return previous;
  return 1 + static_cast<int>(draw_below(rng, static_cast<uint64_t>(actions - 1)));
}

}  // namespace gcq
