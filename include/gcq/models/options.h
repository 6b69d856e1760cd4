// The world model's options (model.*): backbone sizes, the module split, the moving codes'
// read-out, and the Table 2 ablations. A plain struct, so that configs can name it without
// pulling in the networks.
#pragma once
#include <string>

#include "gcq/core/config.h"

namespace gcq {

struct ModelOptions {
  std::string kind = "gcq";
  std::string backbone = "vit";
  int64_t static_modules = 64;
  int64_t moving_modules = 4;
  bool latent_norm = true;
  bool norm_moving = true;
  std::string spatial = "placed";
  int64_t patch_shift = -1;
  bool spatial_init = true;
  std::string codes = "fixed";
  std::string action_scale = "fixed";
  int64_t width = 128;
  int64_t depth = 3;
  int64_t heads = 4;
  int64_t patch = 4;
  int64_t mlp_ratio = 2;
  int64_t base_channels = 32;
  int64_t stages = 3;

  // backbones, kinds: the registered backbones (nets/backbones.h) and world models
  // (models/model.h), passed in so that this header stays free of the networks.
  template <class V>
  void visit(V& v, const std::vector<std::string>& backbones = {"vit", "resnet", "hybrid"},
             const std::vector<std::string>& kinds = {"gcq"}) {
    v(kind, "kind", "world model: " + join_names(kinds), one_of(kinds));
    v(backbone, "backbone", "frame encoder/decoder: " + join_names(backbones), one_of(backbones));
    v(static_modules, "static_modules", "modules that never move (they carry what stays, e.g. the maze's layout; vit: one per patch)",
      int_in(0, 4096));
    v(moving_modules, "moving_modules", "modules that move with the agent", int_in(1, 4096));
    v(latent_norm, "latent_norm", "normalise latents over the batch to the codebook's statistics before matching", true_or_false());
    v(norm_moving, "norm_moving",
      "with model.latent_norm: normalise the moving codes too (each neuron on its own); false: the static codes only "
      "(placed and heat codes are never normalised)",
      true_or_false());
    v(spatial, "spatial",
      "moving codes' read-out and write-in (vit, hybrid): 'learned' matrices, 'heat': a softmax heat map over "
      "patches taken through a learned placement (a learned vector per patch; LatentNorm leaves these codes), or "
      "'placed': a heat map over "
      "patches placed on the torus, written back locally (translation-equivariant by construction; for what moves "
      "in the image), or 'global': a token each that attends to every patch (for what no place in the image shows: "
      "a pose, a colour)",
      one_of({"learned", "heat", "placed", "global"}));
    v(patch_shift, "patch_shift",
      "roll frames by this many pixels (down, right) before the encoder and back after the decoder: the phase of "
      "the patch grid; -1: align it with the dataset's cells when one cell spans one patch (the maze), else 0",
      int_in(-1, 4096));
    v(spatial_init, "spatial_init", "start moving codes' read-out as patch (i, j) -> torus site (i, j)", true_or_false());
    v(codes, "codes", "ablation (Table 2): 'fixed' bump codes (the method) or 'learnable' codes (Eq. 12)",
      one_of({"fixed", "learnable"}));
    v(action_scale, "action_scale", "ablation: 'fixed' (one move per action) or 'learnable' scale per module",
      one_of({"fixed", "learnable"}));
    v(width, "width", "transformer width", int_in(8, 4096));
    v(depth, "depth",
      "transformer blocks in the encoder and in the decoder; 0: each patch coded and drawn on its own (one code a "
      "patch, no learned queries)",
      int_in(0, 64));
    v(heads, "heads", "attention heads", int_in(1, 64));
    v(patch, "patch", "ViT patch side (hybrid: conv stem downsampling)", int_in(1, 64));
    v(mlp_ratio, "mlp_ratio", "transformer MLP width / width", int_in(1, 16));
    v(base_channels, "base_channels", "resnet/hybrid: channels of the first stage", int_in(4, 1024));
    v(stages, "stages", "resnet: stride-2 stages", int_in(1, 8));
  }
};

// The move-validity head's options (validity.*): its window, and whether it trains with the
// world model (joint: the head is part of the model and of checkpoint.pt) or is fitted after
// it on frozen codes (gcq validity, into validity.pt).
struct ValidityConfig {
  int64_t window = 2;
  bool joint = false;
  double lr = 0.05;

  template <class V>
  void visit(V& v) {
    v(window, "window",
      "radius of the static modules around the agent's site that the head reads (torus units; offsets in "
      "[-window, window) on each axis)",
      int_in(1, 2048));
    v(joint, "joint",
      "train the head with the world model, on each batch's codes (its loss reaches only the head: it reads code "
      "indices); false: fit it after training (gcq validity)",
      true_or_false());
    v(lr, "lr", "the head's learning rate (Adam), in training and in gcq validity", number_in(0, 10, true));
  }
};

// The two-stage baselines' options (baseline.*): a per-frame tokenizer (the model.* backbone
// with a per-vector quantizer), then a dynamics model on its frozen codes (models/two_stage.h).
struct BaselineOptions {
  std::string quantizer = "vq";
  int64_t codes = 0;
  int64_t tokenizer_steps = 600;
  std::string tokenizer;  // a run folder whose trained tokenizer stage two starts from
  std::string actions = "effective";
  // The defaults keep each model within 20% of GCQ's parameters at the default model.*
  // (GCQ 0.90 M; VQ+UNet 1.04 M, VQ+Transformer 1.06 M: the same backbone, plus dynamics).
  int64_t channels = 36;
  int64_t action_dim = 16;
  int64_t width = 80;
  int64_t depth = 2;
  int64_t heads = 4;
  int64_t context = 8;
  std::string positions = "relative";
  double change_weight = 1.0;

  template <class V>
  void visit(V& v) {
    v(quantizer, "quantizer", "the tokenizer's quantizer: vq or fsq (their options: vq.*, fsq.*)", one_of({"vq", "fsq"}));
    v(codes, "codes",
      "codes per frame M; 0: one per patch of the backbone (H / model.patch x W / model.patch; resnet: its final "
      "feature map), which vq-unet lays on the patch grid; another count must be a square number for vq-unet",
      int_in(0, 4096));
    v(tokenizer_steps, "tokenizer_steps",
      "the first this many of train.steps train the tokenizer (stage one); the rest train the dynamics model on its "
      "frozen codes",
      int_in(1, 100000000));
    v(tokenizer, "tokenizer",
      "reuse the tokenizer of this two-stage run folder (its stage one done) and train only the dynamics model; its "
      "tokenizer options (model.*, data.*, baseline.quantizer, baseline.codes, vq.*, fsq.*) must equal this run's",
      text("a run folder"));
    v(actions, "actions",
      "the actions the dynamics model reads: effective (the moves that happened) or intended (the agent's choices: "
      "the model then learns from data which moves walls block; needs a dataset with intended actions)",
      one_of({"effective", "intended"}));
    v(channels, "channels", "vq-unet: channels of the UNet", int_in(4, 4096));
    v(action_dim, "action_dim", "the action embedding's size (vq-unet: tiled over the grid; both models)", int_in(1, 4096));
    v(width, "width", "vq-transformer: token width", int_in(8, 4096));
    v(depth, "depth", "vq-transformer: blocks", int_in(1, 64));
    v(heads, "heads", "vq-transformer: attention heads", int_in(1, 64));
    v(context, "context", "vq-transformer: frames of history it attends to (older ones are dropped)", int_in(1, 4096));
    v(positions, "positions",
      "vq-transformer: relative (also a learned key for each offset on the code grid, and the action added to every "
      "code token) or absolute (only a learned embedding for each code slot and frame; runs saved before this option "
      "load as absolute)",
      one_of({"absolute", "relative"}));
    v(change_weight, "change_weight",
      "stage two: the weight of a code that changes from one frame to the next in the dynamics loss, against 1 for a "
      "code that stays (as train.change_weight weighs GCQ's changed pixels); 1: plain cross-entropy",
      number_in(1, 1e6));
  }
};

}  // namespace gcq
