// Data-parallel training over PyTorch's own distributed runtime: c10d's Gloo process group
// (CPU), its rendezvous through c10d's TCPStore, configured by the variables torchrun sets
// (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT). Without them, or at WORLD_SIZE 1,
// nothing here is active and every call is the one-process identity. Left out: NCCL (this
// LibTorch has no CUDA), model and pipeline parallelism.
#pragma once
#include <torch/torch.h>

#include <cstdlib>
#include <functional>
#include <string>
#include <vector>

namespace gcq::dist {

// What the launcher says, checked: each variable an integer in its range, MASTER_ADDR and
// MASTER_PORT present when WORLD_SIZE > 1. Errors name the variable and what it holds.
struct LaunchEnvironment {
  int rank = 0, world = 1, local_rank = 0;
  std::string addr;
  int port = 0;
  bool agent_store = false;  // torchrun's agent hosts the TCPStore (TORCHELASTIC_USE_AGENT_STORE)
  int restarts = 0;          // torchrun's restarts of the group so far (TORCHELASTIC_RESTART_COUNT)
};
LaunchEnvironment launch_environment(const std::function<const char*(const char*)>& get = [](const char* k) {
  return std::getenv(k);
});

// Joins the process group that the environment describes (once a process; the collective
// calls then time out after `timeout_seconds`, so a rank that died ends the others with an
// error instead of a hang). Returns false, and does nothing, for a one-process launch.
bool init_from_environment(double timeout_seconds = 120);
bool active();
int rank();
int world();

// Sums `tensors` over the ranks, in place (through Gloo; tensors on a GPU go through CPU
// copies), in buckets of at most `bucket_bytes`, every bucket sent before the first is waited on.
void all_reduce_sum(const std::vector<torch::Tensor>& tensors, int64_t bucket_bytes = 25 << 20);
// The sum over ranks of x, differentiable: its gradient is the sum over ranks of the
// gradients (what each rank's loss asks of every rank's input). For batch statistics.
torch::Tensor all_sum(const torch::Tensor& x);
// Every rank's rows of x (n, ...), the same n on each, stacked in rank order (world n, ...):
// the whole batch's rows as one process with the whole batch holds them. Not differentiable;
// float tensors. For statistics that need the vectors themselves (k-means, code restarts).
torch::Tensor all_gather_rows(const torch::Tensor& x);
// Replaces every defined gradient of `params` by its mean over the ranks (the gradient of
// the mean of the ranks' losses).
void average_gradients(const std::vector<torch::Tensor>& params);
void barrier();

// True when batch statistics must be summed over the ranks: active() and no LocalStatistics
// alive. Calibrating on data that every rank holds whole needs no exchange.
bool reduce_statistics();
class LocalStatistics {
 public:
  LocalStatistics();
  ~LocalStatistics();
  LocalStatistics(const LocalStatistics&) = delete;
  LocalStatistics& operator=(const LocalStatistics&) = delete;
};

}  // namespace gcq::dist
