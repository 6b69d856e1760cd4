// The three backbones behind Encoder/Decoder and their registry. Shared pieces: a pre-LN
// transformer, the code read-out (patch tokens [+ code queries] -> M codes) and write-in
// (M codes [+ patch queries] -> patch tokens), and pre-activation residual blocks with
// GroupNorm (batches mix frames of one clip, which BatchNorm would couple).
#include "gcq/nets/backbones.h"

#include <cmath>
#include <functional>
#include <numeric>

#include "gcq/core/common.h"
#include "gcq/core/config.h"
#include "gcq/nets/attention.h"
#include "gcq/nets/linear.h"

namespace gcq {

namespace {

bool is_power_of_two(int64_t v) { return v > 0 && (v & (v - 1)) == 0; }

int64_t log2_int(int64_t v) {
  int64_t s = 0;
  while ((int64_t(1) << s) < v) ++s;
  return s;
}

// Channels after conv stage s: base * 2^s.
std::vector<int64_t> stage_channels(const BackboneConfig& c, int64_t stages) {
  std::vector<int64_t> ch;
  for (int64_t s = 0; s < stages; ++s) ch.push_back(c.base_channels << s);
  return ch;
}

torch::Tensor normal(torch::IntArrayRef sizes, double std) { return torch::randn(sizes) * std; }

// ------------------------------------------------------------------------------ transformer

struct AttentionImpl : torch::nn::Module {
  AttentionImpl(int64_t width, int64_t heads) : heads(heads) {
    qkv = register_module("qkv", Linear(width, 3 * width));
    proj = register_module("proj", Linear(width, width));
  }
  torch::Tensor forward(const torch::Tensor& x) {  // (N, T, W)
    const int64_t dh = x.size(2) / heads;
    return proj(fused_attention(qkv(x), heads, 1.0 / std::sqrt(double(dh))));
  }
  int64_t heads;
  Linear qkv{nullptr}, proj{nullptr};
};
TORCH_MODULE(Attention);

// Pre-LN block: x + attn(ln(x)), then x + mlp(ln(x)).
struct BlockImpl : torch::nn::Module {
  explicit BlockImpl(const BackboneConfig& c) {
    const int64_t W = c.width;
    ln1 = register_module("ln1", torch::nn::LayerNorm(torch::nn::LayerNormOptions({W})));
    attn = register_module("attn", Attention(W, c.heads));
    ln2 = register_module("ln2", torch::nn::LayerNorm(torch::nn::LayerNormOptions({W})));
    fc1 = register_module("fc1", Linear(W, c.mlp_ratio * W));
    fc2 = register_module("fc2", Linear(c.mlp_ratio * W, W));
  }
  torch::Tensor forward(torch::Tensor x) {  // (N, T, W)
    x = x + attn(ln1(x));
    return x + fc2(torch::gelu(fc1(ln2(x))));
  }
  torch::nn::LayerNorm ln1{nullptr}, ln2{nullptr};
  Attention attn{nullptr};
  Linear fc1{nullptr}, fc2{nullptr};
};
TORCH_MODULE(Block);

// depth blocks and a final LayerNorm.
struct TransformerImpl : torch::nn::Module {
  explicit TransformerImpl(const BackboneConfig& c) {
    blocks = register_module("blocks", torch::nn::ModuleList());
    for (int64_t i = 0; i < c.depth; ++i) blocks->push_back(Block(c));
    ln = register_module("ln", torch::nn::LayerNorm(torch::nn::LayerNormOptions({c.width})));
  }
  torch::Tensor forward(torch::Tensor x) {  // (N, T, W)
    for (auto& b : *blocks) x = b->as<Block>()->forward(x);
    return ln(x);
  }
  torch::nn::ModuleList blocks{nullptr};
  torch::nn::LayerNorm ln{nullptr};
};
TORCH_MODULE(Transformer);

// Learned token embeddings (positions, queries) start at `embed_std`. The usual 0.02 is far
// below the content tokens (about 0.25), so attention starts uniform, every code is the same
// average of the image and the ViT sits at the per-image mean colour for hundreds of steps;
// at unit scale it leaves it at once (synthetic rectangles, 32 x 32, 150 s of Adam 1e-3,
// one intra-op thread: 19.5 dB against 14.4 dB; ResNet 20.3 dB). The hybrid's normalised
// conv tokens train better with 0.02 (13.2 against 11.7 dB after 60 s at lr 3e-4).
constexpr double kVitEmbedStd = 1.0, kHybridEmbedStd = 0.02;
// Patch-aligned codes carry content, so their positions start small, as in a plain ViT.
constexpr double kAlignedPosStd = 0.02;

// Encoder side. With M >= P codes (patch-aligned, the default layout), the first P codes
// are read from the patch tokens themselves, as in ViT-VQGAN: code p describes patch p and
// its neighbourhood, which is how a layout is learned fast. Each of the other M - P codes
// (the moving modules) is a spatial read-out: a per-patch map (one linear score per patch
// token) taken through a learned P x D matrix, so where something is in the image becomes
// where the bump is, along a direct linear path ("learned", "placed"). "heat" makes the map
// a softmax over the patches first (a distribution over where the thing is) and takes it
// through a learned P x D placement per code: the code is a mixture of P learned vectors,
// and one of them when the heat is one patch; "placed" fixes that placement. "global" reads each
// from a learned query token that attends with the patch tokens, for what no place in the
// image shows (a pose, a colour, a size). With M < P, all M codes come from learned
// queries that attend jointly with the patch tokens. Every code sees the whole image.
// Depth 0 codes each patch on its own: there is no attention for a learned query (M < P codes,
// or "global" codes beyond the patches) to read or write with.
void check_depth(const BackboneConfig& c, int64_t patches) {
  const bool queries = c.codes < patches || (c.spatial == "global" && c.codes > patches);
  GCQ_CHECK(c.depth > 0 || !queries, "gcq::backbone",
            c.name << ": depth = 0 (each patch's code from that patch alone) needs a code for every patch and no "
                      "learned query (codes >= " << patches << " patches, spatial learned or placed), got codes = "
                   << c.codes << ", spatial = " << c.spatial);
}

struct CodeReadoutImpl : torch::nn::Module {
  CodeReadoutImpl(int64_t tokens, const BackboneConfig& c, double embed_std)
      : aligned(c.codes >= tokens), placed(c.spatial == "placed"), heat(c.spatial == "heat"),
        global(c.spatial == "global"), extra(c.codes >= tokens ? c.codes - tokens : c.codes) {
    check_depth(c, tokens);
    pos = register_parameter("pos", normal({1, tokens, c.width}, aligned ? kAlignedPosStd : embed_std));
    if (!aligned || (global && extra > 0)) queries = register_parameter("queries", normal({1, extra, c.width}, embed_std));
    if (aligned && extra > 0 && !global) {
      spot = register_module("spot", Linear(c.width, extra));
      if (placed)
        placement = register_buffer("placement", torch::zeros({tokens, c.code_dim}));
      else
        to_code = register_parameter("to_code", normal({extra, tokens, c.code_dim}, 1.0 / std::sqrt(double(tokens))));
    }
    transformer = register_module("transformer", Transformer(c));
    head = register_module("head", Linear(c.width, c.code_dim));
  }
  torch::Tensor forward(const torch::Tensor& tokens) {  // (N, P, W)
    const int64_t N = tokens.size(0), P = tokens.size(1);
    if (!aligned) {
      auto x = transformer(torch::cat({tokens + pos, queries.expand({N, -1, -1})}, 1));  // (N, P + M, W)
      return head(x.slice(1, P));                                                        // (N, M, D)
    }
    if (queries.defined()) return head(transformer(torch::cat({tokens + pos, queries.expand({N, -1, -1})}, 1)));  // (N, M, D)
    auto x = transformer(tokens + pos);  // (N, P, W)
    auto codes = head(x);                // (N, P, D)
    if (extra == 0) return codes;
    torch::Tensor spatial;
    NoAutocast float32;  // the moving modules' codes: float32 under train.precision bf16
    if (placed) {
      auto h = torch::softmax(spot(x), 1);                     // (N, P, M - P), sums to 1 over patches
      spatial = torch::matmul(h.transpose(1, 2), placement);  // (N, M - P, D)
    } else if (heat) {
      spatial = torch::einsum("npe,epd->ned", {torch::softmax(spot(x), 1), to_code});  // (N, M - P, D)
    } else {
      spatial = torch::einsum("npe,epd->ned", {spot(x), to_code});  // (N, M - P, D)
    }
    return torch::cat({codes, spatial}, 1);  // (N, M, D)
  }
  // Every spatial code starts as placement (P, D): a score at patch p adds placement[p]
  // ("placed": the placement is fixed).
  void start_as(const torch::Tensor& p) {
    torch::NoGradGuard no_grad;
    if (to_code.defined()) to_code.copy_(p.unsqueeze(0).expand_as(to_code));
    if (placement.defined()) placement.copy_(p);
  }
  int64_t spatial() const { return aligned && extra > 0 && !global ? pos.size(1) : 0; }
  bool aligned, placed, heat, global;
  int64_t extra;
  torch::Tensor pos, queries, to_code, placement;
  Linear spot{nullptr};
  Transformer transformer{nullptr};
  Linear head{nullptr};
};
TORCH_MODULE(CodeReadout);

// Decoder side, the mirror image. Code tokens are projected from D (one shared projection)
// plus a learned per-code embedding, since attention alone cannot tell codes apart. With
// M >= P, the first P code tokens are the patch tokens (their embedding is the position);
// each other code is written in spatially: a learned D x P matrix turns its bump into a
// per-patch map, and each patch token gets that map's value times a learned vector. With
// M < P, P learned patch queries attend jointly with the M code tokens (a learned query per
// position is already a positional embedding). "global": each other code is one more token
// (its projection plus its own embedding) that the patch tokens attend to. Returns the P
// patch tokens.
struct CodeWriteInImpl : torch::nn::Module {
  static constexpr int64_t kWindow = 9;  // "placed": the site and its 8 neighbours
  CodeWriteInImpl(int64_t tokens, const BackboneConfig& c, double embed_std)
      : aligned(c.codes >= tokens), placed(c.spatial == "placed"), global(c.spatial == "global"), patches(tokens),
        extra(c.codes >= tokens ? c.codes - tokens : 0) {
    check_depth(c, tokens);
    in = register_module("in", Linear(c.code_dim, c.width));
    const int64_t embedded = aligned && !global ? tokens : c.codes;
    code_pos = register_parameter("code_pos", normal({1, embedded, c.width}, aligned ? kAlignedPosStd : embed_std));
    if (!aligned) queries = register_parameter("queries", normal({1, tokens, c.width}, embed_std));
    if (extra > 0 && placed) {
      window = register_buffer("window", torch::zeros({tokens * kWindow}, torch::kInt64));
      place = register_module("place", Linear(extra * kWindow, c.width));
    } else if (extra > 0 && !global) {
      to_map = register_parameter("to_map", normal({extra, c.code_dim, tokens}, 1.0 / std::sqrt(double(c.code_dim))));
      place = register_module("place", Linear(extra, c.width));
    }
    transformer = register_module("transformer", Transformer(c));
  }
  torch::Tensor forward(const torch::Tensor& z) {  // (N, M, D)
    const int64_t N = z.size(0), M = z.size(1);
    if (!aligned) {
      auto x = torch::cat({in(z) + code_pos, queries.expand({N, -1, -1})}, 1);  // (N, M + P, W)
      return transformer(x).slice(1, M);                                         // (N, P, W)
    }
    if (extra > 0 && global) return transformer(in(z) + code_pos).slice(1, 0, patches);  // (N, M, W) -> (N, P, W)
    auto x = in(z.slice(1, 0, patches)) + code_pos;  // (N, P, W)
    if (extra > 0 && placed) {
      auto local = z.slice(1, patches).index_select(2, window);  // (N, M - P, P * 9)
      local = local.view({N, extra, patches, kWindow}).permute({0, 2, 1, 3}).reshape({N, patches, extra * kWindow});
      x = x + place(local);
    } else if (extra > 0) {
      NoAutocast float32;  // as the read-out's
      x = x + place(torch::einsum("ned,edp->npe", {z.slice(1, patches), to_map}));
    }
    return transformer(x);  // (N, P, W)
  }
  // Every spatial code starts as the transpose of placement (P, D), normalised so that the
  // code placement[p] gives 1 at patch p. "placed": patch p reads the neuron where
  // placement[p] peaks and its 8 torus neighbours (N = sqrt(D) neurons a side).
  void start_as(const torch::Tensor& placement) {
    torch::NoGradGuard no_grad;
    if (to_map.defined()) {
      auto t = placement.t() / placement.pow(2).sum(1).mean();  // (D, P)
      to_map.copy_(t.unsqueeze(0).expand_as(to_map));
    }
    if (window.defined()) {
      const int64_t D = placement.size(1), n = static_cast<int64_t>(std::lround(std::sqrt(double(D))));
      const auto peak = placement.argmax(1);  // (P,)
      auto w = window.accessor<int64_t, 1>();
      for (int64_t p = 0; p < patches; ++p) {
        const int64_t i = peak[p].item<int64_t>() / n, j = peak[p].item<int64_t>() % n;
        int64_t k = 0;
        for (int64_t di = -1; di <= 1; ++di)
          for (int64_t dj = -1; dj <= 1; ++dj) w[p * kWindow + k++] = ((i + di + n) % n) * n + (j + dj + n) % n;
      }
    }
  }
  bool aligned, placed, global;
  int64_t patches, extra;
  Linear in{nullptr};
  torch::Tensor code_pos, queries, to_map, window;
  Linear place{nullptr};
  Transformer transformer{nullptr};
};
TORCH_MODULE(CodeWriteIn);

// ------------------------------------------------------------------------------ convolutions

GroupNorm32 group_norm(int64_t ch) { return GroupNorm32(std::gcd(ch, int64_t(8)), ch); }

torch::nn::Conv2d conv(int64_t cin, int64_t cout, int64_t k, int64_t stride = 1) {
  return torch::nn::Conv2d(torch::nn::Conv2dOptions(cin, cout, k).stride(stride).padding(k / 2));
}

// Pre-activation residual block: x' = skip(x) + conv(silu(gn(conv(silu(gn(x)))))).
// stride 2 halves the resolution (in the first conv and a 1x1 skip).
struct ResBlockImpl : torch::nn::Module {
  ResBlockImpl(int64_t cin, int64_t cout, int64_t stride) {
    gn1 = register_module("gn1", group_norm(cin));
    conv1 = register_module("conv1", conv(cin, cout, 3, stride));
    gn2 = register_module("gn2", group_norm(cout));
    conv2 = register_module("conv2", conv(cout, cout, 3));
    if (cin != cout || stride != 1) skip = register_module("skip", conv(cin, cout, 1, stride));
  }
  torch::Tensor forward(const torch::Tensor& x) {  // (N, cin, h, w) -> (N, cout, h / stride, w / stride)
    auto h = conv1(torch::silu(gn1(x)));
    h = conv2(torch::silu(gn2(h)));
    return (skip ? skip(x) : x) + h;
  }
  GroupNorm32 gn1{nullptr}, gn2{nullptr};
  torch::nn::Conv2d conv1{nullptr}, conv2{nullptr}, skip{nullptr};
};
TORCH_MODULE(ResBlock);

// Stem conv C -> base at full resolution, then one stage per entry of `ch`: a stride-2
// block into ch[s] and res_blocks - 1 more; ends with GN + SiLU. (N, C, H, W) -> (N, ch.back(), H / 2^S, W / 2^S).
torch::nn::Sequential conv_down(const BackboneConfig& c, const std::vector<int64_t>& ch) {
  torch::nn::Sequential seq;
  seq->push_back(conv(c.channels, c.base_channels, 3));
  int64_t cur = c.base_channels;
  for (int64_t out : ch) {
    seq->push_back(ResBlock(cur, out, 2));
    for (int64_t b = 1; b < c.res_blocks; ++b) seq->push_back(ResBlock(out, out, 1));
    cur = out;
  }
  seq->push_back(group_norm(cur));
  seq->push_back(torch::nn::SiLU());
  return seq;
}

// The mirror: from ch.back() channels, per stage (last first) nearest x2 upsampling, a block
// into the previous stage's channels and res_blocks - 1 more, then GN + SiLU + conv to C logits.
torch::nn::Sequential conv_up(const BackboneConfig& c, const std::vector<int64_t>& ch) {
  torch::nn::Sequential seq;
  int64_t cur = ch.empty() ? c.base_channels : ch.back();
  for (int64_t s = int64_t(ch.size()) - 1; s >= 0; --s) {
    const int64_t out = s > 0 ? ch[s - 1] : c.base_channels;
    seq->push_back(torch::nn::Upsample(
        torch::nn::UpsampleOptions().scale_factor(std::vector<double>{2, 2}).mode(torch::kNearest)));
    seq->push_back(ResBlock(cur, out, 1));
    for (int64_t b = 1; b < c.res_blocks; ++b) seq->push_back(ResBlock(out, out, 1));
    cur = out;
  }
  seq->push_back(group_norm(cur));
  seq->push_back(torch::nn::SiLU());
  seq->push_back(conv(cur, c.channels, 3));
  return seq;
}

// (N, W, h, w) -> (N, h w, W) and back.
torch::Tensor map_to_tokens(const torch::Tensor& f) { return f.flatten(2).transpose(1, 2); }
torch::Tensor tokens_to_map(const torch::Tensor& t, int64_t h, int64_t w) {
  return t.transpose(1, 2).reshape({t.size(0), t.size(2), h, w});
}
// The token grid of a patch (or stem downsampling) `patch`: rows and columns.
int64_t grid_rows(const BackboneConfig& c, int64_t patch) { return c.frame_height() / patch; }
int64_t grid_cols(const BackboneConfig& c, int64_t patch) { return c.frame_width() / patch; }
int64_t grid_tokens(const BackboneConfig& c, int64_t patch) { return grid_rows(c, patch) * grid_cols(c, patch); }

// ------------------------------------------------------------------------------ vit

struct VitEncoderImpl : EncoderImpl {
  explicit VitEncoderImpl(const BackboneConfig& c) : EncoderImpl(c) {
    embed = register_module("embed", torch::nn::Conv2d(torch::nn::Conv2dOptions(c.channels, c.width, c.patch).stride(c.patch)));
    readout = register_module("readout", CodeReadout(grid_tokens(c, c.patch), c, kVitEmbedStd));
  }
  torch::Tensor encode(const torch::Tensor& x) override {  // (N, C, H, W)
    return readout(map_to_tokens(embed(x)));  // (N, P, W) -> (N, M, D)
  }
  int64_t spatial_patches() const override { return readout->spatial(); }
  void place_spatial_codes(const torch::Tensor& placement) override { readout->start_as(placement); }
  torch::nn::Conv2d embed{nullptr};
  CodeReadout readout{nullptr};
};

struct VitDecoderImpl : DecoderImpl {
  explicit VitDecoderImpl(const BackboneConfig& c) : DecoderImpl(c) {
    write_in = register_module("write_in", CodeWriteIn(grid_tokens(c, c.patch), c, kVitEmbedStd));
    head = register_module("head", Linear(c.width, c.patch * c.patch * c.channels));
  }
  torch::Tensor decode_logits(const torch::Tensor& z) override {  // (N, M, D)
    const auto& c = config();
    auto pix = head(write_in(z));  // (N, P, C p p), channel-major per patch
    return torch::pixel_shuffle(tokens_to_map(pix, grid_rows(c, c.patch), grid_cols(c, c.patch)), c.patch);  // (N, C, H, W)
  }
  void place_spatial_codes(const torch::Tensor& placement) override { write_in->start_as(placement); }
  CodeWriteIn write_in{nullptr};
  Linear head{nullptr};
};

// ------------------------------------------------------------------------------ resnet

// The fully connected layer sees base_channels x (H / 2^stages) x (W / 2^stages) features: a 1x1 conv
// narrows the last stage to base_channels first, else the FC layer would dominate the size.
struct ResnetEncoderImpl : EncoderImpl {
  explicit ResnetEncoderImpl(const BackboneConfig& c) : EncoderImpl(c) {
    const auto ch = stage_channels(c, c.stages);
    down = register_module("down", conv_down(c, ch));
    narrow = register_module("narrow", conv(ch.back(), c.base_channels, 1));
    fc = register_module("fc", Linear(c.base_channels * grid_tokens(c, int64_t(1) << c.stages), c.codes * c.code_dim));
  }
  torch::Tensor encode(const torch::Tensor& x) override {  // (N, C, H, W)
    const auto& c = config();
    auto f = narrow(down->forward(x));  // (N, base, h, w)
    return fc(f.flatten(1)).view({x.size(0), c.codes, c.code_dim});  // (N, M, D)
  }
  torch::nn::Sequential down{nullptr};
  torch::nn::Conv2d narrow{nullptr};
  Linear fc{nullptr};
};

struct ResnetDecoderImpl : DecoderImpl {
  explicit ResnetDecoderImpl(const BackboneConfig& c) : DecoderImpl(c) {
    const auto ch = stage_channels(c, c.stages);
    fc = register_module("fc", Linear(c.codes * c.code_dim, c.base_channels * grid_tokens(c, int64_t(1) << c.stages)));
    widen = register_module("widen", conv(c.base_channels, ch.back(), 1));
    up = register_module("up", conv_up(c, ch));
  }
  torch::Tensor decode_logits(const torch::Tensor& z) override {  // (N, M, D)
    const auto& c = config();
    const int64_t down = int64_t(1) << c.stages;
    auto f = fc(z.flatten(1)).view({z.size(0), c.base_channels, grid_rows(c, down), grid_cols(c, down)});  // (N, base, h, w)
    return up->forward(widen(f));  // (N, C, H, W)
  }
  Linear fc{nullptr};
  torch::nn::Conv2d widen{nullptr};
  torch::nn::Sequential up{nullptr};
};

// ------------------------------------------------------------------------------ hybrid

// The conv stem downsamples by `patch` (log2(patch) stages); each feature-map pixel is a token.
struct HybridEncoderImpl : EncoderImpl {
  explicit HybridEncoderImpl(const BackboneConfig& c) : EncoderImpl(c) {
    const auto ch = stage_channels(c, log2_int(c.patch));
    down = register_module("down", conv_down(c, ch));
    embed = register_module("embed", conv(ch.empty() ? c.base_channels : ch.back(), c.width, 1));
    readout = register_module("readout", CodeReadout(grid_tokens(c, c.patch), c, kHybridEmbedStd));
  }
  torch::Tensor encode(const torch::Tensor& x) override {  // (N, C, H, W)
    return readout(map_to_tokens(embed(down->forward(x))));  // (N, P, W) -> (N, M, D)
  }
  int64_t spatial_patches() const override { return readout->spatial(); }
  void place_spatial_codes(const torch::Tensor& placement) override { readout->start_as(placement); }
  torch::nn::Sequential down{nullptr};
  torch::nn::Conv2d embed{nullptr};
  CodeReadout readout{nullptr};
};

struct HybridDecoderImpl : DecoderImpl {
  explicit HybridDecoderImpl(const BackboneConfig& c) : DecoderImpl(c) {
    const auto ch = stage_channels(c, log2_int(c.patch));
    write_in = register_module("write_in", CodeWriteIn(grid_tokens(c, c.patch), c, kHybridEmbedStd));
    unembed = register_module("unembed", Linear(c.width, ch.empty() ? c.base_channels : ch.back()));
    up = register_module("up", conv_up(c, ch));
  }
  torch::Tensor decode_logits(const torch::Tensor& z) override {  // (N, M, D)
    const auto& c = config();
    auto f = tokens_to_map(unembed(write_in(z)), grid_rows(c, c.patch), grid_cols(c, c.patch));  // (N, c_top, h, w)
    return up->forward(f);  // (N, C, H, W)
  }
  void place_spatial_codes(const torch::Tensor& placement) override { write_in->start_as(placement); }
  CodeWriteIn write_in{nullptr};
  Linear unembed{nullptr};
  torch::nn::Sequential up{nullptr};
};

// ------------------------------------------------------------------------------ registry

const char* kBackboneOp = "gcq::backbone";

void check_positive(const char* key, int64_t v) {
  GCQ_CHECK(v >= 1, kBackboneOp, key << " must be >= 1, got " << v);
}

void check_common(const BackboneConfig& c) {
  check_positive("image", c.image);
  GCQ_CHECK(c.image_width >= 0, kBackboneOp, "image_width must be >= 0 (0: square), got " << c.image_width);
  const int64_t shortest = std::min(c.frame_height(), c.frame_width());
  GCQ_CHECK(c.shift >= 0 && c.shift < shortest, kBackboneOp,
            "shift = " << c.shift << " must be in [0, " << shortest << ") (the frame's shorter side)");
  check_positive("channels", c.channels);
  check_positive("codes", c.codes);
  check_positive("code_dim", c.code_dim);
}

void check_transformer(const BackboneConfig& c) {
  GCQ_CHECK(c.spatial == "learned" || c.spatial == "heat" || c.spatial == "placed" || c.spatial == "global", kBackboneOp,
            c.name << ": spatial must be 'learned', 'heat', 'placed' or 'global', got '" << c.spatial << "'");
  check_positive("width", c.width);
  GCQ_CHECK(c.depth >= 0, kBackboneOp, "depth must be >= 0, got " << c.depth);
  check_positive("heads", c.heads);
  check_positive("patch", c.patch);
  check_positive("mlp_ratio", c.mlp_ratio);
  GCQ_CHECK(c.width % c.heads == 0, kBackboneOp,
            c.name << ": width = " << c.width << " must be divisible by heads = " << c.heads);
  GCQ_CHECK(c.frame_height() % c.patch == 0 && c.frame_width() % c.patch == 0, kBackboneOp,
            c.name << ": patch = " << c.patch << " must divide the frame's height and width (" << c.frame_height() << " x "
                   << c.frame_width() << ")");
}

void check_conv(const BackboneConfig& c) {
  check_positive("base_channels", c.base_channels);
  check_positive("res_blocks", c.res_blocks);
}

struct Backbone {
  std::string name;
  std::function<void(const BackboneConfig&)> check;
  std::function<Encoder(const BackboneConfig&)> encoder;
  std::function<Decoder(const BackboneConfig&)> decoder;
};

template <class T>
Encoder encoder_of(const BackboneConfig& c) { return Encoder(std::shared_ptr<EncoderImpl>(std::make_shared<T>(c))); }
template <class T>
Decoder decoder_of(const BackboneConfig& c) { return Decoder(std::shared_ptr<DecoderImpl>(std::make_shared<T>(c))); }

void check_vit(const BackboneConfig& c) { check_transformer(c); }

void check_resnet(const BackboneConfig& c) {
  check_conv(c);
  check_positive("stages", c.stages);
  GCQ_CHECK(c.stages < 31 && c.frame_height() % (int64_t(1) << c.stages) == 0 &&
                c.frame_width() % (int64_t(1) << c.stages) == 0,
            kBackboneOp,
            "resnet: the frame's height and width (" << c.frame_height() << " x " << c.frame_width()
                                                     << ") must be divisible by 2^stages (stages = " << c.stages << ")");
}

void check_hybrid(const BackboneConfig& c) {
  check_transformer(c);
  check_conv(c);
  GCQ_CHECK(is_power_of_two(c.patch), kBackboneOp,
            "hybrid: patch = " << c.patch << " (the conv stem's downsampling) must be a power of 2");
}

// The default first.
const std::vector<Backbone>& registry() {
  static const std::vector<Backbone> r = {
      {"vit", check_vit, encoder_of<VitEncoderImpl>, decoder_of<VitDecoderImpl>},
      {"resnet", check_resnet, encoder_of<ResnetEncoderImpl>, decoder_of<ResnetDecoderImpl>},
      {"hybrid", check_hybrid, encoder_of<HybridEncoderImpl>, decoder_of<HybridDecoderImpl>},
  };
  return r;
}

const Backbone& find_backbone(const std::string& name) {
  if (const auto* b = find_entry(registry(), name)) return *b;
  fail(kBackboneOp, "unknown backbone name '" + name + "', known: " + join_names(backbone_names()));
}

std::string sizes_or_undefined(const torch::Tensor& t) { return t.defined() ? shape_str(t.sizes()) : "undefined"; }

}  // namespace

const std::vector<std::string>& backbone_names() {
  static const auto names = entry_names(registry());
  return names;
}

void check_backbone_config(const BackboneConfig& config) {
  const auto& b = find_backbone(config.name);
  check_common(config);
  b.check(config);
}

torch::Tensor EncoderImpl::forward(const torch::Tensor& x) {
  const auto& c = config_;
  const std::string op = "gcq::" + c.name + " encoder";
  GCQ_CHECK(x.defined() && x.dim() == 4 && x.size(1) == c.channels && x.size(2) == c.frame_height() &&
                x.size(3) == c.frame_width(),
            op, "expected frames (N, " << c.channels << ", " << c.frame_height() << ", " << c.frame_width() << "), got "
                                       << sizes_or_undefined(x));
  GCQ_CHECK(x.is_floating_point(), op, "expected floating-point frames in [0, 1], got " << dtype_str(x.scalar_type()));
  return encode(c.shift ? x.roll({c.shift, c.shift}, {2, 3}) : x);
}

torch::Tensor DecoderImpl::logits(const torch::Tensor& z) {
  const auto& c = config_;
  const std::string op = "gcq::" + c.name + " decoder";
  GCQ_CHECK(z.defined() && z.dim() == 3 && z.size(1) == c.codes && z.size(2) == c.code_dim, op,
            "expected codes (N, M, D) = (N, " << c.codes << ", " << c.code_dim << "), got " << sizes_or_undefined(z));
  GCQ_CHECK(z.is_floating_point(), op, "expected floating-point codes, got " << dtype_str(z.scalar_type()));
  return c.shift ? decode_logits(z).roll({-c.shift, -c.shift}, {2, 3}) : decode_logits(z);
}

torch::Tensor DecoderImpl::forward(const torch::Tensor& z) { return torch::sigmoid(logits(z)); }

Encoder make_encoder(const BackboneConfig& config) {
  check_backbone_config(config);
  return find_backbone(config.name).encoder(config);
}

Decoder make_decoder(const BackboneConfig& config) {
  check_backbone_config(config);
  return find_backbone(config.name).decoder(config);
}

int64_t parameter_count(const torch::nn::Module& module) {
  int64_t n = 0;
  for (const auto& p : module.parameters(/*recurse=*/true)) n += p.numel();
  return n;
}

}  // namespace gcq
