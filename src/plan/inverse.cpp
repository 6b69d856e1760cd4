// Inverse modeling: actions recovered from codes, and action transfer.
#include "gcq/plan/inverse.h"

#include <cmath>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/dataset.h"
#include "gcq/models/world_model.h"
#include "gcq/plan/code_state.h"
#include "gcq/plan/readers.h"
#include "gcq/quantizers/gcq.h"

namespace gcq {

torch::Tensor recover_actions(const Codebook& codebook, const ActionMap& map, const torch::Tensor& codes) {
  GCQ_CHECK(codes.dim() == 2 && codes.size(1) == map.num_modules(), "gcq::recover_actions",
            "codes must be (T, M = " << map.num_modules() << "), got " << shape_str(codes.sizes()));
  const auto modules = map.moving_modules();
  const auto disp = map.displacements();
  const int64_t T = codes.size(0), stay = stay_action(disp);
  auto out = torch::zeros({std::max<int64_t>(T - 1, 0)}, torch::kInt64);
  for (int64_t t = 0; t + 1 < T; ++t) {
    const CodeState a = state_of(codes[t], modules), b = state_of(codes[t + 1], modules);
    out[t] = difference_action(codebook, map, disp, modules, a, b, stay);
  }
  return out;
}

Json evaluate_inverse(const std::string& run_dir, const std::string& out_dir, int64_t episodes) {
  const char* op = "gcq inverse";
  GCQ_CHECK(episodes >= 2, op, "--episodes must be >= 2 (one sequence gives the actions, another receives them), got "
                                   << episodes);
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  torch::NoGradGuard no_grad;
  const RunConfig rc = run_config(cfg);
  GCQ_CHECK(rc.data.actions == "given", op,
            run_dir << " was trained without actions (data.actions none): gcq eval scores the actions it infers "
                       "(inferred_actions in its metrics.json)");
  const auto dataset = make_dataset(rc);
  const auto map = model_action_map(*dataset, rc.model);
  const auto names = dataset->action_names();
  const auto& cb = model->quantizer().codebook();
  make_dirs(out_dir);
  Json metrics = {{"run", run_dir}, {"actions", names},
                  {"confusion", "rows: true effective action, columns: recovered"}};
  for (bool unseen : {false, true}) {
    const auto data = dataset->heldout(unseen, 0, episodes);
    const int64_t E = std::min<int64_t>(episodes, data.episodes()), A = map.num_actions();
    auto confusion = torch::zeros({A, A}, torch::kInt64);
    std::vector<torch::Tensor> recovered;
    // Against the intended actions (where the data knows them): a move that moved is
    // identifiable and must be recovered; a blocked move shows no change, and the model reports
    // it as such when it recovers no move and its head judges the intended move blocked from
    // the frame's codes (the steps without a visible move are "stay, or one of the moves the
    // head judges blocked").
    const bool intended = data.intended.defined();
    const bool judges = intended && model->validity();
    const int64_t stay = stay_action(map.displacements());
    double moved_n = 0, moved_ok = 0, blocked_n = 0, blocked_stay = 0, blocked_reported = 0, stays_n = 0, stays_ok = 0;
    double still_n = 0, still_set = 0;  // steps recovered as no move; the size of their set of candidates
    for (int64_t e = 0; e < E; ++e) {
      auto codes = frame_codes(model, data.frames[e]);
      auto r = recover_actions(cb, map, codes);
      recovered.push_back(r);
      auto truth = data.actions[e];
      for (int64_t t = 0; t < r.size(0); ++t) confusion[truth[t].item<int64_t>()][r[t].item<int64_t>()] += 1;
      if (!intended) continue;
      torch::Tensor blocked_judged;  // (T-1, A): the head judges the action blocked before step t
      if (judges) {
        auto head = model->validity();
        const int64_t S = head->static_modules();
        auto before = codes.narrow(0, 0, codes.size(0) - 1);
        blocked_judged = head->all_actions(before.narrow(1, 0, S), before.select(1, S)) <= 0;
      }
      for (int64_t t = 0; t < r.size(0); ++t) {
        const int64_t i = data.intended[e][t].item<int64_t>(), f = truth[t].item<int64_t>(), got = r[t].item<int64_t>();
        if (got == stay) {
          still_n += 1;
          still_set += 1 + (judges ? (blocked_judged[t].sum().item<double>() - blocked_judged[t][stay].item<double>()) : 0);
        }
        if (i == stay) {
          stays_n += 1;
          stays_ok += got == stay;
        } else if (f == i) {
          moved_n += 1;
          moved_ok += got == i;
        } else {
          blocked_n += 1;
          blocked_stay += got == stay;
          blocked_reported += got == stay && judges && blocked_judged[t][i].item<bool>();
        }
      }
    }
    const double correct = confusion.diagonal().sum().item<double>(), total = confusion.sum().item<double>();
    const double moves_total = confusion.slice(0, 1).sum().item<double>();
    const double moves_correct = confusion.diagonal().slice(0, 1).sum().item<double>();
    Json conf = Json::array();
    for (int64_t i = 0; i < A; ++i) {
      Json row = Json::array();
      for (int64_t j = 0; j < A; ++j) row.push_back(confusion[i][j].item<int64_t>());
      conf.push_back(row);
    }
    const std::string set = eval_set_name(unseen);
    // Action transfer: the actions recovered from episode e drive the first frame of e + 1.
    std::vector<torch::Tensor> tiles;
    const int64_t shown = std::min<int64_t>(16, data.steps()), strips = std::min<int64_t>(4, E - 1);
    for (int64_t e = 0; e < strips; ++e) {
      auto target0 = data.frames[e + 1].narrow(0, 0, 1);
      auto base = frame_codes(model, target0);  // (1, M)
      auto acts = recovered[e].narrow(0, 0, shown - 1).unsqueeze(0);
      auto shifts = map.cumulative_shifts(acts, cb.side());  // (1, shown, M, 2)
      auto codes = trajectory_indices(cb, base, shifts);      // (1, shown, M)
      auto frames = model->decode_codes(codes)[0];            // (shown, 3, H, W)
      for (int64_t t = 0; t < shown; ++t) tiles.push_back(upscale(data.frames[e][t], 2));
      for (int64_t t = 0; t < shown; ++t) tiles.push_back(upscale(frames[t].permute({1, 2, 0}).contiguous(), 2));
    }
    std::string png;
    if (!tiles.empty()) {
      png = out_dir + "/transfer_" + set + ".png";
      save_png(png, tile(tiles, shown, 2));
    }
    metrics[set] = {{"episodes", E},
                    {"accuracy", total > 0 ? correct / total : std::nan("")},
                    {"accuracy_moves", moves_total > 0 ? moves_correct / moves_total : std::nan("")},
                    {"confusion", conf},
                    {"transfer_png", png}};
    auto ratio = [](double a, double b) { return b > 0 ? a / b : std::nan(""); };
    if (intended)
      metrics[set]["intended"] = {
          {"moves_that_moved", moved_n},
          {"moves_recovered", ratio(moved_ok, moved_n)},
          {"blocked_moves", blocked_n},
          {"blocked_seen_as_no_move", ratio(blocked_stay, blocked_n)},
          {"blocked_reported", judges ? Json(ratio(blocked_reported, blocked_n)) : Json(nullptr)},
          {"stays", stays_n},
          {"stays_recovered", ratio(stays_ok, stays_n)},
          {"no_move_candidates", judges ? Json(ratio(still_set, still_n)) : Json(nullptr)}};
  }
  save_json(out_dir + "/metrics.json", metrics);
  HtmlReport report("gcq inverse: " + run_dir);
  report.paragraph("Actions recovered between neighbouring frames (repeated goal-minus-current steps until none helps), "
                   "against the effective actions (a blocked move is 'stay'), and against the intended ones: a move that "
                   "moved is identifiable; a blocked one shows no change, and is reported as blocked when no move is "
                   "recovered and the model's move-validity head judges that move blocked from the frame's codes.");
  for (const char* set : {kHeldoutSet, kUnseenSet}) {
    const auto& m = metrics[set];
    report.heading(set);
    report.table({{"episodes", "accuracy", "accuracy on moves"},
                  {std::to_string(m["episodes"].get<int64_t>()), fmt(100 * m["accuracy"].get<double>(), 1) + "%",
                   fmt(100 * m["accuracy_moves"].get<double>(), 1) + "%"}});
    Table c = {{"true \\ recovered"}};
    const int64_t A = static_cast<int64_t>(names.size());
    for (int64_t j = 0; j < A; ++j) c[0].push_back(names[j]);
    for (int64_t i = 0; i < A; ++i) {
      c.push_back({names[i]});
      for (int64_t j = 0; j < A; ++j) c.back().push_back(std::to_string(m["confusion"][i][j].get<int64_t>()));
    }
    report.table(c, "confusion of actions");
    if (m.contains("intended")) {
      const auto& q = m["intended"];
      auto pct = [](const Json& v) { return v.is_number() ? fmt(100 * v.get<double>(), 1) + "%" : std::string("(no head)"); };
      report.table({{"intended moves that moved: recovered", "blocked moves: no move seen", "blocked moves: reported blocked",
                     "stays recovered", "candidates per no-move step"},
                    {pct(q["moves_recovered"]) + " of " + fmt(q["moves_that_moved"], 0),
                     pct(q["blocked_seen_as_no_move"]) + " of " + fmt(q["blocked_moves"], 0), pct(q["blocked_reported"]),
                     pct(q["stays_recovered"]) + " of " + fmt(q["stays"], 0),
                     q["no_move_candidates"].is_number() ? fmt(q["no_move_candidates"], 2) : "(no head)"}},
                   "against the intended actions");
    }
    if (!m["transfer_png"].get<std::string>().empty())
      report.image(m["transfer_png"].get<std::string>(), "action transfer: given sequence (top) | transferred sequence (bottom)");
  }
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
  return metrics;
}

}  // namespace gcq
