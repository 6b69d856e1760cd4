// The fuzzing program: one binary for every target of targets.h, which one told by the name
// it is run under (fuzz_npy, fuzz_config, ...: links to it) or by GCQ_FUZZ_TARGET. An input
// may be refused only with gcq::Error; anything else escaping aborts (expect_clean). Run as
// fuzz_seeds DIR, it writes the seed corpora and exits.
#include <cstdio>
#include <cstdlib>

#include "targets.h"

namespace {
const gcq::fuzz::Target* target = nullptr;
}

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  std::string name = std::getenv("GCQ_FUZZ_TARGET") ? std::getenv("GCQ_FUZZ_TARGET") : "";
  if (name.empty()) {
    name = std::filesystem::path((*argv)[0]).filename().string();
    if (name.rfind("fuzz_", 0) == 0) name = name.substr(5);
  }
  if (name == "seeds") {
    if (*argc != 2) {
      std::fprintf(stderr, "usage: fuzz_seeds DIR (writes DIR/<target>/ for every fuzz target)\n");
      std::exit(2);
    }
    gcq::setup_threads(1);
    gcq::fuzz::write_seeds((*argv)[1]);
    std::exit(0);
  }
  target = gcq::fuzz::find_target(name);
  if (!target) {
    std::fprintf(stderr, "fuzz: no target '%s'; run as fuzz_<target> or set GCQ_FUZZ_TARGET to one of:", name.c_str());
    for (const auto& t : gcq::fuzz::targets()) std::fprintf(stderr, " %s", t.name);
    std::fprintf(stderr, "\n");
    std::exit(2);
  }
  gcq::setup_threads(1);
  // The scratch folder goes at exit; made first, so that its name outlives the handler.
  gcq::fuzz::scratch_dir();
  std::atexit([] {
    std::error_code ec;
    std::filesystem::remove_all(gcq::fuzz::scratch_dir(), ec);
  });
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string bytes(reinterpret_cast<const char*>(data), size);
  return gcq::fuzz::expect_clean([&] { target->run(bytes); });
}
