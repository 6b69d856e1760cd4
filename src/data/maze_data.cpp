// The built-in maze behind the dataset interface.
#include "gcq/data/maze_data.h"

#include <sstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"

namespace gcq {

Episodes maze_episodes(const MazeDataset& data) {
  const int64_t L = data.steps();
  auto goals = data.goals.unsqueeze(1).expand({-1, L, -1});  // (E, L, 2)
  return {data.frames, data.actions, torch::cat({data.positions, goals}, 2).contiguous(), data.intended};
}

namespace {

class MazeData : public Dataset {
 public:
  explicit MazeData(const DataOptions& options)
      : options_(options), geometry_(maze_geometry(train_data_config(options).maze)) {}

  std::string name() const override { return "maze"; }
  int64_t image() const override { return options_.image; }
  int64_t channels() const override { return 3; }
  std::vector<std::string> action_names() const override {
    return std::vector<std::string>(kMazeActionNames, kMazeActionNames + kMazeActions);
  }
  // Rows run along theta, columns along phi.
  std::vector<std::vector<std::string>> action_moves() const override {
    return {{"stay"}, {"-theta"}, {"+theta"}, {"-phi"}, {"+phi"}};
  }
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
    auto hits = maze_object_hits(frames, state.narrow(2, 0, 2), state.select(1, 0).narrow(1, 2, 2), geometry_);
    auto wall = wall_pixel_errors(frames, truth, geometry_);  // (n, T)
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
  std::string save(const std::string& dir) const override {
    GCQ_CHECK(options_.dir.empty(), "gcq dataset", "--data.dir reads a dataset; this command writes one (use --out)");
    const auto data = generate_maze_dataset(train_data_config(options_));
    save_maze_dataset(dir, data);
    return "wrote " + std::to_string(data.episodes()) + " episodes of " + std::to_string(data.steps()) + " frames -> " + dir;
  }
  std::unique_ptr<Environment> environment() const override {
    return std::make_unique<MazeWorld>(train_data_config(options_).maze, options_.mazes);
  }
  int64_t patch_phase(int64_t patch) const override {
    const int64_t first = geometry_.offset + geometry_.pixels;
    return 2 * geometry_.pixels == patch ? (patch - first % patch) % patch : 0;
  }

 private:
  DataOptions options_;
  MazeGeometry geometry_;
};

}  // namespace

namespace {

Cell cell_of(const WorldState& s, const char* op) {
  GCQ_CHECK(s.size() == 2, op, "a maze state is a cell {row, col}, got " << s.size() << " number(s)");
  return {s[0], s[1]};
}

}  // namespace

MazeWorld::MazeWorld(const MazeConfig& config, int64_t training_mazes)
    : config_(config), training_mazes_(training_mazes), env_(config) {
  GCQ_CHECK(training_mazes >= 1, "gcq::MazeWorld", "training mazes must be >= 1, got " << training_mazes);
  env_.reset(0, 0);
}

void MazeWorld::reset_world(uint64_t world) { env_.reset(world, 0); }

void MazeWorld::reset_pair(bool unseen, int64_t index) {
  const uint64_t maze_seed = unseen ? kMazeUnseenSeedBegin + static_cast<uint64_t>(index)
                                    : static_cast<uint64_t>(index % training_mazes_);
  env_.reset(maze_seed, 0x5eedULL * 1000003ULL + static_cast<uint64_t>(index));
}

torch::Tensor MazeWorld::goal_observation() const { return env_.maze().render(env_.goal(), env_.goal()); }

torch::Tensor MazeWorld::step(int64_t action) { return env_.step(static_cast<int>(action)).observation; }

WorldState MazeWorld::agent() const { return {env_.agent().row, env_.agent().col}; }
WorldState MazeWorld::goal() const { return {env_.goal().row, env_.goal().col}; }
void MazeWorld::set_agent(const WorldState& state) { env_.set_agent(cell_of(state, "gcq::MazeWorld::set_agent")); }
void MazeWorld::set_goal(const WorldState& state) { env_.set_goal(cell_of(state, "gcq::MazeWorld::set_goal")); }
int64_t MazeWorld::distance() const { return env_.maze().distance(env_.agent(), env_.goal()); }

WorldState MazeWorld::read_state(const torch::Tensor& observation, const std::string& source) const {
  const auto at = locate_colour(observation, kMazeAgent, env_.maze().geometry());
  GCQ_CHECK(at.found, "gcq plan",
            source << ": no agent (red) in the observation (a goal observation shows the agent on the goal cell)");
  return {at.cell.row, at.cell.col};
}

std::vector<std::array<int64_t, 2>> MazeWorld::sites(const WorldState& state) const {
  const Cell c = cell_of(state, "gcq::MazeWorld::sites");
  return {{c.row, c.col}};
}

WorldState MazeWorld::parse_state(const std::string& text, const std::string& option) const {
  int64_t row = -1, col = -1;
  char comma = 0;
  std::stringstream cs(text);
  GCQ_CHECK((cs >> row >> comma >> col) && comma == ',' && cs.peek() == EOF, "gcq plan",
            option << " must be ROW,COL (two integers), got '" << text << "'");
  GCQ_CHECK(env_.maze().contains({row, col}), "gcq plan",
            option << " " << row << "," << col << " is not a cell of the " << config_.cells << "x" << config_.cells
                   << " maze (rows and columns 0.." << config_.cells - 1 << "; walls lie between cells)");
  return {row, col};
}

// The maze at the start with the route painted over the floor (yellow), the passages
// between consecutive cells included; start (red agent) and goal (green) stay visible.
torch::Tensor MazeWorld::draw_route(const WorldState& start, const std::vector<WorldState>& route) {
  const Cell now = env_.agent();
  env_.set_agent(cell_of(start, "gcq::MazeWorld::draw_route"));
  auto img = env_.observation().clone();  // (H, W, 3) uint8
  env_.set_agent(now);
  const auto& g = env_.maze().geometry();
  auto paint = [&](int64_t tr, int64_t tc) {
    for (int64_t y = 0; y < g.pixels; ++y)
      for (int64_t x = 0; x < g.pixels; ++x) {
        auto px = img[g.tile_origin(tr) + y][g.tile_origin(tc) + x];
        if (px.sum().item<int64_t>() == 0) px.copy_(torch::tensor({250, 210, 40}, torch::kUInt8));
      }
  };
  for (size_t i = 0; i < route.size(); ++i) {
    const Cell c = cell_of(route[i], "gcq::MazeWorld::draw_route");
    paint(2 * c.row + 1, 2 * c.col + 1);
    if (i > 0) {
      const Cell p = cell_of(route[i - 1], "gcq::MazeWorld::draw_route");
      paint(p.row + c.row + 1, p.col + c.col + 1);
    }
  }
  return upscale(img, 4);
}

std::string MazeWorld::describe() const { return "maze loops " + fmt(config_.loops, 2); }

std::unique_ptr<Dataset> make_maze_data(const RunConfig& config) { return std::make_unique<MazeData>(config.data); }

}  // namespace gcq
