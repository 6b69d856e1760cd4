// A perfect reader (and drawer) of codes for planning tests and benchmarks: it finds the agent by its
// colour and puts moving module m at torus site (row + row0 + m * module_step, col + col0)
// (rows along theta, columns along phi, as the maze action map moves them); static codes 0.
#pragma once
#include "gcq/cann/codebook.h"
#include "gcq/data/maze_data.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/readers.h"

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

// A perfect drawer of codes: the maze with the agent at the cell the codes say (the inverse
// of oracle()); codes beyond the maze's cells draw the current observation (no move drawn).
inline CodeDrawer oracle_drawer(const MazeEnv& env, const Codebook& cb, const ActionMap& map, int64_t row0, int64_t col0,
                                int64_t module_step = 0) {
  return [&env, &cb, &map, row0, col0, module_step](const torch::Tensor& codes) {
    int64_t m0 = 0;
    while (map.module_group[m0] < 0) ++m0;
    std::vector<torch::Tensor> frames;
    for (int64_t i = 0; i < codes.size(0); ++i) {
      const int64_t k = codes[i][m0].item<int64_t>();
      const Cell cell = {k / cb.side() - row0 - m0 * module_step, k % cb.side() - col0};
      frames.push_back(env.maze().contains(cell) ? env.maze().render(cell, env.goal()) : env.observation());
    }
    return torch::stack(frames).to(torch::kFloat32);
  };
}

// A perfect judge of moves (the validity head's ceiling): from site k of the first moving
// module (the cell oracle() puts there), the log-odds (+-30: certain) that each action moves
// the agent in env's maze; sites beyond the maze's cells judge every move blocked.
inline MoveJudge oracle_judge(const MazeEnv& env, const Codebook& cb, const ActionMap& map, int64_t row0, int64_t col0,
                              int64_t module_step = 0) {
  return [&env, &cb, &map, row0, col0, module_step](const torch::Tensor&) {
    int64_t m0 = 0;
    while (map.module_group[m0] < 0) ++m0;
    auto open = torch::zeros({cb.size(), map.num_actions()}, torch::kBool);
    for (int64_t k = 0; k < cb.size(); ++k) {
      const Cell cell = {k / cb.side() - row0 - m0 * module_step, k % cb.side() - col0};
      if (!env.maze().contains(cell)) continue;
      for (int64_t a = 1; a < map.num_actions(); ++a) open[k][a] = env.maze().open(cell, static_cast<int>(a));
    }
    return open.to(torch::kFloat32) * 60.0 - 30.0;  // log-odds: certain either way
  };
}

}  // namespace gcq::test
