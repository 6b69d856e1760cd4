// The built-in maze as a Dataset (data/dataset.h): episodes generated from data.* (or loaded
// from data.dir), the five moves, and the maze's frame metrics: strict agent and goal, the
// lenient agent, and wall-pixel error; and the maze as an Environment to plan in.
#pragma once
#include <memory>

#include "gcq/data/dataset.h"
#include "gcq/data/maze.h"

namespace gcq {

std::unique_ptr<Dataset> make_maze_data(const RunConfig& config);

// A maze dataset's episodes as Episodes: state (E, L, 4) = agent row, col, goal row, col.
Episodes maze_episodes(const MazeDataset& data);

// The maze as an Environment: states are cells {row, col}; training worlds are maze seeds
// 0 .. training_mazes - 1, unseen ones from kMazeUnseenSeedBegin. Row moves go along theta,
// column moves along phi (the maze's action moves), so a cell's torus site is {row, col}.
class MazeWorld : public Environment {
 public:
  explicit MazeWorld(const MazeConfig& config = {}, int64_t training_mazes = 1);
  void reset_world(uint64_t world) override;
  void reset_pair(bool unseen, int64_t index) override;
  int64_t training_worlds() const override { return training_mazes_; }
  torch::Tensor observation() const override { return env_.observation(); }
  torch::Tensor goal_observation() const override;
  torch::Tensor step(int64_t action) override;
  WorldState agent() const override;
  WorldState goal() const override;
  void set_agent(const WorldState& state) override;
  void set_goal(const WorldState& state) override;
  int64_t distance() const override;
  WorldState read_state(const torch::Tensor& observation, const std::string& source) const override;
  std::vector<std::array<int64_t, 2>> sites(const WorldState& state) const override;
  WorldState parse_state(const std::string& text, const std::string& option) const override;
  torch::Tensor draw_route(const WorldState& start, const std::vector<WorldState>& route) override;
  std::string describe() const override;

  // The maze itself, for tests and benchmarks that set scenes up by cell.
  MazeEnv& env() { return env_; }
  const MazeEnv& env() const { return env_; }

 private:
  MazeConfig config_;
  int64_t training_mazes_;
  MazeEnv env_;
};

}  // namespace gcq
