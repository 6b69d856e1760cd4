// The 2D maze: generation, rendering, the step environment, random-walk datasets and
// their .npy folders (the frame metrics: maze_metrics.cpp). Rendering is a raw loop over
// uint8 buffers: a frame is a few thousand bytes, far below what a torch op is worth.
#include "gcq/data/maze.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <deque>
#include <filesystem>
#include <limits>
#include <random>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/draws.h"

namespace gcq {

const char* const kMazeActionNames[kMazeActions] = {"stay", "up", "down", "left", "right"};

namespace {

constexpr int64_t kMinCells = 3, kMaxCells = 64, kMaxImage = 4096;
constexpr int kFormatVersion = 1;
const char* const kFormatName = "gcq-maze-dataset";
constexpr int64_t kRowStep[kMazeActions] = {0, -1, 1, 0, 0};
constexpr int64_t kColStep[kMazeActions] = {0, 0, 0, -1, 1};

uint64_t splitmix64(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

void check_action(const char* op, int action) {
  GCQ_CHECK(action >= 0 && action < kMazeActions, op,
            "action must be in [0, " << kMazeActions - 1 << "] (stay, up, down, left, right), got " << action);
}

// Agent, then goal at a different cell: the first draws of every episode.
void place(const Maze& maze, std::mt19937_64& rng, Cell& agent, Cell& goal) {
  const int64_t c = maze.cells(), n = c * c;
  const auto a = static_cast<int64_t>(draw_below(rng, n));
  auto g = static_cast<int64_t>(draw_below(rng, n - 1));
  if (g >= a) ++g;
  agent = {a / c, a % c};
  goal = {g / c, g % c};
}

// The random-walk policy of MazeDatasetConfig.
int draw_action(const Maze& maze, Cell agent, int previous, const MazeDatasetConfig& config, std::mt19937_64& rng) {
  return draw_walk_action(rng, config.stay_prob, config.momentum, previous, kMazeActions,
                          [&](int a) { return maze.open(agent, a); });
}

void fill_tile(uint8_t* image, const MazeGeometry& g, int64_t tile_row, int64_t tile_col, Rgb colour) {
  const int64_t y0 = g.tile_origin(tile_row), x0 = g.tile_origin(tile_col);
  for (int64_t y = y0; y < y0 + g.pixels; ++y) {
    uint8_t* px = image + (y * g.image + x0) * 3;
    for (int64_t x = 0; x < g.pixels; ++x, px += 3) px[0] = colour.r, px[1] = colour.g, px[2] = colour.b;
  }
}

struct ArrayFile {
  const char* file;
  torch::Tensor MazeDataset::*member;
  torch::ScalarType dtype;
};
const ArrayFile kArrayFiles[] = {
    {"frames.npy", &MazeDataset::frames, torch::kUInt8},       {"actions.npy", &MazeDataset::actions, torch::kInt64},
    {"intended.npy", &MazeDataset::intended, torch::kInt64},   {"positions.npy", &MazeDataset::positions, torch::kInt64},
    {"goals.npy", &MazeDataset::goals, torch::kInt64},         {"maze_seeds.npy", &MazeDataset::maze_seeds, torch::kInt64},
};

std::vector<int64_t> expected_shape(const std::string& file, const MazeDatasetConfig& c) {
  const int64_t E = c.mazes * c.episodes_per_maze, L = c.steps, H = c.maze.image;
  if (file == "frames.npy") return {E, L, H, H, 3};
  if (file == "actions.npy" || file == "intended.npy") return {E, L - 1};
  if (file == "positions.npy") return {E, L, 2};
  if (file == "goals.npy") return {E, 2};
  return {E};
}

std::string shape_reason(const MazeDatasetConfig& c, const std::string& source) {
  std::ostringstream os;
  os << "(" << source << ": " << c.mazes * c.episodes_per_maze << " episodes of " << c.steps << " frames at "
     << c.maze.image << " x " << c.maze.image << " pixels)";
  return os.str();
}

}  // namespace

// ---------------------------------------------------------------------------- config and geometry

void check_maze_config(const MazeConfig& config) {
  const char* op = "gcq::MazeConfig";
  GCQ_CHECK(config.cells >= kMinCells && config.cells <= kMaxCells, op,
            "data.cells must be in [" << kMinCells << ", " << kMaxCells << "], got " << config.cells);
  const int64_t tiles = 2 * config.cells + 1;
  GCQ_CHECK(config.image >= tiles, op,
            "data.image = " << config.image << " is too small for data.cells = " << config.cells << ": the maze is "
                            << tiles << " x " << tiles << " tiles and needs at least " << tiles
                            << " pixels a side (1 per tile)");
  GCQ_CHECK(config.image <= kMaxImage, op, "data.image must be at most " << kMaxImage << ", got " << config.image);
  GCQ_CHECK(std::isfinite(config.loops) && config.loops >= 0 && config.loops <= 1, op,
            "data.loops must be in [0, 1], got " << config.loops);
}

MazeGeometry maze_geometry(const MazeConfig& config) {
  check_maze_config(config);
  MazeGeometry g;
  g.cells = config.cells;
  g.tiles = 2 * config.cells + 1;
  g.pixels = config.image / g.tiles;
  g.offset = (config.image - g.tiles * g.pixels) / 2;
  g.image = config.image;
  return g;
}

Cell neighbour(Cell from, int action) {
  check_action("gcq::neighbour", action);
  return {from.row + kRowStep[action], from.col + kColStep[action]};
}

// ---------------------------------------------------------------------------- maze

Maze Maze::generate(const MazeConfig& config, uint64_t seed) {
  Maze m;
  m.config_ = config;
  m.geometry_ = maze_geometry(config);
  m.seed_ = seed;
  const int64_t c = m.geometry_.cells, T = m.geometry_.tiles;
  m.walls_.assign(static_cast<size_t>(T * T), 1);
  for (int64_t r = 0; r < c; ++r)
    for (int64_t k = 0; k < c; ++k) m.walls_[(2 * r + 1) * T + 2 * k + 1] = 0;

  // Recursive backtracker: walk to a random unvisited neighbour, back up when there is none.
  std::mt19937_64 rng(seed);
  std::vector<uint8_t> visited(static_cast<size_t>(c * c), 0);
  std::vector<int64_t> stack;
  const auto start = static_cast<int64_t>(draw_below(rng, c * c));
  visited[start] = 1;
  stack.push_back(start);
  while (!stack.empty()) {
    const Cell cur{stack.back() / c, stack.back() % c};
    int options[4], n = 0;
    for (int a = 1; a < kMazeActions; ++a) {
      const Cell nb = neighbour(cur, a);
      if (nb.row >= 0 && nb.row < c && nb.col >= 0 && nb.col < c && !visited[nb.row * c + nb.col]) options[n++] = a;
    }
    if (n == 0) {
      stack.pop_back();
      continue;
    }
    const int a = options[draw_below(rng, n)];
    const Cell nb = neighbour(cur, a);
    m.walls_[(2 * cur.row + 1 + kRowStep[a]) * T + 2 * cur.col + 1 + kColStep[a]] = 0;
    visited[nb.row * c + nb.col] = 1;
    stack.push_back(nb.row * c + nb.col);
  }

  if (config.loops > 0) {
    // Inner walls between two cells have exactly one odd tile coordinate.
    std::vector<int64_t> closed;
    for (int64_t tr = 1; tr < T - 1; ++tr)
      for (int64_t tc = 1; tc < T - 1; ++tc)
        if ((tr % 2) != (tc % 2) && m.walls_[tr * T + tc]) closed.push_back(tr * T + tc);
    const auto n = static_cast<int64_t>(closed.size());
    const int64_t remove = std::min<int64_t>(n, std::llround(config.loops * static_cast<double>(n)));
    for (int64_t i = 0; i < remove; ++i) {  // partial Fisher-Yates
      const int64_t j = i + static_cast<int64_t>(draw_below(rng, n - i));
      std::swap(closed[i], closed[j]);
      m.walls_[closed[i]] = 0;
    }
  }

  const MazeGeometry& g = m.geometry_;
  m.background_.assign(static_cast<size_t>(g.image * g.image * 3), 0);
  for (size_t i = 0; i < m.background_.size(); i += 3)
    m.background_[i] = kMazeFloor.r, m.background_[i + 1] = kMazeFloor.g, m.background_[i + 2] = kMazeFloor.b;
  for (int64_t tr = 0; tr < T; ++tr)
    for (int64_t tc = 0; tc < T; ++tc)
      if (m.walls_[tr * T + tc]) fill_tile(m.background_.data(), g, tr, tc, kMazeWall);
  return m;
}

bool Maze::contains(Cell cell) const {
  return cell.row >= 0 && cell.row < cells() && cell.col >= 0 && cell.col < cells();
}

void Maze::check_cell(const char* op, Cell cell) const {
  GCQ_CHECK(contains(cell), op,
            "cell (" << cell.row << ", " << cell.col << ") is outside the " << cells() << " x " << cells()
                     << " maze");
}

bool Maze::wall_tile(int64_t tile_row, int64_t tile_col) const {
  const int64_t T = geometry_.tiles;
  GCQ_CHECK(tile_row >= 0 && tile_row < T && tile_col >= 0 && tile_col < T, "gcq::Maze::wall_tile",
            "tile (" << tile_row << ", " << tile_col << ") is outside the " << T << " x " << T << " tile grid");
  return walls_[tile_row * T + tile_col] != 0;
}

bool Maze::open(int64_t r, int64_t c, int action) const {
  check_cell("gcq::Maze::open", {r, c});
  check_action("gcq::Maze::open", action);
  // The border is wall, so an open move never leaves the grid.
  return walls_[(2 * r + 1 + kRowStep[action]) * geometry_.tiles + 2 * c + 1 + kColStep[action]] == 0;
}

Cell Maze::move(Cell from, int action) const { return open(from, action) ? neighbour(from, action) : from; }

int64_t Maze::passages() const {
  const int64_t T = geometry_.tiles;
  int64_t n = 0;
  for (int64_t tr = 1; tr < T - 1; ++tr)
    for (int64_t tc = 1; tc < T - 1; ++tc) n += (tr % 2) != (tc % 2) && !walls_[tr * T + tc];
  return n;
}

std::vector<int64_t> Maze::distances(Cell from) const {
  check_cell("gcq::Maze::distances", from);
  const int64_t c = cells();
  std::vector<int64_t> dist(static_cast<size_t>(c * c), -1);
  std::deque<Cell> queue{from};
  dist[from.row * c + from.col] = 0;
  while (!queue.empty()) {
    const Cell cur = queue.front();
    queue.pop_front();
    for (int a = 1; a < kMazeActions; ++a) {
      if (!open(cur, a)) continue;
      const Cell nb = neighbour(cur, a);
      int64_t& d = dist[nb.row * c + nb.col];
      if (d < 0) d = dist[cur.row * c + cur.col] + 1, queue.push_back(nb);
    }
  }
  return dist;
}

int64_t Maze::distance(Cell from, Cell to) const {
  check_cell("gcq::Maze::distance", to);
  return distances(from)[to.row * cells() + to.col];
}

std::vector<int> Maze::shortest_path(Cell from, Cell to) const {
  const char* op = "gcq::Maze::shortest_path";
  check_cell(op, from);
  const auto dist = distances(to);  // from the target: each step goes one closer
  const int64_t c = cells();
  GCQ_CHECK(dist[from.row * c + from.col] >= 0, op,
            "cell (" << to.row << ", " << to.col << ") is unreachable from (" << from.row << ", " << from.col << ")");
  std::vector<int> path;
  Cell cur = from;
  while (cur != to) {
    for (int a = 1; a < kMazeActions; ++a) {
      if (!open(cur, a)) continue;
      const Cell nb = neighbour(cur, a);
      if (dist[nb.row * c + nb.col] == dist[cur.row * c + cur.col] - 1) {
        path.push_back(a);
        cur = nb;
        break;
      }
    }
  }
  return path;
}

void Maze::render_into(uint8_t* dst, Cell agent, Cell goal) const {
  check_cell("gcq::Maze::render (agent)", agent);
  check_cell("gcq::Maze::render (goal)", goal);
  std::memcpy(dst, background_.data(), background_.size());
  fill_tile(dst, geometry_, 2 * goal.row + 1, 2 * goal.col + 1, kMazeGoal);
  fill_tile(dst, geometry_, 2 * agent.row + 1, 2 * agent.col + 1, kMazeAgent);
}

torch::Tensor Maze::render(Cell agent, Cell goal) const {
  auto out = torch::empty({geometry_.image, geometry_.image, 3}, torch::kUInt8);
  render_into(out.data_ptr<uint8_t>(), agent, goal);
  return out;
}

// ---------------------------------------------------------------------------- environment

MazeEnv::MazeEnv(const MazeConfig& config) : config_(config) { check_maze_config(config); }

torch::Tensor MazeEnv::reset(uint64_t maze_seed, uint64_t episode_seed) {
  if (!maze_ || maze_->seed() != maze_seed) maze_ = Maze::generate(config_, maze_seed);
  std::mt19937_64 rng(episode_seed);
  place(*maze_, rng, agent_, goal_);
  return observation();
}

const Maze& MazeEnv::maze() const {
  GCQ_CHECK(maze_.has_value(), "gcq::MazeEnv", "no maze yet: call reset(maze_seed, episode_seed) first");
  return *maze_;
}

StepResult MazeEnv::step(int action) {
  const Cell to = maze().move(agent_, action);
  StepResult r;
  r.moved = to != agent_;
  r.effective_action = r.moved ? action : 0;
  agent_ = to;
  r.observation = observation();
  return r;
}

torch::Tensor MazeEnv::observation() const { return maze().render(agent_, goal_); }

Cell MazeEnv::agent() const {
  maze();
  return agent_;
}

Cell MazeEnv::goal() const {
  maze();
  return goal_;
}

void MazeEnv::set_agent(Cell cell) {
  maze().check_cell("gcq::MazeEnv::set_agent", cell);
  agent_ = cell;
}

void MazeEnv::set_goal(Cell cell) {
  maze().check_cell("gcq::MazeEnv::set_goal", cell);
  goal_ = cell;
}

// ---------------------------------------------------------------------------- datasets

void check_maze_dataset_config(const MazeDatasetConfig& config) {
  const char* op = "gcq::MazeDatasetConfig";
  check_maze_config(config.maze);
  GCQ_CHECK(config.mazes >= 1, op, "data.mazes must be >= 1, got " << config.mazes);
  GCQ_CHECK(config.episodes_per_maze >= 1, op, "data.episodes_per_maze must be >= 1, got " << config.episodes_per_maze);
  GCQ_CHECK(config.steps >= 1, op, "data.steps (frames per episode) must be >= 1, got " << config.steps);
  GCQ_CHECK(std::isfinite(config.stay_prob) && config.stay_prob >= 0 && config.stay_prob <= 1, op,
            "data.stay_prob must be in [0, 1], got " << config.stay_prob);
  GCQ_CHECK(std::isfinite(config.momentum) && config.momentum >= 0 && config.momentum <= 1, op,
            "data.momentum must be in [0, 1], got " << config.momentum);
  constexpr auto kMaxSeed = static_cast<uint64_t>(std::numeric_limits<int64_t>::max());
  GCQ_CHECK(config.seed_offset <= kMaxSeed - static_cast<uint64_t>(config.mazes), op,
            "data.seed_offset + data.mazes must stay below 2^63 (maze seeds are stored as int64), got seed_offset "
                << config.seed_offset);
}

nlohmann::json maze_dataset_config_to_json(const MazeDatasetConfig& c) {
  return {{"maze", {{"cells", c.maze.cells}, {"image", c.maze.image}, {"loops", c.maze.loops}}},
          {"mazes", c.mazes},
          {"seed_offset", c.seed_offset},
          {"episodes_per_maze", c.episodes_per_maze},
          {"steps", c.steps},
          {"stay_prob", c.stay_prob},
          {"momentum", c.momentum},
          {"seed", c.seed}};
}

MazeDatasetConfig maze_dataset_config_from_json(const nlohmann::json& j, const std::string& source) {
  const char* op = "gcq::maze_dataset_config_from_json";
  auto object = [&](const nlohmann::json& o, const std::string& where, const std::vector<std::string>& keys) {
    GCQ_CHECK(o.is_object(), op, source << ": '" << where << "' must be an object, got " << o.dump());
    for (const auto& item : o.items())
      GCQ_CHECK(std::find(keys.begin(), keys.end(), item.key()) != keys.end(), op,
                source << ": unknown key '" << where << "." << item.key() << "'");
    for (const auto& k : keys) GCQ_CHECK(o.contains(k), op, source << ": missing key '" << where << "." << k << "'");
  };
  auto integer = [&](const nlohmann::json& v, const std::string& key) {
    GCQ_CHECK(v.is_number_integer(), op, source << ": '" << key << "' must be an integer, got " << v.dump());
    return v.get<int64_t>();
  };
  auto seed = [&](const nlohmann::json& v, const std::string& key) {
    GCQ_CHECK(v.is_number_unsigned() || (v.is_number_integer() && v.get<int64_t>() >= 0), op,
              source << ": '" << key << "' must be an integer >= 0, got " << v.dump());
    return v.get<uint64_t>();
  };
  auto number = [&](const nlohmann::json& v, const std::string& key) {
    GCQ_CHECK(v.is_number(), op, source << ": '" << key << "' must be a number, got " << v.dump());
    return v.get<double>();
  };
  object(j, "config", {"maze", "mazes", "seed_offset", "episodes_per_maze", "steps", "stay_prob", "momentum", "seed"});
  object(j["maze"], "config.maze", {"cells", "image", "loops"});
  MazeDatasetConfig c;
  c.maze.cells = integer(j["maze"]["cells"], "maze.cells");
  c.maze.image = integer(j["maze"]["image"], "maze.image");
  c.maze.loops = number(j["maze"]["loops"], "maze.loops");
  c.mazes = integer(j["mazes"], "mazes");
  c.seed_offset = seed(j["seed_offset"], "seed_offset");
  c.episodes_per_maze = integer(j["episodes_per_maze"], "episodes_per_maze");
  c.steps = integer(j["steps"], "steps");
  c.stay_prob = number(j["stay_prob"], "stay_prob");
  c.momentum = number(j["momentum"], "momentum");
  c.seed = seed(j["seed"], "seed");
  try {
    check_maze_dataset_config(c);
  } catch (const Error& e) {
    fail(op, source + ": " + e.what());
  }
  return c;
}

uint64_t maze_episode_seed(uint64_t dataset_seed, uint64_t maze_seed, int64_t episode) {
  return splitmix64(splitmix64(splitmix64(dataset_seed) ^ maze_seed) ^ static_cast<uint64_t>(episode));
}

bool maze_seeds_overlap(const MazeDatasetConfig& a, const MazeDatasetConfig& b) {
  const uint64_t a_end = a.seed_offset + static_cast<uint64_t>(a.mazes);
  const uint64_t b_end = b.seed_offset + static_cast<uint64_t>(b.mazes);
  return a.seed_offset < b_end && b.seed_offset < a_end;
}

MazeDataset generate_maze_dataset(const MazeDatasetConfig& config) {
  check_maze_dataset_config(config);
  const int64_t E = config.mazes * config.episodes_per_maze, L = config.steps, H = config.maze.image;
  const int64_t frame_bytes = H * H * 3;
  MazeDataset ds;
  ds.config = config;
  ds.frames = torch::empty({E, L, H, H, 3}, torch::kUInt8);
  ds.actions = torch::empty({E, L - 1}, torch::kInt64);
  ds.intended = torch::empty({E, L - 1}, torch::kInt64);
  ds.positions = torch::empty({E, L, 2}, torch::kInt64);
  ds.goals = torch::empty({E, 2}, torch::kInt64);
  ds.maze_seeds = torch::empty({E}, torch::kInt64);
  uint8_t* frames = ds.frames.data_ptr<uint8_t>();
  int64_t* actions = ds.actions.data_ptr<int64_t>();
  int64_t* intended = ds.intended.data_ptr<int64_t>();
  int64_t* positions = ds.positions.data_ptr<int64_t>();
  int64_t* goals = ds.goals.data_ptr<int64_t>();
  int64_t* seeds = ds.maze_seeds.data_ptr<int64_t>();

  for (int64_t m = 0; m < config.mazes; ++m) {
    const uint64_t maze_seed = config.seed_offset + static_cast<uint64_t>(m);
    const Maze maze = Maze::generate(config.maze, maze_seed);
    for (int64_t k = 0; k < config.episodes_per_maze; ++k) {
      const int64_t e = m * config.episodes_per_maze + k;
      std::mt19937_64 rng(maze_episode_seed(config.seed, maze_seed, k));
      Cell agent, goal;
      place(maze, rng, agent, goal);
      seeds[e] = static_cast<int64_t>(maze_seed);
      goals[e * 2] = goal.row, goals[e * 2 + 1] = goal.col;
      int previous = 0;
      for (int64_t t = 0; t < L; ++t) {
        maze.render_into(frames + (e * L + t) * frame_bytes, agent, goal);
        positions[(e * L + t) * 2] = agent.row, positions[(e * L + t) * 2 + 1] = agent.col;
        if (t == L - 1) break;
        const int a = draw_action(maze, agent, previous, config, rng);
        const Cell to = maze.move(agent, a);
        previous = to != agent ? a : 0;
        intended[e * (L - 1) + t] = a;
        actions[e * (L - 1) + t] = previous;
        agent = to;
      }
    }
  }
  return ds;
}

void save_maze_dataset(const std::string& dir, const MazeDataset& ds) {
  const char* op = "gcq::save_maze_dataset";
  check_maze_dataset_config(ds.config);
  const std::string why = shape_reason(ds.config, "the dataset's config");
  for (const auto& f : kArrayFiles)
    check_array(op, std::string("dataset.") + f.file, ds.*f.member, f.dtype, expected_shape(f.file, ds.config), why);
  make_dirs(dir);
  const std::string meta_path = dir + "/meta.json";
  std::error_code ec;
  std::filesystem::remove(meta_path, ec);
  GCQ_CHECK(!ec, op, meta_path << ": cannot remove the old file: " << ec.message());
  for (const auto& f : kArrayFiles) save_npy(dir + "/" + f.file, ds.*f.member);
  nlohmann::json files;
  files["frames.npy"] = "uint8 (E, L, H, W, 3)";
  files["actions.npy"] = "int64 (E, L-1): effective action from frame t to t+1 (0 when a wall blocked the move)";
  files["intended.npy"] = "int64 (E, L-1): the random-walk policy's action";
  files["positions.npy"] = "int64 (E, L, 2): agent (row, col)";
  files["goals.npy"] = "int64 (E, 2): goal (row, col)";
  files["maze_seeds.npy"] = "int64 (E): episode e = m * episodes_per_maze + k";
  auto rgb = [](Rgb c) { return nlohmann::json::array({c.r, c.g, c.b}); };
  const nlohmann::json meta = {
      {"format", kFormatName},
      {"version", kFormatVersion},
      {"config", maze_dataset_config_to_json(ds.config)},
      {"episodes", ds.episodes()},
      {"frames", ds.steps()},
      {"image", ds.config.maze.image},
      {"actions", {"stay", "up", "down", "left", "right"}},
      {"colours", {{"floor", rgb(kMazeFloor)}, {"wall", rgb(kMazeWall)}, {"agent", rgb(kMazeAgent)}, {"goal", rgb(kMazeGoal)}}},
      {"files", files}};
  save_json(meta_path, meta);
}

MazeDataset load_maze_dataset(const std::string& dir) {
  const char* op = "gcq::load_maze_dataset";
  const std::string regenerate = "regenerate the dataset (delete " + dir + " and rerun the command that wrote it)";
  const std::string meta_path = dir + "/meta.json";
  GCQ_CHECK(file_exists(meta_path), op,
            meta_path << ": missing; " << dir << " is not a maze dataset folder or its save was interrupted: "
                      << regenerate);
  const auto meta = load_json(meta_path);
  GCQ_CHECK(meta.is_object() && meta.contains("format") && meta["format"] == kFormatName, op,
            meta_path << ": not a maze dataset description (expected \"format\": \"" << kFormatName << "\")");
  GCQ_CHECK(meta.contains("version") && meta["version"] == kFormatVersion, op,
            meta_path << ": format version " << (meta.contains("version") ? meta["version"].dump() : "missing")
                      << ", this gcq reads version " << kFormatVersion << ": " << regenerate);
  GCQ_CHECK(meta.contains("config"), op, meta_path << ": missing key 'config'");
  MazeDataset ds;
  ds.config = maze_dataset_config_from_json(meta["config"], meta_path);
  const int64_t E = ds.config.mazes * ds.config.episodes_per_maze;
  auto count = [&](const char* key) {
    return meta.contains(key) && meta[key].is_number_integer() ? meta[key].get<int64_t>() : int64_t(-1);
  };
  GCQ_CHECK(count("episodes") == E && count("frames") == ds.config.steps, op,
            meta_path << ": 'episodes' and 'frames' are " << meta.value("episodes", nlohmann::json()).dump() << " and "
                      << meta.value("frames", nlohmann::json()).dump() << ", but its config gives " << E << " and "
                      << ds.config.steps);
  const std::string why = shape_reason(ds.config, "meta.json");
  for (const auto& f : kArrayFiles) {
    const std::string path = dir + "/" + f.file;
    // Folders written before intended actions were kept lack intended.npy: the intended
    // actions are then unknown (undefined), and the commands that need them say so.
    if (std::string(f.file) == "intended.npy" && !file_exists(path)) continue;
    GCQ_CHECK(file_exists(path), op, path << ": missing; the dataset folder is incomplete: " << regenerate);
    ds.*f.member = load_npy(path);
    check_array(op, path, ds.*f.member, f.dtype, expected_shape(f.file, ds.config), why);
  }
  if (ds.intended.defined()) {
    // An effective action is the intended one, or a stay (the move was blocked).
    const auto bad = (ds.actions != ds.intended) & (ds.actions != 0);
    if (bad.any().item<bool>()) {
      const auto at = bad.flatten().nonzero()[0].item<int64_t>();
      const int64_t e = at / (ds.config.steps - 1), t = at % (ds.config.steps - 1);
      fail(op, dir + "/actions.npy: episode " + std::to_string(e) + ", step " + std::to_string(t) + ": effective action " +
                   std::to_string(ds.actions[e][t].item<int64_t>()) + " is neither the intended action " +
                   std::to_string(ds.intended[e][t].item<int64_t>()) + " (intended.npy) nor a stay (0)");
    }
  }
  return ds;
}

MazeDatasetConfig train_data_config(const DataOptions& o) {
  MazeDatasetConfig d;
  d.maze = {o.cells, o.image, o.loops};
  d.mazes = o.mazes;
  d.seed_offset = kMazeTrainSeedBegin;
  d.episodes_per_maze = o.episodes_per_maze;
  d.steps = o.steps;
  d.stay_prob = o.stay_prob;
  d.momentum = o.momentum;
  d.seed = static_cast<uint64_t>(o.seed);
  return d;
}

MazeDatasetConfig heldout_data_config(const DataOptions& o, bool unseen_mazes, int64_t steps, int64_t episodes) {
  GCQ_CHECK(episodes >= 1, "gcq::heldout_data_config", "episodes must be >= 1, got " << episodes);
  MazeDatasetConfig d = train_data_config(o);
  d.steps = steps > 0 ? steps : d.steps;
  d.seed = d.seed + 7919;  // other placements and walks than the training episodes
  if (unseen_mazes) {
    d.seed_offset = kMazeUnseenSeedBegin;
    d.mazes = episodes;
    d.episodes_per_maze = 1;
  } else {
    d.mazes = std::min(episodes, d.mazes);
    d.episodes_per_maze = (episodes + d.mazes - 1) / d.mazes;
  }
  return d;
}

MazeDataset training_dataset(const DataOptions& o) {
  if (o.dir.empty()) return generate_maze_dataset(train_data_config(o));
  auto data = load_maze_dataset(o.dir);  // errors name the file
  GCQ_CHECK(data.config.maze.cells == o.cells && data.config.maze.image == o.image, "gcq train",
            o.dir << ": the dataset has " << data.config.maze.cells << "x" << data.config.maze.cells << "-cell mazes at "
                  << data.config.maze.image << " px, the config asks for data.cells = " << o.cells
                  << " and data.image = " << o.image);
  return data;
}

}  // namespace gcq
