// The photo world: street-view-like navigation on real photographs (the paper's GSV
// setting). A photograph's central square is a world; the agent stands on a lattice of
// positions x positions over it, faces one of H headings, and sees a crop around its
// position rotated to its heading (a partial view). Actions move it north, south, east
// or west on the lattice (allocentric; the border blocks a move, which then is a stay) or
// turn it left or right by 360/H degrees. A full turn returns exactly the same view.
//
// The world model's action map puts the position on one action group (rows along theta,
// columns along phi) and the heading on another (along theta): with H equal to the torus
// side, H turns bring the codes back to where they were.
#pragma once
#include <torch/torch.h>

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "gcq/data/dataset.h"
#include "gcq/data/options.h"

namespace gcq {

// Actions: 0 stay, 1 north (row - 1), 2 south (row + 1), 3 east (col + 1), 4 west (col - 1),
// 5 turn left (heading + 1), 6 turn right (heading - 1).
constexpr int kPhotoActions = 7;
extern const char* const kPhotoActionNames[kPhotoActions];

struct Pose {
  int64_t row = 0, col = 0, heading = 0;
};
inline bool operator==(const Pose& a, const Pose& b) {
  return a.row == b.row && a.col == b.col && a.heading == b.heading;
}
inline bool operator!=(const Pose& a, const Pose& b) { return !(a == b); }

// Where views are taken. Position (r, c) is centred at pixel (margin + c spacing,
// margin + r spacing) of the world square; the margin keeps a view of any heading inside it.
// A view is image x image_width pixels (H x W; the paper's GSV views are 40 x 80) and sees
// view x view * W / H world pixels, on one scale along both axes.
struct PhotoGeometry {
  int64_t image = 32;        // data.image: the view's height H in pixels (what the agent sees)
  int64_t image_width = 32;  // data.image_width (or data.image): the view's width W
  int64_t view = 48;         // data.view: the height of what it sees, in world pixels
  int64_t world = 128;     // data.world: the photo's square, in pixels
  int64_t positions = 8;   // data.positions: lattice side
  int64_t headings = 16;   // data.headings: H
  double margin = 0.0, spacing = 0.0;
  int64_t poses() const { return positions * positions * headings; }
  int64_t view_pixels() const { return image * image_width; }
  int64_t pose_index(const Pose& p) const { return (p.row * positions + p.col) * headings + p.heading; }
  Pose pose(int64_t index) const;
  bool contains(const Pose& p) const;
};
// Checks the options (errors name them): the rotated view must fit the square with a pixel
// or more between positions.
PhotoGeometry photo_geometry(const DataOptions& options);

// An image (H, W, C) uint8, C in {1, 3, 4}, as its central square resized to side x side
// by area averaging: uint8 (side, side, 3). `source` names it in errors.
torch::Tensor photo_square(const torch::Tensor& image, int64_t side, const std::string& source);

// The photographs `images` names, in name order: a PNG/JPEG file, or a folder searched
// recursively. A folder laid out as Plasma wallpapers (NAME/contents/images/WxH.ext) gives one
// photograph per wallpaper: its smallest landscape image. Empty: the default photographs.
std::vector<std::string> photo_files(const std::string& images);
// Where Debian's plasma-workspace-wallpapers puts them.
inline constexpr const char* kDefaultPhotos = "/usr/share/wallpapers";
// The default photographs' first (data.first_photo auto): the one the photo world's defaults
// train on. A photograph of coloured cups on a dark ground, whose views show which way they
// face; the first in name order (an abstract of soft gradients) left the heading unread.
inline constexpr const char* kDefaultFirstPhoto = "ColorfulCups";

// One photograph as a world: its views by pose, its moves, and every pose's view (for
// scoring and reading states).
class PhotoWorld {
 public:
  // square: uint8 (world, world, 3).
  PhotoWorld(torch::Tensor square, const PhotoGeometry& geometry, std::string name);
  const PhotoGeometry& geometry() const { return geometry_; }
  const std::string& name() const { return name_; }
  const torch::Tensor& square() const { return square_; }

  torch::Tensor render(const Pose& pose) const;  // uint8 (image, image_width, 3)
  void render_into(uint8_t* dst, const Pose& pose) const;
  // Whether `action` leaves the pose (turns and stay always can; a move off the lattice not).
  bool open(const Pose& pose, int action) const;
  Pose move(const Pose& pose, int action) const;  // `pose` itself when blocked
  int64_t distance(const Pose& a, const Pose& b) const;  // the fewest actions
  // Every pose's view, float32 (poses, image * image_width * 3) in [0, 1], by pose_index; made on
  // first use.
  const torch::Tensor& views() const;
  // The pose whose view is nearest `frame` (image, image_width, 3), uint8 or float in [0, 1], and
  // the root mean squared difference to it.
  std::pair<Pose, double> nearest(const torch::Tensor& frame) const;

 private:
  torch::Tensor square_;  // uint8 (world, world, 3)
  PhotoGeometry geometry_;
  std::string name_;
  std::vector<float> offsets_;  // per heading, per view pixel: (x, y) in world pixels from the centre
  mutable torch::Tensor views_;
};

// The photo world's episodes of a seed: episode k of photo p (an index into the file list).
uint64_t photo_episode_seed(uint64_t dataset_seed, uint64_t stream, int64_t photo, int64_t episode);

std::unique_ptr<Dataset> make_photo_data(const RunConfig& config);

}  // namespace gcq
