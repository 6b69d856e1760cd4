// PSNR and SSIM against hand-computed cases and a slow, window-by-window reference.
#include <gtest/gtest.h>

#include <cmath>

#include "gcq/eval/metrics.h"
#include "test_util.h"

namespace gcq {
namespace {

// SSIM the obvious way: for every valid 11 x 11 window and channel, weighted means,
// variances and covariance with the normalised Gaussian, then the SSIM formula; mean over all.
double ssim_reference(const torch::Tensor& x, const torch::Tensor& y) {
  auto a = x.to(torch::kFloat64).contiguous(), b = y.to(torch::kFloat64).contiguous();
  const int64_t C = a.size(0), H = a.size(1), W = a.size(2);
  double w[11][11], wsum = 0;
  for (int i = 0; i < 11; ++i)
    for (int j = 0; j < 11; ++j) wsum += w[i][j] = std::exp(-((i - 5) * (i - 5) + (j - 5) * (j - 5)) / (2 * 1.5 * 1.5));
  auto pa = a.accessor<double, 3>(), pb = b.accessor<double, 3>();
  const double c1 = 1e-4, c2 = 9e-4;
  double total = 0;
  int64_t count = 0;
  for (int64_t c = 0; c < C; ++c)
    for (int64_t r = 0; r + 11 <= H; ++r)
      for (int64_t q = 0; q + 11 <= W; ++q) {
        double mx = 0, my = 0, xx = 0, yy = 0, xy = 0;
        for (int i = 0; i < 11; ++i)
          for (int j = 0; j < 11; ++j) {
            const double g = w[i][j] / wsum, u = pa[c][r + i][q + j], v = pb[c][r + i][q + j];
            mx += g * u, my += g * v, xx += g * u * u, yy += g * v * v, xy += g * u * v;
          }
        const double sx = xx - mx * mx, sy = yy - my * my, sxy = xy - mx * my;
        total += ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2));
        ++count;
      }
  return total / count;
}

TEST(Metrics, PsnrHandCases) {
  // A uniform error of 0.1 is an MSE of 0.01: 20 dB. Half the pixels off by 0.2: MSE 0.02.
  auto x = torch::full({2, 3, 8, 8}, 0.5);
  auto y = x.clone();
  y[0] += 0.1;
  y[1].narrow(2, 0, 4) += 0.2;
  auto p = psnr(y, x);
  EXPECT_NEAR(p[0].item<double>(), 20.0, 1e-4);
  EXPECT_NEAR(p[1].item<double>(), -10 * std::log10(0.02), 1e-4);
  // Identical images are clamped to 100 dB, so a mean over images stays finite.
  EXPECT_DOUBLE_EQ(psnr(x, x)[0].item<double>(), 100.0);
  // Per image, not over the batch: the mean of the two PSNRs, not the PSNR of the mean MSE.
  EXPECT_NE(p.mean().item<double>(), -10 * std::log10(0.015));
}

TEST(Metrics, SsimHandCases) {
  // Identical images: 1. Constant images a and b: the variances vanish, leaving the
  // luminance term (2ab + C1) / (a^2 + b^2 + C1).
  auto x = torch::rand({1, 3, 16, 16}, torch::TensorOptions().dtype(torch::kFloat64));
  EXPECT_NEAR(ssim(x, x)[0].item<double>(), 1.0, 1e-12);
  const double a = 0.3, b = 0.7, c1 = 1e-4;
  auto s = ssim(torch::full({1, 1, 11, 11}, a), torch::full({1, 1, 11, 11}, b));
  EXPECT_NEAR(s[0].item<double>(), (2 * a * b + c1) / (a * a + b * b + c1), 1e-6);
  // Inverting contrast around the mean makes the structure term negative.
  auto ramp = torch::linspace(0.2, 0.8, 16).view({1, 1, 1, 16}).expand({1, 1, 16, 16}).contiguous();
  EXPECT_LT(ssim(ramp, 1.0 - ramp)[0].item<double>(), 0.0);
}

TEST(Metrics, SsimMatchesWindowReference) {
  torch::manual_seed(3);
  auto x = torch::rand({3, 3, 20, 17});
  auto y = (x + 0.2 * torch::randn({3, 3, 20, 17})).clamp(0, 1);
  y[2] = torch::rand({3, 20, 17});  // an unrelated image
  auto fast = ssim(x, y);
  for (int64_t i = 0; i < 3; ++i) EXPECT_NEAR(fast[i].item<double>(), ssim_reference(x[i], y[i]), 1e-9) << "image " << i;
}

TEST(Metrics, PsnrMatchesLoopReference) {
  torch::manual_seed(4);
  auto x = torch::rand({2, 3, 5, 7}), y = torch::rand({2, 3, 5, 7});
  auto fast = psnr(x, y);
  for (int64_t i = 0; i < 2; ++i) {
    double se = 0;
    auto a = x[i].to(torch::kFloat64).flatten(), b = y[i].to(torch::kFloat64).flatten();
    for (int64_t k = 0; k < a.numel(); ++k) se += std::pow(a[k].item<double>() - b[k].item<double>(), 2);
    EXPECT_NEAR(fast[i].item<double>(), 10 * std::log10(a.numel() / se), 1e-9);
  }
}

TEST(Metrics, BadInputIsAClearError) {
  auto msg = test::error_of([] { psnr(torch::zeros({1, 3, 8, 8}), torch::zeros({1, 3, 8, 9})); });
  EXPECT_NE(msg.find("(1, 3, 8, 9)"), std::string::npos) << msg;
  msg = test::error_of([] { ssim(torch::zeros({1, 3, 8, 8}), torch::zeros({1, 3, 8, 8})); });
  EXPECT_NE(msg.find("at least 11 x 11"), std::string::npos) << msg;
  msg = test::error_of([] {
    auto x = torch::zeros({1, 3, 12, 12});
    x[0][0][0][0] = std::nan("");
    psnr(x, torch::zeros({1, 3, 12, 12}));
  });
  EXPECT_NE(msg.find("NaN"), std::string::npos) << msg;
}

}  // namespace
}  // namespace gcq
