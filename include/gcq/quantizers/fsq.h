// FSQ, finite scalar quantization (Mentzer et al., 2024): each of d dimensions is bounded by a
// tanh to its L_i levels and rounded with the straight-through estimator. The codebook is the
// grid of levels (K = prod L_i), fixed, with no codebook loss and no commitment. Latents of
// D != d numbers are projected to d dimensions and back by two linear maps that train with
// the model.
#pragma once
#include <torch/torch.h>

#include <vector>

#include "gcq/quantizers/options.h"
#include "gcq/nets/linear.h"
#include "gcq/quantizers/quantizer.h"

namespace gcq {

class FiniteScalarQuantizer : public Quantizer {
 public:
  FiniteScalarQuantizer(int64_t dim, const FsqOptions& options);
  std::string name() const override { return "fsq"; }
  Quantized quantize(const torch::Tensor& latents, const torch::Tensor& actions) override;
  torch::Tensor decode(const torch::Tensor& indices) override;
  int64_t codebook_size() const override { return size_; }
  int64_t dim() const override { return dim_; }
  const std::vector<int64_t>& levels() const { return levels_; }

  // The smooth part: latents (..., D) -> bounded values (..., d), each in (-L_i / 2, L_i / 2)
  // (before rounding, in level units), and the map back from rounded levels to (..., D).
  torch::Tensor bound(const torch::Tensor& latents);
  torch::Tensor unbound(const torch::Tensor& levels);

 private:
  int64_t dim_, size_ = 1;
  std::vector<int64_t> levels_;
  torch::Tensor half_, offset_, shift_, basis_;  // (d,) each
  Linear in_{nullptr}, out_{nullptr};  // when D != d
};

// "8,5,5,5" -> {8, 5, 5, 5}; an error naming `option` otherwise.
std::vector<int64_t> parse_levels(const std::string& text, const std::string& option);

}  // namespace gcq
