"""Small batched rotation helpers (numpy, float64) for the BVH writer and reader.

Conventions: matrices act on column vectors; an Euler order ``"ZYX"`` with angles
``(a, b, c)`` means ``R = Rz(a) @ Ry(b) @ Rx(c)`` (intrinsic, as BVH lists its channels).
"""
from __future__ import annotations

import numpy as np

_AXIS = {"X": 0, "Y": 1, "Z": 2}


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` about ``axis`` (``"X"|"Y"|"Z"``) by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(np.shape(angle) + (3, 3))
    i = _AXIS[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """``angles [..., n]`` radians about the axes of ``order`` (e.g. ``"ZYX"``) -> ``[..., 3, 3]``."""
    angles = np.asarray(angles, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for n, axis in enumerate(order):
        out = out @ axis_rotation(axis, angles[..., n])
    return out


def _check_order(order: str) -> tuple[int, int, int]:
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise ValueError(f"order must be a permutation of 'XYZ' (e.g. 'ZYX'), got {order!r}")
    return _AXIS[order[0]], _AXIS[order[1]], _AXIS[order[2]]


def matrix_to_euler(rot: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` for Tait-Bryan orders: ``[..., 3, 3] -> [..., 3]``.

    The middle angle lies in ``[-pi/2, pi/2]``; at gimbal lock the last angle is 0.
    """
    i, j, k = _check_order(order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for cyclic orders (XYZ, YZX, ZXY)
    r = np.asarray(rot, dtype=np.float64)
    sb = np.clip(s * r[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-s * r[..., j, k], r[..., k, k])
    c = np.arctan2(-s * r[..., i, j], r[..., i, i])
    lock = np.abs(sb) > 1.0 - 1e-10
    if np.any(lock):
        a = np.where(lock, np.arctan2(s * r[..., k, j], r[..., j, j]), a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vectors ``a`` to ``b`` (both ``[..., 3]``) -> ``[..., 3, 3]``.

    For (near-)opposite vectors it turns by pi about an axis perpendicular to ``a``.
    """
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    v = np.cross(a, b)
    c = np.einsum("...i,...i->...", a, b)
    k = np.zeros(a.shape + (3,))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    opposite = c < -1.0 + 1e-8
    denom = np.where(opposite, 1.0, 1.0 + c)
    out = np.eye(3) + k + (k @ k) / denom[..., None, None]
    if np.any(opposite):
        aa = a[opposite]
        helper = np.where(np.abs(aa[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        axis = np.cross(aa, helper)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        out[opposite] = 2.0 * axis[:, :, None] * axis[:, None, :] - np.eye(3)
    return out


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Rotations ``R [T, 3, 3]`` minimising ``sum_c w_c |R src_c - dst[t, c]|^2``.

    ``src [C, 3]`` (fixed), ``dst [T, C, 3]``, ``weights [C]``; proper rotations (det +1).
    """
    h = np.einsum("c,ci,tcj->tij", weights, src, dst)  # sum_c w src dst^T
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones(h.shape[:-1])
    fix[..., 2] = d
    return np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
