// gcqnet-v2, the feature network behind FD-gcqnet: the LibTorch module that computes the
// features, its files, and its training (gcqnet_train.h: the same weights on every build).
// See features.h.
#include <chrono>
#include <cstdio>
#include <map>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/config.h"
#include "gcq/core/io.h"
#include "extractor.h"
#include "gcq/eval/features.h"
#include "gcq/eval/gcqnet_train.h"
#include "gcq/nets/linear.h"

namespace gcq {

using namespace detail;

namespace {

// ---------------------------------------------------------------------------- the module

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

const ExtractorSpec kGcqNetSpec = {kGcqNetName, "FD-gcqnet", kGcqNetDim, kGcqNetSide, 256, /*antialias=*/true};
using GcqNetExtractor = NetExtractor<GcqNet>;

// ---------------------------------------------------------------------------- gcqnet file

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

std::unique_ptr<FeatureExtractor> make_gcqnet(uint64_t seed) {
  torch::manual_seed(seed);
  return std::make_unique<GcqNetExtractor>(GcqNet(), kGcqNetSpec);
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

void set_gcqnet_weights(const gcqnet::Net& net, torch::nn::Module& module) {
  const char* op = "gcq::set_gcqnet_weights";
  std::map<std::string, const gcqnet::Tensor*> by_name;
  for (const auto& t : net.params) by_name[t.name] = &t;
  for (const auto& t : net.buffers) by_name[t.name] = &t;
  torch::NoGradGuard no_grad;
  auto set = [&](const std::string& name, torch::Tensor& target) {
    if (ends_with(name, "num_batches_tracked")) {
      target.fill_(net.batches);
      return;
    }
    auto it = by_name.find(name);
    GCQ_CHECK(it != by_name.end(), op, "the trained weights have no tensor '" << name << "'");
    GCQ_CHECK(it->second->shape == target.sizes().vec(), op,
              "'" << name << "' is " << shape_str(it->second->shape) << ", the module's " << shape_str(target.sizes()));
    target.copy_(torch::from_blob(const_cast<float*>(it->second->value.data()), target.sizes(), torch::kFloat));
  };
  for (auto& p : module.named_parameters()) set(p.key(), p.value());
  for (auto& b : module.named_buffers()) set(b.key(), b.value());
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
  auto images = train.images.contiguous(), labels = train.labels.to(torch::kLong).contiguous();
  auto test_images = test.images.contiguous(), test_labels = test.labels.to(torch::kLong).contiguous();

  const auto t0 = std::chrono::steady_clock::now();
  gcqnet::TrainOptions to;
  to.epochs = o.epochs;
  to.batch = o.batch;
  to.lr = o.lr;
  to.seed = o.seed;
  to.kernel = gcqnet::best_kernel();
  const int64_t n = images.size(0), per_epoch = (n + o.batch - 1) / o.batch;
  ProgressBar bar(o.epochs * per_epoch);
  const auto trained = gcqnet::train(images.data_ptr<uint8_t>(), labels.data_ptr<int64_t>(), n, to,
                                     [&](int64_t step, int64_t, double loss, int64_t batch) {
                                       char stats[64];
                                       std::snprintf(stats, sizeof stats, "epoch %ld loss %.4f",
                                                     static_cast<long>((step - 1) / per_epoch + 1), loss);
                                       bar.update(step, stats, static_cast<double>(batch));
                                     });
  bar.finish();
  GcqNetTrainReport report;
  report.test_accuracy = gcqnet::accuracy(trained, test_images.data_ptr<uint8_t>(), test_labels.data_ptr<int64_t>(),
                                          test_images.size(0), to.kernel);
  report.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  GcqNet net;
  set_gcqnet_weights(trained, *net);
  report.checksum = weights_checksum(*net);
  nlohmann::json info = {{"format", kGcqNetName},
                         {"epochs", o.epochs},
                         {"batch", o.batch},
                         {"lr", o.lr},
                         {"seed", o.seed},
                         {"limit", o.limit},
                         {"train_images", n},
                         {"test_images", test_images.size(0)},
                         {"test_accuracy", report.test_accuracy},
                         {"seconds", report.seconds},
                         {"threads", at::get_num_threads()},
                         {"kernel", gcqnet::kernel_name(to.kernel)},
                         {"checksum", report.checksum}};
  save_gcqnet(out_path, net, info);
  return report;
}

std::unique_ptr<FeatureExtractor> load_gcqnet(const std::string& path) {
  const char* op = "gcq::load_gcqnet";
  GCQ_CHECK(file_exists(path), op,
            path << ": no such file; make it with `gcq featnet --out " << path
                 << "` (trains " << kGcqNetName << " on Fashion-MNIST, a few minutes on CPU)");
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
  GCQ_CHECK(fmt == kGcqNetName, op,
            path << ": format '" << fmt << "', expected '" << kGcqNetName
                 << "' (another version of the feature net; remake it with `gcq featnet --out " << path << "`)");
  GcqNet net;
  torch::NoGradGuard no_grad;
  auto restore = [&](const std::string& name, torch::Tensor& target, bool buffer) {
    torch::Tensor saved;
    GCQ_CHECK(archive.try_read(name, saved, buffer), op, path << ": missing tensor '" << name << "'");
    GCQ_CHECK(saved.sizes() == target.sizes(), op,
              path << ": tensor '" << name << "' is " << shape_str(saved.sizes()) << ", " << kGcqNetName << " expects "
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

}  // namespace gcq
