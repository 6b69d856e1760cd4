// The fuzz targets' seed corpora: small valid files made by gcq's own writers (and, for
// JPEG, IDX, CIFAR-10, HDF5 and .npz, which gcq only reads, by libjpeg, zlib and the tests'
// HDF5 and zip writers). fuzz_seeds DIR (the fuzzing program under that name) writes
// DIR/<target>/.
#include <jpeglib.h>
#include <zlib.h>

#include <cstdio>

#include "fuzz.h"

#include "factor_files.h"
#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/episodes.h"
#include "gcq/options.h"

namespace {

namespace fs = std::filesystem;
using gcq::test::read_bytes;
using gcq::test::write_file_bytes;

torch::Tensor pattern(std::vector<int64_t> shape) {
  return torch::arange(0, torch::tensor(shape).prod().item<int64_t>(), torch::kInt64)
      .remainder(251)
      .to(torch::kUInt8)
      .reshape(shape);
}

void write_jpeg(const std::string& path, const torch::Tensor& image, bool progressive) {
  const auto img = image.contiguous();
  FILE* f = std::fopen(path.c_str(), "wb");
  jpeg_compress_struct c;
  jpeg_error_mgr err;
  c.err = jpeg_std_error(&err);
  jpeg_create_compress(&c);
  jpeg_stdio_dest(&c, f);
  c.image_width = static_cast<JDIMENSION>(img.size(1));
  c.image_height = static_cast<JDIMENSION>(img.size(0));
  c.input_components = static_cast<int>(img.size(2));
  c.in_color_space = img.size(2) == 1 ? JCS_GRAYSCALE : JCS_RGB;
  jpeg_set_defaults(&c);
  jpeg_set_quality(&c, 75, TRUE);
  if (progressive) jpeg_simple_progression(&c);
  jpeg_start_compress(&c, TRUE);
  for (int64_t y = 0; y < img.size(0); ++y) {
    JSAMPROW row = img.data_ptr<uint8_t>() + y * img.size(1) * img.size(2);
    jpeg_write_scanlines(&c, &row, 1);
  }
  jpeg_finish_compress(&c);
  jpeg_destroy_compress(&c);
  std::fclose(f);
}

std::string idx_bytes(const torch::Tensor& t) {
  std::string out = {0, 0, 8, static_cast<char>(t.dim())};
  for (int64_t d = 0; d < t.dim(); ++d)
    for (int s = 24; s >= 0; s -= 8) out += static_cast<char>((t.size(d) >> s) & 0xff);
  return out + gcq::test::tensor_bytes(t);
}

void write_gz(const std::string& path, const std::string& bytes) {
  gzFile f = gzopen(path.c_str(), "wb");
  gzwrite(f, bytes.data(), static_cast<unsigned>(bytes.size()));
  gzclose(f);
}

}  // namespace

namespace gcq::fuzz {

void write_seeds(const std::string& to) {
  const fs::path out = to;
  auto dir = [&](const char* target) {
    fs::create_directories(out / target);
    return out / target;
  };

  const auto npy = dir("npy");
  gcq::save_npy((npy / "u8.npy").string(), pattern({2, 3, 4}));
  gcq::save_npy((npy / "f32.npy").string(), torch::linspace(0, 1, 6).reshape({2, 3}));
  gcq::save_npy((npy / "i64.npy").string(), torch::arange(5, torch::kInt64));
  gcq::save_npy((npy / "bool.npy").string(), torch::tensor({true, false}));
  gcq::save_npy((npy / "scalar.npy").string(), torch::tensor(2.5, torch::kFloat64));

  const auto npz = dir("npz");
  const auto images = pattern({3, 4, 4, 3});
  const std::string member = gcq::test::npy_bytes("|u1", images.sizes().vec(), gcq::test::tensor_bytes(images));
  gcq::test::write_zip((npz / "stored.npz").string(), {{"images.npy", member}}, false);
  gcq::test::write_zip((npz / "deflated.npz").string(), {{"labels.npy", member}, {"images.npy", member}}, true);

  const auto png = dir("png");
  gcq::save_png((png / "rgb.png").string(), pattern({5, 7, 3}));
  gcq::save_png((png / "rgba.png").string(), pattern({4, 3, 4}));

  const auto jpeg = dir("jpeg");
  write_jpeg((jpeg / "rgb.jpg").string(), pattern({8, 9, 3}), false);
  write_jpeg((jpeg / "gray.jpg").string(), pattern({9, 8, 1}), false);
  write_jpeg((jpeg / "progressive.jpg").string(), pattern({16, 16, 3}), true);

  const auto idx = dir("idx");
  write_file_bytes((idx / "images.idx").string(), idx_bytes(pattern({2, 4, 4})));
  write_file_bytes((idx / "labels.idx").string(), idx_bytes(pattern({6})));
  write_gz((idx / "images.idx.gz").string(), idx_bytes(pattern({3, 2, 2})));

  const auto cifar = dir("cifar");
  {
    auto records = pattern({2, 3073});
    records.select(1, 0).fill_(3);
    write_file_bytes((cifar / "two.bin").string(),
                     gcq::test::tensor_bytes(records) + "\n@@\nairplane\nautomobile\nbird\ncat\ndeer\ndog\nfrog\nhorse\nship\ntruck\n");
  }

  const auto h5 = dir("shapes_h5");
  {
    gcq::test::H5Layout l;
    l.sizes = {1, 1, 1, 1, 1, 2};
    l.side = 4;
    gcq::test::write_shapes_h5((h5 / "small.h5").string(), l);
    l.chunked = true;
    gcq::test::write_shapes_h5((h5 / "chunked.h5").string(), l);
    l.chunked = false;
    l.latest_format = true;
    gcq::test::write_shapes_h5((h5 / "latest.h5").string(), l);
  }

  const auto ckpt = dir("checkpoint");
  {
    torch::nn::Sequential model(torch::nn::Linear(2, 3), torch::nn::BatchNorm1d(3));
    torch::optim::Adam adam(model->parameters());
    gcq::CheckpointState state;
    state.step = 7;
    state.config = {{"train", {{"steps", 7}}}};
    state.extra = {{"best", 0.5}};
    gcq::save_checkpoint((ckpt / "adam.pt").string(), *model, &adam, state);
    gcq::save_checkpoint((ckpt / "no_optimizer.pt").string(), *model, nullptr, state);
  }

  const auto episodes = dir("episodes");
  {
    const auto tmp = out / "episodes.tmp";
    gcq::EpisodeFolder f;
    f.name = "seed";
    f.actions = {"stay", "right"};
    f.moves = {{"stay"}, {"+theta"}};
    f.state_names = {"x"};
    f.episodes.frames = pattern({2, 3, 8, 8, 3});
    f.episodes.actions = torch::tensor({{0, 1}, {1, 1}}, torch::kInt64);
    f.episodes.intended = f.episodes.actions.clone();
    f.episodes.state = torch::zeros({2, 3, 1}, torch::kInt64);
    f.worlds = torch::tensor({0, 1}, torch::kInt64);
    gcq::save_episode_folder(tmp.string(), f);
    std::string joined;
    for (const char* name : {"meta.json", "frames.npy", "actions.npy", "intended.npy", "worlds.npy", "state.npy"})
      joined += (joined.empty() ? "" : "\n@@\n") + read_bytes((tmp / name).string());
    write_file_bytes((episodes / "folder").string(), joined);
    fs::remove_all(tmp);
  }

  const auto config = dir("config");
  write_file_bytes((config / "empty").string(), "{}");
  write_file_bytes((config / "sections").string(),
                   R"({"cann": {"n": 32}, "train": {"steps": 5}, "data": {"name": "maze"}, "model": {"depth": 2}})");
  write_file_bytes((config / "flags").string(),
                   std::string("{\"train\": {\"steps\": 3}}") + '\0' + "train.steps 4\ndata.name episodes\ncann.n 16");
  write_file_bytes((config / "defaults").string(), gcq::schema().defaults().dump());
}

}  // namespace gcq::fuzz
