// 3DShapes scenes (data.name shapes): a built-in renderer of the six factors of 3DShapes
// (floor hue 10, wall hue 10, object hue 10, scale 8, shape 4, orientation 15), or the real
// 3dshapes.h5 (data.file; shapes_file.cpp), and the factor walks over them (factor_walk.h):
// actions step the object's hue or scale, or the floor's or the wall's hue, one step up or
// down. Hues are periodic; the scale stops at its ends (a blocked step is a stay). A world
// is a shape at an orientation: every shape at orientations 4, 9 and 14 is unseen (with
// fewer than five orientations, at the last one). The factor metrics read a frame's factors
// as the nearest of the images that differ from the truth in one walked factor.
#include "gcq/data/shapes.h"

#include <algorithm>
#include <array>
#include <cmath>

#include "gcq/core/common.h"

namespace gcq {

const std::array<int64_t, kShapeFactors> kShapeFactorSizes = {10, 10, 10, 8, 4, 15};
const char* const kShapeFactorNames[kShapeFactors] = {"floor_hue", "wall_hue", "object_hue",
                                                      "scale",     "shape",    "orientation"};
const char* const kShapeActionNames[kShapeActions] = {"stay",       "object_hue+", "object_hue-", "scale+",   "scale-",
                                                      "floor_hue+", "floor_hue-",  "wall_hue+",   "wall_hue-"};

namespace {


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

// The walk over factors of `sizes`: group 0 the object's hue (theta) and scale (phi),
// group 1 the floor's (theta) and the wall's hue (phi); hues wrap.
FactorWalkSpec shapes_spec(const std::vector<int64_t>& sizes) {
  FactorWalkSpec spec;
  spec.name = "shapes";
  spec.factors.assign(kShapeFactorNames, kShapeFactorNames + kShapeFactors);
  spec.sizes = sizes;
  spec.periodic = {true, true, true, false, false, false};
  spec.groups = {{2, 3}, {0, 1}};
  spec.world = {4, 5};
  spec.unseen = [](const std::vector<int64_t>& w, const std::vector<int64_t>& all) {
    const int64_t orientations = all[5];
    return orientations >= 5 ? w[1] % 5 == 4 : w[1] == orientations - 1;
  };
  spec.group_metric = "object_accuracy";
  spec.metrics_help =
      "factors_accuracy: each walked factor (object hue, scale, floor hue, wall hue) is read right: the frame is "
      "no farther (mean squared difference) from the image of the true factors than from any image that changes "
      "that factor alone. object_accuracy: the object's hue and scale read right.";
  return spec;
}

const FactorWalkSpec& renderer_spec() {
  static const FactorWalkSpec spec = shapes_spec({kShapeFactorSizes.begin(), kShapeFactorSizes.end()});
  return spec;
}

}  // namespace

bool shape_factors_valid(const ShapeFactors& f) {
  for (int i = 0; i < kShapeFactors; ++i)
    if (f[i] < 0 || f[i] >= kShapeFactorSizes[i]) return false;
  return true;
}

bool shape_step_open(const ShapeFactors& f, int action) { return renderer_spec().step_open(f.data(), action); }

ShapeFactors shape_step(const ShapeFactors& f, int action) {
  ShapeFactors g = f;
  renderer_spec().step(g.data(), action);
  return g;
}

void render_shape_scene(uint8_t* dst, int64_t S, const ShapeFactors& f) {
  GCQ_CHECK(shape_factors_valid(f), "gcq shapes", "factors outside their ranges");
  const auto floor_c = hue_rgb(f[0] / 10.0), wall_c = hue_rgb(f[1] / 10.0), obj_c = hue_rgb(f[2] / 10.0);
  const double scale = 0.75 + f[3] * (0.5 / 7.0), angle = (-30.0 + f[5] * (60.0 / 14.0)) * M_PI / 180.0;
  const double horizon = 0.58 * S, base = 0.80 * S, cx = 0.5 * S, size = 0.30 * S * scale;
  const double ca = std::cos(angle), sa = std::sin(angle);
  // The cube's two visible faces: their widths follow the turn (a + 45 degrees), so every
  // orientation has its own pair.
  const double turn = angle + M_PI / 4, front = 0.75 * std::cos(turn), side = 0.75 * std::sin(turn);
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
                shade = 0.65 + 0.35 * std::cos(u / 0.45 * M_PI / 2);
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
              if (d2 <= 0.2 * 0.2) shade = 0.65 + 0.35 * std::cos(ru / 0.2 * M_PI / 2);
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

// The renderer as an image source.
class RenderedShapes : public FactorImages {
 public:
  explicit RenderedShapes(int64_t S) : S_(S) {}
  void image(const int64_t* f, uint8_t* dst) const override {
    ShapeFactors g;
    std::copy(f, f + kShapeFactors, g.begin());
    render_shape_scene(dst, S_, g);
  }

 private:
  int64_t S_;
};

}  // namespace

std::unique_ptr<Dataset> make_shapes_data(const RunConfig& config) {
  const auto& o = config.data;
  GCQ_CHECK(o.dir.empty(), "gcq shapes",
            "data.dir loads saved maze datasets; the shapes scenes are rendered or read from data.file");
  GCQ_CHECK(o.factors.empty(), "gcq shapes",
            "data.factors gives an MPI3D layout; the 3DShapes file's layout is read from its labels");
  if (o.file.empty()) return make_factor_walk_data(renderer_spec(), std::make_shared<RenderedShapes>(o.image), o);
  auto file = open_shapes_file(o.file, o.image);
  return make_factor_walk_data(shapes_spec(file.sizes), file.images, o);
}

}  // namespace gcq
