// The maze's data.* options (data/maze.h): its size, loops, and how many mazes and walks.
#pragma once
#include <cstdint>
#include <string>

#include "gcq/core/config.h"

namespace gcq {

struct MazeOptions {
  int64_t cells = 7;
  double loops = 0.0;
  int64_t mazes = 200;
  int64_t episodes_per_maze = 8;

  template <class V>
  void visit(V& v) {
    v(cells, "cells", "maze: size in cells", int_in(3, 64));
    v(loops, "loops", "maze: fraction of extra inner walls removed (0 = perfect maze)", number_in(0, 1));
    v(mazes, "mazes", "maze: training mazes (seeds 0 ..)", int_in(1, 1000));
    v(episodes_per_maze, "episodes_per_maze", "maze: random-walk episodes per training maze", int_in(1, 100000));
  }
};

}  // namespace gcq
