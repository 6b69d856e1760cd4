// Training the world model: the loss (Eq. 10 with change and rare-colour weighting, the
// frame tie), Adam with warm-up and a cosine schedule, checkpoints, metrics and samples.
#include "gcq/train/train.h"

#include <chrono>
#include <csignal>
#include <cmath>
#include <numeric>
#include <optional>
#include <iostream>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/distributed.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/dataset.h"
#include "gcq/models/two_stage.h"
#include "gcq/quantizers/quantizer.h"
#include "gcq/eval/metrics.h"
#include "gcq/nets/linear.h"
#include "gcq/train/adam.h"
#include "trainer.h"

namespace gcq {

namespace detail {

// Up to 4 clips of the last training batch: ground truth row, then reconstruction row.
void write_samples(const std::string& path, const torch::Tensor& x_any, const torch::Tensor& y_any) {
  const auto x = x_any.cpu(), y = y_any.cpu();
  const int64_t clips = std::min<int64_t>(4, x.size(0)), T = x.size(1);
  const int64_t scale = std::max<int64_t>(1, 64 / x.size(-1));
  std::vector<torch::Tensor> tiles;
  for (int64_t b = 0; b < clips; ++b)
    for (const auto* src : {&x, &y})
      for (int64_t t = 0; t < T; ++t) tiles.push_back(upscale(to_hwc((*src)[b][t]), scale));
  save_png(path, tile(tiles, T, 2));
}

// train.precision bf16: checked once, before the first step.
bool bf16_training(const TrainOptions& tr, const char* op) {
  if (tr.precision != "bf16") return false;
  GCQ_CHECK(compute_device().is_cpu(), op,
            "train.precision bf16 is CPU autocast; on " << compute_device() << " use train.precision fp32");
  GCQ_CHECK(have_bf16_gemm(), op,
            "train.precision bf16 needs a CPU with native bfloat16 products (AVX-512 BF16) and a build with oneDNN; "
            "this one has none: use train.precision fp32");
  return true;
}

double lr_at(const TrainOptions& t, int64_t step) {
  const double lr = t.lr, floor = lr * t.min_lr_ratio;
  const int64_t warm = t.warmup, total = t.steps;
  if (step < warm) return lr * static_cast<double>(step + 1) / static_cast<double>(warm);
  const double p = total > warm ? static_cast<double>(step - warm) / static_cast<double>(total - warm) : 1.0;
  return floor + 0.5 * (lr - floor) * (1 + std::cos(M_PI * std::min(1.0, p)));
}

// A loss or gradient that is not finite ends the run before the optimizer takes it, so the
// checkpoint on disk stays the last good state; every rank stops, not the one whose share
// went bad alone. The failpoint train.nan_loss makes one.
StepAgreement agree_on_step(torch::Tensor& loss, int64_t step, const RunState& run, const TrainOptions& tr) {
  if (failpoint("train.nan_loss") == step) loss = loss * std::nan("");
  StepAgreement agreed{loss.item<double>(), dist::active() ? stop_signal() : 0};
  if (dist::active()) {
    auto both = torch::tensor({agreed.loss, static_cast<double>(agreed.signal)}, torch::kFloat64);
    dist::all_reduce_sum({both});
    agreed.loss = both[0].item<double>() / dist::world();
    if (both[1].item<double>() > 0 && !agreed.signal) agreed.signal = SIGTERM;
  }
  if (!std::isfinite(agreed.loss))
    fail("gcq train", "step " + std::to_string(step) + ": the loss is " + std::to_string(agreed.loss) +
                          "; stopped before the update. " + run.kept() + " (resume with a lower train.lr, now " +
                          std::to_string(tr.lr) + ", or a longer train.warmup)");
  return agreed;
}

void check_gradient(double norm, int64_t step, const RunState& run) {
  if (!std::isfinite(norm))
    fail("gcq train", "step " + std::to_string(step) + ": the gradient norm is " + std::to_string(norm) +
                          "; stopped before the update. " + run.kept() + " (resume with a lower train.lr)");
}

// After a step whose state is saved: a stop signal (SIGINT, SIGTERM) ends the run.
void stop_if_signalled(const RunState& run, int sig) {
  if (sig)
    throw Interrupted(sig, "stopped by " + signal_name(sig) + " at step " + std::to_string(run.saved) + " of " +
                               std::to_string(run.steps) + ": " + run.dir +
                               "/checkpoint.pt is written; --resume continues the run");
}

}  // namespace detail

using namespace detail;

// Per-pixel weight (B, T, 1, H, W), mean 1, that grows as a pixel's colour gets rarer in the
// batch: 1 / sqrt(frequency) of its colour bin (4 levels a channel), as class-balanced losses
// weigh rare classes. Small static objects (e.g. the maze's goal: 4 pixels of 1024, never changing)
// otherwise carry almost no weight and the decoder drops them.
torch::Tensor rarity_weight(const torch::Tensor& x) {  // x (B, T, 3, H, W) in [0, 1]
  auto q = (x.detach() * 3.999).floor().clamp(0, 3).to(torch::kInt64);
  auto bin = q.select(2, 0) * 16 + q.select(2, 1) * 4 + q.select(2, 2);  // (B, T, H, W)
  if (dist::reduce_statistics()) {  // data-parallel: the whole batch's frequencies and mean
    auto counts = torch::bincount(bin.flatten(), {}, 64).to(torch::kFloat64);
    const double pixels = static_cast<double>(bin.numel()) * dist::world();
    dist::all_reduce_sum({counts});
    auto r = (counts / pixels).to(torch::kFloat32).index_select(0, bin.flatten()).rsqrt().view(bin.sizes());
    auto total = r.sum().to(torch::kFloat64).reshape({1});
    dist::all_reduce_sum({total});
    return (r / (total / pixels).to(torch::kFloat32)).unsqueeze(2);
  }
  auto freq = torch::bincount(bin.flatten(), {}, 64).to(torch::kFloat32) / static_cast<double>(bin.numel());
  auto r = freq.index_select(0, bin.flatten()).rsqrt().view(bin.sizes());
  return (r / r.mean()).unsqueeze(2);
}

// Per-pixel weights (B, T, 1, H, W), mean 1 per clip, of the reconstruction loss: pixels that
// change within the clip (the agent) weigh 1 + change_weight times their mean change, so the
// decoder draws what moves, plus rare_weight times their colour's rarity.
torch::Tensor reconstruction_weights(const torch::Tensor& x, double change_weight, double rare_weight) {
  auto w = 1.0 + change_weight * (x - x.mean(1, true)).abs().mean(2, true);
  if (rare_weight > 0) w = w + rare_weight * rarity_weight(x);
  return w / w.mean({1, 2, 3, 4}, true);
}

// The frame tie: a cross-entropy that asks each frame's own reading of a moving module (the
// code nearest its latent, matched alone) to be the clip's trajectory code for that frame.
// The clip match sums evidence over frames, so it can be right while single frames are not;
// planning and inverse modeling read single frames. Logits are -|s_t - e_j|^2 / tau over the
// K codes, tau a quarter of the squared distance between neighbouring codes (so a latent
// that is exactly a code beats its neighbours by 4 nats).
torch::Tensor frame_tie_loss(const GcqWorldModel& model, const torch::Tensor& latents, const torch::Tensor& codes,
                             const torch::Tensor& moving) {
  const auto& cb = model->quantizer().codebook();
  const auto e = cb.codes().to(latents.device());                              // (K, D)
  const double nn = (e[0] - e[cb.shifted(0, 0, 1)]).pow(2).sum().item<double>();  // neighbour distance^2
  const auto mv = moving.to(latents.device());
  auto s = latents.index_select(2, mv);                                        // (B, T, Mv, D)
  auto target = codes.index_select(2, mv).flatten();                           // (B T Mv)
  auto logits = (2 * torch::matmul(s, e.t()) - cb.norms().to(latents.device())) * (4.0 / nn);  // (B, T, Mv, K)
  return torch::nn::functional::cross_entropy(logits.flatten(0, 2), target);
}

GcqLoss gcq_loss(const GcqWorldModel& model, const torch::Tensor& x, const WorldModelOutput& out, const TrainOptions& tr,
                 const torch::Tensor& moving) {
  GcqLoss r;
  r.rec = (reconstruction_weights(x, tr.change_weight, tr.rare_weight) * (out.frames - x).pow(2)).mean();
  r.loss = r.rec + tr.beta * out.quant.commitment;
  if (out.quant.codebook_loss.defined()) r.loss = r.loss + tr.gamma * out.quant.codebook_loss;
  if (tr.frame_tie > 0) {
    r.tie = frame_tie_loss(model, out.latents, out.quant.codes.detach(), moving);
    r.loss = r.loss + tr.frame_tie * r.tie;
  }
  return r;
}

// The move-validity head's loss on a batch, when it trains with the model: each frame's codes
// matched alone (the head reads single frames, as prediction and planning give it), the static
// ones taken from the frame half a clip away (the world seen with the agent elsewhere), and
// every intended move labelled by whether the effective action moved. The head reads code
// indices, so its gradient reaches only the head.
struct ValidityStep {
  torch::Tensor loss;
  double accuracy = 0;
};
static ValidityStep validity_step(GcqWorldModel& model, const torch::Tensor& latents, const torch::Tensor& intended,
                           const torch::Tensor& effective, int64_t stay) {
  auto head = model->validity();
  const int64_t T = latents.size(1), S = head->static_modules();
  torch::Tensor codes;
  {
    torch::NoGradGuard no_grad;
    codes = match_frames(model->quantizer().codebook(), latents, model->quantizer().options().matcher)
                .narrow(1, 0, T - 1)
                .cpu();  // (B, T-1, M): the state before each step
  }
  auto other = (torch::arange(T - 1, torch::kInt64) + (T - 1) / 2).remainder(T - 1);
  auto stat = codes.narrow(2, 0, S).index_select(1, other).reshape({-1, S});
  auto site = codes.select(2, S).reshape({-1});
  auto chosen = intended.reshape({-1}), keep = chosen != stay;
  ValidityStep r;
  if (keep.sum().item<int64_t>() == 0) {
    r.loss = torch::zeros({}, head->parameters()[0].options());
    return r;
  }
  const auto dev = module_device(*head);  // the codes and labels are on the CPU
  auto moved = (effective.reshape({-1}) != stay).index({keep}).to(dev, torch::kFloat32);
  auto logits = head->forward(stat.index({keep}).to(dev), site.index({keep}).to(dev), chosen.index({keep}).to(dev));
  r.loss = torch::binary_cross_entropy_with_logits(logits, moved);
  r.accuracy = ((logits > 0).to(torch::kFloat32) == moved).to(torch::kFloat64).mean().item<double>();
  return r;
}

// The config sections a checkpoint's run must share with the config it resumes with: those
// its kind of model reads (GCQ: its codebook, quantizer and head; the two-stage models: their
// tokenizer's quantizer and their dynamics model).
const std::vector<std::string>& resume_sections(const std::string& kind) {
  static const std::vector<std::string> gcq = {"cann", "codebook", "model", "data", "train", "quantizer", "validity"};
  static const std::vector<std::string> two_stage = {"model", "data", "train", "baseline", "vq", "fsq"};
  return kind == "gcq" ? gcq : two_stage;
}

// Starts a run folder, or resumes its checkpoint (whose config must match): the step reached
// into *step. Returns true when the run had already reached train.steps (nothing to train:
// the trainer returns finished_run(step)).
bool detail::open_run(const RunConfig& rc, const std::string& run_dir, bool resume, torch::nn::Module& model,
              torch::optim::Optimizer& opt, MetricsLog& log, int64_t* step) {
  const Json& cfg = rc.json;
  const char* op = "gcq train";
  const std::string ckpt = run_dir + "/checkpoint.pt";
  const bool lead = dist::rank() == 0;  // data-parallel, the other ranks only read the folder
  *step = 0;
  if (!resume) {
    if (!lead) return false;
    save_json(run_dir + "/config.json", cfg);
    std::remove((run_dir + "/metrics.jsonl").c_str());
    return false;
  }
  GCQ_CHECK(file_exists(ckpt), op, ckpt << ": no checkpoint to resume from (run without --resume to start)");
  Json saved = schema().defaults();  // options added since the checkpoint was written take their defaults
  schema().merge(saved, checkpoint_config(ckpt), ckpt);
  auto diffs = config_differences(saved, cfg, resume_sections(rc.model.kind));
  if (!diffs.empty()) {
    std::string all;
    for (const auto& d : diffs) all += "\n  " + d;
    fail(op, ckpt + ": the checkpoint was written with another config (checkpoint vs now):" + all);
  }
  *step = load_checkpoint(ckpt, model, &opt).step;
  if (*step >= rc.train.steps) return true;
  if (lead) log.truncate_after(*step);
  return false;
}

// The training seconds a resumed run had logged before (its last line), so that the logged
// seconds count the whole run.
double detail::seconds_before(const MetricsLog& log) {
  const auto rows = log.read();
  return rows.empty() ? 0.0 : rows.back().value("seconds", 0.0);
}

// Stage one taken from another two-stage run (baseline.tokenizer): that run's tokenizer
// options must be this run's and its tokenizer stage done; its tokenizer's parameters and
// buffers are copied into `two`. Errors name the run, the checkpoint and what differs.
static void reuse_tokenizer(const RunConfig& rc, TwoStageWorld& two) {
  const char* op = "gcq train";
  const std::string src = rc.baseline.tokenizer, ckpt = src + "/checkpoint.pt";
  GCQ_CHECK(file_exists(ckpt), op, "baseline.tokenizer = " << src << ": " << ckpt << " does not exist (train that run first)");
  Json theirs = schema().defaults();
  schema().merge(theirs, checkpoint_config(ckpt), ckpt);
  const RunConfig their = run_config(theirs);
  GCQ_CHECK(their.model.kind != "gcq", op,
            "baseline.tokenizer = " << src << " is a GCQ run (model.kind gcq): it has no per-frame tokenizer");
  GCQ_CHECK(their.baseline.tokenizer.empty(), op,
            "baseline.tokenizer = " << src << " reuses the tokenizer of " << their.baseline.tokenizer << ": name that run");
  // What the tokenizer is made of and trained on.
  auto tokenizer_part = [](const Json& c) {
    Json m = c["model"];
    m.erase("kind");
    return Json{{"model", m}, {"data", c["data"]}, {"vq", c["vq"]}, {"fsq", c["fsq"]},
                {"baseline", {{"quantizer", c["baseline"]["quantizer"]}, {"codes", c["baseline"]["codes"]}}}};
  };
  const auto diffs = config_differences(tokenizer_part(theirs), tokenizer_part(rc.json),
                                        {"model", "data", "vq", "fsq", "baseline"});
  if (!diffs.empty()) {
    std::string all;
    for (const auto& d : diffs) all += "\n  " + d;
    fail(op, "baseline.tokenizer = " + src + ": its tokenizer was built or trained with other options (that run vs this one):" + all);
  }
  auto source = make_world_model(their);
  const int64_t reached = load_checkpoint(ckpt, source->module(), nullptr).step;
  GCQ_CHECK(reached >= std::min(their.baseline.tokenizer_steps, their.train.steps), op,
            "baseline.tokenizer = " << src << ": its tokenizer stage is not done (step " << reached << " of "
                                    << their.baseline.tokenizer_steps << "; resume that run first)");
  auto* from = dynamic_cast<TwoStageWorld*>(source.get());
  torch::NoGradGuard no_grad;
  const auto src_params = from->tokenizer()->named_parameters(), src_buffers = from->tokenizer()->named_buffers();
  auto copy = [&](const torch::OrderedDict<std::string, torch::Tensor>& mine,
                  const torch::OrderedDict<std::string, torch::Tensor>& given) {
    for (const auto& t : mine) {
      const auto* g = given.find(t.key());
      GCQ_CHECK(g && g->sizes() == t.value().sizes(), op,
                ckpt << ": tokenizer tensor '" << t.key() << "' is "
                     << (g ? shape_str(g->sizes()) : std::string("missing")) << ", this run's tokenizer expects "
                     << shape_str(t.value().sizes()));
      t.value().copy_(*g);
    }
  };
  copy(two.tokenizer()->named_parameters(), src_params);
  copy(two.tokenizer()->named_buffers(), src_buffers);
}

// The two-stage baselines (models/two_stage.h) through the same run folders, checkpoints,
// resume and metrics: the first baseline.tokenizer_steps steps train the tokenizer (frames
// reconstructed one by one: MSE, commitment, codebook loss), the rest the dynamics model on
// the frozen tokenizer's codes (cross-entropy of each next frame's codes, teacher-forced).
// Each stage has its own warm-up and cosine schedule.
TrainSummary detail::ended(TrainSummary summary, int64_t step, std::chrono::steady_clock::time_point t0, ProgressBar& bar,
                           bool lead) {
  if (lead) bar.finish();
  summary.step = step;
  summary.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return summary;
}

TrainSummary detail::finished_run(int64_t step) {
  TrainSummary done;
  done.step = step;
  done.already_finished = true;
  return done;
}

static TrainSummary train_two_stage(const RunConfig& rc, const std::string& run_dir, bool resume, int64_t stop_at) {
  const char* op = "gcq train";
  const TrainOptions& tr = rc.train;
  auto world = make_world_model(rc);
  auto* two = dynamic_cast<TwoStageWorld*>(world.get());
  GCQ_CHECK(two, op, "model.kind '" << rc.model.kind << "' has no trainer");
  auto tokenizer = two->tokenizer();
  const auto device = compute_device();
  const bool bf16 = bf16_training(tr, op);
  world->module().to(device);  // before the optimizer takes the parameters
  // One optimizer, a group per stage: the group not training has learning rate 0, so the
  // tokenizer stays exactly as stage one left it (Adam's momentum would move it otherwise).
  FusedAdam opt(tokenizer->parameters(), torch::optim::AdamOptions(tr.lr));
  opt.add_param_group(torch::optim::OptimizerParamGroup(two->dynamics().parameters(),
                                                        std::make_unique<torch::optim::AdamOptions>(tr.lr)));
  MetricsLog log(run_dir + "/metrics.jsonl");
  int64_t step = 0;
  if (open_run(rc, run_dir, resume, world->module(), opt, log, &step)) return finished_run(step);
  const bool reused = !rc.baseline.tokenizer.empty();
  if (reused && step == 0) reuse_tokenizer(rc, *two);  // a resumed run has it in its checkpoint
  const auto dataset = make_dataset(rc);
  const auto data = dataset->training();
  const int64_t steps = tr.steps, B = tr.batch, T = tr.clip, E = data.episodes(), L = data.steps();
  const bool lead = dist::rank() == 0;
  const int64_t G = dist::world() * B, share = dist::rank() * B;  // the whole batch; this rank's first row
  GCQ_CHECK(T >= 1 && T <= L, op, "train.clip = " << T << " must be in [1, data.steps = " << L << "]");
  GCQ_CHECK(tr.clip_span == 0 || tr.clip_span == T, op, "the two-stage models train on consecutive clips (train.clip_span 0)");
  GCQ_CHECK(rc.data.actions == "given", op,
            "data.actions none: model.kind " << rc.model.kind << " learns from the episodes' actions; GCQ (model.kind gcq) "
            "and the LAPO-style baseline (model.kind lapo) infer them");
  const bool intended = rc.baseline.actions == "intended";
  GCQ_CHECK(!intended || data.intended.defined(), op,
            "baseline.actions intended: the training episodes have no intended actions (a dataset folder written "
            "without intended.npy)");
  const auto& actions = intended ? data.intended : data.actions;
  const int64_t first_stage = reused ? 0 : std::min(rc.baseline.tokenizer_steps, steps);
  GCQ_CHECK(T >= 2 || first_stage == steps, op,
            "train.clip = 1 trains a tokenizer alone: the dynamics stage needs clips of 2 or more frames (set "
            "baseline.tokenizer_steps = train.steps = "
                << steps << " for single images, or train.clip >= 2)");
  if (lead)
    std::cerr << "gcq train: " << world->label() << ", " << parameter_count(*tokenizer) << " tokenizer"
            << (reused ? " (from " + rc.baseline.tokenizer + ")" : std::string()) << " + "
            << parameter_count(two->dynamics()) << " dynamics parameters; " << first_stage << " tokenizer steps, then "
            << steps - first_stage << " dynamics steps of " << B << " clips x " << T << " frames"
            << (step > 0 ? ", resuming at step " + std::to_string(step) : std::string())
              << (dist::active() ? ", data-parallel over " + std::to_string(dist::world()) + " ranks (" +
                                       std::to_string(G) + " clips a step)"
                                 : std::string())
              << "\n";
  TrainSummary summary;
  summary.psnr = std::nan("");
  ProgressBar bar(steps, step);
  std::vector<torch::Tensor> window_codes;
  const auto t0 = std::chrono::steady_clock::now();
  const double before = step > 0 ? seconds_before(log) : 0.0;
  RunState state{run_dir, step > 0 ? step : -1, steps};
  StopListening listening;
  while (step < steps) {
    const bool tokenizing = step < first_stage;
    TrainOptions stage = tr;
    stage.steps = tokenizing ? first_stage : steps - first_stage;
    const double lr = lr_at(stage, tokenizing ? step : step - first_stage);
    static_cast<torch::optim::AdamOptions&>(opt.param_groups()[0].options()).lr(tokenizing ? lr : 0.0);
    static_cast<torch::optim::AdamOptions&>(opt.param_groups()[1].options()).lr(tokenizing ? 0.0 : lr);
    // Data-parallel, every rank draws the whole batch (the random stream of one process with
    // batch G) and trains on its rows [rank B, rank B + B), as the GCQ trainer does.
    auto ep = torch::randint(E, {G}, torch::kInt64).narrow(0, share, B);
    auto start = torch::randint(L - T + 1, {G}, torch::kInt64).narrow(0, share, B);
    auto t_idx = start.unsqueeze(1) + torch::arange(T, torch::kInt64).unsqueeze(0);
    auto x = to_chw(data.frames.index({ep.unsqueeze(1), t_idx}).to(device));                 // (B, T, 3, H, W)
    auto a = actions.index({ep.unsqueeze(1), t_idx.narrow(1, 0, T - 1)}).to(device);           // (B, T-1)
    torch::Tensor loss, frames;
    std::optional<Bf16Autocast> cast(std::in_place, bf16);  // the forward pass and the loss, not the backward
    if (tokenizing) {
      tokenizer->train();
      const auto out = tokenizer->forward(x);
      // The reconstruction weighted as GCQ's is (train.change_weight, train.rare_weight), so
      // that both draw the small objects with the same emphasis.
      loss = tokenizer->loss(out, x, tr.beta, reconstruction_weights(x, tr.change_weight, tr.rare_weight));
      frames = out.frames.detach();
      window_codes.push_back(out.quant.indices.detach().cpu());
    } else {
      tokenizer->eval();
      two->dynamics().train();
      loss = two->dynamics_loss(tokenizer->encode_indices(x), a);
    }
    cast.reset();
    const auto agreed = agree_on_step(loss, step + 1, state, tr);  // the loss over the ranks' shares
    opt.zero_grad();
    loss.backward();
    dist::average_gradients(world->module().parameters());
    check_gradient(torch::nn::utils::clip_grad_norm_(world->module().parameters(), tr.grad_clip), step + 1, state);
    opt.step();
    ++step;
    if (step % tr.log_every == 0 || step == steps || step == first_stage) {
      const double secs = before + std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      summary.loss = agreed.loss;
      Json line = {{"step", step}, {"stage", tokenizing ? "tokenizer" : "dynamics"}, {"loss", summary.loss},
                   {"lr", lr}, {"seconds", secs}};
      if (tokenizing) {
        auto p = psnr(frames.flatten(0, 1), x.flatten(0, 1)).mean().to(torch::kFloat64).reshape({1});
        dist::all_reduce_sum({p});
        summary.psnr = p.item<double>() / dist::world();  // code usage below is the lead's share
        const auto counts = torch::bincount(torch::cat(window_codes).flatten(), {}, tokenizer->quantizer().codebook_size());
        const auto usage = usage_stats(counts);
        window_codes.clear();
        line["psnr"] = summary.psnr;
        line["codes_used"] = usage.used;
        line["code_perplexity"] = usage.perplexity;
        line["dead_codes"] = usage.dead;
      }
      if (lead) {
        log.append(line);
        char stats[128];
        std::snprintf(stats, sizeof stats, "%s loss %.4f", tokenizing ? "tokenizer" : "dynamics", summary.loss);
        bar.update(step, stats, static_cast<double>(G));
      }
    }
    const int signal = agreed.stop_after_update();
    const bool stop = (stop_at > 0 && step >= stop_at) || signal;
    if (step % tr.checkpoint_every == 0 || step == steps || step == first_stage || stop) {
      if (lead) {
        save_checkpoint(run_dir + "/checkpoint.pt", world->module(), &opt, {step, rc.json, {}});
        if (tokenizing) write_samples(run_dir + "/samples.png", x, frames);
      }
      state.saved = step;
    }
    stop_if_signalled(state, signal);
    if (stop) break;
  }
  return ended(summary, step, t0, bar, lead);
}

TrainSummary train_world_model(const Json& cfg, const std::string& run_dir, bool resume, int64_t stop_at) {
  return train_world_model(run_config(cfg), run_dir, resume, stop_at);
}

TrainSummary train_world_model(const RunConfig& rc, const std::string& run_dir, bool resume, int64_t stop_at) {
  const char* op = "gcq train";
  torch::AutoGradMode enable_grad(true);  // whatever guard the caller holds
  const TrainOptions& tr = rc.train;
  make_dirs(run_dir);
  // One trainer a folder, until this returns or the process ends; data-parallel, the lead
  // rank (0) holds it and alone writes the folder.
  const bool lead = dist::rank() == 0;
  std::unique_ptr<RunLock> lock;
  if (lead) {
    lock = std::make_unique<RunLock>(run_dir, op);
    remove_stale_temporaries(run_dir, {"checkpoint.pt", "metrics.jsonl", "config.json", "samples.png"});
  }
  const std::string ckpt = run_dir + "/checkpoint.pt";
  GCQ_CHECK(resume || !file_exists(ckpt), op,
            run_dir << " already holds a checkpoint: pass --resume to continue it, or choose another --run folder");
  torch::manual_seed(tr.seed);
  if (rc.model.kind == "lapo") return train_lapo(rc, run_dir, resume, stop_at);
  if (rc.model.kind != "gcq") return train_two_stage(rc, run_dir, resume, stop_at);
  auto model = build_world_model(rc);
  const auto device = compute_device();
  const bool bf16 = bf16_training(tr, op);
  model->to(device);  // before the optimizer takes the parameters
  // With its own move-validity head (validity.joint), the model trains it beside itself:
  // a second parameter group at validity.lr, outside the schedule and the gradient clip.
  ValidityHead head = model->owns_validity() ? model->validity() : nullptr;
  std::vector<torch::Tensor> main_params;
  for (const auto& p : model->named_parameters())
    if (!head || p.key().rfind("validity.", 0) != 0) main_params.push_back(p.value());
  FusedAdam opt(main_params, torch::optim::AdamOptions(tr.lr));
  if (head)
    opt.add_param_group(torch::optim::OptimizerParamGroup(
        head->parameters(), std::make_unique<torch::optim::AdamOptions>(rc.validity.lr)));
  MetricsLog log(run_dir + "/metrics.jsonl");
  int64_t step = 0;
  if (open_run(rc, run_dir, resume, *model, opt, log, &step)) return finished_run(step);

  const auto dataset = make_dataset(rc);
  const auto data = dataset->training();
  const int64_t num_actions = static_cast<int64_t>(dataset->action_names().size());
  const int64_t steps = tr.steps, B = tr.batch, T = tr.clip;
  const int64_t E = data.episodes(), L = data.steps();
  GCQ_CHECK(T >= 1 && T <= L, op, "train.clip = " << T << " must be in [1, data.steps = " << L << "]");
  GCQ_CHECK(T >= 2 || !head, op, "validity.joint needs clips of 2 or more frames (train.clip)");
  const int64_t span = std::max(T, tr.clip_span);
  GCQ_CHECK(span <= L, op, "train.clip_span = " << span << " must be at most data.steps = " << L);
  GCQ_CHECK(span == T || rc.model.action_scale == "fixed", op,
            "train.clip_span > train.clip needs the fixed action scale (model.action_scale = learnable shifts by actions)");
  GCQ_CHECK(!head || data.intended.defined(), op,
            "validity.joint: the head learns from intended against effective actions, and the training episodes have "
            "no intended actions (a dataset folder written without intended.npy)");
  GCQ_CHECK(!head || span == T, op, "validity.joint needs consecutive clips (train.clip_span 0)");
  // Unknown actions (data.actions none): every clip's actions are inferred from its frames.
  const bool infer = rc.data.actions == "none";
  GCQ_CHECK(!infer || !head, op,
            "data.actions none with validity.joint: the head learns from intended against effective actions, and "
            "training without actions has neither");
  GCQ_CHECK(!infer || tr.action_noise == 0, op, "data.actions none with train.action_noise > 0: there are no labels to corrupt");
  GCQ_CHECK(!infer || span == T, op, "data.actions none needs consecutive clips (train.clip_span 0): actions are inferred step by step");
  GCQ_CHECK(!infer || rc.model.action_scale == "fixed", op,
            "data.actions none needs the fixed action scale (model.action_scale learnable moves by the given actions)");
  const int64_t stay = stay_action(model->quantizer().action_map().displacements());
  const double action_noise = tr.action_noise;
  const auto moving = torch::tensor(model->quantizer().action_map().moving_modules(), torch::kInt64);
  const bool prefix = tr.prefix;
  const int64_t log_every = tr.log_every, ckpt_every = tr.checkpoint_every;
  const int64_t G = dist::world() * B, share = dist::rank() * B;  // the whole batch; this rank's first row
  if (lead)
    std::cerr << "gcq train: " << parameter_count(*model->encoder()) << " encoder + " << parameter_count(*model->decoder())
            << " decoder parameters (" << rc.model.backbone << "), " << E
            << " episodes of " << L << " frames, " << steps << " steps of " << B << " clips x " << T << " frames"
            << (step > 0 ? ", resuming at step " + std::to_string(step) : std::string())
              << (dist::active() ? ", data-parallel over " + std::to_string(dist::world()) + " ranks (" +
                                       std::to_string(G) + " clips a step)"
                                 : std::string())
              << "\n";

  // Clips for the LatentNorm statistics saved with each checkpoint: fixed (no RNG drawn, so
  // a resumed run sees the same random stream), spread over the episodes.
  const int64_t calib_clips = std::min<int64_t>(E, 16 * G);
  const auto calib_ep = torch::linspace(0, E - 1, calib_clips).to(torch::kInt64);
  const auto calib = to_chw(data.frames.index_select(0, calib_ep).narrow(1, 0, T));

  model->train();
  TrainSummary summary;
  ProgressBar bar(steps, step);
  std::vector<torch::Tensor> window_codes;
  std::vector<std::pair<torch::Tensor, torch::Tensor>> window_actions;  // (true, inferred) since the last line
  const auto t0 = std::chrono::steady_clock::now();
  const double before = step > 0 ? seconds_before(log) : 0.0;
  RunState state{run_dir, step > 0 ? step : -1, steps};
  StopListening listening;
  while (step < steps) {
    const double lr = lr_at(tr, step);
    static_cast<torch::optim::AdamOptions&>(opt.param_groups()[0].options()).lr(lr);
    // A clip: T frames of one episode within a window of `span` frames, the first at the
    // window's start; consecutive when span == T, else the others drawn at random (sorted), so
    // the agent moves farther within a clip and the shifts sum the actions between frames.
    // Data-parallel, every rank draws the whole batch of G = ranks x B clips (the same random
    // stream as one process with batch G) and trains on its share, rows [rank B, rank B + B).
    auto ep = torch::randint(E, {G}, torch::kInt64);
    auto start = torch::randint(L - span + 1, {G}, torch::kInt64);
    auto offsets = torch::arange(T, torch::kInt64).unsqueeze(0).expand({G, T});
    if (span > T) {
      torch::Tensor later = std::get<0>(torch::rand({G, span - 1}).argsort(1, false).narrow(1, 0, T - 1).sort(1)) + 1;
      offsets = torch::cat({torch::zeros({G, 1}, torch::kInt64), later}, 1);  // (G, T), first 0
    }
    auto w_idx = start.unsqueeze(1) + torch::arange(span - 1, torch::kInt64).unsqueeze(0);  // (G, span-1)
    // Without actions (a folder without actions.npy, data.actions none) every step reads as the stay; unused.
    auto a = data.actions.defined() ? data.actions.index({ep.unsqueeze(1), w_idx}) : torch::full({G, span - 1}, stay, torch::kInt64);
    if (action_noise > 0) {
      // Label noise (rebuttal's experiment): a corrupted label is another action, uniformly.
      auto flip = torch::rand(a.sizes()) < action_noise;
      auto other = (a + torch::randint(1, num_actions, a.sizes(), torch::kInt64)).remainder(num_actions);
      a = torch::where(flip, other, a);
    }
    const int64_t context = prefix ? torch::randint(1, T + 1, {1}).item<int64_t>() : 0;
    ep = ep.narrow(0, share, B);
    offsets = offsets.narrow(0, share, B);
    w_idx = w_idx.narrow(0, share, B);
    a = a.narrow(0, share, B);
    auto t_idx = start.narrow(0, share, B).unsqueeze(1) + offsets;                       // (B, T)
    auto x = to_chw(data.frames.index({ep.unsqueeze(1), t_idx}).to(device));             // (B, T, 3, H, W)
    const auto effective = data.actions.defined() ? data.actions.index({ep.unsqueeze(1), w_idx}) : a;  // before label noise: what the head learns from
    WorldModelOutput out;
    std::optional<Bf16Autocast> cast(std::in_place, bf16);  // the forward pass and the loss, not the backward
    if (span > T) {
      auto shifts = model->quantizer().shifts(a);  // (B, span, M, 2)
      shifts = shifts.gather(1, offsets.view({B, T, 1, 1}).expand({B, T, shifts.size(2), 2}));
      out = model->forward_shifts(x, shifts, context);
    } else {
      if (infer)
        model->set_infer_centre(tr.infer_centre_steps > 0 ? std::max(0.0, 1.0 - static_cast<double>(step) / tr.infer_centre_steps) : 0.0);
      out = model->forward(x, infer ? torch::Tensor() : a, context);
    }
    if (infer && data.actions.defined()) window_actions.push_back({effective.cpu(), out.actions.cpu()});
    window_codes.push_back(out.quant.indices.detach().cpu());
    const auto terms = gcq_loss(model, x, out, tr, moving);
    auto loss = terms.loss;
    const auto &rec = terms.rec, &tie = terms.tie;
    ValidityStep judged;
    if (head) {
      judged = validity_step(model, out.latents.detach(), data.intended.index({ep.unsqueeze(1), w_idx}), effective, stay);
      loss = loss + judged.loss;
    }
    cast.reset();
    const auto agreed = agree_on_step(loss, step + 1, state, tr);
    opt.zero_grad();
    loss.backward();
    dist::average_gradients(model->parameters());
    check_gradient(torch::nn::utils::clip_grad_norm_(main_params, tr.grad_clip), step + 1, state);
    opt.step();
    ++step;
    if (step % log_every == 0 || step == steps) {
      torch::NoGradGuard ng;
      // Data-parallel, the logged figures are the means over the ranks' shares (the whole
      // batch's); code usage is the lead's share.
      auto figures = torch::stack({loss.detach(), rec.detach(), out.quant.commitment.detach(),
                                   psnr(out.frames.detach().flatten(0, 1), x.flatten(0, 1)).mean()})
                         .to(torch::kFloat64);
      dist::all_reduce_sum({figures});
      figures = figures / static_cast<double>(dist::world());
      const double p = figures[3].item<double>();
      summary.loss = figures[0].item<double>();
      summary.psnr = p;
      const double secs = before + std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      // Codebook usage over the window since the last line: distinct base codes per module.
      const auto usage = code_usage(torch::cat(window_codes), model->quantizer().codebook().size());
      window_codes.clear();
      Json line = {{"step", step}, {"loss", summary.loss}, {"rec", figures[1].item<double>()},
                   {"commitment", figures[2].item<double>()}, {"psnr", p}, {"lr", lr}, {"context", context},
                   {"codes_used", usage.used}, {"code_perplexity", usage.perplexity}, {"seconds", secs}};
      if (out.quant.codebook_loss.defined()) line["codebook_loss"] = out.quant.codebook_loss.item<double>();
      if (tie.defined()) line["frame_tie"] = tie.item<double>();
      if (!window_actions.empty()) {
        // How often the inferred actions are the true ones, up to the best relabelling.
        std::vector<torch::Tensor> truth, inferred;
        for (const auto& [t, i] : window_actions) truth.push_back(t), inferred.push_back(i);
        window_actions.clear();
        line["inferred_actions"] = best_relabelling(torch::cat(truth), torch::cat(inferred), num_actions).accuracy;
      }
      if (judged.loss.defined()) {
        line["validity_loss"] = judged.loss.item<double>();
        line["validity_accuracy"] = judged.accuracy;
      }
      if (model->action_scale().defined()) {
        auto sc = model->action_scale().detach();
        line["action_scale_moving"] = sc.narrow(0, rc.model.static_modules, rc.model.moving_modules).mean().item<double>();
      }
      if (lead) {
        log.append(line);
        char stats[128];
        std::snprintf(stats, sizeof stats, "loss %.4f psnr %.2f dB", summary.loss, p);
        bar.update(step, stats, static_cast<double>(G));
      }
    }
    const int signal = agreed.stop_after_update();
    const bool stop = (stop_at > 0 && step >= stop_at) || signal;
    if (step % ckpt_every == 0 || step == steps || stop) {
      model->calibrate(calib, std::max<int64_t>(G, 2));
      model->train();
      if (lead) {
        save_checkpoint(ckpt, *model, &opt, {step, rc.json, {}});
        write_samples(run_dir + "/samples.png", x, out.frames.detach());
      }
      state.saved = step;
    }
    stop_if_signalled(state, signal);
    if (stop) break;
  }
  return ended(summary, step, t0, bar, lead);
}

}  // namespace gcq
