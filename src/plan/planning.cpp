// Planning (greedy Eq. 11 and LRTA* on the code torus) and inverse modeling.
#include "gcq/plan/planning.h"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <map>
#include <memory>
#include <optional>
#include <set>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"

namespace gcq {

namespace {

using CodeState = std::vector<int64_t>;  // codes of the moving modules

std::vector<int64_t> moving_modules(const ActionMap& map) {
  std::vector<int64_t> m;
  for (int64_t i = 0; i < map.num_modules(); ++i)
    if (map.module_group[i] >= 0) m.push_back(i);
  return m;
}

int64_t wrap_delta(int64_t d, int64_t side) {
  d = ((d % side) + side) % side;
  return d > side / 2 ? d - side : d;
}

CodeState state_of(const torch::Tensor& codes, const std::vector<int64_t>& modules) {  // codes (M)
  CodeState s;
  for (int64_t m : modules) s.push_back(codes[m].item<int64_t>());
  return s;
}

// Codes after action a, as the codebook predicts them (shifting, no decoding).
CodeState after(const Codebook& cb, const torch::Tensor& disp, const CodeState& s, const std::vector<int64_t>& modules,
                int64_t a) {
  CodeState n(s.size());
  auto d = disp.accessor<int64_t, 3>();
  for (size_t i = 0; i < s.size(); ++i) n[i] = cb.shifted(s[i], d[a][modules[i]][0], d[a][modules[i]][1]);
  return n;
}

int64_t stay_action(const torch::Tensor& disp) {
  for (int64_t a = 0; a < disp.size(0); ++a)
    if (disp[a].abs().sum().item<int64_t>() == 0) return a;
  fail("gcq plan", "the action map has no action that leaves every module in place (stay)");
}

double state_distance(const Codebook& cb, const ActionMap& map, const CodeState& a, const CodeState& b) {
  double d = 0;
  const int64_t side = cb.side();
  for (size_t i = 0; i < a.size(); ++i) {
    d += std::abs(wrap_delta(a[i] / side - b[i] / side, side)) + std::abs(wrap_delta(a[i] % side - b[i] % side, side));
  }
  return a.empty() ? 0.0 : d / static_cast<double>(a.size()) / static_cast<double>(map.step);  // in moves
}

// goal ⊖ current (Eq. 11): the action whose shift brings `from` closest to `to`; stay when
// none does.
int64_t difference_action(const Codebook& cb, const ActionMap& map, const torch::Tensor& disp,
                          const std::vector<int64_t>& modules, const CodeState& from, const CodeState& to,
                          int64_t stay) {
  int64_t action = stay;
  double best = state_distance(cb, map, from, to);
  for (int64_t a = 0; a < map.num_actions(); ++a) {
    const double d = state_distance(cb, map, after(cb, disp, from, modules, a), to);
    if (d < best - 1e-9) best = d, action = a;
  }
  return action;
}

// First action of a shortest route from cur toward goal on the code states reachable by the
// actions' shifts, with the moves known to be blocked removed and every other move assumed
// open (planning under the free-space assumption). The target is the reachable state
// nearest the goal's codes (the goal state itself when the codes agree; when the modules'
// readings of the goal disagree, no shift reaches it exactly). Breadth-first over at most
// kMaxStates states: the torus of one action group has side^2 of them, so the work per step
// is bounded by the codebook, not by the maze or the distance. stay when cur is the target.
constexpr size_t kMaxStates = 1 << 16;
int64_t map_step(const Codebook& cb, const ActionMap& map, const torch::Tensor& disp, const std::vector<int64_t>& modules,
                 const CodeState& cur, const CodeState& goal, std::map<CodeState, std::set<int64_t>>& blocked,
                 int64_t stay) {
  std::map<CodeState, int64_t> first;  // state -> first action of the route that reached it
  std::vector<CodeState> frontier = {cur};
  first[cur] = stay;
  int64_t best_action = stay;
  double best = state_distance(cb, map, cur, goal);
  for (size_t head = 0; head < frontier.size() && first.size() < kMaxStates && best > 1e-9; ++head) {
    const CodeState u = frontier[head];
    const auto bu = blocked.find(u);
    for (int64_t a = 0; a < map.num_actions(); ++a) {
      if (a == stay || (bu != blocked.end() && bu->second.count(a))) continue;
      CodeState v = after(cb, disp, u, modules, a);
      if (first.count(v)) continue;
      const int64_t fa = u == cur ? a : first[u];
      const double d = state_distance(cb, map, v, goal);
      if (d < best - 1e-9) best = d, best_action = fa;  // breadth-first: the nearest such state wins ties
      first[v] = fa;
      frontier.push_back(std::move(v));
    }
  }
  return best_action;
}

// The "sight" planner's picture of the maze (planning.h): where each move's passage lies in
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

}  // namespace

torch::Tensor frame_codes(GcqWorldModel& model, const torch::Tensor& frames) {
  const auto& c = model->encoder()->config();
  GCQ_CHECK(frames.dim() == 4 && frames.size(1) == c.image && frames.size(2) == c.image && frames.size(3) == c.channels,
            "gcq::frame_codes",
            "expected observations (N, " << c.image << ", " << c.image << ", " << c.channels << "), got "
                                         << shape_str(frames.sizes()));
  torch::NoGradGuard no_grad;
  model->eval();
  auto x = (frames.scalar_type() == torch::kUInt8 ? to_chw(frames) : frames.permute({0, 3, 1, 2})).unsqueeze(1).contiguous();
  auto latents = model->encode(x);  // (N, 1, M, D)
  auto shifts = torch::zeros({x.size(0), 1, latents.size(2), 2}, torch::kInt64);
  return match(model->quantizer().codebook(), latents, shifts, model->quantizer().options().matcher);  // (N, M)
}

torch::Tensor joint_goal_match(const Codebook& cb, const ActionMap& map, const torch::Tensor& cost, const torch::Tensor& shifts) {
  const char* op = "gcq::joint_goal_match";
  const int64_t K = cb.size(), M = map.num_modules();
  GCQ_CHECK(cost.dim() == 3 && cost.size(0) >= 2 && cost.size(1) == M && cost.size(2) == K, op,
            "cost must be (L + 1, M = " << M << ", K = " << K << "), got " << shape_str(cost.sizes()));
  const int64_t L = cost.size(0) - 1;
  GCQ_CHECK(shifts.dim() == 3 && shifts.size(0) == L && shifts.size(1) == M && shifts.size(2) == 2, op,
            "shifts must be (L = " << L << ", M, 2), got " << shape_str(shifts.sizes()));
  const auto c = cost.to(torch::kFloat64);
  const int64_t side = cb.side();
  // table[k][d]: code k shifted by d = (d / side, d % side) lattice steps (Codebook::shifted).
  const auto ks = torch::arange(K, torch::kInt64), row = ks.div(side, "floor"), col = ks.remainder(side);
  const auto table = (row.unsqueeze(1) + row.unsqueeze(0)).remainder(side) * side + (col.unsqueeze(1) + col.unsqueeze(0)).remainder(side);
  // d[t][m]: frame t's shift of module m as a displacement index.
  auto d = (shifts.remainder(side).select(2, 0) * side + shifts.remainder(side).select(2, 1)).to(torch::kInt64);  // (L, M)
  // Per module: the clip's cost of each base code, A(k) = sum_t cost_t(k + D_t) ...
  auto A = torch::zeros({M, K}, torch::kFloat64);
  torch::Tensor last;  // (M, K): k + D_L
  for (int64_t t = 0; t < L; ++t) {
    auto idx = table.index_select(1, d[t]).t().contiguous();  // (M, K): k + D_t
    A += c[t].gather(1, idx);
    if (t == L - 1) last = idx;
  }
  // ... and the goal's cost at each displacement e from the last frame, G(k, e) = cost_goal(k + D_L + e),
  // for the moving modules; static modules do not move (e = 0).
  auto is_static = torch::tensor(map.module_group, torch::kInt64).lt(0);
  auto moving = is_static.logical_not().nonzero().squeeze(1);
  auto out = torch::empty({2, M}, torch::kInt64);
  auto cur = out[0], goal = out[1];
  {
    auto k = (A + c[L].gather(1, last)).argmin(1, true);  // (M, 1)
    cur.copy_(last.gather(1, k).squeeze(1));
    goal.copy_(cur);
  }
  if (moving.numel() > 0) {
    const int64_t Mm = moving.size(0);
    auto lm = last.index_select(0, moving);                                                  // (Mm, K)
    auto G = c[L].index_select(0, moving).gather(1, table.index_select(0, lm.reshape({-1})).view({Mm, K * K}))
                 .view({Mm, K, K});                                                           // (Mm, K bases, K displacements)
    auto total = A.index_select(0, moving).unsqueeze(2) + G;                                 // (Mm, K, K)
    auto best = std::get<0>(total.min(1));                                                    // (Mm, K displacements)
    // Each action group's displacement: the one whose best base codes cost least over its modules.
    auto groups = torch::tensor(map.module_group, torch::kInt64).index_select(0, moving);
    auto per_group = torch::zeros({map.num_groups, K}, torch::kFloat64).index_add_(0, groups, best);
    auto e = per_group.argmin(1).index_select(0, groups);                                     // (Mm,)
    auto k = total.gather(2, e.view({Mm, 1, 1}).expand({Mm, K, 1})).squeeze(2).argmin(1, true);  // (Mm, 1)
    auto base_last = lm.gather(1, k).squeeze(1);                                              // (Mm,)
    cur.index_copy_(0, moving, base_last);
    goal.index_copy_(0, moving, table.index({base_last, e}));
  }
  return out;
}

torch::Tensor sequence_codes(GcqWorldModel& model, const torch::Tensor& frames, const torch::Tensor& actions,
                             const torch::Tensor& goal, bool joint) {
  const auto& c = model->encoder()->config();
  const char* op = "gcq::sequence_codes";
  GCQ_CHECK(frames.dim() == 4 && frames.size(0) >= 1 && frames.size(1) == c.image && frames.size(2) == c.image &&
                frames.size(3) == c.channels,
            op, "expected observations (L, " << c.image << ", " << c.image << ", " << c.channels << "), got "
                                             << shape_str(frames.sizes()));
  GCQ_CHECK(goal.sizes() == frames[0].sizes(), op,
            "expected a goal observation " << shape_str(frames[0].sizes()) << ", got " << shape_str(goal.sizes()));
  GCQ_CHECK(actions.dim() == 1 && actions.size(0) == frames.size(0) - 1, op,
            "expected " << frames.size(0) - 1 << " actions between " << frames.size(0) << " observations, got "
                        << shape_str(actions.sizes()));
  torch::NoGradGuard no_grad;
  model->eval();
  const auto& q = model->quantizer();
  const int64_t L = frames.size(0);
  auto latents = model->encode(to_chw(torch::cat({frames, goal.unsqueeze(0)})).unsqueeze(0).contiguous());  // (1, L+1, M, D)
  auto shifts = q.shifts(actions.unsqueeze(0));                                                              // (1, L, M, 2)
  if (joint) {
    const auto& cb = q.codebook();
    auto z = latents[0];  // (L+1, M, D)
    auto cost = cb.norms().view({1, 1, -1}) - 2 * torch::matmul(z, cb.codes().t());  // (L+1, M, K): |e_k|^2 - 2 <s, e_k>
    return joint_goal_match(cb, q.action_map(), cost, shifts[0]);
  }
  auto base = match(q.codebook(), latents.narrow(1, 0, L), shifts, q.options().matcher);  // (1, M)
  auto now = trajectory_indices(q.codebook(), base, shifts)[0][L - 1];
  auto goal_codes = match(q.codebook(), latents.narrow(1, L, 1), torch::zeros({1, 1, latents.size(2), 2}, torch::kInt64),
                          q.options().matcher)[0];
  return torch::stack({now, goal_codes});
}

PlanEpisode plan_episode(GcqWorldModel& model, const ActionMap& map, MazeEnv& env, const torch::Tensor& goal_observation,
                         const PlanOptions& options) {
  CodeReader read = [&](const torch::Tensor& frames) { return frame_codes(model, frames); };
  CodeDrawer draw = [&](const torch::Tensor& codes) {
    torch::NoGradGuard no_grad;
    model->eval();
    return model->decode_codes(codes.unsqueeze(1)).squeeze(1).permute({0, 2, 3, 1}).clamp(0, 1).mul(255.0).contiguous();
  };
  SequenceReader read_sequence = [&](const torch::Tensor& frames, const torch::Tensor& actions, const torch::Tensor& goal,
                                     bool joint) { return sequence_codes(model, frames, actions, goal, joint); };
  return plan_episode(read, model->quantizer().codebook(), map, env, goal_observation, options, draw, read_sequence);
}

PlanEpisode plan_episode(const CodeReader& read, const Codebook& cb, const ActionMap& map, MazeEnv& env,
                         const torch::Tensor& goal_observation, const PlanOptions& options, const CodeDrawer& draw,
                         const SequenceReader& read_sequence) {
  const char* op = "gcq plan";
  GCQ_CHECK(options.context >= 1, op, "--context must be >= 1 observations, got " << options.context);
  GCQ_CHECK(options.goal_read == "frame" || options.goal_read == "joint", op,
            "--goal-read must be 'frame' or 'joint', got '" << options.goal_read << "'");
  const bool joint = options.goal_read == "joint";
  GCQ_CHECK((options.context == 1 && !joint) || read_sequence, op,
            "--context " << options.context << " with goal read '" << options.goal_read << "' needs a reader of sequences");
  GCQ_CHECK(options.planner == "greedy" || options.planner == "lrta" || options.planner == "map" || options.planner == "sight",
            op, "planner must be 'greedy', 'map', 'sight' or 'lrta', got '" << options.planner << "'");
  GCQ_CHECK(options.max_steps >= 1, op, "max_steps must be >= 1, got " << options.max_steps);
  const auto modules = moving_modules(map);
  GCQ_CHECK(!modules.empty(), op, "the action map has no moving modules: nothing to plan with");
  const auto disp = map.displacements();
  const int64_t A = map.num_actions(), stay = stay_action(disp);

  PlanEpisode ep;
  ep.shortest = env.maze().distance(env.agent(), env.goal());
  ep.route.push_back(env.agent());
  const auto goal_codes = read(goal_observation.unsqueeze(0))[0];  // (M)
  const CodeState goal = state_of(goal_codes, modules);
  std::map<CodeState, double> h;                    // LRTA* cost-to-go estimates
  std::map<CodeState, std::set<int64_t>> blocked;   // moves that left the codes unchanged
  auto h_of = [&](const CodeState& s) {
    auto it = h.find(s);
    return it != h.end() ? it->second : state_distance(cb, map, s, goal);
  };
  double seconds = 0;
  int64_t decisions = 0;
  // One encoding per observation: the codes read after a step are the next step's start.
  // greedy re-reads its position from every observation, as the paper's loop does. lrta
  // integrates its path instead, as grid cells do: its state moves by the codebook's shift
  // of each action whose observation changed the codes (identical frames give identical
  // codes, so "did not change" is exact), and it has arrived when the observation's codes
  // equal the goal observation's (again exact: the frames are the same).
  auto t0 = std::chrono::steady_clock::now();
  auto obs_codes = read(env.observation().unsqueeze(0))[0];  // (M)
  CodeState cur = state_of(obs_codes, modules);
  // greedy reading clips (context > 1 or a joint goal read): the last observations and the
  // moves between them; the goal's codes are read again with each clip when joint.
  const bool greedy = options.planner == "greedy", greedy_clip = greedy && (options.context > 1 || joint);
  std::vector<torch::Tensor> seen = {env.observation()};
  std::vector<int64_t> moves;
  CodeState greedy_goal = goal;
  auto read_clip = [&] {
    const auto both = read_sequence(torch::stack(seen), torch::tensor(moves, torch::kInt64), goal_observation, joint);
    cur = state_of(both[0], modules);
    if (joint) greedy_goal = state_of(both[1], modules);
  };
  if (greedy_clip) read_clip();
  // sight: its position in moves from the start, and the goal's from the codes' offset.
  const bool sight_planner = options.planner == "sight";
  std::unique_ptr<SightMap> sight;
  SightMap::Vec pos = {0, 0}, goal_pos = {0, 0};
  torch::Tensor obs = env.observation();
  // Where the goal is, in moves from here: the median over the moving modules of the offset
  // between the goal observation's codes and these codes (robust to one module misreading).
  auto goal_offset = [&](const CodeState& here) {
    std::vector<int64_t> dt, dp;
    const int64_t side = cb.side();
    for (size_t i = 0; i < here.size(); ++i) {
      dt.push_back(wrap_delta(goal[i] / side - here[i] / side, side));
      dp.push_back(wrap_delta(goal[i] % side - here[i] % side, side));
    }
    auto median = [&](std::vector<int64_t>& v) {
      std::sort(v.begin(), v.end());
      const double m = v.size() % 2 ? double(v[v.size() / 2]) : 0.5 * double(v[v.size() / 2 - 1] + v[v.size() / 2]);
      return std::lround(m / static_cast<double>(map.step));
    };
    return SightMap::Vec{median(dt), median(dp)};
  };
  if (sight_planner) {
    sight = std::make_unique<SightMap>(disp, modules, map.step, stay);
    sight->start(obs, goal_observation);
    if (draw) {
      // The world model's drawing of every action from here (the codes shifted, decoded).
      const auto codes = trajectory_indices(cb, obs_codes.unsqueeze(0).expand({A, -1}), disp.unsqueeze(1)).squeeze(1);  // (A, M)
      sight->imagine(draw(codes));
    }
    goal_pos = goal_offset(cur);
  }
  for (int64_t t = 0; t < options.max_steps; ++t) {
    int64_t action = stay;
    if (greedy) action = difference_action(cb, map, disp, modules, cur, greedy_goal, stay);
    // sight judges arrival by its eyes (the observation is the goal image); map and lrta by the codes.
    const bool arrived = sight_planner ? torch::equal(obs, goal_observation)
                                       : options.planner != "greedy" && torch::equal(obs_codes, goal_codes);
    if (options.planner == "map" && !arrived) action = map_step(cb, map, disp, modules, cur, goal, blocked, stay);
    if (sight_planner && !arrived) {
      const size_t cap = 4 * static_cast<size_t>(cb.side() * cb.side());
      if (const auto seen = sight->locate_goal(goal_observation, obs, pos)) {
        goal_pos = *seen;  // its eyes, once it knows the image's grid
      } else if (pos == goal_pos) {
        // At the goal's estimated place without seeing the goal image: read the offset again
        // from this observation's codes (the cognitive map from here).
        const auto off = goal_offset(state_of(obs_codes, modules));
        goal_pos = {pos[0] + off[0], pos[1] + off[1]};
      }
      action = sight->route(pos, goal_pos, obs, true, cap);
      if (action == stay) action = sight->route(pos, goal_pos, obs, false, cap);  // sight misled: free space
    }
    // lrta, and map when its route is empty although the goal's observation is not in sight
    // (the goal state was estimated wrong): one LRTA* step explores on.
    if (!arrived && (options.planner == "lrta" || ((options.planner == "map" || sight_planner) && action == stay))) {
      auto& known = blocked[cur];
      if (static_cast<int64_t>(known.size()) >= A - 1) known.clear();  // boxed in: a wrong state; forget
      double best = INFINITY, best_d = INFINITY;
      for (int64_t a = 0; a < A; ++a) {
        if (a == stay || known.count(a)) continue;
        const auto next = after(cb, disp, cur, modules, a);
        // At the goal state without the goal's observation, the goal estimate is off: keep
        // exploring (h of the goal state is raised like any other).
        const double f = 1.0 + h_of(next), d = state_distance(cb, map, next, goal);
        if (f < best - 1e-9 || (std::abs(f - best) <= 1e-9 && d < best_d)) best = f, best_d = d, action = a;
      }
      h[cur] = std::max(h_of(cur), best);
    }
    if (action == stay) {  // the planner's own stop: ∅
      seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      ++decisions;
      break;
    }
    auto r = env.step(static_cast<int>(action));
    ++ep.steps;
    ep.route.push_back(env.agent());
    const bool changed = !torch::equal(r.observation, obs);
    const auto now_codes = greedy_clip ? obs_codes : read(r.observation.unsqueeze(0))[0];
    if (sight_planner) {
      // sight trusts its eyes for "did I move": the frame changed or it did not.
      sight->record(pos, action, obs, r.observation);
      if (changed) {
        pos = {pos[0] + sight->move(action)[0], pos[1] + sight->move(action)[1]};
        cur = after(cb, disp, cur, modules, action);
      } else {
        blocked[cur].insert(action);
      }
    } else if (!greedy) {
      if (torch::equal(now_codes, obs_codes)) blocked[cur].insert(action);
      else cur = after(cb, disp, cur, modules, action);
    } else {
      // Greedy is deterministic in its observation: an unchanged frame means it would push
      // against the same wall until the budget ends. Stop now; it is a failure either way.
      if (!changed) {
        const auto t1 = std::chrono::steady_clock::now();
        seconds += std::chrono::duration<double>(t1 - t0).count();
        ++decisions;
        ep.stuck = true;
        break;
      }
      if (greedy_clip) {
        seen.push_back(r.observation);
        moves.push_back(action);
        if (static_cast<int64_t>(seen.size()) > options.context) seen.erase(seen.begin()), moves.erase(moves.begin());
        read_clip();
      } else {
        cur = state_of(now_codes, modules);
      }
    }
    obs = r.observation;
    obs_codes = now_codes;
    const auto t1 = std::chrono::steady_clock::now();
    seconds += std::chrono::duration<double>(t1 - t0).count();
    ++decisions;
    t0 = t1;
  }
  ep.success = env.agent() == env.goal();
  ep.seconds_per_step = decisions > 0 ? seconds / static_cast<double>(decisions) : 0.0;
  return ep;
}

torch::Tensor recover_actions(const Codebook& codebook, const ActionMap& map, const torch::Tensor& codes) {
  GCQ_CHECK(codes.dim() == 2 && codes.size(1) == map.num_modules(), "gcq::recover_actions",
            "codes must be (T, M = " << map.num_modules() << "), got " << shape_str(codes.sizes()));
  const auto modules = moving_modules(map);
  const auto disp = map.displacements();
  const int64_t T = codes.size(0), stay = stay_action(disp);
  auto out = torch::zeros({std::max<int64_t>(T - 1, 0)}, torch::kInt64);
  for (int64_t t = 0; t + 1 < T; ++t) {
    const CodeState a = state_of(codes[t], modules), b = state_of(codes[t + 1], modules);
    out[t] = difference_action(codebook, map, disp, modules, a, b, stay);
  }
  return out;
}

namespace {

// The maze at the start with the route painted over the floor (yellow), the passages
// between consecutive cells included; start (red agent) and goal (green) stay visible.
torch::Tensor draw_route(MazeEnv& env, Cell start, const std::vector<Cell>& route) {
  const Cell now = env.agent();
  env.set_agent(start);
  auto img = env.observation().clone();  // (H, W, 3) uint8
  env.set_agent(now);
  const auto& g = env.maze().geometry();
  auto paint = [&](int64_t tr, int64_t tc) {
    for (int64_t y = 0; y < g.pixels; ++y)
      for (int64_t x = 0; x < g.pixels; ++x) {
        auto px = img[g.tile_origin(tr) + y][g.tile_origin(tc) + x];
        if (px.sum().item<int64_t>() == 0) px.copy_(torch::tensor({250, 210, 40}, torch::kUInt8));
      }
  };
  for (size_t i = 0; i < route.size(); ++i) {
    paint(2 * route[i].row + 1, 2 * route[i].col + 1);
    if (i > 0) paint(route[i - 1].row + route[i].row + 1, route[i - 1].col + route[i].col + 1);
  }
  return img;
}

}  // namespace

CodeReader perfect_code_reader(const MazeGeometry& geometry, const Codebook& cb, const ActionMap& map) {
  return [geometry, side = cb.side(), groups = map.module_group](const torch::Tensor& frames) {
    auto out = torch::zeros({frames.size(0), static_cast<int64_t>(groups.size())}, torch::kInt64);
    for (int64_t i = 0; i < frames.size(0); ++i) {
      const auto loc = locate_colour(frames[i], kMazeAgent, geometry);
      for (size_t m = 0; m < groups.size(); ++m)
        if (groups[m] >= 0) out[i][static_cast<int64_t>(m)] = loc.cell.row * side + loc.cell.col;
    }
    return out;
  };
}

SequenceReader perfect_sequence_reader(const MazeGeometry& geometry, const Codebook& cb, const ActionMap& map) {
  const auto read = perfect_code_reader(geometry, cb, map);
  return [read](const torch::Tensor& frames, const torch::Tensor&, const torch::Tensor& goal, bool) {
    return read(torch::stack({frames[frames.size(0) - 1], goal}));
  };
}

Json evaluate_planning(const std::string& run_dir, const std::string& out_dir, int64_t pairs,
                       const std::vector<std::string>& planners, const PlanOptions& options, double loops, bool ceiling) {
  const char* op = "gcq plan";
  const int64_t max_steps = options.max_steps, context = options.context;
  GCQ_CHECK(context >= 1, op, "--context must be >= 1 observations, got " << context);
  GCQ_CHECK(pairs >= 1, op, "--pairs must be >= 1, got " << pairs);
  GCQ_CHECK(loops == -1 || (loops >= 0 && loops <= 1), op, "--loops must be in [0, 1], got " << loops);
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  const auto map = maze_action_map(cfg);
  auto dcfg = train_data_config(cfg);
  if (loops >= 0) dcfg.maze.loops = loops;
  make_dirs(out_dir);
  Json metrics = {{"run", run_dir}, {"pairs", pairs}, {"max_steps", max_steps}, {"loops", dcfg.maze.loops}, {"greedy_context", context}, {"greedy_goal_read", options.goal_read},
                  {"path_ratio", "steps taken / BFS shortest path, over successful episodes"}};
  MazeEnv env(dcfg.maze);
  // Each planner with the model's codes, then (with `ceiling`) the code readers with perfect codes.
  std::vector<std::pair<std::string, bool>> runs;
  for (const auto& p : planners) runs.emplace_back(p, false);
  if (ceiling)
    for (const auto& p : planners)
      if (p == "greedy" || p == "map" || p == "lrta") runs.emplace_back(p, true);
  const auto& cb = model->quantizer().codebook();
  const auto geom = maze_geometry(dcfg.maze);
  const auto perfect = perfect_code_reader(geom, cb, map);
  const auto perfect_seq = perfect_sequence_reader(geom, cb, map);
  for (bool unseen : {false, true}) {
    const std::string set = unseen ? "unseen_mazes" : "training_mazes";
    Json set_json;
    for (const auto& [planner, with_perfect] : runs) {
      const std::string name = planner + (with_perfect ? "@perfect" : "");
      int64_t ok = 0, within = 0;
      double ratio_sum = 0, secs = 0;
      std::vector<torch::Tensor> pictures;
      for (int64_t i = 0; i < pairs; ++i) {
        const uint64_t maze_seed = unseen ? kMazeUnseenSeedBegin + i : static_cast<uint64_t>(i % dcfg.mazes);
        env.reset(maze_seed, 0x5eedULL * 1000003ULL + static_cast<uint64_t>(i));
        const Cell start = env.agent();
        const auto goal_obs = env.maze().render(env.goal(), env.goal());  // the agent on the goal
        PlanOptions po = options;
        po.planner = planner;
        auto ep = with_perfect ? plan_episode(perfect, cb, map, env, goal_obs, po, nullptr, perfect_seq)
                               : plan_episode(model, map, env, goal_obs, po);
        secs += ep.seconds_per_step;
        if (ep.success) {
          ++ok;
          const double ratio = ep.shortest > 0 ? double(ep.steps) / double(ep.shortest) : 1.0;
          ratio_sum += ratio;
          within += ratio <= 1.5 ? 1 : 0;
        }
        if (pictures.size() < 16) pictures.push_back(upscale(draw_route(env, start, ep.route), 4));
      }
      const std::string png = out_dir + "/routes_" + set + "_" + name + ".png";
      save_png(png, tile(pictures, 8, 2));
      set_json[name] = {{"success", ok},
                           {"success_rate", double(ok) / double(pairs)},
                           {"mean_path_ratio", ok > 0 ? ratio_sum / double(ok) : std::nan("")},
                           {"within_1_5x", within},
                           {"seconds_per_step", secs / double(pairs)},
                           {"routes_png", png}};
    }
    metrics[set] = set_json;
  }
  save_json(out_dir + "/metrics.json", metrics);
  HtmlReport report("gcq plan: " + run_dir);
  report.paragraph(std::to_string(pairs) + " start/goal pairs per set, step budget " + std::to_string(max_steps) +
                   ", maze loops " + fmt(dcfg.maze.loops, 2) + ", greedy reads its position from " +
                   std::to_string(context) + " observation(s) and the goal " +
                   (options.goal_read == "joint" ? "jointly with them" : "on its own") + ". Path ratio: steps taken (blocked attempts included) over "
                   "the BFS shortest path, mean over successful episodes. greedy is the paper's Eq. 11; map, sight and lrta are ours (planning.h).");
  Table t = {{"set", "planner", "codes", "reached", "path ratio", "within 1.5x", "ms per step"}};
  for (const char* set : {"training_mazes", "unseen_mazes"})
    for (const auto& [planner, with_perfect] : runs) {
      const auto& r = metrics[set][planner + (with_perfect ? "@perfect" : "")];
      t.push_back({set, planner, with_perfect ? "perfect (ceiling)" : "the model's",
                   std::to_string(r["success"].get<int64_t>()) + "/" + std::to_string(pairs),
                   r["mean_path_ratio"].is_number() ? fmt(r["mean_path_ratio"].get<double>()) : "n/a",
                   std::to_string(r["within_1_5x"].get<int64_t>()), fmt(1e3 * r["seconds_per_step"].get<double>(), 1)});
    }
  report.paragraph("Perfect codes (the ceiling): the same planner reading codes from the agent's true cell instead of "
                   "the model, on the same pairs; the gap between the two rows is what the model's codes cost.");
  report.table(t);
  for (const char* set : {"training_mazes", "unseen_mazes"})
    for (const auto& [planner, with_perfect] : runs) {
      const std::string name = planner + (with_perfect ? "@perfect" : "");
      report.image(metrics[set][name]["routes_png"].get<std::string>(),
                   std::string(set) + ", " + name + ": routes (yellow) of the first 16 pairs");
    }
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
  return metrics;
}

Json plan_single(const std::string& run_dir, const std::string& out_png, uint64_t maze_seed, Cell start,
                 const std::string& goal_png, const PlanOptions& options) {
  const char* op = "gcq plan";
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  const auto map = maze_action_map(cfg);
  const auto mc = train_data_config(cfg).maze;
  auto goal = load_png(goal_png);  // (H, W, C) uint8; errors name the file
  GCQ_CHECK(goal.size(2) == 3, op,
            goal_png << ": expected an RGB image (3 channels), got " << goal.size(2) << " channel(s)");
  GCQ_CHECK(goal.size(0) == mc.image && goal.size(1) == mc.image, op,
            goal_png << ": expected a " << mc.image << "x" << mc.image << " observation (data.image of the run), got "
                     << goal.size(1) << "x" << goal.size(0));
  MazeEnv env(mc);
  env.reset(maze_seed, 0);
  GCQ_CHECK(env.maze().contains(start), op,
            "--start " << start.row << "," << start.col << " is not a cell of the " << mc.cells << "x" << mc.cells
                       << " maze (rows and columns 0.." << mc.cells - 1 << "; walls lie between cells)");
  // Where the goal image shows the agent: only to score the run and draw the goal.
  const auto at = locate_colour(goal, kMazeAgent, env.maze().geometry());
  GCQ_CHECK(at.found, op, goal_png << ": no agent (red) in the goal observation: it should show the agent on the goal cell");
  env.set_goal(at.cell);
  env.set_agent(start);
  auto ep = plan_episode(model, map, env, goal, options);
  save_png(out_png, upscale(draw_route(env, start, ep.route), 4));
  return {{"success", ep.success}, {"steps", ep.steps}, {"shortest", ep.shortest},
          {"seconds_per_step", ep.seconds_per_step}, {"route_png", out_png}};
}

Json evaluate_inverse(const std::string& run_dir, const std::string& out_dir, int64_t episodes) {
  const char* op = "gcq inverse";
  GCQ_CHECK(episodes >= 2, op, "--episodes must be >= 2 (one sequence gives the actions, another receives them), got "
                                   << episodes);
  Json cfg;
  auto model = load_world_model(run_dir, &cfg);
  torch::NoGradGuard no_grad;
  const auto map = maze_action_map(cfg);
  const auto& cb = model->quantizer().codebook();
  make_dirs(out_dir);
  Json metrics = {{"run", run_dir}, {"actions", {"stay", "up", "down", "left", "right"}},
                  {"confusion", "rows: true effective action, columns: recovered"}};
  for (bool unseen : {false, true}) {
    auto d = heldout_data_config(cfg, unseen, 0);
    d.mazes = unseen ? episodes : std::min<int64_t>(episodes, d.mazes);
    d.episodes_per_maze = unseen ? 1 : (episodes + d.mazes - 1) / d.mazes;
    const auto data = generate_maze_dataset(d);
    const int64_t E = std::min<int64_t>(episodes, data.episodes()), A = map.num_actions();
    auto confusion = torch::zeros({A, A}, torch::kInt64);
    std::vector<torch::Tensor> recovered;
    for (int64_t e = 0; e < E; ++e) {
      auto codes = frame_codes(model, data.frames[e]);
      auto r = recover_actions(cb, map, codes);
      recovered.push_back(r);
      auto truth = data.actions[e];
      for (int64_t t = 0; t < r.size(0); ++t) confusion[truth[t].item<int64_t>()][r[t].item<int64_t>()] += 1;
    }
    const double correct = confusion.diagonal().sum().item<double>(), total = confusion.sum().item<double>();
    const double moves_total = confusion.slice(0, 1).sum().item<double>();
    const double moves_correct = confusion.diagonal().slice(0, 1).sum().item<double>();
    Json conf = Json::array();
    for (int64_t i = 0; i < A; ++i) {
      Json row = Json::array();
      for (int64_t j = 0; j < A; ++j) row.push_back(confusion[i][j].item<int64_t>());
      conf.push_back(row);
    }
    const std::string set = unseen ? "unseen_mazes" : "heldout_episodes";
    // Action transfer: the actions recovered from episode e drive the first frame of e + 1.
    std::vector<torch::Tensor> tiles;
    const int64_t shown = std::min<int64_t>(16, data.steps()), strips = std::min<int64_t>(4, E - 1);
    for (int64_t e = 0; e < strips; ++e) {
      auto target0 = data.frames[e + 1].narrow(0, 0, 1);
      auto base = frame_codes(model, target0);  // (1, M)
      auto acts = recovered[e].narrow(0, 0, shown - 1).unsqueeze(0);
      auto shifts = map.cumulative_shifts(acts, cb.side());  // (1, shown, M, 2)
      auto codes = trajectory_indices(cb, base, shifts);      // (1, shown, M)
      auto frames = model->decode_codes(codes)[0];            // (shown, 3, H, W)
      for (int64_t t = 0; t < shown; ++t) tiles.push_back(upscale(data.frames[e][t], 2));
      for (int64_t t = 0; t < shown; ++t) tiles.push_back(upscale(frames[t].permute({1, 2, 0}).contiguous(), 2));
    }
    std::string png;
    if (!tiles.empty()) {
      png = out_dir + "/transfer_" + set + ".png";
      save_png(png, tile(tiles, shown, 2));
    }
    metrics[set] = {{"episodes", E},
                    {"accuracy", total > 0 ? correct / total : std::nan("")},
                    {"accuracy_moves", moves_total > 0 ? moves_correct / moves_total : std::nan("")},
                    {"confusion", conf},
                    {"transfer_png", png}};
  }
  save_json(out_dir + "/metrics.json", metrics);
  HtmlReport report("gcq inverse: " + run_dir);
  report.paragraph("Actions recovered between neighbouring frames (repeated goal-minus-current steps until none helps), "
                   "against the effective actions (a blocked move is 'stay').");
  for (const char* set : {"heldout_episodes", "unseen_mazes"}) {
    const auto& m = metrics[set];
    report.heading(set);
    report.table({{"episodes", "accuracy", "accuracy on moves"},
                  {std::to_string(m["episodes"].get<int64_t>()), fmt(100 * m["accuracy"].get<double>(), 1) + "%",
                   fmt(100 * m["accuracy_moves"].get<double>(), 1) + "%"}});
    Table c = {{"true \\ recovered"}};
    for (int64_t j = 0; j < kMazeActions; ++j) c[0].push_back(kMazeActionNames[j]);
    for (int64_t i = 0; i < kMazeActions; ++i) {
      c.push_back({kMazeActionNames[i]});
      for (int64_t j = 0; j < kMazeActions; ++j) c.back().push_back(std::to_string(m["confusion"][i][j].get<int64_t>()));
    }
    report.table(c, "confusion of actions");
    if (!m["transfer_png"].get<std::string>().empty())
      report.image(m["transfer_png"].get<std::string>(), "action transfer: given sequence (top) | transferred sequence (bottom)");
  }
  report.json(metrics, "metrics.json");
  report.write(out_dir + "/report.html");
  return metrics;
}

}  // namespace gcq
