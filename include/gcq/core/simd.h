// gcq's own AVX-512 kernels (the quantizer's frame sums and best-code search, the attention's
// softmax): whether they run, and the switch that turns them off. They are compiled for
// AVX-512F through function attributes whatever the build's flags, and run only on a CPU that
// has it (checked once at run time); elsewhere, or switched off, the portable loop beside each
// runs, which is also its reference in the tests.
#pragma once

namespace gcq {

// This build has the kernels (x86-64, GCC or Clang) and this CPU runs AVX-512F.
bool simd_available();
// Available and not switched off.
bool simd_enabled();
// Process-wide. Starts on, or off when the environment has GCQ_SIMD=off (GCQ_SIMD=on|off; any
// other value is an error at first use).
void set_simd(bool on);

}  // namespace gcq
