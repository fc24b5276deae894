// Shared helpers of the fused CPU kernels (selective_scan_cpu.cpp, causal_conv1d_cpu.cpp):
// portable SIMD lane types, a vectorizable exp, and a minimal thread pool.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <new>
#include <vector>
#ifdef _OPENMP
#include <omp.h>
#endif
// x86 intrinsics (the MXCSR denormal flush, the AVX-512 / AVX2 exp and reciprocal) where the
// compiler has them; everything else is the portable vector-extension path. SUREFLOW_PORTABLE
// forces the portable path on x86 too, so that it is built and tested on x86 machines.
#if (defined(__SSE__) || defined(__x86_64__)) && !defined(SUREFLOW_PORTABLE)
#define SUREFLOW_X86 1
#include <immintrin.h>
#else
#define SUREFLOW_X86 0
#endif

// Lane width: one hardware vector register (64 bytes with AVX-512, 32 with AVX, 16 otherwise:
// SSE, NEON). Why not always 64 bytes: where the register is narrower the compiler splits every
// 64-byte value into 2 (AVX2) or 4 (NEON) registers, and the block code, sized for AVX-512's 32
// registers, then needs more than the 16 of AVX2: the states spill to the stack on every time
// step (docs/benchmarks.md has the measurement). SUREFLOW_VEC_BYTES overrides it.
#ifndef SUREFLOW_VEC_BYTES
#if defined(__AVX512F__)
#define SUREFLOW_VEC_BYTES 64
#elif defined(__AVX__)
#define SUREFLOW_VEC_BYTES 32
#else
#define SUREFLOW_VEC_BYTES 16
#endif
#endif

// The ISA class of the build, reported by sureflow_kernel_isa(): its exp and reciprocal.
//   avx512: AVX-512 F + DQ intrinsics on 64-byte vectors (vreduceps / vscalefps exp, vrcp14ps)
//   avx2: AVX2 + FMA intrinsics on 32-byte vectors (vroundps exp, vrcpps)
//   portable: plain vector arithmetic (any compiler with GCC vector extensions)
#if SUREFLOW_X86 && defined(__AVX512F__) && defined(__AVX512DQ__) && SUREFLOW_VEC_BYTES == 64
#define SUREFLOW_ISA_AVX512 1
#define SUREFLOW_ISA_NAME "avx512"
#elif SUREFLOW_X86 && defined(__AVX2__) && defined(__FMA__) && SUREFLOW_VEC_BYTES == 32
#define SUREFLOW_ISA_AVX2 1
#define SUREFLOW_ISA_NAME "avx2"
#else
#define SUREFLOW_ISA_NAME "portable"
#endif
#ifndef SUREFLOW_ISA_AVX512
#define SUREFLOW_ISA_AVX512 0
#endif
#ifndef SUREFLOW_ISA_AVX2
#define SUREFLOW_ISA_AVX2 0
#endif

namespace sureflow_simd {

// Lane types: V is either a GCC/Clang vector extension type of SUREFLOW_VEC_BYTES (one SIMD
// register) or a plain scalar (channels left over when D / G is not a multiple of the vector
// width). All block code is written once for both.
typedef float vfloat __attribute__((vector_size(SUREFLOW_VEC_BYTES)));
typedef int32_t vint __attribute__((vector_size(SUREFLOW_VEC_BYTES)));
typedef double vdouble __attribute__((vector_size(SUREFLOW_VEC_BYTES)));

template <typename T, typename V>
constexpr int lanes() {
  return sizeof(V) / sizeof(T);
}

// Zero-filled, 64-byte aligned scratch, kept per thread across kernel calls. Why not
// std::vector: its storage is only 16-byte aligned, so every 64-byte vector access straddles two
// cache lines (measured: the scan backward 12 % slower); and scratch freed after every call goes
// back to the OS from the worker threads' malloc arenas, so the next call page-faults it in again
// (~900 faults per scan backward at [64, 512, 15] x 64 with 2 threads). Each calling thread keeps
// one buffer per slot (a kernel uses distinct slots for buffers alive at the same time), grown on
// demand; requests above kMaxCachedScratch bytes are allocated for the call only.
class ScratchArena {
 public:
  static constexpr size_t kSlots = 4;
  static constexpr size_t kMaxCachedScratch = size_t(8) << 20;

  ScratchArena() = default;
  ScratchArena(const ScratchArena&) = delete;
  ScratchArena& operator=(const ScratchArena&) = delete;
  ~ScratchArena() {
    for (void* p : owned_) std::free(p);
  }

  // n zeroed elements of T in `slot` of the calling thread, valid until this arena is destroyed
  template <typename T>
  T* get(size_t slot, size_t n) {
    const size_t bytes = (std::max<size_t>(n, 1) * sizeof(T) + 63) / 64 * 64;
    void* p = nullptr;
    if (bytes <= kMaxCachedScratch && slot < kSlots) {
      Slot& s = slots()[slot];
      if (s.bytes < bytes) {
        std::free(s.p);
        s.p = std::aligned_alloc(64, bytes);
        s.bytes = s.p ? bytes : 0;
      }
      p = s.p;
    } else {
      p = std::aligned_alloc(64, bytes);
      if (p) owned_.push_back(p);
    }
    if (!p) throw std::bad_alloc();
    std::memset(p, 0, bytes);
    return static_cast<T*>(p);
  }

 private:
  struct Slot {
    void* p = nullptr;
    size_t bytes = 0;
    ~Slot() { std::free(p); }
  };
  static Slot* slots() {
    static thread_local Slot s[kSlots];
    return s;
  }
  std::vector<void*> owned_;
};

template <typename V, typename T>
inline V load(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(V));
  return v;
}

template <typename V, typename T>
inline void store(T* p, V v) {
  std::memcpy(p, &v, sizeof(V));
}

template <typename V, typename T>
inline V splat(T x) {
  return V{} + x;  // broadcast for vector types, identity for scalars
}

// exp for float: Cephes expf polynomial with a Cody-Waite range reduction, in plain arithmetic
// (libm's expf is a scalar call). Max relative error 8e-8 over [-87, 88] (measured); inputs below
// -87 give ~1.6e-38 instead of a denormal or 0, negligible next to the state terms it multiplies.
template <typename V, typename VI>
inline V exp_poly(V x, VI (*round_bits)(V&)) {
  x = x < -87.0f ? splat<V>(-87.0f) : x;
  x = x > 88.0f ? splat<V>(88.0f) : x;
  V kf = x * 1.44269504088896341f + 12582912.0f;  // + 1.5 * 2^23 rounds to the nearest integer
  const VI bits = round_bits(kf);                  // (k + 127) << 23, and kf -= magic
  V r = x - kf * 0.693359375f;
  r = r + kf * 2.12194440e-4f;
  V p = splat<V>(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * (r * r) + r + 1.0f;
  V scale;
  std::memcpy(&scale, &bits, sizeof(V));
  return p * scale;
}

inline vint round_bits_v(vfloat& kf) {
  vint k;
  std::memcpy(&k, &kf, sizeof(k));
  kf -= 12582912.0f;
  return (k - (0x4B400000 - 127)) << 23;
}

inline int32_t round_bits_s(float& kf) {
  int32_t k;
  std::memcpy(&k, &kf, sizeof(k));
  kf -= 12582912.0f;
  return (k - (0x4B400000 - 127)) << 23;
}

#if !SUREFLOW_ISA_AVX512 && !SUREFLOW_ISA_AVX2
inline vfloat exp_v(vfloat x) { return exp_poly<vfloat, vint>(x, round_bits_v); }
#endif
inline float exp_v(float x) { return exp_poly<float, int32_t>(x, round_bits_s); }
inline double exp_v(double x) { return std::exp(x); }
inline vdouble exp_v(vdouble x) {
  for (int i = 0; i < int(sizeof(vdouble) / sizeof(double)); ++i) x[i] = std::exp(x[i]);
  return x;
}

// exp of K independent vectors, in place.
template <int K, typename V>
inline void exp_many(V* x) {
  for (int j = 0; j < K; ++j) x[j] = exp_v(x[j]);
}

// exp of K vectors whose arguments come pre-multiplied by ExpArg<V>::scale, so that a caller
// with a constant factor in the argument (exp(dt A): A) folds the scale into it once. Generic
// lanes: scale 1, plain exp_many.
template <typename V>
struct ExpArg {
  static constexpr double scale = 1.0;
};

template <int K, typename V>
inline void exp_scaled_many(V* x) {
  exp_many<K>(x);
}

#if SUREFLOW_ISA_AVX512 || SUREFLOW_ISA_AVX2
// exp(a) = 2^x with x = a log2(e) given: 2^x = 2^floor(x) 2^f, f = x - floor(x) in [0, 1], 2^f by
// a degree-6 minimax polynomial (approximation error 2e-9). The cost is the rounding of
// x = a log2(e): relative |a| 1.2e-7 instead of |a| 6e-8 for exp(a) from a rounded a. For a <= 0
// (exp(dt A), A < 0) that is an absolute error <= 5e-8, since |a| exp(a) <= 1/e.
template <>
struct ExpArg<vfloat> {
  static constexpr double scale = 1.44269504088896341;
};

template <int K>
inline void exp2_poly_stages(const vfloat* f, vfloat* p) {
  // The K polynomial chains run stage by stage, so that K independent operations are ready at
  // every step (a single chain of dependent operations otherwise stalls the out-of-order core).
  for (int j = 0; j < K; ++j) p[j] = f[j] * 2.161300711e-4f + 1.246781565e-3f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 9.675455483e-3f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 5.548527829e-2f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 2.402293062e-1f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 6.931470444e-1f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 1.0f;
}
#endif

#if SUREFLOW_ISA_AVX512
// AVX-512: f in one vreduceps (rounded once: tiny negative x give f = 1), and vscalefps(p, x)
// multiplies by 2^floor(x) itself. 9 operations against 15 for exp_poly (Cody-Waite reduction,
// clamps), and no clamp is needed: vreduceps gives f = 0 for |x| >= 2^23 and for +-inf, so
// vscalefps returns exactly 0 / inf there, and NaN stays NaN.
template <int K>
inline void exp_scaled_many(vfloat* x) {
  vfloat f[K], p[K];
  // imm 0x09: keep 0 fraction bits, round toward -inf, suppress precision exceptions
  for (int j = 0; j < K; ++j) f[j] = (vfloat)_mm512_reduce_ps((__m512)x[j], 0x09);
  exp2_poly_stages<K>(f, p);
  for (int j = 0; j < K; ++j) x[j] = (vfloat)_mm512_scalef_ps((__m512)p[j], (__m512)x[j]);
}
#endif

#if SUREFLOW_ISA_AVX2
// AVX2 has neither vreduceps nor vscalefps: x is clamped to [-127, 128], k = floor(x) by
// vroundps, and 2^k is built in the exponent field, (k + 127) << 23. The clamp makes the ends
// exact: k = -127 gives the bit pattern of +0 (so exp(a) = 0 below a ~ -87.3, where the kernels
// flush denormals anyway) and k = 128 that of +inf. 13 operations against 15 for exp_poly, with
// one rounding of the argument instead of the Cody-Waite split. NaN stays NaN: vmaxps / vminps
// return their second operand when either is NaN, and the clamp bounds are the first.
template <int K>
inline void exp_scaled_many(vfloat* x) {
  vfloat f[K], p[K];
  __m256i k[K];
  for (int j = 0; j < K; ++j) {
    const __m256 c = _mm256_min_ps(_mm256_set1_ps(128.0f),
                                   _mm256_max_ps(_mm256_set1_ps(-127.0f), (__m256)x[j]));
    const __m256 fl = _mm256_round_ps(c, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    f[j] = (vfloat)_mm256_sub_ps(c, fl);
    k[j] = _mm256_cvtps_epi32(fl);
  }
  exp2_poly_stages<K>(f, p);
  for (int j = 0; j < K; ++j) {
    const __m256i bits = _mm256_slli_epi32(_mm256_add_epi32(k[j], _mm256_set1_epi32(127)), 23);
    x[j] = p[j] * (vfloat)_mm256_castsi256_ps(bits);
  }
}
#endif

// 1 / d for d in [1, 2] (the denominators below). Why not a division: vdivps on 16 floats has a
// throughput of ~16 cycles (8 floats: ~5-10 on AVX2 cores), and the softplus / sigmoid / log1p of
// the scan's per-element prologue ran three of them per element (measured: replacing them cut
// the backward's non-scan time by ~10 %).
// AVX-512: vrcp14ps (relative error 2^-14) and one Newton step, error ~1 ulp. AVX2: vrcpps
// (1.5 2^-12) and one Newton step, relative error below 2.5e-7.
inline vfloat recip_12(vfloat d) {
#if SUREFLOW_ISA_AVX512
  const vfloat r = (vfloat)_mm512_rcp14_ps((__m512)d);
  return r + r * (1.0f - d * r);
#elif SUREFLOW_ISA_AVX2
  const vfloat r = (vfloat)_mm256_rcp_ps((__m256)d);
  return r + r * (1.0f - d * r);
#else
  return 1.0f / d;
#endif
}

#if SUREFLOW_ISA_AVX512 || SUREFLOW_ISA_AVX2
// exp of one vector through exp_scaled_many's 2^x
inline vfloat exp_v(vfloat x) {
  x *= float(ExpArg<vfloat>::scale);
  exp_scaled_many<1>(&x);
  return x;
}
#endif

template <typename V>
inline V sigmoid(V x) {
  return 1.0f / (1.0f + exp_v(-x));
}

// sigmoid from e = exp(-|x|), so that the denominator 1 + e stays in [1, 2]
template <>
inline vfloat sigmoid<vfloat>(vfloat x) {
  const vfloat e = exp_v(x < 0.0f ? x : -x);
  const vfloat r = recip_12(1.0f + e);
  return x < 0.0f ? e * r : r;
}

// softplus with torch's semantics (beta 1, threshold 20) and its derivative, lane by lane; the
// float vector overloads below are vectorized.
template <typename T, typename V>
inline V softplus_v(V x) {
  for (int i = 0; i < lanes<T, V>(); ++i) {
    T& v = reinterpret_cast<T*>(&x)[i];
    v = v > T(20) ? v : std::log1p(std::exp(v));
  }
  return x;
}

template <typename T, typename V>
inline V softplus_grad_v(V x) {
  for (int i = 0; i < lanes<T, V>(); ++i) {
    T& v = reinterpret_cast<T*>(&x)[i];
    v = v > T(20) ? T(1) : T(1) / (T(1) + std::exp(-v));
  }
  return x;
}

// log(1 + y) for y in [0, 1]: m = 1 + y = 2^e f with f in [sqrt(1/2), sqrt(2)], log f = 2 atanh(s)
// with s = (f - 1) / (f + 1), |s| <= 0.172, by its series to s^9 (truncation < 1e-9); Kahan's
// correction y / (m - 1) restores the bits of y lost in 1 + y.
inline vfloat log1p_01(vfloat y) {
  const vfloat m = 1.0f + y;
  const vfloat half = m * 0.5f;
  const vfloat f = m > 1.41421356f ? half : m;
  const vfloat e = m > 1.41421356f ? splat<vfloat>(0.693147180559945f) : splat<vfloat>(0.0f);
  const vfloat s = (f - 1.0f) * recip_12(f + 1.0f);
  const vfloat s2 = s * s;
  vfloat p = s2 * (1.0f / 9.0f) + (1.0f / 7.0f);
  p = p * s2 + (1.0f / 5.0f);
  p = p * s2 + (1.0f / 3.0f);
  p = p * s2 + 1.0f;
  const vfloat logm = e + 2.0f * s * p;
  const vfloat den = m - 1.0f;  // in [0, 1]: a true division (taken for den != 0 only)
  return den == 0.0f ? y : logm * (y / den);
}

template <>
inline vfloat softplus_v<float, vfloat>(vfloat x) {
  // max(x, 0) + log1p(exp(-|x|)): the same function, with the log1p argument in [0, 1]
  const vfloat ax = x < 0.0f ? -x : x;
  const vfloat pos = x < 0.0f ? splat<vfloat>(0.0f) : x;
  const vfloat sp = pos + log1p_01(exp_v(-ax));
  return x > 20.0f ? x : sp;
}

// softplus(x), and its derivative into *grad (as softplus_v / softplus_grad_v)
template <typename T, typename V>
inline V softplus_with_grad(V x, V* grad) {
  *grad = softplus_grad_v<T, V>(x);
  return softplus_v<T, V>(x);
}

// float vectors: one exp(-|x|) serves both (sigmoid(x) = 1 / (1 + e) or e / (1 + e))
template <>
inline vfloat softplus_with_grad<float, vfloat>(vfloat x, vfloat* grad) {
  const vfloat neg = x < 0.0f ? x : -x;
  const vfloat e = exp_v(neg);
  const vfloat r = recip_12(1.0f + e);
  *grad = x > 20.0f ? splat<vfloat>(1.0f) : (x < 0.0f ? e * r : r);
  const vfloat pos = x < 0.0f ? splat<vfloat>(0.0f) : x;
  return x > 20.0f ? x : pos + log1p_01(e);
}

template <typename T>
struct VecOf;
template <>
struct VecOf<float> {
  using type = vfloat;
};
template <>
struct VecOf<double> {
  using type = vdouble;
};

// Runs fn(thread_index, begin, end) over [0, n) split into contiguous ranges, one per thread.
// OpenMP, so that inside a PyTorch process the kernels run on torch's own (already warm) OpenMP
// threads: the library's libgomp.so.1 resolves to the one torch loaded. Starting std::threads
// instead cost both the start-up and contention with torch's spinning workers (measured: 1.26x
// instead of 1.9x from 1 to 2 threads at [64, 512, 15] x 64).
//
// Each range runs with denormals flushed to zero (MXCSR FTZ | DAZ, restored afterwards): states
// decaying through exp(dt A) ~ 1e-40 otherwise turn every multiply into a microcode assist
// (measured, one thread: the scan forward at [64, 512, 15] x 64 with N(0, 1) deltas took 78 ms
// without, 5.3 ms with the flush). Values below 1.2e-38 become 0, far below the kernels' tolerance.
// On AArch64 the same through FPCR.FZ (bit 24), which flushes both inputs and results.
class FlushDenormals {
 public:
#if SUREFLOW_X86
  FlushDenormals() : saved_(_mm_getcsr()) { _mm_setcsr(saved_ | 0x8040); }
  ~FlushDenormals() { _mm_setcsr(saved_); }

 private:
  unsigned int saved_;
#elif defined(__aarch64__)
  FlushDenormals() {
    asm volatile("mrs %0, fpcr" : "=r"(saved_));
    asm volatile("msr fpcr, %0" : : "r"(saved_ | (uint64_t(1) << 24)));
  }
  ~FlushDenormals() { asm volatile("msr fpcr, %0" : : "r"(saved_)); }

 private:
  uint64_t saved_;
#endif
};

template <typename F>
void parallel_ranges(int64_t n, int64_t nthreads, F fn) {
  if (nthreads <= 1) {
    FlushDenormals ftz;
    fn(0, 0, n);
    return;
  }
#ifdef _OPENMP
#pragma omp parallel num_threads(static_cast<int>(nthreads))
  {
    FlushDenormals ftz;
    const int64_t t = omp_get_thread_num(), nt = omp_get_num_threads();
    fn(t, n * t / nt, n * (t + 1) / nt);
  }
#else
  // built without OpenMP (a compiler without it): the same ranges, one after the other
  FlushDenormals ftz;
  for (int64_t t = 0; t < nthreads; ++t) fn(t, n * t / nthreads, n * (t + 1) / nthreads);
#endif
}

}  // namespace sureflow_simd

// Defines `extern "C" int64_t name(const Args*, int64_t is_double)`, which runs fn<double> or
// fn<float> (the dtype flag comes from the Python side).
#define SUREFLOW_DTYPE_ENTRY(name, fn, Args)              \
  extern "C" int64_t name(const Args* args, int64_t is_double) { \
    if (is_double) {                                      \
      fn<double>(*args);                                  \
    } else {                                              \
      fn<float>(*args);                                   \
    }                                                     \
    return 0;                                             \
  }
