// Static images (T = 1): Fashion-MNIST (IDX files, Debian's dataset-fashion-mnist), CIFAR-10
// (its binary batches) and image folders (PNG/JPEG, ImageNet-style class folders) as datasets
// of one-frame episodes: data.name fashion_mnist, cifar10 and image_folder. They train GCQ
// and the per-frame tokenizers on single images (the static comparison, gcq experiment
// static) and evaluate reconstruction (gcq eval). A class is a world: the last
// data.heldout_worlds classes are the unseen worlds (their test images, never trained on);
// the held-out episodes are the test images of the training classes.
#pragma once
#include <torch/torch.h>

#include <memory>
#include <string>
#include <vector>

#include "gcq/data/dataset.h"

namespace gcq {

// An IDX file (gzip-compressed or raw) of unsigned bytes: uint8 with the file's dimensions
// (1 to 4); limit > 0 reads only the first `limit` items. Errors name the file and the
// header field or the byte count expected and found. Dimensions that claim more than
// kMaxIdxBytes, or more than the file can hold (its size; gzip-compressed, 1032 times it),
// are refused before allocating.
inline constexpr int64_t kMaxIdxBytes = int64_t{1} << 34;
torch::Tensor load_idx(const std::string& path, int64_t limit = 0);

struct FashionMnist {
  torch::Tensor images;  // (N, 28, 28) uint8
  torch::Tensor labels;  // (N,) int64 in [0, 10)
};
// split "train" or "t10k": reads {split}-images-idx3-ubyte.gz and {split}-labels-idx1-ubyte.gz
// from dir, checking magic numbers, sizes and labels; limit > 0 reads only the first `limit`
// images. A missing file is an error that says to apt-get install dataset-fashion-mnist.
FashionMnist load_fashion_mnist(const std::string& dir, const std::string& split, int64_t limit = 0);
inline constexpr const char* kFashionMnistDir = "/usr/share/datasets/fashion-mnist";

struct ImageSet {
  torch::Tensor images;              // uint8 (N, H, W, 3)
  torch::Tensor labels;              // int64 (N), class indices
  std::vector<std::string> classes;  // class names
};

// CIFAR-10's binary version: data_batch_1.bin .. data_batch_5.bin (training) or
// test_batch.bin (test) in dir (or its cifar-10-batches-bin folder), records of a label byte
// and 3072 pixel bytes (3 x 32 x 32, channel-major); limit > 0: the first `limit` images.
// A batch of more than kMaxCifarRecords records (3 GiB) is refused before it is read.
inline constexpr int64_t kMaxCifarRecords = int64_t{1} << 20;
ImageSet load_cifar10(const std::string& dir, bool test, int64_t limit = 0);

// An image folder: class folders of PNG/JPEG images (ImageNet style), optionally under
// train/ and val/ (or test/) split folders; images directly in the folder are one class
// named after it. Without split folders every tenth image of a class (in name order) is a
// test image. Each image is fit to side x side (width pixels wide when width > 0), as
// fit_images does.
struct ImageFolder {
  ImageSet train, test;
};
ImageFolder load_image_folder(const std::string& dir, int64_t side, int64_t limit = 0, int64_t width = 0);

// Images (N, H, W, C) uint8, C in {1, 3, 4}: the largest central crop of the target's shape
// (a square for side x side) resized to height x width (area average when shrinking,
// bilinear when growing), as RGB: (N, height, width, 3). width 0: height (square).
torch::Tensor fit_images(const torch::Tensor& images, int64_t height, int64_t width = 0);

std::unique_ptr<Dataset> make_fashion_mnist_data(const RunConfig& config);
std::unique_ptr<Dataset> make_cifar10_data(const RunConfig& config);
std::unique_ptr<Dataset> make_image_folder_data(const RunConfig& config);

}  // namespace gcq
