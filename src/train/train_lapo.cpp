// Training the LAPO-style baseline (models/lapo.h) through the same run folders, checkpoints,
// resume and metrics as GCQ: each step draws clips, and every consecutive pair of frames is a
// sample (frame t+1 drawn from frame t and the latent action of the pair).
#include <chrono>
#include <iostream>
#include <optional>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/lapo.h"
#include "gcq/nets/linear.h"
#include "gcq/train/adam.h"
#include "trainer.h"

namespace gcq::detail {

TrainSummary train_lapo(const RunConfig& rc, const std::string& run_dir, bool resume, int64_t stop_at) {
  const char* op = "gcq train";
  const TrainOptions& tr = rc.train;
  GCQ_CHECK(rc.data.actions == "none", op,
            "model.kind lapo learns its actions from the frames: train it with --data.actions none (the episodes' "
            "actions then only score it)");
  auto world = make_world_model(rc);
  auto* lapo = dynamic_cast<LapoWorld*>(world.get());
  GCQ_CHECK(lapo, op, "model.kind '" << rc.model.kind << "' is not the LAPO-style model");
  auto net = lapo->net();
  const auto device = compute_device();
  const bool bf16 = bf16_training(tr, op);
  net->to(device);
  FusedAdam opt(net->parameters(), torch::optim::AdamOptions(tr.lr));
  MetricsLog log(run_dir + "/metrics.jsonl");
  int64_t step = 0;
  if (open_run(rc, run_dir, resume, *net, opt, log, &step)) return finished_run(step);
  const auto dataset = make_dataset(rc);
  const auto data = dataset->training();
  const int64_t steps = tr.steps, B = tr.batch, T = tr.clip, E = data.episodes(), L = data.steps();
  GCQ_CHECK(T >= 2 && T <= L, op,
            "train.clip = " << T << " must be in [2, data.steps = " << L << "]: model.kind lapo learns from pairs of frames");
  GCQ_CHECK(tr.clip_span == 0 || tr.clip_span == T, op, "model.kind lapo trains on consecutive clips (train.clip_span 0)");
  const auto A = static_cast<int64_t>(dataset->action_names().size());
  const bool lead = dist::rank() == 0;
  const int64_t G = dist::world() * B, share = dist::rank() * B;
  if (lead)
    std::cerr << "gcq train: " << world->label() << ", " << parameter_count(*net) << " parameters, " << A
              << " latent actions; " << E << " episodes of " << L << " frames, " << steps << " steps of " << B << " clips x "
              << T << " frames" << (step > 0 ? ", resuming at step " + std::to_string(step) : std::string()) << "\n";
  TrainSummary summary;
  ProgressBar bar(steps, step);
  std::vector<torch::Tensor> truth, inferred;  // since the last line: true and inferred actions
  const auto t0 = std::chrono::steady_clock::now();
  const double before = step > 0 ? seconds_before(log) : 0.0;
  RunState state{run_dir, step > 0 ? step : -1, steps};
  StopListening listening;
  net->train();
  while (step < steps) {
    const double lr = lr_at(tr, step);
    static_cast<torch::optim::AdamOptions&>(opt.param_groups()[0].options()).lr(lr);
    auto ep = torch::randint(E, {G}, torch::kInt64).narrow(0, share, B);
    auto start = torch::randint(L - T + 1, {G}, torch::kInt64).narrow(0, share, B);
    auto t_idx = start.unsqueeze(1) + torch::arange(T, torch::kInt64).unsqueeze(0);
    auto x = to_chw(data.frames.index({ep.unsqueeze(1), t_idx}).to(device));  // (B, T, 3, H, W)
    std::optional<Bf16Autocast> cast(std::in_place, bf16);
    const auto next = x.narrow(1, 1, T - 1).flatten(0, 1);
    const auto out = net->forward(x);
    const auto w = reconstruction_weights(x, tr.change_weight, tr.rare_weight).narrow(1, 1, T - 1).flatten(0, 1);
    const auto rec = (w * (out.next - next).pow(2)).mean();
    auto loss = rec + tr.beta * out.commitment;
    cast.reset();
    if (data.actions.defined()) {
      truth.push_back(data.actions.index({ep.unsqueeze(1), t_idx.narrow(1, 0, T - 1)}).flatten());
      inferred.push_back(out.codes.detach().cpu());
    }
    const auto agreed = agree_on_step(loss, step + 1, state, tr);
    opt.zero_grad();
    loss.backward();
    dist::average_gradients(net->parameters());
    check_gradient(torch::nn::utils::clip_grad_norm_(net->parameters(), tr.grad_clip), step + 1, state);
    opt.step();
    ++step;
    if (step % tr.log_every == 0 || step == steps) {
      torch::NoGradGuard ng;
      summary.loss = agreed.loss;
      summary.psnr = psnr(out.next.detach().clamp(0, 1), next).mean().item<double>();
      const double secs = before + std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      Json line = {{"step", step}, {"loss", summary.loss}, {"rec", rec.item<double>()},
                   {"commitment", out.commitment.item<double>()}, {"psnr", summary.psnr}, {"lr", lr}, {"seconds", secs}};
      if (!truth.empty()) {
        line["inferred_actions"] = best_relabelling(torch::cat(truth), torch::cat(inferred), A).accuracy;
        line["codes_used"] = std::get<0>(torch::_unique(torch::cat(inferred))).numel();
        truth.clear(), inferred.clear();
      }
      if (lead) {
        log.append(line);
        char stats[128];
        std::snprintf(stats, sizeof stats, "loss %.4f psnr %.2f dB (next frame)", summary.loss, summary.psnr);
        bar.update(step, stats, static_cast<double>(G));
      }
    }
    const int signal = agreed.stop_after_update();
    const bool stop = (stop_at > 0 && step >= stop_at) || signal;
    if (step % tr.checkpoint_every == 0 || step == steps || stop) {
      if (lead) {
        save_checkpoint(run_dir + "/checkpoint.pt", *net, &opt, {step, rc.json, {}});
        const auto drawn = torch::cat({x.narrow(1, 0, 1), out.next.detach().clamp(0, 1).view({B, T - 1, 3, x.size(3), x.size(4)})}, 1);
        write_samples(run_dir + "/samples.png", x, drawn);
      }
      state.saved = step;
    }
    stop_if_signalled(state, signal);
    if (stop) break;
  }
  return ended(summary, step, t0, bar, lead);
}

}  // namespace gcq::detail
