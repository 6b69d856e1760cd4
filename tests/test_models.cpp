// Conformance of every registered world model (models/model.h): shapes, range, open-loop and
// causal prediction, determinism, and the checkpoint round trip through a run folder; and
// known answers of the evaluation with hand-built models whose figures are known in advance:
// a perfect model (PSNR at its 100 dB cap, every object right, no wall wrong) and a model that
// repeats the last context frame (exactly the repeat-last-frame row).
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <set>
#include <tuple>

#include "gcq/core/checkpoint.h"
#include "gcq/core/io.h"
#include "gcq/eval/evaluate.h"
#include "gcq/models/model.h"
#include "gcq/models/two_stage.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/quantizers/vq.h"
#include "gcq/train/train.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
namespace fs = std::filesystem;

namespace {

RunConfig small_config(const std::string& kind = "gcq") {
  Json cfg = schema().defaults();
  Json over = {{"cann", {{"n", 4}}},
               {"data", {{"cells", 3}, {"image", 16}, {"mazes", 2}, {"episodes_per_maze", 2}, {"steps", 10}}},
               {"model", {{"kind", kind}, {"static_modules", 2}, {"moving_modules", 2}, {"width", 16}, {"depth", 1}, {"heads", 2}}},
               {"eval", {{"context", 3}, {"horizon", 5}, {"episodes", 6}, {"batch", 4}}}};
  schema().merge(cfg, over, "test");
  return run_config(cfg);
}

// A hand-built model: "perfect" draws the truth (the episodes evaluate_set draws, taken in the
// order it asks for them; the context must match them), "repeat" repeats the last context frame.
// With `judges`, it also predicts from intended actions (the truth again, checking that it is
// given the episodes' intended actions).
class HandBuilt : public WorldModel {
 public:
  HandBuilt(std::string kind, Episodes episodes, bool judges = false)
      : kind_(std::move(kind)), episodes_(std::move(episodes)), judges_(judges) {}
  std::string name() const override { return kind_; }
  std::string label() const override { return kind_; }
  torch::Tensor reconstruct(const torch::Tensor& frames, const torch::Tensor&) override { return frames.clone(); }
  torch::Tensor predict(const torch::Tensor& context, const torch::Tensor&, const torch::Tensor& future) override {
    const int64_t b = context.size(0), L = context.size(1), H = future.size(1);
    if (kind_ == "repeat") return context.narrow(1, L - 1, 1).expand({b, H, -1, -1, -1}).contiguous();
    auto truth = to_chw(episodes_.frames.narrow(0, cursor_, b));  // (b, L + H, C, h, w)
    EXPECT_TRUE(torch::equal(truth.narrow(1, 0, L), context)) << "episodes asked out of order";
    cursor_ += b;
    return truth.narrow(1, L, H);
  }
  bool judges_moves() override { return judges_; }
  torch::Tensor predict_intended(const torch::Tensor& context, const torch::Tensor& context_actions,
                                 const torch::Tensor& future) override {
    const int64_t b = context.size(0), L = context.size(1), H = future.size(1);
    auto truth = to_chw(episodes_.frames.narrow(0, intended_cursor_, b));
    const auto chosen = episodes_.intended.narrow(0, intended_cursor_, b);
    EXPECT_TRUE(torch::equal(truth.narrow(1, 0, L), context)) << "episodes asked out of order";
    EXPECT_TRUE(torch::equal(chosen.narrow(1, 0, L - 1), context_actions)) << "not the intended actions";
    EXPECT_TRUE(torch::equal(chosen.narrow(1, L - 1, H), future)) << "not the intended actions";
    intended_cursor_ += b;
    return truth.narrow(1, L, H);
  }
  double bits_per_clip(int64_t frames) override { return 8.0 * frames; }
  torch::nn::Module& module() override { return module_; }

 private:
  std::string kind_;
  Episodes episodes_;
  bool judges_ = false;
  int64_t cursor_ = 0, intended_cursor_ = 0;
  torch::nn::Module module_;
};

// A tiny two-stage run: `steps` in all, the first `tokenizer_steps` for the tokenizer.
Json two_stage_config(const std::string& kind, int64_t steps, int64_t tokenizer_steps, int64_t checkpoint_every) {
  Json cfg = small_config(kind).json;
  schema().merge(cfg,
                 {{"train", {{"steps", steps}, {"batch", 2}, {"clip", 4}, {"log_every", 2}, {"warmup", 1},
                             {"checkpoint_every", checkpoint_every}}},
                  {"baseline", {{"tokenizer_steps", tokenizer_steps}, {"width", 16}, {"heads", 2}, {"depth", 1}, {"channels", 8}}},
                  {"vq", {{"codes", 32}}}},
                 "test");
  return cfg;
}

}  // namespace

TEST(Models, EveryRegisteredWorldModelConforms) {
  ASSERT_FALSE(world_model_registry().empty());
  std::set<std::string> names;
  for (const auto& info : world_model_registry()) {
    SCOPED_TRACE(info.name);
    EXPECT_TRUE(names.insert(info.name).second) << "duplicate name";
    EXPECT_FALSE(info.help.empty());
    const auto rc = small_config(info.name);
    torch::manual_seed(0);
    auto model = make_world_model(rc);
    EXPECT_EQ(model->name(), info.name);
    EXPECT_FALSE(model->module().parameters().empty());
    model->module().eval();
    torch::NoGradGuard no_grad;
    const auto data = make_dataset(rc)->heldout(false, 9, 3);
    const int64_t B = 3, L = 3, H = 6, S = rc.data.image;
    auto frames = to_chw(data.frames);  // (3, 9, 3, S, S)
    auto actions = data.actions;       // (3, 8)
    auto ctx = frames.narrow(1, 0, L), ctx_a = actions.narrow(1, 0, L - 1), fut = actions.narrow(1, L - 1, H);
    const auto rec = model->reconstruct(ctx, ctx_a);
    EXPECT_EQ(rec.sizes(), torch::IntArrayRef({B, L, 3, S, S}));
    const auto pred = model->predict(ctx, ctx_a, fut);
    EXPECT_EQ(pred.sizes(), torch::IntArrayRef({B, H, 3, S, S}));
    for (const auto& x : {rec, pred}) {
      EXPECT_GE(x.min().item<double>(), 0.0);
      EXPECT_LE(x.max().item<double>(), 1.0);
      EXPECT_FALSE(torch::isnan(x).any().item<bool>());
    }
    EXPECT_TRUE(torch::equal(model->predict(ctx, ctx_a, fut), pred)) << "deterministic in eval mode";
    // Open loop and causal: frame h depends on the first h future actions only, and on no
    // frame beyond the context (the interface gives it none).
    for (int64_t k : {1, 3}) {
      auto other = fut.clone();
      other.narrow(1, k, H - k).copy_((fut.narrow(1, k, H - k) + 1).remainder(5));
      const auto changed = model->predict(ctx, ctx_a, other);
      EXPECT_TRUE(torch::equal(changed.narrow(1, 0, k), pred.narrow(1, 0, k))) << "actions after step " << k;
    }
    // One episode alone predicts what it predicts in the batch.
    EXPECT_TRUE(torch::allclose(model->predict(ctx.narrow(0, 1, 1), ctx_a.narrow(0, 1, 1), fut.narrow(0, 1, 1)),
                                pred.narrow(0, 1, 1), 1e-5, 1e-5));
    // A run folder's checkpoint loads back into the same model.
    const auto run = gcq::test::temp_dir("models_" + info.name);
    save_checkpoint(run + "/checkpoint.pt", model->module(), nullptr, {0, rc.json, Json::object()});
    Json cfg;
    auto loaded = load_model(run, &cfg);
    EXPECT_EQ(loaded->name(), info.name);
    EXPECT_EQ(cfg["model"]["kind"], info.name);
    EXPECT_TRUE(torch::equal(loaded->predict(ctx, ctx_a, fut), pred));
    fs::remove_all(run);
  }
  // The option's choices are the registry's names.
  const auto* opt = schema().find("model.kind");
  ASSERT_NE(opt, nullptr);
  for (const auto& n : world_model_names()) EXPECT_EQ(opt->check(n), "") << n;
  EXPECT_NE(opt->check("no-such-model"), "");
}

TEST(Evaluation, KnownAnswersOfAPerfectAndARepeatingModel) {
  const auto rc = small_config();
  const auto ds = make_dataset(rc);
  const int64_t L = rc.eval.context, H = rc.eval.horizon;
  for (bool unseen : {false, true}) {
    SCOPED_TRACE(unseen ? "unseen" : "held-out");
    const auto episodes = ds->heldout(unseen, L + H, rc.eval.episodes);  // what evaluate_set draws
    HandBuilt perfect("perfect", episodes), repeat("repeat", episodes);
    const auto p = evaluate_set(perfect, rc.eval, *ds, unseen);
    const auto r = evaluate_set(repeat, rc.eval, *ds, unseen);
    EXPECT_EQ(p["episodes"].get<int64_t>(), rc.eval.episodes);
    EXPECT_DOUBLE_EQ(p["psnr_r"].get<double>(), 100.0);  // the cap: identical frames
    EXPECT_NEAR(p["ssim_r"].get<double>(), 1.0, 1e-9);
    for (int64_t h = 0; h < H; ++h) {
      EXPECT_DOUBLE_EQ(p["psnr_p"][h].get<double>(), 100.0) << "step " << h + 1;
      EXPECT_NEAR(p["ssim_p"][h].get<double>(), 1.0, 1e-9) << "step " << h + 1;
      for (const auto& name : ds->frame_metrics())
        EXPECT_DOUBLE_EQ(p[name + "_p"][h].get<double>(), is_error_metric(name) ? 0.0 : 1.0) << name << " step " << h + 1;
    }
    for (const auto& name : ds->frame_metrics())
      EXPECT_DOUBLE_EQ(p[name + "_r"].get<double>(), is_error_metric(name) ? 0.0 : 1.0) << name;
    // The repeating model's prediction row is the repeat-last-frame row, figure for figure;
    // the repeat-last-frame row does not depend on the model.
    for (const auto& [key, row] : r["repeat_last"].items()) {
      EXPECT_EQ(r[key], row) << key;
      EXPECT_EQ(p["repeat_last"][key], row) << key;
    }
    // The agent moves in some episode, so repeating the last frame loses it somewhere.
    double lost = 0;
    for (const auto& v : r["agent_accuracy_p"]) lost += 1.0 - v.get<double>();
    EXPECT_GT(lost, 0.0);
    // Models without GCQ codes have no map section.
    EXPECT_FALSE(p.contains("map"));
    EXPECT_FALSE(p.contains("codes_used"));
    // Models that do not judge moves have no intended row; one that does gets it beside the
    // effective one (perfect again here: PSNR at its cap, every object right at every step).
    EXPECT_FALSE(p.contains("intended"));
    HandBuilt judging("perfect", episodes, /*judges=*/true);
    const auto j = evaluate_set(judging, rc.eval, *ds, unseen);
    ASSERT_TRUE(j.contains("intended"));
    for (int64_t h = 0; h < H; ++h) {
      EXPECT_DOUBLE_EQ(j["intended"]["psnr_p"][h].get<double>(), 100.0) << "step " << h + 1;
      for (const auto& name : ds->frame_metrics())
        EXPECT_DOUBLE_EQ(j["intended"][name + "_p"][h].get<double>(), is_error_metric(name) ? 0.0 : 1.0) << name;
    }
    EXPECT_DOUBLE_EQ(j["at_1"]["intended_agent_accuracy_p"].get<double>(), 1.0);
  }
  // A GCQ model does.
  torch::manual_seed(0);
  auto gcq = make_world_model(rc);
  gcq->module().eval();
  const auto g = evaluate_set(*gcq, rc.eval, *ds, false);
  ASSERT_TRUE(g.contains("map"));
  EXPECT_GE(g["codes_used"].get<int64_t>(), 1);
  RunConfig bad = rc;
  bad.model.kind = "none";
  EXPECT_NE(error_of([&] { make_world_model(bad); }).find("model.kind must be one of 'gcq', 'vq-unet', 'vq-transformer', 'lapo', got 'none'"), std::string::npos);
}

// The two-stage baselines train through train_world_model: the tokenizer first, then the
// dynamics on its frozen codes (the tokenizer no longer changes), with checkpoints that
// resume to the same run, and they evaluate through the interface.
TEST(TwoStage, TrainsInTwoStagesResumesAndEvaluates) {
  for (const std::string kind : {"vq-unet", "vq-transformer"}) {
    SCOPED_TRACE(kind);
    Json cfg = two_stage_config(kind, 8, 4, 3);
    const auto run = gcq::test::temp_dir("two_stage_" + kind), cut = run + "_cut";
    train_world_model(cfg, run, false, 4);  // stage one only
    auto after_one = load_model(run);
    train_world_model(cfg, run, true);
    std::vector<Json> lines;
    std::ifstream in(run + "/metrics.jsonl");
    for (std::string l; std::getline(in, l);) lines.push_back(Json::parse(l));
    ASSERT_EQ(lines.size(), 4u);
    EXPECT_EQ(lines[0]["stage"], "tokenizer");
    EXPECT_TRUE(lines[0].contains("codes_used"));
    EXPECT_EQ(lines[3]["stage"], "dynamics");
    // Interrupted after step 5 (in stage two) and resumed: the same final weights.
    train_world_model(cfg, cut, false, 5);
    train_world_model(cfg, cut, true);
    auto a = load_model(run), b = load_model(cut);
    for (const auto& p : a->module().named_parameters())
      EXPECT_TRUE(torch::equal(p.value(), b->module().named_parameters()[p.key()])) << p.key();
    EXPECT_EQ(a->name(), kind);
    // Stage two leaves the tokenizer exactly as stage one did; the dynamics model moved.
    bool dynamics_moved = false;
    for (const auto& p : a->module().named_parameters()) {
      const bool same = torch::equal(p.value(), after_one->module().named_parameters()[p.key()]);
      if (p.key().rfind("tokenizer.", 0) == 0) EXPECT_TRUE(same) << p.key();
      else dynamics_moved = dynamics_moved || !same;
    }
    EXPECT_TRUE(dynamics_moved);
    const auto ds = make_dataset(run_config(cfg));
    auto eval = run_config(cfg).eval;
    const auto m = evaluate_set(*a, eval, *ds, true);
    EXPECT_EQ(m["psnr_p"].size(), static_cast<size_t>(eval.horizon));
    EXPECT_FALSE(m.contains("map"));
    fs::remove_all(run);
    fs::remove_all(cut);
  }
}

TEST(TwoStage, ReusesATokenizerLearnsFromIntendedActionsAndRefusesMismatchedStages) {
  const auto rc = small_config("vq-unet");
  Json cfg = two_stage_config("vq-unet", 4, 2, 4);
  const auto src = gcq::test::temp_dir("reuse_src"), dst = gcq::test::temp_dir("reuse_dst");
  fs::remove_all(dst);
  train_world_model(cfg, src, false);
  // A Transformer on the UNet run's tokenizer, trained on the intended actions: no tokenizer
  // stage, the tokenizer exactly the source's, and it predicts from intended actions.
  Json t = cfg;
  schema().merge(t, {{"model", {{"kind", "vq-transformer"}}}, {"baseline", {{"tokenizer", src}, {"actions", "intended"}}}}, "test");
  train_world_model(t, dst, false);
  for (const auto& line : MetricsLog(dst + "/metrics.jsonl").read()) EXPECT_EQ(line["stage"], "dynamics");
  auto from = load_model(src), reused = load_model(dst);
  for (const auto& p : from->module().named_parameters())
    if (p.key().rfind("tokenizer.", 0) == 0) {
      EXPECT_TRUE(torch::equal(p.value(), reused->module().named_parameters()[p.key()])) << p.key();
    }
  for (const auto& b : from->module().named_buffers())
    if (b.key().rfind("tokenizer.", 0) == 0) {
      EXPECT_TRUE(torch::equal(b.value(), reused->module().named_buffers()[b.key()])) << b.key();
    }
  EXPECT_FALSE(from->judges_moves());
  EXPECT_TRUE(reused->judges_moves());
  const auto ds = make_dataset(run_config(t));
  const auto m = evaluate_set(*reused, run_config(t).eval, *ds, false);
  ASSERT_TRUE(m.contains("intended"));
  EXPECT_EQ(m["intended"]["psnr_p"].size(), 5u);
  const auto data = ds->heldout(false, 9, 2);
  auto ctx = to_chw(data.frames).narrow(1, 0, 3);
  EXPECT_NE(error_of([&] { from->predict_intended(ctx, data.intended.narrow(1, 0, 2), data.intended.narrow(1, 2, 4)); })
                .find("trained on the effective actions"),
            std::string::npos);

  // Stage two on another tokenizer, or on a run that has none: errors that say which.
  auto refused = [&](const Json& over, const std::string& expect) {
    Json c = t;
    schema().merge(c, over, "test");
    fs::remove_all(dst);
    const auto e = error_of([&] { train_world_model(c, dst, false); });
    EXPECT_NE(e.find(expect), std::string::npos) << e;
  };
  refused({{"vq", {{"codes", 64}}}}, "vq.codes: 32 vs 64");  // a codebook of another size
  refused({{"model", {{"width", 24}}}}, "model.width");
  refused({{"baseline", {{"tokenizer", src + "_none"}}}}, "does not exist");
  Json g = rc.json;
  schema().merge(g, {{"model", {{"kind", "gcq"}}}, {"train", {{"steps", 1}, {"batch", 2}, {"clip", 4}, {"warmup", 1}}}}, "test");
  const auto gcq_run = gcq::test::temp_dir("reuse_gcq");
  train_world_model(g, gcq_run, false);
  refused({{"baseline", {{"tokenizer", gcq_run}}}}, "is a GCQ run");
  // Stage one cut short: its tokenizer is not done.
  const auto cut = gcq::test::temp_dir("reuse_cut");
  fs::remove_all(cut);
  train_world_model(cfg, cut, false, 1);
  refused({{"baseline", {{"tokenizer", cut}}}}, "its tokenizer stage is not done");
  // A checkpoint whose codebook has another size than the config's: the loader names the tensor.
  Json other = cfg;
  schema().merge(other, {{"vq", {{"codes", 64}}}}, "test");
  auto wrong = make_world_model(run_config(other));
  const auto e = error_of([&] { load_checkpoint(src + "/checkpoint.pt", wrong->module(), nullptr); });
  EXPECT_NE(e.find("is (32, "), std::string::npos) << e;
  EXPECT_NE(e.find("expects (64, "), std::string::npos) << e;
  EXPECT_NE(e.find("another config"), std::string::npos) << e;
  // Planning and inverse modeling read GCQ codes: a baseline is refused, saying so.
  for (const auto& e : {error_of([&] { evaluate_planning(src, src + "/plan", 1, {"greedy"}, PlanOptions{}); }),
                        error_of([&] { evaluate_inverse(src, src + "/inverse", 2); })})
    EXPECT_NE(e.find("a 'vq-unet' model has no GCQ codes"), std::string::npos) << e;
  for (const auto& d : {src, dst, gcq_run, cut}) fs::remove_all(d);
}

// The Transformer's outputs against the obvious reference: frame f's logits from the frames
// of its own window alone (the last `context` frames up to f), one call per frame. Within the
// window this checks the block-causal mask (later frames change nothing); beyond it, the
// windows of their own.
// The dynamics loss with baseline.change_weight w: per code, -log softmax of its next code,
// weighted w where the next code differs from the current one and 1 where it stays; the
// weighted mean, against a loop over the codes. w = 1 is plain cross-entropy.
TEST(TwoStage, TheDynamicsLossWeighsChangedCodes) {
  for (const std::string kind : {"vq-unet", "vq-transformer"}) {
    SCOPED_TRACE(kind);
    Json cfg = two_stage_config(kind, 8, 4, 3);
    schema().merge(cfg, {{"baseline", {{"change_weight", 5.0}}}}, "test");
    torch::manual_seed(2);
    TwoStageWorld world(kind, run_config(cfg));
    Json plain_cfg = cfg;
    plain_cfg["baseline"]["change_weight"] = 1.0;
    torch::manual_seed(2);
    TwoStageWorld plain(kind, run_config(plain_cfg));
    for (const auto& p : world.module().named_parameters())  // the same weights, the weight apart
      ASSERT_TRUE(torch::equal(p.value(), plain.module().named_parameters()[p.key()])) << p.key();
    const int64_t B = 2, T = 4, M = 16;  // 16 x 16 frames, model.patch 4: a code a patch
    // Codes of a clip whose frames repeat some codes (stays) and change others.
    auto codes = torch::randint(32, {B, 1, M}, torch::kInt64).repeat({1, T, 1});
    codes.select(2, 1).copy_(torch::randint(32, {B, T}, torch::kInt64));
    const auto actions = torch::randint(5, {B, T - 1}, torch::kInt64);
    torch::NoGradGuard no_grad;
    const double weighted = world.dynamics_loss(codes, actions).item<double>();
    const auto logits = world.dynamics().forward(codes.narrow(1, 0, T - 1), actions).log_softmax(-1);  // (B, T-1, M, K)
    double sum = 0, weights = 0, ce = 0;
    int64_t changed = 0;
    for (int64_t b = 0; b < B; ++b)
      for (int64_t t = 0; t + 1 < T; ++t)
        for (int64_t m = 0; m < M; ++m) {
          const int64_t next = codes[b][t + 1][m].item<int64_t>();
          const double w = next != codes[b][t][m].item<int64_t>() ? 5.0 : 1.0;
          const double nll = -logits[b][t][m][next].item<double>();
          sum += w * nll, weights += w, ce += nll;
          changed += w > 1;
        }
    EXPECT_GT(changed, 0);
    EXPECT_LT(changed, B * (T - 1) * M);
    EXPECT_NEAR(weighted, sum / weights, 1e-5 * std::abs(sum / weights));
    EXPECT_NEAR(plain.dynamics_loss(codes, actions).item<double>(), ce / (B * (T - 1) * M), 1e-5 * ce);
  }
}

// baseline.codes other than one a patch: any count for the Transformer, a square one for the
// UNet's grid (else an error naming the option).
TEST(TwoStage, CodeCountsOtherThanOneAPatch) {
  for (const std::string kind : {"vq-unet", "vq-transformer"}) {
    Json cfg = two_stage_config(kind, 8, 4, 3);
    schema().merge(cfg, {{"baseline", {{"codes", 10}}}}, "test");
    if (kind == "vq-transformer") {
      EXPECT_NO_THROW(TwoStageWorld(kind, run_config(cfg)));
      continue;
    }
    EXPECT_NE(error_of([&] { TwoStageWorld(kind, run_config(cfg)); })
                  .find("baseline.codes = 10 codes a frame, not one a patch, must make a square grid"),
              std::string::npos);
    cfg["baseline"]["codes"] = 9;
    EXPECT_NO_THROW(TwoStageWorld(kind, run_config(cfg)));
  }
}

TEST(TwoStage, TransformerLogitsEqualOneWindowPerFrame) {
  for (const bool relative : {false, true}) {
    torch::manual_seed(3);
    const int64_t K = 11, M = 4, A = 5, C = 3, B = 2, T = 7;
    CodeTransformerImpl net(K, M, A, 16, 2, 2, C, 2, relative);
    net.eval();
    torch::NoGradGuard no_grad;
    const auto codes = torch::randint(K, {B, T, M}, torch::kInt64), actions = torch::randint(A, {B, T}, torch::kInt64);
    const auto all = net.forward(codes, actions);  // (B, T, M, K)
    ASSERT_EQ(all.sizes(), torch::IntArrayRef({B, T, M, K}));
    for (int64_t f = 0; f < T; ++f) {
      const int64_t first = std::max<int64_t>(0, f - C + 1), n = f - first + 1;
      const auto own = net.forward(codes.narrow(1, first, n), actions.narrow(1, first, n)).select(1, n - 1);
      EXPECT_TRUE(torch::allclose(all.select(1, f), own, 1e-5, 1e-5)) << "frame " << f << ", relative " << relative;
    }
  }
}

// A run saved before baseline.positions existed was trained with absolute positions: its
// saved config reads as absolute, so its checkpoint rebuilds the model it holds; a config
// that names the option, or has no baseline section, is left as it is.
TEST(TwoStage, RunsSavedBeforeBaselinePositionsLoadAsAbsolute) {
  Json old = {{"model", {{"kind", "vq-transformer"}}}, {"baseline", {{"width", 80}}}};
  earlier_defaults(old);
  EXPECT_EQ(old["baseline"]["positions"], "absolute");
  EXPECT_EQ(old["baseline"]["width"], 80);
  Json now = {{"baseline", {{"positions", "relative"}}}};
  earlier_defaults(now);
  EXPECT_EQ(now["baseline"]["positions"], "relative");
  Json gcq = {{"model", {{"kind", "gcq"}}}};
  earlier_defaults(gcq);
  EXPECT_FALSE(gcq.contains("baseline"));
  // The two read as different models: the relative one has one more tensor a block.
  for (const auto& [positions, extra] : {std::pair<std::string, int64_t>{"absolute", 0}, {"relative", 2}}) {
    Json cfg = two_stage_config("vq-transformer", 8, 4, 3);
    schema().merge(cfg, {{"baseline", {{"positions", positions}, {"depth", 2}}}}, "test");
    Json plain = two_stage_config("vq-transformer", 8, 4, 3);
    schema().merge(plain, {{"baseline", {{"positions", "absolute"}, {"depth", 2}}}}, "test");
    EXPECT_EQ(TwoStageWorld("vq-transformer", run_config(cfg)).module().named_parameters().size(),
              TwoStageWorld("vq-transformer", run_config(plain)).module().named_parameters().size() + extra)
        << positions;
  }
}

// The relative positions' index against the obvious one: for every query and key token, the
// grid offset of two code tokens (or which of them is the action token), and whether the key
// lies in an earlier frame. Equal offsets share an index; different ones do not.
TEST(TwoStage, RelativePositionIndexNamesEachOffsetOnce) {
  const int64_t rows = 2, cols = 3, M = rows * cols, S = M + 1, frames = 3, N = frames * S;
  const auto index = relative_position_index(rows, cols, frames);
  ASSERT_EQ(index.sizes(), torch::IntArrayRef({N, N}));
  const int64_t classes = 2 * ((2 * rows - 1) * (2 * cols - 1) + 3);
  std::map<std::tuple<int64_t, int64_t, int64_t, int64_t>, int64_t> seen;  // (kind, dy, dx, earlier) -> index
  for (int64_t i = 0; i < N; ++i)
    for (int64_t j = 0; j < N; ++j) {
      const int64_t si = i % S, sj = j % S, earlier = i / S > j / S ? 1 : 0;
      const int64_t kind = (si == M ? 1 : 0) + (sj == M ? 2 : 0);
      const int64_t dy = kind ? 0 : si / cols - sj / cols, dx = kind ? 0 : si % cols - sj % cols;
      const int64_t got = index[i][j].item<int64_t>();
      ASSERT_GE(got, 0);
      ASSERT_LT(got, classes);
      EXPECT_EQ(got % 2, earlier) << i << ", " << j;
      const auto key = std::make_tuple(kind, dy, dx, earlier);
      const auto it = seen.find(key);
      if (it == seen.end()) {
        for (const auto& [other, value] : seen) EXPECT_NE(value, got) << "two relative positions share index " << got;
        seen[key] = got;
      } else {
        EXPECT_EQ(it->second, got) << i << ", " << j;
      }
    }
  EXPECT_EQ(static_cast<int64_t>(seen.size()), classes);  // every class is used with 3 frames
}

// An untrained UNet predicts that nothing changes: each cell's most likely next code is its
// current one (its change starts at zero, and its logits are distances to the codes).
TEST(TwoStage, AnUntrainedUNetPredictsNoChange) {
  torch::manual_seed(5);
  VqOptions o;
  o.codes = 16;
  o.kmeans_init = false;
  auto vq = std::make_shared<VectorQuantizer>(6, o);
  LatentUNetImpl unet(vq, 3, 3, 5, 8, 4);
  torch::NoGradGuard no_grad;
  const auto codes = torch::randint(16, {2, 3, 9}, torch::kInt64), actions = torch::randint(5, {2, 3}, torch::kInt64);
  const auto logits = unet.forward(codes, actions);
  ASSERT_EQ(logits.sizes(), torch::IntArrayRef({2, 3, 9, 16}));
  EXPECT_TRUE(torch::equal(logits.argmax(-1), codes));
  // The logits' fast distances (matmul expansion) against the obvious ones: every cell's
  // latent minus every code, squared and summed, in units of the mean nearest-neighbour
  // distance^2, times the starting scale 4.
  const auto book = vq->decode(torch::arange(16, torch::kInt64));           // (16, 6)
  const auto pair = (book.unsqueeze(1) - book.unsqueeze(0)).pow(2).sum(-1);  // (16, 16)
  double unit = 0;
  for (int64_t k = 0; k < 16; ++k) {
    double best = std::numeric_limits<double>::infinity();
    for (int64_t j = 0; j < 16; ++j)
      if (j != k) best = std::min(best, pair[k][j].item<double>());
    unit += best / 16;
  }
  const auto direct = (vq->decode(codes).unsqueeze(-2) - book).pow(2).sum(-1);  // (2, 3, 9, 16)
  EXPECT_TRUE(torch::allclose(logits, -4.0 * direct / unit, 1e-4, 1e-4));
  // A non-square code grid (frames wider than high: 2 x 5 patches, odd columns through the
  // stride-2 bottleneck) keeps its cells in row-major order.
  LatentUNetImpl wide(vq, 2, 5, 5, 8, 4);
  const auto grid_codes = torch::randint(16, {2, 3, 10}, torch::kInt64);
  const auto wide_logits = wide.forward(grid_codes, actions);
  ASSERT_EQ(wide_logits.sizes(), torch::IntArrayRef({2, 3, 10, 16}));
  EXPECT_TRUE(torch::equal(wide_logits.argmax(-1), grid_codes));
  const auto e = gcq::test::error_of([&] { wide.forward(codes, actions); });
  EXPECT_NE(e.find("expected codes (B, t, 10)"), std::string::npos) << e;
}

namespace {

// Leaves the process on the CPU whatever the test did.
struct OnDevice {
  explicit OnDevice(const std::string& name) { setup_device(name); }
  ~OnDevice() { setup_device("cpu"); }
};

}  // namespace

// --device: the choice is checked when it is made, CUDA included, in one line naming the flag
// or variable; a run asked for a GPU that is not there writes nothing.
TEST(Device, TheChoiceIsCheckedAtRunTime) {
  EXPECT_TRUE(parse_device("cpu", "--device").is_cpu());
  EXPECT_EQ(error_of([] { parse_device("tpu", "--device"); }), "[--device] expected cpu, cuda or cuda:N, got 'tpu'");
  EXPECT_EQ(error_of([] { parse_device("cuda:x", "GCQ_DEVICE"); }),
            "[GCQ_DEVICE] expected cuda:N with N a device number, got 'cuda:x'");
  EXPECT_TRUE(setup_device("").is_cpu()) << "the default";
  if (!cuda_usable()) {
    const auto e = error_of([] { parse_device("cuda", "--device"); });
    EXPECT_EQ(e.rfind("[--device] cuda asked for, but this gcq runs on a LibTorch without CUDA", 0), 0u) << e;
    const auto run = gcq::test::temp_dir("device_cli") + "/run";
    const auto r = gcq::test::gcq_cli("train --run " + run + " --device cuda 2>&1");
    EXPECT_NE(r.code, 0);
    EXPECT_NE(r.out.find("[--device] cuda asked for"), std::string::npos) << r.out;
    EXPECT_FALSE(fs::exists(run)) << "nothing is written";
    const auto r2 = gcq::test::gcq_cli("eval --run " + run + " 2>&1", "GCQ_DEVICE=gpu");
    EXPECT_NE(r2.out.find("[GCQ_DEVICE] expected cpu, cuda or cuda:N, got 'gpu'"), std::string::npos) << r2.out;
  } else {
    EXPECT_TRUE(parse_device("cuda", "--device").is_cuda());
    EXPECT_NE(error_of([] { parse_device("cuda:999", "--device"); }).find("CUDA device(s) are visible"), std::string::npos);
  }
}

// The GPU half (scripts/gpu.sh runs it on a GPU machine; skipped without one): every world
// model gives on the GPU what it gives on the CPU, to callers on either side, and a GCQ
// training step's loss and gradients agree.
TEST(Device, EveryWorldModelGivesOnTheGpuWhatItGivesOnTheCpu) {
  if (!cuda_usable()) GTEST_SKIP() << "no CUDA device (a CPU LibTorch, or no GPU visible)";
  const torch::Device gpu(torch::kCUDA, 0);
  at::globalContext().setAllowTF32CuDNN(false);  // float32 convolutions, as on the CPU
  // Codes are argmaxes: a near-tie may fall the other way on the other device, so a
  // prediction may differ in a few pixels of one code.
  auto nearly = [](const torch::Tensor& a, const torch::Tensor& b) {
    return ((a - b).abs() > 1e-3).to(torch::kFloat64).mean().item<double>() < 0.01;
  };
  for (const auto& info : world_model_registry()) {
    SCOPED_TRACE(info.name);
    const auto rc = small_config(info.name);
    torch::manual_seed(0);
    auto cpu_model = make_world_model(rc);
    torch::manual_seed(0);
    auto gpu_model = make_world_model(rc);
    gpu_model->module().to(gpu);
    EXPECT_EQ(gpu_model->device(), gpu);
    cpu_model->module().eval();
    gpu_model->module().eval();
    torch::NoGradGuard no_grad;
    const auto data = make_dataset(rc)->heldout(false, 9, 3);
    auto frames = to_chw(data.frames);
    const int64_t L = 3, H = 6;
    auto ctx = frames.narrow(1, 0, L), ctx_a = data.actions.narrow(1, 0, L - 1), fut = data.actions.narrow(1, L - 1, H);
    const auto want_rec = cpu_model->reconstruct(ctx, ctx_a), want_pred = cpu_model->predict(ctx, ctx_a, fut);
    const auto rec = gpu_model->reconstruct(ctx, ctx_a), pred = gpu_model->predict(ctx, ctx_a, fut);
    EXPECT_TRUE(rec.device().is_cpu() && pred.device().is_cpu()) << "a CPU caller gets CPU tensors";
    EXPECT_TRUE(nearly(rec, want_rec)) << (rec - want_rec).abs().max().item<double>();
    EXPECT_TRUE(nearly(pred, want_pred)) << (pred - want_pred).abs().max().item<double>();
    const auto on_gpu = gpu_model->predict(ctx.to(gpu), ctx_a.to(gpu), fut.to(gpu));
    EXPECT_TRUE(on_gpu.is_cuda()) << "a GPU caller gets GPU tensors";
    EXPECT_TRUE(nearly(on_gpu.cpu(), want_pred));
  }
  // A GCQ training step, with the loss the trainer uses.
  const auto cfg = gcq::test::tiny_maze_config();
  const auto rc = run_config(cfg);
  torch::manual_seed(0);
  auto a = build_world_model(rc);
  torch::manual_seed(0);
  auto b = build_world_model(rc);
  b->to(gpu);
  const auto data = make_dataset(rc)->training();
  const auto x = to_chw(data.frames.narrow(0, 0, 2).narrow(1, 0, 4)), act = data.actions.narrow(0, 0, 2).narrow(1, 0, 3);
  const auto moving = torch::tensor(a->quantizer().action_map().moving_modules(), torch::kInt64);
  a->train();
  b->train();
  const auto la = gcq_loss(a, x, a->forward(x, act), rc.train, moving).loss;
  const auto lb = gcq_loss(b, x.to(gpu), b->forward(x.to(gpu), act), rc.train, moving).loss;
  la.backward();
  lb.backward();
  EXPECT_NEAR(lb.item<double>(), la.item<double>(), 1e-4 * std::abs(la.item<double>()) + 1e-6);
  const auto pa = a->named_parameters(), pb = b->named_parameters();
  for (const auto& p : pa) {
    const auto* q = pb.find(p.key());
    ASSERT_NE(q, nullptr);
    if (!p.value().grad().defined()) continue;
    EXPECT_TRUE(torch::allclose(q->grad().cpu(), p.value().grad(), 1e-3, 1e-4)) << p.key();
  }
}

// Trained on the GPU (gcq train --device cuda), resumed and evaluated on the CPU: checkpoints
// hold CPU tensors, the optimizer's state follows the parameters (skipped without a GPU).
TEST(Device, ARunTrainedOnTheGpuResumesAndEvaluatesOnTheCpu) {
  if (!cuda_usable()) GTEST_SKIP() << "no CUDA device (a CPU LibTorch, or no GPU visible)";
  for (const std::string kind : {"gcq", "vq-transformer"}) {
    SCOPED_TRACE(kind);
    Json cfg = kind == "gcq" ? gcq::test::tiny_maze_config() : two_stage_config(kind, 6, 3, 2);
    const auto run = gcq::test::temp_dir("device_run_" + kind) + "/run";
    {
      OnDevice on("cuda");
      EXPECT_EQ(train_world_model(cfg, run, false, 3).step, 3);
    }
    EXPECT_EQ(train_world_model(cfg, run, true).step, 6) << "resumed on the CPU";
    {
      OnDevice on("cuda");
      const Json no_fd = {{"eval", {{"fd", false}}}};
      const auto m = evaluate_world_model(run, run + "/eval_gpu", no_fd);
      const auto c = [&] {
        OnDevice cpu("cpu");
        return evaluate_world_model(run, run + "/eval_cpu", no_fd);
      }();
      EXPECT_NEAR(m[kHeldoutSet]["psnr_r"].get<double>(), c[kHeldoutSet]["psnr_r"].get<double>(), 0.05);
    }
  }
}
