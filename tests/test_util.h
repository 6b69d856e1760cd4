// Helpers shared by the test suites: capture a gcq::Error's message, make a scratch folder,
// generate photographs.
#pragma once
#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <cstdio>
#include <functional>
#include <iterator>
#include <map>
#include <thread>
#include <vector>

#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include "gcq/core/checkpoint.h"
#include "gcq/core/common.h"
#include "gcq/core/io.h"
#include "gcq/options.h"
#include "scratch.h"

namespace gcq::test {

// The message of the gcq::Error that f throws, or "" when it throws none.
template <class F>
std::string error_of(F&& f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

// A fresh, empty folder in this process's scratch folder.
inline std::string temp_dir(const std::string& name) {
  auto p = scratch_root() / name;
  std::filesystem::remove_all(p);
  std::filesystem::create_directories(p);
  return p.string();
}

// The tiny maze run that the program's tests train in seconds: 3 x 3 cells, 16-pixel frames,
// two static and two moving modules on a 4 x 4 torus, a one-layer ViT of width 16, six steps of
// batch 2; `extra` (a config fragment) is merged over it.
inline Json tiny_maze_config(const Json& extra = Json::object()) {
  Json cfg = schema().defaults();
  schema().merge(cfg,
                 {{"cann", {{"n", 4}}},
                  {"data", {{"cells", 3}, {"image", 16}, {"mazes", 2}, {"episodes_per_maze", 2}, {"steps", 10}}},
                  {"model", {{"static_modules", 2}, {"moving_modules", 2}, {"width", 16}, {"depth", 1}, {"heads", 2}}},
                  {"train", {{"steps", 6}, {"batch", 2}, {"clip", 4}, {"log_every", 1}, {"warmup", 2}}},
                  {"eval", {{"context", 3}, {"horizon", 4}, {"episodes", 3}, {"batch", 2}}}},
                 "test");
  if (!extra.empty()) schema().merge(cfg, extra, "test");
  return cfg;
}

// The last step that the run's metrics log records (0 before the first).
inline int64_t logged_steps(const std::string& run) {
  const auto rows = MetricsLog(run + "/metrics.jsonl").read();
  return rows.empty() ? 0 : rows.back()["step"].get<int64_t>();
}

// A generated photograph, uint8 (height, width, 3): a coarse field of random colours,
// smoothly interpolated, with fine noise of +-noise levels on top, so that no two views of
// it are alike.
inline torch::Tensor generated_photo(uint64_t seed, int64_t width = 160, int64_t height = 120, int noise = 24) {
  std::mt19937_64 rng(seed);
  auto coarse = torch::empty({1, 3, 4, 5}, torch::kFloat32);
  for (int64_t i = 0; i < coarse.numel(); ++i) coarse.data_ptr<float>()[i] = static_cast<float>(rng() % 256);
  auto field = torch::upsample_bilinear2d(coarse, {height, width}, true).squeeze(0).permute({1, 2, 0}).contiguous();
  auto* px = field.data_ptr<float>();
  for (int64_t i = 0; i < field.numel() && noise > 0; ++i)
    px[i] += static_cast<float>(rng() % (2 * noise + 1)) - static_cast<float>(noise);
  return field.round().clamp(0, 255).to(torch::kUInt8);
}

// A folder of `n` generated photographs (PNG, 160 x 120), made once per process.
inline std::string photo_folder(int n) {
  const auto dir = scratch_root() / ("photos" + std::to_string(n));
  if (!std::filesystem::exists(dir / "done")) {
    std::filesystem::create_directories(dir);
    for (int i = 0; i < n; ++i) save_png((dir / ("photo" + std::to_string(i) + ".png")).string(), generated_photo(1000 + i));
    save_json((dir / "done").string(), nlohmann::json::object());
  }
  return dir.string();
}

// A generated 32 x 32 image of class `label`: the class sets the coarse colours' mean, the
// seed the rest.
inline torch::Tensor class_image(uint64_t seed, int64_t label, int64_t side = 32) {
  auto img = generated_photo(seed * 131 + static_cast<uint64_t>(label), side, side, 12).to(torch::kInt32);
  return (img / 2 + static_cast<int32_t>(label * 12)).clamp(0, 255).to(torch::kUInt8);
}

// A CIFAR-10 folder of generated batches (data_batch_1..5.bin, test_batch.bin) of `records`
// records each, labels cycling 0..9; made once per process.
inline std::string cifar_folder(int64_t records) {
  const auto dir = scratch_root() / ("cifar" + std::to_string(records));
  if (!std::filesystem::exists(dir / "done")) {
    std::filesystem::create_directories(dir);
    for (int b = 0; b <= 5; ++b) {
      std::string bytes;
      for (int64_t r = 0; r < records; ++r) {
        const int64_t label = r % 10;
        const auto chw = class_image(static_cast<uint64_t>(b * 100000 + r), label).permute({2, 0, 1}).contiguous();
        bytes.push_back(static_cast<char>(label));
        bytes.append(reinterpret_cast<const char*>(chw.data_ptr<uint8_t>()), 3 * 32 * 32);
      }
      const auto name = b == 0 ? std::string("test_batch.bin") : "data_batch_" + std::to_string(b) + ".bin";
      std::ofstream((dir / name).string(), std::ios::binary) << bytes;
    }
    save_json((dir / "done").string(), nlohmann::json::object());
  }
  return dir.string();
}

// A folder of `classes` class folders of `per_class` generated PNGs (40 x 48: not square),
// made once per process.
inline std::string class_folder(int classes, int per_class) {
  const auto dir = scratch_root() / ("classes" + std::to_string(classes) + "x" + std::to_string(per_class));
  if (!std::filesystem::exists(dir / "done")) {
    for (int c = 0; c < classes; ++c) {
      const auto sub = dir / ("class" + std::to_string(c));
      std::filesystem::create_directories(sub);
      for (int i = 0; i < per_class; ++i) {
        auto img = generated_photo(static_cast<uint64_t>(7000 + c * 1000 + i), 40, 48, 12);
        save_png((sub / ("img" + std::to_string(100 + i) + ".png")).string(), img);
      }
    }
    save_json((dir / "done").string(), nlohmann::json::object());
  }
  return dir.string();
}

struct Run {
  int code;         // exit status
  std::string out;  // stdout and stderr together
};

// Runs a shell command line; captures stdout and stderr together.
inline Run shell(const std::string& cmd) {
  FILE* p = popen((cmd + " 2>&1").c_str(), "r");
  std::string out;
  char buf[4096];
  size_t n;
  while ((n = fread(buf, 1, sizeof buf, p)) > 0) out.append(buf, n);
  const int status = pclose(p);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status), out};
}

// A program as a child process, its stdout and stderr appended to `log`, with `env` added to
// the environment; `in_child` runs in the child before exec (limits, credentials:
// async-signal-safe calls only). A child still running when the object goes is killed.
class Child {
 public:
  Child(std::vector<std::string> argv, std::string log, const std::map<std::string, std::string>& env = {},
        const std::function<void()>& in_child = {})
      : log_(std::move(log)) {
    std::vector<char*> args;
    for (auto& a : argv) args.push_back(a.data());
    args.push_back(nullptr);
    std::vector<std::string> vars;
    for (char** e = environ; *e; ++e) vars.emplace_back(*e);
    for (const auto& kv : env) vars.push_back(kv.first + "=" + kv.second);
    std::vector<char*> envp;
    for (auto& v : vars) envp.push_back(v.data());
    envp.push_back(nullptr);
    pid_ = ::fork();
    if (pid_ == 0) {
      const int fd = ::open(log_.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0666);
      ::dup2(fd, 1);
      ::dup2(fd, 2);
      if (in_child) in_child();
      ::execve(args[0], args.data(), envp.data());
      ::_exit(127);
    }
  }
  ~Child() {
    if (pid_ > 0 && code_ < 0) {
      ::kill(pid_, SIGKILL);
      ::waitpid(pid_, nullptr, 0);
    }
  }
  Child(const Child&) = delete;
  Child& operator=(const Child&) = delete;

  pid_t pid() const { return pid_; }
  // The exit status (128 + the signal when a signal ended it), or -1 while it runs.
  int poll() {
    if (code_ >= 0) return code_;
    int status = 0;
    if (::waitpid(pid_, &status, WNOHANG) != pid_) return -1;
    code_ = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    return code_;
  }
  // Waits at most `seconds`; a child still running then is killed and 999 returned.
  int wait(double seconds = 300) {
    const auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
    while (poll() < 0) {
      if (std::chrono::steady_clock::now() > end) {
        ::kill(pid_, SIGKILL);
        ::waitpid(pid_, nullptr, 0);
        code_ = 999;
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    return code_;
  }
  void signal(int sig) const { ::kill(pid_, sig); }
  std::string output() const {
    std::ifstream f(log_);
    return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  }

 private:
  std::string log_;
  pid_t pid_ = -1;
  int code_ = -1;
};

#ifdef GCQ_CLI_PATH
// Runs the gcq program with arguments, after `env` (e.g. "GCQ_CACHE=/tmp/x").
inline Run gcq_cli(const std::string& args, const std::string& env = "") {
  return shell((env.empty() ? "" : env + " ") + GCQ_CLI_PATH + " " + args);
}
#endif

}  // namespace gcq::test
