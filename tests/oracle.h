// A perfect reader of codes for planning tests and benchmarks: it finds the agent by its
// colour and puts moving module m at torus site (row + row0 + m * module_step, col + col0)
// (rows along theta, columns along phi, as the maze action map moves them); static codes 0.
#pragma once
#include "gcq/codebook.h"
#include "gcq/maze.h"
#include "gcq/planning.h"

namespace gcq::test {

inline CodeReader oracle(const MazeEnv& env, const Codebook& cb, const ActionMap& map, int64_t row0, int64_t col0,
                         int64_t module_step = 0) {
  return [&env, &cb, &map, row0, col0, module_step](const torch::Tensor& frames) {
    auto out = torch::zeros({frames.size(0), map.num_modules()}, torch::kInt64);
    const auto geom = env.maze().geometry();
    for (int64_t i = 0; i < frames.size(0); ++i) {
      const auto loc = locate_colour(frames[i], kMazeAgent, geom);
      for (int64_t m = 0; m < map.num_modules(); ++m)
        if (map.module_group[m] >= 0) out[i][m] = (loc.cell.row + row0 + m * module_step) * cb.side() + (loc.cell.col + col0);
    }
    return out;
  };
}

}  // namespace gcq::test
