// Training and evaluating the GCQ world model on the built-in maze (the project's main job).
// A run folder holds config.json (the resolved config), checkpoint.pt (model, optimizer,
// step, RNG; written atomically), metrics.jsonl (one line per logged step) and samples.
// Left out: other datasets and the two-stage baselines (later issues).
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/config.h"
#include "gcq/features.h"
#include "gcq/maze.h"
#include "gcq/world_model.h"

namespace gcq {

// Frames (..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]; to_hwc moves channels back.
torch::Tensor to_chw(const torch::Tensor& frames);
torch::Tensor to_hwc(const torch::Tensor& frames);

// The maze's action map for the world model: the first model.static_modules modules never
// move, the model.moving_modules others move with the agent (row -> theta, column -> phi).
ActionMap maze_action_map(const Json& cfg);
BackboneConfig backbone_config(const Json& cfg);
GcqWorldModel build_world_model(const Json& cfg);

// Datasets of a config: training episodes, new episodes of the training mazes, and unseen
// mazes (seeds from kMazeUnseenSeedBegin); `steps` frames each (0: data.steps), `episodes`
// episodes (0: eval.episodes).
MazeDatasetConfig train_data_config(const Json& cfg);
MazeDatasetConfig heldout_data_config(const Json& cfg, bool unseen_mazes, int64_t steps, int64_t episodes = 0);

// The training episodes: loaded from data.dir when set (its maze size and image size must
// match the config), else generated from data.*.
MazeDataset training_dataset(const Json& cfg);

// Training's loss pieces beyond Eq. 10 (each an option, measured against the plain form):
// a per-pixel weight (B, T, 1, H, W), mean 1, growing as a pixel's colour gets rarer in the
// batch x (B, T, 3, H, W) (train.rare_weight); and the frame tie (train.frame_tie), the
// cross-entropy of each frame's own reading of the moving modules against the clip's
// trajectory codes, latents (B, T, M, D), codes (B, T, M), moving (Mv,) module indices.
torch::Tensor rarity_weight(const torch::Tensor& x);
torch::Tensor frame_tie_loss(const GcqWorldModel& model, const torch::Tensor& latents, const torch::Tensor& codes,
                             const torch::Tensor& moving);

struct TrainSummary {
  int64_t step = 0;
  double loss = 0, psnr = 0;  // last logged values
  double seconds = 0;
  bool already_finished = false;  // resumed a run that had reached train.steps: nothing trained
};

// Trains into run_dir. With resume, continues from run_dir/checkpoint.pt (its config must
// match cfg); without it, a run_dir that already holds a checkpoint is an error. stop_at > 0
// stops after that step (as an interruption would), leaving a checkpoint.
TrainSummary train_world_model(const Json& cfg, const std::string& run_dir, bool resume, int64_t stop_at = 0);

// Loads the run's config and checkpoint (errors name the file).
GcqWorldModel load_world_model(const std::string& run_dir, Json* cfg_out = nullptr);

// Evaluates prediction on held-out episodes of training mazes and on unseen mazes: PSNR (per
// image, range 1), SSIM, agent accuracy and wall-pixel error per horizon step; codebook usage;
// with eval.fd, FD-gcqnet (and FID with eval.inception) and KID at eval.fd_horizons with the
// real-vs-real floor; bits per clip. Writes metrics.json, report.html (self-contained) and its
// PNGs into out_dir; returns the metrics.
Json evaluate_world_model(const std::string& run_dir, const std::string& out_dir, const Json& overrides);

// The gcqnet-v1 weights used when eval.featnet is empty: $GCQ_CACHE/gcqnet-v1.pt, else
// $XDG_CACHE_HOME/gcq/..., else ~/.cache/gcq/... (trained there on first use).
std::string default_featnet_path();
// gcqnet (eval.featnet, or the default file, trained when missing), then Inception when
// eval.inception names a weights file.
std::vector<std::unique_ptr<FeatureExtractor>> eval_feature_extractors(const Json& cfg);

// Writes PNG strips (context | prediction | ground truth) of a few held-out episodes.
std::string predict_strips(const std::string& run_dir, const std::string& out_dir, int64_t episodes, int64_t context,
                           int64_t horizon, bool unseen);
// The same with a loaded model (eval mode) and its config.
std::string predict_strips(GcqWorldModel& model, const Json& cfg, const std::string& out_dir, int64_t episodes,
                           int64_t context, int64_t horizon, bool unseen);

}  // namespace gcq
