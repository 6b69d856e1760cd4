// Planning and inverse modeling on the code torus, with an oracle reader of codes (the
// agent's true cell placed on the torus), so the planners themselves are what is tested.
#include <gtest/gtest.h>

#include <iostream>
#include <map>
#include <set>

#include "gcq/core/common.h"
#include "gcq/eval/evaluate.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/readers.h"
#include "gcq/train/train.h"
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
MoveJudge oracle_judge(const MazeEnv& env, const Codebook& cb, const ActionMap& map) {
  return test::oracle_judge(env, cb, map, 3, 2, 1);
}

// A planning test's world: the small config's action map and codebook, a 7x7 maze with
// `loops` of its inner walls removed, and the oracle reader of its codes (it holds
// references to the members, so a World stays where it was made).
struct World {
  explicit World(double loops = 0.0) : world(MazeConfig{7, 32, loops}) {}
  World(const World&) = delete;
  World& operator=(const World&) = delete;
  const Json cfg = small_config();
  const ActionMap map = model_action_map(cfg);
  const Codebook cb{codebook_config(cfg)};
  MazeWorld world;  // the Environment planners act in
  MazeEnv& env = world.env();
  const CodeReader read = oracle(env, cb, map);
};

WorldState state(Cell c) { return {c.row, c.col}; }

}  // namespace

TEST(Planning, RecoverActionsInvertsShifts) {
  const Json cfg = small_config();
  const auto map = model_action_map(cfg);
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
  World w;
  auto& [cfg, map, cb, world, env, read] = w;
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
    for (const std::string variant : {"model", "lrta", "greedy", "map", "sight", "sight without drawer", "sight mirrored"}) {
      const std::string planner = variant.substr(0, variant.find(' '));
      env.reset(100 + i, 7 + i);
      const Cell start = env.agent();
      const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
      const CodeDrawer drawer = variant == "sight" ? draw : variant == "sight mirrored" ? mirrored : CodeDrawer();
      auto ep = plan_episode(read, cb, map, world, goal_obs, {planner, 400}, drawer, nullptr, oracle_judge(env, cb, map));
      EXPECT_EQ(ep.route.front(), state(start));
      EXPECT_EQ(ep.route.size(), static_cast<size_t>(ep.steps + 1));
      auto& t = tally[variant];
      t.ok += ep.success;
      t.stuck += !ep.success && ep.stuck;
      if (!ep.success) continue;
      EXPECT_GE(ep.steps, ep.shortest) << variant;
      if (planner == "greedy" || planner == "model") {
        EXPECT_EQ(ep.steps, ep.shortest) << planner;  // greedy: a straight route that was open; model: perfect judge
      }
      const double r = ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
      t.ratio += r;
      t.within += r <= 1.5;
    }
  }
  for (const char* v : {"model", "lrta", "map", "sight", "sight without drawer", "sight mirrored"}) EXPECT_EQ(tally[v].ok, pairs) << v;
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
  std::vector<int64_t> reached;
  const int64_t pairs = 100;
  std::cout << "greedy with oracle codes, 7x7 mazes, " << pairs << " pairs:";
  for (double loops : {0.0, 0.25, 0.5, 0.75, 1.0}) {
    World w(loops);
    auto& [cfg, map, cb, world, env, read] = w;
    int64_t ok = 0;
    for (int64_t i = 0; i < pairs; ++i) {
      env.reset(300 + i, 11 + i);
      const Cell start = env.agent();
      const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
      const auto ep = plan_episode(read, cb, map, world, goal_obs, {"greedy", 100});
      ok += ep.success;
      if (ep.success) {
        EXPECT_EQ(ep.steps, ep.shortest);
      }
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

// joint_goal_match against a loop over every displacement and base code.
TEST(Planning, JointGoalMatchEqualsBruteForce) {
  Json cfg = small_config();
  cfg["cann"]["n"] = 6;  // K = 36 keeps the brute force quick
  const auto map = model_action_map(cfg);
  Codebook cb(codebook_config(cfg));
  const int64_t K = cb.size(), M = map.num_modules(), side = cb.side();
  torch::manual_seed(5);
  for (int64_t L : {1, 3}) {
    auto cost = torch::rand({L + 1, M, K}, torch::kFloat64);
    auto actions = torch::randint(1, map.num_actions(), {1, L - 1}, torch::kInt64);
    auto shifts = map.cumulative_shifts(actions, side)[0];  // (L, M, 2)
    const auto got = joint_goal_match(cb, map, cost, shifts);
    // Reference: for each group displacement, each module's best base code; the cheapest
    // displacement summed over the group's modules wins (static modules: displacement 0).
    auto at = [&](int64_t k, int64_t t, int64_t m) { return cb.shifted(k, shifts[t][m][0].item<int64_t>(), shifts[t][m][1].item<int64_t>()); };
    auto module_best = [&](int64_t m, int64_t d, int64_t* best_k) {
      double best = INFINITY;
      for (int64_t k = 0; k < K; ++k) {
        double c = 0;
        for (int64_t t = 0; t < L; ++t) c += cost[t][m][at(k, t, m)].item<double>();
        c += cost[L][m][cb.shifted(at(k, L - 1, m), d / side, d % side)].item<double>();
        if (c < best) best = c, *best_k = k;
      }
      return best;
    };
    std::map<int64_t, int64_t> best_d;
    for (int64_t g = 0; g < map.num_groups; ++g) {
      double best = INFINITY;
      for (int64_t d = 0; d < K; ++d) {
        double c = 0;
        int64_t k;
        for (int64_t m = 0; m < M; ++m)
          if (map.module_group[m] == g) c += module_best(m, d, &k);
        if (c < best) best = c, best_d[g] = d;
      }
    }
    for (int64_t m = 0; m < M; ++m) {
      const int64_t d = map.module_group[m] < 0 ? 0 : best_d[map.module_group[m]];
      int64_t k = 0;
      module_best(m, d, &k);
      EXPECT_EQ(got[0][m].item<int64_t>(), at(k, L - 1, m)) << "L " << L << " module " << m;
      EXPECT_EQ(got[1][m].item<int64_t>(), cb.shifted(at(k, L - 1, m), d / side, d % side)) << "L " << L << " module " << m;
    }
  }
  EXPECT_NE(error_of([&] { joint_goal_match(cb, map, torch::zeros({2, M, K + 1}), torch::zeros({1, M, 2}, torch::kInt64)); })
                .find("cost must be (L + 1, M = " + std::to_string(M) + ", K = 36)"),
            std::string::npos);
}

// greedy reading clips and the goal jointly takes the same shortest routes as reading frames
// when the reader is perfect (an open arena). The reader of sequences does the real matching
// (joint_goal_match) on costs made from the oracle's codes: 0 for a frame's own code, 1 for
// every other, so the clip and the goal are matched as the model's readings would be.
TEST(Planning, GreedyWithClipsAndAJointGoalRead) {
  World w(1.0);
  auto& [cfg, map, cb, world, env, read] = w;
  int64_t calls = 0;
  const SequenceReader read_sequence = [&](const torch::Tensor& frames, const torch::Tensor& actions, const torch::Tensor& goal,
                                           bool joint) {
    EXPECT_EQ(actions.size(0), frames.size(0) - 1);
    EXPECT_LE(frames.size(0), 4);
    ++calls;
    const auto codes = read(torch::cat({frames, goal.unsqueeze(0)}));  // (L + 1, M)
    auto cost = torch::ones({codes.size(0), map.num_modules(), cb.size()}, torch::kFloat64);
    cost.scatter_(2, codes.unsqueeze(2), 0.0);
    if (!joint) cost[codes.size(0) - 1].zero_();  // the goal takes no part in the clip's match
    const auto shifts = map.cumulative_shifts(actions.unsqueeze(0), cb.side())[0];  // (L, M, 2)
    auto both = joint_goal_match(cb, map, cost, shifts);
    if (!joint) both[1] = codes[codes.size(0) - 1];  // read on its own
    return both;
  };
  for (const char* goal_read : {"frame", "joint"})
    for (int64_t i = 0; i < 10; ++i) {
      env.reset(400 + i, 3 + i);
      const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
      const auto ep = plan_episode(read, cb, map, world, goal_obs, {"greedy", 100, 4, goal_read}, nullptr, read_sequence);
      EXPECT_TRUE(ep.success) << goal_read << " pair " << i;
      EXPECT_EQ(ep.steps, ep.shortest);
    }
  EXPECT_GT(calls, 20);
  env.reset(1, 1);
  EXPECT_NE(error_of([&] { plan_episode(read, cb, map, world, env.observation(), {"greedy", 5, 1, "joint"}); })
                .find("needs a reader of sequences"),
            std::string::npos);
  EXPECT_NE(error_of([&] { plan_episode(read, cb, map, world, env.observation(), {"greedy", 5, 1, "both"}); }).find("'both'"),
            std::string::npos);
  EXPECT_NE(error_of([&] { plan_episode(read, cb, map, world, env.observation(), {"greedy", 5, 0}); }).find("--context must be >= 1"),
            std::string::npos);
}

TEST(Planning, BadPlannerAndGoalImageAreErrors) {
  World w;
  auto& [cfg, map, cb, world, env, read] = w;
  env.reset(1, 1);
  EXPECT_NE(error_of([&] { plan_episode(read, cb, map, world, env.observation(), {"astar", 10}); }).find("'astar'"),
            std::string::npos);
  torch::manual_seed(0);
  auto model = build_world_model(cfg);
  EXPECT_NE(error_of([&] { frame_codes(model, torch::zeros({1, 16, 16, 3}, torch::kUInt8)); })
                .find("expected observations (N, 32, 32, 3), got (1, 16, 16, 3)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { frame_codes(model, torch::zeros({1, 32, 32, 4}, torch::kUInt8)); }).find("got (1, 32, 32, 4)"),
            std::string::npos);
  const auto frames = torch::zeros({3, 32, 32, 3}, torch::kUInt8), goal = torch::zeros({32, 32, 3}, torch::kUInt8);
  const auto acts = torch::ones({2}, torch::kInt64);
  EXPECT_EQ(sequence_codes(model, frames, acts, goal, true).sizes(), (std::vector<int64_t>{2, 4}));
  EXPECT_EQ(sequence_codes(model, frames, acts, goal, false).sizes(), (std::vector<int64_t>{2, 4}));
  EXPECT_NE(error_of([&] { sequence_codes(model, frames, torch::ones({3}, torch::kInt64), goal, true); })
                .find("expected 2 actions between 3 observations"),
            std::string::npos);
  EXPECT_NE(error_of([&] { sequence_codes(model, frames, acts, torch::zeros({16, 16, 3}, torch::kUInt8), true); })
                .find("expected a goal observation"),
            std::string::npos);
}

// Conformance: every registered planner runs an episode with the oracle's codes, stays within
// its budget, records one route cell per step, and reaches a goal two moves away in an open
// arena; the registry's names are unique and unknown names are errors that list them.
TEST(Planning, EveryRegisteredPlannerConforms) {
  World w(1.0);  // an open arena: every planner can reach a near goal
  std::set<std::string> names;
  for (const auto& info : planner_registry()) {
    SCOPED_TRACE(info.name);
    EXPECT_TRUE(names.insert(info.name).second) << "duplicate name";
    EXPECT_FALSE(info.help.empty());
    EXPECT_EQ(&find_planner(info.name), &info);
    for (int64_t budget : {1, 3, 40}) {
      w.env.reset(4, 11);
      w.env.set_agent({3, 3});
      w.env.set_goal({3, 5});
      const auto goal = w.env.maze().render(w.env.goal(), w.env.goal());
      const auto ep = plan_episode(w.read, w.cb, w.map, w.world, goal, {info.name, budget},
                                   oracle_drawer(w.env, w.cb, w.map), nullptr, oracle_judge(w.env, w.cb, w.map));
      EXPECT_LE(ep.steps, budget);
      EXPECT_EQ(ep.route.size(), static_cast<size_t>(ep.steps) + 1);
      EXPECT_EQ(ep.shortest, 2);
      EXPECT_EQ(ep.success, w.env.agent() == w.env.goal());
      if (budget == 1) {
        EXPECT_FALSE(ep.success);
      }
      if (budget == 40) {
        EXPECT_TRUE(ep.success) << ep.steps << " steps";
      }
    }
  }
  EXPECT_NE(error_of([] { find_planner("astar"); }).find("one of 'model', 'greedy', 'map', 'sight', 'lrta', got 'astar'"),
            std::string::npos);
  // A planner that needs the model's judge of moves refuses to run without one.
  w.env.reset(4, 11);
  EXPECT_NE(error_of([&] { plan_episode(w.read, w.cb, w.map, w.world, w.env.observation(), {"model", 5}); })
                .find("fit it first (gcq validity"),
            std::string::npos);
}
