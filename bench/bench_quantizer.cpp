// Quantizer forward + backward: time and peak working memory of every matcher, side by side
// with the expanded-template formulation (all K shifted trajectories materialised, as in the
// authors' snippet). Each case runs in a forked child so its peak memory is its own.
// Usage: bench_quantizer [--quick | --small | --large | --shape B,T,M,G,N] [--methods m1,m2,...] [--reps R]
//                        [--threads N]
//        bench_quantizer --crossover [--threads N]: the matching alone (Eq. 8, no straight-through) of
//                        every matcher against the torus side N, the table behind auto_matcher's choice
#include <malloc.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>

#include "gcq/cann/codebook.h"
#include "gcq/core/common.h"
#include "gcq/core/simd.h"
#include "gcq/quantizers/gcq.h"
#include "reference.h"

using namespace gcq;

namespace {

struct Shape {
  int64_t B, T, M, G, n;
};

int64_t rss_bytes() {
  std::ifstream f("/proc/self/statm");
  int64_t size = 0, resident = 0;
  f >> size >> resident;
  return resident * sysconf(_SC_PAGESIZE);
}

int64_t peak_rss_bytes() {
  std::ifstream f("/proc/self/status");
  std::string line;
  while (std::getline(f, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::stoll(line.substr(6)) * 1024;
  return -1;
}

void reset_peak() {
  std::ofstream f("/proc/self/clear_refs");
  f << "5";
}

// The expanded formulation: per sample, group and frame, index the codebook by the rolled
// indices (B, G, T, K) -> (B, G, K, T*D) templates, then one distance matmul per group.
std::vector<torch::Tensor> expanded_forward(const Codebook& cb, const torch::Tensor& s, const torch::Tensor& group_shifts,
                                            int64_t G) {
  const int64_t B = s.size(0), T = s.size(1), M = s.size(2), D = s.size(3), K = cb.size(), S = cb.side();
  const int64_t Mg = M / G;
  auto lat = s.view({B, T, G, Mg, D}).permute({0, 2, 3, 1, 4}).reshape({B, G, Mg, T * D});
  auto k = torch::arange(K, torch::kInt64);
  auto ki = k.div(S, "floor").view({1, 1, 1, K}), kj = k.remainder(S).view({1, 1, 1, K});
  auto sh = group_shifts.permute({0, 2, 1, 3});  // (B, G, T, 2)
  auto rolled = (ki + sh.select(3, 0).unsqueeze(-1)).remainder(S) * S + (kj + sh.select(3, 1).unsqueeze(-1)).remainder(S);
  auto expanded = cb.codes().index({rolled});                                  // (B, G, T, K, D)
  expanded = expanded.permute({0, 1, 3, 2, 4}).contiguous().view({B, G, K, T * D});
  auto a_sq = lat.pow(2).sum(-1, true);
  auto b_sq = expanded.pow(2).sum(-1).unsqueeze(-2);
  auto cross = 2 * torch::matmul(lat, expanded.transpose(-1, -2));             // (B, G, Mg, K)
  auto idx = (a_sq + b_sq - cross).argmin(-1);                                 // (B, G, Mg)
  auto picked = torch::gather(expanded, 2, idx.unsqueeze(-1).expand({B, G, Mg, T * D}));
  auto commit = torch::mse_loss(picked.detach(), lat);
  auto q = lat + (picked - lat).detach();
  q = q.view({B, G, Mg, T, D}).permute({0, 3, 1, 2, 4}).reshape({B, T, M, D});
  return {q, commit, idx.view({B, M})};
}

// Random walks (B, T) on `map` and latents (B, T, M, D) on their trajectories plus noise, so
// the nearest trajectory is clear and every formulation agrees: (shifts (B, T, M, 2), latents).
std::pair<torch::Tensor, torch::Tensor> noisy_trajectories(const Codebook& cb, const ActionMap& map, int64_t B, int64_t T) {
  const int64_t M = map.num_modules();
  auto actions = torch::randint(map.num_actions(), {B, T - 1}, torch::kInt64);
  auto shifts = map.cumulative_shifts(actions, cb.side());
  auto base = torch::randint(cb.size(), {B, M}, torch::kInt64);
  auto idx = trajectory_indices(cb, base, shifts);
  auto s = cb.codes().index_select(0, idx.view({-1})).view({B, T, M, cb.dim()}) + 0.3 * torch::randn({B, T, M, cb.dim()});
  return {shifts, s};
}

struct Result {
  double ms = 0;
  double peak_mb = 0, work_mb = 0;
  bool ok = true;
  char note[160] = {0};
};

Result run_case(const std::string& method, const Shape& sh, int reps, int threads) {
  // "expanded-glibc" keeps glibc's default allocator, as a plain program would have; every
  // other row runs with gcq's allocator setting (tune_allocator).
  if (method == "expanded-glibc") at::set_num_threads(threads);
  else setup_threads(threads);
  const bool expanded_method = method.rfind("expanded", 0) == 0;
  // "rolled-dense-separate": the matching and the straight-through op one after the other, as
  // forward_shifts ran them before the fused path (match_straight_through).
  const bool separate = method == "rolled-dense-separate";
  // "rolled-dense-portable": the fused path on its portable loops (no AVX-512).
  set_simd(method != "rolled-dense-portable");
  torch::manual_seed(0);
  Codebook cb(CodebookConfig{CannConfig{sh.n}, 1, "peak", 1.0});
  auto map = action_map_from_json({{"groups", sh.G}, {"layout", "blocks"}}, sh.M);
  auto [shifts, latents] = noisy_trajectories(cb, map, sh.B, sh.T);
  auto group_shifts = shifts.index_select(2, torch::arange(sh.G) * (sh.M / sh.G));  // (B, T, G, 2)
  auto s = latents.requires_grad_(true);
  auto g = torch::randn_like(s);
  GcqQuantizer quantizer(cb, map, QuantizerOptions{expanded_method || separate || method == "rolled-dense-portable" ? "auto" : method});
  const int64_t io_bytes = 2 * s.numel() * 4;  // outputs: quantized and the latents' gradient

  torch::Tensor indices;
  auto step = [&] {
    s.mutable_grad() = torch::Tensor();
    torch::Tensor q, commit;
    if (expanded_method) {
      auto out = expanded_forward(cb, s, group_shifts, sh.G);
      q = out[0], commit = out[1], indices = out[2];
    } else if (separate) {
      indices = match(cb, s, shifts, "rolled-dense");
      auto st = straight_through(s, cb.codes(), trajectory_indices(cb, indices, shifts));
      q = st[0], commit = st[1];
    } else {
      auto out = quantizer.forward_shifts(s, shifts);
      q = out.quantized, commit = out.commitment, indices = out.indices;
    }
    torch::autograd::backward({q, commit}, {g, torch::full({}, 0.25)});
  };
  // Memory: the first step in a fresh process (later steps reuse freed heap, so their peak
  // says more about the allocator than about the formulation).
  malloc_trim(0);  // return the setup's freed temporaries, so the first step pays for its own pages
  const int64_t rss0 = rss_bytes();
  reset_peak();
  step();
  const int64_t peak = peak_rss_bytes() - rss0;
  // Warm-up until the heap has grown to its steady size (see tune_allocator): a step that
  // extends the heap pays page faults that later steps do not.
  for (int w = 0; w < (reps > 3 ? 3 : 1); ++w) step();
  std::vector<double> times;
  for (int r = 0; r < reps; ++r) {
    auto t0 = std::chrono::steady_clock::now();
    step();
    times.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  std::sort(times.begin(), times.end());
  Result res;
  res.ms = times[times.size() / 2];
  res.peak_mb = peak / 1048576.0;
  res.work_mb = std::max<double>(0, (peak - io_bytes) / 1048576.0);
  // Check: ours against the expanded formulation and the loop reference (on a slice).
  torch::NoGradGuard no_grad;
  auto expect = expanded_forward(cb, s.detach().narrow(0, 0, 1), group_shifts.narrow(0, 0, 1), sh.G)[2];
  const bool same_as_expanded = torch::equal(indices.narrow(0, 0, 1), expect);
  const int64_t mods = sh.n >= 64 ? 1 : 8;
  auto ref = reference::match(cb, s.detach().narrow(0, 0, 1).narrow(2, 0, mods), shifts.narrow(0, 0, 1).narrow(2, 0, mods));
  const bool same_as_ref = torch::equal(indices.narrow(0, 0, 1).narrow(1, 0, mods), ref);
  res.ok = same_as_expanded && same_as_ref;
  std::snprintf(res.note, sizeof res.note, "%s", res.ok ? "ok" : (same_as_ref ? "DIFFERS from expanded" : "DIFFERS from reference"));
  return res;
}

// Runs a case in a child process and reads its result back through a pipe.
Result run_forked(const std::string& method, const Shape& sh, int reps, int threads) {
  int fd[2];
  if (pipe(fd) != 0) throw std::runtime_error("pipe failed");
  const pid_t pid = fork();
  if (pid == 0) {
    close(fd[0]);
    Result r;
    try {
      r = run_case(method, sh, reps, threads);
    } catch (const std::exception& e) {
      r.ok = false;
      std::snprintf(r.note, sizeof r.note, "failed: %.140s", e.what());
    }
    if (write(fd[1], &r, sizeof r) != sizeof r) _exit(2);
    _exit(0);
  }
  close(fd[1]);
  Result r;
  const ssize_t got = read(fd[0], &r, sizeof r);
  close(fd[0]);
  int status = 0;
  waitpid(pid, &status, 0);
  if (got != sizeof r) {
    r = Result{};
    r.ok = false;
    std::snprintf(r.note, sizeof r.note, "child died (signal %d: out of memory?)", WIFSIGNALED(status) ? WTERMSIG(status) : 0);
  }
  return r;
}

// The matching alone, median of `reps`, for every matcher against the torus side: where the
// FFT correlation overtakes the product and the per-axis one. B = 4 clips of T = 16 frames,
// M = 64 modules in 4 groups; products of O(D K) per row are skipped once they take seconds.
int crossover(int threads) {
  setup_threads(threads);
  const std::vector<std::string> names = {"dense", "separable", "fft", "rolled-dense", "rolled-separable", "rolled-fft"};
  std::printf("matching alone (Eq. 8), %d threads, B=4 T=16 M=64 (4 groups), ms (median of 5); auto's choice last\n", threads);
  std::printf("%5s %7s", "N", "D=K");
  for (const auto& n : names) std::printf(" %17s", n.c_str());
  std::printf("  auto\n");
  bool ok = true;
  for (int64_t n : {8, 12, 16, 24, 32, 48, 64, 96, 128}) {
    torch::manual_seed(0);
    Codebook cb(CodebookConfig{CannConfig{n}, 1, "peak", 1.0});
    const auto [shifts, s] = noisy_trajectories(cb, action_map_from_json({{"groups", 4}, {"layout", "blocks"}}, 64), 4, 16);
    std::printf("%5ld %7ld", static_cast<long>(n), static_cast<long>(n * n));
    torch::Tensor first;
    for (const auto& name : names) {
      // The O(D K) products take seconds beyond these sides.
      if ((name == "dense" && n > 48) || (name == "rolled-dense" && n > 64)) {
        std::printf(" %17s", "-");
        continue;
      }
      std::vector<double> times;
      torch::Tensor got;
      for (int r = 0; r < 6; ++r) {
        auto t0 = std::chrono::steady_clock::now();
        got = match(cb, s, shifts, name);
        if (r > 0) times.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
      }
      std::sort(times.begin(), times.end());
      if (!first.defined()) first = got;
      const bool same = torch::equal(got, first);
      ok &= same;
      std::printf(" %15.2f%s", times[times.size() / 2], same ? "  " : " !");
    }
    std::printf("  %s\n", auto_matcher(cb, shifts).c_str());
    std::fflush(stdout);
  }
  std::printf("(! : indices differ from the first matcher's)\n");
  return ok ? 0 : 1;
}

}  // namespace

int main(int argc, char** argv) {
  bool quick = false, only_small = false, only_large = false;
  int threads = 2, reps = 7;
  Shape custom{0, 0, 0, 0, 0};
  std::vector<std::string> methods = {"expanded", "expanded-glibc", "dense", "separable", "fft", "rolled-dense", "rolled-dense-separate", "rolled-dense-portable", "rolled-separable", "rolled-fft", "gather", "auto"};
  const char* usage =
      "usage: bench_quantizer [--quick | --small | --large | --shape B,T,M,G,N] [--methods m1,m2,...] [--reps R] "
      "[--threads N]\n       bench_quantizer --crossover [--threads N]\n";
  bool cross = false;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--crossover")) cross = true;
    else if (!std::strcmp(argv[i], "--quick")) quick = true;
    else if (!std::strcmp(argv[i], "--small")) only_small = true;
    else if (!std::strcmp(argv[i], "--large")) only_large = true;
    else if (!std::strcmp(argv[i], "--threads") && i + 1 < argc) threads = std::atoi(argv[++i]);
    else if (!std::strcmp(argv[i], "--reps") && i + 1 < argc) reps = std::max(1, std::atoi(argv[++i]));
    else if (!std::strcmp(argv[i], "--shape") && i + 1 < argc) {
      long b, t, m, g, n;
      if (std::sscanf(argv[++i], "%ld,%ld,%ld,%ld,%ld", &b, &t, &m, &g, &n) != 5 || b < 1 || t < 1 || g < 1 ||
          m < g || m % g != 0 || n < 2) {
        std::cerr << "bench_quantizer: --shape expects B,T,M,G,N (M a multiple of G), got '" << argv[i] << "'\n";
        return 2;
      }
      custom = {b, t, m, g, n};
    } else if (!std::strcmp(argv[i], "--methods") && i + 1 < argc) {
      methods.clear();
      std::stringstream list(argv[++i]);
      for (std::string m; std::getline(list, m, ',');) methods.push_back(m);
    } else {
      std::cerr << usage;
      return 2;
    }
  }
  if (cross) return crossover(threads);
  const std::pair<Shape, int> small = {{32, 16, 256, 4, 16}, reps}, large = {{1, 16, 256, 4, 64}, 2};
  std::vector<std::pair<Shape, int>> shapes = {small, large};
  if (only_small) shapes = {small};
  if (only_large) shapes = {large};
  if (quick) shapes = {{{4, 8, 64, 4, 8}, 3}};
  if (custom.B > 0) shapes = {{custom, reps}};
  std::printf("quantizer forward+backward, %d threads; time: median step after warm-up; peak: RSS growth in the first step; work: peak minus the outputs (quantized, grad)\n", threads);
  bool all_ok = true;
  for (const auto& [sh, reps] : shapes) {
    std::printf("\nB=%ld T=%ld M=%ld (%ld groups) N=%ld D=K=%ld\n", sh.B, sh.T, sh.M, sh.G, sh.n, sh.n * sh.n);
    std::printf("%-18s %10s %10s %10s %9s %9s  %s\n", "method", "ms", "peak MB", "work MB", "speedup", "mem ratio", "check");
    Result base;
    for (const auto& m : methods) {
      if (m == "expanded-glibc" && sh.n >= 64) continue;  // 13 GB and minutes a step: once is enough
      Result r = run_forked(m, sh, reps, threads);
      if (m == "expanded") base = r;
      all_ok &= r.ok;
      std::printf("%-18s %10.1f %10.1f %10.1f %8.1fx %8.1fx  %s\n", m.c_str(), r.ms, r.peak_mb, r.work_mb,
                  r.ms > 0 ? base.ms / r.ms : 0.0, r.work_mb > 0 ? base.work_mb / r.work_mb : 0.0, r.note);
      std::fflush(stdout);
    }
  }
  return all_ok ? 0 : 1;
}
