// The move-validity head: from the codes of a state and an intended action, the log-odds
// that the action moves the agent (a move into a wall moves nothing). It reads the model's codes only: the static modules, laid on a G x G grid of the
// code torus (ViT: one per patch, row-major), and the site of the first moving module. Each
// static module within a window around the site votes, per action, for "open", by its code
// and its offset from the site; one table serves every site, so what is learned in one place
// holds in every other (and in worlds never seen):
//   logit(a) = b[a] + sum_{p : (p - site) in window} V[p - site, code_p, a]
// with signed offsets in [-window, window) on each axis. A sum of votes, not a softmax over
// them: a wall drawn across two modules is read from both.
// Learned from the labels the data gives (an intended move whose effective action is a stay
// was blocked): with the world model (validity.joint: part of its checkpoint) or after
// it on frozen codes (gcq validity: run/validity.pt).
#pragma once
#include <torch/torch.h>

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

}  // namespace gcq
