// The planning evaluation and one episode toward a goal image.
#include "gcq/plan/evaluate.h"

#include <cmath>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/plan/readers.h"

namespace gcq {

PlanEpisode plan_episode(GcqWorldModel& model, const ActionMap& map, MazeEnv& env, const torch::Tensor& goal_observation,
                         const PlanOptions& options) {
  return plan_episode(model_code_reader(model), model->quantizer().codebook(), map, env, goal_observation, options,
                      model_code_drawer(model), model_sequence_reader(model));
}

namespace {

// The maze at the start with the route painted over the floor (yellow), the passages
// between consecutive cells included; start (red agent) and goal (green) stay visible.
torch::Tensor draw_route(MazeEnv& env, Cell start, const std::vector<Cell>& route) {
  const Cell now = env.agent();
  env.set_agent(start);
  auto img = env.observation().clone();  // (H, W, 3) uint8
  env.set_agent(now);
  const auto& g = env.maze().geometry();
  auto paint = [&](int64_t tr, int64_t tc) {
    for (int64_t y = 0; y < g.pixels; ++y)
      for (int64_t x = 0; x < g.pixels; ++x) {
        auto px = img[g.tile_origin(tr) + y][g.tile_origin(tc) + x];
        if (px.sum().item<int64_t>() == 0) px.copy_(torch::tensor({250, 210, 40}, torch::kUInt8));
      }
  };
  for (size_t i = 0; i < route.size(); ++i) {
    paint(2 * route[i].row + 1, 2 * route[i].col + 1);
    if (i > 0) paint(route[i - 1].row + route[i].row + 1, route[i - 1].col + route[i].col + 1);
  }
  return img;
}

}  // namespace

Json evaluate_planning(const std::string& run_dir, const std::string& out_dir, int64_t pairs,
                       const std::vector<std::string>& planners, const PlanOptions& options, double loops, bool ceiling) {
  const char* op = "gcq plan";
  const int64_t max_steps = options.max_steps, context = options.context;
  GCQ_CHECK(context >= 1, op, "--context must be >= 1 observations, got " << context);
  GCQ_CHECK(pairs >= 1, op, "--pairs must be >= 1, got " << pairs);
  GCQ_CHECK(loops == -1 || (loops >= 0 && loops <= 1), op, "--loops must be in [0, 1], got " << loops);
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  const RunConfig rc = run_config(cfg);
  const auto map = model_action_map(rc);
  auto dcfg = train_data_config(rc.data);
  if (loops >= 0) dcfg.maze.loops = loops;
  make_dirs(out_dir);
  Json metrics = {{"run", run_dir}, {"pairs", pairs}, {"max_steps", max_steps}, {"loops", dcfg.maze.loops}, {"greedy_context", context}, {"greedy_goal_read", options.goal_read},
                  {"path_ratio", "steps taken / BFS shortest path, over successful episodes"}};
  MazeEnv env(dcfg.maze);
  // Each planner with the model's codes, then (with `ceiling`) the code readers with perfect codes.
  std::vector<std::pair<std::string, bool>> runs;
  for (const auto& p : planners) runs.emplace_back(p, false);
  if (ceiling)
    for (const auto& p : planners)
      if (find_planner(p).reads_codes_only) runs.emplace_back(p, true);
  const auto& cb = model->quantizer().codebook();
  const auto geom = maze_geometry(dcfg.maze);
  const auto perfect = perfect_code_reader(geom, cb, map);
  const auto perfect_seq = perfect_sequence_reader(geom, cb, map);
  for (bool unseen : {false, true}) {
    const std::string set = unseen ? "unseen_mazes" : "training_mazes";
    Json set_json;
    for (const auto& [planner, with_perfect] : runs) {
      const std::string name = planner + (with_perfect ? "@perfect" : "");
      int64_t ok = 0, within = 0;
      double ratio_sum = 0, secs = 0;
      std::vector<torch::Tensor> pictures;
      for (int64_t i = 0; i < pairs; ++i) {
        const uint64_t maze_seed = unseen ? kMazeUnseenSeedBegin + i : static_cast<uint64_t>(i % dcfg.mazes);
        env.reset(maze_seed, 0x5eedULL * 1000003ULL + static_cast<uint64_t>(i));
        const Cell start = env.agent();
        const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
        PlanOptions po = options;
        po.planner = planner;
        auto ep = with_perfect ? plan_episode(perfect, cb, map, env, goal_obs, po, nullptr, perfect_seq)
                               : plan_episode(model, map, env, goal_obs, po);
        secs += ep.seconds_per_step;
        if (ep.success) {
          ++ok;
          const double ratio = ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
          ratio_sum += ratio;
          within += ratio <= 1.5 ? 1 : 0;
        }
        if (pictures.size() < 16) pictures.push_back(upscale(draw_route(env, start, ep.route), 4));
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
                   ", maze loops " + fmt(dcfg.maze.loops, 2) + ", greedy reads its position from " +
                   std::to_string(context) + " observation(s) and the goal " +
                   (options.goal_read == "joint" ? "jointly with them" : "on its own") + ". Path ratio: steps taken (blocked attempts included) over "
                   "the BFS shortest path, mean over successful episodes. greedy is the paper's Eq. 11; map, sight and lrta are ours (plan/); sight reads the image beyond the codes (a maze-specific pixel heuristic).");
  Table t = {{"set", "planner", "codes", "reached", "path ratio", "within 1.5x", "ms per step"}};
  for (const char* set : {"training_mazes", "unseen_mazes"})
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
  for (const char* set : {"training_mazes", "unseen_mazes"})
    for (const auto& [planner, with_perfect] : runs) {
      const std::string name = planner + (with_perfect ? "@perfect" : "");
      report.image(metrics[set][name]["routes_png"].get<std::string>(),
                   std::string(set) + ", " + name + ": routes (yellow) of the first 16 pairs");
    }
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
  return metrics;
}

Json plan_single(const std::string& run_dir, const std::string& out_png, uint64_t maze_seed, Cell start,
                 const std::string& goal_png, const PlanOptions& options) {
  const char* op = "gcq plan";
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  const RunConfig rc = run_config(cfg);
  const auto map = model_action_map(rc);
  const auto mc = train_data_config(rc.data).maze;
  auto goal = load_png(goal_png);  // (H, W, C) uint8; errors name the file
  GCQ_CHECK(goal.size(2) == 3, op,
            goal_png << ": expected an RGB image (3 channels), got " << goal.size(2) << " channel(s)");
  GCQ_CHECK(goal.size(0) == mc.image && goal.size(1) == mc.image, op,
            goal_png << ": expected a " << mc.image << "x" << mc.image << " observation (data.image of the run), got "
                     << goal.size(1) << "x" << goal.size(0));
  MazeEnv env(mc);
  env.reset(maze_seed, 0);
  GCQ_CHECK(env.maze().contains(start), op,
            "--start " << start.row << "," << start.col << " is not a cell of the " << mc.cells << "x" << mc.cells
                       << " maze (rows and columns 0.." << mc.cells - 1 << "; walls lie between cells)");
  // Where the goal image shows the agent: only to score the run and draw the goal.
  const auto at = locate_colour(goal, kMazeAgent, env.maze().geometry());
  GCQ_CHECK(at.found, op, goal_png << ": no agent (red) in the goal observation: it should show the agent on the goal cell");
  env.set_goal(at.cell);
  env.set_agent(start);
  auto ep = plan_episode(model, map, env, goal, options);
  save_png(out_png, upscale(draw_route(env, start, ep.route), 4));
  return {{"success", ep.success}, {"steps", ep.steps}, {"shortest", ep.shortest},
          {"seconds_per_step", ep.seconds_per_step}, {"route_png", out_png}};
}

}  // namespace gcq
