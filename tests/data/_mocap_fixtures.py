"""Tiny synthetic mocap for the mocap tests: a Mixamo-named rig written with PyPI ``bvhio``
(another library's BVH writer), its expected joint positions computed with PyGLM, and
helpers that write small files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

# (name, parent, offset in metres, y up) of a Mixamo-style rig covering the t2m joints
MIXAMO_RIG = [
    ("Hips", None, (0.0, 0.95, 0.0)),
    ("LeftUpLeg", "Hips", (0.09, -0.06, 0.0)), ("LeftLeg", "LeftUpLeg", (0.0, -0.42, 0.01)),
    ("LeftFoot", "LeftLeg", (0.0, -0.41, -0.02)), ("LeftToeBase", "LeftFoot", (0.0, -0.06, 0.13)),
    ("RightUpLeg", "Hips", (-0.09, -0.06, 0.0)), ("RightLeg", "RightUpLeg", (0.0, -0.42, 0.01)),
    ("RightFoot", "RightLeg", (0.0, -0.41, -0.02)), ("RightToeBase", "RightFoot", (0.0, -0.06, 0.13)),
    ("Spine", "Hips", (0.0, 0.10, 0.01)), ("Spine1", "Spine", (0.0, 0.12, 0.0)),
    ("Spine2", "Spine1", (0.0, 0.12, 0.0)), ("Neck", "Spine2", (0.0, 0.15, 0.01)),
    ("Head", "Neck", (0.0, 0.10, 0.02)),
    ("LeftShoulder", "Spine2", (0.06, 0.10, 0.0)), ("LeftArm", "LeftShoulder", (0.12, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (0.27, 0.0, 0.0)), ("LeftHand", "LeftForeArm", (0.25, 0.0, 0.0)),
    ("RightShoulder", "Spine2", (-0.06, 0.10, 0.0)), ("RightArm", "RightShoulder", (-0.12, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (-0.27, 0.0, 0.0)), ("RightHand", "RightForeArm", (-0.25, 0.0, 0.0)),
]
# where each t2m joint is on that rig (spine3 = Spine2 on a Mixamo rig)
T2M_FROM_MIXAMO = {
    "pelvis": "Hips", "left_hip": "LeftUpLeg", "right_hip": "RightUpLeg", "spine1": "Spine",
    "left_knee": "LeftLeg", "right_knee": "RightLeg", "spine2": "Spine1", "left_ankle": "LeftFoot",
    "right_ankle": "RightFoot", "spine3": "Spine2", "left_foot": "LeftToeBase", "right_foot": "RightToeBase",
    "neck": "Neck", "left_collar": "LeftShoulder", "right_collar": "RightShoulder", "head": "Head",
    "left_shoulder": "LeftArm", "right_shoulder": "RightArm", "left_elbow": "LeftForeArm",
    "right_elbow": "RightForeArm", "left_wrist": "LeftHand", "right_wrist": "RightHand",
}


def rig_motion(frames: int = 60, seed: int = 0):
    """Root positions ``[T, 3]`` (metres, y up) and local rotations (axis-angle ``[T, J, 3]``)
    of a smooth walking-ish motion with a turning root."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 20.0
    root = np.stack([0.3 * t, 0.95 + 0.02 * np.sin(6 * t), 0.8 * t], -1)
    amp = rng.uniform(0.1, 0.5, (len(MIXAMO_RIG), 3))
    phase = rng.uniform(0, 2 * np.pi, (len(MIXAMO_RIG), 3))
    aa = amp * np.sin(3 * t[:, None, None] + phase)
    aa[:, 0] = np.stack([0.05 * np.sin(2 * t), 0.6 * t, 0.05 * np.cos(3 * t)], -1)  # root turns
    return root, aa


def write_rig_bvh(path: Path, root: np.ndarray, aa: np.ndarray, *, scale: float = 1.0, z_up: bool = False,
                  prefix: str = "mixamorig:", fps: float = 20.0) -> None:
    """Write the rig with ``bvhio``; ``scale`` = file units per metre; ``z_up`` rotates the
    whole motion so that +z is up (root position and rotation only)."""
    bvhio = pytest.importorskip("bvhio", reason="bvhio not installed (pip install 'diffkfc[test]')")
    import glm

    up = glm.angleAxis(np.pi / 2, glm.vec3(1, 0, 0)) if z_up else glm.quat(1, 0, 0, 0)
    joints = {}
    for k, (name, parent, off) in enumerate(MIXAMO_RIG):
        j = bvhio.BvhJoint(prefix + name, glm.vec3(*(np.asarray(off) * scale)) if parent else glm.vec3(0))
        j.Channels = (["Xposition", "Yposition", "Zposition"] if parent is None else []) + \
            ["Zrotation", "Xrotation", "Yrotation"]
        for f in range(len(root)):
            v = aa[f, k]
            n = float(np.linalg.norm(v))
            q = glm.angleAxis(n, glm.vec3(*(v / n))) if n > 1e-12 else glm.quat(1, 0, 0, 0)
            if parent is None:
                pos = up * glm.vec3(*(root[f] * scale))
                j.Keyframes.append(bvhio.Pose(pos, up * q))
            else:
                j.Keyframes.append(bvhio.Pose(j.Offset, q))
        joints[name] = j
        if parent is not None:
            joints[parent].Children.append(j)
    bvhio.writeBvh(str(path), bvhio.BvhContainer(joints["Hips"], len(root), 1.0 / fps), percision=9)


def expected_positions(root: np.ndarray, aa: np.ndarray) -> dict[str, np.ndarray]:
    """World positions (metres, y up) of every rig joint, by PyGLM forward kinematics."""
    glm = pytest.importorskip("glm", reason="PyGLM not installed (pip install 'diffkfc[test]')")

    out = {name: np.zeros((len(root), 3)) for name, _, _ in MIXAMO_RIG}
    for f in range(len(root)):
        rot, pos = {}, {}
        for k, (name, parent, off) in enumerate(MIXAMO_RIG):
            v = aa[f, k]
            n = float(np.linalg.norm(v))
            q = glm.angleAxis(n, glm.vec3(*(v / n))) if n > 1e-12 else glm.quat(1, 0, 0, 0)
            if parent is None:
                pos[name], rot[name] = glm.vec3(*root[f]), q
            else:
                pos[name] = pos[parent] + rot[parent] * glm.vec3(*off)
                rot[name] = rot[parent] * q
            out[name][f] = tuple(pos[name])
    return out
