// Codebook, action maps and the GCQ quantizer against the loop references in reference.h.
#include <gtest/gtest.h>

#include <set>

#include "gcq/cann/codebook.h"
#include "gcq/core/common.h"
#include "gcq/options.h"
#include "gcq/core/simd.h"
#include "gcq/quantizers/gcq.h"
#include "reference.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::temp_dir;

namespace {

CodebookConfig cb_config(int64_t n, int64_t r = 1) {
  CodebookConfig c;
  c.cann.n = n;
  c.resolution = r;
  return c;
}

ActionMap blocks_map(int64_t M, int64_t G, int64_t S = 0, int64_t step = 1) {
  return action_map_from_json({{"groups", G}, {"layout", "blocks"}, {"static", S}, {"step", step}}, M);
}

// Random actions (B, T-1) and their shifts under `map`.
torch::Tensor random_actions(const ActionMap& map, int64_t B, int64_t T) {
  return torch::randint(map.num_actions(), {B, T - 1}, torch::kInt64);
}

// Latents that are exactly code trajectories of `base` (B, M), plus optional noise.
torch::Tensor trajectories(const Codebook& cb, const torch::Tensor& base, const torch::Tensor& shifts, double noise = 0) {
  auto idx = trajectory_indices(cb, base, shifts);  // (B, T, M)
  auto s = cb.codes().index_select(0, idx.reshape({-1})).view({idx.size(0), idx.size(1), idx.size(2), cb.dim()});
  return noise > 0 ? s + noise * torch::randn_like(s) : s.clone();
}

}  // namespace

// ---------------------------------------------------------------------------- codebook

TEST(Codebook, ShapesAndPeaks) {
  Codebook cb(cb_config(8));
  EXPECT_EQ(cb.size(), 64);
  EXPECT_EQ(cb.dim(), 64);
  EXPECT_FALSE(cb.codes().requires_grad());
  // With r = 1 code k peaks at neuron k with the configured peak.
  auto peak_pos = cb.codes().argmax(1);
  EXPECT_TRUE(torch::equal(peak_pos, torch::arange(64)));
  EXPECT_NEAR(cb.codes().max().item<double>(), 1.0, 1e-6);
}

TEST(Codebook, SubNeuronCentres) {
  Codebook cb(cb_config(6, 2));
  EXPECT_EQ(cb.size(), 144);
  EXPECT_EQ(cb.side(), 12);
  // Code (2i, 2j) sits on neuron (i, j); code (2i+1, 2j) halfway between two neurons, whose
  // values are then equal.
  auto c = cb.codes().view({12, 12, 6, 6});
  EXPECT_EQ(c[4][6].argmax().item<int64_t>(), 2 * 6 + 3);
  EXPECT_NEAR(c[5][6][2][3].item<double>(), c[5][6][3][3].item<double>(), 1e-6);
  EXPECT_LT(c[5][6].max().item<double>(), 1.0);
}

TEST(Codebook, ShiftIsATorusRoll) {
  for (int64_t r : {1, 2}) {
    Codebook cb(cb_config(8, r));
    const int64_t k = 5 * cb.side() + 7;
    // r lattice steps along theta = one neuron along theta, with wrap-around.
    auto moved = cb.codes()[cb.shifted(k, r, 0)].view({8, 8});
    auto rolled = cb.codes()[k].view({8, 8}).roll({1}, {0});
    EXPECT_TRUE(torch::allclose(moved, rolled, 1e-6, 1e-6)) << "r = " << r;
    EXPECT_EQ(cb.shifted(k, cb.side(), -cb.side()), k);
    EXPECT_EQ(cb.shifted(cb.side() - 1, 0, 1), 0);  // wrap along phi
    // The tensor form agrees with the scalar one, negative and multi-turn shifts included.
    const auto ks = torch::arange(cb.size(), torch::kInt64).unsqueeze(1);
    const int64_t S = cb.side();
    const auto dt = torch::tensor(std::vector<int64_t>{-2 * S - 1, -1, 0, 3, S + 2}).unsqueeze(0);
    const auto dp = torch::tensor(std::vector<int64_t>{1, -S - 3, 5, 0, -1}).unsqueeze(0);
    const auto got = cb.shifted(ks, dt, dp);  // (K, 5)
    for (int64_t i = 0; i < cb.size(); i += 7)
      for (int64_t c = 0; c < 5; ++c)
        EXPECT_EQ(got[i][c].item<int64_t>(), cb.shifted(i, dt[0][c].item<int64_t>(), dp[0][c].item<int64_t>()));
  }
}

TEST(Codebook, NormsAndFactors) {
  Codebook cb(cb_config(8, 2));
  EXPECT_TRUE(torch::allclose(cb.norms(), cb.codes().pow(2).sum(1), 1e-5, 1e-6));
  auto rebuilt = (cb.axis_theta().view({16, 1, 8, 1}) * cb.axis_phi().view({1, 16, 1, 8})).reshape({256, 64});
  EXPECT_TRUE(torch::allclose(rebuilt, cb.codes(), 1e-6, 1e-7));
}

TEST(Codebook, CannAmplitude) {
  auto c = cb_config(16);
  c.amplitude = "cann";
  Codebook cb(c);
  EXPECT_NEAR(cb.codes().max().item<double>(), bump_amplitude(c.cann), 1e-6 * bump_amplitude(c.cann));
  c.cann.k = 100.0;  // far above the critical inhibition: no bump
  EXPECT_THROW(Codebook{c}, Error);
}

// ---------------------------------------------------------------------------- action maps

TEST(ActionMap, ProductTableIsBaseFive) {
  auto map = blocks_map(8, 2);
  EXPECT_EQ(map.num_actions(), 25);
  EXPECT_EQ(map.moves[7][0], Move::kMinusTheta);  // 7 = 2 + 1 * 5
  EXPECT_EQ(map.moves[7][1], Move::kPlusTheta);
  EXPECT_EQ(map.module_group, (std::vector<int64_t>{0, 0, 0, 0, 1, 1, 1, 1}));
}

TEST(ActionMap, CumulativeShifts) {
  // One group: stay, up (+theta), down, right (+phi), left; two static modules first.
  Json j = {{"groups", 1}, {"static", 2}, {"table", {{"stay"}, {"+theta"}, {"-theta"}, {"+phi"}, {"-phi"}}}};
  auto map = action_map_from_json(j, 3);
  auto actions = torch::tensor({1, 1, 4, 2}, torch::kInt64).view({1, 4});
  auto sh = map.cumulative_shifts(actions, 8);  // (1, 5, 3, 2)
  ASSERT_EQ(sh.sizes(), (std::vector<int64_t>{1, 5, 3, 2}));
  auto moving = sh.select(2, 2);
  EXPECT_TRUE(torch::equal(moving.select(0, 0), torch::tensor({0, 0, 1, 0, 2, 0, 2, 7, 1, 7}).view({5, 2})));
  EXPECT_EQ(sh.select(2, 0).abs().sum().item<int64_t>(), 0);  // static modules never move
}

TEST(ActionMap, ValidationErrors) {
  EXPECT_NE(error_of([] { action_map_from_json({{"groups", 1}, {"table", {{"stay"}, {"stay"}}}}, 2); }).find("injective"),
            std::string::npos);
  EXPECT_NE(error_of([] { action_map_from_json({{"groups", 2}, {"table", {{"stay"}}}}, 2); }).find("one per group"),
            std::string::npos);
  EXPECT_NE(error_of([] { action_map_from_json({{"groups", 1}, {"table", {{"north"}}}}, 2); }).find("unknown move 'north'"),
            std::string::npos);
  EXPECT_NE(error_of([] { action_map_from_json({{"groups", 3}}, 4); }).find("split evenly"), std::string::npos);
  EXPECT_NE(error_of([] { action_map_from_json({{"groups", 1}, {"layout", {0, 2}}}, 2); }).find("group 2"),
            std::string::npos);
  EXPECT_NE(error_of([] { action_map_from_json({{"groups", 1}, {"colour", 2}}, 2); }).find("unknown key actions.colour"),
            std::string::npos);
  auto map = blocks_map(4, 1);
  auto msg = error_of([&] { map.cumulative_shifts(torch::tensor({0, 1, 2, 9}, torch::kInt64).view({2, 2}), 8); });
  EXPECT_NE(msg.find("action id 9 at sample 1, step 1"), std::string::npos) << msg;
}

// ---------------------------------------------------------------------------- shift-sum

TEST(ShiftSum, KernelAndGatherMatchLoops) {
  torch::manual_seed(1);
  for (int64_t S : {1, 3, 8}) {
    auto x = torch::randn({2, 5, 3, S, S});
    auto sh = torch::randint(S, {2, 5, 3, 2}, torch::kInt64);
    auto ref = reference::shift_sum(x, sh);
    EXPECT_TRUE(torch::allclose(shift_sum(x, sh).to(torch::kFloat64), ref, 1e-5, 1e-5)) << "S = " << S;
    EXPECT_TRUE(torch::allclose(shift_sum_gather(x, sh).to(torch::kFloat64), ref, 1e-5, 1e-5)) << "S = " << S;
  }
}

// ---------------------------------------------------------------------------- matching

struct MatchCase {
  int64_t n, r, B, T, M, G, step;
  double noise;  // < 0: pure random latents, else trajectories + noise
};

// Conformance: every matcher that supports a case equals the loop reference exactly.
TEST(Match, EveryMatcherEqualsReference) {
  const std::vector<MatchCase> cases = {
      {4, 1, 3, 1, 4, 2, 1, -1},  // T = 1: per-frame quantization
      {6, 1, 2, 5, 4, 2, 1, -1},   // random latents
      {8, 1, 2, 7, 6, 3, 1, 0.3},  // noisy trajectories, wrap-around from long walks
      {8, 1, 2, 9, 4, 1, 3, 0.5},  // step 3
      {5, 2, 2, 6, 4, 2, 1, 0.3},  // sub-neuron centres, half-neuron moves (rolled unsupported)
      {5, 2, 2, 6, 4, 2, 2, 0.3},  // sub-neuron centres, whole-neuron moves
  };
  torch::manual_seed(7);
  int checked = 0;
  for (const auto& c : cases) {
    Codebook cb(cb_config(c.n, c.r));
    auto map = blocks_map(c.M, c.G, 0, c.step);
    auto shifts = map.cumulative_shifts(random_actions(map, c.B, c.T), cb.side());
    auto base = torch::randint(cb.size(), {c.B, c.M}, torch::kInt64);
    auto latents = c.noise < 0 ? torch::randn({c.B, c.T, c.M, cb.dim()}) : trajectories(cb, base, shifts, c.noise);
    auto ref = reference::match(cb, latents, shifts);
    for (const auto& name : matcher_names()) {
      if (!matcher_supports(name, cb, shifts)) {
        EXPECT_TRUE(name.rfind("rolled", 0) == 0 && c.r > 1 && c.step % c.r != 0) << name;
        continue;
      }
      EXPECT_TRUE(torch::equal(match(cb, latents, shifts, name), ref)) << name << " n=" << c.n << " r=" << c.r
                                                                       << " T=" << c.T << " step=" << c.step;
      ++checked;
    }
    EXPECT_TRUE(torch::equal(match(cb, latents, shifts, "auto"), ref));
  }
  // Six cases, every matcher on each but the rolled ones on the half-neuron moves.
  const auto rolled = std::count_if(matcher_registry().begin(), matcher_registry().end(), [](const MatcherInfo& m) { return m.rolled; });
  EXPECT_EQ(checked, 6 * static_cast<int>(matcher_names().size()) - static_cast<int>(rolled));
  // The registry: unique names with help; the option's choices are "auto" and its names.
  std::set<std::string> names;
  for (const auto& m : matcher_registry()) {
    EXPECT_TRUE(names.insert(m.name).second) << m.name;
    EXPECT_FALSE(m.help.empty()) << m.name;
  }
  const auto* opt = schema().find("quantizer.matcher");
  ASSERT_NE(opt, nullptr);
  for (const auto& n : matcher_names()) EXPECT_EQ(opt->check(n), "") << n;
  EXPECT_EQ(opt->check("auto"), "");
  EXPECT_NE(opt->check("fastest"), "");
}

TEST(Match, ExactTrajectoryIsRecoveredAndReproduced) {
  torch::manual_seed(3);
  Codebook cb(cb_config(8));
  auto map = blocks_map(6, 2);
  auto actions = random_actions(map, 4, 12);
  auto shifts = map.cumulative_shifts(actions, cb.side());
  auto base = torch::randint(cb.size(), {4, 6}, torch::kInt64);
  auto latents = trajectories(cb, base, shifts);
  GcqQuantizer q(cb, map);
  auto out = q.forward(latents, actions);
  EXPECT_TRUE(torch::equal(out.indices, base));
  EXPECT_TRUE(torch::equal(out.quantized, latents));
  EXPECT_EQ(out.commitment.item<double>(), 0.0);
}

TEST(Quantizer, ContextPrefixPredictsByShifting) {
  // Matching on the first L frames of a clean trajectory and shifting on reproduces the
  // remaining frames, even when those frames' latents are noise.
  torch::manual_seed(10);
  Codebook cb(cb_config(8));
  auto map = blocks_map(4, 2);
  GcqQuantizer q(cb, map);
  auto actions = random_actions(map, 3, 10);
  auto shifts = q.shifts(actions);
  auto base = torch::randint(cb.size(), {3, 4}, torch::kInt64);
  auto clean = trajectories(cb, base, shifts);
  auto latents = clean.clone();
  latents.narrow(1, 4, 6).copy_(torch::randn({3, 6, 4, 64}));
  auto out = q.forward_shifts(latents, shifts, 4);
  EXPECT_TRUE(torch::equal(out.indices, base));
  EXPECT_TRUE(torch::equal(out.quantized, clean));
  EXPECT_TRUE(torch::equal(out.indices, reference::match(cb, latents.narrow(1, 0, 4), shifts.narrow(1, 0, 4))));
  EXPECT_THROW(q.forward_shifts(latents, shifts, 11), Error);
}

TEST(Match, OffsettingAllShiftsOffsetsTheIndices) {
  // Adding a constant c to every D_t turns candidate i's trajectory into that of i + c, so the
  // winner moves by -c: the cognitive map is equivariant.
  torch::manual_seed(4);
  for (int64_t r : {1, 2}) {
    Codebook cb(cb_config(6, r));
    auto map = blocks_map(4, 2);
    auto shifts = map.cumulative_shifts(random_actions(map, 3, 5), cb.side());
    auto latents = torch::randn({3, 5, 4, cb.dim()});
    auto k = match(cb, latents, shifts);
    const int64_t ct = 2, cp = cb.side() - 1;
    auto offset = torch::tensor({ct, cp}, torch::kInt64).view({1, 1, 1, 2});
    auto k2 = match(cb, latents, (shifts + offset).remainder(cb.side()));
    auto expect = k.clone();
    for (int64_t i = 0; i < expect.numel(); ++i)
      expect.view({-1})[i] = cb.shifted(k.view({-1})[i].item<int64_t>(), -ct, -cp);
    EXPECT_TRUE(torch::equal(k2, expect)) << "r = " << r;
  }
}

TEST(Match, TiesGoToTheLowestIndex) {
  // Integer codes make every distance exact; the clip lies halfway between the trajectories of
  // bases i and j, equally far from both and farther from every other.
  const int64_t n = 4, side = 4;
  auto codes = 2 * torch::eye(16);
  Codebook cb(codes, n, side);
  auto map = blocks_map(2, 1);
  auto actions = torch::tensor({1, 3, 3, 2}, torch::kInt64).view({1, 4});
  auto shifts = map.cumulative_shifts(actions, side);
  auto bi = torch::tensor({{9, 2}}, torch::kInt64), bj = torch::tensor({{3, 14}}, torch::kInt64);
  auto latents = 0.5 * (trajectories(cb, bi, shifts) + trajectories(cb, bj, shifts));
  auto expect = torch::tensor({{3, 2}}, torch::kInt64);
  EXPECT_TRUE(torch::equal(reference::match(cb, latents, shifts), expect));
  for (const auto& name : matcher_names()) {
    if (matcher_supports(name, cb, shifts)) {
      EXPECT_TRUE(torch::equal(match(cb, latents, shifts, name), expect)) << name;
    }
  }
  // Zero latents tie every candidate of a bump codebook: all matchers pick code 0.
  Codebook bumps(cb_config(6));
  auto zeros = torch::zeros({1, 5, 2, 36});
  auto sh = map.cumulative_shifts(torch::tensor({1, 2, 3, 4}, torch::kInt64).view({1, 4}), 6);
  for (const auto& name : matcher_names())
    EXPECT_EQ(match(bumps, zeros, sh, name).abs().sum().item<int64_t>(), 0) << name;
}

TEST(Match, StaticCaseIsNearestCode) {
  torch::manual_seed(5);
  Codebook cb(cb_config(6, 2));
  auto s = torch::randn({4, 1, 3, 36});
  auto shifts = torch::zeros({4, 1, 3, 2}, torch::kInt64);
  auto nearest = torch::cdist(s.view({12, 36}).to(torch::kFloat64), cb.codes().to(torch::kFloat64)).argmin(1).view({4, 3});
  EXPECT_TRUE(torch::equal(match(cb, s, shifts), nearest));
}

TEST(Match, LargeBatchChunksGiveTheSameAnswer) {
  // More than one chunk of the working set (16M floats) on the non-rolled path.
  torch::manual_seed(6);
  Codebook cb(cb_config(16));
  auto map = blocks_map(64, 4);
  auto actions = random_actions(map, 70, 16);
  auto shifts = map.cumulative_shifts(actions, 16);
  auto latents = torch::randn({70, 16, 64, 256});
  auto a = match(cb, latents, shifts, "dense");
  auto b = match(cb, latents, shifts, "rolled-dense");
  auto c = match(cb, latents.narrow(0, 0, 1), shifts.narrow(0, 0, 1), "dense");
  EXPECT_TRUE(torch::equal(a, b));
  EXPECT_TRUE(torch::equal(a.narrow(0, 0, 1), c));
}

// ---------------------------------------------------------------------------- straight-through

TEST(Quantizer, GradientsOnlyThroughStraightThroughAndCommitment) {
  torch::manual_seed(8);
  Codebook cb(cb_config(6));
  auto map = blocks_map(4, 2);
  GcqQuantizer q(cb, map);
  auto actions = random_actions(map, 3, 6);
  auto s = torch::randn({3, 6, 4, 36}, torch::requires_grad());
  auto g = torch::randn({3, 6, 4, 36});
  const double beta = 0.25;
  auto out = q.forward(s, actions);
  (out.quantized * g).sum().add(out.commitment * beta).backward();
  // By hand: d/ds [<q, g> + beta mean((s - sg[q])^2)] = g + 2 beta (s - q) / numel.
  auto qv = out.quantized.detach();
  auto expect = g + 2 * beta * (s.detach() - qv) / static_cast<double>(s.numel());
  EXPECT_TRUE(torch::allclose(s.grad(), expect, 1e-6, 1e-7));
  // Same as the plain autograd formulation s + sg[q - s].
  auto s2 = s.detach().clone().requires_grad_(true);
  auto q2 = s2 + (qv - s2).detach();
  auto c2 = (s2 - qv).pow(2).mean();
  (q2 * g).sum().add(c2 * beta).backward();
  EXPECT_TRUE(torch::allclose(s.grad(), s2.grad(), 1e-6, 1e-7));
  EXPECT_NEAR(out.commitment.item<double>(), c2.item<double>(), 1e-6);
  EXPECT_TRUE(torch::equal(qv, cb.codes().index_select(0, out.codes.view({-1})).view(s.sizes())));
  // The unfused route (float64 latents) gives the same values and gradients.
  auto s3 = s.detach().to(torch::kFloat64).requires_grad_(true);
  auto out3 = q.forward(s3, actions);
  torch::autograd::backward({out3.quantized, out3.commitment}, {g.to(torch::kFloat64), torch::full({}, beta, torch::kFloat64)});
  EXPECT_TRUE(torch::equal(out3.indices, out.indices));
  EXPECT_TRUE(torch::allclose(s3.grad().to(torch::kFloat32), s.grad(), 1e-5, 1e-6));
  EXPECT_NEAR(out3.commitment.item<double>(), out.commitment.item<double>(), 1e-6);
}

// The fused path (one pass: rolled-dense matching, then the straight-through gather while the
// latents are in cache) against the separate ops it replaces: match, trajectory_indices and
// straight_through, over sub-neuron codebooks, prefixes, one frame and more rows than a task.
TEST(Quantizer, FusedForwardEqualsMatchThenStraightThrough) {
  struct Case { int64_t n, r, B, T, M, context; };
  for (const Case c : {Case{6, 1, 3, 5, 4, 0}, Case{4, 2, 2, 4, 4, 2}, Case{6, 1, 4, 1, 4, 0}, Case{5, 1, 9, 3, 16, 0},
                       Case{16, 1, 3, 6, 8, 0}, Case{16, 2, 2, 5, 4, 3}, Case{17, 1, 2, 3, 4, 0}}) {
    SCOPED_TRACE("n " + std::to_string(c.n) + " r " + std::to_string(c.r) + " B " + std::to_string(c.B));
    torch::manual_seed(c.n * 100 + c.B);
    Codebook cb(cb_config(c.n, c.r));
    auto map = blocks_map(c.M, 2, 0, c.r);
    auto shifts = map.cumulative_shifts(random_actions(map, c.B, c.T), cb.side());
    auto base = torch::randint(cb.size(), {c.B, c.M}, torch::kInt64);
    auto s = (trajectories(cb, base, shifts) + 0.4 * torch::randn({c.B, c.T, c.M, cb.dim()})).requires_grad_(true);
    auto g = torch::randn_like(s);
    ASSERT_TRUE(match_straight_through_supported(cb, s, shifts, "auto"));
    auto fused = match_straight_through(cb, s, shifts, c.context);
    torch::autograd::backward({fused.quantized, fused.commitment}, {g, torch::full({}, 0.3)});
    auto fused_grad = s.grad().clone();
    s.mutable_grad() = torch::Tensor();

    const int64_t tc = c.context > 0 ? c.context : c.T;
    auto idx = match(cb, s.narrow(1, 0, tc), shifts.narrow(1, 0, tc), "rolled-dense");
    auto codes = trajectory_indices(cb, idx, shifts);
    auto st = straight_through(s, cb.codes(), codes);
    torch::autograd::backward({st[0], st[1]}, {g, torch::full({}, 0.3)});
    EXPECT_TRUE(torch::equal(fused.indices, idx));
    EXPECT_TRUE(torch::equal(fused.codes, codes));
    EXPECT_TRUE(torch::equal(fused.quantized, st[0]));
    EXPECT_NEAR(fused.commitment.item<double>(), st[1].item<double>(), 1e-6 * st[1].item<double>());
    EXPECT_TRUE(torch::allclose(fused_grad, s.grad(), 1e-6, 1e-7));
    // The loop reference agrees with both.
    EXPECT_TRUE(torch::equal(idx, reference::match(cb, s.detach().narrow(1, 0, tc), shifts.narrow(1, 0, tc))));
    // The portable loops (the dense score product) give the same codes, and so the same
    // outputs, as the AVX-512 ones (where this CPU runs them: the scores from the codes'
    // factors, equal within rounding).
    set_simd(false);
    auto portable = match_straight_through(cb, s.detach(), shifts, c.context);
    set_simd(true);
    EXPECT_TRUE(torch::equal(portable.indices, fused.indices));
    EXPECT_TRUE(torch::equal(portable.quantized, fused.quantized));
    EXPECT_EQ(portable.commitment.item<double>(), fused.commitment.item<double>());
  }
  // Ties: zero latents score every code alike, and both paths take the first best code.
  for (const int64_t n : {5, 16, 17}) {
    Codebook cb(cb_config(n));
    auto map = blocks_map(4, 2);
    auto shifts = map.cumulative_shifts(random_actions(map, 2, 3), cb.side());
    auto s = torch::zeros({2, 3, 4, cb.dim()});
    auto fused = match_straight_through(cb, s, shifts, 0);
    set_simd(false);
    auto portable = match_straight_through(cb, s, shifts, 0);
    set_simd(true);
    EXPECT_TRUE(torch::equal(portable.indices, fused.indices)) << "n " << n;
  }
  // What it does not take, and says so.
  Codebook explicit_codes(torch::eye(36), 6, 6);
  auto zero = torch::zeros({2, 3, 4, 2}, torch::kInt64);
  EXPECT_FALSE(match_straight_through_supported(explicit_codes, torch::randn({2, 3, 4, 36}), zero, "auto"));
  Codebook cb(cb_config(6));
  EXPECT_FALSE(match_straight_through_supported(cb, torch::randn({2, 3, 4, 36}, torch::kFloat64), zero, "auto"));
  EXPECT_FALSE(match_straight_through_supported(cb, torch::randn({2, 3, 4, 36}), zero, "dense"));
  EXPECT_NE(error_of([&] { match_straight_through(explicit_codes, torch::randn({2, 3, 4, 36}), zero); })
                .find("fixed translation-invariant codes"),
            std::string::npos);
  EXPECT_NE(error_of([&] { match_straight_through(cb, torch::randn({2, 3, 4, 36}), zero, 4); }).find("context must be"),
            std::string::npos);
}

TEST(Quantizer, LearnableCodesTakeTheAutogradRoute) {
  torch::manual_seed(9);
  Codebook fixed(cb_config(6));
  auto learn = Codebook(fixed.codes().clone().requires_grad_(true), 6, 6);
  auto map = blocks_map(2, 1);
  auto actions = random_actions(map, 2, 4);
  auto s = torch::randn({2, 4, 2, 36});
  auto a = GcqQuantizer(fixed, map).forward(s, actions);
  auto b = GcqQuantizer(learn, map).forward(s, actions);
  EXPECT_TRUE(torch::equal(a.indices, b.indices));
  EXPECT_TRUE(torch::allclose(a.quantized, b.quantized, 1e-5, 1e-6));  // s + (q - s) rounds
  EXPECT_NEAR(a.commitment.item<double>(), b.commitment.item<double>(), 1e-6);
}

TEST(Quantizer, LearnableCodesGetTheCodebookTerm) {
  // Eq. 12's gamma term |sg[s] - s_hat|^2 reaches the codes and not the latents.
  torch::manual_seed(19);
  Codebook fixed(cb_config(6));
  auto codes = fixed.codes().clone().requires_grad_(true);
  auto map = blocks_map(2, 1);
  auto s = torch::randn({2, 4, 2, 36}, torch::requires_grad());
  auto out = GcqQuantizer(Codebook(codes, 6, 6), map).forward(s, random_actions(map, 2, 4));
  ASSERT_TRUE(out.codebook_loss.defined());
  out.codebook_loss.backward();
  EXPECT_GT(codes.grad().abs().sum().item<double>(), 0);
  EXPECT_FALSE(s.grad().defined() && s.grad().abs().sum().item<double>() > 0);
  EXPECT_FALSE(GcqQuantizer(fixed, map).forward(s, random_actions(map, 2, 4)).codebook_loss.defined());
}

TEST(FractionalShift, WholeNeuronsEqualTheCodebookShift) {
  for (int64_t r : {1, 2}) {
    Codebook cb(cb_config(16, r));  // a = 0.5 rad is 1.3 neurons: the bump is band-limited
    auto codes = cb.codes();
    for (auto [dt, dp] : std::vector<std::pair<int64_t, int64_t>>{{1, 0}, {0, -1}, {3, 5}, {-2, 7}}) {
      auto delta = torch::tensor({double(dt), double(dp)}).to(torch::kFloat32).expand({cb.size(), 2});
      auto moved = fractional_shift(codes, delta, 16);
      auto idx = torch::empty({cb.size()}, torch::kInt64);
      for (int64_t k = 0; k < cb.size(); ++k) idx[k] = cb.shifted(k, dt * r, dp * r);
      EXPECT_TRUE(torch::allclose(moved, codes.index_select(0, idx), 1e-5, 1e-5)) << "r=" << r << " shift " << dt << "," << dp;
    }
    // Fractional shifts are band-limited interpolation: exact only up to the bump's energy at
    // the Nyquist frequency (exp(-8) of its peak here).
    // Half a neuron twice is one neuron; a half-neuron shift lands on the sub-neuron code (r = 2).
    auto half = torch::full({cb.size(), 2}, 0.5);
    auto twice = fractional_shift(fractional_shift(codes, half, 16), half, 16);
    auto once = fractional_shift(codes, torch::ones({cb.size(), 2}), 16);
    EXPECT_LT((twice - once).abs().max().item<double>(), 2e-3);
    if (r == 2) {
      auto idx = torch::empty({cb.size()}, torch::kInt64);
      for (int64_t k = 0; k < cb.size(); ++k) idx[k] = cb.shifted(k, 1, 1);
      EXPECT_LT((fractional_shift(codes, half, 16) - codes.index_select(0, idx)).abs().max().item<double>(), 2e-3);
    }
  }
}

TEST(Quantizer, ScaledPathAtUnitScaleEqualsTheMethod) {
  torch::manual_seed(20);
  Codebook cb(cb_config(8));
  auto map = blocks_map(5, 2, 1);
  GcqQuantizer q(cb, map);
  auto actions = random_actions(map, 3, 9);
  auto base = torch::randint(cb.size(), {3, 5}, torch::kInt64);
  auto latents = trajectories(cb, base, q.shifts(actions), 0.3);
  auto scale = torch::ones({5}, torch::requires_grad());
  for (int64_t context : {0, 4}) {
    auto a = q.forward_shifts(latents, q.shifts(actions), context);
    auto b = q.forward_scaled(latents, actions, scale, context);
    EXPECT_TRUE(torch::equal(a.indices, b.indices)) << "context " << context;
    EXPECT_TRUE(torch::equal(a.codes, b.codes));
    EXPECT_TRUE(torch::allclose(a.quantized, b.quantized, 1e-4, 1e-5));
    EXPECT_NEAR(a.commitment.item<double>(), b.commitment.item<double>(), 1e-5);
  }
  // The scale learns through the codebook term: a clip drawn at 1.5 moves per action pulls it up.
  auto out = q.forward_scaled(latents, actions, scale);
  out.codebook_loss.backward();
  ASSERT_TRUE(scale.grad().defined());
  EXPECT_EQ(scale.grad()[0].item<double>(), 0.0);  // module 0 is static: it never moves
  EXPECT_TRUE(torch::isfinite(scale.grad()).all().item<bool>());
  auto target = torch::full({5}, 1.5);
  target[0] = 1;
  auto stretched = q.forward_scaled(latents, actions, target).quantized.detach();
  auto s = torch::ones({5}, torch::requires_grad());
  q.forward_scaled(stretched, actions, s).codebook_loss.backward();
  EXPECT_LT(s.grad().narrow(0, 1, 4).sum().item<double>(), 0) << "descending the gradient must raise the scale";
  EXPECT_THROW(q.forward_scaled(latents, actions, torch::ones({4})), Error);
}

// ---------------------------------------------------------------------------- bad input

TEST(Quantizer, BadInputNamesTheProblem) {
  Codebook cb(cb_config(6));
  auto map = blocks_map(4, 2);
  GcqQuantizer q(cb, map);
  auto actions = torch::zeros({2, 3}, torch::kInt64);
  EXPECT_NE(error_of([&] { q.forward(torch::randn({2, 4, 36}), actions); }).find("(B, T, M, D)"), std::string::npos);
  EXPECT_NE(error_of([&] { q.forward(torch::randn({2, 4, 4, 35}), actions); }).find("D = 35"), std::string::npos);
  EXPECT_NE(error_of([&] { q.forward(torch::randn({2, 4, 3, 36}), actions); }).find("M = 3"), std::string::npos);
  EXPECT_NE(error_of([&] { q.forward(torch::randn({2, 4, 4, 36}), torch::zeros({2, 2}, torch::kInt64)); })
                .find("(B, T-1) = (2, 3)"),
            std::string::npos);
  auto nan = torch::randn({2, 4, 4, 36});
  nan[1][2][3][5] = std::numeric_limits<float>::quiet_NaN();
  for (const bool simd : {true, false}) {  // the fused path's AVX-512 and portable loops alike
    set_simd(simd);
    for (const float bad : {std::numeric_limits<float>::quiet_NaN(), std::numeric_limits<float>::infinity()}) {
      nan[1][2][3][5] = bad;
      auto msg = error_of([&] { q.forward(nan, actions); });
      EXPECT_NE(msg.find("NaN or Inf (first at sample 1, frame 2, module 3)"), std::string::npos) << msg;
    }
  }
  set_simd(true);
  EXPECT_NE(error_of([&] { q.forward(torch::randn({2, 4, 4, 36}), torch::full({2, 3}, 25, torch::kInt64)); })
                .find("action id 25"),
            std::string::npos);
  auto bad_shifts = torch::full({2, 4, 4, 2}, 6, torch::kInt64);
  EXPECT_NE(error_of([&] { match(cb, torch::randn({2, 4, 4, 36}), bad_shifts); }).find("reduced modulo"),
            std::string::npos);
  Codebook explicit_codes(torch::eye(36), 6, 6);
  EXPECT_NE(error_of([&] { match(explicit_codes, torch::randn({2, 4, 4, 36}), torch::zeros({2, 4, 4, 2}, torch::kInt64),
                                 "rolled-dense"); })
                .find("cannot match"),
            std::string::npos);
  EXPECT_THROW(GcqQuantizer(cb, map, QuantizerOptions{"fastest"}), Error);
}

TEST(CodeUsage, CountsAndPerplexity) {
  auto u = code_usage(torch::tensor({0, 0, 1, 1}, torch::kInt64), 4);
  EXPECT_EQ(u.used, 2);
  EXPECT_NEAR(u.perplexity, 2.0, 1e-9);
  EXPECT_EQ(u.counts[1].item<int64_t>(), 2);
}
