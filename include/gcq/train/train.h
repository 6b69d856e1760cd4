// Training the GCQ world model on a registered dataset (the built-in maze by default: the
// project's main job).
// A run folder holds config.json (the resolved config), checkpoint.pt (model, optimizer,
// step, RNG; written atomically), metrics.jsonl (one line per logged step) and samples.
// Left out: the two-stage baselines (not built yet).
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/models/world_model.h"
#include "gcq/options.h"

namespace gcq {

// Training's loss pieces beyond Eq. 10 (each an option, measured against the plain form):
// a per-pixel weight (B, T, 1, H, W), mean 1, growing as a pixel's colour gets rarer in the
// batch x (B, T, 3, H, W) (train.rare_weight); and the frame tie (train.frame_tie), the
// cross-entropy of each frame's own reading of the moving modules against the clip's
// trajectory codes, latents (B, T, M, D), codes (B, T, M), moving (Mv,) module indices.
torch::Tensor rarity_weight(const torch::Tensor& x);
// The reconstruction loss's per-pixel weights (B, T, 1, H, W), mean 1 per clip: 1 +
// change_weight times the pixel's mean change within the clip, plus rare_weight times its
// colour's rarity (GCQ's training and the baselines' tokenizer).
torch::Tensor reconstruction_weights(const torch::Tensor& x, double change_weight, double rare_weight);
torch::Tensor frame_tie_loss(const GcqWorldModel& model, const torch::Tensor& latents, const torch::Tensor& codes,
                             const torch::Tensor& moving);

// The GCQ training step's loss on clips x (B, T, 3, H, W) and the model's output for them:
// rec (the weighted reconstruction) + beta * commitment (Eq. 10), + gamma * the codebook term
// (the ablations' Eq. 12), + frame_tie * tie. moving: the moving modules (Mv,). The validity
// head's loss (validity.joint) is added by the trainer. tie is undefined when frame_tie = 0.
struct GcqLoss {
  torch::Tensor loss, rec, tie;
};
GcqLoss gcq_loss(const GcqWorldModel& model, const torch::Tensor& x, const WorldModelOutput& out, const TrainOptions& tr,
                 const torch::Tensor& moving);

struct TrainSummary {
  int64_t step = 0;
  double loss = 0, psnr = 0;  // last logged values (psnr: NaN when no frames were drawn, as in stage two)
  double seconds = 0;
  bool already_finished = false;  // resumed a run that had reached train.steps: nothing trained
};

// Trains into run_dir. With resume, continues from run_dir/checkpoint.pt (its config must
// match cfg); without it, a run_dir that already holds a checkpoint is an error. stop_at > 0
// stops after that step (as an interruption would), leaving a checkpoint.
TrainSummary train_world_model(const RunConfig& rc, const std::string& run_dir, bool resume, int64_t stop_at = 0);
// The same from a resolved config's JSON (schema().defaults() with overrides merged), read once.
TrainSummary train_world_model(const Json& cfg, const std::string& run_dir, bool resume, int64_t stop_at = 0);

}  // namespace gcq
