// One interface for the quantizers: GCQ (a latent sequence matched against action-shifted
// trajectories of fixed codes), VQ-VAE (a learned codebook, each vector on its own; vq.h) and
// FSQ (bounded per-dimension rounding, no codebook; fsq.h). Latents are (B, T, M, D): B clips
// of T frames of M vectors of D numbers. Every quantizer gives the straight-through output,
// per-frame code indices that decode back to it, and its loss terms; the conformance test
// (Quantizers.EveryRegisteredQuantizerConforms) holds each one to that.
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/options.h"

namespace gcq {

struct Quantized {
  // (B, T, M, D): the codes' values forward; backward, the gradient skips the quantization
  // (straight through: the identity to the latents for GCQ and VQ; FSQ's skips the rounding).
  torch::Tensor quantized;
  torch::Tensor indices;     // (B, T, M) int64 per-frame code indices in [0, codebook_size())
  torch::Tensor commitment;  // scalar mean (s - sg[s_hat])^2 (0 where there is none: FSQ)
  torch::Tensor codebook_loss;  // scalar mean (sg[s] - s_hat)^2 that trains a codebook by gradient; undefined otherwise
};

class Quantizer : public torch::nn::Module {
 public:
  virtual std::string name() const = 0;
  // latents (B, T, M, D); actions (B, T-1) move GCQ's codes, the others ignore them (they may
  // be undefined). In training mode a quantizer may update its state (VQ's EMA codebook,
  // k-means start, dead-code restarts); in eval mode it is a pure function.
  virtual Quantized quantize(const torch::Tensor& latents, const torch::Tensor& actions) = 0;
  // Per-frame code indices (..., M) -> their values (..., M, D).
  virtual torch::Tensor decode(const torch::Tensor& indices) = 0;
  virtual int64_t codebook_size() const = 0;  // distinct indices a vector can take
  virtual int64_t dim() const = 0;            // D
  // Bits that identify a clip's codes: T M log2 K for quantizers of single vectors; GCQ's
  // codes follow from one base code per module and the actions, M log2 K.
  virtual double bits_per_clip(int64_t frames, int64_t modules) const;
};

// What a quantizer is built for: D numbers per vector and M vectors per frame, from the
// config's sections (quantizer.*, vq.*, fsq.*). GCQ also reads the codebook (cann.*,
// codebook.*) and needs the action map that moves its modules (the world model's, from the
// dataset: models/world_model.h's model_action_map); the others ignore it.
struct QuantizerInfo {
  std::string name;
  std::string help;
  std::shared_ptr<Quantizer> (*make)(const RunConfig& config, int64_t dim, int64_t modules, const ActionMap* actions);
};

// Every quantizer. Adding one: a file with its class, one line in this table (quantizer.cpp);
// the conformance test covers it.
const std::vector<QuantizerInfo>& quantizer_registry();
std::vector<std::string> quantizer_names();
std::shared_ptr<Quantizer> make_quantizer(const std::string& name, const RunConfig& config, int64_t dim, int64_t modules,
                                          const ActionMap* actions = nullptr);

// Code usage over a window of indices (any shape, values in [0, K)): codes used, perplexity
// (exp of the entropy of the usage distribution) and dead codes (never used in the window).
struct UsageStats {
  int64_t used = 0, dead = 0;
  double perplexity = 0;
};
UsageStats usage_stats(const torch::Tensor& counts);  // counts (K,) over the window

}  // namespace gcq
