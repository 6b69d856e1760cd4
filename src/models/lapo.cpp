// The LAPO-style baseline: inverse dynamics, a VQ latent action, forward dynamics.
#include "gcq/models/lapo.h"

#include <cmath>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/dataset.h"

namespace gcq {

namespace {

namespace nn = torch::nn;

// 3 x H x W -> 2C x H/4 x W/4.
// (Built by push_back, as nets/backbones.cpp does: Sequential's variadic constructor needs a
// construction vtable LibTorch keeps hidden, which the fuzz targets' link cannot resolve.)
nn::Sequential frame_encoder(int64_t in, int64_t C) {
  nn::Sequential seq;
  seq->push_back(nn::Conv2d(nn::Conv2dOptions(in, C, 3).padding(1)));
  seq->push_back(nn::ReLU());
  seq->push_back(nn::Conv2d(nn::Conv2dOptions(C, C, 4).stride(2).padding(1)));
  seq->push_back(nn::ReLU());
  seq->push_back(nn::Conv2d(nn::Conv2dOptions(C, 2 * C, 4).stride(2).padding(1)));
  seq->push_back(nn::ReLU());
  return seq;
}

// x2 nearest-neighbour upsampling (then a convolution: LibTorch's CPU transposed convolution
// is its slow im2col path).
nn::Upsample up2() { return nn::Upsample(nn::UpsampleOptions().scale_factor(std::vector<double>{2, 2}).mode(torch::kNearest)); }

}  // namespace

LapoNetImpl::LapoNetImpl(int64_t height, int64_t width, int64_t actions, int64_t channels, int64_t action_dim,
                         const VqOptions& vq)
    : h_(height / 4), w_(width / 4), actions_(actions), channels_(channels) {
  const char* op = "gcq::LapoNet";
  GCQ_CHECK(height % 4 == 0 && width % 4 == 0 && height >= 8 && width >= 8, op,
            "model.kind lapo needs frames whose sides are multiples of 4 (at least 8), got " << width << "x" << height);
  GCQ_CHECK(actions >= 2, op, "model.kind lapo needs at least 2 actions in the dataset's action space, got " << actions);
  const int64_t C = channels;
  idm_enc_ = register_module("idm_enc", frame_encoder(3, C));
  idm_mix_ = register_module("idm_mix", nn::Conv2d(nn::Conv2dOptions(4 * C, 2 * C, 3).padding(1)));
  idm_out_ = register_module("idm_out", nn::Linear(2 * C * h_ * w_, action_dim));
  VqOptions o = vq;
  o.codes = actions;
  vq_ = register_module("vq", std::make_shared<VectorQuantizer>(action_dim, o));
  fdm_enc_ = register_module("fdm_enc", frame_encoder(3, C));
  fdm_action_ = register_module("fdm_action", nn::Linear(action_dim, C * h_ * w_));
  nn::Sequential dec;
  dec->push_back(nn::Conv2d(nn::Conv2dOptions(3 * C, 2 * C, 3).padding(1)));
  dec->push_back(nn::ReLU());
  dec->push_back(up2());
  dec->push_back(nn::Conv2d(nn::Conv2dOptions(2 * C, C, 3).padding(1)));
  dec->push_back(nn::ReLU());
  dec->push_back(up2());
  dec->push_back(nn::Conv2d(nn::Conv2dOptions(C, C, 3).padding(1)));
  dec->push_back(nn::ReLU());
  fdm_dec_ = register_module("fdm_dec", dec);
  // The change, from the decoded features and frame t itself; zero at initialisation.
  fdm_out_ = register_module("fdm_out", nn::Conv2d(nn::Conv2dOptions(C + 3, 3, 3).padding(1)));
  torch::NoGradGuard no_grad;
  fdm_out_->weight.zero_();
  fdm_out_->bias.zero_();
}

torch::Tensor LapoNetImpl::latent(const torch::Tensor& frames) {
  const int64_t B = frames.size(0), T = frames.size(1);
  auto f = idm_enc_->forward(frames.flatten(0, 1));  // each frame encoded once
  f = f.view({B, T, f.size(1), f.size(2), f.size(3)});
  f = torch::cat({f.narrow(1, 0, T - 1), f.narrow(1, 1, T - 1)}, 2).flatten(0, 1);  // the pairs (t, t+1)
  f = torch::relu(idm_mix_->forward(f));
  return idm_out_->forward(f.flatten(1));
}

torch::Tensor LapoNetImpl::draw(const torch::Tensor& now, const torch::Tensor& action) {
  const int64_t N = now.size(0);
  auto a = fdm_action_->forward(action).view({N, channels_, h_, w_});
  auto f = fdm_dec_->forward(torch::cat({fdm_enc_->forward(now), a}, 1));
  return now + fdm_out_->forward(torch::cat({f, now}, 1));
}

LapoNetImpl::Step LapoNetImpl::forward(const torch::Tensor& frames) {
  const int64_t T = frames.size(1);
  const auto z = latent(frames);
  const int64_t N = z.size(0);
  const auto q = vq_->quantize(z.view({N, 1, 1, -1}), torch::Tensor());
  Step out;
  out.codes = q.indices.view({N});
  out.commitment = q.commitment;
  out.next = draw(frames.narrow(1, 0, T - 1).flatten(0, 1), q.quantized.view({N, -1}));
  return out;
}

torch::Tensor LapoNetImpl::infer(const torch::Tensor& frames) {
  torch::NoGradGuard no_grad;
  return vq_->nearest(latent(frames)).view({frames.size(0), frames.size(1) - 1});
}

torch::Tensor LapoNetImpl::step(const torch::Tensor& now, const torch::Tensor& codes) {
  return draw(now, vq_->decode(codes.to(torch::kInt64).view({-1, 1})).view({now.size(0), -1})).clamp(0, 1);
}

LapoWorld::LapoWorld(const RunConfig& rc) {
  const auto data = make_dataset(rc);
  GCQ_CHECK(!data->is_static(), "gcq::LapoWorld", "model.kind lapo learns from moves between frames; data.name "
                                                     << rc.data.name << " holds single images");
  pixels_ = 3 * data->image() * data->image_width();
  net_ = LapoNet(data->image(), data->image_width(), static_cast<int64_t>(data->action_names().size()),
                 rc.baseline.channels, rc.baseline.action_dim, rc.vq);
}

torch::Tensor LapoWorld::reconstruct(const torch::Tensor& frames, const torch::Tensor&) {
  GCQ_CHECK(frames.dim() == 5, "gcq::LapoWorld::reconstruct", "frames must be (B, T, C, H, W), got " << shape_str(frames.sizes()));
  if (frames.device() != device()) return reconstruct(frames.to(device()), {}).to(frames.device());
  const int64_t B = frames.size(0), T = frames.size(1);
  if (T < 2) return frames.clone();
  const auto now = frames.narrow(1, 0, T - 1).flatten(0, 1);
  auto drawn = net_->step(now, net_->infer(frames).flatten()).view({B, T - 1, frames.size(2), frames.size(3), frames.size(4)});
  return torch::cat({frames.narrow(1, 0, 1), drawn}, 1);
}

torch::Tensor LapoWorld::predict(const torch::Tensor& context_frames, const torch::Tensor&, const torch::Tensor& future) {
  const char* op = "gcq::LapoWorld::predict";
  GCQ_CHECK(context_frames.dim() == 5 && future.dim() == 2 && future.size(0) == context_frames.size(0), op,
            "expected context frames (B, L, C, H, W) and future actions (B, H), got " << shape_str(context_frames.sizes())
                                                                                    << " and " << shape_str(future.sizes()));
  if (context_frames.device() != device()) return predict(context_frames.to(device()), {}, future).to(context_frames.device());
  torch::NoGradGuard no_grad;
  auto frame = context_frames.select(1, context_frames.size(1) - 1);
  std::vector<torch::Tensor> out;
  for (int64_t h = 0; h < future.size(1); ++h) {
    frame = net_->step(frame, future.select(1, h).to(frame.device()));
    out.push_back(frame);
  }
  return torch::stack(out, 1);
}

torch::Tensor LapoWorld::infer_actions(const torch::Tensor& frames) {
  GCQ_CHECK(frames.dim() == 5, "gcq::LapoWorld::infer_actions", "frames must be (B, T, C, H, W), got " << shape_str(frames.sizes()));
  if (frames.device() != device()) return infer_actions(frames.to(device())).cpu();
  const int64_t B = frames.size(0), T = frames.size(1);
  if (T < 2) return torch::zeros({B, 0}, torch::kInt64);
  return net_->infer(frames).cpu();
}

double LapoWorld::bits_per_clip(int64_t frames) {
  return 8.0 * static_cast<double>(pixels_) + static_cast<double>(frames - 1) * std::log2(static_cast<double>(net_->actions()));
}

}  // namespace gcq
