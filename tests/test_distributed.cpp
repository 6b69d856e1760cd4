// Data-parallel training on localhost: two gcq processes (ranks) joined through c10d's
// TCPStore and Gloo train the model that one process trains with their whole batch; a rank
// that dies ends the other with an error, not a hang; a stopped two-rank run resumes to the
// uninterrupted one; torchrun launches it, and restarts a group whose rank was killed from its
// last checkpoint (--max_restarts). The launch variables are checked first.
#include <gtest/gtest.h>

#include <fcntl.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <csignal>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <sstream>
#include <thread>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/distributed.h"
#include "gcq/core/io.h"
#include "gcq/models/model.h"
#include "gcq/models/world_model.h"
#include "gcq/train/train.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
namespace fs = std::filesystem;

namespace {

// The tiny maze run of `steps` steps of global batch `batch`, checkpointing every 3.
Json distributed_config(int64_t steps, int64_t batch) {
  return test::tiny_maze_config({{"data", {{"episodes_per_maze", 4}}},
                                 {"train", {{"steps", steps}, {"batch", batch}, {"checkpoint_every", 3}}}});
}

int free_port() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  a.sin_port = 0;
  ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t n = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &n);
  ::close(fd);
  return ntohs(a.sin_port);
}

std::vector<std::string> train_argv(const std::string& run, const std::string& config, bool resume) {
  std::vector<std::string> a = {GCQ_CLI_PATH, "train", "--threads", "1", "--run", run, "--config", config,
                                "--dist-timeout", "20"};
  if (resume) a.push_back("--resume");
  return a;
}

std::map<std::string, std::string> rank_env(int rank, int world, int port) {
  return {{"RANK", std::to_string(rank)},   {"WORLD_SIZE", std::to_string(world)},
          {"LOCAL_RANK", std::to_string(rank)}, {"MASTER_ADDR", "127.0.0.1"},
          {"MASTER_PORT", std::to_string(port)}, {"GLOO_SOCKET_IFNAME", "lo"}};
}

// Two ranks of `gcq train` into `run`; their exit codes (999: still running after `seconds`).
std::pair<int, int> train_two_ranks(const std::string& run, const std::string& config, bool resume,
                                    const std::string& logs, double seconds = 300) {
  const int port = free_port();
  test::Child r0(train_argv(run, config, resume), logs + ".rank0.log", rank_env(0, 2, port));
  test::Child r1(train_argv(run, config, resume), logs + ".rank1.log", rank_env(1, 2, port));
  const int c0 = r0.wait(seconds), c1 = r1.wait(seconds);
  if (c0 != 0 || c1 != 0) ADD_FAILURE() << "rank 0:\n" << r0.output() << "\nrank 1:\n" << r1.output();
  return {c0, c1};
}

torch::OrderedDict<std::string, torch::Tensor> parameters_of(const std::string& run, const Json& cfg) {
  auto model = build_world_model(run_config(cfg));
  load_checkpoint(run + "/checkpoint.pt", *model, nullptr);
  torch::OrderedDict<std::string, torch::Tensor> out;
  for (const auto& p : model->named_parameters()) out.insert(p.key(), p.value().detach().clone());
  for (const auto& b : model->named_buffers()) out.insert(b.key(), b.value().detach().clone());
  return out;
}

// One process with config `single` into DIR/one and two ranks with `split` into DIR/two; their
// metrics logs (rank 0 alone logs). A run that fails fails the test.
std::pair<std::vector<Json>, std::vector<Json>> one_and_two_ranks(const std::string& dir, const Json& single,
                                                                  const Json& split) {
  save_json(dir + "/single.json", single);
  save_json(dir + "/split.json", split);
  {
    test::Child one(train_argv(dir + "/one", dir + "/single.json", false), dir + "/one.log");
    if (one.wait(300) != 0) ADD_FAILURE() << one.output();
  }
  train_two_ranks(dir + "/two", dir + "/split.json", false, dir + "/two");
  return {MetricsLog(dir + "/one/metrics.jsonl").read(), MetricsLog(dir + "/two/metrics.jsonl").read()};
}

// Checks the two logs' `steps` losses (and stages) step by step, to 1e-4 of the loss; returns
// the largest relative difference.
double loss_gap(const std::vector<Json>& la, const std::vector<Json>& lb, size_t steps) {
  EXPECT_EQ(la.size(), steps);
  EXPECT_EQ(lb.size(), steps) << "rank 0 alone logs";
  double gap = 0;
  for (size_t i = 0; i < std::min(la.size(), lb.size()); ++i) {
    const double a = la[i]["loss"], b = lb[i]["loss"];
    EXPECT_EQ(la[i].value("stage", ""), lb[i].value("stage", "")) << "step " << i + 1;
    EXPECT_NEAR(a, b, 1e-4 * std::abs(a)) << "step " << i + 1 << " " << la[i].value("stage", "");
    gap = std::max(gap, std::abs(a - b) / std::abs(a));
  }
  return gap;
}

// The pids of the gcq ranks, by rank, that torchrun started into `run` at its `restart`
// (TORCHELASTIC_RESTART_COUNT), read from /proc; ranks that ended are left out.
std::map<int, pid_t> torchrun_ranks(const std::string& run, int restart) {
  auto text = [](const fs::path& p) {
    std::ifstream f(p);
    return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  };
  std::map<int, pid_t> ranks;
  std::error_code ec;
  for (fs::directory_iterator it("/proc", ec), end; !ec && it != end; it.increment(ec)) {
    const std::string pid = it->path().filename();
    if (pid.find_first_not_of("0123456789") != std::string::npos) continue;
    const auto cmd = text(it->path() / "cmdline");  // arguments, each ended by '\0'
    if (cmd.rfind(std::string(GCQ_CLI_PATH) + '\0', 0) != 0 || cmd.find('\0' + run + '\0') == std::string::npos) continue;
    std::map<std::string, std::string> env;
    std::stringstream vars(text(it->path() / "environ"));
    for (std::string v; std::getline(vars, v, '\0');)
      if (const auto eq = v.find('='); eq != std::string::npos) env[v.substr(0, eq)] = v.substr(eq + 1);
    if (env.count("RANK") && env["TORCHELASTIC_RESTART_COUNT"] == std::to_string(restart))
      ranks[std::stoi(env["RANK"])] = std::stoi(pid);
  }
  return ranks;
}

}  // namespace

TEST(Distributed, TheLaunchVariablesAreChecked) {
  auto env_of = [](std::map<std::string, std::string> vars) {
    return [vars](const char* k) -> const char* {
      auto it = vars.find(k);
      return it == vars.end() ? nullptr : it->second.c_str();
    };
  };
  EXPECT_EQ(dist::launch_environment(env_of({})).world, 1);
  const auto e = dist::launch_environment(
      env_of({{"RANK", "1"}, {"WORLD_SIZE", "4"}, {"LOCAL_RANK", "1"}, {"MASTER_ADDR", "node0"}, {"MASTER_PORT", "29500"},
              {"TORCHELASTIC_USE_AGENT_STORE", "True"}}));
  EXPECT_EQ(e.rank, 1);
  EXPECT_EQ(e.world, 4);
  EXPECT_EQ(e.addr, "node0");
  EXPECT_EQ(e.port, 29500);
  EXPECT_TRUE(e.agent_store);
  EXPECT_NE(error_of([&] { dist::launch_environment(env_of({{"WORLD_SIZE", "2"}, {"RANK", "0"}})); })
                .find("MASTER_ADDR is not set"),
            std::string::npos);
  EXPECT_NE(error_of([&] {
              dist::launch_environment(env_of({{"WORLD_SIZE", "2"}, {"RANK", "2"}, {"MASTER_ADDR", "h"}, {"MASTER_PORT", "1"}}));
            }).find("RANK = '2': expected an integer in [0, 1]"),
            std::string::npos);
  EXPECT_NE(error_of([&] { dist::launch_environment(env_of({{"WORLD_SIZE", "two"}})); }).find("WORLD_SIZE = 'two'"),
            std::string::npos);
  EXPECT_EQ(dist::launch_environment(env_of({{"TORCHELASTIC_RESTART_COUNT", "2"}})).restarts, 2);
  EXPECT_NE(error_of([&] { dist::launch_environment(env_of({{"TORCHELASTIC_RESTART_COUNT", "-1"}})); })
                .find("TORCHELASTIC_RESTART_COUNT = '-1': expected an integer in [0, "),
            std::string::npos);
  EXPECT_FALSE(dist::active());
}

TEST(Distributed, ARestartedTrainerResumesTheCheckpointOrStartsAfresh) {
  // What torchrun's restart count (TORCHELASTIC_RESTART_COUNT) does to one process: with no
  // checkpoint yet it starts afresh; with one it resumes (here: a finished run, nothing to do)
  // where a first start without --resume is refused; a bad count is a one-line error.
  const auto dir = test::temp_dir("restarted");
  save_json(dir + "/cfg.json", distributed_config(3, 2));
  const std::string args = "train --threads 1 --run " + dir + "/run --config " + dir + "/cfg.json";
  const auto fresh = test::gcq_cli(args, "TORCHELASTIC_RESTART_COUNT=1");
  ASSERT_EQ(fresh.code, 0) << fresh.out;
  EXPECT_NE(fresh.out.find("torchrun restart 1 (TORCHELASTIC_RESTART_COUNT): no checkpoint yet, starting afresh"),
            std::string::npos)
      << fresh.out;
  const auto again = test::gcq_cli(args, "TORCHELASTIC_RESTART_COUNT=2");
  EXPECT_EQ(again.code, 0) << again.out;
  EXPECT_NE(again.out.find("resuming " + dir + "/run/checkpoint.pt"), std::string::npos) << again.out;
  EXPECT_NE(again.out.find("is already trained"), std::string::npos) << again.out;
  const auto first = test::gcq_cli(args, "TORCHELASTIC_RESTART_COUNT=0");
  EXPECT_NE(first.code, 0);
  EXPECT_NE(first.out.find("already holds a checkpoint: pass --resume"), std::string::npos) << first.out;
  const auto bad = test::gcq_cli(args, "TORCHELASTIC_RESTART_COUNT=one");
  EXPECT_NE(bad.code, 0);
  EXPECT_EQ(std::count(bad.out.begin(), bad.out.end(), '\n'), 1) << bad.out;
  EXPECT_NE(bad.out.find("environment variable TORCHELASTIC_RESTART_COUNT = 'one'"), std::string::npos) << bad.out;
  fs::remove_all(dir);
}

TEST(Distributed, TwoRanksTrainTheModelOneProcessTrainsWithTheirWholeBatch) {
  // Two ranks of batch 2 against one process of batch 4: the same clips (every rank draws the
  // whole batch and takes its share), LatentNorm's and the rarity weight's statistics over the
  // whole batch, gradients averaged. Equal up to the order of floating-point sums.
  const auto dir = test::temp_dir("equal");
  const auto single = distributed_config(6, 4), split = distributed_config(6, 2);
  const auto [la, lb] = one_and_two_ranks(dir, single, split);
  // The losses are the sharp check: step 1's already differs when a batch statistic is a
  // share's instead of the whole batch's, the later ones when the gradients are not averaged.
  const double losses = loss_gap(la, lb, 6);
  ASSERT_FALSE(HasFailure());
  const auto pa = parameters_of(dir + "/one", single), pb = parameters_of(dir + "/two", split);
  // Adam turns the rounding noise of gradients that are zero but for rounding (a bias just
  // before LatentNorm, which takes the batch mean away) into whole steps, so single
  // parameters may differ by a few learning-rate steps; measured against how far training
  // moved the parameters, the two runs must agree.
  torch::manual_seed(single["train"]["seed"].get<int64_t>());  // the trainer's start
  auto start = build_world_model(run_config(single));
  double diff = 0, moved = 0, worst = 0;
  std::string where;
  for (const auto& p : start->named_parameters()) {
    const auto d = pa[p.key()] - pb[p.key()];
    diff += d.pow(2).sum().item<double>();
    moved += (pa[p.key()] - p.value()).pow(2).sum().item<double>();
    if (d.abs().max().item<double>() > worst) worst = d.abs().max().item<double>(), where = p.key();
  }
  const double relative = std::sqrt(diff / moved);
  EXPECT_LT(relative, 0.1) << "the runs' parameters differ by this fraction of how far training moved them";
  std::cout << "[ distributed ] 2 ranks x batch 2 vs 1 process x batch 4: losses differ by at most " << losses
            << " (relative); parameters by " << relative
            << " of their movement; largest difference " << worst << " (" << where << ")\n";
  fs::remove_all(dir);
}

TEST(Distributed, TheTwoStageBaselinesTrainOnTwoRanksAsOneProcessWithTheirWholeBatch) {
  // vq-transformer: a VQ tokenizer for 4 steps (k-means start on the first batch, EMA updates,
  // dead-code restarts every 2 steps: the codebook follows the whole batch's latents), then the
  // dynamics on the frozen codes. Two ranks of batch 2 against one process of batch 4.
  const auto dir = test::temp_dir("two_stage");
  const Json stage = {{"model", {{"kind", "vq-transformer"}}},
                      {"baseline", {{"tokenizer_steps", 4}, {"width", 16}, {"heads", 2}, {"depth", 1}}},
                      {"vq", {{"codes", 16}, {"restart_every", 2}, {"restart_below", 2}}}};
  Json single = distributed_config(7, 4), split = distributed_config(7, 2);
  schema().merge(single, stage, "test");
  schema().merge(split, stage, "test");
  const auto [la, lb] = one_and_two_ranks(dir, single, split);
  const double losses = loss_gap(la, lb, 7);
  ASSERT_FALSE(HasFailure());
  EXPECT_EQ(la.front()["stage"], "tokenizer");
  EXPECT_EQ(la.back()["stage"], "dynamics");
  // The codebooks: the same k-means start, updates and restarts.
  auto load = [](const std::string& run, const Json& cfg) {
    auto w = make_world_model(run_config(cfg));
    load_checkpoint(run + "/checkpoint.pt", w->module(), nullptr);
    std::map<std::string, torch::Tensor> out;
    for (const auto& b : w->module().named_buffers()) out[b.key()] = b.value().clone();
    for (const auto& p : w->module().named_parameters()) out[p.key()] = p.value().detach().clone();
    return out;
  };
  const auto pa = load(dir + "/one", single), pb = load(dir + "/two", split);
  int64_t compared = 0;
  for (const auto& [name, a] : pa) {
    if (name.find("embed") == std::string::npos && name.find("restarts") == std::string::npos) continue;
    const auto& b = pb.at(name);
    if (a.is_floating_point())
      EXPECT_LT((a - b).abs().max().item<double>(), 1e-3 * std::max(1.0, a.abs().max().item<double>())) << name;
    else
      EXPECT_TRUE(torch::equal(a, b)) << name << ": " << a << " vs " << b;
    ++compared;
  }
  EXPECT_GE(compared, 2) << "the VQ codebook's buffers (embed, restarts)";
  std::cout << "[ distributed ] vq-transformer, 2 ranks x batch 2 vs 1 process x batch 4: losses differ by at most "
            << losses << " (relative)\n";
  fs::remove_all(dir);
}

TEST(Distributed, ARankThatDiesEndsTheOthersWithAnError) {
  const auto dir = test::temp_dir("die");
  save_json(dir + "/cfg.json", distributed_config(100000, 2));
  const int port = free_port();
  test::Child r0(train_argv(dir + "/run", dir + "/cfg.json", false), dir + "/rank0.log", rank_env(0, 2, port));
  test::Child r1(train_argv(dir + "/run", dir + "/cfg.json", false), dir + "/rank1.log", rank_env(1, 2, port));
  const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(300);
  while (test::logged_steps(dir + "/run") < 2 && r0.poll() < 0 && std::chrono::steady_clock::now() < end)
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  ASSERT_GE(test::logged_steps(dir + "/run"), 2) << r0.output() << r1.output();
  ::kill(r1.pid(), SIGKILL);
  r1.wait(10);
  const auto t0 = std::chrono::steady_clock::now();
  const int code = r0.wait(60);
  const double took = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  EXPECT_EQ(code, 1) << r0.output();
  EXPECT_NE(r0.output().find("a collective with the other ranks failed"), std::string::npos) << r0.output();
  std::cout << "[ distributed ] rank 0 ended " << took << " s after rank 1 was killed\n";
  fs::remove_all(dir);
}

TEST(Distributed, AStoppedTwoRankRunResumesToTheUninterruptedOne) {
  // SIGTERM reaches one rank; both stop at the same step (they agree each step), rank 0 writes
  // the checkpoint, and two ranks resumed from it end bit-identical to two that ran through.
  const auto dir = test::temp_dir("resume");
  const auto cfg = distributed_config(12, 2);
  save_json(dir + "/cfg.json", cfg);
  const auto through = train_two_ranks(dir + "/through", dir + "/cfg.json", false, dir + "/through");
  ASSERT_EQ(through.first, 0);
  {
    const int port = free_port();
    test::Child r0(train_argv(dir + "/stopped", dir + "/cfg.json", false), dir + "/s0.log", rank_env(0, 2, port));
    test::Child r1(train_argv(dir + "/stopped", dir + "/cfg.json", false), dir + "/s1.log", rank_env(1, 2, port));
    const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(300);
    while (test::logged_steps(dir + "/stopped") < 4 && r0.poll() < 0 && std::chrono::steady_clock::now() < end)
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    ::kill(r1.pid(), SIGTERM);
    EXPECT_EQ(r1.wait(60), 128 + SIGTERM) << r1.output();
    EXPECT_EQ(r0.wait(60), 128 + SIGTERM) << r0.output();
    EXPECT_NE(r0.output().find("stopped by SIGTERM at step"), std::string::npos) << r0.output();
  }
  auto model = build_world_model(run_config(cfg));
  const int64_t at = load_checkpoint(dir + "/stopped/checkpoint.pt", *model, nullptr).step;
  EXPECT_GE(at, 4);
  EXPECT_LT(at, 12);
  const auto resumed = train_two_ranks(dir + "/stopped", dir + "/cfg.json", true, dir + "/resumed");
  ASSERT_EQ(resumed.first, 0);
  const auto pa = parameters_of(dir + "/through", cfg), pb = parameters_of(dir + "/stopped", cfg);
  for (const auto& p : pa) EXPECT_TRUE(torch::equal(p.value(), pb[p.key()])) << p.key();
  fs::remove_all(dir);
}

TEST(Distributed, TorchrunLaunchesTheRanks) {
  const auto found = test::shell("command -v torchrun");
  if (found.code != 0) GTEST_SKIP() << "torchrun (Debian's python3-torch) is not installed";
  const auto dir = test::temp_dir("torchrun");
  const auto cfg = distributed_config(4, 2);
  save_json(dir + "/cfg.json", cfg);
  // Debian 12's torchrun fails at start under its default output options; --redirects and
  // --tee with a --log_dir avoid that path (docs/distributed.md).
  const auto r = test::shell("GLOO_SOCKET_IFNAME=lo torchrun --nnodes 1 --nproc_per_node 2 --master_port " +
                             std::to_string(free_port()) + " --redirects 2 --tee 2 --log_dir " + dir +
                             "/logs --no_python " + GCQ_CLI_PATH + " train --threads 1 --run " + dir +
                             "/run --config " + dir + "/cfg.json --dist-timeout 20");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("data-parallel over 2 ranks"), std::string::npos) << r.out;
  EXPECT_EQ(test::logged_steps(dir + "/run"), 4);
  const auto manual = train_two_ranks(dir + "/manual", dir + "/cfg.json", false, dir + "/manual");
  ASSERT_EQ(manual.first, 0);
  const auto pa = parameters_of(dir + "/run", cfg), pb = parameters_of(dir + "/manual", cfg);
  for (const auto& p : pa) EXPECT_TRUE(torch::equal(p.value(), pb[p.key()])) << p.key();
  fs::remove_all(dir);
}

TEST(Distributed, TorchrunRestartsAKilledGroupFromItsLastCheckpoint) {
  // torchrun --max_restarts 2, and two ranks killed with SIGKILL: rank 0 (the folder's writer
  // and lock holder) after step 4, then rank 1 of the restarted group after step 11. Each time
  // torchrun restarts the group, which resumes the last checkpoint by itself; the run ends
  // with the metrics log and the parameters of two ranks that ran through, bit for bit.
  const auto found = test::shell("command -v torchrun");
  if (found.code != 0) GTEST_SKIP() << "torchrun (Debian's python3-torch) is not installed";
  const std::string torchrun = found.out.substr(0, found.out.find('\n'));
  const auto dir = test::temp_dir("elastic");
  const int64_t steps = 18;
  const auto cfg = distributed_config(steps, 2);  // a checkpoint every 3 steps
  save_json(dir + "/cfg.json", cfg);
  const auto through = train_two_ranks(dir + "/through", dir + "/cfg.json", false, dir + "/through");
  ASSERT_EQ(through.first, 0);
  const std::string run = dir + "/run";
  std::vector<std::string> argv = {torchrun, "--nnodes", "1", "--nproc_per_node", "2", "--max_restarts", "2",
                                   "--monitor_interval", "1", "--master_port", std::to_string(free_port()),
                                   "--redirects", "2", "--tee", "2", "--log_dir", dir + "/logs", "--no_python"};
  for (const auto& a : train_argv(run, dir + "/cfg.json", false)) argv.push_back(a);
  test::Child group(argv, dir + "/torchrun.log", {{"GLOO_SOCKET_IFNAME", "lo"}});
  struct Kill {
    int restart, rank;
    int64_t after;
  };
  std::vector<int64_t> logged_at_kill;
  for (const Kill k : {Kill{0, 0, 4}, Kill{1, 1, 11}}) {
    const auto end = std::chrono::steady_clock::now() + std::chrono::seconds(300);
    pid_t pid = -1;
    while (pid < 0 && group.poll() < 0 && std::chrono::steady_clock::now() < end) {
      if (test::logged_steps(run) >= k.after) {
        const auto ranks = torchrun_ranks(run, k.restart);
        if (ranks.count(k.rank)) pid = ranks.at(k.rank);
      }
      if (pid < 0) std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    ASSERT_GT(pid, 0) << "restart " << k.restart << ": rank " << k.rank << " never passed step " << k.after << "\n"
                      << group.output();
    logged_at_kill.push_back(test::logged_steps(run));
    ASSERT_EQ(::kill(pid, SIGKILL), 0);
  }
  ASSERT_EQ(group.wait(300), 0) << group.output();
  const auto out = group.output();
  // Rank 0 of each restarted group says where it resumed.
  std::vector<int64_t> resumed;
  for (size_t at = out.find("resuming at step "); at != std::string::npos; at = out.find("resuming at step ", at + 1))
    resumed.push_back(std::stoll(out.substr(at + 17)));
  EXPECT_NE(out.find("torchrun restart 1 (TORCHELASTIC_RESTART_COUNT): resuming"), std::string::npos) << out;
  EXPECT_NE(out.find("torchrun restart 2 (TORCHELASTIC_RESTART_COUNT): resuming"), std::string::npos) << out;
  ASSERT_EQ(resumed.size(), 2u) << out;
  EXPECT_GE(resumed[0], 3);  // the checkpoint at step 3 was there when rank 0 died
  EXPECT_GE(resumed[1], 9);
  for (const int64_t r : resumed) EXPECT_EQ(r % 3, 0) << "a checkpoint step";
  // Nothing lost, nothing twice: the log holds steps 1 to 18 once each, every figure (but the
  // wall-clock seconds) equal to the uninterrupted run's.
  auto la = MetricsLog(dir + "/through/metrics.jsonl").read(), lb = MetricsLog(run + "/metrics.jsonl").read();
  ASSERT_EQ(la.size(), static_cast<size_t>(steps));
  ASSERT_EQ(lb.size(), static_cast<size_t>(steps));
  for (size_t i = 0; i < la.size(); ++i) {
    la[i].erase("seconds");
    lb[i].erase("seconds");
    EXPECT_EQ(la[i], lb[i]) << "step " << i + 1;
  }
  const auto pa = parameters_of(dir + "/through", cfg), pb = parameters_of(run, cfg);
  for (const auto& p : pa) EXPECT_TRUE(torch::equal(p.value(), pb[p.key()])) << p.key();
  std::cout << "[ distributed ] torchrun --max_restarts 2: rank 0 killed at logged step " << logged_at_kill[0]
            << ", resumed at " << resumed[0] << "; rank 1 killed at logged step " << logged_at_kill[1]
            << ", resumed at " << resumed[1] << "; " << steps << " logged steps and the parameters equal the "
            << "uninterrupted run's\n";
  fs::remove_all(dir);
}
