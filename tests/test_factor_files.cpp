// The factor-walk datasets on files: the real 3DShapes layout (.h5) and MPI3D (.npz,
// stored and deflated), on small files the tests write: episodes that walk the file's
// images, blocked ends and wrapping factors, the strict factor metrics, the layout checks,
// damaged files as one-line errors naming the file and the member, and a run of the gcq
// program on an archive. Also the renderer's episodes, pinned across the factor-walk
// refactor.
#include <gtest/gtest.h>

#include <filesystem>

#include "factor_files.h"
#include "gcq/data/dataset.h"
#include "gcq/data/factor_walk.h"
#include "gcq/data/mpi3d.h"
#include "gcq/data/shapes.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

namespace {

namespace fs = std::filesystem;

uint64_t fnv(const torch::Tensor& t, uint64_t h) {
  auto c = t.contiguous();
  const auto* p = static_cast<const uint8_t*>(c.data_ptr());
  for (int64_t i = 0; i < c.numel() * c.element_size(); ++i) h = (h ^ p[i]) * 0x100000001b3ull;
  return h;
}
uint64_t fnv(const Episodes& e, uint64_t h) { return fnv(e.state, fnv(e.intended, fnv(e.actions, fnv(e.frames, h)))); }

RunConfig config(const Json& data) {
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", data}}, "test");
  return run_config(cfg);
}

RunConfig shapes_file_config(const std::string& path, int64_t image = 16, int64_t per_world = 2, int64_t steps = 12) {
  return config({{"name", "shapes"}, {"file", path}, {"image", image}, {"episodes_per_world", per_world},
                 {"steps", steps}});
}

RunConfig mpi3d_config(const std::string& path, int64_t image = 16, int64_t per_world = 2, int64_t steps = 12,
                       const std::string& factors = test::kMpi3dTestFactors) {
  return config({{"name", "mpi3d"}, {"file", path}, {"factors", factors}, {"image", image},
                 {"episodes_per_world", per_world}, {"steps", steps}});
}

// The factor values of episode e's frame t.
std::vector<int64_t> factors_at(const Episodes& eps, int64_t e, int64_t t) {
  auto s = eps.state[e][t].contiguous();
  return std::vector<int64_t>(s.data_ptr<int64_t>(), s.data_ptr<int64_t>() + s.numel());
}

torch::Tensor test_image(const std::vector<int64_t>& f, const std::vector<int64_t>& sizes, int64_t H) {
  auto out = torch::empty({H, H, 3}, torch::kUInt8);
  test::factor_image(f, sizes, H, out.data_ptr<uint8_t>());
  return out;
}

// What the walks of `eps` must show on a file of `sizes` whose actions walk `walked`
// (action 1 + 2j: factor walked[j] up, 2 + 2j: down) with the `periodic` factors wrapping:
// every frame the file's image of its factors; every effective action moves its factor
// alone, by one (wrapping or not), or is the stay of a step blocked at a factor's end.
// Returns {blocked steps, wrapped steps}.
std::array<int64_t, 2> check_walks(const Episodes& eps, const std::vector<int64_t>& sizes,
                                   const std::vector<int>& walked, const std::vector<bool>& periodic) {
  const int64_t H = eps.frames.size(2);
  std::array<int64_t, 2> seen = {0, 0};
  for (int64_t e = 0; e < eps.episodes(); ++e)
    for (int64_t t = 0; t < eps.steps(); ++t) {
      const auto f = factors_at(eps, e, t);
      EXPECT_TRUE(torch::equal(eps.frames[e][t], test_image(f, sizes, H))) << "episode " << e << " frame " << t;
      if (t + 1 == eps.steps()) continue;
      const auto g = factors_at(eps, e, t + 1);
      const int64_t a = eps.actions[e][t].item<int64_t>(), want = eps.intended[e][t].item<int64_t>();
      if (a == 0) {
        EXPECT_EQ(f, g);
        if (want != 0) {  // blocked: the intended step leaves its factor's range
          const int k = walked[static_cast<size_t>((want - 1) / 2)];
          const int64_t v = f[static_cast<size_t>(k)] + (want % 2 == 1 ? 1 : -1);
          EXPECT_FALSE(periodic[static_cast<size_t>(k)]);
          EXPECT_TRUE(v < 0 || v >= sizes[static_cast<size_t>(k)]) << "a stay for an open step";
          ++seen[0];
        }
        continue;
      }
      EXPECT_EQ(a, want);
      const int k = walked[static_cast<size_t>((a - 1) / 2)];
      const int64_t n = sizes[static_cast<size_t>(k)], step = a % 2 == 1 ? 1 : -1;
      for (size_t j = 0; j < f.size(); ++j) {
        if (static_cast<int>(j) == k) continue;
        EXPECT_EQ(f[j], g[j]) << "action " << a << " moved factor " << j;
      }
      const int64_t raw = f[static_cast<size_t>(k)] + step;
      EXPECT_EQ(g[static_cast<size_t>(k)], ((raw % n) + n) % n);
      if (raw < 0 || raw >= n) {
        EXPECT_TRUE(periodic[static_cast<size_t>(k)]);
        ++seen[1];
      }
    }
  return seen;
}

// Frames of `eps` with factor k stepped by one (wrapping), from the file's images.
torch::Tensor off_by_one(const Episodes& eps, const std::vector<int64_t>& sizes, int k) {
  auto out = eps.frames.clone();
  for (int64_t e = 0; e < eps.episodes(); ++e)
    for (int64_t t = 0; t < eps.steps(); ++t) {
      auto f = factors_at(eps, e, t);
      f[static_cast<size_t>(k)] = (f[static_cast<size_t>(k)] + 1) % sizes[static_cast<size_t>(k)];
      out[e][t].copy_(test_image(f, sizes, eps.frames.size(2)));
    }
  return out;
}

// The message of make_dataset(rc)'s error, with what HDF5 or anything else printed on
// stderr meanwhile (which must be nothing).
std::string dataset_error(const RunConfig& rc, std::string* printed) {
  testing::internal::CaptureStderr();
  const auto e = error_of([&] { make_dataset(rc)->training(); });
  *printed = testing::internal::GetCapturedStderr();
  return e;
}

void expect_file_error(const RunConfig& rc, const std::string& what, const std::vector<std::string>& needles) {
  std::string printed;
  const auto e = dataset_error(rc, &printed);
  EXPECT_FALSE(e.empty()) << what << ": no error";
  EXPECT_EQ(e.find('\n'), std::string::npos) << what << ": " << e;
  for (const auto& n : needles) EXPECT_NE(e.find(n), std::string::npos) << what << ": '" << n << "' not in: " << e;
  EXPECT_EQ(printed, "") << what;
}

}  // namespace

TEST(Shapes, RendererEpisodesAreTheOnesBeforeTheFactorWalkClass) {
  // Hashes of the built-in renderer's training, held-out and unseen episodes and of its
  // metrics on shifted frames, as the shapes dataset gave them before its walk became the
  // factor-walk class: the refactor changed no bit.
  const uint64_t pinned[2] = {0xf1956506ebee20a5ull, 0x74a2931ecece3b0cull};
  for (int variant = 0; variant < 2; ++variant) {
    Json data = {{"name", "shapes"}, {"episodes_per_world", 1}, {"steps", 12}};
    if (variant == 1)
      data = {{"name", "shapes"}, {"episodes_per_world", 2}, {"steps", 7}, {"image", 16},
              {"stay_prob", 0.3},  {"momentum", 0.8},          {"seed", 5}};
    const auto ds = make_dataset(config(data));
    uint64_t h = 0xcbf29ce484222325ull;
    const auto train = ds->training();
    h = fnv(train, h);
    h = fnv(ds->heldout(false, 9, 5), h);
    h = fnv(ds->heldout(true, 9, 5, 1), h);
    const auto wrong = train.frames.roll({1}, {1});
    for (const auto& [k, v] :
         ds->score(wrong.narrow(0, 0, 6), train.frames.narrow(0, 0, 6), train.state.narrow(0, 0, 6)))
      h = fnv(v, h);
    EXPECT_EQ(h, pinned[variant]) << "variant " << variant;
  }
}

TEST(FactorWalk, AreaResizeAveragesTheCoveredPixels) {
  auto src = torch::randint(0, 256, {6, 6, 3}, torch::kUInt8);
  auto half = torch::empty({3, 3, 3}, torch::kUInt8), third = torch::empty({4, 4, 3}, torch::kUInt8);
  area_resize(src.data_ptr<uint8_t>(), 6, half.data_ptr<uint8_t>(), 3);
  auto s = src.to(torch::kInt64);
  for (int64_t y = 0; y < 3; ++y)
    for (int64_t x = 0; x < 3; ++x)
      for (int64_t c = 0; c < 3; ++c) {
        const int64_t sum = (s[2 * y][2 * x][c] + s[2 * y + 1][2 * x][c] + s[2 * y][2 * x + 1][c] +
                             s[2 * y + 1][2 * x + 1][c]).item<int64_t>();
        EXPECT_EQ(half[y][x][c].item<int64_t>(), (sum + 2) / 4);
      }
  // 6 -> 4: each output pixel covers 1.5 source pixels a side; a flat image stays flat.
  auto flat = torch::full({6, 6, 3}, 77, torch::kUInt8);
  area_resize(flat.data_ptr<uint8_t>(), 6, third.data_ptr<uint8_t>(), 4);
  EXPECT_TRUE((third == 77).all().item<bool>());
}

TEST(ShapesFile, EpisodesWalkTheFilesImages) {
  const auto path = test::shared_test_file("3dshapes.h5");
  const auto& sizes = test::kShapesTestSizes;
  const auto ds = make_dataset(shapes_file_config(path, 16, 4, 40));
  EXPECT_EQ(ds->image(), 16);
  EXPECT_EQ(ds->action_names(), make_dataset(config({{"name", "shapes"}}))->action_names());
  const auto train = ds->training();
  // 2 shapes x 5 orientations, orientation 4 unseen: 8 training worlds.
  EXPECT_EQ(train.episodes(), 8 * 4);
  EXPECT_EQ(train.state.size(2), 6);
  const std::vector<int> walked = {2, 3, 0, 1};
  const std::vector<bool> periodic = {true, true, true, false, false, false};
  const auto seen = check_walks(train, sizes, walked, periodic);
  EXPECT_GT(seen[0], 0) << "no step blocked at the scale's ends";
  EXPECT_GT(seen[1], 0) << "no hue wrapped";
  EXPECT_FALSE((train.state.select(2, 5) == 4).any().item<bool>());
  const auto unseen = ds->heldout(true, 10, 6);
  check_walks(unseen, sizes, walked, periodic);
  EXPECT_TRUE((unseen.state.select(2, 5) == 4).all().item<bool>());
  const auto held = ds->heldout(false, 10, 6);
  check_walks(held, sizes, walked, periodic);

  // The metrics: the truth reads right; the object's hue one off reads both wrong; the wall's
  // hue one off keeps the object right.
  auto m = ds->score(held.frames, held.frames, held.state);
  EXPECT_EQ(m.at("factors_accuracy").mean().item<double>(), 1.0);
  EXPECT_EQ(m.at("object_accuracy").mean().item<double>(), 1.0);
  m = ds->score(off_by_one(held, sizes, 2), held.frames, held.state);
  EXPECT_EQ(m.at("factors_accuracy").sum().item<double>(), 0.0);
  EXPECT_EQ(m.at("object_accuracy").sum().item<double>(), 0.0);
  m = ds->score(off_by_one(held, sizes, 1), held.frames, held.state);
  EXPECT_EQ(m.at("factors_accuracy").sum().item<double>(), 0.0);
  EXPECT_EQ(m.at("object_accuracy").mean().item<double>(), 1.0);
}

TEST(ShapesFile, ResizesImagesByAreaAveraging) {
  const auto path = test::shared_test_file("3dshapes.h5");
  const auto ds = make_dataset(shapes_file_config(path, 8, 1, 4));
  const auto eps = ds->heldout(false, 4, 3);
  ASSERT_EQ(eps.frames.size(2), 8);
  for (int64_t e = 0; e < 3; ++e)
    for (int64_t t = 0; t < 4; ++t) {
      const auto full = test_image(factors_at(eps, e, t), test::kShapesTestSizes, 16);
      auto want = torch::empty({8, 8, 3}, torch::kUInt8);
      area_resize(full.data_ptr<uint8_t>(), 16, want.data_ptr<uint8_t>(), 8);
      EXPECT_TRUE(torch::equal(eps.frames[e][t], want));
    }
  EXPECT_EQ(ds->score(eps.frames, eps.frames, eps.state).at("factors_accuracy").mean().item<double>(), 1.0);
}

TEST(ShapesFile, LayoutChecksAndTheUnseenRule) {
  const auto dir = test::temp_dir("shapes_layout");
  // 480000 images (1 x 1 pixels): the published sizes load; another grid of that count is
  // an error naming both.
  test::H5Layout real;
  real.sizes = {10, 10, 10, 8, 4, 15};
  real.side = 1;
  test::write_shapes_h5(dir + "/real.h5", real);
  const auto ds = make_dataset(shapes_file_config(dir + "/real.h5", 8, 1, 2));
  EXPECT_EQ(ds->training().episodes(), 48);  // 4 shapes x 12 seen orientations
  real.sizes = {15, 10, 10, 8, 4, 10};
  test::write_shapes_h5(dir + "/other.h5", real);
  expect_file_error(shapes_file_config(dir + "/other.h5"), "480000 other sizes",
                    {dir + "/other.h5", "'labels'", "(15, 10, 10, 8, 4, 10)", "(10, 10, 10, 8, 4, 15)"});
  // Fewer than five orientations: the last one is unseen; a single one leaves no training
  // world.
  test::H5Layout three;
  three.sizes = {2, 2, 2, 2, 1, 3};
  three.side = 8;
  test::write_shapes_h5(dir + "/three.h5", three);
  const auto u = make_dataset(shapes_file_config(dir + "/three.h5", 8, 1, 3))->heldout(true, 3, 2);
  EXPECT_TRUE((u.state.select(2, 5) == 2).all().item<bool>());
  three.sizes = {2, 2, 2, 2, 2, 1};
  test::write_shapes_h5(dir + "/one.h5", three);
  expect_file_error(shapes_file_config(dir + "/one.h5", 8), "one orientation", {"0 training and 2 unseen worlds"});
  fs::remove_all(dir);
}

TEST(ShapesFile, DamagedFilesAreOneLineErrorsNamingFileAndMember) {
  const auto dir = test::temp_dir("shapes_bad");
  int count = 0;
  // Each variant in a file of its own (opened files are kept by path, size and time).
  auto variant = [&](const test::H5Layout& l) {
    const auto path = dir + "/v" + std::to_string(count++) + ".h5";
    test::write_shapes_h5(path, l);
    return path;
  };
  test::H5Layout l;
  expect_file_error(shapes_file_config(dir + "/none.h5"), "missing", {dir + "/none.h5", "no such file"});
  test::write_file_bytes(dir + "/text.h5", "not an HDF5 file at all");
  expect_file_error(shapes_file_config(dir + "/text.h5"), "text", {dir + "/text.h5", "not an HDF5 file"});
  // Truncated: in the signature, the superblock, the metadata, the images, the last byte;
  // in both formats.
  for (bool latest : {false, true}) {
    l = {};
    l.latest_format = latest;
    const auto good = variant(l);
    const auto bytes = test::read_bytes(good);
    for (size_t cut : {size_t{4}, size_t{40}, size_t{700}, size_t{3000}, bytes.size() / 2, bytes.size() - 1}) {
      const auto path = dir + "/cut" + std::to_string(count++) + ".h5";
      test::write_file_bytes(path, bytes.substr(0, cut));
      expect_file_error(shapes_file_config(path), "cut at " + std::to_string(cut), {path});
    }
    // Flipped bytes: the signature; (checksummed newest format) the superblock.
    for (size_t at : latest ? std::vector<size_t>{2, 20} : std::vector<size_t>{2}) {
      auto flipped = bytes;
      flipped[at] = static_cast<char>(flipped[at] ^ 0x5a);
      const auto path = dir + "/flip" + std::to_string(count++) + ".h5";
      test::write_file_bytes(path, flipped);
      expect_file_error(shapes_file_config(path), "flipped at " + std::to_string(at), {path});
    }
  }
  l = {};
  l.float_images = true;
  expect_file_error(shapes_file_config(variant(l)), "float images", {"member 'images' is float32", "expected uint8"});
  l = {};
  l.image_dims = {540, 16, 16, 1};
  expect_file_error(shapes_file_config(variant(l)), "one channel", {"member 'images'", "(540, 16, 16, 1)"});
  l = {};
  l.image_dims = {540, 16, 16, 3, 1};
  expect_file_error(shapes_file_config(variant(l)), "5 dims", {"member 'images'", "(540, 16, 16, 3, 1)"});
  l = {};
  l.int_labels = true;
  expect_file_error(shapes_file_config(variant(l)), "int labels", {"member 'labels' is int64", "expected float64"});
  l = {};
  l.images = false;
  expect_file_error(shapes_file_config(variant(l)), "no images", {"no member 'images'", "'labels'"});
  l = {};
  l.labels = false;
  expect_file_error(shapes_file_config(variant(l)), "no labels", {"no member 'labels'"});
  l = {};
  l.swap_rows = true;
  expect_file_error(shapes_file_config(variant(l)), "order", {"member 'labels': row 1", "C order"});
  l = {};
  l.image_dims = {539, 16, 16, 3};
  expect_file_error(shapes_file_config(variant(l)), "counts",
                    {"member 'labels' is float64 (540, 6), expected float64 (539, 6)"});
  // A grid with its last image missing: fewer images than combinations.
  l = {};
  l.rows = 539;
  expect_file_error(shapes_file_config(variant(l)), "rows", {"make 540 combinations, but there are 539 images"});
  // data.factors belongs to mpi3d.
  auto rc = shapes_file_config(test::shared_test_file("3dshapes.h5"));
  rc.data.factors = "1,2,3,4,5,6,7";
  expect_file_error(rc, "factors", {"data.factors"});
  fs::remove_all(dir);
}

TEST(Mpi3d, LayoutFromTheImageCount) {
  EXPECT_EQ(mpi3d_published_layout(460800), (std::vector<int64_t>{4, 4, 2, 3, 3, 40, 40}));
  EXPECT_EQ(mpi3d_published_layout(1036800), (std::vector<int64_t>{6, 6, 2, 3, 3, 40, 40}));
  EXPECT_TRUE(mpi3d_published_layout(960).empty());
  EXPECT_EQ(mpi3d_layout(460800, "", "a.npz"), mpi3d_published_layout(460800));
  EXPECT_EQ(mpi3d_layout(960, "2,2,2,2,3,4,5", "a.npz"), test::kMpi3dTestSizes);
  EXPECT_EQ(mpi3d_layout(460800, "2,8,2,3,3,40,40", "a.npz"), (std::vector<int64_t>{2, 8, 2, 3, 3, 40, 40}));
  auto e = error_of([] { mpi3d_layout(960, "", "a.npz"); });
  EXPECT_NE(e.find("a.npz: 960 images match neither published MPI3D layout"), std::string::npos) << e;
  EXPECT_NE(e.find("data.factors"), std::string::npos) << e;
  e = error_of([] { mpi3d_layout(960, "2,2,2,2,3,4,6", "a.npz"); });
  EXPECT_NE(e.find("'2,2,2,2,3,4,6' makes 1152 images, the archive holds 960"), std::string::npos) << e;
  e = error_of([] { mpi3d_layout(960, "2,2,2", "a.npz"); });
  EXPECT_NE(e.find("gives 3 sizes; expected 7"), std::string::npos) << e;
  e = error_of([] { mpi3d_layout(960, "2,x,2,2,3,4,5", "a.npz"); });
  EXPECT_NE(e.find("'x' is not a factor size"), std::string::npos) << e;
  // The option's check.
  const auto* opt = schema().find("data.factors");
  ASSERT_NE(opt, nullptr);
  EXPECT_EQ(opt->check(""), "");
  EXPECT_EQ(opt->check("4,4,2,3,3,40,40"), "");
  EXPECT_NE(opt->check("4,4,2"), "");
  EXPECT_NE(opt->check("4,4,2,3,3,40,0"), "");
  EXPECT_NE(opt->check(7), "");
}

TEST(Mpi3dFile, EpisodesWalkTheArchivesImages) {
  const auto& sizes = test::kMpi3dTestSizes;
  const auto stored = make_dataset(mpi3d_config(test::shared_test_file("mpi3d.npz"), 16, 4, 40));
  const auto deflated = make_dataset(mpi3d_config(test::shared_test_file("mpi3d_deflated.npz"), 16, 4, 40));
  EXPECT_EQ(stored->name(), "mpi3d");
  EXPECT_EQ(stored->action_names(),
            (std::vector<std::string>{"stay", "horizontal_axis+", "horizontal_axis-", "vertical_axis+",
                                      "vertical_axis-", "camera_height+", "camera_height-", "background_color+",
                                      "background_color-"}));
  EXPECT_EQ(stored->frame_metrics(), (std::vector<std::string>{"factors_accuracy", "arm_accuracy"}));
  const auto train = stored->training();
  // Worlds: 2 colours x 2 shapes x 2 sizes; colours and shapes this few hold out the last
  // colour with the last shape (both sizes): 6 training worlds.
  EXPECT_EQ(train.episodes(), 6 * 4);
  const auto other = deflated->training();
  EXPECT_TRUE(torch::equal(train.frames, other.frames));
  EXPECT_TRUE(torch::equal(train.actions, other.actions));
  const std::vector<int> walked = {5, 6, 3, 4};
  const std::vector<bool> periodic = {false, false, false, false, true, false, false};
  const auto seen = check_walks(train, sizes, walked, periodic);
  EXPECT_GT(seen[0], 0) << "no step blocked at an axis' or the camera's ends";
  EXPECT_GT(seen[1], 0) << "the background colour never wrapped";
  EXPECT_FALSE(((train.state.select(2, 0) == 1) & (train.state.select(2, 1) == 1)).any().item<bool>());
  const auto unseen = deflated->heldout(true, 10, 4);
  check_walks(unseen, sizes, walked, periodic);
  EXPECT_TRUE(((unseen.state.select(2, 0) == 1) & (unseen.state.select(2, 1) == 1)).all().item<bool>());

  const auto held = stored->heldout(false, 10, 6);
  auto m = stored->score(held.frames, held.frames, held.state);
  EXPECT_EQ(m.at("factors_accuracy").mean().item<double>(), 1.0);
  EXPECT_EQ(m.at("arm_accuracy").mean().item<double>(), 1.0);
  m = stored->score(off_by_one(held, sizes, 6), held.frames, held.state);  // the vertical axis off
  EXPECT_EQ(m.at("factors_accuracy").sum().item<double>(), 0.0);
  EXPECT_EQ(m.at("arm_accuracy").sum().item<double>(), 0.0);
  m = deflated->score(off_by_one(held, sizes, 4), held.frames, held.state);  // the background off
  EXPECT_EQ(m.at("factors_accuracy").sum().item<double>(), 0.0);
  EXPECT_EQ(m.at("arm_accuracy").mean().item<double>(), 1.0);
  // Resized to 8 pixels: the area average of the archive's image.
  const auto small = make_dataset(mpi3d_config(test::shared_test_file("mpi3d.npz"), 8, 1, 3))->heldout(false, 3, 2);
  const auto full = test_image(factors_at(small, 1, 2), sizes, 16);
  auto want = torch::empty({8, 8, 3}, torch::kUInt8);
  area_resize(full.data_ptr<uint8_t>(), 16, want.data_ptr<uint8_t>(), 8);
  EXPECT_TRUE(torch::equal(small.frames[1][2], want));
}

TEST(Mpi3dFile, TheUnseenRuleOfThePublishedLayouts) {
  // Colour c with shape s is unseen when (c + s) mod 4 = 3: 8 of the 32 worlds of 4 x 4 x 2.
  const auto dir = test::temp_dir("mpi3d_rule");
  const std::vector<int64_t> sizes = {4, 4, 2, 1, 1, 2, 2};
  test::write_mpi3d_npz(dir + "/a.npz", sizes, 8, false);
  const auto ds = make_dataset(mpi3d_config(dir + "/a.npz", 8, 1, 2, "4,4,2,1,1,2,2"));
  const auto train = ds->training(), unseen = ds->heldout(true, 2, 8);
  EXPECT_EQ(train.episodes(), 24);
  for (int64_t e = 0; e < 8; ++e)
    EXPECT_EQ((unseen.state[e][0][0] + unseen.state[e][0][1]).item<int64_t>() % 4, 3);
  for (int64_t e = 0; e < 24; ++e) EXPECT_NE((train.state[e][0][0] + train.state[e][0][1]).item<int64_t>() % 4, 3);
  fs::remove_all(dir);
}

TEST(Mpi3dFile, DamagedArchivesAreOneLineErrorsNamingFileAndMember) {
  const auto dir = test::temp_dir("mpi3d_bad");
  const std::string member = "member 'images.npy'";
  auto rc_of = [&](const std::string& path) { return mpi3d_config(path); };
  int count = 0;
  auto file_of = [&](const std::string& bytes) {
    const auto path = dir + "/v" + std::to_string(count++) + ".npz";
    test::write_file_bytes(path, bytes);
    return path;
  };
  expect_file_error(config({{"name", "mpi3d"}}), "no data.file", {"data.file is empty"});
  expect_file_error(rc_of(dir + "/none.npz"), "missing", {dir + "/none.npz", "no such file"});
  expect_file_error(rc_of(file_of("not a zip archive")), "text", {"not a .npz (zip) archive"});
  // The header claims MPI3D's 460800 images; the data holds a few.
  test::write_zip(dir + "/short.npz",
                  {{"images.npy", test::npy_bytes("|u1", {460800, 64, 64, 3}, std::string(5000, 'x'))}}, false);
  expect_file_error(rc_of(dir + "/short.npz"), "short data",
                    {dir + "/short.npz", member, "truncated data", "(460800, 64, 64, 3) uint8, 5662310400 bytes",
                     "holds 5000"});
  expect_file_error(config({{"name", "mpi3d"}, {"file", dir + "/short.npz"}}), "short data, no data.factors",
                    {"truncated data"});
  // Truncated at every section of both kinds of archive: inside the zip's local header, the
  // .npy header, the data, the central directory.
  for (bool deflated : {false, true}) {
    const auto bytes = test::read_bytes(test::shared_test_file(deflated ? "mpi3d_deflated.npz" : "mpi3d.npz"));
    ASSERT_EQ(bytes.substr(0, 4), "PK\x03\x04");
    const size_t name = static_cast<uint8_t>(bytes[26]) | static_cast<uint8_t>(bytes[27]) << 8;
    const size_t extra = static_cast<uint8_t>(bytes[28]) | static_cast<uint8_t>(bytes[29]) << 8;
    const size_t data = 30 + name + extra, central = bytes.rfind("PK\x01\x02");
    ASSERT_NE(central, std::string::npos);
    for (size_t cut : {size_t{12}, data + 20, data + 3000, (data + central) / 2, central + 10, bytes.size() - 5}) {
      const auto path = file_of(bytes.substr(0, cut));
      expect_file_error(rc_of(path), (deflated ? "deflated cut at " : "stored cut at ") + std::to_string(cut), {path});
    }
    // Flipped bytes: the local header's signature; (stored) the .npy magic and its dict;
    // (deflated) the compressed data.
    std::vector<std::pair<size_t, std::string>> flips = {{1, "damaged local header"}};
    if (deflated) {
      flips.push_back({data + 400, member});
    } else {
      flips.push_back({data + 1, member + ": not a .npy file"});
      flips.push_back({data + 12, member + ": header lacks 'descr'"});
    }
    for (const auto& [at, needle] : flips) {
      auto flipped = bytes;
      flipped[at] = static_cast<char>(flipped[at] ^ 0x5a);
      const auto path = file_of(flipped);
      expect_file_error(rc_of(path), "flipped at " + std::to_string(at), {path, needle});
    }
  }
  // Wrong dtypes and shapes, a missing member, another layout.
  const auto images = test::factor_images(test::kMpi3dTestSizes, 16);
  auto npz_of = [&](const std::string& member_name, const std::string& npy) {
    const auto path = dir + "/v" + std::to_string(count++) + ".npz";
    test::write_zip(path, {{member_name, npy}}, false);
    return path;
  };
  expect_file_error(rc_of(npz_of("images.npy", test::npy_bytes("<f4", {960, 16, 16, 3},
                                                                test::tensor_bytes(images.to(torch::kFloat32))))),
                    "float images", {member + " is float32 (960, 16, 16, 3), expected uint8"});
  expect_file_error(rc_of(npz_of("images.npy", test::npy_bytes("|u1", {960, 16, 16, 1}, std::string(960 * 256, 'a')))),
                    "one channel", {member + " is uint8 (960, 16, 16, 1)"});
  expect_file_error(
      rc_of(npz_of("images.npy", test::npy_bytes("|u1", {960, 16, 16, 3, 1}, test::tensor_bytes(images)))), "5 dims",
      {member + " is uint8 (960, 16, 16, 3, 1)"});
  expect_file_error(rc_of(npz_of("labels.npy", test::npy_bytes("|u1", {960, 16, 16, 3}, test::tensor_bytes(images)))),
                    "no images", {"no member 'images.npy'", "'labels.npy'"});
  expect_file_error(rc_of(npz_of("images.npy", test::npy_bytes("<u2", {960, 16, 16, 3}, test::tensor_bytes(images)))),
                    "uint16", {member, "dtype '<u2' is not supported"});
  expect_file_error(mpi3d_config(test::shared_test_file("mpi3d.npz"), 16, 1, 4, "2,2,2,2,3,4,6"), "layout",
                    {"mpi3d.npz: " + member, "makes 1152 images, the archive holds 960"});
  expect_file_error(config({{"name", "mpi3d"}, {"file", test::shared_test_file("mpi3d.npz")}}), "no layout",
                    {"960 images match neither published MPI3D layout"});
  fs::remove_all(dir);
}

TEST(Mpi3dFile, TrainsAndEvaluatesThroughTheProgram) {
  const auto dir = test::temp_dir("mpi3d_cli");
  Json over = {{"cann", {{"n", 4}}},
               {"data",
                {{"name", "mpi3d"}, {"file", test::shared_test_file("mpi3d.npz")}, {"factors", test::kMpi3dTestFactors},
                 {"image", 16}, {"episodes_per_world", 2}, {"steps", 10}}},
               {"model", {{"static_modules", 2}, {"moving_modules", 2}, {"width", 16}, {"depth", 1}, {"heads", 2}}},
               {"train", {{"steps", 4}, {"batch", 2}, {"clip", 4}, {"log_every", 1}, {"warmup", 2}}}};
  save_json(dir + "/tiny.json", over);
  auto r = test::gcq_cli("train --config " + dir + "/tiny.json --run " + dir + "/run");
  ASSERT_EQ(r.code, 0) << r.out;
  // eval rebuilds the dataset from the run's config: it reads the archive again.
  r = test::gcq_cli("eval --run " + dir + "/run --eval.context 3 --eval.horizon 4 --eval.episodes 3 --eval.batch 2 "
                    "--eval.fd false");
  ASSERT_EQ(r.code, 0) << r.out;
  const auto m = load_json(dir + "/run/eval/metrics.json");
  for (const char* set : {"heldout_episodes", "unseen_worlds"})
    for (const char* metric : {"factors_accuracy_r", "arm_accuracy_r"})
      EXPECT_TRUE(m[set].contains(metric)) << set << " " << metric << ": " << m[set].dump().substr(0, 400);
  fs::remove_all(dir);
}
