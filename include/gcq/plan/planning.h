// Goal-directed planning and inverse modeling on the cognitive map (method §6). Both read
// the codes of single frames by default: each observation is encoded and quantized on its
// own, and the codes of the moving modules say where the agent is on the torus.
//
// Planners:
//  - "greedy", the paper's Eq. 11: take the composite action whose moves bring the current
//    codes closest to the goal's (goal ⊖ current); stop when no action does (∅), or at the
//    first move that leaves the observation unchanged (it would repeat it forever). How it
//    quantizes is PlanOptions::context and goal_read: by default each observation alone;
//    optionally the last observations as one clip, and the goal jointly with them.
//  - "map", ours: the same path-integrated state and wall memory as lrta below, but each
//    step takes the first move of a shortest route to the goal state over the code states
//    the actions' shifts reach (breadth-first; walls found so far removed, every other move
//    assumed open: planning under the free-space assumption). At most side^2 states for one
//    action group, so the work per step is bounded by the codebook, not by the maze size or
//    the distance. Falls back to an lrta step when its route is empty before arrival.
//  - "sight", ours: map's route-finding, with walls seen before they are met. The agent
//    learns where cells lie in its observation from its own moves. Before its first move,
//    the goal image and its observation differ at its own place and at the goal's; each move
//    changes the pixels of its old place (the part of the change where it was seen before)
//    and its new one (the rest), so it tracks its own pixels and gets, per move, two cells'
//    pixel centroids. A least-squares fit of those on its path-integrated positions gives the
//    image origin and one pixel vector per axis of moves (the grid of the world) once it has
//    moved along both axes. After moves along one axis only, the other axis is guessed at
//    right angles and of the same length (a square grid), on the side where the world
//    model's drawing of the moves puts it (the decoded codes shifted by each action, once,
//    at the start); a blocked move where the guess saw a passage, and a wall on the other
//    side, flips the guess, and the first move along that axis replaces it by the fit. It
//    learns what a passage and a wall look like from the colours at the passages it crossed
//    and at those it was blocked at, and believes a move open when the colour at its passage
//    is nearer the passages' colour (a passage outside the image is closed). Each step:
//    breadth-first route to the goal's position over the moves believed open (before the
//    grid is known, over every move not yet blocked, preferring an axis it has not moved
//    along); when sight leaves no route, the free-space route; when none, an lrta step. The
//    goal's position comes from the cognitive map until the grid is known (the median over
//    the moving modules of the goal codes' offset from its own, in moves, read again when it
//    stands at the estimate without seeing the goal image), then from its eyes (the part of
//    the goal image's difference away from its own pixels). It has arrived when its
//    observation is the goal image. Work per step is bounded by the number of positions
//    (4 side^2), not by the distance. It knows only its observations, its own moves' effect
//    on them, the codes and the world model's drawings; it assumes a world where moves
//    translate the agent by a fixed image offset on a square grid, as in top-down grid
//    worlds.
//  - "lrta", ours (local): Learning Real-Time A* (Korf, 1990) on the code torus. It keeps a cost-to-go
//    estimate h per code state, initialised to the torus distance to the goal codes, and the
//    moves known to be blocked. Each step looks at the neighbours the codebook predicts for
//    each action (shift the codes, no decoding), takes the one with the least 1 + h, and
//    raises h of the current state to that value. Its state is path-integrated, as grid
//    cells do: it moves by the codebook's shift of an action when the observation's codes
//    changed, and a move after which they did not change is recorded as blocked (a wall;
//    identical frames give identical codes, so this test is exact). It has arrived when the
//    observation's codes equal the goal observation's. Work per step is one encoding plus
//    a look at A neighbours: constant in the distance to the goal and in the maze size.
//    Raising h fills dead ends, so unlike the greedy step it gets out of them and reaches
//    goals behind walls. It knows only its observations, the codebook's predicted moves and
//    which moves left its codes unchanged.
#pragma once
#include <torch/torch.h>

#include <functional>
#include <string>
#include <vector>

#include "gcq/data/maze.h"
#include "gcq/models/world_model.h"
#include "gcq/options.h"

namespace gcq {

// Codes (N, M) of frames (N, H, W, 3) uint8, each matched on its own (eval mode).
torch::Tensor frame_codes(GcqWorldModel& model, const torch::Tensor& frames);
// Codes (2, M) of the last of frames (L, H, W, 3) uint8 joined by actions (L-1), and of the
// goal observation goal (H, W, 3), in eval mode. The frames are matched as one clip (L = 1:
// the frame alone). joint = false reads the goal on its own. joint = true quantizes the goal
// as one more frame of the clip, at an unknown displacement from its last frame that the
// moving modules of an action group share (they move as one): the displacement and the base
// codes that together cost least (Eq. 9's cost summed over the clip and the goal).
torch::Tensor sequence_codes(GcqWorldModel& model, const torch::Tensor& frames, const torch::Tensor& actions,
                             const torch::Tensor& goal, bool joint);
// The same matching on costs: cost (L + 1, M, K) of each frame (the goal last) against every
// code, shifts (L, M, 2) of the clip frames. Returns (2, M) codes of the last frame and the goal.
torch::Tensor joint_goal_match(const Codebook& codebook, const ActionMap& map, const torch::Tensor& cost,
                               const torch::Tensor& shifts);

struct PlanEpisode {
  bool success = false;         // the agent stopped on the goal cell
  bool stuck = false;           // greedy: a move left the observation unchanged, so it would repeat forever
  int64_t steps = 0;            // actions executed (blocked ones included)
  int64_t shortest = 0;         // BFS distance from start to goal on the true maze
  double seconds_per_step = 0;  // encoding + decision + environment step, mean over steps
  std::vector<Cell> route;      // cells visited, start first
};

struct PlanOptions {
  std::string planner = "map";  // "greedy", "map", "sight" or "lrta"
  int64_t max_steps = 200;
  // How greedy quantizes (method §8 leaves it open). It reads its position from the last
  // `context` observations and the moves between them, matched as one clip (1: the current
  // observation alone, the paper's loop). goal_read "frame" quantizes the goal observation on
  // its own; "joint" quantizes it with the clip, at a displacement the moving modules share
  // (sequence_codes).
  int64_t context = 1;
  std::string goal_read = "frame";
};

// Runs one episode in env from its current state toward `goal_observation` (H, W, 3) uint8,
// reading codes with the world model (frame_codes).
PlanEpisode plan_episode(GcqWorldModel& model, const ActionMap& map, MazeEnv& env, const torch::Tensor& goal_observation,
                         const PlanOptions& options);
// The same with any reader of codes: observations (N, H, W, 3) -> codes (N, M).
using CodeReader = std::function<torch::Tensor(const torch::Tensor&)>;
// The world model's drawing of codes: codes (N, M) -> frames (N, H, W, 3) float in [0, 255].
// Only "sight" uses it (for the side of its grid's second axis); it may be empty.
using CodeDrawer = std::function<torch::Tensor(const torch::Tensor&)>;
// sequence_codes as a function (frames, actions, goal, joint) -> (2, M). Needed when greedy
// reads more than single frames (options.context > 1 or goal_read "joint").
using SequenceReader = std::function<torch::Tensor(const torch::Tensor&, const torch::Tensor&, const torch::Tensor&, bool)>;
PlanEpisode plan_episode(const CodeReader& read, const Codebook& codebook, const ActionMap& map, MazeEnv& env,
                         const torch::Tensor& goal_observation, const PlanOptions& options,
                         const CodeDrawer& draw = nullptr, const SequenceReader& read_sequence = nullptr);

// Perfect codes, the ceiling of a planner that reads codes: a reader that finds the agent in
// an observation by its colour (exact on true frames) and puts every moving module at torus
// site (row, col) (rows along theta, columns along phi, as the maze's action map moves them);
// static modules read 0. It reads pixels, so it is never a planner of its own: `gcq plan`
// runs each code-reading planner with it next to the model, on the same pairs.
CodeReader perfect_code_reader(const MazeGeometry& geometry, const Codebook& codebook, const ActionMap& map);
// The same as a SequenceReader: the codes of the last frame and of the goal.
SequenceReader perfect_sequence_reader(const MazeGeometry& geometry, const Codebook& codebook, const ActionMap& map);

// The planning evaluation of `gcq plan`: `pairs` start/goal pairs in training mazes and as
// many in unseen mazes, for each planner; writes metrics.json and route PNGs into out_dir.
// loops >= 0 evaluates in mazes with that fraction of extra passages (the run's data.loops
// otherwise; the model is the run's either way).
// `options` gives the budget and greedy's reading; its planner is replaced by each of `planners`.
// With `ceiling`, greedy, map and lrta also run with perfect codes (perfect_code_reader) on
// the same pairs, reported as "<planner>@perfect".
Json evaluate_planning(const std::string& run_dir, const std::string& out_dir, int64_t pairs,
                       const std::vector<std::string>& planners, const PlanOptions& options, double loops = -1,
                       bool ceiling = true);

// One episode of `gcq plan --goal-image`: maze `maze_seed`, the agent at `start`, the goal
// given as an observation (a PNG of data.image pixels, RGB, showing the agent on the goal
// cell). Errors name the file or option. Writes the route PNG; returns success and lengths.
Json plan_single(const std::string& run_dir, const std::string& out_png, uint64_t maze_seed, Cell start,
                 const std::string& goal_png, const PlanOptions& options);

// The inverse-model evaluation of `gcq inverse`: recovers the actions between neighbouring
// frames of held-out episodes from their codes; accuracy and the confusion of moves, and
// PNG strips of action transfer. Writes metrics.json into out_dir.
Json evaluate_inverse(const std::string& run_dir, const std::string& out_dir, int64_t episodes);

// Actions (T-1) between neighbouring per-frame codes (T, M): the action whose moves of the
// moving modules best explain each displacement (repeated ⊖ until ∅; a displacement of more
// than one move yields the first move).
torch::Tensor recover_actions(const Codebook& codebook, const ActionMap& map, const torch::Tensor& codes);

}  // namespace gcq
