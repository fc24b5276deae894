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
// x86 intrinsics (the MXCSR denormal flush, the AVX-512 exp and reciprocal) where the compiler
// has them; everything else is the portable vector-extension path. SUREFLOW_PORTABLE forces the
// portable path on x86 too, so that it is built and tested on x86 machines.
#if (defined(__SSE__) || defined(__x86_64__)) && !defined(SUREFLOW_PORTABLE)
#define SUREFLOW_X86 1
#include <immintrin.h>
#else
#define SUREFLOW_X86 0
#endif

namespace sureflow_simd {

// Lane types: V is either a GCC/Clang vector extension type (one 64-byte SIMD register on
// AVX-512; the compiler splits it on narrower ISAs) or a plain scalar (channels left over when
// D / G is not a multiple of the vector width). All block code is written once for both.
#ifndef SUREFLOW_VEC_BYTES
#define SUREFLOW_VEC_BYTES 64
#endif
typedef float v16f __attribute__((vector_size(SUREFLOW_VEC_BYTES)));
typedef int32_t v16i __attribute__((vector_size(SUREFLOW_VEC_BYTES)));
typedef double v8d __attribute__((vector_size(SUREFLOW_VEC_BYTES)));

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

inline v16i round_bits_v(v16f& kf) {
  v16i k;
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

// the AVX-512 2^x exp below needs AVX512DQ (vreduceps); other builds use exp_poly
#if SUREFLOW_X86 && defined(__AVX512F__) && defined(__AVX512DQ__) && SUREFLOW_VEC_BYTES == 64
#define SUREFLOW_EXP2_AVX512 1
#else
#define SUREFLOW_EXP2_AVX512 0
#endif
#if !SUREFLOW_EXP2_AVX512
inline v16f exp_v(v16f x) { return exp_poly<v16f, v16i>(x, round_bits_v); }
#endif
inline float exp_v(float x) { return exp_poly<float, int32_t>(x, round_bits_s); }
inline double exp_v(double x) { return std::exp(x); }
inline v8d exp_v(v8d x) {
  for (int i = 0; i < int(sizeof(v8d) / sizeof(double)); ++i) x[i] = std::exp(x[i]);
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

#if SUREFLOW_EXP2_AVX512
// AVX-512 float: exp(a) = 2^x with x = a log2(e) given. f = x - floor(x) in [0, 1] in one
// vreduceps (rounded once: tiny negative x give f = 1), 2^f by a degree-6 minimax polynomial
// (approximation error 2e-9), and vscalefps(p, x) multiplies by 2^floor(x) itself. 9 operations
// against 15 for exp_poly (Cody-Waite reduction, clamps), and no clamp is needed: vreduceps gives
// f = 0 for
// |x| >= 2^23 and for +-inf, so vscalefps returns exactly 0 / inf there, and NaN stays NaN. The
// cost is the rounding of x = a log2(e): relative |a| 1.2e-7 instead of |a| 6e-8 for exp(a) from
// a rounded a. For a <= 0 (exp(dt A), A < 0) that is an absolute error <= 5e-8, since
// |a| exp(a) <= 1/e.
template <>
struct ExpArg<v16f> {
  static constexpr double scale = 1.44269504088896341;
};

// The K polynomial chains run stage by stage, so that K independent operations are ready at
// every step (a single chain of ~9 dependent operations otherwise stalls the out-of-order core).
template <int K>
inline void exp_scaled_many(v16f* x) {
  v16f f[K], p[K];
  // imm 0x09: keep 0 fraction bits, round toward -inf, suppress precision exceptions
  for (int j = 0; j < K; ++j) f[j] = (v16f)_mm512_reduce_ps((__m512)x[j], 0x09);
  for (int j = 0; j < K; ++j) p[j] = f[j] * 2.161300711e-4f + 1.246781565e-3f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 9.675455483e-3f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 5.548527829e-2f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 2.402293062e-1f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 6.931470444e-1f;
  for (int j = 0; j < K; ++j) p[j] = p[j] * f[j] + 1.0f;
  for (int j = 0; j < K; ++j) x[j] = (v16f)_mm512_scalef_ps((__m512)p[j], (__m512)x[j]);
}
#endif

// 1 / d for d in [1, 2] (the denominators below). Why not a division: vdivps on 16 floats has a
// throughput of ~16 cycles, and the softplus / sigmoid / log1p of the scan's per-element
// prologue ran three of them per element (measured: replacing them cut the backward's
// non-scan time by ~10 %).
// AVX-512: vrcp14ps (relative error 2^-14) and one Newton step, error ~1 ulp.
inline v16f recip_12(v16f d) {
#if SUREFLOW_X86 && defined(__AVX512F__) && SUREFLOW_VEC_BYTES == 64
  const v16f r = (v16f)_mm512_rcp14_ps((__m512)d);
  return r + r * (1.0f - d * r);
#else
  return 1.0f / d;
#endif
}

#if SUREFLOW_EXP2_AVX512
// AVX-512 exp of one vector through exp_scaled_many's 2^x
inline v16f exp_v(v16f x) {
  x *= float(ExpArg<v16f>::scale);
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
inline v16f sigmoid<v16f>(v16f x) {
  const v16f e = exp_v(x < 0.0f ? x : -x);
  const v16f r = recip_12(1.0f + e);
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
inline v16f log1p_01(v16f y) {
  const v16f m = 1.0f + y;
  const v16f half = m * 0.5f;
  const v16f f = m > 1.41421356f ? half : m;
  const v16f e = m > 1.41421356f ? splat<v16f>(0.693147180559945f) : splat<v16f>(0.0f);
  const v16f s = (f - 1.0f) * recip_12(f + 1.0f);
  const v16f s2 = s * s;
  v16f p = s2 * (1.0f / 9.0f) + (1.0f / 7.0f);
  p = p * s2 + (1.0f / 5.0f);
  p = p * s2 + (1.0f / 3.0f);
  p = p * s2 + 1.0f;
  const v16f logm = e + 2.0f * s * p;
  const v16f den = m - 1.0f;  // in [0, 1]: a true division (taken for den != 0 only)
  return den == 0.0f ? y : logm * (y / den);
}

template <>
inline v16f softplus_v<float, v16f>(v16f x) {
  // max(x, 0) + log1p(exp(-|x|)): the same function, with the log1p argument in [0, 1]
  const v16f ax = x < 0.0f ? -x : x;
  const v16f pos = x < 0.0f ? splat<v16f>(0.0f) : x;
  const v16f sp = pos + log1p_01(exp_v(-ax));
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
inline v16f softplus_with_grad<float, v16f>(v16f x, v16f* grad) {
  const v16f neg = x < 0.0f ? x : -x;
  const v16f e = exp_v(neg);
  const v16f r = recip_12(1.0f + e);
  *grad = x > 20.0f ? splat<v16f>(1.0f) : (x < 0.0f ? e * r : r);
  const v16f pos = x < 0.0f ? splat<v16f>(0.0f) : x;
  return x > 20.0f ? x : pos + log1p_01(e);
}

template <typename T>
struct VecOf;
template <>
struct VecOf<float> {
  using type = v16f;
};
template <>
struct VecOf<double> {
  using type = v8d;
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
