// Launchers of the diffkfc CUDA kernels (csrc/cuda/*.cu).
//
// Plain C++: no torch, only the CUDA runtime API types. Every launcher takes raw device
// pointers to contiguous row-major buffers, sizes and a stream, launches on that stream
// and returns cudaGetLastError() (cudaErrorInvalidValue for a configuration the kernels
// do not cover; the torch glue in ops_cuda.cpp checks those cases first with a clear
// message). Workspace buffers are allocated by the caller; their sizes are given below.
#pragma once

#include <cuda_runtime_api.h>

#include <cstdint>

namespace diffkfc {
namespace cuda {

// Element type of the float tensors (q/k/v/out/grad, x/key_val/grad).
enum class DType : int { kFloat32 = 0, kFloat16 = 1, kBFloat16 = 2, kFloat64 = 3 };

// Largest head size the attention kernels take (generic path).
constexpr int kDmaMaxHeadDim = 256;

// ----------------------------------------------------------------------------- DMA
// Dilated mask attention (SPEC 2.1). Query i of row b attends key j iff valid[b, j] and
// |i - j| <= window. q, k, v, out, grad_*: [B, H, N, Dh]; valid: [B, N] (bool bytes);
// lse: [B, H, N] float32, natural-log log-sum-exp of the scaled scores, -inf where a
// query has no key (its out / grads are 0).
//
// Workspace (int32): cnt [B, N + 1] (prefix counts of valid keys) and pos [B, N]
// (positions of the valid keys, compacted). Backward also needs delta [B, H, N] of the
// accumulation type (float64 for kFloat64, float32 otherwise).
struct DmaForwardArgs {
  const void* q;
  const void* k;
  const void* v;
  const uint8_t* valid;
  void* out;
  float* lse;
  int32_t* cnt;  // workspace [B, N + 1]
  int32_t* pos;  // workspace [B, N]
  int64_t batch;
  int64_t heads;
  int64_t n;       // < 2^31 - 1
  int64_t head_dim;  // 1 .. kDmaMaxHeadDim
  int64_t window;  // >= 0; values >= N are treated as N
  double scale;
  // The LOCAL kernels where they apply (narrow windows): each block compacts its band's
  // valid keys from `valid` itself; cnt / pos are then not written.
  bool local = false;
  bool fwd_sparse = false;  // N <= 256, Dh 32/64/128, w <= 32: the SPARSE forward kernel (whole-row compaction)
};

struct DmaBackwardArgs {
  const void* grad_out;
  const void* q;
  const void* k;
  const void* v;
  const uint8_t* valid;
  const void* out;
  const float* lse;
  void* grad_q;
  void* grad_k;
  void* grad_v;
  int32_t* cnt;  // workspace [B, N + 1]
  int32_t* pos;  // workspace [B, N]
  void* delta;   // workspace [B, H, N] (float32, or float64 for kFloat64)
  int64_t batch;
  int64_t heads;
  int64_t n;
  int64_t head_dim;
  int64_t window;
  double scale;
  bool local = false;  // as DmaForwardArgs::local
  bool dq_overlap = false;  // LOCAL dq kernel: the first key tile's copy overlaps the row loads
  bool dkdv_skip = false;   // dk / dv kernel: only the query rows with a key copied and visited
  bool bwd_sparse = false;  // N <= 256, Dh 32/64/128, w <= 32: the SPARSE dq and dk / dv kernels (whole-row compaction)
};

cudaError_t dma_forward(const DmaForwardArgs& args, DType dtype, cudaStream_t stream);
cudaError_t dma_backward(const DmaBackwardArgs& args, DType dtype, cudaStream_t stream);

// ----------------------------------------------------------------------------- dilation
// out[b, i] = any(valid[b, j] for |i - j| <= window) & pad[b, i] (SPEC 2.2). Bool bytes
// [B, N]; pad may be null. Workspace cnt: int32 [B, N + 1].
cudaError_t dilate_mask(const uint8_t* valid, const uint8_t* pad, uint8_t* out, int32_t* cnt, int64_t batch,
                        int64_t n, int64_t window, cudaStream_t stream);

// ----------------------------------------------------------------------------- DCT
// DCT smoothness loss and gradient (SPEC 2.3). x, key_val, grad in `dtype`; loss [B] in
// the accumulation type (float64 for kFloat64, float32 otherwise).
//
// Two kernels (dct_kernel.cu): the tiled one where dct_tiled(...) is true (pass
// `partial`, dct_partial_entries(...) entries of the accumulation type; gbuf, resid,
// keymask, basis unused and may be null), else the column one (partial null).
// Workspace, all owned by the caller:
//   partial [B, ceil(D / 32)] loss shares (tiled kernel)
//   gbuf    [B, N, D] accumulation type; may alias `grad` when dtype is kFloat32/kFloat64
//   resid   [B, Lmax, D] accumulation type, Lmax = min(N, 2 * min(half_window, N) + 1)
//   keymask [B, N] bytes
//   basis   dct_basis_workspace(...) entries of the accumulation type (0: none needed,
//           the DCT basis fits in shared memory; may then be null)
//   error   one int32, zero on entry; the kernel ORs in 1 for a key_idx outside
//           [-1, lengths[b]) (such a key is then ignored) and 2 for lengths[b] outside
//           [1, N] (clamped to [0, N]).
struct DctArgs {
  const void* x;
  const int64_t* key_idx;
  const void* key_val;
  const int64_t* lengths;
  void* loss;
  void* grad;
  void* gbuf;
  void* resid;
  uint8_t* keymask;
  void* basis_ws;
  void* partial;
  int32_t* error;
  int64_t batch;
  int64_t n;
  int64_t dim;
  int64_t keys;
  int64_t half_window;
  int64_t n_basis;
  bool early_zero = false;  // tiled kernel: zero rows written before the window loads
  bool few_basis = false;   // tiled kernel: the 4-coefficient kernel where m <= 4
  bool lean = false;        // the tiled kernel with fewer shared-memory accesses (dct_lean_kernel)
};

int64_t dct_resid_rows(int64_t n, int64_t half_window);
int64_t dct_basis_entries(int64_t n, int64_t half_window, int64_t n_basis);
bool dct_tiled(int64_t n, int64_t keys, int64_t half_window, int64_t n_basis, DType dtype);
int64_t dct_partial_entries(int64_t batch, int64_t dim);
int64_t dct_basis_workspace(int64_t batch, int64_t n, int64_t half_window, int64_t n_basis, DType dtype);
cudaError_t dct_smoothness(const DctArgs& args, DType dtype, cudaStream_t stream);

}  // namespace cuda
}  // namespace diffkfc
