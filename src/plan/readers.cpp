// Readers of codes for the planners and the inverse model.
#include "gcq/plan/readers.h"

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/quantizers/gcq.h"

namespace gcq {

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
  // table[k][d]: code k shifted by d = (d / side, d % side) lattice steps.
  const auto ks = torch::arange(K, torch::kInt64), row = ks.div(side, "floor"), col = ks.remainder(side);
  const auto table = cb.shifted(ks.unsqueeze(1), row.unsqueeze(0), col.unsqueeze(0));  // (K, K)
  // d[t][m]: frame t's shift of module m as a displacement index (code 0 shifted by it).
  const auto sh = shifts.to(torch::kInt64);
  auto d = cb.shifted(torch::zeros({}, torch::kInt64), sh.select(2, 0), sh.select(2, 1));  // (L, M)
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
  GCQ_CHECK(frames.dim() == 4 && frames.size(0) >= 1 && frames.size(1) == c.frame_height() &&
                frames.size(2) == c.frame_width() && frames.size(3) == c.channels,
            op, "expected observations (L, " << c.frame_height() << ", " << c.frame_width() << ", " << c.channels << "), got "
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

CodeReader model_code_reader(GcqWorldModel& model) {
  return [&model](const torch::Tensor& frames) { return frame_codes(model, frames); };
}

SequenceReader model_sequence_reader(GcqWorldModel& model) {
  return [&model](const torch::Tensor& frames, const torch::Tensor& actions, const torch::Tensor& goal, bool joint) {
    return sequence_codes(model, frames, actions, goal, joint);
  };
}

CodeDrawer model_code_drawer(GcqWorldModel& model) {
  return [&model](const torch::Tensor& codes) {
    torch::NoGradGuard no_grad;
    model->eval();
    return model->decode_codes(codes.unsqueeze(1)).squeeze(1).permute({0, 2, 3, 1}).clamp(0, 1).mul(255.0).contiguous();
  };
}

MoveJudge model_move_judge(ValidityHead head) {
  return [head, S = head->static_modules()](const torch::Tensor& codes) mutable {
    torch::NoGradGuard no_grad;
    const int64_t K = head->side() * head->side();
    const auto sites = torch::arange(K, torch::kInt64);
    return head->all_actions(codes.narrow(0, 0, S).unsqueeze(0).expand({K, S}).contiguous(), sites);  // (K, A) log-odds
  };
}

CodeReader perfect_code_reader(const Environment& env, const Codebook& cb, const ActionMap& map) {
  return [&env, &cb, groups = map.module_group](const torch::Tensor& frames) {
    auto out = torch::zeros({frames.size(0), static_cast<int64_t>(groups.size())}, torch::kInt64);
    for (int64_t i = 0; i < frames.size(0); ++i) {
      const auto s = env.sites(env.read_state(frames[i], "perfect codes"));
      for (size_t m = 0; m < groups.size(); ++m)
        if (groups[m] >= 0) {
          GCQ_CHECK(groups[m] < static_cast<int64_t>(s.size()), "gcq plan",
                    "the action map has more action groups than the environment has sites (" << s.size() << ")");
          const auto& at = s[static_cast<size_t>(groups[m])];
          out[i][static_cast<int64_t>(m)] = cb.shifted(0, at[0], at[1]);
        }
    }
    return out;
  };
}

SequenceReader perfect_sequence_reader(const Environment& env, const Codebook& cb, const ActionMap& map) {
  const auto read = perfect_code_reader(env, cb, map);
  return [read](const torch::Tensor& frames, const torch::Tensor&, const torch::Tensor& goal, bool) {
    return read(torch::stack({frames[frames.size(0) - 1], goal}));
  };
}

}  // namespace gcq
