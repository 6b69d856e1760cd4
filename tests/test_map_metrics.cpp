// The cognitive-map metric: single-frame readings that move exactly with the actions. An
// oracle (the agent's cell placed on the torus) gives 100%; readings shuffled in time give
// about chance; one broken module shows in the per-module counts.
#include <gtest/gtest.h>

#include "gcq/cann/codebook.h"
#include "gcq/data/maze.h"
#include "gcq/eval/map_metrics.h"
#include "gcq/quantizers/gcq.h"
#include "test_util.h"

namespace gcq {
namespace {

struct World {
  Codebook cb{CodebookConfig{}};  // N = 16, K = 256
  ActionMap map;
  MazeDataset data;
  World() {
    // One static module, then two moving ones (the maze's rows along theta, columns along phi).
    map = action_map_from_json({{"groups", 1}, {"static", 1},
                                {"table", {{"stay"}, {"-theta"}, {"+theta"}, {"-phi"}, {"+phi"}}}}, 3);
    MazeDatasetConfig d;
    d.mazes = 6;
    d.episodes_per_maze = 4;
    d.steps = 24;
    data = generate_maze_dataset(d);
  }
  // The oracle: module m at site (row + 2m, col + m); the static module at code 0.
  torch::Tensor oracle_codes() const {
    const auto pos = data.positions;  // (E, T, 2)
    auto codes = torch::zeros({pos.size(0), pos.size(1), 3}, torch::kInt64);
    for (int64_t m = 1; m < 3; ++m)
      codes.select(2, m).copy_((pos.select(2, 0) + 2 * m) * cb.side() + pos.select(2, 1) + m);
    return codes;
  }
};

TEST(MapMetrics, OracleReadingsMoveExactly) {
  World s;
  const auto shifts = s.map.cumulative_shifts(s.data.actions, s.cb.side());  // (E, T, 3, 2)
  const auto codes = s.oracle_codes();
  // The clip's trajectory from the first frame's codes.
  const auto traj = trajectory_indices(s.cb, codes.select(1, 0), shifts);
  const auto r = map_equivariance(s.cb, codes, traj, shifts, {1, 2});
  EXPECT_EQ(r.moves_exact(), 1.0);
  EXPECT_EQ(r.stays_exact(), 1.0);
  EXPECT_EQ(r.agree(), 1.0);
  EXPECT_GT(MapEquivariance::total(r.moves), 200);
  EXPECT_GT(MapEquivariance::total(r.stays), 20);  // stays and blocked moves
  const auto j = r.to_json();
  EXPECT_EQ(j["per_module"].size(), 2u);
  EXPECT_EQ(j["steps_exact"], 1.0);
}

TEST(MapMetrics, ShuffledReadingsAreNearChanceAndABrokenModuleShows) {
  World s;
  const auto shifts = s.map.cumulative_shifts(s.data.actions, s.cb.side());
  const auto codes = s.oracle_codes();
  torch::manual_seed(0);
  const auto perm = torch::randperm(codes.size(1));
  const auto shuffled = codes.index_select(1, perm);
  const auto traj = trajectory_indices(s.cb, codes.select(1, 0), shifts);
  const auto r = map_equivariance(s.cb, shuffled, traj, shifts, {1, 2});
  EXPECT_LT(r.moves_exact(), 0.15);
  EXPECT_LT(r.agree(), 0.5);  // a random walk revisits cells, so some shuffled frames agree
  // Module 2 off by one site in every odd frame: module 1 stays exact, module 2 does not.
  auto broken = codes.clone();
  broken.select(2, 2).narrow(1, 1, 1).add_(1);
  for (int64_t t = 3; t < broken.size(1); t += 2) broken.select(2, 2).select(1, t).add_(1);
  const auto b = map_equivariance(s.cb, broken, traj, shifts, {1, 2});
  const auto j = b.to_json();
  EXPECT_EQ(j["per_module"][0]["moves_exact"], 1.0);
  EXPECT_LT(j["per_module"][1]["moves_exact"].get<double>(), 0.1);
  EXPECT_LT(j["per_module"][1]["clip_agreement"].get<double>(), 0.6);
  // Bad shapes name what was expected.
  EXPECT_NE(test::error_of([&] { map_equivariance(s.cb, codes, traj, shifts.narrow(1, 0, 3), {1}); })
                .find("shifts must be (B, T, M, 2)"),
            std::string::npos);
}

TEST(MapMetrics, AOneDimensionalFactorIsExactOnItsAxisWhateverTheFreeOne) {
  // A heading turns theta only; readings that also wander on phi are not exact moves but are
  // exact on the moved axis; readings off on theta are neither.
  Codebook cb{CodebookConfig{}};
  const auto map = action_map_from_json({{"groups", 1}, {"table", {{"stay"}, {"+theta"}, {"-theta"}}}}, 1);
  const auto actions = torch::tensor({{1, 1, 2, 1, 0, 1, 1}}, torch::kInt64);
  const auto shifts = map.cumulative_shifts(actions, cb.side());  // (1, 8, 1, 2)
  const auto theta = shifts.select(3, 0).remainder(cb.side());
  const auto phi = torch::arange(8, torch::kInt64).view({1, 8, 1});  // a new phi every frame
  const auto wander = theta * cb.side() + phi;
  const auto r = map_equivariance(cb, wander, torch::Tensor(), shifts, {0});
  EXPECT_EQ(r.moves_exact(), 0.0);
  EXPECT_EQ(r.to_json()["moved_axes_exact"], 1.0);
  EXPECT_EQ(r.to_json()["per_module"][0]["moved_axes_exact"], 1.0);
  const auto off = (theta + phi) * cb.side() + 3;  // theta off by one more every frame
  EXPECT_EQ(map_equivariance(cb, off, torch::Tensor(), shifts, {0}).to_json()["moved_axes_exact"], 0.0);
}

}  // namespace
}  // namespace gcq
