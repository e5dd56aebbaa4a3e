// DCT smoothness loss and gradient on the CPU (SPEC 2.3, paper Eq. 4).
//
// For keyframe (b, k) at frame i: the window of L = min(2 hw + 1, lengths[b]) frames centred on
// i, shifted inward to fit [0, lengths[b]); G (L x D) = those frames of x with row i replaced by
// key_val[b, k]; G^ = D (D^T G) with D (L x m) the first m = min(n_basis, L) orthonormal DCT-II
// bases. loss[b] = sum_k ||G^ - G||^2 / (L K_b). Since I - D D^T is a projection,
// d||G^ - G||^2 / dG = -2 (G^ - G); it is scattered onto the window's x rows except the own row
// (overlapping windows add), then zeroed on every keyframe row and on padding.
// D^T G is m x D, so nothing L x L is built. Parallel over b (windows of one b overlap, windows
// of different b do not), `omp simd` over D. Accumulates in float (double for float64 x).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <tuple>
#include <vector>

#include "../checks.h"
#include "band.h"

namespace diffkfc {
namespace cpu {
namespace {

// D (L x m, row-major: D[n * m + c]) of the first m = min(n_basis, L) orthonormal DCT-II bases.
template <typename T>
std::vector<T> dct_basis(int64_t length, int64_t n_basis) {
  const int64_t m = std::min(n_basis, length);
  std::vector<T> out(length * m);
  const double pi = 3.14159265358979323846;
  for (int64_t n = 0; n < length; ++n) {
    for (int64_t c = 0; c < m; ++c) {
      const double val = c == 0 ? std::sqrt(1.0 / length)
                                : std::sqrt(2.0 / length) * std::cos(pi * (n + 0.5) * c / static_cast<double>(length));
      out[n * m + c] = static_cast<T>(val);
    }
  }
  return out;
}

template <typename T>
void dct_kernel(const T* x, const int64_t* key_idx, const T* key_val, const int64_t* lengths, int64_t B, int64_t N,
                int64_t D, int64_t K, int64_t hw, int64_t n_basis, T* loss, T* grad) {
  const int64_t lw = 2 * hw + 1;
  std::map<int64_t, std::vector<T>> bases;  // per window length in use, built before the parallel loop
  for (int64_t b = 0; b < B; ++b) {
    const int64_t L = std::min(lw, lengths[b]);
    if (!bases.count(L)) bases.emplace(L, dct_basis<T>(L, n_basis));
  }
  at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
    std::vector<T> g(std::min(lw, N) * D), coef(std::min(lw, std::min(n_basis, N)) * D), r(D);
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t len = lengths[b];
      const int64_t L = std::min(lw, len), m = std::min(n_basis, L);
      const T* basis = bases.at(L).data();
      const T* xb = x + b * N * D;
      T* gb = grad + b * N * D;
      const int64_t* kb = key_idx + b * K;
      int64_t count = 0;
      for (int64_t k = 0; k < K; ++k) count += kb[k] >= 0;
      T total = 0;
      if (count == 0) {
        loss[b] = T(0);
        continue;
      }
      const T norm = T(1) / static_cast<T>(L * count);
      for (int64_t k = 0; k < K; ++k) {
        const int64_t i = kb[k];
        if (i < 0) continue;
        const int64_t start = std::min(std::max<int64_t>(i - hw, 0), len - L);
        for (int64_t n = 0; n < L; ++n) {
          const T* src = start + n == i ? key_val + (b * K + k) * D : xb + (start + n) * D;
          std::copy(src, src + D, g.data() + n * D);
        }
        std::fill(coef.begin(), coef.begin() + m * D, T(0));
        for (int64_t n = 0; n < L; ++n)
          for (int64_t c = 0; c < m; ++c) axpy(basis[n * m + c], g.data() + n * D, coef.data() + c * D, D);
        T ssq = 0;
        for (int64_t n = 0; n < L; ++n) {
          const T* gn = g.data() + n * D;
#pragma omp simd
          for (int64_t e = 0; e < D; ++e) r[e] = -gn[e];
          for (int64_t c = 0; c < m; ++c) axpy(basis[n * m + c], coef.data() + c * D, r.data(), D);
          ssq += dot(r.data(), r.data(), D);
          if (start + n != i) axpy(T(-2) * norm, r.data(), gb + (start + n) * D, D);
        }
        total += ssq * norm;
      }
      loss[b] = total;
      for (int64_t k = 0; k < K; ++k)
        if (kb[k] >= 0) std::fill(gb + kb[k] * D, gb + (kb[k] + 1) * D, T(0));
      std::fill(gb + len * D, gb + N * D, T(0));
    }
  });
}

std::tuple<at::Tensor, at::Tensor> dct_smoothness_cpu(const at::Tensor& x, const at::Tensor& key_idx,
                                                      const at::Tensor& key_val, const at::Tensor& lengths,
                                                      int64_t half_window, int64_t n_basis) {
  check_dct_inputs(x, key_idx, key_val, lengths, half_window, n_basis);
  const auto t = x.scalar_type();
  TORCH_CHECK(x.device().is_cpu() && key_idx.device().is_cpu() && key_val.device().is_cpu() &&
                  lengths.device().is_cpu(),
              "dct_smoothness: the CPU kernel needs x, key_idx, key_val, lengths on the CPU");
  const int64_t B = x.size(0), N = x.size(1), D = x.size(2), K = key_idx.size(1);
  const auto lc = lengths.contiguous();
  const auto kc = key_idx.contiguous();
  const int64_t* pl = lc.data_ptr<int64_t>();
  const int64_t* pk = kc.data_ptr<int64_t>();
  for (int64_t b = 0; b < B; ++b) {
    TORCH_CHECK(pl[b] >= 1 && pl[b] <= N, "dct_smoothness: lengths must lie in [1, N=", N, "], got lengths[", b,
                "] = ", pl[b]);
    for (int64_t k = 0; k < K; ++k)
      TORCH_CHECK(pk[b * K + k] >= -1 && pk[b * K + k] < pl[b], "dct_smoothness: key_idx must lie in [-1, lengths[b]); key_idx[",
                  b, ", ", k, "] = ", pk[b * K + k], " with lengths[", b, "] = ", pl[b]);
  }
  const auto acc = acc_type_of(t);
  auto loss = at::empty({B}, x.options().dtype(acc));
  auto grad = at::zeros({B, N, D}, x.options().dtype(acc));
  if (B > 0) {
    const auto xc = x.to(acc).contiguous(), vc = key_val.to(acc).contiguous();
    AT_DISPATCH_FLOATING_TYPES(acc, "dct_smoothness_cpu", [&] {
      // half_window >= N gives the same windows as N (each window is the whole sequence).
      dct_kernel<scalar_t>(xc.data_ptr<scalar_t>(), pk, vc.data_ptr<scalar_t>(), pl, B, N, D, K,
                           std::min(half_window, N), std::min(n_basis, N),
                           loss.data_ptr<scalar_t>(), grad.data_ptr<scalar_t>());
    });
  }
  // loss is float32, float64 for float64 x (as reference.dct_smoothness); grad has x's dtype.
  return {loss, grad.to(t)};
}

}  // namespace
}  // namespace cpu
}  // namespace diffkfc

TORCH_LIBRARY_IMPL(diffkfc, CPU, m) { m.impl("dct_smoothness", &diffkfc::cpu::dct_smoothness_cpu); }
