// Valid-token dilation (SPEC 2.2): out[b, i] = any(valid[b, j] for |i - j| <= w) & pad[b, i].
//
// One block per batch row: a block-wide scan writes the prefix counts of valid tokens
// (cnt[i] = #valid before i) into the caller's workspace, then every position answers
// from two counts, cnt[min(N, i+w+1)] > cnt[max(0, i-w)]: O(N) per row for any window.
#include "common.cuh"
#include "kernels.h"

namespace diffkfc {
namespace cuda {
namespace detail {
namespace {

constexpr int kDilateThreads = 256;

__global__ void __launch_bounds__(kDilateThreads)
    dilate_kernel(const uint8_t* __restrict__ valid, const uint8_t* __restrict__ pad, uint8_t* __restrict__ out,
                  int32_t* __restrict__ cnt_ws, int64_t batch, int n, int w) {
  for (int64_t b = blockIdx.x; b < batch; b += gridDim.x) {
    int32_t* cnt = cnt_ws + b * (n + 1);
    row_scan(valid + b * n, n, cnt, nullptr);  // ends with a barrier: cnt is visible
    for (int i = threadIdx.x; i < n; i += blockDim.x) {
      const int lo = i - w > 0 ? i - w : 0;
      const int64_t h = static_cast<int64_t>(i) + w + 1;
      const int hi = h < n ? static_cast<int>(h) : n;
      const bool any = cnt[hi] > cnt[lo];
      const bool keep = pad == nullptr || pad[b * n + i] != 0;
      out[b * n + i] = static_cast<uint8_t>(any && keep);
    }
    __syncthreads();  // before the next row's scan reuses the shared scratch
  }
}

}  // namespace
}  // namespace detail

cudaError_t dilate_mask(const uint8_t* valid, const uint8_t* pad, uint8_t* out, int32_t* cnt, int64_t batch,
                        int64_t n, int64_t window, cudaStream_t stream) {
  if (batch < 0 || n < 0 || n >= 2147483647LL || window < 0) return cudaErrorInvalidValue;
  if (batch == 0 || n == 0) return cudaSuccess;
  const int w = static_cast<int>(window < n ? window : n);
  detail::dilate_kernel<<<detail::grid_for(batch), detail::kDilateThreads, 0, stream>>>(
      valid, pad, out, cnt, batch, static_cast<int>(n), w);
  return cudaGetLastError();
}

}  // namespace cuda
}  // namespace diffkfc
