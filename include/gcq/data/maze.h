// The built-in 2D maze: seeded perfect mazes (recursive backtracker, optional loops), a
// top-down RGB renderer, a step environment, offline random-walk datasets saved as .npy
// folders, and the object-level metrics read from (decoded) frames: where the agent is,
// and how many wall pixels are wrong. Left out: partial views, textures, moving goals.
#pragma once
#include <torch/torch.h>

#include <cstdint>
#include <nlohmann/json.hpp>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "gcq/core/config.h"
#include "gcq/data/options.h"

namespace gcq {

// Determinism: everything random is drawn from std::mt19937_64 (fully specified by the
// standard) through gcq's own bounded draws, never std::*_distribution (implementation-
// defined), so a seed gives the same maze and episodes on every platform.

// Actions: 0 stay, 1 up (row - 1), 2 down (row + 1), 3 left (col - 1), 4 right (col + 1).
// A move into a wall leaves the agent where it is and its *effective* action is 0 (stay);
// datasets record effective actions in `actions` and the policy's choices in `intended`.

constexpr int kMazeActions = 5;  // A
extern const char* const kMazeActionNames[kMazeActions];  // "stay", "up", "down", "left", "right"

// Colours: floor black, walls grey-blue, agent red, goal green. The agent and the goal
// fill one cell tile each; the agent is drawn over the goal when they share a cell.
struct Rgb {
  uint8_t r, g, b;
};
constexpr Rgb kMazeFloor{0, 0, 0};
constexpr Rgb kMazeWall{96, 112, 176};
constexpr Rgb kMazeAgent{230, 40, 40};
constexpr Rgb kMazeGoal{40, 200, 70};

// Maze seeds: the project trains on [0, 1000) and holds out mazes from 1,000,000 on, so
// "unseen" mazes are never training mazes (maze_seeds_overlap checks two datasets).
constexpr uint64_t kMazeTrainSeedBegin = 0;
constexpr int64_t kMazeTrainSeeds = 1000;
constexpr uint64_t kMazeUnseenSeedBegin = 1000000;

struct MazeConfig {
  int64_t cells = 7;   // data.cells: cells per side c, in [3, 64]
  int64_t image = 32;  // data.image: pixels per side; needs at least 2c+1
  double loops = 0.0;  // data.loops: fraction of the perfect maze's inner walls removed, in [0, 1]
};
// Errors name the option: "[gcq::MazeConfig] data.cells must be in [3, 64], got 2".
void check_maze_config(const MazeConfig& config);

struct Cell {
  int64_t row = 0, col = 0;
};
inline bool operator==(const Cell& a, const Cell& b) { return a.row == b.row && a.col == b.col; }
inline bool operator!=(const Cell& a, const Cell& b) { return !(a == b); }
// The cell one move away, ignoring walls (and the grid's edge).
Cell neighbour(Cell from, int action);

// A maze of c x c cells is a grid of (2c+1) x (2c+1) tiles: cell (r, c) is tile (2r+1, 2c+1),
// the tiles between cells are walls or passages, the border is wall. It is drawn at
// image x image pixels, p = floor(image / (2c+1)) pixels per tile, centred; the leftover
// margin is floor-coloured. Rows go down the image, columns right. The geometry is the same
// for every maze of one MazeConfig.
struct MazeGeometry {
  int64_t cells = 0;   // c
  int64_t tiles = 0;   // 2c + 1
  int64_t pixels = 0;  // p, pixels per tile side
  int64_t offset = 0;  // margin before tile 0, on both axes
  int64_t image = 0;   // H = W
  int64_t tile_origin(int64_t tile) const { return offset + tile * pixels; }  // first pixel of a tile row/col
};
MazeGeometry maze_geometry(const MazeConfig& config);  // checks the config

class Maze {
 public:
  static Maze generate(const MazeConfig& config, uint64_t seed);

  int64_t cells() const { return geometry_.cells; }
  const MazeGeometry& geometry() const { return geometry_; }
  const MazeConfig& config() const { return config_; }
  uint64_t seed() const { return seed_; }

  bool contains(Cell cell) const;  // inside the c x c grid
  void check_cell(const char* op, Cell cell) const;  // error naming `op` when outside
  bool wall_tile(int64_t tile_row, int64_t tile_col) const;
  // Whether `action` can be taken from cell (r, c); stay is always open.
  bool open(int64_t r, int64_t c, int action) const;
  bool open(Cell from, int action) const { return open(from.row, from.col, action); }
  // The cell after `action`: `from` itself when a wall blocks it.
  Cell move(Cell from, int action) const;
  // Open walls between cells (c*c - 1 for a perfect maze: a spanning tree).
  int64_t passages() const;

  // BFS distance in moves from `from` to every cell, row-major (r * c + col); -1 unreachable.
  std::vector<int64_t> distances(Cell from) const;
  int64_t distance(Cell from, Cell to) const;  // -1 when unreachable
  // A shortest list of moves (actions 1-4) from `from` to `to`; empty when from == to.
  // With loops, ties go to the lowest action id. Unreachable is an error.
  std::vector<int> shortest_path(Cell from, Cell to) const;

  torch::Tensor render(Cell agent, Cell goal) const;  // uint8 (H, W, 3)
  // The raw path the datasets use: writes H*W*3 bytes at `dst`.
  void render_into(uint8_t* dst, Cell agent, Cell goal) const;

 private:
  MazeConfig config_;
  MazeGeometry geometry_;
  uint64_t seed_ = 0;
  std::vector<uint8_t> walls_;       // (tiles, tiles), 1 = wall
  std::vector<uint8_t> background_;  // (H, W, 3): the maze without agent and goal
};

struct StepResult {
  torch::Tensor observation;  // uint8 (H, W, 3)
  int effective_action = 0;   // the action taken: 0 when a wall blocked the move
  bool moved = false;
};

class MazeEnv {
 public:
  explicit MazeEnv(const MazeConfig& config);
  // Generates (or keeps) the maze of `maze_seed` and places agent and goal at distinct
  // cells drawn from `episode_seed`. Returns the observation.
  torch::Tensor reset(uint64_t maze_seed, uint64_t episode_seed);
  StepResult step(int action);
  torch::Tensor observation() const;

  Cell agent() const;
  Cell goal() const;
  void set_agent(Cell cell);  // a cell outside the maze is an error (cells are never walls)
  void set_goal(Cell cell);
  const Maze& maze() const;

 private:
  MazeConfig config_;
  std::optional<Maze> maze_;  // empty before the first reset
  Cell agent_, goal_;
};

// ---------------------------------------------------------------------------- datasets

// Episodes are random walks: each step stays with probability stay_prob; otherwise, with
// probability momentum it repeats the previous step's effective move when that move is open,
// else it draws one of the four moves uniformly (blocked moves included: they become stays).
// Episode k of maze seed s starts from std::mt19937_64(maze_episode_seed(seed, s, k)), the
// same draws as MazeEnv::reset(s, that seed): agent, then goal, then the policy.
struct MazeDatasetConfig {
  MazeConfig maze;
  int64_t mazes = 1;              // data.mazes: maze seeds [seed_offset, seed_offset + mazes)
  uint64_t seed_offset = 0;       // first maze seed (training 0, unseen kMazeUnseenSeedBegin; not an option)
  int64_t episodes_per_maze = 1;  // data.episodes_per_maze
  int64_t steps = 32;             // data.steps: frames per episode L (L - 1 actions)
  double stay_prob = 0.1;         // data.stay_prob
  double momentum = 0.5;          // data.momentum
  uint64_t seed = 0;              // data.seed: episode placement and policy
};
void check_maze_dataset_config(const MazeDatasetConfig& config);
nlohmann::json maze_dataset_config_to_json(const MazeDatasetConfig& config);
// Unknown or missing keys and bad values are errors naming `source` and the key.
MazeDatasetConfig maze_dataset_config_from_json(const nlohmann::json& j, const std::string& source);
uint64_t maze_episode_seed(uint64_t dataset_seed, uint64_t maze_seed, int64_t episode);
// Whether two datasets share a maze seed.
bool maze_seeds_overlap(const MazeDatasetConfig& a, const MazeDatasetConfig& b);

// Episode e = m * episodes_per_maze + k is episode k of maze seed seed_offset + m.
struct MazeDataset {
  MazeDatasetConfig config;
  torch::Tensor frames;      // uint8 (E, L, H, W, 3)
  torch::Tensor actions;     // int64 (E, L-1), effective: frame t -> t+1
  torch::Tensor intended;    // int64 (E, L-1), the policy's choice
  torch::Tensor positions;   // int64 (E, L, 2), agent (row, col)
  torch::Tensor goals;       // int64 (E, 2), (row, col)
  torch::Tensor maze_seeds;  // int64 (E)
  int64_t episodes() const { return frames.size(0); }
  int64_t steps() const { return frames.size(1); }
};
MazeDataset generate_maze_dataset(const MazeDatasetConfig& config);

// A folder of frames.npy, actions.npy, intended.npy, positions.npy, goals.npy,
// maze_seeds.npy and meta.json (format version, config, counts). meta.json is removed
// first and written last, so an interrupted save leaves a folder that fails to load.
void save_maze_dataset(const std::string& dir, const MazeDataset& dataset);
// Errors name the file: missing files, dtypes, and shapes that disagree with meta.json.
MazeDataset load_maze_dataset(const std::string& dir);

// ---------------------------------------------------------------------------- metrics

// Frames are (..., H, W, 3), uint8 or float in [0, 1] (decoded frames are clamped to it).
// Pixel distance is Euclidean in RGB scaled to [0, 1] per channel.
struct Location {
  Cell cell;              // the cell tile with the smallest mean distance to the colour
  double distance = 0.0;  // that mean distance (0 = exact)
  bool found = false;     // whether some pixel of that tile is within kMazeCloseDistance
};
constexpr double kMazeCloseDistance = 0.25;
Location locate_colour(const torch::Tensor& frame, Rgb colour, const MazeGeometry& geometry);  // (H, W, 3)
torch::Tensor locate_cells(const torch::Tensor& frames, Rgb colour, const MazeGeometry& geometry);  // (..., 2) int64
// Fraction of frames (..., H, W, 3) whose agent is located at positions (..., 2).
double agent_accuracy(const torch::Tensor& frames, const torch::Tensor& positions, const MazeGeometry& geometry);

// Strict object counts. A tile (any of the (2c+1)^2 tiles: cells, passages, walls) *shows* a
// colour when the mean distance of its pixels to the colour is at most kMazeCloseDistance;
// a faint smear does not. An object is drawn right when exactly one tile shows its colour
// and that tile is the object's cell; an object that should be hidden (the goal under the
// agent) is drawn right when no tile shows it. Two blobs, no blob, or one blob elsewhere are
// wrong.
struct TileCount {
  int64_t count = 0;  // tiles that show the colour
  Cell cell{-1, -1};  // with count == 1 and that tile a cell tile: its cell; else (-1, -1)
};
TileCount count_colour_tiles(const torch::Tensor& frame, Rgb colour, const MazeGeometry& geometry);  // (H, W, 3)
// frames (..., H, W, 3), cells (..., 2) where the object is, visible (...) bool (an undefined
// tensor: always visible) -> (...) bool, whether each frame draws the object right.
torch::Tensor strict_object_hits(const torch::Tensor& frames, Rgb colour, const torch::Tensor& cells,
                                 const torch::Tensor& visible, const MazeGeometry& geometry);

// The objects a maze frame shows, each with its colour; the agent moves, the goal is fixed
// per episode and hidden while the agent stands on it.
struct MazeObject {
  const char* name;
  Rgb colour;
};
extern const MazeObject kMazeObjects[2];  // {"agent", kMazeAgent}, {"goal", kMazeGoal}

// Per frame of decoded episodes (E, T, H, W, 3) with the agent at positions (E, T, 2) and the
// goal at goals (E, 2): strict hits of every object of kMazeObjects, (E, T) bool each (by
// name), and the lenient agent hit ("agent_lenient": the cell tile nearest the agent's colour
// is its cell, whatever else is drawn).
std::map<std::string, torch::Tensor> maze_object_hits(const torch::Tensor& frames, const torch::Tensor& positions,
                                                      const torch::Tensor& goals, const MazeGeometry& geometry);

// Over the pixels that are wall or floor in `truth` (agent and goal tiles and the margin
// excluded): the fraction whose wall/not-wall class in `decoded` (nearest palette colour)
// differs. decoded and truth are (..., H, W, 3) of one shape.
double wall_pixel_error(const torch::Tensor& decoded, const torch::Tensor& truth, const MazeGeometry& geometry);
// The same per frame: (...) float64, one pass over frames (..., H, W, 3).
torch::Tensor wall_pixel_errors(const torch::Tensor& decoded, const torch::Tensor& truth, const MazeGeometry& geometry);



// The datasets of the options: training episodes, and `episodes` new episodes of the
// training mazes or of unseen mazes (seeds from kMazeUnseenSeedBegin), `steps` frames each
// (0: data.steps).
MazeDatasetConfig train_data_config(const DataOptions& options);
MazeDatasetConfig heldout_data_config(const DataOptions& options, bool unseen_mazes, int64_t steps, int64_t episodes);

// The training episodes: loaded from data.dir when set (its maze size and image size must
// match the options), else generated.
MazeDataset training_dataset(const DataOptions& options);

}  // namespace gcq
