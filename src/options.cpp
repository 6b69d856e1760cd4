// Every option of gcq (schema()) and the typed views of a resolved config.
#include "gcq/options.h"

#include <cmath>
#include <limits>

#include "gcq/core/common.h"
#include "gcq/nets/backbones.h"

namespace gcq {

const Schema& schema() {
  static const Schema s = [] {
    Schema s;
    const double inf = std::numeric_limits<double>::infinity();
    // CANN (method §2)
    s.add("cann.n", 16, "neurons per torus axis N (a code has D = N^2 neurons)", int_in(2, 256));
    s.add("cann.tau", 1.0, "CANN time constant tau", number_in(0, inf, true));
    s.add("cann.a", 0.5, "bump width a (radians)", number_in(0, M_PI, true));
    s.add("cann.J", 4.0, "recurrent strength J", number_in(0, inf, true));
    s.add("cann.k", 0.0, "global inhibition k; 0 derives it from cann.inhibition", number_in(0, inf));
    s.add("cann.inhibition", 0.5, "32 pi a^2 k / (J^2 rho) when k is derived; a bump needs (0, 1]",
          number_in(0, 1, true));
    s.add("cann.dt", 0.05, "Euler time step of the dynamics", number_in(0, inf, true));
    // Codebook (method §3)
    s.add("codebook.resolution", 1, "r: K = (r N)^2 bump centres (r > 1: centres between neurons)", int_in(1, 16));
    s.add("codebook.amplitude", "peak", "code scale: 'peak' (bump peak = codebook.peak) or 'cann' (Eq. 4's A)",
          one_of({"peak", "cann"}));
    s.add("codebook.peak", 1.0, "bump peak when codebook.amplitude = peak", number_in(0, inf, true));
    // Action map (method §3)
    s.add("actions.groups", 4, "action groups G (modules of a group move together)", int_in(1, 12));
    s.add("actions.layout", "blocks",
          "module-to-group layout: 'blocks', 'interleave' or a list of group ids (-1 = static), one per module",
          [](const Json& v) -> std::string {
            if (v.is_string() && (v == "blocks" || v == "interleave")) return "";
            if (v.is_array()) {
              for (const auto& x : v)
                if (!x.is_number_integer()) return "'blocks', 'interleave' or a list of integers";
              return "";
            }
            return "'blocks', 'interleave' or a list of integers";
          });
    s.add("actions.static", 0, "with layout blocks/interleave: the first S modules are static", int_in(0, 1 << 20));
    s.add("actions.table", "product",
          "action id -> moves: 'product' (base-5 digits per group) or a list of move lists "
          "(stay, +theta, -theta, +phi, -phi), one list per action, one move per group",
          [](const Json& v) -> std::string {
            if ((v.is_string() && v == "product") || v.is_array()) return "";
            return "'product' or a list of move lists";
          });
    s.add("actions.step", 1, "lattice steps per move (Delta)", int_in(1, 1024));
    // Quantizer (method §4)
    s.add("quantizer.matcher", "auto", "matching implementation: auto, dense, separable, rolled-dense, rolled-separable, gather",
          one_of({"auto", "dense", "separable", "rolled-dense", "rolled-separable", "gather"}));
    // The maze world model (train / eval / predict)
    auto boolean = [](const Json& v) -> std::string { return v.is_boolean() ? "" : "true or false"; };
    s.add("data.dir", "", "train on a saved dataset folder (gcq maze-dataset) instead of generating one",
          [](const Json& v) -> std::string { return v.is_string() ? "" : "a folder path (string)"; });
    s.add("data.cells", 7, "maze size in cells", int_in(3, 64));
    s.add("data.image", 32, "frame side in pixels", int_in(8, 512));
    s.add("data.loops", 0.0, "fraction of extra inner walls removed (0 = perfect maze)", number_in(0, 1));
    s.add("data.mazes", 200, "training mazes (seeds 0 ..)", int_in(1, 1000));
    s.add("data.episodes_per_maze", 8, "random-walk episodes per training maze", int_in(1, 100000));
    s.add("data.steps", 48, "frames per training episode", int_in(2, 100000));
    s.add("data.stay_prob", 0.1, "random walk: probability of staying", number_in(0, 1));
    s.add("data.momentum", 0.5, "random walk: probability of repeating the last move", number_in(0, 1));
    s.add("data.seed", 0, "seed of episode placement and walks", int_in(0, 1 << 30));
    std::string backbones;
    for (const auto& b : backbone_names()) backbones += (backbones.empty() ? "" : ", ") + b;
    s.add("model.backbone", backbone_names().front(), "frame encoder/decoder: " + backbones, one_of(backbone_names()));
    s.add("model.static_modules", 64, "modules that never move (they carry the maze layout; vit: one per patch)", int_in(0, 4096));
    s.add("model.moving_modules", 4, "modules that move with the agent", int_in(1, 4096));
    s.add("model.latent_norm", true, "normalise latents over the batch to the codebook's statistics before matching", boolean);
    s.add("model.spatial", "placed",
          "moving codes' read-out and write-in (vit, hybrid): 'learned' matrices, or 'placed': a heat map over "
          "patches placed on the torus, written back locally (translation-equivariant by construction)",
          one_of({"learned", "placed"}));
    s.add("model.patch_shift", -1,
          "roll frames by this many pixels (down, right) before the encoder and back after the decoder: the phase of "
          "the patch grid; -1: align it with the maze's cells when one cell spans one patch, else 0", int_in(-1, 4096));
    s.add("model.spatial_init", true, "start moving codes' read-out as patch (i, j) -> torus site (i, j)", boolean);
    s.add("model.codes", "fixed", "ablation (Table 2): 'fixed' bump codes (the method) or 'learnable' codes (Eq. 12)",
          one_of({"fixed", "learnable"}));
    s.add("model.action_scale", "fixed", "ablation: 'fixed' (one move per action) or 'learnable' scale per module",
          one_of({"fixed", "learnable"}));
    s.add("model.width", 128, "transformer width", int_in(8, 4096));
    s.add("model.depth", 3, "transformer blocks in the encoder and in the decoder", int_in(1, 64));
    s.add("model.heads", 4, "attention heads", int_in(1, 64));
    s.add("model.patch", 4, "ViT patch side (hybrid: conv stem downsampling)", int_in(1, 64));
    s.add("model.mlp_ratio", 2, "transformer MLP width / width", int_in(1, 16));
    s.add("model.base_channels", 32, "resnet/hybrid: channels of the first stage", int_in(4, 1024));
    s.add("model.stages", 3, "resnet: stride-2 stages", int_in(1, 8));
    s.add("train.steps", 1200, "optimizer steps", int_in(1, 100000000));
    s.add("train.batch", 16, "clips per step", int_in(1, 4096));
    s.add("train.clip", 8, "frames per clip", int_in(2, 4096));
    s.add("train.clip_span", 0,
          "frames a clip spans: its train.clip frames are drawn from a window this long (sorted, the first at its "
          "start); at most train.clip (0): consecutive frames", int_in(0, 100000));
    s.add("train.lr", 1e-3, "peak learning rate (Adam)", number_in(0, 1, true));
    s.add("train.min_lr_ratio", 0.1, "final learning rate / peak (cosine schedule)", number_in(0, 1));
    s.add("train.warmup", 50, "linear warm-up steps", int_in(0, 100000000));
    s.add("train.grad_clip", 1.0, "gradient norm clip", number_in(0, inf, true));
    s.add("train.beta", 0.25, "commitment weight beta (Eq. 10)", number_in(0, inf));
    s.add("train.change_weight", 20.0, "extra reconstruction weight on pixels that change within a clip", number_in(0, inf));
    s.add("train.rare_weight", 2.0,
          "extra reconstruction weight on pixels of rare colours (1/sqrt of the colour's frequency in the batch)",
          number_in(0, inf));
    s.add("train.frame_tie", 0.01,
          "weight of the frame tie: cross-entropy of each frame's own reading of a moving module against the clip's "
          "trajectory code", number_in(0, inf));
    s.add("train.gamma", 1.0, "weight of the codebook term of Eq. 12 (learnable codes / action scale only)", number_in(0, inf));
    s.add("train.action_noise", 0.0, "fraction of training action labels replaced by another random action", number_in(0, 1));
    s.add("train.prefix", true, "match on a random prefix of each clip, reconstruct all frames", boolean);
    s.add("train.seed", 0, "seed of initialisation and clip sampling", int_in(0, 1 << 30));
    s.add("train.log_every", 10, "steps between metrics lines", int_in(1, 1000000));
    s.add("train.checkpoint_every", 100, "steps between checkpoints", int_in(1, 100000000));
    s.add("eval.context", 8, "context frames L matched before predicting", int_in(1, 100000));
    s.add("eval.horizon", 128, "predicted frames H", int_in(1, 100000));
    s.add("eval.episodes", 256, "episodes per evaluation set", int_in(1, 100000));
    s.add("eval.batch", 8, "episodes per evaluation batch", int_in(1, 4096));
    s.add("eval.fd", true, "measure feature distances (FD-gcqnet; FID with eval.inception)", boolean);
    s.add("eval.fd_episodes", 256, "episodes (samples per horizon) for the feature distances", int_in(2, 1000000));
    s.add("eval.fd_horizons", Json::array({1, 2, 4, 8, 16, 32}), "prediction steps at which feature distances are measured",
          [](const Json& v) -> std::string {
            if (!v.is_array() || v.empty()) return "a non-empty list of positive integers";
            for (const auto& x : v)
              if (!x.is_number_integer() || x.get<int64_t>() < 1) return "a non-empty list of positive integers";
            return "";
          });
    s.add("eval.featnet", "", "gcqnet-v1 weights (gcq featnet); empty: the cached default, trained on first use",
          [](const Json& v) -> std::string { return v.is_string() ? "" : "a file path (string)"; });
    s.add("eval.inception", "", "pytorch-fid InceptionV3 weights for real FID (see features.h); empty: none",
          [](const Json& v) -> std::string { return v.is_string() ? "" : "a file path (string)"; });
    return s;
  }();
  return s;
}

CannConfig cann_config(const Json& cfg) {
  CannConfig c;
  c.n = config_at(cfg, "cann.n").get<int64_t>();
  c.tau = config_at(cfg, "cann.tau").get<double>();
  c.a = config_at(cfg, "cann.a").get<double>();
  c.J = config_at(cfg, "cann.J").get<double>();
  c.k = config_at(cfg, "cann.k").get<double>();
  c.inhibition = config_at(cfg, "cann.inhibition").get<double>();
  c.dt = config_at(cfg, "cann.dt").get<double>();
  return c;
}

CodebookConfig codebook_config(const Json& cfg) {
  CodebookConfig c;
  c.cann = cann_config(cfg);
  c.resolution = config_at(cfg, "codebook.resolution").get<int64_t>();
  c.amplitude = config_at(cfg, "codebook.amplitude").get<std::string>();
  c.peak = config_at(cfg, "codebook.peak").get<double>();
  return c;
}

ActionMap action_map(const Json& cfg, int64_t num_modules) {
  Json j = config_at(cfg, "actions");
  // "static" is only meaningful with a named layout; drop the default 0 for explicit lists.
  if (j["layout"].is_array() && j["static"] == 0) j.erase("static");
  return action_map_from_json(j, num_modules);
}

QuantizerOptions quantizer_options(const Json& cfg) {
  QuantizerOptions q;
  q.matcher = config_at(cfg, "quantizer.matcher").get<std::string>();
  return q;
}

}  // namespace gcq
