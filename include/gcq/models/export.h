// Exporting a trained run for other tools (`gcq export`): every named parameter and buffer
// of the model, under the names the C++ modules register (floating tensors as float32,
// integer buffers as int64), with the run's resolved config, as an .npz (numpy.load) or a
// .safetensors file. Left out: the optimizer's state, and reading an export back into gcq
// (the run's checkpoint.pt is that).
#pragma once
#include <torch/torch.h>

#include <nlohmann/json.hpp>
#include <string>
#include <utility>
#include <vector>

#include "gcq/models/model.h"

namespace gcq {

constexpr const char* kExportFormat = "gcq-export-1";

struct ExportSummary {
  std::string path, format;  // format: "npz" or "safetensors"
  int64_t tensors = 0, scalars = 0;
};

// The module's tensors by name: parameters, then buffers, floating ones as float32.
std::vector<std::pair<std::string, torch::Tensor>> export_tensors(torch::nn::Module& module);
// What an export holds beside the config (export.json): the format tag, the model kind and,
// for GCQ, what a reader without gcq's datasets cannot derive from the config alone: the
// resolved backbone (its patch shift comes from the dataset), the action map (every action's
// displacement of every module, (A, M, 2) lattice steps) and the codebook's geometry.
nlohmann::json export_metadata(WorldModel& model);
// Writes the model and `config` to `path` atomically. format: "npz" (members NAME.npy, plus
// config.json.npy and export.json.npy holding the JSON texts as uint8) or "safetensors" (the
// two JSON texts under "__metadata__" as "config.json" and "export.json").
ExportSummary export_model(WorldModel& model, const nlohmann::json& config, const std::string& path,
                           const std::string& format);
// `gcq export`: the run folder's model and config. out empty: RUN/export.npz (or
// .safetensors); format "auto": safetensors when out ends in .safetensors, else npz.
ExportSummary export_run(const std::string& run_dir, const std::string& out, const std::string& format);

// Writes tensors as a .safetensors file (an 8-byte little-endian header length, the JSON
// header with dtype, shape and data_offsets per tensor and `metadata` as "__metadata__", then
// the raw little-endian data), atomically.
void save_safetensors(const std::string& path, const std::vector<std::pair<std::string, torch::Tensor>>& tensors,
                      const std::vector<std::pair<std::string, std::string>>& metadata);

}  // namespace gcq
