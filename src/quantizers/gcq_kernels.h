// What the quantizer's two units share (gcq.cpp: matching, trajectories, the straight-through
// op, usage; gcq_fused.cpp: matching and the straight-through forward fused in one pass).
#pragma once

#include <torch/torch.h>

#include "gcq/quantizers/gcq.h"

namespace gcq::detail {

// latents (B, T, M, D) against the codebook and shifts (B, T, M, 2); errors name op.
void check_inputs(const char* op, const Codebook& cb, const torch::Tensor& latents, const torch::Tensor& shifts);
// Names the first non-finite latent (of sample b0 on) in the error.
[[noreturn]] void fail_non_finite(const char* op, const torch::Tensor& latents, int64_t b0);
// The straight-through backward: gq + 2 gc (s - codes[flat]) / numel.
torch::Tensor straight_through_grad(const torch::Tensor& s, const torch::Tensor& codes, const torch::Tensor& flat,
                                    const torch::Tensor& gq, const torch::Tensor& gc);

// o = c (one quantized row of D), returning sum (x - c)^2 (eight partial sums, vectorised).
inline double copy_code(const float* c, const float* x, float* o, int64_t D) {
  float part[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t d = 0;
  for (; d + 8 <= D; d += 8)
    for (int l = 0; l < 8; ++l) {
      o[d + l] = c[d + l];
      const float diff = x[d + l] - c[d + l];
      part[l] += diff * diff;
    }
  for (; d < D; ++d) {
    o[d] = c[d];
    part[0] += (x[d] - c[d]) * (x[d] - c[d]);
  }
  double row = 0;
  for (float p : part) row += p;
  return row;
}

}  // namespace gcq::detail
