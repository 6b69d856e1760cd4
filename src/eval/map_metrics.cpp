// Equivariance of the cognitive map: plain loops over frames and modules (the counts are
// the reference; nothing here is a hot path).
#include "gcq/eval/map_metrics.h"

#include "gcq/core/common.h"

namespace gcq {

int64_t MapEquivariance::total(const std::vector<int64_t>& v) {
  int64_t s = 0;
  for (auto x : v) s += x;
  return s;
}

void MapEquivariance::add(const MapEquivariance& o) {
  auto sum = [](std::vector<int64_t>& a, const std::vector<int64_t>& b) {
    if (a.empty()) a.assign(b.size(), 0);
    GCQ_CHECK(a.size() == b.size(), "gcq::MapEquivariance::add", "module counts differ: " << a.size() << " and " << b.size());
    for (size_t i = 0; i < b.size(); ++i) a[i] += b[i];
  };
  sum(move_exact, o.move_exact), sum(axis_exact, o.axis_exact), sum(moves, o.moves), sum(stay_exact, o.stay_exact), sum(stays, o.stays);
  sum(clip_agree, o.clip_agree), sum(frames, o.frames);
}

Json MapEquivariance::to_json() const {
  Json per = Json::array();
  for (size_t m = 0; m < moves.size(); ++m)
    per.push_back({{"moves_exact", ratio(move_exact[m], moves[m])},
                   {"moved_axes_exact", ratio(axis_exact[m], moves[m])},
                   {"stays_exact", ratio(stay_exact[m], stays[m])},
                   {"clip_agreement", ratio(clip_agree[m], frames[m])}});
  return {{"moves_exact", moves_exact()},
          {"moved_axes_exact", ratio(total(axis_exact), total(moves))},
          {"stays_exact", stays_exact()},
          {"steps_exact", ratio(total(move_exact) + total(stay_exact), total(moves) + total(stays))},
          {"clip_agreement", agree()},
          {"moves", total(moves)},
          {"stays", total(stays)},
          {"frames", total(frames)},
          {"per_module", per}};
}

MapEquivariance map_equivariance(const Codebook& cb, const torch::Tensor& frame_codes, const torch::Tensor& clip_codes,
                                 const torch::Tensor& shifts, const std::vector<int64_t>& modules) {
  const char* op = "gcq::map_equivariance";
  GCQ_CHECK(frame_codes.dim() == 3, op, "frame codes must be (B, T, M), got " << shape_str(frame_codes.sizes()));
  const int64_t B = frame_codes.size(0), T = frame_codes.size(1), M = frame_codes.size(2);
  GCQ_CHECK(shifts.sizes() == torch::IntArrayRef({B, T, M, 2}), op,
            "shifts must be (B, T, M, 2) = (" << B << ", " << T << ", " << M << ", 2), got " << shape_str(shifts.sizes()));
  GCQ_CHECK(!clip_codes.defined() || clip_codes.sizes() == frame_codes.sizes(), op,
            "clip codes must be " << shape_str(frame_codes.sizes()) << ", got " << shape_str(clip_codes.sizes()));
  const auto f = frame_codes.to(torch::kInt64).contiguous();
  const auto sh = shifts.to(torch::kInt64).contiguous();
  const auto c = clip_codes.defined() ? clip_codes.to(torch::kInt64).contiguous() : torch::Tensor();
  const auto fa = f.accessor<int64_t, 3>();
  const auto sa = sh.accessor<int64_t, 4>();
  MapEquivariance r;
  const size_t n = modules.size();
  r.move_exact.assign(n, 0), r.axis_exact.assign(n, 0), r.moves.assign(n, 0), r.stay_exact.assign(n, 0), r.stays.assign(n, 0);
  r.clip_agree.assign(n, 0), r.frames.assign(n, 0);
  for (size_t i = 0; i < n; ++i) {
    const int64_t m = modules[i];
    GCQ_CHECK(m >= 0 && m < M, op, "module " << m << " is outside [0, " << M << ")");
    for (int64_t b = 0; b < B; ++b) {
      for (int64_t t = 0; t + 1 < T; ++t) {
        const int64_t dt = sa[b][t + 1][m][0] - sa[b][t][m][0], dp = sa[b][t + 1][m][1] - sa[b][t][m][1];
        const int64_t k0 = fa[b][t][m], k1 = fa[b][t + 1][m];
        const bool exact = cb.shifted(k0, dt, dp) == k1;  // the reading moved exactly as the action
        if (cb.shifted(0, dt, dp) == 0) {  // a stay (or a whole turn of the torus)
          ++r.stays[i];
          r.stay_exact[i] += exact;
        } else {
          ++r.moves[i];
          r.move_exact[i] += exact;
          // Along the moved axes only: the other coordinate of k1 taken from the expected code.
          const int64_t want = cb.shifted(k0, dt, dp), S = cb.side();
          const bool moves_theta = cb.shifted(0, dt, 0) != 0, moves_phi = cb.shifted(0, 0, dp) != 0;
          r.axis_exact[i] += (!moves_theta || want / S == k1 / S) && (!moves_phi || want % S == k1 % S);
        }
      }
      if (c.defined()) {
        const auto ca = c.accessor<int64_t, 3>();
        for (int64_t t = 0; t < T; ++t) {
          ++r.frames[i];
          r.clip_agree[i] += ca[b][t][m] == fa[b][t][m];
        }
      }
    }
  }
  return r;
}

}  // namespace gcq
