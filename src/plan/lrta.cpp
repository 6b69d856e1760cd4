// Learning Real-Time A* (Korf, 1990) on the code torus, ours. It keeps a cost-to-go estimate
// h per code state, initialised to the torus distance to the goal codes, and the moves known
// to be blocked. Each step looks at the neighbours the codebook predicts for each action
// (shift the codes, no decoding), takes the one with the least 1 + h, and raises h of the
// current state to that value. Its state is path-integrated (CodePlanner). It has arrived
// when the observation's codes equal the goal observation's. Work per step: one encoding
// and A look-ups, constant in the distance and the world size. Raising h fills dead ends, so
// unlike the greedy step it gets out of them and reaches goals behind walls.
#include "gcq/plan/code_state.h"

namespace gcq {

namespace {

class LrtaPlanner : public CodePlanner {
 public:
  using CodePlanner::CodePlanner;

  int64_t decide() override { return codes_at_goal() ? ctx_.stay : lrta_step(); }
};

}  // namespace

std::unique_ptr<Planner> make_lrta_planner(const PlanContext& ctx) { return std::make_unique<LrtaPlanner>(ctx); }

}  // namespace gcq
