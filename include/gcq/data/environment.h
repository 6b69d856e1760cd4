// The environment interface: a world to act in, for datasets whose actions are moves
// (planning, plan/). The agent and the goal are in states the environment defines (the maze:
// a cell, {row, col}). A planner never sees them: it sees observations only. The episode
// loop and the reports use them to score an episode (the goal reached, the shortest route)
// and to draw the route.
#pragma once
#include <torch/torch.h>

#include <array>
#include <cstdint>
#include <string>
#include <vector>

namespace gcq {

using WorldState = std::vector<int64_t>;

class Environment {
 public:
  virtual ~Environment() = default;
  // World `world` (0 .. training_worlds() - 1 are the training worlds; any other number is
  // a world the model never saw), with agent and goal placed as its first episode places them.
  virtual void reset_world(uint64_t world) = 0;
  // Start/goal pair `index` of the planning evaluation: a training world (index modulo their
  // number) or an unseen one, with agent and goal at distinct states drawn from the index.
  virtual void reset_pair(bool unseen, int64_t index) = 0;
  virtual int64_t training_worlds() const = 0;

  virtual torch::Tensor observation() const = 0;       // what the agent sees, (H, W, C) uint8
  virtual torch::Tensor goal_observation() const = 0;  // what it would see standing on the goal
  virtual torch::Tensor step(int64_t action) = 0;      // acts; returns the next observation
  virtual WorldState agent() const = 0;
  virtual WorldState goal() const = 0;
  virtual void set_agent(const WorldState& state) = 0;  // a state outside the world is an error
  virtual void set_goal(const WorldState& state) = 0;
  virtual int64_t distance() const = 0;  // the fewest actions from the agent to the goal

  // The state an observation shows the agent in; an error naming `source` when it shows
  // none. It reads pixels: for perfect-code ceilings and for scoring goal images, never for
  // deciding.
  virtual WorldState read_state(const torch::Tensor& observation, const std::string& source) const = 0;
  // The state's site on the code torus of each action group, {theta, phi}: where the action
  // map's moves take that group's modules from the origin (what perfect codes put them at).
  virtual std::vector<std::array<int64_t, 2>> sites(const WorldState& state) const = 0;
  // A state from text (the --start option of `gcq plan`); errors name `option`.
  virtual WorldState parse_state(const std::string& text, const std::string& option) const = 0;
  // The world with the agent at `start` and `route` drawn over it, (H', W', 3) uint8.
  virtual torch::Tensor draw_route(const WorldState& start, const std::vector<WorldState>& route) = 0;
  // A phrase for reports on what shapes the routes (the maze: its fraction of loops).
  virtual std::string describe() const = 0;
};

}  // namespace gcq
