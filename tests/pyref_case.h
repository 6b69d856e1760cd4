// One agreement case for the Python reference (python/gcq_reference.py): a GCQ run trained
// for a few steps by gcq's own trainer, its `gcq export`, a fixed batch of training clips, and
// what the C++ model gives on it (eval-mode forward, then the training step's outputs, loss,
// gradients and one Adam step), in DIR/case.npz; the same for the two-stage baselines' two
// training steps (write_two_stage_case). Shared by tests/pyref_cases.cpp (the CTest check) and
// bench/bench_train_step.cpp. Left out: the ablations and the validity head.
#pragma once
#include <torch/torch.h>

#include <filesystem>
#include <string>
#include <utility>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/npz.h"
#include "gcq/data/dataset.h"
#include "gcq/models/export.h"
#include "gcq/models/two_stage.h"
#include "gcq/options.h"
#include "gcq/train/adam.h"
#include "gcq/train/train.h"

namespace gcq::test {

struct PyrefBatch {
  torch::Tensor x;        // (B, T, 3, H, W) float in [0, 1]
  torch::Tensor actions;  // (B, T-1) int64
};

// B clips of T frames spread over the training episodes, at fixed starts (no RNG drawn).
inline PyrefBatch pyref_batch(const RunConfig& rc, int64_t B, int64_t T) {
  const auto data = make_dataset(rc)->training();
  const int64_t E = data.episodes(), L = data.steps();
  GCQ_CHECK(T <= L && B >= 1, "gcq::pyref_batch", "clips of " << T << " frames from episodes of " << L);
  auto ep = (torch::arange(B, torch::kInt64) * std::max<int64_t>(1, E / B)).remainder(E);
  auto start = (torch::arange(B, torch::kInt64) * 7).remainder(L - T + 1);
  auto t_idx = start.unsqueeze(1) + torch::arange(T, torch::kInt64).unsqueeze(0);  // (B, T)
  PyrefBatch b;
  b.x = to_chw(data.frames.index({ep.unsqueeze(1), t_idx})).contiguous();
  b.actions = data.actions.index({ep.unsqueeze(1), t_idx.narrow(1, 0, T - 1)}).contiguous();
  return b;
}

// The run config of `overrides` over the defaults, training `steps` steps.
inline Json pyref_config(const Json& overrides, int64_t steps) {
  Json cfg = schema().defaults();
  schema().merge(cfg, overrides, "the case's overrides");
  cfg["train"]["steps"] = steps;
  cfg["train"]["checkpoint_every"] = steps;
  return cfg;
}

// DIR/run trained afresh for `steps` steps with `overrides`, and its export DIR/export.npz.
inline void train_and_export(const Json& overrides, const std::string& dir, int64_t steps) {
  make_dirs(dir);
  std::filesystem::remove_all(dir + "/run");
  train_world_model(pyref_config(overrides, steps), dir + "/run", /*resume=*/false);
  export_run(dir + "/run", dir + "/export.npz", "npz");
}

// Trains DIR/run for `steps` steps, exports it (DIR/export.npz and DIR/export.safetensors),
// and writes DIR/case.npz: the batch, the eval-mode outputs (eval.*), the training-mode outputs
// and loss terms, every parameter's gradient (grad.NAME), the clipped norm, and the parameters
// after one Adam step at train.lr from a fresh optimizer (after.NAME).
inline void write_pyref_case(const Json& overrides, const std::string& dir, int64_t steps, int64_t B, int64_t T,
                             int64_t context) {
  train_and_export(overrides, dir, steps);
  export_run(dir + "/run", dir + "/export.safetensors", "auto");
  Json used;
  auto world = load_model(dir + "/run", &used, /*fitted_head=*/false);
  GcqWorldModel model = *world->gcq();
  const RunConfig rc = run_config(used);
  const auto batch = pyref_batch(rc, B, T);
  std::vector<std::pair<std::string, torch::Tensor>> out = {
      {"x", batch.x}, {"actions", batch.actions}, {"context", torch::tensor(context, torch::kInt64)},
      {"codebook", model->quantizer().codebook().codes()}};
  {
    torch::NoGradGuard no_grad;
    model->eval();
    const auto e = model->forward(batch.x, batch.actions, context);
    out.insert(out.end(), {{"eval.frames", e.frames}, {"eval.latents", e.latents}, {"eval.indices", e.quant.indices}});
  }
  model->train();
  const auto moving = torch::tensor(model->quantizer().action_map().moving_modules(), torch::kInt64);
  const auto o = model->forward(batch.x, batch.actions, context);
  const auto terms = gcq_loss(model, batch.x, o, rc.train, moving);
  model->zero_grad();
  terms.loss.backward();
  out.insert(out.end(), {{"frames", o.frames.detach()},
                         {"latents", o.latents.detach()},
                         {"quantized", o.quant.quantized.detach()},
                         {"indices", o.quant.indices},
                         {"codes", o.quant.codes},
                         {"loss", terms.loss.detach()},
                         {"rec", terms.rec.detach()},
                         {"commitment", o.quant.commitment.detach()}});
  if (terms.tie.defined()) out.emplace_back("tie", terms.tie.detach());
  std::vector<torch::Tensor> params;
  for (const auto& p : model->named_parameters()) {
    params.push_back(p.value());
    if (p.value().grad().defined()) out.emplace_back("grad." + p.key(), p.value().grad().clone());
  }
  const double norm = torch::nn::utils::clip_grad_norm_(params, rc.train.grad_clip);
  out.emplace_back("grad_norm", torch::tensor(norm, torch::kFloat64));
  gcq::FusedAdam opt(params, torch::optim::AdamOptions(rc.train.lr));
  opt.step();
  for (const auto& p : model->named_parameters()) out.emplace_back("after." + p.key(), p.value().detach().clone());
  save_npz(dir + "/case.npz", out);
}

// A two-stage run (model.kind vq-unet or vq-transformer in `overrides`) trained `steps` steps
// (its baseline.tokenizer_steps first), exported, and DIR/case.npz: the batch; stage two's step
// (the frozen tokenizer's codes dyn.codes, the dynamics loss dyn.loss, the dynamics model's
// gradients dyn.grad.NAME and their clipped norm); then stage one's (the tokenizer in training
// mode: tok.frames, tok.indices, tok.loss, tok.grad.NAME, tok.grad_norm). Stage two comes first
// because stage one's training forward moves the codebook's EMA state.
inline void write_two_stage_case(const Json& overrides, const std::string& dir, int64_t steps, int64_t B, int64_t T) {
  train_and_export(overrides, dir, steps);
  Json used;
  auto world = load_model(dir + "/run", &used, /*fitted_head=*/false);
  auto* two = dynamic_cast<TwoStageWorld*>(world.get());
  GCQ_CHECK(two, "gcq::write_two_stage_case", "the case's model.kind is not a two-stage model");
  const RunConfig rc = run_config(used);
  const auto batch = pyref_batch(rc, B, T);
  std::vector<std::pair<std::string, torch::Tensor>> out = {{"x", batch.x}, {"actions", batch.actions}};
  auto grads = [&](const std::string& prefix, const std::string& module) {  // module: "tokenizer" or "dynamics"
    std::vector<torch::Tensor> params;
    for (const auto& p : world->module().named_parameters()) {
      if (p.key().rfind(module + ".", 0) != 0) continue;
      params.push_back(p.value());
      if (p.value().grad().defined()) out.emplace_back(prefix + "grad." + p.key(), p.value().grad().clone());
    }
    const double norm = torch::nn::utils::clip_grad_norm_(params, rc.train.grad_clip);
    out.emplace_back(prefix + "grad_norm", torch::tensor(norm, torch::kFloat64));
  };
  auto tokenizer = two->tokenizer();
  tokenizer->eval();
  two->dynamics().train();
  const auto codes = tokenizer->encode_indices(batch.x);
  const auto dyn = two->dynamics_loss(codes, batch.actions);
  world->module().zero_grad();
  dyn.backward();
  out.insert(out.end(), {{"dyn.codes", codes}, {"dyn.loss", dyn.detach()}});
  grads("dyn.", "dynamics");
  world->module().zero_grad();
  tokenizer->train();
  const auto o = tokenizer->forward(batch.x);
  const auto tok = tokenizer->loss(o, batch.x, rc.train.beta,
                                   reconstruction_weights(batch.x, rc.train.change_weight, rc.train.rare_weight));
  tok.backward();
  out.insert(out.end(), {{"tok.frames", o.frames.detach()}, {"tok.indices", o.quant.indices}, {"tok.loss", tok.detach()}});
  grads("tok.", "tokenizer");
  save_npz(dir + "/case.npz", out);
}

}  // namespace gcq::test
