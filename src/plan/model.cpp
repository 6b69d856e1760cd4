// The "model" planner, ours: shortest routes on the code torus, with each move's passability
// judged by the model itself. At the start it asks the model's validity head
// (PlanContext::judge) for the log-odds that each move succeeds from every site of the code
// torus, in the world that the first observation's codes show. Routes are cheapest paths
// (Dijkstra) over the code states the actions' shifts reach: a move costs 1 plus the odds,
// as the model judges them, that it is blocked (a wall the model is sure of is a detour of any
// length; one it doubts is worth a short detour only, since the judge errs now and then and a
// false wall must not cut the goal off); a move met blocked is removed, and a move taken
// successfully costs 1 from then on. It reads codes only: no pixel, no state of the
// environment. Measured on the default run (100 unseen pairs, head fitted with
// --static-from other): a fixed cost of 8 for every judged wall gave 2.16x the shortest path,
// the odds 1.50x; judging again at every observation made routes flip between steps.
#include <queue>

#include "gcq/plan/code_state.h"

namespace gcq {

namespace {

constexpr double kMaxCost = 1e6;
constexpr size_t kMaxStates = 1 << 16;

class ModelPlanner : public CodePlanner {
 public:
  using CodePlanner::CodePlanner;

  void start(const torch::Tensor& observation, const torch::Tensor& goal) override {
    CodePlanner::start(observation, goal);
    if (ctx_.judge) judge(obs_codes_);
  }

  int64_t decide() override {
    if (codes_at_goal()) return ctx_.stay;
    const int64_t a = route();
    return a != ctx_.stay ? a : lrta_step();  // no state nearer the goal: the goal estimate is off; explore
  }

  bool observe(int64_t action, const torch::Tensor& observation) override {
    const CodeState before = cur_;
    CodePlanner::observe(action, observation);
    if (cur_ != before) taken_[before].insert(action);  // it moved: open, whatever the judge said
    return true;
  }

 private:
  double cost(const CodeState& u, int64_t a) const {
    const auto b = blocked_.find(u);
    if (b != blocked_.end() && b->second.count(a)) return INFINITY;
    const auto t = taken_.find(u);
    if (t != taken_.end() && t->second.count(a)) return 1.0;
    if (!logits_.defined()) return 1.0;
    // 1 plus the odds that the move is blocked, as the model judges it: a move it is sure of
    // costs 1, a wall it is sure of is a detour of any length, a wall it doubts is worth a
    // short detour only.
    return 1.0 + std::min(std::exp(-logits_.accessor<double, 2>()[u[0]][a]), kMaxCost);
  }

  // The first action of a cheapest route to the reached state nearest the goal's codes
  // (ties: the cheaper route); stay when that state is the current one.
  int64_t route() const {
    std::map<CodeState, double> dist = {{cur_, 0.0}};
    std::map<CodeState, int64_t> first = {{cur_, ctx_.stay}};
    using Item = std::pair<double, CodeState>;
    std::priority_queue<Item, std::vector<Item>, std::greater<Item>> queue;
    queue.push({0.0, cur_});
    std::set<CodeState> done;
    CodeState best = cur_;
    double best_d = state_distance(ctx_.codebook, ctx_.map, cur_, goal_), best_cost = 0.0;
    while (!queue.empty() && done.size() < kMaxStates) {
      const auto [c, u] = queue.top();
      queue.pop();
      if (!done.insert(u).second) continue;
      const double d = state_distance(ctx_.codebook, ctx_.map, u, goal_);
      if (d < best_d - 1e-9 || (std::abs(d - best_d) <= 1e-9 && c < best_cost)) best = u, best_d = d, best_cost = c;
      if (d <= 1e-9) break;  // the goal state, reached at the least cost
      for (int64_t a = 0; a < actions_; ++a) {
        if (a == ctx_.stay) continue;
        const double w = cost(u, a);
        if (!std::isfinite(w)) continue;
        CodeState v = after(ctx_.codebook, disp_, u, modules_, a);
        const auto it = dist.find(v);
        if (it != dist.end() && it->second <= c + w) continue;
        dist[v] = c + w;
        first[v] = u == cur_ ? a : first.at(u);
        queue.push({c + w, std::move(v)});
      }
    }
    return first.at(best);
  }

  void judge(const torch::Tensor& codes) { logits_ = ctx_.judge(codes).to(torch::kFloat64).contiguous(); }

  torch::Tensor logits_;                            // (K, A): the model's log-odds of each move from each site
  std::map<CodeState, std::set<int64_t>> taken_;    // moves that moved the agent
};

}  // namespace

std::unique_ptr<Planner> make_model_planner(const PlanContext& ctx) { return std::make_unique<ModelPlanner>(ctx); }

}  // namespace gcq
