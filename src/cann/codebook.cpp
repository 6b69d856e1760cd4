// Bump codebook construction, torus shifts, and action maps (parsing and validation).
#include "gcq/cann/codebook.h"

#include <cmath>
#include <map>
#include <set>

#include "gcq/core/common.h"

namespace gcq {

Codebook::Codebook(const CodebookConfig& config) : config_(config) {
  const char* op = "gcq::Codebook";
  Cann cann(config.cann);  // validates the CANN: a codebook needs attractors to exist
  GCQ_CHECK(config.resolution >= 1 && config.resolution <= 16, op,
            "codebook.resolution must be in [1, 16], got " << config.resolution);
  n_ = config.cann.n;
  side_ = n_ * config.resolution;
  double amp = 0;
  if (config.amplitude == "peak") {
    GCQ_CHECK(config.peak > 0 && std::isfinite(config.peak), op, "codebook.peak must be positive, got " << config.peak);
    amp = config.peak;
  } else if (config.amplitude == "cann") {
    amp = bump_amplitude(config.cann);
  } else {
    fail(op, "codebook.amplitude must be 'peak' or 'cann', got '" + config.amplitude + "'");
  }
  // Centres on a side x side lattice over the torus, aligned with the neuron angles.
  auto centres = torch::arange(side_, torch::kFloat64) * (2 * M_PI / side_) - M_PI;
  auto g = cann.axis_profile(centres, config.cann.a);  // (side, N)
  axis_theta_ = (g * amp).to(torch::kFloat32).contiguous();
  axis_phi_ = g.to(torch::kFloat32).contiguous();
  // codes[(i, j), (x, y)] = amp * g[i, x] * g[j, y]
  codes_ = (amp * g.view({side_, 1, n_, 1}) * g.view({1, side_, 1, n_}))
               .reshape({side_ * side_, n_ * n_})
               .to(torch::kFloat32)
               .contiguous();
  // Codes in one sub-neuron class are exact neuron rolls of each other, so their norms are
  // equal; compute each class once so that exact ties stay exact.
  const int64_t r = config.resolution;
  auto cls = codes_.view({n_, r, n_, r, n_ * n_}).select(0, 0).select(1, 0).pow(2).sum(-1);  // (r, r)
  norms_ = cls.view({1, r, 1, r}).expand({n_, r, n_, r}).reshape({side_ * side_}).contiguous();
  translation_invariant_ = true;
}

Codebook::Codebook(torch::Tensor codes, int64_t n, int64_t side) {
  const char* op = "gcq::Codebook";
  GCQ_CHECK(codes.dim() == 2, op, "explicit codes must be (K, D), got " << shape_str(codes.sizes()));
  GCQ_CHECK(n >= 1 && side >= 1, op, "n and side must be positive, got n=" << n << " side=" << side);
  GCQ_CHECK(codes.size(0) == side * side && codes.size(1) == n * n, op,
            "explicit codes must be (side^2, n^2) = (" << side * side << ", " << n * n << "), got "
                                                        << shape_str(codes.sizes()));
  n_ = n;
  side_ = side;
  config_.cann.n = n;
  config_.resolution = side % n == 0 ? side / n : 1;
  codes_ = codes;
  norms_ = codes.detach().pow(2).sum(1);
}

int64_t Codebook::shifted(int64_t k, int64_t dt, int64_t dp) const {
  const int64_t i = k / side_, j = k % side_;
  const int64_t ii = ((i + dt) % side_ + side_) % side_;
  const int64_t jj = ((j + dp) % side_ + side_) % side_;
  return ii * side_ + jj;
}

torch::Tensor Codebook::shifted(const torch::Tensor& k, const torch::Tensor& dt, const torch::Tensor& dp) const {
  const auto i = k.div(side_, "floor"), j = k.remainder(side_);
  return (i + dt).remainder(side_) * side_ + (j + dp).remainder(side_);  // remainder: non-negative for side > 0
}

std::array<int64_t, 2> Codebook::offset(int64_t from, int64_t to) const {
  auto wrap = [s = side_](int64_t d) {
    d = ((d % s) + s) % s;
    return d > s / 2 ? d - s : d;
  };
  return {wrap(to / side_ - from / side_), wrap(to % side_ - from % side_)};
}

// ---------------------------------------------------------------------------- moves

namespace {
const char* kMoveNames[] = {"stay", "+theta", "-theta", "+phi", "-phi"};
const int64_t kMoveVector[5][2] = {{0, 0}, {1, 0}, {-1, 0}, {0, 1}, {0, -1}};
}  // namespace

const char* move_name(Move m) { return kMoveNames[static_cast<int>(m)]; }

Move parse_move(const std::string& s) {
  for (int i = 0; i < 5; ++i)
    if (s == kMoveNames[i]) return static_cast<Move>(i);
  fail("gcq::parse_move", "unknown move '" + s + "'; expected one of stay, +theta, -theta, +phi, -phi");
}

void ActionMap::validate() const {
  const char* op = "gcq::ActionMap";
  GCQ_CHECK(num_groups >= 1, op, "actions.groups must be >= 1, got " << num_groups);
  GCQ_CHECK(step >= 1, op, "actions.step must be >= 1, got " << step);
  GCQ_CHECK(!module_group.empty(), op, "no modules");
  for (size_t m = 0; m < module_group.size(); ++m)
    GCQ_CHECK(module_group[m] >= -1 && module_group[m] < num_groups, op,
              "module " << m << " is assigned to group " << module_group[m] << ", expected -1 (static) or 0.."
                        << num_groups - 1);
  GCQ_CHECK(!moves.empty(), op, "the action table is empty");
  std::map<std::vector<Move>, size_t> seen;
  for (size_t a = 0; a < moves.size(); ++a) {
    GCQ_CHECK(static_cast<int64_t>(moves[a].size()) == num_groups, op,
              "action " << a << " defines " << moves[a].size() << " moves, expected one per group (" << num_groups << ")");
    auto [it, fresh] = seen.emplace(moves[a], a);
    if (!fresh) {
      std::string row;
      for (Move mv : moves[a]) row += std::string(row.empty() ? "" : ", ") + move_name(mv);
      fail(op, "actions " + std::to_string(it->second) + " and " + std::to_string(a) + " both map to [" + row +
                   "]: the map must be injective (distinct actions, distinct moves)");
    }
  }
}

torch::Tensor ActionMap::displacements() const {
  const int64_t A = num_actions(), M = num_modules();
  auto d = torch::zeros({A, M, 2}, torch::kInt64);
  auto acc = d.accessor<int64_t, 3>();
  for (int64_t a = 0; a < A; ++a)
    for (int64_t m = 0; m < M; ++m) {
      const int64_t g = module_group[m];
      if (g < 0) continue;
      const int mv = static_cast<int>(moves[a][g]);
      acc[a][m][0] = kMoveVector[mv][0] * step;
      acc[a][m][1] = kMoveVector[mv][1] * step;
    }
  return d;
}

torch::Tensor ActionMap::cumulative_shifts(const torch::Tensor& actions_in, int64_t side) const {
  const char* op = "gcq::ActionMap::cumulative_shifts";
  GCQ_CHECK(actions_in.dim() == 2, op, "actions must be (B, T-1), got " << shape_str(actions_in.sizes()));
  GCQ_CHECK(!actions_in.is_floating_point() && actions_in.scalar_type() != torch::kBool, op,
            "actions must be integer ids, got " << dtype_str(actions_in.scalar_type()));
  auto actions = actions_in.to(torch::kCPU, torch::kInt64);
  const int64_t B = actions.size(0), T1 = actions.size(1), M = num_modules(), A = num_actions();
  if (actions.numel() > 0) {
    auto bad = (actions < 0).logical_or(actions >= A);
    if (bad.any().item<bool>()) {
      auto where = bad.nonzero()[0];
      const int64_t b = where[0].item<int64_t>(), t = where[1].item<int64_t>();
      fail(op, "action id " + std::to_string(actions[b][t].item<int64_t>()) + " at sample " + std::to_string(b) +
                   ", step " + std::to_string(t) + " is outside the action map's range [0, " + std::to_string(A) + ")");
    }
  }
  auto out = torch::zeros({B, T1 + 1, M, 2}, torch::kInt64);
  if (T1 > 0) {
    auto steps = displacements().index({actions});  // (B, T-1, M, 2)
    out.narrow(1, 1, T1).copy_(steps.cumsum(1));
  }
  return side > 0 ? out.remainder(side) : out;  // remainder is non-negative for a positive divisor
}

ActionMap action_map_from_json(const nlohmann::json& j, int64_t num_modules) {
  const char* op = "gcq::action_map";
  GCQ_CHECK(j.is_object(), op, "expected an object for 'actions', got " << j.dump());
  for (auto it = j.begin(); it != j.end(); ++it)
    GCQ_CHECK(it.key() == "groups" || it.key() == "layout" || it.key() == "static" || it.key() == "table" ||
                  it.key() == "step",
              op, "unknown key actions." << it.key() << " (known: groups, layout, static, table, step)");
  GCQ_CHECK(num_modules >= 1, op, "need at least one module, got " << num_modules);
  ActionMap map;
  map.num_groups = j.value("groups", int64_t{4});
  map.step = j.value("step", int64_t{1});
  GCQ_CHECK(map.num_groups >= 1 && map.num_groups <= 12, op, "actions.groups must be in [1, 12], got " << map.num_groups);
  const nlohmann::json layout = j.value("layout", nlohmann::json("blocks"));
  if (layout.is_array()) {
    GCQ_CHECK(static_cast<int64_t>(layout.size()) == num_modules, op,
              "actions.layout lists " << layout.size() << " modules, the latents have " << num_modules);
    GCQ_CHECK(!j.contains("static"), op, "actions.static cannot be combined with an explicit layout (use -1 entries)");
    for (const auto& g : layout) {
      GCQ_CHECK(g.is_number_integer(), op, "actions.layout entries must be integers, got " << g.dump());
      map.module_group.push_back(g.get<int64_t>());
    }
  } else {
    GCQ_CHECK(layout.is_string() && (layout == "blocks" || layout == "interleave"), op,
              "actions.layout must be \"blocks\", \"interleave\" or a list of group ids, got " << layout.dump());
    const int64_t S = j.value("static", int64_t{0});
    GCQ_CHECK(S >= 0 && S < num_modules, op,
              "actions.static must be in [0, M) = [0, " << num_modules << "), got " << S);
    const int64_t moving = num_modules - S, G = map.num_groups;
    if (layout == "blocks")
      GCQ_CHECK(moving % G == 0, op,
                "layout \"blocks\" needs the " << moving << " moving modules to split evenly into " << G << " groups");
    for (int64_t m = 0; m < S; ++m) map.module_group.push_back(-1);
    for (int64_t m = 0; m < moving; ++m) map.module_group.push_back(layout == "blocks" ? m / (moving / G) : m % G);
  }
  const nlohmann::json table = j.value("table", nlohmann::json("product"));
  if (table.is_string()) {
    GCQ_CHECK(table == "product", op, "actions.table must be \"product\" or a list of move lists, got " << table.dump());
    int64_t A = 1;
    for (int64_t g = 0; g < map.num_groups; ++g) A *= 5;
    for (int64_t a = 0; a < A; ++a) {
      std::vector<Move> row;
      for (int64_t g = 0, x = a; g < map.num_groups; ++g, x /= 5) row.push_back(static_cast<Move>(x % 5));
      map.moves.push_back(row);
    }
  } else {
    GCQ_CHECK(table.is_array(), op, "actions.table must be \"product\" or a list of move lists, got " << table.dump());
    for (size_t a = 0; a < table.size(); ++a) {
      const auto& row = table[a];
      GCQ_CHECK(row.is_array(), op, "actions.table[" << a << "] must be a list of move names, got " << row.dump());
      std::vector<Move> moves;
      for (const auto& mv : row) {
        GCQ_CHECK(mv.is_string(), op, "actions.table[" << a << "] has a non-string move " << mv.dump());
        try {
          moves.push_back(parse_move(mv.get<std::string>()));
        } catch (const Error& e) {
          fail(op, "actions.table[" + std::to_string(a) + "]: " + e.what());
        }
      }
      map.moves.push_back(moves);
    }
  }
  map.validate();
  return map;
}

std::vector<int64_t> ActionMap::moving_modules() const {
  std::vector<int64_t> m;
  for (int64_t i = 0; i < num_modules(); ++i)
    if (module_group[i] >= 0) m.push_back(i);
  return m;
}

int64_t stay_action(const torch::Tensor& disp) {
  for (int64_t a = 0; a < disp.size(0); ++a)
    if (disp[a].abs().sum().item<int64_t>() == 0) return a;
  fail("gcq plan", "the action map has no action that leaves every module in place (stay)");
}

ActionMap action_map(const ActionOptions& o, int64_t num_modules) {
  nlohmann::json j = {{"groups", o.groups}, {"layout", o.layout}, {"table", o.table}, {"step", o.step}};
  // "static" is only meaningful with a named layout; the default 0 is dropped for explicit lists.
  if (!(o.layout.is_array() && o.static_modules == 0)) j["static"] = o.static_modules;
  return action_map_from_json(j, num_modules);
}

}  // namespace gcq
