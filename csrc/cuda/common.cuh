// Device helpers shared by the diffkfc CUDA kernels. CUDA headers only (no torch).
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <cstdint>

namespace diffkfc {
namespace cuda {
namespace detail {

// Accumulation type: float32 for the 16/32-bit types, float64 for float64.
template <typename T>
struct AccT {
  using type = float;
};
template <>
struct AccT<double> {
  using type = double;
};
template <typename T>
using acc_t = typename AccT<T>::type;

__device__ __forceinline__ float to_acc(float x) { return x; }
__device__ __forceinline__ double to_acc(double x) { return x; }
__device__ __forceinline__ float to_acc(__half x) { return __half2float(x); }
__device__ __forceinline__ float to_acc(__nv_bfloat16 x) { return __bfloat162float(x); }

template <typename T>
__device__ __forceinline__ T from_acc(acc_t<T> x);
template <>
__device__ __forceinline__ float from_acc<float>(float x) {
  return x;
}
template <>
__device__ __forceinline__ double from_acc<double>(double x) {
  return x;
}
template <>
__device__ __forceinline__ __half from_acc<__half>(float x) {
  return __float2half_rn(x);
}
template <>
__device__ __forceinline__ __nv_bfloat16 from_acc<__nv_bfloat16>(float x) {
  return __float2bfloat16_rn(x);
}

__device__ __forceinline__ float fexp2(float x) { return exp2f(x); }
__device__ __forceinline__ double fexp2(double x) { return exp2(x); }
__device__ __forceinline__ float flog2(float x) { return log2f(x); }
__device__ __forceinline__ double flog2(double x) { return log2(x); }
__device__ __forceinline__ float fmaxa(float a, float b) { return fmaxf(a, b); }
__device__ __forceinline__ double fmaxa(double a, double b) { return fmax(a, b); }

template <typename A>
__device__ __forceinline__ A neg_inf() {
  return -static_cast<A>(INFINITY);
}

constexpr double kLog2e = 1.4426950408889634073599246810019;
constexpr double kLn2 = 0.69314718055994530941723212145818;

// Lanes of the G-thread group (G a power of two <= 32, aligned in the warp) of this lane.
template <int G>
__device__ __forceinline__ unsigned group_mask() {
  static_assert(G >= 1 && G <= 32 && (G & (G - 1)) == 0, "group size must be a power of two <= 32");
  if constexpr (G == 32) {
    return 0xffffffffu;
  } else {
    const unsigned lane = threadIdx.x & 31u;
    return ((1u << G) - 1u) << (lane & ~static_cast<unsigned>(G - 1));
  }
}

// Sum over the G-thread group; every member gets the total. All members must call it
// together (they share one control flow).
template <int G, typename A>
__device__ __forceinline__ A group_sum(A x, unsigned mask) {
#pragma unroll
  for (int o = G / 2; o > 0; o >>= 1) x += __shfl_xor_sync(mask, x, o, G);
  return x;
}

// Two independent group sums, interleaved.
template <int G, typename A>
__device__ __forceinline__ void group_sum2(A& x, A& y, unsigned mask) {
#pragma unroll
  for (int o = G / 2; o > 0; o >>= 1) {
    const A xo = __shfl_xor_sync(mask, x, o, G);
    const A yo = __shfl_xor_sync(mask, y, o, G);
    x += xo;
    y += yo;
  }
}

// Block-wide exclusive scan of one row of bool bytes, by the whole block (blockDim.x a
// multiple of 32, at most 1024; every thread must call it):
//   cnt[i] = #{ j < i : valid[j] } for i in [0, n], and pos[cnt[i]] = i for valid i
//   (pos may be null). On return cnt / pos are written and visible to the block.
__device__ __forceinline__ void row_scan(const uint8_t* __restrict__ valid, int n, int32_t* __restrict__ cnt,
                                         int32_t* __restrict__ pos) {
  __shared__ int32_t warp_off[32];
  __shared__ int32_t chunk_total;
  __shared__ int32_t carry;
  const int tid = threadIdx.x;
  const int lane = tid & 31;
  const int wid = tid >> 5;
  const int nwarps = blockDim.x >> 5;
  if (tid == 0) carry = 0;
  __syncthreads();
  for (int s = 0; s < n; s += blockDim.x) {
    const int i = s + tid;
    const bool f = i < n && valid[i] != 0;
    const unsigned bal = __ballot_sync(0xffffffffu, f);
    const int before = __popc(bal & ((1u << lane) - 1u));
    if (lane == 0) warp_off[wid] = __popc(bal);
    __syncthreads();
    if (wid == 0) {
      const int own = lane < nwarps ? warp_off[lane] : 0;
      int incl = own;
#pragma unroll
      for (int o = 1; o < 32; o <<= 1) {
        const int y = __shfl_up_sync(0xffffffffu, incl, o);
        if (lane >= o) incl += y;
      }
      if (lane < nwarps) warp_off[lane] = incl - own;
      if (lane == 31) chunk_total = incl;
    }
    __syncthreads();
    const int base = carry + warp_off[wid] + before;
    if (i < n) {
      cnt[i] = base;
      if (f && pos != nullptr) pos[base] = i;
    }
    __syncthreads();
    if (tid == 0) carry += chunk_total;
    __syncthreads();
  }
  if (tid == 0) cnt[n] = carry;
  __syncthreads();
}

// Grid size for a grid-stride loop over `total` blocks.
inline unsigned grid_for(int64_t total) {
  const int64_t cap = 2147483647LL;
  return static_cast<unsigned>(total < 1 ? 1 : (total > cap ? cap : total));
}

}  // namespace detail
}  // namespace cuda
}  // namespace diffkfc
