// The options of the per-vector quantizers (vq.*, fsq.*): plain structs, so that configs can
// name them without pulling in the quantizers.
#pragma once
#include <string>

#include "gcq/core/config.h"

namespace gcq {

// VQ-VAE (van den Oord et al., 2017) with the options users of VQ libraries rely on.
struct VqOptions {
  int64_t codes = 256;
  bool ema = true;
  double decay = 0.99;
  double epsilon = 1e-5;
  bool kmeans_init = true;
  int64_t kmeans_iters = 10;
  int64_t restart_every = 100;
  int64_t restart_below = 1;
  bool cosine = false;

  template <class V>
  void visit(V& v) {
    v(codes, "codes", "codebook size K", int_in(2, 1 << 20));
    v(ema, "ema", "update the codebook by exponential moving averages of its assigned latents (else by the codebook loss)",
      true_or_false());
    v(decay, "decay", "EMA decay", number_in(0, 1));
    v(epsilon, "epsilon", "Laplace smoothing of the EMA cluster sizes", number_in(0, 1, true));
    v(kmeans_init, "kmeans_init", "start the codebook with k-means on the first training batch's latents", true_or_false());
    v(kmeans_iters, "kmeans_iters", "k-means iterations of that start", int_in(1, 1000));
    v(restart_every, "restart_every",
      "training steps in the usage window: at its end, codes used fewer than vq.restart_below times are re-seeded "
      "from the batch's latents (0: never)",
      int_in(0, 100000000));
    v(restart_below, "restart_below", "uses in a window below which a code is dead", int_in(1, 100000000));
    v(cosine, "cosine", "match by cosine similarity: latents and codes on the unit sphere", true_or_false());
  }
};

// FSQ (Mentzer et al., 2024): each of d dimensions bounded and rounded to L_i levels; the
// codebook is the product of the levels, with nothing to learn.
struct FsqOptions {
  std::string levels = "8,5,5,5";

  template <class V>
  void visit(V& v) {
    v(levels, "levels", "levels per dimension, comma-separated (K = their product; latents are projected to as many "
                        "dimensions and back when D differs)",
      text("comma-separated integers >= 2"));
  }
};

}  // namespace gcq
