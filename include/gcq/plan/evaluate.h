// The planning evaluation (`gcq plan`): start/goal pairs in the dataset's training worlds and
// in unseen ones (its Environment) for each planner, with the model's codes and, for planners that read codes only, with
// perfect codes (the ceiling); one episode toward a goal image.
#pragma once
#include <string>
#include <vector>

#include "gcq/models/world_model.h"
#include "gcq/options.h"
#include "gcq/plan/planner.h"

namespace gcq {

// One episode with the world model's readers (plan_episode with frame_codes, sequence_codes
// and the model's drawing).
PlanEpisode plan_with_model(GcqWorldModel& model, const ActionMap& map, Environment& env, const torch::Tensor& goal_observation,
                         const PlanOptions& options, const MoveJudge& judge = nullptr);
// The judge of the model's move-validity head (its own, or the one fitted after training and
// attached by load_world_model), or an empty one when it has none.
MoveJudge run_move_judge(const GcqWorldModel& model);

// `pairs` start/goal pairs in training worlds and as many in unseen worlds, for each planner;
// writes metrics.json, report.html and route PNGs into out_dir. `data` overrides the run's
// data.* options for the worlds planned in (e.g. {"loops": 0.5}: mazes with more passages;
// the model is the run's either way). `options` gives the budget and greedy's reading; its planner is
// replaced by each of `planners`. With `ceiling`, planners that read codes only also run
// with perfect codes (perfect_code_reader) on the same pairs, reported as "<planner>@perfect".
Json evaluate_planning(const std::string& run_dir, const std::string& out_dir, int64_t pairs,
                       const std::vector<std::string>& planners, const PlanOptions& options,
                       const Json& data = Json::object(), bool ceiling = true);

// One episode of `gcq plan --goal-image`: world `world` (Environment::reset_world), the agent
// at `start` (text the environment parses: the maze's ROW,COL), the goal given as an
// observation (a PNG of the run's frame size showing the agent on the goal). Errors name the
// file or option. Writes the route PNG; returns success and lengths.
Json plan_single(const std::string& run_dir, const std::string& out_png, uint64_t world, const std::string& start,
                 const std::string& goal_png, const PlanOptions& options);

}  // namespace gcq
