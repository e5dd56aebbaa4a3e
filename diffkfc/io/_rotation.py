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


def continuous_euler(angles: np.ndarray) -> np.ndarray:
    """Make Tait-Bryan angles ``[T, ..., 3]`` continuous in time (axis 0).

    Each frame takes, of its two equivalent solutions ``(a, b, c)`` and
    ``(a + pi, pi - b, c + pi)``, each shifted by multiples of 2 pi, the one closest to the
    previous frame. This removes the 360-degree wraps and the flips near gimbal lock.
    """
    angles = np.asarray(angles, np.float64)
    out = angles.copy()
    alt = angles + np.pi
    alt[..., 1] = np.pi - angles[..., 1]
    for t in range(1, angles.shape[0]):
        prev = out[t - 1]
        cands = np.stack([angles[t], alt[t]])
        cands = prev + (cands - prev + np.pi) % (2 * np.pi) - np.pi
        dist = np.abs(cands - prev).sum(-1)
        out[t] = np.where((dist[0] <= dist[1])[..., None], cands[0], cands[1])
    return out


def axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation ``[..., 3, 3]`` about unit ``axis [..., 3]`` by ``angle [...]`` radians (Rodrigues)."""
    axis = np.asarray(axis, np.float64)
    k = np.zeros(axis.shape + (3,))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def swing_rotations(rest: np.ndarray, target: np.ndarray, *, safe_deg: float = 120.0,
                    limit_deg: float = 170.0, max_step_deg: float = 10.0) -> np.ndarray:
    """Rotations ``[T, 3, 3]`` taking unit ``rest [3]`` to unit ``target [T, 3]``, continuous in time.

    Where the angle between ``rest`` and ``target`` stays below ``safe_deg`` this is the
    smallest rotation (no twist about the bone). Near the antipode the smallest rotation's
    axis, hence its twist, turns fast or is undefined, so from the first such frame on, the
    previous frame's rotation is carried forward by the smallest change that reaches the
    target (parallel transport) and its twist is pulled towards the no-twist solution by at
    most ``max_step_deg`` per frame, with a weight falling from 1 at ``safe_deg`` to 0 at
    ``limit_deg``; once it has caught up below ``safe_deg`` it is the smallest rotation again.
    """
    rot = min_rotation(rest, target)
    theta = np.degrees(np.arccos(np.clip(target @ rest, -1.0, 1.0)))
    max_step = np.radians(max_step_deg)
    carrying = False
    for t in range(1, len(target)):
        if not carrying and theta[t] <= safe_deg:
            continue
        prev = rot[t - 1]
        carried = min_rotation(prev @ rest, target[t]) @ prev
        q = rot[t] @ carried.T  # a rotation about target[t]
        sin = 0.5 * target[t] @ np.array([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]])
        delta = np.arctan2(sin, 0.5 * (np.trace(q) - 1.0))
        weight = np.clip((limit_deg - theta[t]) / (limit_deg - safe_deg), 0.0, 1.0)
        step = np.clip(weight * delta, -max_step, max_step)
        rot[t] = axis_angle(target[t], step) @ carried
        carrying = not (theta[t] <= safe_deg and abs(step - delta) < 1e-9)
    return rot
