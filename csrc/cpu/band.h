// Shared helpers of the CPU kernels: the compacted valid-key index of a [B, N] mask.
#pragma once
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace diffkfc {
namespace cpu {

// For every batch row b: pos[b, 0:count[b]) are the valid positions in increasing order and
// pre[b, i] (i in [0, N]) is the number of valid positions < i. The valid keys of the band
// [i - w, i + w] are then pos[b, pre[b, lo] : pre[b, hi]) with lo = max(0, i - w) and
// hi = min(N, i + w + 1), so a query visits only the valid keys inside its band.
struct ValidIndex {
  int64_t n = 0;
  std::vector<int32_t> pos;  // [B, N]
  std::vector<int32_t> pre;  // [B, N + 1]

  ValidIndex(const at::Tensor& valid_contig) {
    const int64_t b = valid_contig.size(0);
    n = valid_contig.size(1);
    pos.assign(b * n, 0);
    pre.assign(b * (n + 1), 0);
    const bool* v = valid_contig.data_ptr<bool>();
    at::parallel_for(0, b, 16, [&](int64_t b0, int64_t b1) {
      for (int64_t bi = b0; bi < b1; ++bi) {
        const bool* row = v + bi * n;
        int32_t* p = pos.data() + bi * n;
        int32_t* c = pre.data() + bi * (n + 1);
        int32_t cnt = 0;
        for (int64_t i = 0; i < n; ++i) {
          c[i] = cnt;
          if (row[i]) p[cnt++] = static_cast<int32_t>(i);
        }
        c[n] = cnt;
      }
    });
  }

  const int32_t* positions(int64_t b) const { return pos.data() + b * n; }
  // [first, last) indices into positions(b) of the valid keys within window w of i.
  void band(int64_t b, int64_t i, int64_t w, int32_t& first, int32_t& last) const {
    const int32_t* c = pre.data() + b * (n + 1);
    first = c[std::max<int64_t>(0, i - w)];
    last = c[std::min<int64_t>(n, i + w + 1)];
  }
  int32_t count(int64_t b) const { return pre[b * (n + 1) + n]; }
};

// Vectorised dot product and axpy over a feature row (Dh or D).
template <typename T>
inline T dot(const T* __restrict a, const T* __restrict b, int64_t n) {
  T acc = 0;
#pragma omp simd reduction(+ : acc)
  for (int64_t d = 0; d < n; ++d) acc += a[d] * b[d];
  return acc;
}

template <typename T>
inline void axpy(T alpha, const T* __restrict x, T* __restrict y, int64_t n) {
#pragma omp simd
  for (int64_t d = 0; d < n; ++d) y[d] += alpha * x[d];
}

// The accumulation type of a kernel: double for float64 inputs, float otherwise.
inline at::ScalarType acc_type_of(at::ScalarType t) { return t == at::kDouble ? at::kDouble : at::kFloat; }

}  // namespace cpu
}  // namespace diffkfc
