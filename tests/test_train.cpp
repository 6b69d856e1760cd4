// Training runs on a tiny maze: an interrupted and resumed run equals an uninterrupted one,
// evaluation and prediction write their files, and bad run folders give clear errors.
#include <gtest/gtest.h>

#include <set>

#include <filesystem>
#include <fstream>
#include <iterator>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/maze.h"
#include "gcq/eval/evaluate.h"
#include "gcq/eval/features.h"
#include "gcq/experiments/experiment.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/readers.h"
#include "gcq/train/adam.h"
#include "gcq/train/train.h"
#include "gcq/nets/linear.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::temp_dir;
namespace fs = std::filesystem;

namespace {

// A feature network trained on 256 images for one epoch: enough for the experiments' FD rows.
void train_tiny_gcqnet(const std::string& path) {
  GcqNetTrainOptions fo;
  fo.limit = 256;
  fo.epochs = 1;
  train_gcqnet(path, fo);
}

std::string load_text(const std::string& path) {
  std::ifstream f(path);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

std::string fresh_path(const std::string& name) {
  auto p = gcq::test::scratch_root() / ("train_" + name);
  fs::remove_all(p);
  return p.string();
}

}  // namespace

TEST(Train, ResumeGivesTheSameRunAsNoInterruption) {
  const auto cfg = test::tiny_maze_config();
  const auto a = fresh_path("a"), b = fresh_path("b");
  train_world_model(cfg, a, false);
  train_world_model(cfg, b, false, 3);  // interrupted after step 3
  EXPECT_EQ(MetricsLog(b + "/metrics.jsonl").read().size(), 3u);
  train_world_model(cfg, b, true);
  auto ma = build_world_model(cfg), mb = build_world_model(cfg);
  EXPECT_EQ(load_checkpoint(a + "/checkpoint.pt", *ma, nullptr).step, 6);
  EXPECT_EQ(load_checkpoint(b + "/checkpoint.pt", *mb, nullptr).step, 6);
  auto pa = ma->parameters(), pb = mb->parameters();
  ASSERT_EQ(pa.size(), pb.size());
  for (size_t i = 0; i < pa.size(); ++i) EXPECT_TRUE(torch::equal(pa[i], pb[i])) << "parameter " << i;
  auto la = MetricsLog(a + "/metrics.jsonl").read(), lb = MetricsLog(b + "/metrics.jsonl").read();
  ASSERT_EQ(la.size(), lb.size());
  for (size_t i = 0; i < la.size(); ++i) EXPECT_EQ(la[i]["loss"], lb[i]["loss"]) << "step " << i + 1;
  fs::remove_all(a);
  fs::remove_all(b);
}

TEST(Train, EvaluateAndPredictWriteTheirFiles) {
  const auto cfg = test::tiny_maze_config();
  const auto run = fresh_path("eval");
  train_world_model(cfg, run, false);
  // A gcqnet trained on 256 images for one epoch: enough for the plumbing, not for meaning.
  GcqNetTrainOptions fo;
  fo.limit = 256;
  fo.epochs = 1;
  train_gcqnet(run + "/gcqnet.pt", fo);
  Json over = {{"eval", {{"fd_episodes", 8}, {"fd_horizons", {1, 2, 4, 64}}, {"featnet", run + "/gcqnet.pt"}}}};
  auto m = evaluate_world_model(run, run + "/eval", over);
  for (const char* set : {"heldout_episodes", "unseen_worlds"}) {
    ASSERT_TRUE(m.contains(set)) << set;
    EXPECT_EQ(m[set]["psnr_p"].size(), 4u);
    EXPECT_GT(m[set]["psnr_r"].get<double>(), 0.0);
    EXPECT_GE(m[set]["agent_accuracy_p"][0].get<double>(), 0.0);
    // Known answers: the repeat-last-frame row depends on the episodes only. Repeating frame
    // L-1 draws the agent right at step h exactly when it has not moved since, the goal right
    // exactly when it is hidden (the agent on it) in both frames or in neither, and no wall
    // wrong. The same episodes, generated again from the run's config:
    const int64_t L = 3, H = 4;
    const auto data = generate_maze_dataset(heldout_data_config(run_config(cfg).data, std::string(set) == "unseen_worlds", L + H, run_config(cfg).eval.episodes));
    const int64_t E = std::min<int64_t>(data.episodes(), 3);
    const auto& rep = m[set]["repeat_last"];
    for (int64_t h = 1; h <= H; ++h) {
      int64_t agent = 0, goal = 0;
      for (int64_t e = 0; e < E; ++e) {
        const auto then = data.positions[e][L - 1], now = data.positions[e][L - 1 + h], g = data.goals[e];
        agent += torch::equal(then, now);
        goal += torch::equal(then, g) == torch::equal(now, g);
      }
      EXPECT_DOUBLE_EQ(rep["agent_accuracy_p"][h - 1].get<double>(), double(agent) / double(E)) << set << " step " << h;
      EXPECT_DOUBLE_EQ(rep["goal_accuracy_p"][h - 1].get<double>(), double(goal) / double(E)) << set << " step " << h;
      EXPECT_EQ(rep["wall_error_p"][h - 1].get<double>(), 0.0) << set << " step " << h;
    }
  }
  const auto& fd = m["unseen_worlds"]["fd"][gcq::kGcqNetName];
  EXPECT_EQ(fd["label"], "FD-gcqnet");
  EXPECT_EQ(fd["horizons"], Json::array({1, 2, 4}));  // 64 > eval.horizon is dropped
  EXPECT_EQ(fd["fd_p"].size(), 3u);
  EXPECT_EQ(fd["floor_p"].size(), 3u);
  EXPECT_GE(fd["fd_r"].get<double>(), 0.0);
  EXPECT_GE(fd["noise"].get<double>(), 0.0);  // (noise >> reconstruction needs trained nets: test_features.cpp)
  EXPECT_DOUBLE_EQ(m["bits_per_clip"]["per_frame_vq"].get<double>(), 7 * m["bits_per_clip"]["model"].get<double>());
  EXPECT_TRUE(fs::exists(run + "/eval/metrics.json"));
  EXPECT_TRUE(fs::exists(run + "/eval/report.html"));
  EXPECT_TRUE(fs::exists(run + "/eval/bumps.png"));
  EXPECT_TRUE(fs::exists(run + "/eval/train_psnr.png"));
  EXPECT_TRUE(fs::exists(run + "/eval/psnr_horizon.png"));
  predict_strips(run, run + "/predict", 2, 3, 4, true);
  auto strip = load_png(run + "/predict/predict_unseen.png");
  EXPECT_GT(strip.size(1), strip.size(0));
  // A checkpoint without a move-validity head cannot predict from intended actions.
  EXPECT_NE(gcq::test::error_of([&] { predict_strips(run, run + "/predict", 2, 3, 4, true, "intended"); })
                .find("/checkpoint.pt has no move-validity head"),
            std::string::npos);
  fs::remove_all(run);
}

TEST(Train, RarityWeightFollowsColourFrequency) {
  // One clip of one 10 x 10 frame: 90 black pixels, 9 grey, 1 red.
  auto x = torch::zeros({1, 1, 3, 10, 10});
  x.select(2, 0).view({-1}).narrow(0, 90, 10).fill_(0.5);
  x.select(2, 1).view({-1}).narrow(0, 90, 10).fill_(0.5);
  x.select(2, 2).view({-1}).narrow(0, 90, 10).fill_(0.5);
  x.select(2, 0).view({-1})[99] = 1.0, x.select(2, 1).view({-1})[99] = 0.1, x.select(2, 2).view({-1})[99] = 0.1;
  const auto w = rarity_weight(x).view({-1});  // (100,)
  // 1 / sqrt(frequency), normalised to mean 1: the plain sums by hand.
  const double black = 1 / std::sqrt(0.9), grey = 1 / std::sqrt(0.09), red = 1 / std::sqrt(0.01);
  const double mean = (90 * black + 9 * grey + red) / 100;
  EXPECT_NEAR(w[0].item<double>(), black / mean, 1e-5);
  EXPECT_NEAR(w[90].item<double>(), grey / mean, 1e-5);
  EXPECT_NEAR(w[99].item<double>(), red / mean, 1e-5);
  EXPECT_NEAR(w.mean().item<double>(), 1.0, 1e-5);
}

TEST(Train, FrameTieIsLowWhenEachFrameReadsItsTrajectoryCode) {
  const auto cfg = test::tiny_maze_config();  // N = 4: K = 16 codes of D = 16
  auto model = build_world_model(cfg);
  const auto& cb = model->quantizer().codebook();
  const int64_t B = 2, T = 3, M = 4;
  auto codes = torch::randint(cb.size(), {B, T, M}, torch::kInt64);
  auto exact = cb.codes().index_select(0, codes.flatten()).view({B, T, M, cb.dim()});
  auto off = cb.codes().index_select(0, (codes.flatten() + 1) % cb.size()).view({B, T, M, cb.dim()});
  const auto moving = torch::tensor({2, 3}, torch::kInt64);
  const double good = frame_tie_loss(model, exact, codes, moving).item<double>();
  const double bad = frame_tie_loss(model, off, codes, moving).item<double>();
  EXPECT_LT(good, 0.5);
  EXPECT_GT(bad, good + 3.0);
  // Only the moving modules count: wrong static latents change nothing.
  auto mixed = exact.clone();
  mixed.narrow(2, 0, 2).copy_(off.narrow(2, 0, 2));
  EXPECT_NEAR(frame_tie_loss(model, mixed, codes, moving).item<double>(), good, 1e-6);
}

TEST(Train, SpreadClipsPlacedCodesAndTheNewLossesTrain) {
  auto cfg = test::tiny_maze_config();
  cfg["model"]["spatial"] = "placed";
  cfg["model"]["static_modules"] = 16;  // 16 x 16 frames, patch 4: 16 patch codes, then 2 placed codes
  cfg["train"]["clip_span"] = 8;
  cfg["train"]["rare_weight"] = 1.0;
  cfg["train"]["frame_tie"] = 0.01;
  const auto run = fresh_path("spread");
  const auto r = train_world_model(cfg, run, false);
  EXPECT_EQ(r.step, 6);
  EXPECT_TRUE(std::isfinite(r.loss));
  const auto rows = MetricsLog(run + "/metrics.jsonl").read();
  EXPECT_TRUE(rows.back().contains("frame_tie"));
  cfg["train"]["clip_span"] = 11;
  EXPECT_NE(error_of([&] { train_world_model(cfg, fresh_path("spread_bad"), false); })
                .find("train.clip_span = 11 must be at most data.steps = 10"),
            std::string::npos);
  fs::remove_all(run);
}

// train.precision bf16 (CPU autocast) trains every backbone and a two-stage model (whose UNet
// dynamics run their convolutions and group norms under autocast). From the same seed the first
// step sees the same weights and batch, so its loss differs from the float32 run's by
// bfloat16's rounding alone; the runs log the same steps and end finite. (Later steps part
// ways: the VQ tokenizer's k-means start and code assignments follow the rounding.)
TEST(Train, Bf16PrecisionTrainsNearTheFloat32Run) {
  if (!have_bf16_gemm()) GTEST_SKIP() << "this CPU or build has no native bfloat16 products";
  const auto dir = temp_dir("bf16");
  for (const std::string backbone : {"vit", "resnet", "hybrid", "vq-unet"}) {
    SCOPED_TRACE(backbone);
    // vq-unet: three tokenizer steps, then three of the UNet dynamics (its GroupNorm under autocast).
    Json extra = backbone == "vq-unet" ? Json{{"model", {{"kind", "vq-unet"}}}, {"baseline", {{"tokenizer_steps", 3}}}}
                                        : Json{{"model", {{"backbone", backbone}}}};
    auto cfg32 = test::tiny_maze_config(extra), cfg16 = test::tiny_maze_config(extra);
    schema().merge(cfg16, {{"train", {{"precision", "bf16"}}}}, "test");
    const auto a = train_world_model(cfg32, dir + "/" + backbone + "32", false);
    const auto b = train_world_model(cfg16, dir + "/" + backbone + "16", false);
    EXPECT_EQ(a.step, b.step);
    EXPECT_TRUE(std::isfinite(b.loss));
    const auto la = MetricsLog(dir + "/" + backbone + "32/metrics.jsonl").read();
    const auto lb = MetricsLog(dir + "/" + backbone + "16/metrics.jsonl").read();
    ASSERT_EQ(la.size(), lb.size());
    for (size_t i = 0; i < la.size(); ++i) EXPECT_EQ(la[i]["step"], lb[i]["step"]);
    ASSERT_FALSE(la.empty());
    const double x = la[0]["loss"].get<double>(), y = lb[0]["loss"].get<double>();
    EXPECT_NEAR(y, x, 0.02 * x);
  }
}

TEST(Train, BadRunFoldersAreClearErrors) {
  auto cfg = test::tiny_maze_config();
  const auto run = fresh_path("bad");
  train_world_model(cfg, run, false, 1);
  EXPECT_NE(error_of([&] { train_world_model(cfg, run, false); }).find("already holds a checkpoint"), std::string::npos);
  auto other = cfg;
  other["model"]["width"] = 32;
  auto msg = error_of([&] { train_world_model(other, run, true); });
  EXPECT_NE(msg.find("model.width: 16 vs 32"), std::string::npos) << msg;
  EXPECT_NE(error_of([&] { load_world_model(run + "/nothing"); }).find("no checkpoint"), std::string::npos);
  EXPECT_NE(error_of([&] { train_world_model(cfg, fresh_path("empty"), true); }).find("no checkpoint to resume"), std::string::npos);
  fs::remove_all(run);
}

TEST(Train, PlanningAndInverseEvaluationsWriteTheirFiles) {
  const auto cfg = test::tiny_maze_config();
  const auto run = fresh_path("plan");
  train_world_model(cfg, run, false);
  auto p = evaluate_planning(run, run + "/plan", 3, {"greedy", "map", "lrta"}, PlanOptions{"", 6});
  for (const char* set : {"training_worlds", "unseen_worlds"})
    for (const char* planner : {"greedy", "map", "lrta"}) {
      const auto& r = p[set][planner];
      EXPECT_GE(r["success"].get<int64_t>(), 0);
      EXPECT_LE(r["success"].get<int64_t>(), 3);
      EXPECT_GT(r["seconds_per_step"].get<double>(), 0.0);
      EXPECT_TRUE(fs::exists(r["routes_png"].get<std::string>()));
    }
  // Known answers: with perfect codes in an open arena every code-reading planner takes a
  // shortest path to every goal (the budget, 6, exceeds the 3x3 arena's largest distance, 4).
  auto arena = evaluate_planning(run, run + "/plan_arena", 4, {"greedy", "map", "lrta", "sight"}, PlanOptions{"", 6}, {{"loops", 1.0}});
  for (const char* set : {"training_worlds", "unseen_worlds"}) {
    for (const char* planner : {"greedy@perfect", "map@perfect", "lrta@perfect"}) {
      const auto& r = arena[set][planner];
      EXPECT_EQ(r["success"].get<int64_t>(), 4) << set << " " << planner;
      EXPECT_DOUBLE_EQ(r["mean_path_ratio"].get<double>(), 1.0) << set << " " << planner;
      EXPECT_EQ(r["within_1_5x"].get<int64_t>(), 4) << set << " " << planner;
    }
    EXPECT_FALSE(arena[set].contains("sight@perfect")) << "sight reads pixels: it has no perfect-code ceiling";
  }
  auto inv = evaluate_inverse(run, run + "/inverse", 3);
  for (const char* set : {"heldout_episodes", "unseen_worlds"}) {
    const auto& conf = inv[set]["confusion"];
    ASSERT_EQ(conf.size(), 5u);
    int64_t total = 0;
    for (const auto& row : conf)
      for (const auto& v : row) total += v.get<int64_t>();
    EXPECT_EQ(total, 3 * (10 - 1)) << set;  // every transition of 3 episodes of 10 frames
    EXPECT_TRUE(fs::exists(inv[set]["transfer_png"].get<std::string>()));
  }
  EXPECT_TRUE(fs::exists(run + "/plan/report.html"));
  EXPECT_TRUE(fs::exists(run + "/inverse/report.html"));
  EXPECT_NE(error_of([&] { evaluate_planning(run + "/nothing", run + "/p2", 3, {"lrta"}, PlanOptions{"", 5}); }).find("no checkpoint"),
            std::string::npos);
  EXPECT_NE(error_of([&] { evaluate_inverse(run, run + "/i2", 1); }).find("--episodes must be >= 2"), std::string::npos);

  // One episode from a goal image, and its bad inputs.
  MazeEnv env(train_data_config(run_config(cfg).data).maze);
  env.reset(0, 0);
  env.set_agent({2, 2});
  save_png(run + "/goal.png", env.observation());
  auto one = plan_single(run, run + "/route.png", 0, "0,0", run + "/goal.png", {"map", 8});
  EXPECT_LE(one["steps"].get<int64_t>(), 8);
  EXPECT_EQ(one["shortest"].get<int64_t>(), env.maze().distance({0, 0}, {2, 2}));
  EXPECT_TRUE(fs::exists(run + "/route.png"));
  save_png(run + "/small.png", torch::zeros({8, 8, 3}, torch::kUInt8));
  save_png(run + "/rgba.png", torch::zeros({16, 16, 4}, torch::kUInt8));
  save_png(run + "/empty.png", torch::zeros({16, 16, 3}, torch::kUInt8));
  auto bad = [&](const std::string& goal, const std::string& start) {
    return error_of([&] { plan_single(run, run + "/r.png", 0, start, goal, {"map", 4}); });
  };
  EXPECT_NE(bad(run + "/small.png", "0,0").find("expected a 16x16 observation (the run's frames), got 8x8"),
            std::string::npos);
  EXPECT_NE(bad(run + "/rgba.png", "0,0").find("expected an image of 3 channels (RGB), got 4 channel(s)"), std::string::npos);
  EXPECT_NE(bad(run + "/empty.png", "0,0").find("empty.png: no agent (red) in the observation"), std::string::npos);
  EXPECT_NE(bad(run + "/goal.png", "3,0").find("--start 3,0 is not a cell of the 3x3 maze"), std::string::npos);
  EXPECT_NE(bad(run + "/missing.png", "0,0").find("missing.png"), std::string::npos);
  EXPECT_NE(bad(run + "/goal.png", "2;2").find("--start must be ROW,COL (two integers), got '2;2'"), std::string::npos);
  fs::remove_all(run);
}

TEST(Train, DatasetFolderIsUsedAndCheckedAgainstTheConfig) {
  auto cfg = test::tiny_maze_config();
  const auto dir = fresh_path("dataset");
  const auto data = generate_maze_dataset(train_data_config(run_config(cfg).data));
  save_maze_dataset(dir, data);
  cfg["data"]["dir"] = dir;
  EXPECT_TRUE(torch::equal(training_dataset(run_config(cfg).data).frames, data.frames));
  auto other = cfg;
  other["data"]["cells"] = 4;
  EXPECT_NE(error_of([&] { training_dataset(run_config(other).data); }).find("the dataset has 3x3-cell mazes at 16 px"), std::string::npos);
  fs::remove(dir + "/frames.npy");
  EXPECT_NE(error_of([&] { training_dataset(run_config(cfg).data); }).find("frames.npy"), std::string::npos);
  fs::remove_all(dir);
}

TEST(Experiment, VariantsTrainEvaluateAndResume) {
  // Tiny runs of two experiments: every variant gets a row, the tables and the report are
  // written, and a second call reuses the finished runs and evaluations instead of redoing them.
  const auto out = fresh_path("experiment");
  fs::create_directories(out);
  train_tiny_gcqnet(out + "/gcqnet.pt");
  auto cfg = experiment_base_config("codes", "quick");
  schema().merge(cfg, test::tiny_maze_config(), "test");
  cfg["eval"]["fd_episodes"] = 8;
  cfg["eval"]["fd_horizons"] = {1, 4};
  cfg["eval"]["featnet"] = out + "/gcqnet.pt";
  ExperimentOptions ex{"codes", "quick", out + "/codes", ""};
  ex.seeds = 2;
  auto r = run_experiment(ex, cfg);
  for (const char* v : {"fixed", "learnable-codes", "learnable-scale"}) {
    ASSERT_TRUE(r["variants"].contains(v)) << v;
    EXPECT_GT(r["variants"][v]["heldout_episodes"]["psnr_p_mean"].get<double>(), 0) << v;
    EXPECT_TRUE(r["variants"][v]["heldout_episodes"].contains("fd_p_mean")) << v;
    // Two seeds a variant: two runs, their mean and spread in the row.
    const auto& runs = r["variants"][v]["runs"];
    ASSERT_EQ(runs.size(), 2u) << v;
    EXPECT_EQ(runs[1]["seed"].get<int64_t>(), runs[0]["seed"].get<int64_t>() + 1);
    const double a = runs[0]["heldout_episodes"]["psnr_p_mean"].get<double>();
    const double b = runs[1]["heldout_episodes"]["psnr_p_mean"].get<double>();
    EXPECT_NEAR(r["variants"][v]["heldout_episodes"]["psnr_p_mean"].get<double>(), (a + b) / 2, 1e-9) << v;
    EXPECT_NEAR(r["variants"][v]["heldout_episodes_sd"]["psnr_p_mean"].get<double>(), std::abs(a - b) / std::sqrt(2.0), 1e-9)
        << v;
    EXPECT_TRUE(fs::exists(out + "/codes/" + std::string(v) + "-seed1/checkpoint.pt")) << v;
  }
  EXPECT_TRUE(r["variants"]["learnable-scale"].contains("learned_action_scale"));
  for (const char* f : {"results.md", "results.json", "report.html"}) EXPECT_TRUE(fs::exists(out + "/codes/" + f)) << f;
  const auto md = load_text(out + "/codes/results.md");
  EXPECT_NE(md.find("learnable codes (Eq. 12)"), std::string::npos);
  EXPECT_NE(md.find(" ± "), std::string::npos) << md;
  EXPECT_NE(md.find("The paper's figures"), std::string::npos);
  EXPECT_NE(md.find("43.41"), std::string::npos);
  const auto stamp = fs::last_write_time(out + "/codes/fixed/eval/metrics.json");
  run_experiment(ex, cfg);  // resumes: nothing to train or evaluate again
  EXPECT_EQ(fs::last_write_time(out + "/codes/fixed/eval/metrics.json"), stamp);

  ExperimentOptions pl{"pred-length", "quick", out + "/pred", out + "/codes/fixed"};
  auto p = run_experiment(pl, cfg);
  EXPECT_TRUE(p["variants"].contains("h1"));
  EXPECT_TRUE(p["variants"].contains("h4"));
  EXPECT_TRUE(p["variants"]["h4"]["unseen_worlds"].contains("fd_p"));
  EXPECT_NE(error_of([&] { experiment_base_config("nope", "quick"); }).find("unknown experiment 'nope'"), std::string::npos);
  EXPECT_NE(error_of([&] { experiment_base_config("codes", "huge"); }).find("quick or full"), std::string::npos);
  fs::remove_all(out);
}

TEST(Experiment, CompareTrainsEveryWorldModelAndTabulatesThemAgainstTheHorizon) {
  const auto out = fresh_path("compare");
  fs::create_directories(out);
  train_tiny_gcqnet(out + "/gcqnet.pt");
  auto cfg = experiment_base_config("compare", "quick");
  EXPECT_EQ(run_config(cfg).eval.horizon, 128);
  schema().merge(cfg, test::tiny_maze_config(), "test");
  cfg["train"]["steps"] = 3;
  cfg["model"]["static_modules"] = 4;  // the move-validity head tiles them on a square
  cfg["eval"]["fd_episodes"] = 8;
  cfg["eval"]["featnet"] = out + "/gcqnet.pt";
  ExperimentOptions ex{"compare", "quick", out + "/cmp", ""};
  ex.dynamics_steps = 4;  // the dynamics models train 4 steps on the 3-step tokenizer's codes
  const auto r = run_experiment(ex, cfg);
  EXPECT_EQ(r["dynamics_steps"], 4);
  for (const char* id : {"gcq", "vq-unet", "vq-transformer", "vq-unet-intended", "vq-transformer-intended"}) {
    ASSERT_TRUE(r["models"].contains(id)) << id;
    EXPECT_GT(r["models"][id]["parameters"].get<int64_t>(), 0) << id;
    EXPECT_GT(r["models"][id]["seconds"].get<double>(), 0) << id;
  }
  // GCQ's bits: M log2 K for the clip; the tokenizer's: every frame's codes.
  EXPECT_LT(r["models"]["gcq"]["bits_per_clip"].get<double>(), r["models"]["vq-unet"]["bits_per_clip"].get<double>());
  // The baselines' tokenizer steps, then their dynamics steps; the reused tokenizer's time counts.
  const auto tokenizer = MetricsLog(out + "/cmp/tokenizer/metrics.jsonl").read();
  EXPECT_EQ(tokenizer.back()["step"], 3);
  EXPECT_EQ(tokenizer.back()["stage"], "tokenizer");
  for (const char* id : {"vq-unet", "vq-transformer", "vq-unet-intended", "vq-transformer-intended"}) {
    const auto own = MetricsLog(out + "/cmp/" + id + "/metrics.jsonl").read();
    EXPECT_EQ(own.front()["stage"], "dynamics") << id;
    EXPECT_EQ(own.back()["step"], 4) << id;
    EXPECT_NEAR(r["models"][id]["seconds"].get<double>(),
                own.back()["seconds"].get<double>() + tokenizer.back()["seconds"].get<double>(), 1e-9)
        << id;
  }
  const auto md = load_text(out + "/cmp/results.md");
  for (const char* s : {"| VQ+UNet |", "| VQ+Transformer |", "| repeat last frame |", "| real-vs-real floor |",
                        "Strict agent accuracy", "from the intended actions", "GCQ: strict agent (%)",
                        "VQ+UNet (trained on intended actions): PSNR (dB)", "The paper's figures", "| VQ+UNet (96M) | 51 |"})
    EXPECT_NE(md.find(s), std::string::npos) << s;
  const bool matched = r["parameters_within_20_percent"];
  EXPECT_NE(md.find(matched ? "within 20% of GCQ's for every model" : "NOT within 20%"), std::string::npos);
  const auto stamp = fs::last_write_time(out + "/cmp/vq-transformer/eval/metrics.json");
  run_experiment(ex, cfg);  // everything reused
  EXPECT_EQ(fs::last_write_time(out + "/cmp/vq-transformer/eval/metrics.json"), stamp);
  fs::remove_all(out);
}

TEST(Experiment, StaticComparesQuantizersAtEqualBitsOnSingleFrames) {
  const auto out = fresh_path("static");
  auto cfg = experiment_base_config("static", "quick");
  schema().merge(cfg, test::tiny_maze_config(), "test");
  cfg["train"]["steps"] = 2;
  ExperimentOptions ex{"static", "quick", out, ""};
  const auto r = run_experiment(ex, cfg);
  // tiny_maze_config: 4 modules, K = (cann.n)^2 = 16 codes: 16 bits per image for each.
  for (const char* id : {"gcq", "vq", "fsq"}) {
    ASSERT_TRUE(r["models"].contains(id)) << id;
    const auto& s = r["models"][id]["unseen_worlds"];
    EXPECT_DOUBLE_EQ(s["bits_per_image"].get<double>(), 16.0) << id;
    EXPECT_EQ(s["codebook_size"], 16) << id;
    EXPECT_GE(s["codes_used"].get<int64_t>(), 1) << id;
    EXPECT_GT(s["psnr"].get<double>(), 0) << id;
  }
  EXPECT_EQ(run_config(load_json(out + "/gcq/config.json")).train.clip, 1);  // GCQ on single frames
  EXPECT_EQ(run_config(load_json(out + "/fsq/config.json")).fsq.levels, "4,4");  // the most even levels of K = 16
  EXPECT_NE(load_text(out + "/results.md").find("| FSQ (levels 4,4, learning rate 0.0007) |"), std::string::npos);
  fs::remove_all(out);
}

// Conformance of every registered experiment: a title, an axis and the paper's figures;
// either variants (unique ids, labels, overrides the schema accepts, in quick and full) or a
// sweep over one model; base configs for both presets; names in the registry's order.
TEST(Experiment, EveryRegisteredExperimentConforms) {
  ASSERT_FALSE(experiment_registry().empty());
  std::vector<std::string> names;
  for (const auto& ex : experiment_registry()) {
    SCOPED_TRACE(ex.name);
    names.push_back(ex.name);
    EXPECT_FALSE(ex.title.empty());
    EXPECT_FALSE(ex.axis.empty());
    EXPECT_FALSE(ex.paper.empty());
    EXPECT_GE(ex.quick_steps, 1);
    EXPECT_EQ((ex.variants != nullptr) + (ex.sweep != nullptr) + (ex.whole != nullptr), 1)
        << "variants, a sweep or a whole experiment of its own: one of them";
    for (const char* preset : {"quick", "full"}) {
      auto cfg = experiment_base_config(ex.name, preset);
      const auto rc = run_config(cfg);
      if (std::string(preset) == "quick") {
        EXPECT_EQ(rc.train.steps, ex.quick_steps);
      }
      if (!ex.variants) continue;
      std::set<std::string> ids;
      const auto vs = ex.variants(std::string(preset) == "full");
      EXPECT_GE(vs.size(), 2u);
      for (const auto& v : vs) {
        EXPECT_TRUE(ids.insert(v.id).second) << "duplicate variant " << v.id;
        EXPECT_FALSE(v.label.empty()) << v.id;
        Json vcfg = cfg;
        schema().merge(vcfg, v.overrides, "variant " + v.id);  // throws on a key or value the schema refuses
        EXPECT_NO_THROW(run_config(vcfg)) << v.id;
      }
    }
  }
  EXPECT_EQ(names, experiment_names());
}

// FusedAdam against torch::optim::Adam: the same parameters after 30 steps on the same
// gradients (two groups, one at lr 0 as the two-stage training uses), tensors longer than a
// thread's block and shorter than a vector; its checkpoints load into torch's Adam and back
// with the steps going on alike; weight decay takes the general step.
TEST(Train, FusedAdamMatchesTorchAdam) {
  auto make = [] {
    torch::manual_seed(3);
    return std::vector<torch::Tensor>{torch::randn({70000}).requires_grad_(), torch::randn({3, 5}).requires_grad_(),
                                      torch::randn({2}).requires_grad_()};
  };
  auto mine = make(), theirs = make();
  auto groups = [](std::vector<torch::Tensor>& p) {
    return std::vector<torch::optim::OptimizerParamGroup>{
        torch::optim::OptimizerParamGroup({p[0], p[1]}),
        torch::optim::OptimizerParamGroup({p[2]}, std::make_unique<torch::optim::AdamOptions>(0.0))};
  };
  FusedAdam fused(groups(mine), torch::optim::AdamOptions(3e-3));
  torch::optim::Adam plain(groups(theirs), torch::optim::AdamOptions(3e-3));
  auto run = [&](torch::optim::Optimizer& opt, std::vector<torch::Tensor>& p, int steps, int seed) {
    torch::manual_seed(seed);
    for (int s = 0; s < steps; ++s) {
      opt.zero_grad();
      for (auto& t : p) t.mutable_grad() = torch::randn(t.sizes()) * (s % 3 + 0.1);
      opt.step();
    }
  };
  run(fused, mine, 30, 1);
  run(plain, theirs, 30, 1);
  for (size_t i = 0; i < mine.size(); ++i) {
    EXPECT_TRUE(torch::allclose(mine[i], theirs[i], 1e-5, 1e-6)) << "tensor " << i;
    EXPECT_GT((mine[i] - make()[i]).abs().max().item<double>(), i == 2 ? -1.0 : 1e-3) << "tensor " << i << " moved";
  }
  EXPECT_TRUE(torch::equal(mine[2], make()[2]));  // lr 0

  // A fused run's state in torch's Adam, and torch's in a fused one.
  const auto dir = temp_dir("fused_adam");
  torch::save(fused, dir + "/fused.pt");
  torch::save(plain, dir + "/plain.pt");
  auto mine2 = mine, theirs2 = theirs;
  for (auto& t : mine2) t = t.detach().clone().requires_grad_();
  for (auto& t : theirs2) t = t.detach().clone().requires_grad_();
  torch::optim::Adam plain_from_fused(groups(mine2), torch::optim::AdamOptions(3e-3));
  FusedAdam fused_from_plain(groups(theirs2), torch::optim::AdamOptions(3e-3));
  torch::load(plain_from_fused, dir + "/fused.pt");
  torch::load(fused_from_plain, dir + "/plain.pt");
  run(plain_from_fused, mine2, 5, 2);
  run(fused_from_plain, theirs2, 5, 2);
  run(fused, mine, 5, 2);
  for (size_t i = 0; i < mine.size(); ++i) {
    EXPECT_TRUE(torch::allclose(mine2[i], mine[i], 1e-5, 1e-6)) << "tensor " << i;
    EXPECT_TRUE(torch::allclose(theirs2[i], mine[i], 1e-5, 1e-6)) << "tensor " << i;
  }

  // Weight decay: the general step, still equal.
  auto a = make(), b = make();
  FusedAdam fused_wd(a, torch::optim::AdamOptions(1e-2).weight_decay(0.1));
  torch::optim::Adam plain_wd(b, torch::optim::AdamOptions(1e-2).weight_decay(0.1));
  run(fused_wd, a, 4, 5);
  run(plain_wd, b, 4, 5);
  for (size_t i = 0; i < a.size(); ++i) EXPECT_TRUE(torch::equal(a[i], b[i])) << "tensor " << i;
}
