// Image metrics on frames in [0, 1]: PSNR (per-image mean, data range 1) and SSIM (Gaussian
// window 11 x 11, sigma 1.5, K1 = 0.01, K2 = 0.03, mean over channels and the valid window).
// Left out for now: Frechet distances and KID (a later issue).
#pragma once
#include <torch/torch.h>

namespace gcq {

// x, y (N, C, H, W) in [0, 1] -> (N,) PSNR in dB of each image; identical images give +inf
// clamped to 100 dB so averages stay finite.
torch::Tensor psnr(const torch::Tensor& x, const torch::Tensor& y);
// x, y (N, C, H, W) in [0, 1] -> (N,) SSIM of each image.
torch::Tensor ssim(const torch::Tensor& x, const torch::Tensor& y);

}  // namespace gcq
