// Writes the agreement cases that tests/test_pyref.py checks the Python reference against:
// the default model (ViT, placed moving codes, 16 clips x 8 frames) and tiny models that
// cover the other code paths (learned, heat and global spatial codes, query codes, ResNet, hybrid, no
// LatentNorm); and the two-stage baselines' two steps. Usage: gcq_pyref_cases DIR [CASE ...]; prints each case's folder.
#include <iostream>

#include "pyref_case.h"
#include "test_util.h"

namespace {

struct Case {
  const char* name;
  const char* overrides;  // JSON over the defaults
  int64_t batch, clip, context;
};

// Small mazes keep the data cheap; the models are what the cases vary.
const Case kCases[] = {
    {"vit-default", R"({"data": {"mazes": 16}})", 16, 8, 5},
    {"vit-learned", R"({"data": {"mazes": 4}, "cann": {"n": 8},
       "model": {"width": 32, "depth": 1, "heads": 2, "patch": 8, "static_modules": 16, "moving_modules": 4,
                 "spatial": "learned"}})", 4, 4, 0},
    {"vit-learned-static-norm", R"({"data": {"mazes": 4}, "cann": {"n": 8},
       "model": {"width": 32, "depth": 1, "heads": 2, "patch": 8, "static_modules": 16, "moving_modules": 4,
                 "spatial": "learned", "norm_moving": false, "patch_shift": 0}})", 4, 4, 2},
    {"vit-heat", R"({"data": {"mazes": 4}, "cann": {"n": 8},
       "model": {"width": 32, "depth": 1, "heads": 2, "patch": 8, "static_modules": 16, "moving_modules": 4,
                 "spatial": "heat"}})", 4, 4, 2},
    {"vit-queries", R"({"data": {"mazes": 4}, "cann": {"n": 8}, "train": {"change_weight": 5, "rare_weight": 0},
       "model": {"width": 32, "depth": 2, "heads": 4, "patch": 8, "static_modules": 4, "moving_modules": 4}})", 4, 4, 2},
    {"resnet", R"({"data": {"mazes": 4}, "cann": {"n": 8},
       "model": {"backbone": "resnet", "base_channels": 8, "stages": 3, "static_modules": 12, "moving_modules": 4}})", 4, 4, 3},
    {"hybrid", R"({"data": {"mazes": 4}, "cann": {"n": 8},
       "model": {"backbone": "hybrid", "width": 32, "depth": 1, "heads": 2, "patch": 4, "base_channels": 8}})", 4, 4, 0},
    {"vit-plain", R"({"data": {"mazes": 4}, "cann": {"n": 8}, "train": {"frame_tie": 0},
       "model": {"width": 32, "depth": 1, "heads": 2, "patch": 8, "static_modules": 16, "moving_modules": 4,
                 "latent_norm": false, "patch_shift": 0}})", 4, 4, 0},
    // Non-square frames: photo-world views twice as wide as high (@photos: generated photographs).
    {"vit-wide", R"({"data": {"name": "photo", "images": "@photos", "heldout_worlds": 1, "episodes_per_world": 4,
                     "steps": 8, "positions": 4, "view": 12, "world": 64, "image": 16, "image_width": 32},
       "cann": {"n": 8}, "model": {"width": 32, "depth": 1, "heads": 2, "patch": 8, "static_modules": 12,
                                    "moving_modules": 4}})", 4, 4, 2},
    // Global moving codes (query tokens): photo-world views, whose pose no place in the image shows.
    {"vit-global", R"({"data": {"name": "photo", "images": "@photos", "heldout_worlds": 1, "episodes_per_world": 4,
                       "steps": 8, "positions": 4, "view": 12, "world": 64, "image": 16, "image_width": 32},
       "cann": {"n": 8}, "model": {"width": 32, "depth": 1, "heads": 2, "patch": 4, "static_modules": 32,
                                    "moving_modules": 4, "spatial": "global"}})", 4, 4, 2},
    {"resnet-wide", R"({"data": {"name": "photo", "images": "@photos", "heldout_worlds": 1, "episodes_per_world": 4,
                        "steps": 8, "positions": 4, "view": 12, "world": 64, "image": 16, "image_width": 32},
       "cann": {"n": 8}, "model": {"backbone": "resnet", "base_channels": 8, "stages": 2, "static_modules": 12,
                                    "moving_modules": 4}})", 4, 4, 0},
    // The two-stage baselines (2 tokenizer steps, then 2 dynamics steps): the default VQ+UNet and
    // small VQ+Transformers, with absolute and relative positions, and a ResNet tokenizer.
    {"vq-unet", R"({"data": {"mazes": 16}, "model": {"kind": "vq-unet"}, "baseline": {"tokenizer_steps": 2}})", 16, 8, 0},
    {"vq-transformer", R"({"data": {"mazes": 4}, "model": {"kind": "vq-transformer", "width": 32, "depth": 1, "heads": 2,
       "patch": 8}, "baseline": {"tokenizer_steps": 2, "width": 32, "context": 3}})", 4, 5, 0},
    {"vq-transformer-absolute", R"({"data": {"mazes": 4}, "model": {"kind": "vq-transformer", "width": 32, "depth": 1,
       "heads": 2, "patch": 8}, "baseline": {"tokenizer_steps": 2, "width": 32, "context": 3, "positions": "absolute"}})",
     4, 5, 0},
    {"vq-unet-resnet", R"({"data": {"mazes": 4}, "model": {"kind": "vq-unet", "backbone": "resnet", "base_channels": 8,
       "stages": 3}, "baseline": {"tokenizer_steps": 2, "channels": 8}})", 4, 4, 0},
};

// The case's overrides, "@photos" replaced by a folder of generated photographs.
nlohmann::json overrides_of(const Case& c) {
  std::string text = c.overrides;
  const std::string mark = "@photos";
  if (const auto at = text.find(mark); at != std::string::npos) text.replace(at, mark.size(), gcq::test::photo_folder(3));
  return nlohmann::json::parse(text);
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    std::cerr << "usage: gcq_pyref_cases DIR [CASE ...]\n";
    return 2;
  }
  try {
    gcq::setup_threads(0);
    const std::string dir = argv[1];
    for (const auto& c : kCases) {
      bool wanted = argc == 2;
      for (int i = 2; i < argc; ++i) wanted = wanted || std::string(argv[i]) == c.name;
      if (!wanted) continue;
      const auto overrides = overrides_of(c);
      if (overrides.contains("baseline"))
        gcq::test::write_two_stage_case(overrides, dir + "/" + c.name, 4, c.batch, c.clip);
      else
        gcq::test::write_pyref_case(overrides, dir + "/" + c.name, 2, c.batch, c.clip, c.context);
      std::cout << dir << "/" << c.name << "\n";
    }
  } catch (const std::exception& e) {
    std::cerr << "gcq_pyref_cases: error: " << e.what() << "\n";
    return 1;
  }
  return 0;
}
