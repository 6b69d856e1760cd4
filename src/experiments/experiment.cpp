// gcq experiment: variants, their runs and evaluations, and the tables next to the paper's.
#include "gcq/experiments/experiment.h"

#include "parts.h"

#include <filesystem>
#include <iostream>
#include <sstream>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/data/dataset.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/eval/features.h"
#include "gcq/eval/evaluate.h"
#include "gcq/models/model.h"
#include "gcq/nets/backbones.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/readers.h"
#include "gcq/train/train.h"

namespace gcq {

namespace fs = std::filesystem;

namespace {

std::vector<Variant> codes_variants(bool) {
  return {{"fixed", "fixed codes (the method)", {{"model", {{"codes", "fixed"}}}}, 0},
          {"learnable-codes", "learnable codes (Eq. 12)", {{"model", {{"codes", "learnable"}}}}, 1},
          {"learnable-scale", "learnable action scale", {{"model", {{"action_scale", "learnable"}}}}, 2}};
}

std::vector<Variant> noise_variants(bool) {
  std::vector<Variant> v;
  for (int p : {0, 1, 2, 4, 8, 16})
    v.push_back({"noise-" + std::to_string(p), std::to_string(p) + " %", {{"train", {{"action_noise", p / 100.0}}}}, double(p)});
  return v;
}

// Training without actions (docs/unknown_actions.md): GCQ with the episodes' actions, GCQ
// inferring them, and the LAPO-style baseline.
std::vector<Variant> actions_variants(bool) {
  return {{"given", "GCQ, actions given", Json::object(), 0},
          {"none", "GCQ, no actions (inferred)", {{"data", {{"actions", "none"}}}}, 1},
          {"lapo", "LAPO-style baseline, no actions", {{"model", {{"kind", "lapo"}}}, {"data", {{"actions", "none"}}}}, 2}};
}

std::vector<Variant> scaling_variants(bool full) {
  std::vector<Variant> v = {
      {"small", "small (width 64, depth 2)", {{"model", {{"width", 64}, {"depth", 2}, {"heads", 2}}}}, 0},
      {"default", "default (width 128, depth 3)", {{"model", {{"width", 128}, {"depth", 3}, {"heads", 4}}}}, 0},
      {"large", "large (width 192, depth 4)", {{"model", {{"width", 192}, {"depth", 4}, {"heads", 4}}}}, 0}};
  if (full) v.push_back({"xl", "xl (width 256, depth 6)", {{"model", {{"width", 256}, {"depth", 6}, {"heads", 8}}}}, 0});
  return v;
}

}  // namespace

namespace experiment_parts {

void train_variant(const Json& cfg, const std::string& dir) {
  const bool have = file_exists(dir + "/checkpoint.pt");
  std::cerr << "gcq experiment: " << (have ? "resuming " : "training ") << dir << "\n";
  try {
    train_world_model(cfg, dir, have);
  } catch (const Interrupted& e) {
    throw Interrupted(e.signal(), std::string(e.what()) + " (the same gcq experiment command goes on from there)");
  }
}

bool newer(const std::string& a, const std::string& b) {
  return file_exists(a) && file_exists(b) && fs::last_write_time(a) >= fs::last_write_time(b);
}

Json eval_cached(const std::string& run, const std::string& out_dir, const Json& eval_cfg) {
  const auto path = out_dir + "/metrics.json";
  if (newer(path, run + "/checkpoint.pt")) {
    auto m = load_json(path);
    if (m.contains("experiment_eval") && m["experiment_eval"] == eval_cfg && m.contains(kUnseenSet)) return m;
  }
  std::cerr << "gcq experiment: evaluating " << run << " into " << out_dir << "\n";
  auto m = evaluate_world_model(run, out_dir, {{"eval", eval_cfg}});
  m["experiment_eval"] = eval_cfg;
  save_json(path, m);
  return m;
}

}  // namespace experiment_parts

using namespace experiment_parts;

namespace {

double mean(const Json& a, int64_t upto = -1) {
  double s = 0;
  const int64_t n = upto > 0 ? std::min<int64_t>(upto, a.size()) : static_cast<int64_t>(a.size());
  for (int64_t i = 0; i < n; ++i) s += a[i].get<double>();
  return n > 0 ? s / n : std::nan("");
}

// The numbers a row shows, from one evaluation set.
Json summarize(const Json& m, const std::string& set) {
  const auto& s = m[set];
  Json out = {{"psnr_r", s["psnr_r"]},
              {"ssim_r", s["ssim_r"]},
              {"psnr_p_mean", mean(s["psnr_p"])},
              {"psnr_p_last", s["psnr_p"].back()},
              {"ssim_p_mean", mean(s["ssim_p"])},
              {"agent_p_mean", mean(s["agent_accuracy_p"])},
              {"agent_p_last", s["agent_accuracy_p"].back()}};
  if (s.contains("codes_used")) out["codes_used"] = s["codes_used"];  // models with GCQ codes
  if (m.contains("inferred_actions") && m["inferred_actions"].contains(set))  // trained without actions
    out["inferred_actions"] = m["inferred_actions"][set];
  if (s.contains("goal_accuracy_p")) out["goal_p_mean"] = mean(s["goal_accuracy_p"]);
  if (s.contains("map")) out["moves_exact"] = s["map"]["moves_exact"];
  if (s.contains("fd") && s["fd"].contains(kGcqNetName)) {
    const auto& f = s["fd"][kGcqNetName];
    out["fd_p_mean"] = mean(f["fd_p"]);
    out["floor_p_mean"] = mean(f["floor_p"]);
    out["fd_r"] = f["fd_r"];
    out["floor_r"] = f["floor_r"];
  }
  return out;
}


// The mean and the sample standard deviation over seeds of every number of the summaries.
Json over_seeds(const std::vector<Json>& runs, Json* sd) {
  Json mean_of = Json::object();
  *sd = Json::object();
  for (const auto& [key, first] : runs.front().items()) {
    if (!first.is_number()) continue;
    double sum = 0, sq = 0;
    for (const auto& r : runs) sum += r[key].get<double>();
    const double m = sum / static_cast<double>(runs.size());
    for (const auto& r : runs) sq += (r[key].get<double>() - m) * (r[key].get<double>() - m);
    mean_of[key] = m;
    (*sd)[key] = runs.size() > 1 ? std::sqrt(sq / static_cast<double>(runs.size() - 1)) : 0.0;
  }
  return mean_of;
}

// A row per variant: what it is, then the summary of one evaluation set; "mean ± sd" over the
// variant's seeds when it has several.
Table variant_table(const std::vector<Variant>& vs, const Json& results, const std::string& set, const std::string& axis,
                    int64_t H) {
  Table t = {{axis, "params", "seeds", "PSNRr (dB)", "PSNRp mean 1.." + std::to_string(H) + " (dB)",
              "PSNRp H=" + std::to_string(H), "FD-gcqnet p (mean)", "floor", "agent acc. p (mean)", "goal acc. p (mean)",
              "moves exact", "codes used"}};
  // A column of the actions inferred where some variant trained without them.
  bool inferred = false;
  for (const auto& v : vs) inferred |= results["variants"][v.id][set].contains("inferred_actions");
  if (inferred) t[0].insert(t[0].begin() + 3, "actions inferred");
  for (const auto& v : vs) {
    const auto& r = results["variants"][v.id];
    const auto& s = r[set];
    const Json sd = r.contains(set + "_sd") ? r[set + "_sd"] : Json::object();
    const bool spread = r.value("seeds", 1) > 1;
    auto cell = [&](const char* k, int digits, double scale, const char* unit) -> std::string {
      if (!s.contains(k)) return "n/a";
      std::string c = fmt(scale * s[k].get<double>(), digits);
      if (spread && sd.contains(k)) c += " ± " + fmt(scale * sd[k].get<double>(), digits);
      return c + unit;
    };
    t.push_back({v.label, std::to_string(r["parameters"].get<int64_t>()), std::to_string(r.value("seeds", 1)),
                 cell("psnr_r", 2, 1, ""), cell("psnr_p_mean", 2, 1, ""), cell("psnr_p_last", 2, 1, ""),
                 cell("fd_p_mean", 3, 1, ""), cell("floor_p_mean", 3, 1, ""), cell("agent_p_mean", 1, 100, "%"),
                 cell("goal_p_mean", 1, 100, "%"), cell("moves_exact", 1, 100, "%"), cell("codes_used", 0, 1, "")});
    if (inferred) t.back().insert(t.back().begin() + 3, s.contains("inferred_actions") ? cell("inferred_actions", 1, 100, "%") : "given");
  }
  return t;
}

}  // namespace

namespace experiment_parts {

std::string pct(const Json& v) { return fmt(100 * v.get<double>(), 1) + "%"; }
std::string num(const Json& j, const char* k, int d) { return j.contains(k) ? fmt(j[k].get<double>(), d) : "n/a"; }

void add_markdown(HtmlReport& report, const std::string& text) {
  std::istringstream in(text);
  std::string line;
  Table rows;
  auto flush = [&] {
    if (!rows.empty()) report.table(rows);
    rows.clear();
  };
  while (std::getline(in, line)) {
    if (line.rfind("|", 0) == 0) {
      if (line.rfind("|---", 0) == 0) continue;
      std::vector<std::string> cells;
      std::string cell;
      for (size_t i = 1; i < line.size(); ++i) {
        if (line[i] == '|') {
          cells.push_back(cell.substr(cell.find_first_not_of(' ') == std::string::npos ? 0 : cell.find_first_not_of(' ')));
          while (!cells.back().empty() && cells.back().back() == ' ') cells.back().pop_back();
          cell.clear();
        } else {
          cell += line[i];
        }
      }
      if (!rows.empty() && rows[0].size() != cells.size()) flush();
      rows.push_back(cells);
    } else {
      flush();
      if (!line.empty()) report.paragraph(line);
    }
  }
  flush();
}

int64_t run_parameters(const std::string& run) {
  auto model = load_model(run, nullptr, /*fitted_head=*/false, torch::kCPU);
  return parameter_count(model->module());
}

}  // namespace experiment_parts

void Writeup::emit_tables() {
  md << "## Ours: held-out episodes of the training worlds\n\n" << markdown_table(held) << "\n## Ours: unseen worlds\n\n"
     << markdown_table(unseen);
  report.heading("Held-out episodes of the training worlds");
  report.table(held);
  report.heading("Unseen worlds");
  report.table(unseen);
}

namespace {

// init-length: the model evaluated at several context lengths L.
void init_length_sweep(const std::string& run, const std::string& out, const Json& cfg, int64_t H, const Experiment& ex,
                       Writeup& w) {
  Json eval_cfg = cfg["eval"];
  PlotSpec psnr_plot{"Prediction PSNR", ex.axis, "PSNR (dB)", {}}, fd_plot{"FD-gcqnet of predictions", ex.axis, "FD-gcqnet", {}};
  {
    w.held = w.unseen = Table{{"context frames L", "PSNRp mean 1.." + std::to_string(H) + " (dB)", "SSIMp mean",
                           "FD-gcqnet p (mean)", "floor", "agent acc. p (mean)"}};
    for (const char* set : {kHeldoutSet, kUnseenSet}) {
      psnr_plot.series.push_back({set, {}, {}});
      fd_plot.series.push_back({set, {}, {}});
    }
    for (int64_t L : {1, 2, 4, 8, 16}) {
      eval_cfg["context"] = L;
      auto m = eval_cached(run, out + "/eval-L" + std::to_string(L), eval_cfg);
      int k = 0;
      for (const char* set : {kHeldoutSet, kUnseenSet}) {
        auto s = summarize(m, set);
        w.results["variants"]["L" + std::to_string(L)][set] = s;
        (k == 0 ? w.held : w.unseen)
            .push_back({std::to_string(L), num(s, "psnr_p_mean"), num(s, "ssim_p_mean", 3), num(s, "fd_p_mean", 3),
                        num(s, "floor_p_mean", 3), pct(s["agent_p_mean"])});
        psnr_plot.series[k].x.push_back(double(L)), psnr_plot.series[k].y.push_back(s["psnr_p_mean"]);
        if (s.contains("fd_p_mean")) fd_plot.series[k].x.push_back(double(L)), fd_plot.series[k].y.push_back(s["fd_p_mean"]);
        ++k;
      }
    }
  }
  w.plots = {psnr_plot, fd_plot};
}

// pred-length: the model's predictions read at several prediction steps.
void pred_length_sweep(const std::string& run, const std::string& out, const Json& cfg, int64_t H, const Experiment& ex,
                       Writeup& w) {
  PlotSpec psnr_plot{"Prediction PSNR", ex.axis, "PSNR (dB)", {}}, fd_plot{"FD-gcqnet of predictions", ex.axis, "FD-gcqnet", {}};
  {
    auto m = eval_cached(run, out + "/eval", cfg["eval"]);
    const std::vector<int64_t> hs = {1, 2, 4, 8, 16, 32};
    for (int k = 0; k < 2; ++k) {
      const std::string set = k == 0 ? kHeldoutSet : kUnseenSet;
      const auto& s = m[set];
      Table t = {{"prediction step", "PSNRp (dB)", "SSIMp", "agent acc. p", "FD-gcqnet p", "floor", "KID p (x1000)"}};
      PlotSeries ps{set, {}, {}}, fs_{set, {}, {}}, fl{set + " floor", {}, {}};
      for (size_t i = 0; i < hs.size(); ++i) {
        const int64_t h = hs[i];
        if (h > H) continue;
        std::vector<std::string> row = {std::to_string(h), fmt(s["psnr_p"][h - 1]), fmt(s["ssim_p"][h - 1], 3),
                                        pct(s["agent_accuracy_p"][h - 1])};
        Json rec = {{"psnr_p", s["psnr_p"][h - 1]}, {"ssim_p", s["ssim_p"][h - 1]}, {"agent_p", s["agent_accuracy_p"][h - 1]}};
        if (s.contains("fd") && s["fd"].contains(kGcqNetName)) {
          const auto& f = s["fd"][kGcqNetName];
          const auto& fh = f["horizons"];
          for (size_t j = 0; j < fh.size(); ++j)
            if (fh[j] == h) {
              row.insert(row.end(), {fmt(f["fd_p"][j], 3), fmt(f["floor_p"][j], 3),
                                     fmt(1000 * f["kid_p"][j].get<double>(), 2) + " +- " +
                                         fmt(1000 * f["kid_p_std"][j].get<double>(), 2)});
              rec["fd_p"] = f["fd_p"][j], rec["floor_p"] = f["floor_p"][j];
              fs_.x.push_back(double(h)), fs_.y.push_back(f["fd_p"][j]);
              fl.x.push_back(double(h)), fl.y.push_back(f["floor_p"][j]);
            }
        }
        while (row.size() < t[0].size()) row.push_back("n/a");
        t.push_back(row);
        w.results["variants"]["h" + std::to_string(h)][set] = rec;
        ps.x.push_back(double(h)), ps.y.push_back(s["psnr_p"][h - 1]);
      }
      (k == 0 ? w.held : w.unseen) = t;
      psnr_plot.series.push_back(ps);
      fd_plot.series.push_back(fs_);
      fd_plot.series.push_back(fl);
    }
    if (file_exists(out + "/eval/predict_heldout.png")) w.report.image(out + "/eval/predict_heldout.png", "Predictions");
  }
  w.plots = {psnr_plot, fd_plot};
}

// An experiment over one trained model (opt.run_dir, or trained into out/base): its sweep.
void single_model_sweep(const ExperimentOptions& opt, const Experiment& ex, const Json& cfg, const std::string& out,
                        int64_t H, Writeup& w) {
  std::string run = opt.run_dir;
  if (run.empty()) {
    run = out + "/base";
    train_variant(cfg, run);
  } else {
    GCQ_CHECK(file_exists(run + "/checkpoint.pt"), "gcq experiment",
              run << "/checkpoint.pt: no trained run (train one with gcq train)");
  }
  w.results["run"] = run;
  w.results["parameters"] = run_parameters(run);
  ex.sweep(run, out, cfg, H, ex, w);
  w.md << "Model: " << run << " (" << w.results["parameters"].get<int64_t>() << " parameters).\n\n";
  w.emit_tables();
}

// codes, action-noise, scaling: one trained model per variant, evaluated (and, for scaling,
// planned with), then tabulated against the variants' axis.
void per_variant_runs(const ExperimentOptions& opt, const Experiment& ex, const std::vector<Variant>& vs, const Json& cfg,
                      const std::string& out, int64_t H, Writeup& w) {
  // One trained model per variant.
  PlotSpec curves{"Training curves", "step", "training batch PSNR (dB)", {}};
  GCQ_CHECK(opt.seeds >= 1, "gcq experiment", "--seeds " << opt.seeds << ": expected 1 or more");
  for (const auto& v : vs) {
    Json vcfg = cfg;
    schema().merge(vcfg, v.overrides, "experiment variant " + v.id);
    // Seed k trains with train.seed + k into VARIANT (k = 0) or VARIANT-seedK.
    const int64_t first_seed = vcfg["train"]["seed"].get<int64_t>();
    std::vector<Json> sets[2];
    Json r = {{"label", v.label}, {"overrides", v.overrides}, {"seeds", opt.seeds}, {"runs", Json::array()}};
    for (int64_t k = 0; k < opt.seeds; ++k) {
      Json scfg = vcfg;
      scfg["train"]["seed"] = first_seed + k;
      const std::string dir = out + "/" + v.id + (k == 0 ? "" : "-seed" + std::to_string(k));
      train_variant(scfg, dir);
      auto m = eval_cached(dir, dir + "/eval", scfg["eval"]);
      Json one = {{"run", dir}, {"seed", first_seed + k}};
      one[kHeldoutSet] = summarize(m, kHeldoutSet);
      one[kUnseenSet] = summarize(m, kUnseenSet);
      sets[0].push_back(one[kHeldoutSet]);
      sets[1].push_back(one[kUnseenSet]);
      if (ex.after_eval) ex.after_eval(opt, dir, one);
      r["runs"].push_back(one);
      if (k > 0) continue;
      // The first seed's training curve, parameters, plans and learned scale stand for the variant.
      r["parameters"] = run_parameters(dir);
      for (const auto& [key, value] : one.items())
        if (key != kHeldoutSet && key != kUnseenSet && key != "run" && key != "seed") r[key] = value;
      const auto log = MetricsLog(dir + "/metrics.jsonl").read();
      PlotSeries c{v.id, {}, {}};
      for (const auto& row : log) c.x.push_back(row["step"].get<double>()), c.y.push_back(row["psnr"].get<double>());
      curves.series.push_back(c);
      if (v.overrides.contains("model") && v.overrides["model"].contains("action_scale")) {
        // The scale the variant learned (mean over the moving modules), from its last log line.
        if (!log.empty() && log.back().contains("action_scale_moving")) r["learned_action_scale"] = log.back()["action_scale_moving"];
      }
    }
    for (int i = 0; i < 2; ++i) {
      const std::string set = i == 0 ? kHeldoutSet : kUnseenSet;
      Json sd;
      r[set] = over_seeds(sets[i], &sd);
      r[set + "_sd"] = sd;
    }
    w.results["variants"][v.id] = r;
  }
  w.plots.push_back(curves);
  w.held = variant_table(vs, w.results, kHeldoutSet, ex.axis, H);
  w.unseen = variant_table(vs, w.results, kUnseenSet, ex.axis, H);
  w.emit_tables();
  if (ex.write_more) ex.write_more(ex, vs, w);
}

// scaling: each variant also plans (greedy, sight, lrta), cached in DIR/<variant>/plan.
void plan_variant(const ExperimentOptions& opt, const std::string& dir, Json& r) {
  const int64_t pairs = opt.preset == "full" ? 100 : 20;
  Json pm;
  const auto pdir = dir + "/plan";
  const std::vector<std::string> planners = {"greedy", "sight", "lrta"};
  auto cached = [&] {
    if (!newer(pdir + "/metrics.json", dir + "/checkpoint.pt")) return false;
    pm = load_json(pdir + "/metrics.json");
    if (pm.value("pairs", 0) != pairs) return false;
    for (const auto& p : planners)
      if (!pm[kUnseenSet].contains(p)) return false;
    return true;
  };
  if (!cached()) {
    std::cerr << "gcq experiment: planning with " << dir << "\n";
    pm = evaluate_planning(dir, pdir, pairs, planners, PlanOptions{"", 200});
    pm["pairs"] = pairs;
    save_json(pdir + "/metrics.json", pm);
  }
  for (const char* set : {kTrainingWorldsSet, kUnseenSet})
    for (const auto& planner : planners) r["planning"][set][planner] = pm[set][planner]["success"];
  r["planning"]["pairs"] = pairs;
}

// codes: the scale the learnable-scale variant learned.
void write_learned_scale(const Experiment&, const std::vector<Variant>& vs, Writeup& w) {
  for (const auto& v : vs)
    if (w.results["variants"][v.id].contains("learned_action_scale"))
      w.md << "\nLearned action scale (" << v.id << ", mean over moving modules): "
           << fmt(w.results["variants"][v.id]["learned_action_scale"].get<double>(), 3) << " moves per action (1 = the method).\n";
}

// Prediction PSNR and FD-gcqnet (held-out episodes) against the variants' x: their position
// on the axis, or (by_parameters) their parameter count.
void variant_plots(const Experiment& ex, const std::vector<Variant>& vs, Writeup& w, bool by_parameters) {
  const std::string x_axis = by_parameters ? "parameters" : ex.axis;
  PlotSpec fdp{"FD-gcqnet of predictions (held-out episodes)", x_axis, "FD-gcqnet", {{"FD-gcqnet p", {}, {}}, {"floor", {}, {}}}};
  PlotSpec pp{"Prediction PSNR (held-out episodes)", x_axis, "PSNR (dB)", {{"PSNRp mean", {}, {}}}};
  for (const auto& v : vs) {
    const auto& r = w.results["variants"][v.id];
    const double x = by_parameters ? double(r["parameters"].get<int64_t>()) : v.x;
    const auto& s = r[kHeldoutSet];
    pp.series[0].x.push_back(x), pp.series[0].y.push_back(s["psnr_p_mean"]);
    if (s.contains("fd_p_mean")) {
      fdp.series[0].x.push_back(x), fdp.series[0].y.push_back(s["fd_p_mean"]);
      fdp.series[1].x.push_back(x), fdp.series[1].y.push_back(s["floor_p_mean"]);
    }
  }
  w.plots.push_back(pp);
  if (!fdp.series[0].x.empty()) w.plots.push_back(fdp);
}

void write_noise_plots(const Experiment& ex, const std::vector<Variant>& vs, Writeup& w) { variant_plots(ex, vs, w, false); }

// scaling: the planning table, and the plots against parameter count.
void write_scaling(const Experiment& ex, const std::vector<Variant>& vs, Writeup& w) {
  const int64_t pairs = w.results["variants"][vs[0].id]["planning"]["pairs"];
  Table t = {{"model", "params"}};
  for (const char* pl : {"greedy", "sight", "lrta"})
    t[0].push_back(std::string(pl) + ": training worlds"), t[0].push_back(std::string(pl) + ": unseen");
  for (const auto& v : vs) {
    const auto& r = w.results["variants"][v.id];
    const auto& p = r["planning"];
    t.push_back({v.label, std::to_string(r["parameters"].get<int64_t>())});
    for (const char* pl : {"greedy", "sight", "lrta"})
      for (const char* set : {kTrainingWorldsSet, kUnseenSet})
        t.back().push_back(std::to_string(p[set][pl].get<int64_t>()) + "/" + std::to_string(pairs));
  }
  w.md << "\n## Ours: planning success (goals in training worlds / unseen worlds)\n\n" << markdown_table(t);
  w.report.heading("Planning success");
  w.report.table(t);
  variant_plots(ex, vs, w, true);
}

// The paper's figures, the plots and the three output files.
std::string finish_writeup(const Experiment& ex, const std::string& out, Writeup& w) {
  w.md << "\n## The paper's figures (its datasets and model sizes, not this run)\n\n" << ex.paper;
  w.report.heading("The paper's figures (its datasets and model sizes, not this run)");
  add_markdown(w.report, ex.paper);
  int k = 0;
  w.report.heading("Plots");
  for (auto& p : w.plots) {
    bool any = false;
    for (const auto& s : p.series) any = any || s.x.size() >= 1;
    if (!any) continue;
    const auto png = out + "/plot" + std::to_string(k++) + ".png";
    plot_lines(png, p);
    w.report.image(png, p.title);
  }
  w.report.json(w.results, "results.json");
  save_json(out + "/results.json", w.results);
  const auto text = w.md.str();
  atomic_write(out + "/results.md", [&](std::ostream& o) { o << text; });
  w.report.write(out + "/report.html");
  return text;
}

}  // namespace

// Every experiment, in the order `gcq experiment --help` lists them. Adding one: its variants
// (or its sweep) and write-up parts above, and one line here.
const std::vector<Experiment>& experiment_registry() {
  static const std::vector<Experiment> e = {
      {"codes", "Fixed vs learnable codes (Table 2) and a learnable action scale", "variant",
       "| Paper (Table 2; Google Street View, ViT 128x128, 112M parameters) | FIDp | PSNRp (dB) |\n"
       "|---|---|---|\n| fixed codes | 43.41 | 27.77 |\n| learnable codes | 47.76 | 24.48 |\n"
       "| learnable action scale (rebuttal: the same figures as learnable codes) | 47.76 | 24.48 |\n",
       200, codes_variants, nullptr, nullptr, write_learned_scale},
      {"init-length", "Prediction quality against initialization length (Fig. 4C)", "context frames L",
       "The paper (Fig. 4C, Google Street View) shows prediction quality flat over the number of context frames; "
       "its text gives no numbers, so none are quoted here.\n",
       300, nullptr, init_length_sweep, nullptr, nullptr},
      {"pred-length", "Prediction quality against prediction length (Fig. 4D)", "prediction step",
       "| Paper (rebuttal; Google Street View) FIDp at step | 1 | 2 | 4 | 8 | 16 | 32 |\n|---|---|---|---|---|---|---|\n"
       "| VQ+UNet (96M) | 51 | 78 | 115 | 149 | 159 | 164 |\n| VQ+Transformer (121M) | 61 | 64 | 71 | 79 | 88 | 111 |\n"
       "| GCQ (112M) | 42 | 44 | 43 | 44 | 44 | 44 |\n\n"
       "The two-stage baselines' rows come with the baselines (not built yet).\n",
       300, nullptr, pred_length_sweep, nullptr, nullptr},
      {"action-noise", "Action-label noise (rebuttal)", "label noise (%)",
       "| Paper (rebuttal; Google Street View) | 1 % | 2 % | 4 % | 8 % | 16 % |\n|---|---|---|---|---|---|\n"
       "| FIDp | 44 | 44 | 46 | 52 | 58 |\n",
       150, noise_variants, nullptr, nullptr, write_noise_plots},
      {"scaling", "Model-size scaling (Fig. 4A/B) and planning (rebuttal)", "model",
       "| Paper (rebuttal; 2D maze planning success of 100) | 542M | 307M | 140M |\n|---|---|---|---|\n"
       "| seen goals | 97 | 93 | 68 |\n| unseen goals | 91 | 88 | 65 |\n\n"
       "Fig. 4A/B show prediction quality improving with model size; the text gives no numbers.\n",
       200, scaling_variants, nullptr, plan_variant, write_scaling},
      {"actions", "Training without actions: GCQ inferring them, beside GCQ with them and a LAPO-style baseline",
       "variant",
       "The paper leaves training without action labels to future work; LAPO (Schmidt & Jiang, 2024) reports no "
       "figures on these worlds, so none are quoted here.\n",
       300, actions_variants, nullptr, nullptr, nullptr},
      {"compare", "GCQ against the two-stage world models VQ+UNet and VQ+Transformer (method §7)", "model",
       "| Paper (rebuttal; Google Street View) FIDp at step | 1 | 2 | 4 | 8 | 16 | 32 |\n|---|---|---|---|---|---|---|\n"
       "| VQ+UNet (96M) | 51 | 78 | 115 | 149 | 159 | 164 |\n| VQ+Transformer (121M) | 61 | 64 | 71 | 79 | 88 | 111 |\n"
       "| GCQ (112M) | 42 | 44 | 43 | 44 | 44 | 44 |\n",
       300, nullptr, nullptr, nullptr, nullptr, compare_world_models, 128},
      {"static", "GCQ against VQ-VAE and FSQ on single frames at equal bits per image (T = 1)", "quantizer",
       "The paper (appendix) compares per-frame quantization against the bump codebook with VQ-VAE on ImageNet and "
       "reports \"minimal degradation\"; the text gives no numbers, so none are quoted here.\n",
       300, nullptr, nullptr, nullptr, nullptr, static_quantizers, 0},
  };
  return e;
}

namespace {

const Experiment& find_experiment(const std::string& name) {
  if (const auto* e = find_entry(experiment_registry(), name)) return *e;
  fail("gcq experiment", "unknown experiment '" + name + "' (known: " + join_names(experiment_names()) + ")");
}

}  // namespace

const std::vector<std::string>& experiment_names() {
  static const auto names = entry_names(experiment_registry());
  return names;
}

Json experiment_base_config(const std::string& name, const std::string& preset) {
  const auto& ex = find_experiment(name);
  GCQ_CHECK(preset == "quick" || preset == "full", "gcq experiment", "--preset must be quick or full, got '" << preset << "'");
  Json cfg = schema().defaults();
  Json over;
  if (preset == "quick") {
    // About 30 minutes or less on 2 cores in all: few steps, shorter evaluations.
    over = {{"train", {{"steps", ex.quick_steps}, {"checkpoint_every", 50}}},
            {"eval", {{"episodes", 32}, {"horizon", 32}, {"fd_episodes", 128}}}};
  } else {
    // pred-length reads steps 1 .. 32 (the rebuttal's table); the others predict 128 steps.
    over = {{"eval", {{"episodes", 64}, {"horizon", ex.sweep == pred_length_sweep ? 32 : 128}, {"fd_episodes", 256}}}};
  }
  if (ex.horizon > 0) over["eval"]["horizon"] = ex.horizon;
  schema().merge(cfg, over, "experiment preset " + preset);
  return cfg;
}

Json run_experiment(const ExperimentOptions& opt, const Json& cfg) {
  experiment_base_config(opt.name, opt.preset);  // validates name and preset
  const auto& ex = find_experiment(opt.name);
  const std::string out = opt.out_dir.empty() ? "runs/experiments/" + opt.name + "-" + opt.preset : opt.out_dir;
  make_dirs(out);
  const RunLock lock(out, "gcq experiment");  // one experiment a folder; its runs lock their own
  const RunConfig rc = run_config(cfg);
  const int64_t H = rc.eval.horizon;
  Writeup w{{{"experiment", opt.name}, {"title", ex.title}, {"preset", opt.preset}, {"variants", Json::object()}},
            HtmlReport("gcq experiment " + opt.name + " (" + opt.preset + "): " + ex.title), {}, {}, {}, {}};
  w.md << "# " << ex.title << "\n\n`gcq experiment " << opt.name << " --preset " << opt.preset << "`, dataset " << rc.data.name << " ("
       << rc.data.frame_width() << "x" << rc.data.frame_height() << " px frames), "
       << rc.train.steps << " training steps per model. PSNR: mean over images of the per-image PSNR.";
  if (ex.whole != static_quantizers)
    w.md << " FD-gcqnet: Frechet distance on the project's " << kGcqNetName << " features (not FID; not comparable with the paper's "
         << "FIDs), with the real-vs-real floor.";
  w.md << "\n\n";
  if (ex.whole) ex.whole(opt, ex, cfg, out, H, w);
  else if (ex.sweep) single_model_sweep(opt, ex, cfg, out, H, w);
  else per_variant_runs(opt, ex, ex.variants(opt.preset == "full"), cfg, out, H, w);
  const auto text = finish_writeup(ex, out, w);
  std::cout << text << "\nwrote " << out << "/results.md, results.json and report.html\n";
  return w.results;
}

}  // namespace gcq
