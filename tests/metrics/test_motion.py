"""Joint-space and embedding metrics: hand-computed values on tiny arrays."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diffkfc.metrics import (
    activation_statistics,
    ade,
    as_frame_mask,
    diversity,
    fid,
    foot_skating_ratio,
    frechet_distance,
    keyframe_error,
    keyframe_smoothness,
    matching_score,
    motion_descriptor,
    multimodality,
    r_precision,
)


def zeros(b=1, t=4, j=2):
    return np.zeros((b, t, j, 3))


# ----------------------------------------------------------------------------- ADE


def test_ade_hand_value_excludes_keyframes_and_padding():
    gt = zeros()
    pred = zeros()
    pred[0, 0, 0] = [3, 4, 0]   # joint distances 5, 0 -> 2.5
    pred[0, 1] = [0, 1, 0]      # 1, 1 -> 1
    pred[0, 2] = 100.0          # keyframe: excluded
    pred[0, 3] = 1e6            # padding: excluded
    mask = np.array([[False, False, True, False]])
    assert ade(pred, gt, mask, [3]) == pytest.approx(1.75)
    # indices form, torch inputs
    assert ade(torch.tensor(pred), torch.tensor(gt), torch.tensor([[2, -1]]), torch.tensor([3])) == pytest.approx(1.75)


def test_ade_picks_the_closest_sample_per_motion():
    gt = zeros(b=2)
    pred = np.zeros((3, 2, 4, 2, 3))
    offsets = np.array([[0.3, 0.1], [0.1, 0.5], [0.2, 0.05]])  # [S, B]
    pred[..., 0] = offsets[:, :, None, None]
    mask = np.zeros((2, 4), bool)
    value, best = ade(pred, gt, mask, return_best=True)
    assert value == pytest.approx((0.1 + 0.05) / 2)  # mean of per-motion minima, not min of means
    assert best.tolist() == [1, 2]
    per = ade(pred, gt, mask, reduce=False)
    np.testing.assert_allclose(per, [0.1, 0.05])


def test_ade_motion_with_only_keyframes_is_left_out():
    gt, pred = zeros(b=2, t=2), zeros(b=2, t=2)
    pred[1] += [1, 0, 0]
    mask = np.array([[True, True], [False, False]])
    assert ade(pred, gt, mask) == pytest.approx(1.0)
    assert np.isnan(ade(pred, gt, mask, reduce=False)[0])


# ----------------------------------------------------------------------------- K-Err


def test_keyframe_error_hand_value():
    pred = zeros(b=2, t=3)
    kf = np.full((2, 3, 2, 3), np.nan)  # only keyframe frames are read
    kf[0, 1] = 0.0
    kf[0, 2] = 0.0
    pred[0, 1, 0] = [0, 0, 2]   # 2, 0 -> 1
    pred[0, 2] = [0, 3, 0]      # 3, 3 -> 3
    pred[0, 0] = 50.0           # not a keyframe
    mask = np.array([[False, True, True], [False, False, False]])  # motion 1: no keyframes -> left out
    assert keyframe_error(pred, kf, mask) == pytest.approx(2.0)
    # several samples: mean over samples
    pred2 = np.stack([pred, pred + [0, 0, 0]])
    pred2[1, 0, 1] = 0.0
    pred2[1, 0, 2] = 0.0
    assert keyframe_error(pred2, kf, mask) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- KS


def sine_motion(t=60, j=3, fps=20.0):
    time = np.arange(t)[:, None] / fps
    x = np.zeros((1, t, j, 3))
    x[0, :, :, 0] = 0.1 * np.sin(2 * np.pi * 0.5 * time + np.arange(j)[None])
    x[0, :, :, 1] = 0.9 + 0.05 * np.cos(2 * np.pi * 0.5 * time)
    return x


def test_ks_static_pose_with_pasted_keyframe_is_four_thirds_d():
    d = 0.1
    x = zeros(t=9, j=2)
    x[0, 4] += [d, 0, 0]
    mask = np.zeros((1, 9), bool)
    mask[0, 4] = True
    assert keyframe_smoothness(x, mask) == pytest.approx(4 * d / 3)
    assert keyframe_smoothness(x, mask, fps=20.0) == pytest.approx(4 * d / 3 * 400)


def test_ks_window_clipped_at_the_ends_and_padding():
    x = zeros(t=6, j=1)
    x[0, 0] = [0.3, 0, 0]  # keyframe at frame 0: only a_1 = |x2 - 2x1 + x0| = 0.3
    x[0, 5] = 99.0          # padding (length 5)
    assert keyframe_smoothness(x, [[0]], [5]) == pytest.approx(0.3)


def test_ks_real_motion_low_displaced_keyframe_high():
    x = sine_motion()
    mask = np.zeros((1, 60), bool)
    mask[0, [20, 40]] = True
    real = keyframe_smoothness(x, mask)
    bad = x.copy()
    bad[0, 20] += [0.1, 0.0, 0.0]  # 10 cm off
    pasted = keyframe_smoothness(bad, mask)
    assert real < 0.005
    assert pasted > 10 * real
    # the displaced keyframe alone adds 4/3 · 0.1 / 2 keyframes (up to the small sine curvature)
    assert pasted == pytest.approx(real + (4 * 0.1 / 3) / 2, abs=0.005)


# ----------------------------------------------------------------------------- foot skating


def foot_track(vel_per_frame, height=0.0):
    """One foot joint (index 0) moving along x by vel_per_frame[t] between t and t+1."""
    x = np.concatenate([[0.0], np.cumsum(vel_per_frame)])
    j = np.zeros((1, len(x), 2, 3))
    j[0, :, 0, 0] = x
    j[0, :, 0, 1] = height
    j[0, :, 1, 1] = 1.0  # a joint far above the floor
    return j


def test_foot_skating_sliding_planted_and_lifted():
    fps = 20.0
    slide = foot_track([1.0 / fps] * 20)  # 1 m/s on the floor
    assert foot_skating_ratio(slide, [0], fps) == pytest.approx(1.0)
    assert foot_skating_ratio(foot_track([0.0] * 20), [0], fps) == 0.0
    assert foot_skating_ratio(foot_track([1.0 / fps] * 20, height=0.2), [0], fps) == 0.0  # swing, not contact
    assert foot_skating_ratio(slide, [1], fps) == 0.0


def test_foot_skating_hand_value_with_moving_average():
    fps = 20.0
    j = foot_track([1.0 / fps] * 5 + [0.0] * 5)  # 10 transitions, v = 1,1,1,1,1,0,...
    # moving average (window 5, zero outside): .6 .8 1 .8 .6 for the sliding transitions
    assert foot_skating_ratio(j, [0], fps) == pytest.approx(5 / 10)
    assert foot_skating_ratio(j, [0], fps, vel_thresh=0.7) == pytest.approx(3 / 10)
    # padding ignored: junk after the length does not count
    junk = np.concatenate([j, np.full((1, 5, 2, 3), 0.0)], 1)
    junk[0, 11:, 0, 0] = np.arange(5) * 10.0
    assert foot_skating_ratio(junk, [0], fps, lengths=[11]) == pytest.approx(0.5)


# ----------------------------------------------------------------------------- diversity etc.


def test_diversity_expectation_and_reproducibility():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 8.0]])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    expected = d.mean()  # independent uniform draws of each index
    vals = [diversity(pts, n_pairs=1, generator=s) for s in range(4000)]
    assert np.mean(vals) == pytest.approx(expected, rel=0.05)
    assert diversity(pts, 3, generator=7) == diversity(torch.tensor(pts), 3, generator=np.random.default_rng(7))
    with pytest.raises(ValueError, match="n_pairs"):
        diversity(pts, n_pairs=4)


def test_multimodality_hand_value():
    a = np.zeros((2, 2, 1))
    a[:, 1, 0] = 2.0
    # pairs of indices drawn from {0, 1}: distance 2 when they differ, else 0
    rng = np.random.default_rng(0)
    first, second = rng.choice(2, 2, replace=False), rng.choice(2, 2, replace=False)
    assert multimodality(a, 2, generator=0) == pytest.approx(2.0 * np.mean(first != second))


def test_motion_descriptor_distance_is_rms_pose_distance():
    a = zeros(b=2, t=5, j=2)
    a[1] += [0.0, 0.3, 0.4]  # every joint 0.5 m away
    desc = motion_descriptor(a, n_frames=7)
    assert desc.shape == (2, 7 * 2 * 3)
    assert np.linalg.norm(desc[0] - desc[1]) == pytest.approx(0.5 * math.sqrt(2))
    # resampling ignores padding
    b = np.concatenate([a, np.full((2, 3, 2, 3), 9.0)], 1)
    np.testing.assert_allclose(motion_descriptor(b, [5, 5], n_frames=7), desc)


# ----------------------------------------------------------------------------- FID


def test_fid_identical_gaussians_and_1d_value():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    sigma = a @ a.T + 0.1 * np.eye(6)
    mu = rng.normal(size=6)
    assert fid(mu, sigma, mu, sigma) == pytest.approx(0.0, abs=1e-6)
    # N(1, 2²) vs N(3, 3²): (1 − 3)² + (2 − 3)² = 5
    assert fid([1.0], [[4.0]], [3.0], [[9.0]]) == pytest.approx(5.0)
    # diagonal: sum over dimensions
    assert fid([0, 0], np.diag([1.0, 4.0]), [1, 0], np.diag([4.0, 1.0])) == pytest.approx(1 + 1 + 1)


@pytest.mark.filterwarnings("ignore::scipy.linalg.LinAlgWarning")
def test_frechet_distance_of_embeddings():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(400, 3))
    assert frechet_distance(x, x) == pytest.approx(0.0, abs=1e-6)
    mu, sig = activation_statistics(x)
    np.testing.assert_allclose(sig, np.cov(x, rowvar=False))
    y = x + np.array([1.0, 0.0, 0.0])
    assert frechet_distance(x, y) == pytest.approx(1.0, rel=1e-6)
    # rank-deficient covariance still gives a finite value
    z = np.concatenate([x[:, :2], np.zeros((400, 1))], 1)
    assert np.isfinite(frechet_distance(z, z + 0.5))


# ----------------------------------------------------------------------------- R-Precision


def test_r_precision_matched_random_and_hand_value():
    rng = np.random.default_rng(0)
    e = rng.normal(size=(64, 8))
    np.testing.assert_allclose(r_precision(e, e), [1.0, 1.0, 1.0])
    t, m = rng.normal(size=(32 * 300, 8)), rng.normal(size=(32 * 300, 8))
    rp = r_precision(t, m, top_k=3)
    np.testing.assert_allclose(rp, [1 / 32, 2 / 32, 3 / 32], atol=0.01)
    # batch 2: each text is nearer the other motion -> top-1 misses, top-2 hits; the 5th pair is dropped
    text = np.array([[0.0], [1.0], [0.0], [1.0], [5.0]])
    mot = np.array([[0.9], [0.1], [0.9], [0.1], [5.0]])
    np.testing.assert_allclose(r_precision(text, mot, top_k=2, batch=2), [0.0, 1.0])
    assert matching_score(text, mot, batch=2) == pytest.approx(0.9)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("call, name", [
    (lambda: ade(np.zeros((2, 3)), zeros(), np.zeros((1, 4), bool)), "pred"),
    (lambda: ade(zeros(), zeros(t=5), np.zeros((1, 4), bool)), "pred"),
    (lambda: ade(zeros(), zeros(), np.zeros((1, 5), bool)), "keyframe_mask"),
    (lambda: ade(zeros(), zeros(), np.zeros((1, 4), np.float32)), "keyframe_mask"),
    (lambda: ade(zeros(), zeros(), [[9]]), "keyframe_mask"),
    (lambda: ade(zeros(), zeros(), [[3]], [2]), "keyframe_mask"),
    (lambda: ade(zeros(), zeros(), np.zeros((1, 4), bool), [5]), "lengths"),
    (lambda: ade(zeros(), zeros(), np.zeros((1, 4), bool), [1, 2]), "lengths"),
    (lambda: keyframe_error(zeros(), zeros(j=3), [[0]]), "keyframe_values_joints"),
    (lambda: keyframe_smoothness(np.zeros((1, 4, 2, 2)), [[0]]), "motion"),
    (lambda: foot_skating_ratio(zeros(), [5]), "feet"),
    (lambda: foot_skating_ratio(np.zeros((4, 2, 3)), [0]), "joints"),
    (lambda: diversity(np.zeros(5)), "features"),
    (lambda: fid([0.0, 0.0], np.eye(2), [0.0], np.eye(2)), "mu2"),
    (lambda: fid([0.0, 0.0], np.eye(3), [0.0, 0.0], np.eye(2)), "sigma1"),
    (lambda: r_precision(np.zeros((32, 4)), np.zeros((32, 5))), "motion_emb"),
    (lambda: r_precision(np.zeros((8, 4)), np.zeros((8, 4))), "batch"),
])
def test_bad_inputs_raise_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_as_frame_mask_indices_and_mask_agree():
    idx = np.array([[0, 2, -1], [1, -1, -1]])
    mask = as_frame_mask(idx, 2, 4)
    assert mask.tolist() == [[True, False, True, False], [False, True, False, False]]
    np.testing.assert_array_equal(as_frame_mask(torch.tensor(mask), 2, 4), mask)
