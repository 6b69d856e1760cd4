// gcq's options: every option of every module, declared once (key, default, help, check),
// and the typed views that read a resolved config. The one place that knows all modules'
// options; the machinery is core/config.h.
#pragma once
#include "gcq/cann/codebook.h"
#include "gcq/core/config.h"
#include "gcq/quantizers/gcq.h"

namespace gcq {

// All of gcq's options.
const Schema& schema();

// Typed views of a resolved config.
CannConfig cann_config(const Json& cfg);
CodebookConfig codebook_config(const Json& cfg);
ActionMap action_map(const Json& cfg, int64_t num_modules);
QuantizerOptions quantizer_options(const Json& cfg);

}  // namespace gcq
