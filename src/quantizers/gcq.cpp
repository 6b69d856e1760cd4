// Matching (Eq. 8), trajectory codes (Eq. 9), the fused straight-through op (Eq. 10) and
// code usage. The reference these are tested against is tests/reference.h.
#include "gcq/quantizers/gcq.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <cmath>

#include "gcq/core/common.h"
#include "gcq/core/simd.h"
#include "gcq/nets/linear.h"

namespace gcq {

namespace {

void check_inputs(const char* op, const Codebook& cb, const torch::Tensor& latents, const torch::Tensor& shifts) {
  GCQ_CHECK(latents.defined() && latents.dim() == 4, op,
            "latents must be (B, T, M, D), got " << (latents.defined() ? shape_str(latents.sizes()) : "undefined"));
  GCQ_CHECK(latents.is_floating_point(), op, "latents must be floating point, got " << dtype_str(latents.scalar_type()));
  GCQ_CHECK(latents.size(3) == cb.dim(), op,
            "latents have D = " << latents.size(3) << " neurons per code, the codebook has D = N^2 = " << cb.dim()
                                << " (N = " << cb.n() << ")");
  GCQ_CHECK(latents.size(1) >= 1, op, "latents must have at least one frame, got " << shape_str(latents.sizes()));
  GCQ_CHECK(shifts.defined() && shifts.dim() == 4 && shifts.size(3) == 2, op,
            "shifts must be (B, T, M, 2), got " << (shifts.defined() ? shape_str(shifts.sizes()) : "undefined"));
  GCQ_CHECK(shifts.scalar_type() == torch::kInt64, op, "shifts must be int64, got " << dtype_str(shifts.scalar_type()));
  GCQ_CHECK(shifts.size(0) == latents.size(0) && shifts.size(1) == latents.size(1) && shifts.size(2) == latents.size(2),
            op, "shifts " << shape_str(shifts.sizes()) << " do not match latents " << shape_str(latents.sizes()));
  if (shifts.numel() > 0) {
    const auto lo = shifts.min().item<int64_t>(), hi = shifts.max().item<int64_t>();
    GCQ_CHECK(lo >= 0 && hi < cb.side(), op,
              "shifts must be reduced modulo the lattice side " << cb.side() << ", got values in [" << lo << ", " << hi << "]");
  }
}

// Locates the first non-finite latent to name it in the error.
[[noreturn]] void fail_non_finite(const char* op, const torch::Tensor& latents, int64_t b0) {
  auto bad = torch::isfinite(latents).logical_not();
  auto where = bad.nonzero();
  if (where.size(0) > 0) {
    fail(op, "latents contain NaN or Inf (first at sample " + std::to_string(b0 + where[0][0].item<int64_t>()) +
                 ", frame " + std::to_string(where[0][1].item<int64_t>()) + ", module " +
                 std::to_string(where[0][2].item<int64_t>()) + ")");
  }
  fail(op, "matching scores are not finite: latents too large for the code scale (overflow)");
}

template <typename scalar_t>
void shift_sum_cpu(const scalar_t* x, const int64_t* sh, scalar_t* out, int64_t B, int64_t T, int64_t M, int64_t S) {
  const int64_t SS = S * S;
  at::parallel_for(0, B * M, 1, [&](int64_t begin, int64_t end) {
    for (int64_t bm = begin; bm < end; ++bm) {
      const int64_t b = bm / M, m = bm % M;
      scalar_t* acc = out + bm * SS;
      std::fill(acc, acc + SS, scalar_t(0));
      for (int64_t t = 0; t < T; ++t) {
        const int64_t off = (b * T + t) * M + m;
        const scalar_t* src = x + off * SS;
        const int64_t di = sh[2 * off], dj = sh[2 * off + 1];
        const int64_t n1 = S - dj;
        for (int64_t i = 0; i < S; ++i) {
          const scalar_t* row = src + ((i + di) % S) * S;
          scalar_t* a = acc + i * S;
          for (int64_t j = 0; j < n1; ++j) a[j] += row[j + dj];
          for (int64_t j = n1; j < S; ++j) a[j] += row[j + dj - S];
        }
      }
    }
  });
}

// <x_p, e_k> for all k by FFT (method §4): the codes of one sub-neuron class (a, b) are
// neuron rolls of code (a, b), so x's correlation with all of them is the circular
// cross-correlation irfft2(rfft2(x) conj(rfft2(e_ab))): O(D log D) a row and class, against
// O(D K) for the product. x (P, D) -> (P, K), code (i r + a, j r + b) at (i r + a) S + j r + b.
torch::Tensor correlate_fft(const Codebook& cb, const torch::Tensor& x) {
  const int64_t P = x.size(0), N = cb.n(), S = cb.side(), r = S / N;
  auto classes = cb.codes().view({N, r, N, r, N, N}).select(0, 0).select(1, 0);  // (r, r, N, N): code (a, b)
  auto kernel = torch::fft::rfft2(classes.to(x.options())).conj();               // (r, r, N, N/2 + 1)
  auto c = torch::fft::irfft2(torch::fft::rfft2(x.reshape({P, 1, 1, N, N})) * kernel, std::vector<int64_t>{N, N});
  return c.permute({0, 3, 1, 4, 2}).reshape({P, S * S});  // (P, a, b, i, j) -> (P, i, a, j, b)
}

// <x_p, e_k> for all k: x (P, D) -> (P, K).
torch::Tensor correlate(const Codebook& cb, const torch::Tensor& x, bool separable, bool fft) {
  if (fft) return correlate_fft(cb, x);
  if (!separable) return torch::mm(x, cb.codes().to(x.options()).t());
  const int64_t P = x.size(0), N = cb.n(), S = cb.side();
  auto th = cb.axis_theta().to(x.options()), ph = cb.axis_phi().to(x.options());
  auto y = torch::mm(x.reshape({P * N, N}), ph.t());             // (P*N_theta, S_phi)
  y = y.view({P, N, S}).transpose(1, 2).reshape({P * S, N});    // (P*S_phi, N_theta)
  auto z = torch::mm(y, th.t());                                 // (P*S_phi, S_theta)
  return z.view({P, S, S}).transpose(1, 2).reshape({P, S * S});  // (P, K)
}

torch::Tensor shift_sum_any(const torch::Tensor& x, const torch::Tensor& shifts) {
  return x.device().is_cpu() ? shift_sum(x, shifts) : shift_sum_gather(x, shifts);
}

}  // namespace

// ---------------------------------------------------------------------------- shift-sum

torch::Tensor shift_sum(const torch::Tensor& x_in, const torch::Tensor& sh_in) {
  const char* op = "gcq::shift_sum";
  GCQ_CHECK(x_in.dim() == 5 && x_in.size(3) == x_in.size(4), op, "x must be (B, T, M, S, S), got " << shape_str(x_in.sizes()));
  GCQ_CHECK(x_in.device().is_cpu(), op, "the kernel runs on CPU tensors; use shift_sum_gather on other devices");
  GCQ_CHECK(sh_in.dim() == 4 && sh_in.size(0) == x_in.size(0) && sh_in.size(1) == x_in.size(1) &&
                sh_in.size(2) == x_in.size(2) && sh_in.size(3) == 2,
            op, "shifts must be (B, T, M, 2) matching x " << shape_str(x_in.sizes()) << ", got " << shape_str(sh_in.sizes()));
  auto x = x_in.contiguous();
  auto sh = sh_in.to(torch::kInt64).contiguous();
  const int64_t B = x.size(0), T = x.size(1), M = x.size(2), S = x.size(3);
  auto out = torch::empty({B, M, S, S}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "gcq::shift_sum", [&] {
    shift_sum_cpu<scalar_t>(x.data_ptr<scalar_t>(), sh.data_ptr<int64_t>(), out.data_ptr<scalar_t>(), B, T, M, S);
  });
  return out;
}

torch::Tensor shift_sum_gather(const torch::Tensor& x, const torch::Tensor& shifts) {
  const int64_t B = x.size(0), T = x.size(1), M = x.size(2), S = x.size(3);
  auto ar = torch::arange(S, shifts.options());
  auto out = torch::zeros({B, M, S * S}, x.options());
  for (int64_t t = 0; t < T; ++t) {
    auto sh = shifts.select(1, t);                                              // (B, M, 2)
    auto ii = (ar.view({1, 1, S}) + sh.select(2, 0).unsqueeze(-1)).remainder(S);  // (B, M, S)
    auto jj = (ar.view({1, 1, S}) + sh.select(2, 1).unsqueeze(-1)).remainder(S);
    auto idx = (ii.unsqueeze(-1) * S + jj.unsqueeze(-2)).view({B, M, S * S});
    out.add_(x.select(1, t).reshape({B, M, S * S}).gather(2, idx));
  }
  return out.view({B, M, S, S});
}

// ---------------------------------------------------------------------------- matching

const std::vector<MatcherInfo>& matcher_registry() {
  static const std::vector<MatcherInfo> registry = {
      {"dense", "every frame's latents against every shifted code, dense products", false, false, false, false},
      {"separable", "dense, correlating along each torus axis in turn", false, true, false, false},
      {"fft", "dense, correlating by FFT on the torus (fixed codes)", false, false, false, true},
      {"rolled-dense", "the shifted latents summed once (shift-and-add), then one correlation", true, false, false, false},
      {"rolled-separable", "rolled-dense, correlating along each axis in turn (large codes)", true, true, false, false},
      {"rolled-fft", "rolled-dense, correlating by FFT on the torus (large tori)", true, false, false, true},
      {"gather", "tensor ops only (any device)", false, false, true, false},
  };
  return registry;
}

const std::vector<std::string>& matcher_names() {
  static const auto names = entry_names(matcher_registry());
  return names;
}

namespace {

const MatcherInfo* find_matcher(const std::string& name) { return find_entry(matcher_registry(), name); }

}  // namespace

bool matcher_supports(const std::string& name, const Codebook& cb, const torch::Tensor& shifts) {
  const MatcherInfo* info = find_matcher(name);
  if (!info) return false;
  if (info->separable && !cb.separable()) return false;
  if (info->fft && !cb.translation_invariant()) return false;
  if (info->rolled) {
    if (!cb.translation_invariant()) return false;
    const int64_t r = cb.side() / cb.n();
    if (r > 1 && shifts.numel() > 0 && shifts.remainder(r).ne(0).any().item<bool>()) return false;
  }
  return true;
}

std::string auto_matcher(const Codebook& cb, const torch::Tensor& shifts) {
  // The separable correlation wins once codes are large (measured in bench/bench_quantizer).
  // The FFT correlation never does on CPU: slower than the separable one at every N from 8
  // to 128 (bench_quantizer --crossover, docs/benchmarks.md), so auto leaves it out.
  const bool sep = cb.separable() && cb.n() >= 24;
  if (matcher_supports("rolled-dense", cb, shifts)) return sep ? "rolled-separable" : "rolled-dense";
  return sep ? "separable" : "dense";
}

torch::Tensor match_frames(const Codebook& cb, const torch::Tensor& latents, const std::string& matcher) {
  GCQ_CHECK(latents.dim() == 4, "gcq::match_frames", "latents must be (B, T, M, D), got " << shape_str(latents.sizes()));
  const auto single = latents.flatten(0, 1).unsqueeze(1);  // (B T, 1, M, D): clips of one frame
  const auto none = torch::zeros({single.size(0), 1, single.size(2), 2}, torch::kInt64).to(single.device());
  return match(cb, single, none, matcher).view({latents.size(0), latents.size(1), latents.size(2)});
}

torch::Tensor match(const Codebook& cb, const torch::Tensor& latents, const torch::Tensor& shifts,
                    const std::string& matcher) {
  const char* op = "gcq::match";
  check_inputs(op, cb, latents, shifts);
  const std::string name = matcher == "auto" ? auto_matcher(cb, shifts) : matcher;
  if (!matcher_supports(name, cb, shifts)) {
    std::string known;
    for (const auto& n : matcher_names()) known += " " + n;
    fail(op, "matcher '" + name + "' cannot match this input (known:" + known +
                 "; rolled-* need fixed codes and whole-neuron shifts, *separable need bump codes)");
  }
  torch::NoGradGuard no_grad;
  const MatcherInfo& info = *find_matcher(name);
  const bool rolled = info.rolled, separable = info.separable, gather = info.gather, fft = info.fft;
  const int64_t B = latents.size(0), T = latents.size(1), M = latents.size(2), D = cb.dim(), K = cb.size();
  const int64_t N = cb.n(), S = cb.side();
  auto s = latents.detach();
  auto norms = cb.norms().to(s.options());
  auto sh = shifts.to(s.device());
  if (rolled) sh = sh.div(S / N, "floor");  // whole neurons
  // Bound the working set (the correlation maps) to about 64 MiB by chunking the batch.
  // The separable correlation holds about four maps of that size at once (two transposes).
  // So does the FFT (the spectra and the inverse's output).
  const int64_t per_sample = (rolled ? M * (D + K) : T * M * K) * (separable || fft ? 4 : 1);
  const int64_t chunk = std::max<int64_t>(1, (int64_t{16} << 20) / std::max<int64_t>(1, per_sample));
  auto out = torch::empty({B, M}, torch::TensorOptions().dtype(torch::kInt64).device(s.device()));
  for (int64_t b0 = 0; b0 < B; b0 += chunk) {
    const int64_t bc = std::min(chunk, B - b0);
    auto sc = s.narrow(0, b0, bc);
    auto shc = sh.narrow(0, b0, bc);
    torch::Tensor scores;  // (bc * M, K)
    if (rolled) {
      auto summed = shift_sum_any(sc.view({bc, T, M, N, N}), shc);  // (bc, M, N, N)
      scores = correlate(cb, summed.view({bc * M, D}), separable, fft).sub_(norms, 0.5 * static_cast<double>(T));
    } else {
      auto c = correlate(cb, sc.reshape({bc * T * M, D}), separable, fft).sub_(norms, 0.5);
      auto c5 = c.view({bc, T, M, S, S});
      scores = (gather ? shift_sum_gather(c5, shc) : shift_sum_any(c5, shc)).view({bc * M, K});
    }
    // NaN and Inf propagate into the scores and their sum; one reduction checks them all.
    if (!std::isfinite(scores.sum(torch::kFloat64).item<double>())) fail_non_finite(op, sc, b0);
    out.narrow(0, b0, bc).copy_(scores.argmax(1).view({bc, M}));
  }
  return out;
}

torch::Tensor trajectory_indices(const Codebook& cb, const torch::Tensor& base, const torch::Tensor& shifts) {
  return cb.shifted(base.unsqueeze(1), shifts.select(3, 0), shifts.select(3, 1));  // (B, T, M)
}

// ---------------------------------------------------------------------------- straight-through

namespace {

// Fused CPU kernels for the straight-through op: q = codes[index] with sum (s - q)^2 in the
// same pass, and the backward g + c (s - codes[index]) without reading q back. Rows are the
// B*T*M codes; the codebook (K x D) stays in cache.
// o = c (one quantized row of D), returning sum (x - c)^2 (eight partial sums, vectorised).
inline double copy_code(const float* c, const float* x, float* o, int64_t D) {
  float part[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t d = 0;
  for (; d + 8 <= D; d += 8)
    for (int l = 0; l < 8; ++l) {
      o[d + l] = c[d + l];
      const float diff = x[d + l] - c[d + l];
      part[l] += diff * diff;
    }
  for (; d < D; ++d) {
    o[d] = c[d];
    part[0] += (x[d] - c[d]) * (x[d] - c[d]);
  }
  double row = 0;
  for (float p : part) row += p;
  return row;
}

double gather_commit_cpu(const float* s, const float* codes, const int64_t* index, float* q, int64_t rows, int64_t D) {
  return at::parallel_reduce(
      0, rows, 64, 0.0,
      [&](int64_t b, int64_t e, double acc) {
        for (int64_t r = b; r < e; ++r) acc += copy_code(codes + index[r] * D, s + r * D, q + r * D, D);
        return acc;
      },
      std::plus<double>());
}

void straight_through_backward_cpu(const float* s, const float* codes, const int64_t* index, const float* g, float coef,
                                   float* out, int64_t rows, int64_t D) {
  at::parallel_for(0, rows, 64, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r) {
      const float* c = codes + index[r] * D;
      const float* x = s + r * D;
      float* o = out + r * D;
      if (g) {
        const float* gr = g + r * D;
        for (int64_t d = 0; d < D; ++d) o[d] = gr[d] + coef * (x[d] - c[d]);
      } else {
        for (int64_t d = 0; d < D; ++d) o[d] = coef * (x[d] - c[d]);
      }
    }
  });
}

bool fused_ok(const torch::Tensor& t) { return t.device().is_cpu() && t.scalar_type() == torch::kFloat32 && t.is_contiguous(); }

// The straight-through backward: gq + 2 gc (s - codes[flat]) / numel, for either op below.
torch::Tensor straight_through_grad(const torch::Tensor& s, const torch::Tensor& codes, const torch::Tensor& flat,
                                   const torch::Tensor& gq, const torch::Tensor& gc) {
  const double coef = gc.defined() ? 2.0 * gc.item<double>() / static_cast<double>(std::max<int64_t>(1, s.numel())) : 0.0;
  torch::Tensor gs;
  if (fused_ok(s) && fused_ok(codes) && (!gq.defined() || fused_ok(gq))) {
    gs = torch::empty_like(s);
    straight_through_backward_cpu(s.data_ptr<float>(), codes.data_ptr<float>(), flat.data_ptr<int64_t>(),
                                  gq.defined() ? gq.data_ptr<float>() : nullptr, static_cast<float>(coef),
                                  gs.data_ptr<float>(), flat.numel(), codes.size(1));
  } else {
    gs = (s - codes.index_select(0, flat).view(s.sizes())) * coef;
    if (gq.defined()) gs = gs + gq;
  }
  return gs;
}

struct StraightThrough : public torch::autograd::Function<StraightThrough> {
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx, torch::Tensor s,
                                                torch::Tensor codes, torch::Tensor index) {
    auto flat = index.reshape({-1}).contiguous();
    const int64_t D = codes.size(1), rows = flat.numel();
    torch::Tensor q, commit;
    if (fused_ok(s) && fused_ok(codes) && flat.scalar_type() == torch::kInt64) {
      q = torch::empty(s.sizes(), s.options());
      const double sum = gather_commit_cpu(s.data_ptr<float>(), codes.data_ptr<float>(), flat.data_ptr<int64_t>(),
                                           q.data_ptr<float>(), rows, D);
      commit = torch::tensor(rows ? sum / static_cast<double>(rows * D) : 0.0, s.options());
    } else {
      q = codes.index_select(0, flat).view(s.sizes());
      commit = (s - q).pow(2).mean();
    }
    ctx->save_for_backward({s, codes, flat});
    return {q, commit};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    auto saved = ctx->get_saved_variables();
    return {straight_through_grad(saved[0], saved[1], saved[2], grads[0], grads[1]), torch::Tensor(), torch::Tensor()};
  }
};

}  // namespace

std::vector<torch::Tensor> straight_through(const torch::Tensor& latents, const torch::Tensor& codes,
                                            const torch::Tensor& code_index) {
  GCQ_CHECK(!codes.requires_grad(), "gcq::straight_through", "codes must be fixed (no grad); learnable codes use autograd");
  auto out = StraightThrough::apply(latents, codes.to(latents.options()), code_index);
  return {out[0], out[1]};
}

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

// ---------------------------------------------------------------------------- usage, quantizer

CodeUsage code_usage(const torch::Tensor& indices, int64_t K) {
  CodeUsage u;
  u.counts = torch::bincount(indices.reshape({-1}).to(torch::kCPU, torch::kInt64), {}, K);
  const auto total = u.counts.sum().item<double>();
  u.used = u.counts.gt(0).sum().item<int64_t>();
  if (total > 0) {
    auto p = u.counts.to(torch::kFloat64) / total;
    u.perplexity = std::exp(-(p * (p + 1e-30).log()).sum().item<double>());
  }
  return u;
}

GcqQuantizer::GcqQuantizer(Codebook codebook, ActionMap map, QuantizerOptions options)
    : codebook_(std::move(codebook)), map_(std::move(map)), options_(std::move(options)) {
  map_.validate();
  const auto& names = matcher_names();
  GCQ_CHECK(options_.matcher == "auto" || std::find(names.begin(), names.end(), options_.matcher) != names.end(),
            "gcq::GcqQuantizer", "unknown quantizer.matcher '" << options_.matcher << "'");
}

QuantizerOutput GcqQuantizer::forward(const torch::Tensor& latents, const torch::Tensor& actions) const {
  const char* op = "gcq::GcqQuantizer::forward";
  GCQ_CHECK(latents.defined() && latents.dim() == 4, op,
            "latents must be (B, T, M, D), got " << (latents.defined() ? shape_str(latents.sizes()) : "undefined"));
  GCQ_CHECK(latents.size(2) == map_.num_modules(), op,
            "latents have M = " << latents.size(2) << " modules, the action map has " << map_.num_modules());
  GCQ_CHECK(actions.defined() && actions.dim() == 2 && actions.size(0) == latents.size(0) &&
                actions.size(1) == latents.size(1) - 1,
            op, "actions must be (B, T-1) = (" << latents.size(0) << ", " << latents.size(1) - 1 << "), got "
                                                << (actions.defined() ? shape_str(actions.sizes()) : "undefined"));
  return forward_shifts(latents, shifts(actions).to(latents.device()));
}

QuantizerOutput GcqQuantizer::forward_shifts(const torch::Tensor& latents, const torch::Tensor& shifts,
                                             int64_t context) const {
  QuantizerOutput out;
  const int64_t T = latents.dim() == 4 ? latents.size(1) : 0;
  GCQ_CHECK(context >= 0 && context <= T, "gcq::GcqQuantizer::forward_shifts",
            "context must be in [0, T] = [0, " << T << "] frames (0 = all), got " << context);
  if (match_straight_through_supported(codebook_, latents, shifts, options_.matcher))
    return match_straight_through(codebook_, latents, shifts, context);
  if (context > 0 && context < T) {
    out.indices = match(codebook_, latents.narrow(1, 0, context), shifts.narrow(1, 0, context), options_.matcher);
  } else {
    out.indices = match(codebook_, latents, shifts, options_.matcher);
  }
  out.codes = trajectory_indices(codebook_, out.indices, shifts);
  const auto& codes = codebook_.codes();
  if (codes.requires_grad()) {
    // Learnable codes (ablation): plain autograd so the codes receive gradients too.
    auto values = codes.to(latents.options()).index_select(0, out.codes.reshape({-1})).view(latents.sizes());
    out.quantized = latents + (values - latents).detach();
    out.commitment = (latents - values.detach()).pow(2).mean();
    out.codebook_loss = (latents.detach() - values).pow(2).mean();
  } else {
    auto st = straight_through(latents, codes, out.codes);
    out.quantized = st[0];
    out.commitment = st[1];
  }
  return out;
}

torch::Tensor fractional_shift(const torch::Tensor& x, const torch::Tensor& delta, int64_t n) {
  const char* op = "gcq::fractional_shift";
  GCQ_CHECK(n >= 1 && x.dim() >= 1 && x.size(-1) == n * n, op,
            "x must be (..., N*N) with N = " << n << ", got " << shape_str(x.sizes()));
  GCQ_CHECK(delta.dim() == x.dim() && delta.size(-1) == 2, op,
            "delta must be (..., 2) matching x " << shape_str(x.sizes()) << ", got " << shape_str(delta.sizes()));
  auto shape = x.sizes().vec();
  shape.back() = n;
  shape.push_back(n);
  auto spec = torch::fft::rfft2(x.view(shape));  // (..., N, N/2 + 1)
  auto opts = delta.options();
  auto f_theta = torch::fft::fftfreq(n, opts).view({n, 1});    // cycles per neuron
  auto f_phi = torch::fft::rfftfreq(n, opts).view({1, n / 2 + 1});
  auto d_theta = delta.select(-1, 0).unsqueeze(-1).unsqueeze(-1), d_phi = delta.select(-1, 1).unsqueeze(-1).unsqueeze(-1);
  auto angle = (f_theta * d_theta + f_phi * d_phi) * (-2.0 * M_PI);
  auto phase = torch::polar(torch::ones_like(angle), angle);
  auto shifted = torch::fft::irfft2(spec * phase, std::vector<int64_t>{n, n});
  return shifted.reshape(x.sizes());
}

QuantizerOutput GcqQuantizer::forward_scaled(const torch::Tensor& latents, const torch::Tensor& actions,
                                             const torch::Tensor& scale, int64_t context) const {
  const char* op = "gcq::GcqQuantizer::forward_scaled";
  GCQ_CHECK(codebook_.translation_invariant(), op, "a learnable action scale needs a translation-invariant (bump) codebook");
  GCQ_CHECK(latents.dim() == 4 && latents.size(3) == codebook_.dim() && latents.size(2) == map_.num_modules(), op,
            "latents must be (B, T, M = " << map_.num_modules() << ", D = " << codebook_.dim() << "), got "
                                         << shape_str(latents.sizes()));
  const int64_t B = latents.size(0), T = latents.size(1), M = latents.size(2), n = codebook_.n();
  GCQ_CHECK(actions.dim() == 2 && actions.size(0) == B && actions.size(1) == T - 1, op,
            "actions must be (B, T-1) = (" << B << ", " << T - 1 << "), got " << shape_str(actions.sizes()));
  GCQ_CHECK(scale.dim() == 1 && scale.size(0) == M, op, "scale must be (M,) = (" << M << ",), got " << shape_str(scale.sizes()));
  GCQ_CHECK(context >= 0 && context <= T, op, "context must be in [0, T] = [0, " << T << "], got " << context);
  GCQ_CHECK(torch::isfinite(latents).all().item<bool>(), op, "latents contain NaN or Inf");
  const int64_t L = context > 0 ? context : T;
  const double r = static_cast<double>(codebook_.side() / n);
  // Unreduced lattice shifts -> neurons, times the scale.
  auto lattice = map_.cumulative_shifts(actions, 0).to(latents.device(), latents.scalar_type());  // (B, T, M, 2)
  auto delta = lattice * (scale.to(latents.scalar_type()).view({1, 1, M, 1}) / r);
  QuantizerOutput out;
  {
    torch::NoGradGuard no_grad;
    auto back = fractional_shift(latents.narrow(1, 0, L).detach(), -delta.narrow(1, 0, L).detach(), n).sum(1);  // (B, M, D)
    const auto& codes = codebook_.codes();
    auto score = torch::matmul(back.flatten(0, 1), codes.detach().to(back.dtype()).t()) -
                 0.5 * static_cast<double>(L) * codebook_.norms().to(back.dtype()).unsqueeze(0);
    out.indices = std::get<1>(score.max(1)).view({B, M});
    auto nearest = torch::round(delta.detach() * r).to(torch::kInt64).remainder(codebook_.side());
    out.codes = trajectory_indices(codebook_, out.indices.cpu(), nearest.cpu()).to(latents.device());
  }
  auto base = codebook_.codes().to(latents.device(), latents.scalar_type()).index_select(0, out.indices.flatten());
  auto values = fractional_shift(base.view({B, 1, M, -1}).expand({B, T, M, base.size(1)}), delta, n);
  out.quantized = latents + (values - latents).detach();
  out.commitment = (latents - values.detach()).pow(2).mean();
  out.codebook_loss = (latents.detach() - values).pow(2).mean();
  return out;
}

}  // namespace gcq
