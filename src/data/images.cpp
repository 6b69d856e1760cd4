// Static images (data.name fashion_mnist, cifar10, image_folder): their loaders and the
// dataset of one-frame episodes they make.
#include "gcq/data/images.h"

#include <zlib.h>

#include <algorithm>
#include <array>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>

#include "gcq/core/common.h"
#include "gcq/core/io.h"

namespace gcq {

namespace fs = std::filesystem;

// ---------------------------------------------------------------------------- IDX files

namespace {

// A gzip stream; zlib reads files that are not gzip-compressed as they are.
struct GzFile {
  gzFile f = nullptr;
  std::string path;
  GzFile(const std::string& p, const char* op) : path(p) {
    GCQ_CHECK(file_exists(p), op, p << ": not found");
    f = gzopen(p.c_str(), "rb");
    GCQ_CHECK(f != nullptr, op, p << ": cannot open for reading");
  }
  ~GzFile() {
    if (f) gzclose(f);
  }
  GzFile(const GzFile&) = delete;
  GzFile& operator=(const GzFile&) = delete;
  // Reads exactly n bytes or fails naming the file, what was being read and from which offset.
  void read(void* dst, int64_t n, const char* what, int64_t offset, const char* op) {
    auto* p = static_cast<char*>(dst);
    int64_t done = 0;
    while (done < n) {
      const unsigned chunk = static_cast<unsigned>(std::min<int64_t>(n - done, 1 << 26));
      const int got = gzread(f, p + done, chunk);
      if (got <= 0) break;
      done += got;
    }
    GCQ_CHECK(done == n, op,
              path << ": truncated or damaged at byte " << offset + done << ": expected " << n << " bytes of " << what
                   << " from byte " << offset << ", got " << done);
  }
};

}  // namespace

torch::Tensor load_idx(const std::string& path, int64_t limit) {
  const char* op = "gcq::load_idx";
  GCQ_CHECK(limit >= 0, op, "limit = " << limit << ", expected >= 0 (0: all)");
  GzFile gz(path, op);
  unsigned char magic[4];
  gz.read(magic, 4, "IDX magic number", 0, op);
  GCQ_CHECK(magic[0] == 0 && magic[1] == 0, op,
            path << ": not an IDX file (its first two bytes are " << int(magic[0]) << ", " << int(magic[1])
                 << ", expected 0, 0)");
  GCQ_CHECK(magic[2] == 0x08, op,
            path << ": IDX data type 0x" << std::hex << int(magic[2]) << std::dec
                 << ", expected 0x08 (unsigned bytes)");
  const int dims = magic[3];
  GCQ_CHECK(dims >= 1 && dims <= 4, op, path << ": IDX with " << dims << " dimensions, expected 1 to 4");
  std::vector<int64_t> shape;
  for (int d = 0; d < dims; ++d) {
    unsigned char b[4];
    gz.read(b, 4, "IDX dimension", 4 + 4 * d, op);
    shape.push_back((int64_t(b[0]) << 24) | (int64_t(b[1]) << 16) | (int64_t(b[2]) << 8) | int64_t(b[3]));
    GCQ_CHECK(shape.back() >= 1 && (d == 0 || shape.back() <= 65536), op,
              path << ": IDX dimension " << d << " is " << shape.back() << ", expected 1.." << (d ? 65536 : 1 << 30));
  }
  if (limit > 0) shape[0] = std::min(shape[0], limit);
  // What the header claims must fit the file: its bytes as they are, or, gzip-compressed,
  // deflate's best ratio (1032:1) of them.
  int64_t claimed = 1;
  for (const int64_t d : shape) claimed = claimed > (int64_t{1} << 40) / d ? int64_t{1} << 41 : claimed * d;
  std::error_code ec;
  const auto file_bytes = static_cast<int64_t>(std::filesystem::file_size(path, ec));
  const bool gzipped = gzdirect(gz.f) == 0;
  const int64_t most = gzipped ? 1032 * file_bytes : file_bytes - (4 + 4 * dims);
  GCQ_CHECK(claimed <= kMaxIdxBytes, op,
            path << ": IDX dimensions " << shape_str(shape) << " claim " << claimed << " bytes, more than the "
                 << kMaxIdxBytes << " an IDX file may hold");
  GCQ_CHECK(gzipped || claimed <= most, op,
            path << ": truncated or damaged at byte " << file_bytes << ": IDX dimensions " << shape_str(shape)
                 << " claim " << claimed << " bytes of data from byte " << 4 + 4 * dims << ", the file has "
                 << std::max<int64_t>(most, 0));
  GCQ_CHECK(!gzipped || claimed <= most, op,
            path << ": IDX dimensions " << shape_str(shape) << " claim " << claimed
                 << " bytes, more than the gzip-compressed file's " << file_bytes << " bytes can hold");
  auto out = torch::empty(shape, torch::kUInt8);
  gz.read(out.data_ptr<uint8_t>(), out.numel(), "data", 4 + 4 * dims, op);
  return out;
}

FashionMnist load_fashion_mnist(const std::string& dir, const std::string& split, int64_t limit) {
  const char* op = "gcq::load_fashion_mnist";
  GCQ_CHECK(split == "train" || split == "t10k", op, "split '" << split << "', expected 'train' or 't10k'");
  GCQ_CHECK(limit >= 0, op, "limit = " << limit << ", expected >= 0 (0: all)");
  const std::string img_path = dir + "/" + split + "-images-idx3-ubyte.gz";
  const std::string lab_path = dir + "/" + split + "-labels-idx1-ubyte.gz";
  for (const auto& p : {img_path, lab_path})
    GCQ_CHECK(file_exists(p), op,
              p << ": not found; install Fashion-MNIST with `apt-get install dataset-fashion-mnist` "
                   "(or point data.dir at a folder holding its four .gz files)");
  FashionMnist d;
  d.images = load_idx(img_path, limit);
  GCQ_CHECK(d.images.dim() == 3 && d.images.size(1) == 28 && d.images.size(2) == 28, op,
            img_path << ": holds " << shape_str(d.images.sizes()) << ", expected images (N, 28, 28)");
  auto labels = load_idx(lab_path, limit);
  GCQ_CHECK(labels.dim() == 1, op, lab_path << ": holds " << shape_str(labels.sizes()) << ", expected labels (N)");
  GCQ_CHECK(labels.size(0) == d.images.size(0), op,
            img_path << " holds " << d.images.size(0) << " images but " << lab_path << " " << labels.size(0)
                     << " labels");
  const int64_t bad = (labels >= 10).sum().item<int64_t>();
  GCQ_CHECK(bad == 0, op, lab_path << ": " << bad << " labels outside 0..9");
  d.labels = labels.to(torch::kLong);
  return d;
}

// ---------------------------------------------------------------------------- CIFAR-10

ImageSet load_cifar10(const std::string& dir, bool test, int64_t limit) {
  const char* op = "gcq cifar10";
  GCQ_CHECK(!dir.empty(), op, "data.dir must name the folder of CIFAR-10's binary batches (cifar-10-batches-bin)");
  std::string root = dir;
  if (fs::is_directory(fs::path(dir) / "cifar-10-batches-bin")) root = (fs::path(dir) / "cifar-10-batches-bin").string();
  GCQ_CHECK(fs::is_directory(root), op, "data.dir: " << dir << " is not a folder");
  std::vector<std::string> files;
  if (test) {
    files.push_back(root + "/test_batch.bin");
  } else {
    for (int b = 1; b <= 5; ++b) files.push_back(root + "/data_batch_" + std::to_string(b) + ".bin");
  }
  constexpr int64_t kRecord = 1 + 3 * 32 * 32;
  std::vector<torch::Tensor> images, labels;
  int64_t total = 0;
  for (const auto& f : files) {
    if (limit > 0 && total >= limit) break;
    GCQ_CHECK(file_exists(f), op,
              f << ": not found (CIFAR-10's binary version: data_batch_1.bin .. data_batch_5.bin and test_batch.bin)");
    std::error_code ec;
    const auto bytes = static_cast<int64_t>(fs::file_size(f, ec));
    GCQ_CHECK(!ec && bytes > 0 && bytes % kRecord == 0, op,
              f << ": " << bytes << " bytes, expected a whole number of " << kRecord
                << "-byte records (a label byte and 3 x 32 x 32 pixel bytes; 10000 records a batch)");
    int64_t n = bytes / kRecord;
    GCQ_CHECK(n <= kMaxCifarRecords, op,
              f << ": " << n << " records, more than the " << kMaxCifarRecords
                << " a batch may hold (CIFAR-10's batches hold 10000)");
    if (limit > 0) n = std::min(n, limit - total);
    std::vector<uint8_t> buf(static_cast<size_t>(n * kRecord));
    std::ifstream in(f, std::ios::binary);
    in.read(reinterpret_cast<char*>(buf.data()), static_cast<std::streamsize>(buf.size()));
    GCQ_CHECK(in.gcount() == static_cast<std::streamsize>(buf.size()), op,
              f << ": read " << in.gcount() << " of " << buf.size() << " bytes");
    auto rec = torch::from_blob(buf.data(), {n, kRecord}, torch::kUInt8);
    auto lab = rec.select(1, 0).to(torch::kLong);
    const auto bad = (lab >= 10).nonzero();
    GCQ_CHECK(bad.size(0) == 0, op,
              f << ": record " << (bad.size(0) ? bad[0][0].item<int64_t>() : 0) << " (byte "
                << (bad.size(0) ? bad[0][0].item<int64_t>() * kRecord : 0) << ") has label "
                << (bad.size(0) ? lab[bad[0][0]].item<int64_t>() : 0) << ", expected 0..9");
    images.push_back(rec.narrow(1, 1, kRecord - 1).reshape({n, 3, 32, 32}).permute({0, 2, 3, 1}).contiguous());
    labels.push_back(lab);
    total += n;
  }
  ImageSet s{torch::cat(images), torch::cat(labels), {}};
  // The class names, from batches.meta.txt when it is there.
  std::ifstream meta(root + "/batches.meta.txt");
  for (std::string line; std::getline(meta, line);)
    if (!line.empty() && line.find_first_not_of(" \r") != std::string::npos) s.classes.push_back(line.substr(0, line.find('\r')));
  if (s.classes.size() != 10)
    s.classes = {"airplane", "automobile", "bird", "cat", "deer", "dog", "frog", "horse", "ship", "truck"};
  return s;
}

// ---------------------------------------------------------------------------- image folders

torch::Tensor fit_images(const torch::Tensor& images, int64_t height, int64_t width) {
  GCQ_CHECK(images.dim() == 4 && images.scalar_type() == torch::kUInt8 &&
                (images.size(3) == 1 || images.size(3) == 3 || images.size(3) == 4),
            "gcq::fit_images", "expected uint8 images (N, H, W, C), C in {1, 3, 4}, got " << shape_str(images.sizes()));
  if (width <= 0) width = height;
  const int64_t N = images.size(0), h = images.size(1), w = images.size(2);
  // The largest central crop of the target's aspect: all of one side, the middle of the other.
  const bool wider = w * height > h * width;
  const int64_t ch = wider ? h : std::max<int64_t>(1, (w * height + width / 2) / width);
  const int64_t cw = wider ? std::max<int64_t>(1, (h * width + height / 2) / height) : w;
  auto rgb = images.size(3) >= 3 ? images.narrow(3, 0, 3) : images.expand({N, h, w, 3});
  auto crop = rgb.narrow(1, (h - ch) / 2, ch).narrow(2, (w - cw) / 2, cw);
  if (ch == height && cw == width) return crop.contiguous();
  auto x = crop.permute({0, 3, 1, 2}).to(torch::kFloat32);
  namespace F = torch::nn::functional;
  x = ch >= height && cw >= width ? torch::adaptive_avg_pool2d(x, {height, width})
                                  : F::interpolate(x, F::InterpolateFuncOptions()
                                                          .size(std::vector<int64_t>{height, width})
                                                          .mode(torch::kBilinear)
                                                          .align_corners(false));
  return x.permute({0, 2, 3, 1}).round().clamp(0, 255).to(torch::kUInt8).contiguous();
}

namespace {

bool is_image_file(const fs::path& p) {
  auto ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
  return ext == ".png" || ext == ".jpg" || ext == ".jpeg";
}

// The images of a class folder, recursively, in name order.
std::vector<std::string> images_under(const fs::path& dir, bool recursive) {
  std::vector<std::string> out;
  if (recursive) {
    for (const auto& e : fs::recursive_directory_iterator(dir))
      if (e.is_regular_file() && is_image_file(e.path())) out.push_back(e.path().string());
  } else {
    for (const auto& e : fs::directory_iterator(dir))
      if (e.is_regular_file() && is_image_file(e.path())) out.push_back(e.path().string());
  }
  std::sort(out.begin(), out.end());
  return out;
}

// class name -> its images: a subfolder each, and the images directly in `root` as a class
// named after it.
std::map<std::string, std::vector<std::string>> class_files(const fs::path& root) {
  std::map<std::string, std::vector<std::string>> out;
  for (const auto& e : fs::directory_iterator(root))
    if (e.is_directory()) {
      auto files = images_under(e.path(), true);
      if (!files.empty()) out[e.path().filename().string()] = std::move(files);
    }
  auto loose = images_under(root, false);
  if (!loose.empty()) out[root.filename().string()] = std::move(loose);
  return out;
}

// Files in round-robin order over the classes (the first of each class, then the second ...),
// so that a limit keeps every class; labels are indices into `classes`.
ImageSet read_images(const std::vector<std::pair<std::string, int64_t>>& files, const std::vector<std::string>& classes,
                     int64_t side, int64_t width) {
  ImageSet s;
  s.classes = classes;
  s.images = torch::empty({static_cast<int64_t>(files.size()), side, width, 3}, torch::kUInt8);
  s.labels = torch::empty({static_cast<int64_t>(files.size())}, torch::kInt64);
  for (size_t i = 0; i < files.size(); ++i) {
    s.images[static_cast<int64_t>(i)] = fit_images(load_image(files[i].first).unsqueeze(0), side, width)[0];
    s.labels[static_cast<int64_t>(i)] = files[i].second;
  }
  return s;
}

std::vector<std::pair<std::string, int64_t>> interleave(const std::vector<std::vector<std::string>>& per_class,
                                                        int64_t limit) {
  std::vector<std::pair<std::string, int64_t>> out;
  size_t longest = 0;
  for (const auto& c : per_class) longest = std::max(longest, c.size());
  for (size_t i = 0; i < longest; ++i)
    for (size_t c = 0; c < per_class.size(); ++c)
      if (i < per_class[c].size() && (limit == 0 || static_cast<int64_t>(out.size()) < limit))
        out.emplace_back(per_class[c][i], static_cast<int64_t>(c));
  return out;
}

}  // namespace

ImageFolder load_image_folder(const std::string& dir, int64_t side, int64_t limit, int64_t width) {
  const char* op = "gcq image folder";
  if (width <= 0) width = side;
  GCQ_CHECK(!dir.empty(), op, "data.images must name a folder of PNG/JPEG images (class folders, ImageNet style)");
  std::error_code ec;
  GCQ_CHECK(fs::is_directory(dir, ec), op, "data.images: " << dir << " is not a folder");
  const fs::path root(dir);
  fs::path test_dir;
  for (const char* t : {"val", "test"})
    if (fs::is_directory(root / t)) test_dir = root / t;
  const bool split = fs::is_directory(root / "train") && !test_dir.empty();
  const auto train_classes = class_files(split ? root / "train" : root);
  GCQ_CHECK(!train_classes.empty(), op, "data.images: no .png, .jpg or .jpeg files in " << (split ? root / "train" : root));
  std::vector<std::string> names;
  for (const auto& [name, files] : train_classes) names.push_back(name);
  std::vector<std::vector<std::string>> train(names.size()), test(names.size());
  if (split) {
    for (const auto& [name, files] : class_files(test_dir)) {
      const auto at = std::find(names.begin(), names.end(), name);
      GCQ_CHECK(at != names.end(), op,
                test_dir / name << ": a class with no training images (expected " << root / "train" / name << ")");
      test[static_cast<size_t>(at - names.begin())] = files;
    }
    for (size_t c = 0; c < names.size(); ++c) train[c] = train_classes.at(names[c]);
  } else {
    for (size_t c = 0; c < names.size(); ++c) {
      const auto& files = train_classes.at(names[c]);
      for (size_t i = 0; i < files.size(); ++i) (i % 10 == 9 ? test : train)[c].push_back(files[i]);
    }
  }
  return {read_images(interleave(train, limit), names, side, width), read_images(interleave(test, limit), names, side, width)};
}

// ---------------------------------------------------------------------------- the dataset

namespace {

// Single images as one-frame episodes. The one action is the stay (a one-frame clip has no
// transition); the state is the class.
class StaticImages : public Dataset {
 public:
  StaticImages(std::string name, ImageSet train, ImageSet test, const DataOptions& o)
      : name_(std::move(name)), options_(o), classes_(train.classes) {
    const char* op = "gcq static images";
    const auto C = static_cast<int64_t>(classes_.size());
    GCQ_CHECK(train.images.size(0) >= 1, op, name_ << ": no training images");
    // A single class has no unseen worlds: both evaluation sets are its held-out images.
    unseen_from_ = C;
    if (C >= 2) {
      GCQ_CHECK(o.heldout_worlds < C, op,
                "data.heldout_worlds = " << o.heldout_worlds << " unseen classes of " << name_ << "'s " << C
                                         << " leave none to train on; expected at most " << C - 1);
      unseen_from_ = C - o.heldout_worlds;
    }
    train_ = select(train, [&](int64_t c) { return c < unseen_from_; });
    heldout_ = select(test, [&](int64_t c) { return c < unseen_from_; });
    unseen_ = unseen_from_ < C ? select(test, [&](int64_t c) { return c >= unseen_from_; }) : heldout_;
    GCQ_CHECK(train_.images.size(0) >= 1, op, name_ << ": no training images in the training classes");
    GCQ_CHECK(heldout_.images.size(0) >= 1 && unseen_.images.size(0) >= 1, op,
              name_ << ": no test images " << (heldout_.images.size(0) ? "of the unseen classes" : "of the training classes")
                    << " to evaluate on");
  }

  std::string name() const override { return name_; }
  int64_t image() const override { return train_.images.size(1); }
  int64_t image_width() const override { return train_.images.size(2); }
  int64_t channels() const override { return 3; }
  bool is_static() const override { return true; }
  std::vector<std::string> action_names() const override { return {"stay"}; }
  std::vector<std::vector<std::string>> action_moves() const override { return {{"stay"}}; }
  Episodes training() const override { return episodes(train_, 0, train_.images.size(0)); }
  // One-frame episodes whatever `steps` asks: the test images of the training classes, or of
  // the unseen ones; draw k starts k * episodes images further (wrapping).
  Episodes heldout(bool unseen, int64_t, int64_t count, int64_t draw) const override {
    const auto& pool = unseen ? unseen_ : heldout_;
    const int64_t n = pool.images.size(0);
    if (count <= 0) count = n;
    return episodes(pool, (draw * count) % n, count);
  }
  std::vector<std::string> frame_metrics() const override { return {}; }
  std::map<std::string, torch::Tensor> score(const torch::Tensor&, const torch::Tensor&,
                                             const torch::Tensor&) const override {
    return {};
  }
  std::string frame_metrics_help() const override {
    return "none: single images are scored by PSNR, SSIM, code usage and feature distances";
  }

 private:
  template <class Keep>
  static ImageSet select(const ImageSet& s, Keep keep) {
    std::vector<int64_t> idx;
    const auto* lab = s.labels.data_ptr<int64_t>();
    for (int64_t i = 0; i < s.labels.size(0); ++i)
      if (keep(lab[i])) idx.push_back(i);
    const auto index = torch::tensor(idx, torch::kInt64);
    return {s.images.index_select(0, index), s.labels.index_select(0, index), s.classes};
  }
  static Episodes episodes(const ImageSet& s, int64_t first, int64_t count) {
    const int64_t n = s.images.size(0);
    const auto index = (torch::arange(count, torch::kInt64) + first).remainder(n);
    Episodes e;
    e.frames = s.images.index_select(0, index).unsqueeze(1).contiguous();  // (E, 1, H, W, 3)
    e.actions = torch::zeros({count, 0}, torch::kInt64);
    e.state = s.labels.index_select(0, index).view({count, 1, 1}).contiguous();
    return e;
  }

  std::string name_;
  DataOptions options_;
  std::vector<std::string> classes_;
  int64_t unseen_from_ = 0;
  ImageSet train_, heldout_, unseen_;
};

ImageSet fashion_set(const DataOptions& o, const std::string& split) {
  const auto d = load_fashion_mnist(o.dir.empty() ? kFashionMnistDir : o.dir, split, o.limit);
  // Padded to 32 x 32 (black around the 28 x 28 garment), then fit to data.image.
  auto padded = torch::constant_pad_nd(d.images, {2, 2, 2, 2}, 0).unsqueeze(3);
  return {fit_images(padded, o.image), d.labels,
          {"t-shirt", "trouser", "pullover", "dress", "coat", "sandal", "shirt", "sneaker", "bag", "ankle boot"}};
}

ImageSet fit_set(ImageSet s, int64_t side) {
  s.images = fit_images(s.images, side);
  return s;
}

}  // namespace

std::unique_ptr<Dataset> make_fashion_mnist_data(const RunConfig& config) {
  const auto& o = config.data;
  return std::make_unique<StaticImages>("fashion_mnist", fashion_set(o, "train"), fashion_set(o, "t10k"), o);
}

std::unique_ptr<Dataset> make_cifar10_data(const RunConfig& config) {
  const auto& o = config.data;
  return std::make_unique<StaticImages>("cifar10", fit_set(load_cifar10(o.dir, false, o.limit), o.image),
                                        fit_set(load_cifar10(o.dir, true, o.limit), o.image), o);
}

std::unique_ptr<Dataset> make_image_folder_data(const RunConfig& config) {
  const auto& o = config.data;
  auto folder = load_image_folder(o.images, o.frame_height(), o.limit, o.frame_width());
  return std::make_unique<StaticImages>("image_folder", std::move(folder.train), std::move(folder.test), o);
}

}  // namespace gcq
