"""Small rotation helpers (numpy for data preparation, torch where gradients are needed).

Conventions: y is up; a *heading* angle ``theta`` is the rotation about +y that takes +z to
the facing direction, so a facing vector is ``(sin theta, 0, cos theta)``.  Quaternions are
``(w, x, y, z)``.  The 6D rotation ("cont6d") of a matrix is its first two *columns*
concatenated, ``[m00, m10, m20, m01, m11, m21]``, as in HumanML3D.
"""
from __future__ import annotations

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


def minimal_rotation(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of the smallest rotation taking direction ``a`` to ``b``.

    Zero-length inputs give the identity; opposite directions give a half turn about an
    axis perpendicular to ``a`` (the only place the choice is arbitrary).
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
    kx = np.zeros(a.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2] = -v[..., 2], v[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = v[..., 2], -v[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -v[..., 1], v[..., 0]
    opposite = c < -1.0 + 1e-7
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
