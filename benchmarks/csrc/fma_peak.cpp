// The CPU's measured peak of vector fused multiply-adds, for the FMA-limit column of the scan
// benchmark (benchmarks/bench_scan.py): built with the kernels' flags and lane width
// (cpu_simd.h), so it issues the same instructions the kernels' arithmetic does.
//
// kChains independent a = a * b + c chains per thread: enough to hide the FMA latency (4-5
// cycles) on cores with two FMA pipes, and few enough to stay in registers on AVX2's 16.
#include <cstdint>

#include "../../sureflow_rl/ops/csrc/cpu_simd.h"

namespace {
constexpr int kChains = 10;
}

// Runs `iters` rounds of kChains vector FMAs on each of `nthreads` threads; returns a value
// that depends on every result (so nothing is optimized away). The caller times it.
extern "C" double sureflow_fma_peak(int64_t iters, int64_t nthreads) {
  using sureflow_simd::vfloat;
  double out[256] = {};
  sureflow_simd::parallel_ranges(nthreads, nthreads, [&](int64_t tid, int64_t, int64_t) {
    vfloat acc[kChains];
    for (int j = 0; j < kChains; ++j) acc[j] = sureflow_simd::splat<vfloat>(1.0f + 1e-3f * j);
    const vfloat b = sureflow_simd::splat<vfloat>(0.999999f);
    const vfloat c = sureflow_simd::splat<vfloat>(1e-7f);
    for (int64_t i = 0; i < iters; ++i) {
      // without -ffast-math the compiler may neither reassociate nor drop these
      for (int j = 0; j < kChains; ++j) acc[j] = acc[j] * b + c;
    }
    double s = 0;
    for (int j = 0; j < kChains; ++j)
      for (int w = 0; w < int(sizeof(vfloat) / sizeof(float)); ++w) s += acc[j][w];
    out[tid & 255] = s;
  });
  double s = 0;
  for (int t = 0; t < 256; ++t) s += out[t];
  return s;
}

extern "C" int64_t sureflow_fma_chains() { return kChains; }
