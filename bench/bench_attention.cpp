// Attention forward + backward: the fused CPU op (gcq/attention.h) side by side with the
// plain tensor form (matmul, softmax, matmul) it replaces, at the default ViT's shape
// (16 clips x 8 frames x 4 heads = 512 problems, 68 tokens, 32 dims a head) and two others;
// then the block-causal attention with relative keys (frame_attention) against its plain form
// at the VQ+Transformer's shape (16 windows of 7 frames of 65 tokens, 4 heads of 16 dims,
// 456 relative keys) and without the keys.
// Usage: bench_attention [--quick] [--threads N] [--gemm auto|blas|dnnl]
#include <chrono>
#include <cstring>
#include <iostream>

#include "gcq/core/common.h"
#include "gcq/nets/attention.h"
#include "gcq/nets/linear.h"

using namespace gcq;

namespace {

constexpr int64_t kHeads = 4;
using Op = torch::Tensor (*)(const torch::Tensor&, int64_t, double);

// Median seconds of one forward + backward.
double time_op(Op op, const std::vector<int64_t>& shape, int reps) {
  torch::manual_seed(0);
  // shape (B, T, dh): B / kHeads frames of kHeads heads, packed as the transformer packs them.
  const int64_t N = shape[0] / kHeads, T = shape[1], W = kHeads * shape[2];
  auto qkv = torch::randn({N, T, 3 * W}).requires_grad_();
  auto g = torch::randn({N, T, W});
  std::vector<double> times;
  for (int r = 0; r < reps + 3; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    auto out = op(qkv, kHeads, 0.17);
    auto grads = torch::autograd::grad({out}, {qkv}, {g});
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (r > 2) times.push_back(s);  // the first runs warm caches and allocators
  }
  std::sort(times.begin(), times.end());
  return times[times.size() / 2];
}

using FrameOp = torch::Tensor (*)(const torch::Tensor&, int64_t, double, int64_t, const torch::Tensor&,
                                  const torch::Tensor&);

// Median seconds of one forward + backward of block-causal attention over `frames` frames of
// `frame` tokens, (B, heads, dh) with R relative keys (0: none).
double time_frame_op(FrameOp op, int64_t B, int64_t frames, int64_t frame, int64_t dh, int64_t R, int reps) {
  torch::manual_seed(0);
  const int64_t N = frames * frame, W = kHeads * dh;
  auto qkv = torch::randn({B, N, 3 * W}).requires_grad_();
  auto rel = R > 0 ? torch::randn({R, dh}).requires_grad_() : torch::Tensor();
  auto index = R > 0 ? torch::randint(R, {N, N}, torch::kInt64) : torch::Tensor();
  auto g = torch::randn({B, N, W});
  std::vector<torch::Tensor> inputs = {qkv};
  if (R > 0) inputs.push_back(rel);
  std::vector<double> times;
  for (int r = 0; r < reps + 1; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    auto out = op(qkv, kHeads, 0.25, frame, rel, index);
    auto grads = torch::autograd::grad({out}, inputs, {g});
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (r > 0) times.push_back(s);
  }
  std::sort(times.begin(), times.end());
  return times[times.size() / 2];
}

}  // namespace

int main(int argc, char** argv) {
  int threads = 0, reps = 7;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--quick")) reps = 2;
    else if (!std::strcmp(argv[i], "--threads") && i + 1 < argc) threads = std::atoi(argv[++i]);
    else if (!std::strcmp(argv[i], "--gemm") && i + 1 < argc) {
      const std::string g = argv[++i];
      if (g != "auto" && g != "blas" && g != "dnnl") {
        std::cerr << "bench_attention: error: --gemm must be auto, blas or dnnl, got '" << g << "'\n";
        return 2;
      }
      set_gemm_backend(g == "blas" ? GemmBackend::kBlas : g == "dnnl" ? GemmBackend::kDnnl : GemmBackend::kAuto);
    }
    else {
      std::cerr << "bench_attention: error: unknown argument '" << argv[i] << "' (expected --quick, --threads N or --gemm auto|blas|dnnl)\n";
      return 2;
    }
  }
  setup_threads(threads);
  std::cout << "threads " << torch::get_num_threads() << ", median of " << reps << " forward+backward runs\n";
  std::cout << "shape (B, T, dh)      reference ms   fused ms   speed-up\n";
  for (auto shape : {std::vector<int64_t>{512, 68, 32}, std::vector<int64_t>{128, 64, 32}, std::vector<int64_t>{64, 256, 64}}) {
    const double ref = time_op(reference_attention, shape, reps), fused = time_op(fused_attention, shape, reps);
    char line[128];
    std::snprintf(line, sizeof line, "%-20s %12.2f %10.2f %9.2fx", shape_str(shape).c_str(), 1e3 * ref, 1e3 * fused,
                  ref / fused);
    std::cout << line << "\n";
  }
  std::cout << "block-causal (B, frames x tokens, dh, relative keys)   reference ms   fused ms   speed-up\n";
  for (auto c : {std::vector<int64_t>{16, 7, 65, 16, 456}, std::vector<int64_t>{16, 7, 65, 16, 0}}) {
    const double ref = time_frame_op(reference_frame_attention, c[0], c[1], c[2], c[3], c[4], reps),
                 fused = time_frame_op(frame_attention, c[0], c[1], c[2], c[3], c[4], reps);
    const std::string label = "(" + std::to_string(c[0]) + ", " + std::to_string(c[1]) + " x " + std::to_string(c[2]) + ", " +
                              std::to_string(c[3]) + ", " + std::to_string(c[4]) + ")";
    char line[160];
    std::snprintf(line, sizeof line, "%-52s %14.2f %10.2f %9.2fx", label.c_str(), 1e3 * ref, 1e3 * fused, ref / fused);
    std::cout << line << "\n";
  }
}
