"""Helpers for the io tests: small skeletons and plausible random motions by FK."""
from __future__ import annotations

import numpy as np

from diffkfc.data.skeleton import Skeleton
from diffkfc.data.rotations import euler_to_matrix

_T2M_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
_T2M_NAMES = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
              "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
              "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
              "left_wrist", "right_wrist")
_T2M_OFFSETS = ((0, 0, 0), (0.1, -0.05, 0), (-0.1, -0.05, 0), (0, 0.1, 0), (0, -0.38, 0), (0, -0.38, 0),
                (0, 0.13, 0), (0, -0.4, 0), (0, -0.4, 0), (0, 0.05, 0), (0, -0.05, 0.12), (0, -0.05, 0.12),
                (0, 0.21, 0), (0.08, 0.12, 0), (-0.08, 0.12, 0), (0, 0.09, 0.05), (0.12, 0, 0), (-0.12, 0, 0),
                (0.26, 0, 0), (-0.26, 0, 0), (0.25, 0, 0), (-0.25, 0, 0))

T2M_LIKE = Skeleton(name="t2m_like", joints=_T2M_NAMES, parents=_T2M_PARENTS, offsets=_T2M_OFFSETS,
                    feet=(7, 10, 8, 11), face_joints=(2, 1, 17, 16), fps=20.0)

CHAIN = Skeleton(name="chain", joints=("root", "a", "b", "tip"), parents=(-1, 0, 1, 2),
                 offsets=((0, 0, 0), (0, 0.3, 0), (0.2, 0.1, 0), (0, 0.25, 0.1)),
                 feet=(3,), face_joints=(0, 0, 1, 1), fps=30.0)

# root with a single child, a joint with two collinear children, and one with zero rest offset
ODD = Skeleton(name="odd", joints=("base", "trunk", "fork", "left tip", "right tip", "zero", "stub"),
               parents=(-1, 0, 1, 2, 2, 2, 5),
               offsets=((0, 0, 0), (0, 0.5, 0), (0, 0.3, 0), (0, 0.2, 0), (0, 0.4, 0), (0, 0, 0), (0.1, 0, 0)),
               feet=(3,), face_joints=(0, 0, 1, 1), fps=25.0)

SKELETONS = [CHAIN, T2M_LIKE, ODD]


def fk_motion(skeleton: Skeleton, frames: int = 60, seed: int = 0, amplitude_deg: float = 50.0) -> np.ndarray:
    """Joint positions [T, J, 3] by FK of smooth random local rotations on ``skeleton``."""
    rng = np.random.default_rng(seed)
    j = len(skeleton.joints)
    t = np.arange(frames)[:, None, None] / 20.0
    freq = rng.uniform(0.2, 1.5, (1, j, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, j, 3))
    amp = np.radians(amplitude_deg) * rng.uniform(0.2, 1.0, (1, j, 3))
    angles = amp * np.sin(2 * np.pi * freq * t + phase)
    angles[:, 0, 0] += np.linspace(0, 2 * np.pi, frames)  # the root turns around
    local = euler_to_matrix(angles, "YXZ")
    root = np.stack([np.linspace(0, 2, frames), 0.9 + 0.05 * np.sin(t[:, 0, 0] * 6),
                     np.sin(t[:, 0, 0])], axis=-1)
    offsets = np.asarray(skeleton.offsets, np.float64)
    pos = np.zeros((frames, j, 3))
    glob = np.zeros((frames, j, 3, 3))
    for k, p in enumerate(skeleton.parents):
        if p < 0:
            pos[:, k], glob[:, k] = root, local[:, k]
        else:
            pos[:, k] = pos[:, p] + np.einsum("tij,j->ti", glob[:, p], offsets[k])
            glob[:, k] = glob[:, p] @ local[:, k]
    return pos


def registry_skeleton(name: str):
    """``diffkfc.data.SKELETONS[name]``."""
    from diffkfc.data import SKELETONS

    return SKELETONS[name]
