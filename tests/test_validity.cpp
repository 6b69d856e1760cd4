// The move-validity head: its forward against a loop over modules, a rule it must learn from
// random codes (walls read at a fixed offset from the site, the same at every site), the fit
// on a trained run's frozen codes with its files and errors, open-loop judging against a
// step-by-step loop, prediction from intended actions, and the head trained with the model.
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>

#include "gcq/core/checkpoint.h"
#include "gcq/core/io.h"
#include "gcq/eval/evaluate.h"
#include "gcq/models/model.h"
#include "gcq/models/validity.h"
#include "gcq/train/train.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
namespace fs = std::filesystem;

TEST(Validity, ForwardEqualsTheLoopOverModules) {
  torch::manual_seed(1);
  const int64_t S = 9, side = 6, K = side * side, A = 3, grid = 3, window = 2, W = 2 * window;
  ValidityHead head(S, K, side, A, window);
  for (auto& p : head->parameters()) p.data().normal_();
  const auto codes = torch::randint(K, {6, S}, torch::kInt64), site = torch::randint(K, {6}, torch::kInt64);
  const auto got = head->all_actions(codes, site);
  const auto params = head->named_parameters();
  const auto V = params["value"], b = params["bias"];
  // The signed offset on one axis, in [-side/2, side/2).
  auto signed_offset = [&](int64_t to, int64_t from) { return ((to - from + side / 2) % side + side) % side - side / 2; };
  for (int64_t n = 0; n < 6; ++n)
    for (int64_t a = 0; a < A; ++a) {
      const int64_t t = site[n].item<int64_t>() / side, f = site[n].item<int64_t>() % side;
      double sum = b[a].item<double>();
      for (int64_t p = 0; p < S; ++p) {
        const int64_t dy = signed_offset(p / grid, t), dx = signed_offset(p % grid, f);
        if (dy < -window || dy >= window || dx < -window || dx >= window) continue;
        sum += V[(dy + window) * W + dx + window][codes[n][p].item<int64_t>()][a].item<double>();
      }
      EXPECT_NEAR(got[n][a].item<double>(), sum, 1e-5) << n << " " << a;
    }
  EXPECT_NE(error_of([] { ValidityHead(8, 25, 5, 3); }).find("a square number"), std::string::npos);
  EXPECT_NE(error_of([] { ValidityHead(9, 36, 6, 3, 4); }).find("window radius must be in [1, side / 2]"), std::string::npos);
  EXPECT_NE(error_of([&] { head->forward(codes.narrow(1, 0, 4), site, site); }).find("expected static codes (N, 9)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { head->all_actions(codes + K, site); }).find("codes and sites must be in [0, 36)"),
            std::string::npos);
}

// Walls the head cannot see anywhere but through the codes: action a is blocked exactly when
// the module one grid step from the site (down for a = 1, right for a = 2) shows an even code.
// Learned from random states, it judges fresh ones right.
TEST(Validity, LearnsARuleReadAtAnOffsetFromTheSite) {
  torch::manual_seed(2);
  const int64_t grid = 4, S = grid * grid, side = 6, K = side * side, A = 3;
  auto make = [&](int64_t n) {
    ValidityData d;
    d.static_codes = torch::randint(K, {n, S}, torch::kInt64);
    // Sites over the grid's modules (those with a module at both offsets).
    auto t = torch::randint(grid - 1, {n}, torch::kInt64), f = torch::randint(grid - 1, {n}, torch::kInt64);
    d.site = t * side + f;
    d.action = torch::randint(1, A, {n}, torch::kInt64);
    auto seen = (t + (d.action == 1).to(torch::kInt64)) * grid + f + (d.action == 2).to(torch::kInt64);  // module index
    d.moved = (d.static_codes.gather(1, seen.unsqueeze(1)).squeeze(1).remainder(2) != 0).to(torch::kFloat32);
    return d;
  };
  const auto train = make(20000), test = make(2000);
  ValidityHead head(S, K, side, A);
  torch::optim::Adam opt(head->parameters(), torch::optim::AdamOptions(0.05));
  for (int epoch = 0; epoch < 40; ++epoch)
    for (int64_t i = 0; i < 20000; i += 2000) {
      auto idx = torch::arange(i, i + 2000, torch::kInt64);
      auto loss = torch::binary_cross_entropy_with_logits(
          head->forward(train.static_codes.index_select(0, idx), train.site.index_select(0, idx), train.action.index_select(0, idx)),
          train.moved.index_select(0, idx));
      opt.zero_grad();
      loss.backward();
      opt.step();
    }
  const auto s = score_validity(head, test);
  EXPECT_EQ(s.transitions, 2000);
  EXPECT_GE(s.accuracy, 0.99);
  EXPECT_GE(s.blocked_precision, 0.98);
  EXPECT_GE(s.blocked_recall, 0.98);
  // A head that says "open" everywhere scores the share of open moves, and finds no block.
  ValidityHead open(S, K, side, A);
  open->named_parameters()["bias"].data().fill_(5);
  const auto o = score_validity(open, test);
  EXPECT_NEAR(o.accuracy, test.moved.to(torch::kFloat64).mean().item<double>(), 1e-12);
  EXPECT_EQ(o.blocked_recall, 0.0);
}

namespace {

// The tiny maze run with 2 x 2 static modules and four steps, `extra` merged over it.
Json validity_config(const Json& extra = Json::object()) {
  Json cfg = test::tiny_maze_config({{"model", {{"static_modules", 4}}},
                                     {"train", {{"steps", 4}, {"log_every", 2}, {"warmup", 1}}}});
  if (!extra.empty()) schema().merge(cfg, extra, "test");
  return cfg;
}

}  // namespace

TEST(Validity, FitsOnATrainedRunAndLoadsBack) {
  const Json cfg = validity_config();
  const auto run = gcq::test::temp_dir("validity_run");
  train_world_model(cfg, run, false);
  ValidityOptions o;
  o.epochs = 3;
  o.eval_episodes = 4;
  const auto r = fit_validity(run, o);
  EXPECT_TRUE(fs::exists(run + "/validity.pt"));
  EXPECT_TRUE(fs::exists(run + "/validity.json"));
  for (const char* set : {"training", kHeldoutSet, kUnseenSet}) {
    const auto& s = r[set];
    EXPECT_GT(s["transitions"].get<int64_t>(), 0) << set;
    EXPECT_GE(s["accuracy"].get<double>(), 0.0);
    EXPECT_LE(s["accuracy"].get<double>(), 1.0);
  }
  // The saved head gives the same scores.
  auto model = load_world_model(run);
  auto head = load_validity(run, model);
  const auto data = validity_data(model, make_dataset(run_config(cfg))->training(), 4, /*other_frame=*/true);  // as fitted
  EXPECT_DOUBLE_EQ(score_validity(head, data).accuracy, r["training"]["accuracy"].get<double>());
  // Episodes without intended actions cannot teach it.
  auto ep = make_dataset(run_config(cfg))->training();
  ep.intended = torch::Tensor();
  EXPECT_NE(error_of([&] { validity_data(model, ep, 4); }).find("no intended actions"), std::string::npos);
  EXPECT_NE(error_of([&] { load_validity(run + "/none", model); }).find("no move-validity head"), std::string::npos);
  EXPECT_NE(error_of([&] { fit_validity(run, ValidityOptions{0, 0}); }).find("--epochs"), std::string::npos);
  fs::remove_all(run);
}


namespace {

// A head for `model` that judges by its bias alone: log-odds bias[a] for action a anywhere.
ValidityHead bias_head(const GcqWorldModel& model, const std::vector<double>& bias) {
  const auto& q = model->quantizer();
  const int64_t S = q.action_map().num_modules() - static_cast<int64_t>(q.action_map().moving_modules().size());
  ValidityHead head(S, q.codebook().size(), q.codebook().side(), q.action_map().num_actions());
  head->named_parameters()["bias"].data().copy_(torch::tensor(bias, torch::kFloat32));
  head->eval();
  return head;
}

}  // namespace

// judge_open_loop against a plain loop: one state, one step at a time, the site moved by the
// scalar torus shift of the first moving module's displacement.
TEST(Validity, OpenLoopJudgingEqualsTheStepByStepLoop) {
  torch::manual_seed(3);
  auto model = build_world_model(validity_config());
  model->eval();
  auto head = bias_head(model, {0, 0, 0, 0, 0});
  for (auto& p : head->parameters()) p.data().normal_();
  model->attach_validity(head);
  const auto& cb = model->quantizer().codebook();
  const auto disp = model->quantizer().action_map().displacements();
  const int64_t B = 5, H = 12, S = head->static_modules(), M = model->quantizer().action_map().num_modules();
  const auto codes = torch::randint(cb.size(), {B, M}, torch::kInt64);
  const auto actions = torch::randint(disp.size(0), {B, H}, torch::kInt64);
  const auto got = model->judge_open_loop(codes, actions);
  const int64_t stay = stay_action(disp);
  int64_t blocked = 0;
  for (int64_t b = 0; b < B; ++b) {
    int64_t site = codes[b][S].item<int64_t>();
    for (int64_t h = 0; h < H; ++h) {
      const int64_t a = actions[b][h].item<int64_t>();
      torch::NoGradGuard no_grad;
      const double logit =
          head->forward(codes[b].narrow(0, 0, S).unsqueeze(0), torch::tensor({site}), torch::tensor({a}))[0].item<double>();
      const int64_t eff = (a != stay && logit <= 0) ? stay : a;
      blocked += eff != a;
      EXPECT_EQ(got[b][h].item<int64_t>(), eff) << b << " " << h;
      site = cb.shifted(site, disp[eff][S][0].item<int64_t>(), disp[eff][S][1].item<int64_t>());
    }
  }
  EXPECT_GT(blocked, 0);
  EXPECT_LT(blocked, B * H);
}

// Prediction from intended actions does what the head says: a head that calls every move open
// predicts as the same actions given as effective; one that blocks a single action predicts as
// if that action were a stay; without a head it is an error.
TEST(Validity, PredictionFromIntendedActionsFollowsTheHead) {
  torch::manual_seed(4);
  const auto cfg = validity_config();
  auto model = build_world_model(cfg);
  model->eval();
  torch::NoGradGuard no_grad;
  const auto data = make_dataset(run_config(cfg))->heldout(false, 9, 3);
  const auto ctx = to_chw(data.frames.narrow(1, 0, 3));
  const auto ctx_a = data.intended.narrow(1, 0, 2), fut = data.intended.narrow(1, 2, 6);
  EXPECT_NE(error_of([&] { model->predict(ctx, ctx_a, fut, /*intended=*/true); }).find("needs a move-validity head"),
            std::string::npos);
  model->attach_validity(bias_head(model, {5, 5, 5, 5, 5}));
  EXPECT_TRUE(torch::equal(model->predict(ctx, ctx_a, fut, true), model->predict(ctx, ctx_a, fut)));
  const int64_t blocked_action = 1;
  ASSERT_TRUE((fut == blocked_action).any().item<bool>() || (ctx_a == blocked_action).any().item<bool>());
  model->attach_validity(bias_head(model, {5, -5, 5, 5, 5}));
  auto as_stay = [&](const torch::Tensor& a) { return torch::where(a == blocked_action, torch::zeros_like(a), a); };
  EXPECT_TRUE(torch::equal(model->predict(ctx, ctx_a, fut, true), model->predict(ctx, as_stay(ctx_a), as_stay(fut))));
  // Through the interface, and the strips' errors.
  GcqWorld world(model);
  EXPECT_TRUE(world.judges_moves());
  EXPECT_TRUE(torch::equal(world.predict_intended(ctx, ctx_a, fut), model->predict(ctx, as_stay(ctx_a), as_stay(fut))));
  GcqWorld blind(build_world_model(cfg));
  EXPECT_FALSE(blind.judges_moves());
  const auto out = gcq::test::temp_dir("validity_strips");
  EXPECT_NE(error_of([&] { predict_strips(blind, run_config(cfg), out, 2, 2, 3, false, "intended"); })
                .find("--actions intended needs a model that judges moves"),
            std::string::npos);
  EXPECT_NE(error_of([&] { predict_strips(blind, run_config(cfg), out, 2, 2, 3, false, "both"); })
                .find("--actions must be auto, intended or effective, got 'both'"),
            std::string::npos);
  EXPECT_EQ(error_of([&] { predict_strips(blind, run_config(cfg), out, 2, 2, 3, false, "auto"); }), "");
  fs::remove_all(out);
}

// validity.joint: the head trains with the model, lives in its checkpoint and config, is
// what prediction and planning use, and is scored by gcq validity beside the fitted one.
TEST(Validity, TrainsWithTheModelAndLivesInItsCheckpoint) {
  const auto cfg = validity_config({{"validity", {{"joint", true}}}, {"train", {{"steps", 6}}}});
  const auto run = gcq::test::temp_dir("validity_joint");
  train_world_model(cfg, run, false);
  std::ifstream log(run + "/metrics.jsonl");
  std::string last, line;
  while (std::getline(log, line)) last = line;
  const auto row = Json::parse(last);
  EXPECT_TRUE(row.contains("validity_loss"));
  EXPECT_TRUE(std::isfinite(row["validity_loss"].get<double>()));
  EXPECT_TRUE(run_has_validity(run));
  auto loaded = load_model(run);
  ASSERT_TRUE(loaded->gcq());
  EXPECT_TRUE((*loaded->gcq())->owns_validity());
  EXPECT_TRUE(loaded->judges_moves());
  const auto params = loaded->module().named_parameters();
  EXPECT_TRUE(params.contains("validity.value"));
  // It was trained: the weights moved from their zero start.
  EXPECT_GT(params["validity.value"].abs().sum().item<double>(), 0.0);
  ValidityOptions o;
  o.epochs = 2;
  o.eval_episodes = 4;
  const auto r = fit_validity(run, o);
  ASSERT_TRUE(r.contains("trained_with_model"));
  EXPECT_GT(r["trained_with_model"][kHeldoutSet]["transitions"].get<int64_t>(), 0);
  // The model's own head stays the one it uses, fitted head or not.
  auto again = load_world_model(run);
  EXPECT_TRUE(again->owns_validity());
  // Resuming without the head is a config change.
  auto other = cfg;
  other["validity"]["joint"] = false;
  other["train"]["steps"] = 8;
  EXPECT_NE(error_of([&] { train_world_model(other, run, true); }).find("validity.joint"), std::string::npos);
  fs::remove_all(run);
  // Without intended actions in the data it cannot learn.
  const auto dir = gcq::test::temp_dir("validity_no_intended");
  make_dataset(run_config(cfg))->save(dir);
  fs::remove(dir + "/intended.npy");
  auto from_folder = cfg;
  from_folder["data"]["dir"] = dir;
  const auto run2 = gcq::test::temp_dir("validity_joint2");
  EXPECT_NE(error_of([&] { train_world_model(from_folder, run2, false); }).find("no intended actions"), std::string::npos);
  fs::remove_all(dir);
  fs::remove_all(run2);
}
