// The fuzz targets: each writes an input's bytes where its loader reads (files in this
// process's scratch folder) and calls the loader. The fuzzer (fuzz/fuzz_main.cpp) runs one
// of them on every input; the regression test (tests/test_fuzz_regressions.cpp) runs them on
// the inputs kept under tests/data/fuzz/<name>/.
#pragma once
#include <algorithm>
#include <string>
#include <vector>

#include "fuzz.h"
#include "gcq/core/checkpoint.h"
#include "gcq/core/io.h"
#include "gcq/core/npz.h"
#include "gcq/data/episodes.h"
#include "gcq/data/images.h"
#include "gcq/data/shapes.h"
#include "gcq/options.h"

namespace gcq::fuzz {

struct Target {
  const char* name;
  const char* what;  // what the input is
  void (*run)(const std::string& bytes);
};

inline const std::vector<Target>& targets() {
  static const std::vector<Target> all = {
      {"npy", "a .npy file (load_npy), and its bytes to read_npy_header",
       [](const std::string& in) {
         load_npy(write_file("input.npy", in));
         size_t at = 0;
         read_npy_header(
             [&](char* dst, int64_t n) {
               const size_t k = std::min(static_cast<size_t>(n), in.size() - at);
               std::memcpy(dst, in.data() + at, k);
               at += k;
               return static_cast<int64_t>(k);
             },
             "input");
       }},
      {"npz", "an .npz archive: member 'images' opened (NpzArray) and all its rows read",
       [](const std::string& in) {
         NpzArray a(write_file("input.npz", in), "images");
         const int64_t rows = a.header().shape.empty() ? 1 : a.header().shape[0];
         std::vector<uint8_t> buf(static_cast<size_t>(a.header().data_bytes));
         if (rows > 0) a.read_rows(0, rows, buf.data());
       }},
      {"png", "an image file for load_image (PNG seeds; a JPEG signature goes to load_jpeg)",
       [](const std::string& in) { load_image(write_file("input.png", in)); }},
      {"jpeg", "a JPEG file for load_jpeg", [](const std::string& in) { load_jpeg(write_file("input.jpg", in)); }},
      {"idx", "an IDX file, raw or gzip-compressed (load_idx, whole and its first item)",
       [](const std::string& in) {
         const auto path = write_file("input.idx", in);
         load_idx(path, 1);
         load_idx(path);
       }},
      {"cifar", "CIFAR-10's test_batch.bin, then after \"\\n@@\\n\" batches.meta.txt (load_cifar10)",
       [](const std::string& in) {
         const auto parts = split(in, "\n@@\n", 2);
         write_file("cifar/test_batch.bin", parts[0]);
         write_file("cifar/batches.meta.txt", parts.size() > 1 ? parts[1] : "");
         load_cifar10(scratch_dir() + "/cifar", true, 1);
         load_cifar10(scratch_dir() + "/cifar", true);
       }},
      {"shapes_h5", "a 3dshapes.h5 (HDF5): open_shapes_file, and its first image read",
       [](const std::string& in) {
         // A new name per input: open_shapes_file keeps the files it checked, by path, size and time.
         static int64_t n = 0;
         const auto file = open_shapes_file(write_file("input" + std::to_string(n++ % 1000) + ".h5", in), 8);
         std::vector<int64_t> f(file.sizes.size(), 0);
         std::vector<uint8_t> image(8 * 8 * 3);
         file.images->image(f.data(), image.data());
       }},
      {"checkpoint", "a checkpoint: checkpoint_config, then load_checkpoint into a small model and its Adam",
       [](const std::string& in) {
         const auto path = write_file("input.pt", in);
         checkpoint_config(path);
         torch::nn::Sequential model(torch::nn::Linear(2, 3), torch::nn::BatchNorm1d(3));
         torch::optim::Adam adam(model->parameters());
         load_checkpoint(path, *model, &adam);
       }},
      {"episodes",
       "an episode folder: parts cut at \"\\n@@\\n\" are meta.json, frames.npy (also "
       "frames/000000/0000.png and .jpg), actions.npy, intended.npy, worlds.npy, state.npy",
       [](const std::string& in) {
         const auto dir = scratch_dir() + "/episodes";
         std::filesystem::remove_all(dir);
         const char* names[] = {"meta.json", "frames.npy", "actions.npy", "intended.npy", "worlds.npy", "state.npy"};
         const auto parts = split(in, "\n@@\n", 6);
         for (size_t i = 0; i < parts.size(); ++i) {
           write_file(std::string("episodes/") + names[i], parts[i]);
           if (i == 1) {
             write_file("episodes/frames/000000/0000.png", parts[i]);
             write_file("episodes/frames/000000/0000.jpg", parts[i]);
           }
         }
         load_episode_folder(dir);
       }},
      {"config",
       "gcq train --config F --section.key value: F (read by load_json, merged over the defaults by gcq's schema) up "
       "to the first NUL byte, then flag lines \"section.key value\" (applied as the command line's); the resolved "
       "config is checked, read into the typed sections and dumped, as a run folder saves it",
       [](const std::string& in) {
         const auto parts = split(in, std::string(1, '\0'), 2);
         const auto path = write_file("config.json", parts[0]);
         std::vector<std::pair<std::string, std::string>> flags;
         if (parts.size() > 1)
           for (const auto& line : split(parts[1], "\n", 64)) {
             const size_t space = line.find(' ');
             flags.emplace_back(line.substr(0, space), space == std::string::npos ? "" : line.substr(space + 1));
           }
         const auto& s = schema();
         Json cfg = s.defaults();
         s.merge(cfg, load_json(path), path);
         s.apply(cfg, flags, "command line");
         s.check_all(cfg, "the resolved config");
         run_config(cfg);
         (void)cfg.dump();
       }},
  };
  return all;
}

inline const Target* find_target(const std::string& name) {
  for (const auto& t : targets())
    if (name == t.name) return &t;
  return nullptr;
}

}  // namespace gcq::fuzz
