// PSNR and SSIM. SSIM uses a separable Gaussian filter without padding (the "valid" window).
#include "gcq/eval/metrics.h"

#include <cmath>

#include "gcq/core/common.h"

namespace gcq {

namespace {
void check_pair(const char* op, const torch::Tensor& x, const torch::Tensor& y) {
  GCQ_CHECK(x.dim() == 4 && x.sizes() == y.sizes(), op,
            "expected two (N, C, H, W) batches of one shape, got " << shape_str(x.sizes()) << " and " << shape_str(y.sizes()));
  GCQ_CHECK(torch::isfinite(x).all().item<bool>() && torch::isfinite(y).all().item<bool>(), op,
            "images contain NaN or Inf values (a diverged model?)");
}
}  // namespace

double bits_per_clip(int64_t modules, int64_t codebook_size, int64_t frames, bool per_frame) {
  GCQ_CHECK(modules >= 1 && codebook_size >= 1 && frames >= 1, "gcq::bits_per_clip",
            "expected modules, codebook size and frames >= 1, got " << modules << ", " << codebook_size << ", " << frames);
  return (per_frame ? frames : 1) * modules * std::log2(static_cast<double>(codebook_size));
}

torch::Tensor psnr(const torch::Tensor& x, const torch::Tensor& y) {
  check_pair("gcq::psnr", x, y);
  auto mse = (x.to(torch::kFloat64) - y.to(torch::kFloat64)).pow(2).flatten(1).mean(1);
  return (-10.0 * torch::log10(mse.clamp_min(1e-10))).clamp_max(100.0);
}

torch::Tensor ssim(const torch::Tensor& x_in, const torch::Tensor& y_in) {
  check_pair("gcq::ssim", x_in, y_in);
  GCQ_CHECK(x_in.size(2) >= 11 && x_in.size(3) >= 11, "gcq::ssim", "images must be at least 11 x 11, got " << shape_str(x_in.sizes()));
  auto x = x_in.to(torch::kFloat64), y = y_in.to(torch::kFloat64);
  const int64_t C = x.size(1);
  auto g = torch::arange(11, torch::kFloat64).sub(5).pow(2).div(-2 * 1.5 * 1.5).exp();
  g = g / g.sum();
  auto wh = g.view({1, 1, 1, 11}).repeat({C, 1, 1, 1}), wv = g.view({1, 1, 11, 1}).repeat({C, 1, 1, 1});
  auto blur = [&](const torch::Tensor& t) {
    const std::vector<int64_t> one = {1, 1}, zero = {0, 0};
    auto h = torch::conv2d(t, wh, torch::Tensor(), one, zero, one, C);
    return torch::conv2d(h, wv, torch::Tensor(), one, zero, one, C);
  };
  const double c1 = 0.01 * 0.01, c2 = 0.03 * 0.03;
  auto mx = blur(x), my = blur(y);
  auto sxx = blur(x * x) - mx * mx, syy = blur(y * y) - my * my, sxy = blur(x * y) - mx * my;
  auto map = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2));
  return map.flatten(1).mean(1);
}

}  // namespace gcq
