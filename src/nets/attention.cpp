// Fused CPU attention: per problem (frame n, head h), S = q k^T * scale, P = softmax(S)
// row-wise, O = P v; backward dV = P^T dO, dP = dO v^T, dS = P (dP - rowsum(dP P)),
// dq = scale dS k, dk = scale dS^T q. The products read q, k, v as strided blocks of the
// packed (N, T, 3W) projection and write O and the gradients in place.
#include "gcq/nets/attention.h"

#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/nets/linear.h"

namespace gcq {

namespace {

void softmax_rows(float* p, int64_t rows, int64_t cols) {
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
        for (int64_t r = 0; r < T; ++r) {                                                // dS = P (dP - rowsum(dP P))
          const float* pr = pb + r * T;
          float* sr = sb + r * T;
          float dot = 0;
          for (int64_t j = 0; j < T; ++j) dot += sr[j] * pr[j];
          for (int64_t j = 0; j < T; ++j) sr[j] = pr[j] * (sr[j] - dot);
        }
        sgemm(false, false, T, L.dh, T, s, sb, T, q + W, 3 * W, 0.0f, dq, 3 * W);     // dq = scale dS k
        sgemm(true, false, T, L.dh, T, s, sb, T, q, 3 * W, 0.0f, dq + W, 3 * W);      // dk = scale dS^T q
      }
    });
    return {dqkv, torch::Tensor(), torch::Tensor()};
  }
};

void check_packed(const torch::Tensor& qkv, int64_t heads) {
  GCQ_CHECK(qkv.dim() == 3 && heads > 0 && qkv.size(2) % (3 * heads) == 0, "gcq::fused_attention",
            "qkv must be (N, T, 3 W) with W a multiple of heads = " << heads << ", got " << shape_str(qkv.sizes()));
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

}  // namespace gcq
