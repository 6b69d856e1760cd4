// The built-in maze behind the dataset interface.
#include "gcq/data/maze_data.h"

#include "gcq/core/common.h"

namespace gcq {

Episodes maze_episodes(const MazeDataset& data) {
  const int64_t L = data.steps();
  auto goals = data.goals.unsqueeze(1).expand({-1, L, -1});  // (E, L, 2)
  return {data.frames, data.actions, torch::cat({data.positions, goals}, 2).contiguous()};
}

namespace {

class MazeData : public Dataset {
 public:
  explicit MazeData(const MazeDataOptions& options)
      : options_(options), geometry_(maze_geometry(train_data_config(options).maze)) {}

  std::string name() const override { return "maze"; }
  int64_t image() const override { return options_.image; }
  int64_t channels() const override { return 3; }
  std::vector<std::string> action_names() const override {
    return std::vector<std::string>(kMazeActionNames, kMazeActionNames + kMazeActions);
  }
  // Rows run along theta, columns along phi.
  std::vector<std::string> action_moves() const override { return {"stay", "-theta", "+theta", "-phi", "+phi"}; }
  Episodes training() const override { return maze_episodes(training_dataset(options_)); }
  Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const override {
    auto d = heldout_data_config(options_, unseen, steps, episodes);
    d.seed += 104729 * static_cast<uint64_t>(draw);
    if (unseen) d.seed_offset += static_cast<uint64_t>(episodes * draw);  // other unseen mazes
    const auto all = maze_episodes(generate_maze_dataset(d));  // whole mazes' worth: trimmed to `episodes`
    return all.slice(0, std::min(episodes, all.episodes()));
  }
  std::vector<std::string> frame_metrics() const override {
    return {"agent_accuracy", "agent_lenient", "goal_accuracy", "wall_error"};
  }
  std::map<std::string, torch::Tensor> score(const torch::Tensor& frames, const torch::Tensor& truth,
                                             const torch::Tensor& state) const override {
    const char* op = "gcq::maze score";
    GCQ_CHECK(frames.dim() == 5 && frames.sizes() == truth.sizes() && state.dim() == 3 && state.size(2) == 4 &&
                  state.size(0) == frames.size(0) && state.size(1) == frames.size(1),
              op, "expected frames and truth (n, T, H, W, 3) and state (n, T, 4), got " << shape_str(frames.sizes()) << ", "
                                                                                       << shape_str(truth.sizes()) << ", "
                                                                                       << shape_str(state.sizes()));
    const int64_t n = frames.size(0), T = frames.size(1);
    auto hits = maze_object_hits(frames, state.narrow(2, 0, 2), state.select(1, 0).narrow(1, 2, 2), geometry_);
    auto wall = torch::empty({n, T}, torch::kFloat64);
    for (int64_t e = 0; e < n; ++e)
      for (int64_t t = 0; t < T; ++t) wall[e][t] = wall_pixel_error(frames[e][t], truth[e][t], geometry_);
    return {{"agent_accuracy", hits["agent"].to(torch::kFloat64)},
            {"agent_lenient", hits["agent_lenient"].to(torch::kFloat64)},
            {"goal_accuracy", hits["goal"].to(torch::kFloat64)},
            {"wall_error", wall}};
  }
  std::string frame_metrics_help() const override {
    return "Objects are counted strictly: a frame draws the agent right when exactly one tile shows its colour "
           "(mean distance <= 0.25) and that tile is the agent's cell; the goal likewise (and no goal tile while "
           "the agent stands on it). agent_lenient: the cell nearest the agent's colour is right. wall_error: the "
           "fraction of wall and floor pixels drawn as the other class.";
  }
  // Cell (0, 0) starts at pixel offset + p and cells are 2p apart, so with 2p = patch a roll
  // puts every cell at the corner of a patch.
  int64_t patch_phase(int64_t patch) const override {
    const int64_t first = geometry_.offset + geometry_.pixels;
    return 2 * geometry_.pixels == patch ? (patch - first % patch) % patch : 0;
  }

 private:
  MazeDataOptions options_;
  MazeGeometry geometry_;
};

}  // namespace

std::unique_ptr<Dataset> make_maze_data(const RunConfig& config) { return std::make_unique<MazeData>(config.data); }

}  // namespace gcq
