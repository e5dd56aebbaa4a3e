"""Placed keyframes: placement channels, world-space keyframe guidance, calibrated TG, loading."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from diffkfc.data import features_to_placement, features_to_positions, get_skeleton, placed_positions
from diffkfc.diffusion import NoiseSchedule
from diffkfc.model import Condition, DiffKFC, Keyframes, model_config
from diffkfc.sampling import Sampler, SampleSettings
from diffkfc.sampling import guidance as G
from diffkfc.sampling.references import keyframes_from_references, load_reference, parse_keyframe_spec

from ._helpers import D, SKELETON

SAMPLE = Path(os.environ.get("DIFFKFC_HUMANML3D_SAMPLE", Path(__file__).resolve().parents[2].parent / "shared" / "data"
                             / "humanml3d_sample")) / "new_joint_vecs_012314.npy"


def _deepmimic_features(length=60, seed=3):
    from diffkfc.data.features import positions_to_features

    sk = get_skeleton(SKELETON)
    rng = np.random.default_rng(seed)
    pos = np.zeros((length + 1, sk.num_joints, 3))
    for j, p in enumerate(sk.parents):
        pos[:, j] = (pos[:, p] if p >= 0 else np.array([0, 0.9, 0])) + np.array(sk.offsets)[j]
    t = np.linspace(0, 2 * np.pi, length + 1)[:, None, None]
    pos = pos + 0.05 * np.sin(t + rng.normal(size=(1, sk.num_joints, 3)))
    pos[:, :, 0] += np.linspace(0, 1.5, length + 1)[:, None]  # walks sideways and ...
    ang = np.linspace(0, 1.2, length + 1)                      # ... turns
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    x, z = pos[..., 0].copy(), pos[..., 2].copy()
    pos[..., 0], pos[..., 2] = c * x + s * z, -s * x + c * z
    return pos, positions_to_features(pos, sk)


@pytest.mark.parametrize("which", ["t2m", SKELETON])
def test_placement_round_trip(which):
    """features → placement → the same world root and joints as features_to_positions."""
    if which == "t2m":
        if not SAMPLE.is_file():
            pytest.skip(f"official HumanML3D sample not found at {SAMPLE}")
        feats = torch.from_numpy(np.load(SAMPLE)).double()
    else:
        feats = torch.from_numpy(_deepmimic_features()[1]).double()
    place = features_to_placement(feats, which)
    assert place.shape == (feats.shape[0], 5)
    world = features_to_positions(feats, which)
    assert torch.allclose(placed_positions(feats, place, which).double(), world, atol=1e-5)
    assert torch.allclose(place[:, [0, 2, 1]], world[:, 0], atol=1e-6)  # root x, z, height
    assert torch.allclose(place[0, [0, 1, 3, 4]], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=place.dtype))  # canonical
    assert torch.allclose(place[:, 3] ** 2 + place[:, 4] ** 2, torch.ones(len(place), dtype=place.dtype))


def test_keyframes_placement_fields():
    v = torch.randn(2, 6, 4)
    k = Keyframes.from_indices(torch.tensor([[0, 3], [2, -1]]), v)
    assert not k.has_placement and not k.placed_mask().any()
    place = torch.randn(2, 6, 5)
    kp = k.with_placement(place)
    assert kp.placed.tolist() == k.frame_mask().tolist()
    assert not kp.drop(torch.tensor([True, False])).placed[0].any()
    assert not kp.without_placement(torch.tensor([False, True])).placed[1].any()
    mixed = Keyframes.cat(k, kp)
    assert mixed.placed.shape == (4, 6) and not mixed.placed[:2].any() and mixed.placed[2:].equal(kp.placed)
    with pytest.raises(ValueError, match="within mask"):
        Keyframes(k.mask, v, place, torch.ones(2, 6, dtype=torch.bool))
    bad = place.clone()
    bad[0, 0, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        Keyframes(k.mask, v, bad, k.frame_mask())
    with pytest.raises(ValueError, match="together"):
        Keyframes(k.mask, v, place, None)


def test_bvh_keyframes_are_placed_in_the_canonical_frame(tmp_path):
    """A BVH anywhere in its world gives the placement of its first frame's canonical frame."""
    from diffkfc.io import positions_to_bvh, save_motion_npz

    sk = get_skeleton(SKELETON)
    pos, feats = _deepmimic_features()
    save_motion_npz(tmp_path / "ref.npz", features=feats, joints=pos[:-1], text="ref", keyframe_idx=[], settings={},
                    seed=0, model_id="ref", skeleton=SKELETON, fps=20.0, length=len(feats))
    yaw = 1.1  # rotate and move the whole clip in its world
    c, s = math.cos(yaw), math.sin(yaw)
    moved = pos.copy()
    moved[..., 0], moved[..., 2] = c * pos[..., 0] + s * pos[..., 2] + 3.0, -s * pos[..., 0] + c * pos[..., 2] - 2.0
    positions_to_bvh(pos, sk, tmp_path / "ref.bvh", fps=sk.fps)
    positions_to_bvh(moved, sk, tmp_path / "moved.bvh", fps=sk.fps)
    a = load_reference(parse_keyframe_spec(str(tmp_path / "ref.bvh")), skeleton=SKELETON)
    b = load_reference(parse_keyframe_spec(str(tmp_path / "moved.bvh")), skeleton=SKELETON)
    n = min(a.length, b.length)
    assert np.allclose(b.placement[0], [0, 0, b.placement[0, 2], 0, 1], atol=1e-5)
    assert np.allclose(a.placement[:n], b.placement[:n], atol=2e-3)
    assert abs(a.placement[n - 1, 0]) + abs(a.placement[n - 1, 1]) > 0.5  # it does travel
    kf = keyframes_from_references([b], [[0, 20, 40]], [50], feature_dim=sk.feature_size)
    assert kf.placed.nonzero()[:, 1].tolist() == [0, 20, 40]
    assert torch.allclose(kf.placement[0, 40], torch.from_numpy(b.placement[40]))
    assert not keyframes_from_references([b], [[0, 20]], [50], feature_dim=sk.feature_size, place=False).has_placement


class GaussianDenoiser(torch.nn.Module):
    """The exact denoiser of unit-Gaussian data: ``x̂0 = E[x0 | x_t] = √ᾱ_t · x_t``."""

    def __init__(self, feature_dim: int = D) -> None:
        super().__init__()
        self.config = model_config("tiny", feature_dim=feature_dim)
        self.dummy = torch.nn.Parameter(torch.zeros(()))
        self.acp = NoiseSchedule().alphas_cumprod.float()

    def encode_condition(self, text_emb, keyframes, pad_mask=None):
        b, n = keyframes.values.shape[:2]
        pad = torch.ones(b, n, dtype=torch.bool) if pad_mask is None else pad_mask
        return Condition(memory=torch.zeros(b, n, 1), memory_mask=pad, text=torch.zeros(b, 1))

    def denoise(self, x_t, t, cond, pad_mask=None):
        a = self.acp[torch.as_tensor(t).expand(x_t.shape[0])].sqrt()[:, None, None]
        return a * x_t


def _placed_problem(b=3, n=40):
    rng = np.random.default_rng(0)
    mean = torch.from_numpy(rng.normal(size=D).astype(np.float32) * 0.01)
    std = torch.from_numpy((np.abs(rng.normal(size=D)) * 0.05 + 0.05).astype(np.float32))
    _, feats = _deepmimic_features(length=n + 5)
    raw = torch.from_numpy(feats[:n]).float()
    place = features_to_placement(raw, SKELETON)
    values = ((raw - mean) / std).expand(b, n, D).clone()
    idx = torch.tensor([[0, 15, 39], [10, 30, -1], [25, -1, -1]])
    kf = Keyframes.from_indices(idx, values).with_placement(place.expand(b, n, 5).clone())
    sampler = Sampler(GaussianDenoiser(), mean=mean, std=std, skeleton=SKELETON)
    return sampler, kf, G.WorldTargets(kf, mean, std, SKELETON)


def _sample(sampler, kf, **kw):
    b, n = kf.values.shape[:2]
    st = SampleSettings(sampler="ddim", steps=20, kf_scale=1.0, tg_scale=0.0, **kw)
    return sampler.sample(None, [n] * b, keyframes=kf, settings=st, text_emb=torch.zeros(b, 64), seeds=[1, 2, 3])


def test_world_guidance_lowers_world_kerr_monotonically():
    sampler, kf, targets = _placed_problem()
    errs = []
    for scale in (0.0, 0.1, 0.3, 1.0):
        out = _sample(sampler, kf, kf_guidance=scale, kf_refine_iters=0)
        errs.append(float(targets.error(out.features).mean()))
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.5 * errs[0], errs
    refined = [float(targets.error(_sample(sampler, kf, kf_guidance=1.0, kf_refine_iters=k).features).mean())
               for k in (5, 20)]
    assert refined[0] < min(errs) and refined[1] < refined[0] and refined[1] < 0.05 * errs[0], (refined, errs)


def test_world_guidance_step_is_gauss_newton():
    """A Gauss–Newton step lowers the error; more CG iterations and a second step lower it more."""
    _, kf, targets = _placed_problem()
    # a fixed draw: a 2-iteration step is a linearised solve, and on ~1 in 60 random starts
    # one row's nonlinear error rises a little (the draw came from the global generator,
    # so the test depended on what ran before it)
    x0 = torch.randn(kf.values.shape, generator=torch.Generator().manual_seed(0)) * 0.3
    e0 = targets.error(x0)
    e1 = targets.error(G.world_keyframe_step(x0, targets, scale=1.0, iters=2))
    e8 = targets.error(G.world_keyframe_step(x0, targets, scale=1.0, iters=8, outer=5))
    assert (e1 < e0).all() and (e8 < 0.2 * e0).all(), (e0, e1, e8)
    assert torch.equal(G.world_keyframe_step(x0, targets, scale=0.0, iters=4), x0)


def test_tg_x0_mode_is_eq5_strength():
    """r = 100 means Eq. 5 in both modes: on the exact Gaussian denoiser (∂x̂0/∂x_t = √ᾱ_t)
    the x0 mode and autograd through the denoiser give the same motion."""
    sampler, kf, _ = _placed_problem()
    common = dict(tg_scale=100.0, kf_guidance=0.0, kf_refine_iters=0)
    b, n = kf.values.shape[:2]

    def run(mode):
        st = SampleSettings(sampler="ddim", steps=20, kf_scale=1.0, tg_mode=mode, **common)
        return sampler.sample(None, [n] * b, keyframes=kf, settings=st, text_emb=torch.zeros(b, 64), seeds=[1, 2, 3])

    x0, exact = run("x0").features, run("exact").features
    off = SampleSettings(sampler="ddim", steps=20, kf_scale=1.0, tg_scale=0.0, kf_guidance=0.0, kf_refine_iters=0)
    plain = sampler.sample(None, [n] * b, keyframes=kf, settings=off, text_emb=torch.zeros(b, 64), seeds=[1, 2, 3])
    assert (x0 - plain.features).abs().max() > 1e-3  # TG acts
    assert torch.allclose(x0, exact, atol=1e-4), (x0 - exact).abs().max()


def test_old_checkpoints_load_without_placement(tmp_path):
    from diffkfc.model.checkpoint import load_checkpoint, save_checkpoint

    old = DiffKFC(model_config("tiny", feature_dim=D, placement=False))
    save_checkpoint(tmp_path / "old", old, step=0, extra_config={"skeleton": SKELETON})
    cfg = json.loads((tmp_path / "old" / "config.json").read_text())
    del cfg["model"]["placement"]  # as written before placed keyframes existed
    (tmp_path / "old" / "config.json").write_text(json.dumps(cfg))
    loaded = load_checkpoint(tmp_path / "old").model
    assert loaded.config.placement is False and loaded.keyframe_embed.in_features == 2 * D
    new = DiffKFC(model_config("tiny", feature_dim=D))
    save_checkpoint(tmp_path / "new", new, step=0, extra_config={"skeleton": SKELETON})
    assert load_checkpoint(tmp_path / "new").model.keyframe_embed.in_features == 2 * D + 6
    # an old model takes placed keyframes (it ignores the placement channels) ...
    kf = Keyframes.from_indices(torch.tensor([[0, 5]]), torch.randn(1, 8, D)).with_placement(torch.zeros(1, 8, 5))
    cond = loaded.encode_condition(torch.zeros(1, 64), kf)
    assert torch.allclose(cond.memory, loaded.encode_condition(torch.zeros(1, 64), kf.without_placement()).memory)
    # ... a new one reads them
    c1 = new.encode_condition(torch.zeros(1, 64), kf).memory
    assert not torch.allclose(c1, new.encode_condition(torch.zeros(1, 64), kf.without_placement()).memory)
    # a checkpoint whose weights do not match its config fails clearly
    cfg["model"]["placement"] = True
    (tmp_path / "old" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="keyframe_embed"):
        load_checkpoint(tmp_path / "old")


def test_training_loss_has_the_world_keyframe_term():
    from diffkfc.data import collate_motions
    from diffkfc.training.losses import LossWeights, training_loss

    _, feats = _deepmimic_features(length=48)
    rng = np.random.default_rng(0)
    mean = feats.mean(0)
    std = feats.std(0) + 0.05
    items = [{"features": torch.from_numpy((feats[:40] - mean) / std).float(), "length": 40, "text": "a"},
             {"features": torch.from_numpy((feats[4:40] - mean) / std).float(), "length": 36, "text": "b"}]
    batch = collate_motions(items)
    model = DiffKFC(model_config("tiny", feature_dim=D, text_dim=8))
    kw = dict(skeleton=SKELETON, mean=mean, std=std, keyframe_drop=0.0, placement_drop=0.0,
              generator=torch.Generator().manual_seed(int(rng.integers(1 << 30))))
    loss, terms = training_loss(model, batch, torch.randn(2, 8), NoiseSchedule(), **kw)
    assert "kf_world" in terms and math.isfinite(terms["kf_world"]) and terms["kf_world"] > 0
    loss.backward()
    assert model.keyframe_embed.weight.grad[:, 2 * D:].abs().sum() > 0  # the placement inputs are used
    _, off = training_loss(model, batch, torch.randn(2, 8), NoiseSchedule(), weights=LossWeights(kf_world=0.0), **kw)
    assert "kf_world" not in off


def test_a_compiling_sampler_compiles_the_world_guidance(monkeypatch, capsys):
    """``compile=`` runs the Gauss–Newton corrections through torch.compile, compiled before
    the loop, with the eager result; a compiler failure warns once and samples eagerly."""
    sampler, kf, _ = _placed_problem()
    eager = _sample(sampler, kf, kf_guidance=1.0, kf_refine_iters=2).features
    compiled = Sampler(GaussianDenoiser(), mean=sampler.mean, std=sampler.std, skeleton=SKELETON, compile="aot_eager")
    got = _sample(compiled, kf, kf_guidance=1.0, kf_refine_iters=2).features
    torch.testing.assert_close(got, eager, rtol=0, atol=1e-5)
    assert compiled._world_compiled not in (None, False) and len(compiled._world_seen) == 1
    shorter, kf2, _ = _placed_problem(n=48)  # a second shape
    torch.testing.assert_close(_sample(compiled, kf2, kf_guidance=1.0, kf_refine_iters=2).features,
                               _sample(shorter, kf2, kf_guidance=1.0, kf_refine_iters=2).features, rtol=0, atol=1e-5)
    assert len(compiled._world_seen) == 2

    real_compile = torch.compile

    def failing(fn, **kw):
        if fn is G.world_correction:
            def boom(*a, **k):
                raise RuntimeError("compiler exploded")
            return boom
        return real_compile(fn, **kw)

    monkeypatch.setattr(torch, "compile", failing)
    broken = Sampler(GaussianDenoiser(), mean=sampler.mean, std=sampler.std, skeleton=SKELETON, compile="aot_eager")
    out = _sample(broken, kf, kf_guidance=1.0, kf_refine_iters=2).features
    assert "world-space keyframe guidance failed (RuntimeError: compiler exploded)" in capsys.readouterr().err
    assert broken._world_compiled is False
    torch.testing.assert_close(out, eager, rtol=0, atol=1e-5)
