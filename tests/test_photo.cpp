// The photo world: views against an obvious reference (grid_sample over the photo), a full
// turn returning the view and the GCQ model's codes, moves and borders, the photo list, the
// JPEG reader, and bad input; the episode folder: round trip, splits, damaged folders; the
// 3DShapes-like scenes: factor steps, renders, factor metrics.
#include <gtest/gtest.h>
#include <jpeglib.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include "gcq/core/io.h"
#include "gcq/data/episodes.h"
#include "gcq/core/checkpoint.h"
#include "gcq/data/photo.h"
#include "gcq/data/shapes.h"
#include "gcq/models/world_model.h"
#include "gcq/models/model.h"
#include "gcq/options.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

namespace {

DataOptions small_options() {
  DataOptions o;
  o.name = "photo";
  o.image = 16;
  o.view = 24;
  o.world = 64;
  o.positions = 4;
  o.headings = 16;
  return o;
}

PhotoWorld small_world(const DataOptions& o = small_options()) {
  return PhotoWorld(photo_square(gcq::test::generated_photo(7), o.world, "generated"), photo_geometry(o), "generated");
}

// The obvious view: torch's grid_sample (bilinear, pixel centres) at the rotated view's
// pixel positions, written out from the geometry's definition.
torch::Tensor reference_view(const PhotoWorld& w, const Pose& p) {
  const auto& g = w.geometry();
  const double a = 2 * M_PI * p.heading / g.headings;
  const double cx = g.margin + p.col * g.spacing, cy = g.margin + p.row * g.spacing;
  const int64_t rows = g.image, cols = g.image_width;
  auto grid = torch::empty({1, rows, cols, 2}, torch::kFloat64);
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t j = 0; j < cols; ++j) {
      const double u = (j + 0.5 - cols / 2.0) * g.view / rows, v = (i + 0.5 - rows / 2.0) * g.view / rows;
      const double x = cx + u * std::cos(a) + v * std::sin(a), y = cy - u * std::sin(a) + v * std::cos(a);
      grid[0][i][j][0] = 2 * x / g.world - 1;  // align_corners = false: -1 and 1 are the outer edges
      grid[0][i][j][1] = 2 * y / g.world - 1;
    }
  auto img = w.square().permute({2, 0, 1}).unsqueeze(0).to(torch::kFloat64);
  auto out = torch::grid_sampler(img, grid, 0, 0, false);  // bilinear, zeros, align_corners false
  return out.squeeze(0).permute({1, 2, 0}).round().clamp(0, 255).to(torch::kUInt8);
}

// A JPEG of an (H, W, 3) uint8 image at `quality`, by libjpeg.
void write_jpeg(const std::string& path, const torch::Tensor& image, int quality = 95) {
  jpeg_compress_struct c;
  jpeg_error_mgr err;
  c.err = jpeg_std_error(&err);
  jpeg_create_compress(&c);
  FILE* f = std::fopen(path.c_str(), "wb");
  jpeg_stdio_dest(&c, f);
  c.image_width = static_cast<JDIMENSION>(image.size(1));
  c.image_height = static_cast<JDIMENSION>(image.size(0));
  c.input_components = 3;
  c.in_color_space = JCS_RGB;
  jpeg_set_defaults(&c);
  jpeg_set_quality(&c, quality, TRUE);
  jpeg_start_compress(&c, TRUE);
  auto img = image.contiguous();
  while (c.next_scanline < c.image_height) {
    JSAMPROW row = img.data_ptr<uint8_t>() + static_cast<size_t>(c.next_scanline) * image.size(1) * 3;
    jpeg_write_scanlines(&c, &row, 1);
  }
  jpeg_finish_compress(&c);
  std::fclose(f);
  jpeg_destroy_compress(&c);
}

std::string bytes_of(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return {std::istreambuf_iterator<char>(in), {}};
}

void write_bytes(const std::string& path, const std::string& bytes) { std::ofstream(path, std::ios::binary) << bytes; }

}  // namespace

TEST(Photo, ViewsMatchTheGridSampleReference) {
  const auto w = small_world();
  for (const Pose& p : {Pose{0, 0, 0}, Pose{3, 1, 5}, Pose{2, 3, 11}, Pose{1, 2, 15}}) {
    const auto mine = w.render(p).to(torch::kInt32), ref = reference_view(w, p).to(torch::kInt32);
    EXPECT_LE((mine - ref).abs().max().item<int>(), 1) << "pose " << p.row << "," << p.col << "," << p.heading;
  }
  // A quarter turn left (4 of 16) faces west: what the north view showed on its left is now
  // ahead, the north view turned clockwise on the page.
  const auto north = w.render({1, 1, 0}), west = w.render({1, 1, 4});
  EXPECT_LE((torch::rot90(north, -1, {0, 1}).to(torch::kInt32) - west.to(torch::kInt32)).abs().max().item<int>(), 1);
}

// Views twice as wide as high (the paper's 80 x 40, here 32 x 16): the same reference, the
// view turning about its centre (half a turn shows it upside down and mirrored), a full
// turn returning it exactly, every pose read back from its view.
TEST(Photo, NonSquareViewsMatchTheReferenceAndTurnAboutTheirCentre) {
  DataOptions o = small_options();
  o.image_width = 32;
  const auto w = small_world(o);
  EXPECT_EQ(w.render({0, 0, 0}).sizes(), torch::IntArrayRef({16, 32, 3}));
  for (const Pose& p : {Pose{0, 0, 0}, Pose{3, 1, 5}, Pose{2, 3, 11}, Pose{1, 2, 15}}) {
    const auto mine = w.render(p).to(torch::kInt32), ref = reference_view(w, p).to(torch::kInt32);
    EXPECT_LE((mine - ref).abs().max().item<int>(), 1) << "pose " << p.row << "," << p.col << "," << p.heading;
  }
  for (int64_t h = 0; h < 8; ++h) {
    const auto a = w.render({2, 1, h}).to(torch::kInt32), b = w.render({2, 1, h + 8}).to(torch::kInt32);
    EXPECT_LE((a.flip({0, 1}) - b).abs().max().item<int>(), 1) << "heading " << h;
  }
  Pose p{2, 1, 3};
  const auto start = w.render(p);
  for (int k = 0; k < 16; ++k) p = w.move(p, 5);
  EXPECT_TRUE(torch::equal(w.render(p), start));
  for (int64_t i = 0; i < w.geometry().poses(); i += 29) {
    const auto q = w.geometry().pose(i);
    const auto [found, rms] = w.nearest(w.render(q));
    EXPECT_EQ(found, q);
    EXPECT_EQ(rms, 0.0);
  }
  // A square view of the same world is no frame of it.
  const auto square = small_world().render({2, 1, 3});
  EXPECT_NE(error_of([&] { w.nearest(square); }).find("expected a frame (16, 32, 3)"), std::string::npos);
}

TEST(Photo, AFullTurnReturnsTheViewAndMovesStopAtTheBorder) {
  const auto w = small_world();
  Pose p{2, 1, 3};
  const auto start = w.render(p);
  for (int k = 0; k < 16; ++k) {
    p = w.move(p, 5);
    if (k < 15) {
      EXPECT_FALSE(torch::equal(w.render(p), start)) << "after " << k + 1 << " turns";
    }
  }
  EXPECT_EQ(p, (Pose{2, 1, 3}));
  EXPECT_TRUE(torch::equal(w.render(p), start));
  EXPECT_EQ(w.move({2, 1, 0}, 6), (Pose{2, 1, 15}));  // right from north wraps
  // North at row 0 and west at column 0 are blocked (a stay); east and south open.
  EXPECT_FALSE(w.open({0, 0, 7}, 1));
  EXPECT_FALSE(w.open({0, 0, 7}, 4));
  EXPECT_EQ(w.move({0, 0, 7}, 1), (Pose{0, 0, 7}));
  EXPECT_EQ(w.move({0, 0, 7}, 2), (Pose{1, 0, 7}));
  EXPECT_EQ(w.move({0, 0, 7}, 3), (Pose{0, 1, 7}));
  EXPECT_EQ(w.distance({0, 0, 1}, {3, 2, 15}), 3 + 2 + 2);
  // Every pose's view is its own: the nearest view of a view is its pose, at distance 0.
  for (int64_t i = 0; i < w.geometry().poses(); i += 37) {
    const auto q = w.geometry().pose(i);
    const auto [found, rms] = w.nearest(w.render(q));
    EXPECT_EQ(found, q);
    EXPECT_EQ(rms, 0.0);
  }
}

// The pose and position metrics against loops over every pose's view in double precision:
// frames blended between their true view and another pose's, with noise, so that some read
// right and some wrong.
TEST(Photo, PoseMetricsMatchALoopOverEveryView) {
  DataOptions o = small_options();
  o.images = gcq::test::photo_folder(3);
  o.heldout_worlds = 1;
  o.episodes_per_world = 2;
  o.steps = 5;
  RunConfig rc = run_config(schema().defaults());
  rc.data = o;
  const auto ds = make_dataset(rc);
  const auto eps = ds->heldout(false, 5, 4);
  std::vector<PhotoWorld> worlds;
  for (const auto& f : photo_files(o.images))
    worlds.emplace_back(photo_square(load_image(f), o.world, f), photo_geometry(o), f);
  const auto& g = worlds[0].geometry();
  torch::manual_seed(5);
  auto frames = eps.frames.to(torch::kFloat32).div(255.0);
  const int64_t E = frames.size(0), T = frames.size(1);
  for (int64_t e = 0; e < E; ++e)
    for (int64_t t = 0; t < T; ++t) {
      const auto& w = worlds[static_cast<size_t>(eps.state[e][t][0].item<int64_t>())];
      const auto other = w.render(g.pose((e * 7 + t * 13) % g.poses())).to(torch::kFloat32).div(255.0);
      const double mix = 0.15 * static_cast<double>((e + t) % 5);  // 0 .. 0.6 of the other view
      frames[e][t] = ((1 - mix) * frames[e][t] + mix * other + 0.05 * torch::randn_like(other)).clamp(0, 1);
    }
  const auto m = ds->score(frames, eps.frames, eps.state);
  int64_t right = 0;
  for (int64_t e = 0; e < E; ++e)
    for (int64_t t = 0; t < T; ++t) {
      const auto s = eps.state[e][t];
      const auto& w = worlds[static_cast<size_t>(s[0].item<int64_t>())];
      const Pose truth{s[1].item<int64_t>(), s[2].item<int64_t>(), s[3].item<int64_t>()};
      const auto x = frames[e][t].to(torch::kFloat64);
      double own = 0, best = std::numeric_limits<double>::infinity();
      int64_t nearest = -1;
      std::vector<double> d(static_cast<size_t>(g.poses()));
      for (int64_t i = 0; i < g.poses(); ++i) {
        d[static_cast<size_t>(i)] = (x - w.render(g.pose(i)).to(torch::kFloat64).div(255.0)).pow(2).sum().item<double>();
        if (d[static_cast<size_t>(i)] < best) best = d[static_cast<size_t>(i)], nearest = i;
      }
      own = d[static_cast<size_t>(g.pose_index(truth))];
      bool pose_right = true;
      for (int64_t i = 0; i < g.poses(); ++i)
        if (i != g.pose_index(truth) && d[static_cast<size_t>(i)] < own) pose_right = false;
      const Pose near = g.pose(nearest);
      const bool place_right = near.row == truth.row && near.col == truth.col;
      EXPECT_EQ(m.at("pose_accuracy")[e][t].item<double>(), pose_right ? 1.0 : 0.0) << e << "," << t;
      EXPECT_EQ(m.at("position_accuracy")[e][t].item<double>(), place_right ? 1.0 : 0.0) << e << "," << t;
      right += pose_right;
    }
  EXPECT_GT(right, 0);
  EXPECT_LT(right, E * T);  // the blends make some poses wrong: the test tells them apart
}

TEST(Photo, TheModelsCodesComeBackAfterAFullTurn) {
  // An untrained GCQ model on the photo world: H = 16 left turns move the heading group once
  // round the 16-lattice torus, so the predicted frame after them is the decoded frame of the
  // codes the turn began from (what a stay predicts), exactly; half a turn is not.
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "photo"}, {"images", gcq::test::photo_folder(3)}, {"heldout_worlds", 1},
                                 {"episodes_per_world", 2}, {"positions", 4}, {"world", 96}, {"steps", 6}}},
                       {"model", {{"width", 32}, {"depth", 1}}}},
                 "test");
  const auto rc = run_config(cfg);
  torch::manual_seed(0);
  auto model = make_world_model(rc);
  model->module().eval();
  const auto data = make_dataset(rc);
  EXPECT_EQ(data->turn_period(), 16);
  const auto eps = data->heldout(false, 4, 2);
  const auto turn = data->full_turn(eps, 3);
  ASSERT_EQ(turn.steps(), 17);
  EXPECT_TRUE(torch::equal(turn.frames.select(1, 0), eps.frames.select(1, 3)));
  EXPECT_TRUE(torch::equal(turn.frames.select(1, 16), turn.frames.select(1, 0)));
  EXPECT_FALSE(torch::equal(turn.frames.select(1, 8), turn.frames.select(1, 0)));
  auto ctx = to_chw(eps.frames), ctx_a = eps.actions;
  const auto turned = model->predict(ctx, ctx_a, turn.actions);
  const auto stayed = model->predict(ctx, ctx_a, torch::zeros({2, 1}, torch::kInt64));
  // The same codes decoded in batches of 16 and of 1 frame: equal up to the rounding of
  // matrix products whose blocking follows the batch (OpenBLAS's kernels for some CPUs).
  const double back = (turned.select(1, 15) - stayed.select(1, 0)).abs().max().item<double>();
  EXPECT_LT(back, 1e-5) << "the frame after a full turn";
  EXPECT_GT((turned.select(1, 7) - stayed.select(1, 0)).abs().max().item<double>(), 1e-2) << "half a turn";
  // With 12 headings on the 16-torus the turn does not come back (the period must match).
  Json off = cfg;
  off["data"]["headings"] = 12;
  const auto rc12 = run_config(off);
  torch::manual_seed(0);
  auto model12 = make_world_model(rc12);
  model12->module().eval();
  const auto d12 = make_dataset(rc12);
  const auto e12 = d12->heldout(false, 4, 2);
  const auto t12 = d12->full_turn(e12, 3);
  const auto after12 = model12->predict(to_chw(e12.frames), e12.actions, t12.actions).select(1, 11);
  const auto stay12 = model12->predict(to_chw(e12.frames), e12.actions, torch::zeros({2, 1}, torch::kInt64)).select(1, 0);
  EXPECT_GT((after12 - stay12).abs().max().item<double>(), 1e-2);
}

TEST(Photo, PhotoFilesTakeOneImagePerWallpaperAndEveryOtherImage) {
  const auto dir = gcq::test::temp_dir("photo_files");
  namespace fs = std::filesystem;
  for (const char* name : {"Alpha", "Beta"}) {
    fs::create_directories(dir + "/" + name + "/contents/images");
    fs::create_directories(dir + "/" + name + "/contents/images_dark");
  }
  const auto img = gcq::test::generated_photo(1, 40, 30);
  for (const char* f : {"Alpha/contents/images/1080x1920.png", "Alpha/contents/images/5120x2880.png",
                        "Alpha/contents/images/2560x1600.png", "Alpha/contents/images_dark/2560x1600.png",
                        "Alpha/contents/screenshot.png", "Beta/contents/images/800x600.png", "loose.png"})
    save_png(dir + "/" + f, img);
  fs::create_directories(dir + "/more");
  write_jpeg(dir + "/more/b.jpg", img);
  write_bytes(dir + "/notes.txt", "not an image");
  const auto files = photo_files(dir);
  const std::vector<std::string> expected = {dir + "/Alpha/contents/images/2560x1600.png",
                                             dir + "/Beta/contents/images/800x600.png", dir + "/loose.png",
                                             dir + "/more/b.jpg"};
  EXPECT_EQ(files, expected);
  EXPECT_EQ(photo_files(dir + "/loose.png"), std::vector<std::string>{dir + "/loose.png"});
  EXPECT_NE(error_of([&] { photo_files(dir + "/missing"); }).find(dir + "/missing does not exist"), std::string::npos);
  EXPECT_NE(error_of([&] { photo_files(dir + "/notes.txt"); }).find("is not a .png, .jpg or .jpeg file"), std::string::npos);
  fs::create_directories(dir + "/empty");
  EXPECT_NE(error_of([&] { photo_files(dir + "/empty"); }).find("no .png, .jpg or .jpeg files in " + dir + "/empty"),
            std::string::npos);
  std::filesystem::remove_all(dir);
}

TEST(Photo, JpegLoadsAndDamagedFilesAreErrorsNamingThem) {
  const auto dir = gcq::test::temp_dir("jpeg");
  const auto img = gcq::test::generated_photo(3, 48, 32, 0);  // smooth: JPEG keeps it close
  const auto path = dir + "/p.jpg";
  write_jpeg(path, img, 98);
  const auto back = load_image(path);
  ASSERT_EQ(back.sizes(), img.sizes());
  // Lossy, but close: mean absolute error a level or two.
  EXPECT_LT((back.to(torch::kFloat32) - img.to(torch::kFloat32)).abs().mean().item<double>(), 3.0);
  EXPECT_TRUE(torch::equal(load_jpeg(path), back));
  const auto bytes = bytes_of(path);
  // Truncated at a spread of offsets, the header's included: an error naming the file.
  for (size_t cut : {size_t{2}, size_t{20}, size_t{200}, bytes.size() / 2, bytes.size() - 2}) {
    write_bytes(dir + "/cut.jpg", bytes.substr(0, cut));
    const auto e = error_of([&] { load_image(dir + "/cut.jpg"); });
    EXPECT_NE(e.find(dir + "/cut.jpg"), std::string::npos) << "cut at " << cut << ": " << e;
  }
  // Flipped bytes in the header's markers.
  for (size_t at : {size_t{3}, size_t{6}, size_t{30}}) {
    auto flipped = bytes;
    flipped[at] = static_cast<char>(flipped[at] ^ 0xFF);
    write_bytes(dir + "/flip.jpg", flipped);
    try {
      load_image(dir + "/flip.jpg");  // some flips leave a decodable file: then it must load
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(dir + "/flip.jpg"), std::string::npos) << e.what();
    }
  }
  write_bytes(dir + "/text.png", "hello, not a picture");
  EXPECT_NE(error_of([&] { load_image(dir + "/text.png"); }).find("not a PNG or JPEG file"), std::string::npos);
  save_png(dir + "/ok.png", img);
  const auto png = bytes_of(dir + "/ok.png");
  write_bytes(dir + "/cut.png", png.substr(0, png.size() / 2));
  EXPECT_NE(error_of([&] { load_image(dir + "/cut.png"); }).find("corrupt or truncated PNG"), std::string::npos);
  std::filesystem::remove_all(dir);
}

TEST(Photo, BadOptionsAndPhotosAreClearErrors) {
  auto o = small_options();
  o.world = 30;
  EXPECT_NE(error_of([&] { photo_geometry(o); }).find("needs data.world >= 37, got 30"), std::string::npos);
  const auto tiny = gcq::test::generated_photo(2, 50, 40);
  EXPECT_NE(error_of([&] { photo_square(tiny, 64, "tiny.png"); }).find("tiny.png: the photograph is 50x40 pixels"),
            std::string::npos);
  // A grey photograph becomes three equal channels; an alpha channel is dropped.
  const auto grey = photo_square(tiny.narrow(2, 0, 1).contiguous(), 32, "grey");
  EXPECT_TRUE(torch::equal(grey.select(2, 0), grey.select(2, 2)));
  EXPECT_EQ(photo_square(torch::cat({tiny, tiny.narrow(2, 0, 1)}, 2), 32, "rgba").size(2), 3);
  // One photograph and one held out leaves nothing to train on.
  const auto dir = gcq::test::temp_dir("one_photo");
  save_png(dir + "/only.png", gcq::test::generated_photo(4));
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "photo"}, {"images", dir}, {"heldout_worlds", 1}}}}, "test");
  EXPECT_NE(error_of([&] { make_dataset(run_config(cfg))->training(); }).find("leaves none to train on"), std::string::npos);
  std::filesystem::remove_all(dir);
}

// data.train_worlds trains on the first photographs only; the unseen worlds stay the last ones.
TEST(Photo, TrainWorldsTakesTheFirstPhotographs) {
  const auto folder = gcq::test::photo_folder(5);
  auto config = [&](int64_t train) {
    Json cfg = schema().defaults();
    schema().merge(cfg, {{"data", {{"name", "photo"}, {"images", folder}, {"heldout_worlds", 2}, {"train_worlds", train},
                                   {"episodes_per_world", 3}, {"steps", 4}, {"positions", 4}, {"view", 12},
                                   {"world", 64}, {"image", 16}}}},
                   "test");
    return run_config(cfg);
  };
  const auto all = make_dataset(config(0)), two = make_dataset(config(2));
  const auto worlds_of = [](const Episodes& e) { return std::get<0>(torch::_unique(e.state.select(2, 0).flatten())); };
  EXPECT_TRUE(torch::equal(worlds_of(all->training()), torch::arange(3, torch::kInt64)));
  EXPECT_TRUE(torch::equal(worlds_of(two->training()), torch::arange(2, torch::kInt64)));
  // The same first two photographs, the same walks; the unseen worlds follow the trained ones.
  EXPECT_TRUE(torch::equal(two->training().frames, all->training().frames.narrow(0, 0, 6)));
  EXPECT_TRUE(torch::equal(worlds_of(two->heldout(true, 4, 4, 0)), torch::arange(2, 4, torch::kInt64)));
  EXPECT_TRUE(torch::equal(worlds_of(all->heldout(true, 4, 4, 0)), torch::arange(3, 5, torch::kInt64)));
  const auto e = error_of([&] { make_dataset(config(4))->training(); });
  EXPECT_NE(e.find("data.train_worlds = 4: data.images gives 5 photographs, 2 held out, which leaves at most 3 to train on"),
            std::string::npos)
      << e;
}

// data.first_photo puts one photograph first (by stem, file name or wallpaper folder name): with
// data.train_worlds 1 it is the one trained on, and the unseen ones stay the last of the rest.
TEST(Photo, FirstPhotoIsTheOneTrainedOn) {
  namespace fs = std::filesystem;
  const auto folder = gcq::test::photo_folder(5);
  auto training = [&](const std::string& images, const std::string& first, int64_t held) {
    Json cfg = schema().defaults();
    schema().merge(cfg, {{"data", {{"name", "photo"}, {"images", images}, {"heldout_worlds", held}, {"train_worlds", 1},
                                   {"first_photo", first}, {"episodes_per_world", 3}, {"steps", 4}, {"positions", 4},
                                   {"view", 12}, {"world", 64}, {"image", 16}}}},
                   "test");
    const auto data = make_dataset(run_config(cfg));
    return std::make_pair(data->training().frames, data->heldout(true, 4, 2, 0).frames);
  };
  // photo2 first: as a folder of photo2, photo3 and photo4 alone (photo3 and photo4 held out).
  const auto dir = gcq::test::temp_dir("first_photo");
  for (int i : {2, 3, 4}) fs::copy_file(folder + "/photo" + std::to_string(i) + ".png", dir + "/photo" + std::to_string(i) + ".png");
  const auto [train, unseen] = training(folder, "photo2", 2);
  const auto [want_train, want_unseen] = training(dir, "", 2);
  EXPECT_TRUE(torch::equal(train, want_train));
  EXPECT_TRUE(torch::equal(unseen, want_unseen));
  EXPECT_TRUE(torch::equal(training(folder, "photo2.png", 2).first, want_train));
  // auto with data.images given, and empty: name order (photo0 first).
  EXPECT_TRUE(torch::equal(training(folder, "auto", 2).first, training(folder, "", 2).first));
  EXPECT_FALSE(torch::equal(training(folder, "", 2).first, want_train));
  // A wallpaper by its folder name.
  const auto walls = gcq::test::temp_dir("first_photo_walls"), two = gcq::test::temp_dir("first_photo_two");
  for (int i = 0; i < 4; ++i) {
    const std::string name = std::string("Wall") + char('A' + i);
    for (const auto& root : {walls, two}) {
      if (root == two && i < 2) continue;
      fs::create_directories(root + "/" + name + "/contents/images");
      fs::copy_file(folder + "/photo" + std::to_string(i) + ".png", root + "/" + name + "/contents/images/64x64.png");
    }
  }
  EXPECT_TRUE(torch::equal(training(walls, "WallC", 1).first, training(two, "", 1).first));
  const auto e = error_of([&] { training(folder, "nowhere", 2); });
  EXPECT_NE(e.find("data.first_photo: no photograph called 'nowhere' in " + folder), std::string::npos) << e;
  Json maze = schema().defaults();
  schema().merge(maze, {{"data", {{"first_photo", "photo2"}}}}, "test");
  EXPECT_NE(error_of([&] { make_dataset(run_config(maze)); }).find("data.first_photo is read by data.name photo, not by maze"),
            std::string::npos);
  for (const auto& d : {dir, walls, two}) fs::remove_all(d);
  // Runs saved before the option trained on the first photograph in name order, and load so.
  Json old = {{"data", {{"name", "photo"}}}}, now = {{"data", {{"name", "photo"}, {"first_photo", "auto"}}}};
  earlier_defaults(old), earlier_defaults(now);
  EXPECT_EQ(old["data"]["first_photo"], "");
  EXPECT_EQ(now["data"]["first_photo"], "auto");
  Json maze_run = {{"data", {{"name", "maze"}}}};
  earlier_defaults(maze_run);
  EXPECT_FALSE(maze_run["data"].contains("first_photo"));
}

namespace {

// A small valid episode folder: 6 episodes of 5 frames in 3 worlds, two action groups.
EpisodeFolder small_folder() {
  EpisodeFolder f;
  f.name = "test";
  f.actions = {"stay", "go", "turn"};
  f.moves = {{"stay", "stay"}, {"+theta", "stay"}, {"stay", "-phi"}};
  f.state_names = {"x"};
  const int64_t E = 6, L = 5;
  f.episodes.frames = torch::randint(0, 256, {E, L, 16, 16, 3}, torch::kUInt8);
  f.episodes.intended = torch::randint(0, 3, {E, L - 1}, torch::kInt64);
  f.episodes.actions = f.episodes.intended.clone();
  f.episodes.actions[0][1] = 0;  // a blocked move
  f.episodes.state = torch::arange(E * L, torch::kInt64).view({E, L, 1});
  f.worlds = torch::tensor({0, 0, 1, 1, 2, 2}, torch::kInt64);
  return f;
}

}  // namespace

TEST(Episodes, AFolderRoundTripsAndTrainsThroughTheDataset) {
  const auto dir = gcq::test::temp_dir("episodes_ok");
  const auto f = small_folder();
  save_episode_folder(dir, f);
  const auto g = load_episode_folder(dir);
  EXPECT_TRUE(torch::equal(g.episodes.frames, f.episodes.frames));
  EXPECT_TRUE(torch::equal(g.episodes.actions, f.episodes.actions));
  EXPECT_TRUE(torch::equal(g.episodes.intended, f.episodes.intended));
  EXPECT_TRUE(torch::equal(g.episodes.state, f.episodes.state));
  EXPECT_TRUE(torch::equal(g.worlds, f.worlds));
  EXPECT_EQ(g.moves, f.moves);
  // As a dataset: world 2 unseen; of worlds 0 and 1 (two episodes each) all train (one in
  // four is held out: none here), so held-out episodes of the training worlds are an error.
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "episodes"}, {"dir", dir}, {"image", 16}, {"heldout_worlds", 1}}}}, "test");
  const auto ds = make_dataset(run_config(cfg));
  EXPECT_EQ(ds->training().episodes(), 4);
  EXPECT_TRUE(torch::equal(ds->heldout(true, 0, 8).frames, f.episodes.frames.narrow(0, 4, 2)));
  EXPECT_NE(error_of([&] { ds->heldout(false, 0, 2); }).find("0 held-out episode(s), too few"), std::string::npos);
  EXPECT_NE(error_of([&] { ds->heldout(true, 6, 2); }).find("its episodes have 5 frames; 6 were asked for"),
            std::string::npos);
  const auto map = model_action_map(*ds, run_config(cfg).model);
  EXPECT_EQ(map.num_groups, 2);
  cfg["data"]["image"] = 32;
  EXPECT_NE(error_of([&] { make_dataset(run_config(cfg)); }).find("set data.image = 16"), std::string::npos);
  std::filesystem::remove_all(dir);
}

// Frames as PNG files (frames/EEEEEE/TTTT.png): the same episodes as frames.npy; each save
// leaves one form; a missing or mis-sized frame file is an error naming it; JPEG frames read.
TEST(Episodes, FramesAsImageFilesRoundTrip) {
  const auto dir = gcq::test::temp_dir("episodes_png");
  const auto f = small_folder();
  save_episode_folder(dir, f, "png");
  EXPECT_FALSE(std::filesystem::exists(dir + "/frames.npy"));
  EXPECT_TRUE(std::filesystem::exists(dir + "/frames/000005/0004.png"));
  EXPECT_EQ(load_json(dir + "/meta.json")["frame_files"], "png");
  EXPECT_TRUE(torch::equal(load_png(frame_file(dir, 3, 2, "png")), f.episodes.frames[3][2]));
  EXPECT_TRUE(torch::equal(load_episode_folder(dir).episodes.frames, f.episodes.frames));
  save_episode_folder(dir, f);  // back to frames.npy: the PNGs go
  EXPECT_FALSE(std::filesystem::exists(dir + "/frames"));
  EXPECT_TRUE(torch::equal(load_episode_folder(dir).episodes.frames, f.episodes.frames));

  save_episode_folder(dir, f, "png");
  std::filesystem::remove(frame_file(dir, 1, 3, "png"));
  auto msg = error_of([&] { load_episode_folder(dir); });
  EXPECT_NE(msg.find(frame_file(dir, 1, 3, "png") + ": missing; meta.json's frame_files \"png\""), std::string::npos)
      << msg;
  save_png(frame_file(dir, 1, 3, "png"), torch::zeros({16, 12, 3}, torch::kUInt8));
  msg = error_of([&] { load_episode_folder(dir); });
  EXPECT_NE(msg.find(frame_file(dir, 1, 3, "png") + ": 12x16 pixels, expected 16x16"), std::string::npos) << msg;
  save_png(frame_file(dir, 1, 3, "png"), torch::zeros({16, 16, 1}, torch::kUInt8));  // gray reads as RGB
  EXPECT_EQ(load_episode_folder(dir).episodes.frames[1][3].sum().item<int64_t>(), 0);
  auto meta = load_json(dir + "/meta.json");
  meta["frame_files"] = "tiff";
  save_json(dir + "/meta.json", meta);
  msg = error_of([&] { load_episode_folder(dir); });
  EXPECT_NE(msg.find("'frame_files' must be \"npy\", \"png\" or \"jpg\", got \"tiff\""), std::string::npos) << msg;
  // JPEG frames: what a user's own pipeline may write.
  const auto jdir = gcq::test::temp_dir("episodes_jpg");
  save_episode_folder(jdir, f);
  std::filesystem::remove(jdir + "/frames.npy");
  for (int64_t e = 0; e < f.episodes.episodes(); ++e)
    for (int64_t t = 0; t < f.episodes.steps(); ++t) {
      std::filesystem::create_directories(std::filesystem::path(frame_file(jdir, e, t, "jpg")).parent_path());
      write_jpeg(frame_file(jdir, e, t, "jpg"), f.episodes.frames[e][t]);
    }
  meta = load_json(jdir + "/meta.json");
  meta["frame_files"] = "jpg";
  save_json(jdir + "/meta.json", meta);
  const auto j = load_episode_folder(jdir);
  EXPECT_TRUE(torch::equal(j.episodes.frames[2][1], load_jpeg(frame_file(jdir, 2, 1, "jpg"))));
  EXPECT_TRUE(torch::equal(j.episodes.actions, f.episodes.actions));
  std::filesystem::remove_all(dir);
  std::filesystem::remove_all(jdir);
}

#ifdef GCQ_CLI_PATH
// gcq data: inspect describes, validate reads everything and checks the map (exit 1 and the
// error otherwise), preview draws, convert writes an episode folder (PNG frames) that trains.
TEST(Episodes, TheDataCommandInspectsValidatesPreviewsAndConverts) {
  const auto dir = gcq::test::temp_dir("data_command");
  const std::string shapes = "--data.name shapes --data.episodes_per_world 4 --data.steps 9 --threads 2";
  auto r = gcq::test::gcq_cli("data inspect " + shapes);
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("actions: 9, on 2 action groups: stay [stay stay], object_hue+ [+theta stay]"), std::string::npos)
      << r.out;
  EXPECT_NE(r.out.find("training: 192 episodes of 9 frames"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("% blocked (intended move, effective stay)"), std::string::npos) << r.out;
  r = gcq::test::gcq_cli("data convert " + shapes + " --frames png --out " + dir + "/folder");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_TRUE(std::filesystem::exists(dir + "/folder/frames/000000/0008.png"));
  const std::string folder = "--data.name episodes --data.dir " + dir + "/folder --data.heldout_worlds 12 --threads 2";
  r = gcq::test::gcq_cli("data validate " + folder);
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("valid: episodes's 9 actions map onto"), std::string::npos) << r.out;
  r = gcq::test::gcq_cli("data preview " + folder + " --episodes 2 --frames 3 --out " + dir + "/p.png");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_EQ(load_png(dir + "/p.png").size(0), 2 * 128 + 3 * 2);
  r = gcq::test::gcq_cli("train " + folder + " --train.steps 2 --train.batch 2 --run " + dir + "/run");
  ASSERT_EQ(r.code, 0) << r.out;
  // Damage: a frame file gone; validate names it and fails.
  std::filesystem::remove(frame_file(dir + "/folder", 7, 4, "png"));
  r = gcq::test::gcq_cli("data validate " + folder);
  EXPECT_EQ(r.code, 1);
  EXPECT_NE(r.out.find(frame_file(dir + "/folder", 7, 4, "png") + ": missing"), std::string::npos) << r.out;
  r = gcq::test::gcq_cli("data convert --data.name maze --frames png --out " + dir + "/maze");
  EXPECT_NE(r.out.find("the maze's folder format keeps its frames in frames.npy"), std::string::npos) << r.out;
  std::filesystem::remove_all(dir);
}
#endif

TEST(Episodes, DamagedFoldersAreErrorsNamingTheFile) {
  const auto dir = gcq::test::temp_dir("episodes_bad");
  auto expect_error = [&](const std::string& what, const std::string& needle) {
    const auto e = error_of([&] { load_episode_folder(dir); });
    EXPECT_NE(e.find(needle), std::string::npos) << what << ": " << e;
  };
  auto fresh = [&] {
    std::filesystem::remove_all(dir);
    save_episode_folder(dir, small_folder());
  };
  fresh();
  std::filesystem::remove(dir + "/meta.json");
  expect_error("no meta.json", dir + "/meta.json: missing");
  fresh();
  auto meta = load_json(dir + "/meta.json");
  meta["version"] = 9;
  save_json(dir + "/meta.json", meta);
  expect_error("version", "format version 9");
  fresh();
  meta = load_json(dir + "/meta.json");
  meta["moves"][1][0] = "sideways";
  save_json(dir + "/meta.json", meta);
  expect_error("bad move", "has move 'sideways'");
  fresh();
  meta = load_json(dir + "/meta.json");
  meta["moves"][0][0] = "+phi";
  save_json(dir + "/meta.json", meta);
  expect_error("no stay", "no action stays");
  fresh();
  meta = load_json(dir + "/meta.json");
  meta["frames"] = 7;
  save_json(dir + "/meta.json", meta);
  expect_error("shape", dir + "/frames.npy: shape (6, 5, 16, 16, 3), expected (6, 7, 16, 16, 3)");
  fresh();
  save_npy(dir + "/actions.npy", torch::zeros({6, 4}, torch::kInt32));
  expect_error("dtype", dir + "/actions.npy: dtype int32, expected int64");
  fresh();
  auto a = torch::zeros({6, 4}, torch::kInt64);
  a[2][3] = 7;
  save_npy(dir + "/actions.npy", a);
  save_npy(dir + "/intended.npy", a);
  expect_error("action outside", "episode 2, step 3: action 7 is outside the 3 actions");
  fresh();
  auto want = load_npy(dir + "/intended.npy"), got = want.clone();
  want[1][2] = 1, got[1][2] = 2;
  save_npy(dir + "/intended.npy", want);
  save_npy(dir + "/actions.npy", got);
  expect_error("effective vs intended", "episode 1, step 2: effective action 2 is neither the intended action 1");
  // A truncated array, at its header and in its data.
  for (size_t cut : {size_t{5}, size_t{60}, size_t{2000}}) {
    fresh();
    std::ifstream in(dir + "/frames.npy", std::ios::binary);
    const std::string bytes{std::istreambuf_iterator<char>(in), {}};
    in.close();
    std::ofstream(dir + "/frames.npy", std::ios::binary | std::ios::trunc) << bytes.substr(0, cut);
    expect_error("truncated at " + std::to_string(cut), dir + "/frames.npy");
  }
  std::filesystem::remove_all(dir);
}

TEST(Shapes, StepsWrapHuesStopTheScaleAndEveryFactorShows) {
  ShapeFactors f = {9, 0, 9, 7, 0, 3};
  EXPECT_EQ(shape_step(f, 1)[2], 0);  // object hue + wraps
  EXPECT_EQ(shape_step(f, 5)[0], 0);  // floor hue + wraps
  EXPECT_EQ(shape_step(f, 8)[1], 9);  // wall hue - wraps
  EXPECT_FALSE(shape_step_open(f, 3));  // scale + at its top
  EXPECT_EQ(shape_step(f, 3), f);
  EXPECT_EQ(shape_step(f, 4)[3], 6);
  for (int a = 0; a < kShapeActions; ++a) EXPECT_EQ(shape_step(f, a)[4], 0) << "shape never walks";
  // Every value of every factor draws a different scene (the sphere and the cylinder look
  // alike at every orientation: orientation is checked on the cube).
  for (int k = 0; k < kShapeFactors; ++k) {
    std::vector<torch::Tensor> seen;
    for (int64_t v = 0; v < kShapeFactorSizes[k]; ++v) {
      ShapeFactors g = {2, 5, 7, 3, 0, 6};
      g[k] = v;
      const auto img = render_shape_scene(32, g);
      for (const auto& s : seen) EXPECT_FALSE(torch::equal(s, img)) << kShapeFactorNames[k] << " " << v;
      seen.push_back(img);
    }
  }
  // The factor metrics: a frame drawn with the object's hue one step off is read wrong there
  // (and so are all four factors together); the truth is read right.
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "shapes"}, {"episodes_per_world", 1}, {"steps", 3}}}}, "test");
  const auto ds = make_dataset(run_config(cfg));
  const auto eps = ds->heldout(false, 3, 4);
  auto wrong = eps.frames.clone();
  for (int64_t e = 0; e < 4; ++e)
    for (int64_t t = 0; t < 3; ++t) {
      ShapeFactors g;
      for (int k = 0; k < kShapeFactors; ++k) g[k] = eps.state[e][t][k].item<int64_t>();
      wrong[e][t].copy_(render_shape_scene(32, shape_step(g, 1)));
    }
  const auto m = ds->score(wrong, eps.frames, eps.state);
  EXPECT_EQ(m.at("object_accuracy").sum().item<double>(), 0.0);
  EXPECT_EQ(m.at("factors_accuracy").sum().item<double>(), 0.0);
  EXPECT_EQ(ds->score(eps.frames, eps.frames, eps.state).at("factors_accuracy").mean().item<double>(), 1.0);
}
