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

// Block-causal attention over frames of `frame` tokens (a token sees its own frame and every
// earlier one), for the VQ+Transformer baseline: qkv (B, N, 3 W) as above -> (B, N, W), with
// optional relative keys (Shaw et al. 2018): score(i, j) = scale q_i . (k_j + rel[index(i, j)]),
// rel (R, dh) shared by the heads, index (N, N) int64 in [0, R). Differentiable in qkv and rel.
// On CPU float32 one autograd op (the products on the visible blocks only, about (t + 1) / 2t
// of the square for t frames, and no (B, heads, N, N) temporaries beyond the probabilities);
// elsewhere, and under bf16 autocast, the reference form.
torch::Tensor frame_attention(const torch::Tensor& qkv, int64_t heads, double scale, int64_t frame,
                              const torch::Tensor& rel = {}, const torch::Tensor& index = {});
// The obvious form: full scores, the relative keys gathered, an additive -1e9 mask, softmax.
torch::Tensor reference_frame_attention(const torch::Tensor& qkv, int64_t heads, double scale, int64_t frame,
                                        const torch::Tensor& rel = {}, const torch::Tensor& index = {});

// The row-wise softmax of a contiguous (rows, cols) float block, in place, that both fused ops
// run: on AVX-512 where gcq/core/simd.h says so (within a few ulp of the portable loop, which
// is its reference), else the portable loop with std::exp.
void softmax_rows(float* p, int64_t rows, int64_t cols);
// One row of its backward, in place: d (dP) becomes P (dP - rowsum(dP P)); AVX-512 likewise.
void softmax_grad_row(const float* p, float* d, int64_t cols);

}  // namespace gcq
