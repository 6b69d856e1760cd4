// gcq export and the archive writers: save_npz read back through NpzArray, the safetensors
// layout, an exported tiny run's names and config, and the command's errors. The export's
// numbers against an independent model are tests/test_pyref.py's.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstring>
#include <fstream>

#include "gcq/core/npz.h"
#include "gcq/models/export.h"
#include "gcq/train/train.h"
#include "test_util.h"

using namespace gcq;

namespace {

torch::Tensor read_all(const std::string& path, const std::string& name) {
  NpzArray a(path, name);
  auto t = torch::empty(a.header().shape, torch::TensorOptions().dtype(a.header().dtype));
  if (t.numel() > 0) a.read_rows(0, a.header().shape.empty() ? 1 : a.header().shape[0], t.data_ptr());
  return t;
}

std::string bytes_of(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), {});
}

// A tiny GCQ run trained for one step, made once per process.
const std::string& tiny_run() {
  static const std::string dir = [] {
    const auto d = test::temp_dir("export_run") + "/run";
    Json cfg = schema().defaults();
    schema().merge(cfg,
                   {{"data", {{"mazes", 2}}},
                    {"cann", {{"n", 8}}},
                    {"model", {{"width", 16}, {"depth", 1}, {"heads", 2}, {"patch", 8}, {"static_modules", 16}, {"moving_modules", 4}}},
                    {"train", {{"steps", 1}, {"batch", 2}, {"clip", 3}}}},
                   "test");
    train_world_model(cfg, d, false);
    return d;
  }();
  return dir;
}

}  // namespace

TEST(Npz, SaveNpzRoundTripsThroughTheReader) {
  const auto dir = test::temp_dir("npz_write");
  const auto f = torch::arange(24, torch::kFloat32).view({2, 3, 4});
  const auto i = torch::tensor({int64_t{-5}, int64_t{7}, int64_t{1} << 40}, torch::kInt64);
  const auto u = torch::tensor({1, 2, 250}, torch::kUInt8);
  const auto scalar = torch::tensor(3.5, torch::kFloat64);
  save_npz(dir + "/a.npz", {{"f", f.transpose(1, 2)}, {"i", i}, {"u", u}, {"s", scalar}, {"dotted.name", f}});
  EXPECT_TRUE(torch::equal(read_all(dir + "/a.npz", "f"), f.transpose(1, 2).contiguous()));
  EXPECT_TRUE(torch::equal(read_all(dir + "/a.npz", "i"), i));
  EXPECT_TRUE(torch::equal(read_all(dir + "/a.npz", "u"), u));
  EXPECT_EQ(read_all(dir + "/a.npz", "s").item<double>(), 3.5);
  EXPECT_TRUE(torch::equal(read_all(dir + "/a.npz", "dotted.name"), f));
  EXPECT_NE(test::error_of([&] { save_npz(dir + "/b.npz", {{"x", f}, {"x", f}}); }).find("given twice"), std::string::npos);
  EXPECT_NE(test::error_of([&] { save_npz(dir + "/no/such/c.npz", {{"x", f}}); }).find("no/such/c.npz"), std::string::npos);
  EXPECT_FALSE(std::filesystem::exists(dir + "/b.npz"));
}

TEST(Export, SafetensorsLayout) {
  const auto dir = test::temp_dir("safetensors");
  const auto a = torch::arange(6, torch::kFloat32).view({2, 3});
  const auto b = torch::tensor({4, 5}, torch::kInt64);
  save_safetensors(dir + "/t.safetensors", {{"a", a}, {"b", b}}, {{"note", "{\"k\": 1}"}});
  const auto bytes = bytes_of(dir + "/t.safetensors");
  uint64_t n = 0;
  for (int k = 7; k >= 0; --k) n = (n << 8) | static_cast<uint8_t>(bytes[k]);
  ASSERT_EQ((8 + n) % 8, 0u);
  const auto header = Json::parse(bytes.substr(8, n));
  EXPECT_EQ(header["__metadata__"]["note"], "{\"k\": 1}");
  EXPECT_EQ(header["a"]["dtype"], "F32");
  EXPECT_EQ(header["a"]["shape"], Json::array({2, 3}));
  EXPECT_EQ(header["b"]["dtype"], "I64");
  const auto ob = header["b"]["data_offsets"].get<std::vector<int64_t>>();
  EXPECT_EQ(bytes.size(), 8 + n + static_cast<size_t>(ob[1]));
  int64_t second = 0;
  std::memcpy(&second, bytes.data() + 8 + n + ob[0] + 8, 8);
  EXPECT_EQ(second, 5);
}

TEST(Export, WritesEveryTensorAndTheConfig) {
  const auto& run = tiny_run();
  const auto s = export_run(run, "", "auto");
  EXPECT_EQ(s.path, run + "/export.npz");
  EXPECT_EQ(s.format, "npz");
  Json cfg;
  auto model = load_model(run, &cfg, false);
  int64_t count = 0;
  for (const auto& p : model->module().named_parameters()) {
    EXPECT_TRUE(torch::equal(read_all(s.path, p.key()), p.value().detach())) << p.key();
    ++count;
  }
  for (const auto& b : model->module().named_buffers()) {
    EXPECT_TRUE(torch::equal(read_all(s.path, b.key()), b.value())) << b.key();
    ++count;
  }
  EXPECT_EQ(s.tensors, count);
  auto text = [&](const std::string& member) {
    const auto t = read_all(s.path, member);
    return std::string(reinterpret_cast<const char*>(t.data_ptr<uint8_t>()), static_cast<size_t>(t.numel()));
  };
  EXPECT_EQ(Json::parse(text("config.json")), cfg);
  const auto meta = Json::parse(text("export.json"));
  EXPECT_EQ(meta["format"], kExportFormat);
  EXPECT_EQ(meta["kind"], "gcq");
  EXPECT_EQ(meta["backbone"]["codes"], 20);
  EXPECT_EQ(meta["action_map"]["displacements"].size(), 5u);  // the maze's five actions
  EXPECT_EQ(meta["codebook"]["side"], 8);
  const auto st = export_run(run, run + "/model.safetensors", "auto");
  EXPECT_EQ(st.format, "safetensors");
  EXPECT_EQ(st.tensors, count);
}

TEST(Export, ErrorsNameTheRunOrTheFile) {
  const auto dir = test::temp_dir("export_errors");
  EXPECT_NE(test::error_of([&] { export_run(dir + "/none", "", "auto"); }).find("no such run folder"), std::string::npos);
  EXPECT_NE(test::error_of([&] { export_run(dir, "", "auto"); }).find("no checkpoint"), std::string::npos);
  const auto& run = tiny_run();
  EXPECT_NE(test::error_of([&] { export_run(run, "", "onnx"); }).find("--format must be"), std::string::npos);
  EXPECT_NE(test::error_of([&] { export_run(run, dir + "/missing/x.npz", "auto"); }).find("does not exist"),
            std::string::npos);
#ifdef GCQ_CLI_PATH
  const auto r = test::gcq_cli("export --run " + dir + "/none");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("gcq export: error:"), std::string::npos) << r.out;
  EXPECT_EQ(std::count(r.out.begin(), r.out.end(), '\n'), 1) << r.out;
#endif
}
