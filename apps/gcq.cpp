// gcq: the one command-line program. Only this file parses argv; every subcommand is a thin
// call into the library. Options of the config schema become flags (--cann.n 32) on every
// subcommand; the resolved config is written next to every output.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <iostream>
#include <map>
#include <sstream>

#include "gcq/cann/cann.h"
#include "gcq/cann/codebook.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/maze.h"
#include "gcq/eval/evaluate.h"
#include "gcq/eval/features.h"
#include "gcq/experiments/experiment.h"
#include "gcq/options.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/planner.h"
#include "gcq/plan/readers.h"
#include "gcq/quantizers/gcq.h"
#include "gcq/train/train.h"

namespace {

using gcq::Json;

// Flags shared by the subcommands that take a config: --config, --threads and one flag per
// option of the sections the command reads. A config file may hold the other sections
// only at their defaults: a value the command would ignore is an error.
struct ConfigFlags {
  std::string command;                // "gcq eval"
  std::vector<std::string> sections;  // the sections the command reads
  std::string why;                    // why the others are not read, for the error
  std::string config_file;
  int threads = 0;
  std::map<std::string, std::string> values;
  std::map<std::string, CLI::Option*> flags;

  bool reads(const std::string& key) const {
    const auto section = key.substr(0, key.find('.'));
    return std::find(sections.begin(), sections.end(), section) != sections.end();
  }

  void add_to(CLI::App* sub) {
    sub->add_option("--config", config_file, "JSON config file; its values override the defaults")
        ->check(CLI::ExistingFile);
    sub->add_option("--threads", threads, "CPU threads (default: GCQ_THREADS or all cores)");
    for (const auto& o : gcq::schema().options())
      if (reads(o.key))
        flags[o.key] = sub->add_option("--" + o.key, values[o.key], o.help + " [default: " + o.value.dump() + "]")
                           ->type_name("VALUE")
                           ->group("Config options");
  }

  // base (the defaults unless given) <- config file <- flags
  Json resolve(Json base = nullptr) const {
    const auto& s = gcq::schema();
    Json cfg = base.is_null() ? s.defaults() : std::move(base);
    if (!config_file.empty()) {
      const Json before = cfg;
      s.merge(cfg, gcq::load_json(config_file), config_file);
      for (const auto& o : s.options())
        GCQ_CHECK(reads(o.key) || gcq::config_at(cfg, o.key) == gcq::config_at(before, o.key), command,
                  config_file << ": " << o.key << " is not read by " << command << " (" << why << "); remove it");
    }
    std::vector<std::pair<std::string, std::string>> given;
    for (const auto& [key, opt] : flags)
      if (opt->count() > 0) given.emplace_back(key, values.at(key));
    s.apply(cfg, given, "command line");
    gcq::setup_threads(threads);
    return cfg;
  }
};

// What a subcommand ran with (its options as given or by default; config flags only when
// given), saved as options.json next to its outputs, as train saves config.json.
void save_options(const CLI::App* sub, const std::string& dir, const Json& extra = Json::object()) {
  Json j = {{"command", "gcq " + sub->get_name()}};
  for (const CLI::Option* o : sub->get_options()) {
    if (o->get_lnames().empty() || o->get_lnames()[0] == "help") continue;
    const std::string name = o->get_lnames()[0];
    const bool config_flag = o->get_group() == "Config options";
    if (config_flag && o->count() == 0) continue;
    if (o->get_items_expected_min() == 0) {  // a flag
      j[name] = o->count() > 0;
      continue;
    }
    const std::string text = o->count() > 0 && !o->results().empty() ? o->results().back() : o->get_default_str();
    if (text.empty() && o->count() == 0) continue;  // no default shown (e.g. --threads: GCQ_THREADS or all cores)
    const Json parsed = Json::parse(text, nullptr, /*allow_exceptions=*/false);
    j[name] = parsed.is_discarded() ? Json(text) : parsed;
  }
  j.update(extra);
  gcq::make_dirs(dir);
  gcq::save_json(dir + "/options.json", j);
}

int run_codebook(const Json& cfg, const std::string& out) {
  gcq::Codebook cb(gcq::codebook_config(cfg));
  gcq::save_npy(out, cb.codes());
  std::cout << "codebook: K = " << cb.size() << " codes of D = " << cb.dim() << " neurons (N = " << cb.n()
            << ", resolution " << cfg["codebook"]["resolution"] << ", amplitude " << cfg["codebook"]["amplitude"]
            << "), peak " << cb.codes().max().item<double>() << " -> " << out << "\n";
  return 0;
}

int run_quantize(const Json& cfg, const std::string& latents_path, const std::string& actions_path,
                 const std::string& out_dir) {
  auto latents = gcq::load_npy(latents_path);
  GCQ_CHECK(latents.dim() == 4, "gcq quantize",
            latents_path << ": latents must be (B, T, M, D), got " << gcq::shape_str(latents.sizes()));
  GCQ_CHECK(latents.is_floating_point(), "gcq quantize",
            latents_path << ": latents must be float32 or float64, got " << gcq::dtype_str(latents.scalar_type()));
  latents = latents.to(torch::kFloat32);
  const int64_t B = latents.size(0), T = latents.size(1), M = latents.size(2);
  torch::Tensor actions;
  if (actions_path.empty()) {
    GCQ_CHECK(T == 1, "gcq quantize", "--actions is required for sequences (T = " << T << " in " << latents_path << ")");
    actions = torch::zeros({B, 0}, torch::kInt64);
  } else {
    actions = gcq::load_npy(actions_path);
    GCQ_CHECK(actions.dim() == 2 && actions.size(0) == B && actions.size(1) == T - 1, "gcq quantize",
              actions_path << ": actions must be (B, T-1) = (" << B << ", " << T - 1 << ") to match " << latents_path
                           << ", got " << gcq::shape_str(actions.sizes()));
    GCQ_CHECK(!actions.is_floating_point(), "gcq quantize",
              actions_path << ": actions must be integer ids, got " << gcq::dtype_str(actions.scalar_type()));
  }
  gcq::GcqQuantizer q(gcq::Codebook(gcq::codebook_config(cfg)), gcq::action_map(cfg, M), gcq::quantizer_options(cfg));
  gcq::QuantizerOutput out;
  {
    torch::NoGradGuard no_grad;
    out = q.forward(latents, actions);
  }
  gcq::make_dirs(out_dir);
  gcq::save_npy(out_dir + "/indices.npy", out.indices);
  gcq::save_npy(out_dir + "/quantized.npy", out.quantized);
  gcq::save_npy(out_dir + "/codes.npy", out.codes);
  const auto usage = gcq::code_usage(out.indices, q.codebook().size());
  Json summary = {{"latents", latents_path},
                  {"actions", actions_path},
                  {"shape", {B, T, M, latents.size(3)}},
                  {"codes", q.codebook().size()},
                  {"commitment", out.commitment.item<double>()},
                  {"codes_used", usage.used},
                  {"perplexity", usage.perplexity},
                  {"matcher", cfg["quantizer"]["matcher"] == "auto"
                                  ? gcq::auto_matcher(q.codebook(), q.shifts(actions))
                                  : cfg["quantizer"]["matcher"].get<std::string>()}};
  gcq::save_json(out_dir + "/summary.json", summary);
  gcq::save_json(out_dir + "/config.json", cfg);
  std::cout << "quantized " << B << " clips of " << T << " frames x " << M << " modules: commitment "
            << summary["commitment"] << ", " << usage.used << "/" << q.codebook().size() << " codes used, perplexity "
            << usage.perplexity << " -> " << out_dir << "/{indices,quantized,codes}.npy\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"gcq: Grid-like Code Quantization (CANN bump codebooks, action-conditioned quantization)"};
  app.require_subcommand(1);
  app.fallthrough();  // --debug may come after the subcommand
  bool debug = false;
  app.add_flag("--debug", debug, "on an error, print LibTorch's C++ backtrace too (also: GCQ_DEBUG=1)");

  ConfigFlags cann_flags{"gcq cann", {"cann"}, "it simulates the CANN alone"};
  ConfigFlags codebook_flags{"gcq codebook", {"cann", "codebook"}, "it writes the codebook alone"};
  ConfigFlags quantize_flags{"gcq quantize", {"cann", "codebook", "actions", "quantizer"},
                             "it quantizes given latents with the config's action map"};

  auto* cann = app.add_subcommand("cann", "simulate the CANN and write PNG images of its bump dynamics");
  cann_flags.add_to(cann);
  gcq::CannDemoOptions demo;
  cann->add_option("--out", demo.out_dir, "output folder")->capture_default_str();
  cann->add_option("--seed", demo.seed, "random seed")->capture_default_str();
  cann->add_option("--input-steps", demo.input_steps, "steps with the noisy transient input")->capture_default_str();
  cann->add_option("--settle-steps", demo.settle_steps, "steps of free dynamics afterwards")->capture_default_str();
  cann->add_option("--noise", demo.noise, "input noise relative to the input peak")->capture_default_str();
  cann->add_option("--walk-steps", demo.walk_steps, "steps of the moving-bump run")->capture_default_str();

  auto* codebook = app.add_subcommand("codebook", "write the K x D bump codebook of a configuration as .npy");
  codebook_flags.add_to(codebook);
  std::string codebook_out = "codebook.npy";
  codebook->add_option("--out", codebook_out, "output .npy file")->capture_default_str();

  auto* quantize = app.add_subcommand("quantize", "quantize latents (B,T,M,D) .npy with actions (B,T-1) .npy");
  quantize_flags.add_to(quantize);
  std::string latents_path, actions_path, quantize_out = "out/quantize";
  quantize->add_option("--latents", latents_path, "latents .npy, float (B, T, M, D)")->required();
  quantize->add_option("--actions", actions_path, "actions .npy, integer ids (B, T-1); optional when T = 1");
  quantize->add_option("--out", quantize_out, "output folder")->capture_default_str();

  auto* dataset_cmd = app.add_subcommand("maze-dataset", "write the config's training episodes as a dataset folder");
  ConfigFlags dataset_flags{"gcq maze-dataset", {"data"}, "it writes the maze episodes of data.*"};
  dataset_flags.add_to(dataset_cmd);
  std::string dataset_out = "data/maze";
  dataset_cmd->add_option("--out", dataset_out, "output folder")->capture_default_str();

  auto* preview = app.add_subcommand("maze-preview", "write a PNG grid of random-walk episodes in built-in mazes");
  gcq::MazeDatasetConfig preview_cfg;
  std::string preview_out = "out/maze_preview.png";
  int64_t preview_episodes = 4, preview_frames = 12;
  preview->add_option("--out", preview_out, "output PNG")->capture_default_str();
  preview->add_option("--cells", preview_cfg.maze.cells, "maze size in cells")->capture_default_str();
  preview->add_option("--image", preview_cfg.maze.image, "image side in pixels")->capture_default_str();
  preview->add_option("--loops", preview_cfg.maze.loops, "fraction of extra inner walls removed")->capture_default_str();
  preview->add_option("--seed-offset", preview_cfg.seed_offset, "first maze seed")->capture_default_str();
  preview->add_option("--episodes", preview_episodes, "episodes (rows)")->capture_default_str();
  preview->add_option("--frames", preview_frames, "frames per episode (columns)")->capture_default_str();

  // actions.* is not a world-model option: the maze builds its action map from its moves and
  // model.static_modules / model.moving_modules.
  const std::vector<std::string> run_sections = {"cann", "codebook", "quantizer", "data", "model", "train", "eval"};
  ConfigFlags train_flags{"gcq train", run_sections,
                          "the maze world model builds its action map from the maze's moves and model.*_modules"};
  ConfigFlags eval_flags{"gcq eval", {"eval"}, "the model and its data come from the run folder's config"};
  std::string run_dir = "runs/maze";
  bool resume = false;
  auto* train = app.add_subcommand("train", "train the GCQ world model on the built-in maze into a run folder");
  train_flags.add_to(train);
  train->add_option("--run", run_dir, "run folder (config, checkpoint, metrics)")->capture_default_str();
  train->add_flag("--resume", resume, "continue the run folder's checkpoint");

  auto* eval = app.add_subcommand("eval", "evaluate a trained run: PSNR/SSIM/agent accuracy per horizon step");
  eval_flags.add_to(eval);
  std::string eval_out;
  eval->add_option("--run", run_dir, "run folder")->capture_default_str();
  eval->add_option("--out", eval_out, "output folder (default: RUN/eval)");

  auto* predict = app.add_subcommand("predict", "write PNG strips: context | prediction | ground truth");
  std::string predict_out;
  int64_t predict_episodes = 4, predict_context = 8, predict_horizon = 16;
  bool predict_unseen = false;
  predict->add_option("--run", run_dir, "run folder")->capture_default_str();
  predict->add_option("--out", predict_out, "output folder (default: RUN/predict)");
  predict->add_option("--episodes", predict_episodes, "episodes")->capture_default_str();
  predict->add_option("--context", predict_context, "context frames L")->capture_default_str();
  predict->add_option("--horizon", predict_horizon, "predicted frames H (at most 16 are drawn)")->capture_default_str();
  predict->add_flag("--unseen", predict_unseen, "use unseen mazes instead of held-out episodes of training mazes");

  auto* plan = app.add_subcommand("plan", "planning evaluation: reach goal observations in training and unseen mazes");
  // Planners, their order and their help come from the registry.
  std::string plan_out, plan_planners, planner_help = "comma-separated planners:";
  for (const auto& p : gcq::planner_registry()) {
    plan_planners += (plan_planners.empty() ? "" : ",") + p.name;
    planner_help += "\n  " + p.name + ": " + p.help;
  }
  int64_t plan_pairs = 100, plan_max_steps = 200;
  plan->add_option("--run", run_dir, "run folder")->capture_default_str();
  plan->add_option("--out", plan_out, "output folder (default: RUN/plan)");
  plan->add_option("--pairs", plan_pairs, "start/goal pairs per maze set")->capture_default_str();
  auto* planner_opt = plan->add_option("--planner", plan_planners, planner_help)
      ->capture_default_str();
  plan->add_option("--max-steps", plan_max_steps, "step budget per episode")->capture_default_str();
  int64_t plan_context = 1;
  plan->add_option("--context", plan_context,
                   "greedy reads its position from this many last observations, matched as one clip (1: the current "
                   "observation alone)")
      ->capture_default_str();
  std::string plan_goal_read = "frame";
  plan->add_option("--goal-read", plan_goal_read,
                   "how greedy quantizes the goal observation: frame (on its own) or joint (with its clip, at a "
                   "displacement the moving modules share)")
      ->capture_default_str();
  bool plan_ceiling = true;
  plan->add_flag("!--no-ceiling", plan_ceiling,
                 "skip the ceiling rows (greedy, map and lrta with perfect codes on the same pairs)");
  double plan_loops = -1;
  plan->add_option("--loops", plan_loops, "evaluate in mazes with this fraction of extra passages (default: the run's)");
  std::string plan_goal, plan_start = "0,0";
  uint64_t plan_seed = 0;
  plan->add_option("--goal-image", plan_goal, "one episode instead: the goal observation (PNG, RGB, data.image pixels)");
  plan->add_option("--start", plan_start, "with --goal-image: the agent's start cell ROW,COL")->capture_default_str();
  plan->add_option("--maze-seed", plan_seed, "with --goal-image: the maze")->capture_default_str();

  auto* inverse = app.add_subcommand("inverse", "inverse model: recover actions from observation sequences; action transfer");
  std::string inverse_out;
  int64_t inverse_episodes = 32;
  inverse->add_option("--run", run_dir, "run folder")->capture_default_str();
  inverse->add_option("--out", inverse_out, "output folder (default: RUN/inverse)");
  inverse->add_option("--episodes", inverse_episodes, "held-out episodes per maze set")->capture_default_str();

  auto* experiment = app.add_subcommand("experiment", "run one of the paper's GCQ experiments: tables next to the paper's, report.html");
  ConfigFlags experiment_flags{"gcq experiment", run_sections, "its variants are maze world models (see gcq train)"};
  experiment_flags.add_to(experiment);
  gcq::ExperimentOptions ex;
  experiment->add_option("name", ex.name, "codes | init-length | pred-length | action-noise | scaling")->required();
  experiment->add_option("--preset", ex.preset, "quick (<= 30 min on 2 cores) or full")->capture_default_str();
  experiment->add_option("--out", ex.out_dir, "output folder (default: runs/experiments/NAME-PRESET)");
  experiment->add_option("--run", ex.run_dir, "init-length, pred-length: evaluate this trained run instead of training one");

  auto* featnet = app.add_subcommand("featnet", "train the gcqnet-v1 feature network behind FD-gcqnet (Fashion-MNIST)");
  std::string featnet_out = gcq::default_featnet_path();
  gcq::GcqNetTrainOptions featnet_opt;
  featnet->add_option("--out", featnet_out, "weights file")->capture_default_str();
  featnet->add_option("--epochs", featnet_opt.epochs, "epochs over the 60k training images")->capture_default_str();
  featnet->add_option("--seed", featnet_opt.seed, "seed")->capture_default_str();
  featnet->add_option("--data", featnet_opt.data_dir, "Fashion-MNIST folder (Debian's dataset-fashion-mnist)")->capture_default_str();

  int threads = 0;  // for the subcommands without config flags
  for (auto* sub : {predict, plan, inverse, preview, featnet})
    sub->add_option("--threads", threads, "CPU threads (default: GCQ_THREADS or all cores)");

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  try {
    if (*cann) {
      demo.cann = gcq::cann_config(cann_flags.resolve());
      std::cout << gcq::cann_demo(demo);
      return 0;
    }
    if (*train) {
      const auto cfg = train_flags.resolve();
      const auto r = gcq::train_world_model(cfg, run_dir, resume);
      if (r.already_finished) {
        std::cout << "gcq train: " << run_dir << " is already trained (step " << r.step << " of train.steps = "
                  << cfg["train"]["steps"] << "); nothing to do. To train longer, start a new --run folder.\n";
        return 0;
      }
      std::cout << "trained " << r.step << " steps in " << r.seconds << " s: loss " << r.loss << ", PSNR " << r.psnr
                << " dB (training batch) -> " << run_dir << "\n";
      return 0;
    }
    if (*eval) {
      // Only eval.* options may change what is evaluated; the model comes from the run.
      const auto given = eval_flags.resolve();
      gcq::Json overrides = {{"eval", given["eval"]}};
      const auto m = gcq::evaluate_world_model(run_dir, eval_out.empty() ? run_dir + "/eval" : eval_out, overrides);
      save_options(eval, eval_out.empty() ? run_dir + "/eval" : eval_out, {{"eval", given["eval"]}});
      for (const char* set : {"heldout_episodes", "unseen_mazes"}) {
        const auto& s = m[set];
        std::printf("%s: PSNRr %.2f dB, agent %.1f%%, goal %.1f%% in context (strict)", set, s["psnr_r"].get<double>(),
                    100 * s["agent_accuracy_r"].get<double>(), 100 * s["goal_accuracy_r"].get<double>());
        for (const char* h : {"at_1", "at_32", "at_128"})
          if (s.contains(h))
            std::printf(" | H=%s: PSNRp %.2f dB, agent %.1f%%, goal %.1f%% (repeat last frame: %.2f dB, agent %.1f%%)", h + 3,
                        s[h]["psnr_p"].get<double>(), 100 * s[h]["agent_accuracy_p"].get<double>(),
                        100 * s[h]["goal_accuracy_p"].get<double>(), s[h]["repeat_last_psnr_p"].get<double>(),
                        100 * s[h]["repeat_last_agent_accuracy_p"].get<double>());
        std::printf(" | map: moves exact %.1f%%, stays exact %.1f%%\n", 100 * s["map"]["moves_exact"].get<double>(),
                    100 * s["map"]["stays_exact"].get<double>());
      }
      std::fflush(stdout);
      std::cout << "(PSNR: " << m["psnr"].get<std::string>() << ") -> "
                << (eval_out.empty() ? run_dir + "/eval" : eval_out) << "/metrics.json\n";
      return 0;
    }
    if (*predict) {
      gcq::setup_threads(threads);
      const auto out = predict_out.empty() ? run_dir + "/predict" : predict_out;
      std::cout << gcq::predict_strips(run_dir, out, predict_episodes, predict_context, predict_horizon, predict_unseen)
                << "\n";
      save_options(predict, out);
      return 0;
    }
    if (*plan) {
      gcq::setup_threads(threads);
      std::vector<std::string> planners;
      std::stringstream ss(plan_planners);
      for (std::string p; std::getline(ss, p, ',');)
        if (!p.empty()) planners.push_back(p);
      const auto out = plan_out.empty() ? run_dir + "/plan" : plan_out;
      if (!plan_goal.empty()) {
        if (planner_opt->count() == 0) planners = {"map"};
        GCQ_CHECK(planners.size() == 1, "gcq plan", "--goal-image runs one planner; got --planner " << plan_planners);
        int row = -1, col = -1;
        char comma = 0;
        std::stringstream cs(plan_start);
        GCQ_CHECK((cs >> row >> comma >> col) && comma == ',' && cs.peek() == EOF, "gcq plan",
                  "--start must be ROW,COL (two integers), got '" << plan_start << "'");
        save_options(plan, out);
        const auto r = gcq::plan_single(run_dir, out + "/route.png", plan_seed, {row, col}, plan_goal,
                                        {planners[0], plan_max_steps, plan_context, plan_goal_read});
        std::cout << (r["success"].get<bool>() ? "reached the goal" : "did not reach the goal") << " in "
                  << r["steps"] << " steps (shortest " << r["shortest"] << ") -> " << r["route_png"].get<std::string>() << "\n";
        return 0;
      }
      const auto m = gcq::evaluate_planning(run_dir, out, plan_pairs, planners,
                                            {"", plan_max_steps, plan_context, plan_goal_read}, plan_loops, plan_ceiling);
      save_options(plan, out);
      for (const char* set : {"training_mazes", "unseen_mazes"})
        for (const auto& [p, r] : m[set].items()) {
          std::printf("%s, %s: %lld/%lld reached, path %.2fx shortest (mean over successes), %lld within 1.5x, %.1f ms/step\n",
                      set, p.c_str(), static_cast<long long>(r["success"].get<int64_t>()),
                      static_cast<long long>(plan_pairs), r["mean_path_ratio"].is_number() ? r["mean_path_ratio"].get<double>() : NAN,
                      static_cast<long long>(r["within_1_5x"].get<int64_t>()), 1e3 * r["seconds_per_step"].get<double>());
        }
      std::fflush(stdout);
      std::cout << "-> " << out << "/metrics.json and routes_*.png\n";
      return 0;
    }
    if (*inverse) {
      gcq::setup_threads(threads);
      const auto out = inverse_out.empty() ? run_dir + "/inverse" : inverse_out;
      const auto m = gcq::evaluate_inverse(run_dir, out, inverse_episodes);
      save_options(inverse, out);
      for (const char* set : {"heldout_episodes", "unseen_mazes"})
        std::printf("%s: actions recovered %.1f%% (moves only %.1f%%)\n", set, 100 * m[set]["accuracy"].get<double>(),
                    100 * m[set]["accuracy_moves"].get<double>());
      std::fflush(stdout);
      std::cout << "-> " << out << "/metrics.json and transfer_*.png\n";
      return 0;
    }
    if (*experiment) {
      const auto cfg = experiment_flags.resolve(gcq::experiment_base_config(ex.name, ex.preset));
      gcq::run_experiment(ex, cfg);
      return 0;
    }
    if (*featnet) {
      gcq::setup_threads(threads);
      const auto slash = featnet_out.find_last_of('/');
      if (slash != std::string::npos && slash > 0) gcq::make_dirs(featnet_out.substr(0, slash));
      const auto r = gcq::train_gcqnet(featnet_out, featnet_opt);
      std::printf("gcqnet-v1: test accuracy %.2f%% (Fashion-MNIST t10k), %.0f s, checksum %s -> %s\n", 100 * r.test_accuracy,
                  r.seconds, r.checksum.c_str(), featnet_out.c_str());
      return 0;
    }
    if (*dataset_cmd) {
      const auto cfg = dataset_flags.resolve();
      GCQ_CHECK(gcq::config_at(cfg, "data.dir").get<std::string>().empty(), "gcq maze-dataset",
                "--data.dir reads a dataset; this command writes one (use --out)");
      const auto data = gcq::generate_maze_dataset(gcq::train_data_config(cfg));
      gcq::save_maze_dataset(dataset_out, data);
      std::cout << "wrote " << data.episodes() << " episodes of " << data.steps() << " frames -> " << dataset_out << "\n";
      return 0;
    }
    if (*preview) {
      gcq::setup_threads(threads);
      std::cout << gcq::maze_preview(preview_cfg, preview_out, preview_episodes, preview_frames) << "\n";
      return 0;
    }
    if (*codebook) return run_codebook(codebook_flags.resolve(), codebook_out);
    if (*quantize) return run_quantize(quantize_flags.resolve(), latents_path, actions_path, quantize_out);
  } catch (const std::exception& e) {
    if (const char* env = std::getenv("GCQ_DEBUG"); env && *env && std::string(env) != "0") debug = true;
    const auto subs = app.get_subcommands();
    const std::string command = subs.empty() ? "gcq" : "gcq " + subs.front()->get_name();
    std::cerr << gcq::error_line(command, e, debug) << "\n";
    return 1;
  }
  return 0;
}
