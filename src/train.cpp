// Training, evaluation and prediction strips for the maze world model.
#include "gcq/train.h"

#include <chrono>
#include <cmath>
#include <iostream>

#include "gcq/checkpoint.h"
#include "gcq/common.h"
#include "gcq/io.h"
#include "gcq/metrics.h"

namespace gcq {

namespace {

// Maze actions 0..4 = stay, up, down, left, right; rows run along theta, columns along phi.
const char* kMazeMoves[kMazeActions] = {"stay", "-theta", "+theta", "-phi", "+phi"};
// What a checkpoint must agree on with the config that loads it.
const std::vector<std::string> kModelKeys = {"cann", "codebook", "model", "data.cells", "data.image", "quantizer"};

int64_t geti(const Json& cfg, const std::string& key) { return config_at(cfg, key).get<int64_t>(); }
double getd(const Json& cfg, const std::string& key) { return config_at(cfg, key).get<double>(); }

// Up to 4 clips of the last training batch: ground truth row, then reconstruction row.
void write_samples(const std::string& path, const torch::Tensor& x, const torch::Tensor& y) {
  const int64_t clips = std::min<int64_t>(4, x.size(0)), T = x.size(1);
  const int64_t scale = std::max<int64_t>(1, 64 / x.size(-1));
  std::vector<torch::Tensor> tiles;
  for (int64_t b = 0; b < clips; ++b)
    for (const auto* src : {&x, &y})
      for (int64_t t = 0; t < T; ++t) tiles.push_back(upscale(to_hwc((*src)[b][t]), scale));
  save_png(path, tile(tiles, T, 2));
}

double lr_at(const Json& cfg, int64_t step) {
  const double lr = getd(cfg, "train.lr"), floor = lr * getd(cfg, "train.min_lr_ratio");
  const int64_t warm = geti(cfg, "train.warmup"), total = geti(cfg, "train.steps");
  if (step < warm) return lr * static_cast<double>(step + 1) / static_cast<double>(warm);
  const double p = total > warm ? static_cast<double>(step - warm) / static_cast<double>(total - warm) : 1.0;
  return floor + 0.5 * (lr - floor) * (1 + std::cos(M_PI * std::min(1.0, p)));
}

}  // namespace

// (..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]
torch::Tensor to_chw(const torch::Tensor& u8) {
  const int64_t n = u8.dim();
  std::vector<int64_t> perm;
  for (int64_t i = 0; i < n - 3; ++i) perm.push_back(i);
  perm.insert(perm.end(), {n - 1, n - 3, n - 2});
  return u8.permute(perm).to(torch::kFloat32).div(255.0).contiguous();
}
// (..., 3, H, W) -> (..., H, W, 3)
torch::Tensor to_hwc(const torch::Tensor& f) {
  const int64_t n = f.dim();
  std::vector<int64_t> perm;
  for (int64_t i = 0; i < n - 3; ++i) perm.push_back(i);
  perm.insert(perm.end(), {n - 2, n - 1, n - 3});
  return f.permute(perm).contiguous();
}

ActionMap maze_action_map(const Json& cfg) {
  Json table = Json::array();
  for (const char* m : kMazeMoves) table.push_back({m});
  const int64_t S = geti(cfg, "model.static_modules"), Mv = geti(cfg, "model.moving_modules");
  return action_map_from_json({{"groups", 1}, {"static", S}, {"table", table}}, S + Mv);
}

BackboneConfig backbone_config(const Json& cfg) {
  BackboneConfig b;
  b.name = config_at(cfg, "model.backbone").get<std::string>();
  b.image = geti(cfg, "data.image");
  b.codes = geti(cfg, "model.static_modules") + geti(cfg, "model.moving_modules");
  b.code_dim = geti(cfg, "cann.n") * geti(cfg, "cann.n");
  b.width = geti(cfg, "model.width");
  b.depth = geti(cfg, "model.depth");
  b.heads = geti(cfg, "model.heads");
  b.patch = geti(cfg, "model.patch");
  b.mlp_ratio = geti(cfg, "model.mlp_ratio");
  b.base_channels = geti(cfg, "model.base_channels");
  b.stages = geti(cfg, "model.stages");
  return b;
}

GcqWorldModel build_world_model(const Json& cfg) {
  return GcqWorldModel(backbone_config(cfg), Codebook(codebook_config(cfg)), maze_action_map(cfg), quantizer_options(cfg),
                       WorldModelOptions{config_at(cfg, "model.latent_norm").get<bool>(),
                                         config_at(cfg, "model.spatial_init").get<bool>(),
                                         config_at(cfg, "model.codes").get<std::string>(),
                                         config_at(cfg, "model.action_scale").get<std::string>() == "learnable"});
}

MazeDatasetConfig train_data_config(const Json& cfg) {
  MazeDatasetConfig d;
  d.maze.cells = geti(cfg, "data.cells");
  d.maze.image = geti(cfg, "data.image");
  d.maze.loops = getd(cfg, "data.loops");
  d.mazes = geti(cfg, "data.mazes");
  d.seed_offset = kMazeTrainSeedBegin;
  d.episodes_per_maze = geti(cfg, "data.episodes_per_maze");
  d.steps = geti(cfg, "data.steps");
  d.stay_prob = getd(cfg, "data.stay_prob");
  d.momentum = getd(cfg, "data.momentum");
  d.seed = static_cast<uint64_t>(geti(cfg, "data.seed"));
  return d;
}

MazeDatasetConfig heldout_data_config(const Json& cfg, bool unseen_mazes, int64_t steps) {
  MazeDatasetConfig d = train_data_config(cfg);
  const int64_t E = geti(cfg, "eval.episodes");
  d.steps = steps > 0 ? steps : d.steps;
  d.seed = d.seed + 7919;  // other placements and walks than the training episodes
  if (unseen_mazes) {
    d.seed_offset = kMazeUnseenSeedBegin;
    d.mazes = E;
    d.episodes_per_maze = 1;
  } else {
    d.mazes = std::min(E, d.mazes);
    d.episodes_per_maze = (E + d.mazes - 1) / d.mazes;
  }
  return d;
}

MazeDataset training_dataset(const Json& cfg) {
  const auto dir = config_at(cfg, "data.dir").get<std::string>();
  if (dir.empty()) return generate_maze_dataset(train_data_config(cfg));
  auto data = load_maze_dataset(dir);  // errors name the file
  const auto want = train_data_config(cfg).maze;
  GCQ_CHECK(data.config.maze.cells == want.cells && data.config.maze.image == want.image, "gcq train",
            dir << ": the dataset has " << data.config.maze.cells << "x" << data.config.maze.cells << "-cell mazes at "
                << data.config.maze.image << " px, the config asks for data.cells = " << want.cells
                << " and data.image = " << want.image);
  return data;
}

TrainSummary train_world_model(const Json& cfg, const std::string& run_dir, bool resume, int64_t stop_at) {
  const char* op = "gcq train";
  make_dirs(run_dir);
  const std::string ckpt = run_dir + "/checkpoint.pt";
  GCQ_CHECK(resume || !file_exists(ckpt), op,
            run_dir << " already holds a checkpoint: pass --resume to continue it, or choose another --run folder");
  torch::manual_seed(geti(cfg, "train.seed"));
  auto model = build_world_model(cfg);
  torch::optim::Adam opt(model->parameters(), torch::optim::AdamOptions(getd(cfg, "train.lr")));
  MetricsLog log(run_dir + "/metrics.jsonl");
  int64_t step = 0;
  if (resume) {
    GCQ_CHECK(file_exists(ckpt), op, ckpt << ": no checkpoint to resume from (run without --resume to start)");
    auto diffs = config_differences(checkpoint_config(ckpt), cfg, {"cann", "codebook", "model", "data", "train", "quantizer"});
    if (!diffs.empty()) {
      std::string all;
      for (const auto& d : diffs) all += "\n  " + d;
      fail(op, ckpt + ": the checkpoint was written with another config (checkpoint vs now):" + all);
    }
    step = load_checkpoint(ckpt, *model, &opt).step;
    log.truncate_after(step);
  } else {
    save_json(run_dir + "/config.json", cfg);
    std::remove((run_dir + "/metrics.jsonl").c_str());
  }

  const auto data = training_dataset(cfg);
  const int64_t steps = geti(cfg, "train.steps"), B = geti(cfg, "train.batch"), T = geti(cfg, "train.clip");
  const int64_t E = data.episodes(), L = data.steps();
  GCQ_CHECK(T >= 2 && T <= L, op, "train.clip = " << T << " must be in [2, data.steps = " << L << "]");
  const double beta = getd(cfg, "train.beta"), change_weight = getd(cfg, "train.change_weight");
  const double gamma = getd(cfg, "train.gamma"), action_noise = getd(cfg, "train.action_noise");
  const bool prefix = config_at(cfg, "train.prefix").get<bool>();
  const int64_t log_every = geti(cfg, "train.log_every"), ckpt_every = geti(cfg, "train.checkpoint_every");
  std::cerr << "gcq train: " << parameter_count(*model->encoder()) << " encoder + " << parameter_count(*model->decoder())
            << " decoder parameters (" << config_at(cfg, "model.backbone").get<std::string>() << "), " << E
            << " episodes of " << L << " frames, " << steps << " steps of " << B << " clips x " << T << " frames"
            << (step > 0 ? ", resuming at step " + std::to_string(step) : std::string()) << "\n";

  // Clips for the LatentNorm statistics saved with each checkpoint: fixed (no RNG drawn, so
  // a resumed run sees the same random stream), spread over the episodes.
  const int64_t calib_clips = std::min<int64_t>(E, 16 * B);
  const auto calib_ep = torch::linspace(0, E - 1, calib_clips).to(torch::kInt64);
  const auto calib = to_chw(data.frames.index_select(0, calib_ep).narrow(1, 0, T));

  model->train();
  TrainSummary summary;
  ProgressBar bar(steps, step);
  std::vector<torch::Tensor> window_codes;
  const auto t0 = std::chrono::steady_clock::now();
  while (step < steps) {
    const double lr = lr_at(cfg, step);
    for (auto& g : opt.param_groups()) static_cast<torch::optim::AdamOptions&>(g.options()).lr(lr);
    auto ep = torch::randint(E, {B}, torch::kInt64);
    auto start = torch::randint(L - T + 1, {B}, torch::kInt64);
    auto t_idx = start.unsqueeze(1) + torch::arange(T, torch::kInt64).unsqueeze(0);  // (B, T)
    auto x = to_chw(data.frames.index({ep.unsqueeze(1), t_idx}));                    // (B, T, 3, H, W)
    auto a = data.actions.index({ep.unsqueeze(1), t_idx.narrow(1, 0, T - 1)});       // (B, T-1)
    if (action_noise > 0) {
      // Label noise (rebuttal's experiment): a corrupted label is another action, uniformly.
      auto flip = torch::rand(a.sizes()) < action_noise;
      auto other = (a + torch::randint(1, kMazeActions, a.sizes(), torch::kInt64)).remainder(kMazeActions);
      a = torch::where(flip, other, a);
    }
    const int64_t context = prefix ? torch::randint(1, T + 1, {1}).item<int64_t>() : 0;
    auto out = model->forward(x, a, context);
    window_codes.push_back(out.quant.indices.detach().cpu());
    // Weight pixels that change within the clip (the agent) so the decoder draws what moves.
    auto w = 1.0 + change_weight * (x - x.mean(1, true)).abs().mean(2, true);
    w = w / w.mean({1, 2, 3, 4}, true);
    auto rec = (w * (out.frames - x).pow(2)).mean();
    auto loss = rec + beta * out.quant.commitment;
    if (out.quant.codebook_loss.defined()) loss = loss + gamma * out.quant.codebook_loss;
    opt.zero_grad();
    loss.backward();
    torch::nn::utils::clip_grad_norm_(model->parameters(), getd(cfg, "train.grad_clip"));
    opt.step();
    ++step;
    if (step % log_every == 0 || step == steps) {
      torch::NoGradGuard ng;
      const double p = psnr(out.frames.detach().flatten(0, 1), x.flatten(0, 1)).mean().item<double>();
      summary.loss = loss.item<double>();
      summary.psnr = p;
      const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      // Codebook usage over the window since the last line: distinct base codes per module.
      const auto usage = code_usage(torch::cat(window_codes), model->quantizer().codebook().size());
      window_codes.clear();
      Json line = {{"step", step}, {"loss", summary.loss}, {"rec", rec.item<double>()},
                   {"commitment", out.quant.commitment.item<double>()}, {"psnr", p}, {"lr", lr}, {"context", context},
                   {"codes_used", usage.used}, {"code_perplexity", usage.perplexity}, {"seconds", secs}};
      if (out.quant.codebook_loss.defined()) line["codebook_loss"] = out.quant.codebook_loss.item<double>();
      if (model->action_scale().defined()) {
        auto sc = model->action_scale().detach();
        line["action_scale_moving"] = sc.narrow(0, geti(cfg, "model.static_modules"), geti(cfg, "model.moving_modules")).mean().item<double>();
      }
      log.append(line);
      char stats[128];
      std::snprintf(stats, sizeof stats, "loss %.4f psnr %.2f dB", summary.loss, p);
      bar.update(step, stats, static_cast<double>(B));
    }
    const bool stop = stop_at > 0 && step >= stop_at;
    if (step % ckpt_every == 0 || step == steps || stop) {
      model->calibrate(calib, std::max<int64_t>(B, 2));
      model->train();
      save_checkpoint(ckpt, *model, &opt, {step, cfg, {}});
      write_samples(run_dir + "/samples.png", x, out.frames.detach());
    }
    if (stop) break;
  }
  bar.finish();
  summary.step = step;
  summary.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return summary;
}

GcqWorldModel load_world_model(const std::string& run_dir, Json* cfg_out) {
  const std::string ckpt = run_dir + "/checkpoint.pt";
  GCQ_CHECK(file_exists(ckpt), "gcq::load_world_model", ckpt << ": no checkpoint (train with: gcq train --run " << run_dir << ")");
  Json cfg = schema().defaults();
  schema().merge(cfg, checkpoint_config(ckpt), ckpt);
  auto model = build_world_model(cfg);
  load_checkpoint(ckpt, *model, nullptr);
  model->eval();
  if (cfg_out) *cfg_out = cfg;
  return model;
}

Json evaluate_world_model(const std::string& run_dir, const std::string& out_dir, const Json& overrides) {
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  schema().merge(cfg, overrides, "command line");
  torch::NoGradGuard no_grad;
  const int64_t L = geti(cfg, "eval.context"), H = geti(cfg, "eval.horizon"), batch = geti(cfg, "eval.batch");
  GCQ_CHECK(L >= 1 && H >= 1, "gcq eval", "eval.context and eval.horizon must be >= 1");
  make_dirs(out_dir);
  Json metrics = {{"psnr", "dB, mean over images of the per-image PSNR, data range 1"},
                  {"ssim", "Gaussian 11x11, sigma 1.5, K1 0.01, K2 0.03"},
                  {"context", L},
                  {"horizon", H},
                  {"run", run_dir}};
  const auto geom = maze_geometry(train_data_config(cfg).maze);
  PlotSpec psnr_plot{"Prediction PSNR against horizon", "prediction step", "PSNR (dB)", {}};
  PlotSpec agent_plot{"Agent in the right cell against horizon", "prediction step", "fraction of frames", {}};
  for (bool unseen : {false, true}) {
    const auto data = generate_maze_dataset(heldout_data_config(cfg, unseen, L + H));
    const int64_t E = std::min<int64_t>(data.episodes(), geti(cfg, "eval.episodes"));
    std::vector<double> p_h(H, 0), s_h(H, 0), a_h(H, 0), w_h(H, 0);
    double psnr_r = 0, ssim_r = 0, agent_r = 0;
    std::vector<torch::Tensor> used;
    for (int64_t e0 = 0; e0 < E; e0 += batch) {
      const int64_t b = std::min(batch, E - e0);
      auto frames = to_chw(data.frames.narrow(0, e0, b));  // (b, L+H, 3, h, w)
      auto actions = data.actions.narrow(0, e0, b);        // (b, L+H-1)
      auto pos = data.positions.narrow(0, e0, b);
      auto ctx = frames.narrow(1, 0, L);
      auto rec = model->forward(ctx, actions.narrow(1, 0, L - 1));
      used.push_back(rec.quant.indices);
      psnr_r += psnr(rec.frames.flatten(0, 1), ctx.flatten(0, 1)).sum().item<double>();
      ssim_r += ssim(rec.frames.flatten(0, 1), ctx.flatten(0, 1)).sum().item<double>();
      agent_r += agent_accuracy(to_hwc(rec.frames), pos.narrow(1, 0, L), geom) * b * L;
      auto pred = model->predict(ctx, actions.narrow(1, 0, L - 1), actions.narrow(1, L - 1, H));  // (b, H, 3, h, w)
      auto truth = frames.narrow(1, L, H);
      auto p = psnr(pred.flatten(0, 1), truth.flatten(0, 1)).view({b, H}).sum(0);
      auto s = ssim(pred.flatten(0, 1), truth.flatten(0, 1)).view({b, H}).sum(0);
      auto cells = locate_cells(to_hwc(pred), kMazeAgent, geom);               // (b, H, 2)
      auto hit = (cells == pos.narrow(1, L, H)).all(-1).to(torch::kFloat64).sum(0);  // (H,)
      for (int64_t h = 0; h < H; ++h) {
        p_h[h] += p[h].item<double>();
        s_h[h] += s[h].item<double>();
        a_h[h] += hit[h].item<double>();
        w_h[h] += wall_pixel_error(to_hwc(pred.select(1, h)), to_hwc(truth.select(1, h)), geom) * b;
      }
    }
    for (int64_t h = 0; h < H; ++h) p_h[h] /= E, s_h[h] /= E, a_h[h] /= E, w_h[h] /= E;
    const auto usage = code_usage(torch::cat(used), model->quantizer().codebook().size());
    auto at = [&](const std::vector<double>& v, int64_t h) { return h <= H ? v[h - 1] : std::nan(""); };
    Json set = {{"episodes", E},
                {"mazes", unseen ? "unseen" : "training mazes, held-out episodes"},
                {"psnr_r", psnr_r / (E * L)},
                {"ssim_r", ssim_r / (E * L)},
                {"agent_accuracy_r", agent_r / (E * L)},
                {"psnr_p", p_h},
                {"ssim_p", s_h},
                {"agent_accuracy_p", a_h},
                {"wall_error_p", w_h},
                {"codes_used", usage.used},
                {"code_perplexity", usage.perplexity}};
    for (int64_t h : {1, 32, 128})
      if (h <= H) {
        set["at_" + std::to_string(h)] = {{"psnr_p", at(p_h, h)}, {"ssim_p", at(s_h, h)}, {"agent_accuracy_p", at(a_h, h)}};
      }
    const std::string name = unseen ? "unseen_mazes" : "heldout_episodes";
    metrics[name] = set;
    std::vector<double> xs(H);
    for (int64_t h = 0; h < H; ++h) xs[h] = static_cast<double>(h + 1);
    psnr_plot.series.push_back({name, xs, p_h});
    agent_plot.series.push_back({name, xs, a_h});
  }
  save_json(out_dir + "/metrics.json", metrics);
  plot_lines(out_dir + "/psnr_horizon.png", psnr_plot);
  plot_lines(out_dir + "/agent_horizon.png", agent_plot);
  return metrics;
}

std::string predict_strips(const std::string& run_dir, const std::string& out_dir, int64_t episodes, int64_t context,
                           int64_t horizon, bool unseen) {
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  torch::NoGradGuard no_grad;
  GCQ_CHECK(context >= 1 && horizon >= 1 && episodes >= 1, "gcq predict", "--context, --horizon and --episodes must be >= 1");
  auto dcfg = heldout_data_config(cfg, unseen, context + horizon);
  dcfg.mazes = unseen ? episodes : std::min<int64_t>(episodes, dcfg.mazes);
  dcfg.episodes_per_maze = unseen ? 1 : (episodes + dcfg.mazes - 1) / dcfg.mazes;
  const auto data = generate_maze_dataset(dcfg);
  make_dirs(out_dir);
  auto frames = to_chw(data.frames.narrow(0, 0, episodes));
  auto actions = data.actions.narrow(0, 0, episodes);
  auto pred = model->predict(frames.narrow(1, 0, context), actions.narrow(1, 0, context - 1), actions.narrow(1, context - 1, horizon));
  auto rec = model->forward(frames.narrow(1, 0, context), actions.narrow(1, 0, context - 1)).frames;
  const int64_t shown = std::min<int64_t>(horizon, 16), scale = std::max<int64_t>(1, 64 / frames.size(-1));
  std::vector<torch::Tensor> tiles;
  for (int64_t e = 0; e < episodes; ++e) {
    // Row 1: context (decoded) then predicted frames; row 2: ground truth.
    for (int64_t t = 0; t < context; ++t) tiles.push_back(upscale(to_hwc(rec[e][t]), scale));
    for (int64_t h = 0; h < shown; ++h) tiles.push_back(upscale(to_hwc(pred[e][h]), scale));
    for (int64_t t = 0; t < context + shown; ++t) tiles.push_back(upscale(to_hwc(frames[e][t]), scale));
  }
  const std::string path = out_dir + (unseen ? "/predict_unseen.png" : "/predict_heldout.png");
  save_png(path, tile(tiles, context + shown, 2));
  return "wrote " + path + ": per episode, top row = decoded context (" + std::to_string(context) +
         " frames) then predictions, bottom row = ground truth";
}

}  // namespace gcq
