"""Argument checks shared by the io modules (clear ``ValueError``/``TypeError`` naming the argument)."""
from __future__ import annotations

import numpy as np

__all__ = ["check_joints", "check_keyframe_idx", "check_fps"]


def check_joints(joints, skeleton=None, *, name: str = "joints") -> np.ndarray:
    """Return ``joints`` as a float64 array ``[T, J, 3]`` with T >= 1, finite values and,
    when ``skeleton`` is given, ``J == skeleton.num_joints``."""
    try:
        arr = np.asarray(joints, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a numeric array [T, J, 3], got {type(joints).__name__}") from e
    if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[0] < 1:
        raise ValueError(f"{name} must have shape [T, J, 3] with T >= 1, got {tuple(arr.shape)}")
    if skeleton is not None and arr.shape[1] != len(skeleton.joints):
        raise ValueError(
            f"{name} has {arr.shape[1]} joints but skeleton {skeleton.name!r} has {len(skeleton.joints)}"
        )
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} contains NaN/inf values (first at frame {bad[0]}, joint {bad[1]})")
    return arr


def check_keyframe_idx(keyframe_idx, length: int, *, name: str = "keyframe_idx") -> np.ndarray:
    """Return ``keyframe_idx`` as a 1-D int64 array with every index in ``[0, length)``."""
    arr = np.asarray(keyframe_idx if keyframe_idx is not None else [], dtype=np.float64).reshape(-1)
    if arr.size and (np.any(arr != np.round(arr)) or not np.isfinite(arr).all()):
        raise ValueError(f"{name} must hold integer frame indices, got {arr.tolist()}")
    idx = arr.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= length):
        raise ValueError(f"{name} must lie in [0, {length}), got min {idx.min()} max {idx.max()}")
    return idx


def check_fps(fps, *, name: str = "fps") -> float:
    """Return ``fps`` as a positive finite float."""
    try:
        value = float(fps)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a number, got {type(fps).__name__}") from e
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {fps!r}")
    return value
