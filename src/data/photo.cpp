// The photo world: photographs as worlds, rotated partial views, random-walk episodes, the
// pose metric, and the world as an Environment to plan in. Views are bilinear samples of
// the photo's square, written by raw loops (a view is a few thousand bytes).
#include "gcq/data/photo.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <map>
#include <mutex>
#include <random>
#include <sstream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/core/report.h"
#include "gcq/data/draws.h"
#include "gcq/data/episodes.h"

namespace gcq {

const char* const kPhotoActionNames[kPhotoActions] = {"stay", "north", "south", "east", "west", "left", "right"};

namespace {

constexpr int64_t kPhotoRowStep[kPhotoActions] = {0, -1, 1, 0, 0, 0, 0};
constexpr int64_t kPhotoColStep[kPhotoActions] = {0, 0, 0, 1, -1, 0, 0};
constexpr int64_t kTurn[kPhotoActions] = {0, 0, 0, 0, 0, 1, -1};
// A frame whose nearest view differs by more than this (RMS, in [0, 1]) shows no pose.
constexpr double kPoseReadTolerance = 0.02;

bool image_file(const std::filesystem::path& p) {
  auto ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return std::tolower(c); });
  return ext == ".png" || ext == ".jpg" || ext == ".jpeg";
}

// "5120x2880.png" -> {5120, 2880}; {0, 0} when the name is not WxH.
std::array<int64_t, 2> named_size(const std::filesystem::path& p) {
  const auto stem = p.stem().string();
  const auto x = stem.find('x');
  if (x == std::string::npos || x == 0 || x + 1 == stem.size()) return {0, 0};
  const auto digits = [](const std::string& s) { return std::all_of(s.begin(), s.end(), ::isdigit); };
  const auto w = stem.substr(0, x), h = stem.substr(x + 1);
  if (!digits(w) || !digits(h) || w.size() > 6 || h.size() > 6) return {0, 0};
  return {std::stoll(w), std::stoll(h)};
}

// A Plasma wallpaper's photograph: its smallest landscape image in contents/images (the
// dark variants and the screenshot left out); else its first image.
std::string wallpaper_image(const std::filesystem::path& images) {
  std::vector<std::filesystem::path> files;
  for (const auto& e : std::filesystem::directory_iterator(images))
    if (e.is_regular_file() && image_file(e.path())) files.push_back(e.path());
  std::sort(files.begin(), files.end());
  if (files.empty()) return "";
  std::filesystem::path best;
  int64_t best_area = 0;
  for (const auto& f : files) {
    const auto [w, h] = named_size(f);
    if (w >= h && w > 0 && (best_area == 0 || w * h < best_area)) best = f, best_area = w * h;
  }
  return (best.empty() ? files.front() : best).string();
}

// The squares of photographs already loaded in this process: a dataset is made many times
// (options, models, evaluation), its photographs read once.
torch::Tensor cached_square(const std::string& path, int64_t side) {
  static std::mutex mutex;
  static std::map<std::pair<std::string, int64_t>, torch::Tensor> cache;
  std::error_code ec;
  const auto stamp = std::filesystem::last_write_time(path, ec);
  const std::string key = path + "@" + std::to_string(ec ? 0 : stamp.time_since_epoch().count());
  {
    std::lock_guard<std::mutex> lock(mutex);
    const auto it = cache.find({key, side});
    if (it != cache.end()) return it->second;
  }
  auto square = photo_square(load_image(path), side, path);
  std::lock_guard<std::mutex> lock(mutex);
  cache[{key, side}] = square;
  return square;
}

}  // namespace

Pose PhotoGeometry::pose(int64_t index) const {
  return {index / headings / positions, (index / headings) % positions, index % headings};
}

bool PhotoGeometry::contains(const Pose& p) const {
  return p.row >= 0 && p.row < positions && p.col >= 0 && p.col < positions && p.heading >= 0 && p.heading < headings;
}

PhotoGeometry photo_geometry(const DataOptions& o) {
  PhotoGeometry g;
  g.image = o.frame_height();
  g.image_width = o.frame_width();
  g.view = o.view;
  g.world = o.world;
  g.positions = o.positions;
  g.headings = o.headings;
  // A view of any heading stays inside the square: its corners reach half its diagonal
  // from its centre (view / sqrt(2) for a square view).
  const double view_width = static_cast<double>(o.view) * g.image_width / g.image;
  const double reach = std::hypot(static_cast<double>(o.view), view_width) / 2;
  const int64_t needed = static_cast<int64_t>(std::ceil(2 * reach)) + (o.positions - 1);
  GCQ_CHECK(o.world >= needed, "gcq photo world",
            "data.view = " << o.view << (g.image_width != g.image ? " (" + fmt(view_width, 1) + " wide)" : std::string())
                           << " turned to any heading, at data.positions = " << o.positions
                           << " positions a pixel or more apart, needs data.world >= " << needed << ", got " << o.world);
  g.margin = reach + 0.5;
  g.spacing = (o.world - 2 * g.margin) / static_cast<double>(o.positions - 1);
  return g;
}

torch::Tensor photo_square(const torch::Tensor& image, int64_t side, const std::string& source) {
  const char* op = "gcq photo world";
  GCQ_CHECK(image.dim() == 3 && image.scalar_type() == torch::kUInt8 && image.size(2) >= 1 && image.size(2) <= 4, op,
            source << ": expected an image (H, W, C) of uint8 with C in 1..4, got " << shape_str(image.sizes()));
  const int64_t h = image.size(0), w = image.size(1), s = std::min(h, w);
  GCQ_CHECK(s >= side, op,
            source << ": the photograph is " << w << "x" << h << " pixels; its central square must have data.world = "
                   << side << " pixels or more per side");
  auto rgb = image.size(2) >= 3 ? image.narrow(2, 0, 3) : image.narrow(2, 0, 1).expand({h, w, 3});
  auto sq = rgb.narrow(0, (h - s) / 2, s).narrow(1, (w - s) / 2, s);
  auto x = sq.permute({2, 0, 1}).unsqueeze(0).to(torch::kFloat32);
  x = torch::adaptive_avg_pool2d(x, {side, side});
  return x.squeeze(0).permute({1, 2, 0}).round().clamp(0, 255).to(torch::kUInt8).contiguous();
}

std::vector<std::string> photo_files(const std::string& images) {
  namespace fs = std::filesystem;
  const char* op = "gcq photo world";
  const std::string path = images.empty() ? kDefaultPhotos : images;
  std::error_code ec;
  if (images.empty())
    GCQ_CHECK(fs::is_directory(path, ec), op,
              "the default photographs (" << path << ") are missing: install Debian's plasma-workspace-wallpapers "
                                          << "(scripts/setup.sh does) or give data.images a photograph or folder");
  GCQ_CHECK(fs::exists(path, ec), op, "data.images: " << path << " does not exist");
  if (fs::is_regular_file(path, ec)) {
    GCQ_CHECK(image_file(path), op, "data.images: " << path << " is not a .png, .jpg or .jpeg file");
    return {path};
  }
  GCQ_CHECK(fs::is_directory(path, ec), op, "data.images: " << path << " is neither a file nor a folder");
  std::vector<std::string> files;
  // Plasma wallpapers first: one photograph each; then every other image file.
  std::vector<fs::path> wallpapers;
  for (const auto& e : fs::directory_iterator(path))
    if (e.is_directory() && fs::is_directory(e.path() / "contents" / "images")) wallpapers.push_back(e.path());
  for (const auto& w : wallpapers) {
    const auto f = wallpaper_image(w / "contents" / "images");
    if (!f.empty()) files.push_back(f);
  }
  for (auto it = fs::recursive_directory_iterator(path); it != fs::recursive_directory_iterator(); ++it) {
    if (it->is_directory() && std::find(wallpapers.begin(), wallpapers.end(), it->path()) != wallpapers.end()) {
      it.disable_recursion_pending();
      continue;
    }
    if (it->is_regular_file() && image_file(it->path())) files.push_back(it->path().string());
  }
  std::sort(files.begin(), files.end());
  GCQ_CHECK(!files.empty(), op, "data.images: no .png, .jpg or .jpeg files in " << path);
  return files;
}

// A photograph's name: its wallpaper's folder name (NAME/contents/images/WxH.ext), else its file name.
std::string photo_name(const std::string& file) {
  const std::filesystem::path p(file), images = p.parent_path(), contents = images.parent_path();
  return images.filename() == "images" && contents.filename() == "contents" ? contents.parent_path().filename().string()
                                                                            : p.filename().string();
}

// Moves the photograph called `name` (its file name, its stem or its wallpaper's folder name)
// to the front of `files`; empty: leaves them in name order.
void put_first(std::vector<std::string>& files, const std::string& name, const std::string& where) {
  if (name.empty()) return;
  const auto it = std::find_if(files.begin(), files.end(), [&](const std::string& f) {
    const std::filesystem::path p(f);
    return photo_name(f) == name || p.filename() == name || p.stem() == name;
  });
  if (it == files.end()) {
    std::string some;
    for (size_t i = 0; i < files.size() && i < 4; ++i) some += (i ? ", " : "") + photo_name(files[i]);
    fail("gcq photo world", "data.first_photo: no photograph called '" + name + "' in " + where +
                                " (a file name, its stem or a wallpaper's folder name; the first there: " + some +
                                (files.size() > 4 ? ", ..." : "") + ")");
  }
  std::rotate(files.begin(), it, it + 1);
}

// The photograph data.first_photo names ("auto": ColorfulCups among the default photographs,
// name order for data.images), or empty for name order.
std::string first_photo(const DataOptions& o) {
  if (o.first_photo != "auto") return o.first_photo;
  return o.images.empty() ? kDefaultFirstPhoto : "";
}

// ---------------------------------------------------------------------------- PhotoWorld

PhotoWorld::PhotoWorld(torch::Tensor square, const PhotoGeometry& geometry, std::string name)
    : square_(std::move(square)), geometry_(geometry), name_(std::move(name)) {
  const auto& g = geometry_;
  GCQ_CHECK(square_.dim() == 3 && square_.size(0) == g.world && square_.size(1) == g.world && square_.size(2) == 3 &&
                square_.scalar_type() == torch::kUInt8,
            "gcq::PhotoWorld", name_ << ": expected a square uint8 (" << g.world << ", " << g.world << ", 3), got "
                                     << shape_str(square_.sizes()));
  square_ = square_.contiguous();
  // Heading h faces a = 2 pi h / H counterclockwise from north. A view pixel (u right, v
  // down from the view's centre) sits at u R + v B in the world, R = (cos a, -sin a) the
  // view's right and B = (sin a, cos a) its back (the world's y runs down).
  const int64_t rows = g.image, cols = g.image_width;
  offsets_.resize(static_cast<size_t>(g.headings * g.view_pixels() * 2));
  const double scale = static_cast<double>(g.view) / rows;  // world pixels per view pixel
  for (int64_t h = 0; h < g.headings; ++h) {
    const double a = 2 * M_PI * static_cast<double>(h) / g.headings, c = std::cos(a), s = std::sin(a);
    for (int64_t i = 0; i < rows; ++i)
      for (int64_t j = 0; j < cols; ++j) {
        const double u = (j + 0.5 - cols / 2.0) * scale, v = (i + 0.5 - rows / 2.0) * scale;
        float* o = &offsets_[static_cast<size_t>(((h * rows + i) * cols + j) * 2)];
        o[0] = static_cast<float>(u * c + v * s);
        o[1] = static_cast<float>(-u * s + v * c);
      }
  }
}

void PhotoWorld::render_into(uint8_t* dst, const Pose& pose) const {
  const auto& g = geometry_;
  GCQ_CHECK(g.contains(pose), "gcq::PhotoWorld::render",
            "pose (" << pose.row << ", " << pose.col << ", " << pose.heading << ") is outside the " << g.positions << "x"
                     << g.positions << " lattice of " << g.headings << " headings");
  const double cx = g.margin + pose.col * g.spacing, cy = g.margin + pose.row * g.spacing;
  const uint8_t* src = square_.data_ptr<uint8_t>();
  const int64_t W = g.world, n = g.view_pixels();
  const float* o = &offsets_[static_cast<size_t>(pose.heading * n * 2)];
  for (int64_t p = 0; p < n; ++p, o += 2) {
    // Pixel k covers [k, k + 1): sample at the centres' lattice.
    const double x = cx + o[0] - 0.5, y = cy + o[1] - 0.5;
    const int64_t x0 = std::clamp<int64_t>(static_cast<int64_t>(std::floor(x)), 0, W - 2);
    const int64_t y0 = std::clamp<int64_t>(static_cast<int64_t>(std::floor(y)), 0, W - 2);
    const double fx = std::clamp(x - x0, 0.0, 1.0), fy = std::clamp(y - y0, 0.0, 1.0);
    const uint8_t* a = src + (y0 * W + x0) * 3;
    const uint8_t* b = a + W * 3;
    for (int ch = 0; ch < 3; ++ch) {
      const double top = a[ch] + fx * (a[3 + ch] - a[ch]), bottom = b[ch] + fx * (b[3 + ch] - b[ch]);
      dst[p * 3 + ch] = static_cast<uint8_t>(std::lround(top + fy * (bottom - top)));
    }
  }
}

torch::Tensor PhotoWorld::render(const Pose& pose) const {
  auto out = torch::empty({geometry_.image, geometry_.image_width, 3}, torch::kUInt8);
  render_into(out.data_ptr<uint8_t>(), pose);
  return out;
}

bool PhotoWorld::open(const Pose& pose, int action) const {
  GCQ_CHECK(action >= 0 && action < kPhotoActions, "gcq::PhotoWorld",
            "action " << action << " is outside [0, " << kPhotoActions << ")");
  const int64_t r = pose.row + kPhotoRowStep[action], c = pose.col + kPhotoColStep[action];
  return r >= 0 && r < geometry_.positions && c >= 0 && c < geometry_.positions;
}

Pose PhotoWorld::move(const Pose& pose, int action) const {
  if (!open(pose, action)) return pose;
  const int64_t H = geometry_.headings;
  return {pose.row + kPhotoRowStep[action], pose.col + kPhotoColStep[action], ((pose.heading + kTurn[action]) % H + H) % H};
}

int64_t PhotoWorld::distance(const Pose& a, const Pose& b) const {
  const int64_t dh = std::abs(a.heading - b.heading) % geometry_.headings;
  return std::abs(a.row - b.row) + std::abs(a.col - b.col) + std::min(dh, geometry_.headings - dh);
}

const torch::Tensor& PhotoWorld::views() const {
  if (!views_.defined()) {
    const auto& g = geometry_;
    auto all = torch::empty({g.poses(), g.view_pixels() * 3}, torch::kUInt8);
    for (int64_t i = 0; i < g.poses(); ++i) render_into(all[i].data_ptr<uint8_t>(), g.pose(i));
    views_ = all.to(torch::kFloat32).div_(255.0);
  }
  return views_;
}

std::pair<Pose, double> PhotoWorld::nearest(const torch::Tensor& frame) const {
  const auto& g = geometry_;
  GCQ_CHECK(frame.dim() == 3 && frame.size(0) == g.image && frame.size(1) == g.image_width && frame.size(2) == 3,
            "gcq::PhotoWorld::nearest", "expected a frame (" << g.image << ", " << g.image_width << ", 3), got "
                                                             << shape_str(frame.sizes()));
  auto f = frame.scalar_type() == torch::kUInt8 ? frame.to(torch::kFloat32).div(255.0) : frame.to(torch::kFloat32).clamp(0, 1);
  const auto d = (views() - f.reshape({1, -1})).pow(2).mean(1);
  const auto best = d.argmin().item<int64_t>();
  return {g.pose(best), std::sqrt(d[best].item<double>())};
}

uint64_t photo_episode_seed(uint64_t dataset_seed, uint64_t stream, int64_t photo, int64_t episode) {
  return episode_seed(0x9E3779B97F4A7C15ull, 1, dataset_seed, stream, photo, episode);
}

namespace {

// ---------------------------------------------------------------------------- the dataset

int draw_action(const PhotoWorld& world, const Pose& pose, int previous, const DataOptions& o, std::mt19937_64& rng) {
  return draw_walk_action(rng, o.stay_prob, o.momentum, previous, kPhotoActions,
                          [&](int a) { return world.open(pose, a); });
}

class PhotoData : public Dataset {
 public:
  explicit PhotoData(const DataOptions& options) : options_(options), geometry_(photo_geometry(options)) {
    GCQ_CHECK(options.dir.empty(), "gcq photo world",
              "data.dir loads saved maze datasets; the photo world reads data.images");
  }

  std::string name() const override { return "photo"; }
  int64_t image() const override { return geometry_.image; }
  int64_t image_width() const override { return geometry_.image_width; }
  int64_t channels() const override { return 3; }
  std::vector<std::string> action_names() const override {
    return std::vector<std::string>(kPhotoActionNames, kPhotoActionNames + kPhotoActions);
  }
  // Group 0: the position (rows along theta, columns along phi); group 1: the heading.
  std::vector<std::vector<std::string>> action_moves() const override {
    return {{"stay", "stay"},   {"-theta", "stay"}, {"+theta", "stay"}, {"+phi", "stay"},
            {"-phi", "stay"},   {"stay", "+theta"}, {"stay", "-theta"}};
  }
  Episodes training() const override {
    const auto& w = worlds();
    std::vector<int64_t> photos;
    for (int64_t p = 0; p < training_photos(); ++p)
      for (int64_t k = 0; k < options_.episodes_per_world; ++k) photos.push_back(p);
    return walks(photos, options_.steps, 0, w);
  }
  Episodes heldout(bool unseen, int64_t steps, int64_t episodes, int64_t draw) const override {
    const auto& w = worlds();
    const int64_t first = unseen ? training_photos() : 0, count = unseen ? options_.heldout_worlds : training_photos();
    std::vector<int64_t> photos;
    for (int64_t e = 0; e < episodes; ++e) photos.push_back(first + e % count);
    return walks(photos, steps > 0 ? steps : options_.steps, 1 + static_cast<uint64_t>(draw), w);
  }
  std::vector<std::string> frame_metrics() const override { return {"pose_accuracy", "position_accuracy"}; }
  std::map<std::string, torch::Tensor> score(const torch::Tensor& frames, const torch::Tensor& truth,
                                             const torch::Tensor& state) const override {
    const char* op = "gcq::photo score";
    const int64_t n = geometry_.image, m = geometry_.image_width;
    GCQ_CHECK(frames.dim() == 5 && frames.sizes() == truth.sizes() && frames.size(2) == n && frames.size(3) == m &&
                  frames.size(4) == 3 && state.dim() == 3 && state.size(2) == 4 && state.size(0) == frames.size(0) &&
                  state.size(1) == frames.size(1),
              op, "expected frames and truth (n, T, " << n << ", " << m << ", 3) and state (n, T, 4), got "
                                                      << shape_str(frames.sizes()) << ", " << shape_str(truth.sizes())
                                                      << ", " << shape_str(state.sizes()));
    const auto& w = worlds();
    const int64_t E = frames.size(0), T = frames.size(1);
    auto f = (frames.scalar_type() == torch::kUInt8 ? frames.to(torch::kFloat32).div(255.0)
                                                    : frames.to(torch::kFloat32).clamp(0, 1))
                 .reshape({E * T, -1});
    auto st = state.reshape({E * T, 4}).to(torch::kInt64).contiguous();
    auto pose_hit = torch::zeros({E * T}, torch::kFloat64), place_hit = torch::zeros({E * T}, torch::kFloat64);
    const auto photo = st.select(1, 0);
    for (int64_t p = 0; p < static_cast<int64_t>(w.size()); ++p) {
      const auto rows = photo.eq(p).nonzero().squeeze(1);
      if (rows.numel() == 0) continue;
      const auto& views = w[static_cast<size_t>(p)].views();  // (P, D)
      const auto x = f.index_select(0, rows);
      // Squared distances to every pose's view, (r, P).
      const auto d = (x.pow(2).sum(1, true) - 2 * torch::matmul(x, views.t()) + views.pow(2).sum(1)).clamp_min(0);
      const auto s = st.index_select(0, rows);
      const auto truth_index =
          (s.select(1, 1) * geometry_.positions + s.select(1, 2)) * geometry_.headings + s.select(1, 3);
      const auto own = d.gather(1, truth_index.unsqueeze(1)).squeeze(1);
      // Right when no other pose's view is nearer (a tie with an identical view counts).
      const auto others = d.scatter(1, truth_index.unsqueeze(1), std::numeric_limits<float>::infinity());
      pose_hit.index_copy_(0, rows, (own <= std::get<0>(others.min(1)) + 1e-7).to(torch::kFloat64));
      // The nearest view's position, whatever its heading.
      const auto near = d.argmin(1);
      const auto place = near.div(geometry_.headings, "floor");
      place_hit.index_copy_(0, rows, place.eq(truth_index.div(geometry_.headings, "floor")).to(torch::kFloat64));
    }
    return {{"pose_accuracy", pose_hit.view({E, T})}, {"position_accuracy", place_hit.view({E, T})}};
  }
  std::string frame_metrics_help() const override {
    return "pose_accuracy: the frame is nearer (mean squared difference) to the view of the true position and "
           "heading than to any other view of the same photograph (" +
           std::to_string(geometry_.poses()) + " views). position_accuracy: the nearest view stands at the true "
           "position, whatever its heading.";
  }
  std::unique_ptr<Environment> environment() const override;
  // An episode folder (data.name episodes) of the training episodes, then as many of the
  // unseen photographs' as each training photograph has: worlds are photograph indices, so
  // the folder's last data.heldout_worlds worlds are these unseen ones.
  std::string save(const std::string& dir) const override {
    const auto train = training();
    const auto unseen = heldout(true, options_.steps, options_.episodes_per_world * options_.heldout_worlds, 0);
    auto photo = [](const Episodes& e) { return e.state.select(2, 0).select(1, 0).contiguous(); };
    return save_dataset_folder(*this, dir, train, photo(train), unseen, photo(unseen), {"photo", "row", "col", "heading"});
  }
  int64_t turn_period() const override { return geometry_.headings; }
  Episodes full_turn(const Episodes& from, int64_t frame) const override {
    const auto& w = worlds();
    GCQ_CHECK(from.state.defined() && from.state.dim() == 3 && from.state.size(2) == 4 && frame >= 0 &&
                  frame < from.steps(),
              "gcq::photo full_turn", "expected photo-world episodes (state (E, L, 4)) and a frame in [0, L), got state "
                                          << shape_str(from.state.sizes()) << " and frame " << frame);
    const int64_t E = from.episodes(), T = geometry_.headings + 1;
    Episodes out;
    out.frames = torch::empty({E, T, geometry_.image, geometry_.image_width, 3}, torch::kUInt8);
    out.actions = torch::full({E, T - 1}, 5, torch::kInt64);  // left
    out.intended = out.actions.clone();
    out.state = torch::empty({E, T, 4}, torch::kInt64);
    for (int64_t e = 0; e < E; ++e) {
      const auto s = from.state[e][frame];
      const int64_t p = s[0].item<int64_t>();
      GCQ_CHECK(p >= 0 && p < static_cast<int64_t>(w.size()), "gcq::photo full_turn",
                "episode " << e << " names photograph " << p << " of " << w.size());
      Pose pose{s[1].item<int64_t>(), s[2].item<int64_t>(), s[3].item<int64_t>()};
      for (int64_t t = 0; t < T; ++t) {
        w[static_cast<size_t>(p)].render_into(out.frames[e][t].data_ptr<uint8_t>(), pose);
        out.state[e][t].copy_(torch::tensor({p, pose.row, pose.col, pose.heading}, torch::kInt64));
        pose = w[static_cast<size_t>(p)].move(pose, 5);
      }
    }
    return out;
  }

  const std::vector<PhotoWorld>& worlds() const {
    std::call_once(loaded_, [this] {
      auto files = photo_files(options_.images);
      put_first(files, first_photo(options_), options_.images.empty() ? kDefaultPhotos : options_.images);
      const int64_t F = static_cast<int64_t>(files.size()), held = options_.heldout_worlds;
      GCQ_CHECK(F > held, "gcq photo world",
                "data.images gives " << F << " photograph(s); data.heldout_worlds = " << held
                                     << " held out as unseen worlds leaves none to train on (give more photographs or "
                                        "lower data.heldout_worlds)");
      GCQ_CHECK(options_.train_worlds <= F - held, "gcq photo world",
                "data.train_worlds = " << options_.train_worlds << ": data.images gives " << F << " photographs, "
                                       << held << " held out, which leaves at most " << F - held << " to train on");
      // The first train_worlds photographs and the last heldout_worlds; those between are not used.
      if (options_.train_worlds > 0) files.erase(files.begin() + options_.train_worlds, files.end() - held);
      for (const auto& f : files) worlds_.emplace_back(cached_square(f, geometry_.world), geometry_, f);
    });
    return worlds_;
  }
  int64_t training_photos() const { return static_cast<int64_t>(worlds().size()) - options_.heldout_worlds; }
  const DataOptions& options() const { return options_; }
  const PhotoGeometry& geometry() const { return geometry_; }

 private:
  // One random walk per entry of `photos` (indices into worlds()), from `stream`'s seeds.
  Episodes walks(const std::vector<int64_t>& photos, int64_t L, uint64_t stream, const std::vector<PhotoWorld>& w) const {
    const int64_t E = static_cast<int64_t>(photos.size()), n = geometry_.view_pixels();
    Episodes out;
    out.frames = torch::empty({E, L, geometry_.image, geometry_.image_width, 3}, torch::kUInt8);
    out.actions = torch::empty({E, L - 1}, torch::kInt64);
    out.intended = torch::empty({E, L - 1}, torch::kInt64);
    out.state = torch::empty({E, L, 4}, torch::kInt64);
    auto* frames = out.frames.data_ptr<uint8_t>();
    auto* act = out.actions.data_ptr<int64_t>();
    auto* want = out.intended.data_ptr<int64_t>();
    auto* st = out.state.data_ptr<int64_t>();
    std::map<int64_t, int64_t> seen;  // episodes so far per photo: the episode number of the seed
    for (int64_t e = 0; e < E; ++e) {
      const int64_t p = photos[static_cast<size_t>(e)];
      const auto& world = w[static_cast<size_t>(p)];
      std::mt19937_64 rng(photo_episode_seed(static_cast<uint64_t>(options_.seed), stream, p, seen[p]++));
      Pose pose = geometry_.pose(static_cast<int64_t>(draw_below(rng, static_cast<uint64_t>(geometry_.poses()))));
      int previous = 0;
      for (int64_t t = 0; t < L; ++t) {
        world.render_into(frames + (e * L + t) * n * 3, pose);
        int64_t* s = st + (e * L + t) * 4;
        s[0] = p, s[1] = pose.row, s[2] = pose.col, s[3] = pose.heading;
        if (t + 1 == L) break;
        const int a = draw_action(world, pose, previous, options_, rng);
        const int eff = world.open(pose, a) ? a : 0;
        want[e * (L - 1) + t] = a;
        act[e * (L - 1) + t] = eff;
        pose = world.move(pose, eff);
        previous = eff;
      }
    }
    return out;
  }

  DataOptions options_;
  PhotoGeometry geometry_;
  mutable std::once_flag loaded_;
  mutable std::vector<PhotoWorld> worlds_;
};

// ---------------------------------------------------------------------------- the environment

Pose pose_of(const WorldState& s, const char* op) {
  GCQ_CHECK(s.size() == 3, op, "a photo-world state is {row, col, heading}, got " << s.size() << " number(s)");
  return {s[0], s[1], s[2]};
}

class PhotoEnv : public Environment {
 public:
  // Copies what it needs: it may outlive the dataset.
  explicit PhotoEnv(const PhotoData& data)
      : seed_(static_cast<uint64_t>(data.options().seed)),
        training_(data.training_photos()),
        worlds_(data.worlds()),
        geometry_(data.geometry()) {}

  void reset_world(uint64_t world) override {
    const auto train = static_cast<uint64_t>(training_worlds());
    const auto unseen = static_cast<uint64_t>(worlds_.size()) - train;
    world_ = static_cast<int64_t>(world < train ? world : train + (world - train) % unseen);
    std::mt19937_64 rng(photo_episode_seed(seed_, 0, world_, 0));
    place(rng);
  }
  void reset_pair(bool unseen, int64_t index) override {
    const int64_t train = training_worlds(), count = unseen ? static_cast<int64_t>(worlds_.size()) - train : train;
    world_ = (unseen ? train : 0) + index % count;
    std::mt19937_64 rng(photo_episode_seed(seed_, 0x5eed, world_, index));
    place(rng);
  }
  int64_t training_worlds() const override { return training_; }

  torch::Tensor observation() const override { return world().render(agent_); }
  torch::Tensor goal_observation() const override { return world().render(goal_); }
  torch::Tensor step(int64_t action) override {
    GCQ_CHECK(action >= 0 && action < kPhotoActions, "gcq photo world",
              "action " << action << " is outside [0, " << kPhotoActions << ")");
    agent_ = world().move(agent_, static_cast<int>(action));
    return observation();
  }
  WorldState agent() const override { return {agent_.row, agent_.col, agent_.heading}; }
  WorldState goal() const override { return {goal_.row, goal_.col, goal_.heading}; }
  void set_agent(const WorldState& state) override { agent_ = checked(state, "gcq::PhotoEnv::set_agent"); }
  void set_goal(const WorldState& state) override { goal_ = checked(state, "gcq::PhotoEnv::set_goal"); }
  int64_t distance() const override { return world().distance(agent_, goal_); }

  WorldState read_state(const torch::Tensor& observation, const std::string& source) const override {
    const auto [pose, rms] = world().nearest(observation);
    GCQ_CHECK(rms <= kPoseReadTolerance, "gcq plan",
              source << ": the observation is no view of photograph " << world().name() << " (the nearest differs by "
                     << fmt(rms, 3) << " RMS)");
    return {pose.row, pose.col, pose.heading};
  }
  std::vector<std::array<int64_t, 2>> sites(const WorldState& state) const override {
    const Pose p = checked(state, "gcq::PhotoEnv::sites");
    return {{p.row, p.col}, {p.heading, 0}};
  }
  WorldState parse_state(const std::string& text, const std::string& option) const override {
    int64_t r = -1, c = -1, h = -1;
    char c1 = 0, c2 = 0;
    std::stringstream ss(text);
    GCQ_CHECK((ss >> r >> c1 >> c >> c2 >> h) && c1 == ',' && c2 == ',' && ss.peek() == EOF, "gcq plan",
              option << " must be ROW,COL,HEADING (three integers), got '" << text << "'");
    GCQ_CHECK(geometry_.contains({r, c, h}), "gcq plan",
              option << " " << text << " is outside the " << geometry_.positions << "x" << geometry_.positions
                     << " lattice (rows and columns 0.." << geometry_.positions - 1 << ") of headings 0.."
                     << geometry_.headings - 1);
    return {r, c, h};
  }
  // The photo's square, x2, with the route's positions joined in yellow, the start red and
  // the goal green; each position's heading is a short tick.
  torch::Tensor draw_route(const WorldState& start, const std::vector<WorldState>& route) override {
    const int64_t f = 2, W = geometry_.world * f;
    auto img = upscale(world().square(), f).clone();
    auto* px = img.data_ptr<uint8_t>();
    auto dot = [&](double x, double y, int64_t radius, std::array<uint8_t, 3> rgb) {
      for (int64_t dy = -radius; dy <= radius; ++dy)
        for (int64_t dx = -radius; dx <= radius; ++dx) {
          const int64_t X = std::lround(x * f) + dx, Y = std::lround(y * f) + dy;
          if (X < 0 || Y < 0 || X >= W || Y >= W) continue;
          std::copy(rgb.begin(), rgb.end(), px + (Y * W + X) * 3);
        }
    };
    auto centre = [&](const Pose& p) {
      return std::array<double, 2>{geometry_.margin + p.col * geometry_.spacing, geometry_.margin + p.row * geometry_.spacing};
    };
    auto pose_dot = [&](const Pose& p, int64_t radius, std::array<uint8_t, 3> rgb) {
      const auto c = centre(p);
      dot(c[0], c[1], radius, rgb);
      const double a = 2 * M_PI * static_cast<double>(p.heading) / geometry_.headings;
      for (double t = 0; t <= geometry_.spacing * 0.45; t += 0.5) dot(c[0] - t * std::sin(a), c[1] - t * std::cos(a), 0, rgb);
    };
    for (size_t i = 0; i + 1 < route.size(); ++i) {
      const auto a = centre(pose_of(route[i], "gcq photo world")), b = centre(pose_of(route[i + 1], "gcq photo world"));
      for (double t = 0; t <= 1.0; t += 0.05) dot(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), 1, {250, 210, 40});
    }
    for (const auto& s : route) pose_dot(pose_of(s, "gcq photo world"), 1, {250, 210, 40});
    pose_dot(goal_, 3, {40, 200, 70});
    pose_dot(pose_of(start, "gcq photo world"), 3, {230, 40, 40});
    return img;
  }
  std::string describe() const override { return "photograph " + std::filesystem::path(world().name()).filename().string(); }

 private:
  const PhotoWorld& world() const { return worlds_[static_cast<size_t>(world_)]; }
  Pose checked(const WorldState& s, const char* op) const {
    const Pose p = pose_of(s, op);
    GCQ_CHECK(geometry_.contains(p), op, "pose (" << p.row << ", " << p.col << ", " << p.heading << ") is outside the lattice");
    return p;
  }
  // Agent, then goal at a different pose.
  void place(std::mt19937_64& rng) {
    const auto n = static_cast<uint64_t>(geometry_.poses());
    const auto a = static_cast<int64_t>(draw_below(rng, n));
    auto g = static_cast<int64_t>(draw_below(rng, n - 1));
    if (g >= a) ++g;
    agent_ = geometry_.pose(a);
    goal_ = geometry_.pose(g);
  }

  uint64_t seed_;
  int64_t training_;
  std::vector<PhotoWorld> worlds_;
  PhotoGeometry geometry_;
  int64_t world_ = 0;
  Pose agent_, goal_;
};

std::unique_ptr<Environment> PhotoData::environment() const { return std::make_unique<PhotoEnv>(*this); }

}  // namespace

std::unique_ptr<Dataset> make_photo_data(const RunConfig& config) { return std::make_unique<PhotoData>(config.data); }

}  // namespace gcq
