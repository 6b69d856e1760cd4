// 3DShapes-like scenes (data.name shapes): a built-in renderer of the six
// factors of 3DShapes (floor hue 10, wall hue 10, object hue 10, scale 8, shape
// 4, orientation 15) and factor-walk episodes whose actions step the object's
// hue or scale, or the floor's or the wall's hue, one step up or down. Hues are
// periodic; the scale stops at its ends (a blocked step is a stay). A world is
// a shape at an orientation: every shape at orientations 4, 9 and 14 is unseen.
// The factor metrics read a frame's factors as the nearest of the renders that
// differ from the truth in one walked factor.
#include "gcq/data/shapes.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <map>
#include <random>

#include "gcq/core/common.h"
#include "gcq/data/draws.h"
#include "gcq/data/episodes.h"

namespace gcq {

const std::array<int64_t, kShapeFactors> kShapeFactorSizes = {10, 10, 10, 8, 4, 15};
const char* const kShapeFactorNames[kShapeFactors] = {"floor_hue", "wall_hue", "object_hue",
                                                      "scale",     "shape",    "orientation"};
const char* const kShapeActionNames[kShapeActions] = {"stay",       "object_hue+", "object_hue-", "scale+",   "scale-",
                                                      "floor_hue+", "floor_hue-",  "wall_hue+",   "wall_hue-"};

namespace {

constexpr double kPi = 3.14159265358979323846;
// Each action's factor and step (stay: none).
constexpr int kActionFactor[kShapeActions] = {-1, 2, 2, 3, 3, 0, 0, 1, 1};
constexpr int kActionStep[kShapeActions] = {0, 1, -1, 1, -1, 1, -1, 1, -1};
// The walked factors, in the metrics' order.
constexpr int kWalked[4] = {2, 3, 0, 1};

std::array<double, 3> hue_rgb(double h) {  // HSV with S = 0.85, V = 1
  const double s = 0.85, x = h * 6.0;
  const int i = static_cast<int>(std::floor(x)) % 6;
  const double f = x - std::floor(x), p = 1 - s, q = 1 - s * f, t = 1 - s * (1 - f);
  switch (i) {
    case 0:
      return {1, t, p};
    case 1:
      return {q, 1, p};
    case 2:
      return {p, 1, t};
    case 3:
      return {p, q, 1};
    case 4:
      return {t, p, 1};
    default:
      return {1, p, q};
  }
}

}  // namespace

bool shape_factors_valid(const ShapeFactors& f) {
  for (int i = 0; i < kShapeFactors; ++i)
    if (f[i] < 0 || f[i] >= kShapeFactorSizes[i]) return false;
  return true;
}

bool shape_step_open(const ShapeFactors& f, int action) {
  GCQ_CHECK(action >= 0 && action < kShapeActions, "gcq shapes",
            "action " << action << " is outside [0, " << kShapeActions << ")");
  const int k = kActionFactor[action];
  if (k < 0 || k != 3) return true;  // hues wrap
  const int64_t v = f[k] + kActionStep[action];
  return v >= 0 && v < kShapeFactorSizes[k];
}

ShapeFactors shape_step(const ShapeFactors& f, int action) {
  if (!shape_step_open(f, action)) return f;
  ShapeFactors g = f;
  const int k = kActionFactor[action];
  if (k >= 0)
    g[k] = ((g[k] + kActionStep[action]) % kShapeFactorSizes[k] + kShapeFactorSizes[k]) % kShapeFactorSizes[k];
  return g;
}

void render_shape_scene(uint8_t* dst, int64_t S, const ShapeFactors& f) {
  GCQ_CHECK(shape_factors_valid(f), "gcq shapes", "factors outside their ranges");
  const auto floor_c = hue_rgb(f[0] / 10.0), wall_c = hue_rgb(f[1] / 10.0), obj_c = hue_rgb(f[2] / 10.0);
  const double scale = 0.75 + f[3] * (0.5 / 7.0), angle = (-30.0 + f[5] * (60.0 / 14.0)) * kPi / 180.0;
  const double horizon = 0.58 * S, base = 0.80 * S, cx = 0.5 * S, size = 0.30 * S * scale;
  const double ca = std::cos(angle), sa = std::sin(angle);
  // The cube's two visible faces: their widths follow the turn (a + 45 degrees), so every
  // orientation has its own pair.
  const double turn = angle + kPi / 4, front = 0.75 * std::cos(turn), side = 0.75 * std::sin(turn);
  // 3 x 3 samples a pixel, so that sub-pixel changes of size and turn show.
  constexpr int kSub = 3;
  for (int64_t y = 0; y < S; ++y)
    for (int64_t x = 0; x < S; ++x) {
      std::array<double, 3> sum = {0, 0, 0};
      for (int sy = 0; sy < kSub; ++sy)
        for (int sx = 0; sx < kSub; ++sx) {
          const double px = x + (sx + 0.5) / kSub, py = y + (sy + 0.5) / kSub;
          std::array<double, 3> c;
          if (py < horizon) {  // the wall, lighter toward the horizon
            const double shade = 0.70 + 0.25 * py / horizon;
            c = {wall_c[0] * shade, wall_c[1] * shade, wall_c[2] * shade};
          } else {  // the floor, lighter toward the viewer
            const double shade = 0.60 + 0.35 * (py - horizon) / (S - horizon);
            c = {floor_c[0] * shade, floor_c[1] * shade, floor_c[2] * shade};
          }
          // Object coordinates: u across, v up from the base, in units of its size.
          const double u = (px - cx) / size, v = (base - py) / size;
          double shade = -1;  // < 0: not the object
          switch (f[4]) {
            case 0: {  // cube, turned: a lit front face, a darker side, a top sliver
              const double left = -(front + side) / 2, edge = left + front, right = left + front + side;
              if (v >= 0 && v <= 1 && u >= left && u <= right) shade = u < edge ? 0.95 : 0.68;
              if (v > 1 && v <= 1.1 && u >= left + (v - 1) && u <= right - (v - 1)) shade = 1.0;
              break;
            }
            case 1:  // cylinder: shaded across, an elliptic top
              if (v >= 0 && v <= 1 && std::abs(u) <= 0.45)
                shade = 0.65 + 0.35 * std::cos(u / 0.45 * kPi / 2);
              else if (v > 1 && (u * u) / (0.45 * 0.45) + ((v - 1) * (v - 1)) / (0.12 * 0.12) <= 1)
                shade = 1.0;
              break;
            case 2: {  // sphere: shaded from above left
              const double du = u, dv = v - 0.5, r2 = du * du + dv * dv;
              if (r2 <= 0.25)
                shade = 0.55 + 0.45 * std::max(0.0, 1 - 2.2 * ((du + 0.18) * (du + 0.18) + (dv - 0.18) * (dv - 0.18)));
              break;
            }
            default: {  // capsule, tilted by the orientation
              const double ru = u * ca + (v - 0.5) * sa, rv = -u * sa + (v - 0.5) * ca;
              const double cv = std::clamp(rv, -0.3, 0.3), d2 = ru * ru + (rv - cv) * (rv - cv);
              if (d2 <= 0.2 * 0.2) shade = 0.65 + 0.35 * std::cos(ru / 0.2 * kPi / 2);
            }
          }
          if (shade >= 0) c = {obj_c[0] * shade, obj_c[1] * shade, obj_c[2] * shade};
          for (int ch = 0; ch < 3; ++ch) sum[ch] += c[ch];
        }
      for (int ch = 0; ch < 3; ++ch)
        dst[(y * S + x) * 3 + ch] =
            static_cast<uint8_t>(std::lround(std::clamp(sum[ch] / (kSub * kSub), 0.0, 1.0) * 255.0));
    }
}

torch::Tensor render_shape_scene(int64_t S, const ShapeFactors& f) {
  auto out = torch::empty({S, S, 3}, torch::kUInt8);
  render_shape_scene(out.data_ptr<uint8_t>(), S, f);
  return out;
}

namespace {

bool unseen_orientation(int64_t o) { return o % 5 == 4; }  // 4, 9, 14

class ShapesData : public Dataset {
 public:
  explicit ShapesData(const DataOptions& o) : options_(o) {
    GCQ_CHECK(o.dir.empty(), "gcq shapes", "data.dir loads saved maze datasets; the shapes scenes are generated");
    for (int64_t s = 0; s < 4; ++s)
      for (int64_t r = 0; r < 15; ++r) (unseen_orientation(r) ? unseen_ : training_).push_back({s, r});
  }

  std::string name() const override { return "shapes"; }
  int64_t image() const override { return options_.image; }
  int64_t channels() const override { return 3; }
  std::vector<std::string> action_names() const override {
    return std::vector<std::string>(kShapeActionNames, kShapeActionNames + kShapeActions);
  }
  // Group 0: object hue (theta), scale (phi); group 1: floor hue (theta), wall hue (phi).
  std::vector<std::vector<std::string>> action_moves() const override {
    return {{"stay", "stay"},   {"+theta", "stay"}, {"-theta", "stay"}, {"+phi", "stay"}, {"-phi", "stay"},
            {"stay", "+theta"}, {"stay", "-theta"}, {"stay", "+phi"},   {"stay", "-phi"}};
  }
  Episodes training() const override {
    std::vector<std::array<int64_t, 2>> worlds;
    for (const auto& w : training_)
      for (int64_t k = 0; k < options_.episodes_per_world; ++k) worlds.push_back(w);
    return walks(worlds, options_.steps, 0);
  }
  Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const override {
    const auto& pool = unseen ? unseen_ : training_;
    std::vector<std::array<int64_t, 2>> worlds;
    for (int64_t e = 0; e < episodes; ++e) worlds.push_back(pool[static_cast<size_t>(e) % pool.size()]);
    return walks(worlds, steps > 0 ? steps : options_.steps, 1 + static_cast<uint64_t>(draw));
  }
  std::vector<std::string> frame_metrics() const override { return {"factors_accuracy", "object_accuracy"}; }
  std::map<std::string, torch::Tensor> score(const torch::Tensor& frames, const torch::Tensor& truth,
                                             const torch::Tensor& state) const override {
    const int64_t S = options_.image;
    GCQ_CHECK(frames.dim() == 5 && frames.sizes() == truth.sizes() && frames.size(2) == S && state.dim() == 3 &&
                  state.size(2) == kShapeFactors && state.size(0) == frames.size(0) && state.size(1) == frames.size(1),
              "gcq::shapes score",
              "expected frames and truth (n, T, " << S << ", " << S << ", 3) and state (n, T, 6), got "
                                                  << shape_str(frames.sizes()) << " and " << shape_str(state.sizes()));
    const int64_t n = frames.size(0) * frames.size(1);
    auto f = (frames.scalar_type() == torch::kUInt8 ? frames.to(torch::kFloat32).div(255.0)
                                                    : frames.to(torch::kFloat32).clamp(0, 1))
                 .reshape({n, -1})
                 .contiguous();
    auto st = state.reshape({n, kShapeFactors}).to(torch::kInt64).contiguous();
    auto all = torch::zeros({n}, torch::kFloat64), object = torch::zeros({n}, torch::kFloat64);
    std::vector<uint8_t> buf(static_cast<size_t>(S * S * 3));
    const float* fp = f.data_ptr<float>();
    const int64_t* sp = st.data_ptr<int64_t>();
    for (int64_t i = 0; i < n; ++i) {
      ShapeFactors truth_f;
      for (int k = 0; k < kShapeFactors; ++k) truth_f[k] = sp[i * kShapeFactors + k];
      auto distance = [&](const ShapeFactors& g) {
        render_shape_scene(buf.data(), S, g);
        double d = 0;
        for (int64_t p = 0; p < S * S * 3; ++p) {
          const double e = fp[i * S * S * 3 + p] - buf[static_cast<size_t>(p)] / 255.0;
          d += e * e;
        }
        return d;
      };
      const double own = distance(truth_f);
      bool right[4];
      for (int j = 0; j < 4; ++j) {
        const int k = kWalked[j];
        right[j] = true;
        for (int64_t v = 0; v < kShapeFactorSizes[k] && right[j]; ++v) {
          if (v == truth_f[k]) continue;
          ShapeFactors g = truth_f;
          g[k] = v;
          right[j] = own <= distance(g) + 1e-9;
        }
      }
      all[i] = right[0] && right[1] && right[2] && right[3] ? 1.0 : 0.0;
      object[i] = right[0] && right[1] ? 1.0 : 0.0;
    }
    return {{"factors_accuracy", all.view({frames.size(0), frames.size(1)})},
            {"object_accuracy", object.view({frames.size(0), frames.size(1)})}};
  }
  // An episode folder: the training episodes, then episodes_per_world of each unseen world;
  // world ids put the 12 unseen worlds last (data.heldout_worlds 12 reproduces the split).
  std::string save(const std::string& dir) const override {
    const auto train = training();
    const auto unseen =
        heldout(true, options_.steps, options_.episodes_per_world * static_cast<int64_t>(unseen_.size()), 0);
    auto ids = [&](const Episodes& e, bool is_unseen) {
      const auto& pool = is_unseen ? unseen_ : training_;
      auto out = torch::empty({e.episodes()}, torch::kInt64);
      for (int64_t i = 0; i < e.episodes(); ++i) {
        const std::array<int64_t, 2> w = {e.state[i][0][4].item<int64_t>(), e.state[i][0][5].item<int64_t>()};
        const auto at = std::find(pool.begin(), pool.end(), w) - pool.begin();
        out[i] = (is_unseen ? static_cast<int64_t>(training_.size()) : 0) + at;
      }
      return out;
    };
    return save_dataset_folder(*this, dir, train, ids(train, false), unseen, ids(unseen, true),
                               std::vector<std::string>(kShapeFactorNames, kShapeFactorNames + kShapeFactors));
  }
  std::string frame_metrics_help() const override {
    return "factors_accuracy: each walked factor (object hue, scale, floor "
           "hue, wall hue) is read right: the frame is "
           "no farther (mean squared difference) from the render of the true "
           "factors than from any render that "
           "changes that factor alone. object_accuracy: the object's hue and "
           "scale read right.";
  }

 private:
  // One factor walk per entry of `worlds` ({shape, orientation}), from `stream`'s seeds.
  Episodes walks(const std::vector<std::array<int64_t, 2>>& worlds, int64_t L, uint64_t stream) const {
    const int64_t E = static_cast<int64_t>(worlds.size()), S = options_.image;
    Episodes out;
    out.frames = torch::empty({E, L, S, S, 3}, torch::kUInt8);
    out.actions = torch::empty({E, L - 1}, torch::kInt64);
    out.intended = torch::empty({E, L - 1}, torch::kInt64);
    out.state = torch::empty({E, L, kShapeFactors}, torch::kInt64);
    auto* frames = out.frames.data_ptr<uint8_t>();
    auto* act = out.actions.data_ptr<int64_t>();
    auto* want = out.intended.data_ptr<int64_t>();
    auto* st = out.state.data_ptr<int64_t>();
    std::map<int64_t, int64_t> seen;
    for (int64_t e = 0; e < E; ++e) {
      const auto [shape, orient] = worlds[static_cast<size_t>(e)];
      const int64_t world = shape * 15 + orient;
      std::mt19937_64 rng(shape_episode_seed(static_cast<uint64_t>(options_.seed), stream, world, seen[world]++));
      ShapeFactors f = {0, 0, 0, 0, shape, orient};
      for (int k : kWalked) f[k] = static_cast<int64_t>(draw_below(rng, static_cast<uint64_t>(kShapeFactorSizes[k])));
      int previous = 0;
      for (int64_t t = 0; t < L; ++t) {
        render_shape_scene(frames + (e * L + t) * S * S * 3, S, f);
        std::copy(f.begin(), f.end(), st + (e * L + t) * kShapeFactors);
        if (t + 1 == L) break;
        const int a = draw_walk_action(rng, options_.stay_prob, options_.momentum, previous, kShapeActions,
                                       [&](int b) { return shape_step_open(f, b); });
        const int eff = shape_step_open(f, a) ? a : 0;
        want[e * (L - 1) + t] = a;
        act[e * (L - 1) + t] = eff;
        f = shape_step(f, eff);
        previous = eff;
      }
    }
    return out;
  }

  DataOptions options_;
  std::vector<std::array<int64_t, 2>> training_, unseen_;
};

}  // namespace

uint64_t shape_episode_seed(uint64_t dataset_seed, uint64_t stream, int64_t world, int64_t episode) {
  uint64_t x = dataset_seed * 0xD1B54A32D192ED03ull ^ (stream + 7) * 0xBF58476D1CE4E5B9ull;
  x ^= static_cast<uint64_t>(world) * 0x94D049BB133111EBull + static_cast<uint64_t>(episode);
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

std::unique_ptr<Dataset> make_shapes_data(const RunConfig& config) { return std::make_unique<ShapesData>(config.data); }

}  // namespace gcq
