// The registry of world models, and loading a run folder's model.
#include "gcq/models/model.h"

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/config.h"
#include "gcq/core/io.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/lapo.h"
#include "gcq/models/two_stage.h"
#include "gcq/models/validity.h"

namespace gcq {

double GcqWorld::bits_per_clip(int64_t frames) {
  const auto& q = model_->quantizer();
  return gcq::bits_per_clip(q.action_map().num_modules(), q.codebook().size(), frames, /*per_frame=*/false);
}

namespace {

std::unique_ptr<WorldModel> make_gcq(const RunConfig& config) { return std::make_unique<GcqWorld>(build_world_model(config)); }
std::unique_ptr<WorldModel> make_vq_unet(const RunConfig& config) { return std::make_unique<TwoStageWorld>("vq-unet", config); }
std::unique_ptr<WorldModel> make_vq_transformer(const RunConfig& config) {
  return std::make_unique<TwoStageWorld>("vq-transformer", config);
}
std::unique_ptr<WorldModel> make_lapo(const RunConfig& config) { return std::make_unique<LapoWorld>(config); }

}  // namespace

const std::vector<WorldModelInfo>& world_model_registry() {
  static const std::vector<WorldModelInfo> registry = {
      {"gcq", "GCQ (method §4-6): one action-conditioned match of the clip against CANN bump codes", make_gcq},
      {"vq-unet", "two-stage baseline: a per-frame tokenizer (baseline.quantizer), then a UNet on its code grid", make_vq_unet},
      {"vq-transformer", "two-stage baseline: a per-frame tokenizer, then a causal Transformer over code and action tokens",
       make_vq_transformer},
      {"lapo", "baseline without actions (LAPO-style): inverse dynamics to a VQ latent action, forward dynamics from it",
       make_lapo},
  };
  return registry;
}

std::vector<std::string> world_model_names() { return entry_names(world_model_registry()); }

std::unique_ptr<WorldModel> make_world_model(const RunConfig& config) {
  return entry_or_fail(world_model_registry(), config.model.kind, "gcq::make_world_model", "model.kind").build(config);
}

torch::Tensor WorldModel::predict_intended(const torch::Tensor&, const torch::Tensor&, const torch::Tensor&) {
  GCQ_CHECK(false, "gcq::WorldModel::predict_intended", "a '" << name() << "' model does not judge which moves succeed");
  return {};
}

torch::Tensor WorldModel::infer_actions(const torch::Tensor&) {
  GCQ_CHECK(false, "gcq::WorldModel::infer_actions", "a '" << name() << "' model does not infer actions");
  return {};
}

torch::Device WorldModel::device() { return module_device(module()); }

std::unique_ptr<WorldModel> load_model(const std::string& run_dir, Json* cfg_out, bool fitted_head,
                                       const torch::Device& device) {
  const std::string ckpt = run_dir + "/checkpoint.pt";
  GCQ_CHECK(file_exists(ckpt), "gcq::load_world_model", ckpt << ": no checkpoint (train with: gcq train --run " << run_dir << ")");
  Json cfg = schema().defaults();
  schema().merge(cfg, checkpoint_config(ckpt), ckpt);
  auto model = make_world_model(run_config(cfg));
  load_checkpoint(ckpt, model->module(), nullptr);
  model->module().eval();
  if (auto* g = model->gcq(); g && fitted_head && !(*g)->owns_validity() && file_exists(run_dir + "/validity.pt"))
    (*g)->attach_validity(load_validity(run_dir, *g));
  model->module().to(device);
  if (cfg_out) *cfg_out = cfg;
  return model;
}

}  // namespace gcq
