// pytorch-fid's InceptionV3 (FID, from a weights file the user brings): the network, its
// random initialiser for tests, and its files. See features.h.
#include <fstream>
#include <iterator>
#include <map>
#include <set>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/config.h"
#include "gcq/core/io.h"
#include "extractor.h"
#include "gcq/eval/features.h"

namespace gcq {

using namespace detail;

namespace {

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

}  // namespace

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
