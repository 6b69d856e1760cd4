// The GCQ world model (method §4-6): a frame encoder gives M codes per frame, the GCQ
// quantizer matches the clip against the action-shifted bump trajectories, a frame decoder
// draws the quantized codes. Prediction keeps shifting the matched bumps (no feedback).
// Left out here: the training loop (train.h) and the two-stage baselines.
#pragma once
#include <torch/torch.h>

#include "gcq/codebook.h"
#include "gcq/nets.h"
#include "gcq/quantizer.h"

namespace gcq {

struct WorldModelOutput {
  torch::Tensor frames;     // (B, T, C, H, W) decoded, in [0, 1]
  torch::Tensor latents;    // (B, T, M, D) encoder output s
  QuantizerOutput quant;    // quantized (B, T, M, D), indices (B, M), codes (B, T, M), commitment
};

class GcqWorldModelImpl : public torch::nn::Module {
 public:
  // backbone.codes must equal the action map's modules and backbone.code_dim the codebook's D.
  GcqWorldModelImpl(const BackboneConfig& backbone, Codebook codebook, ActionMap map, QuantizerOptions options = {});

  // frames (B, T, C, H, W) in [0, 1], actions (B, T-1). context > 0 matches only the first
  // `context` frames and predicts the rest by shifting.
  WorldModelOutput forward(const torch::Tensor& frames, const torch::Tensor& actions, int64_t context = 0);
  // Latents of frames (B, T, C, H, W) -> (B, T, M, D).
  torch::Tensor encode(const torch::Tensor& frames);
  // Frames of per-frame code indices (B, T, M) -> (B, T, C, H, W).
  torch::Tensor decode_codes(const torch::Tensor& codes);
  // From L context frames and their L-1 actions, the H frames after `future` actions (B, H).
  torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                        const torch::Tensor& future_actions);

  const GcqQuantizer& quantizer() const { return quantizer_; }
  Encoder encoder() const { return encoder_; }
  Decoder decoder() const { return decoder_; }

 private:
  Encoder encoder_{nullptr};
  Decoder decoder_{nullptr};
  GcqQuantizer quantizer_;
};
TORCH_MODULE(GcqWorldModel);

}  // namespace gcq
