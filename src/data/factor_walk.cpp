// Factor-walk datasets (data/factor_walk.h): the walk, the worlds and their unseen split,
// the strict factor metrics and the episode folder, for any spec and image source; the
// file-backed image source's resize and cache.
#include "gcq/data/factor_walk.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <map>
#include <random>

#include "gcq/core/common.h"
#include "gcq/data/draws.h"
#include "gcq/data/episodes.h"

namespace gcq {

// ---------------------------------------------------------------------------- images

void area_resize(const uint8_t* src, int64_t H, uint8_t* dst, int64_t S) {
  if (S == H) {
    std::memcpy(dst, src, static_cast<size_t>(H * H * 3));
    return;
  }
  // Output index o covers source [o * H / S, (o + 1) * H / S): each source pixel's covered
  // length, the same along rows and columns.
  const double span = static_cast<double>(H) / static_cast<double>(S);
  std::vector<std::vector<std::pair<int64_t, double>>> cover(static_cast<size_t>(S));
  for (int64_t o = 0; o < S; ++o) {
    const double lo = o * span, hi = (o + 1) * span;
    for (int64_t i = static_cast<int64_t>(std::floor(lo)); i < H && i < hi; ++i) {
      const double w = std::min<double>(hi, i + 1) - std::max<double>(lo, i);
      if (w > 0) cover[static_cast<size_t>(o)].push_back({i, w});
    }
  }
  const double area = span * span;
  for (int64_t y = 0; y < S; ++y)
    for (int64_t x = 0; x < S; ++x)
      for (int64_t c = 0; c < 3; ++c) {
        double sum = 0;
        for (const auto& [i, wy] : cover[static_cast<size_t>(y)])
          for (const auto& [j, wx] : cover[static_cast<size_t>(x)]) sum += wy * wx * src[(i * H + j) * 3 + c];
        dst[(y * S + x) * 3 + c] = static_cast<uint8_t>(std::clamp<long>(std::lround(sum / area), 0, 255));
      }
}

int64_t factor_count(const std::vector<int64_t>& sizes, const char* op, const std::string& where) {
  int64_t n = 1;
  for (const int64_t s : sizes) {
    GCQ_CHECK(s >= 1 && n <= (int64_t{1} << 62) / s, op,
              where << ": factor sizes " << shape_str(sizes) << " are not a valid grid (each >= 1, product < 2^62)");
    n *= s;
  }
  return n;
}

FileFactorImages::FileFactorImages(std::vector<int64_t> sizes, int64_t H, int64_t S)
    : sizes_(std::move(sizes)), H_(H), S_(S), raw_(static_cast<size_t>(H * H * 3)) {}

void FileFactorImages::image(const int64_t* f, uint8_t* dst) const {
  int64_t index = 0;
  for (size_t k = 0; k < sizes_.size(); ++k) {
    GCQ_CHECK(f[k] >= 0 && f[k] < sizes_[k], "gcq::FileFactorImages",
              "factor " << k << " value " << f[k] << " outside [0, " << sizes_[k] << ")");
    index = index * sizes_[k] + f[k];
  }
  const size_t bytes = static_cast<size_t>(S_ * S_ * 3);
  std::lock_guard<std::mutex> lock(mutex_);
  if (const auto it = cache_.find(index); it != cache_.end()) {
    std::memcpy(dst, it->second.data(), bytes);
    return;
  }
  read(index, raw_.data());
  area_resize(raw_.data(), H_, dst, S_);
  if (cached_bytes_ + bytes > kCacheBytes) cache_.clear(), cached_bytes_ = 0;
  cache_.emplace(index, std::vector<uint8_t>(dst, dst + bytes));
  cached_bytes_ += bytes;
}

// ---------------------------------------------------------------------------- the spec

std::vector<std::string> FactorWalkSpec::action_names() const {
  std::vector<std::string> out = {"stay"};
  for (const auto& g : groups)
    for (int axis = 0; axis < 2; ++axis)
      for (const char* sign : {"+", "-"}) out.push_back(factors[static_cast<size_t>(g[axis])] + sign);
  return out;
}

std::vector<std::vector<std::string>> FactorWalkSpec::action_moves() const {
  const size_t G = groups.size();
  std::vector<std::vector<std::string>> out = {std::vector<std::string>(G, "stay")};
  for (size_t g = 0; g < G; ++g)
    for (const char* move : {"+theta", "-theta", "+phi", "-phi"}) {
      out.push_back(std::vector<std::string>(G, "stay"));
      out.back()[g] = move;
    }
  return out;
}

std::vector<int> FactorWalkSpec::walked() const {
  std::vector<int> out;
  for (const auto& g : groups) out.insert(out.end(), {g[0], g[1]});
  return out;
}

bool FactorWalkSpec::step_open(const int64_t* f, int a) const {
  GCQ_CHECK(a >= 0 && a < actions(), "gcq " + name, "action " << a << " is outside [0, " << actions() << ")");
  if (a == 0) return true;
  const int k = groups[static_cast<size_t>((a - 1) / 4)][((a - 1) % 4) / 2];
  if (periodic[static_cast<size_t>(k)]) return true;
  const int64_t v = f[k] + ((a - 1) % 2 == 0 ? 1 : -1);
  return v >= 0 && v < sizes[static_cast<size_t>(k)];
}

void FactorWalkSpec::step(int64_t* f, int a) const {
  if (a == 0 || !step_open(f, a)) return;
  const int k = groups[static_cast<size_t>((a - 1) / 4)][((a - 1) % 4) / 2];
  const int64_t n = sizes[static_cast<size_t>(k)];
  f[k] = ((f[k] + ((a - 1) % 2 == 0 ? 1 : -1)) % n + n) % n;
}

void FactorWalkSpec::check() const {
  const char* op = "gcq::FactorWalkSpec";
  const size_t F = factors.size();
  GCQ_CHECK(F >= 1 && sizes.size() == F && periodic.size() == F && !groups.empty() && unseen, op,
            name << ": a spec needs F names, sizes and periodic flags, action groups and an unseen rule");
  std::vector<int> uses(F, 0);
  for (const auto& g : groups)
    for (int k : g) {
      GCQ_CHECK(k >= 0 && static_cast<size_t>(k) < F, op, name << ": walked factor " << k << " out of range");
      ++uses[static_cast<size_t>(k)];
    }
  for (int k : world) {
    GCQ_CHECK(k >= 0 && static_cast<size_t>(k) < F, op, name << ": world factor " << k << " out of range");
    ++uses[static_cast<size_t>(k)];
  }
  for (size_t k = 0; k < F; ++k) {
    GCQ_CHECK(uses[k] == 1, op, name << ": factor '" << factors[k] << "' must be walked or a world factor, once");
    GCQ_CHECK(sizes[k] >= 1, op, name << ": factor '" << factors[k] << "' has " << sizes[k] << " values");
  }
}

uint64_t factor_walk_seed(uint64_t dataset_seed, uint64_t stream, int64_t world, int64_t episode) {
  return episode_seed(0xD1B54A32D192ED03ull, 7, dataset_seed, stream, world, episode);
}

// ---------------------------------------------------------------------------- the dataset

namespace {

class FactorWalkData : public Dataset {
 public:
  FactorWalkData(FactorWalkSpec spec, std::shared_ptr<const FactorImages> images, const DataOptions& o)
      : spec_(std::move(spec)), images_(std::move(images)), options_(o), walked_(spec_.walked()) {
    spec_.check();
    GCQ_CHECK(images_, "gcq " + spec_.name, "no image source");
    // Every world, in C order of the world factors, to its side of the split.
    std::vector<int64_t> w(spec_.world.size(), 0);
    for (bool more = true; more;) {
      (spec_.unseen(w, spec_.sizes) ? unseen_ : training_).push_back(w);
      more = false;
      for (size_t i = w.size(); i-- > 0;) {
        if (++w[i] < spec_.sizes[static_cast<size_t>(spec_.world[i])]) {
          more = true;
          break;
        }
        w[i] = 0;
      }
    }
    GCQ_CHECK(!training_.empty() && !unseen_.empty(), "gcq " + spec_.name,
              "factor sizes " << shape_str(spec_.sizes) << " give " << training_.size() << " training and "
                              << unseen_.size() << " unseen worlds; the split needs at least one of each");
  }

  std::string name() const override { return spec_.name; }
  int64_t image() const override { return options_.image; }
  int64_t channels() const override { return 3; }
  std::vector<std::string> action_names() const override { return spec_.action_names(); }
  std::vector<std::vector<std::string>> action_moves() const override { return spec_.action_moves(); }
  Episodes training() const override {
    std::vector<std::vector<int64_t>> worlds;
    for (const auto& w : training_)
      for (int64_t k = 0; k < options_.episodes_per_world; ++k) worlds.push_back(w);
    return walks(worlds, options_.steps, 0);
  }
  Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const override {
    const auto& pool = unseen ? unseen_ : training_;
    std::vector<std::vector<int64_t>> worlds;
    for (int64_t e = 0; e < episodes; ++e) worlds.push_back(pool[static_cast<size_t>(e) % pool.size()]);
    return walks(worlds, steps > 0 ? steps : options_.steps, 1 + static_cast<uint64_t>(draw));
  }
  std::vector<std::string> frame_metrics() const override { return {"factors_accuracy", spec_.group_metric}; }
  std::map<std::string, torch::Tensor> score(const torch::Tensor& frames, const torch::Tensor& truth,
                                             const torch::Tensor& state) const override {
    const int64_t S = options_.image, F = static_cast<int64_t>(spec_.factors.size());
    GCQ_CHECK(frames.dim() == 5 && frames.sizes() == truth.sizes() && frames.size(2) == S && state.dim() == 3 &&
                  state.size(2) == F && state.size(0) == frames.size(0) && state.size(1) == frames.size(1),
              "gcq::" + spec_.name + " score",
              "expected frames and truth (n, T, " << S << ", " << S << ", 3) and state (n, T, " << F << "), got "
                                                  << shape_str(frames.sizes()) << " and " << shape_str(state.sizes()));
    const int64_t n = frames.size(0) * frames.size(1);
    auto f = (frames.scalar_type() == torch::kUInt8 ? frames.to(torch::kFloat32).div(255.0)
                                                    : frames.to(torch::kFloat32).clamp(0, 1))
                 .reshape({n, -1})
                 .contiguous();
    auto st = state.reshape({n, F}).to(torch::kInt64).contiguous();
    auto all = torch::zeros({n}, torch::kFloat64), group = torch::zeros({n}, torch::kFloat64);
    std::vector<uint8_t> buf(static_cast<size_t>(S * S * 3));
    const float* fp = f.data_ptr<float>();
    const int64_t* sp = st.data_ptr<int64_t>();
    const size_t W = walked_.size();
    std::vector<char> right(W);
    for (int64_t i = 0; i < n; ++i) {
      std::vector<int64_t> truth_f(sp + i * F, sp + (i + 1) * F);
      auto distance = [&](const std::vector<int64_t>& g) {
        images_->image(g.data(), buf.data());
        double d = 0;
        for (int64_t p = 0; p < S * S * 3; ++p) {
          const double e = fp[i * S * S * 3 + p] - buf[static_cast<size_t>(p)] / 255.0;
          d += e * e;
        }
        return d;
      };
      const double own = distance(truth_f);
      for (size_t j = 0; j < W; ++j) {
        const int k = walked_[j];
        right[j] = true;
        for (int64_t v = 0; v < spec_.sizes[static_cast<size_t>(k)] && right[j]; ++v) {
          if (v == truth_f[static_cast<size_t>(k)]) continue;
          auto g = truth_f;
          g[static_cast<size_t>(k)] = v;
          right[j] = own <= distance(g) + 1e-9;
        }
      }
      all[i] = std::all_of(right.begin(), right.end(), [](char r) { return r != 0; }) ? 1.0 : 0.0;
      group[i] = right[0] && right[1] ? 1.0 : 0.0;
    }
    return {{"factors_accuracy", all.view({frames.size(0), frames.size(1)})},
            {spec_.group_metric, group.view({frames.size(0), frames.size(1)})}};
  }
  // An episode folder: the training episodes, then episodes_per_world of each unseen world;
  // world ids put the unseen worlds last (data.heldout_worlds <their count> reproduces the
  // split).
  std::string save(const std::string& dir) const override {
    const auto train = training();
    const auto unseen =
        heldout(true, options_.steps, options_.episodes_per_world * static_cast<int64_t>(unseen_.size()), 0);
    auto ids = [&](const Episodes& e, bool is_unseen) {
      const auto& pool = is_unseen ? unseen_ : training_;
      auto out = torch::empty({e.episodes()}, torch::kInt64);
      for (int64_t i = 0; i < e.episodes(); ++i) {
        std::vector<int64_t> w;
        for (int k : spec_.world) w.push_back(e.state[i][0][k].item<int64_t>());
        const auto at = std::find(pool.begin(), pool.end(), w) - pool.begin();
        out[i] = (is_unseen ? static_cast<int64_t>(training_.size()) : 0) + at;
      }
      return out;
    };
    return save_dataset_folder(*this, dir, train, ids(train, false), unseen, ids(unseen, true), spec_.factors);
  }
  std::string frame_metrics_help() const override { return spec_.metrics_help; }

 private:
  // One factor walk per entry of `worlds` (world-factor values), from `stream`'s seeds.
  Episodes walks(const std::vector<std::vector<int64_t>>& worlds, int64_t L, uint64_t stream) const {
    const int64_t E = static_cast<int64_t>(worlds.size()), S = options_.image;
    const int64_t F = static_cast<int64_t>(spec_.factors.size());
    const int A = spec_.actions();
    Episodes out;
    out.frames = torch::empty({E, L, S, S, 3}, torch::kUInt8);
    out.actions = torch::empty({E, L - 1}, torch::kInt64);
    out.intended = torch::empty({E, L - 1}, torch::kInt64);
    out.state = torch::empty({E, L, F}, torch::kInt64);
    auto* frames = out.frames.data_ptr<uint8_t>();
    auto* act = out.actions.data_ptr<int64_t>();
    auto* want = out.intended.data_ptr<int64_t>();
    auto* st = out.state.data_ptr<int64_t>();
    std::map<int64_t, int64_t> seen;
    std::vector<int64_t> f(static_cast<size_t>(F));
    for (int64_t e = 0; e < E; ++e) {
      const auto& w = worlds[static_cast<size_t>(e)];
      int64_t world = 0;
      std::fill(f.begin(), f.end(), 0);
      for (size_t i = 0; i < w.size(); ++i) {
        const int k = spec_.world[i];
        world = world * spec_.sizes[static_cast<size_t>(k)] + w[i];
        f[static_cast<size_t>(k)] = w[i];
      }
      std::mt19937_64 rng(factor_walk_seed(static_cast<uint64_t>(options_.seed), stream, world, seen[world]++));
      for (int k : walked_)
        f[static_cast<size_t>(k)] =
            static_cast<int64_t>(draw_below(rng, static_cast<uint64_t>(spec_.sizes[static_cast<size_t>(k)])));
      int previous = 0;
      for (int64_t t = 0; t < L; ++t) {
        images_->image(f.data(), frames + (e * L + t) * S * S * 3);
        std::copy(f.begin(), f.end(), st + (e * L + t) * F);
        if (t + 1 == L) break;
        const int a = draw_walk_action(rng, options_.stay_prob, options_.momentum, previous, A,
                                       [&](int b) { return spec_.step_open(f.data(), b); });
        const int eff = spec_.step_open(f.data(), a) ? a : 0;
        want[e * (L - 1) + t] = a;
        act[e * (L - 1) + t] = eff;
        spec_.step(f.data(), eff);
        previous = eff;
      }
    }
    return out;
  }

  FactorWalkSpec spec_;
  std::shared_ptr<const FactorImages> images_;
  DataOptions options_;
  std::vector<int> walked_;
  std::vector<std::vector<int64_t>> training_, unseen_;
};

}  // namespace

std::unique_ptr<Dataset> make_factor_walk_data(FactorWalkSpec spec, std::shared_ptr<const FactorImages> images,
                                               const DataOptions& options) {
  return std::make_unique<FactorWalkData>(std::move(spec), std::move(images), options);
}

}  // namespace gcq
