// The registry of planners and the episode loop.
#include "gcq/plan/planner.h"

#include <chrono>

#include "gcq/core/common.h"
#include "gcq/core/config.h"
#include "gcq/plan/code_state.h"

namespace gcq {

const std::vector<PlannerInfo>& planner_registry() {
  static const std::vector<PlannerInfo> registry = {
      {"model",
       "ours: map's shortest routes on the code torus with each move's passability judged by the model's "
       "validity head (gcq validity) on its own codes, replanning when a move it judged open is blocked",
       false, make_model_planner, true},
      {"greedy", "the paper's Eq. 11: the action that brings the codes closest to the goal's, until none does", true,
       make_greedy_planner},
      {"map", "ours: the first move of a shortest route on the code torus, walls found by meeting them", true,
       make_map_planner},
      {"sight", "ours, a maze-specific pixel heuristic: map with walls seen in the image's fitted cell grid", false,
       make_sight_planner},
      {"lrta", "ours: Learning Real-Time A* on the code torus (constant work a step)", true,
       make_lrta_planner},
  };
  return registry;
}

const PlannerInfo& find_planner(const std::string& name) {
  return entry_or_fail(planner_registry(), name, "gcq plan", "planner");
}

PlanEpisode run_episode(Planner& planner, int64_t stay, Environment& env, const torch::Tensor& goal_observation,
                        int64_t max_steps) {
  PlanEpisode ep;
  ep.shortest = env.distance();
  ep.route.push_back(env.agent());
  double seconds = 0;
  int64_t decisions = 0;
  // A step's time: its decision, the environment's step and reading what the agent sees
  // (the first one includes reading the start and the goal).
  auto t0 = std::chrono::steady_clock::now();
  auto lap = [&] {
    const auto t1 = std::chrono::steady_clock::now();
    seconds += std::chrono::duration<double>(t1 - t0).count();
    ++decisions;
    t0 = t1;
  };
  planner.start(env.observation(), goal_observation);
  for (int64_t t = 0; t < max_steps; ++t) {
    const int64_t action = planner.decide();
    if (action == stay) {  // the planner's own stop: ∅
      lap();
      break;
    }
    const auto seen = env.step(action);
    ++ep.steps;
    ep.route.push_back(env.agent());
    const bool going = planner.observe(action, seen);
    lap();
    if (!going) {
      ep.stuck = true;
      break;
    }
  }
  ep.success = env.agent() == env.goal();
  ep.seconds_per_step = decisions > 0 ? seconds / static_cast<double>(decisions) : 0.0;
  return ep;
}

PlanEpisode plan_episode(const CodeReader& read, const Codebook& cb, const ActionMap& map, Environment& env,
                         const torch::Tensor& goal_observation, const PlanOptions& options, const CodeDrawer& draw,
                         const SequenceReader& read_sequence, const MoveJudge& judge) {
  const char* op = "gcq plan";
  GCQ_CHECK(options.context >= 1, op, "--context must be >= 1 observations, got " << options.context);
  GCQ_CHECK(options.goal_read == "frame" || options.goal_read == "joint", op,
            "--goal-read must be 'frame' or 'joint', got '" << options.goal_read << "'");
  GCQ_CHECK((options.context == 1 && options.goal_read == "frame") || read_sequence, op,
            "--context " << options.context << " with goal read '" << options.goal_read << "' needs a reader of sequences");
  const auto& info = find_planner(options.planner);
  GCQ_CHECK(options.max_steps >= 1, op, "max_steps must be >= 1, got " << options.max_steps);
  GCQ_CHECK(!info.needs_judge || judge, op,
            "planner '" << info.name << "' plans with the model's move-validity head; fit it first (gcq validity --run RUN)");
  PlanContext ctx{cb, map, read, draw, read_sequence, options, stay_action(map.displacements()), judge};
  auto planner = info.make(ctx);
  return run_episode(*planner, ctx.stay, env, goal_observation, options.max_steps);
}

}  // namespace gcq
