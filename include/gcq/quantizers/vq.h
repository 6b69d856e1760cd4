// VQ-VAE's quantizer (van den Oord et al., 2017), each vector on its own against a learned
// codebook, with what VQ libraries give: EMA codebook updates (Razavi et al., 2019), k-means
// initialisation from the first training batch, dead-code restarts (codes used too little
// over a window re-seeded from the batch's latents), cosine-similarity codebooks, and code
// usage over the window. The straight-through estimator passes the gradient to the latents;
// the commitment term pulls them to their codes. Without EMA the codebook learns from the
// codebook loss.
#pragma once
#include <torch/torch.h>

#include "gcq/quantizers/options.h"
#include "gcq/quantizers/quantizer.h"

namespace gcq {

class VectorQuantizer : public Quantizer {
 public:
  VectorQuantizer(int64_t dim, const VqOptions& options);
  std::string name() const override { return "vq"; }
  Quantized quantize(const torch::Tensor& latents, const torch::Tensor& actions) override;
  torch::Tensor decode(const torch::Tensor& indices) override;
  int64_t codebook_size() const override { return options_.codes; }
  int64_t dim() const override { return dim_; }

  // The codebook (K, D) as matched (unit rows with vq.cosine).
  torch::Tensor codebook() const;
  // Nearest codes of vectors (N, D) -> (N,) int64 (ties: the lowest index).
  torch::Tensor nearest(const torch::Tensor& vectors) const;
  // Uses of each code in the current window (K,), and their statistics.
  const torch::Tensor& window_counts() const { return counts_; }
  UsageStats usage() const { return usage_stats(counts_); }
  int64_t restarts() const { return restarts_.item<int64_t>(); }  // codes re-seeded so far

 private:
  int64_t dim_;
  VqOptions options_;
  torch::Tensor embed_;                     // (K, D): a parameter without EMA, a buffer with it
  torch::Tensor cluster_size_, embed_sum_;  // EMA state (K,), (K, D)
  torch::Tensor initialized_, counts_, steps_, restarts_;

  void kmeans_start(const torch::Tensor& vectors);
  void ema_update(const torch::Tensor& vectors, const torch::Tensor& index);
  void restart_dead(const torch::Tensor& vectors);
};

// k-means (Lloyd's iterations) of vectors (N, D) into k centres, seeded by k-means++; empty
// clusters keep their centre.
torch::Tensor kmeans(const torch::Tensor& vectors, int64_t k, int64_t iterations);

}  // namespace gcq
