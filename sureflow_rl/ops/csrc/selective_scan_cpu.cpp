// Fused Mamba-1 selective scan (S6) for the CPU: forward and backward, float32 and float64.
//
// Why hand-written: no maintained library ships a CPU selective scan with a backward
// (mamba_ssm / causal_conv1d are CUDA-only), and the eager PyTorch formulations are either
// memory-bound ([B, L, D, N] tensors) or Python-overhead-bound (ops per time step).
//
// The kernel computes, per batch b and channel d (mamba_ssm's selective_scan_ref semantics):
//   dt_t = softplus(delta_t + delta_bias_d)             (softplus optional, torch's threshold 20)
//   h_t = exp(dt_t A_d) * h_{t-1} + dt_t u_t B_t        (h_{-1} = 0; h_t, A_d, B_t, C_t: [N])
//   y_t = <h_t, C_t> + D_d u_t ;  out_t = y_t * silu(z_t)   (z optional)
//
// Layouts. u, delta, z, out, dout, du, ddelta, dz are [B, D, L] with arbitrary element strides (so
// transposed views need no copy); A_t and dA_t are A / dA transposed to [N, D]; Bm, Cm, dB, dC
// are [B, G, L, N] contiguous (channel d reads group d / (D / G)); last_state, dlast [B, D, N].
//
// Vectorization: W consecutive channels of one (batch, group) form a block (W = the float /
// double lanes of one vector register, SUREFLOW_VEC_BYTES in cpu_simd.h: 16 / 8 with AVX-512,
// 8 / 4 with AVX2; a GCC/Clang vector extension type, so the same code compiles for any ISA; the
// exp and reciprocal have AVX-512 and AVX2 intrinsic versions). Channels left over when D / G is
// not a multiple of W run the same code with one lane.
//
// Forward: items are blocks; groups of kNB state entries n outer, time inner: the kNB states
// stay in registers, y_t accumulates in an [L][W] buffer. Nothing of size [B, L, D, N] is stored.
//
// Backward: items are (batch, group) pairs, which own their slice of dB / dC. Per state group and
// block, the forward states and exp(dt A) are recomputed into an L1 buffer and the adjoint
// recurrence runs right after in reverse time (see bwd_states). Sums over the batch (dA, dD) go to
// per-thread accumulators added up at the end: no atomics, and each thread always gets the same
// item range, so results do not depend on scheduling.
//
// Threads: OpenMP (parallel_ranges in cpu_simd.h), which inside a PyTorch process is torch's pool.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "cpu_simd.h"

namespace {

using namespace sureflow_simd;

struct Strides {
  int64_t b, d, l;
};

struct ScanArgs {
  int64_t batch, dim, seqlen, dstate, groups, nthreads, softplus;
  const void* u;
  Strides su;
  const void* delta;
  Strides sdt;
  const void* delta_bias;  // [D] or null
  const void* z;  // or null
  Strides sz;
  const void* A_t;  // [N, D]
  const void* Bm;   // [B, G, L, N]
  const void* Cm;
  const void* Dv;  // [D] or null
  void* out;
  Strides so;
  void* last_state;  // [B, D, N] or null
  void* y_pre;       // [B, D, L] or null: y before the z gate (forward output, backward input)
  Strides syp;
  const void* dout;
  Strides sdo;
  const void* dlast;  // [B, D, N] or null
  void* du;
  Strides sdu;
  void* ddelta;
  Strides sddt;
  void* dz;  // or null
  Strides sdz;
  void* dA_t;  // [N, D]
  void* dB;    // [B, G, L, N]
  void* dC;
  void* dD;           // [D] or null
  void* ddelta_bias;  // [D] or null
  // Low-rank delta (Mamba's dt_proj inside the kernel): with dt_low non-null, delta[b, d, t] =
  // sum_r dt_wt[r, d] dt_low[b, t, r] is computed per block, `delta` / `ddelta` are unused, and
  // the backward writes d_dt_low and d_dt_wt instead (groups must be 1 there: each (batch, group)
  // item then owns its row of d_dt_low).
  const void* dt_low;  // [B, L, R], element stride 1
  int64_t sdlb, sdll;  // its batch / time strides
  int64_t dt_rank;     // R
  const void* dt_wt;   // [R, D]: dt_proj.weight transposed
  void* d_dt_low;      // [B, L, R] contiguous
  void* d_dt_wt;       // [R, D]
};

// dt = softplus(delta + bias) (or delta + bias) in place on an [L][stride] buffer of W lanes;
// sg (optional) receives d dt / d delta.
template <typename T, typename V>
inline void make_dt(const ScanArgs& a, int64_t d0, int64_t L, int64_t stride, T* dt, T* sg) {
  const V bias = a.delta_bias ? load<V>(static_cast<const T*>(a.delta_bias) + d0)
                              : splat<V>(T(0));
  for (int64_t t = 0; t < L; ++t) {
    const V x = load<V>(dt + t * stride) + bias;
    if (!a.softplus) {
      store(dt + t * stride, x);
      if (sg) store(sg + t * stride, splat<V>(T(1)));
    } else if (sg) {
      V grad;
      store(dt + t * stride, softplus_with_grad<T, V>(x, &grad));
      store(sg + t * stride, grad);
    } else {
      store(dt + t * stride, softplus_v<T, V>(x));
    }
  }
}

// delta of one block from the low-rank input (see ScanArgs): dst[t * stride + w] =
// sum_r dt_wt[r, d0 + w] dt_low[b, t, r]; wbuf (R * W) receives the block's columns of dt_wt
// (copied contiguously, as copy_A_block, for the same L1-set reason).
template <typename T, typename V>
inline void lowrank_delta(const ScanArgs& a, int64_t b, int64_t d0, int64_t L, int64_t stride,
                          T* dst, T* wbuf) {
  constexpr int W = lanes<T, V>();
  const int64_t R = a.dt_rank, D = a.dim;
  const T* wt = static_cast<const T*>(a.dt_wt);
  for (int64_t r = 0; r < R; ++r) std::memcpy(wbuf + r * W, wt + r * D + d0, W * sizeof(T));
  const T* x = static_cast<const T*>(a.dt_low) + b * a.sdlb;
  for (int64_t t = 0; t < L; ++t) {
    const T* xt = x + t * a.sdll;
    V acc = splat<V>(T(0));
    for (int64_t r = 0; r < R; ++r) acc += load<V>(wbuf + r * W) * xt[r];
    store(dst + t * stride, acc);
  }
}

// Work items: (batch, group, block of up to `width` channels), batch-major.
struct Items {
  int64_t G, H, width, nblk;
  Items(int64_t groups, int64_t dim, int64_t w)
      : G(groups), H(dim / groups), width(w), nblk((dim / groups + w - 1) / w) {}
  int64_t count(int64_t batch) const { return batch * G * nblk; }
  void decode(int64_t i, int64_t& b, int64_t& g, int64_t& d0, int64_t& n_ch) const {
    b = i / (G * nblk);
    g = (i / nblk) % G;
    const int64_t blk = i % nblk;
    d0 = g * H + blk * width;
    n_ch = std::min<int64_t>(width, H - blk * width);
  }
};

// Gathers x[b, d0 + w, t] (w < W) into dst[t * W + w].
template <typename T, int W>
inline void gather(const T* x, Strides s, int64_t b, int64_t d0, int64_t L, T* dst) {
  const T* base = x + b * s.b + d0 * s.d;
  if (s.d == 1) {  // channel-contiguous ([B, L, D] memory, as inside the Mamba mixer)
    for (int64_t t = 0; t < L; ++t) std::memcpy(dst + t * W, base + t * s.l, W * sizeof(T));
    return;
  }
  for (int w = 0; w < W; ++w)
    for (int64_t t = 0; t < L; ++t) dst[t * W + w] = base[w * s.d + t * s.l];
}

template <typename T, int W>
inline void scatter(const T* src, T* x, Strides s, int64_t b, int64_t d0, int64_t L) {
  T* base = x + b * s.b + d0 * s.d;
  if (s.d == 1) {
    for (int64_t t = 0; t < L; ++t) std::memcpy(base + t * s.l, src + t * W, W * sizeof(T));
    return;
  }
  for (int w = 0; w < W; ++w)
    for (int64_t t = 0; t < L; ++t) base[w * s.d + t * s.l] = src[t * W + w];
}

constexpr int kMaxLanes = lanes<float, vfloat>();  // float lanes of one vector
// State entries n processed together: they share the per-t loads and stores, and their exp
// chains run side by side. SUREFLOW_STATE_BLOCK overrides it (the benchmarks compare them).
#ifndef SUREFLOW_STATE_BLOCK
#define SUREFLOW_STATE_BLOCK 4
#endif
constexpr int kNB = SUREFLOW_STATE_BLOCK;

// Copies the block's columns of A_t [N, D] into a contiguous [N][W] buffer. Why: rows of A_t are
// D * 4 bytes apart (2 KB at D = 512), which maps all N rows onto two L1 sets; reading them in
// place made every state update an L2 access.
template <typename T, int W>
inline const T* copy_A_block(const T* A_t, int64_t D, int64_t N, int64_t d0, T* dst) {
  for (int64_t n = 0; n < N; ++n) std::memcpy(dst + n * W, A_t + n * D + d0, W * sizeof(T));
  return dst;
}

// Per-thread scratch of the forward, sized for kMaxLanes lanes (the backward has its own buffers).
template <typename T>
struct Scratch {
  T *Ab, *u, *dt, *z, *y, *dtu, *wdt;
  Scratch(ScratchArena& arena, int64_t L, int64_t N, int64_t R) {
    constexpr int S = kMaxLanes;
    Ab = arena.get<T>(1, (N + 5 * L + R) * S);
    u = Ab + N * S;
    dt = u + L * S;
    z = dt + L * S;
    y = z + L * S;
    dtu = y + L * S;
    wdt = dtu + L * S;
  }
};

// Forward of one block of W = lanes<T, V>() channels d0 .. d0 + W - 1 of batch b, group g.
// Loop order: groups of NB state entries n (outer), time (inner). The NB states and A entries
// stay in registers; y_t (in an [L][W] buffer) is loaded and stored once per group and step.
template <typename T, typename V, int NB>
inline void fwd_states(int64_t n0, int64_t L, int64_t N, const T* Ab, const T* B_, const T* C_,
                       const T* dt, const T* dtu, T* y, T* last) {
  constexpr int W = lanes<T, V>();
  V Ak[NB], hk[NB];
  for (int k = 0; k < NB; ++k) {
    Ak[k] = load<V>(Ab + (n0 + k) * W) * T(ExpArg<V>::scale);  // exp_scaled_many's argument
    hk[k] = splat<V>(T(0));
  }
  for (int64_t t = 0; t < L; ++t) {
    const V dtv = load<V>(dt + t * W), dtut = load<V>(dtu + t * W);
    const T* Bt = B_ + t * N + n0;
    const T* Ct = C_ + t * N + n0;
    V acc = load<V>(y + t * W);
    V e[NB];
    for (int k = 0; k < NB; ++k) e[k] = dtv * Ak[k];
    exp_scaled_many<NB>(e);
    for (int k = 0; k < NB; ++k) {
      hk[k] = e[k] * hk[k] + dtut * Bt[k];
      acc += hk[k] * Ct[k];
    }
    store(y + t * W, acc);
  }
  if (last) {
    for (int k = 0; k < NB; ++k)
      for (int w = 0; w < W; ++w) last[w * N + n0 + k] = reinterpret_cast<const T*>(&hk[k])[w];
  }
}

template <typename T, typename V>
void fwd_block(const ScanArgs& a, int64_t b, int64_t g, int64_t d0, Scratch<T>& s) {
  constexpr int W = lanes<T, V>();
  const int64_t D = a.dim, L = a.seqlen, N = a.dstate, G = a.groups;
  const T* Ab = copy_A_block<T, W>(static_cast<const T*>(a.A_t), D, N, d0, s.Ab);
  const T* B_ = static_cast<const T*>(a.Bm) + (b * G + g) * L * N;
  const T* C_ = static_cast<const T*>(a.Cm) + (b * G + g) * L * N;
  const V Dd = a.Dv ? load<V>(static_cast<const T*>(a.Dv) + d0) : splat<V>(T(0));
  T* u = s.u;
  T* dt = s.dt;
  T* dtu = s.dtu;
  T* y = s.y;
  gather<T, W>(static_cast<const T*>(a.u), a.su, b, d0, L, u);
  if (a.dt_low) {
    lowrank_delta<T, V>(a, b, d0, L, W, dt, s.wdt);
  } else {
    gather<T, W>(static_cast<const T*>(a.delta), a.sdt, b, d0, L, dt);
  }
  make_dt<T, V>(a, d0, L, W, dt, nullptr);
  for (int64_t t = 0; t < L; ++t) {
    const V ut = load<V>(u + t * W);
    store(dtu + t * W, load<V>(dt + t * W) * ut);
    store(y + t * W, Dd * ut);
  }
  T* last = a.last_state ? static_cast<T*>(a.last_state) + (b * D + d0) * N : nullptr;
  int64_t n0 = 0;
  for (; n0 + kNB <= N; n0 += kNB) fwd_states<T, V, kNB>(n0, L, N, Ab, B_, C_, dt, dtu, y, last);
  for (; n0 < N; ++n0) fwd_states<T, V, 1>(n0, L, N, Ab, B_, C_, dt, dtu, y, last);
  if (a.y_pre) scatter<T, W>(y, static_cast<T*>(a.y_pre), a.syp, b, d0, L);
  if (a.z) {
    T* z = s.z;
    gather<T, W>(static_cast<const T*>(a.z), a.sz, b, d0, L, z);
    for (int64_t t = 0; t < L; ++t) {
      const V zt = load<V>(z + t * W);
      store(y + t * W, load<V>(y + t * W) * zt * sigmoid(zt));
    }
  }
  scatter<T, W>(y, static_cast<T*>(a.out), a.so, b, d0, L);
}

// Backward. Work items are (batch, group) pairs, which own their slice of dB / dC. Within one,
// the loop order is: state groups of NB entries n (outer), channel blocks (middle), time
// (inner). Per (group, block) the forward states h_t[n] and exp(dt_t A_n) are recomputed into
// [NB][L][W] buffers (L1) and the adjoint recurrence g = dLoss/dh_t runs right after in reverse
// time, with g and dA_n in registers. The per-t sums over n (d(dt u), and d(dt) through A) live
// in per-block [L][W] buffers, loaded and stored once per group of NB; the sums over channels
// (dB, dC) accumulate lane-wise in an [NB][L][kMaxLanes] buffer that stays in L1 across the
// blocks and is reduced over lanes once per state group.

// Sum of n values by a pairwise tree: log2(n) levels of independent adds instead of a running
// sum's n-add dependency chain (used for the dB / dC lane-partial rows, 2 NB L of them per state
// group and (batch, group) item, and for the lanes of one vector).
template <typename T, int n>
inline T pairwise_sum(const T* p) {
  static_assert((n & (n - 1)) == 0, "pairwise_sum needs a power of two");
  T a[n];
  std::memcpy(a, p, sizeof(a));
  for (int h = n / 2; h >= 1; h /= 2)
    for (int i = 0; i < h; ++i) a[i] += a[i + h];
  return a[0];
}

template <typename T>
inline T sum_lanes(const T* p) {
  return pairwise_sum<T, kMaxLanes>(p);
}

template <typename T, typename V>
inline T sum_vec(V v) {
  return pairwise_sum<T, lanes<T, V>()>(reinterpret_cast<const T*>(&v));
}

// Per-(batch, group) inputs of one channel block, kMaxLanes lanes per time step.
template <typename T>
struct BlockData {
  int64_t d0, width;
  T *u, *dt, *dy, *dtu, *ddtu, *ddta, *sg;
};

template <typename T, typename V, int NB>
inline void bwd_states(int64_t n0, int64_t L, int64_t N, int64_t D, const BlockData<T>& blk,
                       const T* A_t, const T* B_, const T* C_, const T* dlast, T* hs, T* es,
                       T* dBp, T* dCp, T* accA) {
  constexpr int W = lanes<T, V>();
  constexpr int S = kMaxLanes;  // per-t stride of the block buffers
  const int64_t d0 = blk.d0;
  // The block's rows as locals: store() writes through memcpy, which may alias anything, so
  // fields read through blk would be reloaded from memory after every store of the loops below.
  const T* const dt_row = blk.dt;
  const T* const dtu_row = blk.dtu;
  const T* const dy_row = blk.dy;
  T* const ddtu_row = blk.ddtu;
  T* const ddta_row = blk.ddta;
  V Ak[NB], Ae[NB], hk[NB];
  for (int k = 0; k < NB; ++k) {
    Ak[k] = load<V>(A_t + (n0 + k) * D + d0);
    Ae[k] = Ak[k] * T(ExpArg<V>::scale);  // exp_scaled_many's argument
    hk[k] = splat<V>(T(0));
  }
  for (int64_t t = 0; t < L; ++t) {
    const V dtv = load<V>(dt_row + t * S), dtut = load<V>(dtu_row + t * S);
    const T* Bt = B_ + t * N + n0;
    V e[NB];
    for (int k = 0; k < NB; ++k) e[k] = dtv * Ae[k];
    exp_scaled_many<NB>(e);
    for (int k = 0; k < NB; ++k) {
      hk[k] = e[k] * hk[k] + dtut * Bt[k];
      store(es + (k * L + t) * W, e[k]);
      store(hs + (k * L + t) * W, hk[k]);
    }
  }
  V gk[NB], dAk[NB];
  for (int k = 0; k < NB; ++k) {
    gk[k] = splat<V>(T(0));
    if (dlast) {
      const T* dl = dlast + d0 * N;
      for (int w = 0; w < W; ++w) reinterpret_cast<T*>(&gk[k])[w] = dl[w * N + n0 + k];
    }
    dAk[k] = splat<V>(T(0));
  }
  // Reverse time. hc[k] = h_t stays in registers (h_{L-1} from the recompute loop above) and
  // becomes h_{t-1} after step t, so each stored state is loaded once. t = 0 is peeled: h_{-1} = 0
  // gives no gradient through exp(dt A) there.
  V hc[NB];
  for (int k = 0; k < NB; ++k) hc[k] = hk[k];
  for (int64_t t = L - 1; t >= 0; --t) {
    const V dyt = load<V>(dy_row + t * S), dtut = load<V>(dtu_row + t * S);
    const T* Bt = B_ + t * N + n0;
    const T* Ct = C_ + t * N + n0;
    V gu = load<V>(ddtu_row + t * S);
    if (t == 0) {
      for (int k = 0; k < NB; ++k) {
        const V gg = gk[k] + dyt * Ct[k];
        T* pc = dCp + k * L * S;
        T* pb = dBp + k * L * S;
        store(pc, load<V>(pc) + dyt * hc[k]);
        store(pb, load<V>(pb) + gg * dtut);
        gu += gg * Bt[k];
      }
      store(ddtu_row, gu);
      break;
    }
    const V dtv = load<V>(dt_row + t * S);
    V ga = load<V>(ddta_row + t * S);
    for (int k = 0; k < NB; ++k) {
      const V hp = load<V>(hs + (k * L + t - 1) * W);  // h_{t-1}
      const V gg = gk[k] + dyt * Ct[k];                // dLoss/dh_t
      T* pc = dCp + (k * L + t) * S;
      T* pb = dBp + (k * L + t) * S;
      store(pc, load<V>(pc) + dyt * hc[k]);
      store(pb, load<V>(pb) + gg * dtut);
      gu += gg * Bt[k];
      gk[k] = gg * load<V>(es + (k * L + t) * W);  // dLoss/dh_{t-1} through the recurrence
      const V X = gk[k] * hp;                       // dLoss/d(dt A) = gg exp(dt A) h_{t-1}
      ga += X * Ak[k];
      dAk[k] += X * dtv;
      hc[k] = hp;
    }
    store(ddtu_row + t * S, gu);
    store(ddta_row + t * S, ga);
  }
  for (int k = 0; k < NB; ++k) {
    T* row = accA + (n0 + k) * D + d0;
    store(row, load<V>(row) + dAk[k]);
  }
}

// State entries per tile of the backward. AVX-512 builds: always kNB (tuned there). Others: the
// largest of kNB, 2, 1 whose four [NB][L][kMaxLanes] float tiles (states, exp(dt A), dB and dC
// lane partials) fit in 16 KB, half of a 32 KB L1 data cache, beside the block's per-t rows.
// Why: at L = 64 with kNB = 4 and 8 lanes the tiles are 32 KB and the adjoint loop runs from
// L2. Measured on an AVX2 EPYC (2 threads, [64, 512, 64] x 64, interleaved): the backward took
// 181 ms with 2 entries per tile, 209 ms with 4 and 201 ms with 1; at L = 16 (8 KB of tiles)
// 40 ms with 4 and 43 ms with 2 (each tile pass reloads and restores the block's per-t rows).
inline int bwd_state_block(int64_t L) {
#if SUREFLOW_ISA_AVX512
  (void)L;
  return kNB;
#else
  constexpr int64_t kTileBudget = 16 << 10;
  for (int nb : {kNB, 2}) {
    if (nb <= kNB && 4 * nb * L * kMaxLanes * int64_t(sizeof(float)) <= kTileBudget) return nb;
  }
  return 1;
#endif
}

// Gathers one block's inputs (and applies the z gate: writes dz, turns dout into dy).
template <typename T, typename V>
void bwd_prepare(const ScanArgs& a, int64_t b, BlockData<T>& blk, T* zbuf, T* ybuf, T* wbuf) {
  constexpr int W = lanes<T, V>();
  constexpr int S = kMaxLanes;
  const int64_t L = a.seqlen, d0 = blk.d0;
  // gather into [L][W] scratch, then spread to the [L][kMaxLanes] block layout (one-lane blocks)
  auto get = [&](const void* src, Strides st, T* dst) {
    if (W == S) {
      gather<T, W>(static_cast<const T*>(src), st, b, d0, L, dst);
    } else {
      gather<T, W>(static_cast<const T*>(src), st, b, d0, L, ybuf);
      for (int64_t t = 0; t < L; ++t) std::memcpy(dst + t * S, ybuf + t * W, W * sizeof(T));
    }
  };
  get(a.u, a.su, blk.u);
  if (a.dt_low) {
    lowrank_delta<T, V>(a, b, d0, L, S, blk.dt, wbuf);
  } else {
    get(a.delta, a.sdt, blk.dt);
  }
  make_dt<T, V>(a, d0, L, S, blk.dt, blk.sg);
  get(a.dout, a.sdo, blk.dy);
  if (a.z) {
    // out = y * silu(z): dz = dout * y * silu'(z) with silu'(z) = s (1 + z (1 - s)), s =
    // sigmoid(z), from the forward's pre-gate y; the gradient reaching y is dout * silu(z)
    gather<T, W>(static_cast<const T*>(a.z), a.sz, b, d0, L, zbuf);
    gather<T, W>(static_cast<const T*>(a.y_pre), a.syp, b, d0, L, ybuf);
    for (int64_t t = 0; t < L; ++t) {
      const V zt = load<V>(zbuf + t * W), sg = sigmoid(zt), dot = load<V>(blk.dy + t * S);
      store(ybuf + t * W, dot * load<V>(ybuf + t * W) * sg * (1.0f + zt * (1.0f - sg)));  // dz
      store(blk.dy + t * S, dot * zt * sg);
    }
    scatter<T, W>(ybuf, static_cast<T*>(a.dz), a.sdz, b, d0, L);
  }
  for (int64_t t = 0; t < L; ++t) {
    store(blk.dtu + t * S, load<V>(blk.dt + t * S) * load<V>(blk.u + t * S));
    store(blk.ddtu + t * S, splat<V>(T(0)));
    store(blk.ddta + t * S, splat<V>(T(0)));
  }
}

// du, d(delta), dD and d(delta_bias) of one block from the accumulated per-t sums. d(delta) goes
// to the output, or (low-rank delta) into the item's [L][H] row ddrow at column col.
template <typename T, typename V>
void bwd_finish(const ScanArgs& a, int64_t b, const BlockData<T>& blk, T* accD, T* accBias,
                T* buf, T* ddrow, int64_t H, int64_t col) {
  constexpr int W = lanes<T, V>();
  constexpr int S = kMaxLanes;
  const int64_t L = a.seqlen, d0 = blk.d0;
  const V Dd = a.Dv ? load<V>(static_cast<const T*>(a.Dv) + d0) : splat<V>(T(0));
  V dDv = splat<V>(T(0)), dbias = splat<V>(T(0));
  T* du = buf;
  T* ddelta = buf + L * W;
  for (int64_t t = 0; t < L; ++t) {
    const V ut = load<V>(blk.u + t * S), dtv = load<V>(blk.dt + t * S);
    const V dyt = load<V>(blk.dy + t * S), gu = load<V>(blk.ddtu + t * S);
    dDv += dyt * ut;
    store(du + t * W, dyt * Dd + gu * dtv);
    const V dd = (load<V>(blk.ddta + t * S) + gu * ut) * load<V>(blk.sg + t * S);
    dbias += dd;
    store(ddelta + t * W, dd);
  }
  store(accD + d0, load<V>(accD + d0) + dDv);
  store(accBias + d0, load<V>(accBias + d0) + dbias);
  scatter<T, W>(du, static_cast<T*>(a.du), a.sdu, b, d0, L);
  if (ddrow) {
    for (int64_t t = 0; t < L; ++t)
      std::memcpy(ddrow + t * H + col, ddelta + t * W, W * sizeof(T));
  } else {
    scatter<T, W>(ddelta, static_cast<T*>(a.ddelta), a.sddt, b, d0, L);
  }
}

// d_dt_wt[r, d] += sum_t ddrow[t, d] x[t, r] for the NR ranks r0 .. r0 + NR - 1 and the vector
// channels of one item (x: its dt_low row). Ranks are the inner loop: the rows of ddrow are D
// elements apart (2 KB at D = 512, a few L1 sets), so each vector of one read serves NR ranks.
template <typename T, typename V, int NR>
inline void rank_tile_grads(const ScanArgs& a, int64_t r0, const T* ddrow, const T* x, T* accW) {
  constexpr int W = lanes<T, V>();
  const int64_t L = a.seqlen, D = a.dim;
  for (int64_t d = 0; d + W <= D; d += W) {
    V s[NR];
    for (int j = 0; j < NR; ++j) s[j] = splat<V>(T(0));
    for (int64_t t = 0; t < L; ++t) {
      const V dv = load<V>(ddrow + t * D + d);
      const T* xt = x + t * a.sdll + r0;
      for (int j = 0; j < NR; ++j) s[j] += dv * xt[j];
    }
    for (int j = 0; j < NR; ++j) {
      T* row = accW + (r0 + j) * D + d;
      store(row, load<V>(row) + s[j]);
    }
  }
}

// Ranks per tile. AVX-512 builds: 1, the loop order (one rank at a time) measured there.
constexpr int kRankTile = SUREFLOW_ISA_AVX512 ? 1 : 8;

// Gradients of the low-rank delta for one (batch b, group 0) item from its d(delta) row ddrow
// [L][D]: d_dt_low[b, t, r] = sum_d ddrow[t, d] dt_wt[r, d] (written: the item owns row b), and
// d_dt_wt[r, d] += sum_t ddrow[t, d] dt_low[b, t, r] into the thread's accumulator accW [R, D].
template <typename T>
void lowrank_grads(const ScanArgs& a, int64_t b, const T* ddrow, T* accW) {
  using V = typename VecOf<T>::type;
  constexpr int W = lanes<T, V>();
  const int64_t L = a.seqlen, D = a.dim, R = a.dt_rank;
  const T* x = static_cast<const T*>(a.dt_low) + b * a.sdlb;
  const T* wt = static_cast<const T*>(a.dt_wt);
  T* dlow = static_cast<T*>(a.d_dt_low) + b * L * R;
  const int64_t Dv = D / W * W;
  int64_t r0 = 0;
  for (; r0 + kRankTile <= R; r0 += kRankTile)
    rank_tile_grads<T, V, kRankTile>(a, r0, ddrow, x, accW);
  for (; r0 < R; ++r0) rank_tile_grads<T, V, 1>(a, r0, ddrow, x, accW);
  for (int64_t d = Dv; d < D; ++d) {
    for (int64_t r = 0; r < R; ++r) {
      T s = T(0);
      for (int64_t t = 0; t < L; ++t) s += ddrow[t * D + d] * x[t * a.sdll + r];
      accW[r * D + d] += s;
    }
  }
  for (int64_t t = 0; t < L; ++t) {
    const T* dr = ddrow + t * D;
    for (int64_t r = 0; r < R; ++r) {
      const T* w = wt + r * D;
      V s = splat<V>(T(0));
      int64_t d = 0;
      for (; d < Dv; d += W) s += load<V>(dr + d) * load<V>(w + d);
      T tail = T(0);
      for (; d < D; ++d) tail += dr[d] * w[d];
      dlow[t * R + r] = sum_vec<T>(s) + tail;
    }
  }
}

template <typename T>
void scan_fwd(const ScanArgs& a) {
  using V = typename VecOf<T>::type;
  const Items it(a.groups, a.dim, lanes<T, V>());
  const int64_t n_items = it.count(a.batch);
  const int64_t nthreads = std::max<int64_t>(1, std::min(a.nthreads, n_items));
  parallel_ranges(n_items, nthreads, [&](int64_t, int64_t begin, int64_t end) {
    ScratchArena arena;
    Scratch<T> s(arena, a.seqlen, a.dstate, a.dt_low ? a.dt_rank : 0);
    for (int64_t i = begin; i < end; ++i) {
      int64_t b, g, d0, n_ch;
      it.decode(i, b, g, d0, n_ch);
      if (n_ch == it.width) {
        fwd_block<T, V>(a, b, g, d0, s);
      } else {
        for (int64_t w = 0; w < n_ch; ++w) fwd_block<T, T>(a, b, g, d0 + w, s);
      }
    }
  });
}

template <typename T>
void scan_bwd(const ScanArgs& a) {
  using V = typename VecOf<T>::type;
  constexpr int Wv = lanes<T, V>();
  constexpr int S = kMaxLanes;
  const int64_t D = a.dim, L = a.seqlen, N = a.dstate, G = a.groups, H = D / G;
  const int64_t n_items = a.batch * G;
  const int64_t nthreads = std::max<int64_t>(1, std::min(a.nthreads, n_items));
  const int nb = bwd_state_block(L);
  // blocks of one group: full vector blocks, then one single-lane block per leftover channel
  const int64_t full = H / Wv, n_blocks = full + H % Wv;
  // per-thread accumulators: [dA_t (N*D) | dD (D) | d(delta_bias) (D) | d_dt_wt (R*D)]
  const int64_t R = a.dt_low ? a.dt_rank : 0;
  const int64_t acc_size = N * D + 2 * D + R * D;
  ScratchArena arena;  // of the calling thread (slot 0); each thread's own buffers use slot 1
  T* acc = arena.get<T>(0, static_cast<size_t>(nthreads * acc_size));

  parallel_ranges(n_items, nthreads, [&](int64_t tid, int64_t begin, int64_t end) {
    T* accA = acc + tid * acc_size;
    T* accD = accA + N * D;
    T* accBias = accD + D;
    T* accW = accBias + D;
    // per-block buffers (7 arrays of [L][kMaxLanes] per block), the [NB][L][kMaxLanes] tiles of
    // the states, exp(dt A) and the dB / dC lane partials, and the z-gate buffers
    ScratchArena thread_arena;
    const int64_t blk_size = n_blocks * 7 * L * S, tile = kNB * L * S;
    T* blockbuf = thread_arena.get<T>(1, blk_size + 4 * tile + 3 * L * S + R * S + R * L * D);
    T* hs = blockbuf + blk_size;
    T* es = hs + tile;
    T* dBp = es + tile;
    T* dCp = dBp + tile;
    T* zbuf = dCp + tile;
    T* ybuf = zbuf + L * S;  // 2 L S
    T* wbuf = ybuf + 2 * L * S;  // R S: a block's columns of dt_wt
    T* ddrow = R ? wbuf + R * S : nullptr;  // L D: the item's d(delta) (low-rank delta, G = 1)
    std::vector<BlockData<T>> blocks(n_blocks);
    for (int64_t i = begin; i < end; ++i) {
      const int64_t b = i / G, g = i % G;
      const T* B_ = static_cast<const T*>(a.Bm) + (b * G + g) * L * N;
      const T* C_ = static_cast<const T*>(a.Cm) + (b * G + g) * L * N;
      T* dB = static_cast<T*>(a.dB) + (b * G + g) * L * N;
      T* dC = static_cast<T*>(a.dC) + (b * G + g) * L * N;
      const T* dlast = a.dlast ? static_cast<const T*>(a.dlast) + b * D * N : nullptr;
      for (int64_t k = 0; k < n_blocks; ++k) {
        BlockData<T>& blk = blocks[k];
        T* base = blockbuf + k * 7 * L * S;
        blk = {g * H + (k < full ? k * Wv : full * Wv + (k - full)), k < full ? Wv : 1,
               base, base + L * S, base + 2 * L * S, base + 3 * L * S, base + 4 * L * S,
               base + 5 * L * S, base + 6 * L * S};
        if (blk.width == Wv) {
          bwd_prepare<T, V>(a, b, blk, zbuf, ybuf, wbuf);
        } else {
          bwd_prepare<T, T>(a, b, blk, zbuf, ybuf, wbuf);
        }
      }
      auto run_group = [&](auto nb_tag, int64_t n0) {
        constexpr int NB = decltype(nb_tag)::value;
        std::fill(dBp, dBp + NB * L * S, T(0));
        std::fill(dCp, dCp + NB * L * S, T(0));
        for (const BlockData<T>& blk : blocks) {
          if (blk.width == Wv) {
            bwd_states<T, V, NB>(n0, L, N, D, blk, static_cast<const T*>(a.A_t), B_, C_, dlast,
                                 hs, es, dBp, dCp, accA);
          } else {
            bwd_states<T, T, NB>(n0, L, N, D, blk, static_cast<const T*>(a.A_t), B_, C_, dlast,
                                 hs, es, dBp, dCp, accA);
          }
        }
        for (int k = 0; k < NB; ++k) {
          for (int64_t t = 0; t < L; ++t) {
            const T* pb = dBp + (k * L + t) * S;
            const T* pc = dCp + (k * L + t) * S;
            dB[t * N + n0 + k] = sum_lanes(pb);
            dC[t * N + n0 + k] = sum_lanes(pc);
          }
        }
      };
      int64_t n0 = 0;
      if (nb == kNB) {
        for (; n0 + kNB <= N; n0 += kNB) run_group(std::integral_constant<int, kNB>{}, n0);
      } else if (nb == 2) {
        for (; n0 + 2 <= N; n0 += 2) run_group(std::integral_constant<int, 2>{}, n0);
      }
      for (; n0 < N; ++n0) run_group(std::integral_constant<int, 1>{}, n0);
      for (const BlockData<T>& blk : blocks) {
        if (blk.width == Wv) {
          bwd_finish<T, V>(a, b, blk, accD, accBias, ybuf, ddrow, H, blk.d0 - g * H);
        } else {
          bwd_finish<T, T>(a, b, blk, accD, accBias, ybuf, ddrow, H, blk.d0 - g * H);
        }
      }
      if (ddrow) lowrank_grads<T>(a, b, ddrow, accW);
    }
  });

  // reduce the per-thread accumulators into the outputs
  T* outs[4] = {static_cast<T*>(a.dA_t), static_cast<T*>(a.dD), static_cast<T*>(a.ddelta_bias),
                R ? static_cast<T*>(a.d_dt_wt) : nullptr};
  const int64_t offs[4] = {0, N * D, N * D + D, N * D + 2 * D};
  const int64_t sizes[4] = {N * D, D, D, R * D};
  for (int k = 0; k < 4; ++k) {
    if (!outs[k]) continue;
    T* o = outs[k];
    std::memcpy(o, acc + offs[k], sizes[k] * sizeof(T));
    for (int64_t t = 1; t < nthreads; ++t) {
      const T* src = acc + t * acc_size + offs[k];
      for (int64_t i = 0; i < sizes[k]; ++i) o[i] += src[i];
    }
  }
}

}  // namespace

// ABI version: bump when ScanArgs / ConvArgs change (checked by the Python loader).
extern "C" int64_t sureflow_scan_abi_version() { return 6; }

// What the build is (sureflow_rl.ops._cpu_build.kernel_info): its ISA class, the bytes of one
// vector and the state entries per block.
extern "C" const char* sureflow_kernel_isa() { return SUREFLOW_ISA_NAME; }
extern "C" int64_t sureflow_kernel_vec_bytes() { return SUREFLOW_VEC_BYTES; }
extern "C" int64_t sureflow_kernel_state_block() { return kNB; }

SUREFLOW_DTYPE_ENTRY(sureflow_scan_fwd, scan_fwd, ScanArgs)
SUREFLOW_DTYPE_ENTRY(sureflow_scan_bwd, scan_bwd, ScanArgs)
