// The reproducible trainer of gcqnet-v2 (see gcqnet_train.h). This unit is compiled with
// -ffp-contract=off (CMakeLists.txt): a fused multiply-add rounds once where the written
// expression rounds twice, and would make the bits depend on the compiler and the CPU.
#include "gcq/eval/gcqnet_train.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstring>

#include "gcq/core/common.h"
#include "gcq/core/simd.h"

namespace gcq::gcqnet {

// ---------------------------------------------------------------------------- kernels

namespace {

// 16 floats, loaded and stored unaligned. GCC maps it to one AVX-512 register, two AVX ones or
// four SSE ones, and computes every lane with the scalar operation: the same bits everywhere.
typedef float V16 __attribute__((vector_size(64)));

#define GCQ_INLINE inline __attribute__((always_inline))

GCQ_INLINE V16 load16(const float* p) {
  V16 v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

GCQ_INLINE void store16(float* p, V16 v) { std::memcpy(p, &v, sizeof v); }

// Rows i0 .. i0 + MR - 1 of C, columns j0 .. j0 + 15, summed over k in order.
template <int MR>
GCQ_INLINE void block16(int64_t k, const float* a, int64_t lda, const float* b, int64_t ldb, float* c, int64_t ldc,
                        bool accumulate) {
  V16 acc[MR];
  for (int r = 0; r < MR; ++r) acc[r] = accumulate ? load16(c + r * ldc) : V16{};
  for (int64_t kk = 0; kk < k; ++kk) {
    const V16 bv = load16(b + kk * ldb);
    for (int r = 0; r < MR; ++r) acc[r] = acc[r] + a[r * lda + kk] * bv;
  }
  for (int r = 0; r < MR; ++r) store16(c + r * ldc, acc[r]);
}

// One element at a time: the reference every vector kernel equals.
GCQ_INLINE void element(int64_t k, const float* a, const float* b, int64_t ldb, float* c, bool accumulate) {
  float acc = accumulate ? *c : 0.0f;
  for (int64_t kk = 0; kk < k; ++kk) acc = acc + a[kk] * b[kk * ldb];
  *c = acc;
}

template <int MR>
GCQ_INLINE void gemm_body(int64_t m, int64_t n, int64_t k, const float* a, int64_t lda, const float* b, int64_t ldb,
                          float* c, int64_t ldc, bool accumulate) {
  const int64_t n16 = n - n % 16;
  int64_t i = 0;
  for (; i + MR <= m; i += MR)
    for (int64_t j = 0; j < n16; j += 16)
      block16<MR>(k, a + i * lda, lda, b + j, ldb, c + i * ldc + j, ldc, accumulate);
  for (; i < m; ++i)
    for (int64_t j = 0; j < n16; j += 16) block16<1>(k, a + i * lda, lda, b + j, ldb, c + i * ldc + j, ldc, accumulate);
  for (int64_t r = 0; r < m; ++r)
    for (int64_t j = n16; j < n; ++j) element(k, a + r * lda, b + j, ldb, c + r * ldc + j, accumulate);
}

void gemm_portable(int64_t m, int64_t n, int64_t k, const float* a, int64_t lda, const float* b, int64_t ldb, float* c,
                   int64_t ldc, bool accumulate) {
  gemm_body<2>(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
}

#ifdef GCQ_HAVE_AVX512_KERNELS
__attribute__((target("avx2"))) void gemm_avx2(int64_t m, int64_t n, int64_t k, const float* a, int64_t lda,
                                               const float* b, int64_t ldb, float* c, int64_t ldc, bool accumulate) {
  gemm_body<6>(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
}

__attribute__((target("avx512f"))) void gemm_avx512(int64_t m, int64_t n, int64_t k, const float* a, int64_t lda,
                                                    const float* b, int64_t ldb, float* c, int64_t ldc,
                                                    bool accumulate) {
  gemm_body<12>(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
}
#endif

}  // namespace

const char* kernel_name(Kernel k) {
  switch (k) {
    case Kernel::kAvx512: return "avx512";
    case Kernel::kAvx2: return "avx2";
    default: return "portable";
  }
}

std::vector<Kernel> available_kernels() {
  std::vector<Kernel> out = {Kernel::kPortable};
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (__builtin_cpu_supports("avx2")) out.push_back(Kernel::kAvx2);
  if (__builtin_cpu_supports("avx512f")) out.push_back(Kernel::kAvx512);
#endif
  return out;
}

Kernel best_kernel() { return simd_switched_on() ? available_kernels().back() : Kernel::kPortable; }

void gemm(Kernel kernel, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda, const float* b, int64_t ldb,
          float* c, int64_t ldc, bool accumulate) {
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (kernel == Kernel::kAvx512) return gemm_avx512(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
  if (kernel == Kernel::kAvx2) return gemm_avx2(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
#endif
  gemm_portable(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
}

// ---------------------------------------------------------------------------- numbers

uint64_t Rng::next() {
  uint64_t z = (state += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

float Rng::uniform() { return static_cast<float>(next() >> 40) * 0x1p-24f; }

uint64_t Rng::below(uint64_t bound) { return next() % bound; }

double exp(double x) {
  if (std::isnan(x)) return x;
  if (x < -745.2) return 0.0;
  if (x > 709.7) return HUGE_VAL;
  // x = k ln 2 + r, |r| <= ln 2 / 2 (Cody and Waite's two-part ln 2), then Taylor to r^13.
  const double k = std::floor(x * 1.4426950408889634 + 0.5);
  const double r = (x - k * 6.93147180369123816490e-01) - k * 1.90821492927058770002e-10;
  static const double inv_fact[] = {1.0,
                                    1.0,
                                    0.5,
                                    1.6666666666666666e-01,
                                    4.1666666666666664e-02,
                                    8.3333333333333332e-03,
                                    1.3888888888888889e-03,
                                    1.9841269841269841e-04,
                                    2.4801587301587302e-05,
                                    2.7557319223985893e-06,
                                    2.7557319223985888e-07,
                                    2.5052108385441720e-08,
                                    2.0876756987868100e-09,
                                    1.6059043836821613e-10};
  double p = inv_fact[13];
  for (int i = 12; i >= 0; --i) p = p * r + inv_fact[i];
  return std::ldexp(p, static_cast<int>(k));
}

double cos(double x) {
  constexpr double kPi = 3.141592653589793, kTwoPi = 6.283185307179586;
  x = std::fmod(std::fabs(x), kTwoPi);  // exact
  if (x > kPi) x = kTwoPi - x;
  double sign = 1;
  if (x > kPi / 2) {
    x = kPi - x;
    sign = -1;
  }
  // Taylor in z = x^2 to x^22 on [0, pi / 2].
  static const double coef[] = {1.0,
                                -0.5,
                                4.1666666666666664e-02,
                                -1.3888888888888889e-03,
                                2.4801587301587302e-05,
                                -2.7557319223985888e-07,
                                2.0876756987868100e-09,
                                -1.1470745597729725e-11,
                                4.7794773323873853e-14,
                                -1.5619206968586225e-16,
                                4.1103176233121648e-19,
                                -8.8967913924505740e-22};
  const double z = x * x;
  double p = coef[11];
  for (int i = 10; i >= 0; --i) p = p * z + coef[i];
  return sign * p;
}

// ---------------------------------------------------------------------------- the network

namespace {

constexpr int64_t kSide = 32, kClasses = 10, kDim = 128;
constexpr double kBnEps = 1e-5, kBnMomentum = 0.1;

struct Block {
  int64_t in, out, stride, side, out_side;  // channels in and out, stride, input and output side
  int64_t k() const { return in * 9; }
  int64_t n() const { return out_side * out_side; }
};
constexpr Block kBlocks[4] = {{3, 16, 1, 32, 32}, {16, 32, 2, 32, 16}, {32, 64, 2, 16, 8}, {64, 128, 2, 8, 4}};

// Parameter indices: block i's conv weight 3i, BN weight 3i + 1, BN bias 3i + 2; head 12, 13.
constexpr int kHeadWeight = 12, kHeadBias = 13;

// The image's columns for a 3x3 convolution with padding 1: col (C*9, N), row c*9 + ky*3 + kx.
void im2col(const float* in, const Block& s, float* col) {
  const int64_t n = s.n();
  for (int64_t c = 0; c < s.in; ++c)
    for (int64_t ky = 0; ky < 3; ++ky)
      for (int64_t kx = 0; kx < 3; ++kx) {
        float* row = col + ((c * 3 + ky) * 3 + kx) * n;
        for (int64_t y = 0; y < s.out_side; ++y) {
          const int64_t iy = y * s.stride + ky - 1;
          for (int64_t x = 0; x < s.out_side; ++x) {
            const int64_t ix = x * s.stride + kx - 1;
            const bool inside = iy >= 0 && iy < s.side && ix >= 0 && ix < s.side;
            row[y * s.out_side + x] = inside ? in[(c * s.side + iy) * s.side + ix] : 0.0f;
          }
        }
      }
}

// The transpose of im2col: each column's gradient added back to its pixel, in row then column order.
void col2im(const float* col, const Block& s, float* in) {
  const int64_t n = s.n();
  std::fill(in, in + s.in * s.side * s.side, 0.0f);
  for (int64_t c = 0; c < s.in; ++c)
    for (int64_t ky = 0; ky < 3; ++ky)
      for (int64_t kx = 0; kx < 3; ++kx) {
        const float* row = col + ((c * 3 + ky) * 3 + kx) * n;
        for (int64_t y = 0; y < s.out_side; ++y) {
          const int64_t iy = y * s.stride + ky - 1;
          if (iy < 0 || iy >= s.side) continue;
          for (int64_t x = 0; x < s.out_side; ++x) {
            const int64_t ix = x * s.stride + kx - 1;
            if (ix >= 0 && ix < s.side) in[(c * s.side + iy) * s.side + ix] += row[y * s.out_side + x];
          }
        }
      }
}

void transpose(const float* a, int64_t rows, int64_t cols, float* out) {
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t j = 0; j < cols; ++j) out[j * rows + i] = a[i * cols + j];
}

// What one block keeps from its forward pass for the backward one.
struct BlockCache {
  std::vector<float> col, col_t;  // (B, K, N), (B, N, K)
  std::vector<float> xhat, act;   // (B, O, N): normalised, and after BN's affine map and the ReLU
  std::vector<double> invstd;     // (O,)
};

// conv -> BN -> ReLU on `in` (B, C, side, side) into cache.act. Training (update_mean and
// update_var given, they may be rmean and rvar): batch statistics, the running ones' update
// written there; eval (both null): the running statistics rmean and rvar.
void block_forward(const Block& s, const float* w, const float* gamma, const float* beta, const float* rmean,
                   const float* rvar, float* update_mean, float* update_var, const float* in, int64_t batch,
                   BlockCache& c, Kernel kernel) {
  const bool training = update_mean != nullptr;
  const int64_t k = s.k(), n = s.n(), o = s.out, in_size = s.in * s.side * s.side;
  c.col.resize(batch * k * n);
  if (training) c.col_t.resize(batch * k * n);
  c.xhat.resize(batch * o * n);
  c.act.resize(batch * o * n);
  c.invstd.assign(o, 0.0);
  float* z = c.xhat.data();  // the convolution's output, normalised in place
  at::parallel_for(0, batch, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b) {
      float* col = c.col.data() + b * k * n;
      im2col(in + b * in_size, s, col);
      if (training) transpose(col, k, n, c.col_t.data() + b * k * n);
      gemm(kernel, o, n, k, w, k, col, n, z + b * o * n, n, false);
    }
  });
  const double count = static_cast<double>(batch * n);
  at::parallel_for(0, o, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t ch = c0; ch < c1; ++ch) {
      double mean, invstd;
      if (training) {
        double sum = 0;
        for (int64_t b = 0; b < batch; ++b)
          for (int64_t p = 0; p < n; ++p) sum += z[(b * o + ch) * n + p];
        mean = sum / count;
        double sq = 0;
        for (int64_t b = 0; b < batch; ++b)
          for (int64_t p = 0; p < n; ++p) {
            const double d = z[(b * o + ch) * n + p] - mean;
            sq += d * d;
          }
        const double var = sq / count;
        invstd = 1.0 / std::sqrt(var + kBnEps);
        const double unbiased = count > 1 ? sq / (count - 1) : var;
        update_mean[ch] = static_cast<float>((1 - kBnMomentum) * rmean[ch] + kBnMomentum * mean);
        update_var[ch] = static_cast<float>((1 - kBnMomentum) * rvar[ch] + kBnMomentum * unbiased);
      } else {
        mean = rmean[ch];
        invstd = 1.0 / std::sqrt(static_cast<double>(rvar[ch]) + kBnEps);
      }
      c.invstd[ch] = invstd;
      for (int64_t b = 0; b < batch; ++b)
        for (int64_t p = 0; p < n; ++p) {
          const int64_t i = (b * o + ch) * n + p;
          const float xhat = static_cast<float>((z[i] - mean) * invstd);
          z[i] = xhat;
          c.act[i] = std::max(xhat * gamma[ch] + beta[ch], 0.0f);
        }
    }
  });
}

// From d(act) (B, O, N) (overwritten with d(conv output)) to the gradients of the block's conv
// weight, BN weight and bias, and, when din is not null, of its input (B, C, side, side).
void block_backward(const Block& s, const float* w, const float* gamma, BlockCache& c, float* dact, int64_t batch,
                    float* dw, float* dgamma, float* dbeta, float* din, Kernel kernel) {
  const int64_t k = s.k(), n = s.n(), o = s.out;
  const double count = static_cast<double>(batch * n);
  at::parallel_for(0, o, 1, [&](int64_t c0, int64_t c1) {
    for (int64_t ch = c0; ch < c1; ++ch) {
      double dg = 0, db = 0;
      for (int64_t b = 0; b < batch; ++b)
        for (int64_t p = 0; p < n; ++p) {
          const int64_t i = (b * o + ch) * n + p;
          const double dy = c.act[i] > 0 ? dact[i] : 0.0f;
          dg += dy * c.xhat[i];
          db += dy;
        }
      dgamma[ch] = static_cast<float>(dg);
      dbeta[ch] = static_cast<float>(db);
      const double scale = gamma[ch] * c.invstd[ch] / count;
      for (int64_t b = 0; b < batch; ++b)
        for (int64_t p = 0; p < n; ++p) {
          const int64_t i = (b * o + ch) * n + p;
          const double dy = c.act[i] > 0 ? dact[i] : 0.0f;
          dact[i] = static_cast<float>(scale * (count * dy - db - c.xhat[i] * dg));
        }
    }
  });
  // dW (O, K) = sum over the images, in order, of dZ_b (O, N) col_b^T (N, K).
  at::parallel_for(0, o, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t b = 0; b < batch; ++b)
      gemm(kernel, r1 - r0, k, n, dact + (b * o + r0) * n, n, c.col_t.data() + b * k * n, k, dw + r0 * k, k, b > 0);
  });
  if (!din) return;
  std::vector<float> w_t(k * o);
  transpose(w, o, k, w_t.data());
  const int64_t in_size = s.in * s.side * s.side;
  at::parallel_for(0, batch, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> dcol(k * n);
    for (int64_t b = b0; b < b1; ++b) {
      gemm(kernel, k, n, o, w_t.data(), o, dact + b * o * n, n, dcol.data(), n, false);
      col2im(dcol.data(), s, din + b * in_size);
    }
  });
}

// Mean pool of the last block (B, 128, 16) -> features (B, 128); logits = features W^T + b.
void head_forward(const Net& net, const float* act, int64_t batch, float* features, float* logits) {
  const int64_t n = kBlocks[3].n();
  const float* hw = net.params[kHeadWeight].value.data();
  const float* hb = net.params[kHeadBias].value.data();
  for (int64_t b = 0; b < batch; ++b) {
    for (int64_t ch = 0; ch < kDim; ++ch) {
      float sum = 0;
      for (int64_t p = 0; p < n; ++p) sum += act[(b * kDim + ch) * n + p];
      features[b * kDim + ch] = sum / static_cast<float>(n);
    }
    for (int64_t j = 0; j < kClasses; ++j) {
      float acc = 0;
      for (int64_t i = 0; i < kDim; ++i) acc += features[b * kDim + i] * hw[j * kDim + i];
      logits[b * kClasses + j] = acc + hb[j];
    }
  }
}

Tensor make(const std::string& name, std::vector<int64_t> shape, float fill) {
  int64_t size = 1;
  for (auto d : shape) size *= d;
  return {name, std::move(shape), std::vector<float>(size, fill)};
}

}  // namespace

Net init_net(uint64_t seed) {
  Rng rng(2 * seed);
  auto uniform = [&](Tensor& t, int64_t fan_in) {
    const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
    for (auto& v : t.value) v = static_cast<float>((2.0 * rng.uniform() - 1.0) * bound);
  };
  Net net;
  for (int i = 0; i < 4; ++i) {
    const auto& s = kBlocks[i];
    const std::string p = "block" + std::to_string(i + 1);
    net.params.push_back(make(p + ".conv.weight", {s.out, s.in, 3, 3}, 0));
    uniform(net.params.back(), s.k());
    net.params.push_back(make(p + ".bn.weight", {s.out}, 1));
    net.params.push_back(make(p + ".bn.bias", {s.out}, 0));
    net.buffers.push_back(make(p + ".bn.running_mean", {s.out}, 0));
    net.buffers.push_back(make(p + ".bn.running_var", {s.out}, 1));
  }
  net.params.push_back(make("head.weight", {kClasses, kDim}, 0));
  uniform(net.params.back(), kDim);
  net.params.push_back(make("head.bias", {kClasses}, 0));
  uniform(net.params.back(), kDim);
  return net;
}

double train_step(Net& net, const float* x, const int64_t* labels, int64_t batch, std::vector<std::vector<float>>& grads,
                  Kernel kernel) {
  GCQ_CHECK(batch >= 1, "gcqnet::train_step", "batch = " << batch << ", expected >= 1");
  grads.resize(net.params.size());
  for (size_t i = 0; i < grads.size(); ++i) grads[i].assign(net.params[i].value.size(), 0.0f);
  BlockCache cache[4];
  const float* in = x;
  for (int i = 0; i < 4; ++i) {
    float *mean = net.buffers[2 * i].value.data(), *var = net.buffers[2 * i + 1].value.data();
    block_forward(kBlocks[i], net.params[3 * i].value.data(), net.params[3 * i + 1].value.data(),
                  net.params[3 * i + 2].value.data(), mean, var, mean, var, in, batch, cache[i], kernel);
    in = cache[i].act.data();
  }
  ++net.batches;
  std::vector<float> features(batch * kDim), logits(batch * kClasses), dlogits(batch * kClasses);
  head_forward(net, in, batch, features.data(), logits.data());

  double loss = 0;
  for (int64_t b = 0; b < batch; ++b) {
    const float* l = logits.data() + b * kClasses;
    GCQ_CHECK(labels[b] >= 0 && labels[b] < kClasses, "gcqnet::train_step",
              "label " << labels[b] << " of image " << b << ", expected 0 to 9");
    const double top = *std::max_element(l, l + kClasses);
    double e[kClasses], sum = 0;
    for (int64_t j = 0; j < kClasses; ++j) sum += (e[j] = exp(l[j] - top));
    loss += std::log(sum) + top - l[labels[b]];
    for (int64_t j = 0; j < kClasses; ++j)
      dlogits[b * kClasses + j] = static_cast<float>((e[j] / sum - (j == labels[b] ? 1.0 : 0.0)) / batch);
  }

  // The head and the pool, back.
  const float* hw = net.params[kHeadWeight].value.data();
  float* dhw = grads[kHeadWeight].data();
  float* dhb = grads[kHeadBias].data();
  for (int64_t j = 0; j < kClasses; ++j) {
    for (int64_t i = 0; i < kDim; ++i) {
      float acc = 0;
      for (int64_t b = 0; b < batch; ++b) acc += dlogits[b * kClasses + j] * features[b * kDim + i];
      dhw[j * kDim + i] = acc;
    }
    float acc = 0;
    for (int64_t b = 0; b < batch; ++b) acc += dlogits[b * kClasses + j];
    dhb[j] = acc;
  }
  const int64_t n4 = kBlocks[3].n();
  std::vector<float> dact(batch * kDim * n4);
  for (int64_t b = 0; b < batch; ++b)
    for (int64_t i = 0; i < kDim; ++i) {
      float acc = 0;
      for (int64_t j = 0; j < kClasses; ++j) acc += dlogits[b * kClasses + j] * hw[j * kDim + i];
      const float d = acc / static_cast<float>(n4);
      for (int64_t p = 0; p < n4; ++p) dact[(b * kDim + i) * n4 + p] = d;
    }
  for (int i = 3; i >= 0; --i) {
    const auto& s = kBlocks[i];
    std::vector<float> din(i > 0 ? batch * s.in * s.side * s.side : 0);
    block_backward(s, net.params[3 * i].value.data(), net.params[3 * i + 1].value.data(), cache[i], dact.data(), batch,
                   grads[3 * i].data(), grads[3 * i + 1].data(), grads[3 * i + 2].data(), i > 0 ? din.data() : nullptr,
                   kernel);
    dact = std::move(din);
  }
  return loss / batch;
}

void forward_eval(const Net& net, const float* x, int64_t batch, float* logits, float* features, Kernel kernel) {
  BlockCache cache[4];
  const float* in = x;
  for (int i = 0; i < 4; ++i) {
    block_forward(kBlocks[i], net.params[3 * i].value.data(), net.params[3 * i + 1].value.data(),
                  net.params[3 * i + 2].value.data(), net.buffers[2 * i].value.data(),
                  net.buffers[2 * i + 1].value.data(), nullptr, nullptr, in, batch, cache[i], kernel);
    in = cache[i].act.data();
  }
  std::vector<float> own(features ? 0 : batch * kDim);
  head_forward(net, in, batch, features ? features : own.data(), logits);
}

Adam::Adam(const Net& net, double beta1_, double beta2_, double eps_) : beta1(beta1_), beta2(beta2_), eps(eps_) {
  for (const auto& p : net.params) {
    m.emplace_back(p.value.size(), 0.0f);
    v.emplace_back(p.value.size(), 0.0f);
  }
}

void Adam::step(Net& net, const std::vector<std::vector<float>>& grads, double lr) {
  ++t;
  beta1_t *= beta1;
  beta2_t *= beta2;
  const float b1 = static_cast<float>(beta1), b2 = static_cast<float>(beta2);
  const float one_b1 = static_cast<float>(1 - beta1), one_b2 = static_cast<float>(1 - beta2);
  const float step_size = static_cast<float>(lr / (1 - beta1_t));
  const float root_bc2 = static_cast<float>(std::sqrt(1 - beta2_t)), e = static_cast<float>(eps);
  for (size_t i = 0; i < net.params.size(); ++i) {
    float* p = net.params[i].value.data();
    const float* g = grads[i].data();
    float *mi = m[i].data(), *vi = v[i].data();
    for (size_t j = 0; j < net.params[i].value.size(); ++j) {
      mi[j] = mi[j] * b1 + g[j] * one_b1;
      vi[j] = vi[j] * b2 + (g[j] * g[j]) * one_b2;
      const float denom = std::sqrt(vi[j]) / root_bc2 + e;
      p[j] = p[j] - step_size * (mi[j] / denom);
    }
  }
}

// ---------------------------------------------------------------------------- the data

void augment(const uint8_t* images, const std::vector<int64_t>& rows, Rng& rng, float* out) {
  constexpr int64_t kIn = 28, kPad = 2, plane = kSide * kSide;
  for (size_t r = 0; r < rows.size(); ++r) {
    float hi[3], lo[3];
    for (auto& h : hi) h = 0.6f + 0.4f * rng.uniform();
    for (auto& l : lo) l = 0.4f * rng.uniform();
    const bool dark_foreground = rng.uniform() < 0.5f, flip = rng.uniform() < 0.5f;
    const uint8_t* img = images + rows[r] * kIn * kIn;
    for (int64_t c = 0; c < 3; ++c) {
      const float fg = dark_foreground ? lo[c] : hi[c], bg = dark_foreground ? hi[c] : lo[c];
      float* plane_out = out + (r * 3 + c) * plane;
      for (int64_t y = 0; y < kSide; ++y)
        for (int64_t x = 0; x < kSide; ++x) {
          const int64_t iy = y - kPad, ix = x - kPad;
          const bool inside = iy >= 0 && iy < kIn && ix >= 0 && ix < kIn;
          const float v = inside ? static_cast<float>(img[iy * kIn + ix]) / 255.0f : 0.0f;
          plane_out[y * kSide + (flip ? kSide - 1 - x : x)] = (bg + (fg - bg) * v) * 2.0f - 1.0f;
        }
    }
  }
}

void gray(const uint8_t* images, int64_t n, float* out) {
  constexpr int64_t kIn = 28, kPad = 2, plane = kSide * kSide;
  for (int64_t i = 0; i < n; ++i)
    for (int64_t c = 0; c < 3; ++c)
      for (int64_t y = 0; y < kSide; ++y)
        for (int64_t x = 0; x < kSide; ++x) {
          const int64_t iy = y - kPad, ix = x - kPad;
          const bool inside = iy >= 0 && iy < kIn && ix >= 0 && ix < kIn;
          const float v = inside ? static_cast<float>(images[(i * kIn + iy) * kIn + ix]) / 255.0f : 0.0f;
          out[(i * 3 + c) * plane + y * kSide + x] = v * 2.0f - 1.0f;
        }
}

Net train(const uint8_t* images, const int64_t* labels, int64_t n, const TrainOptions& o,
          const std::function<void(int64_t, int64_t, double, int64_t)>& progress) {
  const char* op = "gcqnet::train";
  GCQ_CHECK(n >= 1, op, "no training images");
  GCQ_CHECK(o.epochs >= 1 && o.batch >= 1, op, "epochs = " << o.epochs << ", batch = " << o.batch << ", expected >= 1");
  Net net = init_net(o.seed);
  Adam adam(net);
  Rng rng(2 * o.seed + 1);
  const int64_t per_epoch = (n + o.batch - 1) / o.batch, steps = o.epochs * per_epoch;
  std::vector<int64_t> order(n);
  std::vector<float> x(o.batch * 3 * kSide * kSide);
  std::vector<int64_t> y(o.batch);
  std::vector<std::vector<float>> grads;
  int64_t step = 0;
  for (int64_t epoch = 0; epoch < o.epochs; ++epoch) {
    for (int64_t i = 0; i < n; ++i) order[i] = i;
    for (int64_t i = n - 1; i > 0; --i) std::swap(order[i], order[rng.below(static_cast<uint64_t>(i + 1))]);
    for (int64_t i = 0; i < n; i += o.batch) {
      const std::vector<int64_t> rows(order.begin() + i, order.begin() + std::min(i + o.batch, n));
      const int64_t b = static_cast<int64_t>(rows.size());
      augment(images, rows, rng, x.data());
      for (int64_t r = 0; r < b; ++r) y[r] = labels[rows[r]];
      const double loss = train_step(net, x.data(), y.data(), b, grads, o.kernel);
      const double lr = o.lr * 0.5 * (1 + cos(3.141592653589793 * static_cast<double>(step) / static_cast<double>(steps)));
      adam.step(net, grads, lr);
      ++step;
      if (progress) progress(step, steps, loss, b);
    }
  }
  return net;
}

double accuracy(const Net& net, const uint8_t* images, const int64_t* labels, int64_t n, Kernel kernel) {
  constexpr int64_t kBatch = 256;
  std::vector<float> x(kBatch * 3 * kSide * kSide), logits(kBatch * kClasses);
  int64_t correct = 0;
  for (int64_t i = 0; i < n; i += kBatch) {
    const int64_t b = std::min(kBatch, n - i);
    gray(images + i * 28 * 28, b, x.data());
    forward_eval(net, x.data(), b, logits.data(), nullptr, kernel);
    for (int64_t r = 0; r < b; ++r) {
      const float* l = logits.data() + r * kClasses;
      correct += (std::max_element(l, l + kClasses) - l) == labels[i + r];
    }
  }
  return n > 0 ? static_cast<double>(correct) / static_cast<double>(n) : 0.0;
}

}  // namespace gcq::gcqnet
