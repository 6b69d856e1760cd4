// Tests of the feature-distribution metrics: FD against hand cases and a Denman-Beavers
// reference, KID against a double-loop reference, the extractor conformance loop, Fashion-MNIST
// reading, gcqnet training plumbing (a tiny run) and Inception state-dict loading (random
// weights: shapes and plumbing only, nothing about real FID values).
#include <zlib.h>

#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>

#include "gcq/core/io.h"
#include "gcq/eval/features.h"
#include "test_util.h"

using gcq::test::error_of;

namespace {

const std::string kFashionDir = "/usr/share/datasets/fashion-mnist";

bool have_fashion() { return gcq::file_exists(kFashionDir + "/train-images-idx3-ubyte.gz"); }

#define SKIP_WITHOUT_FASHION()                                                                       \
  do {                                                                                               \
    if (!have_fashion()) GTEST_SKIP() << "Fashion-MNIST missing: apt-get install dataset-fashion-mnist"; \
  } while (0)

// Loop-based mean and unbiased covariance, float64.
gcq::FeatureStats slow_stats(const torch::Tensor& x) {
  auto xd = x.to(torch::kDouble);
  const int64_t n = xd.size(0), f = xd.size(1);
  auto acc = xd.accessor<double, 2>();
  gcq::FeatureStats s;
  s.n = n;
  s.mean = torch::zeros({f}, torch::kDouble);
  s.cov = torch::zeros({f, f}, torch::kDouble);
  auto m = s.mean.accessor<double, 1>();
  auto c = s.cov.accessor<double, 2>();
  for (int64_t j = 0; j < f; ++j) {
    for (int64_t i = 0; i < n; ++i) m[j] += acc[i][j];
    m[j] /= n;
  }
  for (int64_t j = 0; j < f; ++j)
    for (int64_t k = 0; k < f; ++k) {
      for (int64_t i = 0; i < n; ++i) c[j][k] += (acc[i][j] - m[j]) * (acc[i][k] - m[k]);
      c[j][k] /= (n - 1);
    }
  return s;
}

// tr(sqrtm(A)) for A = S_a S_b by the Denman-Beavers iteration (a different algorithm from the
// product path's eigendecompositions): Y -> A^1/2, Z -> A^-1/2.
double trace_sqrtm_db(const torch::Tensor& a) {
  auto y = a.clone(), z = torch::eye(a.size(0), torch::kDouble);
  for (int it = 0; it < 100; ++it) {
    auto yi = torch::linalg_inv(y), zi = torch::linalg_inv(z);
    y = (y + zi) / 2;
    z = (z + yi) / 2;
  }
  return y.trace().item<double>();
}

double slow_fd(const gcq::FeatureStats& a, const gcq::FeatureStats& b) {
  const double dmu = (a.mean - b.mean).pow(2).sum().item<double>();
  return dmu + a.cov.trace().item<double>() + b.cov.trace().item<double>() - 2 * trace_sqrtm_db(a.cov.mm(b.cov));
}

torch::Tensor random_spd(int64_t f, double jitter) {
  auto q = torch::randn({f, f}, torch::kDouble);
  return q.mm(q.t()) / f + jitter * torch::eye(f, torch::kDouble);
}

gcq::FeatureStats make_stats(const torch::Tensor& mean, const torch::Tensor& cov) {
  gcq::FeatureStats s;
  s.mean = mean.to(torch::kDouble);
  s.cov = cov.to(torch::kDouble);
  s.n = 100;
  return s;
}

// Slow unbiased MMD^2, polynomial kernel, by double loops.
double slow_mmd2(const torch::Tensor& x, const torch::Tensor& y) {
  auto xd = x.to(torch::kDouble), yd = y.to(torch::kDouble);
  const int64_t m = xd.size(0), n = yd.size(0), f = xd.size(1);
  auto k = [&](const torch::Tensor& p, int64_t i, const torch::Tensor& q, int64_t j) {
    double dot = 0;
    for (int64_t d = 0; d < f; ++d) dot += p[i][d].item<double>() * q[j][d].item<double>();
    return std::pow(dot / f + 1, 3);
  };
  double sxx = 0, syy = 0, sxy = 0;
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < m; ++j)
      if (i != j) sxx += k(xd, i, xd, j);
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j < n; ++j)
      if (i != j) syy += k(yd, i, yd, j);
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < n; ++j) sxy += k(xd, i, yd, j);
  return sxx / (m * (m - 1.0)) + syy / (n * (n - 1.0)) - 2 * sxy / (double(m) * n);
}

void write_gz(const std::string& path, const std::vector<uint8_t>& bytes) {
  gzFile f = gzopen(path.c_str(), "wb");
  ASSERT_NE(f, nullptr);
  ASSERT_EQ(gzwrite(f, bytes.data(), static_cast<unsigned>(bytes.size())), static_cast<int>(bytes.size()));
  gzclose(f);
}

std::vector<uint8_t> idx_header(uint32_t magic, const std::vector<uint32_t>& dims) {
  std::vector<uint8_t> out;
  auto put = [&](uint32_t v) {
    for (int s = 24; s >= 0; s -= 8) out.push_back(static_cast<uint8_t>(v >> s));
  };
  put(magic);
  for (uint32_t d : dims) put(d);
  return out;
}

// A python3 that imports torch, or "" (the Python interoperability test skips then).
std::string python_with_torch() {
  for (const char* py : {"/usr/bin/python3", "python3"}) {
    const std::string cmd = std::string(py) + " -c 'import torch' >/dev/null 2>&1";
    if (std::system(cmd.c_str()) == 0) return py;
  }
  return "";
}

// Fashion-MNIST images as the networks see them: (N, 3, 32, 32) gray in [0, 1].
torch::Tensor fashion_rgb(const torch::Tensor& images) {
  auto x = images.to(torch::kFloat).div(255).unsqueeze(1);
  return torch::constant_pad_nd(x, {2, 2, 2, 2}, 0).expand({-1, 3, -1, -1}).contiguous();
}

}  // namespace

// ---------------------------------------------------------------------------- FD

TEST(FrechetTest, StatsMatchLoops) {
  torch::manual_seed(1);
  auto x = torch::randn({13, 5}) * 3 + 1;
  auto fast = gcq::feature_stats(x), slow = slow_stats(x);
  EXPECT_EQ(fast.n, 13);
  EXPECT_EQ(fast.mean.scalar_type(), torch::kDouble);
  EXPECT_TRUE(torch::allclose(fast.mean, slow.mean, 1e-12, 1e-12));
  EXPECT_TRUE(torch::allclose(fast.cov, slow.cov, 1e-12, 1e-12));
}

TEST(FrechetTest, OneDimensionalGaussians) {
  // Samples standardised exactly, so the sample statistics are the intended ones.
  torch::manual_seed(2);
  auto z = torch::randn({500, 1}, torch::kDouble);
  z = (z - z.mean()) / z.std();  // unbiased std 1
  const double m1 = 0.5, s1 = 2.0, m2 = -1.0, s2 = 0.7;
  const double want = (m1 - m2) * (m1 - m2) + (s1 - s2) * (s1 - s2);
  EXPECT_NEAR(gcq::frechet_distance(m1 + s1 * z, m2 + s2 * z), want, 1e-9);
  auto scalar = [](double v) { return torch::full({1}, v, torch::kDouble); };
  auto a = make_stats(scalar(m1), scalar(s1 * s1).view({1, 1})), b = make_stats(scalar(m2), scalar(s2 * s2).view({1, 1}));
  EXPECT_NEAR(gcq::frechet_distance(a, b), want, 1e-12);
}

TEST(FrechetTest, DiagonalCovariances) {
  auto va = torch::tensor({1.0, 4.0, 0.25, 9.0}, torch::kDouble), vb = torch::tensor({2.0, 1.0, 0.25, 0.0}, torch::kDouble);
  auto ma = torch::tensor({0.0, 1.0, 2.0, 3.0}, torch::kDouble), mb = torch::tensor({1.0, 1.0, 0.0, 3.0}, torch::kDouble);
  const double want = (ma - mb).pow(2).sum().item<double>() + (va.sqrt() - vb.sqrt()).pow(2).sum().item<double>();
  EXPECT_NEAR(gcq::frechet_distance(make_stats(ma, torch::diag(va)), make_stats(mb, torch::diag(vb))), want, 1e-10);
}

TEST(FrechetTest, MatchesDenmanBeaversReference) {
  torch::manual_seed(3);
  for (int64_t f : {1, 3, 8, 20}) {
    auto a = make_stats(torch::randn({f}, torch::kDouble), random_spd(f, 0.1));
    auto b = make_stats(torch::randn({f}, torch::kDouble), random_spd(f, 0.05));
    const double fast = gcq::frechet_distance(a, b), slow = slow_fd(a, b);
    EXPECT_NEAR(fast, slow, 1e-8 * (1 + std::abs(slow))) << "F = " << f;
  }
}

TEST(FrechetTest, SameSetIsZeroAndSymmetric) {
  torch::manual_seed(4);
  for (auto shape : {std::vector<int64_t>{300, 16}, std::vector<int64_t>{10, 32}}) {  // full rank, rank-deficient
    auto x = torch::randn(shape) * torch::rand({shape[1]}) * 5;
    const double scale = gcq::feature_stats(x).cov.trace().item<double>();
    EXPECT_LE(gcq::frechet_distance(x, x), 1e-6 * scale) << "N = " << shape[0];
  }
  auto a = torch::randn({50, 6}), b = torch::randn({70, 6}) * 2 + 0.3;
  const double ab = gcq::frechet_distance(a, b), ba = gcq::frechet_distance(b, a);
  EXPECT_GT(ab, 0);
  EXPECT_NEAR(ab, ba, 1e-9 * ab);
}

TEST(FrechetTest, TranslationOnly) {
  torch::manual_seed(5);
  auto x = torch::randn({200, 7}, torch::kDouble);
  auto delta = torch::randn({7}, torch::kDouble);
  const double want = delta.pow(2).sum().item<double>();
  EXPECT_NEAR(gcq::frechet_distance(x, x + delta), want, 1e-7 * (1 + want));
}

TEST(FrechetTest, Errors) {
  auto ok = torch::randn({5, 3});
  EXPECT_NE(error_of([&] { gcq::frechet_distance(torch::randn({1, 3}), ok); }).find("set a: expected N >= 2"), std::string::npos);
  EXPECT_NE(error_of([&] { gcq::frechet_distance(ok, torch::randn({5, 4})); }).find("same feature count F"), std::string::npos);
  auto bad = ok.clone();
  bad[2][1] = std::nan("");
  const std::string msg = error_of([&] { gcq::frechet_distance(ok, bad); });
  EXPECT_NE(msg.find("[gcq::frechet_distance] set b: features contain NaN or Inf (1 of 15"), std::string::npos) << msg;
  EXPECT_NE(error_of([&] { gcq::frechet_distance(torch::randn({5}), ok); }).find("expected features (N, F), got (5)"),
            std::string::npos);
  EXPECT_NE(error_of([&] { gcq::feature_stats(torch::ones({4, 2}, torch::kLong)); }).find("floating-point"), std::string::npos);
}

// ---------------------------------------------------------------------------- KID

TEST(KidTest, Mmd2MatchesDoubleLoops) {
  torch::manual_seed(6);
  auto x = torch::randn({7, 3}), y = torch::randn({9, 3}) + 0.5;
  EXPECT_NEAR(gcq::mmd2_polynomial(x, y), slow_mmd2(x, y), 1e-10);
  EXPECT_NEAR(gcq::mmd2_polynomial(y, x), slow_mmd2(y, x), 1e-10);
}

TEST(KidTest, FullSubsetsEqualWholeSetMmd) {
  torch::manual_seed(7);
  auto a = torch::randn({20, 4}), b = torch::randn({25, 4}) * 1.5;
  // subset_size is clamped to min(N_a, N_b) = 20; a subset of all of a is a permutation of it.
  auto r = gcq::kernel_inception_distance(a, b, 3, 1000, 0);
  EXPECT_EQ(r.subset_size, 20);
  EXPECT_EQ(r.subsets, 3);
  auto full = gcq::kernel_inception_distance(a, b.slice(0, 0, 20), 2, 20, 0);
  EXPECT_NEAR(full.mean, gcq::mmd2_polynomial(a, b.slice(0, 0, 20)), 1e-10);
  EXPECT_NEAR(full.std, 0, 1e-10);
}

TEST(KidTest, SeededAndDiscriminates) {
  torch::manual_seed(8);
  auto x = torch::randn({400, 8});
  auto same = gcq::kernel_inception_distance(x.slice(0, 0, 200), x.slice(0, 200, 400), 20, 100, 1);
  auto again = gcq::kernel_inception_distance(x.slice(0, 0, 200), x.slice(0, 200, 400), 20, 100, 1);
  auto other = gcq::kernel_inception_distance(x.slice(0, 0, 200), x.slice(0, 200, 400), 20, 100, 2);
  EXPECT_EQ(same.mean, again.mean);
  EXPECT_EQ(same.std, again.std);
  EXPECT_NE(same.mean, other.mean);
  auto shifted = gcq::kernel_inception_distance(x.slice(0, 0, 200), x.slice(0, 200, 400) + 1.0, 20, 100, 1);
  EXPECT_LT(std::abs(same.mean), 3 * same.std + 1e-3);
  EXPECT_GT(shifted.mean, 10 * std::abs(same.mean));
  EXPECT_GT(shifted.mean, 0.05);
}

TEST(KidTest, Errors) {
  auto a = torch::randn({5, 3});
  EXPECT_NE(error_of([&] { gcq::kernel_inception_distance(a, a, 0); }).find("subsets = 0, expected >= 1"), std::string::npos);
  EXPECT_NE(error_of([&] { gcq::kernel_inception_distance(a, a, 2, 1); }).find("subset_size = 1"), std::string::npos);
  EXPECT_NE(error_of([&] { gcq::kernel_inception_distance(a, torch::randn({5, 2})); }).find("same feature count"),
            std::string::npos);
  auto inf = a.clone();
  inf[0][0] = INFINITY;
  EXPECT_NE(error_of([&] { gcq::kernel_inception_distance(inf, a); }).find("set a: features contain NaN or Inf"),
            std::string::npos);
}

// ---------------------------------------------------------------------------- extractors

// One conformance test over every registered extractor (randomly initialised: plumbing only).
TEST(FeaturesTest, ExtractorConformance) {
  for (const auto& info : gcq::feature_net_registry()) {
    SCOPED_TRACE(info.name);
    EXPECT_FALSE(info.help.empty());
    auto fx = info.make(1);
    ASSERT_TRUE(fx);
    EXPECT_FALSE(fx->name().empty());
    torch::manual_seed(9);
    auto gray = torch::rand({2, 1, 40, 36});
    auto f = fx->features(gray);
    EXPECT_EQ(f.sizes(), (std::vector<int64_t>{2, fx->dim()}));
    EXPECT_EQ(f.scalar_type(), torch::kFloat);
    EXPECT_TRUE(torch::isfinite(f).all().item<bool>());
    EXPECT_GT(f.std().item<double>(), 0);
    // Gray is the same image repeated over RGB, and batching does not change a row.
    auto rgb = fx->features(gray.slice(0, 1, 2).expand({-1, 3, -1, -1}).to(torch::kDouble));
    EXPECT_TRUE(torch::allclose(rgb, f.slice(0, 1, 2), 1e-4, 1e-5));
    EXPECT_EQ(fx->features(torch::rand({0, 3, 8, 8})).sizes(), (std::vector<int64_t>{0, fx->dim()}));
    std::string msg = error_of([&] { fx->features(torch::rand({2, 4, 8, 8})); });
    EXPECT_NE(msg.find("expected images (N, 3, H, W) or (N, 1, H, W), got (2, 4, 8, 8)"), std::string::npos) << msg;
    msg = error_of([&] { fx->features(torch::rand({2, 3, 8, 8}) * 255); });
    EXPECT_NE(msg.find("expected values in [0, 1]"), std::string::npos) << msg;
    msg = error_of([&] { fx->features(torch::zeros({1, 3, 8, 8}, torch::kUInt8)); });
    EXPECT_NE(msg.find("divide uint8 images by 255"), std::string::npos) << msg;
  }
  EXPECT_NE(error_of([] { gcq::load_feature_extractor("vgg", "x"); }).find("unknown feature network 'vgg'"),
            std::string::npos);
}

TEST(FeaturesTest, FashionMnistReadsAndChecks) {
  const auto dir = gcq::test::temp_dir("fashion");
  std::string msg = error_of([&] { gcq::load_fashion_mnist(dir, "train"); });
  EXPECT_NE(msg.find("apt-get install dataset-fashion-mnist"), std::string::npos) << msg;
  EXPECT_NE(msg.find(dir + "/train-images-idx3-ubyte.gz"), std::string::npos) << msg;

  // Three images, labels 0, 9, 4, written as IDX in gzip.
  auto header = idx_header(0x803, {3, 28, 28});
  std::vector<uint8_t> img = header;
  for (int i = 0; i < 3 * 784; ++i) img.push_back(static_cast<uint8_t>(i % 251));
  write_gz(dir + "/t10k-images-idx3-ubyte.gz", img);
  std::vector<uint8_t> lab = idx_header(0x801, {3});
  lab.insert(lab.end(), {0, 9, 4});
  write_gz(dir + "/t10k-labels-idx1-ubyte.gz", lab);
  auto d = gcq::load_fashion_mnist(dir, "t10k");
  EXPECT_EQ(d.images.sizes(), (std::vector<int64_t>{3, 28, 28}));
  EXPECT_EQ(d.images[1][0][0].item<int>(), 784 % 251);
  EXPECT_EQ(d.labels[1].item<int64_t>(), 9);
  EXPECT_EQ(gcq::load_fashion_mnist(dir, "t10k", 2).images.size(0), 2);

  auto bad_magic = img;
  bad_magic[3] = 0x01;
  write_gz(dir + "/t10k-images-idx3-ubyte.gz", bad_magic);
  msg = error_of([&] { gcq::load_fashion_mnist(dir, "t10k"); });
  EXPECT_NE(msg.find("t10k-images-idx3-ubyte.gz: holds (3), expected images (N, 28, 28)"), std::string::npos) << msg;

  write_gz(dir + "/t10k-images-idx3-ubyte.gz", std::vector<uint8_t>(img.begin(), img.end() - 100));
  msg = error_of([&] { gcq::load_fashion_mnist(dir, "t10k"); });
  EXPECT_NE(msg.find("truncated"), std::string::npos) << msg;

  write_gz(dir + "/t10k-images-idx3-ubyte.gz", img);
  lab.back() = 10;
  write_gz(dir + "/t10k-labels-idx1-ubyte.gz", lab);
  msg = error_of([&] { gcq::load_fashion_mnist(dir, "t10k"); });
  EXPECT_NE(msg.find("1 labels outside 0..9"), std::string::npos) << msg;
  EXPECT_NE(error_of([&] { gcq::load_fashion_mnist(dir, "val"); }).find("split 'val'"), std::string::npos);

  if (have_fashion()) {
    auto real = gcq::load_fashion_mnist(kFashionDir, "train", 5);
    EXPECT_EQ(real.images.sizes(), (std::vector<int64_t>{5, 28, 28}));
    EXPECT_EQ(real.labels[0].item<int64_t>(), 9);  // the first training image is an ankle boot
  }
}

// ---------------------------------------------------------------------------- gcqnet

TEST(GcqNetTest, TrainSaveReloadAndSanity) {
  SKIP_WITHOUT_FASHION();
  const auto dir = gcq::test::temp_dir("gcqnet");
  const std::string path = dir + "/gcqnet.pt";
  gcq::GcqNetTrainOptions o;
  o.epochs = 1;
  o.limit = 512;
  auto report = gcq::train_gcqnet(path, o);
  ASSERT_TRUE(gcq::file_exists(path));
  EXPECT_GE(report.test_accuracy, 0.0);
  EXPECT_LE(report.test_accuracy, 1.0);
  EXPECT_EQ(report.checksum.size(), 16u);

  auto fx = gcq::load_gcqnet(path);
  EXPECT_EQ(fx->name(), gcq::kGcqNetName);
  EXPECT_EQ(fx->fd_label(), "FD-gcqnet");
  EXPECT_EQ(gcq::weights_checksum(fx->module()), report.checksum);
  auto again = gcq::load_feature_extractor("gcqnet", path);

  auto test = gcq::load_fashion_mnist(kFashionDir, "t10k", 512);
  auto train = gcq::load_fashion_mnist(kFashionDir, "train", 1024);
  auto real = fashion_rgb(train.images.slice(0, 0, 512));
  auto real2 = fashion_rgb(test.images);
  auto blurred = torch::avg_pool2d(real2, 3, 1, 1, /*ceil_mode=*/false, /*count_include_pad=*/false);
  torch::manual_seed(10);
  auto noise = torch::rand_like(real2);

  auto f_real = fx->features(real);
  EXPECT_EQ(f_real.sizes(), (std::vector<int64_t>{512, fx->dim()}));
  EXPECT_TRUE(torch::equal(f_real, again->features(real)));
  auto f_real2 = fx->features(real2), f_blur = fx->features(blurred), f_noise = fx->features(noise);
  const double fd_self = gcq::frechet_distance(f_real, f_real);
  const double fd_real = gcq::frechet_distance(f_real, f_real2);
  const double fd_blur = gcq::frechet_distance(f_real, f_blur);
  const double fd_noise = gcq::frechet_distance(f_real, f_noise);
  std::printf("tiny gcqnet (512 images, 1 epoch): accuracy %.3f, FD self %.2e, real %.4f, blurred %.4f, noise %.4f\n",
              report.test_accuracy, fd_self, fd_real, fd_blur, fd_noise);
  EXPECT_LE(fd_self, 1e-6 * gcq::feature_stats(f_real).cov.trace().item<double>());
  EXPECT_GT(fd_noise, fd_blur);
  EXPECT_GT(fd_noise, fd_real);
}

TEST(GcqNetTest, FileErrors) {
  const auto dir = gcq::test::temp_dir("gcqnet_errors");
  std::string msg = error_of([&] { gcq::load_gcqnet(dir + "/none.pt"); });
  EXPECT_NE(msg.find("no such file; make it with `gcq featnet --out " + dir + "/none.pt`"), std::string::npos) << msg;

  const std::string garbled = dir + "/garbled.pt";
  gcq::atomic_write(garbled, [](std::ostream& f) { f << "this is not an archive, just bytes\n"; });
  msg = error_of([&] { gcq::load_gcqnet(garbled); });
  EXPECT_NE(msg.find("[gcq::load_gcqnet] " + garbled + ": not a gcqnet file"), std::string::npos) << msg;

  // A valid LibTorch archive that is not a gcqnet file (an Inception-format dict is not either).
  const std::string other = dir + "/other.pt";
  torch::serialize::OutputArchive archive;
  archive.write("weight", torch::ones({2}));
  archive.save_to(other);
  msg = error_of([&] { gcq::load_gcqnet(other); });
  EXPECT_NE(msg.find("not a gcqnet file (no 'gcq.format' entry"), std::string::npos) << msg;

  // A gcqnet file whose weights were changed after saving fails the stored checksum.
  auto fx = gcq::make_gcqnet(3);
  torch::serialize::OutputArchive tampered;
  for (const auto& p : fx->module().named_parameters()) tampered.write(p.key(), p.value().detach() + 1);
  for (const auto& b : fx->module().named_buffers()) tampered.write(b.key(), b.value().detach(), true);
  auto format = [](const std::string& name) {
    auto t = torch::empty({static_cast<int64_t>(name.size())}, torch::kUInt8);
    std::memcpy(t.data_ptr<uint8_t>(), name.data(), name.size());
    return t;
  };
  tampered.write("gcq.format", format(gcq::kGcqNetName));
  const std::string info = "{\"checksum\": \"" + gcq::weights_checksum(fx->module()) + "\"}";
  auto info_t = torch::empty({static_cast<int64_t>(info.size())}, torch::kUInt8);
  std::memcpy(info_t.data_ptr<uint8_t>(), info.data(), info.size());
  tampered.write("gcq.train", info_t);
  tampered.save_to(dir + "/tampered.pt");
  msg = error_of([&] { gcq::load_gcqnet(dir + "/tampered.pt"); });
  EXPECT_NE(msg.find("(corrupt file)"), std::string::npos) << msg;

  // A file of the older version (gcqnet-v1, trained by LibTorch) is refused by name.
  torch::serialize::OutputArchive older;
  for (const auto& p : fx->module().named_parameters()) older.write(p.key(), p.value().detach());
  older.write("gcq.format", format("gcqnet-v1"));
  older.save_to(dir + "/v1.pt");
  msg = error_of([&] { gcq::load_gcqnet(dir + "/v1.pt"); });
  EXPECT_NE(msg.find(dir + "/v1.pt: format 'gcqnet-v1', expected 'gcqnet-v2' (another version of the feature net; "
                           "remake it with `gcq featnet --out " + dir + "/v1.pt`)"),
            std::string::npos)
      << msg;

  EXPECT_NE(error_of([&] {
              gcq::GcqNetTrainOptions o;
              o.data_dir = dir;
              gcq::train_gcqnet(dir + "/x.pt", o);
            }).find("apt-get install dataset-fashion-mnist"),
            std::string::npos);
  EXPECT_NE(error_of([&] {
              gcq::GcqNetTrainOptions o;
              o.batch = 0;
              gcq::train_gcqnet(dir + "/x.pt", o);
            }).find("batch = 0, expected >= 1"),
            std::string::npos);
}

TEST(GcqNetTest, ChecksumIsFnv1aOfNamesAndBytes) {
  // One parameter "w" = float 1.0f: FNV-1a 64 over 'w' then the bytes 00 00 80 3f.
  struct One : torch::nn::Module {
    One() { register_parameter("w", torch::ones({1})); }
  } m;
  uint64_t h = 14695981039346656037ull;
  for (uint8_t c : {uint8_t('w'), uint8_t(0x00), uint8_t(0x00), uint8_t(0x80), uint8_t(0x3f)}) {
    h ^= c;
    h *= 1099511628211ull;
  }
  char want[17];
  std::snprintf(want, sizeof want, "%016llx", static_cast<unsigned long long>(h));
  EXPECT_EQ(gcq::weights_checksum(m), want);
  auto a = gcq::make_gcqnet(0), b = gcq::make_gcqnet(0), c = gcq::make_gcqnet(1);
  EXPECT_EQ(gcq::weights_checksum(a->module()), gcq::weights_checksum(b->module()));
  EXPECT_NE(gcq::weights_checksum(a->module()), gcq::weights_checksum(c->module()));
}

// ---------------------------------------------------------------------------- Inception

TEST(InceptionTest, LayoutMatchesPytorchFid) {
  auto fx = gcq::make_inception(0);
  EXPECT_EQ(fx->name(), "inception-v3-fid");
  EXPECT_EQ(fx->fd_label(), "FID");
  EXPECT_EQ(fx->dim(), 2048);
  int64_t count = 0;
  std::map<std::string, std::vector<int64_t>> shapes;
  for (const auto& p : fx->module().named_parameters()) {
    count += p.value().numel();
    shapes[p.key()] = p.value().sizes().vec();
  }
  for (const auto& b : fx->module().named_buffers()) shapes[b.key()] = b.value().sizes().vec();
  // torchvision's inception_v3 has 27,161,264 parameters; without AuxLogits (3,326,696) and
  // with pytorch-fid's 1008-class fc (+16,392) that is 23,850,960.
  EXPECT_EQ(count, 23850960);
  EXPECT_EQ(shapes["Conv2d_1a_3x3.conv.weight"], (std::vector<int64_t>{32, 3, 3, 3}));
  EXPECT_EQ(shapes["Mixed_5b.branch1x1.bn.running_mean"], (std::vector<int64_t>{64}));
  EXPECT_EQ(shapes["Mixed_6b.branch7x7_2.conv.weight"], (std::vector<int64_t>{128, 128, 1, 7}));
  EXPECT_EQ(shapes["Mixed_7a.branch7x7x3_4.conv.weight"], (std::vector<int64_t>{192, 192, 3, 3}));
  EXPECT_EQ(shapes["Mixed_7c.branch3x3dbl_3b.conv.weight"], (std::vector<int64_t>{384, 384, 3, 1}));
  EXPECT_EQ(shapes["Mixed_7c.branch_pool.conv.weight"], (std::vector<int64_t>{192, 2048, 1, 1}));
  EXPECT_EQ(shapes["fc.weight"], (std::vector<int64_t>{1008, 2048}));
  EXPECT_EQ(shapes.count("Conv2d_1a_3x3.conv.bias"), 0u);  // BasicConv2d has no conv bias
}

TEST(InceptionTest, StateDictRoundTrip) {
  // Random weights: this checks shapes and plumbing, not FID values.
  const auto dir = gcq::test::temp_dir("inception");
  const std::string path = dir + "/inception.pt";
  auto fx = gcq::make_inception(2);
  gcq::save_state_dict(path, fx->module());
  auto loaded = gcq::load_inception(path);
  EXPECT_EQ(gcq::weights_checksum(loaded->module()), gcq::weights_checksum(fx->module()));
  torch::manual_seed(11);
  auto images = torch::rand({2, 3, 75, 75});
  auto f = fx->features(images), g = loaded->features(images);
  EXPECT_EQ(f.sizes(), (std::vector<int64_t>{2, 2048}));
  EXPECT_TRUE(torch::equal(f, g));
  std::filesystem::remove_all(dir);  // about 100 MB
}

TEST(InceptionTest, LoadErrors) {
  const auto dir = gcq::test::temp_dir("inception_errors");
  std::string msg = error_of([&] { gcq::load_inception(dir + "/none.pth"); });
  EXPECT_NE(msg.find("no such file; FID needs pytorch-fid's Inception weights"), std::string::npos) << msg;
  EXPECT_NE(msg.find("torch.save(dict(torch.load("), std::string::npos) << msg;

  auto save_dict = [&](const std::string& name, const c10::Dict<std::string, at::Tensor>& d) {
    const auto bytes = torch::pickle_save(c10::IValue(d));
    std::ofstream(dir + "/" + name, std::ios::binary).write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    return dir + "/" + name;
  };
  c10::Dict<std::string, at::Tensor> empty;
  msg = error_of([&] { gcq::load_inception(save_dict("empty.pt", empty)); });
  EXPECT_NE(msg.find("missing key 'Conv2d_1a_3x3.conv.weight' (shape (32, 3, 3, 3))"), std::string::npos) << msg;

  c10::Dict<std::string, at::Tensor> wrong;
  wrong.insert("Conv2d_1a_3x3.conv.weight", torch::zeros({32, 1, 3, 3}));
  msg = error_of([&] { gcq::load_inception(save_dict("wrong.pt", wrong)); });
  EXPECT_NE(msg.find("key 'Conv2d_1a_3x3.conv.weight' has shape (32, 1, 3, 3), expected (32, 3, 3, 3)"), std::string::npos)
      << msg;

  c10::Dict<std::string, at::Tensor> extra;
  extra.insert("AuxLogits.fc.weight", torch::zeros({1000, 768}));
  msg = error_of([&] { gcq::load_inception(save_dict("extra.pt", extra)); });
  EXPECT_NE(msg.find("unexpected key 'AuxLogits.fc.weight' (shape (1000, 768))"), std::string::npos) << msg;

  gcq::atomic_write(dir + "/garbage.pth", [](std::ostream& f) { f << "\x80\x02garbage"; });
  msg = error_of([&] { gcq::load_inception(dir + "/garbage.pth"); });
  // Not a zip archive: refused before LibTorch's reader, which reads past its buffer on such
  // files (AddressSanitizer found it on a legacy-format file in PythonTorchSaveInterop).
  EXPECT_NE(msg.find("garbage.pth: not a torch.save zip archive, or truncated/corrupt"), std::string::npos) << msg;
  EXPECT_NE(msg.find("needs converting once"), std::string::npos) << msg;
}

TEST(InceptionTest, PythonTorchSaveInterop) {
  const std::string py = python_with_torch();
  if (py.empty()) GTEST_SKIP() << "no python3 with torch (Debian: apt-get install python3-torch)";
  const auto dir = gcq::test::temp_dir("inception_py");
  auto fx = gcq::make_inception(4);
  gcq::save_state_dict(dir + "/cpp.pt", fx->module());
  // Python reads the C++ file, then writes it back as a plain dict (what load_inception reads),
  // as an OrderedDict with _metadata (what state_dict() gives) and in the legacy format (the
  // last two small: they fail on their format before any key is looked at).
  const std::string script = dir + "/convert.py";
  {
    std::ofstream s(script);
    s << "import collections, sys, torch\n"
         "d = torch.load(sys.argv[1] + '/cpp.pt')\n"
         "assert isinstance(d, dict) and 'Mixed_7c.branch_pool.conv.weight' in d, type(d)\n"
         "torch.save({k: v.clone() for k, v in d.items()}, sys.argv[1] + '/plain.pt')\n"
         "small = {'fc.bias': d['fc.bias']}\n"
         "od = collections.OrderedDict(small)\n"
         "od._metadata = collections.OrderedDict({'': {'version': 1}})\n"
         "torch.save(od, sys.argv[1] + '/ordered.pt')\n"
         "torch.save(small, sys.argv[1] + '/legacy.pt', _use_new_zipfile_serialization=False)\n";
  }
  ASSERT_EQ(std::system((py + " " + script + " " + dir).c_str()), 0);
  auto loaded = gcq::load_inception(dir + "/plain.pt");
  EXPECT_EQ(gcq::weights_checksum(loaded->module()), gcq::weights_checksum(fx->module()));
  for (const char* name : {"ordered.pt", "legacy.pt"}) {
    const std::string msg = error_of([&] { gcq::load_inception(dir + "/" + name); });
    EXPECT_NE(msg.find("needs converting once: python3 -c"), std::string::npos) << name << ": " << msg;
  }
  std::filesystem::remove_all(dir);  // about 200 MB
}
