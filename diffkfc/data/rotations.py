"""Small rotation helpers (numpy float64 for data preparation and the BVH reader/writer,
torch where gradients are needed).

Conventions: matrices act on column vectors (``v' = R @ v``); y is up; a *heading* angle
``theta`` is the rotation about +y that takes +z to the facing direction, so a facing
vector is ``(sin theta, 0, cos theta)``.  Quaternions are ``(w, x, y, z)``.  The 6D rotation
("cont6d") of a matrix is its first two *columns* concatenated,
``[m00, m10, m20, m01, m11, m21]``, as in HumanML3D.  An Euler order ``"ZYX"`` with angles
``(a, b, c)`` means ``R = Rz(a) @ Ry(b) @ Rx(c)`` (intrinsic, as BVH lists its channels).
"""
from __future__ import annotations

import math

import numpy as np
import torch


def gaussian_filter1d(x: np.ndarray, sigma: float, axis: int = 0, truncate: float = 4.0) -> np.ndarray:
    """Gaussian smoothing along ``axis`` with edge replication.

    Same kernel and boundary rule as ``scipy.ndimage.gaussian_filter1d(x, sigma, axis,
    mode="nearest")`` (radius ``int(truncate * sigma + 0.5)``), which HumanML3D uses to
    smooth the facing direction; written here so scipy is not a dependency.
    """
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    radius = int(truncate * float(sigma) + 0.5)
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (k / sigma) ** 2)
    w /= w.sum()
    pad = np.concatenate([np.repeat(x[:1], radius, 0), x, np.repeat(x[-1:], radius, 0)], 0)
    out = np.zeros_like(x)
    n = x.shape[0]
    for i, wi in enumerate(w):
        out += wi * pad[i:i + n]
    return np.moveaxis(out, 0, axis)


def rotate_y(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by ``angle [...]`` (radians) about +y (broadcasting)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([x * c + z * s, np.broadcast_to(y, np.broadcast(x, c).shape), z * c - x * s], -1)


def rotate_y_torch(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Torch version of :func:`rotate_y` given ``cos``/``sin`` of the angle (broadcasting)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([x * cos + z * sin, y.expand_as(x * cos), z * cos - x * sin], -1)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[..., 3, 3]`` of ``v [..., 3]``: ``_skew(v) @ u == cross(v, u)``."""
    k = np.zeros(v.shape + (3,))
    k[..., 0, 1], k[..., 0, 2] = -v[..., 2], v[..., 1]
    k[..., 1, 0], k[..., 1, 2] = v[..., 2], -v[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -v[..., 1], v[..., 0]
    return k


def minimal_rotation(a: np.ndarray, b: np.ndarray, eps: float = 1e-9,
                     opposite_tol: float = 1e-7) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of the smallest rotation taking direction ``a`` to ``b``.

    Zero-length inputs give the identity; opposite directions (``cos < -1 + opposite_tol``)
    give a half turn about an axis perpendicular to ``a`` (the only place the choice is
    arbitrary).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a, b = np.broadcast_arrays(a, b)
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    ok = (na[..., 0] > eps) & (nb[..., 0] > eps)
    a = np.where(na > eps, a / np.maximum(na, eps), 0.0)
    b = np.where(nb > eps, b / np.maximum(nb, eps), 0.0)
    v = np.cross(a, b)
    c = (a * b).sum(-1)
    eye = np.broadcast_to(np.eye(3), a.shape[:-1] + (3, 3))
    kx = _skew(v)
    opposite = c < -1.0 + opposite_tol
    denom = np.where(opposite, 1.0, 1.0 + c)[..., None, None]
    r = eye + kx + kx @ kx / denom
    if np.any(opposite & ok):
        # half turn about an axis perpendicular to a: R = 2 n n^T - I
        aa = a[opposite & ok]
        helper = np.where(np.abs(aa[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        n = np.cross(aa, helper)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        r[opposite & ok] = 2 * n[:, :, None] * n[:, None, :] - np.eye(3)
    r = np.where(ok[..., None, None], r, eye)
    return r


def matrix_to_cont6d(m: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` -> ``[..., 6]``: first two columns, HumanML3D's ``cont6d`` layout."""
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def cont6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """``[..., 6]`` -> ``[..., 3, 3]`` by Gram-Schmidt (columns x, y, z), differentiable."""
    x = torch.nn.functional.normalize(d6[..., 0:3], dim=-1)
    z = torch.nn.functional.normalize(torch.cross(x, d6[..., 3:6], dim=-1), dim=-1)
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z) [..., 4]`` -> rotation matrices ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions ``[..., 4]`` (shortest arc)."""
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    d = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    t = np.asarray(t, dtype=np.float64)[..., None]
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-6
    w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1.0, s))
    w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, s))
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


# Euler angles and bone rotations (the BVH writer and the mocap readers)

_AXIS = {"X": 0, "Y": 1, "Z": 2}


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` about ``axis`` (``"X"|"Y"|"Z"``, either case) by
    ``angle`` radians (right-handed)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i = _AXIS[axis.upper()]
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
    k = _skew(np.asarray(axis, np.float64))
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
    rot = minimal_rotation(rest, target, opposite_tol=1e-8)
    theta = np.degrees(np.arccos(np.clip(target @ rest, -1.0, 1.0)))
    max_step = math.radians(max_step_deg)
    # The carried frames depend on each other, so they run one by one, on Python floats:
    # numpy's per-call overhead on 3-vectors made this loop ~70 % of writing a BVH.
    r0 = [float(x) for x in np.asarray(rest, np.float64)]
    targets, thetas, rows = target.tolist(), theta.tolist(), rot.tolist()
    carrying = False
    for t in range(1, len(targets)):
        if not carrying and thetas[t] <= safe_deg:
            continue
        prev, tgt = rows[t - 1], targets[t]
        carried = _matmul3(_minimal_rotation3(_matvec3(prev, r0), tgt, 1e-8), prev)
        q = _matmul3(rows[t], _transpose3(carried))  # a rotation about target[t]
        sin = 0.5 * (tgt[0] * (q[2][1] - q[1][2]) + tgt[1] * (q[0][2] - q[2][0]) + tgt[2] * (q[1][0] - q[0][1]))
        delta = math.atan2(sin, 0.5 * (q[0][0] + q[1][1] + q[2][2] - 1.0))
        weight = min(max((limit_deg - thetas[t]) / (limit_deg - safe_deg), 0.0), 1.0)
        step = min(max(weight * delta, -max_step), max_step)
        rows[t] = _matmul3(_axis_angle3(tgt, step), carried)
        carrying = not (thetas[t] <= safe_deg and abs(step - delta) < 1e-9)
    return np.asarray(rows, dtype=np.float64).reshape(rot.shape)


# 3-vector / 3x3 helpers on Python floats (lists), for the sequential loop above; the same
# formulas as minimal_rotation and axis_angle.
def _matmul3(a, b):
    return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)] for i in range(3)]


def _matvec3(a, v):
    return [a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] for i in range(3)]


def _transpose3(a):
    return [[a[0][i], a[1][i], a[2][i]] for i in range(3)]


def _skew3(v):
    return [[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]]


def _minimal_rotation3(a, b, opposite_tol: float, eps: float = 1e-9):
    """:func:`minimal_rotation` of one pair of 3-vectors."""
    na, nb = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]), math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    if not (na > eps and nb > eps):
        return eye
    a, b = [x / na for x in a], [x / nb for x in b]
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if c < -1.0 + opposite_tol:  # half turn about an axis perpendicular to a: R = 2 n n^T - I
        helper = [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]
        n = [a[1] * helper[2] - a[2] * helper[1], a[2] * helper[0] - a[0] * helper[2],
             a[0] * helper[1] - a[1] * helper[0]]
        nn = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        n = [x / nn for x in n]
        return [[2 * n[i] * n[j] - eye[i][j] for j in range(3)] for i in range(3)]
    k = _skew3([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])
    kk = _matmul3(k, k)
    return [[eye[i][j] + k[i][j] + kk[i][j] / (1.0 + c) for j in range(3)] for i in range(3)]


def _axis_angle3(axis, angle: float):
    """:func:`axis_angle` of one unit axis."""
    k = _skew3(axis)
    kk = _matmul3(k, k)
    s, c = math.sin(angle), math.cos(angle)
    return [[(1.0 if i == j else 0.0) + s * k[i][j] + (1 - c) * kk[i][j] for j in range(3)] for i in range(3)]
