// Files in and out: .npy arrays, PNG images (libpng), JPEG images in (libjpeg), JSON, and
// line plots drawn by gnuplot (Debian's gnuplot-nox, pngcairo terminal). Every writer is
// atomic.
// Left out: HDF5 (the dataset that needs it brings its reader); .npz members are read by
// core/npz.h with this file's .npy header parser.
#pragma once
#include <torch/torch.h>

#include <cstdint>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace gcq {

// .npy, format versions 1-3, little-endian, C order. Loads float32/64, int8/16/32/64,
// uint8 and bool; saves any of those. Errors name the file and what was found; a header
// whose shape needs more bytes than the file holds is refused before allocating.
torch::Tensor load_npy(const std::string& path);
// A .npy header: the array's dtype and shape, and where its data starts.
struct NpyHeader {
  torch::ScalarType dtype = torch::kUInt8;
  std::string descr;           // as written: "|u1", "<f4", ...
  std::vector<int64_t> shape;
  int64_t data_offset = 0;     // bytes from the magic to the data
  int64_t numel = 0;
  int64_t data_bytes = 0;      // numel * the element's size (below 2^62, checked)
};
// Parses a .npy header read through `read(dst, n)`, which gives the next n bytes and returns
// how many it gave (fewer at the end). Errors (from op) start with `where` (the file, and
// the member of an archive): bad magic, version, truncated header, a dict without descr or
// shape, Fortran order, unsupported dtypes, shapes that do not parse or overflow.
NpyHeader read_npy_header(const std::function<int64_t(char*, int64_t)>& read, const std::string& where,
                          const char* op = "gcq::load_npy");
void save_npy(const std::string& path, const torch::Tensor& t);
// numpy's name of a dtype ("uint8", "int64", ...), which is what a user inspecting the .npy
// files sees.
std::string npy_dtype_name(torch::ScalarType t);
// An array read from `name` must have `dtype` and `shape`; the error says so, with `why`
// (where the expected shape comes from) after it.
void check_array(const char* op, const std::string& name, const torch::Tensor& t, torch::ScalarType dtype,
                 const std::vector<int64_t>& shape, const std::string& why);

// The largest image load_png and load_jpeg decode: 2^26 pixels (8192 x 8192), and at most
// 65536 pixels a side; a file whose header claims more is refused before anything is
// allocated for it.
inline constexpr int64_t kMaxImagePixels = int64_t{1} << 26;
inline constexpr int64_t kMaxImageSide = 65536;

// PNG. save_png takes (H, W), (H, W, 3) or (H, W, 4), uint8, or float in [0, 1] (clamped).
void save_png(const std::string& path, const torch::Tensor& image);
torch::Tensor load_png(const std::string& path);  // uint8 (H, W, C), C in {1, 3, 4}
// JPEG (libjpeg): uint8 (H, W, C), C in {1, 3}; CMYK, corrupt and truncated files are errors.
torch::Tensor load_jpeg(const std::string& path);
// PNG or JPEG, told by the file's signature.
torch::Tensor load_image(const std::string& path);

// Image helpers, all on uint8 (H, W, 3) unless said otherwise.
torch::Tensor to_rgb8(const torch::Tensor& image);   // float [0,1] or uint8, (H,W)/(H,W,C)/(C,H,W) -> (H,W,3)
torch::Tensor colormap(const torch::Tensor& values, double lo, double hi);  // (H, W) float -> viridis-like RGB
torch::Tensor upscale(const torch::Tensor& image, int64_t factor);          // nearest neighbour
// Lays images of equal size out in a grid with `pad` pixels of `background` between them.
torch::Tensor tile(const std::vector<torch::Tensor>& images, int64_t cols, int64_t pad = 2,
                   uint8_t background = 255);

// JSON nested deeper than kMaxJsonDepth (arrays and objects) is refused when read: nlohmann
// parses and destroys iteratively, but copies, compares and dumps recursively, and 100000
// levels overflow the stack.
inline constexpr int kMaxJsonDepth = 256;
// The deepest nesting of arrays and objects in JSON text (brackets in strings not counted).
int json_depth(const std::string& text);
// Parses JSON text named `where` in errors (from op): not valid JSON (with nlohmann's
// message), or nested deeper than kMaxJsonDepth.
nlohmann::json parse_json(const std::string& text, const std::string& where, const char* op = "gcq::load_json");
nlohmann::json load_json(const std::string& path);
void save_json(const std::string& path, const nlohmann::json& j);

// Line plots through gnuplot. Missing gnuplot is an error that says what to install.
struct PlotSeries {
  std::string label;
  std::vector<double> x, y;
};
struct PlotSpec {
  std::string title, xlabel, ylabel;
  std::vector<PlotSeries> series;
  bool logy = false;
  int width = 800, height = 480;
};
void plot_lines(const std::string& png_path, const PlotSpec& spec);

bool file_exists(const std::string& path);

// Frames (..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]; to_hwc moves channels back.
torch::Tensor to_chw(const torch::Tensor& frames);
torch::Tensor to_hwc(const torch::Tensor& frames);

}  // namespace gcq
