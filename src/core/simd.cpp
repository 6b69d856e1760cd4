#include "gcq/core/simd.h"

#include <atomic>
#include <cstdlib>
#include <string>

#include "gcq/core/common.h"

namespace gcq {

namespace {

bool from_env() {
  const char* env = std::getenv("GCQ_SIMD");
  const std::string v = env ? env : "";
  if (v.empty() || v == "on") return true;
  GCQ_CHECK(v == "off", "GCQ_SIMD", "expected on or off, got '" << v << "'");
  return false;
}

std::atomic<bool>& setting() {
  static std::atomic<bool> on{from_env()};
  return on;
}

}  // namespace

bool simd_available() {
#ifdef GCQ_HAVE_AVX512_KERNELS
  static const bool have = __builtin_cpu_supports("avx512f");
  return have;
#else
  return false;
#endif
}

bool simd_switched_on() { return setting().load(std::memory_order_relaxed); }

bool simd_enabled() { return simd_switched_on() && simd_available(); }

void set_simd(bool on) { setting() = on; }

}  // namespace gcq
