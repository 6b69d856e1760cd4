// The schema of every option, made from the modules' typed sections, and their reading.
#include "gcq/options.h"

#include "gcq/core/common.h"
#include "gcq/data/dataset.h"
#include "gcq/models/model.h"
#include "gcq/nets/backbones.h"

namespace gcq {

const Schema& schema() {
  static const Schema s = [] {
    Schema s;
    declare_section<CannConfig>(s, "cann");            // method §2
    declare_section<CodebookConfig>(s, "codebook");    // method §3
    declare_section<ActionOptions>(s, "actions");      // method §3
    std::vector<std::string> matchers = {"auto"};
    for (const auto& m : matcher_names()) matchers.push_back(m);
    declare_section<QuantizerOptions>(s, "quantizer", matchers);  // method §4
    declare_section<VqOptions>(s, "vq");
    declare_section<FsqOptions>(s, "fsq");
    declare_section<DataOptions>(s, "data", dataset_names());
    declare_section<ModelOptions>(s, "model", backbone_names(), world_model_names());
    declare_section<ValidityConfig>(s, "validity");
    declare_section<BaselineOptions>(s, "baseline");
    declare_section<TrainOptions>(s, "train");
    declare_section<EvalOptions>(s, "eval");
    return s;
  }();
  return s;
}

RunConfig run_config(const Json& resolved) {
  RunConfig rc;
  rc.cann = read_section<CannConfig>(resolved, "cann");
  rc.codebook = read_section<CodebookConfig>(resolved, "codebook");
  rc.codebook.cann = rc.cann;
  rc.actions = read_section<ActionOptions>(resolved, "actions");
  rc.quantizer = read_section<QuantizerOptions>(resolved, "quantizer");
  rc.vq = read_section<VqOptions>(resolved, "vq");
  rc.fsq = read_section<FsqOptions>(resolved, "fsq");
  rc.data = read_section<DataOptions>(resolved, "data");
  rc.model = read_section<ModelOptions>(resolved, "model");
  rc.validity = read_section<ValidityConfig>(resolved, "validity");
  rc.baseline = read_section<BaselineOptions>(resolved, "baseline");
  rc.train = read_section<TrainOptions>(resolved, "train");
  rc.eval = read_section<EvalOptions>(resolved, "eval");
  rc.json = resolved;
  return rc;
}

CannConfig cann_config(const Json& cfg) { return read_section<CannConfig>(cfg, "cann"); }

CodebookConfig codebook_config(const Json& cfg) {
  auto c = read_section<CodebookConfig>(cfg, "codebook");
  c.cann = cann_config(cfg);
  return c;
}

ActionMap action_map(const Json& cfg, int64_t num_modules) {
  return action_map(read_section<ActionOptions>(cfg, "actions"), num_modules);
}

QuantizerOptions quantizer_options(const Json& cfg) { return read_section<QuantizerOptions>(cfg, "quantizer"); }


}  // namespace gcq
