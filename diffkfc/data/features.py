"""HumanML3D-style motion features for any skeleton, and their inverse.

Layout of one frame (``J`` joints, ``K = len(skeleton.feet)``), ``F = 4 + 9 (J-1) + 3 J + K``::

    [0]                      root angular velocity about y (half the per-frame heading change,
                             exactly as HumanML3D: ``arcsin`` of the y part of the relative
                             root quaternion)
    [1:3]                    root linear velocity on xz, in the facing frame of frame t+1
    [3]                      root height
    [4 : 4+3(J-1)]           "ric": joints 1..J-1 relative to the root's xz, in the facing
                             frame (heights stay absolute)
    [.. : ..+6(J-1)]         6D local rotation of the bone ending at each joint 1..J-1
    [.. : ..+3J]             joint velocities (t -> t+1) in the facing frame of frame t
    [-K:]                    foot contacts: squared displacement per frame < threshold

``T`` positions give ``T - 1`` feature frames (the last frame has no velocity), like the
official pipeline.  The facing direction is HumanML3D's: see :func:`facing_angles` (it reproduces the quirks of the
official code: swapped hip indices in its IK, an unsmoothed first frame).

Choices where the official code is ill-defined (documented, deliberate):

* Root angular velocity is computed from the wrapped heading difference, which equals the
  official ``arcsin`` whenever that is right; the official value has the wrong sign when the
  heading crosses +-180 degrees between two frames (its quaternions are not sign-fixed).
* Rotations come from our own IK: each bone's local rotation is the smallest rotation taking
  its rest direction (``skeleton.offsets``) to its current direction, expressed in the
  parent bone's frame (the root's frame is the facing frame).  The official IK instead
  re-starts every kinematic chain from the root rotation (so arm rotations ignore the spine)
  and is undefined at zero-length offsets.  Features never depend on bone twist, which no
  joint-position IK can observe.
* Features are invariant to yaw and xz translation of the input; ``canonicalize`` only fixes
  the floor (lowest joint over the whole clip at y = 0, as the official pipeline), and puts
  the clip in the official canonical frame (first root at the xz origin, frame 0 facing
  +z), which is also the frame :func:`features_to_positions` returns: round trips are exact.
"""
from __future__ import annotations

import numpy as np
import torch

from .rotations import (
    cont6d_to_matrix,
    gaussian_filter1d,
    matrix_to_cont6d,
    minimal_rotation,
    rotate_y,
    rotate_y_torch,
    wrap_angle,
)
from .skeleton import Skeleton, get_skeleton

FACING_SIGMA = 20.0  # frames, as HumanML3D (smooth_forward=True)
CONTACT_THRESHOLD = 0.002  # squared metres per frame, HumanML3D t2m (KIT uses 0.05)


def feature_size(skeleton: "Skeleton | str") -> int:
    """``4 + 9 (J - 1) + 3 J + len(feet)``: 263 for t2m, 251 for kit."""
    return get_skeleton(skeleton).feature_size


def feature_slices(skeleton: "Skeleton | str") -> dict[str, slice]:
    """Named slices of the feature vector: ``root_rot_vel, root_lin_vel, root_y, root, ric,
    rot, vel, contacts``."""
    sk = get_skeleton(skeleton)
    j = sk.num_joints
    a = 4 + 3 * (j - 1)
    b = a + 6 * (j - 1)
    c = b + 3 * j
    return {
        "root_rot_vel": slice(0, 1), "root_lin_vel": slice(1, 3), "root_y": slice(3, 4),
        "root": slice(0, 4), "ric": slice(4, a), "rot": slice(a, b), "vel": slice(b, c),
        "contacts": slice(c, c + len(sk.feet)),
    }


def joint_feature_index(skeleton: "Skeleton | str") -> np.ndarray:
    """``int64 [F]``: the joint each feature dimension describes (root features -> 0,
    contacts -> the foot joint)."""
    sk = get_skeleton(skeleton)
    j = sk.num_joints
    s = feature_slices(sk)
    out = np.zeros(sk.feature_size, dtype=np.int64)
    out[s["ric"]] = np.repeat(np.arange(1, j), 3)
    out[s["rot"]] = np.repeat(np.arange(1, j), 6)
    out[s["vel"]] = np.repeat(np.arange(j), 3)
    out[s["contacts"]] = np.asarray(sk.feet)
    return out


def _check_positions(positions, sk: Skeleton, name: str = "positions") -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (sk.num_joints, 3):
        raise ValueError(f"{name} must have shape [T, {sk.num_joints}, 3] for skeleton "
                         f"{sk.name!r}, got {tuple(p.shape)}")
    if p.shape[0] < 2:
        raise ValueError(f"{name} needs at least 2 frames, got {p.shape[0]}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} contains NaN or inf")
    return p


def _heading(p: np.ndarray, across: np.ndarray) -> np.ndarray:
    across = across / np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-12)
    return np.stack([across[:, 2], np.zeros(len(p)), -across[:, 0]], -1)  # y x across


def facing_angles(positions: np.ndarray, skeleton: "Skeleton | str", *, smooth: bool = True) -> np.ndarray:
    """Heading angle per frame ``[T]`` (radians; 0 = facing +z).

    ``smooth=False``: the body's facing, ``y x ((r_hip - l_hip) + (r_shoulder - l_shoulder))``
    (HumanML3D's "all initially face Z+" step).

    ``smooth=True``: the root heading of the features, reproducing what produced the
    official HumanML3D data (checked against its sample 012314): frames t >= 1 use the
    official IK's facing, whose hip indices are swapped, i.e. ``y x ((l_hip - r_hip) +
    (r_shoulder - l_shoulder))``, Gaussian-smoothed over time (sigma 20 frames, edge
    replication); frame 0 keeps the body's own facing (the official root rotation of the
    first frame is the identity of the canonical frame).
    """
    sk = get_skeleton(skeleton)
    p = np.asarray(positions, dtype=np.float64)
    r_hip, l_hip, r_sh, l_sh = sk.face_joints
    body = _heading(p, (p[:, r_hip] - p[:, l_hip]) + (p[:, r_sh] - p[:, l_sh]))
    raw = np.arctan2(body[:, 0], body[:, 2])
    if not smooth:
        return raw
    ik = _heading(p, (p[:, l_hip] - p[:, r_hip]) + (p[:, r_sh] - p[:, l_sh]))
    ik = gaussian_filter1d(ik, FACING_SIGMA, axis=0)
    out = np.arctan2(ik[:, 0], ik[:, 2])
    out[0] = raw[0]
    return out


def canonicalize_positions(positions: np.ndarray, skeleton: "Skeleton | str") -> np.ndarray:
    """Floor at y = 0, first root at the xz origin, frame 0 facing +z (HumanML3D's steps).

    This is the frame in which :func:`features_to_positions` returns a motion, so
    ``features_to_positions(positions_to_features(p))`` equals
    ``canonicalize_positions(p)[:-1]``.
    """
    sk = get_skeleton(skeleton)
    p = _check_positions(positions, sk).copy()
    p[..., 1] -= p[..., 1].min()
    p[..., 0] -= p[0, 0, 0]
    p[..., 2] -= p[0, 0, 2]
    theta0 = facing_angles(p, sk, smooth=False)[0]
    return rotate_y(p, -theta0)


def mirror_positions(positions: np.ndarray, skeleton: "Skeleton | str") -> np.ndarray:
    """Left/right mirror image: negate x and swap left and right joints."""
    sk = get_skeleton(skeleton)
    p = np.asarray(positions)[..., list(sk.mirror_joints), :].copy()
    p[..., 0] *= -1
    return p


def local_rotations(ric: np.ndarray, skeleton: "Skeleton | str") -> np.ndarray:
    """Our IK: ``[T, J, 3]`` positions in the facing frame -> local bone rotations
    ``[T, J, 3, 3]`` (index 0 = identity, the facing frame itself)."""
    sk = get_skeleton(skeleton)
    t, j = ric.shape[:2]
    offsets = np.asarray(sk.offsets, dtype=np.float64)
    glob = np.empty((t, j, 3, 3))
    loc = np.empty((t, j, 3, 3))
    glob[:, 0] = loc[:, 0] = np.eye(3)
    for c in range(1, j):
        p = sk.parents[c]
        d = ric[:, c] - ric[:, p]
        u = np.einsum("tji,tj->ti", glob[:, p], d)  # into the parent's frame
        loc[:, c] = minimal_rotation(offsets[c], u)
        glob[:, c] = glob[:, p] @ loc[:, c]
    return loc


def positions_to_features(
    positions: np.ndarray,
    skeleton: "Skeleton | str",
    *,
    canonicalize: bool = True,
    contact_threshold: float = CONTACT_THRESHOLD,
) -> np.ndarray:
    """Joint positions ``[T, J, 3]`` (metres, y up) -> features ``[T-1, F]`` float32.

    ``canonicalize=False`` keeps the heights as given (the features are invariant to yaw
    and xz translation either way).  ``contact_threshold`` is compared with the squared
    per-frame displacement of each foot joint (0.002 for t2m, as the official pipeline).
    """
    sk = get_skeleton(skeleton)
    p = _check_positions(positions, sk)
    if canonicalize:
        p = canonicalize_positions(p, sk)
    theta = facing_angles(p, sk)
    root = p[:, 0]
    r_vel = -0.5 * wrap_angle(theta[1:] - theta[:-1])
    lin = rotate_y(root[1:] - root[:-1], -theta[1:])[:, [0, 2]]
    local = p.copy()
    local[..., 0] -= root[:, None, 0]
    local[..., 2] -= root[:, None, 2]
    ric = rotate_y(local, -theta[:, None])
    rot6 = matrix_to_cont6d(local_rotations(ric, sk)[:, 1:])
    vel = rotate_y(p[1:] - p[:-1], -theta[:-1, None])
    feet = list(sk.feet)
    disp = ((p[1:, feet] - p[:-1, feet]) ** 2).sum(-1)
    contacts = (disp < contact_threshold).astype(np.float64)
    n = len(p) - 1
    out = np.concatenate([
        r_vel[:, None], lin, root[:-1, 1:2], ric[:-1, 1:].reshape(n, -1),
        rot6[:-1].reshape(n, -1), vel.reshape(n, -1), contacts,
    ], axis=-1)
    return out.astype(np.float32)


def _root_trajectory(features: torch.Tensor):
    """cos/sin of the recovered heading and the root positions ``[..., T, 3]``."""
    rv = features[..., 0]
    ang = torch.cat([torch.zeros_like(rv[..., :1]), torch.cumsum(rv[..., :-1], dim=-1)], dim=-1)
    # HumanML3D's root quaternion is (cos a, 0, sin a, 0); its inverse rotates by -2a.
    cos, sin = torch.cos(2 * ang), -torch.sin(2 * ang)
    v = features[..., :-1, 1:3]
    zero = torch.zeros_like(v[..., :1, :])
    v = torch.cat([zero, v], dim=-2)  # [..., T, 2]: velocity into frame t
    # rotate_y_torch of (v_x, 0, v_z), integrated per component over [..., T] tensors: a
    # cumsum over a stacked [..., T, 3] step (cos / sin broadcast over its last dim) crashes
    # torch 2.11's Inductor for T >= 129 (pytorch/pytorch#180221, "list indices must be
    # integers or slices, not NoneType": the error compiling the training loss raised on an H200)
    root_x = torch.cumsum(v[..., 0] * cos + v[..., 1] * sin, dim=-1)
    root_z = torch.cumsum(v[..., 1] * cos - v[..., 0] * sin, dim=-1)
    root = torch.stack([root_x, features[..., 3], root_z], dim=-1)
    return cos, sin, root


def _check_features(features, sk: Skeleton) -> torch.Tensor:
    if not isinstance(features, torch.Tensor):
        features = torch.as_tensor(np.asarray(features))
    if not features.is_floating_point():
        raise TypeError(f"features must be a floating-point tensor, got {features.dtype}")
    if features.ndim < 2 or features.shape[-1] != sk.feature_size:
        raise ValueError(f"features must have shape [..., T, {sk.feature_size}] for skeleton "
                         f"{sk.name!r}, got {tuple(features.shape)}")
    return features


def _decode_root(features, skeleton):
    """What the decoders share: ``(sk, x, dtype, (cos, sin, root))``: the skeleton, the
    checked features (half precision computed in float32), the dtype to cast back to and
    :func:`_root_trajectory`."""
    sk = get_skeleton(skeleton)
    x = _check_features(features, sk)
    dtype = x.dtype
    if dtype in (torch.float16, torch.bfloat16):
        x = x.float()
    return sk, x, dtype, _root_trajectory(x)


def features_to_positions(features: torch.Tensor, skeleton: "Skeleton | str") -> torch.Tensor:
    """Un-normalised features ``[..., T, F]`` -> joint positions ``[..., T, J, 3]``.

    HumanML3D's ``recover_from_ric``: integrates the root's heading and xz velocity, then
    places the ric joint positions around it.  Batched, differentiable, any device; half
    precision inputs are computed in float32 and cast back.
    """
    sk, x, dtype, (cos, sin, root) = _decode_root(features, skeleton)
    j = sk.num_joints
    ric = x[..., 4:4 + 3 * (j - 1)].unflatten(-1, (j - 1, 3))
    joints = rotate_y_torch(ric, cos[..., None], sin[..., None])
    joints = joints + torch.stack([root[..., 0], torch.zeros_like(root[..., 0]), root[..., 2]], -1)[..., None, :]
    return torch.cat([root[..., None, :], joints], dim=-2).to(dtype)


# Where a keyframe puts the body (SPEC §3 "placed keyframes"), in the motion's canonical
# frame (frame 0's root at the xz origin, facing +z; the frame features_to_positions
# returns): root x, root z, root height, and the heading as the (sin, cos) that rotate the
# facing-frame joints ("ric") into the world.
PLACEMENT_CHANNELS = ("root_x", "root_z", "root_y", "heading_sin", "heading_cos")
PLACEMENT_DIM = len(PLACEMENT_CHANNELS)


def features_to_placement(features: torch.Tensor, skeleton: "Skeleton | str") -> torch.Tensor:
    """Un-normalised features ``[..., T, F]`` -> placement ``[..., T, 5]`` (:data:`PLACEMENT_CHANNELS`).

    The root trajectory of :func:`features_to_positions` (the integrated heading and xz
    velocity), so ``placed_positions(features, placement)`` gives back the same world
    joints. Differentiable; any skeleton.
    """
    sk, x, dtype, (cos, sin, root) = _decode_root(features, skeleton)
    return torch.stack([root[..., 0], root[..., 2], root[..., 1], sin, cos], dim=-1).to(dtype)


def placed_positions(features: torch.Tensor, placement: torch.Tensor, skeleton: "Skeleton | str") -> torch.Tensor:
    """World joints ``[..., T, J, 3]`` of poses ``features`` ``[..., T, F]`` (un-normalised; only
    their facing-frame joints are read) put where ``placement`` ``[..., T, 5]`` says.

    This is what a placed keyframe asks for: each frame on its own, without integrating
    any velocity. For a whole motion and its own :func:`features_to_placement` it equals
    :func:`features_to_positions`.
    """
    sk = get_skeleton(skeleton)
    x = _check_features(features, sk)
    if placement.shape[-1] != PLACEMENT_DIM or placement.shape[:-1] != x.shape[:-1]:
        raise ValueError(f"placement must be [..., T, {PLACEMENT_DIM}] matching features {tuple(x.shape[:-1])}, "
                         f"got {tuple(placement.shape)}")
    dtype = x.dtype
    x, pl = x.float(), placement.float()
    j = sk.num_joints
    ric = x[..., 4:4 + 3 * (j - 1)].unflatten(-1, (j - 1, 3))
    sin, cos = pl[..., 3, None], pl[..., 4, None]
    joints = rotate_y_torch(ric, cos, sin)
    zero = torch.zeros_like(pl[..., 0])
    joints = joints + torch.stack([pl[..., 0], zero, pl[..., 1]], -1)[..., None, :]
    root = torch.stack([pl[..., 0], pl[..., 2], pl[..., 1]], -1)[..., None, :]
    return torch.cat([root, joints], dim=-2).to(dtype)


def rotations_to_positions(features: torch.Tensor, skeleton: "Skeleton | str") -> torch.Tensor:
    """Forward kinematics from the 6D rotation features and the skeleton's bone lengths
    (HumanML3D's ``recover_from_rot`` for our IK): ``[..., T, F]`` -> ``[..., T, J, 3]``."""
    sk, x, dtype, (cos, sin, root) = _decode_root(features, skeleton)
    j = sk.num_joints
    s = feature_slices(sk)["rot"]
    loc = cont6d_to_matrix(x[..., s].unflatten(-1, (j - 1, 6)))  # [..., T, J-1, 3, 3]
    offsets = torch.as_tensor(sk.offsets, dtype=x.dtype, device=x.device)
    glob = [None] * j
    pos = [None] * j
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(*x.shape[:-1], 3, 3)
    glob[0], pos[0] = eye, torch.zeros_like(root)
    for c in range(1, j):
        p = sk.parents[c]
        glob[c] = glob[p] @ loc[..., c - 1, :, :]
        pos[c] = pos[p] + (glob[c] @ offsets[c])
    local = torch.stack(pos, dim=-2)
    out = rotate_y_torch(local, cos[..., None], sin[..., None]) + root[..., None, :]
    return out.to(dtype)
