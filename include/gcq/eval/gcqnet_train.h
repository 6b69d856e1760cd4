// The reproducible trainer of gcqnet-v2, the feature network behind FD-gcqnet: the same weights,
// bit for bit, on every build, CPU, thread count and LibTorch.
//
// LibTorch's own training (convolutions on oneDNN or BLAS, vectorised reductions, Adam's fused
// multiply-adds) rounds differently with the GEMM backend, the CPU's vector width and the
// thread count, so gcqnet-v1 trained to other bits on other machines under one name. This
// trainer does every operation itself in plain IEEE float and double arithmetic:
//   - each sum in one fixed order (a product's terms in k order, a batch statistic's over the
//     images and then the pixels), whatever the threads: threads split the outputs, never a sum;
//   - no fused multiply-add: its unit is compiled with -ffp-contract=off, and the vector kernels
//     (AVX-512, AVX2, SSE2) compute each lane as the scalar loop does, so every kernel gives the
//     same bits (GcqNetTrain tests compare them, and the trainer with LibTorch's autograd);
//   - its own random numbers (splitmix64), exp and cos (polynomials of + and *), never libm's
//     or LibTorch's generators, whose streams and roundings change between versions.
// The result is a plain set of weights under LibTorch's names (block1.conv.weight, ...,
// head.bias, and each block's BN buffers), which features.cpp copies into the LibTorch module
// that evaluates features.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace gcq::gcqnet {

// ---------------------------------------------------------------------------- kernels

enum class Kernel { kPortable, kAvx2, kAvx512 };
const char* kernel_name(Kernel k);
// The kernels this CPU runs, portable first.
std::vector<Kernel> available_kernels();
// The fastest of them; the portable one when GCQ_SIMD=off.
Kernel best_kernel();

// C (M x N) = A (M x K) B (K x N), or C += A B when `accumulate`, row-major with leading
// dimensions lda, ldb, ldc: C[i][j] = (((C0 + A[i][0] B[0][j]) + A[i][1] B[1][j]) + ...) in k
// order, C0 = 0 or C's value, each product rounded before its sum.
void gemm(Kernel kernel, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda, const float* b, int64_t ldb,
          float* c, int64_t ldc, bool accumulate);

// ---------------------------------------------------------------------------- numbers

// splitmix64: the trainer's only source of randomness.
struct Rng {
  explicit Rng(uint64_t seed) : state(seed) {}
  uint64_t next();
  float uniform();                // [0, 1), 24 random bits
  uint64_t below(uint64_t bound);  // [0, bound)
  uint64_t state;
};

// exp and cos from + and * alone (to within a few units in the last place of double).
double exp(double x);
double cos(double x);

// ---------------------------------------------------------------------------- the network

// A tensor of the network under its LibTorch name.
struct Tensor {
  std::string name;
  std::vector<int64_t> shape;
  std::vector<float> value;
};

struct Net {
  std::vector<Tensor> params;   // block1.conv.weight, block1.bn.weight, block1.bn.bias, ..., head.weight, head.bias
  std::vector<Tensor> buffers;  // blockN.bn.running_mean, blockN.bn.running_var
  int64_t batches = 0;          // every BN's num_batches_tracked
};

// The architecture of features.h (four conv3x3-BN-ReLU blocks, 16/32/64/128 channels, the last
// three stride 2, mean pool, Linear(128, 10)); weights as LibTorch initialises them (uniform in
// +-1/sqrt(fan_in)), from `seed`.
Net init_net(uint64_t seed);

// One training batch x (B, 3, 32, 32) in [-1, 1]: BN on batch statistics (its running buffers
// updated, momentum 0.1, unbiased variance), mean cross-entropy. Gradients of the mean loss into
// grads (one vector per param). Returns the loss.
double train_step(Net& net, const float* x, const int64_t* labels, int64_t batch, std::vector<std::vector<float>>& grads,
                  Kernel kernel);
// Eval mode (BN on running statistics): logits (B, 10) and, if features is not null, the
// 128-d features (B, 128).
void forward_eval(const Net& net, const float* x, int64_t batch, float* logits, float* features, Kernel kernel);

// PyTorch's Adam (no weight decay, no amsgrad), in float as torch.optim.Adam writes it.
struct Adam {
  Adam(const Net& net, double beta1 = 0.9, double beta2 = 0.999, double eps = 1e-8);
  void step(Net& net, const std::vector<std::vector<float>>& grads, double lr);
  std::vector<std::vector<float>> m, v;
  double beta1, beta2, eps, beta1_t = 1, beta2_t = 1;  // beta^t by repeated products
  int64_t t = 0;
};

// ---------------------------------------------------------------------------- the data

// Fashion-MNIST images (N, 28, 28) uint8 -> (N, 3, 32, 32) in [-1, 1]: padded with background,
// tinted (each channel of one of foreground and background from U(0.6, 1), of the other from
// U(0, 0.4)), flipped left-right with probability 1/2; per image, in the order of `rows`, the
// draws hi[3], lo[3], dark-foreground, flip.
void augment(const uint8_t* images, const std::vector<int64_t>& rows, Rng& rng, float* out);
// Plain gray, as the test accuracy reads them: (N, 28, 28) uint8 -> (N, 3, 32, 32) in [-1, 1].
void gray(const uint8_t* images, int64_t n, float* out);

struct TrainOptions {
  int64_t epochs = 2, batch = 128;
  double lr = 1e-3;
  uint64_t seed = 0;
  Kernel kernel = Kernel::kPortable;
};

// Adam, the learning rate from lr down to 0 on a cosine over all steps; each epoch a fresh
// shuffle (Fisher-Yates). `progress(step, steps, loss, images)` after every step.
Net train(const uint8_t* images, const int64_t* labels, int64_t n, const TrainOptions& options,
          const std::function<void(int64_t, int64_t, double, int64_t)>& progress);
// The share of `n` gray images whose argmax logit is their label.
double accuracy(const Net& net, const uint8_t* images, const int64_t* labels, int64_t n, Kernel kernel);

}  // namespace gcq::gcqnet
