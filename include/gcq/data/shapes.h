// 3DShapes-like scenes: a built-in renderer of the six factors of 3DShapes
// (floor hue, wall hue, object hue, scale, shape, orientation) and factor-walk
// episodes whose actions step one factor up or down (data.name shapes). Hues
// are periodic, the scale is not. A world is one shape at one orientation;
// orientations 4, 9 and 14 are unseen.
#pragma once
#include <torch/torch.h>

#include <array>
#include <cstdint>
#include <memory>

#include "gcq/data/dataset.h"

namespace gcq {

constexpr int kShapeFactors = 6;
// Factor values per factor, in 3DShapes' order: floor hue, wall hue, object
// hue, scale, shape (cube, cylinder, sphere, capsule), orientation.
extern const std::array<int64_t, kShapeFactors> kShapeFactorSizes;
extern const char* const kShapeFactorNames[kShapeFactors];
using ShapeFactors = std::array<int64_t, kShapeFactors>;

// Actions: 0 stay, 1/2 object hue up/down, 3/4 scale up/down (blocked at its
// ends), 5/6 floor hue up/down, 7/8 wall hue up/down. The action map: object
// hue on theta and scale on phi of one action group, floor hue on theta and
// wall hue on phi of another.
constexpr int kShapeActions = 9;
extern const char* const kShapeActionNames[kShapeActions];

bool shape_factors_valid(const ShapeFactors& f);
bool shape_step_open(const ShapeFactors& f, int action);     // false: a scale step past its end
ShapeFactors shape_step(const ShapeFactors& f, int action);  // `f` itself when blocked

// The scene of `f` at S x S pixels: uint8 (S, S, 3), or written to dst (S * S * 3 bytes).
torch::Tensor render_shape_scene(int64_t S, const ShapeFactors& f);
void render_shape_scene(uint8_t* dst, int64_t S, const ShapeFactors& f);

uint64_t shape_episode_seed(uint64_t dataset_seed, uint64_t stream, int64_t world, int64_t episode);

std::unique_ptr<Dataset> make_shapes_data(const RunConfig& config);

}  // namespace gcq
