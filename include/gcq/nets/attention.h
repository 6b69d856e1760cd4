// Scaled dot-product attention on CPU as one autograd op: softmax(q k^T * scale) v for many
// small independent (T x dh) problems. Why: LibTorch 1.13 has no fused attention, and its CPU
// bmm with OpenBLAS runs one dispatched addmm per batch element (a select, a view and a
// call each); for the default ViT (128 frames x 4 heads, T = 64, dh = 32) that loop cost
// more than every linear layer together. Here each problem is three BLAS calls forward and
// four backward on contiguous memory, spread over LibTorch's intra-op threads.
// Left out: masks, dropout, other devices (callers fall back to plain tensor ops there).
#pragma once
#include <torch/torch.h>

namespace gcq {

// q, k, v (B, T, dh) float32 CPU -> (B, T, dh). Differentiable in q, k and v.
torch::Tensor fused_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v, double scale);
// The obvious form (matmul, softmax, matmul), for tests and other devices.
torch::Tensor reference_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v, double scale);

}  // namespace gcq
