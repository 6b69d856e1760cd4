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

// An episode's seed: splitmix64-style mixing of the dataset's seed, a stream (training,
// held-out draws), a world and the episode's number in it. `salt` and `offset` keep the
// datasets' seeds apart.
inline uint64_t episode_seed(uint64_t salt, uint64_t offset, uint64_t dataset_seed, uint64_t stream, int64_t world,
                             int64_t episode) {
  uint64_t x = dataset_seed * salt ^ (stream + offset) * 0xBF58476D1CE4E5B9ull;
  x ^= static_cast<uint64_t>(world) * 0x94D049BB133111EBull + static_cast<uint64_t>(episode);
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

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
