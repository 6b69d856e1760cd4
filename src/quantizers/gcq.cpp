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
#include "gcq_kernels.h"

namespace gcq {

// ---------------------------------------------------------------------------- shared with gcq_fused.cpp

namespace detail {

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


}  // namespace detail

using namespace detail;

namespace {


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
// B*T*M codes; the codebook (K x D) stays in cache (copy_code: gcq_kernels.h).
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

}  // namespace

namespace detail {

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

}  // namespace detail

namespace {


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
