// DCT smoothness loss and gradient (SPEC 2.3, paper Eq. 4).
//
// For every keyframe (b, k) at frame i the window of L = min(lengths[b], 2 * half_window + 1)
// frames around i, shifted inward, gives G (L x D) with row i replaced by key_val[b, k];
// the residual R = D Dᵀ G - G (D: the first m = min(n_basis, L) orthonormal DCT-II bases)
// gives
//   loss[b] = sum_k ||R||² / (L K_b),  grad rows (non-own) += -2 R / (L K_b)
// (∂||PG - G||²/∂G = 2 (I - P) G = -2 R since P is a projector). Keyframe rows and padding
// get zero gradient.
//
// Two kernels compute this:
// * `dct_tile_kernel` (the usual shapes: m <= 16, and the residuals of all K keyframes and
//   the gradient rows of a 32-column tile fit in 48 KiB of shared memory, e.g. K = 10,
//   L = 11, N = 196: 39 KiB). One block per (b, 32-column tile): warps build the residuals
//   of different keyframes (lane = column), then each warp adds every window's residual,
//   in keyframe order, to the gradient rows it owns (rows = warp mod 8) and writes them.
//   x is read once where a window covers it, grad written once. Where m <= 4 (the paper's 4
//   bases) a variant keeps 4 coefficients in registers instead of 16, for 5 blocks per SM
//   (opt-in, DIFFKFC_CUDA_DCT_FEW=1). Each block writes its share of the loss to `partial`;
//   `dct_loss_kernel` sums a row's tiles in order.
// * `dct_lean_kernel` (the default where windows have <= 12 rows and N <= 256): the tile
//   kernel's sums in the same order with fewer shared-memory accesses (see there).
// * `dct_kernel` (any size): one block per batch row b, one thread per feature column, the
//   residual per column in the `resid` workspace, the gradient accumulated in `gbuf`.
// Both are deterministic (fixed summation orders, no floating-point atomics).
//
// Keys outside [-1, lengths[b]) are ignored and flagged in *error (bit 1); lengths outside
// [1, N] are clamped and flagged (bit 2). The basis (float64 math) sits in shared memory
// when its L * m entries fit in 40 KiB, else in the caller's global workspace.
#include "common.cuh"
#include "kernels.h"

#include <type_traits>

namespace diffkfc {
namespace cuda {
namespace detail {
namespace {

constexpr int kDctThreads = 256;
constexpr int kChunk = 8;
constexpr size_t kBasisSmemBytes = 40 * 1024;
constexpr int kTileCols = 32;                          // columns per tile: one per lane
constexpr int kTileGroups = kDctThreads / kTileCols;  // warps per block
constexpr size_t kTileSmemBytes = 48 * 1024;           // no opt-in needed

__host__ __device__ constexpr size_t align16(size_t x) { return (x + 15) / 16 * 16; }

constexpr int kTileMaxBasis = 16;                      // n_basis the tiled kernel takes
constexpr int kTileFewBasis = 4;                       // n_basis of the kernel with fewer coefficient registers
constexpr int kTileLoadRows = 12;                      // window rows one warp loads at once (L = 11 at hw 5)

// Resident tile blocks per SM the register budget is set for: unbounded, the compiler took
// 74 registers (3 blocks of 256 threads per SM, where shared memory allows 5 at K = 10,
// N = 196); on sm_90 4 blocks fit 64 registers without spills (on sm_80 the same bound
// spilled 12 bytes, and so did 3: no bound there). float64 keeps no bound.
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ < 900
constexpr int kTileBlocksPerSm = 1;
#else
constexpr int kTileBlocksPerSm = 4;
#endif
// With m <= 4 (the paper's n_basis) the kernel keeps 4 coefficients in registers, not 16:
// bounded to 5 blocks per SM (shared memory allows 5 at K = 10, N = 196), 48 registers and no
// spills on sm_90a (at 4 blocks the compiler spilled 4 bytes). A test of the guess that the
// kernel is bound by the blocks an SM keeps in flight (EARLY at 3 blocks per SM took 0.183 ms,
// the default at 4 0.149). A first version that also summed each gradient row from its
// covering windows as it wrote it (no gradient rows in shared memory) was slower on an H100:
// 0.193 against 0.149 ms at B 512 (benchmarks/RESULTS.md); this one is not yet measured.
constexpr int kTileFewBlocksPerSm = 5;
template <typename T, bool EARLY = false, int MB = kTileMaxBasis>
constexpr int tile_blocks_per_sm() {
  // EARLY's stores before the loads need a few more registers: at 64 they spilled 40 bytes
  return std::is_same<T, double>::value ? 1
         : (MB <= kTileFewBasis && kTileBlocksPerSm > 1) ? kTileFewBlocksPerSm
         : (EARLY && kTileBlocksPerSm > 3 ? 3 : kTileBlocksPerSm);
}

// Shared memory of dct_tile_kernel: residuals [K, lmax, 32] and gradient rows [N, 32] of the
// accumulation type, basis [lmax, mmax], key starts and frames [K] int32 each, the
// row mask [N] bytes (keyframe rows; with EARLY: 1 = some window covers the row, 2 = keyframe row).
__host__ __device__ constexpr size_t tile_res_bytes(int64_t n, int64_t lmax, int64_t k, size_t acc) {
  return align16((static_cast<size_t>(k) * lmax + static_cast<size_t>(n)) * kTileCols * acc);
}
__host__ __device__ constexpr size_t tile_smem_bytes(int64_t n, int64_t lmax, int64_t mmax, int64_t k, size_t acc) {
  return tile_res_bytes(n, lmax, k, acc) + align16(static_cast<size_t>(lmax) * mmax * acc) +
         align16(2 * sizeof(int32_t) * static_cast<size_t>(k)) + align16(static_cast<size_t>(n));
}

template <typename T>
struct DctParams {
  const T* x;
  const int64_t* key_idx;
  const T* key_val;
  const int64_t* lengths;
  acc_t<T>* loss;
  T* grad;
  acc_t<T>* gbuf;
  acc_t<T>* resid;
  uint8_t* keymask;
  int32_t* error;
  int64_t batch;
  int n;
  int d;
  int k;
  int hw;
  int nb;
  int lmax;
  int mmax;
  acc_t<T>* basis_ws;  // [B, lmax, mmax] when the basis does not fit shared memory, else null
  acc_t<T>* partial;   // [B, tiles] loss shares of dct_tile_kernel
  int tiles;
};

// D[r, c] of the length-L orthonormal DCT-II, in float64.
__device__ __forceinline__ double dct_basis(int r, int c, int L) {
  if (c == 0) return sqrt(1.0 / L);
  const int64_t a = ((2 * static_cast<int64_t>(r) + 1) * c) % (4 * static_cast<int64_t>(L));
  return sqrt(2.0 / L) * cospi(static_cast<double>(a) / (2.0 * L));
}

template <typename T>
__global__ void __launch_bounds__(kDctThreads, 1) dct_kernel(const DctParams<T> p) {
  using A = acc_t<T>;
  extern __shared__ __align__(16) unsigned char smem[];
  A* sbasis = reinterpret_cast<A*>(smem);
  __shared__ A red[kDctThreads / 32];
  __shared__ int s_count;

  const int tid = threadIdx.x;
  const int n = p.n, D = p.d, K = p.k, hw = p.hw;
  for (int64_t b = blockIdx.x; b < p.batch; b += gridDim.x) {
    int64_t len64 = p.lengths[b];
    if (len64 < 1 || len64 > n) {
      if (tid == 0) atomicOr(p.error, 2);
      len64 = len64 < 0 ? 0 : (len64 > n ? n : len64);
    }
    const int len = static_cast<int>(len64);
    const int64_t lw = 2 * static_cast<int64_t>(hw) + 1;
    const int L = static_cast<int>(lw < len ? lw : len);
    const int m = p.nb < L ? p.nb : L;
    const int64_t* keys = p.key_idx + b * K;
    uint8_t* km = p.keymask + b * n;

    for (int i = tid; i < n; i += blockDim.x) km[i] = 0;
    if (tid == 0) s_count = 0;
    __syncthreads();
    int mine = 0;
    for (int kk = tid; kk < K; kk += blockDim.x) {
      const int64_t key = keys[kk];
      if (key >= 0 && key < len) {
        km[key] = 1;
        ++mine;
      } else if (key != -1) {
        atomicOr(p.error, 1);
      }
    }
    if (mine) atomicAdd(&s_count, mine);
    A* tab = p.basis_ws != nullptr ? p.basis_ws + b * p.lmax * p.mmax : sbasis;  // [L, m]
    for (int idx = tid; idx < L * m; idx += blockDim.x) tab[idx] = static_cast<A>(dct_basis(idx / m, idx % m, L));
    __syncthreads();  // keymask, s_count and the basis are ready
    const int kb = s_count;
    const A coef = kb > 0 ? A(1) / (static_cast<A>(L) * static_cast<A>(kb)) : A(0);
    auto basis = [&](int r, int c) -> A { return tab[r * m + c]; };

    A sq = A(0);
    for (int d = tid; d < D; d += blockDim.x) {
      A* gcol = p.gbuf + b * n * D + d;  // row r at gcol[r * D]
      for (int i = 0; i < n; ++i) gcol[static_cast<int64_t>(i) * D] = A(0);
      if (kb > 0) {
        A* rcol = p.resid + b * p.lmax * D + d;
        for (int kk = 0; kk < K; ++kk) {
          const int64_t key = keys[kk];
          if (key < 0 || key >= len) continue;
          const int ki = static_cast<int>(key);
          int start = ki - hw > 0 ? ki - hw : 0;
          if (start > len - L) start = len - L;
          const int own = ki - start;
          const T* xcol = p.x + (b * n + start) * D + d;
          const A kv = to_acc(p.key_val[(b * K + kk) * D + d]);
          auto G = [&](int r) -> A { return r == own ? kv : to_acc(xcol[static_cast<int64_t>(r) * D]); };

          for (int r = 0; r < L; ++r) rcol[static_cast<int64_t>(r) * D] = -G(r);
          for (int c0 = 0; c0 < m; c0 += kChunk) {
            A c[kChunk];
#pragma unroll
            for (int e = 0; e < kChunk; ++e) c[e] = A(0);
            for (int r = 0; r < L; ++r) {
              const A g = G(r);
#pragma unroll
              for (int e = 0; e < kChunk; ++e) {
                if (c0 + e < m) c[e] += basis(r, c0 + e) * g;
              }
            }
            for (int r = 0; r < L; ++r) {
              A s = A(0);
#pragma unroll
              for (int e = 0; e < kChunk; ++e) {
                if (c0 + e < m) s += basis(r, c0 + e) * c[e];
              }
              rcol[static_cast<int64_t>(r) * D] += s;
            }
          }
          for (int r = 0; r < L; ++r) {
            const A res = rcol[static_cast<int64_t>(r) * D];
            sq += res * res;
            if (r != own) gcol[static_cast<int64_t>(start + r) * D] += A(-2) * coef * res;
          }
        }
      }
      T* ocol = p.grad + b * n * D + d;
      for (int i = 0; i < n; ++i) {
        const A v = (i < len && km[i] == 0) ? gcol[static_cast<int64_t>(i) * D] : A(0);
        ocol[static_cast<int64_t>(i) * D] = from_acc<T>(v);
      }
    }

    // loss[b] = coef * sum of squared residuals over the block.
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) sq += __shfl_xor_sync(0xffffffffu, sq, o);
    if ((tid & 31) == 0) red[tid >> 5] = sq;
    __syncthreads();
    if (tid == 0) {
      A tot = A(0);
      for (int w = 0; w < static_cast<int>(blockDim.x >> 5); ++w) tot += red[w];
      p.loss[b] = kb > 0 ? coef * tot : A(0);
    }
    __syncthreads();
  }
}

// The shared memory of dct_tile_kernel and dct_lean_kernel, carved as tile_smem_bytes() counts it.
template <typename A>
struct TileSmem {
  A* res;           // [K, lmax, kTileCols] window residuals
  A* acc;           // [n, kTileCols] gradient rows
  A* basis;         // [lmax, mmax]
  int32_t* start;   // [K] window starts
  int32_t* key;     // [K] keyframe rows (-1: none)
  uint8_t* rowmask; // [n] (dct_tile_kernel only)
  __device__ TileSmem(unsigned char* smem, int n, int lmax, int mmax, int k) {
    res = reinterpret_cast<A*>(smem);
    acc = res + static_cast<size_t>(k) * lmax * kTileCols;
    basis = reinterpret_cast<A*>(smem + tile_res_bytes(n, lmax, k, sizeof(A)));
    start = reinterpret_cast<int32_t*>(reinterpret_cast<unsigned char*>(basis) +
                                       align16(static_cast<size_t>(lmax) * mmax * sizeof(A)));
    key = start + k;
    rowmask = reinterpret_cast<uint8_t*>(start) + align16(2 * sizeof(int32_t) * static_cast<size_t>(k));
  }
};

// dct_tile_kernel's and dct_lean_kernel's gradient rows: warp grp adds every window's
// -2 coef R (residuals [K, lmax, kTileCols] in `sres`), in keyframe order, to the rows it owns
// (rows grp, grp + 8, ...; `sacc` [n, kTileCols]).
template <typename A>
__device__ __forceinline__ void add_window_rows(A* sacc, const A* sres, const int32_t* skey, const int32_t* sstart,
                                                int K, int L, int lmax, int grp, int lane, A coef) {
  for (int kk = 0; kk < K; ++kk) {
    const int ki = skey[kk];
    if (ki < 0) continue;
    const int start = sstart[kk];
    const A* rr = sres + static_cast<int64_t>(kk) * lmax * kTileCols + lane;
    for (int r = ((grp - start) % kTileGroups + kTileGroups) % kTileGroups; r < L; r += kTileGroups) {
      sacc[(start + r) * kTileCols + lane] += A(-2) * coef * rr[r * kTileCols];
    }
  }
}

// A block's share of loss[b]: coef times the sum of every thread's `sq` (warps, then the
// warps' sums in order; `red` holds one entry per warp). Every thread of the block calls it.
template <typename A>
__device__ __forceinline__ void write_loss_share(A sq, A* red, A coef, A* out) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) sq += __shfl_xor_sync(0xffffffffu, sq, o);
  if ((threadIdx.x & 31) == 0) red[threadIdx.x >> 5] = sq;
  __syncthreads();
  if (threadIdx.x == 0) {
    A tot = A(0);
    for (int w = 0; w < static_cast<int>(blockDim.x >> 5); ++w) tot += red[w];
    *out = coef * tot;
  }
}

// One block per (b, tile of 32 columns); see the top of the file. EARLY: the gradient rows no
// window covers (and keyframe rows, padding) are written as zeros as soon as the keys are
// known, before the window loads, so those stores overlap the loads' latency; at the end
// only the covered rows are written (same values, same bits).
template <typename T, bool EARLY, int MB>
__global__ void __launch_bounds__(kDctThreads, tile_blocks_per_sm<T, EARLY, MB>()) dct_tile_kernel(const DctParams<T> p) {
  using A = acc_t<T>;
  extern __shared__ __align__(16) unsigned char smem[];
  const int n = p.n, D = p.d, K = p.k, hw = p.hw, lmax = p.lmax;
  const TileSmem<A> sm(smem, n, lmax, p.mmax, K);
  A* const sres = sm.res;
  A* const sacc = sm.acc;
  A* const sbasis = sm.basis;
  int32_t* const sstart = sm.start;
  int32_t* const skey = sm.key;
  uint8_t* const km = sm.rowmask;
  __shared__ A red[kDctThreads / 32];
  __shared__ int s_count;

  const int tid = threadIdx.x;
  const int lane = tid % kTileCols;
  const int grp = tid / kTileCols;
  const int64_t total = p.batch * p.tiles;
  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t b = blk / p.tiles;
    const int tile = static_cast<int>(blk - b * p.tiles);
    const int64_t key0 = tid < K ? p.key_idx[b * K + tid] : -1;  // issued with the length's load
    int64_t len64 = p.lengths[b];
    if (len64 < 1 || len64 > n) {
      if (tid == 0 && tile == 0) atomicOr(p.error, 2);
      len64 = len64 < 0 ? 0 : (len64 > n ? n : len64);
    }
    const int len = static_cast<int>(len64);
    const int64_t lw = 2 * static_cast<int64_t>(hw) + 1;
    const int L = static_cast<int>(lw < len ? lw : len);
    const int m = p.nb < L ? p.nb : L;
    const int64_t* keys = p.key_idx + b * K;
    const int c = tile * kTileCols + lane;
    const bool col_ok = c < D;

    __syncthreads();  // the previous block's shared memory is consumed
    for (int i = tid; i < n; i += blockDim.x) km[i] = 0;
    // warp grp owns gradient rows grp, grp + 8, ... from here to the write-out: no sync needed
    for (int i = grp; i < n; i += kTileGroups) sacc[i * kTileCols + lane] = A(0);
    if (tid == 0) s_count = 0;
    __syncthreads();
    int mine = 0;
    for (int kk = tid; kk < K; kk += blockDim.x) {
      const int64_t key = kk == tid ? key0 : keys[kk];
      if (key >= 0 && key < len) {
        const int ki = static_cast<int>(key);
        int start = ki - hw > 0 ? ki - hw : 0;
        if (start > len - L) start = len - L;
        sstart[kk] = start;
        skey[kk] = ki;
        ++mine;
        if (EARLY) {  // km: 1 = some window covers the row (every writer stores 1), 2 = keyframe row
          for (int r = 0; r < L; ++r) km[start + r] = 1;
        } else {
          km[ki] = 1;
        }
      } else {
        skey[kk] = -1;
        if (key != -1 && tile == 0) atomicOr(p.error, 1);
      }
    }
    if (mine) atomicAdd(&s_count, mine);
    for (int idx = tid; idx < L * m; idx += blockDim.x) sbasis[idx] = static_cast<A>(dct_basis(idx / m, idx % m, L));
    if (EARLY) {
      __syncthreads();  // the coverage marks are in; keyframe rows override them
      for (int kk = tid; kk < K; kk += blockDim.x) {
        if (skey[kk] >= 0) km[skey[kk]] = 2;
      }
    }
    __syncthreads();  // keymask, keys, s_count and the basis are ready
    const int kb = s_count;
    const A coef = kb > 0 ? A(1) / (static_cast<A>(L) * static_cast<A>(kb)) : A(0);
    // a row written from the accumulated window residuals (else zero)
    auto computed = [&](int i) { return i < len && km[i] == (EARLY ? 1 : 0); };
    if (EARLY && col_ok) {
      T* gcol = p.grad + b * n * D + c;
#pragma unroll 1
      for (int i = grp; i < n; i += kTileGroups) {
        if (!computed(i)) gcol[static_cast<int64_t>(i) * D] = from_acc<T>(A(0));
      }
    }

    // Residuals: warp grp takes keyframes grp, grp + 8, ...; lane = column. One read of
    // each window entry: G into shared memory and the m <= 16 coefficients in registers,
    // then R = D (Dᵀ G) - G in place.
    A sq = A(0);
    for (int kk = grp; kk < K; kk += kTileGroups) {
      const int ki = skey[kk];
      if (ki < 0 || !col_ok) continue;
      const int start = sstart[kk];
      const int own = ki - start;
      const T* xcol = p.x + (b * n + start) * D + c;
      const A kv = to_acc(p.key_val[(b * K + kk) * D + c]);
      A* rr = sres + static_cast<int64_t>(kk) * lmax * kTileCols + lane;  // row r at rr[r * kTileCols]
      A cf[MB];
#pragma unroll
      for (int e = 0; e < MB; ++e) cf[e] = A(0);
      // kTileLoadRows rows are loaded before any is used: one load latency per chunk, not per row
      for (int r0 = 0; r0 < L; r0 += kTileLoadRows) {
        A g[kTileLoadRows];
#pragma unroll
        for (int j = 0; j < kTileLoadRows; ++j) {
          const int r = r0 + j;
          g[j] = (r < L && r != own) ? to_acc(xcol[static_cast<int64_t>(r) * D]) : kv;
        }
#pragma unroll
        for (int j = 0; j < kTileLoadRows; ++j) {
          const int r = r0 + j;
          if (r < L) {
            rr[r * kTileCols] = g[j];
#pragma unroll
            for (int e = 0; e < MB; ++e) {
              if (e < m) cf[e] += sbasis[r * m + e] * g[j];
            }
          }
        }
      }
      for (int r = 0; r < L; ++r) {
        A s = A(0);
#pragma unroll
        for (int e = 0; e < MB; ++e) {
          if (e < m) s += sbasis[r * m + e] * cf[e];
        }
        const A res = s - rr[r * kTileCols];
        rr[r * kTileCols] = res;
        sq += res * res;
      }
    }
    __syncthreads();  // every residual of the tile is in shared memory

    if (col_ok) {
      // grad rows: each warp adds, to the rows it owns, every window's residual in keyframe order
      add_window_rows(sacc, sres, skey, sstart, K, L, lmax, grp, lane, coef);
      for (int i = grp; i < n; i += kTileGroups) {  // keyframe rows and padding: 0
        if (EARLY) {
          if (computed(i)) p.grad[(b * n + i) * D + c] = from_acc<T>(sacc[i * kTileCols + lane]);
        } else {
          const A v = computed(i) ? sacc[i * kTileCols + lane] : A(0);
          p.grad[(b * n + i) * D + c] = from_acc<T>(v);
        }
      }
    }

    // This tile's share of loss[b].
    write_loss_share(sq, red, coef, p.partial + blk);
  }
}

// Rows a warp of dct_lean_kernel owns (i = warp + 8 j, j < 32): one mask word per warp.
constexpr int kLeanMaxRows = kTileGroups * 32;

// dct_tile_kernel's sums in the same order (so the same bits), with fewer shared-memory
// accesses per block (the L1/shared pipe serves them and the global accesses alike):
// the whole window (L <= kTileLoadRows) stays in registers from its load to its residual,
// which is stored once; where m == 4 (fp32) a basis row is one 16-byte load; which rows
// a warp writes from the window sums is one ballot (no row mask in shared memory), and
// only covered rows are zeroed and read back; the valid keys are counted by the barrier
// (__syncthreads_count). Takes lmax <= kTileLoadRows, n <= kLeanMaxRows, K <= kDctThreads.
// The default where it applies (DIFFKFC_CUDA_DCT_LEAN=0: dct_tile_kernel): on an H200 at
// B 512, N 196, D 263, K 10, hw 5, m 4 (fp32) 0.092 ms GPU against the tile kernel's 0.150.
template <typename T, int MB>
__global__ void __launch_bounds__(kDctThreads, tile_blocks_per_sm<T, false, MB>()) dct_lean_kernel(const DctParams<T> p) {
  using A = acc_t<T>;
  extern __shared__ __align__(16) unsigned char smem[];
  const int n = p.n, D = p.d, K = p.k, hw = p.hw, lmax = p.lmax;
  const TileSmem<A> sm(smem, n, lmax, p.mmax, K);
  A* const sres = sm.res;
  A* const sacc = sm.acc;
  A* const sbasis = sm.basis;
  int32_t* const sstart = sm.start;
  int32_t* const skey = sm.key;
  __shared__ A red[kDctThreads / 32];

  const int tid = threadIdx.x;
  const int lane = tid % kTileCols;
  const int grp = tid / kTileCols;
  const int64_t total = p.batch * p.tiles;
  for (int64_t blk = blockIdx.x; blk < total; blk += gridDim.x) {
    const int64_t b = blk / p.tiles;
    const int tile = static_cast<int>(blk - b * p.tiles);
    const int64_t key = tid < K ? p.key_idx[b * K + tid] : -1;
    int64_t len64 = p.lengths[b];
    if (len64 < 1 || len64 > n) {
      if (tid == 0 && tile == 0) atomicOr(p.error, 2);
      len64 = len64 < 0 ? 0 : (len64 > n ? n : len64);
    }
    const int len = static_cast<int>(len64);
    const int64_t lw = 2 * static_cast<int64_t>(hw) + 1;
    const int L = static_cast<int>(lw < len ? lw : len);
    const int m = p.nb < L ? p.nb : L;
    const int c = tile * kTileCols + lane;
    const bool col_ok = c < D;

    __syncthreads();  // the previous block's shared memory is consumed
    int mine = 0;
    if (tid < K) {
      if (key >= 0 && key < len) {
        const int ki = static_cast<int>(key);
        int start = ki - hw > 0 ? ki - hw : 0;
        if (start > len - L) start = len - L;
        sstart[tid] = start;
        skey[tid] = ki;
        mine = 1;
      } else {
        skey[tid] = -1;
        if (key != -1 && tile == 0) atomicOr(p.error, 1);
      }
    }
    for (int idx = tid; idx < L * m; idx += blockDim.x) sbasis[idx] = static_cast<A>(dct_basis(idx / m, idx % m, L));
    const int kb = __syncthreads_count(mine);  // keys, starts and the basis are ready
    const A coef = kb > 0 ? A(1) / (static_cast<A>(L) * static_cast<A>(kb)) : A(0);

    // The rows of this warp (i = grp + 8 j, lane j decides row j): covered by a window
    // (zeroed, then summed), and of those the ones written from the sums (not a keyframe
    // row, not padding; the others are written as zeros).
    const int my_row = grp + kTileGroups * lane;
    bool cov = false, keyrow = false;
    for (int kk = 0; kk < K; ++kk) {
      const int ki = skey[kk];
      if (ki < 0) continue;
      const int s = sstart[kk];
      cov = cov || (my_row >= s && my_row < s + L);
      keyrow = keyrow || my_row == ki;
    }
    const unsigned covered = __ballot_sync(0xffffffffu, cov);
    const unsigned written = __ballot_sync(0xffffffffu, cov && !keyrow && my_row < len);
    const int rows_w = n > grp ? (n - grp + kTileGroups - 1) / kTileGroups : 0;
    for (int j = 0; j < rows_w; ++j) {
      if ((covered >> j) & 1u) sacc[(grp + kTileGroups * j) * kTileCols + lane] = A(0);
    }

    // A basis row of the window: bj[e] = D[j, e] for e < m.
    auto basis_row = [&](int j, A(&bj)[MB]) {
      if constexpr (MB == 4 && std::is_same<A, float>::value) {
        if (m == 4) {
          const float4 v = reinterpret_cast<const float4*>(sbasis)[j];
          bj[0] = v.x;
          bj[1] = v.y;
          bj[2] = v.z;
          bj[3] = v.w;
          return;
        }
      }
#pragma unroll
      for (int e = 0; e < MB; ++e) bj[e] = e < m ? sbasis[j * m + e] : A(0);
    };

    // Residuals: warp grp takes keyframes grp, grp + 8, ...; lane = column.
    A sq = A(0);
    for (int kk = grp; kk < K; kk += kTileGroups) {
      const int ki = skey[kk];
      if (ki < 0 || !col_ok) continue;
      const int start = sstart[kk];
      const int own = ki - start;
      const T* xcol = p.x + (b * n + start) * D + c;
      const A kv = to_acc(p.key_val[(b * K + kk) * D + c]);
      A g[kTileLoadRows];
#pragma unroll
      for (int j = 0; j < kTileLoadRows; ++j) {
        g[j] = (j < L && j != own) ? to_acc(xcol[static_cast<int64_t>(j) * D]) : kv;
      }
      A cf[MB];
#pragma unroll
      for (int e = 0; e < MB; ++e) cf[e] = A(0);
#pragma unroll
      for (int j = 0; j < kTileLoadRows; ++j) {
        if (j < L) {
          A bj[MB];
          basis_row(j, bj);
#pragma unroll
          for (int e = 0; e < MB; ++e) {
            if (e < m) cf[e] += bj[e] * g[j];
          }
        }
      }
      A* rr = sres + static_cast<int64_t>(kk) * lmax * kTileCols + lane;  // row r at rr[r * kTileCols]
#pragma unroll
      for (int j = 0; j < kTileLoadRows; ++j) {
        if (j < L) {
          A bj[MB];
          basis_row(j, bj);
          A s = A(0);
#pragma unroll
          for (int e = 0; e < MB; ++e) {
            if (e < m) s += bj[e] * cf[e];
          }
          const A res = s - g[j];
          rr[j * kTileCols] = res;
          sq += res * res;
        }
      }
    }
    __syncthreads();  // every residual of the tile is in shared memory

    if (col_ok) {
      add_window_rows(sacc, sres, skey, sstart, K, L, lmax, grp, lane, coef);
      T* gcol = p.grad + b * n * D + c;
      for (int j = 0; j < rows_w; ++j) {
        const int i = grp + kTileGroups * j;
        const A v = ((written >> j) & 1u) ? sacc[i * kTileCols + lane] : A(0);
        gcol[static_cast<int64_t>(i) * D] = from_acc<T>(v);
      }
    }

    write_loss_share(sq, red, coef, p.partial + blk);
  }
}

// loss[b] = the sum of its tiles' shares, in tile order.
template <typename A>
__global__ void dct_loss_kernel(const A* partial, A* loss, int64_t batch, int tiles) {
  for (int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; b < batch;
       b += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    A tot = A(0);
    for (int t = 0; t < tiles; ++t) tot += partial[b * tiles + t];
    loss[b] = tot;
  }
}

template <typename T>
cudaError_t launch_dct(const DctArgs& a, cudaStream_t stream) {
  using A = acc_t<T>;
  DctParams<T> p;
  p.x = static_cast<const T*>(a.x);
  p.key_idx = a.key_idx;
  p.key_val = static_cast<const T*>(a.key_val);
  p.lengths = a.lengths;
  p.loss = static_cast<A*>(a.loss);
  p.grad = static_cast<T*>(a.grad);
  p.gbuf = static_cast<A*>(a.gbuf);
  p.resid = static_cast<A*>(a.resid);
  p.keymask = a.keymask;
  p.error = a.error;
  p.batch = a.batch;
  p.n = static_cast<int>(a.n);
  p.d = static_cast<int>(a.dim);
  p.k = static_cast<int>(a.keys);
  p.hw = static_cast<int>(a.half_window < a.n ? a.half_window : a.n);
  p.nb = static_cast<int>(a.n_basis < a.n ? a.n_basis : a.n);
  p.lmax = static_cast<int>(dct_resid_rows(a.n, a.half_window));
  p.mmax = p.nb < p.lmax ? p.nb : p.lmax;
  p.partial = static_cast<A*>(a.partial);
  p.tiles = static_cast<int>((a.dim + kTileCols - 1) / kTileCols);
  if (a.partial != nullptr) {
    if (!dct_tiled(a.n, a.keys, a.half_window, a.n_basis, sizeof(A) == 8 ? DType::kFloat64 : DType::kFloat32)) {
      return cudaErrorInvalidValue;
    }
    if (p.tiles > 0) {
      const bool few = !a.early_zero && a.few_basis && p.mmax <= kTileFewBasis;
      const bool lean = !a.early_zero && a.lean && p.lmax <= kTileLoadRows && p.n <= kLeanMaxRows &&
                        p.k <= kDctThreads;
      const size_t smem = tile_smem_bytes(p.n, p.lmax, p.mmax, p.k, sizeof(A));
      const unsigned grid = grid_for(p.batch * p.tiles);
      if (lean && p.mmax <= kTileFewBasis) {
        dct_lean_kernel<T, kTileFewBasis><<<grid, kDctThreads, smem, stream>>>(p);
      } else if (lean) {
        dct_lean_kernel<T, kTileMaxBasis><<<grid, kDctThreads, smem, stream>>>(p);
      } else if (a.early_zero) {
        dct_tile_kernel<T, true, kTileMaxBasis><<<grid, kDctThreads, smem, stream>>>(p);
      } else if (few) {
        dct_tile_kernel<T, false, kTileFewBasis><<<grid, kDctThreads, smem, stream>>>(p);
      } else {
        dct_tile_kernel<T, false, kTileMaxBasis><<<grid, kDctThreads, smem, stream>>>(p);
      }
      cudaError_t err = cudaGetLastError();
      if (err != cudaSuccess) return err;
    }
    const int64_t blocks = (a.batch + kDctThreads - 1) / kDctThreads;
    dct_loss_kernel<A><<<grid_for(blocks), kDctThreads, 0, stream>>>(p.partial, p.loss, p.batch, p.tiles);
    return cudaGetLastError();
  }
  const int64_t need = dct_basis_entries(a.n, a.half_window, a.n_basis);
  const bool fits = need * static_cast<int64_t>(sizeof(A)) <= static_cast<int64_t>(kBasisSmemBytes);
  if (!fits && a.basis_ws == nullptr) return cudaErrorInvalidValue;
  p.basis_ws = fits ? nullptr : static_cast<A*>(a.basis_ws);
  const size_t smem = fits ? static_cast<size_t>(need) * sizeof(A) : 0;
  dct_kernel<T><<<grid_for(a.batch), kDctThreads, smem, stream>>>(p);
  return cudaGetLastError();
}

}  // namespace
}  // namespace detail

int64_t dct_resid_rows(int64_t n, int64_t half_window) {
  const int64_t hw = half_window < n ? half_window : n;
  const int64_t lw = 2 * hw + 1;
  return lw < n ? lw : n;
}

int64_t dct_basis_entries(int64_t n, int64_t half_window, int64_t n_basis) {
  const int64_t lmax = dct_resid_rows(n, half_window);
  return lmax * (n_basis < lmax ? n_basis : lmax);
}

bool dct_tiled(int64_t n, int64_t keys, int64_t half_window, int64_t n_basis, DType dtype) {
  if (n < 0 || keys < 0 || half_window < 0 || n_basis < 1 || n > (int64_t{1} << 20) || keys > (int64_t{1} << 20)) {
    return false;
  }
  const int64_t lmax = dct_resid_rows(n, half_window);
  const int64_t mmax = n_basis < lmax ? n_basis : lmax;
  const size_t acc = dtype == DType::kFloat64 ? 8 : 4;
  return mmax <= detail::kTileMaxBasis && detail::tile_smem_bytes(n, lmax, mmax, keys, acc) <= detail::kTileSmemBytes;
}

int64_t dct_partial_entries(int64_t batch, int64_t dim) {
  const int64_t tiles = (dim + detail::kTileCols - 1) / detail::kTileCols;
  return batch * (tiles > 0 ? tiles : 1);
}

int64_t dct_basis_workspace(int64_t batch, int64_t n, int64_t half_window, int64_t n_basis, DType dtype) {
  const int64_t elem = dtype == DType::kFloat64 ? 8 : 4;
  const int64_t need = dct_basis_entries(n, half_window, n_basis);
  return need * elem <= static_cast<int64_t>(detail::kBasisSmemBytes) ? 0 : batch * need;
}

cudaError_t dct_smoothness(const DctArgs& a, DType dtype, cudaStream_t stream) {
  if (a.batch < 0 || a.n < 0 || a.n >= (1LL << 30) || a.dim < 0 || a.dim >= 2147483647LL || a.keys < 0 ||
      a.keys >= 2147483647LL || a.half_window < 0 || a.n_basis < 1) {
    return cudaErrorInvalidValue;
  }
  if (a.batch == 0) return cudaSuccess;
  switch (dtype) {
    case DType::kFloat32:
      return detail::launch_dct<float>(a, stream);
    case DType::kFloat16:
      return detail::launch_dct<__half>(a, stream);
    case DType::kBFloat16:
      return detail::launch_dct<__nv_bfloat16>(a, stream);
    case DType::kFloat64:
      return detail::launch_dct<double>(a, stream);
  }
  return cudaErrorInvalidValue;
}

}  // namespace cuda
}  // namespace diffkfc
