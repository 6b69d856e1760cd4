// The inputs the fuzzers found (tests/data/fuzz/<target>/, each refused with gcq::Error by its
// target of fuzz/targets.h: nothing else may escape, nothing may crash), and the limits on
// what the loaders read, each refused before anything is allocated for it
// (docs/reliability.md).
#include <gtest/gtest.h>
#include <hdf5.h>
#include <jpeglib.h>
#include <malloc.h>
#include <zlib.h>

#include <filesystem>
#include <fstream>

#include "../fuzz/targets.h"
#include "factor_files.h"
#include "gcq/core/checkpoint.h"
#include "gcq/core/io.h"
#include "gcq/data/episodes.h"
#include "gcq/data/images.h"
#include "gcq/data/shapes.h"
#include "gcq/options.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::temp_dir;
namespace fs = std::filesystem;

namespace {

void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream(path, std::ios::binary | std::ios::trunc) << bytes;
}

std::string read_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

bool has(const std::string& message, const std::string& part) { return message.find(part) != std::string::npos; }

std::string be32(uint32_t v) {
  return {static_cast<char>(v >> 24), static_cast<char>(v >> 16), static_cast<char>(v >> 8), static_cast<char>(v)};
}

std::string png_chunk(const std::string& type_and_data) {
  const auto crc = static_cast<uint32_t>(
      crc32(0, reinterpret_cast<const Bytef*>(type_and_data.data()), static_cast<uInt>(type_and_data.size())));
  return be32(static_cast<uint32_t>(type_and_data.size() - 4)) + type_and_data + be32(crc);
}

// A PNG of an IHDR claiming w x h (RGB, 8 bits) and an empty IDAT.
std::string png_header(uint32_t w, uint32_t h) {
  return std::string("\x89PNG\r\n\x1a\n", 8) +
         png_chunk("IHDR" + be32(w) + be32(h) + std::string("\x08\x02\x00\x00\x00", 5)) + png_chunk("IDAT");
}

// A small JPEG (libjpeg) whose SOF0 header then claims w x h.
std::string jpeg_claiming(uint16_t w, uint16_t h) {
  unsigned char* buf = nullptr;
  unsigned long size = 0;
  jpeg_compress_struct c;
  jpeg_error_mgr err;
  c.err = jpeg_std_error(&err);
  jpeg_create_compress(&c);
  jpeg_mem_dest(&c, &buf, &size);
  c.image_width = 8;
  c.image_height = 8;
  c.input_components = 3;
  c.in_color_space = JCS_RGB;
  jpeg_set_defaults(&c);
  jpeg_start_compress(&c, TRUE);
  std::vector<uint8_t> row(8 * 3, 128);
  JSAMPROW r = row.data();
  while (c.next_scanline < 8) jpeg_write_scanlines(&c, &r, 1);
  jpeg_finish_compress(&c);
  jpeg_destroy_compress(&c);
  std::string out(reinterpret_cast<char*>(buf), size);
  std::free(buf);
  const size_t sof = out.find("\xff\xc0");
  out[sof + 5] = static_cast<char>(h >> 8), out[sof + 6] = static_cast<char>(h & 0xff);
  out[sof + 7] = static_cast<char>(w >> 8), out[sof + 8] = static_cast<char>(w & 0xff);
  return out;
}

}  // namespace

// Every kept input of every target: its loader refuses it with gcq::Error (any other
// exception fails the test; a crash ends it).
TEST(FuzzRegressions, EveryKeptInputIsRefusedWithGcqError) {
  const fs::path root = fs::path(GCQ_SOURCE_DIR) / "tests/data/fuzz";
  ASSERT_TRUE(fs::is_directory(root)) << root;
  int inputs = 0;
  for (const auto& target : gcq::fuzz::targets()) {
    if (!fs::is_directory(root / target.name)) continue;
    for (const auto& e : fs::directory_iterator(root / target.name)) {
      SCOPED_TRACE(e.path().string());
      const auto bytes = read_bytes(e.path().string());
      bool refused = false;
      try {
        target.run(bytes);
      } catch (const Error&) {
        refused = true;
      }
      EXPECT_TRUE(refused) << e.path() << " loaded; a kept input must be refused";
      ++inputs;
    }
  }
  EXPECT_GT(inputs, 0);
  fs::remove_all(gcq::fuzz::scratch_dir());
}

TEST(Limits, NpyShapeBeyondTheFileIsRefusedBeforeAllocating) {
  const auto dir = temp_dir("limits_npy");
  std::string header = "{'descr': '|u1', 'fortran_order': False, 'shape': (1099511627776,), }";
  write_bytes(dir + "/big.npy", std::string("\x93NUMPY\x01\x00", 8) + char(header.size()) + char(0) + header + "0123456789");
  const auto msg = error_of([&] { load_npy(dir + "/big.npy"); });
  EXPECT_TRUE(has(msg, "big.npy: truncated data") && has(msg, "needs 1099511627776 bytes, the file has 10")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, NpzMemberShapeBeyondTheArchiveIsRefused) {
  const auto dir = temp_dir("limits_npz");
  for (const bool deflated : {false, true}) {
    const auto path = dir + (deflated ? "/deflated.npz" : "/stored.npz");
    test::write_zip(path, {{"images.npy", test::npy_bytes("|u1", {int64_t{1} << 40}, "0123456789")}}, deflated);
    const auto msg = error_of([&] { NpzArray(path, "images"); });
    EXPECT_TRUE(has(msg, "member 'images.npy': truncated data: the .npy header says (1099511627776) uint8")) << msg;
  }
  fs::remove_all(dir);
}

TEST(Limits, IdxDimensionsBeyondTheFileAreRefused) {
  const auto dir = temp_dir("limits_idx");
  // Raw: (2^30, 65536, 65536) claims 2^62 bytes from a 16-byte file.
  write_bytes(dir + "/raw.idx", std::string("\x00\x00\x08\x03", 4) + be32(1u << 30) + be32(65536) + be32(65536));
  auto msg = error_of([&] { load_idx(dir + "/raw.idx"); });
  EXPECT_TRUE(has(msg, "raw.idx: IDX dimensions") && has(msg, "an IDX file may hold")) << msg;
  // Raw, 1000 bytes claimed, 10 there.
  write_bytes(dir + "/short.idx", std::string("\x00\x00\x08\x01", 4) + be32(1000) + "0123456789");
  msg = error_of([&] { load_idx(dir + "/short.idx"); });
  EXPECT_TRUE(has(msg, "short.idx: truncated or damaged at byte 18: IDX dimensions (1000) claim 1000 bytes of data from "
                       "byte 8, the file has 10")) << msg;
  // gzip-compressed: 10^9 bytes claimed from a file of some 40 bytes (more than 1032:1).
  const std::string body = std::string("\x00\x00\x08\x01", 4) + be32(1000000000) + "0123456789";
  gzFile gz = gzopen((dir + "/big.idx.gz").c_str(), "wb");
  gzwrite(gz, body.data(), static_cast<unsigned>(body.size()));
  gzclose(gz);
  msg = error_of([&] { load_idx(dir + "/big.idx.gz"); });
  EXPECT_TRUE(has(msg, "more than the gzip-compressed file's")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, CifarBatchOfTooManyRecordsIsRefusedBeforeReading) {
  const auto dir = temp_dir("limits_cifar");
  // A sparse file: its size says 2^20 + 1 records; nothing is on disk.
  write_bytes(dir + "/test_batch.bin", "");
  fs::resize_file(dir + "/test_batch.bin", (kMaxCifarRecords + 1) * 3073);
  const auto msg = error_of([&] { load_cifar10(dir, true); });
  EXPECT_TRUE(has(msg, "test_batch.bin: 1048577 records, more than the 1048576 a batch may hold")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, ShapesFileDimsBeyondTheFileAreRefused) {
  const auto dir = temp_dir("limits_h5");
  const auto path = dir + "/3dshapes.h5";
  // Members declared, never written: HDF5 allocates no storage, so the file stays small
  // while 'labels' claims 2^24 rows (800 MB) and 'images' 2^24 images of 64 x 64.
  H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);
  hid_t file = H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT);
  const hsize_t n = hsize_t{1} << 24, idims[4] = {n, 64, 64, 3}, ldims[2] = {n, 6};
  hid_t is = H5Screate_simple(4, idims, nullptr), ls = H5Screate_simple(2, ldims, nullptr);
  H5Dclose(H5Dcreate2(file, "images", H5T_STD_U8LE, is, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT));
  H5Dclose(H5Dcreate2(file, "labels", H5T_IEEE_F64LE, ls, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT));
  H5Sclose(is);
  H5Sclose(ls);
  H5Fclose(file);
  ASSERT_LT(fs::file_size(path), 100000u);
  const auto msg = error_of([&] { open_shapes_file(path, 8); });
  EXPECT_TRUE(has(msg, "more than 1032 times the file's")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, JsonNestedTooDeeplyIsRefused) {
  const auto dir = temp_dir("limits_json");
  write_bytes(dir + "/deep.json", std::string(100000, '[') + std::string(100000, ']'));
  auto msg = error_of([&] { load_json(dir + "/deep.json"); });
  EXPECT_TRUE(has(msg, "deep.json: JSON nested 100000 levels deep, expected at most 256")) << msg;
  // At the limit it reads; brackets inside strings do not count.
  write_bytes(dir + "/ok.json", std::string(kMaxJsonDepth, '[') + "\"[[[[\"" + std::string(kMaxJsonDepth, ']'));
  EXPECT_EQ(error_of([&] { load_json(dir + "/ok.json"); }), "");
  // A flag's value.
  Json cfg = schema().defaults();
  msg = error_of([&] { schema().apply(cfg, {{"data.dir", std::string(1000, '[') + std::string(1000, ']')}}, "command line"); });
  EXPECT_TRUE(has(msg, "--data.dir: JSON nested 1000 levels deep")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, PngDimensionsAreCappedBeforeDecoding) {
  const auto dir = temp_dir("limits_png");
  write_bytes(dir + "/huge.png", png_header(60000, 60000));
  auto msg = error_of([&] { load_png(dir + "/huge.png"); });
  EXPECT_TRUE(has(msg, "huge.png: 60000 x 60000 pixels, more than the 67108864 an image may have")) << msg;
  write_bytes(dir + "/wide.png", png_header(100000, 1));
  msg = error_of([&] { load_image(dir + "/wide.png"); });
  // Past 65536 a side libpng's own user limit refuses the header.
  EXPECT_TRUE(has(msg, "wide.png: corrupt or truncated PNG (libpng: Invalid IHDR data)")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, JpegDimensionsAreCappedBeforeDecompressing) {
  const auto dir = temp_dir("limits_jpeg");
  write_bytes(dir + "/huge.jpg", jpeg_claiming(60000, 60000));
  const auto msg = error_of([&] { load_jpeg(dir + "/huge.jpg"); });
  EXPECT_TRUE(has(msg, "huge.jpg: 60000 x 60000 pixels, more than the 67108864 an image may have")) << msg;
  fs::remove_all(dir);
}

TEST(Limits, EpisodeFolderCountsAllocateNothingBeforeTheFrames) {
  const auto dir = temp_dir("limits_episodes");
  write_bytes(dir + "/meta.json",
              R"({"format": "gcq-episodes", "version": 1, "episodes": 1000000000, "frames": 1000000, "image": 4096,
                  "actions": ["stay"], "moves": [["stay"]], "frame_files": "png"})");
  const auto msg = error_of([&] { load_episode_folder(dir); });
  EXPECT_TRUE(has(msg, "frames/000000/0000.png: missing")) << msg;
  fs::remove_all(dir);
}

// libpng's longjmp out of a damaged image skipped the destructor of load_png's row table
// (fuzz_png, tests/data/fuzz/png/leak_rows_on_longjmp.png): 8 bytes a row, every time.
TEST(FuzzRegressions, DamagedPngLeaksNothing) {
  const auto dir = temp_dir("png_leak");
  write_bytes(dir + "/cut.png", png_header(1, 60000));  // its image data ends at once
  EXPECT_TRUE(has(error_of([&] { load_png(dir + "/cut.png"); }), "corrupt or truncated PNG"));
  // Bytes in use, from the heap and from mmap (where blocks this large go).
  auto in_use = [] { return mallinfo2().uordblks + mallinfo2().hblkhd; };
  const auto before = in_use();
  for (int i = 0; i < 100; ++i) error_of([&] { load_png(dir + "/cut.png"); });
  const auto after = in_use();
  EXPECT_LT(after, before + (size_t{4} << 20)) << "100 failed loads kept " << (after - before) << " bytes";
  fs::remove_all(dir);
}

// Errors of other libraries that once escaped the loaders, each now a gcq::Error.
TEST(FuzzRegressions, ForeignErrorsBecomeGcqErrors) {
  const auto dir = temp_dir("foreign_errors");
  // A number past double's range: nlohmann's out_of_range.
  write_bytes(dir + "/big.json", "[1e999]");
  EXPECT_TRUE(has(error_of([&] { load_json(dir + "/big.json"); }), "big.json: not valid JSON"));
  // A flag value that is not UTF-8 would make the saved config undumpable.
  Json cfg = schema().defaults();
  const auto msg = error_of([&] {
    schema().apply(cfg, {{"data.dir", "\xff\xfe"}}, "command line");
    (void)cfg.dump();
  });
  EXPECT_TRUE(has(msg, "--data.dir must be UTF-8 text")) << msg;
  // meta.json's name of another type: nlohmann's type_error.
  write_bytes(dir + "/meta.json",
              R"({"format": "gcq-episodes", "version": 1, "name": 5, "episodes": 1, "frames": 2, "image": 8,
                  "actions": ["stay"], "moves": [["stay"]]})");
  EXPECT_TRUE(has(error_of([&] { load_episode_folder(dir); }), "'name' must be a string"));
  // Checkpoints: a config that is not JSON, a step that is not a scalar.
  {
    torch::serialize::OutputArchive a;
    a.write("gcq.config", torch::tensor({123, 120}, torch::kUInt8));
    a.save_to(dir + "/bad_config.pt");
  }
  EXPECT_TRUE(has(error_of([&] { checkpoint_config(dir + "/bad_config.pt"); }), "'gcq.config': not valid JSON"));
  {
    torch::nn::Linear model(2, 3);
    save_checkpoint(dir + "/good.pt", *model, nullptr, CheckpointState{});
    torch::serialize::InputArchive in;
    in.load_from(dir + "/good.pt");
    torch::serialize::OutputArchive a;
    for (const char* key : {"gcq.config", "gcq.extra", "gcq.rng"}) {
      torch::Tensor t;
      in.read(key, t);
      a.write(key, t);
    }
    torch::serialize::InputArchive params;
    in.read("model", params);
    torch::serialize::OutputArchive p;
    for (const char* key : {"weight", "bias"}) {
      torch::Tensor t;
      params.read(key, t);
      p.write(key, t);
    }
    a.write("model", p);
    a.write("gcq.step", torch::zeros({3}, torch::kInt64));
    a.save_to(dir + "/bad_step.pt");
  }
  // One damaged byte (LibTorch reads no CRC; a damaged pickle can make it allocate
  // gigabytes: fuzz_checkpoint's oom input).
  {
    torch::nn::Linear model(2, 3);
    CheckpointState state;
    state.config = {{"marker", "abcdefgh"}};
    save_checkpoint(dir + "/flipped.pt", *model, nullptr, state);
    auto bytes = read_bytes(dir + "/flipped.pt");
    bytes[bytes.find("abcdefgh") + 3] = 'X';
    write_bytes(dir + "/flipped.pt", bytes);
    const auto msg = error_of([&] { checkpoint_config(dir + "/flipped.pt"); });
    EXPECT_TRUE(has(msg, "flipped.pt: a corrupt gcq checkpoint: member") && has(msg, "its CRC does not match")) << msg;
  }
  torch::nn::Linear model(2, 3);
  const auto step = error_of([&] { load_checkpoint(dir + "/bad_step.pt", *model, nullptr); });
  EXPECT_TRUE(has(step, "bad_step.pt: a damaged checkpoint, or not gcq's (LibTorch:")) << step;
  fs::remove_all(dir);
}
