// The world-model interface and the registry of world models. Evaluation, prediction and
// the experiments see a world model through this interface: reconstruction of a clip and
// open-loop prediction from a context, on frames (B, T, C, H, W) in [0, 1] and actions
// (B, T-1) int64. A model whose codes are GCQ's also gives its GcqWorldModel, for the
// code-level figures (the map, the bumps, code usage) and for planning, which reads codes.
// One file per world model: world_model.h (GCQ), two_stage.h (VQ+UNet, VQ+Transformer).
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/models/world_model.h"
#include "gcq/options.h"

namespace gcq {

class WorldModel {
 public:
  virtual ~WorldModel() = default;
  virtual std::string name() const = 0;   // its registry name (model.kind)
  virtual std::string label() const = 0;  // how reports name its rows ("GCQ")
  // The clip as the model draws it back: (B, T, C, H, W).
  virtual torch::Tensor reconstruct(const torch::Tensor& frames, const torch::Tensor& actions) = 0;
  // Open loop: from L context frames and their L-1 actions, the H frames after the H future
  // actions (B, H, C, H, W). It sees no frame beyond the context, and frame h depends on
  // the first h future actions only.
  virtual torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                const torch::Tensor& future_actions) = 0;
  // The same from the agent's intended actions (context and future): the model decides at
  // each step whether a move moves the agent, open loop from its own state. Only for models
  // that judge moves (judges_moves()); the others give an error.
  virtual bool judges_moves() { return false; }
  virtual torch::Tensor predict_intended(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                         const torch::Tensor& future_actions);
  // Models that infer actions from frames (GCQ trained with data.actions none, LAPO): the
  // actions (B, T-1), in the model's own ids, that frames (B, T, C, H, W) show. The others
  // give an error.
  virtual torch::Tensor infer_actions(const torch::Tensor& frames);
  // Bits that identify a clip of `frames` frames given its actions (the quantizer's
  // bits_per_clip: M log2 K for GCQ, T M log2 K for a per-frame tokenizer).
  virtual double bits_per_clip(int64_t frames) = 0;
  // The parameters and buffers (checkpoints); the model's own networks.
  virtual torch::nn::Module& module() = 0;
  // The GCQ model behind it (code-level figures, planning); nullptr for a model without
  // GCQ codes.
  virtual GcqWorldModel* gcq() { return nullptr; }
  // The device its parameters are on (module().to(device) moves them). The methods above
  // compute there and give their results on the device of the frames they were given.
  torch::Device device();
};

struct WorldModelInfo {
  std::string name;
  std::string help;
  // An untrained model of the config (model.kind names the entry).
  std::unique_ptr<WorldModel> (*build)(const RunConfig&);
};

// Every world model. Adding one: a file with its class and factory, one line in this table
// (model.cpp); the config's model.kind choices and the conformance test follow.
const std::vector<WorldModelInfo>& world_model_registry();
std::vector<std::string> world_model_names();
// The entry model.kind names, built from the config.
std::unique_ptr<WorldModel> make_world_model(const RunConfig& config);
// A run folder's model: its checkpoint's config (over the defaults, into cfg_out when
// given), the model built from it and its weights, in eval mode. A GCQ model without its own
// move-validity head gets the one fitted after training (run_dir/validity.pt) when there is
// one and fitted_head is set. On `device`, by default the process's (--device). Errors name
// the file.
std::unique_ptr<WorldModel> load_model(const std::string& run_dir, Json* cfg_out = nullptr, bool fitted_head = true,
                                       const torch::Device& device = compute_device());

// The GCQ world model behind the interface.
class GcqWorld : public WorldModel {
 public:
  explicit GcqWorld(GcqWorldModel model) : model_(std::move(model)) {}
  std::string name() const override { return "gcq"; }
  std::string label() const override { return "GCQ"; }
  torch::Tensor reconstruct(const torch::Tensor& frames, const torch::Tensor& actions) override {
    return model_->forward(frames, actions).frames;
  }
  torch::Tensor predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                        const torch::Tensor& future_actions) override {
    return model_->predict(context_frames, context_actions, future_actions);
  }
  bool judges_moves() override { return static_cast<bool>(model_->validity()); }
  torch::Tensor predict_intended(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                 const torch::Tensor& future_actions) override {
    return model_->predict(context_frames, context_actions, future_actions, /*intended=*/true);
  }
  double bits_per_clip(int64_t frames) override;  // M log2 K: one base code per module
  torch::Tensor infer_actions(const torch::Tensor& frames) override { return model_->infer_actions(frames); }
  torch::nn::Module& module() override { return *model_; }
  GcqWorldModel* gcq() override { return &model_; }

 private:
  GcqWorldModel model_;
};

}  // namespace gcq
