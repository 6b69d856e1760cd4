// MPI3D (data/mpi3d.h): the archive's 'images' member (a stored one read image by image at
// its offset, a compressed one inflated once), its layout told by the image count or given
// by data.factors, and the factor walks: the arm's two axes (blocked at their ends) in one
// action group, the camera height (blocked) and the background colour (wrapping) in the
// other. A world is an object (colour, shape, size); colour c with shape s is unseen when
// (c + s) mod 4 = 3, at both sizes; a layout without such a pair holds out the last colour
// with the last shape.
#include "gcq/data/mpi3d.h"

#include <sys/stat.h>

#include <map>
#include <mutex>
#include <sstream>

#include "gcq/core/common.h"
#include "gcq/core/npz.h"
#include "gcq/data/factor_walk.h"

namespace gcq {

const char* const kMpi3dFactorNames[kMpi3dFactors] = {"object_color",     "object_shape",    "object_size",
                                                      "camera_height",    "background_color", "horizontal_axis",
                                                      "vertical_axis"};

namespace {

constexpr const char* kMpi3dOp = "gcq mpi3d";

// "a,b,c,d,e,f,g" -> seven sizes >= 1; an error naming the option otherwise.
std::vector<int64_t> parse_factors(const std::string& text, const std::string& where) {
  std::vector<int64_t> out;
  std::stringstream in(text);
  std::string tok;
  while (std::getline(in, tok, ',')) {
    size_t used = 0;
    long long v = 0;
    try {
      v = std::stoll(tok, &used);
    } catch (const std::logic_error&) {
      used = 0;
    }
    GCQ_CHECK(used > 0 && tok.find_first_not_of(' ', used) == std::string::npos && v >= 1, kMpi3dOp,
              where << ": data.factors '" << text << "': '" << tok << "' is not a factor size (an integer >= 1)");
    out.push_back(v);
  }
  GCQ_CHECK(out.size() == kMpi3dFactors, kMpi3dOp,
            where << ": data.factors '" << text << "' gives " << out.size() << " sizes; expected " << kMpi3dFactors
                  << " (object colour, object shape, object size, camera height, background colour, horizontal "
                     "axis, vertical axis)");
  return out;
}

// The archive's images, one row of the member per read.
class NpzImages : public FileFactorImages {
 public:
  NpzImages(std::vector<int64_t> sizes, int64_t H, int64_t S, std::shared_ptr<const NpzArray> array)
      : FileFactorImages(std::move(sizes), H, S), array_(std::move(array)) {}

 protected:
  void read(int64_t index, uint8_t* dst) const override { array_->read_rows(index, 1, dst); }

 private:
  std::shared_ptr<const NpzArray> array_;
};

struct Mpi3dFile {
  std::vector<int64_t> sizes;
  std::shared_ptr<const FactorImages> images;
};

Mpi3dFile open_mpi3d(const std::string& path, const std::string& factors, int64_t S) {
  auto array = std::make_shared<const NpzArray>(path, "images", kMpi3dOp);
  const auto& h = array->header();
  const auto& d = h.shape;
  GCQ_CHECK(h.dtype == torch::kUInt8 && d.size() == 4 && d[1] == d[2] && d[1] >= 1 && d[1] <= 4096 && d[3] == 3,
            kMpi3dOp,
            array->where() << " is " << npy_dtype_name(h.dtype) << " " << shape_str(d)
                           << ", expected uint8 (N, H, H, 3) (the real files: (N, 64, 64, 3))");
  auto sizes = mpi3d_layout(d[0], factors, array->where());
  auto images = std::make_shared<NpzImages>(sizes, d[1], S, array);
  return {sizes, images};
}

// A dataset is made several times a command: an opened archive is kept, by path, size,
// time, layout and side (never destroyed, like a cache that lives as long as the process).
Mpi3dFile cached_mpi3d(const std::string& path, const std::string& factors, int64_t S) {
  struct stat st;
  GCQ_CHECK(::stat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode), kMpi3dOp,
            path << ": cannot open the file (no such file); data.file names MPI3D's .npz (mpi3d_real.npz)");
  static std::mutex mutex;
  static auto* opened = new std::map<std::string, Mpi3dFile>;
  std::ostringstream key;
  key << path << "@" << st.st_size << "@" << st.st_mtim.tv_sec << "." << st.st_mtim.tv_nsec << "@" << factors << "@"
      << S;
  std::lock_guard<std::mutex> lock(mutex);
  if (const auto it = opened->find(key.str()); it != opened->end()) return it->second;
  auto file = open_mpi3d(path, factors, S);
  (*opened)[key.str()] = file;
  return file;
}

}  // namespace

std::vector<int64_t> mpi3d_published_layout(int64_t images) {
  if (images == 460800) return {4, 4, 2, 3, 3, 40, 40};
  if (images == 1036800) return {6, 6, 2, 3, 3, 40, 40};
  return {};
}

std::vector<int64_t> mpi3d_layout(int64_t images, const std::string& factors, const std::string& where) {
  if (!factors.empty()) {
    const auto sizes = parse_factors(factors, where);
    const int64_t n = factor_count(sizes, kMpi3dOp, where);
    GCQ_CHECK(n == images, kMpi3dOp,
              where << ": data.factors '" << factors << "' makes " << n << " images, the archive holds " << images);
    return sizes;
  }
  auto sizes = mpi3d_published_layout(images);
  GCQ_CHECK(!sizes.empty(), kMpi3dOp,
            where << ": " << images
                  << " images match neither published MPI3D layout (460800: 4,4,2,3,3,40,40; 1036800: "
                     "6,6,2,3,3,40,40); give data.factors \"a,b,c,d,e,f,g\" (object colour, shape, size, camera "
                     "height, background colour, horizontal axis, vertical axis) whose product is "
                  << images);
  return sizes;
}

std::unique_ptr<Dataset> make_mpi3d_data(const RunConfig& config) {
  const auto& o = config.data;
  GCQ_CHECK(o.dir.empty(), kMpi3dOp, "data.dir loads episode folders; mpi3d reads MPI3D's .npz named by data.file");
  GCQ_CHECK(!o.file.empty(), kMpi3dOp,
            "data.file is empty: mpi3d reads its images from MPI3D's .npz (--data.file mpi3d_real.npz; "
            "docs/datasets.md)");
  auto file = cached_mpi3d(o.file, o.factors, o.image);
  FactorWalkSpec spec;
  spec.name = "mpi3d";
  spec.factors.assign(kMpi3dFactorNames, kMpi3dFactorNames + kMpi3dFactors);
  spec.sizes = file.sizes;
  spec.periodic = {false, false, false, false, true, false, false};  // the background colour wraps
  spec.groups = {{5, 6}, {3, 4}};
  spec.world = {0, 1, 2};
  spec.unseen = [](const std::vector<int64_t>& w, const std::vector<int64_t>& sizes) {
    if (sizes[0] + sizes[1] >= 5) return (w[0] + w[1]) % 4 == 3;
    return w[0] == sizes[0] - 1 && w[1] == sizes[1] - 1;
  };
  spec.group_metric = "arm_accuracy";
  spec.metrics_help =
      "factors_accuracy: each walked factor (horizontal axis, vertical axis, camera height, background colour) is "
      "read right: the frame is no farther (mean squared difference) from the archive's image of the true factors "
      "than from any image that changes that factor alone. arm_accuracy: both axes of the arm read right.";
  return make_factor_walk_data(std::move(spec), file.images, o);
}

}  // namespace gcq
