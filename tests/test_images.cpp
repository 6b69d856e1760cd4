// Single images (data/images.h): the IDX, CIFAR-10 and image-folder loaders with their
// corruption errors, fit_images against a slow reference, the held-out classes, and single
// images through gcq train, eval and predict.
#include <gtest/gtest.h>
#include <zlib.h>

#include <filesystem>
#include <fstream>

#include "gcq/core/io.h"
#include "gcq/data/dataset.h"
#include "gcq/data/images.h"
#include "gcq/options.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
namespace fs = std::filesystem;

namespace {

void write_bytes(const std::string& path, const std::string& bytes, bool gz) {
  if (gz) {
    gzFile f = gzopen(path.c_str(), "wb");
    ASSERT_NE(f, nullptr);
    if (!bytes.empty()) {
      ASSERT_EQ(gzwrite(f, bytes.data(), static_cast<unsigned>(bytes.size())), int(bytes.size()));
    }
    gzclose(f);
  } else {
    std::ofstream(path, std::ios::binary) << bytes;
  }
}

std::string idx_bytes(uint8_t type, const std::vector<uint32_t>& dims, int64_t data_bytes) {
  std::string out = {0, 0, static_cast<char>(type), static_cast<char>(dims.size())};
  for (uint32_t d : dims)
    for (int s = 24; s >= 0; s -= 8) out.push_back(static_cast<char>(d >> s));
  for (int64_t i = 0; i < data_bytes; ++i) out.push_back(static_cast<char>(i * 7 % 256));
  return out;
}

Json static_config(const Json& data) {
  Json cfg = schema().defaults();
  schema().merge(cfg, dataset_defaults(data.value("name", "")), "test defaults");
  schema().merge(cfg, {{"data", data}}, "test");
  return cfg;
}

}  // namespace

TEST(Images, IdxReadsRawAndGzipAndNamesEveryCorruption) {
  const auto dir = gcq::test::temp_dir("idx");
  for (bool gz : {false, true}) {
    SCOPED_TRACE(gz ? "gzip" : "raw");
    const auto path = dir + (gz ? "/a.idx.gz" : "/a.idx");
    const auto good = idx_bytes(0x08, {3, 4, 5}, 60);
    write_bytes(path, good, gz);
    const auto t = load_idx(path);
    EXPECT_EQ(t.sizes(), torch::IntArrayRef({3, 4, 5}));
    EXPECT_EQ(t.scalar_type(), torch::kUInt8);
    EXPECT_EQ(t[2][3][4].item<int>(), 59 * 7 % 256);
    EXPECT_EQ(load_idx(path, 2).sizes(), torch::IntArrayRef({2, 4, 5}));
    // Truncated inside the magic number, inside each dimension, at the data's start and inside it.
    for (size_t cut : {size_t(2), size_t(4), size_t(6), size_t(10), size_t(15), size_t(16), size_t(40)}) {
      write_bytes(path, good.substr(0, cut), gz);
      const auto msg = error_of([&] { load_idx(path); });
      EXPECT_NE(msg.find(path + ": truncated or damaged at byte " + std::to_string(cut)), std::string::npos)
          << cut << ": " << msg;
    }
    // Flipped header bytes: not IDX, another data type, no or too many dimensions, a zero size.
    auto flip = [&](size_t at, char to) {
      auto b = good;
      b[at] = to;
      write_bytes(path, b, gz);
      return error_of([&] { load_idx(path); });
    };
    EXPECT_NE(flip(0, 1).find("not an IDX file"), std::string::npos);
    EXPECT_NE(flip(2, 0x0D).find("IDX data type 0xd, expected 0x08 (unsigned bytes)"), std::string::npos);
    EXPECT_NE(flip(3, 0).find("IDX with 0 dimensions, expected 1 to 4"), std::string::npos);
    EXPECT_NE(flip(3, 9).find("IDX with 9 dimensions"), std::string::npos);
    EXPECT_NE(flip(7, 0).find("IDX dimension 0 is 0"), std::string::npos);
  }
  EXPECT_NE(error_of([&] { load_idx(dir + "/none.idx"); }).find(dir + "/none.idx: not found"), std::string::npos);
}

TEST(Images, Cifar10ReadsTheBinaryBatchesAndChecksThem) {
  const auto src = gcq::test::cifar_folder(20);
  const auto train = load_cifar10(src, false), test = load_cifar10(src, true);
  EXPECT_EQ(train.images.sizes(), torch::IntArrayRef({100, 32, 32, 3}));
  EXPECT_EQ(test.images.sizes(), torch::IntArrayRef({20, 32, 32, 3}));
  EXPECT_EQ(train.labels[13].item<int64_t>(), 3);
  EXPECT_EQ(train.classes.size(), 10u);
  // Channel-major records read back as the images written (batch 2, record 5).
  EXPECT_TRUE(torch::equal(train.images[25], gcq::test::class_image(2 * 100000 + 5, 5)));
  EXPECT_EQ(load_cifar10(src, false, 30).images.size(0), 30);

  const auto dir = gcq::test::temp_dir("cifar");
  const auto batches = fs::path(dir) / "cifar-10-batches-bin";  // the archive's own folder is found
  fs::create_directories(batches);
  for (const auto& e : fs::directory_iterator(src)) fs::copy_file(e.path(), batches / e.path().filename());
  std::ofstream((batches / "batches.meta.txt").string()) << "a\nb\nc\nd\ne\nf\ng\nh\ni\nj\n\n";
  const auto nested = load_cifar10(dir, true);
  EXPECT_TRUE(torch::equal(nested.images, test.images));
  EXPECT_EQ(nested.classes[9], "j");

  const auto bad = (batches / "test_batch.bin").string();
  std::string bytes;
  {
    std::ifstream in(bad, std::ios::binary);
    bytes.assign(std::istreambuf_iterator<char>(in), {});
  }
  write_bytes(bad, bytes.substr(0, bytes.size() - 100), false);
  auto msg = error_of([&] { load_cifar10(dir, true); });
  EXPECT_NE(msg.find(bad + ": " + std::to_string(bytes.size() - 100) + " bytes, expected a whole number of 3073-byte"),
            std::string::npos)
      << msg;
  write_bytes(bad, "", false);
  EXPECT_NE(error_of([&] { load_cifar10(dir, true); }).find(bad + ": 0 bytes"), std::string::npos);
  auto wrong = bytes;
  wrong[3073] = 12;  // record 1's label
  write_bytes(bad, wrong, false);
  msg = error_of([&] { load_cifar10(dir, true); });
  EXPECT_NE(msg.find(bad + ": record 1 (byte 3073) has label 12, expected 0..9"), std::string::npos) << msg;
  fs::remove(bad);
  EXPECT_NE(error_of([&] { load_cifar10(dir, true); }).find(bad + ": not found"), std::string::npos);
  EXPECT_NE(error_of([&] { load_cifar10("", true); }).find("data.dir must name"), std::string::npos);
  fs::remove_all(dir);
}

// fit_images against the obvious loops: the central square, block means when shrinking by
// an integer factor, bilinear sampling (pixel centres, edges clamped) when growing.
TEST(Images, FitImagesMatchesSlowReferences) {
  torch::manual_seed(3);
  const auto img = torch::randint(0, 256, {2, 12, 16, 3}, torch::kUInt8);
  const auto shrunk = fit_images(img, 6);  // central 12 x 12 (columns 2..13), 2 x 2 blocks
  ASSERT_EQ(shrunk.sizes(), torch::IntArrayRef({2, 6, 6, 3}));
  auto a = img.accessor<uint8_t, 4>();
  for (int64_t n = 0; n < 2; ++n)
    for (int64_t y = 0; y < 6; ++y)
      for (int64_t x = 0; x < 6; ++x)
        for (int64_t c = 0; c < 3; ++c) {
          double sum = 0;
          for (int dy = 0; dy < 2; ++dy)
            for (int dx = 0; dx < 2; ++dx) sum += a[n][2 * y + dy][2 + 2 * x + dx][c];
          EXPECT_NEAR(shrunk[n][y][x][c].item<int>(), sum / 4, 0.5 + 1e-9);
        }
  const auto gray = torch::randint(0, 256, {1, 4, 4, 1}, torch::kUInt8);
  const auto grown = fit_images(gray, 8);
  ASSERT_EQ(grown.sizes(), torch::IntArrayRef({1, 8, 8, 3}));
  auto g = gray.accessor<uint8_t, 4>();
  for (int64_t y = 0; y < 8; ++y)
    for (int64_t x = 0; x < 8; ++x) {
      const double sy = std::clamp((y + 0.5) / 2 - 0.5, 0.0, 3.0), sx = std::clamp((x + 0.5) / 2 - 0.5, 0.0, 3.0);
      const int64_t y0 = static_cast<int64_t>(sy), x0 = static_cast<int64_t>(sx);
      const int64_t y1 = std::min<int64_t>(y0 + 1, 3), x1 = std::min<int64_t>(x0 + 1, 3);
      const double fy = sy - y0, fx = sx - x0;
      const double v = (1 - fy) * ((1 - fx) * g[0][y0][x0][0] + fx * g[0][y0][x1][0]) +
                       fy * ((1 - fx) * g[0][y1][x0][0] + fx * g[0][y1][x1][0]);
      for (int64_t c = 0; c < 3; ++c) EXPECT_NEAR(grown[0][y][x][c].item<int>(), v, 0.5 + 1e-4) << y << "," << x;
    }
  EXPECT_TRUE(torch::equal(fit_images(img.narrow(2, 2, 12), 12), img.narrow(2, 2, 12)));  // square, same side
  // Non-square targets: the largest central crop of their shape. 6 x 4 from 12 x 16: the
  // central 12 x 8 (columns 4..11), 2 x 2 blocks; 3 x 8 from 12 x 16: the central 6 x 16
  // (rows 3..8, all the width), 2 x 2 blocks.
  struct Fit {
    int64_t height, width, row0, col0;
  };
  for (const Fit f : {Fit{6, 4, 0, 4}, Fit{3, 8, 3, 0}}) {
    const auto fit = fit_images(img, f.height, f.width);
    ASSERT_EQ(fit.sizes(), torch::IntArrayRef({2, f.height, f.width, 3}));
    for (int64_t n = 0; n < 2; ++n)
      for (int64_t y = 0; y < f.height; ++y)
        for (int64_t x = 0; x < f.width; ++x)
          for (int64_t c = 0; c < 3; ++c) {
            double sum = 0;
            for (int dy = 0; dy < 2; ++dy)
              for (int dx = 0; dx < 2; ++dx) sum += a[n][f.row0 + 2 * y + dy][f.col0 + 2 * x + dx][c];
            EXPECT_NEAR(fit[n][y][x][c].item<int>(), sum / 4, 0.5 + 1e-9) << f.height << "x" << f.width;
          }
  }
  EXPECT_TRUE(torch::equal(fit_images(img, 12, 16), img));  // the image's own shape
  EXPECT_NE(error_of([&] { fit_images(torch::zeros({2, 4, 4, 2}, torch::kUInt8), 4); }).find("C in {1, 3, 4}"),
            std::string::npos);
}

TEST(Images, ImageFoldersReadClassesAndSplits) {
  const auto flat = gcq::test::class_folder(3, 10);  // every tenth image of a class is a test image
  const auto f = load_image_folder(flat, 16);
  EXPECT_EQ(f.train.images.sizes(), torch::IntArrayRef({27, 16, 16, 3}));
  EXPECT_EQ(f.test.images.size(0), 3);
  EXPECT_EQ(f.train.classes, (std::vector<std::string>{"class0", "class1", "class2"}));
  EXPECT_TRUE(torch::equal(f.train.labels.slice(0, 0, 6), torch::tensor({0, 1, 2, 0, 1, 2}, torch::kInt64)));
  // The first image of class 1 is its 40 x 48 PNG's central 40 x 40, shrunk to 16.
  const auto first = load_png(flat + "/class1/img100.png");
  EXPECT_TRUE(torch::equal(f.train.images[1], fit_images(first.unsqueeze(0), 16)[0]));
  // A limit keeps every class (round robin).
  const auto few = load_image_folder(flat, 16, 4);
  EXPECT_TRUE(torch::equal(few.train.labels, torch::tensor({0, 1, 2, 0}, torch::kInt64)));

  // ImageNet-style train/ and val/ folders; images directly in a folder are one class.
  const auto dir = gcq::test::temp_dir("image_folder");
  for (const char* split : {"train", "val"})
    for (const char* cls : {"cat", "dog"}) {
      fs::create_directories(fs::path(dir) / split / cls);
      for (int i = 0; i < (std::string(split) == "train" ? 3 : 2); ++i)
        save_png(dir + "/" + split + "/" + cls + "/" + std::to_string(i) + ".png",
                 gcq::test::generated_photo(static_cast<uint64_t>(i + 10 * cls[0] + split[0]), 20, 20, 4));
    }
  const auto s = load_image_folder(dir, 20);
  EXPECT_EQ(s.train.images.size(0), 6);
  EXPECT_EQ(s.test.images.size(0), 4);
  EXPECT_EQ(s.test.classes, (std::vector<std::string>{"cat", "dog"}));
  fs::create_directories(fs::path(dir) / "val" / "cow");
  save_png(dir + "/val/cow/0.png", gcq::test::generated_photo(1, 20, 20, 4));
  auto msg = error_of([&] { load_image_folder(dir, 20); });
  EXPECT_NE(msg.find("cow\": a class with no training images"), std::string::npos) << msg;
  fs::remove_all(fs::path(dir) / "val" / "cow");
  std::ofstream(dir + "/train/cat/9.png") << "not a png";
  msg = error_of([&] { load_image_folder(dir, 20); });
  EXPECT_NE(msg.find(dir + "/train/cat/9.png"), std::string::npos) << msg;
  const auto empty = gcq::test::temp_dir("image_folder_empty");
  EXPECT_NE(error_of([&] { load_image_folder(empty, 20); }).find("no .png, .jpg or .jpeg files"), std::string::npos);
  EXPECT_NE(error_of([&] { load_image_folder(empty + "/none", 20); }).find("is not a folder"), std::string::npos);
  fs::remove_all(dir);
  fs::remove_all(empty);
}

// The last data.heldout_worlds classes are unseen: trained on never, evaluated on their test
// images; a folder of one class has none.
TEST(Images, SingleImageDatasetsHoldOutTheLastClasses) {
  const auto ds = make_dataset(run_config(static_config({{"name", "cifar10"}, {"dir", gcq::test::cifar_folder(20)}})));
  EXPECT_TRUE(ds->is_static());
  const auto train = ds->training();
  EXPECT_EQ(train.episodes(), 5 * 16);  // classes 0..7 of 20 records a batch
  EXPECT_LT(train.state.max().item<int64_t>(), 8);
  const auto unseen = ds->heldout(true, 9, 4);
  EXPECT_EQ(unseen.steps(), 1);
  EXPECT_GE(unseen.state.min().item<int64_t>(), 8);
  EXPECT_LT(ds->heldout(false, 1, 16).state.max().item<int64_t>(), 8);
  EXPECT_TRUE(torch::equal(ds->heldout(true, 1, 4, 1).frames, unseen.frames));  // 4 unseen test images: draw 1 wraps
  auto msg = error_of([&] {
    make_dataset(run_config(static_config({{"name", "cifar10"}, {"dir", gcq::test::cifar_folder(20)},
                                           {"heldout_worlds", 10}})));
  });
  EXPECT_NE(msg.find("data.heldout_worlds = 10 unseen classes of cifar10's 10 leave none to train on"),
            std::string::npos)
      << msg;
  const auto one = make_dataset(run_config(
      static_config({{"name", "image_folder"}, {"images", gcq::test::class_folder(1, 20)}, {"image", 16}})));
  EXPECT_TRUE(torch::equal(one->heldout(true, 1, 2).frames, one->heldout(false, 1, 2).frames));
  EXPECT_EQ(one->training().frames.sizes(), torch::IntArrayRef({18, 1, 16, 16, 3}));
  // The dataset's defaults: one-frame clips of 128 images a step.
  const auto d = dataset_defaults("fashion_mnist");
  EXPECT_EQ(d["train"]["clip"], 1);
  EXPECT_EQ(d["train"]["batch"], 128);
  EXPECT_TRUE(dataset_defaults("maze").empty());
}

#ifdef GCQ_CLI_PATH
// gcq train takes the dataset's defaults (one-frame clips) under the command line's options;
// gcq eval scores reconstruction beside the mean image; gcq predict says there is nothing to
// predict; a tokenizer trains alone on single images, its dynamics stage is refused.
TEST(Images, SingleImagesTrainAndEvaluateThroughTheCommands) {
  const auto dir = gcq::test::temp_dir("static_cli");
  const std::string data = "--data.name cifar10 --data.dir " + gcq::test::cifar_folder(20);
  const std::string small = " --train.steps 3 --train.batch 8 --train.log_every 1 --threads 2";
  auto r = gcq::test::gcq_cli("train " + data + small + " --run " + dir + "/gcq");
  ASSERT_EQ(r.code, 0) << r.out;
  const auto cfg = load_json(dir + "/gcq/config.json");
  EXPECT_EQ(cfg["train"]["clip"], 1);   // the dataset's default
  EXPECT_EQ(cfg["train"]["batch"], 8);  // the command line's
  r = gcq::test::gcq_cli("eval --run " + dir + "/gcq --eval.images 12 --threads 2");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("heldout_episodes: 12 images, PSNR"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("(mean training image: "), std::string::npos) << r.out;
  const auto m = load_json(dir + "/gcq/eval/metrics.json");
  EXPECT_TRUE(m["static"].get<bool>());
  EXPECT_EQ(m["unseen_worlds"]["frames"], 4);  // the unseen classes have 4 test images
  EXPECT_GT(m["heldout_episodes"]["codes_used"].get<int64_t>(), 0);
  EXPECT_TRUE(fs::exists(dir + "/gcq/eval/report.html"));
  const auto grid = load_png(dir + "/gcq/eval/reconstructions.png");
  EXPECT_EQ(grid.size(0), 4 * 64 + 5 * 2);  // four rows of 32 px images shown x2
  r = gcq::test::gcq_cli("predict --run " + dir + "/gcq --threads 2");
  EXPECT_NE(r.code, 0);
  EXPECT_NE(r.out.find("holds single images: there is nothing to predict"), std::string::npos) << r.out;

  r = gcq::test::gcq_cli("train " + data + small + " --model.kind vq-transformer --baseline.tokenizer_steps 3 --run " +
                         dir + "/vq");
  ASSERT_EQ(r.code, 0) << r.out;
  r = gcq::test::gcq_cli("eval --run " + dir + "/vq --eval.images 12 --threads 2");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("unseen_worlds: 4 images"), std::string::npos) << r.out;
  r = gcq::test::gcq_cli("train " + data + small + " --model.kind vq-transformer --baseline.tokenizer_steps 1 --run " +
                         dir + "/vq2");
  EXPECT_NE(r.code, 0);
  EXPECT_NE(r.out.find("train.clip = 1 trains a tokenizer alone"), std::string::npos) << r.out;
  fs::remove_all(dir);
}
#endif
