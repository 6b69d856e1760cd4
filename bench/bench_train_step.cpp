// The C++ half of the side-by-side training-step benchmark (bench/train_step.py runs both):
//   bench_train_step write DIR [--backbone vit|resnet|hybrid] [--model gcq|vq-unet|vq-transformer]
//       trains a default-config run for 2 steps (a two-stage one: 2 of each stage), exports it
//       and writes DIR/case.npz (tests/pyref_case.h): 16 clips x 8 frames;
//   bench_train_step time DIR [--threads N] [--steps 10] [--warmup 2]  times the training step
//       (forward, train.cpp's loss, backward, gradient clip, Adam) on that run and batch and
//       prints one JSON line: median and mean ms per step, peak RSS (VmHWM), the GFLOP of the
//       products a step runs through gcq::sgemm (the linear layers and the attention; not the
//       convolutions, which LibTorch runs) and that rate against the machine's product rate
//       (a 1024^3 product on BLAS and on oneDNN at the same threads); --profile FILE writes
//       LibTorch's op trace of the first timed step (chrome://tracing JSON; the profiler slows
//       that step, so time without it); --device cuda times it on a GPU (the CPU product
//       rates are then not measured: 0); on a two-stage case, --stage tokenizer|dynamics (default
//       dynamics) picks the step: stage one's (the tokenizer's loss) or stage two's (the frozen
//       tokenizer's codes, then the dynamics loss). Left out: data loading.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <functional>
#include <iostream>
#include <optional>

#include <torch/csrc/autograd/profiler_legacy.h>

#include "gcq/core/npz.h"
#include "gcq/models/model.h"
#include "gcq/models/two_stage.h"
#include "gcq/nets/linear.h"
#include "gcq/train/adam.h"
#include "pyref_case.h"

namespace {

torch::Tensor read_member(const std::string& path, const std::string& name) {
  gcq::NpzArray a(path, name, "bench_train_step");
  auto t = torch::empty(a.header().shape, torch::TensorOptions().dtype(a.header().dtype));
  const int64_t rows = a.header().shape.empty() ? 1 : a.header().shape[0];
  if (t.numel() > 0) a.read_rows(0, rows, t.data_ptr());
  return t;
}

// This process's peak RSS (VmHWM; getrusage's ru_maxrss would carry the parent's peak across
// fork and exec).
double peak_rss_mb() {
  std::ifstream f("/proc/self/status");
  std::string line;
  while (std::getline(f, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::stod(line.substr(6)) / 1024.0;
  return std::nan("");
}

// The machine's matrix-product rate at this thread setting: GFLOP/s of a 1024^3 float32
// product through gcq::sgemm on BLAS and on oneDNN (0 without it), median of 7.
std::pair<double, double> machine_rates() {
  const int64_t n = 1024;
  auto a = torch::randn({n, n}), b = torch::randn({n, n}), c = torch::empty({n, n});
  auto rate = [&](gcq::GemmBackend backend) {
    gcq::set_gemm_backend(backend);
    std::vector<double> t;
    for (int r = 0; r < 9; ++r) {
      const auto t0 = std::chrono::steady_clock::now();
      gcq::sgemm(false, false, n, n, n, 1.0f, a.data_ptr<float>(), n, b.data_ptr<float>(), n, 0.0f, c.data_ptr<float>(), n);
      if (r >= 2) t.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
    }
    std::sort(t.begin(), t.end());
    return 2.0 * n * n * n / t[t.size() / 2] / 1e9;
  };
  const double blas = rate(gcq::GemmBackend::kBlas), dnnl = gcq::have_dnnl() ? rate(gcq::GemmBackend::kDnnl) : 0.0;
  gcq::set_gemm_backend(gcq::GemmBackend::kAuto);
  return {blas, dnnl};
}

int time_steps(const std::string& dir, int threads, int steps, int warmup, const std::string& profile,
               const std::string& device_name, const std::string& precision, const std::string& stage) {
  gcq::setup_threads(threads);
  const auto device = gcq::setup_device(device_name);
  gcq::Json cfg;
  auto world = gcq::load_model(dir + "/run", &cfg, /*fitted_head=*/false, device);
  const auto rc = gcq::run_config(cfg);
  const auto x = read_member(dir + "/case.npz", "x").to(device), a = read_member(dir + "/case.npz", "actions");
  // One training step as train.cpp takes it, on the GCQ model or on a two-stage model's stage.
  std::function<torch::Tensor()> loss_of;
  std::vector<torch::Tensor> params = world->module().parameters();
  auto* two = dynamic_cast<gcq::TwoStageWorld*>(world.get());
  if (two) {
    const std::string which = stage.empty() ? "dynamics" : stage;
    GCQ_CHECK(which == "tokenizer" || which == "dynamics", "bench_train_step", "--stage must be tokenizer or dynamics, got '" << stage << "'");
    auto tokenizer = two->tokenizer();
    if (which == "tokenizer") {
      tokenizer->train();
      params = tokenizer->parameters();
      loss_of = [=]() mutable {
        const auto weights = gcq::reconstruction_weights(x, rc.train.change_weight, rc.train.rare_weight);
        return tokenizer->loss(tokenizer->forward(x), x, rc.train.beta, weights);
      };
    } else {
      tokenizer->eval();
      two->dynamics().train();
      params = two->dynamics().parameters();
      const auto ad = a.to(device);
      loss_of = [=]() mutable { return two->dynamics_loss(tokenizer->encode_indices(x), ad); };
    }
  } else {
    GCQ_CHECK(stage.empty(), "bench_train_step", "--stage is for two-stage cases; " << dir << " holds a GCQ model");
    gcq::GcqWorldModel model = *world->gcq();
    const int64_t context = read_member(dir + "/case.npz", "context").item<int64_t>();
    const auto moving = torch::tensor(model->quantizer().action_map().moving_modules(), torch::kInt64);
    model->train();
    loss_of = [=]() mutable { return gcq::gcq_loss(model, x, model->forward(x, a, context), rc.train, moving).loss; };
  }
  gcq::FusedAdam opt(params, torch::optim::AdamOptions(rc.train.lr));
  const double rss_before = peak_rss_mb();
  std::vector<double> ms;
  double first_loss = 0;
  for (int s = 0; s < warmup + steps; ++s) {
    std::unique_ptr<torch::autograd::profiler::RecordProfile> prof;  // the first timed step's op trace
    if (s == warmup && !profile.empty()) prof = std::make_unique<torch::autograd::profiler::RecordProfile>(profile);
    if (s == warmup) gcq::reset_sgemm_flops();
    const auto t0 = std::chrono::steady_clock::now();
    std::optional<gcq::Bf16Autocast> cast(std::in_place, precision == "bf16");  // as gcq train's train.precision
    const auto loss_t = loss_of();
    cast.reset();
    opt.zero_grad();
    loss_t.backward();
    torch::nn::utils::clip_grad_norm_(params, rc.train.grad_clip);
    opt.step();
    const double loss = loss_t.item<double>();
    const double t = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    if (s == 0) first_loss = loss;
    if (s >= warmup) ms.push_back(t);
  }
  const double step_gflop = double(gcq::sgemm_flops()) / steps / 1e9;
  auto sorted = ms;
  std::sort(sorted.begin(), sorted.end());
  double mean = 0;
  for (double v : ms) mean += v / static_cast<double>(ms.size());
  const double rss_steps = peak_rss_mb();
  const auto [blas_rate, dnnl_rate] = device.is_cpu() ? machine_rates() : std::pair<double, double>{0.0, 0.0};
  const double best_rate = std::max(blas_rate, dnnl_rate), step_rate = step_gflop / (sorted[sorted.size() / 2] / 1e3);
  std::printf(
      "{\"impl\": \"c++\", \"device\": \"%s\", \"threads\": %d, \"steps\": %d, \"ms_median\": %.2f, \"ms_mean\": %.2f, \"first_loss\": %.9g, "
      "\"rss_before_mb\": %.1f, \"peak_rss_mb\": %.1f, \"parameters\": %lld, \"step_gflop\": %.2f, \"step_gflops\": %.1f, "
      "\"blas_gflops\": %.1f, \"dnnl_gflops\": %.1f, \"fraction_of_machine\": %.3f}\n",
      device.str().c_str(), threads, steps, sorted[sorted.size() / 2], mean, first_loss, rss_before, rss_steps,
      static_cast<long long>(gcq::parameter_count(world->module())), step_gflop, step_rate, blas_rate, dnnl_rate,
      best_rate > 0 ? step_rate / best_rate : 0.0);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const char* usage =
      "usage: bench_train_step write DIR [--backbone NAME] [--model gcq|vq-unet|vq-transformer] | time DIR [--stage tokenizer|dynamics] [--threads N] [--steps S] [--warmup W] [--profile FILE] [--device D] [--precision fp32|bf16]\n";
  if (argc < 3) {
    std::cerr << usage;
    return 2;
  }
  const std::string mode = argv[1], dir = argv[2];
  std::string backbone = "vit", model = "gcq", stage, profile, device, precision = "fp32";
  int threads = 1, steps = 10, warmup = 2;
  for (int i = 3; i + 1 < argc; i += 2) {
    const std::string k = argv[i], v = argv[i + 1];
    if (k == "--backbone") backbone = v;
    else if (k == "--model") model = v;
    else if (k == "--stage") stage = v;
    else if (k == "--threads") threads = std::stoi(v);
    else if (k == "--steps") steps = std::stoi(v);
    else if (k == "--warmup") warmup = std::stoi(v);
    else if (k == "--profile") profile = v;
    else if (k == "--device") device = v;
    else if (k == "--precision" && (v == "fp32" || v == "bf16")) precision = v;
    else {
      std::cerr << "bench_train_step: error: unknown option " << k << "\n" << usage;
      return 2;
    }
  }
  try {
    if (mode == "write") {
      gcq::setup_threads(0);
      // The default config but for the number of mazes (the batch shape is the default's).
      if (model == "gcq") {
        gcq::test::write_pyref_case({{"data", {{"mazes", 16}}}, {"model", {{"backbone", backbone}}}}, dir, 2, 16, 8, 0);
      } else {
        GCQ_CHECK(model == "vq-unet" || model == "vq-transformer", "bench_train_step",
                  "--model must be gcq, vq-unet or vq-transformer, got '" << model << "'");
        gcq::test::write_two_stage_case({{"data", {{"mazes", 16}}},
                                         {"model", {{"backbone", backbone}, {"kind", model}}},
                                         {"baseline", {{"tokenizer_steps", 2}}}},
                                        dir, 4, 16, 8);
      }
      std::cout << dir << "\n";
      return 0;
    }
    if (mode == "time") return time_steps(dir, threads, steps, warmup, profile, device, precision, stage);
    std::cerr << usage;
    return 2;
  } catch (const std::exception& e) {
    std::cerr << "bench_train_step: error: " << e.what() << "\n";
    return 1;
  }
}
