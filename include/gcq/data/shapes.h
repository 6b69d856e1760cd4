// 3DShapes scenes: a built-in renderer of the six factors of 3DShapes (floor hue, wall hue,
// object hue, scale, shape, orientation), or the real 3dshapes.h5 (data.file), walked as a
// factor-walk dataset (data/factor_walk.h) whose actions step one factor up or down
// (data.name shapes). Hues are periodic, the scale is not. A world is one shape at one
// orientation; orientations 4, 9 and 14 are unseen (with fewer than five orientations, the
// last one).
#pragma once
#include <torch/torch.h>

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "gcq/data/dataset.h"
#include "gcq/data/factor_walk.h"

namespace gcq {

constexpr int kShapeFactors = 6;
// The renderer's factor values per factor, 3DShapes' own, in its order: floor hue, wall
// hue, object hue, scale, shape (cube, cylinder, sphere, capsule), orientation.
extern const std::array<int64_t, kShapeFactors> kShapeFactorSizes;
extern const char* const kShapeFactorNames[kShapeFactors];
using ShapeFactors = std::array<int64_t, kShapeFactors>;

// Actions: 0 stay, 1/2 object hue up/down, 3/4 scale up/down (blocked at its
// ends), 5/6 floor hue up/down, 7/8 wall hue up/down. The action map: object
// hue on theta and scale on phi of one action group, floor hue on theta and
// wall hue on phi of another.
constexpr int kShapeActions = 9;
extern const char* const kShapeActionNames[kShapeActions];

// The renderer's factors and steps (data/factor_walk.h's rules for its sizes).
bool shape_factors_valid(const ShapeFactors& f);
bool shape_step_open(const ShapeFactors& f, int action);     // false: a scale step past its end
ShapeFactors shape_step(const ShapeFactors& f, int action);  // `f` itself when blocked

// The scene of `f` at S x S pixels: uint8 (S, S, 3), or written to dst (S * S * 3 bytes).
torch::Tensor render_shape_scene(int64_t S, const ShapeFactors& f);
void render_shape_scene(uint8_t* dst, int64_t S, const ShapeFactors& f);

// The real 3DShapes file: 'images' uint8 (N, H, H, 3) and 'labels' float64 (N, 6), read
// through HDF5. The factor sizes are the distinct values of each label column; N must be
// their product and row i must hold the values of index i in the C order of the factors
// (the real file: 480000 images of the published sizes). `images` reads image by image and
// resizes to S.
struct ShapesFile {
  std::vector<int64_t> sizes;
  std::shared_ptr<const FactorImages> images;
};
ShapesFile open_shapes_file(const std::string& path, int64_t S);

std::unique_ptr<Dataset> make_shapes_data(const RunConfig& config);

}  // namespace gcq
