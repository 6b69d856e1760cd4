// What every fuzz target shares: the input written to a file of this process's own (under
// /dev/shm when there is one, else the temporary folder), and the rule a target checks: a
// loader may refuse an input only with gcq::Error. Any other exception is a finding: it is
// printed with its type and the process aborts, so that libFuzzer keeps the input.
#pragma once
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <string>
#include <typeinfo>
#include <vector>

#include "gcq/core/common.h"

namespace gcq::fuzz {

// This process's scratch folder, made on first use.
inline const std::string& scratch_dir() {
  static const std::string dir = [] {
    std::error_code ec;
    const std::filesystem::path base =
        std::filesystem::is_directory("/dev/shm", ec) ? std::filesystem::path("/dev/shm")
                                                      : std::filesystem::temp_directory_path();
    const auto d = base / ("gcq_fuzz_" + std::to_string(::getpid()));
    std::filesystem::create_directories(d);
    return d.string();
  }();
  return dir;
}

// Writes bytes to `name` in the scratch folder (or a path below it) and returns its path.
inline std::string write_file(const std::string& name, const char* data, size_t size) {
  const auto path = std::filesystem::path(scratch_dir()) / name;
  std::filesystem::create_directories(path.parent_path());
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(data, static_cast<std::streamsize>(size));
  return path.string();
}
inline std::string write_file(const std::string& name, const std::string& bytes) {
  return write_file(name, bytes.data(), bytes.size());
}

// `in` cut at every `sep` into at most `max_parts` parts (the last keeps the rest).
inline std::vector<std::string> split(const std::string& in, const std::string& sep, size_t max_parts) {
  std::vector<std::string> parts;
  size_t p = 0;
  while (parts.size() + 1 < max_parts) {
    const size_t e = in.find(sep, p);
    if (e == std::string::npos) break;
    parts.push_back(in.substr(p, e - p));
    p = e + sep.size();
  }
  parts.push_back(in.substr(p));
  return parts;
}

// Writes every target's seed corpus into dir/<target>/ (fuzz/seeds.cpp).
void write_seeds(const std::string& dir);

// Runs f; gcq::Error is a clean refusal, anything else aborts with what escaped.
template <class F>
int expect_clean(F&& f) {
  try {
    f();
  } catch (const Error&) {
  } catch (const std::exception& e) {
    std::fprintf(stderr, "fuzz: %s escaped (expected gcq::Error or success): %s\n", typeid(e).name(),
                 first_line(e.what()).c_str());
    std::abort();
  } catch (...) {
    std::fprintf(stderr, "fuzz: a non-std exception escaped\n");
    std::abort();
  }
  return 0;
}

}  // namespace gcq::fuzz

