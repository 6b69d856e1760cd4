// Time per planning step against the distance to the goal and the maze size, for the
// greedy step (Eq. 11; also with the goal quantized jointly), the free-space map planner, the sight planner and
// LRTA* on the code torus. Two timings per case: the whole step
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
  std::cout << "planning step time (ms), " << episodes << " episodes per maze size, budget 40 steps\n";
  std::cout << "cells | distance | greedy+model | map+model | sight+model | lrta+model | greedy-joint+model | greedy decision | "
               "map decision | sight decision | lrta decision\n";
  for (int64_t cells : {5, 7, 9, 11}) {
    MazeConfig mc;
    mc.cells = cells;
    mc.image = 32;
    MazeWorld world(mc);  // the Environment planners act in
    MazeEnv& env = world.env();
    const auto read = oracle(env, cb, map);
    const auto draw = oracle_drawer(env, cb, map);
    // Buckets of BFS distance: short (<= cells), long (> cells).
    std::map<std::string, std::vector<double>> sums;
    std::map<std::string, int64_t> counts;
    for (int64_t e = 0; e < episodes; ++e) {
      env.reset(5000 + e, 17 + e);
      const Cell start = env.agent();
      const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
      const std::string bucket = env.maze().distance(start, env.goal()) <= cells ? "short" : "long";
      std::vector<double> t;
      for (const char* p : {"greedy", "map", "sight", "lrta"}) {
        env.set_agent(start);
        t.push_back(plan_with_model(model, map, world, goal_obs, {p, 40}).seconds_per_step);
      }
      env.set_agent(start);  // greedy quantizing the goal jointly with the current observation
      t.push_back(plan_with_model(model, map, world, goal_obs, {"greedy", 40, 1, "joint"}).seconds_per_step);
      for (const char* p : {"greedy", "map", "sight", "lrta"}) {
        env.set_agent(start);
        // Oracle decisions are microseconds: repeat the episode to time them.
        const auto t0 = std::chrono::steady_clock::now();
        int64_t steps = 0;
        for (int rep = 0; rep < 20; ++rep) {
          env.set_agent(start);
          steps += std::max<int64_t>(1, plan_episode(read, cb, map, world, goal_obs, {p, 40}, draw).steps);
        }
        t.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / double(steps));
      }
      auto& s = sums[bucket];
      s.resize(9, 0.0);
      for (int k = 0; k < 9; ++k) s[k] += t[k];
      ++counts[bucket];
    }
    for (const auto& [bucket, s] : sums) {
      const double n = static_cast<double>(counts[bucket]);
      std::printf("%5lld | %-8s | %12.2f | %9.2f | %11.2f | %10.2f | %18.2f | %15.4f | %12.4f | %14.4f | %13.4f\n",
                  static_cast<long long>(cells), bucket.c_str(), 1e3 * s[0] / n, 1e3 * s[1] / n, 1e3 * s[2] / n,
                  1e3 * s[3] / n, 1e3 * s[4] / n, 1e3 * s[5] / n, 1e3 * s[6] / n, 1e3 * s[7] / n, 1e3 * s[8] / n);
    }
  }
  std::cout << "(oracle decisions include rendering the observation and locating the agent by colour)\n";
  return 0;
}
