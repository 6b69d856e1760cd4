// The episode folder format and the dataset that reads it (data.name episodes).
#include "gcq/data/episodes.h"

#include <filesystem>
#include <map>
#include <mutex>
#include <set>
#include <sstream>

#include "gcq/cann/codebook.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"

namespace gcq {

namespace {

constexpr const char* kFormat = "gcq-episodes";
constexpr int kVersion = 1;

std::vector<std::string> strings(const Json& j, const std::string& where) {
  GCQ_CHECK(j.is_array(), "gcq episodes", where << ": expected a list of strings, got " << j.dump());
  std::vector<std::string> out;
  for (const auto& x : j) {
    GCQ_CHECK(x.is_string(), "gcq episodes", where << ": expected a list of strings, got " << j.dump());
    out.push_back(x.get<std::string>());
  }
  return out;
}

bool all_stay(const std::vector<std::string>& moves) {
  for (const auto& m : moves)
    if (m != "stay") return false;
  return true;
}

// Checks names and moves: A >= 1 actions, each with G >= 1 known moves, and a stay.
void check_actions(const EpisodeFolder& f, const std::string& where) {
  const char* op = "gcq episodes";
  GCQ_CHECK(!f.actions.empty() && f.actions.size() == f.moves.size(), op,
            where << ": 'actions' (" << f.actions.size() << " names) and 'moves' (" << f.moves.size()
                  << " rows) must give one row of moves per action");
  bool stay = false;
  for (size_t a = 0; a < f.moves.size(); ++a) {
    GCQ_CHECK(!f.moves[a].empty() && f.moves[a].size() == f.moves[0].size(), op,
              where << ": moves of action " << a << " ('" << f.actions[a] << "'): " << f.moves[a].size()
                    << " moves, expected one per action group (" << f.moves[0].size() << ")");
    for (const auto& m : f.moves[a]) {
      try {
        parse_move(m);
      } catch (const Error&) {
        fail(op, where + ": action " + std::to_string(a) + " ('" + f.actions[a] + "') has move '" + m +
                     "'; expected stay, +theta, -theta, +phi or -phi");
      }
    }
    stay |= all_stay(f.moves[a]);
  }
  GCQ_CHECK(stay, op, where << ": no action stays (all its moves \"stay\"): a blocked move needs one");
}

int64_t stay_of(const EpisodeFolder& f) {
  for (size_t a = 0; a < f.moves.size(); ++a)
    if (all_stay(f.moves[a])) return static_cast<int64_t>(a);
  return 0;
}

}  // namespace

std::string frame_file(const std::string& dir, int64_t e, int64_t t, const std::string& ext) {
  char name[64];
  std::snprintf(name, sizeof name, "/frames/%06lld/%04lld.", static_cast<long long>(e), static_cast<long long>(t));
  return dir + name + ext;
}

void save_episode_folder(const std::string& dir, const EpisodeFolder& f, const std::string& frame_files) {
  const char* op = "gcq::save_episode_folder";
  GCQ_CHECK(frame_files == "npy" || frame_files == "png", op,
            "frame files '" << frame_files << "', expected npy or png");
  check_actions(f, "the dataset's actions");
  const auto& ep = f.episodes;
  GCQ_CHECK(ep.frames.defined() && ep.frames.dim() == 5 && ep.frames.size(4) == 3, op,
            "frames must be uint8 (E, L, H, W, 3), got " << shape_str(ep.frames.sizes()));
  const int64_t E = ep.episodes(), L = ep.steps(), H = ep.frames.size(2), W = ep.frames.size(3);
  const auto S = static_cast<int64_t>(f.state_names.size());
  make_dirs(dir);
  const std::string meta_path = dir + "/meta.json";
  std::error_code ec;
  std::filesystem::remove(meta_path, ec);
  GCQ_CHECK(!ec, op, meta_path << ": cannot remove the old file: " << ec.message());
  // The other form of the frames goes, so that the folder holds one.
  if (frame_files == "npy") {
    std::filesystem::remove_all(dir + "/frames", ec);
    save_npy(dir + "/frames.npy", ep.frames.contiguous());
  } else {
    std::filesystem::remove(dir + "/frames.npy", ec);
    for (int64_t e = 0; e < E; ++e) {
      make_dirs(std::filesystem::path(frame_file(dir, e, 0, "png")).parent_path().string());
      for (int64_t t = 0; t < L; ++t) save_png(frame_file(dir, e, t, "png"), ep.frames[e][t]);
    }
  }
  if (ep.actions.defined()) save_npy(dir + "/actions.npy", ep.actions.contiguous());
  if (ep.intended.defined()) save_npy(dir + "/intended.npy", ep.intended.contiguous());
  if (f.worlds.defined()) save_npy(dir + "/worlds.npy", f.worlds.contiguous());
  if (S > 0) save_npy(dir + "/state.npy", ep.state.contiguous());
  Json meta = {{"format", kFormat}, {"version", kVersion}, {"name", f.name},           {"episodes", E},
               {"frames", L},        {"image", H},           {"actions", f.actions},  {"moves", f.moves},
               {"state", f.state_names}};
  if (W != H) meta["image_width"] = W;
  if (frame_files != "npy") meta["frame_files"] = frame_files;
  save_json(meta_path, meta);
}

EpisodeFolder load_episode_folder(const std::string& dir) {
  const char* op = "gcq episodes";
  GCQ_CHECK(!dir.empty(), op, "data.dir: the episode folder to read is not set");
  const std::string meta_path = dir + "/meta.json";
  GCQ_CHECK(file_exists(meta_path), op,
            meta_path << ": missing; " << dir << " is not an episode folder (docs/datasets.md), or its save was interrupted");
  const auto meta = load_json(meta_path);
  GCQ_CHECK(meta.is_object() && meta.contains("format") && meta["format"] == kFormat, op,
            meta_path << ": not an episode folder's description (expected \"format\": \"" << kFormat << "\")");
  GCQ_CHECK(meta.contains("version") && meta["version"] == kVersion, op,
            meta_path << ": format version " << (meta.contains("version") ? meta["version"].dump() : "missing")
                      << ", this gcq reads version " << kVersion);
  for (const char* key : {"episodes", "frames", "image", "actions", "moves"})
    GCQ_CHECK(meta.contains(key), op, meta_path << ": missing key '" << key << "'");
  auto count = [&](const char* key, int64_t lo) {
    const auto& v = meta[key];
    GCQ_CHECK(v.is_number_integer() && v.get<int64_t>() >= lo, op,
              meta_path << ": '" << key << "' must be an integer >= " << lo << ", got " << v.dump());
    return v.get<int64_t>();
  };
  const int64_t E = count("episodes", 1), L = count("frames", 2), H = count("image", 8);
  const int64_t W = meta.contains("image_width") ? count("image_width", 8) : H;  // square frames without it
  EpisodeFolder f;
  if (meta.contains("name")) {
    GCQ_CHECK(meta["name"].is_string(), op, meta_path << ": 'name' must be a string, got " << meta["name"].dump());
    f.name = meta["name"].get<std::string>();
  }
  f.actions = strings(meta["actions"], meta_path + ": 'actions'");
  GCQ_CHECK(meta["moves"].is_array(), op, meta_path << ": 'moves' must be a list of move lists, got " << meta["moves"].dump());
  for (size_t a = 0; a < meta["moves"].size(); ++a)
    f.moves.push_back(strings(meta["moves"][a], meta_path + ": 'moves'[" + std::to_string(a) + "]"));
  if (meta.contains("state")) f.state_names = strings(meta["state"], meta_path + ": 'state'");
  check_actions(f, meta_path);
  const auto A = static_cast<int64_t>(f.actions.size()), S = static_cast<int64_t>(f.state_names.size());
  const std::string why = "meta.json: " + std::to_string(E) + " episodes of " + std::to_string(L) + " frames of " +
                          std::to_string(W) + "x" + std::to_string(H);
  const std::string why_p = "(" + why + ")";
  auto array = [&](const std::string& file, bool required) {
    const auto path = dir + "/" + file;
    if (!file_exists(path)) {
      GCQ_CHECK(!required, op, path << ": missing; an episode folder has frames.npy (and actions.npy, unless it trains with data.actions none)");
      return torch::Tensor();
    }
    return load_npy(path);
  };
  auto& ep = f.episodes;
  const auto& files = meta.contains("frame_files") ? meta["frame_files"] : Json("npy");
  GCQ_CHECK(files == "npy" || files == "png" || files == "jpg", op,
            meta_path << ": 'frame_files' must be \"npy\", \"png\" or \"jpg\", got " << files.dump());
  if (files == "npy") {
    ep.frames = array("frames.npy", true);
    check_array(op, dir + "/frames.npy", ep.frames, torch::kUInt8, {E, L, H, W, 3}, why_p);
  } else {
    // Frames are read before the array that holds them is made: meta.json's counts alone
    // allocate nothing.
    std::vector<torch::Tensor> frames;
    for (int64_t e = 0; e < E; ++e)
      for (int64_t t = 0; t < L; ++t) {
        const auto path = frame_file(dir, e, t, files.get<std::string>());
        GCQ_CHECK(file_exists(path), op,
                  path << ": missing; meta.json's frame_files " << files.dump() << " needs a file per frame " << why_p);
        const auto img = load_image(path);
        GCQ_CHECK(img.size(0) == H && img.size(1) == W, op,
                  path << ": " << img.size(1) << "x" << img.size(0) << " pixels, expected " << W << "x" << H << " "
                       << why_p);
        frames.push_back(to_rgb8(img));
      }
    ep.frames = torch::stack(frames).view({E, L, H, W, 3});
  }
  // Without actions.npy the folder's episodes have no actions: training infers them (data.actions none).
  ep.actions = array("actions.npy", false);
  if (ep.actions.defined()) check_array(op, dir + "/actions.npy", ep.actions, torch::kInt64, {E, L - 1}, why_p);
  auto in_range = [&](const torch::Tensor& a, const std::string& path) {
    const auto bad = (a < 0) | (a >= A);
    if (!bad.any().item<bool>()) return;
    const auto at = bad.flatten().nonzero()[0].item<int64_t>();
    fail(op, path + ": episode " + std::to_string(at / (L - 1)) + ", step " + std::to_string(at % (L - 1)) + ": action " +
                 std::to_string(a.flatten()[at].item<int64_t>()) + " is outside the " + std::to_string(A) +
                 " actions meta.json names");
  };
  if (ep.actions.defined()) in_range(ep.actions, dir + "/actions.npy");
  ep.intended = array("intended.npy", false);
  GCQ_CHECK(!ep.intended.defined() || ep.actions.defined(), op,
            dir << "/intended.npy: the folder has intended actions but no actions.npy (the effective ones) beside them");
  if (ep.intended.defined()) {
    check_array(op, dir + "/intended.npy", ep.intended, torch::kInt64, {E, L - 1}, why_p);
    in_range(ep.intended, dir + "/intended.npy");
    const auto bad = (ep.actions != ep.intended) & (ep.actions != stay_of(f));
    if (bad.any().item<bool>()) {
      const auto at = bad.flatten().nonzero()[0].item<int64_t>();
      fail(op, dir + "/actions.npy: episode " + std::to_string(at / (L - 1)) + ", step " + std::to_string(at % (L - 1)) +
                   ": effective action " + std::to_string(ep.actions.flatten()[at].item<int64_t>()) +
                   " is neither the intended action " + std::to_string(ep.intended.flatten()[at].item<int64_t>()) +
                   " (intended.npy) nor the stay (" + std::to_string(stay_of(f)) + ")");
    }
  }
  f.worlds = array("worlds.npy", false);
  if (f.worlds.defined()) check_array(op, dir + "/worlds.npy", f.worlds, torch::kInt64, {E}, why_p);
  else f.worlds = torch::arange(E, torch::kInt64);
  ep.state = array("state.npy", false);
  if (ep.state.defined()) {
    check_array(op, dir + "/state.npy", ep.state, torch::kInt64, {E, L, S},
                "(" + why + ", and the " + std::to_string(S) + " state names)");
  } else {
    GCQ_CHECK(S == 0, op, dir << "/state.npy: missing, but meta.json names " << S << " state values");
    ep.state = torch::zeros({E, L, 0}, torch::kInt64);
  }
  return f;
}

std::string describe_episode_folder(const EpisodeFolder& f, const std::string& dir) {
  const auto worlds = std::get<0>(torch::_unique(f.worlds)).numel();
  std::ostringstream os;
  os << "wrote " << f.episodes.episodes() << " episodes of " << f.episodes.steps() << " frames (" << worlds
     << " worlds, " << f.actions.size() << " actions, " << f.moves[0].size() << " action group"
     << (f.moves[0].size() == 1 ? "" : "s") << ") -> " << dir;
  return os.str();
}

std::string save_dataset_folder(const Dataset& ds, const std::string& dir, const Episodes& train,
                                const torch::Tensor& train_worlds, const Episodes& unseen,
                                const torch::Tensor& unseen_worlds, std::vector<std::string> state_names,
                                const std::string& frame_files) {
  GCQ_CHECK(train_worlds.max().item<int64_t>() < unseen_worlds.min().item<int64_t>(), "gcq dataset",
            "the unseen worlds' ids must come after the training worlds'");
  EpisodeFolder f;
  f.name = ds.name();
  f.actions = ds.action_names();
  f.moves = ds.action_moves();
  f.state_names = std::move(state_names);
  f.episodes = {torch::cat({train.frames, unseen.frames}), torch::cat({train.actions, unseen.actions}),
                torch::cat({train.state, unseen.state}), torch::cat({train.intended, unseen.intended})};
  f.worlds = torch::cat({train_worlds, unseen_worlds}).contiguous();
  save_episode_folder(dir, f, frame_files);
  return describe_episode_folder(f, dir);
}

namespace {

// The folders already read in this process (a dataset is made several times a command),
// by folder and meta.json's time.
std::shared_ptr<const EpisodeFolder> cached_folder(const std::string& dir) {
  static std::mutex mutex;
  static std::map<std::string, std::shared_ptr<const EpisodeFolder>> cache;
  std::error_code ec;
  const auto stamp = std::filesystem::last_write_time(dir + "/meta.json", ec);
  const std::string key = dir + "@" + std::to_string(ec ? 0 : stamp.time_since_epoch().count());
  {
    std::lock_guard<std::mutex> lock(mutex);
    if (const auto it = cache.find(key); it != cache.end()) return it->second;
  }
  auto folder = std::make_shared<const EpisodeFolder>(load_episode_folder(dir));
  std::lock_guard<std::mutex> lock(mutex);
  cache[key] = folder;
  return folder;
}

// The folder as a dataset. Unseen worlds: the episodes of the last data.heldout_worlds world
// ids. Held-out episodes of the training worlds: each training world's episodes number 3, 7,
// 11, ... (one in four, in file order); the others train.
class EpisodesData : public Dataset {
 public:
  explicit EpisodesData(const DataOptions& o) : dir_(o.dir), shared_(cached_folder(o.dir)), folder_(*shared_) {
    const char* op = "gcq episodes";
    GCQ_CHECK(folder_.episodes.actions.defined() || o.actions == "none", op,
              dir_ << "/actions.npy: missing; to train on episodes without actions, let the model infer them: "
                      "--data.actions none");
    const int64_t rows = folder_.episodes.frames.size(2), cols = folder_.episodes.frames.size(3);
    GCQ_CHECK(rows == o.frame_height() && cols == o.frame_width(), op,
              dir_ << ": frames are " << cols << "x" << rows << " pixels (W x H); set data.image = " << rows
                   << (cols != rows ? " and data.image_width = " + std::to_string(cols) : std::string()) << " (got data.image = "
                   << o.image << ", data.image_width = " << o.image_width << ")");
    const auto ids = std::get<0>(torch::_unique(folder_.worlds, true));  // sorted
    const int64_t W = ids.numel();
    GCQ_CHECK(W > o.heldout_worlds, op,
              dir_ << "/worlds.npy: the episodes come from " << W << " world(s); data.heldout_worlds = " << o.heldout_worlds
                   << " held out as unseen worlds leaves none to train on");
    std::set<int64_t> unseen;
    for (int64_t i = W - o.heldout_worlds; i < W; ++i) unseen.insert(ids[i].item<int64_t>());
    std::map<int64_t, int64_t> seen;
    const auto* w = folder_.worlds.data_ptr<int64_t>();
    for (int64_t e = 0; e < folder_.episodes.episodes(); ++e) {
      if (unseen.count(w[e])) unseen_.push_back(e);
      else if (seen[w[e]]++ % 4 == 3) heldout_.push_back(e);
      else training_.push_back(e);
    }
  }

  std::string name() const override { return "episodes"; }
  int64_t image() const override { return folder_.episodes.frames.size(2); }
  int64_t image_width() const override { return folder_.episodes.frames.size(3); }
  int64_t channels() const override { return 3; }
  std::vector<std::string> action_names() const override { return folder_.actions; }
  std::vector<std::vector<std::string>> action_moves() const override { return folder_.moves; }
  Episodes training() const override { return pick(training_, folder_.episodes.steps()); }
  Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const override {
    const auto& pool = unseen ? unseen_ : heldout_;
    const int64_t L = folder_.episodes.steps(), n = static_cast<int64_t>(pool.size());
    const std::string set = unseen ? "unseen-world" : "held-out";
    GCQ_CHECK(steps <= L, "gcq episodes",
              dir_ << ": its episodes have " << L << " frames; " << steps << " were asked for (eval.context + eval.horizon)");
    GCQ_CHECK(draw * episodes < n, "gcq episodes",
              dir_ << ": " << n << " " << set << " episode(s), too few for draw " << draw << " of " << episodes
                   << " (unseen worlds: the last data.heldout_worlds worlds; held out: one in four of the others' episodes)");
    const int64_t first = draw * episodes, count = std::min(episodes, n - first);
    return pick(std::vector<int64_t>(pool.begin() + first, pool.begin() + first + count), steps > 0 ? steps : L);
  }
  std::vector<std::string> frame_metrics() const override { return {}; }
  std::map<std::string, torch::Tensor> score(const torch::Tensor&, const torch::Tensor&, const torch::Tensor&) const override {
    return {};
  }
  std::string frame_metrics_help() const override {
    return "An episode folder has no frame metrics of its own: PSNR and SSIM only.";
  }
  // The folder as read, every episode and world (gcq data convert).
  std::string save(const std::string& dir) const override {
    GCQ_CHECK(std::filesystem::weakly_canonical(dir) != std::filesystem::weakly_canonical(dir_), "gcq dataset",
              "--out " << dir << " is the folder being read (data.dir); write to another folder");
    save_episode_folder(dir, folder_);
    return describe_episode_folder(folder_, dir);
  }

 private:
  Episodes pick(const std::vector<int64_t>& episodes, int64_t steps) const {
    GCQ_CHECK(!episodes.empty(), "gcq episodes", dir_ << ": no episodes in this split");
    const auto idx = torch::tensor(episodes, torch::kInt64);
    const auto& ep = folder_.episodes;
    return {ep.frames.index_select(0, idx).narrow(1, 0, steps).contiguous(),
            ep.actions.defined() ? ep.actions.index_select(0, idx).narrow(1, 0, steps - 1).contiguous() : torch::Tensor(),
            ep.state.index_select(0, idx).narrow(1, 0, steps).contiguous(),
            ep.intended.defined() ? ep.intended.index_select(0, idx).narrow(1, 0, steps - 1).contiguous() : torch::Tensor()};
  }

  std::string dir_;
  std::shared_ptr<const EpisodeFolder> shared_;
  const EpisodeFolder& folder_;
  std::vector<int64_t> training_, heldout_, unseen_;
};

}  // namespace

std::unique_ptr<Dataset> make_episodes_data(const RunConfig& config) { return std::make_unique<EpisodesData>(config.data); }

}  // namespace gcq
