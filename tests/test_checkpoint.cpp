// Checkpoints: an interrupted and resumed run equals an uninterrupted one; bad checkpoints
// give errors that name the file; the metrics log survives a resume.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::temp_dir;
namespace fs = std::filesystem;

namespace {

struct NetImpl : torch::nn::Module {
  torch::nn::Linear a{nullptr}, b{nullptr};
  torch::nn::Dropout drop{nullptr};
  NetImpl(int64_t h = 16) {
    a = register_module("a", torch::nn::Linear(4, h));
    b = register_module("b", torch::nn::Linear(h, 1));
    drop = register_module("drop", torch::nn::Dropout(0.3));
  }
  torch::Tensor forward(const torch::Tensor& x) { return b(drop(torch::relu(a(x)))); }
};
TORCH_MODULE(Net);

// Steps of Adam on random data drawn from the global RNG (as a trainer would).
void train(Net& net, torch::optim::Adam& opt, int steps) {
  for (int i = 0; i < steps; ++i) {
    auto x = torch::randn({8, 4});
    auto loss = (net->forward(x) - x.sum(1, true)).pow(2).mean();
    opt.zero_grad();
    loss.backward();
    opt.step();
  }
}

std::string scratch_path(const std::string& name) {
  return (gcq::test::scratch_root() / ("ckpt_" + name)).string();
}

}  // namespace

TEST(Checkpoint, ResumeEqualsUninterrupted) {
  const auto path = scratch_path("resume") + ".pt";
  torch::manual_seed(0);
  Net full;
  torch::optim::Adam opt_full(full->parameters(), torch::optim::AdamOptions(1e-2));
  train(full, opt_full, 10);

  torch::manual_seed(0);
  Net first;
  torch::optim::Adam opt_first(first->parameters(), torch::optim::AdamOptions(1e-2));
  train(first, opt_first, 4);
  save_checkpoint(path, *first, &opt_first, {4, {{"model", {{"h", 16}}}}, {{"note", "x"}}});
  torch::manual_seed(123);  // the interruption: anything may happen to the RNG meanwhile

  Net resumed;
  torch::optim::Adam opt_resumed(resumed->parameters(), torch::optim::AdamOptions(1e-2));
  auto state = load_checkpoint(path, *resumed, &opt_resumed);
  EXPECT_EQ(state.step, 4);
  EXPECT_EQ(state.config["model"]["h"], 16);
  EXPECT_EQ(state.extra["note"], "x");
  train(resumed, opt_resumed, 6);
  auto pf = full->parameters(), pr = resumed->parameters();
  for (size_t i = 0; i < pf.size(); ++i) EXPECT_TRUE(torch::equal(pf[i], pr[i])) << "parameter " << i;
  EXPECT_EQ(checkpoint_config(path)["model"]["h"], 16);
  fs::remove(path);
}

TEST(Checkpoint, BadCheckpointsNameTheProblem) {
  const auto path = scratch_path("bad") + ".pt";
  Net net;
  EXPECT_NE(error_of([&] { load_checkpoint(path, *net, nullptr); }).find("cannot open"), std::string::npos);
  { std::ofstream(path) << "not a checkpoint"; }
  EXPECT_NE(error_of([&] { load_checkpoint(path, *net, nullptr); }).find("corrupt"), std::string::npos);
  save_checkpoint(path, *net, nullptr, {1, {}, {}});
  Net wider(32);
  auto msg = error_of([&] { load_checkpoint(path, *wider, nullptr); });
  EXPECT_NE(msg.find("'a.weight' is (16, 4) in the checkpoint, the model expects (32, 4)"), std::string::npos) << msg;
  torch::optim::Adam opt(net->parameters());
  EXPECT_NE(error_of([&] { load_checkpoint(path, *net, &opt); }).find("no optimizer state"), std::string::npos);
  fs::remove(path);
}

TEST(Checkpoint, ConfigDifferences) {
  nlohmann::json a = {{"model", {{"depth", 4}, {"width", 64}}}, {"train", {{"steps", 10}}}};
  nlohmann::json b = {{"model", {{"depth", 6}, {"width", 64}}}, {"train", {{"steps", 20}}}};
  auto d = config_differences(a, b, {"model"});
  ASSERT_EQ(d.size(), 1u);
  EXPECT_EQ(d[0], "model.depth: 4 vs 6");
}

TEST(MetricsLog, TruncateAfterResume) {
  MetricsLog log(scratch_path("log") + ".jsonl");
  for (int s = 1; s <= 5; ++s) log.append({{"step", s}, {"loss", 1.0 / s}});
  log.truncate_after(3);
  log.append({{"step", 4}, {"loss", 0.3}});
  auto rows = log.read();
  ASSERT_EQ(rows.size(), 4u);
  EXPECT_EQ(rows.back()["step"], 4);
  EXPECT_DOUBLE_EQ(rows.back()["loss"].get<double>(), 0.3);
  fs::remove(scratch_path("log") + ".jsonl");
}
