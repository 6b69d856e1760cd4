// The two-stage world models: tokenizer, then a UNet or a causal Transformer on its codes.
#include "gcq/models/two_stage.h"

#include <cmath>
#include <limits>

#include "gcq/core/common.h"
#include "gcq/data/dataset.h"
#include "gcq/models/world_model.h"
#include "gcq/nets/attention.h"

namespace gcq {

namespace {

// The side of a square grid of n codes, or 0 when n is not a square number.
int64_t square_root(int64_t n) {
  const auto g = static_cast<int64_t>(std::lround(std::sqrt(static_cast<double>(n))));
  return g * g == n ? g : 0;
}

int64_t square_side(int64_t modules, const char* op) {
  const int64_t g = square_root(modules);
  GCQ_CHECK(g > 0, op, "baseline.codes = " << modules << " codes a frame, not one a patch, must make a square grid ("
                                      << modules << " is not a square number)");
  return g;
}

// Actions (B, t) tiled over an h x w grid: (B t, E, h, w).
torch::Tensor tiled(torch::nn::Embedding& embed, const torch::Tensor& actions, int64_t h, int64_t w) {
  auto e = embed->forward(actions.reshape({-1}));  // (B t, E)
  return e.view({e.size(0), e.size(1), 1, 1}).expand({e.size(0), e.size(1), h, w});
}

// One pre-norm Transformer block, block-causal over frames and, given relative positions
// (`relatives` > 0), with a learned key for each relative position (Shaw et al. 2018): the
// score of query i on key j is q_i . (k_j + r[index(i, j)]), the r shared by the heads
// (gcq::frame_attention).
struct MaskedBlockImpl : torch::nn::Module {
  MaskedBlockImpl(int64_t width, int64_t heads, int64_t relatives) : heads(heads) {
    n1 = register_module("norm1", torch::nn::LayerNorm(torch::nn::LayerNormOptions({width})));
    qkv = register_module("qkv", Linear(width, 3 * width));
    proj = register_module("proj", Linear(width, width));
    n2 = register_module("norm2", torch::nn::LayerNorm(torch::nn::LayerNormOptions({width})));
    fc1 = register_module("fc1", Linear(width, 2 * width));
    fc2 = register_module("fc2", Linear(2 * width, width));
    if (relatives > 0) rel = register_parameter("relative", 0.02 * torch::randn({relatives, width / heads}));
  }
  // x (B, N, W) of frames of `frame` tokens, block-causal; index (N, N) into the relative keys, or undefined.
  torch::Tensor forward(const torch::Tensor& x, int64_t frame, const torch::Tensor& index) {
    const auto y = frame_attention(qkv->forward(n1->forward(x)), heads, 1 / std::sqrt(double(x.size(2) / heads)), frame, rel, index);
    auto z = x + proj->forward(y);
    return z + fc2->forward(torch::gelu(fc1->forward(n2->forward(z))));
  }
  int64_t heads;
  torch::nn::LayerNorm n1{nullptr}, n2{nullptr};
  Linear qkv{nullptr}, proj{nullptr}, fc1{nullptr}, fc2{nullptr};
  torch::Tensor rel;  // (relatives, W / heads)
};
TORCH_MODULE(MaskedBlock);

}  // namespace

LatentUNetImpl::LatentUNetImpl(std::shared_ptr<Quantizer> quantizer, int64_t rows, int64_t cols, int64_t actions,
                               int64_t C, int64_t E)
    : quantizer_(std::move(quantizer)), rows_(rows), cols_(cols) {
  GCQ_CHECK(rows >= 1 && cols >= 1, "gcq::LatentUNet", "the code grid must have a row and a column, got " << rows << " x " << cols);
  K_ = quantizer_->codebook_size();
  const int64_t D = quantizer_->dim(), groups = C % 8 == 0 ? 8 : C % 4 == 0 ? 4 : 1;
  using torch::nn::Conv2dOptions;
  action_ = register_module("action", torch::nn::Embedding(actions, E));
  in_ = register_module("in", torch::nn::Conv2d(Conv2dOptions(D + E, C, 1)));
  enc_ = register_module("enc", torch::nn::Conv2d(Conv2dOptions(C, C, 3).padding(1)));
  down_ = register_module("down", torch::nn::Conv2d(Conv2dOptions(C, 2 * C, 3).stride(2).padding(1)));
  mid_ = register_module("mid", torch::nn::Conv2d(Conv2dOptions(2 * C + E, 2 * C, 3).padding(1)));
  up_ = register_module("up", torch::nn::Conv2d(Conv2dOptions(2 * C + C, C, 3).padding(1)));
  // The next grid as the current one plus a change, zero at the start: an untrained UNet
  // predicts that nothing changes.
  out_ = register_module("out", torch::nn::Conv2d(Conv2dOptions(C, D, 1)));
  torch::NoGradGuard no_grad;
  out_->weight.zero_();
  out_->bias.zero_();
  log_scale_ = register_parameter("log_scale", torch::full({}, std::log(4.0)));
  n1_ = register_module("norm1", GroupNorm32(groups, C));
  n2_ = register_module("norm2", GroupNorm32(groups, C));
  n3_ = register_module("norm3", GroupNorm32(groups, 2 * C));
  n4_ = register_module("norm4", GroupNorm32(groups, C));
}

torch::Tensor LatentUNetImpl::forward(const torch::Tensor& codes, const torch::Tensor& actions) {
  const int64_t M = rows_ * cols_;
  GCQ_CHECK(codes.dim() == 3 && codes.size(2) == M && actions.dim() == 2 && actions.sizes() == codes.sizes().slice(0, 2),
            "gcq::LatentUNet", "expected codes (B, t, " << M << ") and actions (B, t), got "
                                                        << shape_str(codes.sizes()) << " and " << shape_str(actions.sizes()));
  const int64_t B = codes.size(0), t = codes.size(1);
  torch::Tensor z;
  {
    torch::NoGradGuard no_grad;  // the tokenizer's codes are frozen in stage two
    z = quantizer_->decode(codes).reshape({B * t, rows_, cols_, -1}).permute({0, 3, 1, 2});  // (B t, D, h, w)
  }
  const auto a = tiled(action_, actions, rows_, cols_);
  auto x = torch::silu(n1_->forward(in_->forward(torch::cat({z, a}, 1))));
  auto skip = torch::silu(n2_->forward(enc_->forward(x)));
  auto h = down_->forward(skip);  // (B t, 2C, ceil(h/2), ceil(w/2))
  h = torch::silu(n3_->forward(mid_->forward(torch::cat({h, tiled(action_, actions, h.size(2), h.size(3))}, 1))));
  h = torch::nn::functional::interpolate(
      h, torch::nn::functional::InterpolateFuncOptions().size(std::vector<int64_t>{rows_, cols_}).mode(torch::kNearest));
  h = torch::silu(n4_->forward(up_->forward(torch::cat({h, skip}, 1))));
  const auto next = (z + out_->forward(h)).permute({0, 2, 3, 1}).reshape({B, t, M, -1});  // (B, t, M, D)
  // Logits: minus the squared distance to each code, in units of the codebook's mean
  // nearest-neighbour distance^2, times a learned scale.
  torch::Tensor book, unit;
  {
    torch::NoGradGuard no_grad;
    book = quantizer_->decode(torch::arange(K_, torch::kInt64).to(next.device()));  // (K, D)
    const auto norms = book.pow(2).sum(-1);
    auto d2 = (norms.unsqueeze(1) - 2 * torch::matmul(book, book.t()) + norms.unsqueeze(0)).clamp_min(0);  // (K, K)
    d2.diagonal().fill_(std::numeric_limits<float>::infinity());
    unit = std::get<0>(d2.min(1)).clamp_min(1e-12).mean();
  }
  const auto dist = (next.pow(2).sum(-1, true) - 2 * torch::matmul(next, book.t()) + book.pow(2).sum(-1)).clamp_min(0);
  return -dist / unit * log_scale_.exp();  // (B, t, M, K)
}

torch::Tensor relative_position_index(int64_t rows, int64_t cols, int64_t frames) {
  const int64_t M = rows * cols, S = M + 1, N = frames * S, R = (2 * rows - 1) * (2 * cols - 1);
  const auto slot = torch::arange(N, torch::kInt64).remainder(S), frame = torch::arange(N, torch::kInt64).div(S, "floor");
  const auto row = slot.div(cols, "floor"), col = slot.remainder(cols);
  const auto dy = row.unsqueeze(1) - row.unsqueeze(0) + (rows - 1), dx = col.unsqueeze(1) - col.unsqueeze(0) + (cols - 1);
  const auto qa = slot.eq(M).unsqueeze(1), ka = slot.eq(M).unsqueeze(0);  // query / key is an action token
  // Query action to key code R, code to action R + 1, action to action R + 2.
  const auto spatial = torch::where(qa.logical_or(ka), R - 1 + qa.to(torch::kInt64) + 2 * ka.to(torch::kInt64),
                                    dy * (2 * cols - 1) + dx);
  const auto earlier = frame.unsqueeze(1).gt(frame.unsqueeze(0)).to(torch::kInt64);
  return 2 * spatial + earlier;
}

CodeTransformerImpl::CodeTransformerImpl(int64_t K, int64_t M, int64_t A, int64_t width, int64_t depth, int64_t heads,
                                         int64_t context, int64_t rows, bool relative)
    : K_(K), M_(M), width_(width), heads_(heads), context_(context), relative_(relative) {
  GCQ_CHECK(width % heads == 0, "gcq::CodeTransformer", "baseline.width = " << width << " must be a multiple of baseline.heads = " << heads);
  if (rows <= 0) rows = 1;
  GCQ_CHECK(M % rows == 0, "gcq::CodeTransformer", "a grid of " << rows << " rows cannot hold " << M << " codes");
  code_ = register_module("code", torch::nn::Embedding(K, width));
  action_ = register_module("action", torch::nn::Embedding(A, width));
  slot_ = register_parameter("slot", 0.02 * torch::randn({M + 1, width}));
  frame_ = register_parameter("frame", 0.02 * torch::randn({context, width}));
  const int64_t cols = M / rows, relatives = relative ? 2 * ((2 * rows - 1) * (2 * cols - 1) + 3) : 0;
  if (relative) index_ = relative_position_index(rows, cols, context);
  blocks_ = register_module("blocks", torch::nn::ModuleList());
  for (int64_t i = 0; i < depth; ++i) blocks_->push_back(MaskedBlock(width, heads, relatives));
  norm_ = register_module("norm", torch::nn::LayerNorm(torch::nn::LayerNormOptions({width})));
  head_ = register_module("head", Linear(width, K));
}

torch::Tensor CodeTransformerImpl::forward(const torch::Tensor& codes, const torch::Tensor& actions) {
  GCQ_CHECK(codes.dim() == 3 && codes.size(2) == M_ && actions.dim() == 2 && actions.sizes() == codes.sizes().slice(0, 2),
            "gcq::CodeTransformer", "expected codes (B, t, " << M_ << ") and actions (B, t), got "
                                                            << shape_str(codes.sizes()) << " and " << shape_str(actions.sizes()));
  const int64_t B = codes.size(0), t = codes.size(1), S = M_ + 1;
  // Frames beyond the window are answered from windows of their own, so that every output
  // sees at most `context` frames, as in a rollout.
  if (t > context_) {
    std::vector<torch::Tensor> parts = {forward(codes.narrow(1, 0, context_), actions.narrow(1, 0, context_))};
    for (int64_t f = context_; f < t; ++f)
      parts.push_back(forward(codes.narrow(1, f - context_ + 1, context_), actions.narrow(1, f - context_ + 1, context_))
                          .narrow(1, context_ - 1, 1));
    return torch::cat(parts, 1);
  }
  const auto act = action_->forward(actions).unsqueeze(2);  // (B, t, 1, W)
  // With relative positions the action is also added to each code token, so that a query
  // can ask for the neighbour in the action's direction.
  auto tokens = torch::cat({relative_ ? code_->forward(codes) + act : code_->forward(codes), act}, 2);  // (B, t, M + 1, W)
  tokens = tokens + slot_.view({1, 1, S, width_}) + frame_.narrow(0, 0, t).view({1, t, 1, width_});
  auto x = tokens.view({B, t * S, width_});
  // Block-causal: a token sees every token of its own frame and of the frames before.
  const auto index = relative_ ? index_.narrow(0, 0, t * S).narrow(1, 0, t * S).contiguous().to(x.device()) : torch::Tensor();
  for (const auto& block : *blocks_) x = block->as<MaskedBlockImpl>()->forward(x, S, index);
  x = norm_->forward(x).view({B, t, S, width_}).narrow(2, 0, M_);  // the code positions
  return head_->forward(x);                                          // (B, t, M, K)
}

TwoStageWorld::TwoStageWorld(const std::string& kind, const RunConfig& rc)
    : kind_(kind), intended_(rc.baseline.actions == "intended"), change_weight_(rc.baseline.change_weight) {
  const char* op = "gcq::TwoStageWorld";
  const auto data = make_dataset(rc);
  auto backbone = backbone_config(rc);
  // The codes per frame: baseline.codes, or one per patch (the model.* split into static and
  // moving modules is GCQ's), laid on the patch grid (rows x cols); baseline.codes of
  // another count on a square grid.
  const int64_t down = backbone.name == "resnet" ? int64_t(1) << backbone.stages : backbone.patch;
  int64_t rows = backbone.frame_height() / down, cols = backbone.frame_width() / down;
  backbone.codes = rc.baseline.codes > 0 ? rc.baseline.codes : std::max<int64_t>(1, rows * cols);
  const int64_t M = backbone.codes, A = static_cast<int64_t>(data->action_names().size());
  if (M != rows * cols) {  // the UNet's codes on a square grid; the Transformer's on one or on a row
    if (kind == "vq-unet") {
      rows = cols = square_side(M, op);
    } else {
      rows = std::max<int64_t>(1, square_root(M));
      cols = M / rows;
    }
  }
  modules_ = M;
  rows_ = rows;
  auto quantizer = make_quantizer(rc.baseline.quantizer, rc, backbone.code_dim, M);  // vq or fsq: no actions
  net_ = std::make_shared<torch::nn::Module>();
  tokenizer_ = net_->register_module("tokenizer", Tokenizer(backbone, quantizer));
  const auto& b = rc.baseline;
  if (kind == "vq-unet") {
    dynamics_ = std::make_shared<LatentUNetImpl>(quantizer, rows, cols, A, b.channels, b.action_dim);
  } else {
    GCQ_CHECK(kind == "vq-transformer", op, "unknown two-stage model '" << kind << "'");
    dynamics_ = std::make_shared<CodeTransformerImpl>(quantizer->codebook_size(), M, A, b.width, b.depth, b.heads, b.context,
                                                      rows, b.positions == "relative");
  }
  net_->register_module("dynamics", dynamics_);
}

std::string TwoStageWorld::label() const { return kind_ == "vq-unet" ? "VQ+UNet" : "VQ+Transformer"; }

torch::Tensor TwoStageWorld::reconstruct(const torch::Tensor& frames, const torch::Tensor&) {
  return tokenizer_->forward(frames.to(device())).frames.to(frames.device());
}

torch::Tensor TwoStageWorld::predict(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                     const torch::Tensor& future_actions) {
  const char* op = "gcq::TwoStageWorld::predict";
  GCQ_CHECK(context_frames.dim() == 5 && context_frames.size(1) >= 1, op,
            "context frames must be (B, L, C, H, W) with L >= 1, got " << shape_str(context_frames.sizes()));
  const int64_t B = context_frames.size(0), L = context_frames.size(1);
  GCQ_CHECK(context_actions.dim() == 2 && context_actions.size(0) == B && context_actions.size(1) == L - 1 &&
                future_actions.dim() == 2 && future_actions.size(0) == B && future_actions.size(1) >= 1,
            op, "expected context actions (B, L-1) and future actions (B, H >= 1), got "
                    << shape_str(context_actions.sizes()) << " and " << shape_str(future_actions.sizes()));
  torch::NoGradGuard no_grad;
  const int64_t H = future_actions.size(1), C = dynamics_->context();
  const auto dev = device();  // computed there, given back on the device of the frames
  auto codes = tokenizer_->encode_indices(context_frames.to(dev));  // (B, L, M)
  auto actions = torch::cat({context_actions.to(torch::kInt64), future_actions.to(torch::kInt64)}, 1).to(dev);  // (B, L+H-1)
  std::vector<torch::Tensor> predicted;
  for (int64_t h = 0; h < H; ++h) {
    const int64_t now = L + h;  // frames known so far; the next is predicted from the last C of them
    const int64_t first = std::max<int64_t>(0, now - C);
    auto logits = dynamics_->forward(codes.narrow(1, first, now - first), actions.narrow(1, first, now - first));
    auto next = logits.select(1, logits.size(1) - 1).argmax(-1).unsqueeze(1);  // (B, 1, M)
    predicted.push_back(next);
    codes = torch::cat({codes, next}, 1);
  }
  return tokenizer_->decode_indices(torch::cat(predicted, 1)).to(context_frames.device());
}

torch::Tensor TwoStageWorld::predict_intended(const torch::Tensor& context_frames, const torch::Tensor& context_actions,
                                              const torch::Tensor& future_actions) {
  GCQ_CHECK(intended_, "gcq::TwoStageWorld::predict_intended",
            label() << " was trained on the effective actions (baseline.actions effective): it cannot judge intended moves");
  // Trained on the intended actions, its dynamics model learned from data which moves move.
  return predict(context_frames, context_actions, future_actions);
}

double TwoStageWorld::bits_per_clip(int64_t frames) {
  return tokenizer_->quantizer().bits_per_clip(frames, modules_);
}

torch::Tensor TwoStageWorld::dynamics_loss(const torch::Tensor& codes, const torch::Tensor& actions) {
  const int64_t T = codes.size(1);
  auto logits = dynamics_->forward(codes.narrow(1, 0, T - 1), actions);  // (B, T-1, M, K)
  const auto next = codes.narrow(1, 1, T - 1).reshape({-1});
  if (change_weight_ == 1.0) return torch::nn::functional::cross_entropy(logits.reshape({-1, logits.size(-1)}), next);
  namespace F = torch::nn::functional;
  const auto each = F::cross_entropy(logits.reshape({-1, logits.size(-1)}), next, F::CrossEntropyFuncOptions().reduction(torch::kNone));
  const auto changed = next.ne(codes.narrow(1, 0, T - 1).reshape({-1})).to(each.dtype());
  const auto w = 1 + (change_weight_ - 1) * changed;
  return (each * w).sum() / w.sum();
}

}  // namespace gcq
