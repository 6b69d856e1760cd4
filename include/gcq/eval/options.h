// Evaluation's options (eval.*), declared once; read from a resolved config at the command.
#pragma once
#include <string>
#include <vector>

#include "gcq/core/config.h"

namespace gcq {

struct EvalOptions {
  int64_t context = 8;
  int64_t horizon = 128;
  int64_t episodes = 256;
  int64_t images = 1000;
  int64_t batch = 8;
  bool fd = true;
  int64_t fd_episodes = 256;
  std::vector<int64_t> fd_horizons = {1, 2, 4, 8, 16, 32};
  std::string featnet;
  std::string inception;

  template <class V>
  void visit(V& v) {
    v(context, "context", "context frames L matched before predicting", int_in(1, 100000));
    v(horizon, "horizon", "predicted frames H", int_in(1, 100000));
    v(episodes, "episodes", "episodes per evaluation set", int_in(1, 100000));
    v(images, "images", "single images (fashion_mnist, cifar10, image_folder): test images scored per set",
      int_in(1, 1000000));
    v(batch, "batch", "episodes per evaluation batch", int_in(1, 4096));
    v(fd, "fd", "measure feature distances (FD-gcqnet; FID with eval.inception)", true_or_false());
    v(fd_episodes, "fd_episodes", "episodes (samples per horizon) for the feature distances", int_in(2, 1000000));
    v(fd_horizons, "fd_horizons", "prediction steps at which feature distances are measured", [](const Json& j) -> std::string {
      if (!j.is_array() || j.empty()) return "a non-empty list of positive integers";
      for (const auto& x : j)
        if (!x.is_number_integer() || x.get<int64_t>() < 1) return "a non-empty list of positive integers";
      return "";
    });
    v(featnet, "featnet", "gcqnet-v2 weights (gcq featnet); empty: the cached default, trained on first use",
      text("a file path"));
    v(inception, "inception", "pytorch-fid InceptionV3 weights for real FID (see features.h); empty: none",
      text("a file path"));
  }
};

}  // namespace gcq
