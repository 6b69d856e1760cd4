// Scoring a model trained without actions (data.actions none, docs/unknown_actions.md): the
// actions it infers from held-out frames against the true ones, up to the best relabelling of
// its action ids (found on held-out episodes of the training worlds, applied to the unseen
// ones too), and a view of a dataset through that relabelling, so that every evaluation
// (prediction from true actions, code moves, planning) speaks the model's action ids.
#pragma once
#include <memory>
#include <vector>

#include "gcq/data/dataset.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/model.h"

namespace gcq {

// The actions (E, L-1) the model infers from frames (E, L, H, W, C) uint8: in windows of
// `clip` frames (the training clip) that share their boundary frames, `batch` windows a pass.
torch::Tensor infer_episode_actions(WorldModel& model, const torch::Tensor& frames, int64_t clip, int64_t batch);

struct InferredActions {
  Relabelling relabelling;  // from the held-out episodes of the training worlds
  double heldout = 0, unseen = 0;  // fraction of effective actions inferred right after it
  int64_t steps_heldout = 0, steps_unseen = 0;
  Json to_json(const std::vector<std::string>& action_names) const;
};
// `episodes` held-out episodes of each set, of the evaluation's length.
InferredActions score_inferred_actions(WorldModel& model, const Dataset& dataset, int64_t clip, int64_t steps,
                                       int64_t episodes, int64_t batch);

// `dataset` with every action and intended action given as the model's id: map[true id].
std::unique_ptr<Dataset> relabelled_dataset(std::unique_ptr<Dataset> dataset, std::vector<int64_t> map);
// `dataset` (episodes without actions) with each episode's actions inferred by the model from its frames.
// `model` must outlive the view.
std::unique_ptr<Dataset> inferring_dataset(std::unique_ptr<Dataset> dataset, WorldModel& model, int64_t clip,
                                           int64_t batch);

}  // namespace gcq
