// The registry of datasets.
#include "gcq/data/dataset.h"

#include <algorithm>
#include <filesystem>
#include <sstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/episodes.h"
#include "gcq/data/maze_data.h"
#include "gcq/data/mpi3d.h"
#include "gcq/data/photo.h"
#include "gcq/data/shapes.h"

namespace gcq {

Episodes Episodes::slice(int64_t first, int64_t count) const {
  return {frames.narrow(0, first, count), actions.narrow(0, first, count), state.narrow(0, first, count),
          intended.defined() ? intended.narrow(0, first, count) : torch::Tensor()};
}

Episodes Dataset::full_turn(const Episodes&, int64_t) const {
  fail("gcq::Dataset::full_turn", "dataset '" + name() + "' has no turns");
}

std::string Dataset::save(const std::string&) const {
  fail("gcq dataset", "dataset '" + name() + "' has no folder format to write");
}

std::string write_preview(const Dataset& ds, const std::string& png_path, int64_t episodes, int64_t frames, bool unseen) {
  const char* op = "gcq preview";
  GCQ_CHECK(episodes >= 1 && episodes <= 64, op, "--episodes must be in [1, 64], got " << episodes);
  GCQ_CHECK(frames >= 2 && frames <= 256, op, "--frames must be in [2, 256], got " << frames);
  const auto data = ds.heldout(unseen, frames, episodes);
  const int64_t n = std::min(episodes, data.episodes());
  const int64_t factor = std::max<int64_t>(1, 128 / ds.image());
  std::vector<torch::Tensor> images;
  for (int64_t e = 0; e < n; ++e)
    for (int64_t t = 0; t < frames; ++t) images.push_back(upscale(data.frames[e][t], factor));
  const auto parent = std::filesystem::path(png_path).parent_path();
  if (!parent.empty()) make_dirs(parent.string());
  save_png(png_path, tile(images, frames, 2, 255));
  // How often an episode's step is a move (not the dataset's stay).
  const auto moves = ds.action_moves();
  auto actions = data.actions.narrow(0, 0, n);
  int64_t moving = 0;
  for (int64_t a = 0; a < static_cast<int64_t>(moves.size()); ++a)
    if (std::any_of(moves[a].begin(), moves[a].end(), [](const std::string& m) { return m != "stay"; }))
      moving += actions.eq(a).sum().item<int64_t>();
  std::ostringstream os;
  os << "preview: " << n << " episodes x " << frames << " frames of " << ds.name() << " ("
     << (unseen ? "unseen worlds" : "training worlds, held-out episodes") << ") at " << ds.image() << "x" << ds.image()
     << " px, shown x" << factor << "; a move on " << (100 * moving) / std::max<int64_t>(1, actions.numel())
     << "% of steps -> " << png_path;
  return os.str();
}

const std::vector<DatasetInfo>& dataset_registry() {
  static const std::vector<DatasetInfo> registry = {
      {"maze", "the built-in 2D maze: random walks of an agent (red) toward nothing in particular, a goal (green)",
       make_maze_data},
      {"photo",
       "street-view-like navigation on photographs: partial views around lattice positions, rotated to one of "
       "data.headings headings; moves north/south/east/west and left/right turns",
       make_photo_data},
      {"shapes",
       "3DShapes scenes (built-in renderer, or the real 3dshapes.h5 with data.file): a shape on a floor before a "
       "wall; actions step the object's hue or scale, or the floor's or the wall's hue",
       make_shapes_data},
      {"mpi3d",
       "MPI3D (data.file: its .npz): an object on a robot arm; actions move the arm's two axes, or the camera's "
       "height and the background colour",
       make_mpi3d_data},
      {"episodes", "your own episodes: an episode folder (data.dir; docs/datasets.md) with its actions and their moves",
       make_episodes_data},
  };
  return registry;
}

std::vector<std::string> dataset_names() { return entry_names(dataset_registry()); }

std::unique_ptr<Dataset> make_dataset(const RunConfig& config) {
  return entry_or_fail(dataset_registry(), config.data.name, "gcq::make_dataset", "data.name").make(config);
}

}  // namespace gcq
