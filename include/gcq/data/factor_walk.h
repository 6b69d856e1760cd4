// Factor-walk datasets: images indexed by discrete factors (3DShapes, MPI3D), episodes whose
// actions step one walked factor up or down (blocked at the end of a factor that does not
// wrap), worlds made of the factors that never walk, and strict factor metrics that read a
// frame's walked factors as the nearest of the images that differ from the truth in one of
// them. One class serves every such dataset; a dataset brings its spec and its images (a
// renderer or a file). Left out: factors that are neither walked nor part of the world.
#pragma once
#include <array>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include "gcq/data/dataset.h"

namespace gcq {

// Where a factor-walk dataset's images come from. image() writes the image of the factor
// values f[0..F) at the dataset's side S: S * S * 3 bytes.
class FactorImages {
 public:
  virtual ~FactorImages() = default;
  virtual void image(const int64_t* f, uint8_t* dst) const = 0;
};

// Images stored in a file, one per combination of factor values in the C order of the
// factors (the first factor slowest), at side H, resized to S by area averaging, and kept
// in a cache (cleared when it holds kCacheBytes) so that walks and metrics that revisit an
// image read it once. read() gets image `index` at side H from the file; it is called with
// the cache's lock held, so a reader needs no lock of its own for one instance.
class FileFactorImages : public FactorImages {
 public:
  static constexpr size_t kCacheBytes = size_t{256} << 20;
  FileFactorImages(std::vector<int64_t> sizes, int64_t H, int64_t S);
  void image(const int64_t* f, uint8_t* dst) const override;

 protected:
  virtual void read(int64_t index, uint8_t* dst) const = 0;  // H * H * 3 bytes

 private:
  std::vector<int64_t> sizes_;
  int64_t H_, S_;
  mutable std::mutex mutex_;
  mutable std::unordered_map<int64_t, std::vector<uint8_t>> cache_;
  mutable size_t cached_bytes_ = 0;
  mutable std::vector<uint8_t> raw_;
};

// Area-average resize of a square RGB image, uint8 (H, H, 3) -> (S, S, 3): each output
// pixel is the mean of the source area it covers (pixels partly covered count by their
// covered fraction), rounded to nearest. S == H copies.
void area_resize(const uint8_t* src, int64_t H, uint8_t* dst, int64_t S);

// The factor sizes' product, or an error (from op, about `where`) past 2^62.
int64_t factor_count(const std::vector<int64_t>& sizes, const char* op, const std::string& where);

// A factor-walk dataset's layout and rules.
struct FactorWalkSpec {
  std::string name;                  // the dataset's name
  std::vector<std::string> factors;  // F names, in the images' C order
  std::vector<int64_t> sizes;        // F: values per factor
  std::vector<bool> periodic;        // F: a step past a walked factor's end wraps; else it is blocked
  // The action groups: group g walks factor groups[g][0] on theta and groups[g][1] on phi.
  std::vector<std::array<int, 2>> groups;
  std::vector<int> world;  // the factors that make a world; its id is their C-order index
  // Whether the world of these world-factor values (in `world`'s order) is unseen, given
  // the sizes of all factors.
  std::function<bool(const std::vector<int64_t>& values, const std::vector<int64_t>& sizes)> unseen;
  std::string group_metric;  // the metric of group 0's two factors ("object_accuracy")
  std::string metrics_help;  // frame_metrics_help()

  // Actions: 0 stay, then per group g: 1 + 4g theta factor up, 2 + 4g down, 3 + 4g phi
  // factor up, 4 + 4g down.
  int actions() const { return 1 + 4 * static_cast<int>(groups.size()); }
  std::vector<std::string> action_names() const;  // "stay", "<factor>+", "<factor>-", ...
  std::vector<std::vector<std::string>> action_moves() const;
  // The walked factors in the metrics' order: group 0 theta, group 0 phi, group 1 theta, ...
  std::vector<int> walked() const;
  // Whether action a moves f: false for a step past the end of a factor that does not wrap.
  bool step_open(const int64_t* f, int a) const;
  void step(int64_t* f, int a) const;  // in place; nothing when blocked
  void check() const;                  // every factor walked or in the world, sizes >= 1
};

// A random walk's seed: the dataset's seed, the stream (0 training, 1 + draw held out), the
// world and the episode's number in that world.
uint64_t factor_walk_seed(uint64_t dataset_seed, uint64_t stream, int64_t world, int64_t episode);

// A factor-walk dataset: data.steps, data.stay_prob, data.momentum, data.seed,
// data.episodes_per_world and data.image (the side `images` draws at).
std::unique_ptr<Dataset> make_factor_walk_data(FactorWalkSpec spec, std::shared_ptr<const FactorImages> images,
                                               const DataOptions& options);

}  // namespace gcq
