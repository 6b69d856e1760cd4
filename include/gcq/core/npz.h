// One array of a .npz archive (numpy.savez, numpy.savez_compressed) read through minizip,
// without reading the archive whole: a stored member by random access at its data offset
// (the real datasets' archives are many gigabytes), a deflated one inflated into memory
// once. The member's .npy header goes through io.h's parser. Writing: save_npz, stored
// members only (as numpy.savez; left out: compressed archives).
#pragma once
#include <torch/torch.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "gcq/core/io.h"

namespace gcq {

class NpzArray {
 public:
  // Opens member `name` ("images": the member images.npy) of the archive at `path`. Errors
  // (from op) name the file and the member: a missing file or member (listing those there),
  // a damaged or truncated archive, a compression other than stored or deflated, a bad
  // .npy header, data shorter or longer than the header's shape.
  NpzArray(const std::string& path, const std::string& name, const char* op = "gcq::NpzArray");
  ~NpzArray();
  NpzArray(const NpzArray&) = delete;
  NpzArray& operator=(const NpzArray&) = delete;

  const NpyHeader& header() const { return header_; }
  bool stored() const { return data_.empty() && fd_ >= 0; }
  // "archive.npz: member 'images.npy'", for errors about the array's contents.
  const std::string& where() const { return where_; }
  int64_t row_bytes() const { return row_bytes_; }  // bytes of one entry of the first dimension
  // Copies rows [first, first + count) into dst (count * row_bytes() bytes); thread-safe
  // (positioned reads of the archive, or of the inflated copy).
  void read_rows(int64_t first, int64_t count, void* dst) const;

 private:
  std::string path_, where_;
  const char* op_;
  NpyHeader header_;
  int fd_ = -1;                  // a stored member: the archive, read at offset_
  int64_t offset_ = 0;           // the archive's byte where the array's data starts
  std::vector<uint8_t> data_;    // a deflated member: the whole inflated .npy
  int64_t row_bytes_ = 0;
};

// The .npy bytes before the data of contiguous CPU tensor t (format version 1, header padded
// to 64 bytes; save_npy writes the same); `where` names the file in the error for an
// unsupported dtype. Defined with io.h's .npy code.
std::string npy_header(const torch::Tensor& t, const std::string& where);

// Writes `arrays` as an .npz archive, as numpy.savez does: one stored member "name.npy" per
// array, in the order given, each with its own dtype and shape (C order), atomically. Empty
// or repeated names are an error, and so is a file that cannot be written.
void save_npz(const std::string& path, const std::vector<std::pair<std::string, torch::Tensor>>& arrays);

}  // namespace gcq
