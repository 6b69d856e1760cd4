// The per-frame tokenizer: encoder, quantizer, decoder.
#include "gcq/models/tokenizer.h"

#include "gcq/core/common.h"

namespace gcq {

TokenizerImpl::TokenizerImpl(const BackboneConfig& backbone, std::shared_ptr<Quantizer> quantizer)
    : quantizer_(std::move(quantizer)) {
  const char* op = "gcq::Tokenizer";
  GCQ_CHECK(quantizer_, op, "no quantizer");
  GCQ_CHECK(backbone.code_dim == quantizer_->dim(), op,
            "the backbone's codes have " << backbone.code_dim << " numbers, the quantizer's D = " << quantizer_->dim());
  encoder_ = register_module("encoder", make_encoder(backbone));
  decoder_ = register_module("decoder", make_decoder(backbone));
  register_module("quantizer", quantizer_);
}

Quantized TokenizerImpl::quantize_frames(const torch::Tensor& frames) {
  GCQ_CHECK(frames.dim() == 5, "gcq::Tokenizer", "frames must be (B, T, C, H, W), got " << shape_str(frames.sizes()));
  const int64_t B = frames.size(0), T = frames.size(1);
  auto z = encoder_->forward(frames.flatten(0, 1)).unsqueeze(1);  // (B T, 1, M, D): a clip of one frame each
  auto q = quantizer_->quantize(z, torch::zeros({B * T, 0}, torch::kInt64));
  q.quantized = q.quantized.view({B, T, z.size(2), z.size(3)});
  q.indices = q.indices.view({B, T, z.size(2)});
  return q;
}

TokenizerOutput TokenizerImpl::forward(const torch::Tensor& frames) {
  TokenizerOutput out;
  out.quant = quantize_frames(frames);
  const auto x = decoder_->forward(out.quant.quantized.flatten(0, 1));
  out.frames = x.view({frames.size(0), frames.size(1), x.size(1), x.size(2), x.size(3)});
  return out;
}

torch::Tensor TokenizerImpl::encode_indices(const torch::Tensor& frames) {
  torch::NoGradGuard no_grad;
  return quantize_frames(frames).indices;
}

torch::Tensor TokenizerImpl::decode_indices(const torch::Tensor& indices) {
  GCQ_CHECK(indices.dim() == 3, "gcq::Tokenizer", "codes must be (B, T, M), got " << shape_str(indices.sizes()));
  const auto x = decoder_->forward(quantizer_->decode(indices).flatten(0, 1));
  return x.view({indices.size(0), indices.size(1), x.size(1), x.size(2), x.size(3)});
}

torch::Tensor TokenizerImpl::loss(const TokenizerOutput& out, const torch::Tensor& frames, double beta,
                                  const torch::Tensor& weights) const {
  auto err = (out.frames - frames).pow(2);
  auto l = (weights.defined() ? weights * err : err).mean() + beta * out.quant.commitment;
  if (out.quant.codebook_loss.defined()) l = l + out.quant.codebook_loss;
  return l;
}

}  // namespace gcq
