// Helpers shared by the test suites: capture a gcq::Error's message, make a scratch folder.
#pragma once
#include <sys/wait.h>
#include <unistd.h>

#include <cstdio>

#include <filesystem>
#include <string>

#include "gcq/core/common.h"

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

struct Run {
  int code;         // exit status
  std::string out;  // stdout and stderr together
};

// Runs a shell command line; captures stdout and stderr together.
inline Run shell(const std::string& cmd) {
  FILE* p = popen((cmd + " 2>&1").c_str(), "r");
  std::string out;
  char buf[4096];
  size_t n;
  while ((n = fread(buf, 1, sizeof buf, p)) > 0) out.append(buf, n);
  const int status = pclose(p);
  return {WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status), out};
}

#ifdef GCQ_CLI_PATH
// Runs the gcq program with arguments, after `env` (e.g. "GCQ_CACHE=/tmp/x").
inline Run gcq_cli(const std::string& args, const std::string& env = "") {
  return shell((env.empty() ? "" : env + " ") + GCQ_CLI_PATH + " " + args);
}
#endif

}  // namespace gcq::test
