// VQ-VAE's quantizer: nearest codes, straight-through output, EMA updates, k-means start and
// dead-code restarts.
#include "gcq/quantizers/vq.h"

#include "gcq/core/common.h"
#include "gcq/core/distributed.h"

namespace gcq {

namespace {

// Squared distances (N, K) of rows of a (N, D) to rows of b (K, D).
torch::Tensor squared_distances(const torch::Tensor& a, const torch::Tensor& b) {
  return a.pow(2).sum(1, true) - 2 * torch::matmul(a, b.t()) + b.pow(2).sum(1).unsqueeze(0);
}

torch::Tensor unit_rows(const torch::Tensor& x) { return torch::nn::functional::normalize(x, torch::nn::functional::NormalizeFuncOptions().dim(-1)); }

}  // namespace

torch::Tensor kmeans(const torch::Tensor& vectors, int64_t k, int64_t iterations) {
  GCQ_CHECK(vectors.dim() == 2 && vectors.size(0) >= 1 && k >= 1 && iterations >= 0, "gcq::kmeans",
            "expected vectors (N >= 1, D), k >= 1 and iterations >= 0, got " << shape_str(vectors.sizes()) << ", " << k);
  torch::NoGradGuard no_grad;
  const int64_t N = vectors.size(0);
  // k-means++ seeding: each next centre drawn with probability proportional to its squared
  // distance from the centres so far (Arthur and Vassilvitskii, 2007); with fewer distinct
  // vectors than centres, the rest repeat drawn vectors.
  std::vector<int64_t> start = {torch::randint(N, {1}, torch::kInt64).item<int64_t>()};
  auto nearest = squared_distances(vectors, vectors.index_select(0, torch::tensor(start).to(vectors.device()))).squeeze(1);
  while (static_cast<int64_t>(start.size()) < k) {
    const auto w = nearest.clamp_min(0).to(torch::kFloat64).cpu();
    const int64_t next = w.sum().item<double>() > 0 ? torch::multinomial(w, 1).item<int64_t>()
                                                    : torch::randint(N, {1}, torch::kInt64).item<int64_t>();
    start.push_back(next);
    nearest = torch::minimum(nearest, squared_distances(vectors, vectors.narrow(0, next, 1)).squeeze(1));
  }
  auto centres = vectors.index_select(0, torch::tensor(start).to(vectors.device())).clone();
  for (int64_t it = 0; it < iterations; ++it) {
    const auto assign = squared_distances(vectors, centres).argmin(1);
    auto sums = torch::zeros_like(centres).index_add_(0, assign, vectors);
    auto counts = torch::bincount(assign, {}, k).to(vectors.dtype());
    const auto filled = counts > 0;
    centres = torch::where(filled.unsqueeze(1), sums / counts.clamp_min(1).unsqueeze(1), centres);
  }
  return centres;
}

VectorQuantizer::VectorQuantizer(int64_t dim, const VqOptions& o) : dim_(dim), options_(o) {
  const char* op = "gcq::VectorQuantizer";
  GCQ_CHECK(dim >= 1 && o.codes >= 2, op, "expected D >= 1 and vq.codes >= 2, got D " << dim << ", K " << o.codes);
  GCQ_CHECK(o.decay >= 0 && o.decay < 1 && o.epsilon > 0, op, "vq.decay must be in [0, 1) and vq.epsilon > 0");
  auto init = torch::randn({o.codes, dim});
  if (o.cosine) init = unit_rows(init);
  embed_ = o.ema ? register_buffer("embed", init) : register_parameter("embed", init);
  // EMA state: a unit cluster per code, so an unused code stays where it is as both decay.
  cluster_size_ = register_buffer("cluster_size", torch::ones({o.codes}));
  embed_sum_ = register_buffer("embed_sum", init.clone());
  initialized_ = register_buffer("initialized", torch::full({}, o.kmeans_init ? 0 : 1, torch::kInt64));
  counts_ = register_buffer("window_counts", torch::zeros({o.codes}, torch::kInt64));
  steps_ = register_buffer("window_steps", torch::zeros({}, torch::kInt64));
  restarts_ = register_buffer("restarts", torch::zeros({}, torch::kInt64));
}

torch::Tensor VectorQuantizer::codebook() const { return options_.cosine ? unit_rows(embed_) : embed_; }

torch::Tensor VectorQuantizer::nearest(const torch::Tensor& vectors) const {
  torch::NoGradGuard no_grad;
  const auto v = options_.cosine ? unit_rows(vectors) : vectors;
  return squared_distances(v, codebook().detach()).argmin(1);
}

void VectorQuantizer::kmeans_start(const torch::Tensor& v) {
  const auto centres = kmeans(v, options_.codes, options_.kmeans_iters);
  embed_.copy_(options_.cosine ? unit_rows(centres) : centres);
  embed_sum_.copy_(embed_);
  cluster_size_.fill_(1);
  initialized_.fill_(1);
}

void VectorQuantizer::ema_update(const torch::Tensor& v, const torch::Tensor& index) {
  const int64_t K = options_.codes;
  const double d = options_.decay;
  const auto n = torch::bincount(index, {}, K).to(v.dtype());
  const auto sums = torch::zeros_like(embed_sum_).index_add_(0, index, v);
  if (dist::reduce_statistics()) dist::all_reduce_sum({n, sums});  // the whole batch's clusters
  cluster_size_.mul_(d).add_(n, 1 - d);
  embed_sum_.mul_(d).add_(sums, 1 - d);
  // Laplace smoothing keeps every cluster size above zero.
  const auto total = cluster_size_.sum();
  const auto smoothed = (cluster_size_ + options_.epsilon) / (total + K * options_.epsilon) * total;
  embed_.copy_(embed_sum_ / smoothed.unsqueeze(1));
}

void VectorQuantizer::restart_dead(const torch::Tensor& v) {
  const auto dead = (counts_ < options_.restart_below).nonzero().squeeze(1);
  const int64_t n = dead.size(0);
  if (n == 0) return;
  const auto from = v.index_select(0, torch::randint(v.size(0), {n}, torch::kInt64).to(v.device()));
  embed_.index_copy_(0, dead, from);
  embed_sum_.index_copy_(0, dead, from);
  cluster_size_.index_fill_(0, dead, 1.0);
  restarts_.add_(n);
}

Quantized VectorQuantizer::quantize(const torch::Tensor& latents, const torch::Tensor&) {
  const char* op = "gcq::VectorQuantizer";
  GCQ_CHECK(latents.dim() == 4 && latents.size(3) == dim_, op,
            "expected latents (B, T, M, " << dim_ << "), got " << shape_str(latents.sizes()));
  GCQ_CHECK(latents.numel() == 0 || torch::isfinite(latents).all().item<bool>(), op, "the latents hold NaN or Inf");
  auto flat = latents.reshape({-1, dim_});
  // Data-parallel, the codebook's state follows the whole batch (every rank's latents), so N
  // ranks of batch b update it as one process of batch N b does.
  const bool whole = dist::reduce_statistics();
  const auto whole_batch = [whole](const torch::Tensor& t) { return whole ? dist::all_gather_rows(t) : t; };
  if (is_training() && initialized_.item<int64_t>() == 0) {
    torch::NoGradGuard no_grad;
    kmeans_start(whole_batch(flat.detach()));
  }
  const auto v = options_.cosine ? unit_rows(flat) : flat;
  const auto index = nearest(flat.detach());
  const auto q = codebook().index_select(0, index);
  Quantized out;
  out.commitment = (v - q.detach()).pow(2).mean();
  if (!options_.ema) out.codebook_loss = (v.detach() - q).pow(2).mean();
  out.quantized = (v + (q - v).detach()).view(latents.sizes());
  out.indices = index.view({latents.size(0), latents.size(1), latents.size(2)});
  if (is_training()) {
    torch::NoGradGuard no_grad;
    auto used = torch::bincount(index, {}, options_.codes);
    if (whole) {
      auto exact = used.to(torch::kFloat64);
      dist::all_reduce_sum({exact});
      used = exact.to(torch::kInt64);
    }
    counts_.add_(used);
    if (options_.ema) ema_update(v.detach(), index);
    steps_.add_(1);
    if (options_.restart_every > 0 && steps_.item<int64_t>() % options_.restart_every == 0) {
      restart_dead(whole_batch(v.detach()));
      counts_.zero_();
    }
  }
  return out;
}

torch::Tensor VectorQuantizer::decode(const torch::Tensor& indices) {
  GCQ_CHECK(indices.scalar_type() == torch::kInt64 &&
                (indices.numel() == 0 || (indices.min().item<int64_t>() >= 0 && indices.max().item<int64_t>() < options_.codes)),
            "gcq::VectorQuantizer::decode", "indices must be int64 in [0, " << options_.codes << ")");
  auto sizes = indices.sizes().vec();
  sizes.push_back(dim_);
  return codebook().index_select(0, indices.flatten()).view(sizes);
}

}  // namespace gcq
