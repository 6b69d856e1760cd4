// What the feature networks share (features.cpp, gcqnet.cpp, inception.cpp): the image checks,
// batching and resizing in front of a network, and the FeatureExtractor around one.
#pragma once

#include <functional>
#include <string>

#include "gcq/eval/features.h"

namespace gcq::detail {

// images (N, 3 or 1, H, W) floating point in [0, 1] -> float; errors name `who`.
torch::Tensor check_images(const torch::Tensor& images, const std::string& who);
// Runs f on slices of `batch` images; f gets (B, 3, H, W) float (gray repeated) and returns (B, dim).
torch::Tensor run_batched(const torch::Tensor& x, int64_t batch, int64_t dim,
                          const std::function<torch::Tensor(const torch::Tensor&)>& f);
torch::Tensor resize_bilinear(const torch::Tensor& x, int64_t side, bool antialias);
// A string as a uint8 tensor (an archive entry) and back.
torch::Tensor string_tensor(const std::string& s);
std::string tensor_string(const torch::Tensor& t);

// A feature network behind the FeatureExtractor interface: images resized to the side the
// network expects, scaled to [-1, 1], net->features() in batches, eval mode, no gradients.
struct ExtractorSpec {
  const char* name;
  const char* label;
  int64_t dim, side, batch;
  bool antialias;
};

template <class Net>
class NetExtractor : public FeatureExtractor {
 public:
  NetExtractor(Net net, ExtractorSpec spec) : net_(std::move(net)), spec_(spec) {}
  std::string name() const override { return spec_.name; }
  std::string fd_label() const override { return spec_.label; }
  int64_t dim() const override { return spec_.dim; }
  torch::Tensor features(const torch::Tensor& images) override {
    auto x = check_images(images, name());
    torch::NoGradGuard no_grad;
    net_->eval();
    return run_batched(x, spec_.batch, dim(), [&](const torch::Tensor& b) {
      return net_->features(resize_bilinear(b, spec_.side, spec_.antialias) * 2 - 1);
    });
  }
  torch::nn::Module& module() override { return *net_; }

 private:
  Net net_;
  ExtractorSpec spec_;
};

}  // namespace gcq::detail
