// Shared basics: the error type, checks that name the operation, shape strings,
// atomic file writes and thread setup. No tensor math lives here.
#pragma once
#include <torch/torch.h>

#include <functional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace gcq {

// Every user-facing failure is a gcq::Error whose message starts with "[operation]".
class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& msg) : std::runtime_error(msg) {}
};

[[noreturn]] void fail(const std::string& op, const std::string& msg);

// GCQ_CHECK(cond, "gcq::op", "expected X, got " << y);
#define GCQ_CHECK(cond, op, stream_expr)             \
  do {                                               \
    if (!(cond)) {                                   \
      std::ostringstream gcq_check_os_;              \
      gcq_check_os_ << stream_expr;                  \
      ::gcq::fail((op), gcq_check_os_.str());        \
    }                                                \
  } while (0)

// The text up to the first newline, at most max_len characters (LibTorch's messages go on
// with a C++ backtrace after their first line).
std::string first_line(const std::string& s, size_t max_len = 200);

// The message a user sees for an exception: gcq::Error's text as it is; LibTorch's
// (c10::Error) and others as their first line, without the C++ backtrace. With `debug`,
// the whole text, backtrace included.
std::string user_message(const std::exception& e, bool debug = false);
// What the gcq program prints for an exception that ends `command` ("gcq eval"): one line
// "gcq eval: error: ...", LibTorch's errors marked as such, with a hint to --debug.
std::string error_line(const std::string& command, const std::exception& e, bool debug = false);

// "(2, 3, 4)"
std::string shape_str(torch::IntArrayRef sizes);
bool ends_with(const std::string& s, const std::string& tail);
std::string dtype_str(torch::ScalarType t);

// Writes `path` by writing `path.tmp.<pid>` first and renaming it over `path`, so a
// reader never sees a half-written file and an interrupted write leaves the old one.
// `durable` also flushes the file and its folder to the disk (fsync) before returning, so
// the new file survives a power cut too (checkpoints).
void atomic_write(const std::string& path, const std::function<void(std::ostream&)>& write, bool durable = false);
// Same, for writers that need a file name (libpng, gnuplot): `write(tmp_path)`.
void atomic_write_file(const std::string& path, const std::function<void(const std::string&)>& write,
                       bool durable = false);
// Removes what atomic writes of `names` in `dir` left behind when their process died
// (NAME.tmp.<pid> of processes no longer running). Returns how many files it removed.
int remove_stale_temporaries(const std::string& dir, const std::vector<std::string>& names);

// Stopping cleanly on SIGINT and SIGTERM. install_stop_handlers() (once, at program start)
// turns the first such signal into a request that a long loop sees between its steps: the
// loop holds a StopListening while it runs and polls stop_signal(); it saves its state and
// throws Interrupted. With no loop listening, or at a second signal, the signal ends the
// process as it would by default.
void install_stop_handlers();
int stop_signal();  // 0, or the signal that asked to stop
class StopListening {
 public:
  StopListening();
  ~StopListening();
  StopListening(const StopListening&) = delete;
  StopListening& operator=(const StopListening&) = delete;
};
// Thrown by a loop that stopped for a signal once its state is on disk; the program prints
// the message (what was kept, how to go on) and exits with 128 + the signal.
class Interrupted : public Error {
 public:
  Interrupted(int signal, const std::string& msg) : Error(msg), signal_(signal) {}
  int signal() const { return signal_; }

 private:
  int signal_;
};
std::string signal_name(int signal);  // "SIGINT"

// Fault injection for the tests of failure paths: GCQ_FAILPOINT=NAME:N (comma-separated for
// several) makes failpoint(NAME) return N, else 0. The trainer reads "train.nan_loss" (the
// loss of step N made NaN). Never set in normal use.
int64_t failpoint(const std::string& name);

// Creates a directory and its parents; fails with the path when that is impossible.
void make_dirs(const std::string& path);

// Sets LibTorch's intra-op threads (n > 0 as given, else GCQ_THREADS or all cores) and tunes
// the allocator (tune_allocator). Call once at program start.
int setup_threads(int n = 0);
// The device the models run on: --device or GCQ_DEVICE, "cpu" (the default), "cuda" or
// "cuda:N". CUDA is checked at run time: a LibTorch built without it, or no visible GPU, is
// a one-line error naming `where` (the flag or variable the text came from).
torch::Device parse_device(const std::string& text, const std::string& where);
// Sets the process's device from `text` (empty: GCQ_DEVICE, else "cpu") and returns it.
torch::Device setup_device(const std::string& text = "");
torch::Device compute_device();  // what setup_device chose; CPU until it is called
// Where a module computes: its first parameter's device (CPU for a module without one).
torch::Device module_device(const torch::nn::Module& module);
bool cuda_usable();              // a CUDA LibTorch and at least one visible GPU

// Keeps freed memory in the process instead of returning it to the system after every
// large tensor (see common.cpp for why).
void tune_allocator();

}  // namespace gcq
