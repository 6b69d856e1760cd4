// What the trainers share (train.cpp, train_lapo.cpp): the schedule, run folders that start
// or resume, the checks before an update, stop signals, samples. Internal to the library.
#pragma once
#include <torch/torch.h>

#include <chrono>
#include <string>

#include "gcq/core/checkpoint.h"
#include "gcq/core/distributed.h"
#include "gcq/options.h"
#include "gcq/train/train.h"

namespace gcq::detail {

// Where a run stands on disk, for the messages of a run that stops early.
struct RunState {
  std::string dir;
  int64_t saved = -1;  // the step of the checkpoint on disk; -1 before the first one
  int64_t steps = 0;
  std::string kept() const {
    return saved < 0 ? "no checkpoint was written yet" : dir + "/checkpoint.pt keeps step " + std::to_string(saved);
  }
};

// What every rank agrees on before a step's update, in one exchange: the mean loss over the
// ranks' shares, and whether a stop signal (SIGINT, SIGTERM) had arrived at any rank (torchrun
// passes a signal to every rank, not at once; all stop after the same step).
struct StepAgreement {
  double loss = 0;
  int signal = 0;  // data-parallel only: any rank's, as of the exchange
  // The signal to stop for after this step's update: one process reads its own then.
  int stop_after_update() const { return dist::active() ? signal : stop_signal(); }
};

// Up to 4 clips of the last training batch: ground truth row, then reconstruction row.
void write_samples(const std::string& path, const torch::Tensor& x, const torch::Tensor& y);
// train.precision bf16: checked once, before the first step.
bool bf16_training(const TrainOptions& tr, const char* op);
// Warm-up, then the cosine schedule down to train.min_lr_ratio.
double lr_at(const TrainOptions& t, int64_t step);
// A loss that is not finite ends the run before the update (every rank); the ranks agree on
// the mean loss and on a stop signal.
StepAgreement agree_on_step(torch::Tensor& loss, int64_t step, const RunState& run, const TrainOptions& tr);
void check_gradient(double norm, int64_t step, const RunState& run);
// After a step whose state is saved: a stop signal (SIGINT, SIGTERM) ends the run.
void stop_if_signalled(const RunState& run, int sig);
// Starts a run folder, or resumes its checkpoint (whose config must match): the step reached
// into *step. True when the run had already reached train.steps (return finished_run(step)).
bool open_run(const RunConfig& rc, const std::string& run_dir, bool resume, torch::nn::Module& model,
              torch::optim::Optimizer& opt, MetricsLog& log, int64_t* step);
// The training seconds a resumed run had logged before (its last line).
double seconds_before(const MetricsLog& log);
TrainSummary finished_run(int64_t step);
// The summary of a loop that stopped at `step`, its wall time counted from t0 (the progress
// bar closed on the lead rank).
TrainSummary ended(TrainSummary summary, int64_t step, std::chrono::steady_clock::time_point t0, ProgressBar& bar, bool lead);

// The LAPO-style baseline's trainer (train_lapo.cpp).
TrainSummary train_lapo(const RunConfig& rc, const std::string& run_dir, bool resume, int64_t stop_at);

}  // namespace gcq::detail
