// The photo world's data.* options (data/photo.h): the photographs, the lattice of poses, the view.
#pragma once
#include <cstdint>
#include <string>

#include "gcq/core/config.h"

namespace gcq {

struct PhotoOptions {
  std::string images;  // a photograph or a folder of them; empty: the default photographs
  int64_t positions = 8;
  int64_t headings = 16;
  int64_t view = 48;
  int64_t world = 128;
  int64_t train_worlds = 0;
  std::string first_photo = "auto";  // photo: the photograph put first (data/photo.h)

  template <class V>
  void visit(V& v) {
    v(images, "images",
      "photo: a PNG/JPEG photograph or a folder of them (searched recursively); empty: the photographs of "
      "Debian's plasma-workspace-wallpapers. image_folder: the folder of class folders",
      text("a file or folder path"));
    v(positions, "positions", "photo: standing positions per side of the square lattice", int_in(2, 64));
    v(headings, "headings", "photo: headings H (a turn is 360/H degrees; H = the torus side returns the codes)",
      int_in(2, 360));
    v(view, "view", "photo: the side of the square a view sees, in pixels of the photo's square", int_in(4, 4096));
    v(world, "world", "photo: the photo's central square, resized to this many pixels per side", int_in(16, 4096));
    v(train_worlds, "train_worlds",
      "photo: the photographs trained on, the first this many in name order (0: every one not held out)",
      int_in(0, 100000));
    v(first_photo, "first_photo",
      "photo: the photograph put first, so that data.train_worlds 1 trains on it: a file name, its stem or a "
      "wallpaper's folder name; 'auto': ColorfulCups among the default photographs (measured, docs/experiments.md "
      "§8), name order for data.images; empty: name order",
      text("a photograph's name, 'auto' or empty"));
  }
};

}  // namespace gcq
