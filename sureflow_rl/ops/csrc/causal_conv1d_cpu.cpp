// Fused depthwise causal conv1d (+ optional SiLU) for the CPU: forward and backward, float32 and
// float64. The CPU counterpart of the CUDA-only `causal_conv1d` package used by Mamba:
//   pre[b, d, t] = bias[d] + sum_k w[d, k] * x[b, d, t - (K - 1) + k]   (x = 0 before t = 0)
//   out = silu(pre) if silu else pre
//
// Why hand-written: PyTorch runs this as a grouped nn.Conv1d (oneDNN), whose backward alone cost
// ~7 ms per Mamba layer at [64, 512, 15] here, plus separate SiLU kernels; the work itself is
// 4 multiply-adds per element.
//
// Layouts: x and dout are [B, D, L] with a channel stride of 1 (any batch / time strides: the
// in_proj output transposed is such a view); out and dx are written as [B, L, D] contiguous
// memory; w / dw are [D, K] contiguous, bias / dbias [D]. Inner loops run over channels.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "cpu_simd.h"

namespace {

using namespace sureflow_simd;

struct ConvArgs {
  int64_t batch, dim, seqlen, width, silu, nthreads;
  const void* x;
  int64_t sxb, sxl;  // x strides (batch, time); channel stride is 1
  const void* w;     // [D, K]
  const void* bias;  // [D] or null
  void* out;         // [B, L, D]
  const void* dout;
  int64_t sdb, sdl;    // dout strides (batch, time); channel stride is 1
  const void* dout2;   // or null: a second output gradient, summed with dout while read
  int64_t sd2b, sd2l;  // its strides
  void* dx;          // [B, L, D]
  void* dw;          // [D, K]
  void* dbias;       // [D] or null
};

// o[d] = silu(p[d]) (in place when o == p)
template <typename T>
inline void silu_row(const T* p, T* o, int64_t D) {
  using V = typename VecOf<T>::type;
  constexpr int W = lanes<T, V>();
  int64_t d = 0;
  for (; d + W <= D; d += W) {
    const V v = load<V>(p + d);
    store(o + d, v * sigmoid(v));
  }
  for (; d < D; ++d) o[d] = p[d] * sigmoid(p[d]);
}

// g[d] = (dout[d] + dout2[d]) * silu'(p[d]) (dout2 optional), silu'(p) = s (1 + p (1 - s)) with
// s = sigmoid(p); without silu (p null) g = dout + dout2. In place: g == p.
template <typename T>
inline void grad_row(const T* p, const T* dout, const T* dout2, T* g, int64_t D) {
  using V = typename VecOf<T>::type;
  constexpr int W = lanes<T, V>();
  int64_t d = 0;
  for (; d + W <= D; d += W) {
    V go = load<V>(dout + d);
    if (dout2) go += load<V>(dout2 + d);
    if (p) {
      const V v = load<V>(p + d), s = sigmoid(v);
      go = go * s * (1.0f + v * (1.0f - s));
    }
    store(g + d, go);
  }
  for (; d < D; ++d) {
    T go = dout2 ? dout[d] + dout2[d] : dout[d];
    if (p) {
      const T s = sigmoid(p[d]);
      go = go * s * (T(1) + p[d] * (T(1) - s));
    }
    g[d] = go;
  }
}

// w [D, K] -> [K, D]: channel-contiguous taps
template <typename T>
T* taps(ScratchArena& arena, const T* w, int64_t D, int64_t K) {
  T* wT = arena.get<T>(0, K * D);
  for (int64_t d = 0; d < D; ++d)
    for (int64_t k = 0; k < K; ++k) wT[k * D + d] = w[d * K + k];
  return wT;
}

// pre-activation of one (b, t) row into pre[0 .. D)
template <typename T>
inline void conv_row(const T* x_b, int64_t sxl, int64_t t, int64_t D, int64_t K, const T* wT,
                     const T* bias, T* pre) {
  if (bias) {
    std::memcpy(pre, bias, D * sizeof(T));
  } else {
    std::fill(pre, pre + D, T(0));
  }
  for (int64_t k = 0; k < K; ++k) {
    const int64_t ts = t - (K - 1) + k;
    if (ts < 0) continue;
    const T* xr = x_b + ts * sxl;
    const T* wk = wT + k * D;
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) pre[d] += wk[d] * xr[d];
  }
}

template <typename T>
void conv_fwd(const ConvArgs& a) {
  const int64_t B = a.batch, D = a.dim, L = a.seqlen, K = a.width;
  const T* x = static_cast<const T*>(a.x);
  const T* w = static_cast<const T*>(a.w);
  const T* bias = static_cast<const T*>(a.bias);
  T* out = static_cast<T*>(a.out);
  ScratchArena arena;  // of the calling thread: slot 0 (taps)
  const T* wT = taps(arena, w, D, K);
  const int64_t rows = B * L;
  const int64_t nthreads = std::max<int64_t>(1, std::min(a.nthreads, rows));
  parallel_ranges(rows, nthreads, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / L, t = r % L;
      T* o = out + r * D;
      conv_row(x + b * a.sxb, a.sxl, t, D, K, wT, bias, o);
      if (a.silu) silu_row(o, o, D);
    }
  });
}

template <typename T>
void conv_bwd(const ConvArgs& a) {
  const int64_t B = a.batch, D = a.dim, L = a.seqlen, K = a.width;
  const T* x = static_cast<const T*>(a.x);
  const T* w = static_cast<const T*>(a.w);
  const T* bias = static_cast<const T*>(a.bias);
  const T* dout = static_cast<const T*>(a.dout);
  const T* dout2 = static_cast<const T*>(a.dout2);
  T* dx = static_cast<T*>(a.dx);
  ScratchArena arena;  // of the calling thread: slots 0 (taps) and 1 (accumulators)
  const T* wT = taps(arena, w, D, K);
  const int64_t nthreads = std::max<int64_t>(1, std::min(a.nthreads, B));
  // per-thread accumulators [dwT (K * D) | dbias (D)]
  const int64_t acc_size = (K + 1) * D;
  T* acc = arena.get<T>(1, nthreads * acc_size);
  parallel_ranges(B, nthreads, [&](int64_t tid, int64_t begin, int64_t end) {
    T* dwT = acc + tid * acc_size;
    T* db = dwT + K * D;
    ScratchArena thread_arena;
    T* g = thread_arena.get<T>(2, L * D);  // dLoss/dpre of one batch row, [L, D]
    for (int64_t b = begin; b < end; ++b) {
      const T* x_b = x + b * a.sxb;
      for (int64_t t = 0; t < L; ++t) {
        T* gt = g + t * D;
        const T* dot = dout + b * a.sdb + t * a.sdl;
        const T* dot2 = dout2 ? dout2 + b * a.sd2b + t * a.sd2l : nullptr;
        if (a.silu) {
          conv_row(x_b, a.sxl, t, D, K, wT, bias, gt);  // recompute pre
          grad_row(gt, dot, dot2, gt, D);
        } else {
          grad_row<T>(nullptr, dot, dot2, gt, D);
        }
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) db[d] += gt[d];
        for (int64_t k = 0; k < K; ++k) {
          const int64_t ts = t - (K - 1) + k;
          if (ts < 0) continue;
          const T* xr = x_b + ts * a.sxl;
          T* dwk = dwT + k * D;
#pragma omp simd
          for (int64_t d = 0; d < D; ++d) dwk[d] += gt[d] * xr[d];
        }
      }
      // dx[ts] = sum_k w[k] * g[ts + (K - 1) - k]
      for (int64_t ts = 0; ts < L; ++ts) {
        T* dxr = dx + (b * L + ts) * D;
        std::fill(dxr, dxr + D, T(0));
        for (int64_t k = 0; k < K; ++k) {
          const int64_t t = ts + (K - 1) - k;
          if (t >= L) continue;
          const T* gt = g + t * D;
          const T* wk = wT + k * D;
#pragma omp simd
          for (int64_t d = 0; d < D; ++d) dxr[d] += wk[d] * gt[d];
        }
      }
    }
  });
  T* dw = static_cast<T*>(a.dw);
  T* dbias = static_cast<T*>(a.dbias);
  for (int64_t d = 0; d < D; ++d) {
    for (int64_t k = 0; k < K; ++k) {
      T s = T(0);
      for (int64_t t = 0; t < nthreads; ++t) s += acc[t * acc_size + k * D + d];
      dw[d * K + k] = s;
    }
    if (dbias) {
      T s = T(0);
      for (int64_t t = 0; t < nthreads; ++t) s += acc[t * acc_size + K * D + d];
      dbias[d] = s;
    }
  }
}

}  // namespace

SUREFLOW_DTYPE_ENTRY(sureflow_conv_fwd, conv_fwd, ConvArgs)
SUREFLOW_DTYPE_ENTRY(sureflow_conv_bwd, conv_bwd, ConvArgs)
