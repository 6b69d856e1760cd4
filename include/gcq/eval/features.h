// Feature-distribution metrics: Frechet distance (FD) and kernel inception distance (KID) on
// feature matrices (N, F), and the networks that make the features from images:
//   "gcqnet-v2"        the project's own small CNN, trained on Fashion-MNIST; its FD is
//                      reported as "FD-gcqnet", never as FID (other papers' FIDs are not
//                      comparable with it).
//   "inception-v3-fid" pytorch-fid's InceptionV3 (the TF 2015-12-05 weights), for real FID
//                      when the user brings those weights; nothing here downloads them.
//
// FD = |mu_a - mu_b|^2 + tr(S_a) + tr(S_b) - 2 tr((S_a^1/2 S_b S_a^1/2)^1/2), in float64,
// covariances unbiased (N - 1). The square roots come from symmetric eigendecompositions
// (linalg_eigh) with round-off's negative eigenvalues clamped to 0, so no complex parts
// appear as with scipy's sqrtm; the result is clamped at >= 0. Guards: N >= 2 in each set,
// equal F, finite features (the error names the set).
// KID: the unbiased MMD^2 with the polynomial kernel k(x, y) = (x.y / F + 1)^3, averaged over
// `subsets` random subsets of `subset_size` rows of each set (drawn without replacement
// within a subset, from a torch generator seeded with `seed`, so results are reproducible);
// subset_size is clamped to min(N_a, N_b); std is the population std over subsets (ddof 0,
// as torch-fidelity). Cost: three (m, F) x (F, m) products per subset in float64; with the
// defaults and F = 2048 about 1.2 TFLOP, a minute or more on 2 cores.
//
// gcqnet-v2: input (N, 3, 32, 32) scaled to [-1, 1]; four blocks conv3x3 (no bias) - BN - ReLU
// with 16, 32, 64, 128 channels, the last three with stride 2 (32 -> 16 -> 8 -> 4), global
// average pool -> the 128-d feature, then Linear(128, 10) for training only. (32-64-128-128
// has 3x the multiply-adds, 12.7 M against 4.0 M per image, and trained 2-10x slower on 2
// cores, mostly in the full-resolution first block.)
// Training (train_gcqnet): Fashion-MNIST from Debian's dataset-fashion-mnist, 60k images, 28x28
// gray padded to 32x32 and colourised per image with a random tint (each channel of one of
// foreground or background from U(0.6, 1), of the other from U(0, 0.4), so every image keeps
// its contrast), random horizontal flips; Adam with the learning rate decaying from lr to 0 on
// a cosine; defaults 2 epochs, batch 128, lr 1e-3, seed 0. It runs on gcqnet_train.h's own
// arithmetic, not LibTorch's: the same weights, bit for bit, whatever the CPU, its vector
// width, the thread count, the BLAS or the LibTorch version (gcqnet-v1, trained by LibTorch,
// gave other bits on other machines under one name). kGcqNetChecksum is what the defaults give.
// Reproduce the weights with `gcq featnet --out PATH`. features() runs the LibTorch module
// (make_gcqnet's) on the weights, resizing images bilinearly (antialiased when shrinking) to
// 32x32; features agree across builds to float rounding, not bit for bit.
// File: a LibTorch archive (torch::serialize::OutputArchive) holding the parameters and
// buffers under their module names, "gcq.format" = "gcqnet-v2" and "gcq.train" (JSON: options,
// test accuracy, seconds, threads, kernel, checksum), written atomically. A file of another
// version is refused by name: the default cache file is named by the version (gcqnet-v2.pt).
// Checksum (weights_checksum): 64-bit FNV-1a over every parameter and buffer in name order
// (sorted), hashing each name's bytes and then its tensor's raw bytes (contiguous, CPU),
// printed as 16 hex digits.
//
// inception-v3-fid: torchvision's Inception3 layout (Conv2d_1a_3x3 ... Mixed_7c, BasicConv2d =
// conv without bias + BN(eps 0.001) + ReLU) with pytorch-fid's blocks (FIDInceptionA/C/E_1:
// average pools that exclude the padding; E_2: max pool in the pool branch) and fc (2048 ->
// 1008, unused, present so the checkpoint's keys match one to one). Images are resized
// bilinearly (align_corners false, no antialias, as pytorch-fid) to 299x299, scaled to [-1, 1];
// the feature is the 2048-d output of the final average pool.
// File: a zip archive as written by Python's torch.save of a *plain dict* str -> tensor (or by
// torch::pickle_save of a c10::Dict, see save_state_dict). LibTorch 1.13's unpickler cannot
// read an OrderedDict (what state_dict() returns) nor the legacy non-zip format (files saved
// before PyTorch 1.6), so convert pytorch-fid's file once:
//   python3 -c "import torch; torch.save(dict(torch.load('pt_inception-2015-12-05-6726825d.pth', map_location='cpu')), 'inception-fid.pt')"
// Loading is strict: a missing key, an unexpected key or a shape mismatch is an error naming
// the key (and both shapes); only BN's num_batches_tracked may be absent (unused in eval).
//
// Extractors take images (N, 3, H, W) or (N, 1, H, W) (gray, repeated to RGB), floating point
// in [0, 1] (1e-3 of slack), any H and W; they run in eval mode under NoGradGuard in batches
// (256 images for gcqnet, 32 for Inception) and return (N, dim) float32.
// Left out: GPU execution, other Inception layers (64/192/768-d), precision/recall metrics,
// caching statistics on disk.
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/data/images.h"
#include "gcq/eval/gcqnet_train.h"

namespace gcq {

// ---------------------------------------------------------------------------- Frechet distance

// Mean and unbiased covariance of a feature set, float64: mean (F,), cov (F, F), n rows.
struct FeatureStats {
  torch::Tensor mean, cov;
  int64_t n = 0;
};

// feats (N, F), N >= 2, finite -> its statistics. Compute a reference set's stats once and
// compare many sets against it.
FeatureStats feature_stats(const torch::Tensor& feats);
// FD between two feature sets a (N_a, F) and b (N_b, F).
double frechet_distance(const torch::Tensor& a, const torch::Tensor& b);
double frechet_distance(const FeatureStats& a, const FeatureStats& b);

// ---------------------------------------------------------------------------- KID

struct KidResult {
  double mean = 0, std = 0;
  int64_t subsets = 0, subset_size = 0;  // as used (subset_size after clamping)
};

// Unbiased MMD^2 between x (m, F) and y (n, F), m, n >= 2, polynomial kernel (x.y / F + 1)^3,
// in float64; the diagonals of k(x, x) and k(y, y) are left out.
double mmd2_polynomial(const torch::Tensor& x, const torch::Tensor& y);
KidResult kernel_inception_distance(const torch::Tensor& a, const torch::Tensor& b, int64_t subsets = 100,
                                    int64_t subset_size = 1000, uint64_t seed = 0);

// ---------------------------------------------------------------------------- extractors

class FeatureExtractor {
 public:
  virtual ~FeatureExtractor();
  virtual std::string name() const = 0;      // "gcqnet-v2", "inception-v3-fid"
  virtual std::string fd_label() const = 0;  // how reports name its FD: "FD-gcqnet", "FID"
  virtual int64_t dim() const = 0;
  // images (N, 3 or 1, H, W) float in [0, 1] -> (N, dim) float32.
  virtual torch::Tensor features(const torch::Tensor& images) = 0;
  // The network behind the features (to checksum or save it).
  virtual torch::nn::Module& module() = 0;
};

// Randomly initialised networks (torch::manual_seed(seed) first): for tests and training;
// their features mean nothing.
std::unique_ptr<FeatureExtractor> make_gcqnet(uint64_t seed = 0);
std::unique_ptr<FeatureExtractor> make_inception(uint64_t seed = 0);

// Every feature network. Adding one: its extractor with a loader and a random initialiser,
// and one line in this table (features.cpp); the conformance test covers it.
struct FeatureNetInfo {
  std::string name;
  std::string help;
  std::unique_ptr<FeatureExtractor> (*load)(const std::string& path);  // trained weights; errors name the file
  std::unique_ptr<FeatureExtractor> (*make)(uint64_t seed);           // randomly initialised
};
const std::vector<FeatureNetInfo>& feature_net_registry();
const std::vector<std::string>& feature_extractor_names();
// The entry `name`, loaded from `path`; an unknown name is an error listing the names.
std::unique_ptr<FeatureExtractor> load_feature_extractor(const std::string& name, const std::string& path);

// ---------------------------------------------------------------------------- gcqnet

// The feature net's name, in its files, the default cache file's name and the reports. A new
// version whenever its default weights change.
inline constexpr const char* kGcqNetName = "gcqnet-v2";
// The weights' checksum that train_gcqnet with the default options gives on every build
// (gcqnet_train.h), documented in docs/metrics.md.
inline constexpr const char* kGcqNetChecksum = "5f97254ef47f9a7c";

struct GcqNetTrainOptions {
  int64_t epochs = 2;
  int64_t batch = 128;
  double lr = 1e-3;
  uint64_t seed = 0;
  int64_t limit = 0;  // 0: all 60k training images; else the first `limit` (and at most that many test images)
  std::string data_dir = kFashionMnistDir;
};

struct GcqNetTrainReport {
  double test_accuracy = 0;  // on t10k (gray), in [0, 1]
  double seconds = 0;        // training and evaluation, without reading the data
  std::string checksum;      // weights_checksum of the saved network
};

// Trains gcqnet-v2 (gcqnet_train.h: the same bits on every build), evaluates it on t10k and writes the weights to out_path atomically.
GcqNetTrainReport train_gcqnet(const std::string& out_path, const GcqNetTrainOptions& options);
// Reads a file written by train_gcqnet; errors name the file and say how to make one.
std::unique_ptr<FeatureExtractor> load_gcqnet(const std::string& path);
// 64-bit FNV-1a over parameters and buffers in name order, as 16 hex digits.
std::string weights_checksum(torch::nn::Module& module);
// The reproducible trainer's weights into a gcqnet module (make_gcqnet's), by name.
void set_gcqnet_weights(const gcqnet::Net& net, torch::nn::Module& module);

// ---------------------------------------------------------------------------- Inception

// Reads a state dict (see the top of this file) into pytorch-fid's InceptionV3.
std::unique_ptr<FeatureExtractor> load_inception(const std::string& path);
// Writes module's parameters and buffers as a c10::Dict<std::string, Tensor> with
// torch::pickle_save (the zip format that Python's torch.load reads), atomically.
void save_state_dict(const std::string& path, torch::nn::Module& module);

}  // namespace gcq
