// Frechet distance, KID, and the registry of feature networks (gcqnet.cpp: gcqnet-v2,
// inception.cpp: pytorch-fid's InceptionV3). See features.h for the definitions and decisions.
#include "gcq/eval/features.h"

#include <algorithm>
#include <cmath>

#include "gcq/core/common.h"
#include "extractor.h"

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

}  // namespace

namespace detail {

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

}  // namespace detail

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
      {"gcqnet", "gcqnet-v2: the project's own Fashion-MNIST classifier (FD-gcqnet; trained on first use)", load_gcqnet,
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

}  // namespace gcq
