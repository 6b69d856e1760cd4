// Checkpoints through LibTorch's archives, written to a temporary file and renamed.
#include "gcq/core/checkpoint.h"

#include <fcntl.h>
#include <minizip/unzip.h>
#include <sys/file.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <thread>
#include <iostream>

#include "gcq/core/common.h"
#include "gcq/core/io.h"

namespace gcq {

namespace {

torch::Tensor string_tensor(const std::string& s) {
  auto t = torch::empty({static_cast<int64_t>(s.size())}, torch::kUInt8);
  std::memcpy(t.data_ptr<uint8_t>(), s.data(), s.size());
  return t;
}

std::string tensor_string(const torch::Tensor& t) {
  auto c = t.contiguous();
  return std::string(reinterpret_cast<const char*>(c.data_ptr<uint8_t>()), c.numel());
}

torch::serialize::InputArchive open_archive(const std::string& path) {
  const char* op = "gcq::load_checkpoint";
  GCQ_CHECK(std::ifstream(path).good(), op, path << ": cannot open the checkpoint");
  check_zip_archive(path, op, "gcq checkpoint");
  torch::serialize::InputArchive archive;
  // LibTorch's reader throws c10::Error, and for some damaged archives std::out_of_range
  // (std::unordered_map::at in the unpickler) and the like.
  try {
    archive.load_from(path, torch::Device(torch::kCPU));
  } catch (const c10::Error& e) {
    fail(op, path + ": not a gcq checkpoint, or truncated/corrupt (" + std::string(e.what_without_backtrace()).substr(0, 200) + ")");
  } catch (const std::exception& e) {
    fail(op, path + ": not a gcq checkpoint, or truncated/corrupt (" + first_line(e.what()) + ")");
  }
  return archive;
}

std::string read_string(torch::serialize::InputArchive& archive, const std::string& key, const std::string& path) {
  torch::Tensor t;
  GCQ_CHECK(archive.try_read(key, t), "gcq::load_checkpoint", path << ": missing '" << key << "': not a gcq checkpoint");
  GCQ_CHECK(t.scalar_type() == torch::kUInt8 && t.dim() == 1, "gcq::load_checkpoint",
            path << ": '" << key << "' is " << dtype_str(t.scalar_type()) << " " << shape_str(t.sizes())
                 << ", expected uint8 text: not a gcq checkpoint");
  return tensor_string(t);
}

nlohmann::json read_json(torch::serialize::InputArchive& archive, const std::string& key, const std::string& path) {
  return parse_json(read_string(archive, key, path), path + ": '" + key + "'", "gcq::load_checkpoint");
}

// LibTorch's errors past the archive's opening (an entry of another kind than gcq wrote, an
// optimizer state that does not fit; c10::Error or a standard exception) become one gcq
// error naming the file.
template <class F>
auto torch_guarded(const std::string& path, F&& f) -> decltype(f()) {
  try {
    return f();
  } catch (const Error&) {
    throw;
  } catch (const c10::Error& e) {
    fail("gcq::load_checkpoint", path + ": a damaged checkpoint, or not gcq's (LibTorch: " +
                                     first_line(e.what_without_backtrace()) + ")");
  } catch (const std::exception& e) {
    fail("gcq::load_checkpoint", path + ": a damaged checkpoint, or not gcq's (" + first_line(e.what()) + ")");
  }
}

}  // namespace

void check_zip_archive(const std::string& path, const char* op, const std::string& what) {
  unzFile zip = unzOpen64(path.c_str());
  GCQ_CHECK(zip, op,
            path << ": not a " << what << ", or truncated/corrupt (not a zip archive: no central directory at its end)");
  std::vector<char> buf(1 << 16);
  std::string bad;
  int rc = unzGoToFirstFile(zip);
  for (; rc == UNZ_OK && bad.empty(); rc = unzGoToNextFile(zip)) {
    char name[256] = {0};
    unzGetCurrentFileInfo64(zip, nullptr, name, sizeof name - 1, nullptr, 0, nullptr, 0);
    int r = unzOpenCurrentFile(zip);
    if (r == UNZ_OK) {
      while ((r = unzReadCurrentFile(zip, buf.data(), static_cast<unsigned>(buf.size()))) > 0) {
      }
      const int closed = unzCloseCurrentFile(zip);
      if (r == 0) r = closed;
    }
    if (r != UNZ_OK) bad = std::string(name) + (r == UNZ_CRCERROR ? ": its CRC does not match" : ": unreadable");
  }
  unzClose(zip);
  GCQ_CHECK(bad.empty(), op, path << ": a corrupt " << what << ": member " << bad);
  GCQ_CHECK(rc == UNZ_END_OF_LIST_OF_FILE, op, path << ": a corrupt " << what << " (its zip directory cannot be read)");
}

void save_checkpoint(const std::string& path, torch::nn::Module& model, torch::optim::Optimizer* optimizer,
                     const CheckpointState& state) {
  torch::serialize::OutputArchive archive;
  torch::serialize::OutputArchive params;
  // CPU copies (the optimizer's state is mapped to the CPU when loaded): a checkpoint
  // written on a GPU loads on any machine.
  for (const auto& p : model.named_parameters()) params.write(p.key(), p.value().detach().cpu());
  for (const auto& b : model.named_buffers()) params.write(b.key(), b.value().detach().cpu(), /*is_buffer=*/true);
  archive.write("model", params);
  if (optimizer) {
    torch::serialize::OutputArchive opt;
    optimizer->save(opt);
    archive.write("optimizer", opt);
  }
  archive.write("gcq.step", torch::tensor(state.step, torch::kInt64));
  archive.write("gcq.rng", at::detail::getDefaultCPUGenerator().get_state());
  archive.write("gcq.config", string_tensor(state.config.dump()));
  archive.write("gcq.extra", string_tensor(state.extra.dump()));
  atomic_write_file(path, [&](const std::string& tmp) {
    FILE* f = std::fopen(tmp.c_str(), "wb");
    GCQ_CHECK(f, "gcq::save_checkpoint", path << ": cannot open for writing: " << std::strerror(errno));
    // The archive goes through our writes, which report every byte taken: LibTorch's writer,
    // told of a short write, throws from its destructor (finishing the archive), which ends
    // the process. The first error (a full disk, a file-size limit) is reported afterwards.
    int err = 0;
    // A slow disk, for the kill -9 test: a pause of N ms after the first piece.
    const int64_t delay_ms = failpoint("checkpoint.write_delay_ms");
    int64_t pieces = 0;
    try {
      archive.save_to([&](const void* data, size_t n) -> size_t {
        if (err == 0 && n > 0 && std::fwrite(data, 1, n, f) != n) err = errno ? errno : EIO;
        if (delay_ms > 0 && pieces++ == 0) std::this_thread::sleep_for(std::chrono::milliseconds(delay_ms));
        return n;
      });
    } catch (const c10::Error& e) {
      std::fclose(f);
      fail("gcq::save_checkpoint", path + ": write failed (" + first_line(e.what_without_backtrace()) + ")");
    }
    if (std::fflush(f) != 0 && err == 0) err = errno;
    if (std::fclose(f) != 0 && err == 0) err = errno;
    GCQ_CHECK(err == 0, "gcq::save_checkpoint", path << ": write failed (" << std::strerror(err) << ")");
  }, /*durable=*/true);
}

namespace {

// The optimizer's state (Adam's moments), loaded on the CPU, onto the model's device.
void on_device(torch::optim::Optimizer& optimizer, const torch::Device& device) {
  if (device.is_cpu()) return;
  for (auto& entry : optimizer.state())
    if (auto* adam = dynamic_cast<torch::optim::AdamParamState*>(entry.second.get())) {
      adam->exp_avg(adam->exp_avg().to(device));
      adam->exp_avg_sq(adam->exp_avg_sq().to(device));
      if (adam->max_exp_avg_sq().defined()) adam->max_exp_avg_sq(adam->max_exp_avg_sq().to(device));
    }
}

CheckpointState load_checkpoint_unguarded(const std::string& path, torch::nn::Module& model,
                                          torch::optim::Optimizer* optimizer) {
  const char* op = "gcq::load_checkpoint";
  auto archive = open_archive(path);
  CheckpointState state;
  state.config = read_json(archive, "gcq.config", path);
  state.extra = read_json(archive, "gcq.extra", path);
  torch::Tensor step, rng;
  GCQ_CHECK(archive.try_read("gcq.step", step) && archive.try_read("gcq.rng", rng), op, path << ": missing step or RNG state");
  state.step = step.item<int64_t>();
  torch::serialize::InputArchive params;
  GCQ_CHECK(archive.try_read("model", params), op, path << ": no model parameters");
  torch::NoGradGuard no_grad;
  auto restore = [&](const std::string& name, torch::Tensor& target, bool buffer) {
    torch::Tensor saved;
    GCQ_CHECK(params.try_read(name, saved, buffer), op,
              path << ": the checkpoint has no tensor '" << name << "' (was it written by another model config?)");
    GCQ_CHECK(saved.sizes() == target.sizes(), op,
              path << ": tensor '" << name << "' is " << shape_str(saved.sizes()) << " in the checkpoint, the model expects "
                   << shape_str(target.sizes()) << " (the checkpoint comes from another config)");
    target.copy_(saved);
  };
  for (auto& p : model.named_parameters()) restore(p.key(), p.value(), false);
  for (auto& b : model.named_buffers()) restore(b.key(), b.value(), true);
  if (optimizer) {
    torch::serialize::InputArchive opt;
    GCQ_CHECK(archive.try_read("optimizer", opt), op, path << ": no optimizer state to resume from");
    optimizer->load(opt);
    on_device(*optimizer, module_device(model));
  }
  auto gen = at::detail::getDefaultCPUGenerator();
  gen.set_state(rng);
  return state;
}

}  // namespace

void earlier_defaults(nlohmann::json& saved) {
  if (saved.is_object() && saved.contains("baseline") && saved["baseline"].is_object() &&
      !saved["baseline"].contains("positions"))
    saved["baseline"]["positions"] = "absolute";
  // Photo runs saved before data.first_photo trained on the first photograph in name order.
  // (Only photo runs: any other run reads the option as its default, which it ignores.)
  if (saved.is_object() && saved.contains("data") && saved["data"].is_object() && saved["data"].value("name", "") == "photo" &&
      !saved["data"].contains("first_photo"))
    saved["data"]["first_photo"] = "";
}

nlohmann::json checkpoint_config(const std::string& path) {
  auto archive = open_archive(path);
  auto cfg = torch_guarded(path, [&] { return read_json(archive, "gcq.config", path); });
  earlier_defaults(cfg);
  return cfg;
}

CheckpointState load_checkpoint(const std::string& path, torch::nn::Module& model, torch::optim::Optimizer* optimizer) {
  return torch_guarded(path, [&] { return load_checkpoint_unguarded(path, model, optimizer); });
}

std::vector<std::string> config_differences(const nlohmann::json& a, const nlohmann::json& b,
                                            const std::vector<std::string>& prefixes) {
  std::vector<std::string> out;
  const auto fa = a.flatten(), fb = b.flatten();
  auto wanted = [&](const std::string& ptr) {
    std::string key = ptr.substr(1);
    for (auto& c : key)
      if (c == '/') c = '.';
    for (const auto& p : prefixes)
      if (key.rfind(p, 0) == 0) return key;
    return std::string();
  };
  for (auto it = fa.begin(); it != fa.end(); ++it) {
    const std::string key = wanted(it.key());
    if (key.empty()) continue;
    if (!fb.contains(it.key())) out.push_back(key + ": " + it.value().dump() + " vs (absent)");
    else if (fb[it.key()] != it.value()) out.push_back(key + ": " + it.value().dump() + " vs " + fb[it.key()].dump());
  }
  for (auto it = fb.begin(); it != fb.end(); ++it) {
    const std::string key = wanted(it.key());
    if (!key.empty() && !fa.contains(it.key())) out.push_back(key + ": (absent) vs " + it.value().dump());
  }
  return out;
}

// ---------------------------------------------------------------------------- metrics log

void MetricsLog::append(const nlohmann::json& row) const {
  std::ofstream f(path_, std::ios::app);
  GCQ_CHECK(f.good(), "gcq::MetricsLog", path_ << ": cannot open for appending");
  f << row.dump() << "\n";
  f.flush();
}

std::vector<nlohmann::json> MetricsLog::read() const {
  std::vector<nlohmann::json> rows;
  std::ifstream f(path_);
  std::string line;
  while (std::getline(f, line)) {
    if (line.empty()) continue;
    auto j = nlohmann::json::parse(line, nullptr, false);
    if (!j.is_discarded()) rows.push_back(j);  // a line cut by a crash is dropped
  }
  return rows;
}

void MetricsLog::truncate_after(int64_t step) const {
  auto rows = read();
  atomic_write(path_, [&](std::ostream& f) {
    for (const auto& r : rows)
      if (!r.contains("step") || r["step"].get<int64_t>() <= step) f << r.dump() << "\n";
  });
}

// ---------------------------------------------------------------------------- run lock

RunLock::RunLock(const std::string& dir, const char* op) {
  const std::string path = dir + "/.lock";
  // The folder itself must take new files (atomic writes make a temporary beside each).
  GCQ_CHECK(::access(dir.c_str(), W_OK) == 0, op, dir << ": cannot write to the run folder (" << std::strerror(errno) << ")");
  fd_ = ::open(path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644);
  GCQ_CHECK(fd_ >= 0, op, dir << ": cannot write to the run folder (" << std::strerror(errno) << ")");
  if (::flock(fd_, LOCK_EX | LOCK_NB) != 0) {
    const int err = errno;
    char owner[32] = {0};
    const ssize_t n = ::pread(fd_, owner, sizeof owner - 1, 0);
    ::close(fd_);
    fd_ = -1;
    std::string who = n > 0 ? std::string(owner, static_cast<size_t>(n)) : std::string();
    while (!who.empty() && (who.back() == '\n' || who.back() == ' ')) who.pop_back();
    GCQ_CHECK(err != EWOULDBLOCK, op,
              dir << " is in use by another gcq process" << (who.empty() ? std::string() : " (pid " + who + ")")
                  << ": wait for it to end, or choose another folder");
    fail(op, dir + ": cannot lock the run folder (" + std::strerror(err) + ")");
  }
  const std::string pid = std::to_string(::getpid()) + "\n";
  if (::ftruncate(fd_, 0) != 0 || ::pwrite(fd_, pid.data(), pid.size(), 0) != static_cast<ssize_t>(pid.size())) {
    ::close(fd_);
    fd_ = -1;
    fail(op, dir + ": cannot write to the run folder (" + std::strerror(errno) + ")");
  }
}

RunLock::~RunLock() {
  if (fd_ >= 0) ::close(fd_);  // closing releases the lock; the file stays (removing it would race a new owner)
}

// ---------------------------------------------------------------------------- progress

ProgressBar::ProgressBar(int64_t total, int64_t start, double every)
    : total_(total), start_(start), every_(every), tty_(isatty(fileno(stderr))), t0_(std::chrono::steady_clock::now()) {}

void ProgressBar::update(int64_t step, const std::string& stats, double items_per_step) {
  const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0_).count();
  if (!tty_ && elapsed - last_print_ < every_ && step < total_) return;
  last_print_ = elapsed;
  const double done = static_cast<double>(step - start_);
  const double rate = elapsed > 0 ? done / elapsed : 0;
  const double eta = rate > 0 ? (total_ - step) / rate : 0;
  const int width = 24, filled = total_ > 0 ? static_cast<int>(width * step / total_) : width;
  char buf[256];
  std::snprintf(buf, sizeof buf, "step %ld/%ld [%s%s] %s | %.1f items/s | ETA %02d:%02d", static_cast<long>(step),
                static_cast<long>(total_), std::string(filled, '=').c_str(), std::string(width - filled, ' ').c_str(),
                stats.c_str(), rate * items_per_step, static_cast<int>(eta) / 60, static_cast<int>(eta) % 60);
  if (tty_) std::cerr << "\r" << buf << "\033[K" << std::flush;
  else std::cerr << buf << "\n";
}

void ProgressBar::finish() {
  if (tty_) std::cerr << "\n";
}

}  // namespace gcq
