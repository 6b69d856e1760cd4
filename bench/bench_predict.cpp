// Time to predict H frames against H, for the default GCQ model and the two-stage baselines
// at the maze's default shapes (32 x 32 frames, 8 context frames): open-loop prediction as
// `gcq eval` runs it. GCQ matches the context once and shifts its bumps, so its cost is the
// encoder on the context plus the decoder on H frames; VQ+UNet steps its dynamics H times;
// VQ+Transformer samples each frame's codes from a growing history (up to baseline.context
// frames). Untrained models: the work per frame does not depend on the weights.
// Usage: bench_predict [--threads N] [--batch B] [--repeats R]
#include <algorithm>
#include <chrono>
#include <cstring>
#include <iostream>
#include <string>
#include <vector>

#include "gcq/core/common.h"
#include "gcq/models/model.h"
#include "gcq/options.h"

using namespace gcq;

int main(int argc, char** argv) {
  int threads = 0;
  int64_t batch = 1, repeats = 3;
  for (int i = 1; i + 1 < argc; i += 2) {
    if (!std::strcmp(argv[i], "--threads")) threads = std::atoi(argv[i + 1]);
    else if (!std::strcmp(argv[i], "--batch")) batch = std::atoll(argv[i + 1]);
    else if (!std::strcmp(argv[i], "--repeats")) repeats = std::atoll(argv[i + 1]);
    else {
      std::cerr << "bench_predict: unknown option " << argv[i] << " (expected --threads, --batch, --repeats)\n";
      return 2;
    }
  }
  threads = setup_threads(threads);
  torch::NoGradGuard no_grad;
  const int64_t L = 8;
  const std::vector<int64_t> horizons = {1, 2, 4, 8, 16, 32, 64, 128};
  std::cout << "bench_predict: " << threads << " threads, batch " << batch << ", context " << L
            << " frames, median of " << repeats << " (ms to predict H frames; ms a frame in brackets)\n";
  std::cout << "model            params";
  for (auto h : horizons) std::cout << "  H=" << h;
  std::cout << "\n";
  for (const std::string kind : {"gcq", "vq-unet", "vq-transformer"}) {
    Json cfg = schema().defaults();
    schema().merge(cfg, {{"model", {{"kind", kind}}}}, "bench_predict");
    const auto rc = run_config(cfg);
    torch::manual_seed(0);
    auto model = make_world_model(rc);
    model->module().eval();
    int64_t params = 0;
    for (const auto& p : model->module().parameters()) params += p.numel();
    const int64_t side = rc.data.image, actions = 5;
    const auto context = torch::rand({batch, L, 3, side, side});
    const auto context_actions = torch::randint(actions, {batch, L - 1}, torch::kInt64);
    std::printf("%-15s %7.2fM", kind.c_str(), params / 1e6);
    for (auto h : horizons) {
      const auto future = torch::randint(actions, {batch, h}, torch::kInt64);
      model->predict(context, context_actions, future);  // warm-up
      std::vector<double> ms;
      for (int64_t r = 0; r < repeats; ++r) {
        const auto t0 = std::chrono::steady_clock::now();
        const auto out = model->predict(context, context_actions, future);
        ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
        if (out.size(1) != h) {
          std::cerr << "bench_predict: " << kind << " predicted " << out.size(1) << " frames, asked for " << h << "\n";
          return 1;
        }
      }
      std::sort(ms.begin(), ms.end());
      const double med = ms[ms.size() / 2];
      std::printf("  %.0f (%.1f)", med, med / static_cast<double>(h));
    }
    std::printf("\n");
  }
  return 0;
}
