// The dataset interface: what training, evaluation, prediction and inverse modeling need of
// observation–action episodes, and the registry of datasets. A dataset gives episodes
// (training, and held-out: new episodes of the training worlds or unseen worlds), its
// actions' moves on the code torus (from which the world model builds its action map), and
// its own frame metrics (for the maze: strict agent and goal, the lenient agent, wall
// error), reported by evaluation under the dataset's names; and, when its actions are moves
// in a world, an environment to act in (planning).
#pragma once
#include <torch/torch.h>

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "gcq/data/environment.h"
#include "gcq/options.h"

namespace gcq {

struct Episodes {
  torch::Tensor frames;    // uint8 (E, L, H, W, C)
  torch::Tensor actions;   // int64 (E, L-1), effective: frame t -> t+1 (a blocked move is a stay)
  torch::Tensor state;     // the ground truth the dataset's frame metrics read, (E, L, S)
  torch::Tensor intended;  // int64 (E, L-1), the actions the agent chose; undefined when unknown
  int64_t episodes() const { return frames.size(0); }
  int64_t steps() const { return frames.size(1); }
  Episodes slice(int64_t first, int64_t count) const;  // episodes [first, first + count)
};

class Dataset {
 public:
  virtual ~Dataset() = default;
  virtual std::string name() const = 0;
  virtual int64_t image() const = 0;  // frame height H, pixels
  // Frame width W: H for the square-frame datasets; photo, episodes and image folders may
  // have others (data.image_width).
  virtual int64_t image_width() const { return image(); }
  virtual int64_t channels() const = 0;
  // Single images (fashion_mnist, cifar10, image_folder): episodes of one frame whatever
  // heldout() is asked, one action (the stay); evaluation scores reconstruction alone.
  virtual bool is_static() const { return false; }
  virtual std::vector<std::string> action_names() const = 0;
  // Each action's move of each action group (A rows of G moves; the world model splits its
  // moving modules evenly over the G groups): stay, +theta, -theta, +phi, -phi.
  virtual std::vector<std::vector<std::string>> action_moves() const = 0;
  virtual Episodes training() const = 0;
  // `episodes` episodes of `steps` frames (0: as many as training episodes have): new episodes
  // of the training worlds, or of unseen ones. Draw k > 0 gives as many other episodes of the
  // same distribution (the real-vs-real floor of feature distances). A dataset of single
  // images gives one-frame episodes whatever `steps` asks, and all of the set's images for
  // `episodes` 0.
  virtual Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw = 0) const = 0;
  // The names of score()'s metrics, in report order: each is a fraction per frame, "right"
  // metrics (higher is better) first; names ending in "_error" are errors.
  virtual std::vector<std::string> frame_metrics() const = 0;
  // Frames (n, T, H, W, C), uint8 or float in [0, 1], scored against the episodes' truth
  // frames and state (n, T, S): metric name -> (n, T) float64.
  virtual std::map<std::string, torch::Tensor> score(const torch::Tensor& frames, const torch::Tensor& truth,
                                                     const torch::Tensor& state) const = 0;
  // A sentence or two for reports: how score() counts.
  virtual std::string frame_metrics_help() const = 0;
  // The patch grid's phase (pixels) that puts each of the dataset's cells in one patch of
  // side `patch`; 0 when it has no such grid.
  virtual int64_t patch_phase(int64_t patch) const { return 0; }
  // For datasets whose agent turns (the photo world): the turns that bring a view back to
  // itself (0: it does not turn), and, from each episode's frame `frame`, that many turns
  // left: frames, actions (the turn's id), state and intended of `period + 1` frames, the
  // first the episode's own frame `frame`.
  virtual int64_t turn_period() const { return 0; }
  virtual Episodes full_turn(const Episodes& from, int64_t frame) const;
  // A world to act in, with the training worlds of training() and unseen ones; nullptr when
  // the dataset's actions are not moves in a world (planning needs one).
  virtual std::unique_ptr<Environment> environment() const { return nullptr; }
  // Writes the training episodes as a folder that data.dir loads (gcq dataset); returns a
  // summary line. An error for a dataset without a folder format.
  virtual std::string save(const std::string& dir) const;
};

// The evaluation sets, as metrics files and reports name them: new episodes of the training
// worlds, worlds never trained on, and (planning) start/goal pairs in the training worlds.
inline constexpr const char* kHeldoutSet = "heldout_episodes";
inline constexpr const char* kUnseenSet = "unseen_worlds";
inline constexpr const char* kTrainingWorldsSet = "training_worlds";
inline const char* eval_set_name(bool unseen) { return unseen ? kUnseenSet : kHeldoutSet; }

// Whether a frame metric is an error (lower is better): its name ends in "_error".
inline bool is_error_metric(const std::string& name) {
  return name.size() >= 6 && name.compare(name.size() - 6, 6, "_error") == 0;
}

struct DatasetInfo {
  std::string name;
  std::string help;
  std::unique_ptr<Dataset> (*make)(const RunConfig&);
  // The dataset's own defaults, over the schema's and under a config file's and the command
  // line's (for single images: one-frame clips).
  Json defaults = Json::object();
  // Whether it draws frames of any width (data.image_width); the others draw square frames.
  bool any_width = false;
};

// Every dataset. Adding one: a file with its class and factory, one line in this table
// (dataset.cpp), and its options section; the conformance test covers it.
const std::vector<DatasetInfo>& dataset_registry();
std::vector<std::string> dataset_names();
// The dataset config.data.name names.
std::unique_ptr<Dataset> make_dataset(const RunConfig& config);
// The defaults of dataset `name` (an empty object for an unknown name).
Json dataset_defaults(const std::string& name);

// What gcq data inspect prints of a dataset: its frames, actions with their moves, the
// training, held-out and unseen episodes, how often a step moves or is blocked, its frame
// metrics.
std::string describe_dataset(const Dataset& dataset);

// A PNG grid of `episodes` held-out episodes (rows) of `frames` frames (columns), of the
// training worlds or of unseen ones, upscaled to be visible (gcq preview). Returns a summary.
std::string write_preview(const Dataset& dataset, const std::string& png_path, int64_t episodes, int64_t frames,
                          bool unseen);

}  // namespace gcq
