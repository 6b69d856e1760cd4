// FusedAdam::step: per parameter p with gradient g, step t, m and v its moments:
//   m = beta1 m + (1 - beta1) g;  v = beta2 v + (1 - beta2) g^2;
//   p -= lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps),
// in the order torch::optim::Adam rounds it, one pass over (p, g, m, v), split over threads.
#include "gcq/train/adam.h"

#include <ATen/Parallel.h>

#include <cmath>

#ifdef __SSE2__
#include <emmintrin.h>
#endif

namespace gcq {

namespace {

// The optimizer state's key for a parameter: LibTorch 1.x keys it by the printed address of
// the tensor's implementation, 2.x by the address itself.
template <class Map>
typename Map::key_type state_key(const Map&, const torch::Tensor& p) {
  using Key = typename Map::key_type;
  if constexpr (std::is_same_v<Key, std::string>) {
    std::ostringstream os;
    os << p.unsafeGetTensorImpl();
    return os.str();
  } else {
    return static_cast<Key>(p.unsafeGetTensorImpl());
  }
}

// The constants as torch::optim::Adam rounds them: each from double to float once.
struct AdamConstants {
  float beta1, one_minus_beta1, beta2, one_minus_beta2, step_size, sqrt_bc2, eps;
};

void adam_update(float* p, const float* g, float* m, float* v, int64_t n, const AdamConstants& k) {
  at::parallel_for(0, n, 1 << 14, [&](int64_t b, int64_t e) {
    int64_t i = b;
#ifdef __SSE2__
    const __m128 b1 = _mm_set1_ps(k.beta1), c1 = _mm_set1_ps(k.one_minus_beta1), b2 = _mm_set1_ps(k.beta2),
                 c2 = _mm_set1_ps(k.one_minus_beta2), s = _mm_set1_ps(k.step_size), r2 = _mm_set1_ps(k.sqrt_bc2),
                 ep = _mm_set1_ps(k.eps);
    for (; i + 4 <= e; i += 4) {
      const __m128 gi = _mm_loadu_ps(g + i);
      const __m128 mi = _mm_add_ps(_mm_mul_ps(_mm_loadu_ps(m + i), b1), _mm_mul_ps(gi, c1));
      const __m128 vi = _mm_add_ps(_mm_mul_ps(_mm_loadu_ps(v + i), b2), _mm_mul_ps(_mm_mul_ps(gi, gi), c2));
      _mm_storeu_ps(m + i, mi);
      _mm_storeu_ps(v + i, vi);
      const __m128 denom = _mm_add_ps(_mm_div_ps(_mm_sqrt_ps(vi), r2), ep);
      _mm_storeu_ps(p + i, _mm_sub_ps(_mm_loadu_ps(p + i), _mm_mul_ps(s, _mm_div_ps(mi, denom))));
    }
#endif
    for (; i < e; ++i) {
      const float mi = m[i] * k.beta1 + g[i] * k.one_minus_beta1;
      const float vi = v[i] * k.beta2 + g[i] * g[i] * k.one_minus_beta2;
      m[i] = mi;
      v[i] = vi;
      p[i] -= k.step_size * (mi / (std::sqrt(vi) / k.sqrt_bc2 + k.eps));
    }
  });
}

bool fusable(const torch::Tensor& p, const torch::Tensor& g) {
  return p.device().is_cpu() && p.scalar_type() == torch::kFloat32 && p.is_contiguous() && !g.is_sparse() &&
         g.scalar_type() == torch::kFloat32 && g.is_contiguous();
}

}  // namespace

torch::Tensor FusedAdam::step(LossClosure closure) {
  for (auto& group : param_groups_) {
    auto& options = static_cast<torch::optim::AdamOptions&>(group.options());
    bool all = options.weight_decay() == 0 && !options.amsgrad();
    for (auto& p : group.params())
      if (p.grad().defined() && !fusable(p, p.grad())) all = false;
    if (!all) return torch::optim::Adam::step(closure);  // the general step (it runs the closure)
  }
  torch::NoGradGuard no_grad;
  torch::Tensor loss = {};
  if (closure != nullptr) {
    at::AutoGradMode enable_grad(true);
    loss = closure();
  }
  for (auto& group : param_groups_) {
    auto& options = static_cast<torch::optim::AdamOptions&>(group.options());
    const double beta1 = std::get<0>(options.betas()), beta2 = std::get<1>(options.betas());
    for (auto& p : group.params()) {
      if (!p.grad().defined()) continue;
      const auto key = state_key(state_, p);
      auto it = state_.find(key);
      if (it == state_.end()) {
        auto state = std::make_unique<torch::optim::AdamParamState>();
        state->step(0);
        state->exp_avg(torch::zeros_like(p, torch::MemoryFormat::Preserve));
        state->exp_avg_sq(torch::zeros_like(p, torch::MemoryFormat::Preserve));
        it = state_.emplace(key, std::move(state)).first;
      }
      auto& state = static_cast<torch::optim::AdamParamState&>(*it->second);
      state.step(state.step() + 1);
      auto& m = state.exp_avg();
      auto& v = state.exp_avg_sq();
      if (!m.is_contiguous() || !v.is_contiguous() || m.scalar_type() != torch::kFloat32 ||
          v.scalar_type() != torch::kFloat32) {  // a loaded state of another layout: make it this one's
        m = m.to(torch::kFloat32).contiguous();
        v = v.to(torch::kFloat32).contiguous();
      }
      const double bc1 = 1 - std::pow(beta1, double(state.step())), bc2 = 1 - std::pow(beta2, double(state.step()));
      const AdamConstants k{float(beta1), float(1 - beta1), float(beta2), float(1 - beta2),
                            float(options.lr() / bc1), float(std::sqrt(bc2)), float(options.eps())};
      adam_update(p.data_ptr<float>(), p.grad().data_ptr<float>(), m.data_ptr<float>(), v.data_ptr<float>(), p.numel(), k);
    }
  }
  return loss;
}

}  // namespace gcq
