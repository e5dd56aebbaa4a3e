// Valid-token dilation on the CPU (SPEC 2.2):
//   out[b, i] = any(valid[b, j] for |i - j| <= window) & pad[b, i]
// through a prefix count per row: O(B N) whatever the window.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <optional>
#include <vector>

namespace diffkfc {
namespace cpu {
namespace {

at::Tensor dilate_mask_cpu(const at::Tensor& valid, int64_t window, const std::optional<at::Tensor>& pad) {
  TORCH_CHECK(valid.scalar_type() == at::kBool, "dilate_mask: valid must be bool, got ", valid.scalar_type());
  TORCH_CHECK(valid.dim() == 2, "dilate_mask: valid must be [B, N], got rank ", valid.dim());
  TORCH_CHECK(window >= 0, "dilate_mask: window must be >= 0, got ", window);
  TORCH_CHECK(valid.device().is_cpu(), "dilate_mask: the CPU kernel got valid on ", valid.device());
  at::Tensor padc;
  if (pad.has_value()) {
    TORCH_CHECK(pad->scalar_type() == at::kBool, "dilate_mask: pad must be bool, got ", pad->scalar_type());
    TORCH_CHECK(pad->sizes() == valid.sizes(), "dilate_mask: pad must have valid's shape ", valid.sizes(), ", got ",
                pad->sizes());
    TORCH_CHECK(pad->device() == valid.device(), "dilate_mask: pad is on ", pad->device(), ", valid on ",
                valid.device());
    padc = pad->contiguous();
  }
  const auto vc = valid.contiguous();
  const int64_t b = vc.size(0), n = vc.size(1);
  auto out = at::empty({b, n}, vc.options());
  if (out.numel() == 0) return out;
  const bool* pv = vc.data_ptr<bool>();
  const bool* pp = padc.defined() ? padc.data_ptr<bool>() : nullptr;
  bool* po = out.data_ptr<bool>();
  const int64_t w = std::min<int64_t>(window, n);
  at::parallel_for(0, b, 64, [&](int64_t b0, int64_t b1) {
    std::vector<int32_t> pre(n + 1);
    for (int64_t bi = b0; bi < b1; ++bi) {
      const bool* row = pv + bi * n;
      pre[0] = 0;
      for (int64_t i = 0; i < n; ++i) pre[i + 1] = pre[i] + (row[i] ? 1 : 0);
      for (int64_t i = 0; i < n; ++i) {
        const int64_t lo = std::max<int64_t>(0, i - w), hi = std::min<int64_t>(n, i + w + 1);
        bool x = pre[hi] > pre[lo];
        if (pp) x = x && pp[bi * n + i];
        po[bi * n + i] = x;
      }
    }
  });
  return out;
}

}  // namespace
}  // namespace cpu
}  // namespace diffkfc

TORCH_LIBRARY_IMPL(diffkfc, CPU, m) { m.impl("dilate_mask", &diffkfc::cpu::dilate_mask_cpu); }
