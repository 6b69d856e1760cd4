// Multi-head scaled dot-product attention on CPU as one autograd op, on the packed projection
// a transformer makes: qkv (N, T, 3W) = [q | k | v], each W = heads x dh wide, gives
// (N, T, W) with head h in columns h dh .. (h + 1) dh. Why: LibTorch 1.13 has no fused
// attention, and its CPU bmm runs one dispatched addmm per batch element (a select, a view
// and a call each); for the default ViT (128 frames x 4 heads, T = 68, dh = 32) that loop
// cost more than every linear layer together. Here each (frame, head) problem is three
// products forward and four backward, read and written in place in the packed layout (no
// transposed copies of q, k, v, the output or their gradients), spread over LibTorch's
// intra-op threads; the products run on gcq::sgemm (nets/linear.h).
// Left out: masks, dropout, other devices and dtypes (those take the reference form).
#pragma once
#include <torch/torch.h>

namespace gcq {

// qkv (N, T, 3 W) float32 CPU, W % heads == 0 -> (N, T, W). Differentiable in qkv. Under
// bf16 autocast (bf16_products(), train.precision bf16) it takes the obvious form below, whose
// batched products autocast runs in bfloat16: the fused op's many small float32 products were
// slower there (the default ViT step at 2 threads: 228 -> 213 ms, at 1: 376 -> 329).
torch::Tensor fused_attention(const torch::Tensor& qkv, int64_t heads, double scale);
// The obvious form (chunk, per-head views, matmul, softmax, matmul), for tests and other devices.
torch::Tensor reference_attention(const torch::Tensor& qkv, int64_t heads, double scale);

}  // namespace gcq
