// Reading codes from observations: with the world model (each frame on its own, or a clip
// with the goal jointly), and perfect codes, the ceiling of a planner that reads codes.
#pragma once
#include <torch/torch.h>

#include "gcq/data/environment.h"
#include "gcq/models/validity.h"
#include "gcq/models/world_model.h"
#include "gcq/plan/planner.h"

namespace gcq {

// Codes (2, M) of the last of frames (L, H, W, 3) uint8 joined by actions (L-1), and of the
// goal observation goal (H, W, 3), in eval mode. The frames are matched as one clip (L = 1:
// the frame alone). joint = false reads the goal on its own. joint = true quantizes the goal
// as one more frame of the clip, at an unknown displacement from its last frame that the
// moving modules of an action group share (they move as one): the displacement and the base
// codes that together cost least (Eq. 9's cost summed over the clip and the goal).
torch::Tensor sequence_codes(GcqWorldModel& model, const torch::Tensor& frames, const torch::Tensor& actions,
                             const torch::Tensor& goal, bool joint);
// The same matching on costs: cost (L + 1, M, K) of each frame (the goal last) against every
// code, shifts (L, M, 2) of the clip frames. Returns (2, M) codes of the last frame and the goal.
torch::Tensor joint_goal_match(const Codebook& codebook, const ActionMap& map, const torch::Tensor& cost,
                               const torch::Tensor& shifts);

// The model's readers and drawer for a planner (eval mode).
CodeReader model_code_reader(GcqWorldModel& model);
SequenceReader model_sequence_reader(GcqWorldModel& model);
CodeDrawer model_code_drawer(GcqWorldModel& model);
// The model's judge of moves: its validity head on an observation's static codes, at every
// site of the first moving module (log-odds that the move succeeds).
MoveJudge model_move_judge(ValidityHead head);

// Perfect codes, the ceiling of a planner that reads codes: a reader that asks the
// environment which state an observation shows (Environment::read_state: exact on true
// frames) and puts every moving module at that state's torus site; static modules read 0.
// It reads pixels, so it is never a planner of its own: `gcq plan` runs each code-reading
// planner with it next to the model, on the same pairs. It holds a reference to env.
CodeReader perfect_code_reader(const Environment& env, const Codebook& codebook, const ActionMap& map);
// The same as a SequenceReader: the codes of the last frame and of the goal.
SequenceReader perfect_sequence_reader(const Environment& env, const Codebook& codebook, const ActionMap& map);

}  // namespace gcq
