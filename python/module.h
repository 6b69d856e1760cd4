// What the two halves of the compiled module share (module.cpp: the codebook, the action
// maps, GCQ and trained runs; module_train.cpp: the registry's quantizers, training and the
// datasets).
#pragma once
#include <torch/extension.h>

#include <string>

#include "gcq/core/config.h"

namespace gcq::python_module {

// The defaults with the sections in `text` (a JSON object) merged over them, checked;
// `source` names the caller in errors ("gcq.GCQ").
Json resolved(const std::string& text, const std::string& source);
// Python's view of a JSON value (a dict, list, number, ...).
pybind11::object to_python(const Json& j);
// Integer actions as int64; an undefined tensor stays undefined. Errors name op.
torch::Tensor as_actions(const torch::Tensor& actions, const std::string& op);

// Adds gcq._gcq.RegistryQuantizer, train and dataset to the module.
void bind_quantizers_and_training(pybind11::module_& m);

}  // namespace gcq::python_module
