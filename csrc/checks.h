// Argument checks shared by the CPU and CUDA glue. Messages name the argument.
#pragma once
#include <ATen/ATen.h>

namespace diffkfc {

inline void check_dma_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                             const at::Tensor& valid, int64_t window) {
  TORCH_CHECK(q.dim() == 4, "dilated_mask_attention: q must be [B, H, N, Dh], got rank ", q.dim());
  TORCH_CHECK(k.sizes() == q.sizes(), "dilated_mask_attention: k must have q's shape ", q.sizes(), ", got ", k.sizes());
  TORCH_CHECK(v.sizes() == q.sizes(), "dilated_mask_attention: v must have q's shape ", q.sizes(), ", got ", v.sizes());
  TORCH_CHECK(k.scalar_type() == q.scalar_type() && v.scalar_type() == q.scalar_type(),
              "dilated_mask_attention: q, k, v must share a dtype");
  TORCH_CHECK(valid.scalar_type() == at::kBool, "dilated_mask_attention: valid must be bool, got ", valid.scalar_type());
  TORCH_CHECK(valid.dim() == 2 && valid.size(0) == q.size(0) && valid.size(1) == q.size(2),
              "dilated_mask_attention: valid must be [B, N] = [", q.size(0), ", ", q.size(2), "], got ", valid.sizes());
  TORCH_CHECK(window >= 0, "dilated_mask_attention: window must be >= 0, got ", window);
  TORCH_CHECK(valid.device() == q.device() && k.device() == q.device() && v.device() == q.device(),
              "dilated_mask_attention: q, k, v, valid must be on one device");
}

// dma_backward's extra tensors, checked against q (after check_dma_inputs).
inline void check_dma_backward_inputs(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& out,
                                      const at::Tensor& lse) {
  TORCH_CHECK(grad_out.sizes() == q.sizes(), "dma_backward: grad_out must have q's shape ", q.sizes(), ", got ",
              grad_out.sizes());
  TORCH_CHECK(out.sizes() == q.sizes(), "dma_backward: out must have q's shape ", q.sizes(), ", got ", out.sizes());
  TORCH_CHECK(lse.dim() == 3 && lse.size(0) == q.size(0) && lse.size(1) == q.size(1) && lse.size(2) == q.size(2),
              "dma_backward: lse must be [B, H, N] = [", q.size(0), ", ", q.size(1), ", ", q.size(2), "], got ",
              lse.sizes());
  TORCH_CHECK(lse.scalar_type() == at::kFloat, "dma_backward: lse must be float32, got ", lse.scalar_type());
}

inline void check_dct_inputs(const at::Tensor& x, const at::Tensor& key_idx, const at::Tensor& key_val,
                             const at::Tensor& lengths, int64_t half_window, int64_t n_basis) {
  TORCH_CHECK(x.dim() == 3, "dct_smoothness: x must be [B, N, D], got rank ", x.dim());
  TORCH_CHECK(key_idx.dim() == 2 && key_idx.size(0) == x.size(0),
              "dct_smoothness: key_idx must be [B, K] with B = ", x.size(0), ", got ", key_idx.sizes());
  TORCH_CHECK(key_idx.scalar_type() == at::kLong, "dct_smoothness: key_idx must be int64");
  TORCH_CHECK(key_val.dim() == 3 && key_val.size(0) == x.size(0) && key_val.size(1) == key_idx.size(1),
              "dct_smoothness: key_val must be [B, K, D] = [", x.size(0), ", ", key_idx.size(1), ", ", x.size(2),
              "], got ", key_val.sizes());
  TORCH_CHECK(key_val.size(2) == x.size(2), "dct_smoothness: key_val feature size ", key_val.size(2),
              " != x's ", x.size(2));
  TORCH_CHECK(lengths.dim() == 1 && lengths.size(0) == x.size(0) && lengths.scalar_type() == at::kLong,
              "dct_smoothness: lengths must be int64 [B] with B = ", x.size(0));
  TORCH_CHECK(half_window >= 0, "dct_smoothness: half_window must be >= 0, got ", half_window);
  TORCH_CHECK(n_basis >= 1, "dct_smoothness: n_basis must be >= 1, got ", n_basis);
  const auto t = x.scalar_type();
  TORCH_CHECK(t == at::kFloat || t == at::kDouble || t == at::kHalf || t == at::kBFloat16,
              "dct_smoothness: x must be float32/float16/bfloat16/float64, got ", t);
  TORCH_CHECK(key_val.scalar_type() == t, "dct_smoothness: key_val dtype ", key_val.scalar_type(), " != x's ", t);
}

}  // namespace diffkfc
