// Frechet distance, KID, and the two feature networks (gcqnet-v1, pytorch-fid's InceptionV3)
// with their files. See features.h for the definitions and decisions.
#include "gcq/eval/features.h"


#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <iterator>
#include <map>
#include <set>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/config.h"
#include "gcq/core/io.h"
#include "gcq/nets/linear.h"

namespace gcq {

namespace {

// ---------------------------------------------------------------------------- stats and FD

void check_feature_matrix(const torch::Tensor& x, const char* op, const std::string& which) {
  GCQ_CHECK(x.defined(), op, which << ": expected features (N, F), got an undefined tensor");
  GCQ_CHECK(x.dim() == 2, op, which << ": expected features (N, F), got " << shape_str(x.sizes()));
  GCQ_CHECK(x.is_floating_point(), op, which << ": expected floating-point features, got " << dtype_str(x.scalar_type()));
  GCQ_CHECK(x.size(0) >= 2, op, which << ": expected N >= 2 feature rows for a covariance, got " << x.size(0));
  GCQ_CHECK(x.size(1) >= 1, op, which << ": expected F >= 1 features, got " << shape_str(x.sizes()));
  const int64_t bad = (~torch::isfinite(x)).sum().item<int64_t>();
  GCQ_CHECK(bad == 0, op, which << ": features contain NaN or Inf (" << bad << " of " << x.numel() << " values)");
}

// Two feature matrices to compare: each checked, and the same F.
void check_feature_pair(const torch::Tensor& a, const torch::Tensor& b, const char* op, const std::string& name_a,
                        const std::string& name_b) {
  check_feature_matrix(a, op, name_a);
  check_feature_matrix(b, op, name_b);
  GCQ_CHECK(a.size(1) == b.size(1), op,
            "expected the same feature count F in both sets, got " << shape_str(a.sizes()) << " and " << shape_str(b.sizes()));
}

FeatureStats stats_of(const torch::Tensor& feats) {  // feats checked already
  auto x = feats.to(torch::kDouble);                  // (N, F)
  FeatureStats s;
  s.n = x.size(0);
  s.mean = x.mean(0);  // (F,)
  auto c = x - s.mean;
  s.cov = c.t().mm(c) / static_cast<double>(s.n - 1);  // (F, F)
  return s;
}

void check_stats(const FeatureStats& s, const char* op, const std::string& which) {
  GCQ_CHECK(s.mean.defined() && s.cov.defined() && s.mean.dim() == 1 && s.cov.dim() == 2 &&
                s.cov.size(0) == s.mean.size(0) && s.cov.size(1) == s.mean.size(0),
            op, which << ": expected mean (F,) and cov (F, F), got "
                      << (s.mean.defined() ? shape_str(s.mean.sizes()) : "undefined") << " and "
                      << (s.cov.defined() ? shape_str(s.cov.sizes()) : "undefined"));
  GCQ_CHECK(s.n >= 2, op, which << ": expected statistics of N >= 2 rows, got n = " << s.n);
  GCQ_CHECK(torch::isfinite(s.mean).all().item<bool>() && torch::isfinite(s.cov).all().item<bool>(), op,
            which << ": mean or covariance contains NaN or Inf");
}

// Symmetric PSD square root: V diag(sqrt(max(w, 0))) V^T.
torch::Tensor sqrt_psd(const torch::Tensor& s) {
  auto [w, v] = torch::linalg_eigh(s);
  return (v * w.clamp_min(0).sqrt().unsqueeze(0)).mm(v.t());
}

// ---------------------------------------------------------------------------- images in

torch::Tensor check_images(const torch::Tensor& images, const std::string& who) {
  const char* op = "gcq::features";
  GCQ_CHECK(images.defined() && images.dim() == 4 && (images.size(1) == 3 || images.size(1) == 1), op,
            who << ": expected images (N, 3, H, W) or (N, 1, H, W), got "
                << (images.defined() ? shape_str(images.sizes()) : "an undefined tensor"));
  GCQ_CHECK(images.is_floating_point(), op,
            who << ": expected floating-point images in [0, 1], got " << dtype_str(images.scalar_type())
                << " (divide uint8 images by 255)");
  GCQ_CHECK(images.size(2) >= 1 && images.size(3) >= 1, op, who << ": empty images " << shape_str(images.sizes()));
  auto x = images.to(torch::kFloat);
  if (x.numel() > 0) {
    GCQ_CHECK(torch::isfinite(x).all().item<bool>(), op, who << ": images contain NaN or Inf");
    const double lo = x.min().item<double>(), hi = x.max().item<double>();
    GCQ_CHECK(lo >= -1e-3 && hi <= 1 + 1e-3, op,
              who << ": expected values in [0, 1], got min " << lo << ", max " << hi << " (scale images to [0, 1] first)");
  }
  return x;
}

// Runs f on slices of `batch` images; f gets (B, 3, H, W) float (gray repeated) and returns (B, dim).
torch::Tensor run_batched(const torch::Tensor& x, int64_t batch, int64_t dim,
                          const std::function<torch::Tensor(const torch::Tensor&)>& f) {
  std::vector<torch::Tensor> out;
  for (int64_t i = 0; i < x.size(0); i += batch) {
    auto b = x.slice(0, i, std::min(i + batch, x.size(0)));
    if (b.size(1) == 1) b = b.expand({-1, 3, -1, -1});
    out.push_back(f(b.contiguous()).to(torch::kFloat));
  }
  if (out.empty()) return torch::empty({0, dim});
  return torch::cat(out);
}

torch::Tensor resize_bilinear(const torch::Tensor& x, int64_t side, bool antialias) {
  if (x.size(2) == side && x.size(3) == side) return x;
  namespace F = torch::nn::functional;
  return F::interpolate(x, F::InterpolateFuncOptions()
                               .size(std::vector<int64_t>{side, side})
                               .mode(torch::kBilinear)
                               .align_corners(false)
                               .antialias(antialias && (x.size(2) > side || x.size(3) > side)));
}

torch::Tensor string_tensor(const std::string& s) {
  auto t = torch::empty({static_cast<int64_t>(s.size())}, torch::kUInt8);
  std::memcpy(t.data_ptr<uint8_t>(), s.data(), s.size());
  return t;
}

std::string tensor_string(const torch::Tensor& t) {
  auto c = t.to(torch::kUInt8).contiguous();
  return std::string(reinterpret_cast<const char*>(c.data_ptr<uint8_t>()), c.numel());
}

// ---------------------------------------------------------------------------- gcqnet-v1

constexpr const char* kGcqNetName = "gcqnet-v1";
constexpr int64_t kGcqNetSide = 32;
constexpr int64_t kGcqNetDim = 128;

struct ConvBnReluImpl : torch::nn::Module {
  ConvBnReluImpl(int64_t in, int64_t out, int64_t stride) {
    conv = register_module(
        "conv", torch::nn::Conv2d(torch::nn::Conv2dOptions(in, out, 3).stride(stride).padding(1).bias(false)));
    bn = register_module("bn", torch::nn::BatchNorm2d(out));
  }
  torch::Tensor forward(const torch::Tensor& x) { return torch::relu(bn(conv(x))); }
  torch::nn::Conv2d conv{nullptr};
  torch::nn::BatchNorm2d bn{nullptr};
};
TORCH_MODULE(ConvBnRelu);

struct GcqNetImpl : torch::nn::Module {
  GcqNetImpl() {
    block1 = register_module("block1", ConvBnRelu(3, 16, 1));
    block2 = register_module("block2", ConvBnRelu(16, 32, 2));
    block3 = register_module("block3", ConvBnRelu(32, 64, 2));
    block4 = register_module("block4", ConvBnRelu(64, kGcqNetDim, 2));
    head = register_module("head", Linear(kGcqNetDim, 10));
  }
  // x (N, 3, 32, 32) in [-1, 1] -> (N, 128)
  torch::Tensor features(const torch::Tensor& x) {
    return block4(block3(block2(block1(x)))).mean({2, 3});  // (N, 128, 4, 4) -> (N, 128)
  }
  torch::Tensor forward(const torch::Tensor& x) { return head(features(x)); }  // (N, 10) logits
  ConvBnRelu block1{nullptr}, block2{nullptr}, block3{nullptr}, block4{nullptr};
  Linear head{nullptr};
};
TORCH_MODULE(GcqNet);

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

const ExtractorSpec kGcqNetSpec = {kGcqNetName, "FD-gcqnet", kGcqNetDim, kGcqNetSide, 256, /*antialias=*/true};
using GcqNetExtractor = NetExtractor<GcqNet>;

// Fashion-MNIST (B, 28, 28) uint8 -> (B, 1, 32, 32) float in [0, 1], padded with background.
torch::Tensor pad_fashion(const torch::Tensor& images) {
  auto x = images.to(torch::kFloat).div(255).unsqueeze(1);
  return torch::constant_pad_nd(x, {2, 2, 2, 2}, 0);
}

// Random tint per image: each channel of one of foreground/background from U(0.6, 1), of the
// other from U(0, 0.4). x (B, 1, H, W) -> (B, 3, H, W).
torch::Tensor colourise(const torch::Tensor& x, at::Generator& gen) {
  const int64_t b = x.size(0);
  auto hi = 0.6 + 0.4 * torch::rand({b, 3, 1, 1}, gen);
  auto lo = 0.4 * torch::rand({b, 3, 1, 1}, gen);
  auto dark_fg = torch::rand({b, 1, 1, 1}, gen) < 0.5;
  auto fg = torch::where(dark_fg, lo, hi), bg = torch::where(dark_fg, hi, lo);
  return bg + (fg - bg) * x;
}

// ---------------------------------------------------------------------------- Inception (pytorch-fid)

constexpr const char* kInceptionName = "inception-v3-fid";
constexpr const char* kInceptionConvert =
    "python3 -c \"import torch; torch.save(dict(torch.load('pt_inception-2015-12-05-6726825d.pth', "
    "map_location='cpu')), 'inception-fid.pt')\"";

// conv (no bias) + BN(eps 0.001) + ReLU, torchvision's BasicConv2d.
struct BasicConvImpl : torch::nn::Module {
  BasicConvImpl(int64_t in, int64_t out, int64_t kh, int64_t kw, int64_t stride, int64_t ph, int64_t pw) {
    conv = register_module("conv", torch::nn::Conv2d(torch::nn::Conv2dOptions(in, out, {kh, kw})
                                                         .stride(stride)
                                                         .padding(torch::ExpandingArray<2>({ph, pw}))
                                                         .bias(false)));
    bn = register_module("bn", torch::nn::BatchNorm2d(torch::nn::BatchNorm2dOptions(out).eps(0.001)));
  }
  torch::Tensor forward(const torch::Tensor& x) { return torch::relu(bn(conv(x))); }
  torch::nn::Conv2d conv{nullptr};
  torch::nn::BatchNorm2d bn{nullptr};
};
TORCH_MODULE(BasicConv);

// Registers a BasicConv under `name` in `m`.
BasicConv conv(torch::nn::Module& m, const std::string& name, int64_t in, int64_t out, int64_t kh, int64_t kw,
               int64_t stride = 1, int64_t ph = 0, int64_t pw = 0) {
  return m.register_module(name, BasicConv(in, out, kh, kw, stride, ph, pw));
}

// TensorFlow's average pool: the padded zeros do not count (pytorch-fid's patch).
torch::Tensor avg_pool_tf(const torch::Tensor& x) {
  namespace F = torch::nn::functional;
  return F::avg_pool2d(x, F::AvgPool2dFuncOptions(3).stride(1).padding(1).count_include_pad(false));
}

torch::Tensor max_pool(const torch::Tensor& x, int64_t stride, int64_t pad) {
  return torch::max_pool2d(x, {3, 3}, {stride, stride}, {pad, pad});
}

struct InceptionAImpl : torch::nn::Module {  // FIDInceptionA
  InceptionAImpl(int64_t in, int64_t pool_features) {
    b1 = conv(*this, "branch1x1", in, 64, 1, 1);
    b5_1 = conv(*this, "branch5x5_1", in, 48, 1, 1);
    b5_2 = conv(*this, "branch5x5_2", 48, 64, 5, 5, 1, 2, 2);
    b3_1 = conv(*this, "branch3x3dbl_1", in, 64, 1, 1);
    b3_2 = conv(*this, "branch3x3dbl_2", 64, 96, 3, 3, 1, 1, 1);
    b3_3 = conv(*this, "branch3x3dbl_3", 96, 96, 3, 3, 1, 1, 1);
    pool = conv(*this, "branch_pool", in, pool_features, 1, 1);
  }
  torch::Tensor forward(const torch::Tensor& x) {
    return torch::cat({b1(x), b5_2(b5_1(x)), b3_3(b3_2(b3_1(x))), pool(avg_pool_tf(x))}, 1);
  }
  BasicConv b1{nullptr}, b5_1{nullptr}, b5_2{nullptr}, b3_1{nullptr}, b3_2{nullptr}, b3_3{nullptr}, pool{nullptr};
};
TORCH_MODULE(InceptionA);

struct InceptionBImpl : torch::nn::Module {  // torchvision's InceptionB (grid reduction 35 -> 17)
  explicit InceptionBImpl(int64_t in) {
    b3 = conv(*this, "branch3x3", in, 384, 3, 3, 2);
    d1 = conv(*this, "branch3x3dbl_1", in, 64, 1, 1);
    d2 = conv(*this, "branch3x3dbl_2", 64, 96, 3, 3, 1, 1, 1);
    d3 = conv(*this, "branch3x3dbl_3", 96, 96, 3, 3, 2);
  }
  torch::Tensor forward(const torch::Tensor& x) { return torch::cat({b3(x), d3(d2(d1(x))), max_pool(x, 2, 0)}, 1); }
  BasicConv b3{nullptr}, d1{nullptr}, d2{nullptr}, d3{nullptr};
};
TORCH_MODULE(InceptionB);

struct InceptionCImpl : torch::nn::Module {  // FIDInceptionC
  InceptionCImpl(int64_t in, int64_t c7) {
    b1 = conv(*this, "branch1x1", in, 192, 1, 1);
    s1 = conv(*this, "branch7x7_1", in, c7, 1, 1);
    s2 = conv(*this, "branch7x7_2", c7, c7, 1, 7, 1, 0, 3);
    s3 = conv(*this, "branch7x7_3", c7, 192, 7, 1, 1, 3, 0);
    d1 = conv(*this, "branch7x7dbl_1", in, c7, 1, 1);
    d2 = conv(*this, "branch7x7dbl_2", c7, c7, 7, 1, 1, 3, 0);
    d3 = conv(*this, "branch7x7dbl_3", c7, c7, 1, 7, 1, 0, 3);
    d4 = conv(*this, "branch7x7dbl_4", c7, c7, 7, 1, 1, 3, 0);
    d5 = conv(*this, "branch7x7dbl_5", c7, 192, 1, 7, 1, 0, 3);
    pool = conv(*this, "branch_pool", in, 192, 1, 1);
  }
  torch::Tensor forward(const torch::Tensor& x) {
    return torch::cat({b1(x), s3(s2(s1(x))), d5(d4(d3(d2(d1(x))))), pool(avg_pool_tf(x))}, 1);
  }
  BasicConv b1{nullptr}, s1{nullptr}, s2{nullptr}, s3{nullptr}, d1{nullptr}, d2{nullptr}, d3{nullptr}, d4{nullptr},
      d5{nullptr}, pool{nullptr};
};
TORCH_MODULE(InceptionC);

struct InceptionDImpl : torch::nn::Module {  // torchvision's InceptionD (grid reduction 17 -> 8)
  explicit InceptionDImpl(int64_t in) {
    a1 = conv(*this, "branch3x3_1", in, 192, 1, 1);
    a2 = conv(*this, "branch3x3_2", 192, 320, 3, 3, 2);
    s1 = conv(*this, "branch7x7x3_1", in, 192, 1, 1);
    s2 = conv(*this, "branch7x7x3_2", 192, 192, 1, 7, 1, 0, 3);
    s3 = conv(*this, "branch7x7x3_3", 192, 192, 7, 1, 1, 3, 0);
    s4 = conv(*this, "branch7x7x3_4", 192, 192, 3, 3, 2);
  }
  torch::Tensor forward(const torch::Tensor& x) {
    return torch::cat({a2(a1(x)), s4(s3(s2(s1(x)))), max_pool(x, 2, 0)}, 1);
  }
  BasicConv a1{nullptr}, a2{nullptr}, s1{nullptr}, s2{nullptr}, s3{nullptr}, s4{nullptr};
};
TORCH_MODULE(InceptionD);

struct InceptionEImpl : torch::nn::Module {  // FIDInceptionE_1 (avg pool) / FIDInceptionE_2 (max pool)
  InceptionEImpl(int64_t in, bool max_pool_branch) : max_pool_branch_(max_pool_branch) {
    b1 = conv(*this, "branch1x1", in, 320, 1, 1);
    t1 = conv(*this, "branch3x3_1", in, 384, 1, 1);
    t2a = conv(*this, "branch3x3_2a", 384, 384, 1, 3, 1, 0, 1);
    t2b = conv(*this, "branch3x3_2b", 384, 384, 3, 1, 1, 1, 0);
    d1 = conv(*this, "branch3x3dbl_1", in, 448, 1, 1);
    d2 = conv(*this, "branch3x3dbl_2", 448, 384, 3, 3, 1, 1, 1);
    d3a = conv(*this, "branch3x3dbl_3a", 384, 384, 1, 3, 1, 0, 1);
    d3b = conv(*this, "branch3x3dbl_3b", 384, 384, 3, 1, 1, 1, 0);
    pool = conv(*this, "branch_pool", in, 192, 1, 1);
  }
  torch::Tensor forward(const torch::Tensor& x) {
    auto t = t1(x);
    auto d = d2(d1(x));
    auto p = max_pool_branch_ ? max_pool(x, 1, 1) : avg_pool_tf(x);
    return torch::cat({b1(x), t2a(t), t2b(t), d3a(d), d3b(d), pool(p)}, 1);
  }
  bool max_pool_branch_;
  BasicConv b1{nullptr}, t1{nullptr}, t2a{nullptr}, t2b{nullptr}, d1{nullptr}, d2{nullptr}, d3a{nullptr},
      d3b{nullptr}, pool{nullptr};
};
TORCH_MODULE(InceptionE);

struct InceptionFidImpl : torch::nn::Module {
  InceptionFidImpl() {
    c1a = conv(*this, "Conv2d_1a_3x3", 3, 32, 3, 3, 2);
    c2a = conv(*this, "Conv2d_2a_3x3", 32, 32, 3, 3);
    c2b = conv(*this, "Conv2d_2b_3x3", 32, 64, 3, 3, 1, 1, 1);
    c3b = conv(*this, "Conv2d_3b_1x1", 64, 80, 1, 1);
    c4a = conv(*this, "Conv2d_4a_3x3", 80, 192, 3, 3);
    m5b = register_module("Mixed_5b", InceptionA(192, 32));
    m5c = register_module("Mixed_5c", InceptionA(256, 64));
    m5d = register_module("Mixed_5d", InceptionA(288, 64));
    m6a = register_module("Mixed_6a", InceptionB(288));
    m6b = register_module("Mixed_6b", InceptionC(768, 128));
    m6c = register_module("Mixed_6c", InceptionC(768, 160));
    m6d = register_module("Mixed_6d", InceptionC(768, 160));
    m6e = register_module("Mixed_6e", InceptionC(768, 192));
    m7a = register_module("Mixed_7a", InceptionD(768));
    m7b = register_module("Mixed_7b", InceptionE(1280, false));
    m7c = register_module("Mixed_7c", InceptionE(2048, true));
    fc = register_module("fc", Linear(2048, 1008));  // in the checkpoint; unused for features
  }
  // x (N, 3, 299, 299) in [-1, 1] -> (N, 2048)
  torch::Tensor features(const torch::Tensor& x) {
    auto h = max_pool(c2b(c2a(c1a(x))), 2, 0);  // (N, 64, 73, 73)
    h = max_pool(c4a(c3b(h)), 2, 0);            // (N, 192, 35, 35)
    h = m5d(m5c(m5b(h)));                       // (N, 288, 35, 35)
    h = m6e(m6d(m6c(m6b(m6a(h)))));             // (N, 768, 17, 17)
    h = m7c(m7b(m7a(h)));                       // (N, 2048, 8, 8)
    return h.mean({2, 3});                      // (N, 2048)
  }
  BasicConv c1a{nullptr}, c2a{nullptr}, c2b{nullptr}, c3b{nullptr}, c4a{nullptr};
  InceptionA m5b{nullptr}, m5c{nullptr}, m5d{nullptr};
  InceptionB m6a{nullptr};
  InceptionC m6b{nullptr}, m6c{nullptr}, m6d{nullptr}, m6e{nullptr};
  InceptionD m7a{nullptr};
  InceptionE m7b{nullptr}, m7c{nullptr};
  Linear fc{nullptr};
};
TORCH_MODULE(InceptionFid);

// As pytorch-fid: no antialiasing when resizing to 299.
const ExtractorSpec kInceptionSpec = {kInceptionName, "FID", 2048, 299, 32, /*antialias=*/false};
using InceptionExtractor = NetExtractor<InceptionFid>;

std::vector<char> read_bytes(const std::string& path, const char* op) {
  std::ifstream f(path, std::ios::binary);
  GCQ_CHECK(f.good(), op, path << ": cannot open for reading");
  return std::vector<char>((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

// ---------------------------------------------------------------------------- gcqnet file

torch::Tensor eval_accuracy_batch(GcqNet& net, const torch::Tensor& images) {  // (B, 28, 28) uint8 -> (B,) argmax
  auto x = pad_fashion(images).expand({-1, 3, -1, -1}) * 2 - 1;
  return net->forward(x).argmax(1);
}

void save_gcqnet(const std::string& path, GcqNet& net, const nlohmann::json& train) {
  torch::serialize::OutputArchive archive;
  for (const auto& p : net->named_parameters()) archive.write(p.key(), p.value().detach());
  for (const auto& b : net->named_buffers()) archive.write(b.key(), b.value().detach(), /*is_buffer=*/true);
  archive.write("gcq.format", string_tensor(kGcqNetName));
  archive.write("gcq.train", string_tensor(train.dump()));
  atomic_write_file(path, [&](const std::string& tmp) {
    try {
      archive.save_to(tmp);
    } catch (const c10::Error& e) {
      fail("gcq::train_gcqnet", path + ": write failed: " + first_line(e.what_without_backtrace()));
    }
  });
}

}  // namespace

// ---------------------------------------------------------------------------- FD

FeatureStats feature_stats(const torch::Tensor& feats) {
  check_feature_matrix(feats, "gcq::feature_stats", "features");
  return stats_of(feats);
}

double frechet_distance(const FeatureStats& a, const FeatureStats& b) {
  const char* op = "gcq::frechet_distance";
  check_stats(a, op, "set a");
  check_stats(b, op, "set b");
  GCQ_CHECK(a.mean.size(0) == b.mean.size(0), op,
            "expected the same feature count F in both sets, got " << a.mean.size(0) << " and " << b.mean.size(0));
  auto mu_a = a.mean.to(torch::kDouble), mu_b = b.mean.to(torch::kDouble);
  auto s_a = a.cov.to(torch::kDouble), s_b = b.cov.to(torch::kDouble);
  const double dmu = (mu_a - mu_b).pow(2).sum().item<double>();
  auto r = sqrt_psd(s_a);
  auto m = r.mm(s_b).mm(r);  // (F, F), symmetric PSD up to round-off
  m = (m + m.t()) / 2;
  const double tr_sqrt = torch::linalg_eigvalsh(m).clamp_min(0).sqrt().sum().item<double>();
  const double fd = dmu + s_a.trace().item<double>() + s_b.trace().item<double>() - 2 * tr_sqrt;
  return std::max(0.0, fd);
}

double frechet_distance(const torch::Tensor& a, const torch::Tensor& b) {
  const char* op = "gcq::frechet_distance";
  check_feature_pair(a, b, op, "set a", "set b");
  return frechet_distance(stats_of(a), stats_of(b));
}

// ---------------------------------------------------------------------------- KID

double mmd2_polynomial(const torch::Tensor& x, const torch::Tensor& y) {
  const char* op = "gcq::mmd2_polynomial";
  check_feature_pair(x, y, op, "x", "y");
  auto xd = x.to(torch::kDouble), yd = y.to(torch::kDouble);
  const double f = static_cast<double>(x.size(1));
  const double m = static_cast<double>(x.size(0)), n = static_cast<double>(y.size(0));
  auto kernel = [&](const torch::Tensor& p, const torch::Tensor& q) { return (p.mm(q.t()) / f + 1).pow(3); };
  auto kxx = kernel(xd, xd), kyy = kernel(yd, yd);  // (m, m), (n, n)
  const double sxx = (kxx.sum() - kxx.diagonal().sum()).item<double>();
  const double syy = (kyy.sum() - kyy.diagonal().sum()).item<double>();
  const double sxy = kernel(xd, yd).sum().item<double>();  // (m, n)
  return sxx / (m * (m - 1)) + syy / (n * (n - 1)) - 2 * sxy / (m * n);
}

KidResult kernel_inception_distance(const torch::Tensor& a, const torch::Tensor& b, int64_t subsets,
                                    int64_t subset_size, uint64_t seed) {
  const char* op = "gcq::kernel_inception_distance";
  check_feature_pair(a, b, op, "set a", "set b");
  GCQ_CHECK(subsets >= 1, op, "subsets = " << subsets << ", expected >= 1");
  GCQ_CHECK(subset_size >= 2, op, "subset_size = " << subset_size << ", expected >= 2");
  KidResult r;
  r.subsets = subsets;
  r.subset_size = std::min({subset_size, a.size(0), b.size(0)});
  auto ad = a.to(torch::kDouble), bd = b.to(torch::kDouble);
  auto gen = at::detail::createCPUGenerator(seed);
  std::vector<double> mmd;
  for (int64_t s = 0; s < subsets; ++s) {
    auto ia = torch::randperm(a.size(0), gen, torch::kLong).slice(0, 0, r.subset_size);
    auto ib = torch::randperm(b.size(0), gen, torch::kLong).slice(0, 0, r.subset_size);
    mmd.push_back(mmd2_polynomial(ad.index_select(0, ia), bd.index_select(0, ib)));
  }
  double sum = 0;
  for (double v : mmd) sum += v;
  r.mean = sum / subsets;
  double var = 0;
  for (double v : mmd) var += (v - r.mean) * (v - r.mean);
  r.std = std::sqrt(var / subsets);
  return r;
}

// ---------------------------------------------------------------------------- extractors

FeatureExtractor::~FeatureExtractor() = default;

const std::vector<FeatureNetInfo>& feature_net_registry() {
  static const std::vector<FeatureNetInfo> registry = {
      {"gcqnet", "gcqnet-v1: the project's own Fashion-MNIST classifier (FD-gcqnet; trained on first use)", load_gcqnet,
       make_gcqnet},
      {"inception", "pytorch-fid's InceptionV3 (real FID, from a weights file the user brings)", load_inception,
       make_inception},
  };
  return registry;
}

const std::vector<std::string>& feature_extractor_names() {
  static const auto names = entry_names(feature_net_registry());
  return names;
}

std::unique_ptr<FeatureExtractor> load_feature_extractor(const std::string& name, const std::string& path) {
  if (const auto* f = find_entry(feature_net_registry(), name)) return f->load(path);
  const std::string known = join_names(feature_extractor_names());
  fail("gcq::load_feature_extractor", "unknown feature network '" + name + "', expected one of: " + known);
}

std::unique_ptr<FeatureExtractor> make_gcqnet(uint64_t seed) {
  torch::manual_seed(seed);
  return std::make_unique<GcqNetExtractor>(GcqNet(), kGcqNetSpec);
}

std::unique_ptr<FeatureExtractor> make_inception(uint64_t seed) {
  torch::manual_seed(seed);
  InceptionFid net;
  // Variance-preserving init so that random features are O(1) rather than vanishing
  // through ~50 layers (LibTorch's default conv init shrinks the signal at every layer).
  torch::NoGradGuard no_grad;
  for (auto& p : net->named_parameters())
    if (ends_with(p.key(), "conv.weight"))
      torch::nn::init::kaiming_normal_(p.value(), 0, torch::kFanIn, torch::kReLU);
  return std::make_unique<InceptionExtractor>(net, kInceptionSpec);
}

// ---------------------------------------------------------------------------- gcqnet training and files

std::string weights_checksum(torch::nn::Module& module) {
  std::vector<std::pair<std::string, torch::Tensor>> named;
  for (const auto& p : module.named_parameters()) named.emplace_back(p.key(), p.value());
  for (const auto& b : module.named_buffers()) named.emplace_back(b.key(), b.value());
  std::sort(named.begin(), named.end(), [](const auto& x, const auto& y) { return x.first < y.first; });
  uint64_t h = 14695981039346656037ull;  // FNV-1a 64 offset basis
  auto mix = [&](const uint8_t* p, size_t n) {
    for (size_t i = 0; i < n; ++i) {
      h ^= p[i];
      h *= 1099511628211ull;  // FNV-1a 64 prime
    }
  };
  for (const auto& [name, t] : named) {
    mix(reinterpret_cast<const uint8_t*>(name.data()), name.size());
    auto c = t.detach().cpu().contiguous();
    mix(static_cast<const uint8_t*>(c.data_ptr()), c.nbytes());
  }
  char buf[17];
  std::snprintf(buf, sizeof buf, "%016llx", static_cast<unsigned long long>(h));
  return buf;
}

GcqNetTrainReport train_gcqnet(const std::string& out_path, const GcqNetTrainOptions& o) {
  const char* op = "gcq::train_gcqnet";
  GCQ_CHECK(o.epochs >= 1, op, "epochs = " << o.epochs << ", expected >= 1");
  GCQ_CHECK(o.batch >= 1, op, "batch = " << o.batch << ", expected >= 1");
  GCQ_CHECK(o.lr > 0 && std::isfinite(o.lr), op, "lr = " << o.lr << ", expected a positive number");
  GCQ_CHECK(o.limit >= 0, op, "limit = " << o.limit << ", expected >= 0 (0: all images)");
  GCQ_CHECK(!out_path.empty(), op, "no output path given");
  const auto train = load_fashion_mnist(o.data_dir, "train", o.limit);
  const auto test = load_fashion_mnist(o.data_dir, "t10k", o.limit);

  // Training needs autograd even when the caller evaluates under a NoGradGuard (gcq eval
  // trains this network on first use from inside its evaluation).
  torch::AutoGradMode enable_grad(true);
  const auto t0 = std::chrono::steady_clock::now();
  torch::manual_seed(o.seed);
  GcqNet net;
  auto gen = at::detail::createCPUGenerator(o.seed);
  torch::optim::Adam optimizer(net->parameters(), torch::optim::AdamOptions(o.lr));
  const int64_t n = train.images.size(0);
  const int64_t steps_per_epoch = (n + o.batch - 1) / o.batch;
  ProgressBar bar(o.epochs * steps_per_epoch);
  int64_t step = 0;
  net->train();
  for (int64_t epoch = 0; epoch < o.epochs; ++epoch) {
    auto order = torch::randperm(n, gen, torch::kLong);
    for (int64_t i = 0; i < n; i += o.batch) {
      auto idx = order.slice(0, i, std::min(i + o.batch, n));
      auto x = colourise(pad_fashion(train.images.index_select(0, idx)), gen);  // (B, 3, 32, 32)
      auto flip = torch::rand({x.size(0), 1, 1, 1}, gen) < 0.5;
      x = torch::where(flip, x.flip({3}), x) * 2 - 1;
      auto loss = torch::nn::functional::cross_entropy(net->forward(x), train.labels.index_select(0, idx));
      const double lr = o.lr * 0.5 * (1 + std::cos(M_PI * step / static_cast<double>(o.epochs * steps_per_epoch)));
      for (auto& group : optimizer.param_groups()) static_cast<torch::optim::AdamOptions&>(group.options()).lr(lr);
      optimizer.zero_grad();
      loss.backward();
      optimizer.step();
      ++step;
      char stats[64];
      std::snprintf(stats, sizeof stats, "epoch %ld loss %.4f", static_cast<long>(epoch + 1), loss.item<double>());
      bar.update(step, stats, static_cast<double>(idx.size(0)));
    }
  }
  bar.finish();

  net->eval();
  int64_t correct = 0;
  {
    torch::NoGradGuard no_grad;
    for (int64_t i = 0; i < test.images.size(0); i += 256) {
      const int64_t j = std::min(i + 256, test.images.size(0));
      auto pred = eval_accuracy_batch(net, test.images.slice(0, i, j));
      correct += (pred == test.labels.slice(0, i, j)).sum().item<int64_t>();
    }
  }
  GcqNetTrainReport report;
  report.test_accuracy = static_cast<double>(correct) / static_cast<double>(test.images.size(0));
  report.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  report.checksum = weights_checksum(*net);
  nlohmann::json info = {{"format", kGcqNetName},
                         {"epochs", o.epochs},
                         {"batch", o.batch},
                         {"lr", o.lr},
                         {"seed", o.seed},
                         {"limit", o.limit},
                         {"train_images", n},
                         {"test_images", test.images.size(0)},
                         {"test_accuracy", report.test_accuracy},
                         {"seconds", report.seconds},
                         {"threads", at::get_num_threads()},
                         {"checksum", report.checksum}};
  save_gcqnet(out_path, net, info);
  return report;
}

std::unique_ptr<FeatureExtractor> load_gcqnet(const std::string& path) {
  const char* op = "gcq::load_gcqnet";
  GCQ_CHECK(file_exists(path), op,
            path << ": no such file; make it with `gcq featnet --out " << path
                 << "` (trains gcqnet-v1 on Fashion-MNIST, a few minutes on CPU)");
  check_zip_archive(path, op, "gcqnet file (remake it with `gcq featnet --out " + path + "`)");
  torch::serialize::InputArchive archive;
  try {
    archive.load_from(path);
  } catch (const c10::Error& e) {
    fail(op, path + ": not a gcqnet file, or truncated/corrupt (" + first_line(e.what_without_backtrace()) +
                 "); remake it with `gcq featnet --out " + path + "`");
  }
  torch::Tensor format, train;
  GCQ_CHECK(archive.try_read("gcq.format", format), op,
            path << ": not a gcqnet file (no 'gcq.format' entry; a gcq checkpoint or another archive?)");
  const std::string fmt = tensor_string(format);
  GCQ_CHECK(fmt == kGcqNetName, op, path << ": format '" << fmt << "', expected '" << kGcqNetName << "'");
  GcqNet net;
  torch::NoGradGuard no_grad;
  auto restore = [&](const std::string& name, torch::Tensor& target, bool buffer) {
    torch::Tensor saved;
    GCQ_CHECK(archive.try_read(name, saved, buffer), op, path << ": missing tensor '" << name << "'");
    GCQ_CHECK(saved.sizes() == target.sizes(), op,
              path << ": tensor '" << name << "' is " << shape_str(saved.sizes()) << ", gcqnet-v1 expects "
                   << shape_str(target.sizes()));
    target.copy_(saved);
  };
  for (auto& p : net->named_parameters()) restore(p.key(), p.value(), false);
  for (auto& b : net->named_buffers()) restore(b.key(), b.value(), true);
  if (archive.try_read("gcq.train", train)) {
    const auto info = nlohmann::json::parse(tensor_string(train), nullptr, /*allow_exceptions=*/false);
    if (info.is_object() && info.contains("checksum")) {
      const std::string want = info["checksum"].get<std::string>(), got = weights_checksum(*net);
      GCQ_CHECK(want == got, op, path << ": weights checksum " << got << ", the file says " << want << " (corrupt file)");
    }
  }
  return std::make_unique<GcqNetExtractor>(net, kGcqNetSpec);
}

// ---------------------------------------------------------------------------- Inception files

void save_state_dict(const std::string& path, torch::nn::Module& module) {
  c10::Dict<std::string, at::Tensor> dict;
  for (const auto& p : module.named_parameters()) dict.insert(p.key(), p.value().detach());
  for (const auto& b : module.named_buffers()) dict.insert(b.key(), b.value().detach());
  const std::vector<char> bytes = torch::pickle_save(c10::IValue(dict));
  atomic_write(path, [&](std::ostream& f) { f.write(bytes.data(), static_cast<std::streamsize>(bytes.size())); });
}

std::unique_ptr<FeatureExtractor> load_inception(const std::string& path) {
  const char* op = "gcq::load_inception";
  GCQ_CHECK(file_exists(path), op,
            path << ": no such file; FID needs pytorch-fid's Inception weights (pt_inception-2015-12-05-6726825d.pth), "
                    "converted once with: "
                 << kInceptionConvert);
  // A legacy-format (pre-1.6) file is no zip archive, and LibTorch's reader would read past the
  // end of its buffer looking for one (found by AddressSanitizer): refused first.
  // The archive check's own message (what is wrong, which member) stays; the hint follows it.
  try {
    check_zip_archive(path, op, "torch.save zip archive");
  } catch (const Error& e) {
    throw Error(std::string(e.what()) + "; a legacy-format (pre-1.6, non-zip) file needs converting once: " +
                kInceptionConvert);
  }
  const std::vector<char> bytes = read_bytes(path, op);
  c10::IValue value;
  try {
    value = torch::pickle_load(bytes);
  } catch (const std::exception& e) {
    std::string why = e.what();
    if (auto* ce = dynamic_cast<const c10::Error*>(&e)) why = ce->what_without_backtrace();
    fail(op, path + ": cannot read it as a torch.save zip archive of a plain dict (" + first_line(why) +
                 "); a state_dict() (an OrderedDict) or a legacy-format (pre-1.6, non-zip) file "
                 "needs converting once: " + kInceptionConvert);
  }
  GCQ_CHECK(value.isGenericDict(), op, path << ": expected a dict of name -> tensor, got " << value.tagKind());
  std::map<std::string, torch::Tensor> saved;
  for (const auto& entry : value.toGenericDict()) {
    GCQ_CHECK(entry.key().isString(), op, path << ": a key is " << entry.key().tagKind() << ", expected a string");
    const std::string key = entry.key().toStringRef();
    GCQ_CHECK(entry.value().isTensor(), op, path << ": '" << key << "' is " << entry.value().tagKind() << ", expected a tensor");
    saved[key] = entry.value().toTensor();
  }

  InceptionFid net;
  std::set<std::string> known;
  for (const auto& p : net->named_parameters()) known.insert(p.key());
  for (const auto& b : net->named_buffers()) known.insert(b.key());
  for (const auto& [key, t] : saved)
    GCQ_CHECK(known.count(key), op,
              path << ": unexpected key '" << key << "' (shape " << shape_str(t.sizes())
                   << "); pytorch-fid's FID Inception has no such tensor (torchvision's inception_v3 weights are a different network)");
  torch::NoGradGuard no_grad;
  auto restore = [&](const std::string& name, torch::Tensor& target) {
    auto it = saved.find(name);
    if (it == saved.end()) {
      GCQ_CHECK(ends_with(name, "num_batches_tracked"), op,
                path << ": missing key '" << name << "' (shape " << shape_str(target.sizes())
                     << "); is this pytorch-fid's pt_inception-2015-12-05 state dict?");
      return;
    }
    GCQ_CHECK(it->second.sizes() == target.sizes(), op,
              path << ": key '" << name << "' has shape " << shape_str(it->second.sizes()) << ", expected "
                   << shape_str(target.sizes()));
    target.copy_(it->second);
  };
  for (auto& p : net->named_parameters()) restore(p.key(), p.value());
  for (auto& b : net->named_buffers()) restore(b.key(), b.value());
  return std::make_unique<InceptionExtractor>(net, kInceptionSpec);
}

}  // namespace gcq
