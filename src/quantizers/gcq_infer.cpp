// Actions the data does not name (docs/unknown_actions.md): the action sequence of the action
// map, and the base codes, that best explain a clip's latents, by alternating the two exact
// half-problems. Given the base codes k_m, the actions are a shortest path: the state after t
// steps is the cumulative displacement D_t of each action group, and frame t adds
// R_t(D_t) = sum_m c_t,m(k_m + D_t) over the moving modules (c as in match(): the matching
// score <s, e> - |e|^2 / 2), so Viterbi over the displacements reached finds the best sequence
// (exact while at most `beam` states are alive; the maze's 16 x 16 torus has 256). Given the
// actions, the base codes are Eq. 8's match. The first codes come from frame 0 matched alone.
// The scores are Eq. 8's, c_t,m(k) = <s_t,m, e_k> - |e_k|^2 / 2 (the quantizer's own objective),
// or, with centre = 1, those of the latents centred over the clip, <s_t,m - mean_t s_m, e_k>.
// Why both: at initialisation what every frame of a clip shares (a maze's walls, in every
// patch's read-out) outweighs the agent, so with Eq. 8's scores every step looks like a stay, the
// decoder never sees a moving code and training never leaves that (measured on the maze: 52% of
// steps inferred right, all of them stays, for 400 steps). Centred scores see what changes, so
// the encoder learns to track the agent; but a clip where nothing moves has no centred signal,
// and its stays are then fitted to noise (measured: 65% right on latents whose frame-by-frame
// codes follow every move, where Eq. 8's scores are 99.6% right). Training starts centred and
// ends on Eq. 8's scores (train.infer_centre_steps); prediction uses Eq. 8's.
#include <ATen/Parallel.h>

#include <algorithm>
#include <limits>
#include <unordered_map>

#include "gcq/core/common.h"
#include "gcq/quantizers/gcq.h"

namespace gcq {

namespace {

// What the search needs of the action map: each group's displacement under each action, and
// each moving module's group.
struct Moves {
  int64_t A = 0, G = 0, side = 0;
  std::vector<int64_t> moving, group;           // moving modules and their groups
  std::vector<std::array<int64_t, 2>> step;     // (A * G): group g's displacement under action a
};

Moves moves_of(const ActionMap& map, int64_t side) {
  Moves mv;
  mv.A = map.num_actions();
  mv.G = map.num_groups;
  mv.side = side;
  const auto d = map.displacements();  // (A, M, 2)
  mv.step.assign(static_cast<size_t>(mv.A * mv.G), {0, 0});
  for (int64_t m = 0; m < map.num_modules(); ++m) {
    const int64_t g = map.module_group[static_cast<size_t>(m)];
    if (g < 0) continue;
    mv.moving.push_back(m);
    mv.group.push_back(g);
    for (int64_t a = 0; a < mv.A; ++a)
      mv.step[static_cast<size_t>(a * mv.G + g)] = {d[a][m][0].item<int64_t>(), d[a][m][1].item<int64_t>()};
  }
  return mv;
}

int64_t wrap(int64_t x, int64_t side) { return ((x % side) + side) % side; }

// Code index of k shifted by (dt, dp), on a side x side lattice (Codebook::shifted).
int64_t shifted(int64_t k, int64_t dt, int64_t dp, int64_t side) {
  return wrap(k / side + dt, side) * side + wrap(k % side + dp, side);
}

// One clip's Viterbi: scores c (T, M, K) row-major, base (M) -> the best actions (T - 1).
void viterbi(const Moves& mv, const float* c, int64_t T, int64_t M, int64_t K, const int64_t* base, int64_t beam,
             int64_t* actions) {
  const int64_t G = mv.G, side = mv.side;
  struct State {
    std::vector<int64_t> d;  // (G * 2) cumulative displacement, reduced modulo side
    double score = 0;
    int64_t from = -1, action = -1;  // predecessor in the previous layer
  };
  auto key = [&](const std::vector<int64_t>& d) {
    uint64_t k = 0;
    for (int64_t x : d) k = k * static_cast<uint64_t>(side) + static_cast<uint64_t>(x);
    return k;
  };
  auto frame_score = [&](int64_t t, const std::vector<int64_t>& d) {
    double s = 0;
    for (size_t i = 0; i < mv.moving.size(); ++i) {
      const int64_t m = mv.moving[i], g = mv.group[i];
      s += c[(t * M + m) * K + shifted(base[m], d[2 * g], d[2 * g + 1], side)];
    }
    return s;
  };
  std::vector<std::vector<State>> layers(static_cast<size_t>(T));
  layers[0].push_back({std::vector<int64_t>(static_cast<size_t>(2 * G), 0), frame_score(0, std::vector<int64_t>(2 * G, 0))});
  std::unordered_map<uint64_t, size_t> index;
  for (int64_t t = 1; t < T; ++t) {
    auto& next = layers[static_cast<size_t>(t)];
    index.clear();
    const auto& prev = layers[static_cast<size_t>(t - 1)];
    for (size_t p = 0; p < prev.size(); ++p)
      for (int64_t a = 0; a < mv.A; ++a) {
        std::vector<int64_t> d = prev[p].d;
        for (int64_t g = 0; g < G; ++g) {
          d[2 * g] = wrap(d[2 * g] + mv.step[a * G + g][0], side);
          d[2 * g + 1] = wrap(d[2 * g + 1] + mv.step[a * G + g][1], side);
        }
        const double s = prev[p].score;  // the frame's own term is the same for every way in
        auto [it, fresh] = index.emplace(key(d), next.size());
        if (fresh) {
          next.push_back({std::move(d), s, static_cast<int64_t>(p), a});
        } else if (s > next[it->second].score) {
          next[it->second].score = s;
          next[it->second].from = static_cast<int64_t>(p);
          next[it->second].action = a;
        }
      }
    for (auto& st : next) st.score += frame_score(t, st.d);
    if (static_cast<int64_t>(next.size()) > beam) {
      // Keep the best `beam` states (ties: the first reached); predecessors stay valid.
      std::stable_sort(next.begin(), next.end(), [](const State& x, const State& y) { return x.score > y.score; });
      next.resize(static_cast<size_t>(beam));
    }
  }
  const auto& last = layers[static_cast<size_t>(T - 1)];
  size_t best = 0;
  for (size_t i = 1; i < last.size(); ++i)
    if (last[i].score > last[best].score) best = i;
  for (int64_t t = T - 1; t >= 1; --t) {
    const auto& st = layers[static_cast<size_t>(t)][best];
    actions[t - 1] = st.action;
    best = static_cast<size_t>(st.from);
  }
}

// One clip's base codes given its actions: argmax_k sum_t c_t,m(k + D_t) per moving module.
void best_base(const Moves& mv, const float* c, int64_t T, int64_t M, int64_t K, const int64_t* actions, int64_t* base) {
  const int64_t G = mv.G, side = mv.side;
  std::vector<int64_t> d(static_cast<size_t>(T * 2 * G), 0);
  for (int64_t t = 1; t < T; ++t)
    for (int64_t g = 0; g < G; ++g)
      for (int64_t e = 0; e < 2; ++e)
        d[(t * G + g) * 2 + e] = wrap(d[((t - 1) * G + g) * 2 + e] + mv.step[actions[t - 1] * G + g][e], side);
  for (size_t i = 0; i < mv.moving.size(); ++i) {
    const int64_t m = mv.moving[i], g = mv.group[i];
    double best = -std::numeric_limits<double>::infinity();
    for (int64_t k = 0; k < K; ++k) {
      double s = 0;
      for (int64_t t = 0; t < T; ++t) s += c[(t * M + m) * K + shifted(k, d[(t * G + g) * 2], d[(t * G + g) * 2 + 1], side)];
      if (s > best) best = s, base[m] = k;
    }
  }
}

void check_search(const char* op, const Codebook& cb, const ActionMap& map, const torch::Tensor& scores) {
  GCQ_CHECK(scores.dim() == 4 && scores.size(2) == map.num_modules() && scores.size(3) == cb.size(), op,
            "scores must be (B, T, M, K) = (B, T, " << map.num_modules() << ", " << cb.size() << "), got "
                                                    << shape_str(scores.sizes()));
  // The search keys a state by its displacements, side^(2 G) values: they must fit in 64 bits.
  double bits = 0;
  for (int64_t g = 0; g < 2 * map.num_groups; ++g) bits += std::log2(static_cast<double>(cb.side()));
  GCQ_CHECK(bits <= 63, op,
            "inferring actions supports up to 63 bits of displacement state; " << map.num_groups << " action groups on a "
                                                                               << cb.side() << "-site torus have " << bits);
}

}  // namespace

torch::Tensor inference_scores(const Codebook& cb, const torch::Tensor& latents, double centre) {
  GCQ_CHECK(centre >= 0 && centre <= 1, "gcq::inference_scores", "centre must be in [0, 1], got " << centre);
  const auto codes = cb.codes().detach().to(latents.device(), torch::kFloat32);
  auto s = latents.detach().to(torch::kFloat32);
  if (centre > 0) s = s - centre * s.mean(1, true);
  auto c = torch::matmul(s, codes.t());
  if (centre < 1) c = c - (0.5 * (1 - centre)) * cb.norms().to(c.device(), torch::kFloat32).view({1, 1, 1, -1});
  return c.to(torch::kCPU).contiguous();
}

torch::Tensor best_actions(const Codebook& cb, const ActionMap& map, const torch::Tensor& scores_in,
                           const torch::Tensor& base_in, int64_t beam) {
  const char* op = "gcq::best_actions";
  check_search(op, cb, map, scores_in);
  GCQ_CHECK(beam >= 1, op, "beam must be at least 1, got " << beam);
  const auto scores = scores_in.to(torch::kCPU, torch::kFloat32).contiguous();
  const auto base = base_in.to(torch::kCPU, torch::kInt64).contiguous();
  const int64_t B = scores.size(0), T = scores.size(1), M = scores.size(2), K = scores.size(3);
  GCQ_CHECK(base.dim() == 2 && base.size(0) == B && base.size(1) == M, op,
            "base must be (B, M) = (" << B << ", " << M << "), got " << shape_str(base.sizes()));
  auto actions = torch::zeros({B, std::max<int64_t>(T - 1, 0)}, torch::kInt64);
  if (T < 2) return actions;
  const Moves mv = moves_of(map, cb.side());
  const float* c = scores.data_ptr<float>();
  const int64_t* k = base.data_ptr<int64_t>();
  int64_t* a = actions.data_ptr<int64_t>();
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t b = b0; b < b1; ++b)
      viterbi(mv, c + b * T * M * K, T, M, K, k + b * M, beam, a + b * (T - 1));
  });
  return actions;
}

torch::Tensor infer_actions(const Codebook& cb, const ActionMap& map, const torch::Tensor& latents, double centre,
                            int64_t rounds, int64_t beam) {
  const char* op = "gcq::infer_actions";
  GCQ_CHECK(latents.defined() && latents.dim() == 4 && latents.size(2) == map.num_modules() && latents.size(3) == cb.dim(),
            op, "latents must be (B, T, M, D) = (B, T, " << map.num_modules() << ", " << cb.dim() << "), got "
                                                        << (latents.defined() ? shape_str(latents.sizes()) : "undefined"));
  GCQ_CHECK(rounds >= 1, op, "rounds must be at least 1, got " << rounds);
  GCQ_CHECK(torch::isfinite(latents).all().item<bool>(), op, "latents contain NaN or Inf");
  const auto scores = inference_scores(cb, latents, centre);
  const int64_t B = scores.size(0), T = scores.size(1), M = scores.size(2), K = scores.size(3);
  auto base = scores.select(1, 0).argmax(-1).contiguous();  // frame 0 alone
  auto actions = best_actions(cb, map, scores, base, beam);
  if (T < 2) return actions;
  const Moves mv = moves_of(map, cb.side());
  for (int64_t r = 1; r < rounds; ++r) {
    const float* c = scores.data_ptr<float>();
    int64_t* k = base.data_ptr<int64_t>();
    const int64_t* a = actions.data_ptr<int64_t>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) best_base(mv, c + b * T * M * K, T, M, K, a + b * (T - 1), k + b * M);
    });
    actions = best_actions(cb, map, scores, base, beam);
  }
  return actions;
}

}  // namespace gcq
