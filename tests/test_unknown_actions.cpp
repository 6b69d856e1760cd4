// Actions the data does not name: the Viterbi search against every action sequence, inference
// from exact bump clips, the relabelling against every permutation, and training a model
// without actions from the command's options.
#include <gtest/gtest.h>

#include <algorithm>
#include <numeric>

#include "gcq/cann/codebook.h"
#include "gcq/core/io.h"
#include "gcq/data/episodes.h"
#include "gcq/eval/evaluate.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/lapo.h"
#include "gcq/models/validity.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/models/world_model.h"
#include "gcq/quantizers/gcq.h"
#include "gcq/train/train.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

namespace {

Codebook small_codebook(int64_t n) {
  CodebookConfig c;
  c.cann.n = n;
  return Codebook(c);
}

// M modules, the first S static, the others split over G groups; the product table.
ActionMap group_map(int64_t M, int64_t G, int64_t S) {
  return action_map_from_json({{"groups", G}, {"layout", "blocks"}, {"static", S}}, M);
}

// The objective the search maximises: sum_t sum_m c[t, m, base_m + D_t] over the moving modules.
double objective(const Codebook& cb, const ActionMap& map, const torch::Tensor& c, const torch::Tensor& base,
                 const std::vector<int64_t>& actions) {
  auto shifts = map.cumulative_shifts(torch::tensor(actions, torch::kInt64).view({1, -1}), cb.side())[0];  // (T, M, 2)
  double s = 0;
  for (int64_t t = 0; t < c.size(0); ++t)
    for (int64_t m : map.moving_modules())
      s += c[t][m][cb.shifted(base[m].item<int64_t>(), shifts[t][m][0].item<int64_t>(), shifts[t][m][1].item<int64_t>())]
               .item<double>();
  return s;
}

}  // namespace

TEST(UnknownActions, ViterbiFindsTheBestOfEveryActionSequence) {
  torch::manual_seed(3);
  for (int64_t G : {1, 2}) {
    const auto cb = small_codebook(4);
    const auto map = group_map(1 + 2 * G, G, 1);
    const int64_t B = 3, T = G == 1 ? 5 : 3, A = map.num_actions(), M = map.num_modules();  // 625 sequences each
    auto scores = torch::randn({B, T, M, cb.size()});
    auto base = torch::randint(cb.size(), {B, M}, torch::kInt64);
    const auto found = best_actions(cb, map, scores, base);
    ASSERT_EQ(found.sizes(), (std::vector<int64_t>{B, T - 1}));
    for (int64_t b = 0; b < B; ++b) {
      // Every one of the A^(T-1) sequences, written out.
      double best = -1e30;
      std::vector<int64_t> seq(T - 1, 0), arg;
      for (int64_t code = 0; code < static_cast<int64_t>(std::pow(A, T - 1)); ++code) {
        for (int64_t t = 0, x = code; t < T - 1; ++t, x /= A) seq[t] = x % A;
        const double s = objective(cb, map, scores[b], base[b], seq);
        if (s > best + 1e-9) best = s, arg = seq;
      }
      std::vector<int64_t> got(found[b].data_ptr<int64_t>(), found[b].data_ptr<int64_t>() + T - 1);
      EXPECT_NEAR(objective(cb, map, scores[b], base[b], got), best, 1e-4) << "G = " << G << ", clip " << b;
      EXPECT_EQ(got, arg) << "G = " << G << ", clip " << b;  // random scores: one best sequence
    }
  }
}

TEST(UnknownActions, InfersTheActionsOfBumpClips) {
  // Latents that are the bumps of a trajectory, with noise: the inferred actions are the true
  // ones, with the full search and with a beam of one state (greedy).
  torch::manual_seed(5);
  const auto cb = small_codebook(8);
  for (int64_t G : {1, 2}) {
    const auto map = group_map(2 + 2 * G, G, 2);
    const int64_t B = 6, T = 7, M = map.num_modules();
    auto actions = torch::randint(map.num_actions(), {B, T - 1}, torch::kInt64);
    auto base = torch::randint(cb.size(), {B, M}, torch::kInt64);
    auto codes = trajectory_indices(cb, base, map.cumulative_shifts(actions, cb.side()));
    auto latents = cb.codes().index_select(0, codes.reshape({-1})).view({B, T, M, cb.dim()});
    latents = latents + 0.05 * torch::randn_like(latents);
    EXPECT_TRUE(torch::equal(infer_actions(cb, map, latents), actions)) << "G = " << G;
    EXPECT_TRUE(torch::equal(infer_actions(cb, map, latents, 0, 2, 1), actions)) << "G = " << G << ", beam 1";
    // Centred scores, on clips where some module moves at every step (a clip where nothing
    // moves has no centred signal).
    auto moving = torch::randint(1, map.num_actions(), {B, T - 1}, torch::kInt64);
    auto mcodes = trajectory_indices(cb, base, map.cumulative_shifts(moving, cb.side()));
    auto mlat = cb.codes().index_select(0, mcodes.reshape({-1})).view({B, T, M, cb.dim()});
    EXPECT_TRUE(torch::equal(infer_actions(cb, map, mlat + 0.05 * torch::randn_like(mlat), 1.0), moving)) << "G = " << G << ", centred";
  }
  // A clip of one frame has no actions; bad latents are named.
  const auto map = group_map(3, 1, 1);
  EXPECT_EQ(infer_actions(cb, map, torch::zeros({2, 1, 3, cb.dim()})).sizes(), (std::vector<int64_t>{2, 0}));
  auto nan = torch::zeros({1, 3, 3, cb.dim()});
  nan[0][1][2][0] = std::nanf("");
  EXPECT_NE(error_of([&] { infer_actions(cb, map, nan); }).find("NaN"), std::string::npos);
  EXPECT_NE(error_of([&] { infer_actions(cb, map, torch::zeros({1, 3, 2, cb.dim()})); }).find("latents must be"),
            std::string::npos);
  EXPECT_NE(error_of([&] { infer_actions(cb, map, torch::zeros({1, 3, 3, cb.dim()}), 1.5); }).find("centre must be in [0, 1]"),
            std::string::npos);
}

TEST(UnknownActions, RelabellingIsTheBestOfEveryPermutation) {
  torch::manual_seed(7);
  for (int trial = 0; trial < 20; ++trial) {
    const int64_t A = 5;
    auto truth = torch::randint(A, {200}, torch::kInt64);
    // Inferred: a permutation of the truth, with a third of the ids replaced at random.
    auto perm = torch::randperm(A, torch::kInt64);
    auto inferred = torch::where(torch::rand({200}) < 0.33, torch::randint(A, {200}, torch::kInt64), perm.index({truth}));
    const auto r = best_relabelling(truth, inferred, A);
    std::vector<int64_t> p(A);
    std::iota(p.begin(), p.end(), 0);
    double best = 0;
    do {
      const auto mapped = torch::tensor(p, torch::kInt64).index({truth});
      best = std::max(best, mapped.eq(inferred).to(torch::kFloat64).mean().item<double>());
    } while (std::next_permutation(p.begin(), p.end()));
    EXPECT_NEAR(r.accuracy, best, 1e-12) << "trial " << trial;
    const auto mapped = torch::tensor(r.map, torch::kInt64).index({truth});
    EXPECT_NEAR(mapped.eq(inferred).to(torch::kFloat64).mean().item<double>(), r.accuracy, 1e-12);
    auto sorted = r.map;
    std::sort(sorted.begin(), sorted.end());
    EXPECT_EQ(sorted, (std::vector<int64_t>{0, 1, 2, 3, 4})) << "one-to-one";
    EXPECT_EQ(r.confusion.sum().item<int64_t>(), 200);
  }
  const auto exact = best_relabelling(torch::tensor({0, 1, 2, 2}), torch::tensor({2, 0, 1, 1}), 3);
  EXPECT_EQ(exact.map, (std::vector<int64_t>{2, 0, 1}));
  EXPECT_EQ(exact.accuracy, 1.0);
  EXPECT_NE(error_of([] { best_relabelling(torch::tensor({0, 3}), torch::tensor({0, 1}), 3); }).find("ids must be in [0, 3)"),
            std::string::npos);
}

TEST(UnknownActions, TrainsWithoutActionsAndRefusesWhatNeedsThem) {
  const auto run = test::temp_dir("unknown-actions");
  const auto cfg = test::tiny_maze_config({{"data", {{"actions", "none"}}}});
  train_world_model(cfg, run + "/a", false);
  const auto rows = MetricsLog(run + "/a/metrics.jsonl").read();
  ASSERT_EQ(rows.size(), 6u);
  for (const auto& r : rows) {
    ASSERT_TRUE(r.contains("inferred_actions"));
    EXPECT_GE(r["inferred_actions"].get<double>(), 0.0);
    EXPECT_LE(r["inferred_actions"].get<double>(), 1.0);
  }
  // The model predicts from context frames alone (their actions inferred).
  auto model = load_world_model(run + "/a");
  auto frames = torch::rand({2, 3, 3, 16, 16});
  auto future = torch::zeros({2, 4}, torch::kInt64);
  EXPECT_EQ(model->predict(frames, torch::Tensor(), future).sizes(), (std::vector<int64_t>{2, 4, 3, 16, 16}));

  // What reads the world's own action ids refuses such a run by name.
  EXPECT_NE(error_of([&] { evaluate_planning(run + "/a", run + "/plan", 2, {"greedy"}, PlanOptions{"", 10}); })
                .find("trained without actions"),
            std::string::npos);
  EXPECT_NE(error_of([&] { evaluate_inverse(run + "/a", run + "/inverse", 2); }).find("trained without actions"),
            std::string::npos);
  EXPECT_NE(error_of([&] { fit_validity(run + "/a", ValidityOptions{}); }).find("trained without actions"), std::string::npos);

  auto refused = [&](const Json& extra) {
    auto c = test::tiny_maze_config({{"data", {{"actions", "none"}}}});
    schema().merge(c, extra, "test");
    const auto dir = run + "/refused";
    std::filesystem::remove_all(dir);
    return error_of([&] { train_world_model(c, dir, false); });
  };
  const auto joint = refused({{"validity", {{"joint", true}}}, {"model", {{"static_modules", 4}}}});
  EXPECT_NE(joint.find("data.actions none with validity.joint"), std::string::npos) << joint;
  EXPECT_NE(refused({{"train", {{"action_noise", 0.1}}}}).find("data.actions none with train.action_noise"),
            std::string::npos);
  EXPECT_NE(refused({{"train", {{"clip_span", 6}}}}).find("consecutive clips"), std::string::npos);
  EXPECT_NE(refused({{"model", {{"kind", "vq-unet"}}}}).find("and the LAPO-style baseline (model.kind lapo) infer them"), std::string::npos);
  EXPECT_NE(error_of([] { test::tiny_maze_config({{"data", {{"actions", "some"}}}}); }).find("data.actions"),
            std::string::npos);
}

TEST(UnknownActions, AFolderWithoutActionsTrainsAndEvaluates) {
  // The tiny maze's episodes as an episode folder, without actions.npy (nor intended.npy).
  const auto run = test::temp_dir("unknown-actions-folder");
  const auto maze = make_dataset(run_config(test::tiny_maze_config({{"data", {{"episodes_per_maze", 4}}}})));
  EpisodeFolder f;
  f.name = "maze";
  f.actions = maze->action_names();
  f.moves = maze->action_moves();
  f.episodes = maze->training();
  f.episodes.actions = torch::Tensor();
  f.episodes.intended = torch::Tensor();
  f.episodes.state = torch::zeros({f.episodes.episodes(), f.episodes.steps(), 0}, torch::kInt64);
  f.worlds = torch::arange(f.episodes.episodes(), torch::kInt64).div(4, "floor");  // 2 worlds of 4 episodes: one unseen
  save_episode_folder(run + "/data", f);
  ASSERT_FALSE(std::filesystem::exists(run + "/data/actions.npy"));
  const Json data = {{"name", "episodes"}, {"dir", run + "/data"}, {"heldout_worlds", 1}};
  auto e = error_of([&] { train_world_model(test::tiny_maze_config({{"data", data}}), run + "/given", false); });
  EXPECT_NE(e.find("actions.npy: missing; to train on episodes without actions, let the model infer them: --data.actions none"),
            std::string::npos)
      << e;
  auto cfg = test::tiny_maze_config({{"data", data}});
  cfg["data"]["actions"] = "none";
  train_world_model(cfg, run + "/run", false);
  EXPECT_EQ(MetricsLog(run + "/run/metrics.jsonl").read().size(), 6u);
  const auto m = evaluate_world_model(run + "/run", run + "/run/eval", {{"eval", {{"fd", false}, {"episodes", 1}}}});
  ASSERT_TRUE(m.contains("inferred_actions"));
  EXPECT_NE(m["inferred_actions"]["note"].get<std::string>().find("the episodes have no actions"), std::string::npos);
  EXPECT_TRUE(m["heldout_episodes"].contains("psnr_p"));
}

TEST(UnknownActions, LapoBaselineTrainsInfersAndPredicts) {
  const auto run = test::temp_dir("unknown-actions-lapo");
  auto cfg = test::tiny_maze_config({{"model", {{"kind", "lapo"}}}, {"baseline", {{"channels", 4}, {"action_dim", 3}}}});
  EXPECT_NE(error_of([&] { train_world_model(cfg, run + "/given", false); }).find("train it with --data.actions none"),
            std::string::npos);
  cfg["data"]["actions"] = "none";
  // At initialisation the forward model draws frame t+1 as frame t (its change starts at zero).
  auto fresh = make_world_model(run_config(cfg));
  auto* lapo = dynamic_cast<LapoWorld*>(fresh.get());
  ASSERT_NE(lapo, nullptr);
  auto clip = torch::rand({2, 3, 3, 16, 16});
  EXPECT_TRUE(torch::allclose(lapo->net()->forward(clip).next, clip.narrow(1, 0, 2).flatten(0, 1)));
  EXPECT_EQ(lapo->infer_actions(clip).sizes(), (std::vector<int64_t>{2, 2}));
  EXPECT_EQ(lapo->predict(clip, {}, torch::zeros({2, 5}, torch::kInt64)).sizes(), (std::vector<int64_t>{2, 5, 3, 16, 16}));

  train_world_model(cfg, run + "/run", false);
  const auto rows = MetricsLog(run + "/run/metrics.jsonl").read();
  ASSERT_EQ(rows.size(), 6u);
  EXPECT_TRUE(rows.back().contains("inferred_actions"));
  const auto m = evaluate_world_model(run + "/run", run + "/run/eval", {{"eval", {{"fd", false}}}});
  const double held = m["inferred_actions"]["heldout_episodes"].get<double>();
  EXPECT_GE(held, 0.0);
  EXPECT_LE(held, 1.0);
  EXPECT_EQ(m["inferred_actions"]["relabelling"].size(), 5u);
  EXPECT_TRUE(m["heldout_episodes"].contains("agent_accuracy_p"));
}
