// The two-stage world models the paper compares GCQ against (method §7): a per-frame
// tokenizer (models/tokenizer.h, VQ-VAE by default), then a dynamics model trained on its
// frozen codes that predicts the next frame's codes, fed back in rollouts (autoregressive).
// - vq-unet: a UNet maps the current frame's code grid (the tokenizer's quantized latents,
//   M = h x w vectors laid on the frame's h x w patch grid) and the action to the next frame's latent grid:
//   the current grid plus a predicted change (zero at initialisation). Each cell's logits over
//   the K codes are minus its squared distances to them (scaled by a learned factor), so the
//   nearest code is the prediction. The action is embedded and injected as in LAPO: tiled over
//   the grid and concatenated at the input and at the bottleneck.
// - vq-transformer: a causal Transformer over the history of code tokens and actions (each
//   frame's M code tokens, then its action's token; IRIS / TransDreamer style). The next
//   frame's M codes are read from frame t's code positions in one pass (block-causal attention:
//   a token sees every token of its own frame and of the frames before), not token by token.
// Both predict by argmax (deterministic); both train in two stages through gcq train
// (train/two_stage.h) and evaluate through the world-model interface.
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>

#include "gcq/models/model.h"
#include "gcq/models/tokenizer.h"
#include "gcq/nets/backbones.h"
#include "gcq/nets/linear.h"

namespace gcq {

// The dynamics model's interface: from the history of codes (B, t, M) and the actions after
// each of those frames (B, t), logits (B, t, M, K) of the frame after each one. A model that
// reads only the last frame (the UNet) still answers for every frame of the history.
class DynamicsImpl : public torch::nn::Module {
 public:
  virtual torch::Tensor forward(const torch::Tensor& codes, const torch::Tensor& actions) = 0;
  // How many past frames a prediction reads (1 for the UNet).
  virtual int64_t context() const = 0;
};

class LatentUNetImpl : public DynamicsImpl {
 public:
  // The tokenizer's quantizer decodes codes to the grid's D channels; K codes, A actions; the
  // frame's M = rows x cols codes in row-major order.
  LatentUNetImpl(std::shared_ptr<Quantizer> quantizer, int64_t rows, int64_t cols, int64_t actions, int64_t channels,
                 int64_t action_dim);
  torch::Tensor forward(const torch::Tensor& codes, const torch::Tensor& actions) override;
  int64_t context() const override { return 1; }

 private:
  std::shared_ptr<Quantizer> quantizer_;  // not registered here: the tokenizer owns it
  int64_t rows_, cols_, K_;
  torch::nn::Embedding action_{nullptr};
  torch::nn::Conv2d in_{nullptr}, enc_{nullptr}, down_{nullptr}, mid_{nullptr}, up_{nullptr}, out_{nullptr};
  GroupNorm32 n1_{nullptr}, n2_{nullptr}, n3_{nullptr}, n4_{nullptr};
  torch::Tensor log_scale_;  // the logits' scale
};

// The relative position of key j to query i among `frames` frames of rows x cols code tokens
// and an action token each, as an index (frames (M + 1), frames (M + 1)) into
// 2 ((2 rows - 1)(2 cols - 1) + 3) relative keys: the code grid offset (dy, dx), or code to
// action, action to code, action to action; times two for the key in the query's own frame
// or an earlier one.
torch::Tensor relative_position_index(int64_t rows, int64_t cols, int64_t frames);

class CodeTransformerImpl : public DynamicsImpl {
 public:
  // The M codes of a frame lie on a grid of `rows` rows (0: one row); `relative` adds the
  // relative positions on it (baseline.positions relative).
  CodeTransformerImpl(int64_t codes, int64_t modules, int64_t actions, int64_t width, int64_t depth, int64_t heads,
                      int64_t context, int64_t rows = 0, bool relative = false);
  torch::Tensor forward(const torch::Tensor& codes, const torch::Tensor& actions) override;
  int64_t context() const override { return context_; }

 private:
  int64_t K_, M_, width_, heads_, context_;
  bool relative_;
  torch::nn::Embedding code_{nullptr}, action_{nullptr};
  torch::Tensor slot_, frame_;  // (M + 1, width) position within a frame, (context, width) frame in the window
  torch::Tensor index_;         // relative positions: (context (M + 1), context (M + 1))
  torch::nn::ModuleList blocks_;
  torch::nn::LayerNorm norm_{nullptr};
  Linear head_{nullptr};
};

// A two-stage world model behind the interface.
class TwoStageWorld : public WorldModel {
 public:
  // kind: "vq-unet" or "vq-transformer".
  TwoStageWorld(const std::string& kind, const RunConfig& config);
  std::string name() const override { return kind_; }
  std::string label() const override;
  torch::Tensor reconstruct(const torch::Tensor& frames, const torch::Tensor& actions) override;
  torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                        const torch::Tensor& future_actions) override;
  // With baseline.actions intended its dynamics model reads the agent's intended actions (and
  // learned from data which moves walls block): it predicts from them as from any actions.
  bool judges_moves() override { return intended_; }
  torch::Tensor predict_intended(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                 const torch::Tensor& future_actions) override;
  double bits_per_clip(int64_t frames) override;  // T M log2 K: every frame's codes
  torch::nn::Module& module() override { return *net_; }  // "tokenizer.*" and "dynamics.*"

  Tokenizer tokenizer() const { return tokenizer_; }
  DynamicsImpl& dynamics() { return *dynamics_; }
  // The grid the M codes of a frame lie on (rows x cols = M).
  int64_t grid_rows() const { return rows_; }
  int64_t grid_cols() const { return modules_ / rows_; }
  // Stage two's loss on codes (B, T, M) and actions (B, T-1): cross-entropy of each next
  // frame's codes, teacher-forced; a code that differs from the frame before weighs
  // baseline.change_weight, one that stays 1 (the weighted mean).
  torch::Tensor dynamics_loss(const torch::Tensor& codes, const torch::Tensor& actions);

 private:
  std::string kind_;
  bool intended_;
  double change_weight_ = 1.0;
  int64_t modules_ = 0, rows_ = 1;
  std::shared_ptr<torch::nn::Module> net_;
  Tokenizer tokenizer_{nullptr};
  std::shared_ptr<DynamicsImpl> dynamics_;
};

}  // namespace gcq
