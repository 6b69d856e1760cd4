// Frame encoders and decoders (method §5): an encoder maps frames (N, C, H, W) in [0, 1] to
// M codes of D neurons (N, M, D); a decoder maps (N, M, D) back to frames. They work frame
// by frame (world models fold time into N). Three backbones, chosen by name: "vit" (the
// default, best in the paper), "resnet" (ResNet + fully connected layer) and "hybrid"
// (ResNet stem + ViT). Every code sees the whole image (an action can change all of it).
// Transformer backbones with M >= P codes (P patches) are patch-aligned: the first P codes
// are the patch tokens' own, the others are spatial codes read out of (and written back to)
// per-patch maps; with M < P all codes are learned queries.
// Frames may be non-square (H x W, each divisible by the patch or 2^stages).
// Left out: per-code-group factorisation, dropout.
#pragma once
#include <torch/torch.h>

#include <string>
#include <vector>

namespace gcq {

// Sizes of a backbone. One struct for all three; each backbone reads what it needs.
struct BackboneConfig {
  std::string name = "vit";  // one of backbone_names()
  int64_t image = 32;        // frame height H, pixels
  int64_t image_width = 0;   // frame width W, pixels; 0: W = H
  int64_t frame_height() const { return image; }
  int64_t frame_width() const { return image_width > 0 ? image_width : image; }
  int64_t channels = 3;      // C
  int64_t codes = 16;        // M codes per frame
  int64_t code_dim = 64;     // D neurons per code
  // Transformer ("vit", "hybrid"). The defaults are sized for CPU training: the cost is
  // about parameters x tokens, and patch 8 with a 2x MLP is 3.5x cheaper than patch 4 with
  // a 4x MLP (1.1 M parameters for encoder + decoder at 32 x 32, M = 16, D = 64).
  int64_t width = 128;       // token width
  int64_t depth = 4;         // transformer blocks, in the encoder and again in the decoder
  int64_t heads = 4;         // attention heads; width % heads == 0
  int64_t patch = 8;         // vit: patch side; hybrid: the conv stem's downsampling (a power of 2)
  int64_t mlp_ratio = 2;     // MLP hidden width = mlp_ratio * width
  // How the spatial codes (transformer backbones with M > P) are read out and written in.
  // "learned": a per-patch score taken through a learned P x D matrix, and back through a
  // learned D x P one. "heat": the per-patch score made a softmax over the patches first (a
  // heat map), then taken through the learned P x D matrix, so each code is a mixture of one
  // learned vector per patch; written back as "learned". "placed": translation-equivariant
  // by construction, for top-down views
  // where a move translates what moves by one patch: the read-out is a softmax heat map over
  // the patches placed on the torus through a fixed placement (the code is sum_p h_p e_site(p),
  // a bump when the heat is one patch), and the write-in gives each patch token the code's
  // values at its site and the 8 sites around it (the drawing is local: a bump at a site never
  // seen in context still draws there). The placement comes from place_spatial_codes.
  // "global": each spatial code is read from a learned query token that attends with the
  // patch tokens, and written back as one more token that the patch tokens attend to, for
  // what no place in the image shows (a view's pose, an object's colour or size).
  std::string spatial = "learned";
  // The patch grid's phase: frames are rolled by `shift` pixels (down and right, wrapping)
  // before the encoder and decoded frames rolled back, so a dataset drawn on a grid of its
  // own (the maze's cells are 4 pixels apart from pixel 1) can have each cell in one patch.
  int64_t shift = 0;
  // Convolutions ("resnet", "hybrid").
  int64_t base_channels = 32;  // channels of the first stage; stage s has base * 2^s
  int64_t stages = 3;          // resnet: stride-2 stages (feature map H / 2^stages x W / 2^stages)
  int64_t res_blocks = 1;      // residual blocks per stage (the first one resamples)
};

// Registered backbones, the default first: {"vit", "resnet", "hybrid"}.
const std::vector<std::string>& backbone_names();
// Throws gcq::Error naming the offending option ("[gcq::backbone] patch = 5 must divide the frame's height 32").
void check_backbone_config(const BackboneConfig& config);

// Base of every encoder. forward validates the input and calls the backbone's encode.
class EncoderImpl : public torch::nn::Module {
 public:
  explicit EncoderImpl(BackboneConfig config) : config_(std::move(config)) {}
  // x (N, C, H, W) float in [0, 1] -> (N, M, D) unconstrained latents.
  torch::Tensor forward(const torch::Tensor& x);
  const BackboneConfig& config() const { return config_; }
  // Backbones with spatial codes (vit and hybrid with M > P patches: codes P.. are read out
  // of a per-patch map) return P; others 0.
  virtual int64_t spatial_patches() const { return 0; }
  // Starts the spatial codes' read-out as placement (P, D), the code each patch maps to
  // (a no-op for backbones without spatial codes); with spatial = "placed" it fixes it.
  virtual void place_spatial_codes(const torch::Tensor& placement) {}

 protected:
  virtual torch::Tensor encode(const torch::Tensor& x) = 0;

 private:
  BackboneConfig config_;
};
TORCH_MODULE(Encoder);

// Base of every decoder. The backbone produces logits; forward passes them through a
// sigmoid, so frames are in [0, 1]. logits() is there for losses that want them (BCE).
class DecoderImpl : public torch::nn::Module {
 public:
  explicit DecoderImpl(BackboneConfig config) : config_(std::move(config)) {}
  // z (N, M, D) -> (N, C, H, W) in [0, 1].
  torch::Tensor forward(const torch::Tensor& z);
  // z (N, M, D) -> (N, C, H, W) pre-sigmoid.
  torch::Tensor logits(const torch::Tensor& z);
  const BackboneConfig& config() const { return config_; }
  // The decoder's mirror of EncoderImpl::place_spatial_codes: the spatial codes' write-in
  // starts as the transpose of placement (P, D); with spatial = "placed", each patch reads the
  // code at the neuron where placement[p] peaks and its 8 neighbours.
  virtual void place_spatial_codes(const torch::Tensor& placement) {}

 protected:
  virtual torch::Tensor decode_logits(const torch::Tensor& z) = 0;

 private:
  BackboneConfig config_;
};
TORCH_MODULE(Decoder);

// Builds the backbone config.name names (after check_backbone_config).
Encoder make_encoder(const BackboneConfig& config);
Decoder make_decoder(const BackboneConfig& config);

// Number of scalars in the module's parameters, its submodules' included.
int64_t parameter_count(const torch::nn::Module& module);

// torch::nn::GroupNorm that raises bfloat16 or half input to float32 (float32 and float64 pass
// as they are): under bf16 autocast (train.precision bf16) convolutions return bfloat16, which
// LibTorch 1.13's group norm refuses beside float32 parameters, and the statistics are better
// in float32 anyway. Same parameters and names as torch::nn::GroupNorm.
struct GroupNorm32Impl : torch::nn::GroupNormImpl {
  using torch::nn::GroupNormImpl::GroupNormImpl;
  torch::Tensor forward(const torch::Tensor& x) {
    const bool reduced = x.scalar_type() == torch::kBFloat16 || x.scalar_type() == torch::kHalf;
    return torch::nn::GroupNormImpl::forward(reduced ? x.to(torch::kFloat32) : x);
  }
};
TORCH_MODULE(GroupNorm32);

}  // namespace gcq
