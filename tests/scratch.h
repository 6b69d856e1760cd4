// The scratch folder of a test process: the folders and files that tests and seed generators
// make live under one folder of the system's temporary directory, named by the process and
// removed when the process ends (GCQ_KEEP_SCRATCH=1 keeps it, to look at after a failure).
#pragma once
#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <string>
#include <system_error>

namespace gcq::test {

inline const std::filesystem::path& scratch_root() {
  struct Root {
    pid_t owner = ::getpid();
    std::filesystem::path path = std::filesystem::temp_directory_path() / ("gcq_tests_" + std::to_string(owner));
    Root() { std::filesystem::create_directories(path); }
    ~Root() {
      const char* keep = std::getenv("GCQ_KEEP_SCRATCH");
      if (::getpid() != owner || (keep && std::string(keep) == "1")) return;  // a forked child's exit removes nothing
      std::error_code ignored;
      std::filesystem::remove_all(path, ignored);
    }
  };
  static const Root root;
  return root.path;
}

}  // namespace gcq::test
