// A LAPO-style baseline for actions the data does not name (Schmidt & Jiang, "Learning to Act
// without Actions", 2024): an inverse-dynamics model reads frames t and t+1 and gives a latent
// action, vector-quantized against as many learned codes as the dataset has actions (VQ with
// EMA updates, k-means start and dead-code restarts: quantizers/vq.h); a forward-dynamics
// model draws frame t+1 from frame t and that latent action (frame t plus a change, the change
// zero at initialisation). Trained on the next frame's reconstruction (weighted as GCQ's:
// train.change_weight, train.rare_weight) plus beta times the commitment; the information
// bottleneck is the code. Its inferred action is the code's index; it predicts by feeding
// back its own frames, one action code a step. Sizes: baseline.channels C (the convolutions'
// width), baseline.action_dim (the latent action's length). What it has no counterpart of:
// a map (codes of the state) and a reconstruction of the first frame, which it is given.
#pragma once
#include <torch/torch.h>

#include <memory>

#include "gcq/models/model.h"
#include "gcq/quantizers/vq.h"

namespace gcq {

class LapoNetImpl : public torch::nn::Module {
 public:
  // frames of 3 x height x width (each divisible by 4), `actions` latent action codes.
  LapoNetImpl(int64_t height, int64_t width, int64_t actions, int64_t channels, int64_t action_dim, const VqOptions& vq);
  struct Step {
    torch::Tensor next;        // (N, 3, H, W) frame t+1 drawn from frame t and the quantized latent action
    torch::Tensor codes;       // (N,) the latent actions' code indices
    torch::Tensor commitment;  // scalar
  };
  // Clips (B, T, 3, H, W) in [0, 1], T >= 2: every pair of consecutive frames, B (T-1) of them
  // (each frame encoded once).
  Step forward(const torch::Tensor& frames);
  // The inverse model alone: code indices (B, T-1) of the clips' moves.
  torch::Tensor infer(const torch::Tensor& frames);
  // The forward model with given codes (N,): frame t+1, in [0, 1].
  torch::Tensor step(const torch::Tensor& now, const torch::Tensor& codes);
  int64_t actions() const { return actions_; }

 private:
  int64_t h_, w_, actions_, channels_;
  torch::nn::Sequential idm_enc_{nullptr}, fdm_enc_{nullptr}, fdm_dec_{nullptr};
  torch::nn::Conv2d idm_mix_{nullptr}, fdm_out_{nullptr};
  torch::nn::Linear idm_out_{nullptr}, fdm_action_{nullptr};
  std::shared_ptr<VectorQuantizer> vq_;

  torch::Tensor latent(const torch::Tensor& frames);  // (B (T-1), action_dim) before quantization
  torch::Tensor draw(const torch::Tensor& now, const torch::Tensor& action);  // (N, 3, H, W), unclamped
};
TORCH_MODULE(LapoNet);

class LapoWorld : public WorldModel {
 public:
  explicit LapoWorld(const RunConfig& config);
  std::string name() const override { return "lapo"; }
  std::string label() const override { return "LAPO-style"; }
  // Frame 0 as given; frame t from frame t-1 and the action the inverse model reads from
  // frames t-1 and t (teacher-forced: the actions given are not read).
  torch::Tensor reconstruct(const torch::Tensor& frames, const torch::Tensor& actions) override;
  // From the last context frame, one forward step per future action (the model's code ids).
  torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                        const torch::Tensor& future_actions) override;
  torch::Tensor infer_actions(const torch::Tensor& frames) override;
  // The first frame's pixels (8 bits each) and log2 A bits per step.
  double bits_per_clip(int64_t frames) override;
  torch::nn::Module& module() override { return *net_; }
  LapoNet net() const { return net_; }

 private:
  LapoNet net_{nullptr};
  int64_t pixels_ = 0;  // 3 H W
};

}  // namespace gcq
