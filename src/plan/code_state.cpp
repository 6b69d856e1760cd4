// The code-torus state the planners share, and path integration with LRTA*'s estimates.
#include "gcq/plan/code_state.h"

#include <cmath>

#include "gcq/core/common.h"

namespace gcq {

CodeState state_of(const torch::Tensor& codes, const std::vector<int64_t>& modules) {  // codes (M)
  CodeState s;
  for (int64_t m : modules) s.push_back(codes[m].item<int64_t>());
  return s;
}

CodeState after(const Codebook& cb, const torch::Tensor& disp, const CodeState& s, const std::vector<int64_t>& modules,
                int64_t a) {
  CodeState n(s.size());
  auto d = disp.accessor<int64_t, 3>();
  for (size_t i = 0; i < s.size(); ++i) n[i] = cb.shifted(s[i], d[a][modules[i]][0], d[a][modules[i]][1]);
  return n;
}

double state_distance(const Codebook& cb, const ActionMap& map, const CodeState& a, const CodeState& b) {
  double d = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    const auto o = cb.offset(b[i], a[i]);
    d += std::abs(o[0]) + std::abs(o[1]);
  }
  return a.empty() ? 0.0 : d / static_cast<double>(a.size()) / static_cast<double>(map.step);  // in moves
}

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

CodePlanner::CodePlanner(const PlanContext& ctx)
    : ctx_(ctx), modules_(ctx.map.moving_modules()), disp_(ctx.map.displacements()), actions_(ctx.map.num_actions()) {
  GCQ_CHECK(!modules_.empty(), "gcq plan", "the action map has no moving modules: nothing to plan with");
}

void CodePlanner::start(const torch::Tensor& observation, const torch::Tensor& goal) {
  goal_observation_ = goal;
  goal_codes_ = ctx_.read(goal.unsqueeze(0))[0];  // (M)
  goal_ = state_of(goal_codes_, modules_);
  observation_ = observation;
  obs_codes_ = ctx_.read(observation.unsqueeze(0))[0];  // (M)
  cur_ = state_of(obs_codes_, modules_);
}

bool CodePlanner::observe(int64_t action, const torch::Tensor& observation) {
  const auto now = ctx_.read(observation.unsqueeze(0))[0];
  integrate(action, now);
  observation_ = observation;
  obs_codes_ = now;
  return true;
}

double CodePlanner::h_of(const CodeState& s) const {
  auto it = h_.find(s);
  return it != h_.end() ? it->second : state_distance(ctx_.codebook, ctx_.map, s, goal_);
}

int64_t CodePlanner::lrta_step() {
  auto& known = blocked_[cur_];
  if (static_cast<int64_t>(known.size()) >= actions_ - 1) known.clear();  // boxed in: a wrong state; forget
  int64_t action = ctx_.stay;
  double best = INFINITY, best_d = INFINITY;
  for (int64_t a = 0; a < actions_; ++a) {
    if (a == ctx_.stay || known.count(a)) continue;
    const auto next = after(ctx_.codebook, disp_, cur_, modules_, a);
    // At the goal state without the goal's observation, the goal estimate is off: keep
    // exploring (h of the goal state is raised like any other).
    const double f = 1.0 + h_of(next), d = state_distance(ctx_.codebook, ctx_.map, next, goal_);
    if (f < best - 1e-9 || (std::abs(f - best) <= 1e-9 && d < best_d)) best = f, best_d = d, action = a;
  }
  h_[cur_] = std::max(h_of(cur_), best);
  return action;
}

void CodePlanner::integrate(int64_t action, const torch::Tensor& now_codes) {
  if (torch::equal(now_codes, obs_codes_)) blocked_[cur_].insert(action);
  else cur_ = after(ctx_.codebook, disp_, cur_, modules_, action);
}

}  // namespace gcq
