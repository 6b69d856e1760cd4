// Adam with its update fused into one pass over each parameter: torch::optim::Adam's step runs
// six element-wise passes a tensor (mul_, add_, mul_, addcmul_, sqrt, div, add_, addcdiv_),
// which for the 18 M parameters of the default ResNet cost about 70 ms a step on two cores.
// Same options, same state (exp_avg, exp_avg_sq, step per parameter) and the same checkpoint
// format as torch::optim::Adam, whose step it falls back to for amsgrad, weight decay, other
// dtypes and devices, sparse or non-contiguous tensors. Equal to it to float32 rounding
// (tests: Train.FusedAdamMatchesTorchAdam).
#pragma once
#include <torch/torch.h>

namespace gcq {

class FusedAdam : public torch::optim::Adam {
 public:
  using torch::optim::Adam::Adam;
  torch::Tensor step(LossClosure closure = nullptr) override;
};

}  // namespace gcq
