// DCT smoothness loss and gradient (SPEC 2.3, paper Eq. 4).
//
// One block per batch row b (grid-stride), one thread per feature column d. For every
// keyframe (b, k) at frame i the window of L = min(lengths[b], 2 * half_window + 1)
// frames around i, shifted inward, gives G (L x D) with row i replaced by key_val[b, k];
// the residual R = D Dᵀ G - G (D: the first m = min(n_basis, L) orthonormal DCT-II bases)
// is built per column in `resid` (coefficients in registers, m in chunks of 8), then
//   loss[b] = sum_k ||R||² / (L K_b),  grad rows (non-own) += -2 R / (L K_b)
// (∂||PG - G||²/∂G = 2 (I - P) G = -2 R since P is a projector). Every update of a column
// comes from its one thread, in keyframe order, so the result is deterministic and needs
// no atomics. Last, the column is written out with zeros on keyframe rows and padding.
//
// Keys outside [-1, lengths[b]) are ignored and flagged in *error (bit 1); lengths outside
// [1, N] are clamped and flagged (bit 2). The basis (float64 math) sits in shared memory
// when its L * m entries fit in 40 KiB, else in the caller's global workspace.
#include "common.cuh"
#include "kernels.h"

namespace diffkfc {
namespace cuda {
namespace detail {
namespace {

constexpr int kDctThreads = 256;
constexpr int kChunk = 8;
constexpr size_t kBasisSmemBytes = 40 * 1024;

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
