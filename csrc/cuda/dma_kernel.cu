// Dilated mask attention (SPEC 2.1): forward and backward CUDA kernels.
//
// Query i of row b attends key j iff valid[b, j] and |i - j| <= w. Per batch row a scan
// (dma_compact_kernel) writes cnt[i] = #valid keys before i and pos[] = the valid key
// positions, compacted; the keys of query i are then exactly the compacted entries
// [cnt[max(0, i-w)], cnt[min(N, i+w+1)]), so a query visits only the valid keys of its
// band: O(#valid keys in band * Dh).
//
// Layout (all three kernels): a block of 256 threads takes one (b, h) and a tile of
// consecutive rows (queries for forward / dq, keys for dk / dv); each row is owned by a
// group of G threads that hold Dh / G of its elements in registers (EPT = 8 per thread
// on the fast paths Dh = 32 / 64 / 128, with 16-byte vector accesses; Dh <= 256 on the
// generic path, G = 32, scalar accesses). The rows the tile needs on the other side
// (the union of the bands) are staged through shared memory in tiles; every group walks
// only its own band inside each tile, with an online softmax in fp32 (fp64 for float64).
//
// Backward: D_i = dO_i . O_i (computed by the dq kernel, which also writes dq); since the
// band is symmetric, a valid key j receives from exactly the queries in [j - w, j + w],
// so the dk / dv kernel is key-centric and needs no atomics. Invalid keys get zero.
#include "common.cuh"
#include "kernels.h"

#include <type_traits>

namespace diffkfc {
namespace cuda {
namespace detail {
namespace {

constexpr int kThreads = 256;
// Resident blocks per SM the register budget is set for. At the model's sparse inputs (5 %
// valid, w = 2) each block is a short chain of dependent loads, so the kernels are bound by
// how many blocks an SM keeps in flight: without a bound the compiler took 72 registers
// (forward, 3 blocks of 256 threads per SM) and 94 (backward, 2 blocks). 4 and 3 fit 64
// and 80 registers with no spills (ptxas, sm_80 and sm_90a; tests/ops/test_cuda_build.py
// checks the spills); 4 for the backward spilled 28-108 bytes. float64 (twice the registers
// per value) keeps no bound.
template <typename T>
constexpr int fwd_blocks_per_sm() { return std::is_same<T, double>::value ? 1 : 4; }
template <typename T>
constexpr int bwd_blocks_per_sm() { return std::is_same<T, double>::value ? 1 : 3; }
constexpr int kScanThreads = 256;

// Elements of one row held by thread t of a G-thread group: element e of chunk c is at
// d = (c * G + t) * VEC + e. EXACT: Dh == NCH * G * VEC (no bounds predicate). Vector
// access (16 bytes) needs EXACT and 16-byte aligned rows.
template <typename T, int VEC, int NCH, int G, bool EXACT>
struct RowSlice {
  using A = acc_t<T>;
  static constexpr int EPT = VEC * NCH;
  static constexpr bool kVector = EXACT && VEC * sizeof(T) == 16;
  static_assert(EXACT || VEC == 1, "the bounds-checked path is scalar");

  __device__ __forceinline__ static void load(const T* __restrict__ row, int t, int dh, A (&dst)[EPT]) {
#pragma unroll
    for (int c = 0; c < NCH; ++c) {
      const int d0 = (c * G + t) * VEC;
      if constexpr (kVector) {
        alignas(16) T tmp[VEC];
        *reinterpret_cast<uint4*>(tmp) = *reinterpret_cast<const uint4*>(row + d0);
#pragma unroll
        for (int e = 0; e < VEC; ++e) dst[c * VEC + e] = to_acc(tmp[e]);
      } else {
#pragma unroll
        for (int e = 0; e < VEC; ++e) {
          const int d = d0 + e;
          dst[c * VEC + e] = (EXACT || d < dh) ? to_acc(row[d]) : A(0);
        }
      }
    }
  }

  __device__ __forceinline__ static void store(T* __restrict__ row, int t, int dh, const A (&src)[EPT]) {
#pragma unroll
    for (int c = 0; c < NCH; ++c) {
      const int d0 = (c * G + t) * VEC;
      if constexpr (kVector) {
        alignas(16) T tmp[VEC];
#pragma unroll
        for (int e = 0; e < VEC; ++e) tmp[e] = from_acc<T>(src[c * VEC + e]);
        *reinterpret_cast<uint4*>(row + d0) = *reinterpret_cast<const uint4*>(tmp);
      } else {
#pragma unroll
        for (int e = 0; e < VEC; ++e) {
          const int d = d0 + e;
          if (EXACT || d < dh) row[d] = from_acc<T>(src[c * VEC + e]);
        }
      }
    }
  }

  __device__ __forceinline__ static void zero(A (&x)[EPT]) {
#pragma unroll
    for (int e = 0; e < EPT; ++e) x[e] = A(0);
  }

  __device__ __forceinline__ static A dot(const A (&x)[EPT], const A (&y)[EPT]) {
    A s = A(0);
#pragma unroll
    for (int e = 0; e < EPT; ++e) s += x[e] * y[e];
    return s;
  }
};

// Block-cooperative copy of rows into shared memory: dst row r (stride dh) = src row
// (rows ? rows[r0 + r] : r0 + r), r < nrows.
template <typename T, bool VECTOR, typename L = float>
__device__ __forceinline__ void copy_rows(T* __restrict__ dst, const T* __restrict__ src,
                                          const int32_t* __restrict__ rows, int r0, int nrows, int dh,
                                          const L* __restrict__ live = nullptr) {
  if constexpr (VECTOR) {
    constexpr int VEC = 16 / sizeof(T);
    const int cpr = dh / VEC;
    const int total = nrows * cpr;
    for (int idx = threadIdx.x; idx < total; idx += blockDim.x) {
      const int r = idx / cpr;
      const int c = idx - r * cpr;
      if (live != nullptr && !(live[r] > neg_inf<L>())) continue;  // a row nobody reads
      const int64_t j = rows != nullptr ? rows[r0 + r] : r0 + r;
      *reinterpret_cast<uint4*>(dst + r * dh + c * VEC) = *reinterpret_cast<const uint4*>(src + j * dh + c * VEC);
    }
  } else {
    const int total = nrows * dh;
    for (int idx = threadIdx.x; idx < total; idx += blockDim.x) {
      const int r = idx / dh;
      const int d = idx - r * dh;
      if (live != nullptr && !(live[r] > neg_inf<L>())) continue;
      const int64_t j = rows != nullptr ? rows[r0 + r] : r0 + r;
      dst[idx] = src[j * dh + d];
    }
  }
}

__device__ __forceinline__ int band_lo(int i, int w) { return i - w > 0 ? i - w : 0; }
__device__ __forceinline__ int band_hi(int i, int w, int n) {  // exclusive
  const int64_t h = static_cast<int64_t>(i) + w + 1;
  return h < n ? static_cast<int>(h) : n;
}

// The LOCAL kernels (narrow windows: a block's union band of frames fits its threads):
// the block compacts the valid keys of its band itself, from the mask bytes, instead of
// reading the cnt / pos workspace of dma_compact_kernel. One dependent global load
// (the band's mask bytes) instead of two (cnt, then pos) before the key rows, and no
// scan kernel. Block-wide; every thread of the block must call it (a ballot). Writes
// s_cnt[f] = #valid frames among band frames [0, f) for f <= len, and s_pos[c] = the
// absolute position of the c-th valid frame. len <= THREADS.
template <int THREADS>
struct BandShared {
  int cnt[THREADS + 1];
  int pos[THREADS];
  int warp[THREADS / 32];
};

template <int THREADS>
__device__ __forceinline__ void band_compact(const uint8_t* __restrict__ valid_row, int ulo, int len,
                                             BandShared<THREADS>& s) {
  const int tid = threadIdx.x;
  const int lane = tid & 31;
  const int wid = tid >> 5;
  const bool v = tid < len && valid_row[ulo + tid] != 0;
  const unsigned bal = __ballot_sync(0xffffffffu, v);
  const int before = __popc(bal & ((1u << lane) - 1u));
  __syncthreads();  // the previous band's use of s is over
  if (lane == 0) s.warp[wid] = __popc(bal);
  __syncthreads();
  int off = 0;
#pragma unroll
  for (int k = 0; k < THREADS / 32; ++k) off += k < wid ? s.warp[k] : 0;
  const int excl = off + before;
  if (tid <= len) s.cnt[tid] = excl;  // tid == len: the band's total (v is false there)
  if (v) s.pos[excl] = ulo + tid;
  if (len == THREADS && tid == THREADS - 1) s.cnt[THREADS] = excl + (v ? 1 : 0);
  __syncthreads();
}

// The compacted keys of a query block (forward, dq): tiles over [blo, bhi) of `rows`, and
// query i's own [c_lo, c_hi) (0, 0 when inactive). LOCAL: compacted by the block itself.
struct KeyRange {
  int blo, bhi, c_lo, c_hi;
  const int32_t* rows;
};

template <bool LOCAL, int THREADS>
__device__ __forceinline__ KeyRange key_range(const int32_t* __restrict__ cnt, const int32_t* pos,
                                              const uint8_t* __restrict__ valid_row, int q0, int qlast, int i,
                                              bool active, int w, int n, BandShared<THREADS>& band) {
  KeyRange r{0, 0, 0, 0, pos};
  if constexpr (LOCAL) {
    const int ulo = band_lo(q0, w);
    const int len = band_hi(qlast, w, n) - ulo;
    band_compact<THREADS>(valid_row, ulo, len, band);
    r.bhi = band.cnt[len];
    if (active) {
      r.c_lo = band.cnt[band_lo(i, w) - ulo];
      r.c_hi = band.cnt[band_hi(i, w, n) - ulo];
    }
    r.rows = band.pos;
  } else {  // the four counts are independent loads, issued together (the blocks are latency-bound)
    r.blo = cnt[band_lo(q0, w)];
    r.bhi = cnt[band_hi(qlast, w, n)];
    if (active) {
      r.c_lo = cnt[band_lo(i, w)];
      r.c_hi = cnt[band_hi(i, w, n)];
    }
  }
  return r;
}

__global__ void __launch_bounds__(kScanThreads)
    dma_compact_kernel(const uint8_t* __restrict__ valid, int64_t batch, int n, int32_t* __restrict__ cnt,
                       int32_t* __restrict__ pos) {
  for (int64_t b = blockIdx.x; b < batch; b += gridDim.x) {
    row_scan(valid + b * n, n, cnt + b * (n + 1), pos + b * n);
  }
}

template <typename T>
struct FwdParams {
  const T* q;
  const T* k;
  const T* v;
  T* out;
  float* lse;
  const int32_t* cnt;
  const int32_t* pos;
  const uint8_t* valid;  // [B, N] (the LOCAL kernels read it instead of cnt / pos)
  int64_t bh_total;
  int heads;
  int n;
  int dh;
  int window;
  int bk;  // key rows per shared-memory tile
  acc_t<T> scale_log2;
};

// One key of the forward's online softmax (base 2): score s (already scaled by log2 e) moves
// the running max m and sum l, and returns the old output's factor and the key's weight for
// acc = acc * corr + pr * v. Both forward loops call it (the value row loaded after it, as
// before: loaded earlier, it spilled in six kernels), so they round alike.
template <typename A>
struct SoftmaxStep {
  A corr, pr;
};

template <typename A>
__device__ __forceinline__ SoftmaxStep<A> online_softmax_step(A s, A& m, A& l) {
  const A m_new = fmaxa(m, s);
  const SoftmaxStep<A> st{fexp2(m - m_new), fexp2(s - m_new)};
  l = l * st.corr + st.pr;
  m = m_new;
  return st;
}

// One query tile of the forward (the tile kernel's, and the SPARSE kernel's over a dense row):
// query i's keys are rows[c_lo .. c_hi) of the block's compacted keys rows[blo .. bhi), staged in
// shared memory bk rows at a time (sk, sv). Every thread of the block calls it (barriers).
template <typename T, int VEC, int NCH, int G, bool EXACT>
__device__ __forceinline__ void fwd_tile(const FwdParams<T>& p, T* sk, T* sv, int64_t bh, int i, bool active,
                                         int blo, int bhi, int c_lo, int c_hi, const int32_t* rows) {
  using A = acc_t<T>;
  using S = RowSlice<T, VEC, NCH, G, EXACT>;
  constexpr int EPT = S::EPT;
  const int t = threadIdx.x % G;
  const unsigned gmask = group_mask<G>();
  const int n = p.n, dh = p.dh;
  const int64_t head = bh * n * dh;
  A qr[EPT], acc[EPT];
  S::zero(acc);
  if (c_hi > c_lo) {  // a query without keys reads nothing (at 5 % valid, w = 2: ~77 % of them)
    S::load(p.q + head + static_cast<int64_t>(i) * dh, t, dh, qr);
  } else {
    S::zero(qr);
  }
  A m = neg_inf<A>(), l = A(0);

  for (int ct = blo; ct < bhi; ct += p.bk) {
    const int nk = bhi - ct < p.bk ? bhi - ct : p.bk;
    __syncthreads();  // the previous tile is consumed
    copy_rows<T, S::kVector>(sk, p.k + head, rows, ct, nk, dh);
    copy_rows<T, S::kVector>(sv, p.v + head, rows, ct, nk, dh);
    __syncthreads();
    const int c_end = c_hi < ct + nk ? c_hi : ct + nk;
    for (int c = c_lo > ct ? c_lo : ct; c < c_end; ++c) {
      A kv[EPT];
      S::load(sk + (c - ct) * dh, t, dh, kv);
      const SoftmaxStep<A> st = online_softmax_step(group_sum<G>(S::dot(qr, kv), gmask) * p.scale_log2, m, l);
      A vv[EPT];
      S::load(sv + (c - ct) * dh, t, dh, vv);
#pragma unroll
      for (int e = 0; e < EPT; ++e) acc[e] = acc[e] * st.corr + st.pr * vv[e];
    }
  }
  if (active) {
    const A inv = l > A(0) ? A(1) / l : A(0);
#pragma unroll
    for (int e = 0; e < EPT; ++e) acc[e] *= inv;
    S::store(p.out + head + static_cast<int64_t>(i) * dh, t, dh, acc);
    if (t == 0) {
      p.lse[bh * n + i] = l > A(0) ? static_cast<float>((m + flog2(l)) * A(kLn2)) : -INFINITY;
    }
  }
}

template <typename T, int VEC, int NCH, int G, bool EXACT, bool LOCAL>
__global__ void __launch_bounds__(kThreads, fwd_blocks_per_sm<T>()) dma_fwd_kernel(const FwdParams<T> p) {
  constexpr int BQ = kThreads / G;
  extern __shared__ __align__(16) unsigned char smem[];
  T* sk = reinterpret_cast<T*>(smem);
  T* sv = sk + static_cast<size_t>(p.bk) * p.dh;
  __shared__ BandShared<LOCAL ? kThreads : 32> band;

  const int g = threadIdx.x / G;
  const int n = p.n, w = p.window;
  const int64_t nqt = (n + BQ - 1) / BQ;
  const int64_t total = p.bh_total * nqt;

  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t bh = blk / nqt;
    const int q0 = static_cast<int>(blk - bh * nqt) * BQ;
    const int64_t b = bh / p.heads;
    const int i = q0 + g;
    const bool active = i < n;
    const int qlast = (q0 + BQ < n ? q0 + BQ : n) - 1;
    const KeyRange kr = key_range<LOCAL>(p.cnt + b * (n + 1), p.pos + b * n, p.valid + b * n, q0, qlast, i, active,
                                         w, n, band);
    fwd_tile<T, VEC, NCH, G, EXACT>(p, sk, sv, bh, i, active, kr.blo, kr.bhi, kr.c_lo, kr.c_hi, kr.rows);
  }
}

template <typename T>
struct BwdParams {
  const T* dout;
  const T* q;
  const T* k;
  const T* v;
  const T* out;
  const float* lse;
  T* dq;
  T* dk;
  T* dv;
  const int32_t* cnt;
  const int32_t* pos;
  const uint8_t* valid;
  acc_t<T>* delta;
  int64_t bh_total;
  int heads;
  int n;
  int dh;
  int window;
  int bk;  // rows per shared-memory tile
  acc_t<T> scale;
  acc_t<T> scale_log2;
};

// dq and delta. Same layout as the forward: query groups, key tiles in shared memory.
// OVERLAP: the first key tile's copy into shared memory is issued before delta = dO . O is
// reduced, so the q / dO / O row loads and the K / V tile loads are in flight together (one
// memory latency instead of two per block; the blocks are latency-bound). Same operations
// in the same order: bit-identical results.
template <typename T, int VEC, int NCH, int G, bool EXACT, bool LOCAL, bool OVERLAP = false>
__global__ void __launch_bounds__(kThreads, bwd_blocks_per_sm<T>()) dma_bwd_dq_kernel(const BwdParams<T> p) {
  using A = acc_t<T>;
  using S = RowSlice<T, VEC, NCH, G, EXACT>;
  constexpr int EPT = S::EPT;
  constexpr int BQ = kThreads / G;
  extern __shared__ __align__(16) unsigned char smem[];
  T* sk = reinterpret_cast<T*>(smem);
  T* sv = sk + static_cast<size_t>(p.bk) * p.dh;
  __shared__ BandShared<LOCAL ? kThreads : 32> band;

  const int tid = threadIdx.x;
  const int g = tid / G;
  const int t = tid % G;
  const unsigned gmask = group_mask<G>();
  const int n = p.n, w = p.window, dh = p.dh;
  const int64_t nqt = (n + BQ - 1) / BQ;
  const int64_t total = p.bh_total * nqt;

  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t bh = blk / nqt;
    const int q0 = static_cast<int>(blk - bh * nqt) * BQ;
    const int64_t b = bh / p.heads;
    const int32_t* cnt = p.cnt + b * (n + 1);
    const int32_t* pos = p.pos + b * n;
    const int64_t head = bh * n * dh;
    const int i = q0 + g;
    const bool active = i < n;

    // the counts and the lse are independent loads, issued together (the blocks are latency-bound)
    const int qlast = (q0 + BQ < n ? q0 + BQ : n) - 1;
    A qr[EPT], dor[EPT], dq[EPT];
    S::zero(dq);
    A delta = A(0), lse2 = neg_inf<A>();
    if (active) lse2 = static_cast<A>(p.lse[bh * n + i]) * A(kLog2e);
    const KeyRange kr = key_range<LOCAL>(cnt, pos, p.valid + b * n, q0, qlast, i, active, w, n, band);
    const int blo = kr.blo, bhi = kr.bhi, c_lo = kr.c_lo;
    int c_hi = kr.c_hi;
    const int32_t* rows = kr.rows;
    const bool has_key = lse2 > neg_inf<A>();  // else: no key (or past the end): zero gradient, delta 0, nothing read
    if constexpr (OVERLAP) {
      A orow[EPT];
      if (has_key) {
        const int64_t row = head + static_cast<int64_t>(i) * dh;
        S::load(p.q + row, t, dh, qr);
        S::load(p.dout + row, t, dh, dor);
        S::load(p.out + row, t, dh, orow);
      } else {
        S::zero(qr);
        S::zero(dor);
        c_hi = c_lo;  // as before: a query whose lse is -inf visits no key
      }
      if (blo < bhi) {  // the first key tile, while the row loads are in flight
        const int nk = bhi - blo < p.bk ? bhi - blo : p.bk;
        __syncthreads();
        copy_rows<T, S::kVector>(sk, p.k + head, rows, blo, nk, dh);
        copy_rows<T, S::kVector>(sv, p.v + head, rows, blo, nk, dh);
      }
      if (has_key) delta = group_sum<G>(S::dot(dor, orow), gmask);
    } else if (has_key) {
      const int64_t row = head + static_cast<int64_t>(i) * dh;
      S::load(p.q + row, t, dh, qr);
      S::load(p.dout + row, t, dh, dor);
      A orow[EPT];
      S::load(p.out + row, t, dh, orow);
      delta = group_sum<G>(S::dot(dor, orow), gmask);
    } else {
      S::zero(qr);
      S::zero(dor);
      c_hi = c_lo;  // as before: a query whose lse is -inf visits no key
    }
    if (active && t == 0) p.delta[bh * n + i] = delta;

    for (int ct = blo; ct < bhi; ct += p.bk) {
      const int nk = bhi - ct < p.bk ? bhi - ct : p.bk;
      if (!OVERLAP || ct != blo) {
        __syncthreads();
        copy_rows<T, S::kVector>(sk, p.k + head, rows, ct, nk, dh);
        copy_rows<T, S::kVector>(sv, p.v + head, rows, ct, nk, dh);
      }
      __syncthreads();
      const int c_end = c_hi < ct + nk ? c_hi : ct + nk;
      for (int c = c_lo > ct ? c_lo : ct; c < c_end; ++c) {
        A kv[EPT], vv[EPT];
        S::load(sk + (c - ct) * dh, t, dh, kv);
        S::load(sv + (c - ct) * dh, t, dh, vv);
        A s = S::dot(qr, kv);
        A dp = S::dot(dor, vv);
        group_sum2<G>(s, dp, gmask);
        const A pr = fexp2(s * p.scale_log2 - lse2);
        const A ds = pr * (dp - delta);
#pragma unroll
        for (int e = 0; e < EPT; ++e) dq[e] += ds * kv[e];
      }
    }
    if (active) {
#pragma unroll
      for (int e = 0; e < EPT; ++e) dq[e] *= p.scale;
      S::store(p.dq + head + static_cast<int64_t>(i) * dh, t, dh, dq);
    }
  }
}

__host__ __device__ constexpr size_t round16(size_t x) { return (x + 15) / 16 * 16; }

// dk and dv, key-centric: key groups; query tiles (q, dO, lse, delta) in shared memory.
// SKIP: a tile's lse is read first and only the rows of queries with a key (finite lse) are
// copied and visited; a query without one adds exact zeros to dk and dv (its probability is
// 0), so the results are bit-identical. At 5 % valid tokens and w = 2 about 3 in 4 queries
// have no key in reach, so most of the q / dO tile reads go (opt-in: DIFFKFC_CUDA_DKDV_SKIP=1).
template <typename T, int VEC, int NCH, int G, bool EXACT, bool LOCAL, bool SKIP = false>
__global__ void __launch_bounds__(kThreads, bwd_blocks_per_sm<T>()) dma_bwd_dkdv_kernel(const BwdParams<T> p) {
  using A = acc_t<T>;
  using S = RowSlice<T, VEC, NCH, G, EXACT>;
  constexpr int EPT = S::EPT;
  constexpr int BK = kThreads / G;
  extern __shared__ __align__(16) unsigned char smem[];
  A* sl = reinterpret_cast<A*>(smem);
  A* sd = sl + p.bk;
  T* sq = reinterpret_cast<T*>(smem + round16(2 * sizeof(A) * p.bk));
  T* sdo = sq + static_cast<size_t>(p.bk) * p.dh;

  const int tid = threadIdx.x;
  const int g = tid / G;
  const int t = tid % G;
  const unsigned gmask = group_mask<G>();
  const int n = p.n, w = p.window, dh = p.dh;
  const int64_t nkt = (n + BK - 1) / BK;
  const int64_t total = p.bh_total * nkt;

  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t bh = blk / nkt;
    const int k0 = static_cast<int>(blk - bh * nkt) * BK;
    const int64_t b = bh / p.heads;
    const int32_t* cnt = p.cnt + b * (n + 1);
    const int64_t head = bh * n * dh;
    const int j = k0 + g;
    bool active = j < n;
    if constexpr (LOCAL) {
      active = active && p.valid[b * n + j] != 0;
    } else {
      active = active && cnt[j + 1] > cnt[j];
    }
    const int qlo = band_lo(j, w);
    const int qhi = band_hi(j, w, n);

    A kr[EPT], vr[EPT], dk[EPT], dv[EPT];
    S::zero(dk);
    S::zero(dv);
    if (active) {
      S::load(p.k + head + static_cast<int64_t>(j) * dh, t, dh, kr);
      S::load(p.v + head + static_cast<int64_t>(j) * dh, t, dh, vr);
    } else {
      S::zero(kr);
      S::zero(vr);
    }

    const int klast = (k0 + BK < n ? k0 + BK : n) - 1;
    const int ulo = band_lo(k0, w);
    const int uhi = band_hi(klast, w, n);
    for (int t0 = ulo; t0 < uhi; t0 += p.bk) {
      const int nq = uhi - t0 < p.bk ? uhi - t0 : p.bk;
      const bool need = active && qlo < t0 + nq && qhi > t0;
      if (!__syncthreads_or(need)) continue;  // also: the previous tile is consumed
      if constexpr (SKIP) {
        for (int r = tid; r < nq; r += blockDim.x) {
          sl[r] = static_cast<A>(p.lse[bh * n + t0 + r]) * A(kLog2e);
          sd[r] = p.delta[bh * n + t0 + r];
        }
        __syncthreads();
        copy_rows<T, S::kVector, A>(sq, p.q + head, nullptr, t0, nq, dh, sl);
        copy_rows<T, S::kVector, A>(sdo, p.dout + head, nullptr, t0, nq, dh, sl);
      } else {
        copy_rows<T, S::kVector>(sq, p.q + head, nullptr, t0, nq, dh);
        copy_rows<T, S::kVector>(sdo, p.dout + head, nullptr, t0, nq, dh);
        for (int r = tid; r < nq; r += blockDim.x) {
          sl[r] = static_cast<A>(p.lse[bh * n + t0 + r]) * A(kLog2e);
          sd[r] = p.delta[bh * n + t0 + r];
        }
      }
      __syncthreads();
      if (active) {
        const int i_end = qhi < t0 + nq ? qhi : t0 + nq;
        for (int i = qlo > t0 ? qlo : t0; i < i_end; ++i) {
          const int r = i - t0;
          if constexpr (SKIP) {
            if (!(sl[r] > neg_inf<A>())) continue;  // no key: a zero contribution (the row was not copied)
          }
          A qv[EPT], dov[EPT];
          S::load(sq + r * dh, t, dh, qv);
          S::load(sdo + r * dh, t, dh, dov);
          A s = S::dot(qv, kr);
          A dp = S::dot(dov, vr);
          group_sum2<G>(s, dp, gmask);
          const A l2 = sl[r];
          const A pr = l2 > neg_inf<A>() ? fexp2(s * p.scale_log2 - l2) : A(0);
          const A ds = pr * (dp - sd[r]);
#pragma unroll
          for (int e = 0; e < EPT; ++e) {
            dv[e] += pr * dov[e];
            dk[e] += ds * qv[e];
          }
        }
      }
    }
    if (j < n) {
#pragma unroll
      for (int e = 0; e < EPT; ++e) dk[e] *= p.scale;
      S::store(p.dk + head + static_cast<int64_t>(j) * dh, t, dh, dk);
      S::store(p.dv + head + static_cast<int64_t>(j) * dh, t, dh, dv);
    }
  }
}

// ----------------------------------------------------------------------------- SPARSE backward
// The default (DIFFKFC_CUDA_BWD_SPARSE=0 turns it off) for rows of N <= kThreads frames,
// Dh 32 / 64 / 128 and windows <= kSparseMaxWindow (timings: ops_cuda.cpp, bwd_sparse_requested).
// At the model's inputs (5 % of the tokens valid, w = 2) about 1 key in 20 and 1 query in 4 have
// anything to compute, yet
// the tile kernels above give every (b, h, tile) block the same chain of dependent loads. Here
// a block compacts its whole row from the mask bytes (one load and a ballot), and then
//   * zero-fills its own tile of frames that have nothing to compute (a stream of stores), and
//   * computes the work items c * R .. c * R + R - 1 of the compacted list (valid keys for
//     dk / dv, queries with a key in reach for dq), each group loading its rows straight
//     from global memory (they are few, and neighbours share them through L1 / L2).
// So at 5 % valid one block in seven per (b, h) computes and the rest only write zeros. Each
// item visits the same keys / queries in the same order with the same operations as the
// kernels above: bit-identical results.

// The widest window the SPARSE kernels take: their items read their rows straight from global
// memory (2w + 1 rows per key or query), where the tile kernels share each staged tile across
// a block's bands. Timed up to w = 8 (faster or equal at 5-100 % valid); 32, the cuda backend's
// own limit over dense tokens (diffkfc/ops/policy.py), bounds the untimed range.
constexpr int kSparseMaxWindow = 32;

// Block-wide compaction of the threads' flags (every thread of the block calls it): writes the
// indices tid with flag set to out[0 .. count), ascending, and returns count to every thread.
template <int THREADS>
__device__ __forceinline__ int block_compact(bool flag, int* __restrict__ warp, int* __restrict__ out) {
  const int tid = threadIdx.x;
  const int lane = tid & 31;
  const int wid = tid >> 5;
  const unsigned bal = __ballot_sync(0xffffffffu, flag);
  __syncthreads();  // the previous use of warp / out is over
  if (lane == 0) warp[wid] = __popc(bal);
  __syncthreads();
  int off = 0, total = 0;
#pragma unroll
  for (int k = 0; k < THREADS / 32; ++k) {
    off += k < wid ? warp[k] : 0;
    total += warp[k];
  }
  if (flag) out[off + __popc(bal & ((1u << lane) - 1u))] = tid;
  __syncthreads();
  return total;
}

// The forward in the same way (the default; DIFFKFC_CUDA_FWD_SPARSE=0 turns it off): a block
// zero-fills its tile's queries with no key in reach (out = 0, lse = -inf, as the tile kernel writes
// them) and computes items c * R .. c * R + R - 1 of the row's queries with a key, visiting their
// keys in the tile kernel's order with its online softmax: bit-identical. Over a dense row (more
// than 1 / kSparseFwdDense of its frames valid) the items' direct row loads lose to shared-memory
// tiles (its first form, H200, B 128 H 8 N 196 Dh 64 bf16, w = 8: 0.038 against 0.044 ms at 5 %
// valid, 0.097 against 0.083 at 50 %), so there every block of the row runs the tile kernel's loop
// over its own tile (fwd_tile) on the row's compaction it already holds (bf16 / fp16). The choice
// is per row (every block of a row makes the same one), and both ways give the same bits.
constexpr int kSparseFwdDense = 4;

template <typename T, int VEC, int NCH, int G, bool EXACT>
__global__ void __launch_bounds__(kThreads, fwd_blocks_per_sm<T>()) dma_fwd_sparse_kernel(const FwdParams<T> p) {
  using A = acc_t<T>;
  using S = RowSlice<T, VEC, NCH, G, EXACT>;
  constexpr int EPT = S::EPT;
  constexpr int R = kThreads / G;
  extern __shared__ __align__(16) unsigned char smem[];
  T* sk = reinterpret_cast<T*>(smem);
  T* sv = sk + static_cast<size_t>(p.bk) * p.dh;
  __shared__ BandShared<kThreads> row;
  __shared__ int qpos[kThreads];
  __shared__ int qwarp[kThreads / 32];

  const int tid = threadIdx.x;
  const int g = tid / G;
  const int t = tid % G;
  const unsigned gmask = group_mask<G>();
  const int n = p.n, w = p.window, dh = p.dh;
  const int64_t ntiles = (n + R - 1) / R;
  const int64_t total = p.bh_total * ntiles;

  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t bh = blk / ntiles;
    const int c0 = static_cast<int>(blk - bh * ntiles) * R;
    const int64_t b = bh / p.heads;
    const int64_t head = bh * n * dh;
    band_compact<kThreads>(p.valid + b * n, 0, n, row);
    // a dense row: the tile kernel's loop (block-uniform). 16-bit types only: in fp32 the two
    // loops in one kernel spilled 20 bytes at Dh 32 (fp32 keeps the item loop on every row).
    if (sizeof(T) == 2 && kSparseFwdDense * row.cnt[n] > n) {
      const int i = c0 + g;
      const bool active = i < n;
      const int qlast = (c0 + R < n ? c0 + R : n) - 1;
      const int c_lo = active ? row.cnt[band_lo(i, w)] : 0;
      const int c_hi = active ? row.cnt[band_hi(i, w, n)] : 0;
      fwd_tile<T, VEC, NCH, G, EXACT>(p, sk, sv, bh, i, active, row.cnt[band_lo(c0, w)],
                                      row.cnt[band_hi(qlast, w, n)], c_lo, c_hi, row.pos);
      continue;
    }
    const bool keyed = tid < n && row.cnt[band_hi(tid, w, n)] > row.cnt[band_lo(tid, w)];
    const int count = block_compact<kThreads>(keyed, qwarp, qpos);

    const int f = c0 + g;
    if (f < n && !(row.cnt[band_hi(f, w, n)] > row.cnt[band_lo(f, w)])) {
      A zero[EPT];
      S::zero(zero);
      S::store(p.out + head + static_cast<int64_t>(f) * dh, t, dh, zero);
      if (t == 0) p.lse[bh * n + f] = -INFINITY;
    }
    const int ci = c0 + g;
    if (ci < count) {
      const int i = qpos[ci];
      const int64_t r = head + static_cast<int64_t>(i) * dh;
      A qr[EPT], acc[EPT];
      S::load(p.q + r, t, dh, qr);
      S::zero(acc);
      A m = neg_inf<A>(), l = A(0);
      const int c_hi = row.cnt[band_hi(i, w, n)];
      for (int c = row.cnt[band_lo(i, w)]; c < c_hi; ++c) {
        const int64_t kj = head + static_cast<int64_t>(row.pos[c]) * dh;
        A kv[EPT];
        S::load(p.k + kj, t, dh, kv);
        const SoftmaxStep<A> st = online_softmax_step(group_sum<G>(S::dot(qr, kv), gmask) * p.scale_log2, m, l);
        A vv[EPT];
        S::load(p.v + kj, t, dh, vv);
#pragma unroll
        for (int e = 0; e < EPT; ++e) acc[e] = acc[e] * st.corr + st.pr * vv[e];
      }
      const A inv = l > A(0) ? A(1) / l : A(0);
#pragma unroll
      for (int e = 0; e < EPT; ++e) acc[e] *= inv;
      S::store(p.out + r, t, dh, acc);
      if (t == 0) p.lse[bh * n + i] = l > A(0) ? static_cast<float>((m + flog2(l)) * A(kLn2)) : -INFINITY;
    }
  }
}

template <typename T, int VEC, int NCH, int G, bool EXACT>
__global__ void __launch_bounds__(kThreads, bwd_blocks_per_sm<T>()) dma_bwd_dq_sparse_kernel(const BwdParams<T> p) {
  using A = acc_t<T>;
  using S = RowSlice<T, VEC, NCH, G, EXACT>;
  constexpr int EPT = S::EPT;
  constexpr int R = kThreads / G;
  __shared__ BandShared<kThreads> row;  // the row's valid keys: cnt[f], pos[c]
  __shared__ int qpos[kThreads];        // the row's queries with a key in reach, ascending
  __shared__ int qwarp[kThreads / 32];

  const int tid = threadIdx.x;
  const int g = tid / G;
  const int t = tid % G;
  const unsigned gmask = group_mask<G>();
  const int n = p.n, w = p.window, dh = p.dh;
  const int64_t ntiles = (n + R - 1) / R;
  const int64_t total = p.bh_total * ntiles;

  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t bh = blk / ntiles;
    const int c0 = static_cast<int>(blk - bh * ntiles) * R;
    const int64_t b = bh / p.heads;
    const int64_t head = bh * n * dh;
    band_compact<kThreads>(p.valid + b * n, 0, n, row);
    const bool keyed = tid < n && row.cnt[band_hi(tid, w, n)] > row.cnt[band_lo(tid, w)];
    const int count = block_compact<kThreads>(keyed, qwarp, qpos);

    // this tile's frames with no key: zero gradient, delta 0 (as the tile kernel writes them)
    const int f = c0 + g;
    if (f < n && !(row.cnt[band_hi(f, w, n)] > row.cnt[band_lo(f, w)])) {
      A zero[EPT];
      S::zero(zero);
      S::store(p.dq + head + static_cast<int64_t>(f) * dh, t, dh, zero);
      if (t == 0) p.delta[bh * n + f] = A(0);
    }
    const int ci = c0 + g;
    if (ci < count) {
      const int i = qpos[ci];
      const int64_t r = head + static_cast<int64_t>(i) * dh;
      const A lse2 = static_cast<A>(p.lse[bh * n + i]) * A(kLog2e);
      A qr[EPT], dor[EPT], orow[EPT], dq[EPT];
      S::load(p.q + r, t, dh, qr);
      S::load(p.dout + r, t, dh, dor);
      S::load(p.out + r, t, dh, orow);
      S::zero(dq);
      const A delta = group_sum<G>(S::dot(dor, orow), gmask);
      if (t == 0) p.delta[bh * n + i] = delta;
      const int c_lo = row.cnt[band_lo(i, w)];
      const int c_hi = row.cnt[band_hi(i, w, n)];
      for (int c = c_lo; c < c_hi; ++c) {
        const int64_t kj = head + static_cast<int64_t>(row.pos[c]) * dh;
        A kv[EPT], vv[EPT];
        S::load(p.k + kj, t, dh, kv);
        S::load(p.v + kj, t, dh, vv);
        A s = S::dot(qr, kv);
        A dp = S::dot(dor, vv);
        group_sum2<G>(s, dp, gmask);
        const A pr = fexp2(s * p.scale_log2 - lse2);
        const A ds = pr * (dp - delta);
#pragma unroll
        for (int e = 0; e < EPT; ++e) dq[e] += ds * kv[e];
      }
#pragma unroll
      for (int e = 0; e < EPT; ++e) dq[e] *= p.scale;
      S::store(p.dq + r, t, dh, dq);
    }
  }
}

template <typename T, int VEC, int NCH, int G, bool EXACT>
__global__ void __launch_bounds__(kThreads, bwd_blocks_per_sm<T>()) dma_bwd_dkdv_sparse_kernel(const BwdParams<T> p) {
  using A = acc_t<T>;
  using S = RowSlice<T, VEC, NCH, G, EXACT>;
  constexpr int EPT = S::EPT;
  constexpr int R = kThreads / G;
  __shared__ BandShared<kThreads> row;

  const int tid = threadIdx.x;
  const int g = tid / G;
  const int t = tid % G;
  const unsigned gmask = group_mask<G>();
  const int n = p.n, w = p.window, dh = p.dh;
  const int64_t ntiles = (n + R - 1) / R;
  const int64_t total = p.bh_total * ntiles;

  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t bh = blk / ntiles;
    const int c0 = static_cast<int>(blk - bh * ntiles) * R;
    const int64_t b = bh / p.heads;
    const int64_t head = bh * n * dh;
    band_compact<kThreads>(p.valid + b * n, 0, n, row);
    const int count = row.cnt[n];

    const int f = c0 + g;  // this tile's invalid keys: zero gradients
    if (f < n && !(row.cnt[f + 1] > row.cnt[f])) {
      A zero[EPT];
      S::zero(zero);
      const int64_t r = head + static_cast<int64_t>(f) * dh;
      S::store(p.dk + r, t, dh, zero);
      S::store(p.dv + r, t, dh, zero);
    }
    const int ci = c0 + g;
    if (ci < count) {
      const int j = row.pos[ci];
      const int64_t r = head + static_cast<int64_t>(j) * dh;
      A kr[EPT], vr[EPT], dk[EPT], dv[EPT];
      S::load(p.k + r, t, dh, kr);
      S::load(p.v + r, t, dh, vr);
      S::zero(dk);
      S::zero(dv);
      const int qhi = band_hi(j, w, n);
      for (int i = band_lo(j, w); i < qhi; ++i) {
        const int64_t qi = head + static_cast<int64_t>(i) * dh;
        const A l2 = static_cast<A>(p.lse[bh * n + i]) * A(kLog2e);
        const A di = p.delta[bh * n + i];
        A qv[EPT], dov[EPT];
        S::load(p.q + qi, t, dh, qv);
        S::load(p.dout + qi, t, dh, dov);
        A s = S::dot(qv, kr);
        A dp = S::dot(dov, vr);
        group_sum2<G>(s, dp, gmask);
        const A pr = l2 > neg_inf<A>() ? fexp2(s * p.scale_log2 - l2) : A(0);
        const A ds = pr * (dp - di);
#pragma unroll
        for (int e = 0; e < EPT; ++e) {
          dv[e] += pr * dov[e];
          dk[e] += ds * qv[e];
        }
      }
#pragma unroll
      for (int e = 0; e < EPT; ++e) dk[e] *= p.scale;
      S::store(p.dk + r, t, dh, dk);
      S::store(p.dv + r, t, dh, dv);
    }
  }
}

// ----------------------------------------------------------------------------- launch

// Rows per shared-memory tile: two [rows, Dh] tiles of T within 32 KiB, at most 64.
inline int tile_rows(int dh, size_t elem) {
  const size_t r = 32768 / (2 * static_cast<size_t>(dh) * elem);
  return static_cast<int>(r < 1 ? 1 : (r > 64 ? 64 : r));
}

inline bool aligned16(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 15u) == 0; }

cudaError_t launch_compact(const uint8_t* valid, int32_t* cnt, int32_t* pos, int64_t batch, int n,
                           cudaStream_t stream) {
  dma_compact_kernel<<<grid_for(batch), kScanThreads, 0, stream>>>(valid, batch, n, cnt, pos);
  return cudaGetLastError();
}

// Whether the LOCAL kernels take these inputs: asked for (DmaForwardArgs::local), and the
// union band of a block's rows (R rows plus the window on each side) fits its threads.
inline bool use_local(bool asked, int rows_per_block, int window) {
  return asked && static_cast<int64_t>(rows_per_block) + 2 * static_cast<int64_t>(window) <= kThreads;
}

template <typename T, int VEC, int NCH, int G, bool EXACT>
cudaError_t launch_fwd(const FwdParams<T>& p, bool local, bool sparse, const uint8_t* valid, int64_t batch,
                       cudaStream_t stream) {
  constexpr int BQ = kThreads / G;
  const int64_t blocks = p.bh_total * ((p.n + BQ - 1) / BQ);
  const size_t smem = 2 * static_cast<size_t>(p.bk) * p.dh * sizeof(T);
  if constexpr (EXACT) {  // as launch_bwd's SPARSE kernels
    if (sparse && p.n <= kThreads && p.window <= kSparseMaxWindow) {
      dma_fwd_sparse_kernel<T, VEC, NCH, G, EXACT><<<grid_for(blocks), kThreads, smem, stream>>>(p);
      return cudaGetLastError();
    }
  }
  if (use_local(local, BQ, p.window)) {
    dma_fwd_kernel<T, VEC, NCH, G, EXACT, true><<<grid_for(blocks), kThreads, smem, stream>>>(p);
    return cudaGetLastError();
  }
  cudaError_t err = launch_compact(valid, const_cast<int32_t*>(p.cnt), const_cast<int32_t*>(p.pos), batch, p.n, stream);
  if (err != cudaSuccess) return err;
  dma_fwd_kernel<T, VEC, NCH, G, EXACT, false><<<grid_for(blocks), kThreads, smem, stream>>>(p);
  return cudaGetLastError();
}

template <typename T, int VEC, int NCH, int G, bool EXACT, bool LOCAL>
cudaError_t launch_dkdv(const BwdParams<T>& p, bool skip, int64_t blocks, size_t smem, cudaStream_t stream) {
  if (skip) {
    dma_bwd_dkdv_kernel<T, VEC, NCH, G, EXACT, LOCAL, true><<<grid_for(blocks), kThreads, smem, stream>>>(p);
  } else {
    dma_bwd_dkdv_kernel<T, VEC, NCH, G, EXACT, LOCAL><<<grid_for(blocks), kThreads, smem, stream>>>(p);
  }
  return cudaGetLastError();
}

template <typename T, int VEC, int NCH, int G, bool EXACT>
cudaError_t launch_bwd(const BwdParams<T>& p, bool local, bool overlap, bool skip, bool sparse, const uint8_t* valid,
                       int64_t batch, cudaStream_t stream) {
  using A = acc_t<T>;
  constexpr int R = kThreads / G;
  const int64_t blocks = p.bh_total * ((p.n + R - 1) / R);
  // SPARSE: a whole row's mask fits one block's ballot; the fast paths only (Dh 32 / 64 / 128:
  // the generic path's dk / dv kernel spilled 32-36 bytes)
  if constexpr (EXACT) {
    if (sparse && p.n <= kThreads && p.window <= kSparseMaxWindow) {
      dma_bwd_dq_sparse_kernel<T, VEC, NCH, G, EXACT><<<grid_for(blocks), kThreads, 0, stream>>>(p);
      cudaError_t err = cudaGetLastError();
      if (err != cudaSuccess) return err;
      dma_bwd_dkdv_sparse_kernel<T, VEC, NCH, G, EXACT><<<grid_for(blocks), kThreads, 0, stream>>>(p);
      return cudaGetLastError();
    }
  }
  const size_t tiles = 2 * static_cast<size_t>(p.bk) * p.dh * sizeof(T);
  const size_t smem = round16(2 * sizeof(A) * p.bk) + tiles;
  cudaError_t err;
  if (use_local(local, R, p.window)) {
    if (overlap) {
      dma_bwd_dq_kernel<T, VEC, NCH, G, EXACT, true, true><<<grid_for(blocks), kThreads, tiles, stream>>>(p);
    } else {
      dma_bwd_dq_kernel<T, VEC, NCH, G, EXACT, true><<<grid_for(blocks), kThreads, tiles, stream>>>(p);
    }
    err = cudaGetLastError();
    if (err != cudaSuccess) return err;
    return launch_dkdv<T, VEC, NCH, G, EXACT, true>(p, skip, blocks, smem, stream);
  }
  err = launch_compact(valid, const_cast<int32_t*>(p.cnt), const_cast<int32_t*>(p.pos), batch, p.n, stream);
  if (err != cudaSuccess) return err;
  dma_bwd_dq_kernel<T, VEC, NCH, G, EXACT, false><<<grid_for(blocks), kThreads, tiles, stream>>>(p);
  err = cudaGetLastError();
  if (err != cudaSuccess) return err;
  return launch_dkdv<T, VEC, NCH, G, EXACT, false>(p, skip, blocks, smem, stream);
}

// Picks the fast path for Dh in {32, 64, 128} with 16-byte aligned buffers (not for
// float64), else the generic path (Dh <= 256).
template <typename T, typename P, typename Launch>
cudaError_t pick(const P& p, bool aligned, Launch&& launch) {
  if constexpr (!std::is_same<T, double>::value) {
    constexpr int VEC = 16 / sizeof(T);
    constexpr int NCH = 8 / VEC;
    if (aligned) {
      switch (p.dh) {
        case 32:
          return launch(std::integral_constant<int, VEC>{}, std::integral_constant<int, NCH>{},
                        std::integral_constant<int, 4>{}, std::true_type{});
        case 64:
          return launch(std::integral_constant<int, VEC>{}, std::integral_constant<int, NCH>{},
                        std::integral_constant<int, 8>{}, std::true_type{});
        case 128:
          return launch(std::integral_constant<int, VEC>{}, std::integral_constant<int, NCH>{},
                        std::integral_constant<int, 16>{}, std::true_type{});
        default:
          break;
      }
    }
  }
  if (p.dh > kDmaMaxHeadDim) return cudaErrorInvalidValue;
  return launch(std::integral_constant<int, 1>{}, std::integral_constant<int, 8>{}, std::integral_constant<int, 32>{},
                std::false_type{});
}

template <typename T>
cudaError_t forward_typed(const DmaForwardArgs& a, cudaStream_t stream) {
  using A = acc_t<T>;
  const int n = static_cast<int>(a.n);
  const int dh = static_cast<int>(a.head_dim);
  FwdParams<T> p;
  p.q = static_cast<const T*>(a.q);
  p.k = static_cast<const T*>(a.k);
  p.v = static_cast<const T*>(a.v);
  p.out = static_cast<T*>(a.out);
  p.lse = a.lse;
  p.cnt = a.cnt;
  p.pos = a.pos;
  p.bh_total = a.batch * a.heads;
  p.heads = static_cast<int>(a.heads);
  p.n = n;
  p.dh = dh;
  p.window = static_cast<int>(a.window < a.n ? a.window : a.n);
  p.bk = tile_rows(dh, sizeof(T));
  p.scale_log2 = static_cast<A>(a.scale * kLog2e);
  p.valid = a.valid;
  const bool aligned = aligned16(a.q) && aligned16(a.k) && aligned16(a.v) && aligned16(a.out);
  return pick<T>(p, aligned, [&](auto vec, auto nch, auto g, auto exact) {
    return launch_fwd<T, decltype(vec)::value, decltype(nch)::value, decltype(g)::value, decltype(exact)::value>(
        p, a.local, a.fwd_sparse, a.valid, a.batch, stream);
  });
}

template <typename T>
cudaError_t backward_typed(const DmaBackwardArgs& a, cudaStream_t stream) {
  using A = acc_t<T>;
  const int n = static_cast<int>(a.n);
  const int dh = static_cast<int>(a.head_dim);
  BwdParams<T> p;
  p.dout = static_cast<const T*>(a.grad_out);
  p.q = static_cast<const T*>(a.q);
  p.k = static_cast<const T*>(a.k);
  p.v = static_cast<const T*>(a.v);
  p.out = static_cast<const T*>(a.out);
  p.lse = a.lse;
  p.dq = static_cast<T*>(a.grad_q);
  p.dk = static_cast<T*>(a.grad_k);
  p.dv = static_cast<T*>(a.grad_v);
  p.cnt = a.cnt;
  p.pos = a.pos;
  p.delta = static_cast<A*>(a.delta);
  p.bh_total = a.batch * a.heads;
  p.heads = static_cast<int>(a.heads);
  p.n = n;
  p.dh = dh;
  p.window = static_cast<int>(a.window < a.n ? a.window : a.n);
  p.bk = tile_rows(dh, sizeof(T));
  p.scale = static_cast<A>(a.scale);
  p.scale_log2 = static_cast<A>(a.scale * kLog2e);
  p.valid = a.valid;
  const bool aligned = aligned16(a.grad_out) && aligned16(a.q) && aligned16(a.k) && aligned16(a.v) &&
                       aligned16(a.out) && aligned16(a.grad_q) && aligned16(a.grad_k) && aligned16(a.grad_v);
  return pick<T>(p, aligned, [&](auto vec, auto nch, auto g, auto exact) {
    return launch_bwd<T, decltype(vec)::value, decltype(nch)::value, decltype(g)::value, decltype(exact)::value>(
        p, a.local, a.dq_overlap, a.dkdv_skip, a.bwd_sparse, a.valid, a.batch, stream);
  });
}

bool dma_sizes_ok(int64_t batch, int64_t heads, int64_t n, int64_t head_dim, int64_t window) {
  return batch >= 0 && heads >= 0 && n >= 0 && n < 2147483647LL && head_dim >= 1 && head_dim <= kDmaMaxHeadDim &&
         window >= 0;
}

}  // namespace
}  // namespace detail

cudaError_t dma_forward(const DmaForwardArgs& a, DType dtype, cudaStream_t stream) {
  using namespace detail;
  if (!dma_sizes_ok(a.batch, a.heads, a.n, a.head_dim, a.window)) return cudaErrorInvalidValue;
  if (a.batch == 0 || a.heads == 0 || a.n == 0) return cudaSuccess;
  switch (dtype) {
    case DType::kFloat32:
      return forward_typed<float>(a, stream);
    case DType::kFloat16:
      return forward_typed<__half>(a, stream);
    case DType::kBFloat16:
      return forward_typed<__nv_bfloat16>(a, stream);
    case DType::kFloat64:
      return forward_typed<double>(a, stream);
  }
  return cudaErrorInvalidValue;
}

cudaError_t dma_backward(const DmaBackwardArgs& a, DType dtype, cudaStream_t stream) {
  using namespace detail;
  if (!dma_sizes_ok(a.batch, a.heads, a.n, a.head_dim, a.window)) return cudaErrorInvalidValue;
  if (a.batch == 0 || a.heads == 0 || a.n == 0) return cudaSuccess;
  switch (dtype) {
    case DType::kFloat32:
      return backward_typed<float>(a, stream);
    case DType::kFloat16:
      return backward_typed<__half>(a, stream);
    case DType::kBFloat16:
      return backward_typed<__nv_bfloat16>(a, stream);
    case DType::kFloat64:
      return backward_typed<double>(a, stream);
  }
  return cudaErrorInvalidValue;
}

}  // namespace cuda
}  // namespace diffkfc
