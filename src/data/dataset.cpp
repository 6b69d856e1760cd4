// The registry of datasets.
#include "gcq/data/dataset.h"

#include <algorithm>
#include <filesystem>
#include <sstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/episodes.h"
#include "gcq/data/images.h"
#include "gcq/data/maze_data.h"
#include "gcq/data/mpi3d.h"
#include "gcq/data/photo.h"
#include "gcq/data/shapes.h"

namespace gcq {

Episodes Episodes::slice(int64_t first, int64_t count) const {
  return {frames.narrow(0, first, count), actions.defined() ? actions.narrow(0, first, count) : torch::Tensor(),
          state.narrow(0, first, count),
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
  // Single images: as many images as the grid has cells, in its rows.
  const auto data = ds.is_static() ? ds.heldout(unseen, 1, episodes * frames) : ds.heldout(unseen, frames, episodes);
  const int64_t n = ds.is_static() ? episodes : std::min(episodes, data.episodes());
  const int64_t factor = std::max<int64_t>(1, 128 / std::max(ds.image(), ds.image_width()));
  std::vector<torch::Tensor> images;
  for (int64_t e = 0; e < n; ++e)
    for (int64_t t = 0; t < frames; ++t)
      images.push_back(upscale(ds.is_static() ? data.frames[e * frames + t][0] : data.frames[e][t], factor));
  const auto parent = std::filesystem::path(png_path).parent_path();
  if (!parent.empty()) make_dirs(parent.string());
  save_png(png_path, tile(images, frames, 2, 255));
  // How often an episode's step is a move (not the dataset's stay).
  const auto moves = ds.action_moves();
  auto actions = data.actions.defined() ? data.actions.narrow(0, 0, n) : torch::zeros({0}, torch::kInt64);
  int64_t moving = 0;
  for (int64_t a = 0; a < static_cast<int64_t>(moves.size()) && data.actions.defined(); ++a)
    if (std::any_of(moves[a].begin(), moves[a].end(), [](const std::string& m) { return m != "stay"; }))
      moving += actions.eq(a).sum().item<int64_t>();
  std::ostringstream os;
  if (ds.is_static()) {
    os << "preview: " << n * frames << " single images of " << ds.name() << " ("
       << (unseen ? "unseen worlds" : "test images of the training worlds") << ") at " << ds.image_width() << "x" << ds.image()
       << " px, shown x" << factor << " -> " << png_path;
    return os.str();
  }
  os << "preview: " << n << " episodes x " << frames << " frames of " << ds.name() << " ("
     << (unseen ? "unseen worlds" : "training worlds, held-out episodes") << ") at " << ds.image_width() << "x" << ds.image()
     << " px, shown x" << factor
     << (data.actions.defined() ? "; a move on " + std::to_string((100 * moving) / std::max<int64_t>(1, actions.numel())) + "% of steps"
                                : std::string("; no actions"))
     << " -> " << png_path;
  return os.str();
}

// Single images: clips of one frame, as many frames a step as the maze default (16 x 8), no
// change weight (one frame has no change); two of the ten classes unseen.
const Json kStaticDefaults = {{"train", {{"clip", 1}, {"batch", 128}, {"change_weight", 0.0}}},
                               {"data", {{"heldout_worlds", 2}}}};

// The photo world's defaults, measured (docs/experiments.md §8): one training photograph
// (data.first_photo auto: ColorfulCups among the wallpapers; the last data.heldout_worlds stay unseen), 16 px views of 24 world
// pixels on a 4 x 4 lattice of a 64 px square, moving codes read out globally (a pose is no
// place in the view) and tied to the clip's codes at 0.2; 3600 steps (about 15 minutes on two
// cores): 1200 left the pictures coarse (pose right in 59-66% of predicted frames); 3600 learned
// the views at the three seeds tried, 2400 at twice the learning rate at one of two. On 26
// photographs, or with placed codes, the moving codes did not follow the moves.
const Json kPhotoDefaults = {
    {"data", {{"train_worlds", 1}, {"episodes_per_world", 400}, {"image", 16}, {"view", 24}, {"positions", 4}, {"world", 64}}},
    {"model", {{"spatial", "global"}}},
    {"train", {{"frame_tie", 0.2}, {"steps", 3600}}}};

// The 3DShapes-like scenes' defaults, measured (docs/experiments.md §10): a 10-step torus, so
// ten hue steps bring the codes back as they bring the picture back, and global moving codes
// tied at 0.2 (placed or learned read-outs left the codes still); 2400 steps (about 19 minutes
// on two cores: the object's group learns between 1200 and 2400).
const Json kShapesDefaults = {
    {"cann", {{"n", 10}}}, {"model", {{"spatial", "global"}}}, {"train", {{"frame_tie", 0.2}, {"steps", 2400}}}};

std::string describe_dataset(const Dataset& ds) {
  std::ostringstream os;
  const auto names = ds.action_names();
  const auto moves = ds.action_moves();
  os << "dataset: " << ds.name() << (ds.is_static() ? " (single images)" : "") << "\n";
  os << "frames: " << ds.image_width() << "x" << ds.image() << " px, " << ds.channels() << " channels\n";
  os << "actions: " << names.size() << ", on " << (moves.empty() ? 0 : moves[0].size()) << " action group"
     << (moves.size() && moves[0].size() == 1 ? "" : "s") << ":";
  for (size_t a = 0; a < names.size(); ++a) {
    os << (a ? ", " : " ") << names[a] << " [";
    for (size_t g = 0; g < moves[a].size(); ++g) os << (g ? " " : "") << moves[a][g];
    os << "]";
  }
  os << "\n";
  const auto train = ds.training();
  os << "training: " << train.episodes() << " episodes of " << train.steps() << " frame" << (train.steps() == 1 ? "" : "s")
     << "\n";
  for (bool unseen : {false, true}) {
    const auto e = ds.is_static() ? ds.heldout(unseen, 1, 0) : ds.heldout(unseen, 0, 4);
    os << eval_set_name(unseen) << ": "
       << (ds.is_static() ? std::to_string(e.episodes()) + " images" : "episodes of " + std::to_string(e.steps()) + " frames")
       << "\n";
  }
  if (!train.actions.defined()) os << "steps: no actions (the model infers them: data.actions none)\n";
  if (train.actions.defined() && train.actions.numel() > 0) {
    int64_t stays = 0;
    for (size_t a = 0; a < moves.size(); ++a)
      if (std::all_of(moves[a].begin(), moves[a].end(), [](const std::string& m) { return m == "stay"; }))
        stays += train.actions.eq(static_cast<int64_t>(a)).sum().item<int64_t>();
    const double n = static_cast<double>(train.actions.numel());
    os << "steps: " << fmt(100 * (1 - stays / n), 1) << "% move, " << fmt(100 * stays / n, 1) << "% stay";
    if (train.intended.defined())
      os << ", " << fmt(100 * train.intended.ne(train.actions).sum().item<double>() / n, 1)
         << "% blocked (intended move, effective stay)";
    os << "\n";
  }
  const auto metrics = ds.frame_metrics();
  os << "frame metrics: " << (metrics.empty() ? std::string("none (PSNR, SSIM)") : join_names(metrics));
  return os.str();
}

const std::vector<DatasetInfo>& dataset_registry() {
  static const std::vector<DatasetInfo> registry = {
      {"maze", "the built-in 2D maze: random walks of an agent (red) toward nothing in particular, a goal (green)",
       make_maze_data},
      {"photo",
       "street-view-like navigation on photographs: partial views around lattice positions, rotated to one of "
       "data.headings headings; moves north/south/east/west and left/right turns",
       make_photo_data, kPhotoDefaults, true},
      {"shapes",
       "3DShapes scenes (built-in renderer, or the real 3dshapes.h5 with data.file): a shape on a floor before a "
       "wall; actions step the object's hue or scale, or the floor's or the wall's hue",
       make_shapes_data, kShapesDefaults},
      {"mpi3d",
       "MPI3D (data.file: its .npz): an object on a robot arm; actions move the arm's two axes, or the camera's "
       "height and the background colour",
       make_mpi3d_data},
      {"episodes", "your own episodes: an episode folder (data.dir; docs/datasets.md) with its actions and their moves",
       make_episodes_data, Json::object(), true},
      {"fashion_mnist",
       "single images (T = 1): Fashion-MNIST from Debian's dataset-fashion-mnist (or data.dir), padded to 32 x 32",
       make_fashion_mnist_data, kStaticDefaults},
      {"cifar10", "single images (T = 1): CIFAR-10's binary batches in data.dir", make_cifar10_data, kStaticDefaults},
      {"image_folder",
       "single images (T = 1): a folder of PNG/JPEG images in class folders (data.images; ImageNet style, "
       "optionally under train/ and val/)",
       make_image_folder_data, kStaticDefaults, true},
  };
  return registry;
}

std::vector<std::string> dataset_names() { return entry_names(dataset_registry()); }

std::unique_ptr<Dataset> make_dataset(const RunConfig& config) {
  const auto& d = config.data;
  const bool files = d.name == "shapes" || d.name == "mpi3d", images = dataset_defaults(d.name) == kStaticDefaults;
  GCQ_CHECK(d.file.empty() || files, "gcq::make_dataset",
            "data.file is read by data.name shapes and mpi3d, not by " << d.name << " (got '" << d.file << "')");
  GCQ_CHECK(d.train_worlds == 0 || d.name == "photo", "gcq::make_dataset",
            "data.train_worlds is read by data.name photo, not by " << d.name);
  GCQ_CHECK(d.first_photo.empty() || d.first_photo == "auto" || d.name == "photo", "gcq::make_dataset",
            "data.first_photo is read by data.name photo, not by " << d.name << " (got '" << d.first_photo << "')");
  GCQ_CHECK(d.factors.empty() || d.name == "mpi3d", "gcq::make_dataset",
            "data.factors is read by data.name mpi3d, not by " << d.name);
  GCQ_CHECK(d.limit == 0 || images, "gcq::make_dataset",
            "data.limit is read by the single-image datasets (fashion_mnist, cifar10, image_folder), not by " << d.name);
  const auto& info = entry_or_fail(dataset_registry(), config.data.name, "gcq::make_dataset", "data.name");
  std::string wide;
  for (const auto& e : dataset_registry())
    if (e.any_width) wide += (wide.empty() ? "" : ", ") + e.name;
  // Refused before the dataset loads (a file may take minutes), and checked again after: an
  // episode folder's frames have the width its metadata gives.
  GCQ_CHECK(info.any_width || d.frame_width() == d.frame_height(), "gcq::make_dataset",
            "data.image_width = " << d.image_width << ": " << d.name << " gives square frames, " << d.frame_height()
                                  << " pixels wide (non-square frames: " << wide << ")");
  auto data = info.make(config);
  GCQ_CHECK(data->image_width() == d.frame_width(), "gcq::make_dataset",
            "data.image_width = " << d.image_width << ": " << d.name << " gives frames " << data->image_width()
                                  << " pixels wide (non-square frames: " << wide << ")");
  return data;
}

Json dataset_defaults(const std::string& name) {
  for (const auto& d : dataset_registry())
    if (d.name == name) return d.defaults;
  return Json::object();
}

}  // namespace gcq
