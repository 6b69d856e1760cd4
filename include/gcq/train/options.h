// Training's options (train.*), declared once; read from a resolved config at the command.
#pragma once
#include <limits>

#include "gcq/core/config.h"

namespace gcq {

struct TrainOptions {
  int64_t steps = 1200;
  int64_t batch = 16;
  int64_t clip = 8;
  int64_t clip_span = 0;
  double lr = 1e-3;
  double min_lr_ratio = 0.1;
  int64_t warmup = 50;
  double grad_clip = 1.0;
  double beta = 0.25;
  double change_weight = 20.0;
  double rare_weight = 2.0;
  double frame_tie = 0.01;
  double gamma = 1.0;
  double action_noise = 0.0;
  int64_t infer_centre_steps = 300;
  bool prefix = true;
  int64_t seed = 0;
  int64_t log_every = 10;
  int64_t checkpoint_every = 100;
  std::string precision = "fp32";

  template <class V>
  void visit(V& v) {
    const double inf = std::numeric_limits<double>::infinity();
    v(steps, "steps", "optimizer steps", int_in(1, 100000000));
    v(batch, "batch", "clips per step", int_in(1, 4096));
    v(clip, "clip", "frames per clip (GCQ: 1 trains on single frames, the static setting; the two-stage models need 2 or more)", int_in(1, 4096));
    v(clip_span, "clip_span",
      "frames a clip spans: its train.clip frames are drawn from a window this long (sorted, the first at its "
      "start); at most train.clip (0): consecutive frames",
      int_in(0, 100000));
    v(lr, "lr", "peak learning rate (Adam)", number_in(0, 1, true));
    v(min_lr_ratio, "min_lr_ratio", "final learning rate / peak (cosine schedule)", number_in(0, 1));
    v(warmup, "warmup", "linear warm-up steps", int_in(0, 100000000));
    v(grad_clip, "grad_clip", "gradient norm clip", number_in(0, inf, true));
    v(beta, "beta", "commitment weight beta (Eq. 10)", number_in(0, inf));
    v(change_weight, "change_weight", "extra reconstruction weight on pixels that change within a clip", number_in(0, inf));
    v(rare_weight, "rare_weight",
      "extra reconstruction weight on pixels of rare colours (1/sqrt of the colour's frequency in the batch)",
      number_in(0, inf));
    v(frame_tie, "frame_tie",
      "weight of the frame tie: cross-entropy of each frame's own reading of a moving module against the clip's "
      "trajectory code",
      number_in(0, inf));
    v(gamma, "gamma", "weight of the codebook term of Eq. 12 (learnable codes / action scale only)", number_in(0, inf));
    v(action_noise, "action_noise", "fraction of training action labels replaced by another random action", number_in(0, 1));
    v(infer_centre_steps, "infer_centre_steps",
      "data.actions none: steps over which the scores actions are inferred on go from the clip-centred latents' "
      "to Eq. 8's (linearly; 0: Eq. 8's from the start)",
      int_in(0, 100000000));
    v(prefix, "prefix", "match on a random prefix of each clip, reconstruct all frames", true_or_false());
    v(seed, "seed", "seed of initialisation and clip sampling", int_in(0, 1 << 30));
    v(log_every, "log_every", "steps between metrics lines", int_in(1, 1000000));
    v(checkpoint_every, "checkpoint_every", "steps between checkpoints", int_in(1, 100000000));
    v(precision, "precision",
      "products of the forward pass: fp32, or bf16 (CPU autocast: linear layers, convolutions and matrix products "
      "in bfloat16, sums and everything else in float32; needs a CPU with AVX-512 BF16)",
      one_of({"fp32", "bf16"}));
  }
};

}  // namespace gcq
