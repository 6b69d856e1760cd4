// Time per planning step against the distance to the goal and the maze size, for the model
// planner (routes weighed by the validity head), the greedy step (Eq. 11; also with the goal
// quantized jointly), the free-space map planner, the sight planner and LRTA* on the code torus. Two timings per case: the whole step
// with the world model reading the observation (encoder + matching; an untrained default
// model, which costs the same as a trained one), and the planner's own decision with an
// oracle reader of codes (so the model's cost does not hide how the decision scales).
// Usage: bench_planning [--threads N] [--episodes E]
#include <chrono>
#include <cstring>
#include <iostream>
#include <map>

#include "gcq/core/common.h"
#include "gcq/eval/evaluate.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/readers.h"
#include "gcq/train/train.h"
#include "oracle.h"

using namespace gcq;

namespace {

// The agent's true cell on the torus, at (row + 1, col + 1).
CodeReader oracle(const MazeEnv& env, const Codebook& cb, const ActionMap& map) { return test::oracle(env, cb, map, 1, 1); }
CodeDrawer oracle_drawer(const MazeEnv& env, const Codebook& cb, const ActionMap& map) {
  return test::oracle_drawer(env, cb, map, 1, 1);
}

}  // namespace

int main(int argc, char** argv) {
  int threads = 0;
  int64_t episodes = 12;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--threads") && i + 1 < argc) threads = std::atoi(argv[++i]);
    else if (!std::strcmp(argv[i], "--episodes") && i + 1 < argc) episodes = std::atoll(argv[++i]);
    else {
      std::cerr << "usage: bench_planning [--threads N] [--episodes E]\n";
      return 2;
    }
  }
  setup_threads(threads);
  Json cfg = schema().defaults();
  torch::manual_seed(0);
  auto model = build_world_model(cfg);
  model->eval();
  const auto map = model_action_map(cfg);
  const auto& cb = model->quantizer().codebook();
  {  // warm up: the first encodings pay for allocation
    MazeEnv warm(MazeConfig{});
    warm.reset(1, 1);
    for (int i = 0; i < 20; ++i) frame_codes(model, warm.observation().unsqueeze(0));
  }
  // The model planner's judge: an untrained validity head (it costs what a fitted one does).
  const int64_t S = run_config(cfg).model.static_modules;
  const auto model_judge = model_move_judge(ValidityHead(S, cb.size(), cb.side(), map.num_actions()));
  const std::vector<std::string> planners = {"model", "greedy", "map", "sight", "lrta"};
  std::cout << "planning step time (ms), " << episodes << " episodes per maze size, budget 40 steps\n";
  std::cout << "cells | distance";
  for (const auto& p : planners) std::cout << " | " << p << "+model";
  std::cout << " | greedy-joint+model";
  for (const auto& p : planners) std::cout << " | " << p << " decision";
  std::cout << "\n";
  const size_t columns = 2 * planners.size() + 1;
  for (int64_t cells : {5, 7, 9, 11}) {
    MazeConfig mc;
    mc.cells = cells;
    mc.image = 32;
    MazeWorld world(mc);  // the Environment planners act in
    MazeEnv& env = world.env();
    const auto read = oracle(env, cb, map);
    const auto draw = oracle_drawer(env, cb, map);
    const auto judge = test::oracle_judge(env, cb, map, 1, 1);
    // Buckets of BFS distance: short (<= cells), long (> cells).
    std::map<std::string, std::vector<double>> sums;
    std::map<std::string, int64_t> counts;
    for (int64_t e = 0; e < episodes; ++e) {
      env.reset(5000 + e, 17 + e);
      const Cell start = env.agent();
      const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
      const std::string bucket = env.maze().distance(start, env.goal()) <= cells ? "short" : "long";
      std::vector<double> t;
      for (const auto& p : planners) {
        env.set_agent(start);
        t.push_back(plan_with_model(model, map, world, goal_obs, {p, 40}, model_judge).seconds_per_step);
      }
      env.set_agent(start);  // greedy quantizing the goal jointly with the current observation
      t.push_back(plan_with_model(model, map, world, goal_obs, {"greedy", 40, 1, "joint"}).seconds_per_step);
      for (const auto& p : planners) {
        // Oracle decisions are microseconds: repeat the episode to time them.
        const auto t0 = std::chrono::steady_clock::now();
        int64_t steps = 0;
        for (int rep = 0; rep < 20; ++rep) {
          env.set_agent(start);
          steps += std::max<int64_t>(1, plan_episode(read, cb, map, world, goal_obs, {p, 40}, draw, nullptr, judge).steps);
        }
        t.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / double(steps));
      }
      auto& sum = sums[bucket];
      sum.resize(columns, 0.0);
      for (size_t k = 0; k < columns; ++k) sum[k] += t[k];
      ++counts[bucket];
    }
    for (const auto& [bucket, sum] : sums) {
      const double n = static_cast<double>(counts[bucket]);
      std::printf("%5lld | %-8s", static_cast<long long>(cells), bucket.c_str());
      for (size_t k = 0; k < columns; ++k) std::printf(k <= planners.size() ? " | %8.2f" : " | %8.4f", 1e3 * sum[k] / n);
      std::printf("\n");
    }
  }
  std::cout << "(oracle decisions include rendering the observation and locating the agent by colour)\n";
  return 0;
}
