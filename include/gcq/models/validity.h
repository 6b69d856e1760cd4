// The move-validity head's data, fit and scores (gcq validity): fitted after training on the
// model's frozen codes, into run/validity.pt. The head itself is models/validity_head.h.
#pragma once
#include <torch/torch.h>

#include <string>

#include "gcq/data/dataset.h"
#include "gcq/models/validity_head.h"
#include "gcq/models/world_model.h"

namespace gcq {

struct ValidityOptions {
  int64_t episodes = 0;  // training episodes to read codes from (0: all)
  int64_t epochs = 20;
  int64_t window = 0;  // the head's window radius (0: the run's validity.window)
  int64_t batch = 4096;
  double lr = 0;  // 0: the run's validity.lr
  int64_t eval_episodes = 128;  // held-out and unseen episodes scored
  uint64_t seed = 0;
  // Whose static codes the head learns from: "same" (the frame of the move: judging from the
  // current observation) or "other" (a frame with the agent elsewhere: judging moves away from
  // it, as the model planner and open-loop prediction need).
  std::string static_from = "other";
};

// The labelled transitions of episodes: before each step whose intended action is a move, the
// site of the first moving module and the static codes of that frame (other_frame: of the
// frame half an episode away, the world seen with the agent elsewhere), the action, and
// whether the agent moved. Errors when the episodes have no intended actions.
struct ValidityData {
  torch::Tensor static_codes, site, action, moved;  // (n, S), (n,), (n,), (n,) float 0/1
};
ValidityData validity_data(GcqWorldModel& model, const Episodes& episodes, int64_t static_modules,
                           bool other_frame = false);

// Accuracy of head's "moves" (log-odds > 0) against the labels, and precision and recall of
// "blocked".
struct ValidityScore {
  int64_t transitions = 0, blocked = 0;
  double accuracy = 0, blocked_precision = 0, blocked_recall = 0;
};
ValidityScore score_validity(ValidityHead& head, const ValidityData& data);

// Fits a head on the frozen codes of run_dir's model over its dataset's training episodes,
// scores it on held-out and unseen episodes, and writes run_dir/validity.pt and
// run_dir/validity.json (atomically). Returns validity.json's content.
Json fit_validity(const std::string& run_dir, const ValidityOptions& options);
// Whether run_dir's model judges moves: it trained its own head, or one was fitted after it.
bool run_has_validity(const std::string& run_dir);
// run_dir/validity.pt, for the model of run_dir.
ValidityHead load_validity(const std::string& run_dir, const GcqWorldModel& model);

}  // namespace gcq
