// Dilated mask attention on the CPU (SPEC 2.1): forward and backward.
//
// Query i of batch row b attends key j iff valid[b, j] and |i - j| <= window. Per batch row
// the valid positions are compacted once (ValidIndex), so a query visits only the valid keys
// inside its band: the cost is O(B H N min(N, 2w + 1) Dh), and much less when valid tokens
// are sparse. Work is split over (b, h, query) rows with at::parallel_for; the Dh loops are
// `omp simd`. fp16 / bf16 inputs are computed in float (fp32 buffers), float64 in double.
//
// Backward (P_ij = exp(scale q_i.k_j - lse_i), D_i = dO_i.O_i):
//   dq_i = scale sum_j P_ij (dO_i.v_j - D_i) k_j          (per query)
//   dv_j = sum_i P_ij dO_i,  dk_j = scale sum_i P_ij (dO_i.v_j - D_i) q_i
// The band is symmetric, so a valid key j receives from exactly the queries in [j - w, j + w]
// (each of which sees j, hence has a finite lse): dk / dv are computed per key, no atomics.
// Wide bands run as block GEMMs (forward_tiled_kernel; backward in one pass per (b, h)
// slice, backward_fused_tiled, or in a dq and a dk/dv pass where B·H is too small to split).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdlib>
#include <limits>
#include <tuple>
#include <vector>

#include "../checks.h"
#include "band.h"

namespace diffkfc {
namespace cpu {
namespace {

constexpr int64_t kGrainRows = 16;
// The block-GEMM paths take over once a query sees, on average, this many valid keys
// (measured on a Xeon, Dh = 64: the crossover lies between 12 and 17 keys).
// DIFFKFC_CPU_TILED_MIN_KEYS overrides it (0: always blocked; a huge value: never).
const int64_t kTiledMinKeys = [] {
  const char* e = std::getenv("DIFFKFC_CPU_TILED_MIN_KEYS");
  return e ? std::atoll(e) : int64_t(16);
}();

struct Dims {
  int64_t B, H, N, Dh, w;
};

// Scores of query row qi against the valid keys pos[first:last) of one (b, h) slice into s,
// scaled; returns their maximum.
template <typename T>
inline T band_scores(const T* qi, const T* kbh, const int32_t* pos, int32_t first, int32_t last, int64_t dh,
                     T scale, T* s) {
  T mx = -std::numeric_limits<T>::infinity();
  for (int32_t t = first; t < last; ++t) {
    const T x = scale * dot(qi, kbh + static_cast<int64_t>(pos[t]) * dh, dh);
    s[t - first] = x;
    mx = x > mx ? x : mx;
  }
  return mx;
}

template <typename T>
void forward_kernel(const T* q, const T* k, const T* v, const ValidIndex& idx, const Dims& d, T scale, T* out,
                    float* lse) {
  const int64_t rows = d.B * d.H * d.N;
  const int64_t band = std::min<int64_t>(d.N, 2 * d.w + 1);
  at::parallel_for(0, rows, kGrainRows, [&](int64_t r0, int64_t r1) {
    std::vector<T> s(band);
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t bh = r / d.N, i = r % d.N, b = bh / d.H;
      T* o = out + r * d.Dh;
      int32_t first, last;
      idx.band(b, i, d.w, first, last);
      if (first == last) {
        for (int64_t c = 0; c < d.Dh; ++c) o[c] = T(0);
        lse[r] = -std::numeric_limits<float>::infinity();
        continue;
      }
      const T* kbh = k + bh * d.N * d.Dh;
      const T* vbh = v + bh * d.N * d.Dh;
      const int32_t* pos = idx.positions(b);
      const T mx = band_scores(q + r * d.Dh, kbh, pos, first, last, d.Dh, scale, s.data());
      for (int64_t c = 0; c < d.Dh; ++c) o[c] = T(0);
      const T sum = exp_shift_sum(s.data(), last - first, mx);
      for (int32_t t = first; t < last; ++t) axpy(s[t - first], vbh + static_cast<int64_t>(pos[t]) * d.Dh, o, d.Dh);
      const T inv = T(1) / sum;
#pragma omp simd
      for (int64_t c = 0; c < d.Dh; ++c) o[c] *= inv;
      lse[r] = static_cast<float>(mx + std::log(sum));
    }
  });
}

// Wide bands: a block of kQueryBlock consecutive queries shares one contiguous run of the
// compacted keys (the union of their bands), so scores and outputs become two small GEMMs
// (gemm_abt / gemm_ab of band.h) with the entries outside each query's own band masked out. The run is
// gathered only where the valid keys are not contiguous in memory.
constexpr int64_t kQueryBlock = 32;

template <typename T>
void forward_tiled_kernel(const T* q, const T* k, const T* v, const ValidIndex& idx, const Dims& d, T scale, T* out,
                          float* lse) {
  const int64_t nqb = (d.N + kQueryBlock - 1) / kQueryBlock;
  at::parallel_for(0, d.B * d.H * nqb, 1, [&](int64_t u0, int64_t u1) {
    std::vector<T> kg, vg, s;
    std::vector<T> inv(kQueryBlock);
    for (int64_t u = u0; u < u1; ++u) {
      const int64_t bh = u / nqb, b = bh / d.H;
      const int64_t i0 = (u % nqb) * kQueryBlock, i1 = std::min(d.N, i0 + kQueryBlock), nq = i1 - i0;
      const int64_t row0 = bh * d.N + i0;
      int32_t kfirst, klast;
      idx.block_band(b, i0, i1, d.w, kfirst, klast);
      const int64_t nk = klast - kfirst;
      T* o = out + row0 * d.Dh;
      if (nk == 0) {
        std::fill(o, o + nq * d.Dh, T(0));
        std::fill(lse + row0, lse + row0 + nq, -std::numeric_limits<float>::infinity());
        continue;
      }
      const int32_t* pos = idx.positions(b);
      const T* kbh = k + bh * d.N * d.Dh;
      const T* vbh = v + bh * d.N * d.Dh;
      const T* kp = kbh + static_cast<int64_t>(pos[kfirst]) * d.Dh;
      const T* vp = vbh + static_cast<int64_t>(pos[kfirst]) * d.Dh;
      if (pos[klast - 1] - pos[kfirst] != nk - 1) {  // not one run in memory: gather
        kg.resize(nk * d.Dh);
        vg.resize(nk * d.Dh);
        for (int64_t t = 0; t < nk; ++t) {
          const int64_t j = pos[kfirst + t];
          std::copy(kbh + j * d.Dh, kbh + (j + 1) * d.Dh, kg.data() + t * d.Dh);
          std::copy(vbh + j * d.Dh, vbh + (j + 1) * d.Dh, vg.data() + t * d.Dh);
        }
        kp = kg.data();
        vp = vg.data();
      }
      s.resize(nq * nk);
      gemm_abt<T>(nq, nk, d.Dh, scale, q + row0 * d.Dh, d.Dh, kp, d.Dh, T(0), s.data(), nk);  // S = scale Q K^T
      for (int64_t r = 0; r < nq; ++r) {
        int32_t f, l;
        idx.band(b, i0 + r, d.w, f, l);
        T* sr = s.data() + r * nk;
        const int64_t a = f - kfirst, e = l - kfirst;
        std::fill(sr, sr + a, T(0));
        std::fill(sr + e, sr + nk, T(0));
        if (a == e) {
          inv[r] = T(0);
          lse[row0 + r] = -std::numeric_limits<float>::infinity();
          continue;
        }
        const T mx = row_max(sr + a, e - a);
        const T sum = exp_shift_sum(sr + a, e - a, mx);
        inv[r] = T(1) / sum;
        lse[row0 + r] = static_cast<float>(mx + std::log(sum));
      }
      gemm_ab<T>(nq, d.Dh, nk, T(1), s.data(), nk, vp, d.Dh, T(0), o, d.Dh);  // O = P V
      for (int64_t r = 0; r < nq; ++r) {
        T* orow = o + r * d.Dh;
        const T c = inv[r];
#pragma omp simd
        for (int64_t e = 0; e < d.Dh; ++e) orow[e] *= c;
      }
    }
  });
}

// Whether the block-GEMM path pays: when the average query sees enough valid keys (band width
// times the density of valid tokens).
inline bool use_tiled(const Dims& d, const ValidIndex& idx) {
  int64_t valid = 0;
  for (int64_t b = 0; b < d.B; ++b) valid += idx.count(b);
  return valid * std::min<int64_t>(d.N, 2 * d.w + 1) >= kTiledMinKeys * d.B * d.N;
}

// delta[r] = dO_r . O_r, and the log-sum-exp per query row in T (recomputed in double for
// float64 so that the float64 backward is exact; the float32 lse of the forward otherwise).
template <typename T>
void backward_prologue(const T* go, const T* o, const T* q, const T* k, const float* lse_in, const ValidIndex& idx,
                       const Dims& d, T scale, T* delta, T* lse) {
  const int64_t rows = d.B * d.H * d.N;
  const int64_t band = std::min<int64_t>(d.N, 2 * d.w + 1);
  at::parallel_for(0, rows, kGrainRows, [&](int64_t r0, int64_t r1) {
    std::vector<T> s(band);
    for (int64_t r = r0; r < r1; ++r) {
      delta[r] = dot(go + r * d.Dh, o + r * d.Dh, d.Dh);
      if (!std::is_same<T, double>::value) {
        lse[r] = static_cast<T>(lse_in[r]);
        continue;
      }
      const int64_t bh = r / d.N, i = r % d.N, b = bh / d.H;
      int32_t first, last;
      idx.band(b, i, d.w, first, last);
      if (first == last) {
        lse[r] = -std::numeric_limits<T>::infinity();
        continue;
      }
      const T mx = band_scores(q + r * d.Dh, k + bh * d.N * d.Dh, idx.positions(b), first, last, d.Dh, scale, s.data());
      T sum = 0;
      for (int32_t t = 0; t < last - first; ++t) sum += std::exp(s[t] - mx);
      lse[r] = mx + std::log(sum);
    }
  });
}

template <typename T>
void backward_dq_kernel(const T* go, const T* q, const T* k, const T* v, const T* delta, const T* lse,
                        const ValidIndex& idx, const Dims& d, T scale, T* dq) {
  const int64_t rows = d.B * d.H * d.N;
  const int64_t band = std::min<int64_t>(d.N, 2 * d.w + 1);
  at::parallel_for(0, rows, kGrainRows, [&](int64_t r0, int64_t r1) {
    std::vector<T> s(band), dp(band);
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t bh = r / d.N, i = r % d.N, b = bh / d.H;
      T* g = dq + r * d.Dh;
      for (int64_t c = 0; c < d.Dh; ++c) g[c] = T(0);
      int32_t first, last;
      idx.band(b, i, d.w, first, last);
      if (first == last) continue;
      const T* qi = q + r * d.Dh;
      const T* goi = go + r * d.Dh;
      const T* kbh = k + bh * d.N * d.Dh;
      const T* vbh = v + bh * d.N * d.Dh;
      const int32_t* pos = idx.positions(b);
      const T li = lse[r], di = delta[r];
      const int64_t nk = last - first;
      for (int64_t t = 0; t < nk; ++t) {
        const int64_t j = pos[first + t];
        s[t] = scale * dot(qi, kbh + j * d.Dh, d.Dh);
        dp[t] = dot(goi, vbh + j * d.Dh, d.Dh) - di;
      }
      exp_shift_sum(s.data(), nk, li);  // P
      for (int64_t t = 0; t < nk; ++t) axpy(s[t] * dp[t], kbh + static_cast<int64_t>(pos[first + t]) * d.Dh, g, d.Dh);
#pragma omp simd
      for (int64_t c = 0; c < d.Dh; ++c) g[c] *= scale;
    }
  });
}

template <typename T>
void backward_dkv_kernel(const T* go, const T* q, const T* k, const T* v, const T* delta, const T* lse,
                         const bool* valid, const Dims& d, T scale, T* dk, T* dv) {
  const int64_t rows = d.B * d.H * d.N;
  const int64_t band = std::min<int64_t>(d.N, 2 * d.w + 1);
  at::parallel_for(0, rows, kGrainRows, [&](int64_t r0, int64_t r1) {
    std::vector<T> s(band), dp(band);
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t bh = r / d.N, j = r % d.N, b = bh / d.H;
      T* gk = dk + r * d.Dh;
      T* gv = dv + r * d.Dh;
      for (int64_t c = 0; c < d.Dh; ++c) gk[c] = gv[c] = T(0);
      if (!valid[b * d.N + j]) continue;
      const T* kj = k + r * d.Dh;
      const T* vj = v + r * d.Dh;
      const int64_t base = bh * d.N;
      const int64_t i0 = std::max<int64_t>(0, j - d.w), i1 = std::min<int64_t>(d.N, j + d.w + 1);
      const int64_t nq = i1 - i0;
      for (int64_t c = 0; c < nq; ++c) {
        const int64_t row = base + i0 + c;
        s[c] = scale * dot(q + row * d.Dh, kj, d.Dh) - lse[row];
        dp[c] = dot(go + row * d.Dh, vj, d.Dh) - delta[row];
      }
      exp_shift_sum(s.data(), nq, T(0));  // P
      for (int64_t c = 0; c < nq; ++c) {
        const int64_t row = base + i0 + c;
        axpy(s[c], go + row * d.Dh, gv, d.Dh);
        axpy(s[c] * dp[c], q + row * d.Dh, gk, d.Dh);
      }
#pragma omp simd
      for (int64_t c = 0; c < d.Dh; ++c) gk[c] *= scale;
    }
  });
}

// Wide bands, backward: the same blocks as forward_tiled_kernel, as GEMMs.
//   dq pass, per block of kQueryBlock query positions (keys: the compacted run of the block):
//     S = scale Q K^T, P = exp(S - lse) inside each query's band, dP = dO V^T,
//     dS = P o (dP - D), dq = scale dS K.
//   dk/dv pass, per block of kQueryBlock key positions (its valid keys, gathered; queries: the
//   contiguous positions [p0 - w, p1 + w)): the transposed products, dv = P^T dO and
//   dk = scale dS^T Q, scattered back to the keys' rows (each key lies in one block: no atomics).
template <typename T>
struct KeyRun {
  const T* k;
  const T* v;
};

// The valid keys pos[first:last) of one (b, h) slice as [n, Dh] row blocks (gathered unless
// they are one run in memory).
template <typename T>
KeyRun<T> key_run(const T* kbh, const T* vbh, const int32_t* pos, int32_t first, int32_t last, int64_t dh,
                  std::vector<T>& kg, std::vector<T>& vg) {
  const int64_t nk = last - first;
  if (pos[last - 1] - pos[first] == nk - 1)
    return {kbh + static_cast<int64_t>(pos[first]) * dh, vbh + static_cast<int64_t>(pos[first]) * dh};
  kg.resize(nk * dh);
  vg.resize(nk * dh);
  for (int64_t t = 0; t < nk; ++t) {
    const int64_t j = pos[first + t];
    std::copy(kbh + j * dh, kbh + (j + 1) * dh, kg.data() + t * dh);
    std::copy(vbh + j * dh, vbh + (j + 1) * dh, vg.data() + t * dh);
  }
  return {kg.data(), vg.data()};
}

// One block of queries [i0, i0 + nq) (rows row0.. of the (b, h) slice) against its keys'
// compacted run (kfirst, nk keys): s = P and dp = dS = P o (dP - D), [nq, nk] row-major,
// zero outside each query's band.
template <typename T>
void query_block_grads(const T* go, const T* q, const KeyRun<T>& run, const T* delta, const T* lse,
                       const ValidIndex& idx, const Dims& d, T scale, int64_t b, int64_t i0, int64_t nq,
                       int64_t row0, int32_t kfirst, int64_t nk, std::vector<T>& s, std::vector<T>& dp) {
  s.resize(nq * nk);
  dp.resize(nq * nk);
  gemm_abt<T>(nq, nk, d.Dh, scale, q + row0 * d.Dh, d.Dh, run.k, d.Dh, T(0), s.data(), nk);
  gemm_abt<T>(nq, nk, d.Dh, T(1), go + row0 * d.Dh, d.Dh, run.v, d.Dh, T(0), dp.data(), nk);
  for (int64_t r = 0; r < nq; ++r) {
    int32_t f, l;
    idx.band(b, i0 + r, d.w, f, l);
    T* sr = s.data() + r * nk;
    T* dpr = dp.data() + r * nk;
    const int64_t a = f - kfirst, e = l - kfirst;
    const T li = lse[row0 + r], di = delta[row0 + r];
    std::fill(sr, sr + a, T(0));
    std::fill(sr + e, sr + nk, T(0));
    std::fill(dpr, dpr + a, T(0));
    std::fill(dpr + e, dpr + nk, T(0));
    exp_shift_sum(sr + a, e - a, li);  // P
#pragma omp simd
    for (int64_t t = a; t < e; ++t) dpr[t] = sr[t] * (dpr[t] - di);  // dS
  }
}

template <typename T>
void backward_dq_tiled(const T* go, const T* q, const T* k, const T* v, const T* delta, const T* lse,
                       const ValidIndex& idx, const Dims& d, T scale, T* dq) {
  const int64_t nqb = (d.N + kQueryBlock - 1) / kQueryBlock;
  at::parallel_for(0, d.B * d.H * nqb, 1, [&](int64_t u0, int64_t u1) {
    std::vector<T> kg, vg, s, dp;
    for (int64_t u = u0; u < u1; ++u) {
      const int64_t bh = u / nqb, b = bh / d.H;
      const int64_t i0 = (u % nqb) * kQueryBlock, i1 = std::min(d.N, i0 + kQueryBlock), nq = i1 - i0;
      const int64_t row0 = bh * d.N + i0;
      int32_t kfirst, klast;
      idx.block_band(b, i0, i1, d.w, kfirst, klast);
      const int64_t nk = klast - kfirst;
      T* g = dq + row0 * d.Dh;
      if (nk == 0) {
        std::fill(g, g + nq * d.Dh, T(0));
        continue;
      }
      const KeyRun<T> run = key_run(k + bh * d.N * d.Dh, v + bh * d.N * d.Dh, idx.positions(b), kfirst, klast, d.Dh, kg, vg);
      query_block_grads(go, q, run, delta, lse, idx, d, scale, b, i0, nq, row0, kfirst, nk, s, dp);
      gemm_ab<T>(nq, d.Dh, nk, scale, dp.data(), nk, run.k, d.Dh, T(0), g, d.Dh);  // dq = scale dS K
    }
  });
}

template <typename T>
void backward_dkv_tiled(const T* go, const T* q, const T* k, const T* v, const T* delta, const T* lse,
                        const ValidIndex& idx, const Dims& d, T scale, T* dk, T* dv) {
  const int64_t nkb = (d.N + kQueryBlock - 1) / kQueryBlock;
  at::parallel_for(0, d.B * d.H * nkb, 1, [&](int64_t u0, int64_t u1) {
    std::vector<T> kg, vg, s, dp, gk, gv;
    for (int64_t u = u0; u < u1; ++u) {
      const int64_t bh = u / nkb, b = bh / d.H;
      const int64_t p0 = (u % nkb) * kQueryBlock, p1 = std::min(d.N, p0 + kQueryBlock);
      std::fill(dk + (bh * d.N + p0) * d.Dh, dk + (bh * d.N + p1) * d.Dh, T(0));
      std::fill(dv + (bh * d.N + p0) * d.Dh, dv + (bh * d.N + p1) * d.Dh, T(0));
      const int32_t* cnt = idx.pre.data() + b * (d.N + 1);
      const int32_t first = cnt[p0], last = cnt[p1];
      const int64_t nk = last - first;
      if (nk == 0) continue;
      const int32_t* pos = idx.positions(b);
      const KeyRun<T> run = key_run(k + bh * d.N * d.Dh, v + bh * d.N * d.Dh, pos, first, last, d.Dh, kg, vg);
      const int64_t i0 = std::max<int64_t>(0, pos[first] - d.w), i1 = std::min<int64_t>(d.N, pos[last - 1] + d.w + 1);
      const int64_t nq = i1 - i0, row0 = bh * d.N + i0;
      s.resize(nk * nq);
      dp.resize(nk * nq);
      gk.resize(nk * d.Dh);
      gv.resize(nk * d.Dh);
      gemm_abt<T>(nk, nq, d.Dh, scale, run.k, d.Dh, q + row0 * d.Dh, d.Dh, T(0), s.data(), nq);   // S^T
      gemm_abt<T>(nk, nq, d.Dh, T(1), run.v, d.Dh, go + row0 * d.Dh, d.Dh, T(0), dp.data(), nq);  // dP^T
      for (int64_t t = 0; t < nk; ++t) {
        const int64_t j = pos[first + t];
        T* sr = s.data() + t * nq;
        T* dpr = dp.data() + t * nq;
        // queries i0 + [a, e) see key j
        const int64_t a = std::max<int64_t>(j - d.w, i0) - i0, e = std::min<int64_t>(j + d.w + 1, i1) - i0;
        std::fill(sr, sr + a, T(0));
        std::fill(sr + e, sr + nq, T(0));
        std::fill(dpr, dpr + a, T(0));
        std::fill(dpr + e, dpr + nq, T(0));
        const T* lr = lse + row0;
        const T* dr = delta + row0;
#pragma omp simd
        for (int64_t c = a; c < e; ++c) sr[c] -= lr[c];
        exp_shift_sum(sr + a, e - a, T(0));  // P^T
#pragma omp simd
        for (int64_t c = a; c < e; ++c) dpr[c] = sr[c] * (dpr[c] - dr[c]);  // dS^T
      }
      gemm_ab<T>(nk, d.Dh, nq, T(1), s.data(), nq, go + row0 * d.Dh, d.Dh, T(0), gv.data(), d.Dh);
      gemm_ab<T>(nk, d.Dh, nq, scale, dp.data(), nq, q + row0 * d.Dh, d.Dh, T(0), gk.data(), d.Dh);
      for (int64_t t = 0; t < nk; ++t) {
        const int64_t j = pos[first + t];
        std::copy(gk.data() + t * d.Dh, gk.data() + (t + 1) * d.Dh, dk + (bh * d.N + j) * d.Dh);
        std::copy(gv.data() + t * d.Dh, gv.data() + (t + 1) * d.Dh, dv + (bh * d.N + j) * d.Dh);
      }
    }
  });
}

// Wide bands, backward in one pass per (b, h) slice (FlashAttention-2 order): per block of
// kQueryBlock queries (keys: the block's compacted run) S, P, dP and dS as above, then
//   dq = scale dS K (the block's rows), dv_run += P^T dO, dk_run += scale dS^T Q,
// accumulated over the blocks in the slice's compacted key order and scattered to the keys'
// rows at the end: five GEMMs per block instead of the two passes' seven. It parallelises
// over B·H only, so it is used where that gives every thread work (see fused_pays).
template <typename T>
void backward_fused_tiled(const T* go, const T* q, const T* k, const T* v, const T* delta, const T* lse,
                          const ValidIndex& idx, const Dims& d, T scale, T* dq, T* dk, T* dv) {
  const int64_t nqb = (d.N + kQueryBlock - 1) / kQueryBlock;
  at::parallel_for(0, d.B * d.H, 1, [&](int64_t u0, int64_t u1) {
    std::vector<T> kg, vg, s, dp, gk, gv;
    for (int64_t bh = u0; bh < u1; ++bh) {
      const int64_t b = bh / d.H, base = bh * d.N;
      const int64_t nvalid = idx.count(b);
      std::fill(dk + base * d.Dh, dk + (base + d.N) * d.Dh, T(0));
      std::fill(dv + base * d.Dh, dv + (base + d.N) * d.Dh, T(0));
      gk.assign(nvalid * d.Dh, T(0));
      gv.assign(nvalid * d.Dh, T(0));
      const int32_t* pos = idx.positions(b);
      const T* kbh = k + base * d.Dh;
      const T* vbh = v + base * d.Dh;
      for (int64_t qb = 0; qb < nqb; ++qb) {
        const int64_t i0 = qb * kQueryBlock, i1 = std::min(d.N, i0 + kQueryBlock), nq = i1 - i0;
        const int64_t row0 = base + i0;
        int32_t kfirst, klast;
        idx.block_band(b, i0, i1, d.w, kfirst, klast);
        const int64_t nk = klast - kfirst;
        T* g = dq + row0 * d.Dh;
        if (nk == 0) {
          std::fill(g, g + nq * d.Dh, T(0));
          continue;
        }
        const KeyRun<T> run = key_run(kbh, vbh, pos, kfirst, klast, d.Dh, kg, vg);
        query_block_grads(go, q, run, delta, lse, idx, d, scale, b, i0, nq, row0, kfirst, nk, s, dp);
        gemm_ab<T>(nq, d.Dh, nk, scale, dp.data(), nk, run.k, d.Dh, T(0), g, d.Dh);  // dq = scale dS K
        gemm_atb<T>(nk, d.Dh, nq, T(1), s.data(), nk, go + row0 * d.Dh, d.Dh, T(1), gv.data() + kfirst * d.Dh,
                    d.Dh);  // dv_run += P^T dO
        gemm_atb<T>(nk, d.Dh, nq, scale, dp.data(), nk, q + row0 * d.Dh, d.Dh, T(1), gk.data() + kfirst * d.Dh,
                    d.Dh);  // dk_run += scale dS^T Q
      }
      for (int64_t t = 0; t < nvalid; ++t) {
        const int64_t j = pos[t];
        std::copy(gk.data() + t * d.Dh, gk.data() + (t + 1) * d.Dh, dk + (base + j) * d.Dh);
        std::copy(gv.data() + t * d.Dh, gv.data() + (t + 1) * d.Dh, dv + (base + j) * d.Dh);
      }
    }
  });
}

// Whether the one-pass backward keeps every thread busy: at least two (b, h) slices per
// thread. DIFFKFC_CPU_FUSED_BWD=0 / 1 forces it off / on.
inline bool fused_pays(const Dims& d) {
  static const char* env = std::getenv("DIFFKFC_CPU_FUSED_BWD");
  if (env && *env) return env[0] != '0';
  return d.B * d.H >= 2 * static_cast<int64_t>(at::get_num_threads());
}

void check_cpu_float(const at::Tensor& q) {
  const auto t = q.scalar_type();
  TORCH_CHECK(t == at::kFloat || t == at::kDouble || t == at::kHalf || t == at::kBFloat16,
              "dilated_mask_attention: q must be float32/float16/bfloat16/float64, got ", t);
  TORCH_CHECK(q.device().is_cpu(), "dilated_mask_attention: the CPU kernel got q on ", q.device());
}

Dims dims_of(const at::Tensor& q, int64_t window) {
  const int64_t n = q.size(2);
  TORCH_CHECK(n < std::numeric_limits<int32_t>::max(), "dilated_mask_attention: q's N = ", n, " is too long");
  return Dims{q.size(0), q.size(1), n, q.size(3), std::min<int64_t>(window, std::max<int64_t>(n - 1, 0))};
}

std::tuple<at::Tensor, at::Tensor> dma_forward_cpu(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                   const at::Tensor& valid, int64_t window, double scale) {
  check_dma_inputs(q, k, v, valid, window);
  check_cpu_float(q);
  const auto acc = acc_type_of(q.scalar_type());
  const Dims d = dims_of(q, window);
  auto out = at::empty(q.sizes(), q.options().dtype(acc));
  auto lse = at::empty({d.B, d.H, d.N}, q.options().dtype(at::kFloat));
  if (q.numel() > 0) {
    const auto qc = q.to(acc).contiguous(), kc = k.to(acc).contiguous(), vc = v.to(acc).contiguous();
    const ValidIndex idx(valid.contiguous());
    AT_DISPATCH_FLOATING_TYPES(acc, "dma_forward_cpu", [&] {
      auto kernel = use_tiled(d, idx) ? forward_tiled_kernel<scalar_t> : forward_kernel<scalar_t>;
      kernel(qc.data_ptr<scalar_t>(), kc.data_ptr<scalar_t>(), vc.data_ptr<scalar_t>(), idx, d,
                               static_cast<scalar_t>(scale), out.data_ptr<scalar_t>(), lse.data_ptr<float>());
    });
  } else if (lse.numel() > 0) {  // Dh == 0: every query with a key outputs an empty row.
    lse.fill_(-std::numeric_limits<float>::infinity());
  }
  return {out.to(q.scalar_type()), lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> dma_backward_cpu(const at::Tensor& grad_out, const at::Tensor& q,
                                                                const at::Tensor& k, const at::Tensor& v,
                                                                const at::Tensor& valid, const at::Tensor& out,
                                                                const at::Tensor& lse, int64_t window, double scale) {
  check_dma_inputs(q, k, v, valid, window);
  check_cpu_float(q);
  check_dma_backward_inputs(grad_out, q, out, lse);
  const auto acc = acc_type_of(q.scalar_type());
  const Dims d = dims_of(q, window);
  auto dq = at::empty(q.sizes(), q.options().dtype(acc));
  auto dk = at::empty(q.sizes(), q.options().dtype(acc));
  auto dv = at::empty(q.sizes(), q.options().dtype(acc));
  if (q.numel() > 0) {
    const auto qc = q.to(acc).contiguous(), kc = k.to(acc).contiguous(), vc = v.to(acc).contiguous();
    const auto goc = grad_out.to(acc).contiguous(), oc = out.to(acc).contiguous();
    const auto lsec = lse.contiguous();
    const auto validc = valid.contiguous();
    const ValidIndex idx(validc);
    auto delta = at::empty({d.B, d.H, d.N}, q.options().dtype(acc));
    auto lse_acc = at::empty({d.B, d.H, d.N}, q.options().dtype(acc));
    AT_DISPATCH_FLOATING_TYPES(acc, "dma_backward_cpu", [&] {
      const auto s = static_cast<scalar_t>(scale);
      const scalar_t *pq = qc.data_ptr<scalar_t>(), *pk = kc.data_ptr<scalar_t>(), *pv = vc.data_ptr<scalar_t>();
      const scalar_t* pgo = goc.data_ptr<scalar_t>();
      scalar_t* pdelta = delta.data_ptr<scalar_t>();
      scalar_t* plse = lse_acc.data_ptr<scalar_t>();
      backward_prologue<scalar_t>(pgo, oc.data_ptr<scalar_t>(), pq, pk, lsec.data_ptr<float>(), idx, d, s, pdelta,
                                  plse);
      if (use_tiled(d, idx) && fused_pays(d)) {
        backward_fused_tiled<scalar_t>(pgo, pq, pk, pv, pdelta, plse, idx, d, s, dq.data_ptr<scalar_t>(),
                                       dk.data_ptr<scalar_t>(), dv.data_ptr<scalar_t>());
      } else if (use_tiled(d, idx)) {
        backward_dq_tiled<scalar_t>(pgo, pq, pk, pv, pdelta, plse, idx, d, s, dq.data_ptr<scalar_t>());
        backward_dkv_tiled<scalar_t>(pgo, pq, pk, pv, pdelta, plse, idx, d, s, dk.data_ptr<scalar_t>(),
                                     dv.data_ptr<scalar_t>());
      } else {
        backward_dq_kernel<scalar_t>(pgo, pq, pk, pv, pdelta, plse, idx, d, s, dq.data_ptr<scalar_t>());
        backward_dkv_kernel<scalar_t>(pgo, pq, pk, pv, pdelta, plse, validc.data_ptr<bool>(), d, s,
                                      dk.data_ptr<scalar_t>(), dv.data_ptr<scalar_t>());
      }
    });
  } else {
    dq.zero_();
    dk.zero_();
    dv.zero_();
  }
  const auto t = q.scalar_type();
  return {dq.to(t), dk.to(t), dv.to(t)};
}

}  // namespace
}  // namespace cpu
}  // namespace diffkfc

TORCH_LIBRARY_IMPL(diffkfc, CPU, m) {
  m.impl("dma_forward", &diffkfc::cpu::dma_forward_cpu);
  m.impl("dma_backward", &diffkfc::cpu::dma_backward_cpu);
}
