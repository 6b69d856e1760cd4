// How exact the cognitive map is: whether the moving modules' codes, read from single
// frames, move with the actions exactly as the codebook's shifts say, and whether they agree
// with the trajectory codes of the clip's one-step match (method §4, §6). Planning and
// inverse modeling read single frames, predictions use trajectory codes: both must agree.
// Left out: the static modules (they never move, so "moving exactly" says nothing of them).
#pragma once
#include <torch/torch.h>

#include <vector>

#include "gcq/cann/codebook.h"
#include "gcq/core/config.h"

namespace gcq {

// Counts per module (the modules passed in, in order).
struct MapEquivariance {
  std::vector<int64_t> move_exact, moves;  // steps where the module moves: reading change == codebook shift
  // ... and whose reading moved exactly along the axes the move changes, whatever it did on
  // the other: a factor of one dimension (a heading) leaves one axis of its torus free.
  std::vector<int64_t> axis_exact;
  std::vector<int64_t> stay_exact, stays;  // steps where it stays: reading unchanged
  std::vector<int64_t> clip_agree, frames;  // frames whose reading equals the clip's trajectory code
  static double ratio(int64_t a, int64_t b) { return b > 0 ? static_cast<double>(a) / static_cast<double>(b) : 0.0; }
  static int64_t total(const std::vector<int64_t>& v);
  double moves_exact() const { return ratio(total(move_exact), total(moves)); }
  double stays_exact() const { return ratio(total(stay_exact), total(stays)); }
  double agree() const { return ratio(total(clip_agree), total(frames)); }
  // {"moves_exact", "stays_exact", "steps_exact", "clip_agreement", "per_module": [...], counts}
  Json to_json() const;
  void add(const MapEquivariance& other);  // sums the counts (same modules)
};

// frame_codes (B, T, M): each frame's code index matched on its own; clip_codes (B, T, M):
// the trajectory codes e_{k + D_t} of the clip's match (undefined: not measured); shifts
// (B, T, M, 2): the cumulative action shifts of the clip (ActionMap::cumulative_shifts).
// `modules` lists the modules to measure (the moving ones).
MapEquivariance map_equivariance(const Codebook& codebook, const torch::Tensor& frame_codes,
                                 const torch::Tensor& clip_codes, const torch::Tensor& shifts,
                                 const std::vector<int64_t>& modules);

}  // namespace gcq
