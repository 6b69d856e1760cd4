// Conformance of every registered dataset (data/dataset.h): shapes and dtypes of its
// episodes, actions within the action map, determinism, disjoint splits, its frame metrics
// on the truth itself, its environment (when its actions are moves), and the registry's
// agreement with the data.name option.
#include <gtest/gtest.h>

#include <filesystem>
#include <set>

#include "gcq/core/io.h"

#include "gcq/data/dataset.h"
#include "gcq/data/episodes.h"
#include "gcq/data/images.h"
#include "gcq/models/world_model.h"
#include "factor_files.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;

namespace {

// The photo world on three generated photographs, one of them held out; views `width`
// pixels wide (0: square).
Json small_photo_config(int64_t episodes_per_world, int64_t steps, int64_t width = 0) {
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "photo"}, {"images", gcq::test::photo_folder(3)}, {"heldout_worlds", 1},
                                 {"episodes_per_world", episodes_per_world}, {"steps", steps}, {"positions", 4},
                                 {"world", 96}, {"image_width", width}, {"view", width > 0 ? 24 : 48}}}},
                 "test");
  return cfg;
}

// A small config of the dataset `name`, with its training episodes' count and length: six
// short episodes; an episode folder: the one the photo world writes, 16 episodes of 9
// frames per photograph (24 train, 8 held out, 16 in the unseen world); the shapes: one
// episode per training world.
struct Small {
  RunConfig rc;
  int64_t episodes, steps;
};
Small small_dataset_config(const std::string& name) {
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", name}, {"mazes", 3}, {"episodes_per_maze", 2}, {"steps", 6}}}}, "test");
  if (name == "photo") return {run_config(small_photo_config(3, 6)), 6, 6};
  if (name == "shapes") {  // one episode per world: 4 shapes x 12 training orientations
    schema().merge(cfg, {{"data", {{"episodes_per_world", 1}}}}, "test");
    return {run_config(cfg), 48, 6};
  }
  if (name == "mpi3d") {  // a generated archive: 6 training worlds (objects), one episode each
    schema().merge(cfg, {{"data", {{"file", gcq::test::shared_test_file("mpi3d.npz")},
                                   {"factors", gcq::test::kMpi3dTestFactors}, {"image", 16},
                                   {"episodes_per_world", 1}}}},
                   "test");
    return {run_config(cfg), 6, 6};
  }
  if (name == "episodes") {
    const auto dir = gcq::test::temp_dir("episode_folder");
    make_dataset(run_config(small_photo_config(16, 9)))->save(dir);
    schema().merge(cfg, {{"data", {{"dir", dir}, {"heldout_worlds", 1}}}}, "test");
    return {run_config(cfg), 24, 9};
  }
  // Single images: one-frame episodes, the training images of the training classes.
  if (name == "fashion_mnist") {
    schema().merge(cfg, {{"data", {{"limit", 120}, {"heldout_worlds", 2}}}}, "test");
    const auto labels = load_fashion_mnist(kFashionMnistDir, "train", 120).labels;
    return {run_config(cfg), (labels < 8).sum().item<int64_t>(), 1};
  }
  if (name == "cifar10") {  // 5 batches of 50 records, labels cycling: 40 of a batch in the 8 training classes
    schema().merge(cfg, {{"data", {{"dir", gcq::test::cifar_folder(50)}, {"heldout_worlds", 2}}}}, "test");
    return {run_config(cfg), 5 * 40, 1};
  }
  if (name == "image_folder") {  // 4 classes of 40 images (every tenth a test image), two classes unseen
    schema().merge(cfg, {{"data", {{"images", gcq::test::class_folder(4, 40)}, {"heldout_worlds", 2}}}}, "test");
    return {run_config(cfg), 2 * 36, 1};
  }
  return {run_config(cfg), 6, 6};
}

// The shapes dataset on a generated file in the real 3dshapes.h5 layout (factor sizes
// 3, 2, 3, 3, 2, 5): 8 training worlds, one episode each.
Small small_shapes_file_config() {
  Json cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "shapes"}, {"file", gcq::test::shared_test_file("3dshapes.h5")},
                                 {"image", 16}, {"episodes_per_world", 1}, {"steps", 6}}}},
                 "test");
  return {run_config(cfg), 8, 6};
}

// Episodes e of a and f of b show the same frames.
bool same_frames(const Episodes& a, int64_t e, const Episodes& b, int64_t f) {
  return torch::equal(a.frames[e], b.frames[f]);
}

// The site change a group's move makes ("stay", "+theta", "-phi", ...): {dtheta, dphi}.
std::array<int64_t, 2> move_of(const std::string& move) {
  if (move == "stay") return {0, 0};
  const int64_t sign = move[0] == '+' ? 1 : -1;
  return move.substr(1) == "theta" ? std::array<int64_t, 2>{sign, 0} : std::array<int64_t, 2>{0, sign};
}

bool is_stay(const std::vector<std::string>& moves) {
  return std::all_of(moves.begin(), moves.end(), [](const std::string& m) { return m == "stay"; });
}

// The environment's conformance: observations of the dataset's frame shape, deterministic
// pairs, states read back from observations, every action moving each group's site by its
// move on the torus (side 16, the default's; or not at all, when blocked), and distances
// that change by at most one per step.
void check_environment(const Dataset& ds, Environment& env) {
  const int64_t H = ds.image(), W = ds.image_width(), C = ds.channels();
  const auto moves = ds.action_moves();
  EXPECT_GE(env.training_worlds(), 1);
  auto other = ds.environment();
  std::vector<int64_t> moved(moves.size(), 0);
  for (bool unseen : {false, true})
    for (int64_t i = 0; i < 6; ++i) {
      env.reset_pair(unseen, i);
      other->reset_pair(unseen, i);
      const auto obs = env.observation();
      EXPECT_EQ(obs.sizes(), torch::IntArrayRef({H, W, C}));
      EXPECT_EQ(obs.scalar_type(), torch::kUInt8);
      EXPECT_TRUE(torch::equal(obs, other->observation()));
      EXPECT_EQ(env.agent(), other->agent());
      EXPECT_EQ(env.goal(), other->goal());
      EXPECT_NE(env.agent(), env.goal());
      EXPECT_GE(env.distance(), 1);
      EXPECT_EQ(env.read_state(obs, "test"), env.agent());
      EXPECT_EQ(env.read_state(env.goal_observation(), "test"), env.goal());
      const auto start = env.agent();
      std::vector<WorldState> route = {start};
      int64_t d = env.distance();
      for (int64_t t = 0; t < 12; ++t) {
        const int64_t a = (t * 3 + i) % static_cast<int64_t>(moves.size());  // every action, for A prime to 3
        const auto before = env.sites(env.agent());
        const auto seen = env.step(a);
        const auto after = env.sites(env.agent());
        EXPECT_TRUE(torch::equal(seen, env.observation()));
        ASSERT_EQ(before.size(), moves[a].size());
        const bool stayed = before == after;
        bool moved_by_map = true;
        for (size_t g = 0; g < before.size(); ++g) {
          const auto step = move_of(moves[a][g]);
          for (int axis : {0, 1}) moved_by_map &= (after[g][axis] - before[g][axis] - step[axis]) % 16 == 0;
        }
        EXPECT_TRUE(stayed || moved_by_map) << "action " << a;
        moved[a] += !stayed;
        EXPECT_LE(std::abs(env.distance() - d), 1);
        d = env.distance();
        route.push_back(env.agent());
      }
      const auto picture = env.draw_route(start, route);
      EXPECT_EQ(picture.dim(), 3);
      EXPECT_EQ(picture.size(2), 3);
      EXPECT_EQ(picture.scalar_type(), torch::kUInt8);
    }
  for (size_t a = 0; a < moves.size(); ++a) {
    if (is_stay(moves[a])) {
      EXPECT_EQ(moved[a], 0) << "stay moved the agent";
    } else {
      EXPECT_GT(moved[a], 0) << "action " << a << " never moved the agent";
    }
  }
  EXPECT_NE(error_of([&] { env.parse_state("not a state", "--start"); }).find("--start"), std::string::npos);
  EXPECT_NE(error_of([&] { env.read_state(torch::zeros({H, W, C}, torch::kUInt8), "blank.png"); }).find("blank.png"),
            std::string::npos);
}

}  // namespace

// Non-square frames where a dataset has them (photo, episodes, image_folder); elsewhere a
// one-line error naming the option.
TEST(Dataset, NonSquareFramesOnlyWhereTheDatasetHasThem) {
  for (const std::string name : {"maze", "shapes", "fashion_mnist"}) {
    Json cfg = schema().defaults();
    schema().merge(cfg, {{"data", {{"name", name}, {"mazes", 3}, {"limit", name == "fashion_mnist" ? 20 : 0},
                                   {"image_width", 64}}}},
                   "test");
    const auto e = error_of([&] { make_dataset(run_config(cfg)); });
    EXPECT_NE(e.find("data.image_width = 64: " + name + " gives square frames, 32 pixels wide (non-square frames: "
                     "photo, episodes, image_folder)"),
              std::string::npos)
        << e;
  }
  // Refused before anything loads: a file that does not exist is not reached.
  Json file = schema().defaults();
  schema().merge(file, {{"data", {{"name", "shapes"}, {"file", "no-such.h5"}, {"image_width", 64}}}}, "test");
  EXPECT_NE(error_of([&] { make_dataset(run_config(file)); }).find("gives square frames"), std::string::npos);
  Json cfg = schema().defaults();
  EXPECT_NE(error_of([&] { schema().merge(cfg, {{"data", {{"image_width", 7}}}}, "test"); })
                .find("0 (square) or an integer in [8, 512]"),
            std::string::npos);
  // An episode folder of 64 x 32 frames read as square frames.
  const auto dir = gcq::test::temp_dir("episode_folder_width");
  make_dataset(run_config(small_photo_config(4, 5, 64)))->save(dir);
  cfg = schema().defaults();
  schema().merge(cfg, {{"data", {{"name", "episodes"}, {"dir", dir}, {"heldout_worlds", 1}}}}, "test");
  auto e = error_of([&] { make_dataset(run_config(cfg)); });
  EXPECT_NE(e.find("frames are 64x32 pixels (W x H); set data.image = 32 and data.image_width = 64"), std::string::npos)
      << e;
  std::filesystem::remove_all(dir);
  // A view too wide for the photo's square names both sides of it.
  e = error_of([&] { make_dataset(run_config(small_photo_config(4, 5, 128))); });
  EXPECT_NE(e.find("data.view = 24 (96.0 wide)"), std::string::npos) << e;
}

TEST(Dataset, EveryRegisteredDatasetConforms) {
  ASSERT_FALSE(dataset_registry().empty());
  // Every registered dataset, and the file-backed variants of those that have one.
  struct Case {
    std::string name, label;
    Small small;
  };
  std::vector<Case> cases;
  for (const auto& info : dataset_registry()) cases.push_back({info.name, info.name, small_dataset_config(info.name)});
  cases.push_back({"shapes", "shapes (3dshapes.h5)", small_shapes_file_config()});
  // Non-square frames (twice as wide as high, as the paper's 80 x 40 views): the photo
  // world, an episode folder it wrote, and an image folder.
  cases.push_back({"photo", "photo (64 x 32 views)", {run_config(small_photo_config(3, 6, 64)), 6, 6}});
  {
    const auto dir = gcq::test::temp_dir("episode_folder_wide");
    make_dataset(run_config(small_photo_config(16, 9, 64)))->save(dir);
    Json cfg = schema().defaults();
    schema().merge(cfg, {{"data", {{"name", "episodes"}, {"dir", dir}, {"heldout_worlds", 1}, {"image_width", 64}}}},
                   "test");
    cases.push_back({"episodes", "episodes (64 x 32 frames)", {run_config(cfg), 24, 9}});
    cfg = schema().defaults();
    schema().merge(cfg, {{"data", {{"name", "image_folder"}, {"images", gcq::test::class_folder(4, 40)},
                                   {"heldout_worlds", 2}, {"image_width", 48}}}},
                   "test");
    cases.push_back({"image_folder", "image_folder (48 x 32 images)", {run_config(cfg), 2 * 36, 1}});
  }
  for (const auto& c : cases) {
    SCOPED_TRACE(c.label);
    const auto& small = c.small;
    const auto& rc = small.rc;
    const auto ds = make_dataset(rc);
    EXPECT_EQ(ds->name(), c.name);
    const auto names = ds->action_names();
    const auto moves = ds->action_moves();
    ASSERT_EQ(names.size(), moves.size());
    const auto map = model_action_map(*ds, rc.model);  // the world model's map accepts its moves
    EXPECT_EQ(map.num_actions(), static_cast<int64_t>(moves.size()));

    const auto train = ds->training();
    const int64_t E = train.episodes(), L = train.steps(), H = ds->image(), W = ds->image_width(), C = ds->channels();
    EXPECT_EQ(E, small.episodes);
    EXPECT_EQ(L, small.steps);
    EXPECT_EQ(H, rc.data.frame_height());
    EXPECT_EQ(W, rc.data.frame_width());
    EXPECT_EQ(train.frames.sizes(), torch::IntArrayRef({E, L, H, W, C}));
    EXPECT_EQ(train.frames.scalar_type(), torch::kUInt8);
    EXPECT_EQ(train.actions.sizes(), torch::IntArrayRef({E, L - 1}));
    EXPECT_EQ(train.actions.scalar_type(), torch::kInt64);
    if (train.actions.numel() > 0) {  // single images have no steps
      EXPECT_GE(train.actions.min().item<int64_t>(), 0);
      EXPECT_LT(train.actions.max().item<int64_t>(), map.num_actions());
    }
    EXPECT_EQ(train.state.size(0), E);
    EXPECT_EQ(train.state.size(1), L);
    // Intended actions, where the dataset knows them: the effective action is the intended
    // one or the stay (a blocked move), and some moves are blocked.
    if (train.intended.defined()) {
      EXPECT_EQ(train.intended.sizes(), train.actions.sizes());
      int64_t stay = 0;
      while (!is_stay(moves[stay])) ++stay;
      EXPECT_TRUE(((train.actions == train.intended) | (train.actions == stay)).all().item<bool>());
      EXPECT_TRUE(train.slice(1, 2).intended.defined());
    }

    // Deterministic: a second instance gives the same episodes.
    const auto again = make_dataset(rc)->training();
    EXPECT_TRUE(torch::equal(train.frames, again.frames));
    EXPECT_TRUE(torch::equal(train.actions, again.actions));

    // Held-out and unseen episodes: the asked sizes, and none repeats a training episode; a
    // second draw repeats none of the first.
    for (bool unseen : {false, true}) {
      const auto held = ds->heldout(unseen, 9, 4), other = ds->heldout(unseen, 9, 4, 1);
      EXPECT_EQ(held.episodes(), 4);
      EXPECT_EQ(held.steps(), ds->is_static() ? 1 : 9);  // single images: one frame whatever is asked
      EXPECT_EQ(ds->heldout(unseen, 0, 2).steps(), L);  // steps 0: the training length
      for (int64_t e = 0; e < 4; ++e) {
        for (int64_t f = 0; f < E; ++f)
          EXPECT_FALSE(torch::equal(held.frames[e].narrow(0, 0, L), train.frames[f])) << "unseen " << unseen;
        for (int64_t f = 0; f < 4; ++f) EXPECT_FALSE(same_frames(held, e, other, f)) << "unseen " << unseen;
      }
    }
    // Unseen worlds share no first frame with the training episodes (the world differs).
    const auto unseen = ds->heldout(true, L, 6);
    for (int64_t e = 0; e < 6; ++e)
      for (int64_t f = 0; f < E; ++f) EXPECT_FALSE(torch::equal(unseen.frames[e][0], train.frames[f][0]));

    // Its frame metrics on the truth itself: every "right" metric 1, every error 0.
    const auto m = ds->score(train.frames, train.frames, train.state);
    ASSERT_EQ(m.size(), ds->frame_metrics().size());
    for (const auto& name : ds->frame_metrics()) {
      ASSERT_TRUE(m.count(name)) << name;
      EXPECT_EQ(m.at(name).sizes(), torch::IntArrayRef({E, L})) << name;
      const bool error = is_error_metric(name);
      EXPECT_TRUE(torch::all(m.at(name) == (error ? 0.0 : 1.0)).item<bool>()) << name;
    }
    // ... and on blank frames, below 1.
    const auto blank = ds->score(torch::zeros_like(train.frames), train.frames, train.state);
    for (const auto& name : ds->frame_metrics()) {
      const bool error = is_error_metric(name);
      if (!error) {
        EXPECT_LT(blank.at(name).mean().item<double>(), 1.0) << name;
      }
    }
    if (auto env = ds->environment()) check_environment(*ds, *env);

    // The preview: episodes (rows) of frames (columns), upscaled to at least 128 px with
    // 2 px of padding around and between them.
    const auto dir = gcq::test::temp_dir("preview_" + c.name + std::to_string(W));
    const auto summary = write_preview(*ds, dir + "/sub/preview.png", 3, 5, true);
    const auto png = load_png(dir + "/sub/preview.png");
    const int64_t scale = std::max<int64_t>(1, 128 / std::max(H, W));
    EXPECT_EQ(png.size(0), 3 * H * scale + 4 * 2);
    EXPECT_EQ(png.size(1), 5 * W * scale + 6 * 2);
    EXPECT_NE(summary.find(std::to_string(W) + "x" + std::to_string(H) + " px"), std::string::npos) << summary;
    EXPECT_NE(summary.find(ds->is_static() ? "15 single images" : "3 episodes x 5 frames"), std::string::npos) << summary;
    EXPECT_NE(error_of([&] { write_preview(*ds, dir + "/p.png", 0, 5, false); }).find("--episodes must be in [1, 64]"),
              std::string::npos);
    std::filesystem::remove_all(dir);
    if (c.name == "episodes" || ds->is_static()) continue;  // a folder already; single images have none
    if (c.name != "maze") {
      // An episode folder whose first episodes are the training episodes.
      const auto summary_save = ds->save(dir + "/folder");
      EXPECT_NE(summary_save.find(dir + "/folder"), std::string::npos) << summary_save;
      const auto f = load_episode_folder(dir + "/folder");
      EXPECT_TRUE(torch::equal(f.episodes.frames.narrow(0, 0, E), train.frames));
      EXPECT_TRUE(torch::equal(f.episodes.actions.narrow(0, 0, E), train.actions));
      EXPECT_EQ(f.actions, names);
      EXPECT_EQ(f.moves, moves);
      std::filesystem::remove_all(dir);
      continue;
    }
    // A saved folder loads back (data.dir) as the same training episodes (the maze's format).
    const auto summary_save = ds->save(dir + "/folder");
    EXPECT_NE(summary_save.find(dir + "/folder"), std::string::npos) << summary_save;
    Json from_dir = rc.json;
    from_dir["data"]["dir"] = dir + "/folder";
    const auto loaded = make_dataset(run_config(from_dir))->training();
    EXPECT_TRUE(torch::equal(loaded.frames, train.frames));
    EXPECT_TRUE(torch::equal(loaded.actions, train.actions));
    EXPECT_TRUE(torch::equal(loaded.state, train.state));
    EXPECT_NE(error_of([&] { make_dataset(run_config(from_dir))->save(dir + "/again"); }).find("--data.dir reads a dataset"),
              std::string::npos);
    std::filesystem::remove_all(dir);
  }
  // The option's choices are the registry's names.
  const auto* opt = schema().find("data.name");
  ASSERT_NE(opt, nullptr);
  for (const auto& n : dataset_names()) EXPECT_EQ(opt->check(n), "") << n;
  EXPECT_NE(opt->check("no-such-dataset"), "");
}
