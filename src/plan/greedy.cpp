// The paper's greedy step (Eq. 11): take the composite action whose moves bring the current
// codes closest to the goal's (goal ⊖ current); stop when no action does (∅), or at the
// first move that leaves the observation unchanged (being deterministic in its observation,
// it would repeat that move until the budget ends: a failure either way). It re-reads its
// position from every observation. How it quantizes is PlanOptions::context and goal_read:
// by default each observation alone; optionally the last observations as one clip, and the
// goal jointly with them (readers.h).
#include "gcq/plan/code_state.h"

namespace gcq {

namespace {

class GreedyPlanner : public CodePlanner {
 public:
  explicit GreedyPlanner(const PlanContext& ctx)
      : CodePlanner(ctx),
        joint_(ctx.options.goal_read == "joint"),
        clip_(ctx.options.context > 1 || joint_) {}

  void start(const torch::Tensor& observation, const torch::Tensor& goal) override {
    CodePlanner::start(observation, goal);
    target_ = goal_;
    seen_ = {observation};
    moves_.clear();
    if (clip_) read_clip();
  }

  int64_t decide() override {
    return difference_action(ctx_.codebook, ctx_.map, disp_, modules_, cur_, target_, ctx_.stay);
  }

  bool observe(int64_t action, const torch::Tensor& observation) override {
    if (torch::equal(observation, observation_)) return false;  // it would push against this wall forever
    if (clip_) {
      seen_.push_back(observation);
      moves_.push_back(action);
      if (static_cast<int64_t>(seen_.size()) > ctx_.options.context) seen_.erase(seen_.begin()), moves_.erase(moves_.begin());
      read_clip();
    } else {
      obs_codes_ = ctx_.read(observation.unsqueeze(0))[0];
      cur_ = state_of(obs_codes_, modules_);
    }
    observation_ = observation;
    return true;
  }

 private:
  // The last observations and the moves between them, matched as one clip; the goal's codes
  // are read again with each clip when joint.
  void read_clip() {
    const auto both = ctx_.read_sequence(torch::stack(seen_), torch::tensor(moves_, torch::kInt64), goal_observation_, joint_);
    cur_ = state_of(both[0], modules_);
    if (joint_) target_ = state_of(both[1], modules_);
  }

  bool joint_, clip_;
  CodeState target_;                 // the goal's state as greedy reads it
  std::vector<torch::Tensor> seen_;  // the clip's observations
  std::vector<int64_t> moves_;       // and the moves between them
};

}  // namespace

std::unique_ptr<Planner> make_greedy_planner(const PlanContext& ctx) { return std::make_unique<GreedyPlanner>(ctx); }

}  // namespace gcq
