// The real 3DShapes file (3dshapes.h5) through HDF5's C API: its labels read once and
// checked (a full grid of factor values in the C order of the factors), its images read one
// hyperslab at a time. HDF5 never prints: its automatic error stack is off, and every
// failure becomes one gcq::Error naming the file, the member, what was expected and what was
// found (with HDF5's innermost message). HDF5 calls hold one process-wide lock.
#include <hdf5.h>
#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <mutex>
#include <sstream>

#include "gcq/core/common.h"
#include "gcq/data/shapes.h"

namespace gcq {

namespace {

constexpr const char* kShapesFileOp = "gcq shapes";

// Holds the process's HDF5 lock, with HDF5's error printing off (per thread in thread-safe
// builds of HDF5, so set each time).
struct H5Lock {
  std::lock_guard<std::mutex> lock;
  static std::mutex& mutex() {
    static std::mutex m;
    return m;
  }
  H5Lock() : lock(mutex()) { H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr); }
};

// An HDF5 handle, closed by its own close function; used with the lock held.
class H5Id {
 public:
  H5Id() = default;
  H5Id(hid_t id, herr_t (*close)(hid_t)) : id_(id), close_(close) {}
  H5Id(H5Id&& o) noexcept : id_(o.id_), close_(o.close_) { o.id_ = -1; }
  H5Id& operator=(H5Id&& o) noexcept {
    std::swap(id_, o.id_);
    std::swap(close_, o.close_);
    return *this;
  }
  H5Id(const H5Id&) = delete;
  H5Id& operator=(const H5Id&) = delete;
  ~H5Id() { reset(); }
  void reset() {
    if (id_ >= 0 && close_) close_(id_);
    id_ = -1;
  }
  hid_t get() const { return id_; }
  bool ok() const { return id_ >= 0; }

 private:
  hid_t id_ = -1;
  herr_t (*close_)(hid_t) = nullptr;
};

// HDF5's innermost message for the last failure (then cleared), e.g. "truncated file: eof = ...".
std::string h5_message() {
  std::string msg;
  H5Ewalk2(
      H5E_DEFAULT, H5E_WALK_UPWARD,
      [](unsigned, const H5E_error2_t* e, void* out) -> herr_t {
        auto* s = static_cast<std::string*>(out);
        if (s->empty() && e->desc) *s = e->desc;
        return 0;
      },
      &msg);
  H5Eclear2(H5E_DEFAULT);
  return msg.empty() ? "no message" : msg;
}

std::string type_name(hid_t type) {
  const size_t bits = H5Tget_size(type) * 8;
  switch (H5Tget_class(type)) {
    case H5T_INTEGER:
      return (H5Tget_sign(type) == H5T_SGN_NONE ? "uint" : "int") + std::to_string(bits);
    case H5T_FLOAT:
      return "float" + std::to_string(bits);
    case H5T_STRING:
      return "string";
    case H5T_COMPOUND:
      return "compound";
    default:
      return "HDF5 type class " + std::to_string(static_cast<int>(H5Tget_class(type)));
  }
}

// The file's top-level member names, for an error about a missing one.
std::string member_names(hid_t file) {
  H5G_info_t info;
  if (H5Gget_info(file, &info) < 0) return "unreadable";
  std::string out;
  for (hsize_t i = 0; i < info.nlinks && i < 20; ++i) {
    char name[256] = {0};
    if (H5Lget_name_by_idx(file, ".", H5_INDEX_NAME, H5_ITER_INC, i, name, sizeof name - 1, H5P_DEFAULT) < 0) break;
    out += (out.empty() ? "'" : ", '") + std::string(name) + "'";
  }
  return out.empty() ? "none" : out;
}

// A member's dataset, with its type name and dims; errors name the file and the member.
struct Member {
  H5Id set, type, space;
  std::string type_name;
  std::vector<hsize_t> dims;
  std::string dims_str() const {
    std::vector<int64_t> d(dims.begin(), dims.end());
    return shape_str(d);
  }
};
Member open_member(hid_t file, const std::string& path, const char* name) {
  const std::string where = path + ": member '" + name + "'";
  GCQ_CHECK(H5Lexists(file, name, H5P_DEFAULT) > 0, kShapesFileOp,
            path << ": no member '" << name << "' (the file holds " << member_names(file)
                 << "); expected 3DShapes' 'images' and 'labels'");
  Member m;
  m.set = H5Id(H5Dopen2(file, name, H5P_DEFAULT), H5Dclose);
  GCQ_CHECK(m.set.ok(), kShapesFileOp, where << ": not a readable dataset (HDF5: " << h5_message() << ")");
  m.type = H5Id(H5Dget_type(m.set.get()), H5Tclose);
  m.space = H5Id(H5Dget_space(m.set.get()), H5Sclose);
  GCQ_CHECK(m.type.ok() && m.space.ok(), kShapesFileOp, where << ": unreadable type or shape (HDF5: " << h5_message() << ")");
  m.type_name = type_name(m.type.get());
  const int rank = H5Sget_simple_extent_ndims(m.space.get());
  GCQ_CHECK(rank >= 0 && rank <= 32, kShapesFileOp, where << ": unreadable shape (HDF5: " << h5_message() << ")");
  m.dims.resize(static_cast<size_t>(rank));
  H5Sget_simple_extent_dims(m.space.get(), m.dims.data(), nullptr);
  return m;
}

// The images, one hyperslab (1, H, H, 3) per read.
class H5Images : public FileFactorImages {
 public:
  H5Images(std::vector<int64_t> sizes, int64_t H, int64_t S, std::string path, H5Id file, H5Id set)
      : FileFactorImages(std::move(sizes), H, S), H_(H), path_(std::move(path)), file_(std::move(file)),
        set_(std::move(set)) {}
  ~H5Images() override {
    H5Lock lock;
    set_.reset();
    file_.reset();
  }

 protected:
  void read(int64_t index, uint8_t* dst) const override {
    H5Lock lock;
    const hsize_t H = static_cast<hsize_t>(H_);
    const hsize_t start[4] = {static_cast<hsize_t>(index), 0, 0, 0}, count[4] = {1, H, H, 3};
    H5Id space(H5Dget_space(set_.get()), H5Sclose), memory(H5Screate_simple(4, count, nullptr), H5Sclose);
    const bool ok = space.ok() && memory.ok() &&
                    H5Sselect_hyperslab(space.get(), H5S_SELECT_SET, start, nullptr, count, nullptr) >= 0 &&
                    H5Dread(set_.get(), H5T_NATIVE_UINT8, memory.get(), space.get(), H5P_DEFAULT, dst) >= 0;
    GCQ_CHECK(ok, kShapesFileOp,
              path_ << ": member 'images': reading image " << index << " failed (HDF5: " << h5_message()
                    << "); the file is damaged");
  }

 private:
  int64_t H_;
  std::string path_;
  H5Id file_, set_;
};

ShapesFile open_uncached(const std::string& path, int64_t S) {
  H5Lock lock;
  GCQ_CHECK(H5Fis_hdf5(path.c_str()) > 0, kShapesFileOp,
            path << ": not an HDF5 file (no HDF5 signature); data.file names the real 3dshapes.h5");
  H5Eclear2(H5E_DEFAULT);
  H5Id file(H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT), H5Fclose);
  GCQ_CHECK(file.ok(), kShapesFileOp, path << ": a damaged or truncated HDF5 file (HDF5: " << h5_message() << ")");
  Member images = open_member(file.get(), path, "images");
  Member labels = open_member(file.get(), path, "labels");
  const auto& d = images.dims;
  GCQ_CHECK(images.type_name == "uint8" && d.size() == 4 && d[1] == d[2] && d[1] >= 1 && d[1] <= 4096 && d[3] == 3,
            kShapesFileOp,
            path << ": member 'images' is " << images.type_name << " " << images.dims_str()
                 << ", expected uint8 (N, H, H, 3) (the real file: (480000, 64, 64, 3))");
  const int64_t N = static_cast<int64_t>(d[0]), H = static_cast<int64_t>(d[1]);
  GCQ_CHECK(N >= 1 && N < (int64_t{1} << 27), kShapesFileOp,
            path << ": member 'images' holds " << N << " images; expected 1 to 2^27 (the real file: 480000)");
  const auto& l = labels.dims;
  GCQ_CHECK(labels.type_name == "float64" && l.size() == 2 && static_cast<int64_t>(l[0]) == N &&
                l[1] == static_cast<hsize_t>(kShapeFactors),
            kShapesFileOp,
            path << ": member 'labels' is " << labels.type_name << " " << labels.dims_str() << ", expected float64 ("
                 << N << ", " << kShapeFactors << "): one row of factor values per image");
  // The members' shapes must fit the file, stored or deflated (HDF5's usual filter; its best
  // ratio is 1032:1): a damaged header allocates nothing for bytes the file cannot hold.
  struct stat st;
  GCQ_CHECK(::stat(path.c_str(), &st) == 0, kShapesFileOp, path << ": cannot read the file's size");
  const int64_t claimed = N * H * H * 3 + N * kShapeFactors * 8;
  GCQ_CHECK(claimed / 1032 <= static_cast<int64_t>(st.st_size), kShapesFileOp,
            path << ": members 'images' " << images.dims_str() << " and 'labels' " << labels.dims_str() << " claim "
                 << claimed << " bytes, more than 1032 times the file's " << st.st_size
                 << " (the most deflate compresses): a damaged file");
  std::vector<double> rows(static_cast<size_t>(N * kShapeFactors));
  GCQ_CHECK(H5Dread(labels.set.get(), H5T_NATIVE_DOUBLE, H5S_ALL, H5S_ALL, H5P_DEFAULT, rows.data()) >= 0, kShapesFileOp,
            path << ": member 'labels': reading failed (HDF5: " << h5_message() << "); the file is damaged");

  // The factor sizes: the distinct values of each column.
  std::vector<std::vector<double>> values(kShapeFactors);
  for (int k = 0; k < kShapeFactors; ++k) {
    auto& v = values[static_cast<size_t>(k)];
    for (int64_t i = 0; i < N; ++i) {
      const double x = rows[static_cast<size_t>(i * kShapeFactors + k)];
      GCQ_CHECK(std::isfinite(x), kShapesFileOp,
                path << ": member 'labels': row " << i << " has " << x << " for " << kShapeFactorNames[k]
                     << "; expected finite factor values");
      v.push_back(x);
    }
    std::sort(v.begin(), v.end());
    v.erase(std::unique(v.begin(), v.end()), v.end());
  }
  std::vector<int64_t> sizes;
  for (const auto& v : values) sizes.push_back(static_cast<int64_t>(v.size()));
  const int64_t grid = factor_count(sizes, kShapesFileOp, path + ": member 'labels'");
  GCQ_CHECK(grid == N, kShapesFileOp,
            path << ": member 'labels': the distinct values per factor " << shape_str(sizes) << " make " << grid
                 << " combinations, but there are " << N << " images; expected every combination once");
  if (N == 480000) {
    const std::vector<int64_t> published(kShapeFactorSizes.begin(), kShapeFactorSizes.end());
    GCQ_CHECK(sizes == published, kShapesFileOp,
              path << ": member 'labels': 480000 images with factor sizes " << shape_str(sizes)
                   << "; the published 3DShapes has " << shape_str(published));
  }
  // Row i must hold the factor values of index i in C order (the first factor slowest).
  std::vector<int64_t> index(kShapeFactors, 0);
  for (int64_t i = 0; i < N; ++i) {
    for (int k = 0; k < kShapeFactors; ++k) {
      const double want = values[static_cast<size_t>(k)][static_cast<size_t>(index[static_cast<size_t>(k)])];
      const double got = rows[static_cast<size_t>(i * kShapeFactors + k)];
      if (got == want) continue;
      std::ostringstream row, expected;
      for (int j = 0; j < kShapeFactors; ++j) {
        row << (j ? ", " : "") << rows[static_cast<size_t>(i * kShapeFactors + j)];
        expected << (j ? ", " : "")
                 << values[static_cast<size_t>(j)][static_cast<size_t>(index[static_cast<size_t>(j)])];
      }
      fail(kShapesFileOp, path + ": member 'labels': row " + std::to_string(i) + " is (" + row.str() + "), expected (" +
                    expected.str() + "): the images must be in the C order of the factors (floor hue, wall hue, " +
                    "object hue, scale, shape, orientation), each factor's values ascending");
    }
    for (int k = kShapeFactors; k-- > 0;) {
      if (++index[static_cast<size_t>(k)] < sizes[static_cast<size_t>(k)]) break;
      index[static_cast<size_t>(k)] = 0;
    }
  }
  auto source = std::make_shared<H5Images>(sizes, H, S, path, std::move(file), std::move(images.set));
  return {sizes, source};
}

}  // namespace

ShapesFile open_shapes_file(const std::string& path, int64_t S) {
  struct stat st;
  GCQ_CHECK(::stat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode), kShapesFileOp,
            path << ": cannot open the file (no such file); data.file names the real 3dshapes.h5");
  // A dataset is made several times a command: the checked file is kept, by path, size,
  // time and side.
  // Never destroyed: HDF5 closes its files at exit by itself, and a handle closed after that
  // would be an error.
  static std::mutex mutex;
  static auto* opened = new std::map<std::string, ShapesFile>;
  std::ostringstream key;
  key << path << "@" << st.st_size << "@" << st.st_mtim.tv_sec << "." << st.st_mtim.tv_nsec << "@" << S;
  std::lock_guard<std::mutex> lock(mutex);
  if (const auto it = opened->find(key.str()); it != opened->end()) return it->second;
  auto file = open_uncached(path, S);
  (*opened)[key.str()] = file;
  return file;
}

}  // namespace gcq
