// Training state on disk: checkpoints (model, optimizer, step, RNG state, resolved config)
// written atomically, a JSON-lines metrics log that survives resumes, and a progress bar.
// Left out: sharded or distributed checkpoints.
#pragma once
#include <torch/torch.h>

#include <chrono>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace gcq {

struct CheckpointState {
  int64_t step = 0;
  nlohmann::json config;  // the resolved config of the run
  nlohmann::json extra;   // anything else the trainer wants back (best loss, data cursor, ...)
};

// Writes model parameters and buffers, the optimizer state (when given), the step, the
// global CPU RNG state and the config to `path` atomically.
void save_checkpoint(const std::string& path, torch::nn::Module& model, torch::optim::Optimizer* optimizer,
                     const CheckpointState& state);
// Checks that `path` is a zip archive whose every member reads back with its CRC (minizip),
// before LibTorch's reader sees it: that reader checks no CRC, trusts the lengths it reads, and
// reads past its buffer on some files that are not zip archives at all. `what` names the kind
// of file in the errors ("gcq checkpoint").
void check_zip_archive(const std::string& path, const char* op, const std::string& what);
// Restores what save_checkpoint wrote, RNG state included. Parameter names or shapes that do
// not match the model are an error naming the checkpoint, the tensor and both shapes.
CheckpointState load_checkpoint(const std::string& path, torch::nn::Module& model, torch::optim::Optimizer* optimizer);
// Only the config (to rebuild a model before loading it), with earlier_defaults applied.
nlohmann::json checkpoint_config(const std::string& path);
// A saved config written before an option whose default has changed since: that option set to
// its default of then, so that the model it describes is rebuilt as it was trained
// (baseline.positions, absolute before it existed).
void earlier_defaults(nlohmann::json& saved);

// Dotted keys under `prefixes` whose values differ between two configs ("model.depth: 4 vs 6").
std::vector<std::string> config_differences(const nlohmann::json& a, const nlohmann::json& b,
                                            const std::vector<std::string>& prefixes);

// Appends one JSON object per line; `truncate_after(step)` drops lines of a later step, so
// a resumed run's log matches an uninterrupted one.
class MetricsLog {
 public:
  explicit MetricsLog(std::string path) : path_(std::move(path)) {}
  void append(const nlohmann::json& row) const;
  void truncate_after(int64_t step) const;
  std::vector<nlohmann::json> read() const;

 private:
  std::string path_;
};

// An exclusive lock on a run folder for as long as the object lives: DIR/.lock, holding
// the owner's pid, locked with flock, so the system releases it however the process ends
// (kill -9 included). A second process that locks the same folder fails with an error that
// names the folder and the owner; a folder that cannot be written fails here, before any work.
class RunLock {
 public:
  RunLock(const std::string& dir, const char* op);
  ~RunLock();
  RunLock(const RunLock&) = delete;
  RunLock& operator=(const RunLock&) = delete;

 private:
  int fd_ = -1;
};

// "step 120/900 [=====>    ] loss 0.0123 | 14.2 clips/s | ETA 04:31", redrawn in place on
// a terminal, one line every `every` seconds otherwise.
class ProgressBar {
 public:
  ProgressBar(int64_t total, int64_t start = 0, double every = 10.0);
  void update(int64_t step, const std::string& stats, double items_per_step);
  void finish();

 private:
  int64_t total_, start_;
  double every_, last_print_ = -1e9;
  bool tty_;
  std::chrono::steady_clock::time_point t0_;
};

}  // namespace gcq
