// The data.* options of the built-in datasets: which dataset, the episodes' length and
// random walk (every dataset), the maze's (cells, loops, mazes), the photo world's
// (images, positions, headings, view, world) and the factor files' (file, factors).
#pragma once
#include <cstdint>
#include <string>
#include <vector>

#include "gcq/core/config.h"

namespace gcq {

struct DataOptions {
  std::string name = "maze";  // the dataset (data/dataset.h's registry)
  std::string dir;
  int64_t cells = 7;
  int64_t image = 32;        // frame height H in pixels (and width, for square frames)
  int64_t image_width = 0;   // frame width W in pixels; 0: W = H
  double loops = 0.0;
  int64_t mazes = 200;
  int64_t episodes_per_maze = 8;
  int64_t steps = 48;
  double stay_prob = 0.1;
  double momentum = 0.5;
  int64_t seed = 0;
  // The photo world (data/photo.h).
  std::string images;  // a photograph or a folder of them; empty: the default photographs
  int64_t positions = 8;
  int64_t headings = 16;
  int64_t view = 48;
  int64_t world = 128;
  int64_t heldout_worlds = 4;
  int64_t train_worlds = 0;
  std::string first_photo = "auto";  // photo: the photograph put first (data/photo.h)
  int64_t episodes_per_world = 96;
  int64_t limit = 0;  // single images: the most images read of each split (0: all)
  // The factor-walk datasets' files (data/shapes.h, data/mpi3d.h).
  std::string file;     // shapes: 3dshapes.h5 (empty: the renderer); mpi3d: the .npz
  std::string factors;  // mpi3d: "a,b,c,d,e,f,g", a layout other than the published ones

  int64_t frame_height() const { return image; }
  int64_t frame_width() const { return image_width > 0 ? image_width : image; }

  // datasets: the registered names (data/dataset.h), passed in by the schema.
  template <class V>
  void visit(V& v, const std::vector<std::string>& datasets = {"maze"}) {
    v(name, "name", "dataset: " + join_names(datasets), one_of(datasets));
    v(dir, "dir",
      "maze, episodes: a saved dataset folder (gcq dataset) to train on; cifar10: the folder of its binary batches; "
      "fashion_mnist: the folder of its four .gz files (empty: Debian's dataset-fashion-mnist)",
      text("a folder path"));
    v(cells, "cells", "maze: size in cells", int_in(3, 64));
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
    v(loops, "loops", "maze: fraction of extra inner walls removed (0 = perfect maze)", number_in(0, 1));
    v(mazes, "mazes", "maze: training mazes (seeds 0 ..)", int_in(1, 1000));
    v(episodes_per_maze, "episodes_per_maze", "maze: random-walk episodes per training maze", int_in(1, 100000));
    v(steps, "steps", "frames per training episode", int_in(2, 100000));
    v(stay_prob, "stay_prob", "random walk: probability of staying", number_in(0, 1));
    v(momentum, "momentum", "random walk: probability of repeating the last move", number_in(0, 1));
    v(seed, "seed", "seed of episode placement and walks", int_in(0, 1 << 30));
    v(images, "images",
      "photo: a PNG/JPEG photograph or a folder of them (searched recursively); empty: the photographs of "
      "Debian's plasma-workspace-wallpapers. image_folder: the folder of class folders",
      text("a file or folder path"));
    v(positions, "positions", "photo: standing positions per side of the square lattice", int_in(2, 64));
    v(headings, "headings", "photo: headings H (a turn is 360/H degrees; H = the torus side returns the codes)",
      int_in(2, 360));
    v(view, "view", "photo: the side of the square a view sees, in pixels of the photo's square", int_in(4, 4096));
    v(world, "world", "photo: the photo's central square, resized to this many pixels per side", int_in(16, 4096));
    v(heldout_worlds, "heldout_worlds",
      "photo, episodes, single images: the last worlds (photographs in name order; world ids; classes) held out as "
      "unseen worlds",
      int_in(1, 1000));
    v(train_worlds, "train_worlds",
      "photo: the photographs trained on, the first this many in name order (0: every one not held out)",
      int_in(0, 100000));
    v(first_photo, "first_photo",
      "photo: the photograph put first, so that data.train_worlds 1 trains on it: a file name, its stem or a "
      "wallpaper's folder name; 'auto': ColorfulCups among the default photographs (measured, docs/experiments.md "
      "§8), name order for data.images; empty: name order",
      text("a photograph's name, 'auto' or empty"));
    v(episodes_per_world, "episodes_per_world",
      "photo, shapes, mpi3d: random-walk episodes per training world (photograph; shape and orientation; object)",
      int_in(1, 100000));
    v(limit, "limit", "fashion_mnist, cifar10, image_folder: the most images read of each split (0: all)",
      int_in(0, 100000000));
    v(file, "file",
      "shapes: the real 3dshapes.h5 (HDF5); mpi3d: the .npz file; empty for shapes: the built-in renderer",
      text("a file path"));
    v(factors, "factors",
      "mpi3d: the factor sizes \"a,b,c,d,e,f,g\" (object colour, shape, size, camera height, background colour, "
      "horizontal axis, vertical axis) of an archive in neither published layout; their product is its image "
      "count. Empty: told by the count (460800 or 1036800 images)",
      [](const Json& j) -> std::string {
        const std::string want = "empty or seven comma-separated integers >= 1 (\"4,4,2,3,3,40,40\")";
        if (!j.is_string()) return want;
        const std::string s = j.get<std::string>();
        if (s.empty()) return "";
        int sizes = 0;
        bool digit = false;
        for (size_t i = 0; i <= s.size(); ++i) {
          if (i == s.size() || s[i] == ',') {
            if (!digit) return want;
            ++sizes, digit = false;
          } else if (s[i] >= '0' && s[i] <= '9') {
            if (!digit && s[i] == '0' && (i + 1 == s.size() || s[i + 1] == ',')) return want;
            digit = true;
          } else if (s[i] != ' ') {
            return want;
          }
        }
        return sizes == 7 ? "" : want;
      });
  }
};

}  // namespace gcq
