// .npy, PNG, JSON and gnuplot line plots. The .npy reader accepts what numpy.save writes
// for the dtypes gcq uses; anything else is an error that says what was found. Its header
// parser also reads the members of .npz archives (core/npz.cpp).
#include "gcq/core/io.h"

#include <jpeglib.h>
#include <png.h>
#include <setjmp.h>
#include <sys/wait.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>

#include "gcq/core/common.h"
#include "gcq/core/npz.h"

namespace gcq {

bool file_exists(const std::string& path) { return std::filesystem::exists(path); }

// ---------------------------------------------------------------------------- npy

namespace {

struct NpyType {
  const char* descr;
  torch::ScalarType type;
};
const NpyType kNpyTypes[] = {
    {"<f4", torch::kFloat32}, {"<f8", torch::kFloat64}, {"|i1", torch::kInt8},
    {"<i2", torch::kInt16},   {"<i4", torch::kInt32},   {"<i8", torch::kInt64},
    {"|u1", torch::kUInt8},   {"|b1", torch::kBool},
};

// Value of `key` in the header dict, e.g. "'descr': '<f4'" -> "<f4"; empty when absent.
std::string header_field(const std::string& h, const std::string& key) {
  size_t p = h.find("'" + key + "'");
  if (p == std::string::npos) return "";
  p = h.find(':', p);
  if (p == std::string::npos) return "";
  ++p;
  while (p < h.size() && h[p] == ' ') ++p;
  if (p >= h.size()) return "";
  if (h[p] == '\'') {
    size_t e = h.find('\'', p + 1);
    return e == std::string::npos ? "" : h.substr(p + 1, e - p - 1);
  }
  if (h[p] == '(') {
    size_t e = h.find(')', p);
    return e == std::string::npos ? "" : h.substr(p, e - p + 1);
  }
  size_t e = h.find_first_of(",}", p);
  return h.substr(p, e == std::string::npos ? std::string::npos : e - p);
}

}  // namespace

std::string npy_dtype_name(torch::ScalarType t) {
  switch (t) {
    case torch::kUInt8: return "uint8";
    case torch::kInt8: return "int8";
    case torch::kInt16: return "int16";
    case torch::kInt32: return "int32";
    case torch::kInt64: return "int64";
    case torch::kFloat32: return "float32";
    case torch::kFloat64: return "float64";
    case torch::kBool: return "bool";
    default: return dtype_str(t);
  }
}

void check_array(const char* op, const std::string& name, const torch::Tensor& t, torch::ScalarType dtype,
                 const std::vector<int64_t>& shape, const std::string& why) {
  GCQ_CHECK(t.defined(), op, name << ": missing (undefined tensor)");
  GCQ_CHECK(t.scalar_type() == dtype, op,
            name << ": dtype " << npy_dtype_name(t.scalar_type()) << ", expected " << npy_dtype_name(dtype));
  GCQ_CHECK(t.sizes() == torch::IntArrayRef(shape), op,
            name << ": shape " << shape_str(t.sizes()) << ", expected " << shape_str(shape) << " " << why);
}

NpyHeader read_npy_header(const std::function<int64_t(char*, int64_t)>& read, const std::string& where,
                          const char* op) {
  char magic[8];
  GCQ_CHECK(read(magic, 8) == 8 && std::memcmp(magic, "\x93NUMPY", 6) == 0, op,
            where << ": not a .npy file (bad magic bytes)");
  const int major = static_cast<unsigned char>(magic[6]);
  GCQ_CHECK(major >= 1 && major <= 3, op, where << ": unsupported .npy format version " << major);
  const int64_t len_bytes = major == 1 ? 2 : 4;
  unsigned char b[4] = {0, 0, 0, 0};
  GCQ_CHECK(read(reinterpret_cast<char*>(b), len_bytes) == len_bytes, op, where << ": truncated or corrupt header");
  const uint32_t hlen = b[0] | (b[1] << 8) | (b[2] << 16) | (static_cast<uint32_t>(b[3]) << 24);
  GCQ_CHECK(hlen < (1u << 20), op, where << ": truncated or corrupt header");
  std::string header(hlen, '\0');
  GCQ_CHECK(read(header.data(), hlen) == static_cast<int64_t>(hlen), op, where << ": truncated header");

  NpyHeader out;
  out.data_offset = 8 + len_bytes + hlen;
  out.descr = header_field(header, "descr");
  const std::string order = header_field(header, "fortran_order");
  const std::string shape_s = header_field(header, "shape");
  GCQ_CHECK(!out.descr.empty() && !shape_s.empty(), op,
            where << ": header lacks 'descr' or 'shape': "
                  << first_line(header.substr(0, header.find_last_not_of(" \n") + 1)));
  GCQ_CHECK(order.find("False") != std::string::npos, op,
            where << ": Fortran-ordered arrays are not supported; save with numpy.ascontiguousarray");
  bool found = false;
  for (const auto& t : kNpyTypes)
    if (out.descr == t.descr) out.dtype = t.type, found = true;
  GCQ_CHECK(found, op, where << ": dtype '" << out.descr
                             << "' is not supported (expected one of <f4 <f8 |i1 <i2 <i4 <i8 |u1 |b1)");
  {
    GCQ_CHECK(shape_s.size() >= 2 && shape_s.front() == '(' && shape_s.back() == ')', op,
              where << ": cannot parse shape " << shape_s);
    std::string s = shape_s.substr(1, shape_s.size() - 2);
    size_t p = 0;
    while (p < s.size()) {
      while (p < s.size() && (s[p] == ' ' || s[p] == ',')) ++p;
      if (p >= s.size()) break;
      size_t e = s.find(',', p);
      std::string tok = s.substr(p, e == std::string::npos ? std::string::npos : e - p);
      try {
        size_t used = 0;
        long long v = std::stoll(tok, &used);
        GCQ_CHECK(v >= 0, op, where << ": negative dimension in shape " << shape_s);
        GCQ_CHECK(tok.find_first_not_of(" L", used) == std::string::npos, op,
                  where << ": cannot parse shape " << shape_s);
        out.shape.push_back(v);
      } catch (const std::logic_error&) {
        fail(op, where + ": cannot parse shape " + shape_s);
      }
      if (e == std::string::npos) break;
      p = e + 1;
    }
  }
  const int64_t item = static_cast<int64_t>(c10::elementSize(out.dtype));
  out.numel = 1;
  for (const int64_t d : out.shape) {
    GCQ_CHECK(d == 0 || out.numel <= ((int64_t{1} << 62) / item) / d, op,
              where << ": shape " << shape_s << " of " << out.descr << " is too large (2^62 bytes or more)");
    out.numel *= d;
  }
  out.data_bytes = out.numel * item;
  return out;
}

torch::Tensor load_npy(const std::string& path) {
  const char* op = "gcq::load_npy";
  std::ifstream f(path, std::ios::binary);
  GCQ_CHECK(f.good(), op, path << ": cannot open the file");
  const auto header = read_npy_header(
      [&](char* dst, int64_t n) {
        f.read(dst, n);
        return static_cast<int64_t>(f.gcount());
      },
      path, op);
  std::error_code ec;
  const auto file_bytes = static_cast<int64_t>(std::filesystem::file_size(path, ec));
  GCQ_CHECK(!ec && file_bytes - header.data_offset >= header.data_bytes, op,
            path << ": truncated data: shape " << shape_str(header.shape) << " of " << header.descr << " needs "
                 << header.data_bytes << " bytes, the file has " << (ec ? 0 : file_bytes - header.data_offset)
                 << " after its header");
  auto t = torch::empty(header.shape, torch::TensorOptions().dtype(header.dtype));
  const auto bytes = static_cast<std::streamsize>(header.data_bytes);
  f.read(static_cast<char*>(t.data_ptr()), bytes);
  GCQ_CHECK(f.gcount() == bytes, op,
            path << ": truncated data: shape " << shape_str(header.shape) << " of " << header.descr << " needs "
                 << bytes << " bytes, the file has " << f.gcount());
  return t;
}

std::string npy_header(const torch::Tensor& t, const std::string& where) {
  const char* descr = nullptr;
  for (const auto& d : kNpyTypes)
    if (d.type == t.scalar_type()) descr = d.descr;
  GCQ_CHECK(descr, "gcq::save_npy", where << ": cannot save dtype " << dtype_str(t.scalar_type()));
  std::string header = std::string("{'descr': '") + descr + "', 'fortran_order': False, 'shape': (";
  for (int64_t i = 0; i < t.dim(); ++i) header += std::to_string(t.size(i)) + ", ";
  if (t.dim() > 1) header.resize(header.size() - 2);
  if (t.dim() == 1) header.resize(header.size() - 1);
  header += "), }";
  // Pad so that magic (6) + version (2) + length (2) + header is a multiple of 64.
  while ((10 + header.size() + 1) % 64 != 0) header += ' ';
  header += '\n';
  const uint16_t n = static_cast<uint16_t>(header.size());
  const char len[2] = {static_cast<char>(n & 0xff), static_cast<char>(n >> 8)};
  return std::string("\x93NUMPY\x01\x00", 8) + std::string(len, 2) + header;
}

void save_npy(const std::string& path, const torch::Tensor& tensor) {
  auto t = tensor.detach().to(torch::kCPU).contiguous();
  const std::string header = npy_header(t, path);
  atomic_write(path, [&](std::ostream& f) {
    f.write(header.data(), static_cast<std::streamsize>(header.size()));
    f.write(static_cast<const char*>(t.data_ptr()), static_cast<std::streamsize>(t.numel() * t.element_size()));
  });
}

// ---------------------------------------------------------------------------- images

torch::Tensor to_rgb8(const torch::Tensor& image) {
  const char* op = "gcq::to_rgb8";
  auto t = image.detach().to(torch::kCPU);
  GCQ_CHECK(t.dim() == 2 || t.dim() == 3, op, "expected an image (H, W), (H, W, C) or (C, H, W), got " << shape_str(t.sizes()));
  if (t.dim() == 2) t = t.unsqueeze(-1);
  if (t.size(-1) > 4 && t.size(0) <= 4) t = t.permute({1, 2, 0});  // (C, H, W) -> (H, W, C)
  const int64_t c = t.size(-1);
  GCQ_CHECK(c == 1 || c == 3 || c == 4, op, "expected 1, 3 or 4 channels, got shape " << shape_str(image.sizes()));
  if (t.scalar_type() != torch::kUInt8) {
    GCQ_CHECK(t.is_floating_point(), op, "expected uint8 or a float image in [0, 1], got " << dtype_str(t.scalar_type()));
    t = (t.to(torch::kFloat32).nan_to_num(0.0).clamp(0, 1) * 255.0f).round().to(torch::kUInt8);
  }
  if (c == 1) t = t.expand({t.size(0), t.size(1), 3});
  if (c == 4) t = t.narrow(-1, 0, 3);
  return t.contiguous();
}

void save_png(const std::string& path, const torch::Tensor& image) {
  const char* op = "gcq::save_png";
  auto t = image.detach().to(torch::kCPU);
  if (t.dim() == 3 && t.size(-1) == 4) {
    if (t.scalar_type() != torch::kUInt8) t = (t.to(torch::kFloat32).clamp(0, 1) * 255).round().to(torch::kUInt8);
  } else {
    t = to_rgb8(t);
  }
  t = t.contiguous();
  const int h = static_cast<int>(t.size(0)), w = static_cast<int>(t.size(1)), c = static_cast<int>(t.size(2));
  GCQ_CHECK(h > 0 && w > 0, op, path << ": empty image " << shape_str(t.sizes()));
  atomic_write_file(path, [&](const std::string& tmp) {
    FILE* fp = std::fopen(tmp.c_str(), "wb");
    GCQ_CHECK(fp, op, path << ": cannot open for writing");
    png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
    png_infop info = png ? png_create_info_struct(png) : nullptr;
    if (!png || !info || setjmp(png_jmpbuf(png))) {
      png_destroy_write_struct(&png, &info);
      std::fclose(fp);
      fail(op, path + ": libpng failed to write the image");
    }
    png_init_io(png, fp);
    png_set_IHDR(png, info, w, h, 8, c == 4 ? PNG_COLOR_TYPE_RGBA : PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE,
                 PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
    png_write_info(png, info);
    auto* base = t.data_ptr<uint8_t>();
    for (int y = 0; y < h; ++y) png_write_row(png, base + static_cast<size_t>(y) * w * c);
    png_write_end(png, nullptr);
    png_destroy_write_struct(&png, &info);
    GCQ_CHECK(std::fclose(fp) == 0, op, path << ": write failed");
  });
}

torch::Tensor load_png(const std::string& path) {
  const char* op = "gcq::load_png";
  FILE* fp = std::fopen(path.c_str(), "rb");
  GCQ_CHECK(fp, op, path << ": cannot open the file");
  unsigned char sig[8];
  if (std::fread(sig, 1, 8, fp) != 8 || png_sig_cmp(sig, 0, 8) != 0) {
    std::fclose(fp);
    fail(op, path + ": not a PNG file");
  }
  // Quiet: warnings (an sRGB profile libpng dislikes, say) are not the user's concern, and
  // an error jumps back to the one-line error below.
  char message[128] = "";
  png_structp png = png_create_read_struct(
      PNG_LIBPNG_VER_STRING, message,
      [](png_structp p, png_const_charp msg) {
        std::snprintf(static_cast<char*>(png_get_error_ptr(p)), 128, "%s", msg);
        png_longjmp(p, 1);
      },
      [](png_structp, png_const_charp) {});
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  // Objects with destructors are made before setjmp: libpng's longjmp skips the destructors
  // of those made after it (a leak, and undefined behaviour).
  torch::Tensor out;
  std::vector<png_bytep> rows;
  if (!png || !info || setjmp(png_jmpbuf(png))) {
    png_destroy_read_struct(&png, &info, nullptr);
    std::fclose(fp);
    fail(op, path + ": corrupt or truncated PNG" + (message[0] ? std::string(" (libpng: ") + message + ")" : ""));
  }
  png_init_io(png, fp);
  png_set_sig_bytes(png, 8);
  png_set_user_limits(png, kMaxImageSide, kMaxImageSide);  // libpng refuses a larger header itself
  png_read_info(png, info);
  const int64_t ih = png_get_image_height(png, info), iw = png_get_image_width(png, info);
  if (ih * iw > kMaxImagePixels) {
    png_destroy_read_struct(&png, &info, nullptr);
    std::fclose(fp);
    fail(op, path + ": " + std::to_string(iw) + " x " + std::to_string(ih) + " pixels, more than the " +
                 std::to_string(kMaxImagePixels) + " an image may have");
  }
  png_set_strip_16(png);
  png_set_packing(png);
  png_set_palette_to_rgb(png);
  png_set_expand_gray_1_2_4_to_8(png);
  if (png_get_valid(png, info, PNG_INFO_tRNS)) png_set_tRNS_to_alpha(png);
  if (png_get_color_type(png, info) == PNG_COLOR_TYPE_GRAY_ALPHA) png_set_strip_alpha(png);
  png_read_update_info(png, info);
  const int h = static_cast<int>(png_get_image_height(png, info));
  const int w = static_cast<int>(png_get_image_width(png, info));
  const int c = png_get_channels(png, info);
  out = torch::empty({h, w, c}, torch::kUInt8);
  rows.assign(static_cast<size_t>(h), nullptr);
  for (int y = 0; y < h; ++y) rows[y] = out.data_ptr<uint8_t>() + static_cast<size_t>(y) * w * c;
  png_read_image(png, rows.data());
  png_destroy_read_struct(&png, &info, nullptr);
  std::fclose(fp);
  return out;
}

namespace {

// libjpeg reports errors through error_exit (and warnings, such as a truncated scan, through
// emit_message with level -1); both jump back with the message, so that a damaged file is an
// error, never a silently grey image.
struct JpegError {
  jpeg_error_mgr mgr;
  jmp_buf jump;
  char message[JMSG_LENGTH_MAX];
};

void jpeg_fail(j_common_ptr cinfo) {
  auto* err = reinterpret_cast<JpegError*>(cinfo->err);
  (*cinfo->err->format_message)(cinfo, err->message);
  longjmp(err->jump, 1);
}

void jpeg_message(j_common_ptr cinfo, int level) {
  if (level < 0) jpeg_fail(cinfo);  // a warning: corrupt or truncated data
}

}  // namespace

torch::Tensor load_jpeg(const std::string& path) {
  const char* op = "gcq::load_jpeg";
  FILE* fp = std::fopen(path.c_str(), "rb");
  GCQ_CHECK(fp, op, path << ": cannot open the file");
  jpeg_decompress_struct cinfo;
  JpegError err;
  cinfo.err = jpeg_std_error(&err.mgr);
  err.mgr.error_exit = jpeg_fail;
  err.mgr.emit_message = jpeg_message;
  torch::Tensor out;
  if (setjmp(err.jump)) {
    jpeg_destroy_decompress(&cinfo);
    std::fclose(fp);
    fail(op, path + ": corrupt or truncated JPEG (" + err.message + ")");
  }
  jpeg_create_decompress(&cinfo);
  jpeg_stdio_src(&cinfo, fp);
  jpeg_read_header(&cinfo, TRUE);
  if (cinfo.jpeg_color_space == JCS_CMYK || cinfo.jpeg_color_space == JCS_YCCK) {
    jpeg_destroy_decompress(&cinfo);
    std::fclose(fp);
    fail(op, path + ": a CMYK JPEG; expected RGB or greyscale");
  }
  const int64_t ih = cinfo.image_height, iw = cinfo.image_width;
  if (ih * iw > kMaxImagePixels) {
    jpeg_destroy_decompress(&cinfo);
    std::fclose(fp);
    fail(op, path + ": " + std::to_string(iw) + " x " + std::to_string(ih) + " pixels, more than the " +
                 std::to_string(kMaxImagePixels) + " an image may have");
  }
  cinfo.out_color_space = cinfo.num_components == 1 ? JCS_GRAYSCALE : JCS_RGB;
  jpeg_start_decompress(&cinfo);
  const int64_t h = cinfo.output_height, w = cinfo.output_width, c = cinfo.output_components;
  out = torch::empty({h, w, c}, torch::kUInt8);
  while (cinfo.output_scanline < cinfo.output_height) {
    JSAMPROW row = out.data_ptr<uint8_t>() + static_cast<size_t>(cinfo.output_scanline) * w * c;
    jpeg_read_scanlines(&cinfo, &row, 1);
  }
  jpeg_finish_decompress(&cinfo);
  jpeg_destroy_decompress(&cinfo);
  std::fclose(fp);
  return out;
}

torch::Tensor load_image(const std::string& path) {
  const char* op = "gcq::load_image";
  std::ifstream in(path, std::ios::binary);
  GCQ_CHECK(in, op, path << ": cannot open the file");
  unsigned char sig[8] = {0};
  in.read(reinterpret_cast<char*>(sig), 8);
  const auto got = in.gcount();
  if (got == 8 && png_sig_cmp(sig, 0, 8) == 0) return load_png(path);
  if (got >= 3 && sig[0] == 0xFF && sig[1] == 0xD8 && sig[2] == 0xFF) return load_jpeg(path);
  fail(op, path + ": not a PNG or JPEG file (its first bytes are neither signature)");
}

torch::Tensor colormap(const torch::Tensor& values, double lo, double hi) {
  GCQ_CHECK(values.dim() == 2, "gcq::colormap", "expected (H, W), got " << shape_str(values.sizes()));
  // Viridis at 9 stops, linearly interpolated.
  static const float stops[9][3] = {{68, 1, 84},    {71, 44, 122},  {59, 81, 139},  {44, 113, 142}, {33, 144, 141},
                                    {39, 173, 129}, {92, 200, 99},  {170, 220, 50}, {253, 231, 37}};
  auto v = values.detach().to(torch::kCPU, torch::kFloat64);
  const double span = hi > lo ? hi - lo : 1.0;
  auto x = ((v - lo) / span).clamp(0, 1).nan_to_num(0.0) * 8.0;
  auto i0 = x.floor().clamp(0, 7).to(torch::kLong);
  auto frac = (x - i0.to(torch::kFloat64)).unsqueeze(-1);
  auto table = torch::from_blob(const_cast<float*>(&stops[0][0]), {9, 3}, torch::kFloat32).to(torch::kFloat64);
  auto c0 = table.index({i0});
  auto c1 = table.index({i0 + 1});
  return (c0 + (c1 - c0) * frac).round().clamp(0, 255).to(torch::kUInt8).contiguous();
}

torch::Tensor upscale(const torch::Tensor& image, int64_t factor) {
  GCQ_CHECK(factor >= 1, "gcq::upscale", "factor must be >= 1, got " << factor);
  auto t = to_rgb8(image);
  return t.repeat_interleave(factor, 0).repeat_interleave(factor, 1).contiguous();
}

torch::Tensor tile(const std::vector<torch::Tensor>& images, int64_t cols, int64_t pad, uint8_t background) {
  const char* op = "gcq::tile";
  GCQ_CHECK(!images.empty(), op, "no images to tile");
  GCQ_CHECK(cols >= 1, op, "cols must be >= 1, got " << cols);
  std::vector<torch::Tensor> rgb;
  for (const auto& im : images) rgb.push_back(to_rgb8(im));
  const int64_t h = rgb[0].size(0), w = rgb[0].size(1);
  for (const auto& im : rgb)
    GCQ_CHECK(im.size(0) == h && im.size(1) == w, op,
              "all images must have one size; got " << shape_str(rgb[0].sizes()) << " and " << shape_str(im.sizes()));
  const int64_t n = static_cast<int64_t>(rgb.size());
  cols = std::min(cols, n);
  const int64_t rows = (n + cols - 1) / cols;
  auto out = torch::full({rows * h + (rows + 1) * pad, cols * w + (cols + 1) * pad, 3}, background, torch::kUInt8);
  for (int64_t i = 0; i < n; ++i) {
    const int64_t r = i / cols, c = i % cols;
    out.narrow(0, pad + r * (h + pad), h).narrow(1, pad + c * (w + pad), w).copy_(rgb[i]);
  }
  return out;
}

// ---------------------------------------------------------------------------- json

int json_depth(const std::string& text) {
  int depth = 0, deepest = 0;
  bool in_string = false, escaped = false;
  for (const char c : text) {
    if (in_string) {
      if (escaped) escaped = false;
      else if (c == '\\') escaped = true;
      else if (c == '"') in_string = false;
    } else if (c == '"') {
      in_string = true;
    } else if (c == '[' || c == '{') {
      deepest = std::max(deepest, ++depth);
    } else if (c == ']' || c == '}') {
      --depth;
    }
  }
  return deepest;
}

nlohmann::json parse_json(const std::string& text, const std::string& where, const char* op) {
  const int depth = json_depth(text);
  GCQ_CHECK(depth <= kMaxJsonDepth, op,
            where << ": JSON nested " << depth << " levels deep, expected at most " << kMaxJsonDepth);
  try {
    return nlohmann::json::parse(text);
  } catch (const nlohmann::json::exception& e) {  // parse_error, and out_of_range for numbers past double's range
    fail(op, where + ": not valid JSON: " + e.what());
  }
}

nlohmann::json load_json(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  GCQ_CHECK(f.good(), "gcq::load_json", path << ": cannot open the file");
  const std::string text(std::istreambuf_iterator<char>(f), {});
  return parse_json(text, path);
}

void save_json(const std::string& path, const nlohmann::json& j) {
  atomic_write(path, [&](std::ostream& f) { f << j.dump(2) << "\n"; });
}

// ---------------------------------------------------------------------------- plots

namespace {
std::string gp_quote(const std::string& s) {
  std::string out = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') out += '\\';
    out += c;
  }
  return out + "\"";
}
}  // namespace

void plot_lines(const std::string& png_path, const PlotSpec& spec) {
  const char* op = "gcq::plot_lines";
  GCQ_CHECK(!spec.series.empty(), op, png_path << ": nothing to plot");
  GCQ_CHECK(std::system("command -v gnuplot >/dev/null 2>&1") == 0, op,
            png_path << ": gnuplot is not installed (apt-get install gnuplot-nox, or run scripts/setup.sh)");
  atomic_write_file(png_path, [&](const std::string& tmp) {
    const std::string dat = tmp + ".dat", script = tmp + ".gp";
    {
      std::ofstream d(dat);
      for (const auto& s : spec.series) {
        GCQ_CHECK(s.x.size() == s.y.size(), op, png_path << ": series '" << s.label << "' has " << s.x.size()
                                                           << " x values and " << s.y.size() << " y values");
        for (size_t i = 0; i < s.x.size(); ++i)
          if (std::isfinite(s.x[i]) && std::isfinite(s.y[i]) && (!spec.logy || s.y[i] > 0)) d << s.x[i] << " " << s.y[i] << "\n";
        d << "\n\n";  // gnuplot data block separator
      }
    }
    {
      std::ofstream g(script);
      g << "set terminal pngcairo noenhanced size " << spec.width << "," << spec.height << " font 'sans,11'\n";  // labels verbatim (no _ subscripts)
      g << "set output " << gp_quote(tmp) << "\n";
      g << "set title " << gp_quote(spec.title) << "\n";
      g << "set xlabel " << gp_quote(spec.xlabel) << "\nset ylabel " << gp_quote(spec.ylabel) << "\n";
      // Long labels beside the plot would squeeze it to a sliver: they go below it instead.
      size_t longest = 0;
      for (const auto& s : spec.series) longest = std::max(longest, s.label.size());
      g << "set grid\n" << (longest > 28 ? "set key outside below\n" : "set key outside right\n");
      if (spec.logy) g << "set logscale y\n";
      g << "plot ";
      for (size_t i = 0; i < spec.series.size(); ++i)
        g << (i ? ", " : "") << gp_quote(dat) << " index " << i << " with linespoints pt 7 ps 0.4 lw 2 title "
          << gp_quote(spec.series[i].label);
      g << "\n";
    }
    const std::string cmd = "gnuplot " + gp_quote(script) + " 2>" + gp_quote(tmp + ".err");
    const int rc = std::system(cmd.c_str());
    std::string err;
    {
      std::ifstream e(tmp + ".err");
      err.assign(std::istreambuf_iterator<char>(e), {});
    }
    std::remove(dat.c_str());
    std::remove(script.c_str());
    std::remove((tmp + ".err").c_str());
    GCQ_CHECK(rc == 0 && file_exists(tmp), op, png_path << ": gnuplot failed: " << err);
  });
}

// (..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]
torch::Tensor to_chw(const torch::Tensor& u8) {
  const int64_t n = u8.dim();
  std::vector<int64_t> perm;
  for (int64_t i = 0; i < n - 3; ++i) perm.push_back(i);
  perm.insert(perm.end(), {n - 1, n - 3, n - 2});
  return u8.permute(perm).to(torch::kFloat32).div(255.0).contiguous();
}
// (..., 3, H, W) -> (..., H, W, 3)
torch::Tensor to_hwc(const torch::Tensor& f) {
  const int64_t n = f.dim();
  std::vector<int64_t> perm;
  for (int64_t i = 0; i < n - 3; ++i) perm.push_back(i);
  perm.insert(perm.end(), {n - 2, n - 1, n - 3});
  return f.permute(perm).contiguous();
}

}  // namespace gcq
