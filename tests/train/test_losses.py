import time
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from diffkfc.diffusion import NoiseSchedule
from diffkfc.training.losses import LossWeights, training_loss
from diffkfc.model import DiffKFC, HashEncoder, Keyframes, model_config

SCHEDULE = NoiseSchedule(1000)


def _batch(b=4, n=24, f=12, lengths=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor(lengths if lengths is not None else [n - 3 * i for i in range(b)])
    mask = torch.arange(n)[None] < lengths[:, None]
    feats = torch.randn(b, n, f, generator=g) * mask[..., None]
    return SimpleNamespace(features=feats, lengths=lengths, mask=mask, texts=[f"t{i}" for i in range(b)])


class Recorder(nn.Module):
    """Returns ``fn(inputs)`` and records what the loss passed in."""

    def __init__(self, fn=None):
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(()))
        self.fn = fn
        self.calls = []

    def forward(self, x_t, t, text_emb, keyframes, pad):
        self.calls.append(SimpleNamespace(x_t=x_t, t=t, text=text_emb, keyframes=keyframes, pad=pad))
        out = self.fn(x_t, keyframes, pad) if self.fn else torch.zeros_like(x_t)
        return out + self.delta


NO_DROP = dict(keyframe_drop=0.0, text_drop=0.0, weights=LossWeights.simple_only())


def test_eq3_ignores_keyframes_and_padding():
    batch = _batch()
    x0 = batch.features
    kf = Keyframes.from_indices(torch.tensor([[0, 5], [3, -1], [1, 2], [7, -1]]), x0)

    def pred(x_t, keyframes, pad):  # exact on targets, garbage on keyframes and padding
        garbage = keyframes.feature_mask() | ~pad[..., None]
        return torch.where(garbage, torch.full_like(x0, 1e3), x0)

    loss, terms = training_loss(Recorder(pred), batch, torch.zeros(4, 8), SCHEDULE, keyframes=kf, **NO_DROP)
    assert terms["simple"] == 0.0 and float(loss.detach()) == 0.0
    off = lambda x_t, k, pad: torch.where(k.feature_mask(), x0, x0 + 2.0)  # noqa: E731
    _, terms = training_loss(Recorder(off), batch, torch.zeros(4, 8), SCHEDULE, keyframes=kf, **NO_DROP)
    assert terms["simple"] == pytest.approx(4.0)  # mean over real non-keyframe entries


def test_eq3_per_feature_mask():
    batch = _batch()
    x0 = batch.features
    fmask = torch.zeros(x0.shape, dtype=torch.bool)
    fmask[..., :6] = True  # half the features given on every frame
    kf = Keyframes(fmask, x0)
    pred = lambda x_t, k, pad: torch.where(fmask, x0 + 10.0, x0 + 1.0)  # noqa: E731
    _, terms = training_loss(Recorder(pred), batch, torch.zeros(4, 8), SCHEDULE, keyframes=kf, **NO_DROP)
    assert terms["simple"] == pytest.approx(1.0)


def test_sampled_keyframes_and_timesteps():
    pytest.importorskip("diffkfc.data.keyframe_masks")
    b = 400
    batch = _batch(b=b, n=60, f=4, lengths=[20 + (i % 41) for i in range(b)])
    rec = Recorder()
    training_loss(rec, batch, torch.zeros(b, 8), SCHEDULE, generator=torch.Generator().manual_seed(0), **NO_DROP)
    call = rec.calls[0]
    counts = call.keyframes.count()
    want = torch.clamp((0.05 * batch.lengths.float() + 0.5).floor(), min=1).long()
    assert torch.equal(counts, want)
    assert not (call.keyframes.mask & ~batch.mask).any()  # keyframes inside the real frames
    t = call.t
    assert t.dtype == torch.int64 and int(t.min()) >= 0 and int(t.max()) < 1000
    assert int(t.min()) < 50 and int(t.max()) > 950


def test_condition_dropout():
    b = 4000
    batch = _batch(b=b, n=6, f=2, lengths=[6] * b)
    kf = Keyframes(torch.ones(b, 6, dtype=torch.bool), batch.features)
    text = torch.randn(b, 8)
    for kd, td in ((0.0, 0.0), (1.0, 1.0), (0.1, 0.1), (0.5, 0.5)):
        rec = Recorder()
        training_loss(rec, batch, text, SCHEDULE, keyframes=kf, keyframe_drop=kd, text_drop=td,
                      weights=LossWeights.simple_only(), generator=torch.Generator().manual_seed(1))
        call = rec.calls[0]
        kf_dropped = ~call.keyframes.mask.any(-1)
        txt_dropped = (call.text == 0).all(-1)
        assert torch.equal(call.text[~txt_dropped], text[~txt_dropped])  # kept rows untouched
        assert abs(kf_dropped.float().mean().item() - kd) < 0.03
        assert abs(txt_dropped.float().mean().item() - td) < 0.03
        # independent: P(both dropped) = kd * td
        assert abs((kf_dropped & txt_dropped).float().mean().item() - kd * td) < 0.03


def test_reproducible_with_generator():
    batch = _batch()
    model = DiffKFC(model_config("tiny", feature_dim=12, text_dim=8))
    text = torch.randn(4, 8)
    a = training_loss(model, batch, text, SCHEDULE, weights=LossWeights.simple_only(),
                      keyframes=Keyframes.empty(4, 24, 12), generator=torch.Generator().manual_seed(5))[0]
    b = training_loss(model, batch, text, SCHEDULE, weights=LossWeights.simple_only(),
                      keyframes=Keyframes.empty(4, 24, 12), generator=torch.Generator().manual_seed(5))[0]
    assert float(a.detach()) == float(b.detach())


def test_kinematic_losses_on_a_real_skeleton():
    features = pytest.importorskip("diffkfc.data.features")
    from diffkfc.data.skeleton import get_skeleton

    sk = get_skeleton("deepmimic")
    rng = torch.Generator().manual_seed(0)
    # a smooth synthetic walk-ish motion: rest pose + slow sinusoidal joint offsets + forward drift
    rest = torch.zeros(sk.num_joints, 3, dtype=torch.float64)
    for j, p in enumerate(sk.parents):
        if p >= 0:
            rest[j] = rest[p] + torch.tensor(sk.offsets[j], dtype=torch.float64)
    rest[:, 1] -= rest[:, 1].min()
    T = 31
    time_ = torch.arange(T, dtype=torch.float64)[:, None, None] / 20
    wiggle = 0.03 * torch.sin(2 * time_ + torch.randn(1, sk.num_joints, 3, generator=rng, dtype=torch.float64))
    drift = torch.stack([0.02 * time_[..., 0] * 20, 0 * time_[..., 0], 0 * time_[..., 0]], -1)
    pos = (rest[None] + wiggle + drift).numpy()
    feats = torch.from_numpy(features.positions_to_features(pos, sk)).float()  # [30, F]
    mean, std = feats.mean(0), feats.std(0).clamp(min=1e-3)
    x0 = ((feats - mean) / std)[None].repeat(2, 1, 1)
    n, f = x0.shape[1:]
    lengths = torch.tensor([n, n - 6])
    mask = torch.arange(n)[None] < lengths[:, None]
    batch = SimpleNamespace(features=x0 * mask[..., None], lengths=lengths, mask=mask, texts=["", ""])
    kf = Keyframes.from_indices(torch.tensor([[0, 10], [4, -1]]), batch.features)
    kw = dict(skeleton=sk, mean=mean, std=std, keyframes=kf, keyframe_drop=0.0, text_drop=0.0)

    # exact prediction: position and velocity terms vanish, the foot term is GT foot motion under contact
    _, terms = training_loss(Recorder(lambda x_t, k, pad: batch.features), batch, torch.zeros(2, 8), SCHEDULE, **kw)
    assert terms["simple"] == 0.0 and terms["pos"] == 0.0 and terms["vel"] == 0.0
    assert terms["foot"] < 0.002 / 3  # contact label = squared foot displacement < 0.002 per frame

    # kinematic gradients reach only the non-keyframe entries (keyframes are put back before FK)
    delta2 = (0.1 * torch.randn(x0.shape, generator=rng)).requires_grad_(True)
    loss, terms = training_loss(Recorder(lambda x_t, k, pad: batch.features + delta2), batch, torch.zeros(2, 8),
                                SCHEDULE, weights=LossWeights(simple=0.0), **kw)
    assert terms["pos"] > 0 and terms["vel"] > 0
    (grad,) = torch.autograd.grad(loss, delta2)
    assert (grad[kf.feature_mask()] == 0).all()
    assert (grad[~mask] == 0).all()
    assert grad[~kf.feature_mask() & mask[..., None]].abs().sum() > 0

    with pytest.raises(ValueError, match="skeleton"):
        training_loss(Recorder(), batch, torch.zeros(2, 8), SCHEDULE)


def test_bf16_autocast_loss():
    batch = _batch()
    model = DiffKFC(model_config("tiny", feature_dim=12, text_dim=8))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = training_loss(model, batch, torch.randn(4, 8), SCHEDULE, weights=LossWeights.simple_only(),
                                keyframes=Keyframes.empty(4, 24, 12), generator=torch.Generator().manual_seed(0))
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()


def test_tiny_overfits_one_batch():
    torch.manual_seed(0)
    b, n, f = 4, 24, 12
    lengths = torch.tensor([24, 20, 16, 12])
    mask = torch.arange(n)[None] < lengths[:, None]
    phase = torch.linspace(0, 3, n)[None, :, None] * torch.arange(1, f + 1)[None, None] * 0.7
    x0 = torch.sin(phase + torch.arange(b)[:, None, None]) * mask[..., None]
    batch = SimpleNamespace(features=x0, lengths=lengths, mask=mask, texts=["walk", "run", "jump", "spin"])
    text = HashEncoder().encode(batch.texts)
    model = DiffKFC(model_config("tiny", feature_dim=f))
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    kf = Keyframes.from_indices(torch.tensor([[3], [9], [0], [11]]), x0)  # data-module independent
    hist = []
    start = time.perf_counter()
    for _ in range(300):
        loss, terms = training_loss(model, batch, text, SCHEDULE, weights=LossWeights.simple_only(), keyframes=kf,
                                    generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        hist.append(terms["simple"])
    first, last = sum(hist[:20]) / 20, sum(hist[-20:]) / 20
    print(f"overfit: {first:.4f} -> {last:.4f} ({first / last:.0f}x) in {time.perf_counter() - start:.1f}s")
    assert first / last >= 10


def test_draws_then_loss_is_training_loss():
    """training_loss = draw_training_inputs (every random draw, eager) + loss_from_draws (the
    pure tensor part that --compile traces): same draws from the same generator, same loss."""
    from diffkfc.training.losses import draw_training_inputs, loss_from_draws

    batch = _batch()
    model = DiffKFC(model_config("tiny", feature_dim=12, text_dim=8))
    text = torch.randn(4, 8)
    kw = dict(keyframe_drop=0.5, text_drop=0.5)
    want, want_terms = training_loss(model, batch, text, SCHEDULE, weights=LossWeights.simple_only(),
                                     generator=torch.Generator().manual_seed(3), **kw)
    draws = draw_training_inputs(batch, SCHEDULE, generator=torch.Generator().manual_seed(3), **kw)
    assert draws.keep_placement is None and draws.t.shape == (4,) and draws.noise.shape == batch.features.shape
    assert bool((draws.keyframes.frame_mask() & ~batch.mask).any()) is False  # keyframes on real frames only
    got, got_terms = loss_from_draws(model, batch.features, batch.mask, text, draws, SCHEDULE,
                                     weights=LossWeights.simple_only())
    assert float(got) == float(want)
    assert set(got_terms) == set(want_terms)
    # a caller's loss_fn is what runs
    seen = []

    def spy(*args, **kwargs):
        seen.append(args[4])
        return loss_from_draws(*args, **kwargs)

    again, _ = training_loss(model, batch, text, SCHEDULE, weights=LossWeights.simple_only(),
                             generator=torch.Generator().manual_seed(3), loss_fn=spy, **kw)
    assert len(seen) == 1 and torch.equal(seen[0].t, draws.t) and float(again) == float(want)


def test_compiled_loss_falls_back_to_the_network_when_the_compiler_fails_on_the_loss():
    """A compiler failure on the whole loss (as Inductor's Triton code generation of torch 2.11
    on an H200) leaves a warning and the network compiled alone: the same loss as eager."""
    from diffkfc.data import get_skeleton
    from diffkfc.training.losses import CompiledLoss, compile_loss, draw_training_inputs, loss_from_draws

    graphs = []

    def picky(gm, example_inputs):  # fails on graphs with the kinematic losses' root integration
        ops = {str(n.target) for n in gm.graph.nodes if n.op in ("call_function", "call_method")}
        graphs.append(ops)
        if any("cumsum" in o for o in ops):
            raise RuntimeError("code generation failed")
        return gm.forward

    torch._dynamo.reset()
    sk = get_skeleton("deepmimic")
    f = sk.feature_size
    batch = _batch(b=2, n=16, f=f)
    batch.features = batch.features * 0.1
    model = DiffKFC(model_config("tiny", feature_dim=f, text_dim=8))
    text = torch.randn(2, 8)
    kw = dict(skeleton=sk, mean=torch.zeros(f), std=torch.ones(f), weights=LossWeights())
    draws = draw_training_inputs(batch, SCHEDULE, generator=torch.Generator().manual_seed(1), keyframe_drop=0.0,
                                 text_drop=0.0)
    want, _ = loss_from_draws(model, batch.features, batch.mask, text, draws, SCHEDULE, **kw)
    loss_fn = compile_loss(picky)
    assert isinstance(loss_fn, CompiledLoss) and loss_fn.fallback is None
    with pytest.warns(RuntimeWarning, match="compiling the network alone"):
        got, _ = loss_fn(model, batch.features, batch.mask, text, draws, SCHEDULE, **kw)
    assert loss_fn.fallback and "code generation failed" in loss_fn.fallback
    torch.testing.assert_close(got, want)
    n = len(graphs)
    again, _ = loss_fn(model, batch.features, batch.mask, text, draws, SCHEDULE, **kw)  # no second try
    torch.testing.assert_close(again, want)
    assert len(graphs) == n and not any("cumsum" in o for g in graphs[1:] for o in g)
    torch._dynamo.reset()


def test_index_constant_is_not_cached_from_inside_a_compiled_graph():
    """``_index_on`` under ``torch.compile`` makes the index inside the graph, uncached: a
    cached tensor made there is a graph output, which CUDA graphs (``reduce-overhead``)
    overwrite on the next replay (the compiled training step failed so on an H200)."""
    from diffkfc.training import losses

    values = (3, 1, 4, 1, 5, 9, 2, 6)  # a key no other test uses
    key = (values, torch.device("cpu"))
    losses._INDEX_CACHE.pop(key, None)
    x = torch.arange(10.0)
    f = torch.compile(lambda t: t.index_select(0, losses._index_on(values, t.device)), backend="eager", fullgraph=True)
    assert torch.equal(f(x), x[list(values)])
    assert key not in losses._INDEX_CACHE
    assert torch.equal(losses._index_on(values, x.device), torch.tensor(values))  # eager: cached
    assert key in losses._INDEX_CACHE


def test_compiled_loss_takes_every_length_after_the_second_in_one_graph():
    """With dynamic lengths (``dynamic=None``: automatic after the first recompile) the whole
    loss compiles twice for four padded lengths, not four times: the global DMA block passes
    a constant span (``ops.GLOBAL_SPAN``), which the kernels clamp at run time, where
    ``window = N - 1`` made every length a graph of its own (kinematic terms and placed
    keyframes included: the training step's full loss)."""
    from torch._dynamo.utils import counters

    from diffkfc.data import MotionBatch, get_skeleton
    from diffkfc.training.losses import loss_from_draws, training_draws

    torch._dynamo.reset()
    counters.clear()
    sk = get_skeleton("t2m")
    model = DiffKFC(model_config("tiny", feature_dim=sk.feature_size, text_encoder="hash"))
    mean, std = torch.zeros(sk.feature_size), torch.ones(sk.feature_size)
    f = torch.compile(loss_from_draws, backend="aot_eager", dynamic=None)
    eager_and_compiled = []
    for n in (32, 48, 64, 96):
        lengths = torch.tensor([n, n - 7])
        batch = MotionBatch(torch.randn(2, n, sk.feature_size) * 0.1, lengths, torch.arange(n)[None] < lengths[:, None],
                            ["a", "b"], ["", ""])
        text = torch.randn(2, model.config.text_dim)
        x0, pad, draws = training_draws(model, batch, text, SCHEDULE, skeleton=sk, mean=mean, std=std,
                                        generator=torch.Generator().manual_seed(n))
        kw = dict(skeleton=sk, mean=mean, std=std, weights=LossWeights())
        got, _ = f(model, x0, pad, text, draws, SCHEDULE, **kw)
        want, _ = loss_from_draws(model, x0, pad, text, draws, SCHEDULE, **kw)
        eager_and_compiled.append((float(want), float(got)))
    assert counters["stats"]["unique_graphs"] == 2, dict(counters["stats"])
    for want, got in eager_and_compiled:
        assert abs(got - want) <= 1e-5 * max(1.0, abs(want))
    torch._dynamo.reset()


def test_compile_options_turn_off_mix_order_reductions_under_the_callers_settings():
    from torch._inductor import config as inductor_config

    from diffkfc.training.losses import CompiledLoss, compile_options

    has = hasattr(inductor_config.triton, "mix_order_reduction")
    off = {"triton.mix_order_reduction": False} if has else {}
    assert compile_options("aot_eager", "reduce-overhead") == {"mode": "reduce-overhead"}
    assert compile_options("aot_eager") == {}
    got = compile_options("inductor", "reduce-overhead")
    assert got == ({"options": {"triton.cudagraphs": True, **off}} if has else {"mode": "reduce-overhead"})
    if has:  # the caller's settings win
        assert compile_options("inductor", "", {"triton.mix_order_reduction": True}) == {
            "options": {"triton.mix_order_reduction": True}}
        assert CompiledLoss("inductor")._kw["options"] == off


@pytest.mark.parametrize("max_frames,bucket,offset", [(196, 32, 2), (196, 16, 2), (120, 32, 0), (31, 32, 2), (64, 1, 2)])
def test_padded_length_count_bounds_the_lengths_collate_gives(max_frames, bucket, offset):
    """Every length 1..max_frames padded as collate_motions pads it: at most padded_length_count
    distinct lengths (the static compile's recompile limit comes from it), and for the t2m
    bucket of 32 exactly the lengths a run sees, 30 (padded to 30) to 196."""
    from diffkfc.data.humanml3d import bucket_length
    from diffkfc.training.losses import padded_length_count

    got = {bucket_length(n, bucket, offset, max_frames) for n in range(1, max_frames + 1)}
    assert len(got) <= padded_length_count(max_frames, bucket, offset) <= len(got) + 1
    if (max_frames, bucket, offset) == (196, 32, 2):
        assert sorted(got) == [30, 62, 94, 126, 158, 190, 196]
    with pytest.raises(ValueError, match="bucket must be >= 1"):
        padded_length_count(max_frames, 0)


def test_compile_dynamic_maps_the_shape_setting():
    from diffkfc.training.losses import compile_dynamic

    assert compile_dynamic("auto", 32) is None and compile_dynamic("auto", 0) is True
    assert compile_dynamic("static", 32) is False and compile_dynamic("dynamic", 32) is True
    with pytest.raises(ValueError, match="shapes must be"):
        compile_dynamic("fixed", 32)


def test_raise_recompile_limit_raises_and_never_lowers():
    """Past Dynamo's recompile limit (8) a ``dynamic=False`` function runs eagerly, so a static
    compile of more lengths than that would train (or time) eager code past the eighth."""
    import torch._dynamo.config as dynamo_config

    from diffkfc.training.losses import raise_recompile_limit

    name = "recompile_limit" if hasattr(dynamo_config, "recompile_limit") else "cache_size_limit"
    saved = getattr(dynamo_config, name)
    try:
        setattr(dynamo_config, name, 8)
        raise_recompile_limit(12)
        assert getattr(dynamo_config, name) == 12
        setattr(dynamo_config, name, 64)
        raise_recompile_limit(12)
        assert getattr(dynamo_config, name) == 64
    finally:
        setattr(dynamo_config, name, saved)
