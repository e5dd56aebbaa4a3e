// Shared helpers of the CPU kernels: the compacted valid-key index of a [B, N] mask.
#pragma once
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstring>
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
  // Valid keys [first, last) that any query of the block [i0, i1) may attend (the union of their bands).
  void block_band(int64_t b, int64_t i0, int64_t i1, int64_t w, int32_t& first, int32_t& last) const {
    int32_t unused;
    band(b, i0, w, first, unused);
    band(b, i1 - 1, w, unused, last);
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

// exp over a row, vectorised: float uses a Cephes-style range reduction + degree-6
// polynomial (max relative error 8e-8 on [-87, 88]; exp(0) = 1 exactly), written so that GCC
// vectorises it without -fno-trapping-math: the rounding to an integer is the 1.5 * 2^23
// trick and the integer is read from the float's bits (no floor, no float -> int conversion).
// double keeps std::exp (the float64 path is for checking, not speed).
inline float exp_poly(float x) {
  x = x < -87.0f ? -87.0f : x;
  x = x > 88.0f ? 88.0f : x;
  const float magic = 12582912.0f;  // 1.5 * 2^23
  const float t = x * 1.44269504088896341f + magic;
  const int32_t n = __builtin_bit_cast(int32_t, t) - __builtin_bit_cast(int32_t, magic);
  const float fx = t - magic;
  x -= fx * 0.693359375f;
  x -= fx * -2.12194440e-4f;
  float y = 1.9875691500e-4f;
  y = y * x + 1.3981999507e-3f;
  y = y * x + 8.3334519073e-3f;
  y = y * x + 4.1665795894e-2f;
  y = y * x + 1.6666665459e-1f;
  y = y * x + 5.0000001201e-1f;
  y = y * x * x + x + 1.0f;
  return y * __builtin_bit_cast(float, (n + 127) << 23);
}

// x[t] = exp(x[t] - shift) for t < n; returns the sum. Out of line, so that it is vectorised
// once on its own rather than (or not) inside each caller's loop nest.
__attribute__((noinline)) inline float exp_shift_sum(float* __restrict x, int64_t n, float shift) {
#pragma omp simd
  for (int64_t t = 0; t < n; ++t) x[t] = exp_poly(x[t] - shift);
  float sum = 0;
#pragma omp simd reduction(+ : sum)
  for (int64_t t = 0; t < n; ++t) sum += x[t];
  return sum;
}
inline double exp_shift_sum(double* __restrict x, int64_t n, double shift) {
  double sum = 0;
  for (int64_t t = 0; t < n; ++t) {
    x[t] = std::exp(x[t] - shift);
    sum += x[t];
  }
  return sum;
}

// max(x[0:n]) (n >= 1).
template <typename T>
__attribute__((noinline)) T row_max(const T* __restrict x, int64_t n) {
  T mx = x[0];
#pragma omp simd reduction(max : mx)
  for (int64_t t = 1; t < n; ++t) mx = x[t] > mx ? x[t] : mx;
  return mx;
}

// Small row-major GEMMs for the blocked paths. They call the Fortran BLAS that libtorch_cpu
// exports (MKL / OpenBLAS, which ATen's own CPU gemm uses) when the symbol is present, and a
// plain vectorised loop otherwise (weak symbols: a torch build without BLAS still loads).
extern "C" {
void sgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k, const float* alpha,
            const float* a, const int* lda, const float* b, const int* ldb, const float* beta, float* c,
            const int* ldc) __attribute__((weak));
void dgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k, const double* alpha,
            const double* a, const int* lda, const double* b, const int* ldb, const double* beta, double* c,
            const int* ldc) __attribute__((weak));
}

inline bool blas_call(char ta, char tb, int m, int n, int k, float alpha, const float* a, int lda, const float* b,
                      int ldb, float beta, float* c, int ldc) {
  if (!sgemm_) return false;
  sgemm_(&ta, &tb, &m, &n, &k, &alpha, a, &lda, b, &ldb, &beta, c, &ldc);
  return true;
}
inline bool blas_call(char ta, char tb, int m, int n, int k, double alpha, const double* a, int lda, const double* b,
                      int ldb, double beta, double* c, int ldc) {
  if (!dgemm_) return false;
  dgemm_(&ta, &tb, &m, &n, &k, &alpha, a, &lda, b, &ldb, &beta, c, &ldc);
  return true;
}

// C[m, n] = alpha A[m, k] B[n, k]^T (+ beta C), all row-major with leading dimensions lda, ldb, ldc.
template <typename T>
void gemm_abt(int64_t m, int64_t n, int64_t k, T alpha, const T* a, int64_t lda, const T* b, int64_t ldb, T beta, T* c,
              int64_t ldc);
// C[m, n] = alpha A[m, k] B[k, n] (+ beta C), row-major.
template <typename T>
void gemm_ab(int64_t m, int64_t n, int64_t k, T alpha, const T* a, int64_t lda, const T* b, int64_t ldb, T beta, T* c,
             int64_t ldc);
// C[m, n] = alpha A[k, m]^T B[k, n] (+ beta C), row-major.
template <typename T>
void gemm_atb(int64_t m, int64_t n, int64_t k, T alpha, const T* a, int64_t lda, const T* b, int64_t ldb, T beta, T* c,
              int64_t ldc);

// The accumulation type of a kernel: double for float64 inputs, float otherwise.
inline at::ScalarType acc_type_of(at::ScalarType t) { return t == at::kDouble ? at::kDouble : at::kFloat; }

// Row-major C = op(A) op(B) is column-major C^T = op(B)^T op(A)^T: swap the operands.
template <typename T>
void gemm_abt(int64_t m, int64_t n, int64_t k, T alpha, const T* a, int64_t lda, const T* b, int64_t ldb, T beta, T* c,
              int64_t ldc) {
  if (m == 0 || n == 0) return;
  if (blas_call('T', 'N', int(n), int(m), int(k), alpha, b, int(ldb), a, int(lda), beta, c, int(ldc))) return;
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = 0; j < n; ++j)
      c[i * ldc + j] = alpha * dot(a + i * lda, b + j * ldb, k) + (beta == T(0) ? T(0) : beta * c[i * ldc + j]);
}

template <typename T>
void gemm_ab(int64_t m, int64_t n, int64_t k, T alpha, const T* a, int64_t lda, const T* b, int64_t ldb, T beta, T* c,
             int64_t ldc) {
  if (m == 0 || n == 0) return;
  if (blas_call('N', 'N', int(n), int(m), int(k), alpha, b, int(ldb), a, int(lda), beta, c, int(ldc))) return;
  for (int64_t i = 0; i < m; ++i) {
    T* ci = c + i * ldc;
    for (int64_t j = 0; j < n; ++j) ci[j] = beta == T(0) ? T(0) : beta * ci[j];
    for (int64_t t = 0; t < k; ++t) axpy(alpha * a[i * lda + t], b + t * ldb, ci, n);
  }
}

template <typename T>
void gemm_atb(int64_t m, int64_t n, int64_t k, T alpha, const T* a, int64_t lda, const T* b, int64_t ldb, T beta, T* c,
              int64_t ldc) {
  if (m == 0 || n == 0) return;
  if (blas_call('N', 'T', int(n), int(m), int(k), alpha, b, int(ldb), a, int(lda), beta, c, int(ldc))) return;
  for (int64_t i = 0; i < m; ++i) {
    T* ci = c + i * ldc;
    for (int64_t j = 0; j < n; ++j) ci[j] = beta == T(0) ? T(0) : beta * ci[j];
    for (int64_t t = 0; t < k; ++t) axpy(alpha * a[t * lda + i], b + t * ldb, ci, n);
  }
}

}  // namespace cpu
}  // namespace diffkfc
