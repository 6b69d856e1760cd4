// Inverse modeling on the cognitive map (`gcq inverse`): the actions between neighbouring
// frames, recovered from their codes.
#pragma once
#include <string>

#include "gcq/cann/codebook.h"
#include "gcq/options.h"

namespace gcq {

// Actions (T-1) between neighbouring per-frame codes (T, M): the action whose moves of the
// moving modules best explain each displacement (repeated ⊖ until ∅; a displacement of more
// than one move yields the first move).
torch::Tensor recover_actions(const Codebook& codebook, const ActionMap& map, const torch::Tensor& codes);

// Recovers the actions between neighbouring frames of held-out episodes from their codes:
// accuracy and the confusion of moves, and PNG strips of action transfer. Writes
// metrics.json and report.html into out_dir.
Json evaluate_inverse(const std::string& run_dir, const std::string& out_dir, int64_t episodes);

}  // namespace gcq
