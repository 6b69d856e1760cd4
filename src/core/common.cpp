// Errors, shape strings, atomic writes and thread setup.
#include "gcq/core/common.h"

#include <dlfcn.h>
#include <malloc.h>
#include <unistd.h>

#include <climits>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <thread>

namespace gcq {

void fail(const std::string& op, const std::string& msg) { throw Error("[" + op + "] " + msg); }

std::string first_line(const std::string& s, size_t max_len) { return s.substr(0, std::min(s.find('\n'), max_len)); }

std::string user_message(const std::exception& e, bool debug) {
  if (debug || dynamic_cast<const Error*>(&e)) return e.what();  // gcq's own messages may list lines on purpose
  if (const auto* ce = dynamic_cast<const c10::Error*>(&e)) return first_line(ce->what_without_backtrace(), 1000);
  return first_line(e.what(), 1000);
}

std::string error_line(const std::string& command, const std::exception& e, bool debug) {
  const bool from_torch = dynamic_cast<const c10::Error*>(&e) != nullptr;
  std::string message = user_message(e, debug);
  const std::string own = "[" + command + "] ";  // the command names itself once
  if (message.rfind(own, 0) == 0) message = message.substr(own.size());
  std::string line = command + ": error: " + (from_torch ? "[LibTorch] " : "") + message;
  if (from_torch && !debug) line += " (--debug or GCQ_DEBUG=1 shows the C++ backtrace)";
  return line;
}

std::string shape_str(torch::IntArrayRef sizes) {
  std::ostringstream os;
  os << "(";
  for (size_t i = 0; i < sizes.size(); ++i) os << (i ? ", " : "") << sizes[i];
  os << ")";
  return os.str();
}

std::string dtype_str(torch::ScalarType t) { return c10::toString(t); }

static std::string tmp_name(const std::string& path) {
  return path + ".tmp." + std::to_string(::getpid());
}

void atomic_write_file(const std::string& path, const std::function<void(const std::string&)>& write) {
  const std::string tmp = tmp_name(path);
  try {
    write(tmp);
  } catch (...) {
    std::remove(tmp.c_str());
    throw;
  }
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);
  if (ec) {
    std::remove(tmp.c_str());
    fail("gcq::atomic_write", path + ": cannot rename the temporary file into place: " + ec.message());
  }
}

void atomic_write(const std::string& path, const std::function<void(std::ostream&)>& write) {
  atomic_write_file(path, [&](const std::string& tmp) {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    GCQ_CHECK(f.good(), "gcq::atomic_write", path << ": cannot open for writing");
    write(f);
    f.flush();
    GCQ_CHECK(f.good(), "gcq::atomic_write", path << ": write failed (disk full?)");
  });
}

void make_dirs(const std::string& path) {
  if (path.empty()) return;
  std::error_code ec;
  std::filesystem::create_directories(path, ec);
  GCQ_CHECK(!ec && std::filesystem::is_directory(path), "gcq::make_dirs",
            path << ": cannot create directory" << (ec ? ": " + ec.message() : std::string()));
}

void tune_allocator() {
  // glibc maps every large tensor with mmap and unmaps it on free, so each training step
  // page-faults its buffers in afresh; on small VMs that costs more than the arithmetic
  // (measured: 0.5 s to first-touch 134 MB, 8 ms to refill it). Keep freed memory instead.
  static bool done = false;
  if (done) return;
  done = true;
  mallopt(M_MMAP_MAX, 0);
  mallopt(M_TRIM_THRESHOLD, INT_MAX);
  mallopt(M_TOP_PAD, 64 << 20);
}

int setup_threads(int n) {
  tune_allocator();
  if (n <= 0) {
    const char* env = std::getenv("GCQ_THREADS");
    if (env && *env) n = std::atoi(env);
  }
  if (n <= 0) n = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  at::set_num_threads(n);
  // OpenBLAS (Debian's pthread build) keeps a pool of its own, one thread a core, whose idle
  // workers spin. Under LibTorch's n intra-op threads that is 2n threads on n cores: the
  // default ViT step took 0.96 s with both pools at 2 threads, 0.65 s with OpenBLAS at 1
  // and LibTorch at 2, 0.67 s with LibTorch at 1 (2 cores, bench: gcq train, 20 steps). So
  // when LibTorch runs several threads, OpenBLAS runs one, unless OPENBLAS_NUM_THREADS says.
  if (n > 1 && !std::getenv("OPENBLAS_NUM_THREADS"))
    if (auto* set = reinterpret_cast<void (*)(int)>(dlsym(RTLD_DEFAULT, "openblas_set_num_threads"))) set(1);
  return n;
}

}  // namespace gcq
