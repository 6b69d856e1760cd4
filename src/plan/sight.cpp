// The "sight" planner, ours, and a maze-specific pixel heuristic: it reads the image beyond
// the codes, so it is labelled as such and never the headline figure. It is map's
// route-finding with walls seen before they are met. The agent learns where cells lie in
// its observation from its own moves. Before its first move, the goal image and its
// observation differ at its own place and at the goal's; each move changes the pixels of
// its old place (the part of the change where it was seen before) and its new one (the
// rest), so it tracks its own pixels and gets, per move, two cells' pixel centroids. A
// least-squares fit of those on its path-integrated positions gives the image origin and one
// pixel vector per axis of moves (the grid of the world) once it has moved along both axes.
// After moves along one axis only, the other axis is guessed at right angles and of the same
// length (a square grid), on the side where the world model's drawing of the moves puts it
// (the decoded codes shifted by each action, once, at the start); a blocked move where the
// guess saw a passage, and a wall on the other side, flips the guess, and the first move
// along that axis replaces it by the fit. It learns what a passage and a wall look like from
// the colours at the passages it crossed and at those it was blocked at, and believes a move
// open when the colour at its passage is nearer the passages' colour (a passage outside the
// image is closed). Each step: breadth-first route to the goal's position over the moves
// believed open (before the grid is known, over every move not yet blocked, preferring an
// axis it has not moved along); when sight leaves no route, the free-space route; when none,
// an lrta step. The goal's position comes from the cognitive map until the grid is known
// (the median over the moving modules of the goal codes' offset from its own, in moves, read
// again when it stands at the estimate without seeing the goal image), then from its eyes
// (the part of the goal image's difference away from its own pixels). It has arrived when
// its observation is the goal image. Work per step is bounded by the number of positions
// (4 side^2), not by the distance. It assumes a world where moves translate the agent by a
// fixed image offset on a square grid, as in top-down grid worlds.
#include <algorithm>
#include <array>
#include <cmath>
#include <map>
#include <optional>
#include <set>

#include "gcq/core/common.h"
#include "gcq/plan/code_state.h"
#include "gcq/quantizers/gcq.h"

namespace gcq {

namespace {

// The "sight" planner's picture of the maze (below): where each move's passage lies in
// the image, what an open passage and a wall look like there, and the moves tried so far.
// Positions are displacements from the start in moves, (theta, phi).
class SightMap {
 public:
  static constexpr double kSameColour = 24.0;  // RGB distance (0..255 per channel) of "looks alike"
  using Vec = std::array<int64_t, 2>;
  using Colour = std::array<double, 3>;  // RGB, 0..255

  SightMap(const torch::Tensor& disp, const std::vector<int64_t>& modules, int64_t step, int64_t stay) : stay_(stay) {
    const char* op = "gcq plan";
    for (int64_t a = 0; a < disp.size(0); ++a) {
      Vec v = {disp[a][modules[0]][0].item<int64_t>() / step, disp[a][modules[0]][1].item<int64_t>() / step};
      for (int64_t m : modules)
        GCQ_CHECK(disp[a][m][0].item<int64_t>() / step == v[0] && disp[a][m][1].item<int64_t>() / step == v[1], op,
                  "the sight planner needs one action group (all moving modules moving alike)");
      moves_.push_back(v);
    }
  }
  const Vec& move(int64_t a) const { return moves_[a]; }

  // The goal image and the first observation: they differ where the agent stands and where
  // the goal image shows it, so the agent is in that difference before its first move.
  void start(const torch::Tensor& obs, const torch::Tensor& goal_obs) { agent_ = differs(obs, goal_obs); }

  // One step's evidence: move a from `at`, and the frames before and after it. The pixels
  // that changed are the agent's old and new places; the old is where it was seen before
  // (or, before its first move, the part of the change inside the goal difference), the
  // rest is the new. Their centroids are the two cells' pixels, and midway between them
  // lies the passage crossed.
  void record(const Vec& at, int64_t a, const torch::Tensor& before, const torch::Tensor& after) {
    const auto changed = differs(before, after);
    const bool moved = changed.any().item<bool>();
    tried_[{at, a}] = moved;
    if (!moved) {
      // Blocked along the guessed axis where the guess saw a passage, and the other side
      // shows a wall: the guess has the side wrong.
      if (guessed_ && moves_[a][guessed_axis_] != 0 && looks_open(before, at, a)) {
        flipped_ = !flipped_;
        fit_line();
        if (looks_open(before, at, a)) flipped_ = !flipped_, fit_line();  // no better: keep it
      }
      return;
    }
    const auto old_place = changed.logical_and(agent_), new_place = changed.logical_and(agent_.logical_not());
    const Vec to = {at[0] + moves_[a][0], at[1] + moves_[a][1]};
    const auto o = centroid(old_place), n = centroid(new_place);
    if (o && n) {
      cells_.push_back({double(at[0]), double(at[1]), (*o)[0], (*o)[1]});
      cells_.push_back({double(to[0]), double(to[1]), (*n)[0], (*n)[1]});
    }
    moved_axis_[moves_[a][0] != 0 ? 0 : 1] = true;
    const auto c = centroid(changed);
    const auto crossed = colour(before, (*c)[0], (*c)[1]);
    for (int k = 0; k < 3; ++k) open_colour_[k] += crossed[k];
    ++open_count_;
    agent_ = n ? new_place : changed;
    fit();
  }

  // The world model's drawings of every action from the start (frames (A, H, W, 3) float,
  // 0..255; the stay action's is the start itself): every move empties the start, so what
  // all drawings change is the start, and the rest of each drawing's change is where that
  // move goes. The displacements are only hints (drawings are blurred): fit_line takes the
  // side of its guessed axis from them.
  void imagine(const torch::Tensor& frames) {
    const auto here = frames[stay_].to(torch::kFloat64);
    std::vector<torch::Tensor> diffs;
    std::vector<int64_t> acts;
    for (int64_t a = 0; a < static_cast<int64_t>(moves_.size()); ++a)
      if (a != stay_) diffs.push_back((frames[a].to(torch::kFloat64) - here).abs().sum(-1)), acts.push_back(a);
    if (diffs.size() < 2) return;
    const auto common = std::get<0>(torch::stack(diffs).min(0));
    const auto from = weighted_centroid(common);
    if (!from) return;
    for (size_t i = 0; i < diffs.size(); ++i)
      if (const auto to = weighted_centroid((diffs[i] - common).clamp_min(0)))
        hints_[acts[i]] = {(*to)[0] - (*from)[0], (*to)[1] - (*from)[1]};
  }

  // Where the goal image shows the agent, in moves from the start, once the image's grid is
  // known: the goal image and the current observation differ at the agent's place and at
  // the goal's; the part away from the agent is the goal.
  std::optional<Vec> locate_goal(const torch::Tensor& goal_obs, const torch::Tensor& obs, const Vec& at) const {
    if (!fitted_) return std::nullopt;
    const auto diff = differs(goal_obs, obs);
    if (!diff.any().item<bool>()) return at;
    const auto g = centroid(diff.logical_and(agent_.logical_not()));
    if (!g) return std::nullopt;
    const double gr = (*g)[0] - x_[0][0], gc = (*g)[1] - x_[0][1];  // back to moves through the 2 x 2 grid matrix
    const double det = x_[1][0] * x_[2][1] - x_[2][0] * x_[1][1];
    if (std::abs(det) < 1e-9) return std::nullopt;
    const double qt = (gr * x_[2][1] - x_[2][0] * gc) / det, qp = (x_[1][0] * gc - gr * x_[1][1]) / det;
    return Vec{std::lround(qt), std::lround(qp)};
  }

  // The first move of a shortest route from cur to goal over the moves believed open; stay
  // when cur is the goal or no route exists. With `trust_sight` false, every move not yet
  // tried is believed open (the free-space assumption).
  int64_t route(const Vec& cur, const Vec& goal, const torch::Tensor& obs, bool trust_sight, size_t max_states) const {
    if (cur == goal) return stay_;
    // What a wall looks like: the colour at the passages of moves that were blocked.
    Colour wall = {0, 0, 0};
    int64_t walls = 0;
    if (fitted_ && trust_sight)
      for (const auto& [key, moved] : tried_)
        if (!moved) {
          const auto m = midpoint(key.first, key.second);
          if (!inside(obs, m)) continue;
          const auto c = colour(obs, m[0], m[1]);
          for (int k = 0; k < 3; ++k) wall[k] += c[k];
          ++walls;
        }
    for (auto& v : wall) v /= static_cast<double>(std::max<int64_t>(walls, 1));
    auto open = [&](const Vec& at, int64_t a) {
      const auto t = tried_.find({at, a});
      if (t != tried_.end()) return t->second;
      if (!fitted_ || !trust_sight) return true;
      return looks_open(obs, at, a, walls > 0 ? &wall : nullptr);
    };
    // Until the grid is known, among routes of one length the one that first moves along an
    // axis it has not yet moved along: a move along each axis gives the grid.
    std::vector<int64_t> order;
    for (int pass = 0; pass < 2; ++pass)
      for (int64_t a = 0; a < static_cast<int64_t>(moves_.size()); ++a)
        if (a != stay_ && (fitted_ || (pass == 0) == !moved_along(a))) order.push_back(a);
    std::map<Vec, int64_t> first = {{cur, stay_}};
    std::vector<Vec> frontier = {cur};
    for (size_t head = 0; head < frontier.size() && first.size() < max_states; ++head) {
      const Vec u = frontier[head];
      for (int64_t a : order) {
        if (!open(u, a)) continue;
        const Vec v = {u[0] + moves_[a][0], u[1] + moves_[a][1]};
        if (first.count(v)) continue;
        first[v] = u == cur ? a : first[u];
        if (v == goal) return first[v];
        frontier.push_back(v);
      }
    }
    return stay_;
  }

 private:
  struct Sighting {
    double qt, qp, row, col;  // a cell's position in moves; the agent's centroid there in pixels
  };
  int64_t stay_;
  std::vector<Vec> moves_;
  std::map<std::pair<Vec, int64_t>, bool> tried_;  // (from, action) -> the frame changed
  std::vector<Sighting> cells_;
  bool moved_axis_[2] = {false, false};  // it has moved along theta, phi
  bool moved_along(int64_t a) const { return moved_axis_[moves_[a][0] != 0 ? 0 : 1]; }
  torch::Tensor agent_;  // (H, W) bool: where the agent is seen now
  Colour open_colour_ = {0, 0, 0};
  int64_t open_count_ = 0;
  bool fitted_ = false;
  bool guessed_ = false, flipped_ = false;  // the grid's second axis is guessed (fit_line); its side flipped
  int guessed_axis_ = 1;
  std::map<int64_t, std::array<double, 2>> hints_;  // action -> the world model's drawing of its move, in pixels
  double x_[3][2] = {};  // pixel = x[0] + qt x[1] + qp x[2], per pixel axis (row, col)

  // Whether the passage of move a from `at` looks like the passages crossed so far: nearer
  // their colour than the walls' (`wall`, the mean colour at blocked moves), or before it has
  // met a wall, alike. A passage outside the image is the edge of the world.
  bool looks_open(const torch::Tensor& obs, const Vec& at, int64_t a, const Colour* wall = nullptr) const {
    const auto m = midpoint(at, a);
    if (!inside(obs, m)) return false;
    const auto c = colour(obs, m[0], m[1]);
    Colour open = open_colour_;
    for (auto& v : open) v /= static_cast<double>(std::max<int64_t>(open_count_, 1));
    const double to_open = distance(c, open);
    return wall ? to_open <= distance(c, *wall) : to_open <= kSameColour;
  }
  // Least squares of the agent's pixels on its positions: the image origin and one pixel
  // vector per axis of moves. Needs moves along both axes.
  void fit() {
    if (fit_plane()) {
      guessed_ = false;
      return;
    }
    fit_line();
  }
  // After moves along one axis only: that axis' pixel vector is known, and the other is
  // taken at right angles and of the same length, on the side the world model draws its
  // moves (`hint`; a square grid, as in top-down grid worlds). A move along it corrects the
  // guess: it gives the plane fit, or, blocked where the guess saw a passage, flips the side.
  void fit_line() {
    if (cells_.empty()) return;  // no move seen yet whose two places both showed
    const auto& c0 = cells_.front();
    int axis = -1;
    for (const auto& c : cells_)
      if (c.qt != c0.qt || c.qp != c0.qp) axis = c.qt != c0.qt ? 0 : 1;
    if (axis < 0) return;
    double sq = 0, sqq = 0, sp[2] = {}, sqp[2] = {};
    const double n = static_cast<double>(cells_.size());
    for (const auto& c : cells_) {
      const double q = axis == 0 ? c.qt : c.qp, px[2] = {c.row, c.col};
      sq += q, sqq += q * q;
      for (int k = 0; k < 2; ++k) sp[k] += px[k], sqp[k] += q * px[k];
    }
    const double den = n * sqq - sq * sq;
    if (std::abs(den) < 1e-9) return;
    double v[2], b[2];
    for (int k = 0; k < 2; ++k) v[k] = (n * sqp[k] - sq * sp[k]) / den, b[k] = (sp[k] - v[k] * sq) / n;
    // The other axis at right angles, on the side the world model's drawings put it.
    double u[2] = {-v[1], v[0]};
    double along = 0;
    for (int64_t a = 0; a < static_cast<int64_t>(moves_.size()); ++a)
      if (hints_.count(a)) along += static_cast<double>(moves_[a][1 - axis]) * (hints_.at(a)[0] * u[0] + hints_.at(a)[1] * u[1]);
    const double sign = (along < 0 ? -1.0 : 1.0) * (flipped_ ? -1.0 : 1.0);
    const double other = axis == 0 ? c0.qp : c0.qt;  // the line's constant coordinate
    for (int k = 0; k < 2; ++k) {
      x_[1 + axis][k] = v[k];
      x_[2 - axis][k] = sign * u[k];
      x_[0][k] = b[k] - other * sign * u[k];
    }
    fitted_ = guessed_ = true;
    guessed_axis_ = 1 - axis;
  }
  bool fit_plane() {
    double a[3][3] = {}, b[3][2] = {};
    for (const auto& p : cells_) {
      const double r[3] = {1, p.qt, p.qp}, m[2] = {p.row, p.col};
      for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) a[i][j] += r[i] * r[j];
        for (int k = 0; k < 2; ++k) b[i][k] += r[i] * m[k];
      }
    }
    const double det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1]) - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0]) +
                       a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    if (!(std::abs(det) > 1e-6)) return false;
    fitted_ = true;
    double inv[3][3];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        const int i1 = (j + 1) % 3, i2 = (j + 2) % 3, j1 = (i + 1) % 3, j2 = (i + 2) % 3;
        inv[i][j] = (a[i1][j1] * a[i2][j2] - a[i1][j2] * a[i2][j1]) / det;  // adjugate (cyclic cofactors)
      }
    for (int i = 0; i < 3; ++i)
      for (int k = 0; k < 2; ++k) {
        x_[i][k] = 0;
        for (int j = 0; j < 3; ++j) x_[i][k] += inv[i][j] * b[j][k];
      }
    return true;
  }
  std::array<double, 2> midpoint(const Vec& at, int64_t a) const {
    const double qt = at[0] + 0.5 * moves_[a][0], qp = at[1] + 0.5 * moves_[a][1];
    return {x_[0][0] + qt * x_[1][0] + qp * x_[2][0], x_[0][1] + qt * x_[1][1] + qp * x_[2][1]};
  }
  static torch::Tensor differs(const torch::Tensor& x, const torch::Tensor& y) {  // (H, W) bool
    return x.ne(y).any(-1);
  }
  static std::optional<std::array<double, 2>> centroid(const torch::Tensor& mask) {
    const auto at = mask.nonzero().to(torch::kFloat64);
    if (at.size(0) == 0) return std::nullopt;
    return std::array<double, 2>{at.select(1, 0).mean().item<double>(), at.select(1, 1).mean().item<double>()};
  }
  // Centroid of the pixels of d (H, W) at least half its peak, weighted by d; none when the
  // peak is below a visible change.
  static std::optional<std::array<double, 2>> weighted_centroid(const torch::Tensor& d) {
    const double peak = d.max().item<double>();
    if (!(peak > 2 * kSameColour)) return std::nullopt;
    const auto w = d * d.ge(0.5 * peak);
    const double total = w.sum().item<double>();
    const auto rows = torch::arange(d.size(0), torch::kFloat64).unsqueeze(1), cols = torch::arange(d.size(1), torch::kFloat64);
    return std::array<double, 2>{(w * rows).sum().item<double>() / total, (w * cols).sum().item<double>() / total};
  }
  static bool inside(const torch::Tensor& img, const std::array<double, 2>& m) {
    return m[0] >= 0 && m[1] >= 0 && m[0] <= img.size(0) - 1 && m[1] <= img.size(1) - 1;
  }
  // Mean colour of the up to 2 x 2 pixels around a (fractional) pixel position of an
  // observation (H, W, 3) uint8.
  static Colour colour(const torch::Tensor& img, double r, double c) {
    const int64_t H = img.size(0), W = img.size(1);
    const int64_t r0 = std::clamp<int64_t>(static_cast<int64_t>(std::floor(r)), 0, H - 1),
                  r1 = std::clamp<int64_t>(static_cast<int64_t>(std::ceil(r)), 0, H - 1),
                  c0 = std::clamp<int64_t>(static_cast<int64_t>(std::floor(c)), 0, W - 1),
                  c1 = std::clamp<int64_t>(static_cast<int64_t>(std::ceil(c)), 0, W - 1);
    const auto px = img.accessor<uint8_t, 3>();
    Colour sum = {0, 0, 0};
    for (int64_t y = r0; y <= r1; ++y)
      for (int64_t x = c0; x <= c1; ++x)
        for (int k = 0; k < 3; ++k) sum[k] += px[y][x][k];
    const double n = static_cast<double>((r1 - r0 + 1) * (c1 - c0 + 1));
    for (auto& v : sum) v /= n;
    return sum;
  }
  static double distance(const Colour& a, const Colour& b) {
    return std::sqrt((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) + (a[2] - b[2]) * (a[2] - b[2]));
  }
};

class SightPlanner : public CodePlanner {
 public:
  explicit SightPlanner(const PlanContext& ctx)
      : CodePlanner(ctx), sight_(disp_, modules_, ctx.map.step, ctx.stay) {}

  void start(const torch::Tensor& observation, const torch::Tensor& goal) override {
    CodePlanner::start(observation, goal);
    sight_.start(observation, goal);
    if (ctx_.draw) {
      // The world model's drawing of every action from here (the codes shifted, decoded).
      const auto codes =
          trajectory_indices(ctx_.codebook, obs_codes_.unsqueeze(0).expand({actions_, -1}), disp_.unsqueeze(1)).squeeze(1);  // (A, M)
      sight_.imagine(ctx_.draw(codes));
    }
    pos_ = {0, 0};
    goal_pos_ = goal_offset(cur_);
  }

  int64_t decide() override {
    // sight judges arrival by its eyes: the observation is the goal image.
    if (torch::equal(observation_, goal_observation_)) return ctx_.stay;
    const size_t cap = 4 * static_cast<size_t>(ctx_.codebook.side() * ctx_.codebook.side());
    if (const auto seen = sight_.locate_goal(goal_observation_, observation_, pos_)) {
      goal_pos_ = *seen;  // its eyes, once it knows the image's grid
    } else if (pos_ == goal_pos_) {
      // At the goal's estimated place without seeing the goal image: read the offset again
      // from this observation's codes (the cognitive map from here).
      const auto off = goal_offset(state_of(obs_codes_, modules_));
      goal_pos_ = {pos_[0] + off[0], pos_[1] + off[1]};
    }
    int64_t action = sight_.route(pos_, goal_pos_, observation_, true, cap);
    if (action == ctx_.stay) action = sight_.route(pos_, goal_pos_, observation_, false, cap);  // sight misled: free space
    return action != ctx_.stay ? action : lrta_step();
  }

  bool observe(int64_t action, const torch::Tensor& observation) override {
    // sight trusts its eyes for "did I move": the frame changed or it did not.
    sight_.record(pos_, action, observation_, observation);
    if (!torch::equal(observation, observation_)) {
      pos_ = {pos_[0] + sight_.move(action)[0], pos_[1] + sight_.move(action)[1]};
      cur_ = after(ctx_.codebook, disp_, cur_, modules_, action);
    } else {
      blocked_[cur_].insert(action);
    }
    obs_codes_ = ctx_.read(observation.unsqueeze(0))[0];
    observation_ = observation;
    return true;
  }

 private:
  // Where the goal is, in moves from here: the median over the moving modules of the offset
  // between the goal observation's codes and these codes (robust to one module misreading).
  SightMap::Vec goal_offset(const CodeState& here) const {
    std::vector<int64_t> dt, dp;
    for (size_t i = 0; i < here.size(); ++i) {
      const auto o = ctx_.codebook.offset(here[i], goal_[i]);
      dt.push_back(o[0]);
      dp.push_back(o[1]);
    }
    auto median = [&](std::vector<int64_t>& v) {
      std::sort(v.begin(), v.end());
      const double m = v.size() % 2 ? double(v[v.size() / 2]) : 0.5 * double(v[v.size() / 2 - 1] + v[v.size() / 2]);
      return std::lround(m / static_cast<double>(ctx_.map.step));
    };
    return SightMap::Vec{median(dt), median(dp)};
  }

  SightMap sight_;
  SightMap::Vec pos_ = {0, 0}, goal_pos_ = {0, 0};  // its position and the goal's, in moves from the start
};

}  // namespace

std::unique_ptr<Planner> make_sight_planner(const PlanContext& ctx) { return std::make_unique<SightPlanner>(ctx); }

}  // namespace gcq
