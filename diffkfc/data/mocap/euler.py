"""Rotation matrices from Euler-angle channels (numpy, float64), as BVH and Acclaim use them."""
from __future__ import annotations

import numpy as np

__all__ = ["axis_matrix", "euler_matrix"]


def axis_matrix(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation ``[..., 3, 3]`` by ``angle`` (radians) about ``axis`` in ``"XYZ"`` (right-handed)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    i = "XYZ".index(axis.upper())
    j, k = (i + 1) % 3, (i + 2) % 3
    m[..., i, i] = 1.0
    m[..., j, j], m[..., j, k] = c, -s
    m[..., k, j], m[..., k, k] = s, c
    return m


def euler_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """``angles [..., n]`` (radians) applied about the axes of ``order`` (e.g. ``"ZXY"``) as
    successive *intrinsic* rotations: ``R = R_order[0] @ R_order[1] @ ...`` (BVH's rule:
    channels compose left to right)."""
    angles = np.asarray(angles, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for n, axis in enumerate(order):
        out = out @ axis_matrix(axis, angles[..., n])
    return out
