// A linear layer y = x W^T + b whose products run on oneDNN's sgemm where that is faster.
// Why: at the default ViT's shapes (8704 tokens x 128 -> 128..384) oneDNN's JIT kernels on two
// OpenMP threads reach 130-165 GFLOP/s where OpenBLAS reaches 75-120 (forward, input and
// weight gradients; bench_train_step), and they share LibTorch's OpenMP pool instead of
// keeping a spinning pool of their own. With one intra-op thread OpenBLAS (which then keeps
// its own two threads) is faster, so the layer uses it there. The weight gradient, a sum over
// every row, is split over LibTorch's threads by output rows and runs on oneDNN in products of
// 64 rows summed into the gradient at any thread count (one product over all rows was 2-5x
// further from float64 in an ill-conditioned step; 64 rows are as close as OpenBLAS), on BLAS
// when the backend is BLAS.
// Same parameters ("weight" (out, in), "bias" (out)), the same initialisation and the same
// random draws as torch::nn::Linear, so checkpoints and seeds carry over.
// Left out: other dtypes and devices (they take at::linear).
#pragma once
#include <torch/torch.h>

namespace gcq {

// Which library runs a float32 CPU product of `linear`.
enum class GemmBackend { kAuto, kBlas, kDnnl };
// kAuto: oneDNN when LibTorch runs more than one intra-op thread (or inside a parallel region),
// else BLAS. Process-wide; starts from the environment's GCQ_GEMM=auto|blas|dnnl (default auto).
void set_gemm_backend(GemmBackend backend);
bool have_dnnl();  // whether this build has oneDNN's sgemm
// Whether this build and CPU run bfloat16 products natively (oneDNN, AVX-512 BF16 or AMX).
bool have_bf16_gemm();
// Whether `linear` runs its float32 CPU products in bfloat16 now: LibTorch's CPU autocast on
// with dtype bfloat16 (gcq::Bf16Autocast), not inside a NoAutocast, on a CPU with
// have_bf16_gemm(). Sums and outputs stay float32; the inputs and weights are rounded to
// bfloat16 (8 significant bits).
bool bf16_products();

// Row-major C (m x n) = alpha op(A) op(B) + beta C with leading dimensions lda, ldb, ldc,
// on the backend above.
void sgemm(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, float alpha, const float* a, int64_t lda,
           const float* b, int64_t ldb, float beta, float* c, int64_t ldc);

// The same product for a small matrix inside a task of a parallel loop: on oneDNN, which runs
// it on the threads OpenMP gives the caller (one inside a parallel region), where OpenBLAS
// would wake its own pool for each call (the fused quantizer's 64 x 256 x 256 products spent
// a quarter of their time in its workers' sched_yield). BLAS in builds without oneDNN.
void sgemm_local(bool trans_a, bool trans_b, int64_t m, int64_t n, int64_t k, float alpha, const float* a, int64_t lda,
                 const float* b, int64_t ldb, float beta, float* c, int64_t ldc);

// 2 m n k summed over every product sgemm, sgemm_local and linear have run in this process (for the benchmarks'
// arithmetic rate), and its reset.
int64_t sgemm_flops();
void reset_sgemm_flops();

// x (..., in), weight (out, in), bias (out) or undefined -> (..., out); differentiable in all.
torch::Tensor linear(const torch::Tensor& x, const torch::Tensor& weight, const torch::Tensor& bias);

// LibTorch's CPU autocast to bfloat16 for the guard's lifetime when `on` (else nothing): the
// convolutions and matrix products of LibTorch ops and gcq::linear's products run in
// bfloat16; the previous state is restored, and autocast's cast cache cleared, on exit.
class Bf16Autocast {
 public:
  explicit Bf16Autocast(bool on);
  ~Bf16Autocast();
  Bf16Autocast(const Bf16Autocast&) = delete;
  Bf16Autocast& operator=(const Bf16Autocast&) = delete;

 private:
  bool on_ = false, was_enabled_ = false;
  at::ScalarType was_dtype_ = at::kBFloat16;
};

// Float32 inside a Bf16Autocast region for the guard's lifetime: LibTorch's products there run
// on their float32 inputs (the backbones' code read-out and write-in, whose few products carry
// the moving modules' codes and cost little).
class NoAutocast {
 public:
  NoAutocast() : guard_(c10::DispatchKey::AutocastCPU) {}

 private:
  c10::impl::ExcludeDispatchKeyGuard guard_;
};

struct LinearImpl : torch::nn::Module {
  LinearImpl(int64_t in, int64_t out, bool with_bias = true);
  void reset_parameters();
  torch::Tensor forward(const torch::Tensor& x) { return linear(x, weight, bias); }
  void pretty_print(std::ostream& stream) const override;
  int64_t in_features, out_features;
  torch::Tensor weight, bias;
};
TORCH_MODULE(Linear);

}  // namespace gcq
