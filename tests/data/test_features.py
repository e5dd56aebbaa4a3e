import numpy as np
import pytest
import torch

from diffkfc.data import (
    SKELETONS, canonicalize_positions, feature_size, feature_slices, features_to_positions,
    positions_to_features, rotations_to_positions,
)
from diffkfc.data.features import FACING_SIGMA
from diffkfc.data.rotations import gaussian_filter1d, quat_to_matrix

T2M = SKELETONS["t2m"]


def test_feature_sizes():
    assert feature_size("t2m") == 263
    assert feature_size("kit") == 251
    assert feature_size("deepmimic") == 4 + 9 * 17 + 3 * 18 + 4
    for sk in SKELETONS.values():
        sk.validate()
        s = feature_slices(sk)
        assert s["contacts"].stop == sk.feature_size


def test_official_sample_features_to_positions(sample_dir):
    f = np.load(sample_dir / "new_joint_vecs_012314.npy")
    j = np.load(sample_dir / "new_joints_012314.npy")
    rec = features_to_positions(torch.from_numpy(f), T2M).numpy()
    assert rec.shape == j.shape
    err = np.abs(rec - j).max()
    assert err < 2e-6, err  # float32 rounding (measured 2.4e-7)


def test_official_sample_positions_to_features(sample_dir):
    f = np.load(sample_dir / "new_joint_vecs_012314.npy")
    j = np.load(sample_dir / "new_joints_012314.npy")
    g = positions_to_features(j, T2M)
    assert g.shape == (len(j) - 1, 263) and g.dtype == np.float32
    s = feature_slices(T2M)
    # The official clip had one more frame than the sample's joints; the facing smoothing
    # (radius int(4 * 20 + 0.5) = 80 frames) of the last 80 frames saw it, so only frames
    # whose window stays inside the sample can match to float rounding.
    exact = len(j) - 1 - int(4 * FACING_SIGMA + 0.5)
    for key in ("root", "ric", "vel", "contacts"):
        err = np.abs(g[:exact, s[key]] - f[:exact, s[key]]).max()
        assert err < 2e-6, (key, err)
        assert np.abs(g[:, s[key]] - f[:-1, s[key]]).max() < 1e-2, key


def test_gaussian_filter_matches_scipy():
    nd = pytest.importorskip("scipy.ndimage")
    x = np.random.default_rng(0).normal(size=(57, 3))
    for sigma in (1.0, 20.0):
        ref = nd.gaussian_filter1d(x, sigma, axis=0, mode="nearest")
        assert np.allclose(gaussian_filter1d(x, sigma), ref, atol=1e-12)


def synthetic_motion(sk, t=90, seed=0, spin=0.0):
    """FK of smooth random local rotations with the skeleton's own offsets."""
    rng = np.random.default_rng(seed)
    j = sk.num_joints
    time = np.arange(t) / 20.0
    freq = rng.uniform(0.3, 1.5, size=(j, 3))
    amp = rng.uniform(0.05, 0.5, size=(j, 3))
    ph = rng.uniform(0, 2 * np.pi, size=(j, 3))
    axis_angle = amp * np.sin(2 * np.pi * freq * time[:, None, None] + ph)  # [T, J, 3]
    yaw = 0.4 * time + spin * time ** 2
    off = np.asarray(sk.offsets)
    pos = np.zeros((t, j, 3))
    glob = [None] * j

    def aa_to_mat(v):
        angle = np.linalg.norm(v, axis=-1, keepdims=True)
        axis = v / np.maximum(angle, 1e-12)
        q = np.concatenate([np.cos(angle / 2), axis * np.sin(angle / 2)], -1)
        return quat_to_matrix(q)

    yaw_q = np.stack([np.cos(yaw / 2), 0 * yaw, np.sin(yaw / 2), 0 * yaw], -1)
    glob[0] = quat_to_matrix(yaw_q) @ aa_to_mat(axis_angle[:, 0] * 0.3)
    pos[:, 0] = np.stack([np.sin(time) * 2, 0.9 + 0.05 * np.sin(3 * time), 1.2 * time], -1)
    for c in range(1, j):
        p = sk.parents[c]
        glob[c] = glob[p] @ aa_to_mat(axis_angle[:, c])
        pos[:, c] = pos[:, p] + np.einsum("tij,j->ti", glob[p], off[c])
    return pos


@pytest.mark.parametrize("name", ["t2m", "kit", "deepmimic"])
def test_round_trip_synthetic(name):
    sk = SKELETONS[name]
    pos = synthetic_motion(sk, seed=len(name))
    feats = positions_to_features(pos, sk)
    assert feats.shape == (len(pos) - 1, sk.feature_size)
    canon = canonicalize_positions(pos, sk)
    rec = features_to_positions(torch.from_numpy(feats).double(), sk).numpy()
    assert np.abs(rec - canon[:-1]).max() < 1e-4
    rec32 = features_to_positions(torch.from_numpy(feats), sk).numpy()
    assert np.abs(rec32 - canon[:-1]).max() < 1e-4
    # our IK: forward kinematics of the rotation features reproduces the motion
    fk = rotations_to_positions(torch.from_numpy(feats).double(), sk).numpy()
    assert np.abs(fk - canon[:-1]).max() < 1e-4


def test_round_trip_through_half_turns():
    """Heading crossing +-180 degrees between frames (where the official arcsin flips sign)."""
    pos = synthetic_motion(T2M, t=120, seed=3, spin=3.0)
    feats = positions_to_features(pos, T2M)
    rec = features_to_positions(torch.from_numpy(feats).double(), T2M).numpy()
    assert np.abs(rec - canonicalize_positions(pos, T2M)[:-1]).max() < 1e-4


def test_features_invariant_to_yaw_and_translation():
    pos = synthetic_motion(T2M, seed=5)
    a = 1.1
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = pos @ rot.T + np.array([3.0, 0.7, -2.0])
    assert np.abs(positions_to_features(pos, T2M) - positions_to_features(moved, T2M)).max() < 1e-4


def test_features_to_positions_batched_differentiable():
    pos = synthetic_motion(T2M, t=40)
    f = torch.from_numpy(positions_to_features(pos, T2M)).double()
    batch = torch.stack([f, f.flip(0)]).unsqueeze(0).requires_grad_(True)  # [1, 2, T, F]
    out = features_to_positions(batch, T2M)
    assert out.shape == (1, 2, 39, 22, 3)
    assert torch.allclose(out[0, 0], features_to_positions(f, T2M))
    out.square().sum().backward()
    assert batch.grad is not None and torch.isfinite(batch.grad).all()
    assert features_to_positions(f.half(), T2M).dtype == torch.float16
    torch.autograd.gradcheck(lambda x: features_to_positions(x, T2M), (f[:6].clone().requires_grad_(True),))


def test_feature_errors():
    with pytest.raises(ValueError, match="263"):
        features_to_positions(torch.zeros(10, 251), T2M)
    with pytest.raises(ValueError, match=r"\[T, 22, 3\]"):
        positions_to_features(np.zeros((10, 21, 3)), T2M)
    with pytest.raises(ValueError, match="NaN"):
        positions_to_features(np.full((10, 22, 3), np.nan), T2M)
    with pytest.raises(ValueError, match="unknown skeleton"):
        positions_to_features(np.zeros((10, 22, 3)), "smpl")
