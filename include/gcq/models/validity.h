// The move-validity head (issue: intended actions): from the codes of a state and an
// intended action, the log-odds that the action moves the agent (a move into a wall moves
// nothing). It reads the model's codes only: the static modules, laid on a G x G grid of the
// code torus (ViT: one per patch, row-major), and the site of the first moving module. Each
// static module within a window around the site votes, per action, for "open", by its code
// and its offset from the site; one table serves every site, so what is learned in one place
// holds in every other (and in worlds never seen):
//   logit(a) = b[a] + sum_{p : (p - site) in window} V[p - site, code_p, a]
// with signed offsets in [-window, window) on each axis. A sum of votes, not a softmax over
// them: a wall drawn across two modules is read from both.
// Fitted on frozen codes of the training episodes (fit_validity), with the labels the data
// gives: an intended move whose effective action is a stay was blocked.
#pragma once
#include <torch/torch.h>

#include <string>

#include "gcq/data/dataset.h"
#include "gcq/models/world_model.h"

namespace gcq {

class ValidityHeadImpl : public torch::nn::Module {
 public:
  // static_modules S (a square number), codebook size K, torus side, actions A, window radius.
  ValidityHeadImpl(int64_t static_modules, int64_t codes, int64_t side, int64_t actions, int64_t window = 2);
  // static_codes (N, S) int64, site (N,) int64 code index of the first moving module,
  // action (N,) int64 -> (N,) float log-odds that the action moves the agent.
  torch::Tensor forward(const torch::Tensor& static_codes, const torch::Tensor& site, const torch::Tensor& action);
  // The same for every action: (N, A).
  torch::Tensor all_actions(const torch::Tensor& static_codes, const torch::Tensor& site);

  int64_t static_modules() const { return S_; }
  int64_t side() const { return side_; }
  int64_t actions() const { return A_; }
  int64_t window() const { return window_; }

 private:
  int64_t S_, K_, side_, A_, window_, grid_;
  torch::Tensor value_, bias_;  // (W * W, K, A) with W = 2 window, (A)
  // (side * side, S): the window offset of module p seen from a site (0 outside the window),
  // and whether it is inside.
  torch::Tensor offset_index_, inside_;
};
TORCH_MODULE(ValidityHead);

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
// run_dir/validity.pt, for the model of run_dir.
ValidityHead load_validity(const std::string& run_dir, const GcqWorldModel& model);

}  // namespace gcq
