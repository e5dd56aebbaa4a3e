"""Keyframe sampling (the paper's sparse keyframes) and body-part feature masks."""
from __future__ import annotations

import math

import numpy as np
import torch

from .features import joint_feature_index
from .skeleton import Skeleton, get_skeleton

_MODES = ("random", "uniform", "ends")


def keyframe_count(length: int, rate: float = 0.05, min_count: int = 1) -> int:
    """``max(min_count, round(rate * length))`` clipped to ``length`` (round half up)."""
    if length <= 0:
        return 0
    return int(min(length, max(min_count, math.floor(rate * length + 0.5))))


def _checked_lengths(lengths, rate: float, min_count: int) -> torch.Tensor:
    """The checks shared by the samplers; returns ``lengths`` as a tensor."""
    if not 0.0 <= float(rate) <= 1.0:
        raise ValueError(f"rate must be in [0, 1], got {rate}")
    if min_count < 0:
        raise ValueError(f"min_count must be >= 0, got {min_count}")
    lengths = torch.as_tensor(lengths)
    if lengths.ndim != 1 or lengths.is_floating_point():
        raise ValueError(f"lengths must be an integer tensor [B], got {lengths.dtype} {tuple(lengths.shape)}")
    return lengths


def sample_keyframes(
    lengths: torch.Tensor,
    rate: float = 0.05,
    min_count: int = 1,
    mode: str = "random",
    generator: "torch.Generator | None" = None,
    n_frames: "int | None" = None,
) -> torch.Tensor:
    """Keyframe mask ``bool [B, N]``, ``N = n_frames or max(lengths)``.

    Sequence ``b`` gets ``max(min_count, round(rate * lengths[b]))`` keyframes, all inside
    ``[0, lengths[b])``:

    * ``"random"``: distinct frames drawn uniformly (the paper's 5 % setting).
    * ``"uniform"``: evenly spaced, ``round(linspace(0, L-1, k))``; one keyframe is the
      middle frame.
    * ``"ends"``: the first and the last frame (both, even when the count is 1), plus
      random frames if the count asks for more.

    The mask is on the device of ``lengths``; randomness comes from ``generator`` (a CPU
    generator) so results are reproducible.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    lengths_t = _checked_lengths(lengths, rate, min_count)
    lens = lengths_t.detach().cpu().tolist()
    if any(n < 0 for n in lens):
        raise ValueError(f"lengths must be >= 0, got {lens}")
    n = int(n_frames) if n_frames is not None else int(max(lens, default=0))
    if lens and max(lens) > n:
        raise ValueError(f"n_frames={n} is shorter than the longest sequence ({max(lens)})")
    mask = torch.zeros(len(lens), n, dtype=torch.bool)
    for b, length in enumerate(lens):
        k = keyframe_count(length, rate, min_count)
        if k == 0:
            continue
        if mode == "random":
            idx = torch.randperm(length, generator=generator)[:k]
        elif mode == "uniform":
            if k == 1:
                idx = torch.tensor([(length - 1) // 2])
            else:
                idx = torch.from_numpy(np.floor(np.linspace(0, length - 1, k) + 0.5).astype(np.int64))
        else:  # ends
            ends = torch.tensor(sorted({0, length - 1}))
            extra = max(0, k - len(ends))
            if extra and length > 2:
                inner = torch.randperm(length - 2, generator=generator)[:extra] + 1
                idx = torch.cat([ends, inner])
            else:
                idx = ends
        mask[b, idx] = True
    return mask.to(lengths_t.device)


def body_part_mask(skeleton: "Skeleton | str", part: str) -> torch.Tensor:
    """``bool [F]``: the feature dimensions that describe a body part.

    ``"lower"`` = root (its 4 trajectory features) + both legs (every joint below the two
    hip joints of ``skeleton.face_joints``) + foot contacts; ``"upper"`` = everything else
    (spine, neck, head, arms), so the two masks partition the features.  Used for
    body-part editing (keep one part, generate the other).
    """
    sk = get_skeleton(skeleton)
    if part not in ("upper", "lower"):
        raise ValueError(f"part must be 'upper' or 'lower', got {part!r}")
    lower = np.isin(joint_feature_index(sk), np.asarray(sk.lower_body))
    return torch.from_numpy(lower if part == "lower" else ~lower)


def keyframe_counts(lengths: torch.Tensor, rate: float = 0.05, min_count: int = 1) -> torch.Tensor:
    """:func:`keyframe_count` of every length, on ``lengths``' device (int64 ``[B]``, no host sync)."""
    lengths = lengths.long()
    k = torch.floor(lengths.to(torch.float64) * float(rate) + 0.5).long().clamp_min(int(min_count))
    return torch.minimum(k, lengths).clamp_min(0)


def sample_keyframes_device(lengths: torch.Tensor, rate: float = 0.05, min_count: int = 1,
                            generator: "torch.Generator | None" = None,
                            n_frames: "int | None" = None) -> torch.Tensor:
    """``sample_keyframes(mode="random")`` drawn on ``lengths``' device, vectorised, no host sync.

    Row ``b`` gets ``keyframe_count(lengths[b], rate, min_count)`` distinct frames of
    ``[0, lengths[b])``, a uniformly random subset (the same distribution as
    ``randperm(length)[:k]``, not the same draws): one uniform key per frame, padding keys
    set to 2, and the ``k`` smallest keys are the keyframes (their rank comes from one
    ``argsort``). ``generator`` must live on ``lengths``' device. ``N = n_frames`` or
    ``max(lengths)`` (the latter reads one value back: pass ``n_frames`` to avoid it).
    """
    lengths = _checked_lengths(lengths, rate, min_count)
    device = lengths.device
    n = int(n_frames) if n_frames is not None else int(lengths.max()) if lengths.numel() else 0
    b = lengths.shape[0]
    frames = torch.arange(n, device=device)[None]
    real = frames < lengths[:, None]
    keys = torch.rand(b, n, generator=generator, device=device)
    keys = torch.where(real, keys, torch.full_like(keys, 2.0))
    order = keys.argsort(dim=-1)
    rank = torch.empty_like(order)
    rank.scatter_(1, order, frames.expand(b, n).contiguous())
    return (rank < keyframe_counts(lengths, rate, min_count)[:, None]) & real
