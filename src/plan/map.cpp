// The "map" planner, ours: the path-integrated state and wall memory of lrta (CodePlanner),
// but each step takes the first move of a shortest route to the goal state over the code
// states the actions' shifts reach (breadth-first; walls found so far removed, every other
// move assumed open: planning under the free-space assumption). At most side^2 states for
// one action group, so the work per step is bounded by the codebook, not by the world size
// or the distance. Falls back to an lrta step when its route is empty before arrival.
#include "gcq/plan/code_state.h"

namespace gcq {

// The target is the reachable state nearest the goal's codes (the goal state itself when the
// codes agree; when the modules' readings of the goal disagree, no shift reaches it exactly).
constexpr size_t kMaxStates = 1 << 16;
int64_t route_step(const Codebook& cb, const ActionMap& map, const torch::Tensor& disp, const std::vector<int64_t>& modules,
                   const CodeState& cur, const CodeState& goal, const std::function<bool(const CodeState&, int64_t)>& blocked,
                   int64_t stay) {
  std::map<CodeState, int64_t> first;  // state -> first action of the route that reached it
  std::vector<CodeState> frontier = {cur};
  first[cur] = stay;
  int64_t best_action = stay;
  double best = state_distance(cb, map, cur, goal);
  for (size_t head = 0; head < frontier.size() && first.size() < kMaxStates && best > 1e-9; ++head) {
    const CodeState u = frontier[head];
    for (int64_t a = 0; a < map.num_actions(); ++a) {
      if (a == stay || blocked(u, a)) continue;
      CodeState v = after(cb, disp, u, modules, a);
      if (first.count(v)) continue;
      const int64_t fa = u == cur ? a : first[u];
      const double d = state_distance(cb, map, v, goal);
      if (d < best - 1e-9) best = d, best_action = fa;  // breadth-first: the nearest such state wins ties
      first[v] = fa;
      frontier.push_back(std::move(v));
    }
  }
  return best_action;
}

namespace {

class MapPlanner : public CodePlanner {
 public:
  using CodePlanner::CodePlanner;

  int64_t decide() override {
    if (codes_at_goal()) return ctx_.stay;
    const int64_t a = route_step(ctx_.codebook, ctx_.map, disp_, modules_, cur_, goal_, known_blocked(), ctx_.stay);
    // An empty route although the goal's observation is not in sight: the goal state was
    // estimated wrong; one LRTA* step explores on.
    return a != ctx_.stay ? a : lrta_step();
  }
};

}  // namespace

std::unique_ptr<Planner> make_map_planner(const PlanContext& ctx) { return std::make_unique<MapPlanner>(ctx); }

}  // namespace gcq
