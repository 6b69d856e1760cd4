// The planning evaluation and one episode toward a goal image.
#include "gcq/plan/evaluate.h"

#include <cmath>

#include "gcq/core/common.h"
#include "gcq/data/dataset.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/plan/readers.h"

namespace gcq {

PlanEpisode plan_with_model(GcqWorldModel& model, const ActionMap& map, Environment& env, const torch::Tensor& goal_observation,
                         const PlanOptions& options, const MoveJudge& judge) {
  return plan_episode(model_code_reader(model), model->quantizer().codebook(), map, env, goal_observation, options,
                      model_code_drawer(model), model_sequence_reader(model), judge);
}

MoveJudge run_move_judge(const GcqWorldModel& model) {
  return model->validity() ? model_move_judge(model->validity()) : nullptr;
}

namespace {

// The run's model, its config with `data` merged over data.*, and the dataset's environment.
struct PlanSetup {
  GcqWorldModel model{nullptr};
  RunConfig rc;
  std::unique_ptr<Environment> env;
};

PlanSetup plan_setup(const std::string& run_dir, const Json& data) {
  PlanSetup s;
  Json cfg;
  s.model = load_world_model(run_dir, &cfg);
  if (!data.empty()) schema().merge(cfg, {{"data", data}}, "gcq plan");
  s.rc = run_config(cfg);
  GCQ_CHECK(s.rc.data.actions == "given", "gcq plan",
            run_dir << " was trained without actions (data.actions none): its action ids are its own, and planning "
                       "through their relabelling to the world's actions is not built yet (gcq eval scores the model)");
  const auto dataset = make_dataset(s.rc);
  s.env = dataset->environment();
  GCQ_CHECK(s.env, "gcq plan", "dataset '" << dataset->name() << "' has no environment to act in (its actions are not moves)");
  return s;
}

}  // namespace

Json evaluate_planning(const std::string& run_dir, const std::string& out_dir, int64_t pairs,
                       const std::vector<std::string>& planners, const PlanOptions& options, const Json& data, bool ceiling) {
  const char* op = "gcq plan";
  const int64_t max_steps = options.max_steps, context = options.context;
  GCQ_CHECK(context >= 1, op, "--context must be >= 1 observations, got " << context);
  GCQ_CHECK(pairs >= 1, op, "--pairs must be >= 1, got " << pairs);
  auto [model, rc, env] = plan_setup(run_dir, data);
  const auto map = model_action_map(rc);
  const auto judge = run_move_judge(model);
  make_dirs(out_dir);
  Json metrics = {{"run", run_dir}, {"pairs", pairs}, {"max_steps", max_steps}, {"world", env->describe()},
                  {"greedy_context", context}, {"greedy_goal_read", options.goal_read},
                  {"path_ratio", "steps taken / the shortest route, over successful episodes"}};
  // Each planner with the model's codes, then (with `ceiling`) the code readers with perfect codes.
  std::vector<std::pair<std::string, bool>> runs;
  for (const auto& p : planners) runs.emplace_back(p, false);
  if (ceiling)
    for (const auto& p : planners)
      if (find_planner(p).reads_codes_only) runs.emplace_back(p, true);
  const auto& cb = model->quantizer().codebook();
  const auto perfect = perfect_code_reader(*env, cb, map);
  const auto perfect_seq = perfect_sequence_reader(*env, cb, map);
  for (bool unseen : {false, true}) {
    const std::string set = unseen ? kUnseenSet : kTrainingWorldsSet;
    Json set_json;
    for (const auto& [planner, with_perfect] : runs) {
      const std::string name = planner + (with_perfect ? "@perfect" : "");
      int64_t ok = 0, within = 0;
      double ratio_sum = 0, secs = 0;
      std::vector<torch::Tensor> pictures;
      for (int64_t i = 0; i < pairs; ++i) {
        env->reset_pair(unseen, i);
        const auto start = env->agent();
        const auto goal_obs = env->goal_observation();
        PlanOptions po = options;
        po.planner = planner;
        auto ep = with_perfect ? plan_episode(perfect, cb, map, *env, goal_obs, po, nullptr, perfect_seq)
                               : plan_with_model(model, map, *env, goal_obs, po, judge);
        secs += ep.seconds_per_step;
        if (ep.success) {
          ++ok;
          const double ratio = ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
          ratio_sum += ratio;
          within += ratio <= 1.5 ? 1 : 0;
        }
        if (pictures.size() < 16) pictures.push_back(env->draw_route(start, ep.route));
      }
      const std::string png = out_dir + "/routes_" + set + "_" + name + ".png";
      save_png(png, tile(pictures, 8, 2));
      set_json[name] = {{"success", ok},
                           {"success_rate", double(ok) / double(pairs)},
                           {"mean_path_ratio", ok > 0 ? ratio_sum / double(ok) : std::nan("")},
                           {"within_1_5x", within},
                           {"seconds_per_step", secs / double(pairs)},
                           {"routes_png", png}};
    }
    metrics[set] = set_json;
  }
  save_json(out_dir + "/metrics.json", metrics);
  HtmlReport report("gcq plan: " + run_dir);
  report.paragraph(std::to_string(pairs) + " start/goal pairs per set, step budget " + std::to_string(max_steps) +
                   ", " + env->describe() + ", greedy reads its position from " +
                   std::to_string(context) + " observation(s) and the goal " +
                   (options.goal_read == "joint" ? "jointly with them" : "on its own") + ". Path ratio: steps taken (blocked attempts included) over "
                   "the shortest route, mean over successful episodes. greedy is the paper's Eq. 11; model, map, sight and lrta are ours (plan/); model judges moves with the model's validity head (gcq validity); sight reads the image beyond the codes (a maze-specific pixel heuristic).");
  Table t = {{"set", "planner", "codes", "reached", "path ratio", "within 1.5x", "ms per step"}};
  for (const char* set : {kTrainingWorldsSet, kUnseenSet})
    for (const auto& [planner, with_perfect] : runs) {
      const auto& r = metrics[set][planner + (with_perfect ? "@perfect" : "")];
      t.push_back({set, planner, with_perfect ? "perfect (ceiling)" : "the model's",
                   std::to_string(r["success"].get<int64_t>()) + "/" + std::to_string(pairs),
                   r["mean_path_ratio"].is_number() ? fmt(r["mean_path_ratio"].get<double>()) : "n/a",
                   std::to_string(r["within_1_5x"].get<int64_t>()), fmt(1e3 * r["seconds_per_step"].get<double>(), 1)});
    }
  report.paragraph("Perfect codes (the ceiling): the same planner reading codes from the agent's true cell instead of "
                   "the model, on the same pairs; the gap between the two rows is what the model's codes cost.");
  report.table(t);
  for (const char* set : {kTrainingWorldsSet, kUnseenSet})
    for (const auto& [planner, with_perfect] : runs) {
      const std::string name = planner + (with_perfect ? "@perfect" : "");
      report.image(metrics[set][name]["routes_png"].get<std::string>(),
                   std::string(set) + ", " + name + ": routes (yellow) of the first 16 pairs");
    }
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
  return metrics;
}

Json plan_single(const std::string& run_dir, const std::string& out_png, uint64_t world, const std::string& start,
                 const std::string& goal_png, const PlanOptions& options) {
  const char* op = "gcq plan";
  auto [model, rc, env] = plan_setup(run_dir, Json::object());
  const auto map = model_action_map(rc);
  const auto judge = run_move_judge(model);
  auto goal = load_png(goal_png);  // (H, W, C) uint8; errors name the file
  env->reset_world(world);
  const auto seen = env->observation();
  GCQ_CHECK(goal.size(2) == seen.size(2), op,
            goal_png << ": expected an image of " << seen.size(2) << " channels (RGB), got " << goal.size(2) << " channel(s)");
  GCQ_CHECK(goal.size(0) == seen.size(0) && goal.size(1) == seen.size(1), op,
            goal_png << ": expected a " << seen.size(1) << "x" << seen.size(0) << " observation (the run's frames), got "
                     << goal.size(1) << "x" << goal.size(0));
  const auto from = env->parse_state(start, "--start");
  // Where the goal image shows the agent: only to score the run and draw the goal.
  env->set_goal(env->read_state(goal, goal_png));
  env->set_agent(from);
  auto ep = plan_with_model(model, map, *env, goal, options, judge);
  save_png(out_png, env->draw_route(from, ep.route));
  return {{"success", ep.success}, {"steps", ep.steps}, {"shortest", ep.shortest},
          {"seconds_per_step", ep.seconds_per_step}, {"route_png", out_png}};
}

}  // namespace gcq
