// Planning and inverse modeling on the code torus, with an oracle reader of codes (the
// agent's true cell placed on the torus), so the planners themselves are what is tested.
#include <gtest/gtest.h>

#include <iostream>
#include <map>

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
CodeDrawer oracle_drawer(const MazeEnv& env, const Codebook& cb, const ActionMap& map) {
  return test::oracle_drawer(env, cb, map, 3, 2, 1);
}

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

TEST(Planning, LrtaMapAndSightReachEveryGoalAndGreedyStopsAtWalls) {
  const Json cfg = small_config();
  const auto map = maze_action_map(cfg);
  Codebook cb(codebook_config(cfg));
  MazeConfig mc;
  MazeEnv env(mc);
  const auto read = oracle(env, cb, map);
  const auto draw = oracle_drawer(env, cb, map);
  struct Tally {
    int64_t ok = 0, within = 0, stuck = 0;
    double ratio = 0;
    double mean() const { return ratio / double(std::max<int64_t>(ok, 1)); }
  };
  // "sight" three times: with the drawer (the world model's drawings give the side of the
  // guessed axis), without one (it guesses a side and corrects it by its moves), and with a
  // drawer that draws every move on the wrong side (its moves must correct the drawing).
  const CodeDrawer mirrored = [&](const torch::Tensor& codes) {
    auto f = draw(codes);  // actions in order: stay, up, down, left, right
    return torch::stack({f[0], f[2], f[1], f[4], f[3]});
  };
  std::map<std::string, Tally> tally;
  const int64_t pairs = 30;
  for (int64_t i = 0; i < pairs; ++i) {
    for (const std::string variant : {"lrta", "greedy", "map", "sight", "sight without drawer", "sight mirrored"}) {
      const std::string planner = variant.substr(0, variant.find(' '));
      env.reset(100 + i, 7 + i);
      const Cell start = env.agent();
      env.set_agent(env.goal());
      auto goal_obs = env.observation();
      env.set_agent(start);
      const CodeDrawer drawer = variant == "sight" ? draw : variant == "sight mirrored" ? mirrored : CodeDrawer();
      auto ep = plan_episode(read, cb, map, env, goal_obs, {planner, 400}, drawer);
      EXPECT_EQ(ep.route.front(), start);
      EXPECT_EQ(ep.route.size(), static_cast<size_t>(ep.steps + 1));
      auto& t = tally[variant];
      t.ok += ep.success;
      t.stuck += !ep.success && ep.stuck;
      if (!ep.success) continue;
      EXPECT_GE(ep.steps, ep.shortest) << variant;
      if (planner == "greedy") EXPECT_EQ(ep.steps, ep.shortest);  // a straight route that was open
      const double r = ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
      t.ratio += r;
      t.within += r <= 1.5;
    }
  }
  for (const char* v : {"lrta", "map", "sight", "sight without drawer", "sight mirrored"}) EXPECT_EQ(tally[v].ok, pairs) << v;
  // Seeing walls: shorter routes than finding every wall by contact, and within the target
  // of 1.5x the shortest path on average.
  EXPECT_LT(tally["sight"].mean(), tally["map"].mean());
  EXPECT_LT(tally["sight"].mean(), 1.5);
  EXPECT_LT(tally["sight without drawer"].mean(), 1.5);
  // A contradicted guess flips its side at once, so a wrong drawing stays cheap (measured
  // 1.17x with the flip, 1.36x without it).
  EXPECT_LT(tally["sight mirrored"].mean(), 1.25);
  EXPECT_LE(tally["sight"].mean(), tally["sight mirrored"].mean());  // a right drawing helps
  std::cout << "oracle codes, 7x7 perfect mazes:";
  for (const auto& [v, t] : tally)
    std::cout << " " << v << " " << t.ok << "/" << pairs << " at " << t.mean() << "x (" << t.within << " within 1.5x);";
  std::cout << "\n";
  EXPECT_LT(tally["greedy"].ok, pairs);  // perfect mazes put most goals behind walls
  EXPECT_EQ(tally["greedy"].ok + tally["greedy"].stuck, pairs);
}

// The paper's step where the straight line on the cognitive map is open: in a maze with
// every inner wall removed (an open arena), greedy reaches every goal by a shortest route;
// the more inner walls a maze keeps, the more goals lie behind one.
TEST(Planning, GreedyReachesEveryGoalInAnOpenArenaAndFewerBehindWalls) {
  const Json cfg = small_config();
  const auto map = maze_action_map(cfg);
  Codebook cb(codebook_config(cfg));
  std::vector<int64_t> reached;
  const int64_t pairs = 100;
  std::cout << "greedy with oracle codes, 7x7 mazes, " << pairs << " pairs:";
  for (double loops : {0.0, 0.25, 0.5, 0.75, 1.0}) {
    MazeConfig mc;
    mc.loops = loops;
    MazeEnv env(mc);
    const auto read = oracle(env, cb, map);
    int64_t ok = 0;
    for (int64_t i = 0; i < pairs; ++i) {
      env.reset(300 + i, 11 + i);
      const Cell start = env.agent();
      env.set_agent(env.goal());
      auto goal_obs = env.observation();
      env.set_agent(start);
      const auto ep = plan_episode(read, cb, map, env, goal_obs, {"greedy", 100});
      ok += ep.success;
      if (ep.success) EXPECT_EQ(ep.steps, ep.shortest);
      if (loops == 1.0) {
        EXPECT_TRUE(ep.success) << "pair " << i;
        EXPECT_EQ(ep.shortest, std::abs(start.row - env.goal().row) + std::abs(start.col - env.goal().col));
      }
    }
    reached.push_back(ok);
    std::cout << " loops " << loops << ": " << ok << ";";
  }
  std::cout << "\n";
  for (size_t i = 1; i < reached.size(); ++i) EXPECT_GE(reached[i], reached[i - 1]) << "loops step " << i;
  EXPECT_LT(reached.front(), pairs / 4);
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
