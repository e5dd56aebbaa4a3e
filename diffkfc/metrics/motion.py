"""Motion metrics of the paper (SPEC §6; paper "Evaluation Metrics", Tables 1–4).

Joint-space metrics take joint positions in metres, numpy arrays or torch tensors
``[B, T, J, 3]`` (y up), with ``lengths [B]`` (frames ``>= lengths[b]`` are padding and are
never read) and keyframes given either as a bool mask ``[B, T]`` or as frame indices
``[B, K]`` (``-1`` = none, as ``Keyframes.from_indices``).  Every metric is first averaged
within a motion, then over motions (a motion with nothing to measure, e.g. no keyframe, is
left out of the mean; with ``reduce=False`` it is ``nan``).

* :func:`ade` — Average Displacement Error: mean joint L2 over the non-keyframe frames,
  for several samples per motion (``pred [S, B, T, J, 3]``) the sample closest to GT
  (best-of-S, Yuan & Kitani 2020).
* :func:`keyframe_error` — K-Err: mean joint L2 at the keyframe frames.
* :func:`keyframe_smoothness` — KS: joint acceleration magnitude around each keyframe.
* :func:`foot_skating_ratio` — GMD / OmniControl foot-skating ratio.

Embedding metrics follow the T2M evaluation code (Guo et al. 2022): :func:`diversity`,
:func:`multimodality`, :func:`activation_statistics`, :func:`fid`,
:func:`frechet_distance`, :func:`r_precision`, :func:`matching_score`.
:func:`motion_descriptor` gives a fixed-size joint-space descriptor, for a Diversity in
metres when no text–motion evaluator is at hand.

Bad shapes or values raise ``ValueError`` naming the argument.  Results are Python floats
(``reduce=True``) or float64 numpy arrays.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = [
    "ade", "keyframe_error", "keyframe_smoothness", "foot_skating_ratio", "motion_descriptor",
    "diversity", "multimodality", "activation_statistics", "fid", "frechet_distance",
    "r_precision", "matching_score", "euclidean_distance_matrix", "as_frame_mask",
]


# ----------------------------------------------------------------------------- inputs


def _np(x: Any, name: str) -> np.ndarray:
    """``x`` (numpy / torch / nested lists) as a float64 numpy array."""
    if x is None:
        raise ValueError(f"{name} must be an array, got None")
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor, without importing torch
        x = x.detach().cpu()
        if getattr(x, "dtype", None) is not None and str(x.dtype) in ("torch.bfloat16", "torch.float16"):
            x = x.float()
        x = x.numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array: {exc}") from None
    return a


def _joints(x: Any, name: str, *, samples: bool = False) -> np.ndarray:
    """``[B, T, J, 3]`` (or ``[S, B, T, J, 3]`` when ``samples``) joint positions."""
    a = _np(x, name)
    ok = a.ndim == 4 or (samples and a.ndim == 5)
    if not ok or a.shape[-1] != 3:
        want = "[B, T, J, 3] or [S, B, T, J, 3]" if samples else "[B, T, J, 3]"
        raise ValueError(f"{name} must be joint positions {want}, got shape {a.shape}")
    if min(a.shape) == 0:
        raise ValueError(f"{name} must not be empty, got shape {a.shape}")
    return a


def _lengths(lengths: Any, b: int, t: int, name: str = "lengths") -> np.ndarray:
    """``int64 [B]`` in ``[0, T]``; ``None`` = every motion is ``T`` frames."""
    if lengths is None:
        return np.full(b, t, dtype=np.int64)
    if hasattr(lengths, "detach"):
        lengths = lengths.detach().cpu().numpy()
    a = np.asarray(lengths)
    if a.ndim != 1 or a.shape[0] != b:
        raise ValueError(f"{name} must be [B={b}], got shape {a.shape}")
    if a.dtype.kind not in "iu":
        if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
            a = a.astype(np.int64)
        else:
            raise ValueError(f"{name} must hold integers, got dtype {a.dtype}")
    a = a.astype(np.int64)
    if np.any(a < 0) or np.any(a > t):
        raise ValueError(f"{name} must lie in [0, T={t}], got {a.tolist()}")
    return a


def _valid(lengths: np.ndarray, t: int) -> np.ndarray:
    return np.arange(t)[None, :] < lengths[:, None]


def as_frame_mask(keyframes: Any, b: int, t: int, lengths: Any = None, name: str = "keyframe_mask") -> np.ndarray:
    """Keyframes as ``bool [B, T]``.

    ``keyframes`` is a bool mask ``[B, T]`` or integer frame indices ``[B, K]`` (``-1`` or
    any negative value = no keyframe).  Keyframes at padding frames (``>= lengths[b]``)
    raise ``ValueError``.
    """
    if keyframes is None:
        raise ValueError(f"{name} must be a bool mask [B, T] or indices [B, K], got None")
    if hasattr(keyframes, "detach"):
        keyframes = keyframes.detach().cpu().numpy()
    a = np.asarray(keyframes)
    if a.ndim != 2 or a.shape[0] != b:
        raise ValueError(f"{name} must be a bool mask [B={b}, T={t}] or indices [B={b}, K], got shape {a.shape}")
    if a.dtype == bool:
        if a.shape[1] != t:
            raise ValueError(f"{name} (bool mask) must be [B={b}, T={t}], got shape {a.shape}")
        mask = a.copy()
    elif a.dtype.kind in "iu":
        if np.any(a >= t):
            raise ValueError(f"{name} (indices) must be < T={t}, got max {int(a.max())}")
        mask = np.zeros((b, t), dtype=bool)
        rows, cols = np.nonzero(a >= 0)
        mask[rows, a[rows, cols]] = True
    else:
        raise ValueError(f"{name} must be bool (mask) or integer (indices), got dtype {a.dtype}")
    if lengths is not None:
        lens = _lengths(lengths, b, t)
        beyond = mask & ~_valid(lens, t)
        if beyond.any():
            r, f = (int(v) for v in np.argwhere(beyond)[0])
            raise ValueError(f"{name}: motion {r} has a keyframe at frame {f}, beyond lengths[{r}] = {lens[r]}")
    return mask


def _reduce(per_motion: np.ndarray, reduce: bool):
    if not reduce:
        return per_motion
    ok = np.isfinite(per_motion)
    return float(per_motion[ok].mean()) if ok.any() else float("nan")


def _masked_mean(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Mean of ``values [..., T]`` over the last axis where ``weights`` (nan where none)."""
    n = weights.sum(-1)
    s = np.where(weights, values, 0.0).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _joint_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean over joints of the L2 distance: ``[..., T, J, 3] -> [..., T]``."""
    return np.linalg.norm(a - b, axis=-1).mean(-1)


# ----------------------------------------------------------------------------- ADE / K-Err


def ade(pred: Any, gt: Any, keyframe_mask: Any, lengths: Any = None, *, reduce: bool = True,
        return_best: bool = False):
    """Average Displacement Error (paper metric 4), metres.

    ``ADE_b = min_s mean_{t ∉ K_b, t < L_b} mean_j ‖pred[s, b, t, j] − gt[b, t, j]‖``: the
    mean joint L2 over the non-keyframe frames of motion ``b`` of the sample closest to GT
    (best-of-S; ``S = 1`` for ``pred [B, T, J, 3]``), then averaged over motions.

    Args:
        pred: ``[B, T, J, 3]`` or ``[S, B, T, J, 3]`` generated joints.
        gt: ``[B, T, J, 3]`` ground-truth joints.
        keyframe_mask: bool ``[B, T]`` or indices ``[B, K]`` (these frames are excluded).
        lengths: ``[B]`` valid frames per motion (default ``T``).
        reduce: mean over motions (float) or the per-motion ``[B]`` array.
        return_best: also return the best sample index per motion ``int [B]``.
    """
    p = _joints(pred, "pred", samples=True)
    g = _joints(gt, "gt")
    if p.ndim == 4:
        p = p[None]
    if p.shape[1:] != g.shape:
        raise ValueError(f"pred must be [S, *gt.shape] = [S, {', '.join(map(str, g.shape))}] or gt's shape, "
                         f"got {_joints(pred, 'pred', samples=True).shape}")
    b, t = g.shape[:2]
    lens = _lengths(lengths, b, t)
    kf = as_frame_mask(keyframe_mask, b, t, lens)
    w = _valid(lens, t) & ~kf  # [B, T]
    per_sample = _masked_mean(_joint_dist(p, g[None]), w[None])  # [S, B]
    all_nan = np.isnan(per_sample).all(0)
    filled = np.where(np.isnan(per_sample), np.inf, per_sample)
    best_idx = np.argmin(filled, axis=0)
    best = np.where(all_nan, np.nan, filled[best_idx, np.arange(b)])
    out = _reduce(best, reduce)
    return (out, best_idx) if return_best else out


def keyframe_error(pred: Any, keyframe_values_joints: Any, keyframe_mask: Any, lengths: Any = None, *,
                   reduce: bool = True):
    """K-Err (paper metric 5), metres: mean joint L2 between the generated frame and the
    keyframe pose at each keyframe, ``mean_{k ∈ K_b} mean_j ‖pred[b, k, j] − kf[b, k, j]‖``,
    averaged over motions (motions without keyframes left out).  With ``pred [S, B, T, J, 3]``
    the per-motion error is averaged over the ``S`` samples.

    Args:
        pred: ``[B, T, J, 3]`` or ``[S, B, T, J, 3]``.
        keyframe_values_joints: ``[B, T, J, 3]``, frame-aligned with ``pred`` (e.g. the GT
            joints); only keyframe frames are read (other entries may be NaN).
        keyframe_mask: bool ``[B, T]`` or indices ``[B, K]``.
    """
    p = _joints(pred, "pred", samples=True)
    v = _joints(keyframe_values_joints, "keyframe_values_joints")
    if p.ndim == 4:
        p = p[None]
    if p.shape[1:] != v.shape:
        raise ValueError(f"keyframe_values_joints must be [B, T, J, 3] = {p.shape[1:]} (pred's), got {v.shape}")
    b, t = v.shape[:2]
    lens = _lengths(lengths, b, t)
    kf = as_frame_mask(keyframe_mask, b, t, lens)
    if not np.isfinite(v[kf]).all():
        raise ValueError("keyframe_values_joints holds NaN/inf at keyframe frames")
    v = np.where(kf[..., None, None], v, 0.0)
    per = _masked_mean(_joint_dist(p, v[None]), kf[None])  # [S, B]
    return _reduce(per.mean(0), reduce)


# ----------------------------------------------------------------------------- KS


def _acceleration(x: np.ndarray) -> np.ndarray:
    """``acc[..., c] = mean_j ‖x[c+1] − 2 x[c] + x[c−1]‖`` for ``c = 1..T−2`` (else 0)."""
    acc = np.zeros(x.shape[:-2], dtype=np.float64)
    if x.shape[-3] >= 3:
        acc[..., 1:-1] = np.linalg.norm(x[..., 2:, :, :] - 2.0 * x[..., 1:-1, :, :] + x[..., :-2, :, :], axis=-1).mean(-1)
    return acc


def keyframe_smoothness(motion: Any, keyframe_mask: Any, lengths: Any = None, *, fps: float | None = None,
                        reduce: bool = True):
    """Keyframe transition smoothness KS (paper metric 6).

    The paper defines KS only as "the average smoothness between the keyframe and its
    adjacent generated frames".  Here, with the per-frame joint acceleration

        ``a_c = mean_j ‖x_{c+1, j} − 2 x_{c, j} + x_{c−1, j}‖``  (``1 <= c <= L−2``),

    the KS of keyframe ``k`` is the mean of ``a_c`` over ``c ∈ {k−1, k, k+1}`` (the three
    second differences that contain the keyframe pose ``x_k``, i.e. the velocity jumps
    into, at and out of the keyframe), restricted to ``1 <= c <= L−2``; a motion's KS is
    the mean over its keyframes and the result the mean over motions.  Units: metres per
    frame² (``fps=None``) or m/s² (``fps`` given: ``· fps²``).

    Real motions are smooth and score low; a keyframe pasted ``d`` metres off a static
    pose scores ``(d + 2d + d) / 3 = 4d/3``.  As in the paper's tables (→), a generated
    motion should be compared with the KS of real motions at the same keyframes.

    Args:
        motion: ``[B, T, J, 3]`` (or ``[S, B, T, J, 3]``: mean over samples).
        keyframe_mask: bool ``[B, T]`` or indices ``[B, K]``.
    """
    x = _joints(motion, "motion", samples=True)
    if x.ndim == 4:
        x = x[None]
    b, t = x.shape[1:3]
    lens = _lengths(lengths, b, t)
    kf = as_frame_mask(keyframe_mask, b, t, lens)
    if fps is not None and (not np.isfinite(fps) or fps <= 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    acc = _acceleration(x)  # [S, B, T]
    idx = np.arange(t)
    inner = (idx[None, :] >= 1) & (idx[None, :] <= lens[:, None] - 2)  # [B, T] frames with an acceleration
    acc = np.where(inner[None], acc, 0.0)
    cnt = inner.astype(np.float64)
    # window sums over c ∈ {k−1, k, k+1}
    pad_a = np.pad(acc, ((0, 0), (0, 0), (1, 1)))
    pad_c = np.pad(cnt, ((0, 0), (1, 1)))
    win_a = pad_a[..., :-2] + pad_a[..., 1:-1] + pad_a[..., 2:]
    win_c = pad_c[..., :-2] + pad_c[..., 1:-1] + pad_c[..., 2:]
    with np.errstate(invalid="ignore", divide="ignore"):
        per_kf = np.where(win_c[None] > 0, win_a / np.maximum(win_c[None], 1), np.nan)  # [S, B, T]
    use = kf & (win_c > 0)
    per = _masked_mean(np.nan_to_num(per_kf), use[None]).mean(0)  # [B]
    if fps is not None:
        per = per * float(fps) ** 2
    return _reduce(per, reduce)


# ----------------------------------------------------------------------------- foot skating


def foot_skating_ratio(joints: Any, feet: Sequence[int], fps: float = 20.0, *, lengths: Any = None,
                       height_thresh: float = 0.05, vel_thresh: float = 0.5, window: int = 5, up_axis: int = 1,
                       reduce: bool = True):
    """Foot-skating ratio as in GMD (Karunratanakul et al. 2023) and OmniControl.

    For each transition ``t → t+1`` (``0 <= t < L−1``) and foot joint ``f``:

    * contact: the foot is below ``height_thresh`` (5 cm; floor at height 0) in both frames;
    * horizontal speed ``v_t = ‖Δ(x, z)‖ · fps`` (m/s), and ``v̄_t`` its centred moving
      average over ``window`` (5) transitions, zero outside the motion (scipy's
      ``uniform_filter1d(mode="constant")``, as GMD);
    * skating: contact and ``v_t > vel_thresh`` and ``v̄_t > vel_thresh`` (0.5 m/s).

    A transition skates when any foot does; the ratio of a motion is the number of skating
    transitions over ``L − 1``, averaged over motions (GMD divides by the padded length;
    here padding is excluded).  GMD uses the t2m toe joints ``(10, 11)``.

    Args:
        joints: ``[B, T, J, 3]`` metres.
        feet: foot joint indices.
        fps: frame rate (HumanML3D: 20).
    """
    from scipy.ndimage import uniform_filter1d

    x = _joints(joints, "joints")
    b, t, j = x.shape[:3]
    feet = [int(f) for f in np.atleast_1d(np.asarray(feet))]
    if not feet or any(f < -j or f >= j for f in feet):
        raise ValueError(f"feet must be joint indices in [0, J={j}), got {feet}")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if int(window) < 1:
        raise ValueError(f"window must be >= 1, got {window!r}")
    if up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis!r}")
    lens = _lengths(lengths, b, t)
    plane = [a for a in range(3) if a != up_axis]
    out = np.full(b, np.nan)
    for i in range(b):
        n = int(lens[i])
        if n < 2:
            continue
        p = x[i, :n][:, feet]  # [n, F, 3]
        vel = np.linalg.norm(p[1:, :, plane] - p[:-1, :, plane], axis=-1) * fps  # [n-1, F]
        vel_avg = uniform_filter1d(vel, size=int(window), axis=0, mode="constant", origin=0)
        h = p[..., up_axis]
        contact = (h[:-1] < height_thresh) & (h[1:] < height_thresh)
        skating = contact & (vel > vel_thresh) & (vel_avg > vel_thresh)
        out[i] = skating.any(-1).sum() / (n - 1)
    return _reduce(out, reduce)


def motion_descriptor(joints: Any, lengths: Any = None, *, n_frames: int = 64) -> np.ndarray:
    """Fixed-size joint-space descriptor ``[B, n_frames · J · 3]`` for a Diversity in metres.

    Each motion's valid frames are resampled linearly to ``n_frames`` and flattened, divided
    by ``√n_frames``: the L2 distance between two descriptors is the RMS over (normalised)
    time of the distance between the two pose vectors ``[J · 3]``.  Used when no text–motion
    evaluator is available; not comparable with the evaluator-space Diversity of T2M.
    """
    x = _joints(joints, "joints")
    b, t, j = x.shape[:3]
    lens = _lengths(lengths, b, t)
    if int(n_frames) < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames!r}")
    if np.any(lens < 1):
        raise ValueError(f"lengths must be >= 1 for a descriptor, got {lens.tolist()}")
    out = np.empty((b, int(n_frames), j, 3))
    for i in range(b):
        n = int(lens[i])
        src = np.arange(n, dtype=np.float64)
        dst = np.linspace(0.0, n - 1.0, int(n_frames))
        flat = x[i, :n].reshape(n, -1)
        out[i] = np.stack([np.interp(dst, src, flat[:, c]) for c in range(flat.shape[1])], -1).reshape(-1, j, 3)
    return out.reshape(b, -1) / np.sqrt(n_frames)


# ----------------------------------------------------------------------------- embeddings


def _rng(generator: Any) -> np.random.Generator:
    if isinstance(generator, np.random.Generator):
        return generator
    if generator is None or isinstance(generator, (int, np.integer)):
        return np.random.default_rng(generator)
    raise ValueError(f"generator must be a numpy Generator, an int seed or None, got {type(generator).__name__}")


def _emb(x: Any, name: str, ndim: int = 2) -> np.ndarray:
    a = _np(x, name)
    if a.ndim != ndim or min(a.shape) == 0:
        want = "[N, D]" if ndim == 2 else "[N_texts, N_per_text, D]"
        raise ValueError(f"{name} must be {want}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN/inf")
    return a


def _pair_indices(count: Any, name: str, limit: int, what: str, generator: Any) -> tuple[np.ndarray, np.ndarray]:
    """T2M's pair draw: two index sets of ``count`` distinct indices of ``[0, limit)``, drawn
    independently, after checking that ``count`` is an int in ``[1, limit]`` (``what``
    names the limit in the error)."""
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise ValueError(f"{name} must be a positive int, got {count!r}")
    if count > limit:
        raise ValueError(f"{name} ({count}) must not exceed {what}")
    rng = _rng(generator)
    first = rng.choice(limit, int(count), replace=False)
    second = rng.choice(limit, int(count), replace=False)
    return first, second


def diversity(features: Any, n_pairs: int = 300, generator: Any = None) -> float:
    """Diversity as in T2M: mean L2 distance between ``n_pairs`` random pairs.

    Two index sets of size ``n_pairs`` are drawn independently, each without replacement
    (T2M's ``calculate_diversity``, ``diversity_times = 300``); ``n_pairs`` must not exceed
    the number of rows ``N``.

    Args:
        features: ``[N, D]`` evaluator embeddings (or :func:`motion_descriptor`).
        generator: ``numpy.random.Generator``, int seed or ``None``.
    """
    a = _emb(features, "features")
    n = a.shape[0]
    first, second = _pair_indices(n_pairs, "n_pairs", n, f"the number of features N = {n}", generator)
    return float(np.linalg.norm(a[first] - a[second], axis=1).mean())


def multimodality(features: Any, n_times: int = 10, generator: Any = None) -> float:
    """MultiModality as in T2M: for ``features [N_texts, N_per_text, D]`` (several motions
    per text), the mean L2 distance between ``n_times`` random pairs of motions of the same
    text (indices drawn without replacement, shared across texts); ``n_times <= N_per_text``.
    """
    a = _emb(features, "features", ndim=3)
    m = a.shape[1]
    first, second = _pair_indices(n_times, "n_times", m, f"motions per text N_per_text = {m}", generator)
    return float(np.linalg.norm(a[:, first] - a[:, second], axis=2).mean())


def activation_statistics(features: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(mu [D], sigma [D, D])``: mean and covariance (``np.cov``, rows = samples) as T2M."""
    a = _emb(features, "features")
    if a.shape[0] < 2:
        raise ValueError(f"features needs at least 2 rows for a covariance, got {a.shape[0]}")
    return a.mean(0), np.atleast_2d(np.cov(a, rowvar=False))


def fid(mu1: Any, sigma1: Any, mu2: Any, sigma2: Any, *, eps: float = 1e-6) -> float:
    """Fréchet distance between ``N(mu1, sigma1)`` and ``N(mu2, sigma2)``:

    ``‖mu1 − mu2‖² + tr(sigma1 + sigma2 − 2 (sigma1 sigma2)^{1/2})``

    with ``scipy.linalg.sqrtm``.  As T2M / pytorch-fid: if the square root is not finite the
    covariances get ``eps · I``; imaginary parts (numerical) are dropped when the diagonal's
    imaginary part is within 1e-3, else ``ValueError``.  Tiny negative results from rounding
    are clipped to 0.
    """
    from scipy import linalg

    m1, m2 = np.atleast_1d(_np(mu1, "mu1")), np.atleast_1d(_np(mu2, "mu2"))
    s1, s2 = np.atleast_2d(_np(sigma1, "sigma1")), np.atleast_2d(_np(sigma2, "sigma2"))
    d = m1.shape[0]
    if m1.ndim != 1:
        raise ValueError(f"mu1 must be [D], got shape {m1.shape}")
    if m2.shape != (d,):
        raise ValueError(f"mu2 must be [D={d}] (mu1's), got shape {m2.shape}")
    for name, s in (("sigma1", s1), ("sigma2", s2)):
        if s.shape != (d, d):
            raise ValueError(f"{name} must be [D, D] = [{d}, {d}], got shape {s.shape}")
        if not np.isfinite(s).all():
            raise ValueError(f"{name} holds NaN/inf")
    diff = m1 - m2
    covmean = linalg.sqrtm(s1 @ s2)
    if not np.isfinite(covmean).all() or (
            np.iscomplexobj(covmean) and not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3)):
        # singular covariances (fewer samples than dimensions): regularise, as the T2M code does
        off = np.eye(d) * eps
        covmean = linalg.sqrtm((s1 + off) @ (s2 + off))
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3):
            raise ValueError(f"fid: sqrtm has a large imaginary component ({np.max(np.abs(covmean.imag)):.3g})")
        covmean = covmean.real
    value = float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))
    return max(value, 0.0)


def frechet_distance(emb1: Any, emb2: Any) -> float:
    """FID between two sets of embeddings ``[N1, D]``, ``[N2, D]`` (e.g. generated vs real)."""
    a, b = _emb(emb1, "emb1"), _emb(emb2, "emb2")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"emb2 must have D = {a.shape[1]} (emb1's), got shape {b.shape}")
    return fid(*activation_statistics(a), *activation_statistics(b))


def euclidean_distance_matrix(a: Any, b: Any) -> np.ndarray:
    """``[N, M]`` Euclidean distances between the rows of ``a [N, D]`` and ``b [M, D]``."""
    a, b = _emb(a, "a"), _emb(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"b must have D = {a.shape[1]} (a's), got shape {b.shape}")
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)


def _paired(text_emb: Any, motion_emb: Any, batch: int, generator: Any) -> tuple[np.ndarray, np.ndarray]:
    t, m = _emb(text_emb, "text_emb"), _emb(motion_emb, "motion_emb")
    if m.shape != t.shape:
        raise ValueError(f"motion_emb must be [N, D] = {t.shape} (text_emb's), got shape {m.shape}")
    if isinstance(batch, bool) or int(batch) != batch or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    if t.shape[0] < batch:
        raise ValueError(f"batch ({batch}) must not exceed the number of pairs N = {t.shape[0]}")
    if generator is not None:
        perm = _rng(generator).permutation(t.shape[0])
        t, m = t[perm], m[perm]
    return t, m


def r_precision(text_emb: Any, motion_emb: Any, top_k: int = 3, batch: int = 32, *,
                generator: Any = None) -> np.ndarray:
    """R-Precision as in T2M: ``[top_k]`` array, entry ``i`` = R-Precision top-``(i+1)``.

    Pairs are cut into batches of ``batch`` (32; the incomplete last batch is dropped, as
    T2M's ``drop_last`` loader); in each batch, for every text, the ``batch`` motions are
    ranked by Euclidean distance to the text embedding and a hit at ``k`` counts when the
    text's own motion is among the ``k`` nearest (ties: stable order).  Chance level is
    ``k / batch``.  ``generator`` shuffles the pairs first (default: given order).

    Args:
        text_emb, motion_emb: ``[N, D]``, row ``i`` of each is a matching pair.
    """
    t, m = _paired(text_emb, motion_emb, batch, generator)
    if isinstance(top_k, bool) or int(top_k) != top_k or not 1 <= top_k <= batch:
        raise ValueError(f"top_k must be an int in [1, batch={batch}], got {top_k!r}")
    n_batches = t.shape[0] // batch
    hits = np.zeros(int(top_k))
    for i in range(n_batches):
        sl = slice(i * batch, (i + 1) * batch)
        dist = euclidean_distance_matrix(t[sl], m[sl])
        order = np.argsort(dist, axis=1, kind="stable")
        rank = np.argmax(order == np.arange(batch)[:, None], axis=1)  # 0 = nearest
        hits += (rank[:, None] < np.arange(1, int(top_k) + 1)[None, :]).sum(0)
    return hits / (n_batches * batch)


def matching_score(text_emb: Any, motion_emb: Any, batch: int = 32, *, generator: Any = None) -> float:
    """T2M "Matching Score" (MM-Dist): mean Euclidean distance between matching text and
    motion embeddings, over the same full batches as :func:`r_precision`."""
    t, m = _paired(text_emb, motion_emb, batch, generator)
    n = (t.shape[0] // batch) * batch
    return float(np.linalg.norm(t[:n] - m[:n], axis=1).mean())
