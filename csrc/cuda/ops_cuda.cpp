// CUDA implementations of the diffkfc ops: torch glue around the kernels of
// csrc/cuda/*.cu (declared in kernels.h). Checks the arguments (csrc/checks.h), makes the
// inputs contiguous, allocates outputs and workspaces, sets the device guard, launches
// on the current stream and checks the launch.
//
// Only c10/cuda headers are used (not ATen/cuda/CUDAContext.h, which pulls in the
// cuBLAS / cuSPARSE headers); c10::cuda::getCurrentCUDAStream is what
// at::cuda::getCurrentCUDAStream forwards to.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGraphsC10Utils.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <optional>
#include <tuple>

#include "../checks.h"
#include "kernels.h"

namespace diffkfc {
namespace {

namespace kc = ::diffkfc::cuda;

kc::DType kernel_dtype(at::ScalarType t, const char* op) {
  switch (t) {
    case at::kFloat:
      return kc::DType::kFloat32;
    case at::kHalf:
      return kc::DType::kFloat16;
    case at::kBFloat16:
      return kc::DType::kBFloat16;
    case at::kDouble:
      return kc::DType::kFloat64;
    default:
      TORCH_CHECK(false, op, " (cuda): expected float32, float16, bfloat16 or float64 tensors, got ", t);
  }
}

// Accumulation dtype of the kernels for inputs of dtype t.
at::ScalarType acc_dtype(at::ScalarType t) { return t == at::kDouble ? at::kDouble : at::kFloat; }

void check_launch(cudaError_t err, const char* op) {
  TORCH_CHECK(err == cudaSuccess, op, " (cuda): kernel launch failed: ", cudaGetErrorString(err));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

const uint8_t* bool_ptr(const at::Tensor& t) { return reinterpret_cast<const uint8_t*>(t.data_ptr<bool>()); }

void check_dma_cuda(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& valid,
                    int64_t window) {
  check_dma_inputs(q, k, v, valid, window);
  const auto t = q.scalar_type();
  TORCH_CHECK(t == at::kFloat || t == at::kDouble || t == at::kHalf || t == at::kBFloat16,
              "dilated_mask_attention: q must be float32/float16/bfloat16/float64, got ", t);
  TORCH_CHECK(q.is_cuda(), "dilated_mask_attention: the CUDA kernel got q on ", q.device());
  TORCH_CHECK(q.size(3) >= 1 && q.size(3) <= kc::kDmaMaxHeadDim,
              "dilated_mask_attention (cuda): head size Dh must lie in [1, ", kc::kDmaMaxHeadDim, "], got ", q.size(3));
  TORCH_CHECK(q.size(2) < std::numeric_limits<int32_t>::max(),
              "dilated_mask_attention (cuda): sequence length N must be < 2^31 - 1, got ", q.size(2));
}

// A kernel variant's environment switch: on by default (`default_on`) unless set to "0", or
// off by default unless set to "1".
bool env_switch(const char* name, bool default_on) {
  const char* v = std::getenv(name);
  if (v == nullptr) return default_on;
  return default_on ? std::strcmp(v, "0") != 0 : std::strcmp(v, "1") == 0;
}

// The LOCAL DMA kernels for narrow windows (each block compacts its band's valid keys itself;
// csrc/cuda/dma_kernel.cu), on by default: on an H200 (2026-12-17, B 128 H 8 N 196 Dh 64 bf16,
// 5 % valid) 2-4 % faster than the scan-based kernels at windows 2 and 8, forward and backward,
// with bit-identical outputs. DIFFKFC_CUDA_DMA_LOCAL=0 runs the scan-based kernels.
bool dma_local_requested() {
  return env_switch("DIFFKFC_CUDA_DMA_LOCAL", true);
}

// The tiled DCT kernel's early zero rows (csrc/cuda/dct_kernel.cu, EARLY): opt-in with
// DIFFKFC_CUDA_DCT_EARLY=1; same outputs, bit for bit. Measured slower on an H200 (2026-12-17:
// 0.183 against 0.149 ms GPU at B 512; benchmarks/RESULTS.md), so off by default.
bool dct_early_requested() {
  return env_switch("DIFFKFC_CUDA_DCT_EARLY", false);
}

// The tiled DCT kernel with 4 coefficient registers where m <= 4 (csrc/cuda/dct_kernel.cu,
// kTileFewBasis; the paper's 4 bases): 48 registers and 5 blocks per SM on sm_90 against 64
// and 4; the same sums in the same order, bit for bit. Opt-in with DIFFKFC_CUDA_DCT_FEW=1
// (a first version, which also summed each gradient row as it wrote it, was slower on an
// H100: 0.193 against 0.149 ms GPU at B 512; this one took 0.101 against 0.150 on an H200,
// and the lean kernel, the default, 0.092; benchmarks/RESULTS.md). Only with
// DIFFKFC_CUDA_DCT_LEAN=0 (the lean kernel has its own 4-coefficient form).
bool dct_few_requested() {
  return env_switch("DIFFKFC_CUDA_DCT_FEW", false);
}

// The tiled DCT kernel with fewer shared-memory accesses per block (csrc/cuda/dct_kernel.cu,
// dct_lean_kernel: the window kept in registers, 16-byte basis rows, the written rows from
// one ballot); the same sums in the same order, bit for bit. The default where it applies
// (windows of <= 12 rows, N <= 256) since it measured faster on an H200 (2026-12-17: 0.092
// against 0.150 ms GPU at B 512; benchmarks/RESULTS.md); DIFFKFC_CUDA_DCT_LEAN=0 turns it off.
bool dct_lean_requested() {
  return env_switch("DIFFKFC_CUDA_DCT_LEAN", true);
}

// The LOCAL dq kernel's overlapped first key tile (csrc/cuda/dma_kernel.cu, OVERLAP): opt-in
// with DIFFKFC_CUDA_DQ_OVERLAP=1; same outputs, bit for bit. No faster on an H200 (2026-12-17:
// 0.174 / 0.218 ms forward + backward at windows 2 / 8, as without), so off by default.
bool dq_overlap_requested() {
  return env_switch("DIFFKFC_CUDA_DQ_OVERLAP", false);
}

// The dk / dv kernel's skipped rows of queries with no key (csrc/cuda/dma_kernel.cu, SKIP): opt-in
// with DIFFKFC_CUDA_DKDV_SKIP=1 until measured on a GPU; same outputs, bit for bit.
bool dkdv_skip_requested() {
  return env_switch("DIFFKFC_CUDA_DKDV_SKIP", false);
}

// The SPARSE backward kernels (csrc/cuda/dma_kernel.cu; N <= 256, Dh 32 / 64 / 128, w <= 32):
// same outputs, bit for bit. The default since they measured faster on an H100 at every narrow
// case timed (2026-12-22, B 128 H 8 N 196 bf16, forward + backward GPU ms: w 2 at 5 / 50 / 100 %
// valid 0.117 / 0.196 / 0.235 against 0.181 / 0.256 / 0.281; w 8 0.150 / 0.287 / 0.425 against
// 0.222 / 0.352 / 0.423; benchmarks/RESULTS.md); DIFFKFC_CUDA_BWD_SPARSE=0 turns them off.
bool bwd_sparse_requested() {
  return env_switch("DIFFKFC_CUDA_BWD_SPARSE", true);
}

// The SPARSE forward kernel (csrc/cuda/dma_kernel.cu, dma_fwd_sparse_kernel; the backward's
// layout, with the tile kernel's loop over dense rows in bf16 / fp16): same outputs, bit for bit.
// The default since it measured faster on an H100 where the keyframe tokens are sparse and within
// 2-3 % over dense rows (2026-12-23, B 128 H 8 N 196 bf16, forward GPU ms: w 2 at 5 / 50 / 100 %
// valid 0.0315 / 0.0659 / 0.0755 against 0.0381 / 0.0641 / 0.0739; w 8 0.0425 / 0.0872 / 0.1197
// against 0.0466 / 0.0846 / 0.1167; benchmarks/RESULTS.md); DIFFKFC_CUDA_FWD_SPARSE=0 turns it off.
bool fwd_sparse_requested() {
  return env_switch("DIFFKFC_CUDA_FWD_SPARSE", true);
}

// int32 workspace: cnt [B, N + 1] then pos [B, N].
at::Tensor dma_workspace(const at::Tensor& q) {
  const int64_t b = q.size(0), n = q.size(2);
  return at::empty({b * (n + 1) + b * n}, q.options().dtype(at::kInt));
}

std::tuple<at::Tensor, at::Tensor> dma_forward_cuda(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                    const at::Tensor& valid, int64_t window, double scale) {
  check_dma_cuda(q, k, v, valid, window);
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor qc = q.contiguous(), kc_ = k.contiguous(), vc = v.contiguous(), validc = valid.contiguous();
  const int64_t b = q.size(0), h = q.size(1), n = q.size(2), dh = q.size(3);
  at::Tensor out = at::empty(q.sizes(), q.options());
  at::Tensor lse = at::empty({b, h, n}, q.options().dtype(at::kFloat));
  if (b * h * n == 0) return {out, lse};
  at::Tensor ws = dma_workspace(q);

  kc::DmaForwardArgs a;
  a.q = qc.data_ptr();
  a.k = kc_.data_ptr();
  a.v = vc.data_ptr();
  a.valid = bool_ptr(validc);
  a.out = out.data_ptr();
  a.lse = lse.data_ptr<float>();
  a.cnt = ws.data_ptr<int32_t>();
  a.pos = a.cnt + b * (n + 1);
  a.batch = b;
  a.heads = h;
  a.n = n;
  a.head_dim = dh;
  a.window = std::min<int64_t>(window, std::max<int64_t>(n - 1, 0));  // a wider window is global
  a.scale = scale;
  a.local = dma_local_requested();
  a.fwd_sparse = fwd_sparse_requested();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  check_launch(kc::dma_forward(a, kernel_dtype(q.scalar_type(), "dilated_mask_attention"), stream), "dma_forward");
  return {out, lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> dma_backward_cuda(const at::Tensor& grad_out, const at::Tensor& q,
                                                                 const at::Tensor& k, const at::Tensor& v,
                                                                 const at::Tensor& valid, const at::Tensor& out,
                                                                 const at::Tensor& lse, int64_t window, double scale) {
  check_dma_cuda(q, k, v, valid, window);
  check_dma_backward_inputs(grad_out, q, out, lse);
  TORCH_CHECK(grad_out.scalar_type() == q.scalar_type() && out.scalar_type() == q.scalar_type(),
              "dma_backward: grad_out and out must have q's dtype ", q.scalar_type(), ", got ",
              grad_out.scalar_type(), " and ", out.scalar_type());
  TORCH_CHECK(grad_out.device() == q.device() && out.device() == q.device() && lse.device() == q.device(),
              "dma_backward: grad_out, q, k, v, valid, out, lse must be on one device");
  const c10::cuda::CUDAGuard guard(q.device());
  const at::Tensor goc = grad_out.contiguous(), qc = q.contiguous(), kc_ = k.contiguous(), vc = v.contiguous(),
                   validc = valid.contiguous(), oc = out.contiguous(), lc = lse.contiguous();
  const int64_t b = q.size(0), h = q.size(1), n = q.size(2), dh = q.size(3);
  at::Tensor dq = at::empty(q.sizes(), q.options());
  at::Tensor dk = at::empty(q.sizes(), q.options());
  at::Tensor dv = at::empty(q.sizes(), q.options());
  if (b * h * n == 0) return {dq, dk, dv};
  at::Tensor ws = dma_workspace(q);
  at::Tensor delta = at::empty({b, h, n}, q.options().dtype(acc_dtype(q.scalar_type())));

  kc::DmaBackwardArgs a;
  a.grad_out = goc.data_ptr();
  a.q = qc.data_ptr();
  a.k = kc_.data_ptr();
  a.v = vc.data_ptr();
  a.valid = bool_ptr(validc);
  a.out = oc.data_ptr();
  a.lse = lc.data_ptr<float>();
  a.grad_q = dq.data_ptr();
  a.grad_k = dk.data_ptr();
  a.grad_v = dv.data_ptr();
  a.cnt = ws.data_ptr<int32_t>();
  a.pos = a.cnt + b * (n + 1);
  a.delta = delta.data_ptr();
  a.batch = b;
  a.heads = h;
  a.n = n;
  a.head_dim = dh;
  a.window = std::min<int64_t>(window, std::max<int64_t>(n - 1, 0));  // a wider window is global
  a.scale = scale;
  a.local = dma_local_requested();
  a.dq_overlap = dq_overlap_requested();
  a.dkdv_skip = dkdv_skip_requested();
  a.bwd_sparse = bwd_sparse_requested();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  check_launch(kc::dma_backward(a, kernel_dtype(q.scalar_type(), "dilated_mask_attention"), stream), "dma_backward");
  return {dq, dk, dv};
}

at::Tensor dilate_mask_cuda(const at::Tensor& valid, int64_t window, const std::optional<at::Tensor>& pad) {
  TORCH_CHECK(valid.scalar_type() == at::kBool, "dilate_mask: valid must be bool, got ", valid.scalar_type());
  TORCH_CHECK(valid.dim() == 2, "dilate_mask: valid must be [B, N], got shape ", valid.sizes());
  TORCH_CHECK(window >= 0, "dilate_mask: window must be >= 0, got ", window);
  TORCH_CHECK(valid.is_cuda(), "dilate_mask (cuda): valid must be on a CUDA device, got ", valid.device());
  TORCH_CHECK(valid.size(1) < std::numeric_limits<int32_t>::max(),
              "dilate_mask (cuda): N must be < 2^31 - 1, got ", valid.size(1));
  const bool has_pad = pad.has_value() && pad->defined();
  if (has_pad) {
    TORCH_CHECK(pad->scalar_type() == at::kBool, "dilate_mask: pad must be bool, got ", pad->scalar_type());
    TORCH_CHECK(pad->sizes() == valid.sizes(), "dilate_mask: pad must have valid's shape ", valid.sizes(), ", got ",
                pad->sizes());
    TORCH_CHECK(pad->device() == valid.device(), "dilate_mask: pad is on ", pad->device(), ", valid on ",
                valid.device());
  }
  const c10::cuda::CUDAGuard guard(valid.device());
  const at::Tensor vc = valid.contiguous();
  const at::Tensor pc = has_pad ? pad->contiguous() : at::Tensor();
  const int64_t b = valid.size(0), n = valid.size(1);
  at::Tensor out = at::empty(valid.sizes(), valid.options());
  if (b * n == 0) return out;
  at::Tensor cnt = at::empty({b * (n + 1)}, valid.options().dtype(at::kInt));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  check_launch(kc::dilate_mask(bool_ptr(vc), has_pad ? bool_ptr(pc) : nullptr,
                               reinterpret_cast<uint8_t*>(out.data_ptr<bool>()), cnt.data_ptr<int32_t>(), b, n, window,
                               stream),
               "dilate_mask");
  return out;
}

std::tuple<at::Tensor, at::Tensor> dct_smoothness_cuda(const at::Tensor& x, const at::Tensor& key_idx,
                                                       const at::Tensor& key_val, const at::Tensor& lengths,
                                                       int64_t half_window, int64_t n_basis) {
  check_dct_inputs(x, key_idx, key_val, lengths, half_window, n_basis);
  TORCH_CHECK(x.is_cuda() && key_idx.device() == x.device() && key_val.device() == x.device() &&
                  lengths.device() == x.device(),
              "dct_smoothness: the CUDA kernel needs x, key_idx, key_val, lengths on one CUDA device, got x on ",
              x.device());
  const kc::DType dtype = kernel_dtype(x.scalar_type(), "dct_smoothness");
  const int64_t b = x.size(0), n = x.size(1), d = x.size(2), k = key_idx.size(1);
  TORCH_CHECK(n < (int64_t{1} << 30) && d < std::numeric_limits<int32_t>::max() &&
                  k < std::numeric_limits<int32_t>::max(),
              "dct_smoothness (cuda): sizes too large: N = ", n, ", D = ", d, ", K = ", k);
  TORCH_CHECK(kc::dct_basis_entries(n, half_window, n_basis) < std::numeric_limits<int32_t>::max(),
              "dct_smoothness (cuda): window too large: L * min(n_basis, L) must be < 2^31");

  const c10::cuda::CUDAGuard guard(x.device());
  const at::Tensor xc = x.contiguous(), kic = key_idx.contiguous(), kvc = key_val.contiguous(),
                   lc = lengths.contiguous();
  const at::ScalarType acc = acc_dtype(x.scalar_type());
  const auto acc_opts = x.options().dtype(acc);
  at::Tensor loss = at::empty({b}, acc_opts);
  at::Tensor grad = at::empty({b, n, d}, x.options());
  if (b == 0) return {loss, grad};
  // The tiled kernel needs only the loss shares; the column kernel (large K * L) its
  // workspaces, accumulating in its accumulation type (for float32 / float64 straight into grad).
  const bool tiled = kc::dct_tiled(n, k, half_window, n_basis, dtype);
  at::Tensor partial, gbuf, resid, keymask, basis;
  int64_t basis_entries = 0;
  if (tiled) {
    partial = at::empty({kc::dct_partial_entries(b, d)}, acc_opts);
  } else {
    gbuf = x.scalar_type() == acc ? grad : at::empty({b, n, d}, acc_opts);
    resid = at::empty({b, kc::dct_resid_rows(n, half_window), d}, acc_opts);
    keymask = at::empty({b, n}, x.options().dtype(at::kByte));
    basis_entries = kc::dct_basis_workspace(b, n, half_window, n_basis, dtype);
    if (basis_entries > 0) basis = at::empty({basis_entries}, acc_opts);
  }
  at::Tensor error = at::zeros({1}, x.options().dtype(at::kInt));

  kc::DctArgs a;
  a.x = xc.data_ptr();
  a.key_idx = kic.data_ptr<int64_t>();
  a.key_val = kvc.data_ptr();
  a.lengths = lc.data_ptr<int64_t>();
  a.loss = loss.data_ptr();
  a.grad = grad.data_ptr();
  a.partial = tiled ? partial.data_ptr() : nullptr;
  a.gbuf = tiled ? nullptr : gbuf.data_ptr();
  a.resid = tiled ? nullptr : resid.data_ptr();
  a.keymask = tiled ? nullptr : keymask.data_ptr<uint8_t>();
  a.basis_ws = basis_entries > 0 ? basis.data_ptr() : nullptr;
  a.error = error.data_ptr<int32_t>();
  a.batch = b;
  a.n = n;
  a.dim = d;
  a.keys = k;
  a.half_window = half_window;
  a.n_basis = n_basis;
  a.early_zero = dct_early_requested();
  a.few_basis = dct_few_requested();
  a.lean = dct_lean_requested();
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  check_launch(kc::dct_smoothness(a, dtype, stream), "dct_smoothness");
  // One 4-byte copy (synchronises the stream): bad keys / lengths were ignored safely by
  // the kernel; report them. Not while the stream is being captured into a CUDA graph
  // (a read would end the capture): a captured caller validates its inputs before.
  if (c10::cuda::currentStreamCaptureStatusMayInitCtx() == c10::cuda::CaptureStatus::None) {
    const int32_t bad = error.item<int32_t>();
    TORCH_CHECK((bad & 2) == 0, "dct_smoothness: lengths must lie in [1, N=", n, "]");
    TORCH_CHECK((bad & 1) == 0, "dct_smoothness: key_idx must lie in [-1, lengths[b])");
  }
  return {loss, grad};
}

}  // namespace
}  // namespace diffkfc

TORCH_LIBRARY_IMPL(diffkfc, CUDA, m) {
  m.impl("dma_forward", &diffkfc::dma_forward_cuda);
  m.impl("dma_backward", &diffkfc::dma_backward_cuda);
  m.impl("dilate_mask", &diffkfc::dilate_mask_cuda);
  m.impl("dct_smoothness", &diffkfc::dct_smoothness_cuda);
}
