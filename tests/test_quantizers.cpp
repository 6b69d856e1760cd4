// The quantizer interface (quantizers/quantizer.h): one conformance test over every registered
// quantizer (shapes, straight-through gradient, indices that decode to the output,
// determinism in eval mode), and each per-vector quantizer against what it promises: VQ's
// nearest codes, EMA update, k-means start, dead-code restarts and cosine codebook, FSQ's
// levels, index layout and surrogate gradient; and the per-frame tokenizer with each of them.
#include <gtest/gtest.h>

#include <cmath>
#include <set>

#include "gcq/core/checkpoint.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/models/tokenizer.h"
#include "gcq/models/world_model.h"
#include "gcq/quantizers/fsq.h"
#include "gcq/quantizers/quantizer.h"
#include "gcq/quantizers/vq.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

namespace {

RunConfig quantizers_config() {
  Json cfg = schema().defaults();
  schema().merge(cfg,
                 {{"cann", {{"n", 4}}},
                  {"data", {{"cells", 3}, {"image", 16}, {"mazes", 2}, {"episodes_per_maze", 2}, {"steps", 10}}},
                  {"model", {{"static_modules", 2}, {"moving_modules", 2}}},
                  {"vq", {{"codes", 16}}},
                  {"fsq", {{"levels", "4,3"}}}},
                 "test");
  return run_config(cfg);
}

}  // namespace

TEST(Quantizers, EveryRegisteredQuantizerConforms) {
  ASSERT_GE(quantizer_registry().size(), 3u);
  std::set<std::string> names;
  const auto rc = quantizers_config();
  const auto map = model_action_map(rc);
  const int64_t B = 3, T = 4, M = 4, D = 16;
  for (const auto& info : quantizer_registry()) {
    SCOPED_TRACE(info.name);
    EXPECT_TRUE(names.insert(info.name).second) << "duplicate name";
    EXPECT_FALSE(info.help.empty());
    torch::manual_seed(0);
    auto q = make_quantizer(info.name, rc, D, M, &map);
    EXPECT_EQ(q->name(), info.name);
    EXPECT_EQ(q->dim(), D);
    const int64_t K = q->codebook_size();
    EXPECT_GE(K, 2);
    const auto actions = torch::randint(5, {B, T - 1}, torch::kInt64);
    // A few training passes first, so that learned state (k-means start, EMA) is exercised.
    q->train();
    for (int i = 0; i < 3; ++i) q->quantize(torch::randn({B, T, M, D}), actions);
    q->eval();
    auto latents = torch::randn({B, T, M, D}, torch::requires_grad());
    const auto out = q->quantize(latents, actions);
    ASSERT_EQ(out.quantized.sizes(), latents.sizes());
    ASSERT_EQ(out.indices.sizes(), (std::vector<int64_t>{B, T, M}));
    EXPECT_EQ(out.indices.scalar_type(), torch::kInt64);
    EXPECT_GE(out.indices.min().item<int64_t>(), 0);
    EXPECT_LT(out.indices.max().item<int64_t>(), K);
    ASSERT_TRUE(out.commitment.defined());
    EXPECT_TRUE(std::isfinite(out.commitment.item<double>()));
    // The indices decode to the output's values.
    EXPECT_TRUE(torch::allclose(q->decode(out.indices), out.quantized.detach(), 1e-5, 1e-5));
    // Straight through: the gradient reaches the latents, finite and not zero.
    const auto w = torch::randn_like(latents);
    (out.quantized * w).sum().backward();
    ASSERT_TRUE(latents.grad().defined());
    EXPECT_TRUE(torch::isfinite(latents.grad()).all().item<bool>());
    EXPECT_GT(latents.grad().abs().sum().item<double>(), 0.0);
    if (info.name != "fsq") {
      EXPECT_TRUE(torch::allclose(latents.grad(), w)) << "the identity to the latents";
    }
    // Deterministic in eval mode.
    const auto again = q->quantize(latents.detach(), actions);
    EXPECT_TRUE(torch::equal(again.indices, out.indices));
    EXPECT_TRUE(torch::equal(again.quantized, out.quantized.detach()));
    EXPECT_GT(q->bits_per_clip(T, M), 0.0);
    EXPECT_NE(error_of([&] { q->quantize(torch::randn({B, T, M, D + 1}), actions); }), "");
    EXPECT_NE(error_of([&] { q->decode(torch::full({2}, K, torch::kInt64)); }).find("indices must be int64 in [0, "),
              std::string::npos);
  }
  // GCQ's clip costs one base code per module; the per-vector quantizers one code per vector.
  auto gcq = make_quantizer("gcq", rc, D, M, &map), vq = make_quantizer("vq", rc, D, M);
  EXPECT_DOUBLE_EQ(gcq->bits_per_clip(T, M), M * std::log2(16.0));
  EXPECT_DOUBLE_EQ(vq->bits_per_clip(T, M), T * M * std::log2(16.0));
  EXPECT_NE(error_of([&] { make_quantizer("pq", rc, D, M, &map); }).find("the quantizer must be one of 'gcq', 'vq', 'fsq', got 'pq'"),
            std::string::npos);
  EXPECT_NE(error_of([&] { make_quantizer("gcq", rc, 9, M, &map); }).find("asked for D = 9"), std::string::npos);
}

// The nearest code by brute force, per vector.
TEST(Quantizers, VqPicksTheNearestCodeAndItsLosses) {
  torch::manual_seed(1);
  VqOptions o;
  o.codes = 8;
  o.kmeans_init = false;
  o.ema = false;
  VectorQuantizer vq(3, o);
  vq.eval();
  const auto z = torch::randn({2, 2, 3, 3});
  const auto out = vq.quantize(z, {});
  const auto cb = vq.codebook();
  const auto flat = z.reshape({-1, 3});
  for (int64_t i = 0; i < flat.size(0); ++i) {
    int64_t best = 0;
    double bd = 1e300;
    for (int64_t k = 0; k < 8; ++k) {
      const double d = (flat[i] - cb[k]).pow(2).sum().item<double>();
      if (d < bd) bd = d, best = k;
    }
    EXPECT_EQ(out.indices.flatten()[i].item<int64_t>(), best) << i;
  }
  const auto q = cb.index_select(0, out.indices.flatten()).view(z.sizes());
  EXPECT_NEAR(out.commitment.item<double>(), (z - q).pow(2).mean().item<double>(), 1e-6);
  ASSERT_TRUE(out.codebook_loss.defined());  // without EMA the codebook learns by gradient
  EXPECT_NEAR(out.codebook_loss.item<double>(), out.commitment.item<double>(), 1e-6);
  out.codebook_loss.backward();
  EXPECT_GT(vq.named_parameters()["embed"].grad().abs().sum().item<double>(), 0.0);
}

// One EMA step against the formulas written out: N_k <- d N_k + (1 - d) n_k,
// m_k <- d m_k + (1 - d) sum of z assigned to k, e_k = m_k / smoothed N_k.
TEST(Quantizers, VqEmaStepEqualsTheFormula) {
  torch::manual_seed(2);
  VqOptions o;
  o.codes = 4;
  o.kmeans_init = false;
  o.decay = 0.9;
  o.restart_every = 0;
  VectorQuantizer vq(2, o);
  const auto buffers = vq.named_buffers();
  const auto e0 = buffers["embed"].clone(), n0 = buffers["cluster_size"].clone(), m0 = buffers["embed_sum"].clone();
  vq.train();
  const auto z = torch::randn({1, 5, 2, 2});
  const auto out = vq.quantize(z, {});
  const auto idx = out.indices.flatten();
  const auto flat = z.reshape({-1, 2});
  auto n = n0.clone(), m = m0.clone();
  for (int64_t k = 0; k < 4; ++k) {
    double count = 0;
    auto sum = torch::zeros({2});
    for (int64_t i = 0; i < flat.size(0); ++i)
      if (idx[i].item<int64_t>() == k) count += 1, sum += flat[i];
    n[k] = 0.9 * n0[k].item<double>() + 0.1 * count;
    m[k] = 0.9 * m0[k] + 0.1 * sum;
  }
  const double total = n.sum().item<double>();
  const auto smoothed = (n + o.epsilon) / (total + 4 * o.epsilon) * total;
  EXPECT_TRUE(torch::allclose(buffers["cluster_size"], n, 1e-6, 1e-6));
  EXPECT_TRUE(torch::allclose(buffers["embed"], m / smoothed.unsqueeze(1), 1e-5, 1e-5));
  // A code nobody chose stays where it was (up to the smoothing).
  for (int64_t k = 0; k < 4; ++k)
    if (!(idx == k).any().item<bool>()) {
      EXPECT_TRUE(torch::allclose(buffers["embed"][k], e0[k], 1e-3, 1e-3)) << k;
    }
  EXPECT_FALSE(out.codebook_loss.defined());
}

// k-means finds well-separated clusters; the VQ starts from them on its first training batch.
TEST(Quantizers, KmeansStartFindsSeparatedClusters) {
  torch::manual_seed(3);
  const auto centres = torch::tensor({{10.0f, 0.0f}, {-10.0f, 0.0f}, {0.0f, 10.0f}});
  const auto points = centres.repeat({50, 1}) + 0.1 * torch::randn({150, 2});
  const auto found = kmeans(points, 3, 10);
  for (int64_t c = 0; c < 3; ++c)
    EXPECT_LT((found - centres[c]).pow(2).sum(1).min().item<double>(), 0.05) << c;
  VqOptions o;
  o.codes = 3;
  VectorQuantizer vq(2, o);
  vq.train();
  vq.quantize(points.view({1, 150, 1, 2}), {});
  for (int64_t c = 0; c < 3; ++c)
    EXPECT_LT((vq.codebook() - centres[c]).pow(2).sum(1).min().item<double>(), 0.1) << c;
}

// A code that no latent chooses over a window is re-seeded from the batch; usage over the
// window counts used and dead codes.
TEST(Quantizers, VqRestartsDeadCodesAndTracksUsage) {
  torch::manual_seed(4);
  VqOptions o;
  o.codes = 4;
  o.kmeans_init = false;
  o.restart_every = 2;
  VectorQuantizer vq(2, o);
  // Code 3 far from every latent: it is never chosen.
  vq.named_buffers()["embed"].copy_(torch::tensor({{0.0f, 0.0f}, {1.0f, 0.0f}, {0.0f, 1.0f}, {100.0f, 100.0f}}));
  vq.named_buffers()["embed_sum"].copy_(vq.named_buffers()["embed"]);
  vq.train();
  const auto z = 0.5 * torch::rand({1, 8, 4, 2});
  vq.quantize(z, {});
  const auto u = vq.usage();
  EXPECT_LE(u.used, 3);
  EXPECT_GE(u.dead, 1);
  EXPECT_EQ(u.used + u.dead, 4);
  EXPECT_EQ(vq.restarts(), 0);
  vq.quantize(z, {});  // the window ends: dead codes are re-seeded from these latents
  EXPECT_GE(vq.restarts(), 1);
  EXPECT_LT(vq.codebook()[3].abs().max().item<double>(), 1.0);
  EXPECT_EQ(vq.window_counts().sum().item<int64_t>(), 0);  // a new window
  const auto s = usage_stats(torch::tensor({2, 2, 0, 0}, torch::kInt64));
  EXPECT_EQ(s.used, 2);
  EXPECT_EQ(s.dead, 2);
  EXPECT_NEAR(s.perplexity, 2.0, 1e-12);
}

TEST(Quantizers, VqCosineMatchesOnTheUnitSphere) {
  torch::manual_seed(5);
  VqOptions o;
  o.codes = 6;
  o.kmeans_init = false;
  o.cosine = true;
  VectorQuantizer vq(3, o);
  vq.eval();
  const auto z = torch::randn({1, 4, 2, 3});
  const auto out = vq.quantize(z, {});
  EXPECT_TRUE(torch::allclose(out.quantized.norm(2, -1), torch::ones({1, 4, 2}), 1e-5, 1e-5));
  // Scaling a latent changes nothing.
  EXPECT_TRUE(torch::equal(vq.quantize(3 * z, {}).indices, out.indices));
  const auto sim = torch::matmul(torch::nn::functional::normalize(z.reshape({-1, 3}), torch::nn::functional::NormalizeFuncOptions().dim(1)),
                                 vq.codebook().t());
  EXPECT_TRUE(torch::equal(sim.argmax(1), out.indices.flatten()));
}

// FSQ: every code of the level grid is reachable, indices are mixed-radix digits, and the
// gradient is the smooth surrogate's (the rounding skipped).
TEST(Quantizers, FsqLevelsIndicesAndGradient) {
  FsqOptions o;
  o.levels = "4,3";
  FiniteScalarQuantizer fsq(2, o);  // D = d: no projection
  EXPECT_EQ(fsq.codebook_size(), 12);
  const auto all = fsq.decode(torch::arange(12, torch::kInt64).view({1, 1, 12}));  // (1, 1, 12, 2)
  // Index = digit_0 + 4 digit_1; values digit / (L / 2) - 1 per dimension (L even: from -1 up).
  for (int64_t k = 0; k < 12; ++k) {
    EXPECT_NEAR(all[0][0][k][0].item<double>(), (k % 4 - 2) / 2.0, 1e-6) << k;
    EXPECT_NEAR(all[0][0][k][1].item<double>(), (k / 4 - 1) / 1.0, 1e-6) << k;
  }
  // Latents spread wide reach every code, and quantize to what their indices decode to.
  const auto z = torch::linspace(-4, 4, 41);
  const auto grid = torch::stack(torch::meshgrid({z, z}, "ij"), -1).view({1, 41 * 41, 1, 2});
  const auto out = fsq.quantize(grid, {});
  EXPECT_EQ(std::get<0>(at::_unique(out.indices.flatten())).size(0), 12);
  auto latents = grid.clone().set_requires_grad(true);
  fsq.quantize(latents, {}).quantized.sum().backward();
  auto surrogate = grid.clone().set_requires_grad(true);
  fsq.unbound(fsq.bound(surrogate)).sum().backward();
  EXPECT_TRUE(torch::allclose(latents.grad(), surrogate.grad(), 1e-5, 1e-6));
  // Two levels (no level at the centre): finite, both codes reached, z = 0 on their boundary.
  FsqOptions two;
  two.levels = "2,5";
  FiniteScalarQuantizer binary(2, two);
  const auto bq = binary.quantize(grid, {});
  EXPECT_TRUE(torch::isfinite(bq.quantized).all().item<bool>());
  EXPECT_EQ(std::get<0>(at::_unique(bq.indices.flatten())).size(0), 10);
  EXPECT_NEAR(binary.bound(torch::zeros({1, 2})).select(1, 0).item<double>(), -0.5, 1e-6);
  EXPECT_NE(error_of([] { FiniteScalarQuantizer(2, FsqOptions{"4,x"}); }).find("fsq.levels"), std::string::npos);
  EXPECT_NE(error_of([] { FiniteScalarQuantizer(2, FsqOptions{"1,3"}); }).find("integers in [2, 65536]"), std::string::npos);
  // D != d: projected in and back.
  FiniteScalarQuantizer wide(7, o);
  EXPECT_EQ(wide.quantize(torch::randn({2, 3, 4, 7}), {}).quantized.sizes(), (std::vector<int64_t>{2, 3, 4, 7}));
}

// The per-frame tokenizer with each quantizer: it learns (the loss falls on a few maze frames),
// its codes decode to its reconstruction, and its checkpoint gives the same decoding back.
TEST(Quantizers, TokenizerLearnsWithEveryQuantizerAndRoundTrips) {
  const auto rc = quantizers_config();
  const auto map = model_action_map(rc);
  const auto data = make_dataset(rc)->training();
  const auto frames = to_chw(data.frames.narrow(0, 0, 4).narrow(1, 0, 4));  // (4, 4, 3, 16, 16)
  BackboneConfig b;
  b.image = 16;
  b.codes = 4;
  b.code_dim = 16;
  b.width = 32;
  b.depth = 1;
  b.heads = 2;
  b.patch = 8;
  for (const auto& info : quantizer_registry()) {
    SCOPED_TRACE(info.name);
    torch::manual_seed(0);
    Tokenizer tok(b, make_quantizer(info.name, rc, 16, 4, &map));
    torch::optim::Adam opt(tok->parameters(), torch::optim::AdamOptions(3e-3));
    tok->train();
    double first = 0, last = 0;
    for (int step = 0; step < 40; ++step) {
      const auto out = tok->forward(frames);
      const auto loss = tok->loss(out, frames, 0.25);
      if (step == 0) first = loss.item<double>();
      last = loss.item<double>();
      opt.zero_grad();
      loss.backward();
      opt.step();
    }
    EXPECT_LT(last, 0.8 * first) << first << " -> " << last;
    tok->eval();
    torch::NoGradGuard no_grad;
    const auto out = tok->forward(frames);
    const auto codes = tok->encode_indices(frames);
    EXPECT_TRUE(torch::equal(codes, out.quant.indices));
    EXPECT_TRUE(torch::allclose(tok->decode_indices(codes), out.frames, 1e-5, 1e-5));
    const auto path = gcq::test::temp_dir("tokenizer_" + info.name) + ".pt";
    save_checkpoint(path, *tok, nullptr, {40, rc.json, {}});
    torch::manual_seed(1);
    Tokenizer back(b, make_quantizer(info.name, rc, 16, 4, &map));
    load_checkpoint(path, *back, nullptr);
    back->eval();
    EXPECT_TRUE(torch::allclose(back->decode_indices(codes), out.frames, 1e-6, 1e-6));
    std::remove(path.c_str());
  }
}
