// Image metrics on frames in [0, 1]: PSNR (per-image mean, data range 1) and SSIM (Gaussian
// window 11 x 11, sigma 1.5, K1 = 0.01, K2 = 0.03, mean over channels and the valid window).
// Feature-distribution distances (Frechet distance, KID) live in features.h.
#pragma once
#include <torch/torch.h>

#include <vector>

namespace gcq {

// x, y (N, C, H, W) in [0, 1] -> (N,) PSNR in dB of each image; identical images give +inf
// clamped to 100 dB so averages stay finite.
torch::Tensor psnr(const torch::Tensor& x, const torch::Tensor& y);
// x, y (N, C, H, W) in [0, 1] -> (N,) SSIM of each image.
torch::Tensor ssim(const torch::Tensor& x, const torch::Tensor& y);
// NaN or Inf pixels are an error in both (a diverged model must not report a number).

// Bits to store a clip of `frames` frames given its actions: GCQ codes the whole clip with one
// base index per module (modules * log2 K); per-frame VQ with the same M codes of K entries
// per frame needs frames * modules * log2 K.
double bits_per_clip(int64_t modules, int64_t codebook_size, int64_t frames, bool per_frame);

// Labels a model made up (inferred actions) scored against the true ones up to the best
// relabelling: the one-to-one map of true ids to inferred ids under which they agree most
// often (the assignment problem on the confusion matrix, solved exactly by the Hungarian
// algorithm). truth, inferred: int64 of one shape, ids in [0, labels).
struct Relabelling {
  std::vector<int64_t> map;  // (labels,) true id -> inferred id
  torch::Tensor confusion;   // (labels, labels) int64 counts, [true][inferred]
  double accuracy = 0;       // fraction of ids equal after relabelling (0 for no ids)
};
Relabelling best_relabelling(const torch::Tensor& truth, const torch::Tensor& inferred, int64_t labels);

}  // namespace gcq
