// Fused CPU attention: per problem (frame n, head h), S = q k^T * scale, P = softmax(S)
// row-wise, O = P v; backward dV = P^T dO, dP = dO v^T, dS = P (dP - rowsum(dP P)),
// dq = scale dS k, dk = scale dS^T q. The products read q, k, v as strided blocks of the
// packed (N, T, 3W) projection and write O and the gradients in place.
#include "gcq/nets/attention.h"

#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/core/simd.h"
#include "gcq/nets/linear.h"

namespace gcq {

namespace {

void softmax_rows_portable(float* p, int64_t rows, int64_t cols) {
  for (int64_t r = 0; r < rows; ++r) {
    float* x = p + r * cols;
    float mx = x[0];
    for (int64_t j = 1; j < cols; ++j) mx = std::max(mx, x[j]);
    float sum = 0;
    for (int64_t j = 0; j < cols; ++j) sum += (x[j] = std::exp(x[j] - mx));
    const float inv = 1.0f / sum;
    for (int64_t j = 0; j < cols; ++j) x[j] *= inv;
  }
}

// One row of the softmax's backward, in place: dP becomes dS = P (dP - rowsum(dP P)).
void softmax_grad_row_portable(const float* p, float* d, int64_t cols) {
  float dot = 0;
  for (int64_t j = 0; j < cols; ++j) dot += d[j] * p[j];
  for (int64_t j = 0; j < cols; ++j) d[j] = p[j] * (d[j] - dot);
}

#ifdef GCQ_HAVE_AVX512_KERNELS
GCQ_AVX512_BEGIN
// exp on 16 lanes: x = n ln2 + r with |r| <= ln2 / 2, e^r by Cephes' expf polynomial, times 2^n
// (vscalefps, which also gives the denormals and 0 below e^-87). Within 2 ulp of std::exp over
// the softmax's range (Nets.SoftmaxOnAvx512MatchesThePortableLoop).
__attribute__((target("avx512f"))) inline __m512 exp16(__m512 x) {
  x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-104.0f)), _mm512_set1_ps(88.7f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 y = _mm512_set1_ps(1.9875691500e-4f);
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.3981999507e-3f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(8.3334519073e-3f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(4.1665795894e-2f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.6666665459e-1f));
  y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(5.0000001201e-1f));
  y = _mm512_fmadd_ps(y, _mm512_mul_ps(r, r), _mm512_add_ps(r, _mm512_set1_ps(1.0f)));
  return _mm512_scalef_ps(y, n);
}

// The row softmax on 16 lanes (the maximum, then exp and the sum, then the scale). At the default
// ViT's attention (512 problems of 68 x 68) the portable loop's std::exp took 8.8 ms a forward
// on one thread, of the op's 9 ms forward and backward at two.
__attribute__((target("avx512f"))) void softmax_rows_avx512(float* p, int64_t rows, int64_t cols) {
  for (int64_t r = 0; r < rows; ++r) {
    float* x = p + r * cols;
    __m512 mx = _mm512_set1_ps(-INFINITY);
    for (int64_t j = 0; j < cols; j += 16) {
      const __mmask16 m = tail_mask(cols - j);
      mx = _mm512_mask_max_ps(mx, m, mx, _mm512_maskz_loadu_ps(m, x + j));
    }
    const __m512 top = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
    __m512 sum = _mm512_setzero_ps();
    for (int64_t j = 0; j < cols; j += 16) {
      const __mmask16 m = tail_mask(cols - j);
      const __m512 e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, x + j), top));
      _mm512_mask_storeu_ps(x + j, m, e);
      sum = _mm512_mask_add_ps(sum, m, sum, e);
    }
    const __m512 inv = _mm512_set1_ps(1.0f / _mm512_reduce_add_ps(sum));
    for (int64_t j = 0; j < cols; j += 16) {
      const __mmask16 m = tail_mask(cols - j);
      _mm512_mask_storeu_ps(x + j, m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, x + j), inv));
    }
  }
}
// The row's dot product on 16 lanes (the portable loop sums it in order: the two differ in
// rounding, within the test's tolerance).
__attribute__((target("avx512f"))) void softmax_grad_row_avx512(const float* p, float* d, int64_t cols) {
  __m512 acc = _mm512_setzero_ps();
  for (int64_t j = 0; j < cols; j += 16) {
    const __mmask16 m = tail_mask(cols - j);
    acc = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(m, d + j), _mm512_maskz_loadu_ps(m, p + j), acc);
  }
  const __m512 dot = _mm512_set1_ps(_mm512_reduce_add_ps(acc));
  for (int64_t j = 0; j < cols; j += 16) {
    const __mmask16 m = tail_mask(cols - j);
    const __m512 dj = _mm512_maskz_loadu_ps(m, d + j);
    _mm512_mask_storeu_ps(d + j, m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, p + j), _mm512_sub_ps(dj, dot)));
  }
}
GCQ_AVX512_END
#endif

}  // namespace

void softmax_rows(float* p, int64_t rows, int64_t cols) {
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (simd_enabled()) return softmax_rows_avx512(p, rows, cols);
#endif
  softmax_rows_portable(p, rows, cols);
}

void softmax_grad_row(const float* p, float* d, int64_t cols) {
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (simd_enabled()) return softmax_grad_row_avx512(p, d, cols);
#endif
  softmax_grad_row_portable(p, d, cols);
}

namespace {

// Where problem b = n heads + h lives: its q block in the packed input (k and v follow at
// +W and +2W, rows 3W apart), and its block of the (N, T, W) output (rows W apart).
struct Packed {
  int64_t T, heads, dh, W;
  int64_t in(int64_t b) const { return (b / heads) * T * 3 * W + (b % heads) * dh; }
  int64_t out(int64_t b) const { return (b / heads) * T * W + (b % heads) * dh; }
};

class FusedAttention : public torch::autograd::Function<FusedAttention> {
 public:
  static torch::Tensor forward(torch::autograd::AutogradContext* ctx, const torch::Tensor& qkv_in, int64_t heads,
                               double scale) {
    const auto qkv = qkv_in.contiguous();
    const int64_t N = qkv.size(0), T = qkv.size(1), W = qkv.size(2) / 3;
    const Packed L{T, heads, W / heads, W};
    auto p = torch::empty({N * heads, T, T}, qkv.options());
    auto o = torch::empty({N, T, W}, qkv.options());
    const float* x = qkv.data_ptr<float>();
    float *pp = p.data_ptr<float>(), *op = o.data_ptr<float>();
    const auto s = static_cast<float>(scale);
    at::parallel_for(0, N * heads, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        const float* q = x + L.in(b);
        float* pb = pp + b * T * T;
        sgemm(false, true, T, T, L.dh, s, q, 3 * W, q + W, 3 * W, 0.0f, pb, T);
        softmax_rows(pb, T, T);
        sgemm(false, false, T, L.dh, T, 1.0f, pb, T, q + 2 * W, 3 * W, 0.0f, op + L.out(b), W);
      }
    });
    ctx->save_for_backward({qkv, p});
    ctx->saved_data["heads"] = heads;
    ctx->saved_data["scale"] = scale;
    return o;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const auto &qkv = saved[0], &p = saved[1];
    const int64_t heads = ctx->saved_data["heads"].toInt();
    const auto s = static_cast<float>(ctx->saved_data["scale"].toDouble());
    const auto go = grads[0].contiguous();
    const int64_t N = qkv.size(0), T = qkv.size(1), W = qkv.size(2) / 3;
    const Packed L{T, heads, W / heads, W};
    auto dqkv = torch::empty_like(qkv);
    const float *x = qkv.data_ptr<float>(), *pp = p.data_ptr<float>(), *gp = go.data_ptr<float>();
    float* dx = dqkv.data_ptr<float>();
    at::parallel_for(0, N * heads, 1, [&](int64_t b0, int64_t b1) {
      std::vector<float> scratch(T * T);  // dP, then dS, of one problem at a time
      float* sb = scratch.data();
      for (int64_t b = b0; b < b1; ++b) {
        const float *q = x + L.in(b), *pb = pp + b * T * T, *gb = gp + L.out(b);
        float* dq = dx + L.in(b);
        sgemm(true, false, T, L.dh, T, 1.0f, pb, T, gb, W, 0.0f, dq + 2 * W, 3 * W);  // dV = P^T dO
        sgemm(false, true, T, T, L.dh, 1.0f, gb, W, q + 2 * W, 3 * W, 0.0f, sb, T);    // dP = dO V^T
        for (int64_t r = 0; r < T; ++r) softmax_grad_row(pb + r * T, sb + r * T, T);  // dS = P (dP - rowsum(dP P))
        sgemm(false, false, T, L.dh, T, s, sb, T, q + W, 3 * W, 0.0f, dq, 3 * W);     // dq = scale dS k
        sgemm(true, false, T, L.dh, T, s, sb, T, q, 3 * W, 0.0f, dq + W, 3 * W);      // dk = scale dS^T q
      }
    });
    return {dqkv, torch::Tensor(), torch::Tensor()};
  }
};

// Block-causal attention over frames of F tokens with relative keys (frame_attention below).
// Problem b = n heads + h; query frame f's rows see the keys of frames 0..f, so each product
// runs on that block alone (rows f F .. (f + 1) F, columns 0 .. (f + 1) F): about
// (t + 1) / 2t of the full square. With relative keys qr = scale q r^T (N x R) is added to
// the scores through the index, and the gradient goes back the same way: dqr[i, index(i, j)]
// += dS[i, j], dq += scale dqr r, dr += scale dqr^T q (one (R, dh) slab a problem, summed
// after the loop in a fixed order, so that the result does not depend on the threads).
class FusedFrameAttention : public torch::autograd::Function<FusedFrameAttention> {
 public:
  static torch::Tensor forward(torch::autograd::AutogradContext* ctx, const torch::Tensor& qkv_in, const torch::Tensor& rel_in,
                               const torch::Tensor& index_in, int64_t heads, double scale, int64_t frame) {
    const auto qkv = qkv_in.contiguous();
    const bool relative = rel_in.numel() > 0;  // without relative keys, an empty (0, dh) tensor
    const auto rel = relative ? rel_in.contiguous() : torch::Tensor();
    const auto index = relative ? index_in.contiguous() : torch::Tensor();
    const int64_t B = qkv.size(0), N = qkv.size(1), W = qkv.size(2) / 3, R = relative ? rel.size(0) : 0;
    const Packed L{N, heads, W / heads, W};
    auto p = torch::empty({B * heads, N, N}, qkv.options());
    auto o = torch::empty({B, N, W}, qkv.options());
    const float* x = qkv.data_ptr<float>();
    const float* r = relative ? rel.data_ptr<float>() : nullptr;
    const int64_t* ix = relative ? index.data_ptr<int64_t>() : nullptr;
    float *pp = p.data_ptr<float>(), *op = o.data_ptr<float>();
    const auto s = static_cast<float>(scale);
    at::parallel_for(0, B * heads, 1, [&](int64_t b0, int64_t b1) {
      std::vector<float> qr(static_cast<size_t>(N * R));
      for (int64_t b = b0; b < b1; ++b) {
        const float* q = x + L.in(b);
        float* pb = pp + b * N * N;
        if (relative) sgemm(false, true, N, R, L.dh, s, q, 3 * W, r, L.dh, 0.0f, qr.data(), R);
        for (int64_t r0 = 0; r0 < N; r0 += frame) {
          const int64_t rows = std::min(frame, N - r0), cols = r0 + rows;
          sgemm(false, true, rows, cols, L.dh, s, q + r0 * 3 * W, 3 * W, q + W, 3 * W, 0.0f, pb + r0 * N, N);
          for (int64_t i = r0; i < r0 + rows; ++i) {
            float* row = pb + i * N;
            if (relative) {
              const float* qi = qr.data() + i * R;
              const int64_t* ii = ix + i * N;
              for (int64_t j = 0; j < cols; ++j) row[j] += qi[ii[j]];
            }
            softmax_rows(row, 1, cols);
          }
          sgemm(false, false, rows, L.dh, cols, 1.0f, pb + r0 * N, N, q + 2 * W, 3 * W, 0.0f, op + L.out(b) + r0 * W, W);
        }
      }
    });
    ctx->save_for_backward({qkv, p, relative ? rel : torch::Tensor(), relative ? index : torch::Tensor()});
    ctx->saved_data["heads"] = heads;
    ctx->saved_data["scale"] = scale;
    ctx->saved_data["frame"] = frame;
    return o;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const auto &qkv = saved[0], &p = saved[1], &rel = saved[2], &index = saved[3];
    const bool relative = rel.defined();
    const int64_t heads = ctx->saved_data["heads"].toInt(), frame = ctx->saved_data["frame"].toInt();
    const auto s = static_cast<float>(ctx->saved_data["scale"].toDouble());
    const auto go = grads[0].contiguous();
    const int64_t B = qkv.size(0), N = qkv.size(1), W = qkv.size(2) / 3, R = relative ? rel.size(0) : 0;
    const Packed L{N, heads, W / heads, W};
    auto dqkv = torch::zeros_like(qkv);  // dk and dv gather over the query frames
    auto drel = relative ? torch::empty({B * heads, R, L.dh}, qkv.options()) : torch::Tensor();
    const float *x = qkv.data_ptr<float>(), *pp = p.data_ptr<float>(), *gp = go.data_ptr<float>();
    const float* r = relative ? rel.data_ptr<float>() : nullptr;
    const int64_t* ix = relative ? index.data_ptr<int64_t>() : nullptr;
    float* dx = dqkv.data_ptr<float>();
    float* dr = relative ? drel.data_ptr<float>() : nullptr;
    at::parallel_for(0, B * heads, 1, [&](int64_t b0, int64_t b1) {
      std::vector<float> scratch(static_cast<size_t>(N * N)), dqr(static_cast<size_t>(N * R));  // dP then dS; dqr
      float* sb = scratch.data();
      for (int64_t b = b0; b < b1; ++b) {
        const float *q = x + L.in(b), *pb = pp + b * N * N, *gb = gp + L.out(b);
        float* dq = dx + L.in(b);
        std::fill(dqr.begin(), dqr.end(), 0.0f);
        for (int64_t r0 = 0; r0 < N; r0 += frame) {
          const int64_t rows = std::min(frame, N - r0), cols = r0 + rows;
          const float* pr0 = pb + r0 * N;
          float* sr0 = sb + r0 * N;
          sgemm(true, false, cols, L.dh, rows, 1.0f, pr0, N, gb + r0 * W, W, 1.0f, dq + 2 * W, 3 * W);  // dV += P^T dO
          sgemm(false, true, rows, cols, L.dh, 1.0f, gb + r0 * W, W, q + 2 * W, 3 * W, 0.0f, sr0, N);    // dP = dO V^T
          for (int64_t i = r0; i < r0 + rows; ++i) {
            float* sr = sb + i * N;
            softmax_grad_row(pb + i * N, sr, cols);  // dS = P (dP - rowsum(dP P))
            if (relative) {
              float* di = dqr.data() + i * R;
              const int64_t* ii = ix + i * N;
              for (int64_t j = 0; j < cols; ++j) di[ii[j]] += sr[j];
            }
          }
          sgemm(false, false, rows, L.dh, cols, s, sr0, N, q + W, 3 * W, 0.0f, dq + r0 * 3 * W, 3 * W);  // dq = scale dS k
          sgemm(true, false, cols, L.dh, rows, s, sr0, N, q + r0 * 3 * W, 3 * W, 1.0f, dq + W, 3 * W);  // dk += scale dS^T q
        }
        if (relative) {
          sgemm(false, false, N, L.dh, R, s, dqr.data(), R, r, L.dh, 1.0f, dq, 3 * W);               // dq += scale dqr r
          sgemm(true, false, R, L.dh, N, s, dqr.data(), R, q, 3 * W, 0.0f, dr + b * R * L.dh, L.dh);  // dr_b = scale dqr^T q
        }
      }
    });
    return {dqkv, relative ? drel.sum(0) : torch::Tensor(), torch::Tensor(), torch::Tensor(), torch::Tensor(), torch::Tensor()};
  }
};

void check_packed(const torch::Tensor& qkv, int64_t heads) {
  GCQ_CHECK(qkv.dim() == 3 && heads > 0 && qkv.size(2) % (3 * heads) == 0, "gcq::fused_attention",
            "qkv must be (N, T, 3 W) with W a multiple of heads = " << heads << ", got " << shape_str(qkv.sizes()));
}

void check_frames(const torch::Tensor& qkv, int64_t heads, int64_t frame, const torch::Tensor& rel, const torch::Tensor& index) {
  const char* op = "gcq::frame_attention";
  check_packed(qkv, heads);
  GCQ_CHECK(frame >= 1, op, "the frame size must be at least 1 token, got " << frame);
  if (!rel.defined()) return;
  const int64_t N = qkv.size(1), dh = qkv.size(2) / 3 / heads;
  GCQ_CHECK(rel.dim() == 2 && rel.size(1) == dh, op, "relative keys must be (R, " << dh << "), got " << shape_str(rel.sizes()));
  GCQ_CHECK(index.defined() && index.scalar_type() == torch::kInt64 && index.dim() == 2 && index.size(0) == N &&
                index.size(1) == N,
            op, "the relative index must be int64 (" << N << ", " << N << "), got "
                                                    << (index.defined() ? shape_str(index.sizes()) : std::string("none")));
  GCQ_CHECK(index.numel() == 0 || (index.min().item<int64_t>() >= 0 && index.max().item<int64_t>() < rel.size(0)), op,
            "the relative index must lie in [0, " << rel.size(0) << ")");
}

}  // namespace

torch::Tensor reference_attention(const torch::Tensor& qkv, int64_t heads, double scale) {
  check_packed(qkv, heads);
  const int64_t N = qkv.size(0), T = qkv.size(1), W = qkv.size(2) / 3, dh = W / heads;
  auto parts = qkv.chunk(3, -1);
  auto split = [&](const torch::Tensor& t) { return t.reshape({N, T, heads, dh}).transpose(1, 2); };  // (N, h, T, dh)
  auto q = split(parts[0]), k = split(parts[1]), v = split(parts[2]);
  auto o = torch::matmul(torch::softmax(torch::matmul(q, k.transpose(-2, -1)) * scale, -1), v);
  return o.transpose(1, 2).reshape({N, T, W});
}

torch::Tensor fused_attention(const torch::Tensor& qkv, int64_t heads, double scale) {
  check_packed(qkv, heads);
  if (!qkv.device().is_cpu() || qkv.scalar_type() != torch::kFloat32 || bf16_products())
    return reference_attention(qkv, heads, scale);
  return FusedAttention::apply(qkv, heads, scale);
}

torch::Tensor reference_frame_attention(const torch::Tensor& qkv, int64_t heads, double scale, int64_t frame,
                                        const torch::Tensor& rel, const torch::Tensor& index) {
  check_frames(qkv, heads, frame, rel, index);
  const int64_t B = qkv.size(0), N = qkv.size(1), W = qkv.size(2) / 3, dh = W / heads;
  const auto h = qkv.view({B, N, 3, heads, dh}).permute({2, 0, 3, 1, 4});  // (3, B, heads, N, dh)
  auto scores = torch::matmul(h[0], h[1].transpose(-1, -2));               // (B, heads, N, N)
  if (rel.defined()) scores = scores + torch::matmul(h[0], rel.t()).gather(-1, index.view({1, 1, N, N}).expand({B, heads, N, N}));
  const auto frame_of = torch::arange(N, torch::kInt64).div(frame, "floor");
  const auto mask = torch::where(frame_of.unsqueeze(0) <= frame_of.unsqueeze(1), torch::zeros({}), torch::full({}, -1e9));
  const auto att = torch::softmax(scores * scale + mask.to(qkv.device()), -1);
  return torch::matmul(att, h[2]).permute({0, 2, 1, 3}).reshape({B, N, W});
}

torch::Tensor frame_attention(const torch::Tensor& qkv, int64_t heads, double scale, int64_t frame, const torch::Tensor& rel,
                              const torch::Tensor& index) {
  check_frames(qkv, heads, frame, rel, index);
  if (!qkv.device().is_cpu() || qkv.scalar_type() != torch::kFloat32 || bf16_products())
    return reference_frame_attention(qkv, heads, scale, frame, rel, index);
  // The autograd function takes no undefined tensors: no keys are an empty (0, dh) tensor.
  const bool relative = rel.defined();
  return FusedFrameAttention::apply(qkv, relative ? rel : torch::empty({0, qkv.size(2) / 3 / heads}, qkv.options()),
                                    relative ? index : torch::empty({0}, torch::kInt64), heads, scale, frame);
}

}  // namespace gcq
