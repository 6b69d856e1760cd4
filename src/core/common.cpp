// Errors, shape strings, atomic writes and thread setup.
#include "gcq/core/common.h"
#include "gcq/core/simd.h"

#include <dlfcn.h>
#include <fcntl.h>
#include <malloc.h>
#include <unistd.h>

#include <climits>
#include <atomic>
#include <cerrno>
#include <csignal>
#include <cstring>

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

bool ends_with(const std::string& s, const std::string& tail) {
  return s.size() >= tail.size() && s.compare(s.size() - tail.size(), tail.size(), tail) == 0;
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

namespace {

// fsync of a file or folder; false when the system refuses.
bool sync_path(const std::string& path, bool directory) {
  const int fd = ::open(path.c_str(), (directory ? O_RDONLY | O_DIRECTORY : O_RDONLY) | O_CLOEXEC);
  if (fd < 0) return false;
  const bool ok = ::fsync(fd) == 0;
  ::close(fd);
  return ok;
}

std::string parent_of(const std::string& path) {
  const auto p = std::filesystem::path(path).parent_path();
  return p.empty() ? "." : p.string();
}

}  // namespace

void atomic_write_file(const std::string& path, const std::function<void(const std::string&)>& write, bool durable) {
  const std::string tmp = tmp_name(path);
  try {
    write(tmp);
    if (durable && !sync_path(tmp, false))
      fail("gcq::atomic_write", path + ": cannot flush the new file to the disk: " + std::strerror(errno));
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
  if (durable) sync_path(parent_of(path), true);  // the rename itself; some filesystems refuse: not an error
}

void atomic_write(const std::string& path, const std::function<void(std::ostream&)>& write, bool durable) {
  atomic_write_file(path, [&](const std::string& tmp) {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    GCQ_CHECK(f.good(), "gcq::atomic_write", path << ": cannot open for writing: " << std::strerror(errno));
    write(f);
    f.flush();
    GCQ_CHECK(f.good(), "gcq::atomic_write", path << ": write failed (disk full?): " << std::strerror(errno));
    f.close();
    GCQ_CHECK(!f.fail(), "gcq::atomic_write", path << ": write failed (disk full?): " << std::strerror(errno));
  }, durable);
}

int remove_stale_temporaries(const std::string& dir, const std::vector<std::string>& names) {
  std::error_code ec;
  int removed = 0;
  for (const auto& entry : std::filesystem::directory_iterator(dir, ec)) {
    const std::string file = entry.path().filename().string();
    for (const auto& name : names) {
      const std::string prefix = name + ".tmp.";
      if (file.rfind(prefix, 0) != 0) continue;
      const std::string pid = file.substr(prefix.size());
      if (pid.empty() || pid.find_first_not_of("0123456789") != std::string::npos) continue;
      const long p = std::strtol(pid.c_str(), nullptr, 10);
      if (p == ::getpid() || (::kill(static_cast<pid_t>(p), 0) == 0 || errno == EPERM)) continue;  // alive
      if (std::filesystem::remove(entry.path(), ec)) ++removed;
    }
  }
  return removed;
}

// ---------------------------------------------------------------------------- stopping

namespace {

volatile std::sig_atomic_t g_stop_signal = 0;
std::atomic<int> g_listeners{0};

extern "C" void on_stop_signal(int sig) {
  if (g_listeners.load() == 0 || g_stop_signal != 0) {
    std::signal(sig, SIG_DFL);  // nobody to stop cleanly, or asked twice: end as the signal would
    std::raise(sig);
    return;
  }
  g_stop_signal = sig;
  static const char msg[] = "\ngcq: stopping after this step and saving the state (signal again to stop at once)\n";
  const ssize_t ignored = ::write(2, msg, sizeof msg - 1);
  (void)ignored;
}

}  // namespace

void install_stop_handlers() {
  struct sigaction sa {};
  sa.sa_handler = on_stop_signal;
  sigemptyset(&sa.sa_mask);
  sa.sa_flags = SA_RESTART;  // a system call under way finishes; the loop checks between steps
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);
  // A file-size limit (ulimit -f) makes writes fail with EFBIG, reported as write errors,
  // instead of killing the process.
  std::signal(SIGXFSZ, SIG_IGN);
}

int stop_signal() { return g_stop_signal; }

StopListening::StopListening() { ++g_listeners; }
StopListening::~StopListening() { --g_listeners; }

std::string signal_name(int signal) {
  switch (signal) {
    case SIGINT: return "SIGINT";
    case SIGTERM: return "SIGTERM";
    default: return "signal " + std::to_string(signal);
  }
}

int64_t failpoint(const std::string& name) {
  const char* env = std::getenv("GCQ_FAILPOINT");
  if (!env || !*env) return 0;
  std::stringstream all(env);
  std::string item;
  while (std::getline(all, item, ',')) {
    const auto colon = item.find(':');
    if (item.substr(0, colon) != name) continue;
    return colon == std::string::npos ? 1 : std::strtoll(item.c_str() + colon + 1, nullptr, 10);
  }
  return 0;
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
  // and LibTorch at 2 (2 cores, bench: gcq train, 20 steps). So when LibTorch runs several
  // threads, OpenBLAS runs one, unless OPENBLAS_NUM_THREADS says; gcq's own products then run
  // on oneDNN, or on OpenBLAS split over LibTorch's threads (nets/linear.h). With all cores
  // every backbone's step is fastest (docs/benchmarks.md: vit 461 ms at 2 threads, 667 at 1).
  if (n > 1 && !std::getenv("OPENBLAS_NUM_THREADS"))
    if (auto* set = reinterpret_cast<void (*)(int)>(dlsym(RTLD_DEFAULT, "openblas_set_num_threads"))) set(1);
  simd_enabled();  // reads GCQ_SIMD now: a bad value is an error at start, not inside a kernel's threads
  return n;
}

namespace {
torch::Device& chosen_device() {
  static torch::Device d(torch::kCPU);
  return d;
}
}  // namespace

bool cuda_usable() { return torch::cuda::is_available() && torch::cuda::device_count() > 0; }

torch::Device parse_device(const std::string& text, const std::string& where) {
  const bool cuda = text == "cuda" || text.rfind("cuda:", 0) == 0;
  GCQ_CHECK(text == "cpu" || cuda, where, "expected cpu, cuda or cuda:N, got '" << text << "'");
  if (!cuda) return torch::Device(torch::kCPU);
  int64_t index = 0;
  if (text.size() > 5) {
    const auto digits = text.substr(5);
    GCQ_CHECK(!digits.empty() && digits.size() < 4 && digits.find_first_not_of("0123456789") == std::string::npos, where,
              "expected cuda:N with N a device number, got '" << text << "'");
    index = std::stoll(digits);
  }
  GCQ_CHECK(torch::cuda::is_available(), where,
            text << " asked for, but this gcq runs on a LibTorch without CUDA or sees no GPU (build against a CUDA "
                   "LibTorch: docs/gpu.md)");
  const int64_t n = static_cast<int64_t>(torch::cuda::device_count());
  GCQ_CHECK(index < n, where, text << " asked for, but " << n << " CUDA device(s) are visible");
  return torch::Device(torch::kCUDA, static_cast<c10::DeviceIndex>(index));
}

torch::Device setup_device(const std::string& text) {
  std::string t = text, where = "--device";
  if (t.empty()) {
    const char* env = std::getenv("GCQ_DEVICE");
    if (env && *env) t = env, where = "GCQ_DEVICE";
  }
  chosen_device() = t.empty() ? torch::Device(torch::kCPU) : parse_device(t, where);
  return chosen_device();
}

torch::Device compute_device() { return chosen_device(); }

torch::Device module_device(const torch::nn::Module& module) {
  const auto params = module.parameters();
  return params.empty() ? torch::Device(torch::kCPU) : params.front().device();
}

}  // namespace gcq
