// The maze's frame metrics: where a colour is drawn (locate, count tiles), the strict agent
// and goal figures and the wall-pixel error. Raw loops over uint8/float buffers read in place:
// a frame is a few thousand bytes, far below what a torch op is worth.
#include "gcq/data/maze.h"

#include <array>
#include <cmath>
#include <limits>

#include "gcq/core/common.h"
#include "gcq/data/draws.h"

namespace gcq {

namespace {

// Frames (..., H, W, 3) as a contiguous uint8 or float32 tensor; the metrics read the
// pixels in place (channel() scales and clamps), so a batch is never copied to float.
torch::Tensor frames_checked(const char* op, const char* name, const torch::Tensor& frames, const MazeGeometry& g) {
  GCQ_CHECK(frames.dim() >= 3 && frames.size(-1) == 3 && frames.size(-2) == g.image && frames.size(-3) == g.image, op,
            name << ": expected frames (..., " << g.image << ", " << g.image << ", 3), got "
                 << shape_str(frames.sizes()));
  auto t = frames.detach().to(torch::kCPU);
  if (t.scalar_type() == torch::kUInt8) return t.contiguous();
  GCQ_CHECK(t.is_floating_point(), op, name << ": expected uint8 or float frames, got " << dtype_str(t.scalar_type()));
  return t.to(torch::kFloat32).contiguous();
}

inline float channel(uint8_t v) { return static_cast<float>(v) * (1.0f / 255.0f); }
inline float channel(float v) { return v >= 0.0f ? (v <= 1.0f ? v : 1.0f) : 0.0f; }  // NaN -> 0

// Calls f(pointer to the first pixel) with the tensor's element type.
template <class F>
auto with_pixels(const torch::Tensor& t, F&& f) {
  if (t.scalar_type() == torch::kUInt8) return f(t.data_ptr<uint8_t>());
  return f(t.data_ptr<float>());
}

template <class T>
Location locate_raw(const T* frame, Rgb colour, const MazeGeometry& g) {
  const float target[3] = {channel(colour.r), channel(colour.g), channel(colour.b)};
  Location best;
  double best_mean = std::numeric_limits<double>::infinity(), best_min = 0;
  for (int64_t r = 0; r < g.cells; ++r)
    for (int64_t c = 0; c < g.cells; ++c) {
      const int64_t y0 = g.tile_origin(2 * r + 1), x0 = g.tile_origin(2 * c + 1);
      double sum = 0, mn = std::numeric_limits<double>::infinity();
      for (int64_t y = y0; y < y0 + g.pixels; ++y) {
        const T* px = frame + (y * g.image + x0) * 3;
        for (int64_t x = 0; x < g.pixels; ++x, px += 3) {
          const float d0 = channel(px[0]) - target[0], d1 = channel(px[1]) - target[1], d2 = channel(px[2]) - target[2];
          const double d = std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
          sum += d;
          mn = std::min(mn, d);
        }
      }
      const double mean = sum / static_cast<double>(g.pixels * g.pixels);
      if (mean < best_mean) best_mean = mean, best_min = mn, best.cell = {r, c};
    }
  best.distance = best_mean;
  best.found = best_min <= kMazeCloseDistance;
  return best;
}

template <class T>
TileCount count_raw(const T* frame, Rgb colour, const MazeGeometry& g) {
  const float target[3] = {channel(colour.r), channel(colour.g), channel(colour.b)};
  TileCount out;
  int64_t tr = -1, tc = -1;
  for (int64_t r = 0; r < g.tiles; ++r)
    for (int64_t c = 0; c < g.tiles; ++c) {
      const int64_t y0 = g.tile_origin(r), x0 = g.tile_origin(c);
      double sum = 0;
      for (int64_t y = y0; y < y0 + g.pixels; ++y) {
        const T* px = frame + (y * g.image + x0) * 3;
        for (int64_t x = 0; x < g.pixels; ++x, px += 3) {
          const float d0 = channel(px[0]) - target[0], d1 = channel(px[1]) - target[1], d2 = channel(px[2]) - target[2];
          sum += std::sqrt(d0 * d0 + d1 * d1 + d2 * d2);
        }
      }
      if (sum <= kMazeCloseDistance * static_cast<double>(g.pixels * g.pixels)) ++out.count, tr = r, tc = c;
    }
  if (out.count == 1 && tr % 2 == 1 && tc % 2 == 1) out.cell = {tr / 2, tc / 2};
  return out;
}

// Index of the nearest palette colour: 0 floor, 1 wall, 2 agent, 3 goal.
template <class T>
int nearest_palette(const T* px) {
  static const float palette[4][3] = {{channel(kMazeFloor.r), channel(kMazeFloor.g), channel(kMazeFloor.b)},
                                      {channel(kMazeWall.r), channel(kMazeWall.g), channel(kMazeWall.b)},
                                      {channel(kMazeAgent.r), channel(kMazeAgent.g), channel(kMazeAgent.b)},
                                      {channel(kMazeGoal.r), channel(kMazeGoal.g), channel(kMazeGoal.b)}};
  const float p0 = channel(px[0]), p1 = channel(px[1]), p2 = channel(px[2]);
  int best = 0;
  float best_d = std::numeric_limits<float>::infinity();
  for (int i = 0; i < 4; ++i) {
    const float d0 = p0 - palette[i][0], d1 = p1 - palette[i][1], d2 = p2 - palette[i][2];
    const float d = d0 * d0 + d1 * d1 + d2 * d2;
    if (d < best_d) best_d = d, best = i;
  }
  return best;
}

}  // namespace

// ---------------------------------------------------------------------------- metrics

Location locate_colour(const torch::Tensor& frame, Rgb colour, const MazeGeometry& geometry) {
  const char* op = "gcq::locate_colour";
  GCQ_CHECK(frame.dim() == 3, op, "expected one frame (H, W, 3), got " << shape_str(frame.sizes()));
  const auto f = frames_checked(op, "frame", frame, geometry);
  return with_pixels(f, [&](const auto* p) { return locate_raw(p, colour, geometry); });
}

torch::Tensor locate_cells(const torch::Tensor& frames, Rgb colour, const MazeGeometry& geometry) {
  const auto f = frames_checked("gcq::locate_cells", "frames", frames, geometry);
  const int64_t frame_size = geometry.image * geometry.image * 3, n = f.numel() / frame_size;
  std::vector<int64_t> shape(frames.sizes().begin(), frames.sizes().end() - 3);
  shape.push_back(2);
  auto out = torch::empty(shape, torch::kInt64);
  int64_t* o = out.data_ptr<int64_t>();
  with_pixels(f, [&](const auto* base) {
    for (int64_t i = 0; i < n; ++i) {
      const Location loc = locate_raw(base + i * frame_size, colour, geometry);
      o[2 * i] = loc.cell.row, o[2 * i + 1] = loc.cell.col;
    }
  });
  return out;
}

TileCount count_colour_tiles(const torch::Tensor& frame, Rgb colour, const MazeGeometry& geometry) {
  const char* op = "gcq::count_colour_tiles";
  GCQ_CHECK(frame.dim() == 3, op, "expected one frame (H, W, 3), got " << shape_str(frame.sizes()));
  const auto f = frames_checked(op, "frame", frame, geometry);
  return with_pixels(f, [&](const auto* p) { return count_raw(p, colour, geometry); });
}

torch::Tensor strict_object_hits(const torch::Tensor& frames, Rgb colour, const torch::Tensor& cells,
                                 const torch::Tensor& visible, const MazeGeometry& geometry) {
  const char* op = "gcq::strict_object_hits";
  const auto f = frames_checked(op, "frames", frames, geometry);
  std::vector<int64_t> lead(frames.sizes().begin(), frames.sizes().end() - 3), with2 = lead;
  with2.push_back(2);
  GCQ_CHECK(cells.sizes() == torch::IntArrayRef(with2), op,
            "cells must be " << shape_str(with2) << " for frames " << shape_str(frames.sizes()) << ", got "
                             << shape_str(cells.sizes()));
  GCQ_CHECK(!visible.defined() || visible.sizes() == torch::IntArrayRef(lead), op,
            "visible must be " << shape_str(lead) << ", got " << shape_str(visible.sizes()));
  const auto c = cells.to(torch::kInt64).contiguous();
  const auto v = visible.defined() ? visible.to(torch::kBool).contiguous() : torch::ones(lead, torch::kBool);
  auto out = torch::zeros(lead, torch::kBool);
  const int64_t frame_size = geometry.image * geometry.image * 3, n = out.numel();
  const int64_t* cp = c.data_ptr<int64_t>();
  const bool* vp = v.data_ptr<bool>();
  bool* o = out.data_ptr<bool>();
  with_pixels(f, [&](const auto* base) {
    for (int64_t i = 0; i < n; ++i) {
      const TileCount t = count_raw(base + i * frame_size, colour, geometry);
      o[i] = vp[i] ? (t.count == 1 && t.cell == Cell{cp[2 * i], cp[2 * i + 1]}) : t.count == 0;
    }
  });
  return out;
}

const MazeObject kMazeObjects[2] = {{"agent", kMazeAgent}, {"goal", kMazeGoal}};

std::map<std::string, torch::Tensor> maze_object_hits(const torch::Tensor& frames, const torch::Tensor& positions,
                                                      const torch::Tensor& goals, const MazeGeometry& geometry) {
  const char* op = "gcq::maze_object_hits";
  GCQ_CHECK(frames.dim() == 5, op, "frames must be (E, T, H, W, 3), got " << shape_str(frames.sizes()));
  const int64_t E = frames.size(0), T = frames.size(1);
  GCQ_CHECK(positions.sizes() == torch::IntArrayRef({E, T, 2}) && goals.sizes() == torch::IntArrayRef({E, 2}), op,
            "positions must be (E, T, 2) = (" << E << ", " << T << ", 2) and goals (E, 2), got "
                                               << shape_str(positions.sizes()) << " and " << shape_str(goals.sizes()));
  const auto pos = positions.to(torch::kInt64), goal = goals.to(torch::kInt64).unsqueeze(1).expand({E, T, 2});
  const auto goal_visible = (pos != goal).any(-1);  // the agent is drawn over the goal
  std::map<std::string, torch::Tensor> out;
  out["agent"] = strict_object_hits(frames, kMazeAgent, pos, torch::Tensor(), geometry);
  out["goal"] = strict_object_hits(frames, kMazeGoal, goal.contiguous(), goal_visible, geometry);
  out["agent_lenient"] = (locate_cells(frames, kMazeAgent, geometry) == pos).all(-1);
  return out;
}

double agent_accuracy(const torch::Tensor& frames, const torch::Tensor& positions, const MazeGeometry& geometry) {
  const char* op = "gcq::agent_accuracy";
  std::vector<int64_t> expected(frames.sizes().begin(), frames.sizes().end() - std::min<int64_t>(3, frames.dim()));
  expected.push_back(2);
  GCQ_CHECK(positions.sizes() == torch::IntArrayRef(expected), op,
            "positions must be " << shape_str(expected) << " for frames " << shape_str(frames.sizes()) << ", got "
                                 << shape_str(positions.sizes()));
  const auto found = locate_cells(frames, kMazeAgent, geometry);
  const int64_t n = found.numel() / 2;
  GCQ_CHECK(n > 0, op, "no frames");
  const auto hit = (found == positions.to(torch::kInt64)).all(-1);
  return hit.sum().item<double>() / static_cast<double>(n);
}

namespace {

// Per frame of decoded and truth (..., H, W, 3): the wall and floor pixels drawn as the other
// class, and the wall and floor pixels counted.
std::vector<std::array<int64_t, 2>> wall_pixel_counts(const char* op, const torch::Tensor& decoded, const torch::Tensor& truth,
                                                      const MazeGeometry& geometry) {
  GCQ_CHECK(decoded.sizes() == truth.sizes(), op,
            "decoded " << shape_str(decoded.sizes()) << " and truth " << shape_str(truth.sizes()) << " differ in shape");
  const auto d = frames_checked(op, "decoded", decoded, geometry);
  const auto t = frames_checked(op, "truth", truth, geometry);
  const MazeGeometry& g = geometry;
  const int64_t frame_size = g.image * g.image * 3, n = d.numel() / frame_size;
  const int64_t lo = g.offset, hi = g.offset + g.tiles * g.pixels;
  std::vector<std::array<int64_t, 2>> counts(static_cast<size_t>(n), {0, 0});
  with_pixels(d, [&](const auto* dp) {
    with_pixels(t, [&](const auto* tp) {
      for (int64_t i = 0; i < n; ++i) {
        auto& [wrong, counted] = counts[static_cast<size_t>(i)];
        for (int64_t y = lo; y < hi; ++y)
          for (int64_t x = lo; x < hi; ++x) {
            const int64_t at = i * frame_size + (y * g.image + x) * 3;
            const int truth_class = nearest_palette(tp + at);
            if (truth_class > 1) continue;  // agent or goal
            ++counted;
            wrong += (nearest_palette(dp + at) == 1) != (truth_class == 1);
          }
      }
    });
  });
  return counts;
}

}  // namespace

double wall_pixel_error(const torch::Tensor& decoded, const torch::Tensor& truth, const MazeGeometry& geometry) {
  int64_t wrong = 0, counted = 0;
  for (const auto& [w, c] : wall_pixel_counts("gcq::wall_pixel_error", decoded, truth, geometry)) wrong += w, counted += c;
  return counted ? static_cast<double>(wrong) / static_cast<double>(counted) : 0.0;
}

torch::Tensor wall_pixel_errors(const torch::Tensor& decoded, const torch::Tensor& truth, const MazeGeometry& geometry) {
  const auto counts = wall_pixel_counts("gcq::wall_pixel_errors", decoded, truth, geometry);
  auto out = torch::empty({static_cast<int64_t>(counts.size())}, torch::kFloat64);
  auto* o = out.data_ptr<double>();
  for (size_t i = 0; i < counts.size(); ++i)
    o[i] = counts[i][1] ? static_cast<double>(counts[i][0]) / static_cast<double>(counts[i][1]) : 0.0;
  return out.view(decoded.sizes().slice(0, decoded.dim() - 3));
}

}  // namespace gcq
