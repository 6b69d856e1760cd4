// Helpers shared by the test suites: capture a gcq::Error's message, make a scratch folder.
#pragma once
#include <unistd.h>

#include <filesystem>
#include <string>

#include "gcq/common.h"

namespace gcq::test {

// The message of the gcq::Error that f throws, or "" when it throws none.
template <class F>
std::string error_of(F&& f) {
  try {
    f();
  } catch (const Error& e) {
    return e.what();
  }
  return "";
}

// A fresh, empty folder under the system's temporary directory, unique to this process.
inline std::string temp_dir(const std::string& name) {
  auto p = std::filesystem::temp_directory_path() / ("gcq_test_" + name + "_" + std::to_string(::getpid()));
  std::filesystem::remove_all(p);
  std::filesystem::create_directories(p);
  return p.string();
}

}  // namespace gcq::test
