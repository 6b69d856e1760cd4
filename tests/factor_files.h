// Small files in the real layouts of 3DShapes (HDF5: 'images', 'labels') and MPI3D (.npz:
// 'images.npy', stored or deflated), written by the tests themselves through HDF5's C API
// and minizip. Their images draw each factor's value as a band of its own, so every
// combination has its own image and the truth is always the nearest.
#pragma once
#include <hdf5.h>
#include <minizip/zip.h>
#include <unistd.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "gcq/core/io.h"
#include "scratch.h"

namespace gcq::test {

// The image of factor values f (of `sizes`) at side H: band k of the F bands of rows shows
// factor k's value in channel k % 3, over a floor of 20 * (k + 1) in the other channels.
inline void factor_image(const std::vector<int64_t>& f, const std::vector<int64_t>& sizes, int64_t H, uint8_t* dst) {
  const int64_t F = static_cast<int64_t>(sizes.size());
  for (int64_t y = 0; y < H; ++y) {
    const int64_t k = std::min(F - 1, y * F / H);
    const auto n = sizes[static_cast<size_t>(k)];
    const auto level = static_cast<uint8_t>(40 + (n > 1 ? 200 * f[static_cast<size_t>(k)] / (n - 1) : 0));
    for (int64_t x = 0; x < H; ++x)
      for (int64_t c = 0; c < 3; ++c)
        dst[(y * H + x) * 3 + c] = c == k % 3 ? level : static_cast<uint8_t>(20 * (k + 1) + x);
  }
}

// Every combination's image in C order of the factors: uint8 (N, H, H, 3).
inline torch::Tensor factor_images(const std::vector<int64_t>& sizes, int64_t H) {
  int64_t N = 1;
  for (auto s : sizes) N *= s;
  auto out = torch::empty({N, H, H, 3}, torch::kUInt8);
  std::vector<int64_t> f(sizes.size(), 0);
  for (int64_t i = 0; i < N; ++i) {
    factor_image(f, sizes, H, out.data_ptr<uint8_t>() + i * H * H * 3);
    for (size_t k = sizes.size(); k-- > 0;) {
      if (++f[k] < sizes[k]) break;
      f[k] = 0;
    }
  }
  return out;
}

// A 3DShapes-like .h5 and its variants for corruption tests.
struct H5Layout {
  std::vector<int64_t> sizes = {3, 2, 3, 3, 2, 5};
  int64_t side = 16;
  bool float_images = false;          // float32 images instead of uint8
  std::vector<hsize_t> image_dims;    // other dims (zeros written); empty: (N, side, side, 3)
  bool int_labels = false;            // int64 labels instead of float64
  bool images = true, labels = true;  // write the member
  bool swap_rows = false;             // two label rows swapped: not C order
  bool latest_format = false;         // HDF5's newest format (checksummed metadata)
  bool chunked = false;               // images chunked one image a chunk
  int64_t rows = -1;                  // write only the first rows images and labels (-1: all)
};

inline void write_shapes_h5(const std::string& path, const H5Layout& l = {}) {
  H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);
  const int64_t F = static_cast<int64_t>(l.sizes.size());
  int64_t grid = 1;
  for (auto s : l.sizes) grid *= s;
  const int64_t N = l.rows >= 0 ? l.rows : grid;
  hid_t fapl = H5Pcreate(H5P_FILE_ACCESS);
  if (l.latest_format) H5Pset_libver_bounds(fapl, H5F_LIBVER_LATEST, H5F_LIBVER_LATEST);
  hid_t file = H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, fapl);
  H5Pclose(fapl);
  if (file < 0) throw std::runtime_error("cannot create " + path);
  if (l.images) {
    std::vector<hsize_t> dims = l.image_dims;
    if (dims.empty()) dims = {static_cast<hsize_t>(N), static_cast<hsize_t>(l.side), static_cast<hsize_t>(l.side), 3};
    hid_t space = H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr);
    hid_t dcpl = H5Pcreate(H5P_DATASET_CREATE);
    if (l.chunked) {
      std::vector<hsize_t> chunk = dims;
      chunk[0] = 1;
      H5Pset_chunk(dcpl, static_cast<int>(chunk.size()), chunk.data());
    }
    hid_t set = H5Dcreate2(file, "images", l.float_images ? H5T_IEEE_F32LE : H5T_STD_U8LE, space, H5P_DEFAULT, dcpl,
                           H5P_DEFAULT);
    torch::Tensor data = l.image_dims.empty()
                             ? factor_images(l.sizes, l.side).narrow(0, 0, N).contiguous()
                             : torch::zeros(std::vector<int64_t>(dims.begin(), dims.end()), torch::kUInt8);
    if (l.float_images) data = data.to(torch::kFloat32).contiguous();
    H5Dwrite(set, l.float_images ? H5T_NATIVE_FLOAT : H5T_NATIVE_UINT8, H5S_ALL, H5S_ALL, H5P_DEFAULT, data.data_ptr());
    H5Dclose(set);
    H5Pclose(dcpl);
    H5Sclose(space);
  }
  if (l.labels) {
    // Values like the real file's: hues in [0, 1), scale 0.75 to 1.25, shape ids, angles.
    std::vector<double> rows(static_cast<size_t>(N * F));
    std::vector<int64_t> f(static_cast<size_t>(F), 0);
    for (int64_t i = 0; i < N; ++i) {
      for (int64_t k = 0; k < F; ++k) {
        const double n = static_cast<double>(l.sizes[static_cast<size_t>(k)]), v = static_cast<double>(f[k]);
        const double last = std::max(1.0, n - 1);
        rows[static_cast<size_t>(i * F + k)] =
            k < 3 ? v / n : k == 3 ? 0.75 + 0.5 * v / last : k == 4 ? v : -30 + 60 * v / last;
      }
      for (int64_t k = F; k-- > 0;) {
        if (++f[static_cast<size_t>(k)] < l.sizes[static_cast<size_t>(k)]) break;
        f[static_cast<size_t>(k)] = 0;
      }
    }
    if (l.swap_rows)
      for (int64_t k = 0; k < F; ++k) std::swap(rows[static_cast<size_t>(F + k)], rows[static_cast<size_t>(2 * F + k)]);
    const hsize_t dims[2] = {static_cast<hsize_t>(N), static_cast<hsize_t>(F)};
    hid_t space = H5Screate_simple(2, dims, nullptr);
    hid_t set = H5Dcreate2(file, "labels", l.int_labels ? H5T_STD_I64LE : H5T_IEEE_F64LE, space, H5P_DEFAULT,
                           H5P_DEFAULT, H5P_DEFAULT);
    if (l.int_labels) {
      std::vector<int64_t> ints(rows.begin(), rows.end());
      H5Dwrite(set, H5T_NATIVE_INT64, H5S_ALL, H5S_ALL, H5P_DEFAULT, ints.data());
    } else {
      H5Dwrite(set, H5T_NATIVE_DOUBLE, H5S_ALL, H5S_ALL, H5P_DEFAULT, rows.data());
    }
    H5Dclose(set);
    H5Sclose(space);
  }
  H5Fclose(file);
}

// A .npy file's bytes: a version 1.0 header of `descr` and `shape` (padded as numpy pads it),
// then `data` as given (which need not match, for corruption tests).
inline std::string npy_bytes(const std::string& descr, const std::vector<int64_t>& shape, const std::string& data) {
  std::string header = "{'descr': '" + descr + "', 'fortran_order': False, 'shape': (";
  for (size_t i = 0; i < shape.size(); ++i)
    header += std::to_string(shape[i]) + (shape.size() == 1 ? "," : i + 1 < shape.size() ? ", " : "");
  header += "), }";
  while ((10 + header.size() + 1) % 64 != 0) header += ' ';
  header += '\n';
  std::string out("\x93NUMPY\x01\x00", 8);
  out += static_cast<char>(header.size() & 0xff);
  out += static_cast<char>(header.size() >> 8);
  return out + header + data;
}

inline std::string tensor_bytes(const torch::Tensor& t) {
  auto c = t.contiguous();
  return std::string(static_cast<const char*>(c.data_ptr()), static_cast<size_t>(c.numel() * c.element_size()));
}

// A zip archive of named members, stored (numpy.savez) or deflated (numpy.savez_compressed),
// zip64 extra fields as numpy writes them.
inline void write_zip(const std::string& path, const std::vector<std::pair<std::string, std::string>>& members,
                      bool deflated) {
  zipFile zf = zipOpen64(path.c_str(), APPEND_STATUS_CREATE);
  if (!zf) throw std::runtime_error("cannot create " + path);
  for (const auto& [name, bytes] : members) {
    zip_fileinfo info;
    std::memset(&info, 0, sizeof info);
    zipOpenNewFileInZip64(zf, name.c_str(), &info, nullptr, 0, nullptr, 0, nullptr, deflated ? Z_DEFLATED : 0,
                          deflated ? 6 : 0, 1);
    zipWriteInFileInZip(zf, bytes.data(), static_cast<unsigned>(bytes.size()));
    zipCloseFileInZip(zf);
  }
  zipClose(zf, nullptr);
}

// An MPI3D-like archive of `sizes` (seven factors) at side H.
inline void write_mpi3d_npz(const std::string& path, const std::vector<int64_t>& sizes, int64_t H, bool deflated) {
  const auto images = factor_images(sizes, H);
  write_zip(path, {{"images.npy", npy_bytes("|u1", images.sizes().vec(), tensor_bytes(images))}}, deflated);
}

inline std::string read_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}
inline void write_file_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream(path, std::ios::binary | std::ios::trunc) << bytes;
}

// The files the conformance test and the factor-file tests share, written once per
// process: a 3DShapes layout of sizes (3, 2, 3, 3, 2, 5) and an MPI3D layout of sizes
// (2, 2, 2, 2, 3, 4, 5) (data.factors kMpi3dTestFactors), both at 16 x 16 pixels.
inline const std::vector<int64_t> kShapesTestSizes = {3, 2, 3, 3, 2, 5};
inline const std::vector<int64_t> kMpi3dTestSizes = {2, 2, 2, 2, 3, 4, 5};
inline const char* const kMpi3dTestFactors = "2,2,2,2,3,4,5";
inline std::string shared_test_file(const std::string& name) {
  const auto dir = scratch_root() / "factor_files";
  std::filesystem::create_directories(dir);
  const auto path = (dir / name).string();
  if (!std::filesystem::exists(path)) {
    const auto tmp = path + ".tmp";
    if (name == "3dshapes.h5") write_shapes_h5(tmp);
    else write_mpi3d_npz(tmp, kMpi3dTestSizes, 16, name == "mpi3d_deflated.npz");
    std::filesystem::rename(tmp, path);
  }
  return path;
}

}  // namespace gcq::test
