// Planning and inverse modeling on the code torus, with an oracle reader of codes (the
// agent's true cell placed on the torus), so the planners themselves are what is tested.
#include <gtest/gtest.h>

#include <iostream>

#include "gcq/common.h"
#include "gcq/planning.h"
#include "gcq/train.h"
#include "oracle.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

namespace {

Json small_config() {
  Json cfg = schema().defaults();
  cfg["model"]["static_modules"] = 2;
  cfg["model"]["moving_modules"] = 2;
  return cfg;
}

// Codes of the agent's cell: moving module m at (row + 3 + m, col + 2) on the torus.
CodeReader oracle(const MazeEnv& env, const Codebook& cb, const ActionMap& map) { return test::oracle(env, cb, map, 3, 2, 1); }

}  // namespace

TEST(Planning, RecoverActionsInvertsShifts) {
  const Json cfg = small_config();
  const auto map = maze_action_map(cfg);
  Codebook cb(codebook_config(cfg));
  torch::manual_seed(3);
  auto actions = torch::randint(5, {1, 40}, torch::kInt64);
  auto base = torch::randint(cb.size(), {1, map.num_modules()}, torch::kInt64);
  auto codes = trajectory_indices(cb, base, map.cumulative_shifts(actions, cb.side()))[0];  // (41, M)
  EXPECT_TRUE(torch::equal(recover_actions(cb, map, codes), actions[0]));
  EXPECT_NE(error_of([&] { recover_actions(cb, map, torch::zeros({3, 1}, torch::kInt64)); }).find("codes must be (T, M = 4)"),
            std::string::npos);
}

TEST(Planning, LrtaAndMapReachEveryGoalAndGreedyStopsAtWalls) {
  const Json cfg = small_config();
  const auto map = maze_action_map(cfg);
  Codebook cb(codebook_config(cfg));
  MazeConfig mc;
  MazeEnv env(mc);
  const auto read = oracle(env, cb, map);
  int64_t lrta_ok = 0, greedy_ok = 0, greedy_blocked = 0, map_ok = 0, sight_ok = 0, sight_within = 0;
  double lrta_ratio = 0, map_ratio = 0, sight_ratio = 0;
  const int64_t pairs = 30;
  for (int64_t i = 0; i < pairs; ++i) {
    for (const char* planner : {"lrta", "greedy", "map", "sight"}) {
      env.reset(100 + i, 7 + i);
      const Cell start = env.agent();
      env.set_agent(env.goal());
      auto goal_obs = env.observation();
      env.set_agent(start);
      auto ep = plan_episode(read, cb, map, env, goal_obs, {planner, 400});
      EXPECT_EQ(ep.route.front(), start);
      EXPECT_EQ(ep.route.size(), static_cast<size_t>(ep.steps + 1));
      if (std::string(planner) == "sight") {
        sight_ok += ep.success;
        if (ep.success) {
          EXPECT_GE(ep.steps, ep.shortest);
          const double r = ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
          sight_ratio += r;
          sight_within += r <= 1.5;
        }
      } else if (std::string(planner) == "map") {
        map_ok += ep.success;
        if (ep.success) {
          EXPECT_GE(ep.steps, ep.shortest);
          map_ratio += ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
        }
      } else if (std::string(planner) == "lrta") {
        lrta_ok += ep.success;
        if (ep.success) {
          EXPECT_GE(ep.steps, ep.shortest);
          lrta_ratio += ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
        }
      } else {
        greedy_ok += ep.success;
        // The greedy step stops at the goal or at a wall it would keep pushing against.
        if (!ep.success) greedy_blocked += ep.stuck;
        if (ep.success) {
          EXPECT_EQ(ep.steps, ep.shortest);  // a straight route that was open
        }
      }
    }
  }
  EXPECT_EQ(lrta_ok, pairs);
  EXPECT_EQ(map_ok, pairs);
  EXPECT_EQ(sight_ok, pairs);
  // Seeing walls once it has met one: shorter routes than finding every wall by contact.
  EXPECT_LT(sight_ratio, map_ratio);
  std::cout << "oracle codes, 7x7 perfect mazes: sight " << sight_ok << "/" << pairs << ", path "
            << sight_ratio / double(std::max<int64_t>(sight_ok, 1)) << "x shortest, " << sight_within << " within 1.5x; lrta " << lrta_ok << "/" << pairs << ", path "
            << lrta_ratio / double(std::max<int64_t>(lrta_ok, 1)) << "x shortest; map " << map_ok << "/" << pairs << ", path "
            << map_ratio / double(std::max<int64_t>(map_ok, 1)) << "x; greedy " << greedy_ok << "/" << pairs << "\n";
  EXPECT_LT(greedy_ok, pairs);  // perfect mazes put most goals behind walls
  EXPECT_EQ(greedy_ok + greedy_blocked, pairs);
}

TEST(Planning, BadPlannerAndGoalImageAreErrors) {
  const Json cfg = small_config();
  const auto map = maze_action_map(cfg);
  Codebook cb(codebook_config(cfg));
  MazeEnv env(MazeConfig{});
  env.reset(1, 1);
  const auto read = oracle(env, cb, map);
  EXPECT_NE(error_of([&] { plan_episode(read, cb, map, env, env.observation(), {"astar", 10}); }).find("'astar'"),
            std::string::npos);
  torch::manual_seed(0);
  auto model = build_world_model(cfg);
  EXPECT_NE(error_of([&] { frame_codes(model, torch::zeros({1, 16, 16, 3}, torch::kUInt8)); })
                .find("expected observations (N, 32, 32, 3), got (1, 16, 16, 3)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { frame_codes(model, torch::zeros({1, 32, 32, 4}, torch::kUInt8)); }).find("got (1, 32, 32, 4)"),
            std::string::npos);
}
