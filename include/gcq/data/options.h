// The data.* options: which dataset, the frames' size, the episodes' length and random walk,
// the worlds held out (what several datasets share, here), and each dataset's own, declared
// with it: maze_options.h, photo_options.h, factor_options.h. Their keys stay flat (data.cells,
// data.view, data.file).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "gcq/core/config.h"
#include "gcq/data/factor_options.h"
#include "gcq/data/maze_options.h"
#include "gcq/data/photo_options.h"

namespace gcq {

struct DataOptions : MazeOptions, PhotoOptions, FactorFileOptions {
  std::string name = "maze";  // the dataset (data/dataset.h's registry)
  std::string dir;
  int64_t image = 32;        // frame height H in pixels (and width, for square frames)
  int64_t image_width = 0;   // frame width W in pixels; 0: W = H
  int64_t steps = 48;
  double stay_prob = 0.1;
  double momentum = 0.5;
  int64_t seed = 0;
  int64_t heldout_worlds = 4;
  int64_t episodes_per_world = 96;
  int64_t limit = 0;  // single images: the most images read of each split (0: all)
  // "none": training never reads the episodes' actions; the model infers each step's
  // (docs/unknown_actions.md). The actions stay with the episodes for scoring.
  std::string actions = "given";

  int64_t frame_height() const { return image; }
  int64_t frame_width() const { return image_width > 0 ? image_width : image; }

  // datasets: the registered names (data/dataset.h), passed in by the schema.
  template <class V>
  void visit(V& v, const std::vector<std::string>& datasets = {"maze"}) {
    v(name, "name", "dataset: " + join_names(datasets), one_of(datasets));
    MazeOptions::visit(v);
    PhotoOptions::visit(v);
    FactorFileOptions::visit(v);
    v(dir, "dir",
      "maze, episodes: a saved dataset folder (gcq dataset) to train on; cifar10: the folder of its binary batches; "
      "fashion_mnist: the folder of its four .gz files (empty: Debian's dataset-fashion-mnist)",
      text("a folder path"));
    v(image, "image", "frame height in pixels (and width, unless data.image_width is set)", int_in(8, 512));
    v(image_width, "image_width",
      "frame width in pixels, for non-square frames (photo, episodes, image_folder; the paper's GSV views are "
      "80 wide, 40 high); 0: data.image (square)",
      [](const Json& j) -> std::string {
        const std::string want = "0 (square) or an integer in [8, 512]";
        if (!j.is_number_integer()) return want;
        const auto w = j.get<int64_t>();
        return w == 0 || (w >= 8 && w <= 512) ? "" : want;
      });
    v(steps, "steps", "frames per training episode", int_in(2, 100000));
    v(stay_prob, "stay_prob", "random walk: probability of staying", number_in(0, 1));
    v(momentum, "momentum", "random walk: probability of repeating the last move", number_in(0, 1));
    v(seed, "seed", "seed of episode placement and walks", int_in(0, 1 << 30));
    v(heldout_worlds, "heldout_worlds",
      "photo, episodes, single images: the last worlds (photographs in name order; world ids; classes) held out as "
      "unseen worlds",
      int_in(1, 1000));
    v(episodes_per_world, "episodes_per_world",
      "photo, shapes, mpi3d: random-walk episodes per training world (photograph; shape and orientation; object)",
      int_in(1, 100000));
    v(limit, "limit", "fashion_mnist, cifar10, image_folder: the most images read of each split (0: all)",
      int_in(0, 100000000));
    v(actions, "actions",
      "'given': train on the episodes' actions; 'none': train without them, the model infers each step's action "
      "from the frames (a folder without actions.npy needs it)",
      one_of({"given", "none"}));
  }
};

}  // namespace gcq
