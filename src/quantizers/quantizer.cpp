// The quantizer interface's registry, GCQ behind the interface, and code usage.
#include "gcq/quantizers/quantizer.h"

#include <cmath>

#include "gcq/core/common.h"
#include "gcq/quantizers/fsq.h"
#include "gcq/quantizers/gcq.h"
#include "gcq/quantizers/vq.h"

namespace gcq {

double Quantizer::bits_per_clip(int64_t frames, int64_t modules) const {
  return static_cast<double>(frames * modules) * std::log2(static_cast<double>(codebook_size()));
}

namespace {

// GCQ behind the interface: one base code per module, moved along its trajectory by the
// actions (method §4); the per-frame indices are the trajectory's codes.
class GcqSequenceQuantizer : public Quantizer {
 public:
  explicit GcqSequenceQuantizer(GcqQuantizer q) : q_(std::move(q)) {}
  std::string name() const override { return "gcq"; }
  Quantized quantize(const torch::Tensor& latents, const torch::Tensor& actions) override {
    GCQ_CHECK(latents.dim() == 4 && actions.defined() && actions.dim() == 2 && actions.size(0) == latents.size(0) &&
                  actions.size(1) == latents.size(1) - 1,
              "gcq::GcqSequenceQuantizer", "GCQ needs latents (B, T, M, D) and their actions (B, T-1), got "
                                               << shape_str(latents.sizes()) << " and "
                                               << (actions.defined() ? shape_str(actions.sizes()) : "none"));
    const auto out = q_.forward(latents, actions);
    return {out.quantized, out.codes, out.commitment, out.codebook_loss};
  }
  torch::Tensor decode(const torch::Tensor& indices) override {
    const int64_t K = codebook_size();
    GCQ_CHECK(indices.scalar_type() == torch::kInt64 &&
                  (indices.numel() == 0 || (indices.min().item<int64_t>() >= 0 && indices.max().item<int64_t>() < K)),
              "gcq::GcqSequenceQuantizer::decode", "indices must be int64 in [0, " << K << ")");
    auto sizes = indices.sizes().vec();
    sizes.push_back(dim());
    return q_.codebook().codes().index_select(0, indices.flatten()).view(sizes);
  }
  int64_t codebook_size() const override { return q_.codebook().size(); }
  int64_t dim() const override { return q_.codebook().dim(); }
  double bits_per_clip(int64_t, int64_t modules) const override {
    return static_cast<double>(modules) * std::log2(static_cast<double>(codebook_size()));
  }

 private:
  GcqQuantizer q_;
};

std::shared_ptr<Quantizer> make_gcq(const RunConfig& rc, int64_t dim, int64_t modules, const ActionMap* actions) {
  GCQ_CHECK(actions, "quantizer gcq", "GCQ needs the action map that moves its modules");
  Codebook cb(rc.codebook);
  const ActionMap& map = *actions;
  GCQ_CHECK(dim == cb.dim() && modules == map.num_modules(), "quantizer gcq",
            "the codebook has D = cann.n^2 = " << cb.dim() << " and the action map " << map.num_modules()
                                               << " modules (model.static_modules + model.moving_modules); asked for D = "
                                               << dim << " and " << modules << " modules");
  return std::make_shared<GcqSequenceQuantizer>(GcqQuantizer(std::move(cb), map, rc.quantizer));
}

std::shared_ptr<Quantizer> make_vq(const RunConfig& rc, int64_t dim, int64_t, const ActionMap*) {
  return std::make_shared<VectorQuantizer>(dim, rc.vq);
}

std::shared_ptr<Quantizer> make_fsq(const RunConfig& rc, int64_t dim, int64_t, const ActionMap*) {
  return std::make_shared<FiniteScalarQuantizer>(dim, rc.fsq);
}

}  // namespace

const std::vector<QuantizerInfo>& quantizer_registry() {
  static const std::vector<QuantizerInfo> r = {
      {"gcq", "GCQ: action-shifted trajectories of fixed CANN bump codes, one base code per module and clip (method §4)",
       make_gcq},
      {"vq", "VQ-VAE: a learned codebook per vector (EMA, k-means start, dead-code restarts, cosine; vq.*)", make_vq},
      {"fsq", "FSQ: bounded per-dimension rounding to fsq.levels, no codebook loss", make_fsq},
  };
  return r;
}

std::vector<std::string> quantizer_names() { return entry_names(quantizer_registry()); }

std::shared_ptr<Quantizer> make_quantizer(const std::string& name, const RunConfig& config, int64_t dim, int64_t modules,
                                          const ActionMap* actions) {
  return entry_or_fail(quantizer_registry(), name, "gcq::make_quantizer", "the quantizer").make(config, dim, modules, actions);
}

UsageStats usage_stats(const torch::Tensor& counts) {
  UsageStats s;
  const auto c = counts.to(torch::kFloat64);
  const double total = c.sum().item<double>();
  s.used = (c > 0).sum().item<int64_t>();
  s.dead = c.numel() - s.used;
  if (total > 0) {
    const auto p = c / total;
    s.perplexity = std::exp(-(p * torch::log(p.clamp_min(1e-300))).sum().item<double>());
  }
  return s;
}

}  // namespace gcq
