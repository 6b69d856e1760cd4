// The move-validity head: the model, its data from frozen codes, its fit and its scores.
#include "gcq/models/validity.h"

#include <cmath>
#include <iostream>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/options.h"

namespace gcq {

ValidityHeadImpl::ValidityHeadImpl(int64_t static_modules, int64_t codes, int64_t side, int64_t actions, int64_t window)
    : S_(static_modules), K_(codes), side_(side), A_(actions), window_(window) {
  const char* op = "gcq::ValidityHead";
  grid_ = static_cast<int64_t>(std::lround(std::sqrt(static_cast<double>(S_))));
  GCQ_CHECK(S_ >= 1 && grid_ * grid_ == S_, op,
            "the static modules must tile a square grid (model.static_modules a square number), got " << S_);
  GCQ_CHECK(grid_ <= side_, op, "a " << grid_ << " x " << grid_ << " grid of static modules does not fit on a torus of side " << side_);
  GCQ_CHECK(K_ == side_ * side_ && A_ >= 1, op, "expected K = side^2 codes and actions >= 1, got K " << K_ << ", side " << side_);
  GCQ_CHECK(window_ >= 1 && 2 * window_ <= side_, op,
            "the window radius must be in [1, side / 2] = [1, " << side_ / 2 << "], got " << window_);
  const int64_t W = 2 * window_;
  value_ = register_parameter("value", torch::zeros({W * W, K_, A_}));
  bias_ = register_parameter("bias", torch::zeros({A_}));
  // The signed offset of module p = (py, px) from site (t, f) on each axis, in [-side/2, side/2).
  auto sites = torch::arange(side_ * side_, torch::kInt64), p = torch::arange(S_, torch::kInt64);
  auto t = sites.div(side_, "floor").unsqueeze(1), f = sites.remainder(side_).unsqueeze(1);
  auto py = p.div(grid_, "floor").unsqueeze(0), px = p.remainder(grid_).unsqueeze(0);
  auto dy = (py - t + side_ / 2).remainder(side_) - side_ / 2, dx = (px - f + side_ / 2).remainder(side_) - side_ / 2;
  auto in = (dy >= -window_) & (dy < window_) & (dx >= -window_) & (dx < window_);
  inside_ = register_buffer("inside", in.to(torch::kFloat32));
  offset_index_ = register_buffer("offset_index", torch::where(in, (dy + window_) * W + (dx + window_), torch::zeros_like(dy)));
}

torch::Tensor ValidityHeadImpl::all_actions(const torch::Tensor& static_codes, const torch::Tensor& site) {
  const char* op = "gcq::ValidityHead";
  GCQ_CHECK(static_codes.dim() == 2 && static_codes.size(1) == S_ && site.dim() == 1 && site.size(0) == static_codes.size(0),
            op, "expected static codes (N, " << S_ << ") and sites (N), got " << shape_str(static_codes.sizes()) << " and "
                                             << shape_str(site.sizes()));
  GCQ_CHECK(static_codes.numel() == 0 || (static_codes.min().item<int64_t>() >= 0 && static_codes.max().item<int64_t>() < K_ &&
                                          site.min().item<int64_t>() >= 0 && site.max().item<int64_t>() < K_),
            op, "codes and sites must be in [0, " << K_ << ")");
  auto off = offset_index_.index_select(0, site);                                      // (N, S)
  auto v = value_.index({off, static_codes});                                          // (N, S, A)
  return (v * inside_.index_select(0, site).unsqueeze(2)).sum(1) + bias_;             // (N, A)
}

torch::Tensor ValidityHeadImpl::forward(const torch::Tensor& static_codes, const torch::Tensor& site,
                                        const torch::Tensor& action) {
  GCQ_CHECK(action.dim() == 1 && action.size(0) == site.size(0), "gcq::ValidityHead",
            "expected actions (N = " << site.size(0) << "), got " << shape_str(action.sizes()));
  return all_actions(static_codes, site).gather(1, action.unsqueeze(1)).squeeze(1);
}

ValidityData validity_data(GcqWorldModel& model, const Episodes& ep, int64_t S, bool other_frame) {
  const char* op = "gcq validity";
  GCQ_CHECK(ep.intended.defined(), op,
            "the episodes have no intended actions (a dataset folder written without intended.npy): the head learns "
            "from intended against effective actions");
  const int64_t E = ep.episodes(), L = ep.steps();
  const int64_t stay = stay_action(model->quantizer().action_map().displacements());
  std::vector<torch::Tensor> codes;
  for (int64_t e0 = 0; e0 < E; e0 += 16) {
    const int64_t b = std::min<int64_t>(16, E - e0);
    codes.push_back(frame_codes(model, ep.frames.narrow(0, e0, b).flatten(0, 1)).view({b, L, -1}));
  }
  auto c = torch::cat(codes).narrow(1, 0, L - 1);  // (E, L-1, M): the state before each step
  // With other_frame, the static codes come from the frame half an episode away: the world
  // seen with the agent elsewhere.
  auto stat = c.narrow(2, 0, S);
  if (other_frame) stat = stat.index_select(1, (torch::arange(L - 1, torch::kInt64) + (L - 1) / 2).remainder(L - 1));
  auto keep = ep.intended.reshape({-1}) != stay;  // intended moves
  return {stat.reshape({-1, S}).index({keep}), c.select(2, S).reshape({-1}).index({keep}),
          ep.intended.reshape({-1}).index({keep}), (ep.actions.reshape({-1}) != stay).index({keep}).to(torch::kFloat32)};
}

ValidityScore score_validity(ValidityHead& head, const ValidityData& d) {
  torch::NoGradGuard no_grad;
  ValidityScore s;
  s.transitions = d.site.size(0);
  if (s.transitions == 0) return s;
  const auto moves = head->forward(d.static_codes, d.site, d.action) > 0, moved = d.moved > 0.5;
  const auto said_blocked = ~moves, blocked = ~moved;
  const double hit = (said_blocked & blocked).sum().item<double>();
  s.blocked = blocked.sum().item<int64_t>();
  s.accuracy = (moves == moved).to(torch::kFloat64).mean().item<double>();
  s.blocked_precision = hit / std::max(1.0, said_blocked.sum().item<double>());
  s.blocked_recall = hit / std::max<double>(1.0, static_cast<double>(s.blocked));
  return s;
}

namespace {

Json score_json(const ValidityScore& s) {
  return {{"transitions", s.transitions}, {"blocked", s.blocked}, {"accuracy", s.accuracy},
          {"blocked_precision", s.blocked_precision}, {"blocked_recall", s.blocked_recall}};
}

}  // namespace

Json fit_validity(const std::string& run_dir, const ValidityOptions& o) {
  const char* op = "gcq validity";
  GCQ_CHECK(o.epochs >= 1 && o.batch >= 1 && o.lr >= 0 && o.window >= 0 && o.eval_episodes >= 1 && o.episodes >= 0, op,
            "--epochs, --batch and --eval-episodes must be >= 1, --lr, --window and --episodes >= 0");
  Json cfg;
  auto model = load_world_model(run_dir, &cfg, /*fitted_head=*/false);
  // The head's options as fitted are the config its file keeps.
  if (o.window > 0) cfg["validity"]["window"] = o.window;
  if (o.lr > 0) cfg["validity"]["lr"] = o.lr;
  const auto rc = run_config(cfg);
  GCQ_CHECK(rc.data.actions == "given", op,
            run_dir << " was trained without actions (data.actions none): the head learns from intended against "
                       "effective actions, which such a run has not");
  const auto dataset = make_dataset(rc);
  const int64_t S = rc.model.static_modules;
  const auto& cb = model->quantizer().codebook();
  const auto t0 = std::chrono::steady_clock::now();
  const auto all = dataset->training();
  const int64_t used = o.episodes > 0 ? std::min(o.episodes, all.episodes()) : all.episodes();
  GCQ_CHECK(o.static_from == "same" || o.static_from == "other", op,
            "--static-from must be 'same' or 'other', got '" << o.static_from << "'");
  const bool other = o.static_from == "other";
  const auto train = validity_data(model, all.slice(0, used), S, other);
  GCQ_CHECK(train.site.size(0) > 0, op, "the training episodes have no intended moves to learn from");
  const auto held = validity_data(model, dataset->heldout(false, 0, o.eval_episodes), S, other);
  const auto unseen = validity_data(model, dataset->heldout(true, 0, o.eval_episodes), S, other);
  torch::manual_seed(o.seed);
  ValidityHead head(S, cb.size(), cb.side(), static_cast<int64_t>(dataset->action_names().size()), rc.validity.window);
  torch::optim::Adam opt(head->parameters(), torch::optim::AdamOptions(rc.validity.lr));
  const int64_t N = train.site.size(0);
  for (int64_t epoch = 0; epoch < o.epochs; ++epoch) {
    const auto perm = torch::randperm(N, torch::kInt64);
    for (int64_t i = 0; i < N; i += o.batch) {
      const auto idx = perm.narrow(0, i, std::min(o.batch, N - i));
      const auto logits = head->forward(train.static_codes.index_select(0, idx), train.site.index_select(0, idx),
                                        train.action.index_select(0, idx));
      const auto loss = torch::binary_cross_entropy_with_logits(logits, train.moved.index_select(0, idx));
      opt.zero_grad();
      loss.backward();
      opt.step();
    }
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  Json out = {{"run", run_dir},
              {"episodes", used},
              {"epochs", o.epochs},
              {"static_from", o.static_from},
              {"window", rc.validity.window},
              {"seconds", seconds},
              {"training", score_json(score_validity(head, train))},
              {kHeldoutSet, score_json(score_validity(head, held))},
              {kUnseenSet, score_json(score_validity(head, unseen))},
              {"note", "intended moves only; blocked: the effective action was a stay. The head reads frozen codes."}};
  if (model->owns_validity()) {
    // The head the model trained with itself, scored on the same transitions.
    auto own = model->validity();
    out["trained_with_model"] = {{"training", score_json(score_validity(own, train))},
                                 {kHeldoutSet, score_json(score_validity(own, held))},
                                 {kUnseenSet, score_json(score_validity(own, unseen))}};
  }
  save_checkpoint(run_dir + "/validity.pt", *head, nullptr, {o.epochs, cfg, out});
  save_json(run_dir + "/validity.json", out);
  return out;
}

bool run_has_validity(const std::string& run_dir) {
  if (file_exists(run_dir + "/validity.pt")) return true;
  const std::string ckpt = run_dir + "/checkpoint.pt";
  if (!file_exists(ckpt)) return false;
  Json cfg = schema().defaults();
  schema().merge(cfg, checkpoint_config(ckpt), ckpt);
  return run_config(cfg).validity.joint;
}

ValidityHead load_validity(const std::string& run_dir, const GcqWorldModel& model) {
  const std::string path = run_dir + "/validity.pt";
  GCQ_CHECK(file_exists(path), "gcq::load_validity", path << ": no move-validity head (fit one with: gcq validity --run " << run_dir << ")");
  const auto& q = model->quantizer();
  const int64_t S = q.action_map().num_modules() - static_cast<int64_t>(q.action_map().moving_modules().size());
  Json cfg = schema().defaults();
  schema().merge(cfg, checkpoint_config(path), path);
  ValidityHead head(S, q.codebook().size(), q.codebook().side(), q.action_map().num_actions(),
                    run_config(cfg).validity.window);
  load_checkpoint(path, *head, nullptr);
  head->eval();
  return head;
}

}  // namespace gcq
