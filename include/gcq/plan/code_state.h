// What the code-reading planners share: a state on the code torus (the codes of the moving
// modules), the codebook's prediction of each action's effect on it, torus distances, and
// a base class holding the path-integrated state, the walls found so far and LRTA*'s
// cost-to-go estimates. The planners' factories are declared here for the registry.
#pragma once
#include <functional>
#include <map>
#include <memory>
#include <set>
#include <vector>

#include "gcq/plan/planner.h"

namespace gcq {

using CodeState = std::vector<int64_t>;  // codes of the moving modules

// Codes (M) -> the state of `modules`.
CodeState state_of(const torch::Tensor& codes, const std::vector<int64_t>& modules);
// The state after action a, as the codebook predicts it (shifting, no decoding).
CodeState after(const Codebook& cb, const torch::Tensor& disp, const CodeState& s, const std::vector<int64_t>& modules,
                int64_t a);
// Mean torus distance over the modules, in moves.
double state_distance(const Codebook& cb, const ActionMap& map, const CodeState& a, const CodeState& b);
// goal ⊖ current (Eq. 11): the action whose shift brings `from` closest to `to`; stay when none does.
int64_t difference_action(const Codebook& cb, const ActionMap& map, const torch::Tensor& disp,
                          const std::vector<int64_t>& modules, const CodeState& from, const CodeState& to, int64_t stay);

// A planner on the code torus. start() reads the goal's and the first observation's codes;
// integrate() moves the state by the codebook's shift of an action whose observation changed
// the codes, and records a move that did not as blocked (identical frames give identical
// codes, so the test is exact), as grid cells integrate a path.
class CodePlanner : public Planner {
 public:
  explicit CodePlanner(const PlanContext& ctx);
  void start(const torch::Tensor& observation, const torch::Tensor& goal) override;
  // Reads the observation's codes and integrates the move (map and lrta use this as it is).
  bool observe(int64_t action, const torch::Tensor& observation) override;

 protected:
  bool codes_at_goal() const { return torch::equal(obs_codes_, goal_codes_); }
  double h_of(const CodeState& s) const;
  // One LRTA* step (Korf, 1990) from the current state: the unblocked action with the least
  // 1 + h of its predicted neighbour (ties: nearer the goal), raising h here to that value;
  // stay when every move is known blocked.
  int64_t lrta_step();
  // The effect of `action` given the next observation's codes (path integration).
  void integrate(int64_t action, const torch::Tensor& now_codes);
  // The moves met blocked so far, as route_step's predicate.
  std::function<bool(const CodeState&, int64_t)> known_blocked() const {
    return [this](const CodeState& u, int64_t a) {
      const auto it = blocked_.find(u);
      return it != blocked_.end() && it->second.count(a) > 0;
    };
  }

  PlanContext ctx_;
  std::vector<int64_t> modules_;
  torch::Tensor disp_;  // (A, M, 2) lattice steps of each action
  int64_t actions_ = 0;
  torch::Tensor goal_observation_, goal_codes_, observation_, obs_codes_;
  CodeState goal_, cur_;
  std::map<CodeState, double> h_;                  // LRTA* cost-to-go estimates
  std::map<CodeState, std::set<int64_t>> blocked_;  // moves that left the codes unchanged
};

// The first action of a shortest route from cur toward goal over the code states the actions'
// shifts reach, skipping the moves `blocked` rules out (map.cpp); stay when cur is the target.
int64_t route_step(const Codebook& cb, const ActionMap& map, const torch::Tensor& disp, const std::vector<int64_t>& modules,
                   const CodeState& cur, const CodeState& goal,
                   const std::function<bool(const CodeState&, int64_t)>& blocked, int64_t stay);

std::unique_ptr<Planner> make_model_planner(const PlanContext& ctx);
std::unique_ptr<Planner> make_greedy_planner(const PlanContext& ctx);
std::unique_ptr<Planner> make_map_planner(const PlanContext& ctx);
std::unique_ptr<Planner> make_lrta_planner(const PlanContext& ctx);
std::unique_ptr<Planner> make_sight_planner(const PlanContext& ctx);

}  // namespace gcq
