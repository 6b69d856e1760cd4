// Slow, obvious references of the fast kernels, for tests and benchmarks only: loops over
// samples, modules, candidates, frames and neurons, in float64. Never used by the product.
#pragma once
#include <torch/torch.h>

#include <limits>

#include "gcq/cann/codebook.h"

namespace gcq::reference {

// Eq. 8 by brute force: for every base code i, the L2 distance of the whole clip to the
// trajectory e_{i + D_t}; the smallest wins, ties to the lowest index.
inline torch::Tensor match(const Codebook& cb, const torch::Tensor& latents, const torch::Tensor& shifts) {
  auto s = latents.to(torch::kFloat64).contiguous();
  auto e = cb.codes().detach().to(torch::kFloat64).contiguous();
  auto sh = shifts.to(torch::kInt64).contiguous();
  const int64_t B = s.size(0), T = s.size(1), M = s.size(2), D = s.size(3), K = cb.size();
  auto sa = s.accessor<double, 4>();
  auto ea = e.accessor<double, 2>();
  auto ha = sh.accessor<int64_t, 4>();
  auto out = torch::zeros({B, M}, torch::kInt64);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t m = 0; m < M; ++m) {
      double best = std::numeric_limits<double>::infinity();
      int64_t best_i = 0;
      for (int64_t i = 0; i < K; ++i) {
        double dist = 0;
        for (int64_t t = 0; t < T; ++t) {
          const int64_t j = cb.shifted(i, ha[b][t][m][0], ha[b][t][m][1]);
          for (int64_t d = 0; d < D; ++d) {
            const double diff = sa[b][t][m][d] - ea[j][d];
            dist += diff * diff;
          }
        }
        if (dist < best) best = dist, best_i = i;
      }
      out[b][m] = best_i;
    }
  return out;
}

// The shift-and-add of quantizers/gcq.h by loops.
inline torch::Tensor shift_sum(const torch::Tensor& x, const torch::Tensor& shifts) {
  const int64_t B = x.size(0), T = x.size(1), M = x.size(2), S = x.size(3);
  auto xd = x.to(torch::kFloat64);
  auto out = torch::zeros({B, M, S, S}, torch::kFloat64);
  auto xa = xd.accessor<double, 5>();
  auto oa = out.accessor<double, 4>();
  auto ha = shifts.accessor<int64_t, 4>();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t t = 0; t < T; ++t)
      for (int64_t m = 0; m < M; ++m)
        for (int64_t i = 0; i < S; ++i)
          for (int64_t j = 0; j < S; ++j)
            oa[b][m][i][j] += xa[b][t][m][(i + ha[b][t][m][0]) % S][(j + ha[b][t][m][1]) % S];
  return out;
}

}  // namespace gcq::reference
