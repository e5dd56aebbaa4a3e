"""From mapped joint positions in file units/axes to training clips: up axis, units,
frame rate, windows. Each step either follows the caller's setting or detects it, and
says which (the values go into ``convert_report.json``)."""
from __future__ import annotations

import math

import numpy as np

from ..skeleton import Skeleton
from .errors import MocapError

__all__ = ["detect_up", "to_y_up", "leg_length", "detect_unit_scale", "resample", "windows", "UNIT_CANDIDATES"]

# metres per file unit, tried in this order: m, cm, mm, inch
UNIT_CANDIDATES = (1.0, 0.01, 0.001, 0.0254)
LEG_RANGE_M = (0.25, 1.4)  # hip -> knee -> ankle of a person, metres


def _idx(sk: Skeleton, name: str) -> int:
    return sk.joints.index(name)


def detect_up(p: np.ndarray, sk: Skeleton, file: str) -> str:
    """``"y"`` or ``"z"``: the axis along which the head is mostly above the ankles."""
    head = p[:, _idx(sk, "head")]
    feet = 0.5 * (p[:, _idx(sk, "left_ankle")] + p[:, _idx(sk, "right_ankle")])
    d = np.median(head - feet, axis=0)
    axis = int(np.argmax(np.abs(d)))
    if axis == 0 or d[axis] <= 0 or abs(d[axis]) < 2 * np.abs(np.delete(d, axis)).max():
        raise MocapError(file, f"cannot tell the up axis (median head - ankles = {np.round(d, 3).tolist()}); "
                               "pass --up y or --up z")
    return "yz"[axis - 1]


def to_y_up(p: np.ndarray, up: str) -> np.ndarray:
    """Z-up right-handed -> Y-up right-handed: ``(x, y, z) -> (x, z, -y)``."""
    if up == "y":
        return p
    if up == "z":
        return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)
    raise ValueError(f"--up must be 'y', 'z' or 'auto', got {up!r}")


def leg_length(p: np.ndarray, sk: Skeleton) -> float:
    """Median over frames of hip -> knee -> ankle, mean of both legs (file units)."""
    total = 0.0
    for side in ("left", "right"):
        h, k, a = (p[:, _idx(sk, f"{side}_{j}")] for j in ("hip", "knee", "ankle"))
        total += np.median(np.linalg.norm(k - h, axis=-1) + np.linalg.norm(a - k, axis=-1))
    return total / 2


def detect_unit_scale(p: np.ndarray, sk: Skeleton, file: str) -> float:
    """Metres per file unit: the first of :data:`UNIT_CANDIDATES` giving a human leg length."""
    leg = leg_length(p, sk)
    for s in UNIT_CANDIDATES:
        if LEG_RANGE_M[0] <= leg * s <= LEG_RANGE_M[1]:
            return s
    raise MocapError(file, f"cannot tell the unit: leg length {leg:.4g} file units is no human leg in m, cm, mm "
                           "or inches; pass --unit-scale (metres per file unit)")


def resample(p: np.ndarray, src_fps: float, fps: float) -> np.ndarray:
    """Linear interpolation of positions ``[T, J, 3]`` to ``fps`` (same start, no extrapolation)."""
    if src_fps == fps or len(p) < 2:
        return p
    duration = (len(p) - 1) / src_fps
    n = int(math.floor(duration * fps + 1e-9)) + 1
    t = np.arange(n) * (src_fps / fps)
    i = np.minimum(np.floor(t).astype(np.int64), len(p) - 2)
    a = (t - i)[:, None, None]
    return p[i] * (1 - a) + p[i + 1] * a


def windows(n_positions: int, max_length: int, stride: int) -> list[tuple[int, int]]:
    """``[(start, stop)]`` position-frame ranges of at most ``max_length + 1`` frames
    (``max_length`` feature frames), ``stride`` apart, the last one ending at the clip's end."""
    size = max_length + 1
    if n_positions <= size:
        return [(0, n_positions)]
    starts = list(range(0, n_positions - size + 1, stride))
    if starts[-1] != n_positions - size:
        starts.append(n_positions - size)
    return [(s, s + size) for s in starts]
