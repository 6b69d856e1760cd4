// The GCQ world model (method §4-6): a frame encoder gives M codes per frame, the GCQ
// quantizer matches the clip against the action-shifted bump trajectories, a frame decoder
// draws the quantized codes. Prediction keeps shifting the matched bumps (no feedback).
// Left out here: the training loop (train/train.h) and the two-stage baselines.
#pragma once
#include <torch/torch.h>

#include <nlohmann/json.hpp>
#include <string>

#include "gcq/cann/codebook.h"
#include "gcq/models/validity_head.h"
#include "gcq/nets/backbones.h"
#include "gcq/options.h"
#include "gcq/quantizers/gcq.h"

namespace gcq {

// Normalises each neuron of each code of the encoder's output over the batch (running
// statistics in eval mode), then gives it the codebook's per-neuron mean and spread. Why:
// the bump codes are fixed, so nothing pulls the codes toward the latents as a learned VQ
// codebook would. At initialisation all frames of a dataset like the maze share most of
// their latent, so every frame matches the same bump of each module; the decoder then sees
// one input and learns the mean image, and the straight-through gradient alone moves the
// matches out of that state only after hundreds of steps. Centring removes the shared part,
// so the matches spread over the codebook from the first step (maze, ViT, 75 steps of Adam
// 1e-3 on single frames: 20.4 dB with it, 16.2 dB and one code per module without it).
// The same idea as the affine re-parameterisation of codebooks (Huh et al., 2023), applied
// to the latents because the codes must stay bumps.
class LatentNormImpl : public torch::nn::Module {
 public:
  LatentNormImpl(int64_t modules, const torch::Tensor& codes, double momentum = 0.1);
  // (N, M, D) -> (N, M, D)
  torch::Tensor forward(const torch::Tensor& s);
  // Between these two calls, training-mode forwards accumulate the plain average of the
  // batch statistics instead of the running one: with a fixed encoder, a pass over the data
  // gives the population statistics eval mode needs. (The running average lags an encoder
  // that is still changing; measured: eval PSNR 19.4 dB against 24.3 dB in training mode.)
  void begin_calibration();
  void end_calibration();

 private:
  double momentum_;
  int64_t calibrating_ = -1;  // batches averaged so far; -1 when not calibrating
  torch::Tensor running_mean_, running_var_, code_mean_, code_std_;
};
TORCH_MODULE(LatentNorm);

struct WorldModelOptions {
  bool latent_norm = true;  // a LatentNorm between the encoder and the quantizer
  // With spatial codes (nets/backbones.h), start their read-out and write-in as the map that puts
  // patch (i, j) of the patch grid at lattice site (i, j) of the torus (r (i, j) with
  // codebook resolution r), so a translation by one patch moves the bump by one move: the
  // action-equivariance the quantizer asks for holds at initialisation. Meant for data where
  // one move translates what moves by one patch (the maze's default: 4-pixel cells, patch
  // 4); skipped when the patch grid does not fit on the torus.
  bool spatial_init = true;
  // Ablations of method §3 (Table 2). codes = "learnable": the K codes become parameters,
  // initialised to the bumps, trained by the codebook term of Eq. 12 (gamma |sg[s] - s_hat|^2);
  // actions still move the code index. learnable_scale: each module's bump moves by a learned
  // multiple of one move per action (GcqQuantizer::forward_scaled). Fixed codes and whole
  // moves are the method.
  std::string codes = "fixed";
  bool learnable_scale = false;
  // > 0: the model has its own move-validity head of this window radius, trained with it
  // (validity.joint) and saved in its checkpoint.
  int64_t validity_window = 0;
  // false: LatentNorm normalises the static codes only, for every read-out (placed and heat
  // codes are never normalised).
  bool norm_moving = true;
};

struct WorldModelOutput {
  torch::Tensor frames;     // (B, T, C, H, W) decoded, in [0, 1]
  torch::Tensor latents;    // (B, T, M, D) the latents s the quantizer matched (after LatentNorm)
  QuantizerOutput quant;    // quantized (B, T, M, D), indices (B, M), codes (B, T, M), commitment
  torch::Tensor actions;    // (B, T-1) the actions inferred from the clip (forward without actions); else undefined
  WorldModelOutput to(const torch::Device& device) const;  // every tensor on `device`
};

// The model computes on the device of its parameters (module().to(device); CPU unless
// --device says otherwise). Each method below takes tensors on any device and gives its
// results on the device its input frames (or codes) came from: a CPU caller of a model on a
// GPU gets CPU tensors, and training, whose batches are on the model's device, moves nothing.
class GcqWorldModelImpl : public torch::nn::Module {
 public:
  // backbone.codes must equal the action map's modules and backbone.code_dim the codebook's D.
  GcqWorldModelImpl(const BackboneConfig& backbone, Codebook codebook, ActionMap map, QuantizerOptions options = {},
                    WorldModelOptions model_options = {});

  // frames (B, T, C, H, W) in [0, 1], actions (B, T-1). context > 0 matches only the first
  // `context` frames and predicts the rest by shifting. Undefined actions: the clip's actions
  // are inferred from its latents (infer_actions, docs/unknown_actions.md) and returned in
  // the output.
  WorldModelOutput forward(const torch::Tensor& frames, const torch::Tensor& actions, int64_t context = 0);
  // The same with the clip's cumulative shifts (B, T, M, 2) given instead of its actions: for
  // clips whose frames are not consecutive (the shifts then sum the actions between them).
  // Not for the learnable-action-scale ablation, which needs the actions.
  WorldModelOutput forward_shifts(const torch::Tensor& frames, const torch::Tensor& shifts, int64_t context = 0);
  // The actions (B, T-1) frames (B, T, C, H, W) show: infer_actions on their latents at the
  // current centre, without decoding (no gradient).
  torch::Tensor infer_actions(const torch::Tensor& frames);
  // Latents of frames (B, T, C, H, W) -> (B, T, M, D), as the quantizer sees them.
  torch::Tensor encode(const torch::Tensor& frames);
  // Frames of per-frame code indices (B, T, M) -> (B, T, C, H, W).
  torch::Tensor decode_codes(const torch::Tensor& codes);
  // From L context frames and their L-1 actions, the H frames after `future` actions (B, H).
  // Undefined context actions: inferred from the context frames (a model trained without actions).
  // Call it in eval mode: in training mode LatentNorm normalises over this batch.
  // intended: the actions are the agent's intended ones, and the model decides whether each
  // move moves the agent, with its move-validity head: in the context from each frame's own
  // codes, in the future open loop from its own state (the static codes of the last frame
  // seen, the bump where its moves so far put it). Needs a head (validity()).
  torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                        const torch::Tensor& future_actions, bool intended = false);
  // The effective actions the head makes of intended ones, from codes (B, M) of the state
  // before the first action and actions (B, H), open loop: (B, H).
  torch::Tensor judge_open_loop(const torch::Tensor& codes, const torch::Tensor& actions);

  // The move-validity head: the model's own (trained with it, in its checkpoint), or one
  // fitted after it and attached (attach_validity); nullptr without one.
  ValidityHead validity() const { return validity_; }
  bool owns_validity() const { return owns_validity_; }
  void attach_validity(ValidityHead head);

  // Recomputes the LatentNorm's statistics from frames (B, T, C, H, W), in chunks of
  // `batch` clips (a no-op without LatentNorm). Leaves the model in eval mode.
  void calibrate(const torch::Tensor& frames, int64_t batch);

  const GcqQuantizer& quantizer() const { return quantizer_; }
  // How centred the scores are that forward infers actions on (infer_actions' centre; 0, Eq. 8's
  // scores, unless training says otherwise).
  void set_infer_centre(double centre) { infer_centre_ = centre; }
  torch::Device device() const;  // its parameters' device
  // The learned action scale (M,), or an undefined tensor when the scale is fixed.
  const torch::Tensor& action_scale() const { return scale_; }
  Encoder encoder() const { return encoder_; }
  Decoder decoder() const { return decoder_; }

 private:
  Encoder encoder_{nullptr};
  Decoder decoder_{nullptr};
  LatentNorm norm_{nullptr};
  GcqQuantizer quantizer_;
  torch::Tensor codes_, scale_;  // ablation parameters (undefined for the method)
  ValidityHead validity_{nullptr};
  bool owns_validity_ = false;
  double infer_centre_ = 0;

  // Rebuilds the quantizer's codebook around the learnable codes, so its cached norms
  // follow the optimizer's updates.
  void refresh_codebook();
  // out.latents (B, T, M, D) -> out with its quantizer output and decoded frames.
  WorldModelOutput quantize_and_decode(WorldModelOutput out, const torch::Tensor& shifts, int64_t context);
};
TORCH_MODULE(GcqWorldModel);

// Codes (N, M) of observations (N, H, W, C) uint8 (or float in [0, 1]), each matched on its
// own (eval mode, no gradient).
torch::Tensor frame_codes(GcqWorldModel& model, const torch::Tensor& frames);

// Building the model from a resolved config: its action map from the dataset's moves (the
// first model.static_modules modules never move, the model.moving_modules others make the
// dataset's moves as one group), and loading a run folder's config and checkpoint (errors
// name the file). The JSON forms read the config once and call the typed ones.
class Dataset;
ActionMap model_action_map(const Dataset& data, const ModelOptions& model);
ActionMap model_action_map(const RunConfig& config);
BackboneConfig backbone_config(const RunConfig& config);
GcqWorldModel build_world_model(const RunConfig& config);
ActionMap model_action_map(const nlohmann::json& cfg);
BackboneConfig backbone_config(const nlohmann::json& cfg);
GcqWorldModel build_world_model(const nlohmann::json& cfg);
// A run folder's GCQ model (load_model's), on the CPU: planning, inverse modelling and the
// head's fitting read its codes there.
GcqWorldModel load_world_model(const std::string& run_dir, nlohmann::json* cfg_out = nullptr, bool fitted_head = true);

}  // namespace gcq
