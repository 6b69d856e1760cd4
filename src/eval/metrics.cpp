// PSNR and SSIM. SSIM uses a separable Gaussian filter without padding (the "valid" window).
#include "gcq/eval/metrics.h"

#include <cmath>
#include <limits>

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

Relabelling best_relabelling(const torch::Tensor& truth_in, const torch::Tensor& inferred_in, int64_t labels) {
  const char* op = "gcq::best_relabelling";
  GCQ_CHECK(labels >= 1, op, "labels must be at least 1, got " << labels);
  GCQ_CHECK(truth_in.sizes() == inferred_in.sizes(), op,
            "truth " << shape_str(truth_in.sizes()) << " and inferred " << shape_str(inferred_in.sizes()) << " differ in shape");
  const auto truth = truth_in.to(torch::kCPU, torch::kInt64).reshape({-1});
  const auto inferred = inferred_in.to(torch::kCPU, torch::kInt64).reshape({-1});
  for (const auto* t : {&truth, &inferred})
    if (t->numel() > 0)
      GCQ_CHECK(t->min().item<int64_t>() >= 0 && t->max().item<int64_t>() < labels, op,
                "ids must be in [0, " << labels << "), got [" << t->min().item<int64_t>() << ", " << t->max().item<int64_t>() << "]");
  Relabelling out;
  out.confusion = torch::zeros({labels * labels}, torch::kInt64)
                      .index_add_(0, truth * labels + inferred, torch::ones_like(truth))
                      .view({labels, labels});
  // Hungarian algorithm (potentials u, v; O(n^3)) minimising cost = -count.
  const int64_t n = labels;
  const auto conf = out.confusion.accessor<int64_t, 2>();
  const double inf = std::numeric_limits<double>::infinity();
  std::vector<double> u(n + 1, 0), v(n + 1, 0);
  std::vector<int64_t> p(n + 1, 0), way(n + 1, 0);  // p[j]: the row assigned to column j (1-based)
  for (int64_t i = 1; i <= n; ++i) {
    p[0] = i;
    int64_t j0 = 0;
    std::vector<double> minv(n + 1, inf);
    std::vector<char> used(n + 1, 0);
    do {
      used[j0] = 1;
      const int64_t i0 = p[j0];
      double delta = inf;
      int64_t j1 = 0;
      for (int64_t j = 1; j <= n; ++j) {
        if (used[j]) continue;
        const double cur = -static_cast<double>(conf[i0 - 1][j - 1]) - u[i0] - v[j];
        if (cur < minv[j]) minv[j] = cur, way[j] = j0;
        if (minv[j] < delta) delta = minv[j], j1 = j;
      }
      for (int64_t j = 0; j <= n; ++j) {
        if (used[j]) {
          u[p[j]] += delta;
          v[j] -= delta;
        } else {
          minv[j] -= delta;
        }
      }
      j0 = j1;
    } while (p[j0] != 0);
    do {
      const int64_t j1 = way[j0];
      p[j0] = p[j1];
      j0 = j1;
    } while (j0 != 0);
  }
  out.map.assign(static_cast<size_t>(n), 0);
  int64_t agree = 0;
  for (int64_t j = 1; j <= n; ++j) {
    out.map[static_cast<size_t>(p[j] - 1)] = j - 1;
    agree += conf[p[j] - 1][j - 1];
  }
  out.accuracy = truth.numel() > 0 ? static_cast<double>(agree) / static_cast<double>(truth.numel()) : 0.0;
  return out;
}

}  // namespace gcq
