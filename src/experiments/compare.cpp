// gcq experiment compare: GCQ against the two-stage world models of method §7, side by side;
// and gcq experiment static: GCQ against VQ-VAE and FSQ on single frames at equal bits.
// - GCQ trains train.steps steps; its move-validity head is fitted after it (the intended rows).
// - The baselines' tokenizer trains for as many steps as GCQ (DIR/tokenizer: stage one alone);
//   VQ+UNet and VQ+Transformer reuse it (baseline.tokenizer) and train their dynamics models
//   for as many steps again (or --dynamics-steps). With intended actions in the data, both dynamics models are
//   trained once more on the intended actions (baseline.actions intended): they learn from
//   data which moves walls block, as GCQ's head does.
// - Every model is evaluated with gcq eval's metrics to eval.horizon (128), and the write-up
//   puts them against the horizon with the repeat-last-frame row (and the feature distances'
//   real-vs-real floor), beside parameters, bits per clip and training time.
#include <algorithm>
#include <cmath>
#include <functional>
#include <iostream>
#include <map>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/data/dataset.h"
#include "gcq/eval/evaluate.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/two_stage.h"
#include "gcq/models/validity.h"
#include "gcq/quantizers/quantizer.h"
#include "parts.h"

namespace gcq {

using namespace experiment_parts;

namespace {

struct Entrant {
  std::string id, label;
  Json overrides;
  std::string tokenizer_from;  // the run whose tokenizer it reuses (its stage-one time counts)
  bool intended = false;       // trained on the intended actions
};

// Seconds a run trained (its last logged line), with the tokenizer stage of the run it took its
// tokenizer from.
double training_seconds(const std::string& dir, const std::string& tokenizer_from) {
  const auto rows = MetricsLog(dir + "/metrics.jsonl").read();
  double s = rows.empty() ? 0.0 : rows.back().value("seconds", 0.0);
  if (!tokenizer_from.empty()) {
    double tok = 0;
    for (const auto& r : MetricsLog(tokenizer_from + "/metrics.jsonl").read())
      if (r.value("stage", "") == "tokenizer") tok = r.value("seconds", 0.0);
    s += tok;
  }
  return s;
}

// The values of a per-step series (index h - 1) at the horizons, formatted.
std::vector<std::string> at(const Json& series, const std::vector<int64_t>& hs, int digits, double scale = 1) {
  std::vector<std::string> out;
  for (int64_t h : hs) out.push_back(h <= static_cast<int64_t>(series.size()) ? fmt(scale * series[h - 1].get<double>(), digits) : "n/a");
  return out;
}

// A feature-distance series (one value per fd horizon) at the horizons.
std::vector<std::string> at_fd(const Json& fd, const char* key, const std::vector<int64_t>& hs, int digits, double scale = 1) {
  std::vector<std::string> out;
  for (int64_t h : hs) {
    std::string v = "n/a";
    for (size_t k = 0; k < fd["horizons"].size(); ++k)
      if (fd["horizons"][k] == h) v = fmt(scale * fd[key][k].get<double>(), digits);
    out.push_back(v);
  }
  return out;
}

std::vector<std::string> row(std::string first, const std::vector<std::string>& rest) {
  std::vector<std::string> r = {std::move(first)};
  r.insert(r.end(), rest.begin(), rest.end());
  return r;
}

// The first feature net's distances of a set (the project's gcqnet by default), or null.
const Json* first_fd(const Json& set) {
  if (!set.contains("fd") || set["fd"].empty()) return nullptr;
  return &set["fd"].begin().value();
}

}  // namespace

void compare_world_models(const ExperimentOptions& opt, const Experiment&, const Json& cfg, const std::string& out, int64_t H,
                          Writeup& w) {
  const RunConfig rc = run_config(cfg);
  const int64_t S = rc.train.steps, D = opt.dynamics_steps > 0 ? opt.dynamics_steps : S;
  const bool has_intended = make_dataset(rc)->training().intended.defined();
  // The baselines' tokenizer: stage one alone, reused by every dynamics model.
  const std::string tok = out + "/tokenizer";
  {
    Json tcfg = cfg;
    schema().merge(tcfg, {{"model", {{"kind", "vq-unet"}}}, {"baseline", {{"tokenizer_steps", S}, {"tokenizer", ""}}}}, "tokenizer");
    train_variant(tcfg, tok);
  }
  // A dynamics model on the shared tokenizer, trained on the effective or intended actions.
  auto dynamics = [&](const std::string& kind, const std::string& actions) {
    return Json{{"model", {{"kind", kind}}}, {"baseline", {{"tokenizer", tok}, {"actions", actions}}}, {"train", {{"steps", D}}}};
  };
  std::vector<Entrant> entrants = {{"gcq", "GCQ", {{"model", {{"kind", "gcq"}}}}, "", false},
                                   {"vq-unet", "VQ+UNet", dynamics("vq-unet", "effective"), tok, false},
                                   {"vq-transformer", "VQ+Transformer", dynamics("vq-transformer", "effective"), tok, false}};
  if (has_intended) {
    entrants.push_back({"vq-unet-intended", "VQ+UNet (trained on intended actions)", dynamics("vq-unet", "intended"), tok, true});
    entrants.push_back({"vq-transformer-intended", "VQ+Transformer (trained on intended actions)",
                        dynamics("vq-transformer", "intended"), tok, true});
  }
  std::vector<int64_t> hs;
  for (int64_t h = 1; h <= H; h *= 2) hs.push_back(h);
  Json eval_cfg = cfg["eval"];
  eval_cfg["fd_horizons"] = hs;

  // Train, fit GCQ's head, evaluate.
  Json& models = w.results["models"];
  std::map<std::string, Json> metrics;
  for (const auto& e : entrants) {
    Json ecfg = cfg;
    schema().merge(ecfg, e.overrides, "experiment compare, " + e.id);
    const std::string dir = out + "/" + e.id;
    train_variant(ecfg, dir);
    if (e.id == "gcq" && has_intended && !newer(dir + "/validity.pt", dir + "/checkpoint.pt")) {
      std::cerr << "gcq experiment: fitting the move-validity head of " << dir << "\n";
      ValidityOptions vo;
      if (opt.preset == "quick") vo.episodes = 400, vo.epochs = 10, vo.eval_episodes = 64;
      fit_validity(dir, vo);
    }
    metrics[e.id] = eval_cached(dir, dir + "/eval", eval_cfg);
    models[e.id] = {{"label", e.label},
                    {"run", dir},
                    {"parameters", run_parameters(dir)},
                    {"seconds", training_seconds(dir, e.tokenizer_from)},
                    {"bits_per_clip", metrics[e.id]["bits_per_clip"]["model"]},
                    {"intended_actions", e.intended}};
  }
  const double gcq_params = models["gcq"]["parameters"].get<double>();
  bool matched = true;
  for (auto& [id, m] : models.items()) {
    const double ratio = m["parameters"].get<double>() / gcq_params;
    m["parameters_vs_gcq"] = ratio;
    matched = matched && std::abs(ratio - 1) <= 0.2;
  }
  w.results["parameters_within_20_percent"] = matched;
  w.results["horizons"] = hs;

  const auto& fmetrics = metrics["gcq"]["frame_metrics"];
  const bool agent = std::find(fmetrics.begin(), fmetrics.end(), "agent_accuracy") != fmetrics.end();
  const int64_t L = rc.eval.context;
  w.md << "Each model: " << S << " steps for GCQ; the baselines' tokenizer " << S << " steps, then each dynamics model "
       << D << " steps on its frozen codes (one tokenizer for all of them; its time is in each one's training time). "
       << "Context " << L << " frames, then " << H
       << " predicted open loop from the actions alone; rollouts feed predicted codes back. Strict agent accuracy: "
       << "exactly one agent, in the right cell. Parameters "
       << (matched ? "within 20% of GCQ's for every model." : "NOT within 20% of GCQ's for every model (see the table).")
       << "\n\n";

  std::vector<std::string> hcols;
  for (int64_t h : hs) hcols.push_back("H=" + std::to_string(h));
  std::vector<std::string> effective_ids;
  for (const auto& e : entrants)
    if (!e.intended) effective_ids.push_back(e.id);

  for (const char* set : {kHeldoutSet, kUnseenSet}) {
    const std::string title = std::string(set) == kHeldoutSet ? "held-out episodes of the training worlds" : "unseen worlds";
    Table summary = {{"model", "parameters", "vs GCQ", "bits per clip (" + std::to_string(L + H) + " frames)",
                      "training (s)", "PSNRr (dB)", "SSIMr"}};
    if (agent) summary[0].push_back("agent r (strict)");
    for (const auto& e : entrants) {
      const auto& m = models[e.id];
      const auto& s = metrics[e.id][set];
      summary.push_back({e.label, std::to_string(m["parameters"].get<int64_t>()), fmt(m["parameters_vs_gcq"].get<double>(), 2) + "x",
                         fmt(m["bits_per_clip"].get<double>(), 0), fmt(m["seconds"].get<double>(), 0), fmt(s["psnr_r"], 2),
                         fmt(s["ssim_r"], 4)});
      if (agent) summary.back().push_back(pct(s["agent_accuracy_r"]));
    }
    auto horizon_table = [&](const char* key, int digits, double scale, const std::vector<std::string>& ids) {
      Table t = {row("model", hcols)};
      for (const auto& id : ids) t.push_back(row(models[id]["label"], at(metrics[id][set][key], hs, digits, scale)));
      t.push_back(row("repeat last frame", at(metrics["gcq"][set]["repeat_last"][key], hs, digits, scale)));
      return t;
    };
    std::vector<std::pair<std::string, Table>> tables = {
        {"Models", summary},
        {"Prediction PSNR (dB) against the horizon", horizon_table("psnr_p", 2, 1, effective_ids)},
        {"Prediction SSIM against the horizon", horizon_table("ssim_p", 4, 1, effective_ids)}};
    if (agent) tables.push_back({"Strict agent accuracy (%) against the horizon", horizon_table("agent_accuracy_p", 1, 100, effective_ids)});
    if (const Json* f0 = first_fd(metrics["gcq"][set])) {
      const std::string label = (*f0)["label"];
      Table fd = {row("model", hcols)}, kid = {row("model", hcols)};
      for (const auto& id : effective_ids) {
        const Json* f = first_fd(metrics[id][set]);
        fd.push_back(row(models[id]["label"], at_fd(*f, "fd_p", hs, 3)));
        kid.push_back(row(models[id]["label"], at_fd(*f, "kid_p", hs, 2, 1000)));
      }
      fd.push_back(row("repeat last frame", at_fd(*f0, "fd_repeat_last", hs, 3)));
      fd.push_back(row("real-vs-real floor", at_fd(*f0, "floor_p", hs, 3)));
      kid.push_back(row("repeat last frame", at_fd(*f0, "kid_repeat_last", hs, 2, 1000)));
      tables.push_back({label + " of predictions against the horizon (not FID)", fd});
      tables.push_back({"KID (x1000, " + label + " features) against the horizon", kid});
    }
    // The intended-action setting: GCQ judges moves with its head; the baselines learned them.
    std::vector<std::string> intended_ids;
    for (const auto& e : entrants)
      if (metrics[e.id][set].contains("intended")) intended_ids.push_back(e.id);
    if (!intended_ids.empty()) {
      Table t = {row("model, from intended actions", hcols)};
      for (const auto& id : intended_ids) {
        const auto& s = metrics[id][set]["intended"];
        const std::string label = models[id]["label"];
        t.push_back(row(label + ": PSNR (dB)", at(s["psnr_p"], hs, 2)));
        if (agent) t.push_back(row(label + ": strict agent (%)", at(s["agent_accuracy_p"], hs, 1, 100)));
      }
      const auto& rep = metrics["gcq"][set]["repeat_last"];
      t.push_back(row("repeat last frame: PSNR (dB)", at(rep["psnr_p"], hs, 2)));
      if (agent) t.push_back(row("repeat last frame: strict agent (%)", at(rep["agent_accuracy_p"], hs, 1, 100)));
      tables.push_back({"Prediction from the intended actions (walls block some moves; each model judges them)", t});
    }
    w.md << "## Ours: " << title << "\n\n";
    w.report.heading(std::string("Ours: ") + title);
    for (const auto& [caption, t] : tables) {
      w.md << "### " << caption << "\n\n" << markdown_table(t) << "\n";
      w.report.table(t, caption);
    }
    for (const auto& [caption, t] : tables) w.results["tables"][set][caption] = t;

    // Plots against the horizon.
    std::vector<double> xs;
    for (int64_t h = 1; h <= H; ++h) xs.push_back(double(h));
    auto curve_plot = [&](const std::string& what, const char* key, double scale) {
      PlotSpec p{what + " against the horizon (" + title + ")", "prediction step", what, {}};
      auto add = [&](const std::string& label, const Json& series) {
        PlotSeries ps{label, xs, {}};
        for (const auto& v : series) ps.y.push_back(scale * v.get<double>());
        p.series.push_back(ps);
      };
      for (const auto& id : effective_ids) add(models[id]["label"], metrics[id][set][key]);
      for (const auto& id : intended_ids) add(models[id]["label"].get<std::string>() + ", intended actions", metrics[id][set]["intended"][key]);
      add("repeat last frame", metrics["gcq"][set]["repeat_last"][key]);
      w.plots.push_back(p);
    };
    curve_plot("PSNR (dB)", "psnr_p", 1);
    if (agent) curve_plot("strict agent accuracy (%)", "agent_accuracy_p", 100);
    if (const Json* f0 = first_fd(metrics["gcq"][set])) {
      const std::string label = (*f0)["label"];
      PlotSpec p{label + " against the horizon (" + title + ")", "prediction step", label, {}};
      p.logy = true;
      std::vector<double> fx((*f0)["horizons"].begin(), (*f0)["horizons"].end());
      for (const auto& id : effective_ids)
        p.series.push_back({models[id]["label"], fx, (*first_fd(metrics[id][set]))["fd_p"].get<std::vector<double>>()});
      p.series.push_back({"repeat last frame", fx, (*f0)["fd_repeat_last"].get<std::vector<double>>()});
      p.series.push_back({"real-vs-real floor", fx, (*f0)["floor_p"].get<std::vector<double>>()});
      w.plots.push_back(p);
    }
  }
  for (const auto& e : entrants) {
    const auto png = out + "/" + e.id + "/eval/predict_heldout.png";
    if (file_exists(png)) w.report.image(png, e.label + ": context, then predictions against the truth (held-out episodes)");
  }
  w.results["training_steps"] = S;
  w.results["dynamics_steps"] = D;
}

namespace {

// FSQ levels of 2..8 whose product is exactly K, so that FSQ has the codebook size of the
// others: the fewest dimensions, then the most even levels (K = 256: 8,8,4; K = 16: 4,4);
// empty when K has a prime factor above 8.
std::string fsq_levels_for(int64_t K) {
  std::vector<int64_t> best, now;
  std::function<void(int64_t, int64_t)> search = [&](int64_t rest, int64_t top) {
    if (rest == 1) {
      if (best.empty() || now.size() < best.size() || (now.size() == best.size() && now.back() > best.back())) best = now;
      return;
    }
    for (int64_t l = std::min<int64_t>(top, 8); l >= 2; --l)
      if (rest % l == 0) {
        now.push_back(l);
        search(rest / l, l);
        now.pop_back();
      }
  };
  if (K >= 2) search(K, 8);
  std::string out;
  for (size_t i = 0; i < best.size(); ++i) out += (i ? "," : "") + std::to_string(best[i]);
  return out;
}

}  // namespace

// The static comparison's FSQ learning rate (see static_quantizers).
constexpr double kFsqLr = 7e-4;

void static_quantizers(const ExperimentOptions& opt, const Experiment&, const Json& cfg, const std::string& out, int64_t,
                       Writeup& w) {
  const RunConfig rc = run_config(cfg);
  const int64_t S = rc.train.steps, M = rc.model.static_modules + rc.model.moving_modules;
  const int64_t K = Codebook(rc.codebook).size();
  const std::string levels = fsq_levels_for(K);
  GCQ_CHECK(!levels.empty(), "gcq experiment static",
            "no FSQ levels of 2..8 multiply to GCQ's codebook size K = " << K << " (choose cann.n and codebook.resolution so "
                                                                          "that K has no prime factor above 8)");
  // Equal bits per image: M codes of K entries each (GCQ's modules and codebook). Equal frames
  // per step: GCQ's clips of one frame, train.batch x train.clip of them. Equal loss: no
  // change weight (a single frame has no change), the same rarity weight.
  const int64_t frames_per_step = rc.train.batch * rc.train.clip;
  Json tokenizer = {{"model", {{"kind", "vq-transformer"}}}, {"train", {{"steps", S}, {"change_weight", 0.0}}},
                    {"baseline", {{"tokenizer_steps", S}, {"codes", M}, {"tokenizer", ""}}}};
  // A dataset of single images has episodes of one frame: the tokenizers take as many
  // single frames a step.
  if (make_dataset(rc)->is_static()) tokenizer["train"].update({{"clip", 1}, {"batch", frames_per_step}});
  struct Arm {
    std::string id, label;
    Json overrides;
  };
  std::vector<Arm> arms = {
      {"gcq", "GCQ (fixed bump codes, one frame: T = 1)",
       {{"model", {{"kind", "gcq"}}}, {"train", {{"clip", 1}, {"batch", frames_per_step}, {"change_weight", 0.0}}}}},
      {"vq", "VQ-VAE (learned codebook; EMA, k-means start, restarts)", tokenizer},
      {"fsq", "FSQ (levels " + levels + ", learning rate " + fmt(kFsqLr, 4) + ")", tokenizer}};
  schema().merge(arms[1].overrides, {{"baseline", {{"quantizer", "vq"}}}, {"vq", {{"codes", K}}}}, "static vq");
  // FSQ at its own learning rate: at the shared 1e-3 its bounded dimensions saturate and the
  // codes collapse (3 of 256 by step 130); a sweep at the quick preset gave 3e-4: 25.5 dB,
  // 5e-4: 28.4 dB, 7e-4: 29.6 dB (training batch, step 300; docs/experiments.md).
  schema().merge(arms[2].overrides,
                 {{"baseline", {{"quantizer", "fsq"}}}, {"fsq", {{"levels", levels}}}, {"train", {{"lr", kFsqLr}}}},
                 "static fsq");
  const int64_t episodes = opt.preset == "full" ? 256 : 64;
  Json& rows = w.results["models"];
  for (const auto& a : arms) {
    Json acfg = cfg;
    schema().merge(acfg, a.overrides, "experiment static, " + a.id);
    const std::string dir = out + "/" + a.id;
    train_variant(acfg, dir);
    const auto path = dir + "/static.json";
    auto model = load_model(dir, nullptr, false);
    Json r;
    if (newer(path, dir + "/checkpoint.pt") && load_json(path).value("episodes", 0) == episodes) {
      r = load_json(path);
    } else {
      std::cerr << "gcq experiment: scoring single frames of " << dir << "\n";
      r = {{"episodes", episodes}};
      const auto dataset = make_dataset(run_config(acfg));
      for (bool unseen : {false, true}) r[eval_set_name(unseen)] = static_scores(*model, *dataset, unseen, 4 * episodes);
      save_json(path, r);
    }
    const auto log = MetricsLog(dir + "/metrics.jsonl").read();
    r["label"] = a.label;
    r["seconds"] = log.empty() ? 0.0 : log.back().value("seconds", 0.0);
    auto* two = dynamic_cast<TwoStageWorld*>(model.get());
    r["parameters"] = two ? parameter_count(*two->tokenizer()) : parameter_count(model->module());
    rows[a.id] = r;
  }
  const bool frame_metrics = rows["gcq"][kHeldoutSet].contains("agent_accuracy");
  w.md << "Single frames, each encoded and decoded alone. Every quantizer has " << M << " codes of " << K
       << " entries per image: " << fmt(M * std::log2(double(K)), 0) << " bits. " << S << " training steps of "
       << frames_per_step << " frames each; the same reconstruction loss (rarity weight, no change weight). "
       << "Parameters: encoder and decoder (and for FSQ its two projections).\n\n";
  for (const char* set : {kHeldoutSet, kUnseenSet}) {
    Table t = {{"quantizer", "parameters", "bits per image", "PSNR (dB)", "SSIM", "codes used (of K)", "code perplexity",
                "training (s)"}};
    if (frame_metrics) t[0].insert(t[0].begin() + 5, "agent (strict)");
    for (const auto& a : arms) {
      const auto& r = rows[a.id];
      const auto& s = r[set];
      t.push_back({a.label, std::to_string(r["parameters"].get<int64_t>()), fmt(s["bits_per_image"], 0), fmt(s["psnr"], 2),
                   fmt(s["ssim"], 4), std::to_string(s["codes_used"].get<int64_t>()) + " / " + std::to_string(K),
                   fmt(s["code_perplexity"], 1), fmt(r["seconds"], 0)});
      if (frame_metrics) t.back().insert(t.back().begin() + 5, pct(s["agent_accuracy"]));
    }
    const std::string title = std::string(set) == kHeldoutSet ? "held-out episodes of the training worlds" : "unseen worlds";
    w.md << "## Ours: " << title << " (" << rows["gcq"][set]["frames"].get<int64_t>() << " frames)\n\n" << markdown_table(t) << "\n";
    w.report.heading("Ours: " + title);
    w.report.table(t);
  }
}

}  // namespace gcq
