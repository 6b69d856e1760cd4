// The fixed bump codebook and the action maps that move bumps (method §3).
// A codebook holds K = (r N)^2 codes of D = N^2 neurons: code k = (k_theta, k_phi) is the
// Eq. 4 bump centred at lattice site (k_theta, k_phi) / r in neuron units. Moves translate
// codes on the K-lattice with wrap-around (Decision: "e + a" is a torus translation).
// Left out here: P-dimensional attractors (moves are 2-D vectors; the table generalises).
#pragma once
#include <torch/torch.h>

#include <array>

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "gcq/cann/cann.h"

namespace gcq {

struct CodebookConfig {
  CannConfig cann;
  int64_t resolution = 1;  // r: K = (r N)^2 centres; r > 1 puts centres between neurons
  // Scale of the codes: "peak" makes the bump's peak `peak` (shape of Eq. 4, unit height by
  // default), "cann" uses Eq. 4's amplitude A (which requires an admissible CANN).
  std::string amplitude = "peak";
  double peak = 1.0;

  template <class V>
  void visit(V& v) {  // the codebook.* options; `cann` is its own section
    v(resolution, "resolution", "r: K = (r N)^2 bump centres (r > 1: centres between neurons)", int_in(1, 16));
    v(amplitude, "amplitude", "code scale: 'peak' (bump peak = codebook.peak) or 'cann' (Eq. 4's A)",
      one_of({"peak", "cann"}));
    v(peak, "peak", "bump peak when codebook.amplitude = peak", number_in(0, std::numeric_limits<double>::infinity(), true));
  }
};

class Codebook {
 public:
  explicit Codebook(const CodebookConfig& config);
  // A codebook with explicit codes (K, D) on the same lattice geometry: for tests (exact
  // arithmetic) and for learnable-code ablations. K must be a square (side^2), D = n^2.
  Codebook(torch::Tensor codes, int64_t n, int64_t side);

  int64_t n() const { return n_; }        // neurons per axis N
  int64_t side() const { return side_; }  // centres per axis r N
  int64_t size() const { return side_ * side_; }  // K
  int64_t dim() const { return n_ * n_; }         // D
  const torch::Tensor& codes() const { return codes_; }    // (K, D) float32
  const torch::Tensor& norms() const { return norms_; }    // (K,) float32, |e_k|^2
  // Per-axis factors for separable codes: codes[(i, j)] = amp * theta[i] (x) phi[j].
  // Undefined tensors when the codes are not known to factorise.
  const torch::Tensor& axis_theta() const { return axis_theta_; }  // (side, N)
  const torch::Tensor& axis_phi() const { return axis_phi_; }      // (side, N)
  bool separable() const { return axis_theta_.defined(); }
  // True for bumps sampled on the torus (fixed codebooks): shifting a code by r lattice
  // steps then equals rolling its neurons by one, so the quantizer may roll latents instead.
  bool translation_invariant() const { return translation_invariant_; }
  // Code index after shifting k by (dt, dp) lattice steps, wrapping around the torus.
  int64_t shifted(int64_t k, int64_t dt, int64_t dp) const;
  // The same on int64 tensors (broadcast together).
  torch::Tensor shifted(const torch::Tensor& k, const torch::Tensor& dt, const torch::Tensor& dp) const;
  // The shortest lattice displacement (dt, dp) from code `from` to code `to`, each in
  // (-side/2, side/2]: shifted(from, dt, dp) == to. The one place torus offsets are taken.
  std::array<int64_t, 2> offset(int64_t from, int64_t to) const;
  const CodebookConfig& config() const { return config_; }

 private:
  CodebookConfig config_;
  int64_t n_ = 0, side_ = 0;
  torch::Tensor codes_, norms_, axis_theta_, axis_phi_;
  bool translation_invariant_ = false;
};

// The five moves of a 2-D module; the order is the base-5 digit order of "product" maps.
enum class Move : int8_t { kStay = 0, kPlusTheta = 1, kMinusTheta = 2, kPlusPhi = 3, kMinusPhi = 4 };
const char* move_name(Move m);   // "stay", "+theta", "-theta", "+phi", "-phi"
Move parse_move(const std::string& s);  // accepts the names above; throws on anything else

// Maps dataset action ids to per-module moves. Modules belong to action groups (all
// modules of a group move together) or are static (group -1, never move).
struct ActionMap {
  int64_t num_groups = 1;                  // G
  std::vector<int64_t> module_group;       // (M,) group of each module, -1 = static
  std::vector<std::vector<Move>> moves;    // (A, G) move of each group under each action
  int64_t step = 1;                        // lattice steps per move (Delta)

  int64_t num_actions() const { return static_cast<int64_t>(moves.size()); }
  int64_t num_modules() const { return static_cast<int64_t>(module_group.size()); }
  std::vector<int64_t> moving_modules() const;  // the modules of some group, in order
  // Checks: groups in [-1, G), every action defines one move per group, no two actions map to
  // the same moves (injective, hence A <= 5^G), step >= 1. Throws naming the offending entry.
  void validate() const;
  // (A, M, 2) int64: per action and module, the (theta, phi) displacement in lattice steps.
  torch::Tensor displacements() const;
  // actions (B, T-1) int64 ids -> (B, T, M, 2) int64 cumulative shifts (frame 0 unshifted),
  // reduced modulo `side` (side <= 0: not reduced, the plain sums). Ids outside [0, A) are an
  // error naming the sample and step.
  torch::Tensor cumulative_shifts(const torch::Tensor& actions, int64_t side) const;
};

// The first action that moves no module (the stay), of displacements (A, M, 2); an error when
// there is none.
int64_t stay_action(const torch::Tensor& displacements);

// Builds a map from JSON (see docs/config.md):
//   {"groups": G, "layout": "blocks" | "interleave" | [g0, g1, ...], "static": S,
//    "table": "product" | [["stay", "+theta"], ...], "step": 1}
// `num_modules` is M; with "blocks"/"interleave" the first S modules are static and the
// other M - S are split over the G groups.
ActionMap action_map_from_json(const nlohmann::json& j, int64_t num_modules);

// The actions.* options: an action map for configs that give one (gcq quantize); the maze
// world model builds its own from the maze's moves.
struct ActionOptions {
  int64_t groups = 4;
  nlohmann::json layout = "blocks";
  int64_t static_modules = 0;
  nlohmann::json table = "product";
  int64_t step = 1;

  template <class V>
  void visit(V& v) {
    v(groups, "groups", "action groups G (modules of a group move together)", int_in(1, 12));
    v(layout, "layout", "module-to-group layout: 'blocks', 'interleave' or a list of group ids (-1 = static), one per module",
      [](const nlohmann::json& j) -> std::string {
        if (j.is_string() && (j == "blocks" || j == "interleave")) return "";
        if (j.is_array()) {
          for (const auto& x : j)
            if (!x.is_number_integer()) return "'blocks', 'interleave' or a list of integers";
          return "";
        }
        return "'blocks', 'interleave' or a list of integers";
      });
    v(static_modules, "static", "with layout blocks/interleave: the first S modules are static", int_in(0, 1 << 20));
    v(table, "table",
      "action id -> moves: 'product' (base-5 digits per group) or a list of move lists "
      "(stay, +theta, -theta, +phi, -phi), one list per action, one move per group",
      [](const nlohmann::json& j) -> std::string {
        if ((j.is_string() && j == "product") || j.is_array()) return "";
        return "'product' or a list of move lists";
      });
    v(step, "step", "lattice steps per move (Delta)", int_in(1, 1024));
  }
};
ActionMap action_map(const ActionOptions& options, int64_t num_modules);

}  // namespace gcq
