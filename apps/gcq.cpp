// gcq: the one command-line program. Only it parses argv (this file, with flags.h for the
// config flags and usage.h for the wording of usage errors); every subcommand is a thin call
// into the library, declared as a Command (its options, then what it runs) and listed once in
// kCommands. Options of the config sections a command reads become its flags
// (--cann.n 32); the resolved config or options are written next to every output.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <cmath>
#include <iostream>
#include <map>
#include <memory>
#include <sstream>

#include "gcq/cann/cann.h"
#include "gcq/cann/codebook.h"
#include "gcq/core/common.h"
#include "gcq/core/distributed.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/dataset.h"
#include "gcq/data/episodes.h"
#include "gcq/eval/evaluate.h"
#include "gcq/eval/features.h"
#include "gcq/experiments/experiment.h"
#include "gcq/models/export.h"
#include "gcq/models/validity.h"
#include "gcq/models/world_model.h"
#include "gcq/options.h"
#include "gcq/plan/evaluate.h"
#include "gcq/plan/inverse.h"
#include "gcq/plan/planner.h"
#include "gcq/plan/readers.h"
#include "gcq/quantizers/gcq.h"
#include "gcq/train/train.h"
#include "flags.h"
#include "usage.h"

namespace {

using gcq::Json;
using gcq_cli::ConfigFlags;
using gcq_cli::save_options;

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


// One subcommand: setup() declares its options on its CLI11 app, run() does the work after
// parsing. Commands without config flags get --threads last (their help lists it there).
struct Command {
  virtual ~Command() = default;
  virtual void setup(CLI::App& sub) = 0;
  virtual int run() = 0;
  CLI::App* app = nullptr;
  int threads = 0;  // --threads of the commands without config flags
  void add_threads() { app->add_option("--threads", threads, "CPU threads (default: GCQ_THREADS or all cores)"); }
  std::string device;  // --device of the commands that run a model
  void add_device(CLI::App& sub) {
    sub.add_option("--device", device,
                   "where the model runs: cpu, cuda or cuda:N (default: GCQ_DEVICE or cpu); cuda needs a CUDA build "
                   "(docs/gpu.md)");
  }
};

// actions.* is not a world-model option: the world model builds its action map from the
// dataset's moves and model.static_modules / model.moving_modules.
const std::vector<std::string> kRunSections = {"cann", "codebook", "quantizer", "vq", "fsq", "data", "model", "validity", "baseline", "train", "eval"};

struct CannCommand : Command {
  ConfigFlags flags{"gcq cann", {"cann"}, "it simulates the CANN alone"};
  gcq::CannDemoOptions demo;
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--out", demo.out_dir, "output folder")->capture_default_str();
    sub.add_option("--seed", demo.seed, "random seed")->capture_default_str();
    sub.add_option("--input-steps", demo.input_steps, "steps with the noisy transient input")->capture_default_str();
    sub.add_option("--settle-steps", demo.settle_steps, "steps of free dynamics afterwards")->capture_default_str();
    sub.add_option("--noise", demo.noise, "input noise relative to the input peak")->capture_default_str();
    sub.add_option("--walk-steps", demo.walk_steps, "steps of the moving-bump run")->capture_default_str();
  }
  int run() override {
    demo.cann = gcq::cann_config(flags.resolve());
    std::cout << gcq::cann_demo(demo);
    return 0;
  }
};

struct CodebookCommand : Command {
  ConfigFlags flags{"gcq codebook", {"cann", "codebook"}, "it writes the codebook alone"};
  std::string out = "codebook.npy";
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--out", out, "output .npy file")->capture_default_str();
  }
  int run() override { return run_codebook(flags.resolve(), out); }
};

struct QuantizeCommand : Command {
  ConfigFlags flags{"gcq quantize", {"cann", "codebook", "actions", "quantizer"},
                    "it quantizes given latents with the config's action map"};
  std::string latents, actions, out = "out/quantize";
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--latents", latents, "latents .npy, float (B, T, M, D)")->required();
    sub.add_option("--actions", actions, "actions .npy, integer ids (B, T-1); optional when T = 1");
    sub.add_option("--out", out, "output folder")->capture_default_str();
  }
  int run() override { return run_quantize(flags.resolve(), latents, actions, out); }
};

struct DatasetCommand : Command {
  ConfigFlags flags{"gcq dataset", {"data"}, "it writes the training episodes of data.*"};
  std::string out;
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--out", out, "output folder (default: data/DATA.NAME)");
  }
  int run() override {
    const auto rc = gcq::run_config(flags.resolve());
    std::cout << gcq::make_dataset(rc)->save(out.empty() ? "data/" + rc.data.name : out) << "\n";
    return 0;
  }
};

struct PreviewCommand : Command {
  ConfigFlags flags{"gcq preview", {"data"}, "it draws episodes of data.*"};
  std::string out = "out/preview.png";
  int64_t episodes = 4, frames = 12;
  bool unseen = false;
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--out", out, "output PNG")->capture_default_str();
    sub.add_option("--episodes", episodes, "episodes (rows)")->capture_default_str();
    sub.add_option("--frames", frames, "frames per episode (columns)")->capture_default_str();
    sub.add_flag("--unseen", unseen, "episodes of unseen worlds instead of held-out episodes of the training worlds");
  }
  int run() override {  // resolve() sets the threads
    std::cout << gcq::write_preview(*gcq::make_dataset(gcq::run_config(flags.resolve())), out, episodes, frames, unseen)
              << "\n";
    return 0;
  }
};

// gcq data inspect | validate | preview | convert: one ConfigFlags (data.*) per action.
struct DataCommand : Command {
  ConfigFlags inspect{"gcq data inspect", {"data"}, "it describes the dataset of data.*"},
      validate{"gcq data validate", {"data", "model"}, "it checks the dataset of data.* against the world model's map"},
      preview{"gcq data preview", {"data"}, "it draws episodes of data.*"},
      convert{"gcq data convert", {"data"}, "it writes the dataset of data.*"};
  CLI::App *inspect_app = nullptr, *validate_app = nullptr, *preview_app = nullptr, *convert_app = nullptr;
  std::string preview_out = "out/preview.png", convert_out, frames = "npy";
  int64_t episodes = 4, columns = 12;
  bool unseen = false;
  void setup(CLI::App& sub) override {
    sub.require_subcommand(1);
    inspect_app = sub.add_subcommand("inspect", "describe the dataset: frames, actions and their moves, splits, steps");
    validate_app = sub.add_subcommand(
        "validate", "read every file and episode of the dataset and check it against the world model's action map");
    preview_app = sub.add_subcommand("preview", "write a PNG grid of the dataset's episodes");
    convert_app = sub.add_subcommand(
        "convert", "write the dataset as an episode folder (data.name episodes reads it), frames as .npy or PNG files");
    inspect.add_to(inspect_app);
    validate.add_to(validate_app);
    preview.add_to(preview_app);
    convert.add_to(convert_app);
    preview_app->add_option("--out", preview_out, "output PNG")->capture_default_str();
    preview_app->add_option("--episodes", episodes, "episodes (rows)")->capture_default_str();
    preview_app->add_option("--frames", columns, "frames per episode (columns)")->capture_default_str();
    preview_app->add_flag("--unseen", unseen, "episodes of unseen worlds instead of held-out episodes");
    convert_app->add_option("--out", convert_out, "output folder")->required();
    convert_app->add_option("--frames", frames, "frames as one frames.npy or as PNG files (frames/EEEEEE/TTTT.png)")
        ->check(CLI::IsMember({"npy", "png"}))
        ->capture_default_str();
  }
  int run() override {
    if (inspect_app->parsed()) {
      std::cout << gcq::describe_dataset(*gcq::make_dataset(gcq::run_config(inspect.resolve()))) << "\n";
    } else if (validate_app->parsed()) {
      // Every file is read and checked as the dataset is made; then the world model's map.
      const auto rc = gcq::run_config(validate.resolve());
      const auto ds = gcq::make_dataset(rc);
      const auto map = gcq::model_action_map(*ds, rc.model);
      for (bool u : {false, true}) ds->heldout(u, ds->is_static() ? 1 : 0, ds->is_static() ? 0 : 1);
      std::cout << gcq::describe_dataset(*ds) << "\nvalid: " << ds->name() << "'s " << map.num_actions()
                << " actions map onto " << rc.model.moving_modules << " moving modules\n";
    } else if (preview_app->parsed()) {
      std::cout << gcq::write_preview(*gcq::make_dataset(gcq::run_config(preview.resolve())), preview_out, episodes,
                                      columns, unseen)
                << "\n";
    } else {
      const auto rc = gcq::run_config(convert.resolve());
      const auto ds = gcq::make_dataset(rc);
      GCQ_CHECK(frames == "npy" || rc.data.name != "maze", "gcq data convert",
                "the maze's folder format keeps its frames in frames.npy (--frames png is for episode folders)");
      std::cout << ds->save(convert_out) << "\n";
      if (frames == "png") {  // the folder rewritten with a PNG a frame
        gcq::save_episode_folder(convert_out, gcq::load_episode_folder(convert_out), "png");
        std::cout << "frames as PNG files -> " << convert_out << "/frames/\n";
      }
    }
    return 0;
  }
};

struct TrainCommand : Command {
  ConfigFlags flags{"gcq train", kRunSections,
                    "the world model builds its action map from the dataset's moves and model.*_modules"};
  std::string run_dir = "runs/maze";
  bool resume = false;
  double dist_timeout = 120;
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--run", run_dir, "run folder (config, checkpoint, metrics)")->capture_default_str();
    sub.add_flag("--resume", resume,
                 "continue the run folder's checkpoint (a group that torchrun restarts does so by itself)");
    add_device(sub);
    sub.add_option("--dist-timeout", dist_timeout,
                   "data-parallel (torchrun): seconds a rank waits on the others before it ends with an error")
        ->capture_default_str()
        ->check(CLI::PositiveNumber);
  }
  int run() override {
    const auto cfg = flags.resolve();
    gcq::setup_device(device);
    // Launched by torchrun (or with its variables set by hand or from Slurm's): data-parallel.
    gcq::dist::init_from_environment(dist_timeout);
    // A group that torchrun restarted (--max_restarts) resumes the folder's last checkpoint,
    // with the same config check as --resume, or starts afresh when none was written yet.
    const int restarts = gcq::dist::launch_environment().restarts;
    const bool restarted = restarts > 0 && !resume && gcq::file_exists(run_dir + "/checkpoint.pt");
    if (restarts > 0 && gcq::dist::rank() == 0)
      std::cerr << "gcq train: torchrun restart " << restarts << " (TORCHELASTIC_RESTART_COUNT): "
                << (resume || restarted ? "resuming " + run_dir + "/checkpoint.pt" : "no checkpoint yet, starting afresh")
                << "\n";
    const auto r = gcq::train_world_model(cfg, run_dir, resume || restarted);
    if (gcq::dist::rank() != 0) return 0;
    if (r.already_finished) {
      std::cout << "gcq train: " << run_dir << " is already trained (step " << r.step << " of train.steps = "
                << cfg["train"]["steps"] << "); nothing to do. To train longer, start a new --run folder.\n";
      return 0;
    }
    std::cout << "trained " << r.step << " steps in " << r.seconds << " s: loss " << r.loss;
    if (!std::isnan(r.psnr)) std::cout << ", PSNR " << r.psnr << " dB (training batch)";
    std::cout << " -> " << run_dir << "\n";
    return 0;
  }
};

struct EvalCommand : Command {
  ConfigFlags flags{"gcq eval", {"eval"}, "the model and its data come from the run folder's config"};
  std::string run_dir = "runs/maze", out;
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    sub.add_option("--run", run_dir, "run folder")->capture_default_str();
    sub.add_option("--out", out, "output folder (default: RUN/eval)");
    add_device(sub);
  }
  int run() override {
    // Only eval.* options may change what is evaluated; the model comes from the run.
    const auto given = flags.resolve();
    gcq::setup_device(device);
    const auto dir = out.empty() ? run_dir + "/eval" : out;
    const auto m = gcq::evaluate_world_model(run_dir, dir, {{"eval", given["eval"]}});
    save_options(app, dir, {{"eval", given["eval"]}});
    // One line per set: in context, then H = 1 / 32 / 128 beside the repeat-last-frame row, in
    // the dataset's own frame metrics (errors as percentages too), then the map.
    if (m.value("static", false)) {  // single images: reconstruction alone, beside the mean training image
      for (const char* set : {gcq::kHeldoutSet, gcq::kUnseenSet}) {
        const auto& s = m[set];
        std::cout << set << ": " << s["frames"] << " images, PSNR " << gcq::fmt(s["psnr"].get<double>(), 2)
                  << " dB, SSIM " << gcq::fmt(s["ssim"].get<double>(), 3) << ", codes used " << s["codes_used"] << " of "
                  << s["codebook_size"] << " (perplexity " << gcq::fmt(s["code_perplexity"].get<double>(), 1) << "), "
                  << gcq::fmt(s["bits_per_image"].get<double>(), 0) << " bits per image (mean training image: "
                  << gcq::fmt(s["mean_image"]["psnr"].get<double>(), 2) << " dB)\n";
      }
      std::cout << "-> " << dir << "/metrics.json, " << dir << "/report.html\n";
      return 0;
    }
    const auto names = m["frame_metrics"].get<std::vector<std::string>>();
    auto figures = [&](const Json& at, const std::string& prefix, const std::string& suffix) {
      std::string out;
      for (const auto& n : names) {
        const bool error = gcq::is_error_metric(n);
        out += ", " + n + " " + gcq::fmt(100 * at[prefix + n + suffix].get<double>(), error ? 3 : 1) + "%";
      }
      return out;
    };
    for (const char* set : {gcq::kHeldoutSet, gcq::kUnseenSet}) {
      const auto& s = m[set];
      std::cout << set << ": PSNRr " << gcq::fmt(s["psnr_r"].get<double>(), 2) << " dB" << figures(s, "", "_r")
                << " in context";
      for (const char* h : {"at_1", "at_32", "at_128"})
        if (s.contains(h))
          std::cout << " | H=" << h + 3 << ": PSNRp " << gcq::fmt(s[h]["psnr_p"].get<double>(), 2) << " dB"
                    << figures(s[h], "", "_p") << " (repeat last frame: " << gcq::fmt(s[h]["repeat_last_psnr_p"].get<double>(), 2)
                    << " dB" << figures(s[h], "repeat_last_", "_p") << ")"
                    << (s.contains("intended") ? " (intended actions: " + gcq::fmt(s[h]["intended_psnr_p"].get<double>(), 2) +
                                                     " dB" + figures(s[h], "intended_", "_p") + ")"
                                               : std::string());
      if (s.contains("full_turn")) {  // the agent turns: prediction through a full turn
        const auto& ft = s["full_turn"];
        const int64_t R = ft["turns"].get<int64_t>();
        std::cout << " | full turn (" << R << " left turns): PSNRp " << gcq::fmt(ft["psnr_p"][R - 1].get<double>(), 2) << " dB";
        for (const auto& n : names)
          std::cout << ", " << n << " " << gcq::fmt(100 * ft[n + "_p"][R - 1].get<double>(), 1) << "%";
        if (s["psnr_p"].size() >= static_cast<size_t>(R))
          std::cout << " (the episode's own " << R << " steps: " << gcq::fmt(s["psnr_p"][R - 1].get<double>(), 2) << " dB)";
      }
      if (s.contains("map"))  // the GCQ codes' figures
        std::cout << " | map: moves exact " << gcq::fmt(100 * s["map"]["moves_exact"].get<double>(), 1) << "%, stays exact "
                  << gcq::fmt(100 * s["map"]["stays_exact"].get<double>(), 1) << "%";
      if (m.contains("inferred_actions") && m["inferred_actions"].contains(set))  // trained without actions
        std::cout << " | actions inferred " << gcq::fmt(100 * m["inferred_actions"][set].get<double>(), 1)
                  << "% (true actions through the best relabelling)";
      std::cout << "\n";
    }
    if (m.contains("inferred_actions") && !m["inferred_actions"].contains(gcq::kHeldoutSet))
      std::cout << m["inferred_actions"]["note"].get<std::string>() << "\n";
    std::fflush(stdout);
    std::cout << "(PSNR: " << m["psnr"].get<std::string>() << ") -> " << dir << "/metrics.json\n";
    return 0;
  }
};

struct PredictCommand : Command {
  std::string run_dir = "runs/maze", out, actions = "auto";
  int64_t episodes = 4, context = 8, horizon = 16;
  bool unseen = false;
  void setup(CLI::App& sub) override {
    sub.add_option("--run", run_dir, "run folder")->capture_default_str();
    sub.add_option("--out", out, "output folder (default: RUN/predict)");
    sub.add_option("--episodes", episodes, "episodes")->capture_default_str();
    sub.add_option("--context", context, "context frames L")->capture_default_str();
    sub.add_option("--horizon", horizon, "predicted frames H (at most 16 are drawn)")->capture_default_str();
    sub.add_flag("--unseen", unseen, "use unseen worlds instead of held-out episodes of the training worlds");
    sub.add_option("--actions", actions,
                   "the actions given: intended (the model judges which moves succeed), effective (a blocked move given "
                   "as a stay), or auto (intended when the model judges moves and the data knows them)")
        ->capture_default_str();
    add_device(sub);
    add_threads();
  }
  int run() override {
    gcq::setup_threads(threads);
    gcq::setup_device(device);
    const auto dir = out.empty() ? run_dir + "/predict" : out;
    std::cout << gcq::predict_strips(run_dir, dir, episodes, context, horizon, unseen, actions) << "\n";
    save_options(app, dir);
    return 0;
  }
};

struct PlanCommand : Command {
  std::string run_dir = "runs/maze", out, planners, goal_image, start = "0,0", goal_read = "frame";
  int64_t pairs = 100, max_steps = 200, context = 1;
  bool ceiling = true;
  double loops = -1;
  uint64_t world = 0;
  CLI::Option* planner_opt = nullptr;
  void setup(CLI::App& sub) override {
    // Planners, their order and their help come from the registry.
    std::string help = "comma-separated planners:";
    for (const auto& p : gcq::planner_registry()) {
      planners += (planners.empty() ? "" : ",") + p.name;
      help += "\n  " + p.name + ": " + p.help;
    }
    sub.add_option("--run", run_dir, "run folder")->capture_default_str();
    sub.add_option("--out", out, "output folder (default: RUN/plan)");
    sub.add_option("--pairs", pairs, "start/goal pairs per set (training worlds, unseen worlds)")->capture_default_str();
    planner_opt = sub.add_option("--planner", planners, help)->capture_default_str();
    sub.add_option("--max-steps", max_steps, "step budget per episode")->capture_default_str();
    sub.add_option("--context", context,
                   "greedy reads its position from this many last observations, matched as one clip (1: the current "
                   "observation alone)")
        ->capture_default_str();
    sub.add_option("--goal-read", goal_read,
                   "how greedy quantizes the goal observation: frame (on its own) or joint (with its clip, at a "
                   "displacement the moving modules share)")
        ->capture_default_str();
    sub.add_flag("!--no-ceiling", ceiling, "skip the ceiling rows (greedy, map and lrta with perfect codes on the same pairs)");
    sub.add_option("--loops", loops, "maze: plan in mazes with this fraction of extra passages (default: the run's data.loops)");
    sub.add_option("--goal-image", goal_image, "one episode instead: the goal observation (PNG, RGB, data.image pixels)");
    sub.add_option("--start", start, "with --goal-image: the agent's start state (maze: the cell ROW,COL)")->capture_default_str();
    sub.add_option("--world", world, "with --goal-image: the world (0 .. data.mazes - 1: training mazes)")->capture_default_str();
    add_threads();
  }
  int run() override {
    gcq::setup_threads(threads);
    std::vector<std::string> names;
    std::stringstream ss(planners);
    for (std::string p; std::getline(ss, p, ',');)
      if (!p.empty()) names.push_back(p);
    const auto dir = out.empty() ? run_dir + "/plan" : out;
    if (planner_opt->count() == 0 && !gcq::run_has_validity(run_dir)) {
      // Planners that need the validity head are left out of the default list until it is fitted.
      std::vector<std::string> kept;
      for (const auto& n : names)
        if (!gcq::find_planner(n).needs_judge) kept.push_back(n);
        else std::cerr << "gcq plan: no " << n << " planner: " << run_dir << " has no move-validity head (gcq validity --run " << run_dir << ")\n";
      names = kept;
    }
    if (!goal_image.empty()) return run_one(names, dir);
    GCQ_CHECK(loops == -1 || (loops >= 0 && loops <= 1), "gcq plan", "--loops must be in [0, 1], got " << loops);
    const gcq::Json data = loops >= 0 ? gcq::Json{{"loops", loops}} : gcq::Json::object();
    const auto m = gcq::evaluate_planning(run_dir, dir, pairs, names, {"", max_steps, context, goal_read}, data, ceiling);
    save_options(app, dir);
    for (const char* set : {gcq::kTrainingWorldsSet, gcq::kUnseenSet})
      for (const auto& [p, r] : m[set].items()) {
        std::printf("%s, %s: %lld/%lld reached, path %.2fx shortest (mean over successes), %lld within 1.5x, %.1f ms/step\n",
                    set, p.c_str(), static_cast<long long>(r["success"].get<int64_t>()), static_cast<long long>(pairs),
                    r["mean_path_ratio"].is_number() ? r["mean_path_ratio"].get<double>() : NAN,
                    static_cast<long long>(r["within_1_5x"].get<int64_t>()), 1e3 * r["seconds_per_step"].get<double>());
      }
    std::fflush(stdout);
    std::cout << "-> " << dir << "/metrics.json and routes_*.png\n";
    return 0;
  }
  // --goal-image: one episode.
  int run_one(std::vector<std::string> names, const std::string& dir) {
    if (planner_opt->count() == 0) names = {"map"};
    GCQ_CHECK(names.size() == 1, "gcq plan", "--goal-image runs one planner; got --planner " << planners);
    save_options(app, dir);
    const auto r = gcq::plan_single(run_dir, dir + "/route.png", world, start, goal_image,
                                    {names[0], max_steps, context, goal_read});
    std::cout << (r["success"].get<bool>() ? "reached the goal" : "did not reach the goal") << " in " << r["steps"]
              << " steps (shortest " << r["shortest"] << ") -> " << r["route_png"].get<std::string>() << "\n";
    return 0;
  }
};

struct InverseCommand : Command {
  std::string run_dir = "runs/maze", out;
  int64_t episodes = 32;
  void setup(CLI::App& sub) override {
    sub.add_option("--run", run_dir, "run folder")->capture_default_str();
    sub.add_option("--out", out, "output folder (default: RUN/inverse)");
    sub.add_option("--episodes", episodes, "held-out episodes per set (training worlds, unseen worlds)")->capture_default_str();
    add_threads();
  }
  int run() override {
    gcq::setup_threads(threads);
    const auto dir = out.empty() ? run_dir + "/inverse" : out;
    const auto m = gcq::evaluate_inverse(run_dir, dir, episodes);
    save_options(app, dir);
    for (const char* set : {gcq::kHeldoutSet, gcq::kUnseenSet})
    {
      std::printf("%s: actions recovered %.1f%% (moves only %.1f%%)\n", set, 100 * m[set]["accuracy"].get<double>(),
                  100 * m[set]["accuracy_moves"].get<double>());
      if (!m[set].contains("intended")) continue;
      const auto& q = m[set]["intended"];
      auto pct = [](const gcq::Json& v) { return v.is_number() ? gcq::fmt(100 * v.get<double>(), 1) + "%" : std::string("n/a (no head)"); };
      std::printf("%s, intended actions: moves that moved recovered %s; blocked moves seen as no move %s, reported blocked %s; stays %s\n",
                  set, pct(q["moves_recovered"]).c_str(), pct(q["blocked_seen_as_no_move"]).c_str(),
                  pct(q["blocked_reported"]).c_str(), pct(q["stays_recovered"]).c_str());
    }
    std::fflush(stdout);
    std::cout << "-> " << dir << "/metrics.json and transfer_*.png\n";
    return 0;
  }
};

struct ValidityCommand : Command {
  std::string run_dir = "runs/maze";
  gcq::ValidityOptions options;
  void setup(CLI::App& sub) override {
    sub.add_option("--run", run_dir, "run folder")->capture_default_str();
    sub.add_option("--episodes", options.episodes, "training episodes to read codes from (0: all)")->capture_default_str();
    sub.add_option("--epochs", options.epochs, "passes over their transitions")->capture_default_str();
    sub.add_option("--eval-episodes", options.eval_episodes, "held-out and unseen episodes scored")->capture_default_str();
    sub.add_option("--window", options.window, "the head's window radius (0: the run's validity.window)")->capture_default_str();
    sub.add_option("--lr", options.lr, "learning rate (0: the run's validity.lr)")->capture_default_str();
    sub.add_option("--static-from", options.static_from,
                   "static codes of the move's own frame (same) or of a frame with the agent elsewhere (other)")
        ->capture_default_str();
    add_threads();
  }
  int run() override {
    gcq::setup_threads(threads);
    const auto r = gcq::fit_validity(run_dir, options);
    auto print = [](const gcq::Json& scores, const std::string& who) {
      for (const char* set : {"training", gcq::kHeldoutSet, gcq::kUnseenSet}) {
        const auto& s = scores[set];
        std::printf("%s, %s: moves judged right %.2f%% of %lld intended moves; blocked: precision %.2f%%, recall %.2f%% (%lld blocked)\n",
                    who.c_str(), set, 100 * s["accuracy"].get<double>(), static_cast<long long>(s["transitions"].get<int64_t>()),
                    100 * s["blocked_precision"].get<double>(), 100 * s["blocked_recall"].get<double>(),
                    static_cast<long long>(s["blocked"].get<int64_t>()));
      }
    };
    print(r, "fitted on frozen codes");
    if (r.contains("trained_with_model")) print(r["trained_with_model"], "trained with the model");
    std::fflush(stdout);
    std::cout << "-> " << run_dir << "/validity.pt and validity.json (" << gcq::fmt(r["seconds"].get<double>(), 1) << " s)\n";
    return 0;
  }
};

struct ExperimentCommand : Command {
  ConfigFlags flags{"gcq experiment", kRunSections, "its variants are world models trained like gcq train's"};
  gcq::ExperimentOptions ex;
  void setup(CLI::App& sub) override {
    flags.add_to(&sub);
    std::string help = "the experiment:";
    for (const auto& e : gcq::experiment_registry()) help += "\n  " + e.name + ": " + e.title;
    sub.add_option("name", ex.name, help)->required();
    sub.add_option("--preset", ex.preset, "quick (<= 30 min on 2 cores) or full")->capture_default_str();
    sub.add_option("--out", ex.out_dir, "output folder (default: runs/experiments/NAME-PRESET)");
    sub.add_option("--run", ex.run_dir, "init-length, pred-length: evaluate this trained run instead of training one");
    sub.add_option("--dynamics-steps", ex.dynamics_steps,
                   "compare: each two-stage model's dynamics steps on its frozen codes (default: train.steps)")
        ->check(CLI::Range(int64_t(1), int64_t(100000000)));
    sub.add_option("--seeds", ex.seeds,
                   "codes, action-noise, scaling: seeds per variant (train.seed on); rows are mean ± sd over them")
        ->capture_default_str()
        ->check(CLI::Range(int64_t(1), int64_t(100)));
    add_device(sub);
  }
  int run() override {
    Json base;
    try {
      base = gcq::experiment_base_config(ex.name, ex.preset);
    } catch (const std::exception& e) {
      throw gcq_usage::UsageError(e.what());  // an unknown experiment or preset
    }
    const auto cfg = flags.resolve(base);
    gcq::setup_device(device);
    gcq::run_experiment(ex, cfg);
    return 0;
  }
};

struct FeatnetCommand : Command {
  std::string out = gcq::default_featnet_path();
  gcq::GcqNetTrainOptions options;
  void setup(CLI::App& sub) override {
    sub.add_option("--out", out, "weights file")->capture_default_str();
    sub.add_option("--epochs", options.epochs, "epochs over the 60k training images")->capture_default_str();
    sub.add_option("--seed", options.seed, "seed")->capture_default_str();
    sub.add_option("--data", options.data_dir, "Fashion-MNIST folder (Debian's dataset-fashion-mnist)")->capture_default_str();
    add_threads();
  }
  int run() override {
    gcq::setup_threads(threads);
    const auto slash = out.find_last_of('/');
    if (slash != std::string::npos && slash > 0) gcq::make_dirs(out.substr(0, slash));
    const auto r = gcq::train_gcqnet(out, options);
    std::printf("%s: test accuracy %.2f%% (Fashion-MNIST t10k), %.0f s, checksum %s -> %s\n", gcq::kGcqNetName,
                100 * r.test_accuracy, r.seconds, r.checksum.c_str(), out.c_str());
    const bool defaults = options.epochs == gcq::GcqNetTrainOptions().epochs && options.seed == 0;
    if (defaults && r.checksum == gcq::kGcqNetChecksum) std::printf("the documented weights (docs/metrics.md)\n");
    if (defaults && r.checksum != gcq::kGcqNetChecksum)
      std::printf("NOT the documented weights %s (docs/metrics.md): please report this build\n", gcq::kGcqNetChecksum);
    return 0;
  }
};

struct ExportCommand : Command {
  std::string run_dir = "runs/maze", out, format = "auto";
  void setup(CLI::App& sub) override {
    sub.add_option("--run", run_dir, "run folder")->capture_default_str();
    sub.add_option("--out", out, "output file (default: RUN/export.npz, or RUN/export.safetensors)");
    sub.add_option("--format", format, "npz, safetensors, or auto (safetensors when --out ends in .safetensors)")
        ->capture_default_str();
    add_threads();
  }
  int run() override {
    gcq::setup_threads(threads);
    const auto s = gcq::export_run(run_dir, out, format);
    std::cout << "exported " << s.tensors << " tensors (" << s.scalars << " values) and the resolved config ("
              << (s.format == "npz" ? "members config.json and export.json" : "__metadata__ config.json and export.json")
              << ") -> " << s.path << "\n";
    return 0;
  }
};

template <class C>
std::unique_ptr<Command> make() {
  return std::make_unique<C>();
}

struct CommandInfo {
  const char* name;
  const char* help;
  std::unique_ptr<Command> (*make)();
};

// Every subcommand, in the order of `gcq --help`.
const std::vector<CommandInfo> kCommands = {
    {"cann", "simulate the CANN and write PNG images of its bump dynamics", make<CannCommand>},
    {"codebook", "write the K x D bump codebook of a configuration as .npy", make<CodebookCommand>},
    {"quantize", "quantize latents (B,T,M,D) .npy with actions (B,T-1) .npy", make<QuantizeCommand>},
    {"data", "inspect, validate, preview and convert datasets (gcq data inspect --data.name photo)", make<DataCommand>},
    {"dataset", "write the dataset's training episodes as a folder that data.dir loads", make<DatasetCommand>},
    {"preview", "write a PNG grid of the dataset's episodes", make<PreviewCommand>},
    {"train", "train a world model (model.kind) on the dataset (data.name; the built-in maze by default) into a run folder", make<TrainCommand>},
    {"eval", "evaluate a trained run: PSNR/SSIM/agent accuracy per horizon step", make<EvalCommand>},
    {"predict", "write PNG strips: context | prediction | ground truth", make<PredictCommand>},
    {"validity", "fit the move-validity head on the model's frozen codes (which intended moves succeed)", make<ValidityCommand>},
    {"plan", "planning evaluation: reach goal observations in training and unseen worlds", make<PlanCommand>},
    {"inverse", "inverse model: recover actions from observation sequences; action transfer", make<InverseCommand>},
    {"experiment", "run one of the paper's experiments (GCQ's, and GCQ against the baselines): tables next to the paper's, report.html", make<ExperimentCommand>},
    {"export", "write a trained run's weights and resolved config as .npz (numpy) or .safetensors", make<ExportCommand>},
    {"featnet", "train the gcqnet-v1 feature network behind FD-gcqnet (Fashion-MNIST)", make<FeatnetCommand>},
};

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"gcq: Grid-like Code Quantization (CANN bump codebooks, action-conditioned quantization)"};
  app.require_subcommand(1);
  app.fallthrough();  // --debug may come after the subcommand
  bool debug = false;
  app.add_flag("--debug", debug, "on an error, print LibTorch's C++ backtrace too (also: GCQ_DEBUG=1)");
  std::vector<std::unique_ptr<Command>> commands;
  for (const auto& info : kCommands) {
    commands.push_back(info.make());
    commands.back()->app = app.add_subcommand(info.name, info.help);
    commands.back()->setup(*commands.back()->app);
  }
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    if (e.get_exit_code() == static_cast<int>(CLI::ExitCodes::Success)) return app.exit(e);  // --help
    std::cerr << gcq_usage::usage_line(app, std::vector<std::string>(argv + 1, argv + argc), e) << "\n";
    return gcq_usage::kUsageError;
  }
  gcq::install_stop_handlers();  // SIGINT/SIGTERM: training saves a checkpoint and stops
  for (auto& c : commands) {
    if (!c->app->parsed()) continue;
    try {
      return c->run();
    } catch (const gcq::Interrupted& e) {
      std::cerr << "gcq " << c->app->get_name() << ": " << e.what() << "\n";
      return 128 + e.signal();
    } catch (const gcq_usage::UsageError& e) {
      std::cerr << gcq::error_line("gcq " + c->app->get_name(), e, false) << "\n";
      return gcq_usage::kUsageError;
    } catch (const std::exception& e) {
      if (const char* env = std::getenv("GCQ_DEBUG"); env && *env && std::string(env) != "0") debug = true;
      std::cerr << gcq::error_line("gcq " + c->app->get_name(), e, debug) << "\n";
      return 1;
    }
  }
  return 0;
}
