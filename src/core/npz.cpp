// .npz members through minizip (core/npz.h). minizip finds the member in the central
// directory and parses its local header; a stored member's bytes are then read straight
// from the archive with pread, so that a 12 GB archive costs what the rows asked for.
// save_npz writes stored members through minizip's zip half.
#include "gcq/core/npz.h"

#include <fcntl.h>
#include <minizip/unzip.h>
#include <minizip/zip.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>
#include <set>

#include "gcq/core/common.h"

namespace gcq {

namespace {

// An open minizip archive, closed on every path out.
struct Unzip {
  unzFile file = nullptr;
  explicit Unzip(const std::string& path) : file(unzOpen64(path.c_str())) {}
  ~Unzip() {
    if (file) unzClose(file);
  }
  Unzip(const Unzip&) = delete;
  Unzip& operator=(const Unzip&) = delete;
};

// The archive's member names, for an error about a missing one.
std::string member_names(unzFile uf) {
  std::string out;
  int n = 0;
  for (int rc = unzGoToFirstFile(uf); rc == UNZ_OK && n < 20; rc = unzGoToNextFile(uf), ++n) {
    char name[256] = {0};
    if (unzGetCurrentFileInfo64(uf, nullptr, name, sizeof name - 1, nullptr, 0, nullptr, 0) != UNZ_OK) break;
    out += (out.empty() ? "'" : ", '") + std::string(name) + "'";
  }
  return out.empty() ? "none" : out;
}

// Reads exactly n bytes at `offset` of fd; returns how many it got (fewer at the file's end).
int64_t pread_full(int fd, void* dst, int64_t n, int64_t offset) {
  int64_t got = 0;
  while (got < n) {
    const ssize_t r = ::pread(fd, static_cast<char*>(dst) + got, static_cast<size_t>(n - got), offset + got);
    if (r <= 0) break;
    got += r;
  }
  return got;
}

}  // namespace

NpzArray::NpzArray(const std::string& path, const std::string& name, const char* op)
    : path_(path), where_(path + ": member '" + name + ".npy'"), op_(op) {
  const std::string member = name + ".npy";
  struct stat st;
  GCQ_CHECK(::stat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode), op, path << ": cannot open the file (no such file)");
  Unzip zip(path);
  GCQ_CHECK(zip.file, op,
            path << ": not a .npz (zip) archive, or a truncated or damaged one (no readable central directory at "
                    "its end)");
  GCQ_CHECK(unzLocateFile(zip.file, member.c_str(), 1) == UNZ_OK, op,
            path << ": no member '" << member << "' (the archive holds " << member_names(zip.file) << ")");
  unz_file_info64 info;
  GCQ_CHECK(unzGetCurrentFileInfo64(zip.file, &info, nullptr, 0, nullptr, 0, nullptr, 0) == UNZ_OK, op,
            where_ << ": damaged central directory entry");
  GCQ_CHECK((info.flag & 1) == 0, op, where_ << ": encrypted; expected a plain numpy archive");
  GCQ_CHECK(info.compression_method == 0 || info.compression_method == Z_DEFLATED, op,
            where_ << ": compression method " << info.compression_method
                   << "; expected stored (numpy.savez) or deflated (numpy.savez_compressed)");
  GCQ_CHECK(unzOpenCurrentFile(zip.file) == UNZ_OK, op,
            where_ << ": damaged local header (minizip cannot open the member)");
  const auto size = static_cast<int64_t>(info.uncompressed_size);
  std::function<int64_t(char*, int64_t)> reader;
  int64_t at = 0;  // bytes of the member read so far
  if (info.compression_method == 0) {
    GCQ_CHECK(info.compressed_size == info.uncompressed_size, op,
              where_ << ": a stored member of " << info.compressed_size << " bytes that claims "
                     << info.uncompressed_size << " uncompressed");
    const auto start = static_cast<int64_t>(unzGetCurrentFileZStreamPos64(zip.file));
    GCQ_CHECK(start > 0 && start <= st.st_size && size <= st.st_size - start, op,
              where_ << ": truncated archive: the member's " << size << " bytes from byte " << start
                     << " end past the file's end (" << st.st_size << " bytes)");
    fd_ = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    GCQ_CHECK(fd_ >= 0, op, path << ": cannot open the file for reading");
    offset_ = start;
    reader = [&](char* dst, int64_t n) {
      n = std::min(n, size - at);
      const int64_t got = pread_full(fd_, dst, n, offset_ + at);
      at += got;
      return got;
    };
  } else {
    // Deflate's best ratio is about 1032:1; a larger claim is a damaged directory.
    GCQ_CHECK(info.uncompressed_size / 1032 <= info.compressed_size + 1024, op,
              where_ << ": claims " << info.uncompressed_size << " bytes inflated from " << info.compressed_size
                     << ": a damaged central directory");
    // The buffer grows with what inflates, not with what the directory claims.
    int64_t got = 0;
    while (got < size) {
      const unsigned chunk = static_cast<unsigned>(std::min<int64_t>(size - got, 1 << 26));
      data_.resize(static_cast<size_t>(got + chunk));
      const int r = unzReadCurrentFile(zip.file, data_.data() + got, chunk);
      GCQ_CHECK(r >= 0, op, where_ << ": damaged compressed data (inflating failed after " << got << " bytes)");
      if (r == 0) break;
      got += r;
    }
    data_.resize(static_cast<size_t>(got));
    GCQ_CHECK(got == size, op,
              where_ << ": truncated compressed data: inflated " << got << " of " << size << " bytes");
    GCQ_CHECK(unzCloseCurrentFile(zip.file) == UNZ_OK, op,
              where_ << ": damaged compressed data (the CRC of the inflated bytes does not match)");
    reader = [&](char* dst, int64_t n) {
      n = std::min(n, size - at);
      std::memcpy(dst, data_.data() + at, static_cast<size_t>(n));
      at += n;
      return n;
    };
  }
  try {
    header_ = read_npy_header(reader, where_, op);
  } catch (...) {
    if (fd_ >= 0) ::close(fd_), fd_ = -1;
    throw;
  }
  auto fail_here = [&](const std::string& msg) {
    if (fd_ >= 0) ::close(fd_), fd_ = -1;
    fail(op, where_ + ": " + msg);
  };
  const int64_t have = size - header_.data_offset;
  if (have < header_.data_bytes)
    fail_here("truncated data: the .npy header says " + shape_str(header_.shape) + " " +
              npy_dtype_name(header_.dtype) + ", " + std::to_string(header_.data_bytes) +
              " bytes, the member holds " + std::to_string(have) + " after its header");
  if (have > header_.data_bytes)
    fail_here(std::to_string(have - header_.data_bytes) + " bytes more than the .npy header's shape " +
              shape_str(header_.shape) + " " + npy_dtype_name(header_.dtype) + " holds");
  offset_ += header_.data_offset;
  row_bytes_ = header_.shape.empty() || header_.shape[0] == 0 ? header_.data_bytes
                                                              : header_.data_bytes / header_.shape[0];
}

NpzArray::~NpzArray() {
  if (fd_ >= 0) ::close(fd_);
}

void NpzArray::read_rows(int64_t first, int64_t count, void* dst) const {
  const int64_t rows = header_.shape.empty() ? 1 : header_.shape[0];
  GCQ_CHECK(first >= 0 && count >= 0 && first + count <= rows, op_,
            where_ << ": rows [" << first << ", " << first + count << ") outside [0, " << rows << ")");
  const int64_t n = count * row_bytes_;
  if (!data_.empty()) {
    std::memcpy(dst, data_.data() + header_.data_offset + first * row_bytes_, static_cast<size_t>(n));
    return;
  }
  const int64_t got = pread_full(fd_, dst, n, offset_ + first * row_bytes_);
  GCQ_CHECK(got == n, op_,
            where_ << ": read " << got << " of " << n << " bytes at row " << first
                   << " (the archive shrank or cannot be read)");
}

void save_npz(const std::string& path, const std::vector<std::pair<std::string, torch::Tensor>>& arrays) {
  const char* op = "gcq::save_npz";
  std::set<std::string> seen;
  for (const auto& a : arrays) {
    GCQ_CHECK(!a.first.empty(), op, path << ": an array without a name");
    GCQ_CHECK(seen.insert(a.first).second, op, path << ": the array name '" << a.first << "' is given twice");
    GCQ_CHECK(a.second.defined(), op, path << ": array '" << a.first << "' is undefined");
  }
  atomic_write_file(path, [&](const std::string& tmp) {
    zipFile zf = zipOpen64(tmp.c_str(), APPEND_STATUS_CREATE);
    GCQ_CHECK(zf, op, path << ": cannot open for writing (does its folder exist, and may it be written?)");
    bool closed = false;
    auto close_all = [&] {
      if (!closed) zipClose(zf, nullptr), closed = true;
    };
    try {
      for (const auto& a : arrays) {
        const auto t = a.second.detach().to(torch::kCPU).contiguous();
        const std::string member = a.first + ".npy", header = npy_header(t, path + ": member '" + member + "'");
        const int64_t data = t.numel() * t.element_size();
        const int zip64 = static_cast<int64_t>(header.size()) + data >= 0xffffffffLL ? 1 : 0;
        zip_fileinfo info;
        std::memset(&info, 0, sizeof info);
        GCQ_CHECK(zipOpenNewFileInZip64(zf, member.c_str(), &info, nullptr, 0, nullptr, 0, nullptr, 0, 0, zip64) == ZIP_OK,
                  op, path << ": cannot start member '" << member << "'");
        auto write = [&](const char* p, int64_t n) {
          while (n > 0) {
            const unsigned chunk = static_cast<unsigned>(std::min<int64_t>(n, 1 << 30));
            GCQ_CHECK(zipWriteInFileInZip(zf, p, chunk) == ZIP_OK, op,
                      path << ": write failed in member '" << member << "' (disk full?)");
            p += chunk, n -= chunk;
          }
        };
        write(header.data(), static_cast<int64_t>(header.size()));
        write(static_cast<const char*>(t.data_ptr()), data);
        GCQ_CHECK(zipCloseFileInZip(zf) == ZIP_OK, op, path << ": cannot finish member '" << member << "'");
      }
      closed = true;
      GCQ_CHECK(zipClose(zf, nullptr) == ZIP_OK, op, path << ": cannot write the archive's directory (disk full?)");
    } catch (...) {
      close_all();
      throw;
    }
  });
}

}  // namespace gcq
