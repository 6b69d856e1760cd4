// gcq's own AVX-512 kernels (the quantizer's frame sums and best-code search, the attention's
// softmax): whether they run, and the switch that turns them off. They are compiled for
// AVX-512F through function attributes whatever the build's flags, and run only on a CPU that
// has it (checked once at run time); elsewhere, or switched off, the portable loop beside each
// runs, which is also its reference in the tests.
#pragma once

#include <cstdint>

// For the kernels' own files: GCQ_HAVE_AVX512_KERNELS where this compiler builds them (x86-64,
// GCC or Clang), and GCQ_AVX512_BEGIN / GCQ_AVX512_END around them. GCC 12 warns of
// uninitialised values inside its own AVX-512 intrinsics once they are inlined (the values it
// names are the intrinsics' arguments), so the pair silences those two warnings there.
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define GCQ_HAVE_AVX512_KERNELS 1
#include <immintrin.h>
#if defined(__clang__)
#define GCQ_AVX512_BEGIN
#define GCQ_AVX512_END
#else
#define GCQ_AVX512_BEGIN                                        \
  _Pragma("GCC diagnostic push")                                \
  _Pragma("GCC diagnostic ignored \"-Wuninitialized\"")         \
  _Pragma("GCC diagnostic ignored \"-Wmaybe-uninitialized\"")
#define GCQ_AVX512_END _Pragma("GCC diagnostic pop")
#endif
#endif

namespace gcq {

#ifdef GCQ_HAVE_AVX512_KERNELS
// The lanes of a 16-float register that `left` remaining values fill (all of them from 16 on).
inline __mmask16 tail_mask(int64_t left) {
  return left >= 16 ? __mmask16(0xFFFF) : static_cast<__mmask16>((1u << left) - 1u);
}
#endif

// This build has the kernels (x86-64, GCC or Clang) and this CPU runs AVX-512F.
bool simd_available();
// Available and not switched off.
bool simd_enabled();
// Not switched off (GCQ_SIMD, set_simd), whatever this CPU has: the switch for kernels of other
// widths (the feature net's trainer picks AVX2 or AVX-512 by it).
bool simd_switched_on();
// Process-wide. Starts on, or off when the environment has GCQ_SIMD=off (GCQ_SIMD=on|off; any
// other value is an error, raised at start by setup_threads).
void set_simd(bool on);

}  // namespace gcq
