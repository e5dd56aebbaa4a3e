"""Triton kernels of the dilated mask attention (SPEC §2.1): forward and backward.

Flash-attention style: one program per (query or key tile, batch·head), online softmax in
the accumulator dtype, and a loop that visits only the tiles intersecting the band
``|i - j| <= WINDOW`` of its own tile, so the cost is ``O(N · (2·WINDOW + BLOCK))`` per head.

Conventions shared by all kernels:

* The grid is one-dimensional, ``n_tiles · B·H`` programs; ``pid % n_tiles`` is the tile,
  ``pid // n_tiles`` the batch·head (no 65535 limit on the second grid axis).
* Tensor element offsets are int64 (``b``, ``h`` and row indices are widened before they
  meet a stride), so ``B·H·N·Dh`` may exceed 2³¹.
* Scores are kept in base 2: ``s2 = q·k · scale · log2(e)``, ``lse2 = log2 Σ_j 2^{s2_j}``
  (natural lse · log2 e). A row with no allowed key has ``lse2 = -inf`` and output 0; the
  ``-inf - -inf`` of the textbook online softmax is avoided by shifting with 0 instead.
* ``LSE.dtype.element_ty`` (float32, or float64 for float64 inputs) is the accumulator
  dtype. ``F64`` computes products as broadcast multiply + sum (no ``tl.dot``, whose
  float64 form does not compile for sm_90 here) and splits the scale into two float32
  parts (``hi + lo``), since Triton passes Python floats as float32.
* ``UPCAST`` (set only under the interpreter, for bfloat16) feeds ``tl.dot`` float32
  copies of its operands, because the interpreter's ``tl.dot`` mishandles bfloat16.
* ``DH`` is a constexpr: at ``DH == BLOCK_D`` the head-dim masks of every load and store
  fold away (one compiled kernel per head size).
* ``BAND`` (constexpr) applies ``|i - j| <= WINDOW``; the host passes ``False`` when the
  window spans every key (``WINDOW >= N - 1``), which skips that test on every score.
* ``PREC`` is ``tl.dot``'s ``input_precision`` for float32 inputs (``"tf32x3"``,
  ``"tf32"`` or ``"ieee"``; ``None``, the default, otherwise). Probabilities and ``dS`` are cast to the
  input dtype before their products, as in FlashAttention-2; accumulation is in float32.
* ``AHEAD`` (constexpr; forward and dq kernels) loads each loop iteration's key bias (from
  the mask bytes, one byte a key) one iteration ahead, in registers. The software pipeliner
  stages the K / V tiles (and, in the dk / dv kernel, the float32 ``lse2`` / ``delta``
  vectors) through shared memory, but not byte loads. The host turns it on where it
  measured faster (:func:`diffkfc.triton.dma._ahead`); the results are the same either way.
* ``NK`` is the number of keys (``N`` that of queries; the dilated mask attention has
  ``NK == N``, the decoder's cross-attention of :mod:`diffkfc.triton.attention` ``N - 2``).
  ``DROPOUT`` (constexpr) drops probabilities where a Philox number (:func:`_keep`: one
  Philox call for ``DRAWS`` = 4 or 8 consecutive keys of a query) is below ``DROP_P`` and
  scales the rest by ``INV_KEEP``: forward, dq and dk / dv kernels draw the same number for
  the same score, so no mask is stored. ``SEED`` points to the call's int64 seed (any
  pointer when off).
"""
from __future__ import annotations

import triton
import triton.language as tl


@triton.jit
def _mm(a, b, acc, PREC: tl.constexpr, UPCAST: tl.constexpr, F64: tl.constexpr):
    """``acc + a @ b`` for ``a: [M, K]``, ``b: [K, N]``, ``acc: [M, N]`` (tensor cores).

    float64 (``F64``, meant for gradcheck on small tiles) is a broadcast multiply + sum:
    Triton 3.6 fails to lower a float64 ``tl.dot`` (DMMA) of these tiles for sm_90 ("fp64
    don't support largeK MMA").
    """
    if F64:
        acc = acc + tl.sum(a.to(tl.float64)[:, :, None] * b.to(tl.float64)[None, :, :], axis=1)
    elif UPCAST:  # interpreter only: its tl.dot multiplies bfloat16's raw uint16 bits
        acc = tl.dot(a.to(tl.float32), b.to(tl.float32), acc, input_precision="ieee")
    else:
        acc = tl.dot(a, b, acc, input_precision=PREC)
    return acc


@triton.jit
def _scaled(x, hi, lo, F64: tl.constexpr):
    """``x · (hi + lo)`` in ``x``'s dtype; the low part only matters (and is only used) for
    float64. Under torch.compile, Inductor passes Python floats as float64 scalars: the cast
    keeps the loop-carried softmax state in the accumulator dtype."""
    if F64:
        return x * hi + x * lo
    else:
        return (x * hi).to(x.dtype)


@triton.jit
def _band(offs_q, offs_k, WINDOW):
    """``[len(offs_q), len(offs_k)]`` bool: ``|i - j| <= WINDOW``."""
    diff = offs_q[:, None] - offs_k[None, :]
    return (diff <= WINDOW) & (diff >= -WINDOW)


@triton.jit
def _key_bias(valid_row, offs_n, n_ok, acc_t: tl.constexpr):
    """``0`` for valid keys, ``-inf`` for invalid and out-of-range ones: added to the scores
    (one add per score instead of a select; ``x + 0`` is exact, so the result is the same)."""
    key_ok = tl.load(valid_row + offs_n, mask=n_ok, other=0) != 0
    return tl.where(key_ok, 0.0, float("-inf")).to(acc_t)


@triton.jit
def _tile_ptrs(base, offs_row, offs_d, s_row, s_d):
    """Pointers of a ``[rows, BLOCK_D]`` tile (row offsets widened to int64)."""
    return base + offs_row.to(tl.int64)[:, None] * s_row + offs_d[None, :] * s_d


@triton.jit
def _keep(seed, offs_q, start_k, NK, DROP_P, BLOCK_Q: tl.constexpr, BLOCK_K: tl.constexpr, DRAWS: tl.constexpr):
    """Attention dropout's keep mask ``[BLOCK_Q, BLOCK_K]`` of queries ``offs_q`` against the
    keys ``start_k ..`` (a multiple of ``DRAWS``) of one batch·head. One Philox call keyed by
    ``seed`` (the call's seed + batch·head) at counter ``i · ceil(NK / DRAWS) + j // DRAWS``
    decides ``DRAWS`` consecutive keys of a query, so every kernel and tile shape draws the same
    number for the same score:

    * ``DRAWS == 4``: its four float32 uniforms, kept where ``>= DROP_P`` (a float);
    * ``DRAWS == 8``: the two 16-bit halves of each of its four words, kept where ``>= DROP_P``
      (an integer threshold ``round(p · 2¹⁶)``), an eighth of the Philox rounds of one draw
      per score (FlashAttention draws 8-bit numbers the same way).
    """
    groups = start_k // DRAWS + tl.arange(0, BLOCK_K // DRAWS)
    counter = offs_q[:, None] * ((NK + DRAWS - 1) // DRAWS) + groups[None, :]
    if DRAWS == 8:
        r0, r1, r2, r3 = tl.randint4x(seed, counter)
        w = tl.reshape(tl.join(tl.join(r0, r1), tl.join(r2, r3)), [BLOCK_Q, BLOCK_K // 2])
        u = tl.reshape(tl.join(w & 0xFFFF, w >> 16), [BLOCK_Q, BLOCK_K])
        return u.to(tl.int32) >= DROP_P  # halves < 2¹⁶: exact as int32
    else:
        u0, u1, u2, u3 = tl.rand4x(seed, counter)
        u = tl.reshape(tl.join(tl.join(u0, u1), tl.join(u2, u3)), [BLOCK_Q, BLOCK_K])
        return u >= DROP_P


@triton.jit
def _dma_fwd_kernel(
    Q, K, V, VALID, OUT, LSE,
    s_qb, s_qh, s_qn, s_qd,
    s_kb, s_kh, s_kn, s_kd,
    s_vb, s_vh, s_vn, s_vd,
    s_ob, s_oh, s_on, s_od,
    H, N, NK, DH: tl.constexpr, WINDOW,
    qk_scale_hi, qk_scale_lo, SEED, DROP_P, INV_KEEP,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_D: tl.constexpr,
    F64: tl.constexpr, PREC: tl.constexpr, UPCAST: tl.constexpr, BAND: tl.constexpr = True,
    AHEAD: tl.constexpr = False, DROPOUT: tl.constexpr = False, DRAWS: tl.constexpr = 4,
):
    n_tiles = tl.cdiv(N, BLOCK_M)
    pid = tl.program_id(0)
    pid_m = pid % n_tiles
    pid_bh = pid // n_tiles
    b = (pid_bh // H).to(tl.int64)
    h = (pid_bh % H).to(tl.int64)
    acc_t = LSE.dtype.element_ty

    start_m = pid_m * BLOCK_M
    offs_m = start_m + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, BLOCK_D)
    m_ok = offs_m < N
    d_ok = offs_d < DH
    q = tl.load(_tile_ptrs(Q + b * s_qb + h * s_qh, offs_m, offs_d, s_qn, s_qd),
                mask=m_ok[:, None] & d_ok[None, :], other=0.0)
    k_base = K + b * s_kb + h * s_kh
    v_base = V + b * s_vb + h * s_vh
    valid_base = VALID + b * NK
    if DROPOUT:
        seed = tl.load(SEED) + pid_bh

    m_i = tl.full([BLOCK_M], float("-inf"), dtype=acc_t)
    l_i = tl.zeros([BLOCK_M], dtype=acc_t)
    acc = tl.zeros([BLOCK_M, BLOCK_D], dtype=acc_t)

    # Key tiles intersecting [start_m - WINDOW, start_m + BLOCK_M - 1 + WINDOW].
    lo = (tl.maximum(start_m - WINDOW, 0) // BLOCK_N) * BLOCK_N
    hi = tl.minimum(start_m + BLOCK_M + WINDOW, NK)
    if AHEAD:
        kbias_next = _key_bias(valid_base, lo + tl.arange(0, BLOCK_N), lo + tl.arange(0, BLOCK_N) < NK, acc_t)
    for start_n in range(lo, hi, BLOCK_N):
        offs_n = start_n + tl.arange(0, BLOCK_N)
        n_ok = offs_n < NK
        kv_mask = n_ok[:, None] & d_ok[None, :]
        k = tl.load(_tile_ptrs(k_base, offs_n, offs_d, s_kn, s_kd), mask=kv_mask, other=0.0)
        v = tl.load(_tile_ptrs(v_base, offs_n, offs_d, s_vn, s_vd), mask=kv_mask, other=0.0)
        if AHEAD:  # this tile's key bias was loaded one iteration ahead; load the next one's
            kbias = kbias_next
            kbias_next = _key_bias(valid_base, offs_n + BLOCK_N, offs_n + BLOCK_N < NK, acc_t)
        else:
            kbias = _key_bias(valid_base, offs_n, n_ok, acc_t)

        qk = _mm(q, tl.trans(k), tl.zeros([BLOCK_M, BLOCK_N], dtype=acc_t), PREC, UPCAST, F64)
        s = _scaled(qk, qk_scale_hi, qk_scale_lo, F64) + kbias[None, :]
        if BAND:
            s = tl.where(_band(offs_m, offs_n, WINDOW), s, float("-inf"))

        m_new = tl.maximum(m_i, tl.max(s, 1))
        shift = tl.where(m_new == float("-inf"), 0.0, m_new)  # no -inf - -inf
        p = tl.exp2(s - shift[:, None])
        alpha = tl.exp2(m_i - shift)
        l_i = l_i * alpha + tl.sum(p, 1)  # the softmax's sum is over all its terms, dropped or not
        if DROPOUT:
            p = tl.where(_keep(seed, offs_m, start_n, NK, DROP_P, BLOCK_M, BLOCK_N, DRAWS), p, 0.0)
        acc = _mm(p.to(v.dtype), v, acc * alpha[:, None], PREC, UPCAST, F64)
        m_i = m_new

    has_key = l_i > 0.0
    l_safe = tl.where(has_key, l_i, 1.0)
    out = acc / l_safe[:, None]  # rows without keys: acc == 0, so out == 0
    if DROPOUT:
        out = out * INV_KEEP
    lse2 = tl.where(has_key, m_i + tl.log2(l_safe), float("-inf"))
    tl.store(_tile_ptrs(OUT + b * s_ob + h * s_oh, offs_m, offs_d, s_on, s_od),
             out.to(OUT.dtype.element_ty), mask=m_ok[:, None] & d_ok[None, :])
    tl.store(LSE + pid_bh.to(tl.int64) * N + offs_m, lse2, mask=m_ok)


@triton.jit
def _dma_bwd_preprocess_kernel(
    OUT, DO, DELTA,
    s_ob, s_oh, s_on, s_od,
    s_gb, s_gh, s_gn, s_gd,
    H, N, DH: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_D: tl.constexpr,
):
    """``DELTA[bh, i] = Σ_d dO[i, d] · O[i, d]`` (accumulator dtype)."""
    n_tiles = tl.cdiv(N, BLOCK_M)
    pid = tl.program_id(0)
    pid_m = pid % n_tiles
    pid_bh = pid // n_tiles
    b = (pid_bh // H).to(tl.int64)
    h = (pid_bh % H).to(tl.int64)
    acc_t = DELTA.dtype.element_ty
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, BLOCK_D)
    m_ok = offs_m < N
    mask = m_ok[:, None] & (offs_d < DH)[None, :]
    o = tl.load(_tile_ptrs(OUT + b * s_ob + h * s_oh, offs_m, offs_d, s_on, s_od), mask=mask, other=0.0)
    do = tl.load(_tile_ptrs(DO + b * s_gb + h * s_gh, offs_m, offs_d, s_gn, s_gd), mask=mask, other=0.0)
    delta = tl.sum(o.to(acc_t) * do.to(acc_t), axis=1)
    tl.store(DELTA + pid_bh.to(tl.int64) * N + offs_m, delta, mask=m_ok)


@triton.jit
def _load_lse2(LSE, row, offs, ok):
    """lse2 of the rows ``offs``; ``-inf`` (no key) becomes ``+inf`` so ``2^(s - lse2) = 0``."""
    lse2 = tl.load(LSE + row + offs, mask=ok, other=float("inf"))
    return tl.where(lse2 == float("-inf"), float("inf"), lse2)


@triton.jit
def _dma_bwd_dq_kernel(
    Q, K, V, VALID, DO, LSE, DELTA, DQ,
    s_qb, s_qh, s_qn, s_qd,
    s_kb, s_kh, s_kn, s_kd,
    s_vb, s_vh, s_vn, s_vd,
    s_gb, s_gh, s_gn, s_gd,
    s_dqb, s_dqh, s_dqn, s_dqd,
    H, N, NK, DH: tl.constexpr, WINDOW,
    scale_hi, scale_lo, qk_scale_hi, qk_scale_lo, SEED, DROP_P, INV_KEEP,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_D: tl.constexpr,
    F64: tl.constexpr, PREC: tl.constexpr, UPCAST: tl.constexpr, BAND: tl.constexpr = True,
    AHEAD: tl.constexpr = False, DROPOUT: tl.constexpr = False, DRAWS: tl.constexpr = 4,
):
    """``dQ = scale · dS @ K`` for one query tile, over the key tiles of its band."""
    n_tiles = tl.cdiv(N, BLOCK_M)
    pid = tl.program_id(0)
    pid_m = pid % n_tiles
    pid_bh = pid // n_tiles
    b = (pid_bh // H).to(tl.int64)
    h = (pid_bh % H).to(tl.int64)
    row = pid_bh.to(tl.int64) * N
    acc_t = LSE.dtype.element_ty

    start_m = pid_m * BLOCK_M
    offs_m = start_m + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, BLOCK_D)
    m_ok = offs_m < N
    d_ok = offs_d < DH
    qmask = m_ok[:, None] & d_ok[None, :]
    q = tl.load(_tile_ptrs(Q + b * s_qb + h * s_qh, offs_m, offs_d, s_qn, s_qd), mask=qmask, other=0.0)
    do = tl.load(_tile_ptrs(DO + b * s_gb + h * s_gh, offs_m, offs_d, s_gn, s_gd), mask=qmask, other=0.0)
    lse2 = _load_lse2(LSE, row, offs_m, m_ok)
    delta = tl.load(DELTA + row + offs_m, mask=m_ok, other=0.0)
    k_base = K + b * s_kb + h * s_kh
    v_base = V + b * s_vb + h * s_vh
    valid_base = VALID + b * NK
    if DROPOUT:
        seed = tl.load(SEED) + pid_bh

    dq = tl.zeros([BLOCK_M, BLOCK_D], dtype=acc_t)
    lo = (tl.maximum(start_m - WINDOW, 0) // BLOCK_N) * BLOCK_N
    hi = tl.minimum(start_m + BLOCK_M + WINDOW, NK)
    if AHEAD:
        kbias_next = _key_bias(valid_base, lo + tl.arange(0, BLOCK_N), lo + tl.arange(0, BLOCK_N) < NK, acc_t)
    for start_n in range(lo, hi, BLOCK_N):
        offs_n = start_n + tl.arange(0, BLOCK_N)
        n_ok = offs_n < NK
        kv_mask = n_ok[:, None] & d_ok[None, :]
        k = tl.load(_tile_ptrs(k_base, offs_n, offs_d, s_kn, s_kd), mask=kv_mask, other=0.0)
        v = tl.load(_tile_ptrs(v_base, offs_n, offs_d, s_vn, s_vd), mask=kv_mask, other=0.0)
        if AHEAD:  # this tile's key bias was loaded one iteration ahead; load the next one's
            kbias = kbias_next
            kbias_next = _key_bias(valid_base, offs_n + BLOCK_N, offs_n + BLOCK_N < NK, acc_t)
        else:
            kbias = _key_bias(valid_base, offs_n, n_ok, acc_t)

        qk = _mm(q, tl.trans(k), tl.zeros([BLOCK_M, BLOCK_N], dtype=acc_t), PREC, UPCAST, F64)
        s = _scaled(qk, qk_scale_hi, qk_scale_lo, F64) + kbias[None, :]
        if BAND:
            s = tl.where(_band(offs_m, offs_n, WINDOW), s, float("-inf"))
        p = tl.exp2(s - lse2[:, None])  # masked: 2^-inf = 0 (lse2 is finite or +inf)
        dp = _mm(do, tl.trans(v), tl.zeros([BLOCK_M, BLOCK_N], dtype=acc_t), PREC, UPCAST, F64)
        if DROPOUT:  # d(P·Z / keep) = dP · Z / keep; delta = rowsum(dO · O) already holds the dropout
            dp = tl.where(_keep(seed, offs_m, start_n, NK, DROP_P, BLOCK_M, BLOCK_N, DRAWS), dp * INV_KEEP, 0.0)
        ds = p * (dp - delta[:, None])
        dq = _mm(ds.to(k.dtype), k, dq, PREC, UPCAST, F64)

    dq = _scaled(dq, scale_hi, scale_lo, F64)
    tl.store(_tile_ptrs(DQ + b * s_dqb + h * s_dqh, offs_m, offs_d, s_dqn, s_dqd),
             dq.to(DQ.dtype.element_ty), mask=qmask)


@triton.jit
def _dma_bwd_dkdv_kernel(
    Q, K, V, VALID, DO, LSE, DELTA, DK, DV,
    s_qb, s_qh, s_qn, s_qd,
    s_kb, s_kh, s_kn, s_kd,
    s_vb, s_vh, s_vn, s_vd,
    s_gb, s_gh, s_gn, s_gd,
    s_dkb, s_dkh, s_dkn, s_dkd,
    s_dvb, s_dvh, s_dvn, s_dvd,
    H, N, NK, DH: tl.constexpr, WINDOW,
    scale_hi, scale_lo, qk_scale_hi, qk_scale_lo, SEED, DROP_P, INV_KEEP,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_D: tl.constexpr,
    F64: tl.constexpr, PREC: tl.constexpr, UPCAST: tl.constexpr, BAND: tl.constexpr = True,
    DROPOUT: tl.constexpr = False, DRAWS: tl.constexpr = 4,
):
    """``dV = Pᵀ @ dO``, ``dK = scale · dSᵀ @ Q`` for one key tile (``BLOCK_N`` keys), over
    the query tiles (``BLOCK_M``) of its band. The band is symmetric, so every key tile owns
    its rows of dK and dV: no atomics."""
    n_tiles = tl.cdiv(NK, BLOCK_N)
    pid = tl.program_id(0)
    pid_n = pid % n_tiles
    pid_bh = pid // n_tiles
    b = (pid_bh // H).to(tl.int64)
    h = (pid_bh % H).to(tl.int64)
    row = pid_bh.to(tl.int64) * N
    acc_t = LSE.dtype.element_ty

    start_n = pid_n * BLOCK_N
    offs_n = start_n + tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, BLOCK_D)
    n_ok = offs_n < NK
    d_ok = offs_d < DH
    kv_mask = n_ok[:, None] & d_ok[None, :]
    k = tl.load(_tile_ptrs(K + b * s_kb + h * s_kh, offs_n, offs_d, s_kn, s_kd), mask=kv_mask, other=0.0)
    v = tl.load(_tile_ptrs(V + b * s_vb + h * s_vh, offs_n, offs_d, s_vn, s_vd), mask=kv_mask, other=0.0)
    kbias = _key_bias(VALID + b * NK, offs_n, n_ok, acc_t)
    if DROPOUT:
        seed = tl.load(SEED) + pid_bh
    q_base = Q + b * s_qb + h * s_qh
    do_base = DO + b * s_gb + h * s_gh

    dk = tl.zeros([BLOCK_N, BLOCK_D], dtype=acc_t)
    dv = tl.zeros([BLOCK_N, BLOCK_D], dtype=acc_t)
    # Query tiles intersecting [start_n - WINDOW, start_n + BLOCK_N - 1 + WINDOW].
    lo = (tl.maximum(start_n - WINDOW, 0) // BLOCK_M) * BLOCK_M
    hi = tl.minimum(start_n + BLOCK_N + WINDOW, N)
    for start_m in range(lo, hi, BLOCK_M):
        offs_m = start_m + tl.arange(0, BLOCK_M)
        m_ok = offs_m < N
        qmask = m_ok[:, None] & d_ok[None, :]
        q = tl.load(_tile_ptrs(q_base, offs_m, offs_d, s_qn, s_qd), mask=qmask, other=0.0)
        do = tl.load(_tile_ptrs(do_base, offs_m, offs_d, s_gn, s_gd), mask=qmask, other=0.0)
        lse2 = _load_lse2(LSE, row, offs_m, m_ok)
        delta = tl.load(DELTA + row + offs_m, mask=m_ok, other=0.0)

        # Transposed scores [BLOCK_N, BLOCK_M]: keys on rows.
        qk_t = _mm(k, tl.trans(q), tl.zeros([BLOCK_N, BLOCK_M], dtype=acc_t), PREC, UPCAST, F64)
        s_t = _scaled(qk_t, qk_scale_hi, qk_scale_lo, F64) + kbias[:, None]
        if BAND:
            s_t = tl.where(_band(offs_n, offs_m, WINDOW), s_t, float("-inf"))
        p_t = tl.exp2(s_t - lse2[None, :])
        if DROPOUT:  # dV = (P·Z / keep)ᵀ dO; d(P·Z / keep) = dP · Z / keep
            keep_t = tl.trans(_keep(seed, offs_m, start_n, NK, DROP_P, BLOCK_M, BLOCK_N, DRAWS))
            dv = _mm(tl.where(keep_t, p_t * INV_KEEP, 0.0).to(do.dtype), do, dv, PREC, UPCAST, F64)
            dp_t = _mm(v, tl.trans(do), tl.zeros([BLOCK_N, BLOCK_M], dtype=acc_t), PREC, UPCAST, F64)
            dp_t = tl.where(keep_t, dp_t * INV_KEEP, 0.0)
        else:
            dv = _mm(p_t.to(do.dtype), do, dv, PREC, UPCAST, F64)
            dp_t = _mm(v, tl.trans(do), tl.zeros([BLOCK_N, BLOCK_M], dtype=acc_t), PREC, UPCAST, F64)
        ds_t = p_t * (dp_t - delta[None, :])
        dk = _mm(ds_t.to(q.dtype), q, dk, PREC, UPCAST, F64)

    dk = _scaled(dk, scale_hi, scale_lo, F64)
    tl.store(_tile_ptrs(DK + b * s_dkb + h * s_dkh, offs_n, offs_d, s_dkn, s_dkd),
             dk.to(DK.dtype.element_ty), mask=kv_mask)
    tl.store(_tile_ptrs(DV + b * s_dvb + h * s_dvh, offs_n, offs_d, s_dvn, s_dvd),
             dv.to(DV.dtype.element_ty), mask=kv_mask)
