// The nets' kernels against their references: the AVX-512 softmax and the portable loop, the
// fused and frame attention against the plain ops, the linear layer's bf16 and float32
// products against LibTorch's and float64.
#include <gtest/gtest.h>

#include "gcq/core/common.h"
#include "gcq/core/simd.h"
#include "gcq/nets/attention.h"
#include "gcq/nets/linear.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

// The attention's softmax on AVX-512 against its portable loop (std::exp): rows shorter than,
// equal to and longer than a register, spreads from 0.01 to 300 (so that exp underflows to 0
// in the far tail), a row of equal scores; every value within 4 ulp (relative 5e-7) where it
// is above 1e-30, and rows summing to 1. Its backward row, and the portable one, within 1e-6 of
// float64 on the scale that rounding the row's sum can cost.
TEST(Nets, SoftmaxOnAvx512MatchesThePortableLoop) {
  if (!simd_available()) GTEST_SKIP() << "this CPU has no AVX-512F";
  torch::manual_seed(3);
  for (int64_t cols : {1, 5, 16, 17, 68, 100}) {
    for (double spread : {0.01, 1.0, 30.0, 300.0}) {
      auto x = torch::randn({7, cols}) * spread;
      x[6].fill_(2.5);
      auto fast = x.clone(), slow = x.clone();
      set_simd(true);
      softmax_rows(fast.data_ptr<float>(), 7, cols);
      set_simd(false);
      softmax_rows(slow.data_ptr<float>(), 7, cols);
      set_simd(true);
      const auto big = slow.abs() > 1e-30;
      const double rel = ((fast - slow).abs() / slow.abs().clamp_min(1e-30)).masked_select(big).max().item<double>();
      EXPECT_LE(rel, 5e-7) << cols << " columns, spread " << spread;
      EXPECT_LE((fast - slow).abs().masked_select(big.logical_not()).sum().item<double>(), 1e-29);
      EXPECT_TRUE(torch::allclose(fast.sum(1), torch::ones({7}), 1e-6, 1e-6));
      EXPECT_TRUE(torch::isfinite(fast).all().item<bool>());
      // The backward row: P (dP - rowsum(dP P)), against float64.
      auto dp = torch::randn({7, cols}), dfast = dp.clone(), dslow = dp.clone();
      for (int64_t r = 0; r < 7; ++r) {
        set_simd(true);
        softmax_grad_row(slow[r].data_ptr<float>(), dfast[r].data_ptr<float>(), cols);
        set_simd(false);
        softmax_grad_row(slow[r].data_ptr<float>(), dslow[r].data_ptr<float>(), cols);
      }
      set_simd(true);
      auto p64 = slow.to(torch::kFloat64), d64 = dp.to(torch::kFloat64);
      auto exact = p64 * (d64 - (d64 * p64).sum(1, true));
      // The error's natural scale: p (|dP| + sum |dP p|), what rounding the sum can cost.
      const auto scale = p64 * (d64.abs() + (d64 * p64).abs().sum(1, true)) + 1e-30;
      const double err_fast = ((dfast.to(torch::kFloat64) - exact).abs() / scale).max().item<double>();
      const double err_slow = ((dslow.to(torch::kFloat64) - exact).abs() / scale).max().item<double>();
      EXPECT_LE(err_fast, 1e-6) << cols << " columns, spread " << spread << " (portable: " << err_slow << ")";
      EXPECT_LE(err_slow, 1e-6) << cols << " columns, spread " << spread;
    }
  }
}

TEST(Nets, FusedAttentionMatchesTheReference) {
  torch::manual_seed(5);
  // (N, T, 3 W, heads): odd sizes, the default ViT's problem, one token, one head.
  for (auto c : {std::vector<int64_t>{3, 7, 30, 2}, std::vector<int64_t>{8, 68, 384, 4}, std::vector<int64_t>{2, 1, 9, 1}}) {
    const auto shape = std::vector<int64_t>{c[0], c[1], c[2]};
    const int64_t heads = c[3];
    for (auto backend : {GemmBackend::kBlas, GemmBackend::kDnnl}) {
      if (backend == GemmBackend::kDnnl && !have_dnnl()) continue;
      set_gemm_backend(backend);
      auto qkv = torch::randn(shape).requires_grad_();
      auto g = torch::randn({c[0], c[1], c[2] / 3});
      const double scale = 1 / std::sqrt(double(c[2] / 3 / heads));
      auto fast = fused_attention(qkv, heads, scale);
      auto grad = torch::autograd::grad({fast}, {qkv}, {g})[0];
      auto slow = reference_attention(qkv, heads, scale);
      auto ref = torch::autograd::grad({slow}, {qkv}, {g})[0];
      EXPECT_TRUE(torch::allclose(fast, slow, 1e-4, 1e-5)) << shape_str(shape);
      EXPECT_TRUE(torch::allclose(grad, ref, 1e-3, 1e-4)) << shape_str(shape);
    }
  }
  set_gemm_backend(GemmBackend::kAuto);
  // A non-contiguous input (a transposed view) and bad shapes.
  auto base = torch::randn({4, 12, 12});
  auto t = base.transpose(1, 2).contiguous().transpose(1, 2);
  EXPECT_TRUE(torch::allclose(fused_attention(t, 2, 0.5), reference_attention(base, 2, 0.5), 1e-4, 1e-5));
  EXPECT_NE(error_of([&] { fused_attention(base.narrow(2, 0, 10), 2, 1.0); }).find("(N, T, 3 W) with W a multiple of heads = 2"),
            std::string::npos);
}

TEST(Nets, FrameAttentionMatchesTheReference) {
  torch::manual_seed(6);
  // (B, N, 3 W, heads, frame, relative keys R or 0): a partial last frame, one frame, one
  // token a frame, the VQ+Transformer's problem (3 of its 7 frames of 65 tokens), no keys.
  const std::vector<std::vector<int64_t>> cases = {
      {2, 13, 24, 2, 5, 7}, {3, 6, 12, 1, 6, 4}, {2, 4, 18, 3, 1, 3}, {4, 195, 192, 4, 65, 456}, {2, 12, 24, 2, 4, 0}};
  for (const auto& c : cases) {
    const int64_t B = c[0], N = c[1], W = c[2] / 3, heads = c[3], frame = c[4], R = c[5];
    for (auto backend : {GemmBackend::kBlas, GemmBackend::kDnnl}) {
      if (backend == GemmBackend::kDnnl && !have_dnnl()) continue;
      set_gemm_backend(backend);
      auto qkv = torch::randn({B, N, 3 * W}).requires_grad_();
      auto rel = R > 0 ? (0.5 * torch::randn({R, W / heads})).requires_grad_() : torch::Tensor();
      auto index = R > 0 ? torch::randint(R, {N, N}, torch::kInt64) : torch::Tensor();
      auto g = torch::randn({B, N, W});
      const double scale = 1 / std::sqrt(double(W / heads));
      std::vector<torch::Tensor> inputs = {qkv};
      if (R > 0) inputs.push_back(rel);
      auto fast = frame_attention(qkv, heads, scale, frame, rel, index);
      auto gf = torch::autograd::grad({fast}, inputs, {g});
      auto slow = reference_frame_attention(qkv, heads, scale, frame, rel, index);
      auto gs = torch::autograd::grad({slow}, inputs, {g});
      const auto what = shape_str(c);
      EXPECT_TRUE(torch::allclose(fast, slow, 1e-4, 1e-5)) << what;
      for (size_t k = 0; k < gf.size(); ++k) EXPECT_TRUE(torch::allclose(gf[k], gs[k], 1e-3, 1e-4)) << what << " input " << k;
      // Block-causal: the first frame's outputs do not depend on the later frames.
      if (N > frame) {
        auto later = qkv.detach().clone();
        later.narrow(1, frame, N - frame).normal_();
        EXPECT_TRUE(torch::allclose(frame_attention(later, heads, scale, frame, rel, index).narrow(1, 0, frame),
                                    fast.narrow(1, 0, frame), 1e-5, 1e-6))
            << what;
      }
    }
  }
  set_gemm_backend(GemmBackend::kAuto);
  auto qkv = torch::randn({2, 6, 12});
  auto rel = torch::randn({5, 2});
  EXPECT_NE(error_of([&] { frame_attention(qkv, 2, 1.0, 3, rel, torch::full({6, 6}, 5, torch::kInt64)); })
                .find("the relative index must lie in [0, 5)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { frame_attention(qkv, 2, 1.0, 3, torch::randn({5, 3}), torch::zeros({6, 6}, torch::kInt64)); })
                .find("relative keys must be (R, 2), got (5, 3)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { frame_attention(qkv, 2, 1.0, 3, rel, torch::zeros({6, 5}, torch::kInt64)); })
                .find("the relative index must be int64 (6, 6), got (6, 5)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { frame_attention(qkv, 2, 1.0, 0); }).find("the frame size must be at least 1 token, got 0"),
            std::string::npos);
}

// gcq::Linear under bf16 autocast (train.precision bf16): its products are exactly those of the
// bfloat16-rounded inputs and weights summed in float32, so against the same product in float64
// on the rounded operands they agree to float32 round-off, forward and backward; against the
// float32 layer to bfloat16's precision. The guard restores the previous state.
TEST(Nets, LinearBf16ProductsAreTheRoundedOperandsInFloat32) {
  EXPECT_FALSE(bf16_products());
  {
    Bf16Autocast off(false);
    EXPECT_FALSE(bf16_products());
  }
  if (!have_bf16_gemm()) GTEST_SKIP() << "this CPU or build has no native bfloat16 products";
  torch::manual_seed(12);
  for (bool bias : {true, false}) {
    Linear layer(48, 40, bias);
    for (auto x0 : {torch::randn({3, 7, 48}), torch::randn({48, 9}).t(), torch::randn({1, 48})}) {
      auto x = x0.detach().requires_grad_();
      auto g = torch::randn({x0.numel() / 48 * 40}).view([&] { auto s = x0.sizes().vec(); s.back() = 40; return s; }());
      torch::Tensor y;
      {
        Bf16Autocast cast(true);
        EXPECT_TRUE(bf16_products());
        {
          NoAutocast float32;
          EXPECT_FALSE(bf16_products());
        }
        EXPECT_TRUE(bf16_products());
        y = layer(x);
      }
      EXPECT_FALSE(bf16_products());
      EXPECT_EQ(y.scalar_type(), torch::kFloat32);
      std::vector<torch::Tensor> params{x, layer->weight};
      if (bias) params.push_back(layer->bias);
      auto grads = torch::autograd::grad({y}, params, {g});
      // The reference: float64 products of the bfloat16-rounded operands.
      auto r = [](const torch::Tensor& t) { return t.detach().to(torch::kBFloat16).to(torch::kFloat64); };
      auto w64 = r(layer->weight), x64 = r(x), g64 = r(g);
      auto y64 = torch::matmul(x64, w64.t());
      if (bias) y64 = y64 + layer->bias.detach().to(torch::kFloat64);
      EXPECT_TRUE(torch::allclose(y.to(torch::kFloat64), y64, 1e-5, 1e-5));
      EXPECT_TRUE(torch::allclose(grads[0].to(torch::kFloat64), torch::matmul(g64, w64), 1e-5, 1e-5));
      auto dw64 = torch::matmul(g64.reshape({-1, 40}).t(), x64.reshape({-1, 48}));
      EXPECT_TRUE(torch::allclose(grads[1].to(torch::kFloat64), dw64, 1e-5, 1e-5));
      if (bias) {
        EXPECT_TRUE(torch::allclose(grads[2].to(torch::kFloat64), g.to(torch::kFloat64).reshape({-1, 40}).sum(0), 1e-5, 1e-5));
      }
      // And within bfloat16's precision of the float32 layer.
      auto y32 = layer(x0);
      EXPECT_LT((y.detach() - y32.detach()).abs().max().item<double>(), 0.05 * y32.abs().max().item<double>());
    }
  }
}

// Under bf16 autocast the attention takes the plain form, whose products run in bfloat16: its
// output and gradient stay within bfloat16's precision of the fused float32 op's.
TEST(Nets, AttentionUnderBf16AutocastIsNearTheFloat32Op) {
  if (!have_bf16_gemm()) GTEST_SKIP() << "this CPU or build has no native bfloat16 products";
  torch::manual_seed(13);
  auto qkv = torch::randn({6, 17, 3 * 16});
  auto g = torch::randn({6, 17, 16});
  auto a = qkv.clone().requires_grad_(), b = qkv.clone().requires_grad_();
  auto ya = fused_attention(a, 2, 0.25);
  torch::Tensor yb;
  {
    Bf16Autocast cast(true);
    yb = fused_attention(b, 2, 0.25);
  }
  (ya * g).sum().backward();
  (yb.to(torch::kFloat32) * g).sum().backward();
  EXPECT_LT((ya - yb.to(torch::kFloat32)).abs().max().item<double>(), 0.03 * ya.abs().max().item<double>());
  EXPECT_LT((a.grad() - b.grad()).abs().max().item<double>(), 0.05 * a.grad().abs().max().item<double>());
  EXPECT_TRUE(torch::isfinite(b.grad()).all().item<bool>());
}

// The weight gradient sums over every row; on oneDNN as products of 64 rows summed pairwise.
// Against float64, at the ViT's shapes (8704 tokens) and others, on dense gradients, inputs
// with a mean far from zero and sparse heavy rows: each entry's error (relative, floored at
// 1e-3 of the largest) within 1.5 times BLAS's. The same products summed one after another
// fail it (1.9 times BLAS's on the sparse rows); row counts that are not a multiple of 64 all
// count.
TEST(Nets, LinearWeightGradientIsAsCloseToFloat64AsBlas) {
  if (!have_dnnl()) GTEST_SKIP() << "this build has no oneDNN";
  torch::manual_seed(5);
  const int before = at::get_num_threads();
  for (const auto& shape : std::vector<std::array<int64_t, 3>>{{8704, 128, 512}, {8704, 512, 128}, {1091, 128, 68}, {130, 300, 64}}) {
    for (int data = 0; data < 3; ++data) {
      const int64_t rows = shape[0], in = shape[1], out = shape[2];
      auto x = torch::randn({rows, in}) + (data == 1 ? 3.0 : 0.0);
      auto g = torch::randn({rows, out});
      if (data == 2) g = g * (torch::rand({rows, 1}) < 0.05).to(torch::kFloat32) * 100;
      auto exact = g.to(torch::kFloat64).t().mm(x.to(torch::kFloat64));
      auto weight = torch::randn({out, in}).requires_grad_(true);
      for (int threads : {1, 2}) {
        at::set_num_threads(threads);
        double error[2];
        for (auto backend : {GemmBackend::kBlas, GemmBackend::kDnnl}) {
          set_gemm_backend(backend);
          weight.mutable_grad() = torch::Tensor();
          (linear(x, weight, torch::Tensor()) * g).sum().backward();
          error[backend == GemmBackend::kDnnl] =
              ((weight.grad().to(torch::kFloat64) - exact).abs() / (exact.abs() + 1e-3 * exact.abs().max()))
                  .max()
                  .item<double>();
        }
        EXPECT_LT(error[1], 1e-3);
        EXPECT_LE(error[1], 1.5 * error[0]) << rows << " x " << in << " -> " << out << ", data " << data << ", "
                                            << threads << " threads: oneDNN " << error[1] << ", BLAS " << error[0];
      }
    }
  }
  set_gemm_backend(GemmBackend::kAuto);
  at::set_num_threads(before);
}

// gcq::Linear against torch::nn::Linear: the same initial weights from one seed, and the same
// outputs and gradients on either backend (BLAS, oneDNN), for batched and strided inputs.
TEST(Nets, LinearMatchesTorchLinear) {
  for (auto backend : {GemmBackend::kBlas, GemmBackend::kDnnl}) {
    if (backend == GemmBackend::kDnnl && !have_dnnl()) continue;
    set_gemm_backend(backend);
    for (bool bias : {true, false}) {
      torch::manual_seed(11);
      Linear mine(24, 40, bias);
      torch::manual_seed(11);
      torch::nn::Linear theirs(torch::nn::LinearOptions(24, 40).bias(bias));
      EXPECT_TRUE(torch::equal(mine->weight, theirs->weight));
      if (bias) {
        EXPECT_TRUE(torch::equal(mine->bias, theirs->bias));
      }
      // One row too: the bias must stay as it was (an output buffer that aliased it did not).
      for (auto x0 : {torch::randn({3, 5, 24}), torch::randn({24, 7}).t(), torch::randn({1, 24}), torch::randn({0, 24})}) {
        auto x1 = x0.detach().requires_grad_(), x2 = x0.detach().requires_grad_();  // strides kept
        auto y1 = mine(x1), y2 = theirs(x2);
        ASSERT_EQ(y1.sizes(), y2.sizes());
        EXPECT_TRUE(torch::allclose(y1, y2, 1e-5, 1e-5));
        auto g = torch::randn(y1.sizes());
        std::vector<torch::Tensor> p1{x1, mine->weight}, p2{x2, theirs->weight};
        if (bias) p1.push_back(mine->bias), p2.push_back(theirs->bias);
        auto g1 = torch::autograd::grad({y1}, p1, {g}), g2 = torch::autograd::grad({y2}, p2, {g});
        for (size_t i = 0; i < g1.size(); ++i) EXPECT_TRUE(torch::allclose(g1[i], g2[i], 1e-4, 1e-5)) << "gradient " << i;
        if (bias) {
          EXPECT_TRUE(torch::equal(mine->bias, theirs->bias));
        }
      }
    }
  }
  set_gemm_backend(GemmBackend::kAuto);
  EXPECT_NE(error_of([] { linear(torch::randn({2, 3}), torch::randn({4, 5}), torch::Tensor()); }).find("expected x (..., 5)"),
            std::string::npos);
}
