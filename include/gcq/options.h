// gcq's options: every module's typed section (declared once, in the module's header), the
// schema made from them, and RunConfig: a resolved config read into the sections once, at
// the command. Below the command, code takes these structs, never JSON by key.
#pragma once
#include "gcq/cann/codebook.h"
#include "gcq/core/config.h"
#include "gcq/data/options.h"
#include "gcq/eval/options.h"
#include "gcq/models/options.h"
#include "gcq/quantizers/gcq.h"
#include "gcq/quantizers/options.h"
#include "gcq/train/options.h"

namespace gcq {

// All of gcq's options (sections cann, codebook, actions, quantizer, vq, fsq, data, model,
// validity, baseline, train, eval).
const Schema& schema();

// A resolved config, typed. `json` keeps the resolved JSON (what run folders save).
struct RunConfig {
  CannConfig cann;
  CodebookConfig codebook;  // codebook.cann is cann
  ActionOptions actions;
  QuantizerOptions quantizer;
  VqOptions vq;
  FsqOptions fsq;
  DataOptions data;
  ModelOptions model;
  ValidityConfig validity;
  BaselineOptions baseline;
  TrainOptions train;
  EvalOptions eval;
  Json json;
};
// Reads a resolved config (schema().defaults() with overrides merged) into its sections.
RunConfig run_config(const Json& resolved);

// Views of a resolved config, for callers that hold the JSON (tests, the quantize command).
CannConfig cann_config(const Json& cfg);
CodebookConfig codebook_config(const Json& cfg);
ActionMap action_map(const Json& cfg, int64_t num_modules);
QuantizerOptions quantizer_options(const Json& cfg);

}  // namespace gcq
