// The paper's GCQ-only experiments on the built-in maze (method §7), as one command:
//   gcq experiment NAME [--preset quick|full] [--out DIR] [--run RUN] [config flags]
//   codes        fixed vs learnable codes (Table 2, Eq. 12 with gamma) and a learnable action scale
//   init-length  prediction quality against the number of context frames L (Fig. 4C)
//   pred-length  prediction quality against the prediction step (Fig. 4D; the rebuttal's GCQ row)
//   action-noise training with 1, 2, 4, 8, 16 % of the action labels replaced (rebuttal table)
//   scaling      model size against prediction quality and planning (Fig. 4A/B, rebuttal planning)
// Each variant trains into DIR/<variant> (resumed when interrupted, skipped when done) and is
// evaluated with gcq eval's metrics (cached in DIR/<variant>/eval). The experiment writes
// DIR/results.json, DIR/results.md (our table next to the paper's figures, marked as the
// paper's, on its datasets and sizes) and the self-contained DIR/report.html.
// Presets: "quick" fits in 30 minutes on 2 CPU cores, compare in about an hour (few training
// steps: a check that the pipeline and the direction of an effect hold, not the paper's
// numbers); "full" trains every
// variant as long as the default run. Config flags given on the command line apply to every
// variant (a variant's own setting wins for the key it varies).
//   compare      GCQ against the two-stage baselines VQ+UNet and VQ+Transformer (method §7): prediction
//                against the horizon, parameters, bits and training time (compare.cpp)
// Left out: other datasets.
#pragma once
#include <string>
#include <vector>

#include "gcq/options.h"

namespace gcq {

struct ExperimentOptions {
  std::string name;
  std::string preset = "quick";
  std::string out_dir;  // empty: runs/experiments/<name>-<preset>
  // init-length and pred-length evaluate one trained model: this run folder when given, else
  // one trained into out_dir/base.
  std::string run_dir;
  // compare: each dynamics model's steps on its frozen codes (0: train.steps, as the others).
  int64_t dynamics_steps = 0;
  // codes, action-noise, scaling: each variant trained and evaluated at this many seeds
  // (train.seed, train.seed + 1, ...); its row is the mean ± sd over them.
  int64_t seeds = 3;
};

struct Variant {
  std::string id, label;
  Json overrides;  // config settings of this variant
  double x = 0;    // its position on the experiment's plot axis
};

struct Writeup;  // what an experiment writes (experiment.cpp)

// An experiment: what it varies, the paper's figures, its variants (one trained model each)
// or a sweep over one trained model, and its own parts of the write-up.
struct Experiment {
  std::string name, title, axis;  // axis: what the rows vary
  std::string paper;              // the paper's figures (Markdown), marked as the paper's
  int64_t quick_steps;            // training steps per model in the quick preset
  // One trained model per variant (nullptr: one model, read by `sweep`).
  std::vector<Variant> (*variants)(bool full);
  // The sweep over one trained model `run`: fills the write-up's tables, results and plots.
  void (*sweep)(const std::string& run, const std::string& out, const Json& cfg, int64_t H, const Experiment& ex,
                Writeup& w);
  // After a variant's evaluation: more figures into its results row r (may be nullptr).
  void (*after_eval)(const ExperimentOptions& opt, const std::string& dir, Json& r);
  // After the variants' tables: its own paragraphs, tables and plots (may be nullptr).
  void (*write_more)(const Experiment& ex, const std::vector<Variant>& vs, Writeup& w);
  // An experiment of its own shape (variants and sweep nullptr): it trains, evaluates and
  // writes its tables and plots into w (compare: several kinds of world model).
  void (*whole)(const ExperimentOptions& opt, const Experiment& ex, const Json& cfg, const std::string& out, int64_t H,
                Writeup& w) = nullptr;
  // Its evaluation horizon in both presets (0: the presets' own).
  int64_t horizon = 0;
};

// Every experiment. Adding one: its variants (or sweep) and write-up parts, and one line in
// this table (experiment.cpp); the conformance test covers it.
const std::vector<Experiment>& experiment_registry();
const std::vector<std::string>& experiment_names();
// The config every variant starts from: the defaults, then the preset's settings.
Json experiment_base_config(const std::string& name, const std::string& preset);
// `cfg` is the base config with the user's flags applied. Returns results.json's content.
Json run_experiment(const ExperimentOptions& options, const Json& cfg);

}  // namespace gcq
