// What the experiments share (experiment.cpp, compare.cpp): training and evaluating their
// runs with caching, the numbers of a row, and the write-up they build up as they run.
#pragma once
#include <sstream>
#include <string>
#include <vector>

#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/experiments/experiment.h"

namespace gcq {

// What an experiment writes: results.json, results.md and report.html, built up as it runs.
struct Writeup {
  Json results;
  HtmlReport report;
  std::ostringstream md;
  std::vector<PlotSpec> plots;
  Table held, unseen;  // our rows, per evaluation set

  void emit_tables();
};

namespace experiment_parts {

// Trains a run (resuming an interrupted one, skipping a finished one).
void train_variant(const Json& cfg, const std::string& dir);
// Whether file a exists and is no older than file b (which exists).
bool newer(const std::string& a, const std::string& b);
// gcq eval's metrics for a run, cached in out_dir (recomputed when the checkpoint is newer).
Json eval_cached(const std::string& run, const std::string& out_dir, const Json& eval_cfg);
int64_t run_parameters(const std::string& run);
// "12.3%" of a fraction; a number of j[k] with d decimals, or "n/a".
std::string pct(const Json& v);
std::string num(const Json& j, const char* k, int d = 2);
// Markdown with pipe tables -> report tables and paragraphs.
void add_markdown(HtmlReport& report, const std::string& text);

}  // namespace experiment_parts

// gcq experiment compare (compare.cpp): GCQ against VQ+UNet and VQ+Transformer.
void compare_world_models(const ExperimentOptions& opt, const Experiment& ex, const Json& cfg, const std::string& out,
                          int64_t H, Writeup& w);

// gcq experiment static (compare.cpp): GCQ, VQ-VAE and FSQ on single frames at equal bits.
void static_quantizers(const ExperimentOptions& opt, const Experiment& ex, const Json& cfg, const std::string& out,
                       int64_t H, Writeup& w);

}  // namespace gcq
