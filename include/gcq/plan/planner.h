// Goal-directed planning on the cognitive map (method §6): the planner interface, the
// registry of planners, and the episode loop that owns the environment, the step budget,
// the timing and the route. A planner sees only observations and the goal observation,
// through a reader of codes; it never reads the environment's state. One file per planner:
//   model.cpp   ours: map's routes with each move's passability judged by the model
//   greedy.cpp  the paper's Eq. 11 (goal ⊖ current, repeated until ∅)
//   map.cpp     ours: shortest routes on the code torus under the free-space assumption
//   lrta.cpp    ours: Learning Real-Time A* on the code torus (local, constant work a step)
//   sight.cpp   ours, a maze-specific pixel heuristic: map with walls seen in the image
// Left out: stochastic environments, planners that imagine whole rollouts by decoding.
#pragma once
#include <torch/torch.h>

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "gcq/cann/codebook.h"
#include "gcq/data/environment.h"

namespace gcq {

struct PlanEpisode {
  bool success = false;         // the agent stopped on the goal cell
  bool stuck = false;           // the planner gave up (greedy: a move left the observation unchanged)
  int64_t steps = 0;            // actions executed (blocked ones included)
  int64_t shortest = 0;         // the environment's fewest actions from start to goal
  double seconds_per_step = 0;  // encoding + decision + environment step, mean over steps
  std::vector<WorldState> route;  // states visited, start first
};

struct PlanOptions {
  std::string planner = "map";  // a name in planner_registry()
  int64_t max_steps = 200;
  // How greedy quantizes (method §8 leaves it open). It reads its position from the last
  // `context` observations and the moves between them, matched as one clip (1: the current
  // observation alone, the paper's loop). goal_read "frame" quantizes the goal observation on
  // its own; "joint" quantizes it with the clip, at a displacement the moving modules share
  // (sequence_codes in readers.h).
  int64_t context = 1;
  std::string goal_read = "frame";
};

// Readers of codes. CodeReader: observations (N, H, W, 3) uint8 -> codes (N, M).
using CodeReader = std::function<torch::Tensor(const torch::Tensor&)>;
// The world model's drawing of codes: codes (N, M) -> frames (N, H, W, 3) float in [0, 255].
// Only "sight" uses it (for the side of its grid's second axis); it may be empty.
using CodeDrawer = std::function<torch::Tensor(const torch::Tensor&)>;
// (frames (L, H, W, 3), actions (L-1), goal (H, W, 3), joint) -> codes (2, M) of the last frame
// and of the goal. Needed when greedy reads more than single frames.
using SequenceReader = std::function<torch::Tensor(const torch::Tensor&, const torch::Tensor&, const torch::Tensor&, bool)>;

// The model's judgement of moves (its validity head, models/validity.h): the codes (M) of an
// observation -> (K, A) float log-odds that each action moves the agent when the first moving
// module is at site k, in the world those codes show (> 0: open). Only "model" uses it; it
// may be empty.
using MoveJudge = std::function<torch::Tensor(const torch::Tensor&)>;

// What a planner is built with: the codebook and action map it plans on, its readers, its options.
struct PlanContext {
  const Codebook& codebook;
  const ActionMap& map;
  CodeReader read;
  CodeDrawer draw;               // may be empty
  SequenceReader read_sequence;  // may be empty
  PlanOptions options;
  int64_t stay = 0;              // the action that moves no module (the planner's stop, ∅)
  MoveJudge judge = nullptr;     // may be empty
};

// One episode's decisions. The loop calls start once, then decide; unless decide returns the
// stay action (the planner's own stop), it executes the action and calls observe with what
// the agent sees next, until the budget is spent.
class Planner {
 public:
  virtual ~Planner() = default;
  // The first observation and the goal observation, (H, W, 3) uint8.
  virtual void start(const torch::Tensor& observation, const torch::Tensor& goal) = 0;
  virtual int64_t decide() = 0;
  // false: the planner gives up (the loop ends the episode as stuck).
  virtual bool observe(int64_t action, const torch::Tensor& observation) = 0;
};

struct PlannerInfo {
  std::string name;
  std::string help;        // a pixel heuristic (reading the image beyond the codes) says so here
  bool reads_codes_only;  // decides from codes alone: `gcq plan` also runs it with perfect codes (its ceiling)
  std::unique_ptr<Planner> (*make)(const PlanContext&);
  bool needs_judge = false;  // plans with the model's validity head (gcq validity): no perfect-code ceiling
};

// Every planner, in the order `gcq plan` runs them. Adding one: a file with its class and
// factory, and one line in this table (planner.cpp); the conformance test covers it.
const std::vector<PlannerInfo>& planner_registry();
// The entry named `name`; an error lists the names.
const PlannerInfo& find_planner(const std::string& name);

// Runs one episode in env from its current state toward `goal_observation` (H, W, 3) uint8
// with the planner options.planner, reading codes with `read`.
PlanEpisode plan_episode(const CodeReader& read, const Codebook& codebook, const ActionMap& map, Environment& env,
                         const torch::Tensor& goal_observation, const PlanOptions& options,
                         const CodeDrawer& draw = nullptr, const SequenceReader& read_sequence = nullptr,
                         const MoveJudge& judge = nullptr);
// The loop itself, for any planner.
PlanEpisode run_episode(Planner& planner, int64_t stay, Environment& env, const torch::Tensor& goal_observation,
                        int64_t max_steps);

}  // namespace gcq
