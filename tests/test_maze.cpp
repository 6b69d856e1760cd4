// The 2D maze: seeded generation, walls and moves, rendering, shortest paths, the random-walk
// datasets and their folders, the frame metrics, and the errors for bad configs and files.
#include <gtest/gtest.h>

#include <filesystem>
#include <set>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/data/maze.h"
#include "test_util.h"

using namespace gcq;
using gcq::test::error_of;
using gcq::test::temp_dir;
namespace fs = std::filesystem;

namespace {

MazeConfig maze_config(int64_t cells, int64_t image = 32, double loops = 0.0) {
  MazeConfig c;
  c.cells = cells;
  c.image = image;
  c.loops = loops;
  return c;
}

// FNV-1a over the wall tiles: a maze's fingerprint.
uint64_t fingerprint(const Maze& m) {
  uint64_t h = 1469598103934665603ull;
  const int64_t T = m.geometry().tiles;
  for (int64_t r = 0; r < T; ++r)
    for (int64_t c = 0; c < T; ++c) h = (h ^ static_cast<uint64_t>(m.wall_tile(r, c))) * 1099511628211ull;
  return h;
}

// The colour every pixel of a tile should have, from the maze alone.
Rgb expected_tile(const Maze& m, int64_t tr, int64_t tc, Cell agent, Cell goal) {
  if (tr == 2 * agent.row + 1 && tc == 2 * agent.col + 1) return kMazeAgent;
  if (tr == 2 * goal.row + 1 && tc == 2 * goal.col + 1) return kMazeGoal;
  return m.wall_tile(tr, tc) ? kMazeWall : kMazeFloor;
}

bool pixel_is(const torch::Tensor& img, int64_t y, int64_t x, Rgb c) {
  auto a = img.accessor<uint8_t, 3>();
  return a[y][x][0] == c.r && a[y][x][1] == c.g && a[y][x][2] == c.b;
}

int64_t count_colour(const torch::Tensor& img, Rgb c) {
  const auto want = torch::tensor({c.r, c.g, c.b}, torch::kUInt8);
  return img.eq(want).all(-1).sum().item<int64_t>();
}

// Shortest distances by relaxing every open move until nothing changes (Bellman-Ford): the
// slow reference for BFS.
std::vector<int64_t> reference_distances(const Maze& m, Cell from) {
  const int64_t c = m.cells();
  const int64_t inf = 1 << 30;
  std::vector<int64_t> d(c * c, inf);
  d[from.row * c + from.col] = 0;
  for (bool changed = true; changed;) {
    changed = false;
    for (int64_t r = 0; r < c; ++r)
      for (int64_t k = 0; k < c; ++k)
        for (int a = 1; a < kMazeActions; ++a)
          if (m.open(r, k, a)) {
            const Cell nb = neighbour({r, k}, a);
            if (d[r * c + k] + 1 < d[nb.row * c + nb.col]) d[nb.row * c + nb.col] = d[r * c + k] + 1, changed = true;
          }
  }
  for (auto& v : d)
    if (v == inf) v = -1;
  return d;
}

MazeDatasetConfig small_dataset(int64_t mazes = 3, int64_t episodes = 2, int64_t steps = 12) {
  MazeDatasetConfig c;
  c.maze = maze_config(5, 32);
  c.mazes = mazes;
  c.seed_offset = 40;
  c.episodes_per_maze = episodes;
  c.steps = steps;
  c.seed = 7;
  return c;
}

}  // namespace

// ---------------------------------------------------------------------------- generation

TEST(Maze, GenerationIsDeterministicPerSeedAndDiffersAcrossSeeds) {
  const auto cfg = maze_config(7);
  std::set<uint64_t> prints;
  for (uint64_t seed = 0; seed < 20; ++seed) {
    const auto a = Maze::generate(cfg, seed), b = Maze::generate(cfg, seed);
    EXPECT_EQ(fingerprint(a), fingerprint(b));
    EXPECT_TRUE(torch::equal(a.render({0, 0}, {6, 6}), b.render({0, 0}, {6, 6})));
    prints.insert(fingerprint(a));
  }
  EXPECT_EQ(prints.size(), 20u);
  // A golden value: the generator is part of every dataset's identity, so a change to it
  // (or a platform that draws differently) must show up here.
  EXPECT_EQ(fingerprint(Maze::generate(cfg, 0)), 0xaadd5c6d3e1755c9ull);
}

TEST(Maze, PerfectMazeIsASpanningTree) {
  for (int64_t c : {3, 4, 5, 6, 7, 8, 11, 15}) {
    for (uint64_t seed = 0; seed < 5; ++seed) {
      const auto m = Maze::generate(maze_config(c, 64), seed);
      EXPECT_EQ(m.passages(), c * c - 1) << "cells " << c << " seed " << seed;
      const auto d = m.distances({0, 0});
      for (auto v : d) EXPECT_GE(v, 0) << "cells " << c << " seed " << seed << ": a cell is unreachable";
      // Cell tiles are floor, pillars (even, even) and the border are wall.
      const int64_t T = 2 * c + 1;
      for (int64_t r = 0; r < T; ++r)
        for (int64_t k = 0; k < T; ++k) {
          const bool cell = r % 2 == 1 && k % 2 == 1;
          const bool pillar_or_border = (r % 2 == 0 && k % 2 == 0) || r == 0 || k == 0 || r == T - 1 || k == T - 1;
          if (cell) {
            EXPECT_FALSE(m.wall_tile(r, k));
          }
          if (pillar_or_border) {
            EXPECT_TRUE(m.wall_tile(r, k));
          }
        }
    }
  }
}

TEST(Maze, LoopsRemoveInnerWalls) {
  const int64_t c = 7;
  const auto perfect = Maze::generate(maze_config(c), 3);
  const auto some = Maze::generate(maze_config(c, 32, 0.5), 3);
  const auto all = Maze::generate(maze_config(c, 32, 1.0), 3);
  // The perfect maze keeps (c - 1)^2 inner walls; loops removes a fraction of them.
  EXPECT_EQ(some.passages(), c * c - 1 + std::llround(0.5 * (c - 1) * (c - 1)));
  EXPECT_EQ(all.passages(), 2 * c * (c - 1));
  for (auto v : some.distances({3, 3})) EXPECT_GE(v, 0);
  EXPECT_LE(some.distance({0, 0}, {6, 6}), perfect.distance({0, 0}, {6, 6}));
  EXPECT_EQ(all.distance({0, 0}, {6, 6}), 12);
}

// ---------------------------------------------------------------------------- moves

TEST(Maze, WallsBlockMoves) {
  MazeEnv env(maze_config(6));
  env.reset(11, 0);
  const Maze& m = env.maze();
  int blocked = 0, moved = 0;
  for (int64_t r = 0; r < 6; ++r)
    for (int64_t c = 0; c < 6; ++c)
      for (int a = 0; a < kMazeActions; ++a) {
        env.set_agent({r, c});
        const auto s = env.step(a);
        const Cell nb = neighbour({r, c}, a);
        const bool wall = m.wall_tile(r + nb.row + 1, c + nb.col + 1);  // the tile between (r, c) and nb
        EXPECT_EQ(m.open(r, c, a), !wall);
        if (a == 0 || wall) {
          EXPECT_FALSE(s.moved);
          EXPECT_EQ(s.effective_action, 0);
          EXPECT_EQ(env.agent(), (Cell{r, c}));
          blocked += a != 0;
        } else {
          EXPECT_TRUE(s.moved);
          EXPECT_EQ(s.effective_action, a);
          EXPECT_EQ(env.agent(), nb);
          ++moved;
        }
        EXPECT_TRUE(torch::equal(s.observation, m.render(env.agent(), env.goal())));
      }
  // Each passage is crossed from both sides.
  EXPECT_EQ(moved, 2 * m.passages());
  EXPECT_EQ(blocked, 6 * 6 * 4 - moved);
}

TEST(Maze, EnvResetPlacesDistinctCellsAndChecksCells) {
  MazeEnv env(maze_config(3));
  EXPECT_NE(error_of([&] { env.step(1); }).find("call reset"), std::string::npos);
  for (uint64_t s = 0; s < 50; ++s) {
    env.reset(s % 3, s);
    EXPECT_NE(env.agent(), env.goal());
    EXPECT_EQ(env.maze().seed(), s % 3);
  }
  const auto e = error_of([&] { env.set_agent({3, 0}); });
  EXPECT_NE(e.find("gcq::MazeEnv::set_agent"), std::string::npos) << e;
  EXPECT_NE(e.find("(3, 0)"), std::string::npos) << e;
  EXPECT_NE(error_of([&] { env.step(5); }).find("action must be in [0, 4]"), std::string::npos);
}

// ---------------------------------------------------------------------------- rendering

TEST(Maze, RenderPutsEveryTileWhereTheMazeSays) {
  const std::vector<MazeConfig> configs = {maze_config(7, 32), maze_config(7, 64), maze_config(5, 37),
                                           maze_config(11, 32), maze_config(15, 31), maze_config(4, 64, 0.3)};
  for (const auto& cfg : configs) {
    const auto g = maze_geometry(cfg);
    EXPECT_EQ(g.pixels, cfg.image / (2 * cfg.cells + 1));
    const auto m = Maze::generate(cfg, 5);
    const Cell agent{1, cfg.cells - 1}, goal{cfg.cells - 1, 0};
    const auto img = m.render(agent, goal);
    ASSERT_EQ(img.sizes(), torch::IntArrayRef({cfg.image, cfg.image, 3}));
    ASSERT_EQ(img.scalar_type(), torch::kUInt8);
    for (int64_t y = 0; y < cfg.image; ++y)
      for (int64_t x = 0; x < cfg.image; ++x) {
        const int64_t ty = y - g.offset, tx = x - g.offset, span = g.tiles * g.pixels;
        const Rgb want = (ty < 0 || tx < 0 || ty >= span || tx >= span)
                             ? kMazeFloor
                             : expected_tile(m, ty / g.pixels, tx / g.pixels, agent, goal);
        ASSERT_TRUE(pixel_is(img, y, x, want)) << "cells " << cfg.cells << " image " << cfg.image << " pixel (" << y
                                               << ", " << x << ")";
      }
  }
  // The agent is drawn over the goal.
  const auto m = Maze::generate(maze_config(7), 0);
  const auto g = m.geometry();
  const auto img = m.render({2, 2}, {2, 2});
  EXPECT_TRUE(pixel_is(img, g.tile_origin(5), g.tile_origin(5), kMazeAgent));
  EXPECT_EQ(count_colour(img, kMazeGoal), 0);
  EXPECT_EQ(count_colour(img, kMazeAgent), g.pixels * g.pixels);
}

// ---------------------------------------------------------------------------- shortest paths

TEST(Maze, ShortestPathIsOptimalAndReachesTheGoal) {
  for (double loops : {0.0, 0.3}) {
    for (uint64_t seed = 0; seed < 6; ++seed) {
      const auto m = Maze::generate(maze_config(7, 32, loops), seed);
      for (const Cell from : {Cell{0, 0}, Cell{3, 4}, Cell{6, 1}}) {
        const auto ref = reference_distances(m, from);
        EXPECT_EQ(m.distances(from), ref);
        for (int64_t r = 0; r < 7; ++r)
          for (int64_t c = 0; c < 7; ++c) {
            const auto path = m.shortest_path(from, {r, c});
            EXPECT_EQ(static_cast<int64_t>(path.size()), ref[r * 7 + c]);
            Cell cur = from;
            for (int a : path) {
              ASSERT_TRUE(m.open(cur, a));
              cur = m.move(cur, a);
            }
            EXPECT_EQ(cur, (Cell{r, c}));
          }
      }
    }
  }
}

// ---------------------------------------------------------------------------- datasets

TEST(MazeDataset, ShapesAndConsistency) {
  const auto cfg = small_dataset();
  const auto ds = generate_maze_dataset(cfg);
  const int64_t E = 6, L = 12, H = 32;
  EXPECT_EQ(ds.frames.sizes(), torch::IntArrayRef({E, L, H, H, 3}));
  EXPECT_EQ(ds.actions.sizes(), torch::IntArrayRef({E, L - 1}));
  EXPECT_EQ(ds.intended.sizes(), torch::IntArrayRef({E, L - 1}));
  EXPECT_EQ(ds.positions.sizes(), torch::IntArrayRef({E, L, 2}));
  EXPECT_EQ(ds.goals.sizes(), torch::IntArrayRef({E, 2}));
  EXPECT_EQ(ds.maze_seeds.sizes(), torch::IntArrayRef({E}));
  EXPECT_EQ(ds.frames.scalar_type(), torch::kUInt8);
  EXPECT_EQ(ds.actions.scalar_type(), torch::kInt64);

  int64_t moves = 0, blocked = 0;
  for (int64_t e = 0; e < E; ++e) {
    const uint64_t maze_seed = cfg.seed_offset + e / cfg.episodes_per_maze;
    EXPECT_EQ(ds.maze_seeds[e].item<int64_t>(), static_cast<int64_t>(maze_seed));
    const auto m = Maze::generate(cfg.maze, maze_seed);
    const Cell goal{ds.goals[e][0].item<int64_t>(), ds.goals[e][1].item<int64_t>()};
    // The first frame is what MazeEnv shows after reset with the episode's seed.
    MazeEnv env(cfg.maze);
    const auto obs = env.reset(maze_seed, maze_episode_seed(cfg.seed, maze_seed, e % cfg.episodes_per_maze));
    EXPECT_TRUE(torch::equal(obs, ds.frames[e][0]));
    EXPECT_EQ(env.goal(), goal);
    for (int64_t t = 0; t < L; ++t) {
      const Cell pos{ds.positions[e][t][0].item<int64_t>(), ds.positions[e][t][1].item<int64_t>()};
      EXPECT_TRUE(torch::equal(ds.frames[e][t], m.render(pos, goal)));
      if (t == L - 1) break;
      const Cell next{ds.positions[e][t + 1][0].item<int64_t>(), ds.positions[e][t + 1][1].item<int64_t>()};
      const int a = static_cast<int>(ds.actions[e][t].item<int64_t>());
      const int want = static_cast<int>(ds.intended[e][t].item<int64_t>());
      // position[t+1] = move(position[t], action[t]); effective actions never hit a wall.
      EXPECT_EQ(next, neighbour(pos, a));
      EXPECT_EQ(next, m.move(pos, want));
      EXPECT_TRUE(a == want || (a == 0 && !m.open(pos, want)));
      moves += a != 0;
      blocked += a == 0 && want != 0;
    }
  }
  EXPECT_GT(moves, 0);
  EXPECT_GT(blocked, 0);
  // Same config, same dataset.
  const auto again = generate_maze_dataset(cfg);
  EXPECT_TRUE(torch::equal(ds.frames, again.frames));
  EXPECT_TRUE(torch::equal(ds.intended, again.intended));
}

TEST(MazeDataset, SeedRangesAreDisjoint) {
  MazeDatasetConfig train, unseen;
  train.seed_offset = kMazeTrainSeedBegin;
  train.mazes = kMazeTrainSeeds;
  unseen.seed_offset = kMazeUnseenSeedBegin;
  unseen.mazes = 100;
  EXPECT_FALSE(maze_seeds_overlap(train, unseen));
  unseen.seed_offset = kMazeTrainSeeds - 1;
  EXPECT_TRUE(maze_seeds_overlap(train, unseen));
}

TEST(MazeDataset, SaveLoadRoundTrip) {
  const auto dir = temp_dir("maze_ds");
  auto cfg = small_dataset(2, 2, 5);
  cfg.seed_offset = kMazeUnseenSeedBegin;
  cfg.maze.loops = 0.25;
  const auto ds = generate_maze_dataset(cfg);
  save_maze_dataset(dir, ds);
  for (const char* f : {"frames.npy", "actions.npy", "intended.npy", "positions.npy", "goals.npy", "maze_seeds.npy",
                        "meta.json"})
    EXPECT_TRUE(fs::exists(dir + "/" + f)) << f;
  const auto back = load_maze_dataset(dir);
  EXPECT_EQ(maze_dataset_config_to_json(back.config), maze_dataset_config_to_json(cfg));
  EXPECT_TRUE(torch::equal(back.frames, ds.frames));
  EXPECT_TRUE(torch::equal(back.actions, ds.actions));
  EXPECT_TRUE(torch::equal(back.intended, ds.intended));
  EXPECT_TRUE(torch::equal(back.positions, ds.positions));
  EXPECT_TRUE(torch::equal(back.goals, ds.goals));
  EXPECT_TRUE(torch::equal(back.maze_seeds, ds.maze_seeds));
  fs::remove_all(dir);
}

TEST(MazeDataset, LoadErrorsNameTheFile) {
  const auto dir = temp_dir("maze_ds_err");
  const auto ds = generate_maze_dataset(small_dataset(2, 1, 4));
  save_maze_dataset(dir, ds);

  save_npy(dir + "/goals.npy", torch::zeros({3, 2}, torch::kInt64));
  auto e = error_of([&] { load_maze_dataset(dir); });
  EXPECT_NE(e.find("goals.npy"), std::string::npos) << e;
  EXPECT_NE(e.find("shape (3, 2), expected (2, 2)"), std::string::npos) << e;
  EXPECT_NE(e.find("meta.json"), std::string::npos) << e;

  save_npy(dir + "/goals.npy", ds.goals);
  save_npy(dir + "/positions.npy", ds.positions.to(torch::kInt32));
  e = error_of([&] { load_maze_dataset(dir); });
  EXPECT_NE(e.find("positions.npy: dtype int32, expected int64"), std::string::npos) << e;

  save_npy(dir + "/positions.npy", ds.positions);
  EXPECT_EQ(error_of([&] { load_maze_dataset(dir); }), "");
  // An effective move the intended action does not allow names the file, episode and step.
  auto contradicting = ds.intended.clone();
  const auto moved = ds.actions.flatten().ne(0).nonzero()[0].item<int64_t>();  // the first effective move
  const int64_t e0 = moved / ds.actions.size(1), t0 = moved % ds.actions.size(1);
  contradicting[e0][t0] = ds.actions[e0][t0].item<int64_t>() % 4 + 1;  // another move
  save_npy(dir + "/intended.npy", contradicting);
  e = error_of([&] { load_maze_dataset(dir); });
  EXPECT_NE(e.find("actions.npy: episode " + std::to_string(e0) + ", step " + std::to_string(t0) +
                   ": effective action " + std::to_string(ds.actions[e0][t0].item<int64_t>()) + " is neither the intended"),
            std::string::npos)
      << e;
  // A folder written before intended actions were kept loads, with them unknown.
  fs::remove(dir + "/intended.npy");
  const auto older = load_maze_dataset(dir);
  EXPECT_FALSE(older.intended.defined());
  EXPECT_TRUE(torch::equal(older.actions, ds.actions));
  save_npy(dir + "/intended.npy", ds.intended);
  fs::remove(dir + "/actions.npy");
  e = error_of([&] { load_maze_dataset(dir); });
  EXPECT_NE(e.find("[gcq::load_maze_dataset]"), std::string::npos) << e;
  EXPECT_NE(e.find("actions.npy: missing"), std::string::npos) << e;
  EXPECT_NE(e.find("regenerate"), std::string::npos) << e;

  fs::remove(dir + "/meta.json");
  e = error_of([&] { load_maze_dataset(dir); });
  EXPECT_NE(e.find("meta.json: missing"), std::string::npos) << e;
  fs::remove_all(dir);
}

TEST(MazeDataset, BadConfigsNameTheOption) {
  auto e = error_of([] { maze_geometry(maze_config(2)); });
  EXPECT_NE(e.find("data.cells must be in [3, 64], got 2"), std::string::npos) << e;
  e = error_of([] { Maze::generate(maze_config(11, 20), 0); });
  EXPECT_NE(e.find("data.image = 20 is too small for data.cells = 11"), std::string::npos) << e;
  e = error_of([] { MazeEnv env(maze_config(7, 32, 1.5)); });
  EXPECT_NE(e.find("data.loops must be in [0, 1]"), std::string::npos) << e;
  EXPECT_EQ(error_of([] { maze_geometry(maze_config(11, 23)); }), "");  // one pixel per tile is enough

  auto cfg = small_dataset();
  cfg.stay_prob = -0.1;
  e = error_of([&] { generate_maze_dataset(cfg); });
  EXPECT_NE(e.find("data.stay_prob"), std::string::npos) << e;
  cfg = small_dataset();
  cfg.steps = 0;
  e = error_of([&] { generate_maze_dataset(cfg); });
  EXPECT_NE(e.find("data.steps"), std::string::npos) << e;

  auto j = maze_dataset_config_to_json(small_dataset());
  j["maze"]["colour"] = "red";
  e = error_of([&] { maze_dataset_config_from_json(j, "x.json"); });
  EXPECT_NE(e.find("x.json: unknown key 'config.maze.colour'"), std::string::npos) << e;
}

// ---------------------------------------------------------------------------- metrics

TEST(MazeMetrics, LocateFindsTheAgentInCleanNoisyAndBlurredFrames) {
  torch::manual_seed(0);
  auto cfg = small_dataset(20, 2, 16);
  cfg.maze = maze_config(7, 32);
  const auto ds = generate_maze_dataset(cfg);
  const auto g = maze_geometry(cfg.maze);
  const auto frames = ds.frames.view({-1, 32, 32, 3});  // (N, H, W, 3)
  const auto positions = ds.positions.view({-1, 2});
  EXPECT_EQ(agent_accuracy(ds.frames, ds.positions, g), 1.0);

  auto f = frames.to(torch::kFloat32) / 255.0;
  auto noisy = f + 0.15 * torch::randn_like(f);
  auto blurred = torch::avg_pool2d(f.permute({0, 3, 1, 2}), 3, 1, 1).permute({0, 2, 3, 1}).contiguous();
  EXPECT_EQ(agent_accuracy(noisy, positions, g), 1.0);
  EXPECT_EQ(agent_accuracy(blurred, positions, g), 1.0);

  // Goals too, where the agent does not cover them; and the one-frame form agrees.
  const auto goals = ds.goals.unsqueeze(1).expand({-1, 16, 2}).reshape({-1, 2});
  const auto found = locate_cells(noisy, kMazeGoal, g);
  const auto visible = (positions != goals).any(-1);
  EXPECT_TRUE(torch::equal(found.index({visible}), goals.index({visible})));
  for (int64_t i = 0; i < 5; ++i) {
    const auto loc = locate_colour(frames[i], kMazeAgent, g);
    EXPECT_TRUE(loc.found);
    EXPECT_EQ(loc.distance, 0.0);
    EXPECT_EQ(loc.cell, (Cell{positions[i][0].item<int64_t>(), positions[i][1].item<int64_t>()}));
  }
  // A frame without an agent: some cell wins, but nothing is close.
  EXPECT_FALSE(locate_colour(torch::zeros({32, 32, 3}), kMazeAgent, g).found);

  // Wrong positions lower the accuracy.
  auto shifted = positions.clone();
  shifted.select(1, 0).add_(1);
  EXPECT_LT(agent_accuracy(frames, shifted, g), 0.2);
  EXPECT_NE(error_of([&] { agent_accuracy(frames, positions.narrow(0, 0, 3), g); }).find("positions must be"),
            std::string::npos);
}

TEST(MazeMetrics, StrictObjectCountsNeedExactlyOneBlobInTheRightCell) {
  const auto cfg = maze_config(7, 32);
  const auto g = maze_geometry(cfg);
  const auto m = Maze::generate(cfg, 4);
  const Cell agent{2, 3}, goal{5, 1};
  const auto clean = m.render(agent, goal).to(torch::kFloat32) / 255.0;  // (H, W, 3)
  auto tile_of = [&](torch::Tensor f, Cell c) {
    return f.narrow(0, g.tile_origin(2 * c.row + 1), g.pixels).narrow(1, g.tile_origin(2 * c.col + 1), g.pixels);
  };
  auto paint = [&](torch::Tensor f, Cell c, Rgb colour, double alpha) {
    auto t = tile_of(f, c);
    const auto col = torch::tensor({colour.r / 255.0, colour.g / 255.0, colour.b / 255.0}, torch::kFloat32);
    t.copy_(t * (1 - alpha) + col * alpha);
  };
  auto hits = [&](const torch::Tensor& f) {
    const auto pos = torch::tensor({agent.row, agent.col}).view({1, 1, 2});
    const auto goals = torch::tensor({goal.row, goal.col}).view({1, 2});
    return maze_object_hits(f.view({1, 1, 32, 32, 3}), pos, goals, g);
  };
  // The right agent and goal.
  auto h = hits(clean);
  EXPECT_TRUE(h["agent"].item<bool>());
  EXPECT_TRUE(h["goal"].item<bool>());
  EXPECT_EQ(count_colour_tiles(clean, kMazeAgent, g).count, 1);
  EXPECT_EQ(count_colour_tiles(clean, kMazeAgent, g).cell, agent);
  // No agent: floor where it was. Strict fails; the lenient reading picks some cell anyway.
  auto none = clean.clone();
  paint(none, agent, kMazeFloor, 1.0);
  EXPECT_FALSE(hits(none)["agent"].item<bool>());
  EXPECT_EQ(count_colour_tiles(none, kMazeAgent, g).count, 0);
  // Two agents: the right one and another.
  auto two = clean.clone();
  paint(two, {0, 6}, kMazeAgent, 1.0);
  h = hits(two);
  EXPECT_FALSE(h["agent"].item<bool>());
  EXPECT_EQ(count_colour_tiles(two, kMazeAgent, g).count, 2);
  // A faint smear at the right place (40% of the colour over the floor) is not an agent.
  auto faint = clean.clone();
  paint(faint, agent, kMazeFloor, 1.0);
  paint(faint, agent, kMazeAgent, 0.4);
  h = hits(faint);
  EXPECT_FALSE(h["agent"].item<bool>());
  EXPECT_TRUE(h["agent_lenient"].item<bool>());
  // The agent drawn one cell off.
  auto off = clean.clone();
  paint(off, agent, kMazeFloor, 1.0);
  paint(off, {agent.row, agent.col + 1}, kMazeAgent, 1.0);
  EXPECT_FALSE(hits(off)["agent"].item<bool>());
  // A slightly noisy copy still counts.
  torch::manual_seed(1);
  EXPECT_TRUE(hits((clean + 0.03 * torch::randn_like(clean)).clamp(0, 1))["agent"].item<bool>());
  // The goal dropped, or drawn twice.
  auto nogoal = clean.clone();
  paint(nogoal, goal, kMazeFloor, 1.0);
  EXPECT_FALSE(hits(nogoal)["goal"].item<bool>());
  EXPECT_TRUE(hits(nogoal)["agent"].item<bool>());
  // The agent on the goal hides it: right when no goal is drawn, wrong when one is.
  const auto on = m.render(goal, goal).to(torch::kFloat32) / 255.0;
  const auto at_goal = torch::tensor({goal.row, goal.col}).view({1, 1, 2});
  const auto goals = torch::tensor({goal.row, goal.col}).view({1, 2});
  EXPECT_TRUE(maze_object_hits(on.view({1, 1, 32, 32, 3}), at_goal, goals, g)["goal"].item<bool>());
  auto ghost = on.clone();
  paint(ghost, {0, 0}, kMazeGoal, 1.0);
  EXPECT_FALSE(maze_object_hits(ghost.view({1, 1, 32, 32, 3}), at_goal, goals, g)["goal"].item<bool>());
  // Shapes are checked.
  EXPECT_NE(error_of([&] { strict_object_hits(clean.view({1, 32, 32, 3}), kMazeAgent, torch::zeros({2, 2}),
                                              torch::Tensor(), g); }).find("cells must be (1, 2)"),
            std::string::npos);
}

TEST(MazeMetrics, WallPixelError) {
  const auto cfg = maze_config(7, 32);
  const auto g = maze_geometry(cfg);
  const auto m = Maze::generate(cfg, 2);
  const auto truth = m.render({0, 0}, {6, 6});
  EXPECT_EQ(wall_pixel_error(truth, truth, g), 0.0);
  // Agent and goal elsewhere: their pixels are not wall, nor are the truth's agent/goal tiles counted.
  EXPECT_EQ(wall_pixel_error(m.render({3, 3}, {1, 5}), truth, g), 0.0);
  // Erase one wall tile (p x p pixels) out of the wall/floor pixels the truth has.
  auto decoded = truth.clone();
  decoded.narrow(0, g.tile_origin(0), g.pixels).narrow(1, g.tile_origin(4), g.pixels).fill_(0);
  const double counted = static_cast<double>(g.tiles * g.tiles - 2) * g.pixels * g.pixels;
  EXPECT_DOUBLE_EQ(wall_pixel_error(decoded, truth, g), g.pixels * g.pixels / counted);
  // A different maze gets many wrong; a float, slightly noisy copy none.
  EXPECT_GT(wall_pixel_error(Maze::generate(cfg, 3).render({0, 0}, {6, 6}), truth, g), 0.05);
  const auto noisy = truth.to(torch::kFloat32) / 255.0 + 0.05 * torch::randn({32, 32, 3});
  EXPECT_EQ(wall_pixel_error(noisy, truth, g), 0.0);
  // Per frame in one pass: each frame's figure as the single-frame call gives it.
  const auto other = Maze::generate(cfg, 3).render({0, 0}, {6, 6});
  const auto frames = torch::stack({torch::stack({truth, decoded, other}), torch::stack({other, truth, decoded})});  // (2, 3, ...)
  const auto truths = torch::stack({torch::stack({truth, truth, truth}), torch::stack({truth, other, truth})});
  const auto per = wall_pixel_errors(frames, truths, g);
  ASSERT_EQ(per.sizes(), torch::IntArrayRef({2, 3}));
  for (int64_t i = 0; i < 2; ++i)
    for (int64_t j = 0; j < 3; ++j)
      EXPECT_DOUBLE_EQ(per[i][j].item<double>(), wall_pixel_error(frames[i][j], truths[i][j], g)) << i << "," << j;
}
