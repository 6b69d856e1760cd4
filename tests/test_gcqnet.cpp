// The feature net's reproducible trainer (gcqnet_train.h): its products against the obvious
// loop, bit for bit on every kernel; one training step against LibTorch's autograd and Adam;
// the same weights from every kernel and thread count; and the documented checksum.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <sstream>

#include "gcq/core/io.h"
#include "gcq/core/simd.h"
#include "gcq/eval/features.h"
#include "gcq/eval/gcqnet_train.h"
#include "test_util.h"

namespace gcqnet = gcq::gcqnet;

namespace {

bool have_fashion_mnist() {
  return gcq::file_exists(std::string(gcq::kFashionMnistDir) + "/train-images-idx3-ubyte.gz");
}

std::vector<float> random_floats(int64_t n, uint64_t seed) {
  gcqnet::Rng rng(seed);
  std::vector<float> v(n);
  for (auto& x : v) x = 2 * rng.uniform() - 1;
  return v;
}

torch::Tensor as_tensor(const std::vector<float>& v, std::vector<int64_t> shape) {
  return torch::from_blob(const_cast<float*>(v.data()), shape, torch::kFloat).clone();
}

// The weights' checksum as train_gcqnet computes it: through the LibTorch module.
std::string checksum_of(const gcqnet::Net& net) {
  auto fx = gcq::make_gcqnet(0);
  gcq::set_gcqnet_weights(net, fx->module());
  return gcq::weights_checksum(fx->module());
}

double max_rel(const torch::Tensor& got, const torch::Tensor& want) {
  return ((got - want).abs().max() / want.abs().max().clamp_min(1e-12)).item<double>();
}

}  // namespace

TEST(GcqNetTrain, EveryKernelsProductIsTheObviousLoopBitForBit) {
  // Shapes with tails in every direction, both modes; the reference sums in k order by hand.
  const int64_t shapes[][3] = {{1, 1, 1}, {3, 17, 5}, {13, 33, 27}, {16, 1024, 27}, {128, 16, 576}, {7, 48, 1}};
  for (const auto& sh : shapes) {
    const int64_t m = sh[0], n = sh[1], k = sh[2];
    const auto a = random_floats(m * k, 1), b = random_floats(k * n, 2), c0 = random_floats(m * n, 3);
    for (bool accumulate : {false, true}) {
      std::vector<float> want = c0;
      for (int64_t i = 0; i < m; ++i)
        for (int64_t j = 0; j < n; ++j) {
          float acc = accumulate ? c0[i * n + j] : 0.0f;
          for (int64_t kk = 0; kk < k; ++kk) {
            volatile float product = a[i * k + kk] * b[kk * n + j];  // rounded on its own, as the kernels do
            acc = acc + product;
          }
          want[i * n + j] = acc;
        }
      for (auto kernel : gcqnet::available_kernels()) {
        std::vector<float> got = c0;
        gcqnet::gemm(kernel, m, n, k, a.data(), k, b.data(), n, got.data(), n, accumulate);
        EXPECT_EQ(std::memcmp(got.data(), want.data(), want.size() * sizeof(float)), 0)
            << gcqnet::kernel_name(kernel) << " m " << m << " n " << n << " k " << k << " accumulate " << accumulate;
      }
    }
  }
  std::printf("kernels on this CPU:");
  for (auto kernel : gcqnet::available_kernels()) std::printf(" %s", gcqnet::kernel_name(kernel));
  std::printf(" (best: %s)\n", gcqnet::kernel_name(gcqnet::best_kernel()));
}

TEST(GcqNetTrain, ItsExpAndCosAreLibmsToAFewUlp) {
  for (double x = -708; x <= 700; x += 0.37) {  // normal results (denormals round coarser)
    const double want = std::exp(x);
    EXPECT_NEAR(gcqnet::exp(x), want, 4e-16 * want) << x;
  }
  EXPECT_EQ(gcqnet::exp(-800), 0.0);
  for (double x = -20; x <= 20; x += 0.013) EXPECT_NEAR(gcqnet::cos(x), std::cos(x), 1e-15) << x;
}

TEST(GcqNetTrain, OneStepIsLibTorchsAutogradAndAdam) {
  // The same weights and batch through LibTorch's module (train mode), cross-entropy, autograd
  // and torch::optim::Adam: the loss, every gradient, the BN buffers and the updated weights agree
  // to float rounding (LibTorch sums in other orders and fuses multiply-adds).
  const int64_t batch = 6;
  auto net = gcqnet::init_net(5);
  const auto x = random_floats(batch * 3 * 32 * 32, 7);
  const std::vector<int64_t> labels = {0, 3, 9, 3, 1, 7};
  auto fx = gcq::make_gcqnet(0);
  auto& module = fx->module();
  gcq::set_gcqnet_weights(net, module);

  std::vector<std::vector<float>> grads;
  const double loss = gcqnet::train_step(net, x.data(), labels.data(), batch, grads, gcqnet::best_kernel());

  module.train();
  auto input = as_tensor(x, {batch, 3, 32, 32});
  // The module's own layers, block by block, then the mean pool and the head.
  auto seq = module.named_modules("", /*include_self=*/false);
  auto run_block = [&](const std::string& name, const torch::Tensor& in) {
    auto conv = seq[name + ".conv"]->as<torch::nn::Conv2dImpl>();
    auto bn = seq[name + ".bn"]->as<torch::nn::BatchNorm2dImpl>();
    return torch::relu(bn->forward(conv->forward(in)));
  };
  torch::Tensor h = input;
  for (const auto& name : {"block1", "block2", "block3", "block4"}) h = run_block(name, h);
  auto params = module.named_parameters();
  auto logits = torch::linear(h.mean({2, 3}), params["head.weight"], params["head.bias"]);
  auto ref_loss = torch::nn::functional::cross_entropy(logits, torch::tensor(labels));
  torch::optim::Adam adam(module.parameters(), torch::optim::AdamOptions(1e-3));
  adam.zero_grad();
  ref_loss.backward();
  EXPECT_NEAR(loss, ref_loss.item<double>(), 1e-5 * std::abs(ref_loss.item<double>()));
  for (size_t i = 0; i < net.params.size(); ++i) {
    const auto& p = net.params[i];
    const auto want = params[p.name].grad();
    EXPECT_LT(max_rel(as_tensor(grads[i], p.shape), want), 2e-4) << p.name;
  }
  auto buffers = module.named_buffers();
  for (const auto& b : net.buffers)
    EXPECT_LT(max_rel(as_tensor(b.value, b.shape), buffers[b.name]), 1e-5) << b.name;

  // Adam's first step is lr times the sign of a gradient, so a gradient that is 0 but for
  // rounding moves by a whole step either way: both optimisers get the same (our) gradients.
  {
    torch::NoGradGuard no_grad;
    for (size_t i = 0; i < net.params.size(); ++i)
      params[net.params[i].name].mutable_grad().copy_(as_tensor(grads[i], net.params[i].shape));
  }
  gcqnet::Adam ours(net);
  for (int step = 0; step < 3; ++step) {
    ours.step(net, grads, 1e-3);
    adam.step();
  }
  for (const auto& p : net.params)
    EXPECT_LT((as_tensor(p.value, p.shape) - params[p.name]).abs().max().item<double>(), 1e-6) << p.name;
}

TEST(GcqNetTrain, EvalForwardIsTheModulesFeaturesAndLogits) {
  auto net = gcqnet::init_net(2);
  std::vector<std::vector<float>> grads;
  const auto warm = random_floats(4 * 3 * 32 * 32, 9);
  const std::vector<int64_t> labels = {1, 2, 3, 4};
  // One step first, so that the running statistics are not BN's initial 0 and 1.
  gcqnet::train_step(net, warm.data(), labels.data(), 4, grads, gcqnet::best_kernel());
  const int64_t batch = 5;
  const auto x = random_floats(batch * 3 * 32 * 32, 11);
  std::vector<float> logits(batch * 10), features(batch * 128);
  gcqnet::forward_eval(net, x.data(), batch, logits.data(), features.data(), gcqnet::best_kernel());
  auto fx = gcq::make_gcqnet(0);
  gcq::set_gcqnet_weights(net, fx->module());
  // features() takes images in [0, 1]; x is in [-1, 1].
  auto want = fx->features((as_tensor(x, {batch, 3, 32, 32}) + 1) / 2);
  EXPECT_LT(max_rel(as_tensor(features, {batch, 128}), want), 1e-5);
}

TEST(GcqNetTrain, EveryKernelAndThreadCountTrainsTheSameBits) {
  if (!have_fashion_mnist()) GTEST_SKIP() << "Fashion-MNIST missing: apt-get install dataset-fashion-mnist";
  auto data = gcq::load_fashion_mnist(gcq::kFashionMnistDir, "train", 640);
  auto images = data.images.contiguous();
  auto labels = data.labels.to(torch::kLong).contiguous();
  gcqnet::TrainOptions o;
  o.epochs = 1;
  o.batch = 96;  // a last batch of 64: the ragged one too
  const int threads = at::get_num_threads();
  std::string first;
  for (auto kernel : gcqnet::available_kernels())
    for (int t : {1, 2}) {
      at::set_num_threads(t);
      o.kernel = kernel;
      const auto net = gcqnet::train(images.data_ptr<uint8_t>(), labels.data_ptr<int64_t>(), images.size(0), o, nullptr);
      const auto sum = checksum_of(net);
      if (first.empty()) first = sum;
      EXPECT_EQ(sum, first) << gcqnet::kernel_name(kernel) << " at " << t << " threads";
    }
  at::set_num_threads(threads);
  // A different seed trains other weights (the checksum sees the weights at all).
  o.seed = 1;
  o.kernel = gcqnet::best_kernel();
  EXPECT_NE(checksum_of(gcqnet::train(images.data_ptr<uint8_t>(), labels.data_ptr<int64_t>(), images.size(0), o, nullptr)),
            first);
}

TEST(GcqNetTrain, TheDocumentedChecksumIsTheCodes) {
  // docs/metrics.md gives the default weights' checksum; the quick main job's first-use test
  // (FirstUse.QuickMainJobRunsFromACleanState) trains them from an empty cache and checks it.
  std::ifstream f(std::string(GCQ_SOURCE_DIR) + "/docs/metrics.md");
  std::stringstream doc;
  doc << f.rdbuf();
  EXPECT_NE(doc.str().find(std::string("checksum `") + gcq::kGcqNetChecksum + "`"), std::string::npos)
      << "docs/metrics.md does not give " << gcq::kGcqNetChecksum;
}
