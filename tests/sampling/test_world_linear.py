"""The closed-form J v / Jᵀ g of the world-joint residual against torch.func, and the
Gauss–Newton step built on them against the same step through torch.func."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from diffkfc.data import features_to_placement, get_skeleton
from diffkfc.model import Keyframes
from diffkfc.sampling import guidance as G
from diffkfc.sampling.world_linear import WorldLinearization


def _targets(skeleton: str, b=3, n=40, seed=0, pad=True, device="cpu"):
    """Random motions (normalised), placed keyframes at uneven frames (rows with 3, 2, 1:
    unused slots), the last rows padded."""
    sk = get_skeleton(skeleton)
    d = sk.feature_size
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(d, generator=g) * 0.01
    std = torch.rand(d, generator=g) * 0.05 + 0.05
    raw = torch.randn(b, n, d, generator=g, dtype=torch.float64) * 0.05
    raw[..., 0] += 0.03                               # turning
    raw[..., 1:3] += torch.tensor([0.01, 0.02], dtype=torch.float64)  # and walking
    raw[..., 3] += 0.9
    place = features_to_placement(raw.float(), sk)
    values = ((raw.float() - mean) / std)
    idx = torch.tensor([[0, 15, 39], [10, 30, -1], [25, -1, -1]])[:b]
    kf = Keyframes.from_indices(idx, values).with_placement(place)
    pad_mask = torch.ones(b, n, dtype=torch.bool)
    if pad:
        pad_mask[1, 35:] = False
        pad_mask[2, 30:] = False
    x = torch.randn(b, n, d, generator=g, dtype=torch.float64) * 0.3
    targets = G.WorldTargets(kf.to(device), mean.to(device), std.to(device), skeleton, pad=pad_mask.to(device),
                             smooth=3.0)
    return targets, x.to(device)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU"))]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("skeleton", ["t2m", "deepmimic"])
def test_closed_form_jvp_and_vjp_equal_autodiff(skeleton, device):
    targets, x = _targets(skeleton, device=device)
    lin = WorldLinearization(targets, x)
    r, vjp_fn = torch.func.vjp(targets.residual, x)
    torch.testing.assert_close(lin.residual, r, rtol=0, atol=1e-12)
    c = lin.channels
    assert c == 4 + 3 * (get_skeleton(skeleton).num_joints - 1)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        v = torch.randn(x.shape, generator=g, dtype=x.dtype).to(x.device)
        jv = torch.func.jvp(targets.residual, (x,), (v,))[1]
        torch.testing.assert_close(lin.jvp(v[..., :c]), jv, rtol=1e-12, atol=1e-12)
        w = torch.randn(r.shape, generator=g, dtype=x.dtype).to(x.device)
        full = vjp_fn(w)[0]
        assert full[..., c:].abs().max() == 0  # the residual reads only the first C channels
        torch.testing.assert_close(lin.pad_channels(lin.vjp(w)), full, rtol=1e-12, atol=1e-12)
    # unused keyframe slots (row 2 has one keyframe) contribute nothing either way
    assert lin.jvp(torch.randn(x[..., :c].shape, dtype=x.dtype, generator=g).to(x.device))[2, 1:].abs().max() == 0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dense", [False, True])
@pytest.mark.parametrize("skeleton", ["t2m", "deepmimic"])
def test_normal_map_is_j_p_jt(skeleton, dense, device):
    """``normal_map`` (factored, or the matrix itself) is ``y -> J P Jᵀ y`` with the frame-space
    J v / Jᵀ g, padded rows and unused keyframe slots included; the matrix is symmetric."""
    targets, x = _targets(skeleton, device=device)
    lin = WorldLinearization(targets, x)
    normal = lin.normal_map(dense=dense)
    g = torch.Generator().manual_seed(2)
    for _ in range(3):
        y = torch.randn(lin.residual.shape, generator=g, dtype=x.dtype).to(x.device)
        want = lin.jvp(lin.vjp(y) * targets.pad[..., None])
        torch.testing.assert_close(normal(y), want, rtol=1e-12, atol=1e-12)
    y1, y2 = (torch.randn(lin.residual.shape, generator=g, dtype=x.dtype).to(x.device) for _ in range(2))
    torch.testing.assert_close((normal(y1) * y2).sum((1, 2, 3)), (y1 * normal(y2)).sum((1, 2, 3)), rtol=1e-12, atol=1e-12)


def _dense_normal_map(monkeypatch, dense: bool) -> None:
    original = WorldLinearization.normal_map
    monkeypatch.setattr(WorldLinearization, "normal_map", lambda self, dense_=None: original(self, dense))


def _autodiff_step(x0, targets, *, scale, iters, outer=1):
    """The Gauss–Newton step of ``G.world_keyframe_step`` with J v / Jᵀ g through torch.func."""
    x = x0.detach().to(torch.float64).clone()
    for _ in range(outer):
        r, vjp_fn = torch.func.vjp(targets.residual, x)
        xd = x.detach()
        jvp = lambda v: torch.func.jvp(targets.residual, (xd,), (v,))[1]  # noqa: E731
        vjp = lambda w: vjp_fn(w)[0] * targets.pad[..., None]  # noqa: E731
        delta = torch.zeros_like(x)
        res = r.detach()
        sdir = -vjp(res)
        pdir, gamma = sdir, sdir.square().sum((1, 2))
        gamma0 = gamma
        for _ in range(iters):
            q = jvp(pdir)
            den = q.flatten(1).square().sum(-1)
            live = (gamma > G.CG_TOL * gamma0) & (den > 0)
            alpha = torch.where(live, gamma / den.clamp_min(1e-300), torch.zeros_like(den))
            delta = delta + alpha[:, None, None] * pdir
            res = res + alpha[:, None, None, None] * q
            sdir = -vjp(res)
            g_new = sdir.square().sum((1, 2))
            beta = torch.where(live, g_new / gamma.clamp_min(1e-300), torch.zeros_like(g_new))
            pdir, gamma = sdir + beta[:, None, None] * pdir, g_new
        x = x + scale * targets.smooth(delta)
    return x.to(x0.dtype)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("skeleton", ["t2m", "deepmimic"])
@pytest.mark.parametrize("dense", [False, True])
def test_gauss_newton_step_equals_the_autodiff_step(skeleton, device, dense, monkeypatch):
    """Few CG iterations (beyond ~6 CG's own rounding grows by orders of magnitude per
    iteration, in either formulation) and two outer steps: the same correction as CGLS
    with J v / Jᵀ g through torch.func over every frame, the normal map factored or dense."""
    _dense_normal_map(monkeypatch, dense)
    targets, x = _targets(skeleton, device=device)
    x0 = x.float()
    for iters, outer in ((1, 1), (3, 2), (4, 1)):
        want = _autodiff_step(x0, targets, scale=0.7, iters=iters, outer=outer)
        got = G.world_keyframe_step(x0, targets, scale=0.7, iters=iters, outer=outer)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
        assert (got - x0).abs().max() > 1e-3  # it moved
        assert torch.equal(got[~targets.pad], x0[~targets.pad])  # padded frames stay


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dense", [False, True])
def test_a_row_without_keyframes_is_left_alone(device, dense, monkeypatch):
    """A row with no placed keyframe (zero residual, γ = 0: CG's α and β are 0 / 0 there)
    gets an exactly zero, finite correction, and the other rows get what they get alone."""
    _dense_normal_map(monkeypatch, dense)
    targets, x = _targets("t2m", device=device)
    sk = get_skeleton("t2m")
    idx = torch.tensor([[5, 20], [-1, -1], [12, -1]])
    values = torch.randn(3, x.shape[1], sk.feature_size, generator=torch.Generator().manual_seed(4)) * 0.1

    def keyframes(rows):
        kf = Keyframes.from_indices(idx[rows], values[rows])
        return kf.with_placement(features_to_placement(values[rows] * 0.1, sk)).to(device)

    mean, std = targets.mean.cpu(), targets.std.cpu()
    both = G.WorldTargets(keyframes([0, 1, 2]), mean, std, "t2m", pad=targets.pad, smooth=3.0)
    out = G.world_correction(x, both, 8)
    assert torch.isfinite(out).all() and torch.equal(out[1], torch.zeros_like(out[1]))
    assert out[0].abs().max() > 1e-3 and out[2].abs().max() > 1e-3
    rows = [0, 2]
    alone = G.WorldTargets(keyframes(rows), mean, std, "t2m", pad=targets.pad[rows], smooth=3.0)
    torch.testing.assert_close(G.world_correction(x[rows], alone, 8), out[rows], rtol=0, atol=1e-9)


def test_gauss_newton_step_in_inference_mode_and_lowers_the_error():
    targets, x = _targets("deepmimic")
    x0 = x.float()
    with torch.inference_mode():
        out = G.world_keyframe_step(x0, targets, scale=1.0, iters=8, outer=3)
    assert (targets.error(out) < 0.4 * targets.error(x0)).all()
    assert np.isfinite(out.numpy()).all()


@pytest.mark.parametrize("dense", [False, True])
def test_a_gauss_newton_correction_traces_as_one_graph(dense, monkeypatch):
    """No cumulative sum, scatter or host read in a correction: torch.compile sees one graph
    (the sampler's ``compile`` compiles it; Inductor's split-scan ``cumsum`` crashed on torch
    2.11 when an operand broadcast), the dense normal matrix's in-place block diagonal included."""
    _dense_normal_map(monkeypatch, dense)
    targets, x = _targets("t2m")
    torch._dynamo.reset()
    explained = torch._dynamo.explain(G.world_correction)(x, targets, 3)
    assert explained.graph_count == 1 and explained.graph_break_count == 0, explained.break_reasons
    ops = {str(node.target) for g in explained.graphs for node in g.graph.nodes if node.op == "call_function"}
    assert not any("cumsum" in o or "scatter" in o for o in ops), ops
