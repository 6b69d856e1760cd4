// Encoders and decoders: one conformance test over every registered backbone (shapes,
// output range, gradients, global context, overfitting a tiny batch, input errors), plus
// config errors and parameter counts.
#include <gtest/gtest.h>

#include "gcq/core/common.h"
#include "gcq/core/simd.h"
#include "gcq/nets/attention.h"
#include "gcq/nets/linear.h"
#include "gcq/nets/backbones.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::temp_dir;

namespace {

// Small enough that every check below runs in well under a second per backbone.
BackboneConfig tiny(const std::string& name, int64_t image = 16, int64_t codes = 4, int64_t code_dim = 8) {
  BackboneConfig c;
  c.name = name;
  c.image = image;
  c.codes = codes;
  c.code_dim = code_dim;
  c.width = 32;
  c.depth = 1;
  c.heads = 2;
  c.patch = 4;
  c.mlp_ratio = 2;
  c.base_channels = 8;
  c.stages = 2;
  return c;
}

// Random frames of 4 x 4 blocks: structure a small net can memorise in a few steps.
torch::Tensor blocky_frames(int64_t n, int64_t c, int64_t image) {
  auto low = torch::rand({n, c, 4, 4});
  return low.repeat_interleave(image / 4, 2).repeat_interleave(image / 4, 3);
}

}  // namespace

TEST(Nets, Registry) {
  const auto& names = backbone_names();
  ASSERT_EQ(names.size(), 3u);
  EXPECT_EQ(names[0], "vit");  // the default
  EXPECT_EQ(BackboneConfig().name, names[0]);
}

TEST(Nets, Conformance) {
  torch::manual_seed(0);
  for (const auto& name : backbone_names()) {
    SCOPED_TRACE(name);

    // Shapes, including 64 x 64, one channel, a single code, frames wider and taller than
    // high; and the defaults, also at the paper's 80 x 40 (W x H) views.
    std::vector<BackboneConfig> shapes = {tiny(name), tiny(name, 64, 8, 16), tiny(name, 32, 1, 9), tiny(name, 16),
                                          tiny(name, 32)};
    shapes[2].channels = 1;
    shapes[3].image_width = 32;
    shapes[4].image_width = 16;
    BackboneConfig defaults;
    defaults.name = name;
    shapes.push_back(defaults);
    defaults.image = 64;
    shapes.push_back(defaults);
    defaults.image = 40;
    defaults.image_width = 80;
    shapes.push_back(defaults);
    for (const auto& c : shapes) {
      const int64_t H = c.frame_height(), W = c.frame_width();
      SCOPED_TRACE("frames " + std::to_string(H) + " x " + std::to_string(W) + " codes " + std::to_string(c.codes) +
                   " code_dim " + std::to_string(c.code_dim));
      auto enc = make_encoder(c);
      auto dec = make_decoder(c);
      torch::NoGradGuard no_grad;
      auto z = enc(torch::rand({2, c.channels, H, W}));
      EXPECT_EQ(z.sizes(), torch::IntArrayRef({2, c.codes, c.code_dim}));
      auto y = dec(z);
      EXPECT_EQ(y.sizes(), torch::IntArrayRef({2, c.channels, H, W}));
      EXPECT_EQ(enc->config().name, name);
      // The frame's transpose is not a frame of this backbone.
      if (H != W) {
        const auto e = error_of([&] { enc(torch::rand({2, c.channels, W, H})); });
        EXPECT_NE(e.find("expected frames (N, " + std::to_string(c.channels) + ", " + std::to_string(H) + ", " +
                         std::to_string(W) + ")"),
                  std::string::npos)
            << e;
      }
    }

    // A non-square frame's every part reaches every code (its last column of patches too),
    // and a decoded frame's every pixel depends on the codes.
    {
      auto c = tiny(name, 16);
      c.image_width = 32;
      auto enc = make_encoder(c);
      auto dec = make_decoder(c);
      torch::NoGradGuard no_grad;
      auto x = torch::rand({1, c.channels, 16, 32});
      for (int64_t col : {int64_t(0), int64_t(32 - c.patch)}) {
        auto x2 = x.clone();
        x2.slice(2, 16 - c.patch, 16).slice(3, col, col + c.patch).fill_(0.5);
        auto diff = (enc(x) - enc(x2)).abs().amax(-1)[0];  // (M,)
        for (int64_t m = 0; m < c.codes; ++m) EXPECT_GT(diff[m].item<double>(), 1e-6) << "code " << m << " col " << col;
      }
      auto z = torch::randn({1, c.codes, c.code_dim});
      auto changed = (dec(z) - dec(z + 0.5 * torch::randn_like(z))).abs().amax(1)[0];  // (H, W)
      EXPECT_GT(changed.min().item<double>(), 0.0);
    }

    const auto c = tiny(name);
    auto enc = make_encoder(c);
    auto dec = make_decoder(c);

    // Decoder output is sigmoid(logits), in [0, 1] even for large codes.
    {
      torch::NoGradGuard no_grad;
      auto z = 10 * torch::randn({3, c.codes, c.code_dim});
      auto y = dec(z);
      EXPECT_GE(y.min().item<double>(), 0.0);
      EXPECT_LE(y.max().item<double>(), 1.0);
      EXPECT_TRUE(torch::allclose(y, torch::sigmoid(dec->logits(z))));
    }

    // Gradients reach every parameter of both networks.
    {
      auto x = torch::rand({3, c.channels, c.image, c.image});
      auto loss = (dec(enc(x)) - torch::rand_like(x)).pow(2).mean();
      loss.backward();
      for (auto* m : {static_cast<torch::nn::Module*>(enc.get()), static_cast<torch::nn::Module*>(dec.get())}) {
        for (const auto& p : m->named_parameters()) {
          SCOPED_TRACE(p.key());
          ASSERT_TRUE(p.value().grad().defined());
          EXPECT_GT(p.value().grad().abs().max().item<double>(), 0.0);
        }
      }
      enc->zero_grad();
      dec->zero_grad();
    }

    // Global context: changing the top-left patch changes every code.
    {
      torch::NoGradGuard no_grad;
      auto x = torch::rand({1, c.channels, c.image, c.image});
      auto x2 = x.clone();
      x2.slice(2, 0, c.patch).slice(3, 0, c.patch).fill_(1.0).sub_(x.slice(2, 0, c.patch).slice(3, 0, c.patch));
      auto diff = (enc(x) - enc(x2)).abs().amax(-1)[0];  // (M,)
      for (int64_t m = 0; m < c.codes; ++m) EXPECT_GT(diff[m].item<double>(), 1e-6) << "code " << m;
    }

    // A few Adam steps on 4 images reduce the reconstruction error well below its start.
    {
      auto x = blocky_frames(4, c.channels, c.image);
      std::vector<torch::Tensor> params = enc->parameters();
      for (const auto& p : dec->parameters()) params.push_back(p);
      torch::optim::Adam opt(params, torch::optim::AdamOptions(3e-3));
      double first = 0, last = 0;
      for (int step = 0; step < 100; ++step) {
        auto loss = (dec(enc(x)) - x).pow(2).mean();
        opt.zero_grad();
        loss.backward();
        opt.step();
        (step == 0 ? first : last) = loss.item<double>();
      }
      // A constant image would leave about 3/4 of the start (the frames' variance).
      EXPECT_LT(last, 0.5 * first) << "first " << first << " last " << last;
    }

    // Bad inputs name what was expected and what arrived.
    {
      auto e = error_of([&] { enc(torch::rand({2, 1, 16, 16})); });
      EXPECT_NE(e.find("expected frames (N, 3, 16, 16)"), std::string::npos) << e;
      EXPECT_NE(e.find("got (2, 1, 16, 16)"), std::string::npos) << e;
      EXPECT_NE(e.find(name + " encoder"), std::string::npos) << e;
      e = error_of([&] { enc(torch::rand({3, 16, 16})); });
      EXPECT_NE(e.find("got (3, 16, 16)"), std::string::npos) << e;
      e = error_of([&] { enc(torch::rand({2, 3, 32, 32})); });
      EXPECT_NE(e.find("got (2, 3, 32, 32)"), std::string::npos) << e;
      e = error_of([&] { enc(torch::zeros({2, 3, 16, 16}, torch::kUInt8)); });
      EXPECT_NE(e.find("floating-point"), std::string::npos) << e;
      e = error_of([&] { dec(torch::rand({2, 5, 8})); });
      EXPECT_NE(e.find("expected codes (N, M, D) = (N, 4, 8), got (2, 5, 8)"), std::string::npos) << e;
      EXPECT_NE(e.find(name + " decoder"), std::string::npos) << e;
      e = error_of([&] { dec(torch::rand({4, 8})); });
      EXPECT_NE(e.find("got (4, 8)"), std::string::npos) << e;
      e = error_of([&] { dec->logits(torch::rand({2, 4, 7})); });
      EXPECT_NE(e.find("got (2, 4, 7)"), std::string::npos) << e;
    }
  }
}

TEST(Nets, BadConfigs) {
  auto expect_error = [](BackboneConfig c, std::vector<std::string> words) {
    auto e = error_of([&] { make_encoder(c); });
    for (const auto& w : words) EXPECT_NE(e.find(w), std::string::npos) << "missing '" << w << "' in: " << e;
    EXPECT_EQ(error_of([&] { make_decoder(c); }), e);
  };
  BackboneConfig c;
  c.name = "vqgan";
  expect_error(c, {"[gcq::backbone]", "unknown backbone", "'vqgan'", "vit, resnet, hybrid"});
  c = BackboneConfig();
  c.patch = 5;
  expect_error(c, {"patch = 5", "height and width (32 x 32)"});
  c.patch = 8;
  c.image_width = 36;
  expect_error(c, {"patch = 8", "height and width (32 x 36)"});
  c = BackboneConfig();
  c.width = 30;
  expect_error(c, {"width = 30", "heads = 4"});
  c = BackboneConfig();
  c.codes = 0;
  expect_error(c, {"codes must be >= 1, got 0"});
  c.codes = 4;
  c.code_dim = -1;
  expect_error(c, {"code_dim must be >= 1, got -1"});
  c = BackboneConfig();
  c.depth = -1;
  expect_error(c, {"depth must be >= 0, got -1"});
  c.depth = 0;
  c.codes = 8;  // fewer codes than the 16 patches: learned queries, which need attention
  expect_error(c, {"vit: depth = 0", "codes >= 16 patches", "got codes = 8"});
  c.codes = 18;
  c.spatial = "global";
  expect_error(c, {"vit: depth = 0", "got codes = 18, spatial = global"});
  c = tiny("resnet", 20);
  c.stages = 3;
  expect_error(c, {"resnet", "(20 x 20)", "2^stages"});
  c.image = 16;
  c.image_width = 20;
  expect_error(c, {"resnet", "(16 x 20)", "2^stages"});
  c.image_width = 0;
  c.image = 16;
  c.base_channels = 0;
  expect_error(c, {"base_channels must be >= 1"});
  c = tiny("hybrid", 24);
  c.patch = 3;
  expect_error(c, {"hybrid", "patch = 3", "power of 2"});
  // A resnet ignores the transformer's options.
  c = tiny("resnet");
  c.width = 30;
  c.patch = 5;
  EXPECT_NO_THROW(make_encoder(c));
}

TEST(Nets, ParameterCount) {
  EXPECT_EQ(parameter_count(*torch::nn::Linear(3, 5)), 3 * 5 + 5);
  // The smallest ViT encoder, counted by hand.
  BackboneConfig c;
  c.image = 4;
  c.channels = 1;
  c.patch = 2;
  c.width = 4;
  c.heads = 1;
  c.depth = 1;
  c.mlp_ratio = 1;
  c.codes = 1;
  c.code_dim = 2;
  const int64_t embed = 1 * 2 * 2 * 4 + 4;  // conv weight (W, C, p, p) + bias = 20
  const int64_t pos = 4 * 4, queries = 1 * 4;
  const int64_t block = 8 /*ln1*/ + (4 * 12 + 12) /*qkv*/ + (4 * 4 + 4) /*proj*/ + 8 /*ln2*/ + (4 * 4 + 4) /*fc1*/ +
                        (4 * 4 + 4) /*fc2*/;  // 136
  const int64_t final_ln = 8, head = 4 * 2 + 2;
  EXPECT_EQ(parameter_count(*make_encoder(c)), embed + pos + queries + block + final_ln + head);  // 194
  // The default ViT is small enough for a CPU: about 1-3 M parameters for encoder + decoder.
  const int64_t n = parameter_count(*make_encoder(BackboneConfig())) + parameter_count(*make_decoder(BackboneConfig()));
  EXPECT_GT(n, 1000000);
  EXPECT_LT(n, 3000000);
}

TEST(Nets, RegistersAsSubmodule) {
  // A world model holds the encoder and decoder as ordinary submodules.
  struct Model : torch::nn::Module {
    Model() {
      auto c = tiny("hybrid");
      enc = register_module("encoder", make_encoder(c));
      dec = register_module("decoder", make_decoder(c));
    }
    Encoder enc{nullptr};
    Decoder dec{nullptr};
  };
  Model m;
  EXPECT_EQ(parameter_count(m), parameter_count(*m.enc) + parameter_count(*m.dec));
  EXPECT_EQ(m.named_parameters().contains("encoder.readout.queries"), true);
  torch::NoGradGuard no_grad;
  EXPECT_EQ(m.dec(m.enc(torch::rand({2, 3, 16, 16}))).sizes(), torch::IntArrayRef({2, 3, 16, 16}));
}

TEST(Nets, PlacedSpatialCodesAreHeatMapsOnAFixedPlacement) {
  // vit, 16 x 16 frames, patch 4: P = 16 patches; M = P + 2 codes, the last two spatial. D = 8 x 8.
  for (const std::string name : {"vit", "hybrid"}) {
    auto c = tiny(name, 16, 18, 64);
    c.spatial = "placed";
    auto enc = make_encoder(c);
    auto dec = make_decoder(c);
    ASSERT_EQ(enc->spatial_patches(), 16);
    // Placement: patch (i, j) -> a unit bump-like one-hot at neuron (i, j) of the 8 x 8 torus.
    auto placement = torch::zeros({16, 64});
    for (int64_t i = 0; i < 4; ++i)
      for (int64_t j = 0; j < 4; ++j) placement[i * 4 + j][i * 8 + j] = 1.0;
    enc->place_spatial_codes(placement);
    dec->place_spatial_codes(placement);
    // Nothing learned maps patches to the torus: the placement is a buffer.
    for (const auto& p : enc->named_parameters()) EXPECT_EQ(p.key().find("to_code"), std::string::npos) << p.key();
    for (const auto& p : dec->named_parameters()) EXPECT_EQ(p.key().find("to_map"), std::string::npos) << p.key();
    torch::NoGradGuard no_grad;
    auto z = enc(torch::rand({3, 3, 16, 16}));  // (3, 18, 64)
    auto spatial = z.slice(1, 16);              // (3, 2, 64): heat over the 16 placed neurons
    EXPECT_GE(spatial.min().item<double>(), 0.0);
    EXPECT_NEAR(spatial.sum(-1).sub(1).abs().max().item<double>(), 0.0, 1e-5);  // a distribution over patches
    auto outside = placement.sum(0).eq(0);                                         // neurons no patch maps to
    EXPECT_EQ(spatial.index({torch::indexing::Slice(), torch::indexing::Slice(), outside}).abs().max().item<double>(), 0.0);
    // The write-in reads each patch's site and its 8 neighbours: a code that is zero on every
    // site and neighbour of the patch grid decodes like a code that is zero everywhere.
    auto codes = torch::rand({1, 18, 64});
    auto far = codes.clone();
    far.slice(1, 16).zero_();
    auto near = far.clone();
    near[0][16][6 * 8 + 6] = 5.0;  // neuron (6, 6): no window reaches it (sites 0..3; windows -1..4, -1 wrapping to 7)
    EXPECT_TRUE(torch::allclose(dec(far), dec(near)));
    near[0][16][4 * 8 + 4] = 5.0;  // neuron (4, 4): in the window of patch (3, 3)
    EXPECT_FALSE(torch::allclose(dec(far), dec(near)));
  }
  auto bad = tiny("vit", 16, 18, 64);
  bad.spatial = "fixed";
  EXPECT_NE(error_of([&] { make_encoder(bad); }).find("spatial must be 'learned', 'heat', 'placed' or 'global', got 'fixed'"), std::string::npos);
}

TEST(Nets, HeatSpatialCodesAreHeatMapsThroughALearnedPlacement) {
  // vit and hybrid, 16 x 16 frames, patch 4: P = 16 patches, M = P + 2 codes. "heat": a softmax
  // over the patches taken through a learned placement (2, P, D), so each code is a mixture of
  // the placement's rows for its module, weights >= 0 summing to 1.
  for (const std::string name : {"vit", "hybrid"}) {
    SCOPED_TRACE(name);
    auto c = tiny(name, 16, 18, 64);
    c.spatial = "heat";
    torch::manual_seed(3);
    auto enc = make_encoder(c);
    ASSERT_EQ(enc->spatial_patches(), 16);
    ASSERT_TRUE(enc->named_parameters().contains("readout.to_code"));
    auto to_code = enc->named_parameters()["readout.to_code"];
    EXPECT_EQ(to_code.sizes(), torch::IntArrayRef({2, 16, 64}));
    {
      // Each module's placement: patch p -> the one-hot at neuron p (module 0) or 63 - p (module 1).
      torch::NoGradGuard no_grad;
      to_code.zero_();
      for (int64_t p = 0; p < 16; ++p) to_code[0][p][p] = 1.0, to_code[1][p][63 - p] = 1.0;
    }
    auto x = torch::rand({3, 3, 16, 16});
    auto z = enc(x);              // (3, 18, 64)
    auto spatial = z.slice(1, 16);  // (3, 2, 64)
    EXPECT_GE(spatial.min().item<double>(), 0.0);
    EXPECT_NEAR(spatial.sum(-1).sub(1).abs().max().item<double>(), 0.0, 1e-5);  // a distribution over patches
    EXPECT_EQ(spatial[0][0].slice(0, 16).abs().max().item<double>(), 0.0);       // module 0 only on neurons 0..15
    EXPECT_EQ(spatial[0][1].slice(0, 0, 48).abs().max().item<double>(), 0.0);    // module 1 only on 48..63
    // The placement is learned: the codes' gradient reaches it.
    spatial.pow(2).sum().backward();
    EXPECT_GT(to_code.grad().abs().max().item<double>(), 0.0);
  }
}

TEST(Nets, GlobalSpatialCodesAreQueryTokens) {
  // vit and hybrid, 16 x 16 frames, patch 4: P = 16 patches, M = P + 2 codes; "global" reads
  // the last two from query tokens and writes them back as two more tokens.
  for (const std::string name : {"vit", "hybrid"}) {
    SCOPED_TRACE(name);
    auto c = tiny(name, 16, 18, 64);
    c.spatial = "global";
    torch::manual_seed(2);
    auto enc = make_encoder(c);
    auto dec = make_decoder(c);
    EXPECT_EQ(enc->spatial_patches(), 0);  // nothing to place on the torus
    EXPECT_TRUE(enc->named_parameters().contains("readout.queries"));
    EXPECT_EQ(enc->named_parameters()["readout.queries"].sizes(), torch::IntArrayRef({1, 2, c.width}));
    for (const auto& p : enc->named_parameters()) EXPECT_EQ(p.key().find("to_code"), std::string::npos) << p.key();
    for (const auto& p : dec->named_parameters()) EXPECT_EQ(p.key().find("to_map"), std::string::npos) << p.key();
    EXPECT_EQ(dec->named_parameters()["write_in.code_pos"].sizes(), torch::IntArrayRef({1, 18, c.width}));
    // Each global code sees every patch: changing one corner patch changes both.
    auto x = torch::rand({1, 3, 16, 16});
    auto y = x.clone();
    y.index_put_({0, torch::indexing::Slice(), torch::indexing::Slice(12, 16), torch::indexing::Slice(12, 16)}, 0.0);
    torch::NoGradGuard no_grad;
    auto zx = enc(x), zy = enc(y);
    for (int64_t m : {16, 17}) EXPECT_GT((zx[0][m] - zy[0][m]).abs().max().item<double>(), 1e-6) << m;
    // Each global code reaches every decoded patch.
    auto z = torch::rand({1, 18, 64});
    auto base = dec(z);
    for (int64_t m : {16, 17}) {
      auto moved = z.clone();
      moved[0][m] = moved[0][m].roll(3);
      auto diff = (dec(moved) - base).abs().sum(1).squeeze(0);  // (16, 16)
      auto per_patch = diff.view({4, 4, 4, 4}).amax({1, 3});     // (4, 4)
      EXPECT_GT(per_patch.min().item<double>(), 0.0) << m;
    }
  }
}

TEST(Nets, DepthZeroCodesAndDrawsEachPatchAlone) {
  // vit at depth 0, 16 x 16 frames, patch 4: a code a patch, read from that patch alone and
  // drawn back into it alone (the per-patch tokenizer of docs/baselines.md).
  auto c = tiny("vit", 16, 16, 64);
  c.depth = 0;
  torch::manual_seed(3);
  auto enc = make_encoder(c);
  auto dec = make_decoder(c);
  auto x = torch::rand({1, 3, 16, 16});
  auto y = x.clone();
  y.index_put_({0, torch::indexing::Slice(), torch::indexing::Slice(12, 16), torch::indexing::Slice(12, 16)}, 0.0);
  torch::NoGradGuard no_grad;
  const auto changed = (enc(x) - enc(y)).abs().amax(-1).squeeze(0);  // (16,)
  for (int64_t m = 0; m < 16; ++m) {
    if (m == 15) EXPECT_GT(changed[m].item<double>(), 1e-6);
    else EXPECT_EQ(changed[m].item<double>(), 0.0) << "code " << m << " saw another patch";
  }
  auto z = torch::rand({1, 16, 64});
  auto moved = z.clone();
  moved[0][5] = moved[0][5].roll(3);
  auto diff = (dec(moved) - dec(z)).abs().sum(1).squeeze(0);   // (16, 16)
  auto per_patch = diff.view({4, 4, 4, 4}).amax({1, 3}).flatten();  // (16,) patch rows x cols
  for (int64_t p = 0; p < 16; ++p) {
    if (p == 5) EXPECT_GT(per_patch[p].item<double>(), 0.0);
    else EXPECT_EQ(per_patch[p].item<double>(), 0.0) << "code 5 drew into patch " << p;
  }
}

TEST(Nets, PatchShiftRollsTheFramesInAndOut) {
  for (const std::string name : {"vit", "resnet", "hybrid"}) {
    auto plain = tiny(name), shifted = tiny(name);
    shifted.shift = 1;
    torch::manual_seed(3);
    auto e0 = make_encoder(plain);
    auto d0 = make_decoder(plain);
    torch::manual_seed(3);
    auto e1 = make_encoder(shifted);
    auto d1 = make_decoder(shifted);
    torch::NoGradGuard no_grad;
    auto x = torch::rand({2, 3, 16, 16});
    EXPECT_TRUE(torch::allclose(e1(x), e0(x.roll({1, 1}, {2, 3})), 1e-5, 1e-6)) << name;
    auto z = torch::randn({2, 4, 8});
    EXPECT_TRUE(torch::allclose(d1(z), d0(z).roll({-1, -1}, {2, 3}), 1e-5, 1e-6)) << name;
  }
  auto bad = tiny("vit");
  bad.shift = 16;
  EXPECT_NE(error_of([&] { make_encoder(bad); }).find("shift = 16 must be in [0, 16) (the frame's shorter side)"), std::string::npos);
}
