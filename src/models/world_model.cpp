// The GCQ world model: encoder -> GCQ quantizer -> decoder, and prediction by shifting.
#include "gcq/models/world_model.h"

#include <cmath>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/core/distributed.h"
#include "gcq/models/model.h"
#include "gcq/options.h"

namespace gcq {

LatentNormImpl::LatentNormImpl(int64_t modules, const torch::Tensor& codes, double momentum) : momentum_(momentum) {
  const int64_t D = codes.size(1);
  running_mean_ = register_buffer("running_mean", torch::zeros({modules, D}));
  running_var_ = register_buffer("running_var", torch::ones({modules, D}));
  code_mean_ = register_buffer("code_mean", codes.mean(0).to(torch::kFloat32));
  code_std_ = register_buffer("code_std", codes.std(0, /*unbiased=*/false).to(torch::kFloat32));
}

torch::Tensor LatentNormImpl::forward(const torch::Tensor& all) {
  // Only the first running_mean_.size(0) modules are normalised; the others pass through.
  const int64_t Mn = running_mean_.size(0);
  if (Mn < all.size(1)) return torch::cat({forward(all.slice(1, 0, Mn)), all.slice(1, Mn)}, 1);
  const auto& s = all;
  torch::Tensor mean, var;
  if (is_training() && s.size(0) > 1) {
    if (dist::reduce_statistics()) {
      // Data-parallel: the statistics of the whole batch, every rank's share in them, as one
      // process with the whole batch would have them (the gradient reaches every share).
      // Every rank trains on a share of the same size (train.batch_size clips).
      const double n = static_cast<double>(s.size(0)) * dist::world();
      mean = dist::all_sum(s.sum(0)) / n;
      var = dist::all_sum((s - mean).pow(2).sum(0)) / n;
    } else {
      mean = s.mean(0);
      var = s.var(0, /*unbiased=*/false);
    }
    torch::NoGradGuard no_grad;
    const double m = calibrating_ >= 0 ? 1.0 / static_cast<double>(++calibrating_) : momentum_;
    running_mean_.mul_(1 - m).add_(mean.detach(), m);
    running_var_.mul_(1 - m).add_(var.detach(), m);
  } else {
    mean = running_mean_;
    var = running_var_;
  }
  return (s - mean) * torch::rsqrt(var + 1e-5) * code_std_ + code_mean_;
}

void LatentNormImpl::begin_calibration() { calibrating_ = 0; }
void LatentNormImpl::end_calibration() { calibrating_ = -1; }

namespace {
torch::Tensor moved(const torch::Tensor& t, const torch::Device& device) { return t.defined() ? t.to(device) : t; }
}  // namespace

WorldModelOutput WorldModelOutput::to(const torch::Device& device) const {
  WorldModelOutput out;
  out.frames = moved(frames, device);
  out.latents = moved(latents, device);
  out.quant.quantized = moved(quant.quantized, device);
  out.quant.indices = moved(quant.indices, device);
  out.quant.codes = moved(quant.codes, device);
  out.quant.commitment = moved(quant.commitment, device);
  out.quant.codebook_loss = moved(quant.codebook_loss, device);
  out.actions = moved(actions, device);
  return out;
}

torch::Device GcqWorldModelImpl::device() const { return module_device(*this); }

void GcqWorldModelImpl::calibrate(const torch::Tensor& frames, int64_t batch) {
  GCQ_CHECK(frames.dim() == 5 && batch >= 2, "gcq::GcqWorldModel::calibrate",
            "frames must be (B, T, C, H, W) and batch >= 2, got " << shape_str(frames.sizes()) << " and " << batch);
  if (frames.device() != device()) return calibrate(frames.to(device()), batch);
  if (norm_) {
    torch::NoGradGuard no_grad;
    const dist::LocalStatistics local;  // every rank calibrates on the same frames
    train();
    norm_->begin_calibration();
    for (int64_t b0 = 0; b0 + batch <= frames.size(0); b0 += batch) encode(frames.narrow(0, b0, batch));
    norm_->end_calibration();
  }
  eval();
}

GcqWorldModelImpl::GcqWorldModelImpl(const BackboneConfig& backbone, Codebook codebook, ActionMap map,
                                     QuantizerOptions options, WorldModelOptions model_options)
    : quantizer_(std::move(codebook), std::move(map), std::move(options)) {
  const char* op = "gcq::GcqWorldModel";
  GCQ_CHECK(backbone.codes == quantizer_.action_map().num_modules(), op,
            "the backbone makes " << backbone.codes << " codes per frame, the action map has "
                                  << quantizer_.action_map().num_modules() << " modules");
  GCQ_CHECK(backbone.code_dim == quantizer_.codebook().dim(), op,
            "the backbone's codes have " << backbone.code_dim << " neurons, the codebook's D = N^2 = "
                                         << quantizer_.codebook().dim());
  GCQ_CHECK(model_options.codes == "fixed" || model_options.codes == "learnable", op,
            "codes must be 'fixed' or 'learnable', got '" << model_options.codes << "'");
  if (model_options.codes == "learnable") {
    codes_ = register_parameter("codes", quantizer_.codebook().codes().detach().clone());
    refresh_codebook();
  }
  if (model_options.learnable_scale) {
    GCQ_CHECK(quantizer_.codebook().translation_invariant(), op,
              "a learnable action scale needs the fixed bump codebook (it shifts bumps by fractions of a neuron)");
    scale_ = register_parameter("action_scale", torch::ones({backbone.codes}));
  }
  encoder_ = register_module("encoder", make_encoder(backbone));
  decoder_ = register_module("decoder", make_decoder(backbone));
  // The patch grid (rows x cols) of the transformer backbones' spatial codes.
  const int64_t P = encoder_->spatial_patches();
  const int64_t rows = backbone.frame_height() / backbone.patch, cols = backbone.frame_width() / backbone.patch;
  const bool placed = backbone.spatial == "placed" && P > 0;
  // Placed codes are mixtures of bumps by construction, and heat codes mixtures of one
  // learned vector per patch; a per-neuron normalisation would break that (each neuron its
  // own scale: a one-patch move no longer one shift), so LatentNorm covers the other codes only.
  // For heat codes this is what made the maze's moves exact (docs/cognitive_map.md).
  const bool heat = backbone.spatial == "heat" && P > 0;
  const int64_t still = quantizer_.action_map().num_modules() -
                        static_cast<int64_t>(quantizer_.action_map().moving_modules().size());
  if (model_options.latent_norm)
    norm_ = register_module("latent_norm", LatentNorm(placed ? P : (heat || !model_options.norm_moving) ? still : backbone.codes,
                                                      quantizer_.codebook().codes().detach()));
  const auto& cb = quantizer_.codebook();
  const int64_t r = cb.side() / cb.n();
  const bool fits = P > 0 && rows * cols == P && rows * r <= cb.side() && cols * r <= cb.side();
  GCQ_CHECK(!placed || fits, op,
            "model.spatial = placed needs the patch grid (" << rows << " x " << cols << ") to fit on the torus ("
                                                             << cb.side() << " x " << cb.side() << " codes)");
  if (model_options.validity_window > 0) {
    const auto& map = quantizer_.action_map();
    const int64_t S = map.num_modules() - static_cast<int64_t>(map.moving_modules().size());
    validity_ = register_module("validity", ValidityHead(S, cb.size(), cb.side(), map.num_actions(), model_options.validity_window));
    owns_validity_ = true;
  }
  if ((model_options.spatial_init || placed) && fits) {
    auto codes = cb.codes().detach().to(torch::kFloat32);
    auto idx = torch::empty({P}, torch::kInt64);
    for (int64_t i = 0; i < rows; ++i)
      for (int64_t j = 0; j < cols; ++j) idx[i * cols + j] = (i * r) * cb.side() + j * r;
    auto placement = codes.index_select(0, idx);  // (P, D)
    encoder_->place_spatial_codes(placement);
    decoder_->place_spatial_codes(placement);
  }
}

void GcqWorldModelImpl::refresh_codebook() {
  if (!codes_.defined()) return;
  const auto& cb = quantizer_.codebook();
  quantizer_ = GcqQuantizer(Codebook(codes_, cb.n(), cb.side()), quantizer_.action_map(), quantizer_.options());
}

torch::Tensor GcqWorldModelImpl::encode(const torch::Tensor& frames) {
  GCQ_CHECK(frames.dim() == 5, "gcq::GcqWorldModel::encode",
            "frames must be (B, T, C, H, W), got " << shape_str(frames.sizes()));
  if (frames.device() != device()) return encode(frames.to(device())).to(frames.device());
  const int64_t B = frames.size(0), T = frames.size(1);
  auto z = encoder_->forward(frames.flatten(0, 1));  // (B*T, M, D)
  if (norm_) z = norm_->forward(z);
  return z.view({B, T, z.size(1), z.size(2)});
}

torch::Tensor GcqWorldModelImpl::infer_actions(const torch::Tensor& frames) {
  torch::NoGradGuard no_grad;
  return gcq::infer_actions(quantizer_.codebook(), quantizer_.action_map(), encode(frames), infer_centre_);
}

WorldModelOutput GcqWorldModelImpl::forward(const torch::Tensor& frames, const torch::Tensor& actions, int64_t context) {
  WorldModelOutput out;
  if (!actions.defined()) {
    // Unknown actions: the clip's own latents say which moves of the action map explain it.
    GCQ_CHECK(!scale_.defined(), "gcq::GcqWorldModel::forward",
              "inferring actions is not available with a learnable action scale (model.action_scale)");
    GCQ_CHECK(frames.dim() == 5, "gcq::GcqWorldModel::forward", "frames must be (B, T, C, H, W), got " << shape_str(frames.sizes()));
    if (frames.device() != device()) return forward(frames.to(device()), actions, context).to(frames.device());
    refresh_codebook();
    out.latents = encode(frames);
    out.actions = gcq::infer_actions(quantizer_.codebook(), quantizer_.action_map(), out.latents, infer_centre_);
    auto shifts = quantizer_.shifts(out.actions).to(frames.device());
    return quantize_and_decode(std::move(out), shifts, context);
  }
  GCQ_CHECK(frames.dim() == 5 && actions.dim() == 2 && actions.size(0) == frames.size(0) &&
                actions.size(1) == frames.size(1) - 1,
            "gcq::GcqWorldModel::forward",
            "frames must be (B, T, C, H, W) and actions (B, T-1); got " << shape_str(frames.sizes()) << " and "
                                                                       << shape_str(actions.sizes()));
  if (frames.device() != device()) return forward(frames.to(device()), actions, context).to(frames.device());
  if (!scale_.defined()) return forward_shifts(frames, quantizer_.shifts(actions), context);
  refresh_codebook();
  out.latents = encode(frames);
  out.quant = quantizer_.forward_scaled(out.latents, actions, scale_, context);
  const int64_t B = frames.size(0), T = frames.size(1);
  auto x = decoder_->forward(out.quant.quantized.flatten(0, 1));  // (B*T, C, H, W)
  out.frames = x.view({B, T, x.size(1), x.size(2), x.size(3)});
  return out;
}

WorldModelOutput GcqWorldModelImpl::forward_shifts(const torch::Tensor& frames, const torch::Tensor& shifts,
                                                   int64_t context) {
  const char* op = "gcq::GcqWorldModel::forward_shifts";
  GCQ_CHECK(!scale_.defined(), op, "the learnable action scale needs the clip's actions (use forward)");
  GCQ_CHECK(frames.dim() == 5 && shifts.dim() == 4 && shifts.size(0) == frames.size(0) && shifts.size(1) == frames.size(1),
            op, "frames must be (B, T, C, H, W) and shifts (B, T, M, 2); got " << shape_str(frames.sizes()) << " and "
                                                                              << shape_str(shifts.sizes()));
  if (frames.device() != device()) return forward_shifts(frames.to(device()), shifts, context).to(frames.device());
  WorldModelOutput out;
  refresh_codebook();
  out.latents = encode(frames);
  return quantize_and_decode(std::move(out), shifts.to(frames.device()), context);
}

WorldModelOutput GcqWorldModelImpl::quantize_and_decode(WorldModelOutput out, const torch::Tensor& shifts, int64_t context) {
  out.quant = quantizer_.forward_shifts(out.latents, shifts, context);
  const int64_t B = out.latents.size(0), T = out.latents.size(1);
  auto x = decoder_->forward(out.quant.quantized.flatten(0, 1));  // (B*T, C, H, W)
  out.frames = x.view({B, T, x.size(1), x.size(2), x.size(3)});
  return out;
}

torch::Tensor GcqWorldModelImpl::decode_codes(const torch::Tensor& codes) {
  GCQ_CHECK(codes.dim() == 3, "gcq::GcqWorldModel::decode_codes", "codes must be (B, T, M), got " << shape_str(codes.sizes()));
  if (codes.device() != device()) return decode_codes(codes.to(device())).to(codes.device());
  const auto& cb = quantizer_.codebook().codes();
  const int64_t B = codes.size(0), T = codes.size(1), M = codes.size(2);
  auto z = cb.to(codes.device()).index_select(0, codes.reshape({-1})).view({B * T, M, cb.size(1)});
  auto x = decoder_->forward(z);
  return x.view({B, T, x.size(1), x.size(2), x.size(3)});
}

torch::Tensor GcqWorldModelImpl::predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                         const torch::Tensor& future_actions, bool intended) {
  const char* op = "gcq::GcqWorldModel::predict";
  GCQ_CHECK(context_frames.dim() == 5 && context_frames.size(1) >= 1, op,
            "context frames must be (B, L, C, H, W) with L >= 1, got " << shape_str(context_frames.sizes()));
  const int64_t B = context_frames.size(0), L = context_frames.size(1);
  GCQ_CHECK(!context_actions.defined() || (context_actions.dim() == 2 && context_actions.size(0) == B && context_actions.size(1) == L - 1), op,
            "context actions must be (B, L-1) = (" << B << ", " << L - 1 << "), got " << shape_str(context_actions.sizes()));
  GCQ_CHECK(future_actions.dim() == 2 && future_actions.size(0) == B && future_actions.size(1) >= 1, op,
            "future actions must be (B, H) with H >= 1, got " << shape_str(future_actions.sizes()));
  GCQ_CHECK(!intended || validity_, op,
            "prediction from intended actions needs a move-validity head: train with validity.joint, or fit one "
            "with gcq validity --run RUN");
  GCQ_CHECK(!intended || !scale_.defined(), op, "prediction from intended actions is not available with a learnable action scale");
  if (context_frames.device() != device())
    return predict(context_frames.to(device()), context_actions, future_actions, intended).to(context_frames.device());
  const int64_t H = future_actions.size(1);
  refresh_codebook();
  GCQ_CHECK(context_actions.defined() || !scale_.defined(), op,
            "inferring the context's actions is not available with a learnable action scale");
  if (scale_.defined()) {
    // Fractional shifts have no code index: shift the matched bumps and decode them directly.
    auto all_actions = torch::cat({context_actions.to(torch::kInt64), future_actions.to(torch::kInt64)}, 1);
    auto latents = encode(context_frames);
    auto padded = torch::cat({latents, torch::zeros({B, H, latents.size(2), latents.size(3)}, latents.options())}, 1);
    auto q = quantizer_.forward_scaled(padded, all_actions.to(latents.device()), scale_, L).quantized.narrow(1, L, H);
    auto x = decoder_->forward(q.flatten(0, 1));
    return x.view({B, H, x.size(1), x.size(2), x.size(3)});
  }
  const auto& cb = quantizer_.codebook();
  const auto& matcher = quantizer_.options().matcher;
  auto latents = encode(context_frames);
  // Unknown context actions: the effective moves that explain the context frames.
  const bool inferred = !context_actions.defined();
  auto ctx = inferred ? gcq::infer_actions(cb, quantizer_.action_map(), latents) : context_actions.to(torch::kInt64);
  torch::Tensor own;  // intended: each context frame's codes, matched alone (B, L, M)
  if (intended) {
    torch::NoGradGuard no_grad;
    own = match_frames(cb, latents, matcher);
    // Each context move judged from the codes of the frame it starts from.
    if (L > 1 && !inferred)
      ctx = judge_open_loop(own.narrow(1, 0, L - 1).flatten(0, 1), ctx.reshape({-1, 1}).to(own.device())).view({B, L - 1}).cpu();
  }
  auto ctx_shifts = quantizer_.shifts(ctx);  // (B, L, M, 2)
  auto base = match(cb, latents, ctx_shifts.to(latents.device()), matcher);
  auto future = future_actions.to(torch::kInt64);
  if (intended) {
    // The future judged open loop: the static codes of the last frame seen (matched alone; the
    // clip's joint match blends the frames the agent crossed), the bump where the clip's
    // trajectory has it.
    auto state = own.select(1, L - 1).clone();
    const int64_t S = validity_->static_modules();
    auto last = trajectory_indices(cb, base, ctx_shifts.narrow(1, L - 1, 1).to(base.device())).select(1, 0);  // (B, M)
    state.narrow(1, S, state.size(1) - S).copy_(last.narrow(1, S, last.size(1) - S));
    future = judge_open_loop(state, future.to(state.device())).cpu();
  }
  auto shifts = quantizer_.shifts(torch::cat({ctx, future}, 1));                                          // (B, L+H, M, 2)
  auto codes = trajectory_indices(cb, base, shifts.narrow(1, L, H).to(base.device()));  // (B, H, M)
  return decode_codes(codes);
}

torch::Tensor GcqWorldModelImpl::judge_open_loop(const torch::Tensor& codes, const torch::Tensor& actions) {
  const char* op = "gcq::GcqWorldModel::judge_open_loop";
  GCQ_CHECK(validity_, op, "the model has no move-validity head");
  const int64_t S = validity_->static_modules();
  GCQ_CHECK(codes.dim() == 2 && codes.size(1) > S && actions.dim() == 2 && actions.size(0) == codes.size(0), op,
            "expected codes (B, M > " << S << ") and actions (B, H), got " << shape_str(codes.sizes()) << " and "
                                      << shape_str(actions.sizes()));
  if (codes.device() != device()) return judge_open_loop(codes.to(device()), actions.to(device())).to(codes.device());
  torch::NoGradGuard no_grad;
  const auto& cb = quantizer_.codebook();
  const auto disp = quantizer_.action_map().displacements().to(codes.device());  // (A, M, 2)
  const int64_t stay = stay_action(disp.cpu());
  const auto stat = codes.narrow(1, 0, S);
  auto site = codes.select(1, S).clone();
  auto out = actions.clone();
  for (int64_t h = 0; h < actions.size(1); ++h) {
    const auto a = actions.select(1, h);
    const auto blocked = (a != stay) & (validity_->forward(stat, site, a) <= 0);
    const auto eff = torch::where(blocked, torch::full_like(a, stay), a);
    out.select(1, h).copy_(eff);
    site = cb.shifted(site, disp.index({eff, S, 0}), disp.index({eff, S, 1}));
  }
  return out;
}

void GcqWorldModelImpl::attach_validity(ValidityHead head) {
  GCQ_CHECK(!owns_validity_, "gcq::GcqWorldModel::attach_validity", "the model has its own move-validity head");
  const int64_t S = quantizer_.action_map().num_modules() - static_cast<int64_t>(quantizer_.action_map().moving_modules().size());
  GCQ_CHECK(head->static_modules() == S && head->side() == quantizer_.codebook().side() &&
                head->actions() == quantizer_.action_map().num_actions(),
            "gcq::GcqWorldModel::attach_validity", "the head does not fit the model (static modules, torus side or actions)");
  validity_ = std::move(head);
}

ActionMap model_action_map(const Dataset& data, const ModelOptions& m) {
  const auto moves = data.action_moves();
  GCQ_CHECK(!moves.empty() && !moves[0].empty(), "gcq::model_action_map", "dataset '" << data.name() << "' has no actions");
  const auto groups = static_cast<int64_t>(moves[0].size());
  GCQ_CHECK(m.moving_modules % groups == 0, "gcq::model_action_map",
            "model.moving_modules = " << m.moving_modules << " must split evenly over dataset '" << data.name() << "''s "
                                      << groups << " action groups");
  return action_map_from_json({{"groups", groups}, {"static", m.static_modules}, {"table", moves}},
                              m.static_modules + m.moving_modules);
}

ActionMap model_action_map(const RunConfig& rc) { return model_action_map(*make_dataset(rc), rc.model); }

namespace {

// The backbone of the config, on `data`'s patch-grid phase when model.patch_shift is -1.
BackboneConfig backbone_config_for(const RunConfig& rc, const Dataset& data) {
  const auto& m = rc.model;
  BackboneConfig b;
  b.name = m.backbone;
  b.image = rc.data.image;
  b.image_width = rc.data.image_width;
  b.codes = m.static_modules + m.moving_modules;
  b.code_dim = rc.cann.n * rc.cann.n;
  b.width = m.width;
  b.depth = m.depth;
  b.heads = m.heads;
  b.patch = m.patch;
  b.mlp_ratio = m.mlp_ratio;
  b.base_channels = m.base_channels;
  b.stages = m.stages;
  b.spatial = m.spatial;
  b.shift = m.patch_shift;
  // -1: the dataset's grid phase for transformer patches (the ResNet has no patch grid).
  if (b.shift < 0) b.shift = b.name != "resnet" ? data.patch_phase(b.patch) : 0;
  return b;
}

}  // namespace

BackboneConfig backbone_config(const RunConfig& rc) { return backbone_config_for(rc, *make_dataset(rc)); }

GcqWorldModel build_world_model(const RunConfig& rc) {
  const auto& m = rc.model;
  const auto data = make_dataset(rc);
  return GcqWorldModel(backbone_config_for(rc, *data), Codebook(rc.codebook), model_action_map(*data, m), rc.quantizer,
                       WorldModelOptions{m.latent_norm, m.spatial_init, m.codes, m.action_scale == "learnable",
                                         rc.validity.joint ? rc.validity.window : 0, m.norm_moving});
}

torch::Tensor frame_codes(GcqWorldModel& model, const torch::Tensor& frames) {
  const auto& c = model->encoder()->config();
  GCQ_CHECK(frames.dim() == 4 && frames.size(1) == c.frame_height() && frames.size(2) == c.frame_width() &&
                frames.size(3) == c.channels,
            "gcq::frame_codes",
            "expected observations (N, " << c.frame_height() << ", " << c.frame_width() << ", " << c.channels << "), got "
                                         << shape_str(frames.sizes()));
  torch::NoGradGuard no_grad;
  model->eval();
  auto x = (frames.scalar_type() == torch::kUInt8 ? to_chw(frames) : frames.permute({0, 3, 1, 2})).unsqueeze(1).contiguous();
  auto latents = model->encode(x);  // (N, 1, M, D)
  return match_frames(model->quantizer().codebook(), latents, model->quantizer().options().matcher).select(1, 0);  // (N, M)
}

ActionMap model_action_map(const Json& cfg) { return model_action_map(run_config(cfg)); }
BackboneConfig backbone_config(const Json& cfg) { return backbone_config(run_config(cfg)); }
GcqWorldModel build_world_model(const Json& cfg) { return build_world_model(run_config(cfg)); }

GcqWorldModel load_world_model(const std::string& run_dir, Json* cfg_out, bool fitted_head) {
  auto model = load_model(run_dir, cfg_out, fitted_head, torch::kCPU);  // the code readers run on the CPU
  GCQ_CHECK(model->gcq(), "gcq::load_world_model",
            run_dir << ": a '" << model->name() << "' model has no GCQ codes, which this command reads");
  return *model->gcq();
}

}  // namespace gcq
