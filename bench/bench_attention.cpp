// Attention forward + backward: the fused CPU op (gcq/attention.h) side by side with the
// plain tensor form (matmul, softmax, matmul) it replaces, at the default ViT's shape
// (16 clips x 8 frames x 4 heads = 512 problems, 68 tokens, 32 dims a head) and two others.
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
  for (int r = 0; r < reps + 1; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    auto out = op(qkv, kHeads, 0.17);
    auto grads = torch::autograd::grad({out}, {qkv}, {g});
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (r > 0) times.push_back(s);  // the first run warms caches and allocators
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
}
