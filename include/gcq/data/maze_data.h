// The built-in maze as a Dataset (data/dataset.h): episodes generated from data.* (or loaded
// from data.dir), the five moves, and the maze's frame metrics: strict agent and goal, the
// lenient agent, and wall-pixel error.
#pragma once
#include <memory>

#include "gcq/data/dataset.h"
#include "gcq/data/maze.h"

namespace gcq {

std::unique_ptr<Dataset> make_maze_data(const RunConfig& config);

// A maze dataset's episodes as Episodes: state (E, L, 4) = agent row, col, goal row, col.
Episodes maze_episodes(const MazeDataset& data);

}  // namespace gcq
