// Fused CPU attention: per problem b, S = q k^T * scale, P = softmax(S) row-wise, O = P v;
// backward dV = P^T dO, dP = dO v^T, dS = P (dP - rowsum(dP P)), dq = scale dS k,
// dk = scale dS^T q. BLAS (cblas_sgemm, OpenBLAS through libblas.so.3) does the products.
#include "gcq/nets/attention.h"

#include <ATen/Parallel.h>

#include <cmath>

#include "gcq/core/common.h"

extern "C" {
// CBLAS, as libblas.so.3 exports it (row-major 101, no-trans 111, trans 112).
void cblas_sgemm(int order, int transa, int transb, int m, int n, int k, float alpha, const float* a, int lda,
                 const float* b, int ldb, float beta, float* c, int ldc);
}

namespace gcq {

namespace {

constexpr int kRowMajor = 101, kNoTrans = 111, kTrans = 112;

// C (m x n) = alpha op(A) op(B) + beta C, row-major.
void gemm(bool ta, bool tb, int m, int n, int k, float alpha, const float* a, const float* b, float beta, float* c) {
  cblas_sgemm(kRowMajor, ta ? kTrans : kNoTrans, tb ? kTrans : kNoTrans, m, n, k, alpha, a, ta ? m : k, b, tb ? k : n,
              beta, c, n);
}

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

class FusedAttention : public torch::autograd::Function<FusedAttention> {
 public:
  static torch::Tensor forward(torch::autograd::AutogradContext* ctx, torch::Tensor q, torch::Tensor k, torch::Tensor v,
                               double scale) {
    q = q.contiguous(), k = k.contiguous(), v = v.contiguous();
    const int64_t B = q.size(0), T = q.size(1), dh = q.size(2);
    auto p = torch::empty({B, T, T}, q.options());
    auto o = torch::empty({B, T, dh}, q.options());
    const float *qp = q.data_ptr<float>(), *kp = k.data_ptr<float>(), *vp = v.data_ptr<float>();
    float *pp = p.data_ptr<float>(), *op = o.data_ptr<float>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        float* pb = pp + b * T * T;
        gemm(false, true, T, T, dh, static_cast<float>(scale), qp + b * T * dh, kp + b * T * dh, 0.0f, pb);
        softmax_rows(pb, T, T);
        gemm(false, false, T, dh, T, 1.0f, pb, vp + b * T * dh, 0.0f, op + b * T * dh);
      }
    });
    ctx->save_for_backward({q, k, v, p});
    ctx->saved_data["scale"] = scale;
    return o;
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const auto &q = saved[0], &k = saved[1], &v = saved[2], &p = saved[3];
    const float scale = static_cast<float>(ctx->saved_data["scale"].toDouble());
    auto go = grads[0].contiguous();
    const int64_t B = q.size(0), T = q.size(1), dh = q.size(2);
    auto dq = torch::empty_like(q), dk = torch::empty_like(k), dv = torch::empty_like(v);
    auto ds = torch::empty({B, T, T}, q.options());
    const float *qp = q.data_ptr<float>(), *kp = k.data_ptr<float>(), *vp = v.data_ptr<float>(), *pp = p.data_ptr<float>();
    const float* gp = go.data_ptr<float>();
    float *dqp = dq.data_ptr<float>(), *dkp = dk.data_ptr<float>(), *dvp = dv.data_ptr<float>(), *dsp = ds.data_ptr<float>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        const float *pb = pp + b * T * T, *gb = gp + b * T * dh;
        float* sb = dsp + b * T * T;
        gemm(true, false, T, dh, T, 1.0f, pb, gb, 0.0f, dvp + b * T * dh);       // dV = P^T dO
        gemm(false, true, T, T, dh, 1.0f, gb, vp + b * T * dh, 0.0f, sb);       // dP = dO V^T
        for (int64_t r = 0; r < T; ++r) {                                      // dS = P (dP - rowsum(dP P))
          const float* pr = pb + r * T;
          float* sr = sb + r * T;
          float dot = 0;
          for (int64_t j = 0; j < T; ++j) dot += sr[j] * pr[j];
          for (int64_t j = 0; j < T; ++j) sr[j] = pr[j] * (sr[j] - dot);
        }
        gemm(false, false, T, dh, T, scale, sb, kp + b * T * dh, 0.0f, dqp + b * T * dh);  // dq = scale dS k
        gemm(true, false, T, dh, T, scale, sb, qp + b * T * dh, 0.0f, dkp + b * T * dh);   // dk = scale dS^T q
      }
    });
    return {dq, dk, dv, torch::Tensor()};
  }
};

}  // namespace

torch::Tensor reference_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v, double scale) {
  return torch::matmul(torch::softmax(torch::matmul(q, k.transpose(-2, -1)) * scale, -1), v);
}

torch::Tensor fused_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v, double scale) {
  const char* op = "gcq::fused_attention";
  GCQ_CHECK(q.dim() == 3 && k.sizes() == q.sizes() && v.sizes() == q.sizes(), op,
            "q, k, v must be (B, T, dh) of one shape, got " << shape_str(q.sizes()) << ", " << shape_str(k.sizes()) << ", "
                                                            << shape_str(v.sizes()));
  if (!q.device().is_cpu() || q.scalar_type() != torch::kFloat32 || k.scalar_type() != torch::kFloat32 ||
      v.scalar_type() != torch::kFloat32)
    return reference_attention(q, k, v, scale);
  return FusedAttention::apply(q, k, v, scale);
}

}  // namespace gcq
