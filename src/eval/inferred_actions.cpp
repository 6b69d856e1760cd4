// Inferred actions against the true ones, and a dataset seen through the model's action ids.
#include "gcq/eval/inferred_actions.h"

#include "gcq/core/common.h"
#include "gcq/core/io.h"

#include <functional>

namespace gcq {

torch::Tensor infer_episode_actions(WorldModel& model, const torch::Tensor& frames, int64_t clip, int64_t batch) {
  const char* op = "gcq::infer_episode_actions";
  GCQ_CHECK(frames.dim() == 5, op, "frames must be (E, L, H, W, C), got " << shape_str(frames.sizes()));
  GCQ_CHECK(clip >= 2 && batch >= 1, op, "clip must be >= 2 and batch >= 1, got " << clip << " and " << batch);
  torch::NoGradGuard no_grad;
  model.module().eval();
  const int64_t E = frames.size(0), L = frames.size(1);
  auto out = torch::zeros({E, std::max<int64_t>(L - 1, 0)}, torch::kInt64);
  // Window w covers frames [w (clip - 1), w (clip - 1) + clip); the last one ends at frame L - 1.
  std::vector<std::pair<int64_t, int64_t>> windows;  // (episode, first frame)
  for (int64_t e = 0; e < E; ++e)
    for (int64_t f = 0; f < L - 1; f += clip - 1) windows.push_back({e, std::min(f, std::max<int64_t>(L - clip, 0))});
  const int64_t T = std::min(clip, L);
  for (size_t w0 = 0; w0 < windows.size(); w0 += static_cast<size_t>(batch)) {
    const size_t w1 = std::min(windows.size(), w0 + static_cast<size_t>(batch));
    std::vector<torch::Tensor> clips;
    for (size_t w = w0; w < w1; ++w) clips.push_back(frames[windows[w].first].narrow(0, windows[w].second, T));
    const auto x = to_chw(torch::stack(clips));
    const auto actions = model.infer_actions(x).cpu();  // (n, T-1)
    for (size_t w = w0; w < w1; ++w)
      out[windows[w].first].narrow(0, windows[w].second, T - 1).copy_(actions[static_cast<int64_t>(w - w0)]);
  }
  return out;
}

Json InferredActions::to_json(const std::vector<std::string>& action_names) const {
  Json map = Json::object();
  for (size_t a = 0; a < relabelling.map.size(); ++a)
    map[a < action_names.size() ? action_names[a] : std::to_string(a)] = relabelling.map[a];
  std::vector<std::vector<int64_t>> confusion;
  const auto c = relabelling.confusion;
  for (int64_t i = 0; i < c.size(0); ++i) {
    confusion.emplace_back();
    for (int64_t j = 0; j < c.size(1); ++j) confusion.back().push_back(c[i][j].item<int64_t>());
  }
  return {{"heldout_episodes", heldout},
          {"unseen_worlds", unseen},
          {"steps", {{"heldout_episodes", steps_heldout}, {"unseen_worlds", steps_unseen}}},
          {"relabelling", map},
          {"confusion_heldout", confusion},
          {"note",
           "effective actions inferred from the frames alone, right after the best one-to-one relabelling of the model's "
           "action ids (found on the held-out episodes, applied to both sets); relabelling: true action -> model's id; "
           "confusion: rows true, columns model's id"}};
}

InferredActions score_inferred_actions(WorldModel& model, const Dataset& dataset, int64_t clip, int64_t steps,
                                       int64_t episodes, int64_t batch) {
  const int64_t A = static_cast<int64_t>(dataset.action_names().size());
  InferredActions out;
  const auto held = dataset.heldout(false, steps, episodes);
  const auto inferred = infer_episode_actions(model, held.frames, clip, batch);
  out.relabelling = best_relabelling(held.actions, inferred, A);
  out.heldout = out.relabelling.accuracy;
  out.steps_heldout = held.actions.numel();
  const auto unseen = dataset.heldout(true, steps, episodes);
  const auto map = torch::tensor(out.relabelling.map, torch::kInt64);
  const auto u = infer_episode_actions(model, unseen.frames, clip, batch);
  out.unseen = map.index({unseen.actions}).eq(u).to(torch::kFloat64).mean().item<double>();
  out.steps_unseen = unseen.actions.numel();
  return out;
}

namespace {

// A dataset whose episodes' actions are given otherwise (`view` makes them); the rest is the
// base dataset's.
class ActionView : public Dataset {
 public:
  using View = std::function<Episodes(Episodes)>;
  ActionView(std::unique_ptr<Dataset> base, std::vector<std::string> names, std::vector<std::vector<std::string>> moves,
             View view)
      : base_(std::move(base)), names_(std::move(names)), moves_(std::move(moves)), view_(std::move(view)) {}
  std::string name() const override { return base_->name(); }
  int64_t image() const override { return base_->image(); }
  int64_t image_width() const override { return base_->image_width(); }
  int64_t channels() const override { return base_->channels(); }
  bool is_static() const override { return base_->is_static(); }
  std::vector<std::string> action_names() const override { return names_; }
  std::vector<std::vector<std::string>> action_moves() const override { return moves_; }
  Episodes training() const override { return view_(base_->training()); }
  Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const override {
    return view_(base_->heldout(unseen, steps, episodes, draw));
  }
  std::vector<std::string> frame_metrics() const override { return base_->frame_metrics(); }
  std::map<std::string, torch::Tensor> score(const torch::Tensor& frames, const torch::Tensor& truth,
                                             const torch::Tensor& state) const override {
    return base_->score(frames, truth, state);
  }
  std::string frame_metrics_help() const override { return base_->frame_metrics_help(); }
  int64_t patch_phase(int64_t patch) const override { return base_->patch_phase(patch); }
  int64_t turn_period() const override { return base_->turn_period(); }
  // The base dataset reads only the episodes' frames and state; the turn's own actions are viewed.
  Episodes full_turn(const Episodes& from, int64_t frame) const override { return view_(base_->full_turn(from, frame)); }
  // Planning acts in the dataset's own action ids: not through a view.
  std::unique_ptr<Environment> environment() const override { return nullptr; }

 private:
  std::unique_ptr<Dataset> base_;
  std::vector<std::string> names_;
  std::vector<std::vector<std::string>> moves_;
  View view_;
};

}  // namespace

std::unique_ptr<Dataset> relabelled_dataset(std::unique_ptr<Dataset> dataset, std::vector<int64_t> map) {
  const auto names = dataset->action_names();
  const auto moves = dataset->action_moves();
  GCQ_CHECK(map.size() == names.size(), "gcq::relabelled_dataset",
            "the relabelling has " << map.size() << " ids, dataset '" << dataset->name() << "' " << names.size() << " actions");
  // Action id i of the view is the true action whose model id is i.
  std::vector<std::string> vnames(names.size());
  std::vector<std::vector<std::string>> vmoves(moves.size());
  for (size_t a = 0; a < map.size(); ++a) {
    vnames[static_cast<size_t>(map[a])] = names[a];
    vmoves[static_cast<size_t>(map[a])] = moves[a];
  }
  const auto ids = torch::tensor(map, torch::kInt64);
  return std::make_unique<ActionView>(std::move(dataset), vnames, vmoves, [ids](Episodes e) {
    if (e.actions.defined()) e.actions = ids.index({e.actions});
    if (e.intended.defined()) e.intended = ids.index({e.intended});
    return e;
  });
}

std::unique_ptr<Dataset> inferring_dataset(std::unique_ptr<Dataset> dataset, WorldModel& model, int64_t clip,
                                           int64_t batch) {
  const auto names = dataset->action_names();
  const auto moves = dataset->action_moves();
  return std::make_unique<ActionView>(std::move(dataset), names, moves, [&model, clip, batch](Episodes e) {
    if (!e.actions.defined() && e.steps() > 1) e.actions = infer_episode_actions(model, e.frames, clip, batch);
    return e;
  });
}

}  // namespace gcq
