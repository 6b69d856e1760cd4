// Files, configuration and the command-line program: round trips, and the errors a user
// sees for bad files, bad options and bad inputs.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/options.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::gcq_cli;
using gcq::test::temp_dir;
namespace fs = std::filesystem;

namespace {

void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary);
  f << bytes;
}

}  // namespace

TEST(Npy, RoundTripsEveryDtype) {
  const auto dir = temp_dir("npy");
  for (auto type : {torch::kFloat32, torch::kFloat64, torch::kInt64, torch::kInt32, torch::kUInt8, torch::kInt8,
                    torch::kInt16, torch::kBool}) {
    auto t = torch::randint(0, 2, {3, 4, 5}).to(type);
    save_npy(dir + "/a.npy", t);
    auto u = load_npy(dir + "/a.npy");
    EXPECT_EQ(u.scalar_type(), type);
    EXPECT_TRUE(torch::equal(t, u)) << dtype_str(type);
  }
  for (auto shape : {std::vector<int64_t>{}, std::vector<int64_t>{7}, std::vector<int64_t>{0, 3}}) {
    auto t = torch::randn(shape);
    save_npy(dir + "/b.npy", t);
    auto u = load_npy(dir + "/b.npy");
    EXPECT_EQ(u.sizes(), t.sizes());
    EXPECT_TRUE(torch::equal(t, u));
  }
  fs::remove_all(dir);
}

TEST(Npy, ReadsHandWrittenNumpyHeader) {
  // Exactly what numpy.save writes for np.arange(6, dtype='<i8').reshape(2, 3).
  const auto dir = temp_dir("npyhand");
  std::string header = "{'descr': '<i8', 'fortran_order': False, 'shape': (2, 3), }";
  while ((10 + header.size() + 1) % 64) header += ' ';
  header += '\n';
  std::string bytes = std::string("\x93NUMPY\x01\x00", 8) + char(header.size()) + char(0) + header;
  for (int64_t i = 0; i < 6; ++i) bytes.append(reinterpret_cast<const char*>(&i), 8);
  write_bytes(dir + "/h.npy", bytes);
  EXPECT_TRUE(torch::equal(load_npy(dir + "/h.npy"), torch::arange(6).view({2, 3})));
  fs::remove_all(dir);
}

TEST(Npy, BadFilesNameTheFileAndProblem) {
  const auto dir = temp_dir("npybad");
  EXPECT_NE(error_of([&] { load_npy(dir + "/missing.npy"); }).find("missing.npy: cannot open"), std::string::npos);
  write_bytes(dir + "/junk.npy", "hello world, not numpy");
  EXPECT_NE(error_of([&] { load_npy(dir + "/junk.npy"); }).find("not a .npy file"), std::string::npos);
  save_npy(dir + "/t.npy", torch::randn({100}));
  fs::resize_file(dir + "/t.npy", 200);
  EXPECT_NE(error_of([&] { load_npy(dir + "/t.npy"); }).find("truncated data"), std::string::npos);
  std::string header = "{'descr': '<c8', 'fortran_order': False, 'shape': (2,), }";
  write_bytes(dir + "/c.npy", std::string("\x93NUMPY\x01\x00", 8) + char(header.size()) + char(0) + header);
  EXPECT_NE(error_of([&] { load_npy(dir + "/c.npy"); }).find("dtype '<c8' is not supported"), std::string::npos);
  header = "{'descr': '<f4', 'fortran_order': True, 'shape': (2, 2), }";
  write_bytes(dir + "/f.npy", std::string("\x93NUMPY\x01\x00", 8) + char(header.size()) + char(0) + header);
  EXPECT_NE(error_of([&] { load_npy(dir + "/f.npy"); }).find("Fortran"), std::string::npos);
  fs::remove_all(dir);
}

TEST(Png, RoundTripAndErrors) {
  const auto dir = temp_dir("png");
  auto img = torch::randint(0, 256, {7, 5, 3}).to(torch::kUInt8);
  save_png(dir + "/a.png", img);
  EXPECT_TRUE(torch::equal(load_png(dir + "/a.png"), img));
  save_png(dir + "/f.png", torch::full({4, 4}, 0.5));  // float grey -> 128
  EXPECT_EQ(load_png(dir + "/f.png")[0][0][0].item<int>(), 128);
  write_bytes(dir + "/bad.png", "\x89PNG\r\n\x1a\nxxxx");
  EXPECT_NE(error_of([&] { load_png(dir + "/bad.png"); }).find("bad.png: corrupt"), std::string::npos);
  EXPECT_NE(error_of([&] { save_png(dir + "/x.png", torch::zeros({2, 2, 2})); }).find("channels"), std::string::npos);
  EXPECT_FALSE(fs::exists(dir + "/x.png"));
  fs::remove_all(dir);
}

TEST(AtomicWrite, FailureLeavesTheOldFile) {
  const auto dir = temp_dir("atomic");
  save_json(dir + "/a.json", {{"x", 1}});
  EXPECT_THROW(atomic_write(dir + "/a.json", [](std::ostream&) { throw Error("interrupted"); }), Error);
  EXPECT_EQ(load_json(dir + "/a.json")["x"], 1);
  for (const auto& e : fs::directory_iterator(dir)) EXPECT_EQ(e.path().filename(), "a.json");  // no temp left
  fs::remove_all(dir);
}

TEST(Config, PrecedenceAndErrors) {
  const auto& s = schema();
  Json cfg = s.defaults();
  EXPECT_EQ(cfg["cann"]["n"], 16);
  s.merge(cfg, {{"cann", {{"n", 8}}}, {"codebook", {{"resolution", 2}}}}, "run.json");
  s.apply(cfg, {{"cann.n", "12"}, {"codebook.amplitude", "cann"}}, "command line");
  EXPECT_EQ(cfg["cann"]["n"], 12);
  EXPECT_EQ(cfg["codebook"]["resolution"], 2);
  EXPECT_EQ(codebook_config(cfg).amplitude, "cann");
  EXPECT_NE(error_of([&] { s.merge(cfg, {{"cann", {{"size", 8}}}}, "run.json"); }).find("run.json: unknown option 'cann.size'"),
            std::string::npos);
  EXPECT_NE(error_of([&] { s.merge(cfg, {{"canon", 1}}, "run.json"); }).find("unknown option 'canon'"), std::string::npos);
  auto msg = error_of([&] { s.apply(cfg, {{"cann.n", "1.5"}}, "command line"); });
  EXPECT_NE(msg.find("--cann.n must be an integer in [2, 256], got '1.5'"), std::string::npos) << msg;
  EXPECT_NE(error_of([&] { s.apply(cfg, {{"quantizer.matcher", "fastest"}}, "command line"); }).find("one of"),
            std::string::npos);
  auto map = action_map(s.defaults(), 8);
  EXPECT_EQ(map.num_actions(), 625);
}

// ---------------------------------------------------------------------------- the program

TEST(Cli, CodebookAndQuantizeRoundTrip) {
  const auto dir = temp_dir("cli");
  auto r = gcq_cli("codebook --cann.n 8 --out " + dir + "/cb.npy");
  ASSERT_EQ(r.code, 0) << r.out;
  auto codes = load_npy(dir + "/cb.npy");
  ASSERT_EQ(codes.sizes(), (std::vector<int64_t>{64, 64}));

  // Latents that are exact trajectories of known bases: 2 clips, 5 frames, 4 modules in 2 groups.
  torch::manual_seed(2);
  Json cfg = schema().defaults();
  cfg["cann"]["n"] = 8;
  cfg["actions"]["groups"] = 2;
  save_json(dir + "/cfg.json", {{"cann", {{"n", 8}}}, {"actions", {{"groups", 2}}}});
  auto map = action_map(cfg, 4);
  auto actions = torch::randint(25, {2, 4}, torch::kInt64);
  auto shifts = map.cumulative_shifts(actions, 8);
  auto base = torch::randint(64, {2, 4}, torch::kInt64);
  auto i = base.div(8, "floor").unsqueeze(1), j = base.remainder(8).unsqueeze(1);
  auto idx = (i + shifts.select(3, 0)).remainder(8) * 8 + (j + shifts.select(3, 1)).remainder(8);
  auto latents = codes.index_select(0, idx.view({-1})).view({2, 5, 4, 64}) + 0.05 * torch::randn({2, 5, 4, 64});
  save_npy(dir + "/s.npy", latents);
  save_npy(dir + "/a.npy", actions.to(torch::kInt32));
  r = gcq_cli("quantize --config " + dir + "/cfg.json --latents " + dir + "/s.npy --actions " + dir + "/a.npy --out " +
              dir + "/q");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_TRUE(torch::equal(load_npy(dir + "/q/indices.npy"), base));
  EXPECT_EQ(load_npy(dir + "/q/quantized.npy").sizes(), latents.sizes());
  EXPECT_EQ(load_json(dir + "/q/config.json")["actions"]["groups"], 2);
  fs::remove_all(dir);
}

TEST(Cli, UsageErrorsAreOneLineInGcqsVoiceWithExitStatus2) {
  // Each wrong command line: exit status 2 and exactly one line, naming the command, what is
  // wrong, and the fix where there is one (docs/commands.md, "Usage errors").
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"train --trian.steps 5", "gcq train: error: unknown option --trian.steps (did you mean --train.steps?)"},
      {"train --trian.steps=5", "gcq train: error: unknown option --trian.steps (did you mean --train.steps?)"},
      {"train --zzzzzzzzzz 3", "gcq train: error: unknown option --zzzzzzzzzz; see gcq train --help"},
      {"codebook --actions.groups 1", "gcq codebook: error: --actions.groups is not an option of gcq codebook (taken by gcq quantize)"},
      {"train --train.steps", "gcq train: error: option --train.steps needs a value"},
      {"trian", "gcq: error: unknown command 'trian' (did you mean 'train'?); commands: cann, codebook"},
      {"data inspct", "gcq data: error: unknown command 'inspct' (did you mean 'inspect'?); commands: inspect, validate"},
      {"data", "gcq data: error: a subcommand is required"},
      {"train extra", "gcq train: error: unexpected argument 'extra'; see gcq train --help"},
      {"codebook --cann.n banana", "gcq codebook: error: [gcq::config] command line: --cann.n must be an integer"},
      {"experiment nope", "gcq experiment: error: unknown experiment 'nope'"},
      {"experiment codes --preset huge", "gcq experiment: error:"},
      {"experiment codes --seeds 0", "gcq experiment: error: --seeds: Value 0 not in range 1 to 100"},
  };
  for (const auto& [args, want] : cases) {
    const auto r = gcq_cli(args);
    EXPECT_EQ(r.code, 2) << args << "\n" << r.out;
    EXPECT_EQ(r.out.rfind(want, 0), 0u) << args << "\n" << r.out;
    EXPECT_EQ(std::count(r.out.begin(), r.out.end(), '\n'), 1) << args << "\n" << r.out;
  }
  const auto help = gcq_cli("train --help");
  EXPECT_EQ(help.code, 0) << help.out;
  EXPECT_NE(help.out.find("--train.steps"), std::string::npos);
}

TEST(Cli, BadInputGivesClearErrors) {
  const auto dir = temp_dir("clibad");
  save_npy(dir + "/s3.npy", torch::randn({2, 5, 64}));
  auto r = gcq_cli("quantize --latents " + dir + "/s3.npy --actions " + dir + "/none.npy");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("s3.npy: latents must be (B, T, M, D), got (2, 5, 64)"), std::string::npos) << r.out;
  save_npy(dir + "/s.npy", torch::randn({2, 5, 4, 256}));
  save_npy(dir + "/a.npy", torch::zeros({2, 3}, torch::kInt64));
  r = gcq_cli("quantize --latents " + dir + "/s.npy --actions " + dir + "/a.npy --out " + dir + "/q");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("a.npy: actions must be (B, T-1) = (2, 4)"), std::string::npos) << r.out;
  r = gcq_cli("quantize --latents " + dir + "/s.npy --out " + dir + "/q");
  EXPECT_NE(r.out.find("--actions is required"), std::string::npos) << r.out;
  r = gcq_cli("codebook --cann.k 50 --out " + dir + "/cb.npy");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("32"), std::string::npos) << r.out;  // names the bump-existence condition
  EXPECT_FALSE(fs::exists(dir + "/cb.npy"));
  r = gcq_cli("codebook --cann.n banana");
  EXPECT_NE(r.out.find("--cann.n must be an integer"), std::string::npos) << r.out;
  write_bytes(dir + "/broken.json", "{\"cann\": {\"n\": 8,}");
  r = gcq_cli("codebook --config " + dir + "/broken.json");
  EXPECT_NE(r.out.find("broken.json: not valid JSON"), std::string::npos) << r.out;
  EXPECT_FALSE(fs::exists(dir + "/q"));
  // The product backend's environment setting, read at the first product.
  r = gcq_cli("train --run " + dir + "/run --train.steps 1 --data.mazes 2 --data.episodes_per_maze 1 --train.batch 2",
              "GCQ_GEMM=fast");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("[GCQ_GEMM] expected auto, blas or dnnl, got 'fast'"), std::string::npos) << r.out;
  // The AVX-512 kernels' switch, read at start.
  r = gcq_cli("train --run " + dir + "/run --train.steps 1 --data.mazes 2 --data.episodes_per_maze 1 --train.batch 2",
              "GCQ_SIMD=maybe");
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find("[GCQ_SIMD] expected on or off, got 'maybe'"), std::string::npos) << r.out;
  fs::remove_all(dir);
}
