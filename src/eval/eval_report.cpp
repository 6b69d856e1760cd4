// The evaluation's report: its horizon plots (a pure function of metrics.json), the training
// curves, the moving modules' bumps and report.html. evaluate.cpp measures; this writes.
#include "eval_report.h"

#include <cmath>
#include <iostream>
#include <numeric>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/dataset.h"
#include "gcq/eval/map_metrics.h"
#include "gcq/eval/metrics.h"
#include "gcq/models/two_stage.h"
#include "gcq/models/world_model.h"

namespace gcq::detail {

// The run's training curves (metrics.jsonl) as plots; returns the PNGs written.
std::vector<std::pair<std::string, std::string>> training_plots(const std::string& run_dir, const std::string& out_dir) {
  std::vector<std::pair<std::string, std::string>> pngs;
  const std::string path = run_dir + "/metrics.jsonl";
  if (!file_exists(path)) return pngs;
  const auto rows = MetricsLog(path).read();
  PlotSeries psnr_s{"training batch PSNR", {}, {}}, used_s{"distinct base codes (all modules) since the last line", {}, {}};
  PlotSeries dyn_s{"cross-entropy of the next frame's codes", {}, {}};  // a two-stage model's stage two
  for (const auto& r : rows) {
    const double st = r.value("step", 0.0);
    if (r.contains("psnr")) psnr_s.x.push_back(st), psnr_s.y.push_back(r["psnr"].get<double>());
    if (r.contains("codes_used")) used_s.x.push_back(st), used_s.y.push_back(r["codes_used"].get<double>());
    if (r.value("stage", "") == "dynamics") dyn_s.x.push_back(st), dyn_s.y.push_back(r.value("loss", std::nan("")));
  }
  if (dyn_s.x.size() >= 2) {
    plot_lines(out_dir + "/train_dynamics.png", {"Training curve of the dynamics model", "step", "loss", {dyn_s}});
    pngs.emplace_back(out_dir + "/train_dynamics.png", "Training curve of the dynamics model (stage two)");
  }
  if (psnr_s.x.size() >= 2) {
    plot_lines(out_dir + "/train_psnr.png", {"Training curve", "step", "PSNR (dB)", {psnr_s}});
    pngs.emplace_back(out_dir + "/train_psnr.png", "Training curve: PSNR of the training batch");
  }
  if (used_s.x.size() >= 2) {
    plot_lines(out_dir + "/train_code_usage.png", {"Codebook usage during training", "step", "codes", {used_s}});
    pngs.emplace_back(out_dir + "/train_code_usage.png", "Codebook usage over each logging window");
  }
  return pngs;
}

namespace {

// The matched bumps of the moving modules over one held-out episode: one row per module,
// one column per frame (context then prediction), each bump drawn as its N x N activity.
void bump_image(GcqWorldModel& model, const RunConfig& rc, const Episodes& data, int64_t L, const std::string& path) {
  const int64_t S = rc.model.static_modules, Mv = rc.model.moving_modules, n = rc.cann.n;
  const int64_t T = std::min<int64_t>(data.steps(), L + 8);
  auto frames = to_chw(data.frames.narrow(0, 0, 1).narrow(1, 0, T));
  auto actions = data.actions.narrow(0, 0, 1).narrow(1, 0, T - 1);
  auto q = model->forward(frames, actions, L).quant.quantized;  // (1, T, M, D)
  std::vector<torch::Tensor> tiles;
  // Bumps and frames share one square tile: a multiple of the bump's side and the frame's
  // longer side, at least 48 pixels; a non-square frame sits in the middle of its tile.
  const int64_t img = std::max(frames.size(-1), frames.size(-2)), common = std::lcm(n, img),
                side = common * ((48 + common - 1) / common);
  for (int64_t m = 0; m < std::min<int64_t>(Mv, 4); ++m)
    for (int64_t t = 0; t < T; ++t) {
      auto code = q[0][t][S + m].view({n, n});
      tiles.push_back(upscale(colormap(code, 0, std::max(1e-6, code.max().item<double>())), side / n));
    }
  for (int64_t t = 0; t < T; ++t) {
    auto frame = upscale(to_rgb8(to_hwc(frames[0][t])), side / img);
    auto square = torch::full({side, side, 3}, 255, torch::kUInt8);
    square.narrow(0, (side - frame.size(0)) / 2, frame.size(0)).narrow(1, (side - frame.size(1)) / 2, frame.size(1)).copy_(frame);
    tiles.push_back(square);
  }
  save_png(path, tile(tiles, T, 2));
}

}  // namespace

// The horizon plots of an evaluation's metrics (PSNR, SSIM, the dataset's "right" frame
// metrics per set, each beside the repeat-last-frame row; feature distances with their floor):
// a pure function of metrics.json. Returns the feature-distance PNGs with their captions.
std::vector<std::pair<std::string, std::string>> write_eval_plots(const Json& metrics, const Dataset& dataset,
                                                                  const std::string& out_dir) {
  const int64_t H = metrics["horizon"].get<int64_t>();
  std::vector<double> xs(H);
  for (int64_t h = 0; h < H; ++h) xs[h] = static_cast<double>(h + 1);
  std::vector<std::string> rights;  // the dataset's "right" metrics (higher is better)
  for (const auto& m : dataset.frame_metrics())
    if (!is_error_metric(m)) rights.push_back(m);
  PlotSpec psnr_plot{"Prediction PSNR against horizon", "prediction step", "PSNR (dB)", {}};
  PlotSpec ssim_plot{"Prediction SSIM against horizon", "prediction step", "SSIM", {}};
  for (const char* name : {kHeldoutSet, kUnseenSet}) {
    const auto& set = metrics[name];
    psnr_plot.series.push_back({name, xs, set["psnr_p"].get<std::vector<double>>()});
    psnr_plot.series.push_back({std::string(name) + " repeat last frame", xs, set["repeat_last"]["psnr_p"].get<std::vector<double>>()});
    if (set.contains("intended"))
      psnr_plot.series.push_back({std::string(name) + " intended actions", xs, set["intended"]["psnr_p"].get<std::vector<double>>()});
    ssim_plot.series.push_back({name, xs, set["ssim_p"].get<std::vector<double>>()});
    PlotSpec plot{std::string(name) + ": frame metrics against horizon", "prediction step", "fraction of frames", {}};
    for (const auto& m : rights) {
      plot.series.push_back({m, xs, set[m + "_p"].get<std::vector<double>>()});
      plot.series.push_back({m + ", repeat last frame", xs, set["repeat_last"][m + "_p"].get<std::vector<double>>()});
      if (set.contains("intended"))
        plot.series.push_back({m + ", intended actions", xs, set["intended"][m + "_p"].get<std::vector<double>>()});
    }
    if (!rights.empty()) plot_lines(out_dir + "/frames_horizon_" + name + ".png", plot);  // none: an episode folder
  }
  plot_lines(out_dir + "/psnr_horizon.png", psnr_plot);
  plot_lines(out_dir + "/ssim_horizon.png", ssim_plot);
  std::vector<std::pair<std::string, std::string>> fd_pngs;
  if (!metrics[kHeldoutSet].contains("fd")) return fd_pngs;
  for (const auto& [net, first] : metrics[kHeldoutSet]["fd"].items()) {
    const std::vector<double> hx = first["horizons"].get<std::vector<double>>();
    const std::string label = first["label"].get<std::string>();
    PlotSpec plot{label + " of predictions against horizon", "prediction step", label, {}};
    for (const char* name : {kHeldoutSet, kUnseenSet}) {
      const auto& mine = metrics[name]["fd"][net];
      plot.series.push_back({name, hx, mine["fd_p"].get<std::vector<double>>()});
      plot.series.push_back({std::string(name) + " real-vs-real floor", hx, mine["floor_p"].get<std::vector<double>>()});
      plot.series.push_back({std::string(name) + " repeat last frame", hx, mine["fd_repeat_last"].get<std::vector<double>>()});
    }
    const std::string png = out_dir + "/fd_horizon_" + net + ".png";
    plot_lines(png, plot);
    fd_pngs.emplace_back(png, plot.title + " (floor: true frames against true frames of other episodes)");
  }
  return fd_pngs;
}

// report.html of an evaluation: its tables, the plots, prediction strips and bumps drawn with
// the model, and the run's training curves.
void write_eval_report(WorldModel& model, const RunConfig& rc, const Dataset& dataset, const Json& metrics,
                       const std::vector<std::pair<std::string, std::string>>& fd_pngs, const std::string& run_dir,
                       const std::string& out_dir) {
  const int64_t L = rc.eval.context, H = rc.eval.horizon;
  const bool fd = metrics[kHeldoutSet].contains("fd");
  // The report: tables, plots, prediction strips, bump images, training curves.
  HtmlReport report("gcq eval: " + run_dir);
  report.paragraph("PSNR is the mean over images of the per-image PSNR (data range 1). SSIM: Gaussian window 11x11, "
                   "sigma 1.5, K1 = 0.01, K2 = 0.03. Context L = " + std::to_string(L) + " frames, horizon H = " +
                   std::to_string(H) + ".");
  auto pct = [](const Json& v) { return fmt(100 * v.get<double>(), 1) + "%"; };
  // Per dataset metric: in context (reconstruction), at H = 1 and at H.
  const std::string hs = "H=" + std::to_string(H);
  std::vector<std::string> head = {"set", "predictor", "episodes", "PSNRr (dB)", "PSNRp H=1", "PSNRp " + hs};
  for (const auto& f : dataset.frame_metrics()) head.insert(head.end(), {f + " r", f + " H=1", f + " " + hs});
  Table summary = {head};
  for (const char* name : {kHeldoutSet, kUnseenSet}) {
    const auto& m = metrics[name];
    for (const char* row_of : {"model", "intended", "repeat_last"}) {
      const std::string kind = row_of;
      if (kind == "intended" && !m.contains("intended")) continue;
      const bool repeat = kind != "model";  // no reconstruction column
      const auto& p = kind == "model" ? m : m[kind];
      const std::string label = kind == "model"      ? model.label() + ", effective actions"
                                : kind == "intended" ? model.label() + ", intended actions (the model judges moves)"
                                                     : "repeat last frame";
      std::vector<std::string> row = {name, label, std::to_string(m["episodes"].get<int64_t>()),
                                      repeat ? "" : fmt(m["psnr_r"]), fmt(p["psnr_p"][0]), fmt(p["psnr_p"][H - 1])};
      for (const auto& f : dataset.frame_metrics()) {
        const bool error = is_error_metric(f);
        auto cell = [&](const Json& v) { return error ? fmt(100 * v.get<double>(), 3) + "%" : pct(v); };
        row.insert(row.end(), {repeat ? "" : cell(m[f + "_r"]), cell(p[f + "_p"][0]), cell(p[f + "_p"][H - 1])});
      }
      summary.push_back(row);
    }
  }
  const bool map = metrics[kHeldoutSet].contains("map");  // the GCQ codes' figures
  Table map_table = {{"set", "moves exact", "moved axes exact", "stays exact", "single frame = clip code (context)",
                      "single frame = predicted code (beyond context)", "per module: moves exact (moved axes)"}};
  for (const char* name : {kHeldoutSet, kUnseenSet}) {
    if (!map) break;
    const auto& q = metrics[name]["map"];
    std::string per;
    for (const auto& pm : q["per_module"])
      per += (per.empty() ? "" : ", ") + fmt(100 * pm["moves_exact"].get<double>(), 0) + "% (" +
             fmt(100 * pm.value("moved_axes_exact", 0.0), 0) + "%)";
    map_table.push_back({name, pct(q["moves_exact"]), pct(q.value("moved_axes_exact", 0.0)), pct(q["stays_exact"]), pct(q["clip_agreement_context"]),
                         pct(q["clip_agreement_prediction"]), per});
  }
  report.heading("Reconstruction and prediction");
  report.paragraph(dataset.frame_metrics_help() + " Every figure stands next to the repeat-last-frame predictor (the "
                   "last context frame, repeated). Effective actions: a move into a wall is given as a stay. Intended "
                   "actions: the moves the agent chose; the model's move-validity head decides, open loop from the model's "
                   "own state, which of them move the agent.");
  report.table(summary);
  if (map) report.heading("The cognitive map");
  if (map) report.paragraph("Moving modules, each frame's code read on its own: the fraction of steps whose change of reading "
                   "equals the codebook shift of the effective action (moves and stays separately), and the fraction of "
                   "frames whose reading equals the trajectory code of the context match (in context, and beyond it, "
                   "where predictions use those codes).");
  if (map) report.table(map_table);
  if (metrics[kHeldoutSet].contains("full_turn")) {
    const int64_t R = metrics[kHeldoutSet]["full_turn"]["turns"].get<int64_t>();
    report.heading("Prediction through a full turn");
    report.paragraph("From the last context frame, " + std::to_string(R) + " left turns: the last of them shows the "
                     "frame the turn began from, which repeating the last frame gets exactly. Beside it, prediction of "
                     "the episode's own next " + std::to_string(R) + " steps (where the horizon reaches that far).");
    std::vector<std::string> head = {"set", "predictor", "PSNRp half turn", "PSNRp full turn"};
    for (const auto& f : dataset.frame_metrics()) head.insert(head.end(), {f + " half turn", f + " full turn"});
    Table t = {head};
    for (const char* name : {kHeldoutSet, kUnseenSet}) {
      const auto& ft = metrics[name]["full_turn"];
      const auto& m = metrics[name];
      auto row = [&](const std::string& label, const Json& p, int64_t steps) {
        std::vector<std::string> r = {name, label, fmt(p["psnr_p"][steps / 2 - 1]), fmt(p["psnr_p"][steps - 1])};
        for (const auto& f : dataset.frame_metrics()) r.insert(r.end(), {pct(p[f + "_p"][steps / 2 - 1]), pct(p[f + "_p"][steps - 1])});
        t.push_back(r);
      };
      row(model.label() + ", " + std::to_string(R) + " left turns", ft, R);
      row("repeat last frame, the same turns", ft["repeat_last"], R);
      if (H >= R) {
        row(model.label() + ", the episode's own " + std::to_string(R) + " steps", m, R);
        row("repeat last frame, the episode's own steps", m["repeat_last"], R);
      }
    }
    report.table(t);
  }
  if (fd) {
    report.heading("Feature distances");
    report.paragraph("FD-gcqnet is the Frechet distance on the project's own gcqnet-v2 features (Fashion-MNIST-trained; "
                     "see features.h). It is not FID and must not be compared with published FIDs. The floor is the "
                     "distance between true frames and true frames of other episodes, with as many samples.");
    for (const char* name : {kHeldoutSet, kUnseenSet})
      for (auto& [net, m] : metrics[name]["fd"].items()) {
        Table t = {{"horizon", m["label"].get<std::string>() + " p", "floor", "KID p (x1000)", "repeat last frame",
                    "KID repeat last (x1000)"}};
        for (size_t k = 0; k < m["horizons"].size(); ++k)
          t.push_back({std::to_string(m["horizons"][k].get<int64_t>()), fmt(m["fd_p"][k], 3), fmt(m["floor_p"][k], 3),
                       fmt(1000 * m["kid_p"][k].get<double>(), 2) + " +- " + fmt(1000 * m["kid_p_std"][k].get<double>(), 2),
                       fmt(m["fd_repeat_last"][k], 3), fmt(1000 * m["kid_repeat_last"][k].get<double>(), 2)});
        t.push_back({"reconstruction", fmt(m["fd_r"], 3), fmt(m["floor_r"], 3), "", "", ""});
        t.push_back({"uniform noise images", fmt(m["noise"], 3), "", "", "", ""});
        report.table(t, std::string(name) + ", " + net + ", " + std::to_string(m["samples"].get<int64_t>()) + " samples");
      }
    for (const auto& [png, cap] : fd_pngs) report.image(png, cap);
  }
  report.heading("Curves");
  report.image(out_dir + "/psnr_horizon.png", "Prediction PSNR against horizon");
  report.image(out_dir + "/ssim_horizon.png", "Prediction SSIM against horizon");
  for (const std::string name : {kHeldoutSet, kUnseenSet})
    if (file_exists(out_dir + "/frames_horizon_" + name + ".png"))
      report.image(out_dir + "/frames_horizon_" + name + ".png",
                   name + ": the dataset's frame metrics of the predictions and of repeating the last frame");
  if (metrics.contains("inferred_actions")) {
    // A model trained without actions: its inferred actions, and the relabelling every
    // figure above runs through.
    const auto& inf = metrics["inferred_actions"];
    report.heading("Inferred actions");
    report.paragraph(inf["note"].get<std::string>());
    if (inf.contains("heldout_episodes")) {
      Table t = {{"set", "inferred right", "steps"}};
      for (const char* name : {kHeldoutSet, kUnseenSet})
        t.push_back({name, fmt(100 * inf[name].get<double>(), 1) + "%", std::to_string(inf["steps"][name].get<int64_t>())});
      report.table(t);
      Table r = {{"true action", "model's action id"}};
      for (const auto& [name, id] : inf["relabelling"].items()) r.push_back({name, std::to_string(id.get<int64_t>())});
      report.table(r, "the relabelling");
    }
  }
  if (metrics.contains("bits_per_clip")) {
    report.heading("Bits per clip");
    const auto& bits = metrics["bits_per_clip"];
    Table t = {{"clip of T frames", model.label() + (model.gcq() ? " (M log2 K)" : " (T M log2 K)")},
               {std::to_string(L + H), fmt(bits["model"], 0)}};
    if (bits.contains("per_frame_vq")) t[0].push_back("per-frame VQ, same M and K (T M log2 K)"), t[1].push_back(fmt(bits["per_frame_vq"], 0));
    report.table(t);
  }
  report.heading(model.gcq() ? "Predictions and bumps" : "Predictions");
  predict_strips(model, rc, out_dir, 4, L, std::min<int64_t>(H, 16), false, "effective");
  report.image(out_dir + "/predict_heldout.png", "Held-out episodes: top row decoded context then predictions, bottom row ground truth");
  if (GcqWorldModel* gcq = model.gcq()) {
    const auto data = dataset.heldout(false, L + std::min<int64_t>(H, 8), 1);  // what the evaluation itself reads
    bump_image(*gcq, rc, data, L, out_dir + "/bumps.png");
    report.image(out_dir + "/bumps.png", "Matched CANN bumps of the moving modules (rows), frame by frame (columns; the first " +
                                             std::to_string(L) + " matched, the rest shifted by the actions), above the frames");
  }
  const auto curves = training_plots(run_dir, out_dir);
  if (!curves.empty()) report.heading("Training");
  for (const auto& [png, cap] : curves) report.image(png, cap);
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
}

}  // namespace gcq::detail
