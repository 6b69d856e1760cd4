// The GCQ quantizer (method §4, Eqs. 7-10): match a latent sequence against every base
// code's action-shifted trajectory in one step, then emit the trajectory's codes with the
// straight-through estimator and the commitment loss.
//
// How the fast paths avoid materialising the K shifted trajectories (the authors' snippet
// does, B*G*K*T*D floats): argmin_i sum_t |s_t - e_{i+D_t}|^2 = argmax_i sum_t c_t(i + D_t)
// with c_t(j) = <s_t, e_j> - |e_j|^2 / 2. One correlation of each frame with all K codes
// ("dense": a (B T M, D) x (D, K) product; "separable": two 1-D Gaussian passes, since the
// bump factorises along theta and phi), then a shift-and-add of the T correlation maps.
// For fixed codes whose shifts are whole neurons, the shift moves to the latents instead
// ("rolled-*": sum_t s_t(x + D_t) is correlated once, T times less work).
// Left out: the FFT path for large tori (the separable path is already O(D N) per frame).
#pragma once
#include <torch/torch.h>

#include <string>
#include <vector>

#include "gcq/cann/codebook.h"

namespace gcq {

// Matching implementations: one computation (Eq. 8), seven ways to run it, all tested against
// the plain loop. "gather" uses only tensor ops (any device); the others run the
// shift-and-add as a CPU kernel. "auto" picks the fastest one valid for the input. Adding
// one: a line in this table (gcq.cpp) and its branch in match(); the conformance test
// (Match.EveryMatcherEqualsReference) covers it.
struct MatcherInfo {
  std::string name;
  std::string help;
  bool rolled;     // sums the shifted latents once, then correlates: fixed translation-invariant codes, whole-neuron shifts
  bool separable;  // correlates along each axis in turn: factorising (bump) codes
  bool gather;     // tensor ops only
  bool fft;        // correlates by FFT (circular cross-correlation on the torus): fixed translation-invariant codes
};
const std::vector<MatcherInfo>& matcher_registry();
const std::vector<std::string>& matcher_names();
// Whether `name` can match with this codebook and these shifts (rolled-* need fixed codes and
// whole-neuron shifts; *separable need factorising codes; *fft need fixed codes).
bool matcher_supports(const std::string& name, const Codebook& codebook, const torch::Tensor& shifts);
std::string auto_matcher(const Codebook& codebook, const torch::Tensor& shifts);

// Eq. 8. latents (B, T, M, D), shifts (B, T, M, 2) int64 in lattice steps -> base indices (B, M)
// int64. Ties go to the lowest index. NaN or Inf latents are an error.
torch::Tensor match(const Codebook& codebook, const torch::Tensor& latents, const torch::Tensor& shifts,
                    const std::string& matcher = "auto");

// Each frame matched on its own (no shifts): latents (B, T, M, D) -> codes (B, T, M).
torch::Tensor match_frames(const Codebook& codebook, const torch::Tensor& latents, const std::string& matcher = "auto");

// Eq. 9's code indices: base (B, M), shifts (B, T, M, 2) -> (B, T, M) index of e_{k + D_t}.
torch::Tensor trajectory_indices(const Codebook& codebook, const torch::Tensor& base, const torch::Tensor& shifts);

// out[..., i, j] = sum_t x[:, t, :, (i + sh_t0) % S, (j + sh_t1) % S]: x (B, T, M, S, S),
// sh (B, T, M, 2) -> (B, M, S, S). Exposed for tests and benchmarks.
torch::Tensor shift_sum(const torch::Tensor& x, const torch::Tensor& shifts);         // CPU kernel
torch::Tensor shift_sum_gather(const torch::Tensor& x, const torch::Tensor& shifts);  // tensor ops

// Actions the data does not name (src/quantizers/gcq_infer.cpp, docs/unknown_actions.md).
// inference_scores: c_t,m(k) = <s_t,m - centre mean_t s_m, e_k> - (1 - centre) |e_k|^2 / 2 of latents
// (B, T, M, D) -> (B, T, M, K) float32 on the CPU: Eq. 8's matching scores at centre 0, those of
// the latents centred over the clip at centre 1 (gcq_infer.cpp says why both).
torch::Tensor inference_scores(const Codebook& codebook, const torch::Tensor& latents, double centre = 0);
// Given each clip's base codes (B, M), the actions (B, T-1) of `map` whose cumulative shifts
// maximise sum_t sum_m c_t,m(base_m + D_t) over the moving modules: Viterbi over the groups'
// displacements, exact while at most `beam` displacements are reachable at a step (else the
// best `beam` are kept). Ties go to the state reached first (lower action ids first).
torch::Tensor best_actions(const Codebook& codebook, const ActionMap& map, const torch::Tensor& scores,
                           const torch::Tensor& base, int64_t beam = 256);
// The actions (B, T-1) that best explain latents (B, T, M, D), on their inference_scores: base
// codes from frame 0 alone, then `rounds` times the best actions given the codes
// (best_actions), with the best codes given the actions between rounds. No gradient.
torch::Tensor infer_actions(const Codebook& codebook, const ActionMap& map, const torch::Tensor& latents,
                            double centre = 0, int64_t rounds = 2, int64_t beam = 256);

struct CodeUsage {
  torch::Tensor counts;    // (K,) int64 base-index counts
  int64_t used = 0;        // codes chosen at least once
  double perplexity = 0;   // exp(entropy of the usage distribution)
};
CodeUsage code_usage(const torch::Tensor& indices, int64_t K);

struct QuantizerOutput {
  torch::Tensor quantized;   // (B, T, M, D): values of e_{k+D_t}, gradient of the identity to s
  torch::Tensor indices;     // (B, M) base indices k_j
  torch::Tensor codes;       // (B, T, M) per-frame code indices
  torch::Tensor commitment;  // scalar: mean over elements of (s - sg[s_hat])^2 (Eq. 10 without beta)
  // Ablations only (learnable codes, learnable action scale): mean of (sg[s] - s_hat)^2, the
  // term gamma weighs in Eq. 12; it is what moves the codes and the scale. Undefined for
  // fixed codes, where nothing in s_hat can learn.
  torch::Tensor codebook_loss;
};

struct QuantizerOptions {
  std::string matcher = "auto";

  // matchers: "auto" and the registered matchers' names, passed in by the schema.
  template <class V>
  void visit(V& v, const std::vector<std::string>& matchers = {"auto"}) {  // the quantizer.* options
    v(matcher, "matcher", "matching implementation: " + join_names(matchers), one_of(matchers));
  }
};

class GcqQuantizer {
 public:
  GcqQuantizer(Codebook codebook, ActionMap map, QuantizerOptions options = {});

  // latents (B, T, M, D), actions (B, T-1) dataset ids.
  QuantizerOutput forward(const torch::Tensor& latents, const torch::Tensor& actions) const;
  // Same with shifts (B, T, M, 2) already computed. With context > 0, only the first
  // `context` frames are matched and the bumps are shifted on for the rest (prediction, and
  // prefix-matching training); the output still covers all T frames.
  QuantizerOutput forward_shifts(const torch::Tensor& latents, const torch::Tensor& shifts, int64_t context = 0) const;
  // The learnable-action-scale ablation: module m's bump moves by scale[m] moves per action
  // instead of exactly one, a fractional translation (fractional_shift). Matching uses
  // sum_t <s_t, shift(e_k, d_t)> = <sum_t shift(s_t, -d_t), e_k>: the latents are shifted back
  // and correlated once with the K codes (the rolled-dense idea with fractional shifts).
  // scale (M,) may require grad: it learns through codebook_loss. `codes` in the output are
  // the nearest lattice codes (for usage statistics). Needs a translation-invariant codebook.
  QuantizerOutput forward_scaled(const torch::Tensor& latents, const torch::Tensor& actions, const torch::Tensor& scale,
                                 int64_t context = 0) const;

  const Codebook& codebook() const { return codebook_; }
  const ActionMap& action_map() const { return map_; }
  const QuantizerOptions& options() const { return options_; }
  torch::Tensor shifts(const torch::Tensor& actions) const { return map_.cumulative_shifts(actions, codebook_.side()); }

 private:
  Codebook codebook_;
  ActionMap map_;
  QuantizerOptions options_;
};

// Translates codes on the N x N torus by a fractional number of neurons with a Fourier phase
// shift: x (..., N*N), delta (..., 2) (theta, phi) in neurons -> (..., N*N), out(i, j) =
// x(i - d_theta, j - d_phi) band-limited. Whole-neuron shifts equal a roll (to round-off).
// Differentiable in x and delta.
torch::Tensor fractional_shift(const torch::Tensor& x, const torch::Tensor& delta, int64_t n);

// The straight-through output and commitment loss for given codes, as one fused autograd op:
// returns {s_hat, mean((s - s_hat)^2)}; backward passes grad_q + 2 g_c (s - s_hat) / numel to s.
// `codes` (K, D) must not require grad (learnable codes take the plain autograd route).
std::vector<torch::Tensor> straight_through(const torch::Tensor& latents, const torch::Tensor& codes,
                                            const torch::Tensor& code_index);

// match() with the rolled-dense matcher and straight_through() on its trajectory codes in one
// pass over the latents (equal results; the gather reads the latents while the matching has
// them in cache): what GcqQuantizer::forward_shifts runs whenever `matcher` resolves to
// rolled-dense for float32 CPU latents and fixed codes (match_straight_through_supported).
// context as in forward_shifts. The output's codebook_loss is undefined.
bool match_straight_through_supported(const Codebook& codebook, const torch::Tensor& latents,
                                      const torch::Tensor& shifts, const std::string& matcher);
// Its frame sums (torus sides up to 16) and best-code search run on AVX-512 where
// gcq/core/simd.h says so, and there, with codes that factorise (the fixed ones), the scores
// come from the factors (two small products, 8x fewer operations at N = 16): the same codes
// as the portable path but for scores equal within rounding.
QuantizerOutput match_straight_through(const Codebook& codebook, const torch::Tensor& latents,
                                       const torch::Tensor& shifts, int64_t context = 0);


}  // namespace gcq
