// The rolled-dense matching (Eq. 8) and the straight-through forward (Eq. 10) fused in one
// pass over the latents, with its AVX-512 kernels and their portable references. The separate
// ops are in gcq.cpp; tests/reference.h is what both are tested against.
#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>

#include "gcq/core/common.h"
#include "gcq/core/simd.h"
#include "gcq/nets/linear.h"
#include "gcq/quantizers/gcq.h"
#include "gcq_kernels.h"

namespace gcq {

using namespace detail;

// ---------------------------------------------------------------------------- fused match + straight-through

namespace {

// The rolled-dense matching and the straight-through forward in one pass over the latents.
// Rows are the B*M (sample, module) pairs; a task takes a block of rows, sums their shifted
// frames (the latents come into cache), correlates the sums with the K codes in one small
// product, picks each row's best base code, and writes its T quantized frames with their
// squared errors while the latents are still in cache. Apart from the product, that is
// one read of the latents and one write of the output: the separate path reads the latents
// twice (matching, then the straight-through forward).
struct FusedRows {
  const float* s;        // (B, T, M, D)
  const int64_t* sh;     // (B, T, M, 2) lattice shifts in [0, S)
  const float* codes;    // (K, D)
  const float* offsets;  // (K,) Tc |e_k|^2 / 2, what a code's score loses for its norm
  float* q;              // (B, T, M, D)
  int64_t* base;         // (B, M)
  int64_t* traj;         // (B, T, M)
  int64_t T, Tc, M, N, S, K, D;
  // The codes' factors when they factorise (code (a, b) = theta_a (x) phi_b, amp in theta),
  // each (S, N); null otherwise.
  const float* theta = nullptr;
  const float* phi = nullptr;
};

// Sums the Tc matched frames of rows [r0, r1), each rolled back by its whole-neuron shift,
// into sums ((r1 - r0) x D), adding the frames in order. Row i of a sum takes row (i + di) mod N
// of a frame and column j its column (j + dj) mod N. The row shift is free (whole rows); the
// column shift is what costs.
void frame_sums_portable(const FusedRows& a, int64_t r0, int64_t r1, float* sums) {
  const int64_t N = a.N, r = a.S / a.N, D = a.D;
  std::fill(sums, sums + (r1 - r0) * D, 0.0f);
  // Frames outermost: the block's rows of one frame are adjacent in memory, one sequential
  // read (48 -> 45 ms at the benchmark's first shape, against rows outermost).
  for (int64_t t = 0; t < a.Tc; ++t) {
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t b = row / a.M, m = row % a.M;
      const int64_t off = (b * a.T + t) * a.M + m;
      const float* src = a.s + off * D;
      const int64_t di = a.sh[2 * off] / r, dj = a.sh[2 * off + 1] / r;
      float* acc = sums + (row - r0) * D;
      for (int64_t i = 0; i < N; ++i) {
        const float* in = src + ((i + di) % N) * N;
        float* out = acc + i * N;
        for (int64_t j = 0; j < N - dj; ++j) out[j] += in[j + dj];
        for (int64_t j = N - dj; j < N; ++j) out[j] += in[j + dj - N];
      }
    }
  }
}

#ifdef GCQ_HAVE_AVX512_KERNELS
GCQ_AVX512_BEGIN
// The same sums for N <= 16 with AVX-512: a row of a frame is one (masked) register, its column
// shift one permute, and a sum's N rows stay in registers while its frames stream past (rows
// outermost: each frame is one 1 KiB run at N = 16). The same additions in the same order as
// frame_sums_portable, so the same sums bit for bit. At bench_quantizer's first shape, 1
// thread, inside the fused op: 14.4 ms portable, 6.0 ms here.
// With theta (the codes' row factors, (S, N)), each sum comes out contracted with it instead:
// V (S rows of N) a row, for the scores V phi^T.
__attribute__((target("avx512f"))) void frame_sums_avx512(const FusedRows& a, int64_t r0, int64_t r1,
                                                           const float* theta, float* sums) {
  const int N = static_cast<int>(a.N);
  const int64_t r = a.S / a.N, D = a.D;
  const __mmask16 mask = static_cast<__mmask16>((1u << N) - 1u);
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  const __m512i n = _mm512_set1_epi32(N);
  for (int64_t row = r0; row < r1; ++row) {
    const int64_t b = row / a.M, m = row % a.M;
    __m512 acc[16];
    for (auto& v : acc) v = _mm512_setzero_ps();
    for (int64_t t = 0; t < a.Tc; ++t) {
      const int64_t off = (b * a.T + t) * a.M + m;
      const float* src = a.s + off * D;
      const int di = static_cast<int>(a.sh[2 * off] / r), dj = static_cast<int>(a.sh[2 * off + 1] / r);
      // The next row's frame t, one row ahead: the hardware's prefetchers do not follow the
      // Tc interleaved streams (the sums took 12-14 ms of the fused op's 44 without this, 6 with).
      const int64_t next = std::min(row + 1, r1 - 1);
      const float* ahead = a.s + ((next / a.M * a.T + t) * a.M + next % a.M) * D;
      for (int64_t l = 0; l < D; l += 16) _mm_prefetch(reinterpret_cast<const char*>(ahead + l), _MM_HINT_T0);
      __m512i idx = _mm512_add_epi32(lane, _mm512_set1_epi32(dj));  // lane j takes column (j + dj) mod N
      idx = _mm512_mask_sub_epi32(idx, _mm512_cmpge_epi32_mask(idx, n), idx, n);
#pragma GCC unroll 16
      for (int i = 0; i < 16; ++i) {
        if (i >= N) break;
        const int src_row = i + di < N ? i + di : i + di - N;
        acc[i] = _mm512_add_ps(acc[i], _mm512_permutexvar_ps(idx, _mm512_maskz_loadu_ps(mask, src + src_row * N)));
      }
    }
    if (!theta) {
      float* out = sums + (row - r0) * D;
      for (int i = 0; i < N; ++i) _mm512_mask_storeu_ps(out + i * N, mask, acc[i]);
      continue;
    }
    // The sum contracted with theta over its rows while it is in registers:
    // V[c] = sum_i theta[c][i] sum[i].
    float* out = sums + (row - r0) * a.S * N;
    for (int64_t c = 0; c < a.S; ++c) {
      const float* th = theta + c * N;
      __m512 v = _mm512_setzero_ps();
#pragma GCC unroll 16
      for (int i = 0; i < 16; ++i) {
        if (i >= N) break;
        v = _mm512_fmadd_ps(_mm512_set1_ps(th[i]), acc[i], v);
      }
      _mm512_mask_storeu_ps(out + c * N, mask, v);
    }
  }
}

GCQ_AVX512_END

#endif

void frame_sums(const FusedRows& a, int64_t r0, int64_t r1, float* sums) {
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (a.N <= 16 && simd_enabled()) return frame_sums_avx512(a, r0, r1, nullptr, sums);
#endif
  frame_sums_portable(a, r0, r1, sums);
}

// Each of `rows` rows' best code: the first maximum over k of scores[k] - offsets[k], as
// argmax. Returns whether every value was finite (v - v is 0 for a finite v, NaN otherwise).
bool best_codes_portable(const float* scores, const float* offsets, int64_t rows, int64_t K, int64_t* best) {
  float bad = 0.0f;
  for (int64_t row = 0; row < rows; ++row) {
    const float* sc = scores + row * K;
    int64_t b = 0;
    float top = -INFINITY;
    for (int64_t k = 0; k < K; ++k) {
      const float v = sc[k] - offsets[k];
      bad += v - v;
      if (v > top) top = v, b = k;
    }
    best[row] = b;
  }
  return bad == 0.0f;
}

#ifdef GCQ_HAVE_AVX512_KERNELS
GCQ_AVX512_BEGIN
// The same with AVX-512, in one pass: each of 16 lanes keeps its maximum and the first k that
// reached it (a strict >, as the loop's); the row's code is the least k among the lanes that
// hold the row's maximum, the loop's first maximum. The same values (a subtraction, nothing
// to contract), so the same codes.
__attribute__((target("avx512f"))) bool best_codes_avx512(const float* scores, const float* offsets, int64_t rows,
                                                           int64_t K, int64_t* best) {
  const __m512i lanes = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  __m512 bad = _mm512_setzero_ps();
  for (int64_t row = 0; row < rows; ++row) {
    const float* sc = scores + row * K;
    __m512 top = _mm512_set1_ps(-INFINITY);
    __m512i at = _mm512_setzero_si512();
    for (int64_t k = 0; k < K; k += 16) {
      const __mmask16 m = tail_mask(K - k);
      const __m512 v = _mm512_sub_ps(_mm512_maskz_loadu_ps(m, sc + k), _mm512_maskz_loadu_ps(m, offsets + k));
      bad = _mm512_add_ps(bad, _mm512_sub_ps(v, v));
      const __mmask16 up = _mm512_mask_cmp_ps_mask(m, v, top, _CMP_GT_OQ);
      top = _mm512_mask_mov_ps(top, up, v);
      at = _mm512_mask_mov_epi32(at, up, _mm512_add_epi32(lanes, _mm512_set1_epi32(static_cast<int>(k))));
    }
    const __mmask16 holds = _mm512_cmp_ps_mask(top, _mm512_set1_ps(_mm512_reduce_max_ps(top)), _CMP_EQ_OQ);
    best[row] = _mm512_mask_reduce_min_epi32(holds, at);
  }
  return _mm512_reduce_add_ps(bad) == 0.0f;
}
GCQ_AVX512_END
#endif

bool best_codes(const float* scores, const float* offsets, int64_t rows, int64_t K, int64_t* best) {
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (simd_enabled()) return best_codes_avx512(scores, offsets, rows, K, best);
#endif
  return best_codes_portable(scores, offsets, rows, K, best);
}

// Sums Tc frames of rows [r0, r1) (frame_sums), scores them against every code, and picks
// each row's best; returns whether all scores were finite. With factorised codes on AVX-512
// the frame sums come out contracted with theta, V (rows x S x N), and the scores are one
// product V phi^T ((rows S) x S: row r's K scores in the order of the codes), 2 rows S N (N + S)
// operations against 2 rows K D for the dense product, 8x fewer at N = 16.
bool fused_scores(const FusedRows& a, int64_t r0, int64_t r1, float* sums, float* scores) {
  const int64_t rows = r1 - r0;
#ifdef GCQ_HAVE_AVX512_KERNELS
  if (a.theta && a.N <= 16 && simd_enabled()) {
    frame_sums_avx512(a, r0, r1, a.theta, sums);
    sgemm_local(false, true, rows * a.S, a.S, a.N, 1.0f, sums, a.N, a.phi, a.N, 0.0f, scores, a.S);
    return best_codes(scores, a.offsets, rows, a.K, a.base + r0);
  }
#endif
  frame_sums(a, r0, r1, sums);
  sgemm_local(false, true, rows, a.K, a.D, 1.0f, sums, a.D, a.codes, a.D, 0.0f, scores, a.K);
  return best_codes(scores, a.offsets, rows, a.K, a.base + r0);
}

// Writes rows [r0, r1)'s trajectory codes and quantized frames; returns the sum of squared
// errors.
double fused_gather(const FusedRows& a, int64_t r0, int64_t r1) {
  const int64_t S = a.S, D = a.D;
  double total = 0;
  for (int64_t t = 0; t < a.T; ++t) {  // frames outermost: one sequential read a frame
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t b = row / a.M, m = row % a.M;
      const int64_t i0 = a.base[row] / S, j0 = a.base[row] % S;
      const int64_t off = (b * a.T + t) * a.M + m;
      const int64_t code = ((i0 + a.sh[2 * off]) % S) * S + (j0 + a.sh[2 * off + 1]) % S;
      a.traj[off] = code;
      total += copy_code(a.codes + code * D, a.s + off * D, a.q + off * D, D);
    }
  }
  return total;
}

struct MatchStraightThrough : public torch::autograd::Function<MatchStraightThrough> {
  // s (B, T, M, D) float32 contiguous CPU; codes (K, D), norms (K,); shifts (B, T, M, 2).
  // Returns {quantized, commitment, base (B, M), trajectory codes (B, T, M)}.
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx, torch::Tensor s,
                                                torch::Tensor codes, torch::Tensor norms, torch::Tensor shifts,
                                                torch::Tensor theta, torch::Tensor phi, int64_t n, int64_t side,
                                                int64_t context) {
    const char* op = "gcq::match_straight_through";
    const int64_t B = s.size(0), T = s.size(1), M = s.size(2), D = s.size(3), K = codes.size(0);
    auto q = torch::empty(s.sizes(), s.options());
    auto base = torch::empty({B, M}, torch::kInt64);
    auto traj = torch::empty({B, T, M}, torch::kInt64);
    std::vector<float> offsets(K);
    const float half = static_cast<float>(0.5 * static_cast<double>(context));
    for (int64_t k = 0; k < K; ++k) offsets[k] = half * norms.data_ptr<float>()[k];
    FusedRows a{s.data_ptr<float>(), shifts.data_ptr<int64_t>(), codes.data_ptr<float>(), offsets.data(),
                q.data_ptr<float>(), base.data_ptr<int64_t>(), traj.data_ptr<int64_t>(),
                T, context, M, n, side, K, D};
    if (theta.numel() > 0) a.theta = theta.data_ptr<float>(), a.phi = phi.data_ptr<float>();
    // Rows a task: their matched frames about 1 MiB (in cache for the gather), at most 64.
    const int64_t rows = B * M;
    const int64_t block = std::clamp<int64_t>((int64_t{1} << 20) / std::max<int64_t>(1, context * D * 4), 1, 64);
    const int64_t tasks = (rows + block - 1) / block;
    std::atomic<bool> finite{true};
    const double sum = at::parallel_reduce(
        0, tasks, 1, 0.0,
        [&](int64_t t0, int64_t t1, double acc) {
          std::vector<float> sums(block * std::max(D, side * n)), scores(block * K);
          for (int64_t task = t0; task < t1; ++task) {
            const int64_t r0 = task * block, r1 = std::min(rows, r0 + block);
            if (!fused_scores(a, r0, r1, sums.data(), scores.data())) finite = false;
            acc += fused_gather(a, r0, r1);
          }
          return acc;
        },
        std::plus<double>());
    if (!finite) fail_non_finite(op, s, 0);
    auto commit = torch::tensor(rows * T > 0 ? sum / static_cast<double>(rows * T * D) : 0.0, s.options());
    ctx->save_for_backward({s, codes, traj.view({-1})});
    ctx->mark_non_differentiable({base, traj});
    return {q, commit, base, traj};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    auto saved = ctx->get_saved_variables();
    return {straight_through_grad(saved[0], saved[1], saved[2], grads[0], grads[1]), torch::Tensor(), torch::Tensor(),
            torch::Tensor(), torch::Tensor(), torch::Tensor(), torch::Tensor(), torch::Tensor(), torch::Tensor()};
  }
};

}  // namespace

bool match_straight_through_supported(const Codebook& cb, const torch::Tensor& latents, const torch::Tensor& shifts,
                                      const std::string& matcher) {
  if (cb.codes().requires_grad() || !latents.defined() || !latents.device().is_cpu() ||
      latents.scalar_type() != torch::kFloat32 || !shifts.defined() || !shifts.device().is_cpu())
    return false;
  if (matcher == "auto") return auto_matcher(cb, shifts) == "rolled-dense";  // which it picks only where it can match
  return matcher == "rolled-dense" && matcher_supports("rolled-dense", cb, shifts);
}

QuantizerOutput match_straight_through(const Codebook& cb, const torch::Tensor& latents, const torch::Tensor& shifts,
                                       int64_t context) {
  const char* op = "gcq::match_straight_through";
  check_inputs(op, cb, latents, shifts);
  const int64_t T = latents.size(1);
  GCQ_CHECK(context >= 0 && context <= T, op, "context must be in [0, T] = [0, " << T << "] frames (0 = all), got " << context);
  GCQ_CHECK(match_straight_through_supported(cb, latents, shifts, "rolled-dense"), op,
            "needs float32 CPU latents, fixed translation-invariant codes and whole-neuron shifts");
  const auto none = torch::empty({0}, torch::kFloat32);
  auto out = MatchStraightThrough::apply(latents.contiguous(), cb.codes().contiguous(), cb.norms().contiguous(),
                                         shifts.contiguous(), cb.separable() ? cb.axis_theta().contiguous() : none,
                                         cb.separable() ? cb.axis_phi().contiguous() : none, cb.n(), cb.side(),
                                         context > 0 ? context : T);
  QuantizerOutput result;
  result.quantized = out[0];
  result.commitment = out[1];
  result.indices = out[2];
  result.codes = out[3];
  return result;
}

}  // namespace gcq
