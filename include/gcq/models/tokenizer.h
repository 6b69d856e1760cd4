// A per-frame tokenizer: encoder -> any registered quantizer -> decoder, each frame on its own.
// It is the first stage of the two-stage world models the paper compares against (a VQ-VAE,
// then a dynamics model on its codes), and the static (T = 1) comparison of GCQ, VQ-VAE and
// FSQ on reconstruction. GCQ here matches every frame alone (a clip of one frame, no actions).
#pragma once
#include <torch/torch.h>

#include <memory>

#include "gcq/nets/backbones.h"
#include "gcq/quantizers/quantizer.h"

namespace gcq {

struct TokenizerOutput {
  torch::Tensor frames;  // (B, T, C, H, W) decoded, in [0, 1]
  Quantized quant;       // quantized (B, T, M, D), indices (B, T, M), commitment, codebook loss
};

class TokenizerImpl : public torch::nn::Module {
 public:
  // backbone.codes is M and backbone.code_dim must be the quantizer's D.
  TokenizerImpl(const BackboneConfig& backbone, std::shared_ptr<Quantizer> quantizer);
  // frames (B, T, C, H, W) in [0, 1].
  TokenizerOutput forward(const torch::Tensor& frames);
  // The codes of frames (B, T, M), and frames back from codes (the dynamics models' input and output).
  torch::Tensor encode_indices(const torch::Tensor& frames);
  torch::Tensor decode_indices(const torch::Tensor& indices);
  // The training loss: mean squared reconstruction error (per pixel `weights` (B, T, 1, H, W)
  // when given) + beta commitment + the codebook loss (when the quantizer has one).
  torch::Tensor loss(const TokenizerOutput& out, const torch::Tensor& frames, double beta,
                     const torch::Tensor& weights = {}) const;

  Quantizer& quantizer() { return *quantizer_; }
  Encoder encoder() const { return encoder_; }
  Decoder decoder() const { return decoder_; }

 private:
  Encoder encoder_{nullptr};
  Decoder decoder_{nullptr};
  std::shared_ptr<Quantizer> quantizer_;

  Quantized quantize_frames(const torch::Tensor& frames);  // (B, T, C, H, W) -> each frame alone
};
TORCH_MODULE(Tokenizer);

}  // namespace gcq
