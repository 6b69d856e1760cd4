// First use from a clean state: every path that fills a cache or generates something on the
// first run (the FD-gcqnet feature network, the README's main job) runs here from empty
// folders, through the gcq program as a user runs it. Also what the program prints when
// LibTorch fails, and a resumed run that has nothing left to do.
#include <gtest/gtest.h>

#include <algorithm>
#include <filesystem>
#include <fstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/eval/features.h"
#include "gcq/options.h"
#include "test_util.h"

namespace gcq {
namespace {

namespace fs = std::filesystem;
using test::gcq_cli;
using test::temp_dir;

// A run small enough to train in seconds: 3x3-cell mazes at 16 px, 4 codes of 4x4 neurons.
std::string write_tiny_config(const std::string& dir) {
  Json over = {{"cann", {{"n", 4}}},
               {"data", {{"cells", 3}, {"image", 16}, {"mazes", 2}, {"episodes_per_maze", 2}, {"steps", 10}}},
               {"model", {{"static_modules", 2}, {"moving_modules", 2}, {"width", 16}, {"depth", 1}, {"heads", 2}}},
               {"train", {{"steps", 4}, {"batch", 2}, {"clip", 4}, {"log_every", 1}, {"warmup", 2}}},
               {"eval", {{"context", 3}, {"horizon", 4}, {"episodes", 3}, {"batch", 2}, {"fd_episodes", 16}}}};
  const auto path = dir + "/tiny.json";
  save_json(path, over);
  return path;
}

TEST(FirstUse, FeatureNetTrainsUnderTheCallersNoGradGuard) {
  // gcq eval holds a NoGradGuard when it first needs gcqnet-v2 and trains it then.
  const auto dir = temp_dir("featnet_nograd");
  torch::NoGradGuard no_grad;
  GcqNetTrainOptions o;
  o.limit = 128;
  o.batch = 64;
  EXPECT_NO_THROW(train_gcqnet(dir + "/net.pt", o));
  EXPECT_TRUE(file_exists(dir + "/net.pt"));
  fs::remove_all(dir);
}

TEST(FirstUse, QuickMainJobRunsFromACleanState) {
  // The README's first command, ./scripts/run.sh, in its quick form: a fresh run folder and
  // an empty cache, on the build this test belongs to. GCQ_CACHE names a folder that does not
  // exist yet: the evaluation trains the FD-gcqnet feature network into it on first use, and
  // the user's own cache (under HOME) is never read.
  const auto dir = temp_dir("quick_main_job");
  const auto build = fs::path(GCQ_CLI_PATH).parent_path().string(), cache = dir + "/cache";
  const auto env = "GCQ_SKIP_SETUP=1 GCQ_BUILD_DIR=" + build + " GCQ_RUN=" + dir + "/run GCQ_CACHE=" + cache +
                   " HOME=" + dir + "/nohome";
  const auto r = test::shell(env + " " + std::string(GCQ_SOURCE_DIR) + "/scripts/run.sh --quick");
  ASSERT_EQ(r.code, 0) << r.out.substr(r.out.size() > 4000 ? r.out.size() - 4000 : 0);
  EXPECT_NE(r.out.find("training the FD-gcqnet feature network once into " + cache + "/gcqnet-v2.pt"), std::string::npos)
      << r.out.substr(r.out.size() > 4000 ? r.out.size() - 4000 : 0);
  EXPECT_FALSE(fs::exists(dir + "/nohome"));
  for (const char* f : {"checkpoint.pt", "eval/report.html", "eval/metrics.json", "predict/predict_heldout_intended.png",
                        "predict/predict_unseen_intended.png", "predict/predict_unseen.png", "validity.pt", "inverse/report.html", "plan/report.html", "cann/bump.png"})
    EXPECT_TRUE(file_exists(dir + "/run/" + f)) << f;
  // The feature net trained from the empty cache is the documented one, bit for bit (docs/metrics.md).
  ASSERT_TRUE(file_exists(dir + "/cache/gcqnet-v2.pt"));
  EXPECT_EQ(weights_checksum(load_gcqnet(dir + "/cache/gcqnet-v2.pt")->module()), kGcqNetChecksum);
  EXPECT_NE(r.out.find("reports: " + dir + "/run/eval/report.html"), std::string::npos);
  // It ends with the run's figure table, the README's, from the run's own files.
  EXPECT_TRUE(file_exists(dir + "/run/figures.json"));
  EXPECT_NE(r.out.find("| agent, strict, at H = 1 / 32 / 128 |"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("| `model` planner: goals reached (training / unseen mazes) |"), std::string::npos) << r.out;
  // The head fitted first, evaluation and the inverse model report intended actions too.
  EXPECT_TRUE(load_json(dir + "/run/eval/metrics.json")["unseen_worlds"].contains("intended"));
  EXPECT_TRUE(load_json(dir + "/run/inverse/metrics.json")["unseen_worlds"]["intended"]["blocked_reported"].is_number());
  EXPECT_TRUE(load_json(dir + "/run/eval/metrics.json")["heldout_episodes"]["fd"].contains(kGcqNetName));
  // A second evaluation finds the cached network and trains nothing.
  const auto again = gcq_cli("eval --run " + dir + "/run --out " + dir + "/eval2 --eval.episodes 2 --eval.horizon 4 --eval.fd_episodes 16",
                             "GCQ_CACHE=" + cache);
  ASSERT_EQ(again.code, 0) << again.out;
  EXPECT_EQ(again.out.find("training the FD-gcqnet"), std::string::npos) << again.out;
  fs::remove_all(dir);
}

TEST(FirstUse, ResumingAFinishedRunSaysSo) {
  const auto dir = temp_dir("resume_finished");
  const auto cfg = write_tiny_config(dir), run = dir + "/run";
  ASSERT_EQ(gcq_cli("train --config " + cfg + " --run " + run).code, 0);
  const auto r = gcq_cli("train --config " + cfg + " --run " + run + " --resume");
  EXPECT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("is already trained (step 4 of train.steps = 4); nothing to do"), std::string::npos) << r.out;
  EXPECT_EQ(r.out.find("trained 4 steps in"), std::string::npos) << r.out;
  fs::remove_all(dir);
}

// Commands record what they ran with next to their outputs, and options a command would
// ignore are errors: flags of other sections do not exist, and a config file may hold them
// only at their defaults.
TEST(FirstUse, CommandsSaveTheirOptionsAndRejectIgnoredOnes) {
  const auto dir = temp_dir("options_saved");
  const auto cfg = write_tiny_config(dir), run = dir + "/run";
  ASSERT_EQ(gcq_cli("train --config " + cfg + " --run " + run).code, 0);
  auto r = gcq_cli("plan --run " + run + " --pairs 2 --max-steps 5 --planner map,lrta --out " + dir + "/plan");
  ASSERT_EQ(r.code, 0) << r.out;
  auto opts = load_json(dir + "/plan/options.json");
  EXPECT_EQ(opts["command"], "gcq plan");
  EXPECT_EQ(opts["pairs"], 2);
  EXPECT_EQ(opts["max-steps"], 5);
  EXPECT_EQ(opts["planner"], "map,lrta");
  EXPECT_EQ(opts["goal-read"], "frame");  // defaults are recorded too
  r = gcq_cli("inverse --run " + run + " --episodes 2 --out " + dir + "/inverse");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(load_json(dir + "/inverse/options.json")["episodes"], 2);
  r = gcq_cli("predict --run " + run + " --episodes 1 --context 2 --horizon 3 --out " + dir + "/predict");
  ASSERT_EQ(r.code, 0) << r.out;
  opts = load_json(dir + "/predict/options.json");
  EXPECT_EQ(opts["horizon"], 3);
  EXPECT_EQ(opts["unseen"], false);

  // gcq train builds the maze's own action map: actions.* is not one of its flags.
  r = gcq_cli("train --run " + dir + "/other --actions.groups 2");
  EXPECT_NE(r.code, 0);
  EXPECT_NE(r.out.find("--actions.groups"), std::string::npos) << r.out;
  // gcq eval reads eval.* only; a file that sets the model is an error naming file and key.
  save_json(dir + "/eval.json", {{"model", {{"width", 64}}}, {"eval", {{"episodes", 2}}}});
  r = gcq_cli("eval --run " + run + " --config " + dir + "/eval.json");
  EXPECT_NE(r.code, 0);
  EXPECT_EQ(r.out.rfind("gcq eval: error: " + dir + "/eval.json: model.width is not read by gcq eval", 0), 0u) << r.out;
  // ... while the run's own config (every section at the run's values) is fine for train.
  EXPECT_EQ(gcq_cli("train --config " + run + "/config.json --run " + run + " --resume").code, 0);
  fs::remove_all(dir);
}

TEST(ErrorLine, LibTorchErrorsAreOneLineUnlessDebugging) {
  try {
    TORCH_CHECK(false, "element 0 of tensors does not require grad");
  } catch (const c10::Error& e) {
    const auto line = error_line("gcq eval", e);
    EXPECT_EQ(line.find('\n'), std::string::npos) << line;
    EXPECT_EQ(line.rfind("gcq eval: error: [LibTorch] element 0 of tensors does not require grad", 0), 0u) << line;
    EXPECT_NE(line.find("--debug"), std::string::npos);
    const auto full = error_line("gcq eval", e, /*debug=*/true);
    EXPECT_NE(full.find("Exception raised from"), std::string::npos) << full;
  }
  // gcq's own errors are printed whole (some list one difference per line on purpose), the
  // command named once: an error raised under the command's own name drops its "[gcq train] ".
  const Error mine("[gcq train] a.pt: the checkpoint was written with another config:\n  model.width: 128 vs 64");
  EXPECT_EQ(error_line("gcq train", mine),
            "gcq train: error: a.pt: the checkpoint was written with another config:\n  model.width: 128 vs 64");
  const Error inner("[gcq::load_world_model] r/checkpoint.pt: no checkpoint");
  EXPECT_EQ(error_line("gcq eval", inner), "gcq eval: error: [gcq::load_world_model] r/checkpoint.pt: no checkpoint");
}

TEST(ErrorLine, TheProgramPrintsOneLineNamingTheCommand) {
  // main() prints every exception through error_line (tested above for LibTorch's).
  const auto dir = temp_dir("cli_torch_error");
  const auto r = gcq_cli("eval --run " + dir + "/none");
  EXPECT_EQ(r.code, 1);
  EXPECT_EQ(r.out.rfind("gcq eval: error: ", 0), 0u) << r.out;
  EXPECT_EQ(r.out.find("frame #"), std::string::npos) << r.out;
  EXPECT_EQ(std::count(r.out.begin(), r.out.end(), '\n'), 1) << r.out;
  fs::remove_all(dir);
}

// The two-stage baselines through the commands: gcq train --model.kind, then gcq eval (no
// map figures: they are GCQ's), and gcq plan refuses them (planning reads GCQ codes).
TEST(FirstUse, TwoStageBaselinesTrainAndEvaluateThroughTheCommands) {
  const auto dir = temp_dir("two_stage_cli");
  const auto cfg = write_tiny_config(dir);
  for (const std::string kind : {"vq-unet", "vq-transformer"}) {
    const auto run = dir + "/" + kind;
    auto r = gcq_cli("train --config " + cfg + " --run " + run + " --model.kind " + kind +
                     " --baseline.tokenizer_steps 2 --baseline.width 16 --baseline.heads 2 --baseline.channels 8");
    ASSERT_EQ(r.code, 0) << r.out;
    r = gcq_cli("eval --run " + run + " --eval.fd false --eval.episodes 4 --eval.horizon 8");
    ASSERT_EQ(r.code, 0) << r.out;
    EXPECT_EQ(r.out.find("map: moves exact"), std::string::npos) << r.out;
    EXPECT_TRUE(file_exists(run + "/eval/report.html"));
    r = gcq_cli("plan --run " + run + " --pairs 1 --planner map");
    EXPECT_NE(r.code, 0);
    EXPECT_NE(r.out.find("has no GCQ codes"), std::string::npos) << r.out;
  }
  fs::remove_all(dir);
}

// The photo world through the commands: a preview of the default photographs (Debian's
// wallpapers, installed by setup), then on generated photographs with views twice as wide as
// high (as the paper's 80 x 40): train, eval (with the full turn), plan; and its episodes
// written as a folder that trains as data.name episodes.
TEST(FirstUse, ThePhotoWorldAndEpisodeFoldersRunThroughTheCommands) {
  const auto dir = temp_dir("photo_cli");
  auto r = gcq_cli("preview --data.name photo --out " + dir + "/default.png --episodes 2 --frames 4");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(load_png(dir + "/default.png").size(0), 2 * 128 + 3 * 2);
  const auto cfg = write_tiny_config(dir);
  const std::string photo = " --data.name photo --data.images " + test::photo_folder(3) +
                            " --data.heldout_worlds 1 --data.view 24 --data.world 64 --data.positions 4 --data.headings 4"
                            " --data.image_width 32";
  r = gcq_cli("data inspect" + photo + " --data.image 16 --data.episodes_per_world 1");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("frames: 32x16 px"), std::string::npos) << r.out;
  r = gcq_cli("train --config " + cfg + " --run " + dir + "/run" + photo + " --data.episodes_per_world 4");
  ASSERT_EQ(r.code, 0) << r.out;
  r = gcq_cli("eval --run " + dir + "/run --eval.fd false --eval.episodes 4 --eval.horizon 8");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("full turn (4 left turns)"), std::string::npos) << r.out;
  EXPECT_TRUE(load_json(dir + "/run/eval/metrics.json")[kUnseenSet].contains("full_turn"));
  r = gcq_cli("plan --run " + dir + "/run --pairs 1 --planner map --max-steps 5");
  ASSERT_EQ(r.code, 0) << r.out;
  r = gcq_cli("dataset" + photo + " --data.image 16 --data.steps 10 --data.episodes_per_world 8 --out " + dir + "/folder");
  ASSERT_EQ(r.code, 0) << r.out;
  // One training photograph (the photo world's default data.train_worlds) and one held out.
  EXPECT_NE(r.out.find("(2 worlds, 7 actions, 2 action groups)"), std::string::npos) << r.out;
  r = gcq_cli("train --config " + cfg + " --run " + dir + "/own --data.name episodes --data.dir " + dir +
              "/folder --data.heldout_worlds 1 --data.image_width 32");
  ASSERT_EQ(r.code, 0) << r.out;
  // The folder's episodes are 10 frames long: the evaluation must fit in them; its held-out
  // episodes are fewer than the report's strips ask for.
  r = gcq_cli("eval --run " + dir + "/own --eval.fd false --eval.context 3 --eval.horizon 4");
  ASSERT_EQ(r.code, 0) << r.out;
  fs::remove_all(dir);
}

TEST(FirstUse, SeedsScriptTrainsEachSeedAndReportsTheSpread) {
  // scripts/seeds.sh: one configuration (a tiny maze run, from a config file) at two seeds,
  // each trained and evaluated, then one row of means and standard deviations.
  const auto dir = temp_dir("seeds_script");
  save_json(dir + "/tiny.json", test::tiny_maze_config());
  const auto build = fs::path(GCQ_CLI_PATH).parent_path().string();
  const auto env = "GCQ_BUILD_DIR=" + build + " GCQ_RUNS=" + dir +
                   " GCQ_EVAL_OPTS='--eval.fd false --eval.context 3 --eval.horizon 4 --eval.episodes 3 --eval.batch 2'";
  const auto script = std::string(GCQ_SOURCE_DIR) + "/scripts/seeds.sh";
  auto r = test::shell(env + " " + script + " 2 tiny --config " + dir + "/tiny.json");
  ASSERT_EQ(r.code, 0) << r.out.substr(r.out.size() > 4000 ? r.out.size() - 4000 : 0);
  for (const char* f : {"tiny/seed-0/checkpoint.pt", "tiny/seed-1/eval/metrics.json", "tiny/seed-0.json", "tiny/seed-1.json"})
    EXPECT_TRUE(file_exists(dir + "/" + f)) << f;
  EXPECT_EQ(load_json(dir + "/tiny/seed-1/config.json")["train"]["seed"], 1);
  EXPECT_NE(r.out.find("| tiny | 0, 1 | held-out |"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find(" ± "), std::string::npos) << r.out;
  // Bad use is one line and exit 2.
  r = test::shell(env + " " + script + " 0 tiny");
  EXPECT_EQ(r.code, 2) << r.out;
  EXPECT_EQ(std::count(r.out.begin(), r.out.end(), '\n'), 1) << r.out;
  r = test::shell(env + " " + script + " 2 tiny --train.seed 3");
  EXPECT_EQ(r.code, 2) << r.out;
}

}  // namespace
}  // namespace gcq
