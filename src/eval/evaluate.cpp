// Evaluating a world model: prediction per horizon step against the repeat-last-
// frame baseline, object-level and map metrics, feature distances, the report, and
// prediction strips. Everything reads a trained run folder; nothing here trains the model.
#include "gcq/eval/evaluate.h"

#include <cmath>
#include <iostream>
#include <numeric>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/dataset.h"
#include "gcq/eval/inferred_actions.h"
#include "gcq/eval/map_metrics.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/two_stage.h"
#include "gcq/models/world_model.h"
#include "eval_report.h"

namespace gcq {

using detail::training_plots;
using detail::write_eval_plots;
using detail::write_eval_report;

namespace {

// The dataset as the model speaks of it: for a model trained without actions (data.actions
// none), the actions it infers are scored (into *inferred) and the episodes' actions are given
// through the best relabelling of its ids, so that prediction runs from the true actions.
std::unique_ptr<Dataset> dataset_for(WorldModel& model, const RunConfig& rc, Json* inferred) {
  auto dataset = make_dataset(rc);
  if (rc.data.actions != "none" || dataset->is_static()) return dataset;
  if (!dataset->heldout(false, 2, 1).actions.defined()) {
    // Episodes without actions (a folder without actions.npy): the future's actions are those
    // the model infers from the true frames, so prediction measures its own consistency.
    if (inferred)
      *inferred = {{"note", "the episodes have no actions: every figure predicts from the actions the model infers from "
                            "the true frames"}};
    return inferring_dataset(std::move(dataset), model, rc.train.clip, rc.eval.batch);
  }
  const auto scored = score_inferred_actions(model, *dataset, rc.train.clip, rc.eval.context + rc.eval.horizon,
                                             rc.eval.episodes, rc.eval.batch);
  if (inferred) *inferred = scored.to_json(dataset->action_names());
  return relabelled_dataset(std::move(dataset), scored.relabelling.map);
}

}  // namespace

std::string default_featnet_path() {
  std::string dir;
  if (const char* c = std::getenv("GCQ_CACHE"); c && *c) {
    dir = c;
  } else if (const char* x = std::getenv("XDG_CACHE_HOME"); x && *x) {
    dir = std::string(x) + "/gcq";
  } else if (const char* h = std::getenv("HOME"); h && *h) {
    dir = std::string(h) + "/.cache/gcq";
  } else {
    dir = ".gcq-cache";
  }
  return dir + "/" + kGcqNetName + ".pt";
}

std::vector<std::unique_ptr<FeatureExtractor>> eval_feature_extractors(const EvalOptions& eval) {
  std::vector<std::unique_ptr<FeatureExtractor>> out;
  std::string featnet = eval.featnet;
  if (featnet.empty()) {
    featnet = default_featnet_path();
    if (!file_exists(featnet)) {
      std::cerr << "gcq eval: training the FD-gcqnet feature network once into " << featnet
                << " (Fashion-MNIST, a few minutes; set eval.featnet to use another file)\n";
      make_dirs(featnet.substr(0, featnet.find_last_of('/')));
      const auto rep = train_gcqnet(featnet, GcqNetTrainOptions{});
      std::cerr << "gcq eval: " << kGcqNetName << " test accuracy " << fmt(100 * rep.test_accuracy, 1) << "%, checksum " << rep.checksum
                << "\n";
    }
  }
  out.push_back(load_gcqnet(featnet));
  const auto& inception = eval.inception;
  if (!inception.empty()) out.push_back(load_inception(inception));
  return out;
}

namespace {

// Frechet distances (and KID) of predicted frames at the given horizons against the true
// frames, from eval.fd_episodes episodes, with the real-vs-real floor: the same distance
// between the true frames and as many true frames of other episodes (same distribution).
Json fd_metrics(WorldModel& model, const RunConfig& rc, const Dataset& dataset, bool unseen, const std::vector<int64_t>& horizons,
                const std::vector<std::unique_ptr<FeatureExtractor>>& nets) {
  const int64_t L = rc.eval.context, batch = rc.eval.batch, E = rc.eval.fd_episodes;
  const int64_t H = *std::max_element(horizons.begin(), horizons.end());
  const auto data = dataset.heldout(unseen, L + H, E);
  const auto other = dataset.heldout(unseen, L + H, E, /*draw=*/1);  // other episodes of the same distribution
  const int64_t n = std::min({E, data.episodes(), other.episodes()});
  const int64_t K = static_cast<int64_t>(horizons.size());
  std::vector<std::vector<torch::Tensor>> pred(K), truth(K), real(K);
  std::vector<torch::Tensor> last;  // the last context frame: the repeat-last-frame baseline
  std::vector<torch::Tensor> rec0, truth0, real0;
  for (int64_t e0 = 0; e0 < n; e0 += batch) {
    const int64_t b = std::min(batch, n - e0);
    auto frames = to_chw(data.frames.narrow(0, e0, b));
    auto actions = data.actions.narrow(0, e0, b);
    auto others = to_chw(other.frames.narrow(0, e0, b));
    auto ctx = frames.narrow(1, 0, L);
    rec0.push_back(model.reconstruct(ctx, actions.narrow(1, 0, L - 1)).select(1, 0));
    truth0.push_back(frames.select(1, 0));
    real0.push_back(others.select(1, 0));
    last.push_back(frames.select(1, L - 1));
    auto p = model.predict(ctx, actions.narrow(1, 0, L - 1), actions.narrow(1, L - 1, H));
    for (int64_t k = 0; k < K; ++k) {
      const int64_t h = horizons[k];
      pred[k].push_back(p.select(1, h - 1));
      truth[k].push_back(frames.select(1, L + h - 1));
      real[k].push_back(others.select(1, L + h - 1));
    }
  }
  Json out = Json::object();
  for (const auto& net : nets) {
    auto feats = [&](const std::vector<torch::Tensor>& xs) { return net->features(torch::cat(xs)); };
    Json m = {{"features", net->name()}, {"label", net->fd_label()}, {"samples", n}, {"horizons", horizons}};
    std::vector<double> fd_p, floor_p, kid_p, kid_p_std, fd_repeat, kid_repeat;
    const auto f_last = feats(last);
    const auto s_last = feature_stats(f_last);
    for (int64_t k = 0; k < K; ++k) {
      const auto ft = feats(truth[k]), fp = feats(pred[k]);
      const auto st = feature_stats(ft);
      fd_p.push_back(frechet_distance(feature_stats(fp), st));
      floor_p.push_back(frechet_distance(feature_stats(feats(real[k])), st));
      const auto kid = kernel_inception_distance(fp, ft, 20, std::max<int64_t>(2, n / 2), 0);
      kid_p.push_back(kid.mean);
      kid_p_std.push_back(kid.std);
      fd_repeat.push_back(frechet_distance(s_last, st));
      kid_repeat.push_back(kernel_inception_distance(f_last, ft, 20, std::max<int64_t>(2, n / 2), 0).mean);
    }
    auto ft0 = feats(truth0);
    m["fd_p"] = fd_p;
    m["floor_p"] = floor_p;
    m["kid_p"] = kid_p;
    m["kid_p_std"] = kid_p_std;
    m["fd_repeat_last"] = fd_repeat;
    m["kid_repeat_last"] = kid_repeat;
    m["fd_r"] = frechet_distance(feats(rec0), ft0);
    m["floor_r"] = frechet_distance(feats(real0), ft0);
    // The other end of the scale: uniform noise images against the true frames.
    torch::manual_seed(0);
    m["noise"] = frechet_distance(net->features(torch::rand_like(torch::cat(truth0))), ft0);
    out[net->name()] = m;
  }
  return out;
}

}  // namespace

namespace {

double mean_of(const Json& v) {
  double s = 0;
  for (const auto& x : v) s += x.get<double>();
  return v.empty() ? std::nan("") : s / static_cast<double>(v.size());
}

// Sums per horizon step of one predictor's scores (PSNR, SSIM, MSE and the dataset's frame
// metrics); means on output.
struct HorizonScores {
  HorizonScores(const Dataset& dataset, int64_t H) : dataset(dataset), psnr(H, 0), ssim(H, 0), mse(H, 0) {
    for (const auto& name : dataset.frame_metrics()) frame[name] = std::vector<double>(H, 0);
  }
  // pred, truth (b, H, 3, h, w) in [0, 1]; state (b, H, S), the dataset's truth of those frames
  void add(const torch::Tensor& pred, const torch::Tensor& truth, const torch::Tensor& state) {
    const int64_t b = pred.size(0), H = pred.size(1);
    auto p = gcq::psnr(pred.flatten(0, 1), truth.flatten(0, 1)).view({b, H}).sum(0);
    auto s = gcq::ssim(pred.flatten(0, 1), truth.flatten(0, 1)).view({b, H}).sum(0);
    auto e = (pred - truth).pow(2).to(torch::kFloat64).flatten(2).mean(2).sum(0);  // (H,)
    for (int64_t h = 0; h < H; ++h)
      psnr[h] += p[h].item<double>(), ssim[h] += s[h].item<double>(), mse[h] += e[h].item<double>();
    for (const auto& [name, v] : dataset.score(to_hwc(pred), to_hwc(truth), state)) {
      auto sum = v.sum(0);  // (H,)
      for (int64_t h = 0; h < H; ++h) frame.at(name)[h] += sum[h].item<double>();
    }
    episodes += b;
  }
  Json to_json() const {
    auto mean = [&](const std::vector<double>& v) {
      std::vector<double> out(v.size());
      for (size_t i = 0; i < v.size(); ++i) out[i] = v[i] / static_cast<double>(std::max<int64_t>(1, episodes));
      return out;
    };
    std::vector<double> pm = mean(mse);
    for (auto& v : pm) v = -10.0 * std::log10(std::max(v, 1e-10));
    Json out = {{"psnr_p", mean(psnr)}, {"psnr_of_mse_p", pm}, {"ssim_p", mean(ssim)}};
    for (const auto& [name, v] : frame) out[name + "_p"] = mean(v);
    return out;
  }
  const Dataset& dataset;
  std::vector<double> psnr, ssim, mse;
  std::map<std::string, std::vector<double>> frame;  // the dataset's metrics by name
  int64_t episodes = 0;
};

// Single-frame codes (B, T, M) of latents (B, T, M, D): each frame matched on its own.
torch::Tensor single_frame_codes(const GcqWorldModel& model, const torch::Tensor& latents) {
  const int64_t B = latents.size(0), T = latents.size(1), M = latents.size(2);
  const auto& q = model->quantizer();
  auto flat = latents.reshape({B * T, 1, M, latents.size(3)});
  auto zero = torch::zeros({B * T, 1, M, 2}, torch::kInt64);
  return match(q.codebook(), flat, zero, q.options().matcher).view({B, T, M});
}

// The GCQ codes' figures of one batch: the codes used, and the map (single-frame readings of
// every frame against the context match's trajectory, in context and beyond it).
struct CodeFigures {
  std::vector<torch::Tensor> used;
  MapEquivariance in_context, beyond;
  void add(GcqWorldModel& model, const torch::Tensor& frames, const torch::Tensor& actions, int64_t L) {
    const int64_t H = frames.size(1) - L;
    const auto& q = model->quantizer();
    const auto moving = q.action_map().moving_modules();
    auto shifts = q.shifts(actions);  // (b, L+H, M, 2)
    // The context's match, as reconstruction makes it (the context encoded on its own).
    auto base = match(q.codebook(), model->encode(frames.narrow(1, 0, L)), shifts.narrow(1, 0, L), q.options().matcher);
    used.push_back(base);  // (b, M)
    auto single = single_frame_codes(model, model->encode(frames));
    auto traj = trajectory_indices(q.codebook(), base, shifts);  // (b, L+H, M)
    in_context.add(map_equivariance(q.codebook(), single.narrow(1, 0, L), traj.narrow(1, 0, L), shifts.narrow(1, 0, L), moving));
    beyond.add(map_equivariance(q.codebook(), single.narrow(1, L - 1, H + 1), traj.narrow(1, L - 1, H + 1),
                                shifts.narrow(1, L - 1, H + 1), moving));
  }
  void write(const GcqWorldModel& model, Json& set) const {
    const auto usage = code_usage(torch::cat(used), model->quantizer().codebook().size());
    set["codes_used"] = usage.used;
    set["code_perplexity"] = usage.perplexity;
    Json eq = in_context.to_json();
    const Json eb = beyond.to_json();
    eq["clip_agreement_context"] = eq["clip_agreement"];
    eq["clip_agreement_prediction"] = eb["clip_agreement"];  // frames L .. L+H-1 (and the last context frame)
    eq["moves_exact"] = MapEquivariance::ratio(MapEquivariance::total(in_context.move_exact) + MapEquivariance::total(beyond.move_exact),
                                               MapEquivariance::total(in_context.moves) + MapEquivariance::total(beyond.moves));
    eq["moved_axes_exact"] =
        MapEquivariance::ratio(MapEquivariance::total(in_context.axis_exact) + MapEquivariance::total(beyond.axis_exact),
                               MapEquivariance::total(in_context.moves) + MapEquivariance::total(beyond.moves));
    eq["stays_exact"] = MapEquivariance::ratio(MapEquivariance::total(in_context.stay_exact) + MapEquivariance::total(beyond.stay_exact),
                                               MapEquivariance::total(in_context.stays) + MapEquivariance::total(beyond.stays));
    eq["modules"] = model->quantizer().action_map().moving_modules();
    eq["per_module_prediction"] = eb["per_module"];
    eq.erase("clip_agreement");
    set["map"] = eq;
  }
};

}  // namespace

Json evaluate_set(WorldModel& model, const EvalOptions& eval, const Dataset& dataset, bool unseen) {
  torch::NoGradGuard no_grad;
  const int64_t L = eval.context, H = eval.horizon, batch = eval.batch;
  const auto data = dataset.heldout(unseen, L + H, eval.episodes);
  const int64_t E = std::min<int64_t>(data.episodes(), eval.episodes);
  HorizonScores rec_s(dataset, L), pred_s(dataset, H), repeat_s(dataset, H), intended_s(dataset, H);
  CodeFigures codes;
  GcqWorldModel* gcq = model.gcq();
  // Beside prediction from the effective actions, prediction from the intended ones, where the
  // model judges moves and the data knows what the agent intended.
  const bool intended = model.judges_moves() && data.intended.defined();
  // Where the agent turns: a full turn from the last context frame, whose truth ends on the
  // frame it began from; beside it, the same number of the episode's own steps (pred_s).
  const int64_t R = dataset.turn_period();
  const auto turn = R > 0 ? dataset.full_turn(data.slice(0, E), L - 1) : Episodes{};
  HorizonScores turn_s(dataset, R), turn_repeat_s(dataset, R);
  for (int64_t e0 = 0; e0 < E; e0 += batch) {
    const int64_t b = std::min(batch, E - e0);
    auto frames = to_chw(data.frames.narrow(0, e0, b));  // (b, L+H, 3, h, w)
    auto actions = data.actions.narrow(0, e0, b);        // (b, L+H-1)
    auto state = data.state.narrow(0, e0, b);            // (b, L+H, S)
    auto ctx = frames.narrow(1, 0, L);
    rec_s.add(model.reconstruct(ctx, actions.narrow(1, 0, L - 1)), ctx, state.narrow(1, 0, L));
    auto pred = model.predict(ctx, actions.narrow(1, 0, L - 1), actions.narrow(1, L - 1, H));  // (b, H, 3, h, w)
    auto truth = frames.narrow(1, L, H);
    pred_s.add(pred, truth, state.narrow(1, L, H));
    auto repeat = ctx.narrow(1, L - 1, 1).expand_as(truth).contiguous();
    repeat_s.add(repeat, truth, state.narrow(1, L, H));
    if (intended) {
      auto chosen = data.intended.narrow(0, e0, b);
      intended_s.add(model.predict_intended(ctx, chosen.narrow(1, 0, L - 1), chosen.narrow(1, L - 1, H)), truth,
                     state.narrow(1, L, H));
    }
    if (gcq) codes.add(*gcq, frames, actions, L);
    if (R > 0) {
      auto turned = to_chw(turn.frames.narrow(0, e0, b)).narrow(1, 1, R);  // (b, R, 3, h, w)
      auto turned_state = turn.state.narrow(0, e0, b).narrow(1, 1, R);
      turn_s.add(model.predict(ctx, actions.narrow(1, 0, L - 1), turn.actions.narrow(0, e0, b)), turned, turned_state);
      turn_repeat_s.add(ctx.narrow(1, L - 1, 1).expand_as(turned).contiguous(), turned, turned_state);
    }
  }
  const Json r = rec_s.to_json(), p = pred_s.to_json();
  Json set = {{"episodes", E},
              {"worlds", unseen ? "unseen" : "training worlds, held-out episodes"},
              {"psnr_r", mean_of(r["psnr_p"])},
              {"ssim_r", mean_of(r["ssim_p"])},
              {"repeat_last", repeat_s.to_json()}};
  if (intended) set["intended"] = intended_s.to_json();
  if (R > 0) {
    Json ft = turn_s.to_json();
    ft["turns"] = R;
    ft["repeat_last"] = turn_repeat_s.to_json();
    set["full_turn"] = ft;
  }
  for (const auto& name : dataset.frame_metrics()) set[name + "_r"] = mean_of(r[name + "_p"]);
  for (auto& [k, v] : p.items()) set[k] = v;
  if (gcq) codes.write(*gcq, set);
  for (int64_t h : {1, 32, 128})
    if (h <= H) {
      Json at = {{"psnr_p", p["psnr_p"][h - 1]}, {"ssim_p", p["ssim_p"][h - 1]},
                 {"repeat_last_psnr_p", set["repeat_last"]["psnr_p"][h - 1]}};
      if (intended) at["intended_psnr_p"] = set["intended"]["psnr_p"][h - 1];
      for (const auto& name : dataset.frame_metrics()) {
        at[name + "_p"] = p[name + "_p"][h - 1];
        at["repeat_last_" + name + "_p"] = set["repeat_last"][name + "_p"][h - 1];
        if (intended) at["intended_" + name + "_p"] = set["intended"][name + "_p"][h - 1];
      }
      set["at_" + std::to_string(h)] = at;
    }
  return set;
}

Json static_scores(WorldModel& model, const Dataset& dataset, bool unseen, int64_t images) {
  torch::NoGradGuard no_grad;
  // Single images: all of the set's (then the first `images`), none twice.
  const auto data = dataset.is_static() ? dataset.heldout(unseen, 1, 0) : dataset.heldout(unseen, 4, (images + 3) / 4);
  const int64_t N = std::min(images, data.episodes() * data.frames.size(1)), batch = 64;
  const auto frames = data.frames.flatten(0, 1).narrow(0, 0, N);  // (N, H, W, C) uint8
  const auto state = data.state.flatten(0, 1).narrow(0, 0, N);
  double psnr_sum = 0, ssim_sum = 0;
  std::map<std::string, double> frame_sums;
  std::vector<torch::Tensor> codes;
  int64_t K = 0;
  auto* two = dynamic_cast<TwoStageWorld*>(&model);
  GcqWorldModel* g = model.gcq();
  GCQ_CHECK(g || two, "gcq::static_scores", "model '" << model.label() << "' reads no per-image codes");
  for (int64_t i = 0; i < N; i += batch) {
    const int64_t b = std::min(batch, N - i);
    const auto x = to_chw(frames.narrow(0, i, b)).unsqueeze(1);  // (b, 1, C, H, W)
    const auto rec = model.reconstruct(x, torch::zeros({b, 0}, torch::kInt64));
    psnr_sum += psnr(rec.squeeze(1), x.squeeze(1)).sum().item<double>();
    ssim_sum += ssim(rec.squeeze(1), x.squeeze(1)).sum().item<double>();
    for (const auto& [name, v] : dataset.score(to_hwc(rec), to_hwc(x), state.narrow(0, i, b).unsqueeze(1)))
      frame_sums[name] += v.sum().item<double>();
    if (g) {
      codes.push_back(frame_codes(*g, frames.narrow(0, i, b)));
      K = (*g)->quantizer().codebook().size();
    } else {
      codes.push_back(two->tokenizer()->encode_indices(x.to(model.device())).cpu());
      K = two->tokenizer()->quantizer().codebook_size();
    }
  }
  const auto usage = usage_stats(torch::bincount(torch::cat(codes).flatten(), {}, K));
  Json out = {{"frames", N}, {"psnr", psnr_sum / N}, {"ssim", ssim_sum / N}, {"codes_used", usage.used},
              {"code_perplexity", usage.perplexity}, {"codebook_size", K}, {"bits_per_image", model.bits_per_clip(1)}};
  for (const auto& [name, v] : frame_sums) out[name] = v / N;
  return out;
}

namespace {

// gcq eval of a dataset of single images: reconstruction of each set's test images beside
// the mean training image (the best constant picture in squared error), a grid of images
// over their reconstructions, report.html.
Json evaluate_static(WorldModel& model, const RunConfig& rc, const Dataset& dataset, const std::string& run_dir,
                     const std::string& out_dir) {
  torch::NoGradGuard no_grad;
  const int64_t N = rc.eval.images;
  Json metrics = {{"psnr", "dB, mean over images of the per-image PSNR, data range 1"},
                  {"ssim", "Gaussian 11x11, sigma 1.5, K1 0.01, K2 0.03"},
                  {"static", true},
                  {"images", N},
                  {"frame_metrics", dataset.frame_metrics()},
                  {"run", run_dir}};
  // The mean training image, summed in chunks (a float copy of every image would be large).
  const auto train = dataset.training().frames;  // (N, 1, H, W, C) uint8
  auto sum = torch::zeros(train.sizes().slice(1), torch::kFloat64);
  for (int64_t i = 0; i < train.size(0); i += 4096)
    sum += train.narrow(0, i, std::min<int64_t>(4096, train.size(0) - i)).to(torch::kFloat64).sum(0);
  const auto mean = to_chw(sum.div(255.0 * train.size(0)).to(torch::kFloat32).unsqueeze(0));  // (1, 1, C, H, W)
  std::vector<torch::Tensor> grid;
  constexpr int64_t kShown = 12;
  for (bool unseen : {false, true}) {
    Json set = static_scores(model, dataset, unseen, N);
    const auto data = dataset.heldout(unseen, 1, set["frames"].get<int64_t>());
    const auto truth = to_chw(data.frames.flatten(0, 1)).unsqueeze(1);  // (N, 1, C, H, W)
    const auto constant = mean.squeeze(0).expand_as(truth.squeeze(1));
    set["mean_image"] = {{"psnr", psnr(constant, truth.squeeze(1)).mean().item<double>()},
                         {"ssim", ssim(constant.contiguous(), truth.squeeze(1)).mean().item<double>()}};
    set["worlds"] = unseen ? "unseen worlds (classes never trained on)" : "test images of the training worlds";
    metrics[eval_set_name(unseen)] = set;
    const int64_t n = std::min<int64_t>(kShown, truth.size(0));
    const auto shown = truth.narrow(0, 0, n);
    const auto rec = model.reconstruct(shown, torch::zeros({n, 0}, torch::kInt64));
    const int64_t factor = std::max<int64_t>(1, 64 / std::max(dataset.image(), dataset.image_width()));
    for (const auto& row : {shown, rec})
      for (int64_t i = 0; i < kShown; ++i)
        grid.push_back(upscale(to_rgb8(i < n ? row[i][0] : torch::ones_like(row[0][0])), factor));
  }
  const int64_t M = rc.model.static_modules + rc.model.moving_modules;
  metrics["bits_per_image"] = model.bits_per_clip(1);
  if (GcqWorldModel* g = model.gcq())
    metrics["bits_note"] = std::to_string(M) + " modules x log2 " + std::to_string((*g)->quantizer().codebook().size());
  save_json(out_dir + "/metrics.json", metrics);
  save_png(out_dir + "/reconstructions.png", tile(grid, kShown, 2, 255));

  HtmlReport report("gcq eval: " + run_dir);
  report.paragraph(dataset.name() + ": single images, each encoded and decoded alone (a one-frame clip). PSNR is the "
                   "mean over images of the per-image PSNR (data range 1); SSIM: Gaussian window 11x11, sigma 1.5. The "
                   "mean training image is the best constant picture in squared error: a model must beat it by far.");
  Table t = {{"set", "reconstructed by", "images", "PSNR (dB)", "SSIM", "codes used (of K)", "code perplexity",
              "bits per image"}};
  for (const char* name : {kHeldoutSet, kUnseenSet}) {
    const auto& s = metrics[name];
    t.push_back({name, model.label(), std::to_string(s["frames"].get<int64_t>()), fmt(s["psnr"]), fmt(s["ssim"], 3),
                 std::to_string(s["codes_used"].get<int64_t>()) + " of " + std::to_string(s["codebook_size"].get<int64_t>()),
                 fmt(s["code_perplexity"], 1), fmt(s["bits_per_image"], 0)});
    t.push_back({name, "the mean training image", "", fmt(s["mean_image"]["psnr"]), fmt(s["mean_image"]["ssim"], 3), "",
                 "", ""});
  }
  report.heading("Reconstruction");
  report.table(t);
  report.image(out_dir + "/reconstructions.png",
               "Test images of the training worlds (first row) over their reconstructions (second), then of the unseen "
               "worlds (third) over theirs (fourth)");
  const auto curves = training_plots(run_dir, out_dir);
  if (!curves.empty()) report.heading("Training");
  for (const auto& [png, cap] : curves) report.image(png, cap);
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
  return metrics;
}

}  // namespace

Json evaluate_world_model(const std::string& run_dir, const std::string& out_dir, const Json& overrides) {
  Json cfg;
  auto model = load_model(run_dir, &cfg);
  schema().merge(cfg, overrides, "command line");
  const RunConfig rc = run_config(cfg);
  torch::NoGradGuard no_grad;
  const int64_t L = rc.eval.context, H = rc.eval.horizon;
  GCQ_CHECK(L >= 1 && H >= 1, "gcq eval", "eval.context and eval.horizon must be >= 1");
  make_dirs(out_dir);
  Json inferred;
  const auto dataset = dataset_for(*model, rc, &inferred);
  if (dataset->is_static()) return evaluate_static(*model, rc, *dataset, run_dir, out_dir);
  Json metrics = {{"psnr", "dB, mean over images of the per-image PSNR, data range 1"},
                  {"ssim", "Gaussian 11x11, sigma 1.5, K1 0.01, K2 0.03"},
                  {"context", L},
                  {"horizon", H},
                  {"run", run_dir}};
  metrics["frame_metrics"] = dataset->frame_metrics();
  if (!inferred.is_null()) metrics["inferred_actions"] = inferred;
  for (bool unseen : {false, true})
    metrics[eval_set_name(unseen)] = evaluate_set(*model, rc.eval, *dataset, unseen);
  // Feature distances per horizon, with the real-vs-real floor.
  std::vector<int64_t> fd_h;
  for (const int64_t h : rc.eval.fd_horizons)
    if (h <= H) fd_h.push_back(h);
  if (rc.eval.fd && !fd_h.empty()) {
    const auto nets = eval_feature_extractors(rc.eval);
    for (const char* name : {kHeldoutSet, kUnseenSet})  // every net, from one pass over the episodes
      metrics[name]["fd"] = fd_metrics(*model, rc, *dataset, std::string(name) == kUnseenSet, fd_h, nets);
  }
  // Bits per clip: GCQ stores one base index per module for the whole clip given the actions;
  // a per-frame tokenizer every frame's codes.
  metrics["bits_per_clip"] = {{"frames", L + H}, {"model", model->bits_per_clip(L + H)}};
  if (GcqWorldModel* gcq = model->gcq()) {
    const int64_t M = rc.model.static_modules + rc.model.moving_modules;
    metrics["bits_per_clip"]["per_frame_vq"] = bits_per_clip(M, (*gcq)->quantizer().codebook().size(), L + H, true);
    metrics["bits_per_clip"]["note"] =
        "M log2 K per clip given the actions, against T M log2 K for per-frame VQ with the same M codes of K entries";
  }
  save_json(out_dir + "/metrics.json", metrics);
  const auto fd_pngs = write_eval_plots(metrics, *dataset, out_dir);
  write_eval_report(*model, rc, *dataset, metrics, fd_pngs, run_dir, out_dir);
  return metrics;
}

std::string predict_strips(const std::string& run_dir, const std::string& out_dir, int64_t episodes, int64_t context,
                           int64_t horizon, bool unseen, const std::string& actions) {
  Json cfg;
  auto model = load_model(run_dir, &cfg);
  GCQ_CHECK(actions != "intended" || model->judges_moves(), "gcq predict",
            run_dir << "/checkpoint.pt has no move-validity head and " << run_dir
                    << "/validity.pt does not exist: --actions intended needs one (gcq validity --run " << run_dir << ")");
  return predict_strips(*model, run_config(cfg), out_dir, episodes, context, horizon, unseen, actions);
}

std::string predict_strips(WorldModel& model, const RunConfig& rc, const std::string& out_dir, int64_t episodes,
                           int64_t context, int64_t horizon, bool unseen, const std::string& which) {
  torch::NoGradGuard no_grad;
  const char* op = "gcq predict";
  GCQ_CHECK(context >= 1 && horizon >= 1 && episodes >= 1, op, "--context, --horizon and --episodes must be >= 1");
  GCQ_CHECK(which == "auto" || which == "intended" || which == "effective", op,
            "--actions must be auto, intended or effective, got '" << which << "'");
  const auto dataset = dataset_for(model, rc, nullptr);
  GCQ_CHECK(!dataset->is_static(), "gcq predict",
            "data.name " << rc.data.name << " holds single images: there is nothing to predict (gcq eval scores their "
                                            "reconstruction)");
  const auto data = dataset->heldout(unseen, context + horizon, episodes);
  GCQ_CHECK(which != "intended" || data.intended.defined(), op,
            "--actions intended: the dataset does not know the intended actions (a folder without intended.npy)");
  GCQ_CHECK(which != "intended" || model.judges_moves(), op,
            "--actions intended needs a model that judges moves: fit its move-validity head (gcq validity --run RUN) or "
            "train it with validity.joint");
  const bool intended = which == "intended" || (which == "auto" && data.intended.defined() && model.judges_moves());
  // A saved episode folder may hold fewer episodes than asked for: draw what it has.
  GCQ_CHECK(data.frames.size(0) >= 1, op, "the dataset gives no " << eval_set_name(unseen) << " to draw");
  episodes = std::min<int64_t>(episodes, data.frames.size(0));
  make_dirs(out_dir);
  auto frames = to_chw(data.frames.narrow(0, 0, episodes));
  auto actions = (intended ? data.intended : data.actions).narrow(0, 0, episodes);
  auto pred = intended ? model.predict_intended(frames.narrow(1, 0, context), actions.narrow(1, 0, context - 1),
                                                actions.narrow(1, context - 1, horizon))
                       : model.predict(frames.narrow(1, 0, context), actions.narrow(1, 0, context - 1),
                                       actions.narrow(1, context - 1, horizon));
  auto rec = model.reconstruct(frames.narrow(1, 0, context), actions.narrow(1, 0, context - 1));
  const int64_t shown = std::min<int64_t>(horizon, 16), scale = std::max<int64_t>(1, 64 / frames.size(-1));
  std::vector<torch::Tensor> tiles;
  for (int64_t e = 0; e < episodes; ++e) {
    // Row 1: context (decoded) then predicted frames; row 2: ground truth.
    for (int64_t t = 0; t < context; ++t) tiles.push_back(upscale(to_hwc(rec[e][t]), scale));
    for (int64_t h = 0; h < shown; ++h) tiles.push_back(upscale(to_hwc(pred[e][h]), scale));
    for (int64_t t = 0; t < context + shown; ++t) tiles.push_back(upscale(to_hwc(frames[e][t]), scale));
  }
  const std::string path =
      out_dir + (unseen ? "/predict_unseen" : "/predict_heldout") + (intended ? "_intended.png" : ".png");
  save_png(path, tile(tiles, context + shown, 2));
  return "wrote " + path + ": per episode, top row = decoded context (" + std::to_string(context) +
         " frames) then predictions from the " + (intended ? "intended" : "effective") +
         " actions, bottom row = ground truth";
}

}  // namespace gcq
