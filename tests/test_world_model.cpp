// The GCQ world model: shapes, gradients through the straight-through path, and prediction
// by shifting agreeing with context-prefix matching.
#include <gtest/gtest.h>

#include <cmath>

#include "gcq/core/common.h"
#include "gcq/models/world_model.h"

using namespace gcq;

namespace {

GcqWorldModel tiny_model(const std::string& backbone = "vit", WorldModelOptions options = {}) {
  BackboneConfig b;
  b.name = backbone;
  b.image = 16;
  b.codes = 4;
  b.code_dim = 16;  // N = 4
  b.width = 32;
  b.depth = 1;
  b.heads = 2;
  b.patch = 4;
  b.base_channels = 8;
  b.stages = 2;
  CodebookConfig c;
  c.cann.n = 4;
  nlohmann::json j = {{"groups", 1}, {"static", 2}, {"table", {{"stay"}, {"-theta"}, {"+theta"}, {"-phi"}, {"+phi"}}}};
  return GcqWorldModel(b, Codebook(c), action_map_from_json(j, 4), QuantizerOptions{}, options);
}

}  // namespace

TEST(WorldModel, ForwardShapesAndGradients) {
  torch::manual_seed(0);
  for (const auto& name : backbone_names()) {
    auto model = tiny_model(name);
    auto frames = torch::rand({2, 5, 3, 16, 16});
    auto actions = torch::randint(5, {2, 4}, torch::kInt64);
    auto out = model->forward(frames, actions);
    EXPECT_EQ(out.frames.sizes(), frames.sizes()) << name;
    EXPECT_EQ(out.quant.indices.sizes(), (std::vector<int64_t>{2, 4})) << name;
    auto loss = (out.frames - frames).pow(2).mean() + 0.25 * out.quant.commitment;
    loss.backward();
    int64_t with_grad = 0, total = 0;
    for (const auto& p : model->encoder()->parameters()) {
      ++total;
      with_grad += p.grad().defined() && p.grad().abs().sum().item<double>() > 0;
    }
    EXPECT_GT(with_grad, total / 2) << name << ": the encoder must learn through the straight-through path";
  }
}

TEST(WorldModel, PredictEqualsContextMatching) {
  torch::manual_seed(1);
  auto model = tiny_model();
  model->eval();  // LatentNorm uses its running statistics, so encoding does not depend on the batch
  torch::NoGradGuard no_grad;
  auto frames = torch::rand({2, 7, 3, 16, 16});
  auto actions = torch::randint(5, {2, 6}, torch::kInt64);
  auto full = model->forward(frames, actions, 3);  // match on 3 frames, predict 4
  auto pred = model->predict(frames.narrow(1, 0, 3), actions.narrow(1, 0, 2), actions.narrow(1, 2, 4));
  EXPECT_EQ(pred.sizes(), (std::vector<int64_t>{2, 4, 3, 16, 16}));
  EXPECT_TRUE(torch::allclose(pred, full.frames.narrow(1, 3, 4), 1e-5, 1e-6));
  // The static modules (0, 1) keep one code over the whole horizon.
  auto codes = full.quant.codes;
  EXPECT_TRUE(torch::equal(codes.select(2, 0), codes.select(2, 0).narrow(1, 0, 1).expand({2, 7})));
}

TEST(WorldModel, MismatchedSizesAreErrors) {
  BackboneConfig b;
  b.image = 16;
  b.codes = 3;
  b.code_dim = 16;
  b.width = 32;
  b.heads = 2;
  CodebookConfig c;
  c.cann.n = 4;
  auto map = action_map_from_json({{"groups", 1}}, 4);
  try {
    GcqWorldModel m(b, Codebook(c), map);
    FAIL() << "expected an error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("3 codes per frame, the action map has 4 modules"), std::string::npos) << e.what();
  }
  auto model = tiny_model();
  EXPECT_THROW(model->forward(torch::rand({2, 5, 3, 16, 16}), torch::zeros({2, 5}, torch::kInt64)), Error);
}

// LatentNorm against the formula written out neuron by neuron.
TEST(WorldModel, LatentNormMatchesReferenceAndUsesRunningStatsInEval) {
  torch::manual_seed(0);
  CodebookConfig c;
  c.cann.n = 4;
  Codebook cb(c);
  const auto codes = cb.codes().to(torch::kFloat32);  // (K, D)
  const int64_t M = 3, D = codes.size(1), N = 7;
  LatentNorm norm(M, codes, /*momentum=*/0.5);
  auto s = torch::randn({N, M, D}) * 3 + 2;
  norm->train();
  auto y = norm->forward(s);
  auto ref = torch::empty_like(s);
  for (int64_t m = 0; m < M; ++m)
    for (int64_t d = 0; d < D; ++d) {
      double mean = 0, var = 0, cm = 0, cv = 0;
      for (int64_t n = 0; n < N; ++n) mean += s[n][m][d].item<double>() / N;
      for (int64_t n = 0; n < N; ++n) var += std::pow(s[n][m][d].item<double>() - mean, 2) / N;
      const int64_t K = codes.size(0);
      for (int64_t k = 0; k < K; ++k) cm += codes[k][d].item<double>() / K;
      for (int64_t k = 0; k < K; ++k) cv += std::pow(codes[k][d].item<double>() - cm, 2) / K;
      for (int64_t n = 0; n < N; ++n)
        ref[n][m][d] = (s[n][m][d].item<double>() - mean) / std::sqrt(var + 1e-5) * std::sqrt(cv) + cm;
    }
  EXPECT_TRUE(torch::allclose(y, ref, 1e-4, 1e-5));
  // Running statistics moved halfway from (0, 1) to the batch's; eval mode uses them.
  norm->eval();
  auto mean = s.mean(0), var = s.var(0, false);
  auto rm = 0.5 * mean, rv = 0.5 + 0.5 * var;
  auto expect = (s - rm) / torch::sqrt(rv + 1e-5) * codes.std(0, false) + codes.mean(0);
  EXPECT_TRUE(torch::allclose(norm->forward(s), expect, 1e-4, 1e-5));
  // Gradients reach the input.
  norm->train();
  auto x = s.clone().requires_grad_(true);
  norm->forward(x).pow(2).sum().backward();
  EXPECT_TRUE(x.grad().defined() && x.grad().abs().sum().item<double>() > 0);
}

TEST(WorldModel, LatentNormLeavesPlacedAndHeatCodesAlone) {
  // 16 x 16 frames, patch 4: 16 patch codes (static) and 2 moving codes. LatentNorm normalises
  // the 16 only for placed and heat read-outs (each neuron its own scale would break a
  // mixture of one vector per patch), and for any read-out with norm_moving = false; all 18
  // for learned and global ones by default.
  for (const std::string spatial : {"placed", "heat", "learned", "global"})
    for (const bool norm_moving : {true, false}) {
      SCOPED_TRACE(spatial + (norm_moving ? "" : ", norm_moving false"));
      BackboneConfig b;
      b.image = 16, b.codes = 18, b.code_dim = 16, b.width = 32, b.depth = 1, b.heads = 2, b.patch = 4;
      b.spatial = spatial;
      CodebookConfig c;
      c.cann.n = 4;
      nlohmann::json j = {{"groups", 1}, {"static", 16}, {"table", {{"stay"}, {"-theta"}, {"+theta"}, {"-phi"}, {"+phi"}}}};
      WorldModelOptions o;
      o.norm_moving = norm_moving;
      torch::manual_seed(1);
      GcqWorldModel model(b, Codebook(c), action_map_from_json(j, 18), QuantizerOptions{}, o);
      const bool alone = spatial == "placed" || spatial == "heat" || !norm_moving;
      const auto& stats = model->named_buffers()["latent_norm.running_mean"];
      EXPECT_EQ(stats.size(0), alone ? 16 : 18);
      model->train();
      auto frames = torch::rand({2, 3, 3, 16, 16});
      auto raw = model->encoder()->forward(frames.flatten(0, 1)).view({2, 3, 18, 16});
      auto z = model->encode(frames);
      EXPECT_EQ(torch::equal(z.slice(2, 16), raw.slice(2, 16)), alone);
    }
}

TEST(WorldModel, AblationsTrainTheirParametersAndPredict) {
  // Learnable codes and a learnable action scale (Table 2's ablations): the codebook term
  // reaches the new parameters, and prediction still equals context-prefix matching.
  torch::manual_seed(5);
  WorldModelOptions learn_codes, learn_scale;
  learn_codes.codes = "learnable";
  learn_scale.learnable_scale = true;
  for (const auto& opt : {learn_codes, learn_scale}) {
    auto model = tiny_model("vit", opt);
    const std::string what = opt.learnable_scale ? "action scale" : "codes";
    auto p = model->named_parameters()[opt.learnable_scale ? "action_scale" : "codes"];
    ASSERT_TRUE(p.defined()) << what;
    auto frames = torch::rand({2, 5, 3, 16, 16});
    auto actions = torch::randint(5, {2, 4}, torch::kInt64);
    for (int step = 0; step < 2; ++step) {  // a second step must not reuse the first one's graph
      auto out = model->forward(frames, actions);
      ASSERT_TRUE(out.quant.codebook_loss.defined()) << what;
      ((out.frames - frames).pow(2).mean() + out.quant.codebook_loss).backward();
      EXPECT_GT(p.grad().abs().sum().item<double>(), 0) << what;
    }
    model->eval();
    torch::NoGradGuard no_grad;
    auto full = model->forward(frames, actions, 3);
    auto pred = model->predict(frames.narrow(1, 0, 3), actions.narrow(1, 0, 2), actions.narrow(1, 2, 2));
    EXPECT_TRUE(torch::allclose(pred, full.frames.narrow(1, 3, 2), 1e-4, 1e-5)) << what;
  }
  WorldModelOptions bad;
  bad.codes = "random";
  EXPECT_THROW(tiny_model("vit", bad), Error);
}
