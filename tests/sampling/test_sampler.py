"""The sampling loop: golden checksum, guidance algebra, one forward per step, transition
guidance, baselines, input errors (tiny model, CPU, hash text encoder)."""
from __future__ import annotations

import math

import pytest
import torch

from diffkfc import ops
from diffkfc.diffusion import DDIMScheduler, NoiseSchedule
from diffkfc.model import Condition, Keyframes
from diffkfc.sampling import SampleSettings, Sampler, sample
from diffkfc.sampling import guidance as G

from ._helpers import D, Counting, encoder, keyframes, tiny_model

TEXTS = ["a person walks forward", "someone jumps up and down"]
LENGTHS = [24, 32]
N = 32
FRAMES = [[0, 12, 23], [5, 20, 31]]

# Golden full-loop checksum (STYLE item 8): tiny preset, feature_dim 215, torch.manual_seed(0)
# before construction, hash text encoder, DDIM 10 steps, kf_scale 2.5, text_scale 1.5,
# transition guidance x0 r=100, seeds [0, 1]; sum and sum of |x| of the normalised output,
# rounded to 3 decimals (compared at rel 1e-4 for BLAS differences). To regenerate after an intended change of the model, scheduler or
# sampler: run this test with DIFFKFC_PRINT_GOLDEN=1 and paste the printed values here.
GOLDEN = (-146.677, 5656.939)


def _settings(**kw):
    base = dict(sampler="ddim", steps=10, kf_scale=2.5, text_scale=1.0, tg_scale=0.0)
    base.update(kw)
    return SampleSettings(**base)


def test_golden_ddim10():
    import os

    model = tiny_model(0)
    kf = keyframes(2, N, FRAMES)
    st = SampleSettings(sampler="ddim", steps=10, kf_scale=2.5, text_scale=1.5, tg_scale=100.0, tg_mode="x0")
    res = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1])
    got = (round(float(res.features.double().sum()), 3), round(float(res.features.double().abs().sum()), 3))
    if os.environ.get("DIFFKFC_PRINT_GOLDEN"):
        print("GOLDEN =", got)
    assert torch.isfinite(res.features).all()
    assert (res.features[0, LENGTHS[0]:] == 0).all()
    assert GOLDEN[0] is not None, f"golden checksum not set; computed {got}"
    assert got == pytest.approx(GOLDEN, rel=1e-4, abs=2e-3), got  # float32 BLAS order may differ by machine


def test_plain_conditional_equals_model():
    """s = 1 and text scale 1: exactly the conditional model, one pass; the loop by hand agrees."""
    model = tiny_model(0)
    enc = encoder()
    kf = keyframes(2, N, FRAMES)
    st = _settings(kf_scale=1.0, text_scale=1.0)
    counted = Counting(model)
    res = Sampler(counted, text_encoder=enc).sample(TEXTS, LENGTHS, keyframes=kf, settings=st, seeds=[0, 1])
    assert counted.denoise_calls == [2] * 10 and counted.encode_calls == [2]
    # by hand: the same noise (each row's counter-based stream, draw 0), model.forward, scheduler.step
    from diffkfc.sampling.noise import row_normal, seed_keys

    sched = DDIMScheduler(NoiseSchedule())
    sched.set_timesteps(10)
    pad = torch.arange(N)[None] < torch.tensor(LENGTHS)[:, None]
    x = row_normal(seed_keys([0, 1], "cpu"), 0, N, D) * pad[..., None]
    emb = enc.encode(TEXTS)
    with torch.no_grad():
        for t in sched.timesteps:
            x0 = model(x, t.expand(2), emb, kf, pad)
            x = sched.step(x0, t, x).prev_sample * pad[..., None]
    torch.testing.assert_close(res.features, x, rtol=0, atol=0)


@pytest.mark.parametrize("kw", [
    dict(kf_scale=1.0, text_scale=1.0), dict(kf_scale=2.5), dict(text_scale=2.0), dict(kf_scale=2.5, text_scale=2.0),
    dict(kf_scale=2.5, tg_scale=100.0, tg_mode="x0"), dict(kf_scale=2.5, text_scale=2.0, tg_scale=100.0, tg_mode="exact"),
    dict(mode="inpaint", text_scale=2.0), dict(mode="grad", tg_mode="exact"), dict(mode="grad"),
])
def test_one_forward_per_step(kw):
    counted = Counting(tiny_model(0))
    st = _settings(**kw)
    Sampler(counted, text_encoder=encoder()).sample(TEXTS, LENGTHS, keyframes=keyframes(2, N, FRAMES), settings=st,
                                                    seeds=[0, 1])
    passes = G.plan_passes(st, True)
    assert len(counted.denoise_calls) == 10
    assert set(counted.denoise_calls) == {2 * len(passes)}
    # the keyframe encoder once per sample, all passes' rows in one call, not per step
    assert counted.encode_calls == [2 * len(passes)]


def test_guidance_formula():
    st = SampleSettings(kf_scale=2.5, text_scale=1.5)
    ck, c0, n0 = torch.tensor(3.0), torch.tensor(2.0), torch.tensor(1.0)
    got = G.combine({G.PASS_CK: ck, G.PASS_C0: c0, G.PASS_00: n0}, st)
    assert float(got) == pytest.approx(1.0 + 1.5 * (2 - 1) + 2.5 * (3 - 2))
    paper = G.combine({G.PASS_CK: ck, G.PASS_C0: c0}, SampleSettings(kf_scale=2.5))
    assert float(paper) == pytest.approx(2 + 2.5 * (3 - 2))
    assert G.plan_passes(SampleSettings(kf_scale=1.0), True) == (G.PASS_CK,)
    assert G.plan_passes(SampleSettings(kf_scale=2.0), False) == (G.PASS_C0,)
    assert G.plan_passes(SampleSettings(mode="inpaint", text_scale=2.0), True) == (G.PASS_C0, G.PASS_00)


def test_x0_coef_matches_scheduler():
    """``∂μ/∂x̂0`` and ``Σ`` of guidance.py agree with the schedulers (μ is affine in x̂0)."""
    from diffkfc.diffusion import DDPMScheduler

    sched_list = [("ddpm", DDPMScheduler(NoiseSchedule()), 0.0), ("ddim", DDIMScheduler(NoiseSchedule(), eta=0.5), 0.5)]
    for name, sched, eta in sched_list:
        sched.set_timesteps(20)
        acp = sched.schedule.alphas_cumprod
        ts = sched.timesteps.tolist()
        xt = torch.randn(1, 3, 2)
        for i in (0, 7, 19):
            t, tp = ts[i], ts[i + 1] if i + 1 < len(ts) else -1
            z = torch.zeros_like(xt)
            m1 = sched.step(torch.ones_like(xt), t, xt, noise=z).mean
            m0 = sched.step(torch.zeros_like(xt), t, xt, noise=z).mean
            coef = G.x0_mean_coef(acp, t, tp, name, eta)
            torch.testing.assert_close(m1 - m0, torch.full_like(xt, coef), rtol=1e-5, atol=1e-6)
            var = sched.step(torch.ones_like(xt), t, xt, noise=z).variance
            assert float(var.flatten()[0]) == pytest.approx(G.step_variance(acp, t, tp), rel=1e-6, abs=1e-9)


class GaussDenoiser(torch.nn.Module):
    """The exact x0-denoiser for data ~ N(0, I): x̂0 = √ᾱ_t · x_t (conditions ignored)."""

    def __init__(self):
        super().__init__()
        from diffkfc.model import model_config

        self.config = model_config("tiny", feature_dim=D)
        self.w = torch.nn.Parameter(torch.ones(()))
        self.register_buffer("acp", NoiseSchedule().alphas_cumprod.float())

    def encode_condition(self, text_emb, keyframes, pad_mask=None):
        b, n, _ = keyframes.values.shape
        return Condition(torch.zeros(b, n, 1), pad_mask, torch.zeros(b, 1))

    def denoise(self, x_t, t, cond, pad_mask=None):
        return self.w * self.acp[t].sqrt()[:, None, None] * x_t * pad_mask[..., None]


def _eq4(x, kf, st):
    idx, val = G.keyframe_targets(kf.feature_mask(), kf.values)
    return float(ops.dct_smoothness(x, idx, val, st.half_window, st.n_basis, torch.tensor(LENGTHS))[0].sum())


@pytest.mark.parametrize("tg_mode", ["x0", "exact"])
def test_transition_guidance_lowers_eq4(tg_mode):
    # An untrained network's x̂0 barely follows x_t, so guidance on x_t cannot show in its
    # output; the exact denoiser of Gaussian data has the x_t → x̂0 link of a trained model.
    model = GaussDenoiser()
    kf = keyframes(2, N, FRAMES)
    base = dict(sampler="ddpm", steps=50, kf_scale=1.0)
    off = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=SampleSettings(tg_scale=0.0, **base),
                 text_encoder=encoder(), seed=[0, 1])
    on_st = SampleSettings(tg_scale=100.0, tg_mode=tg_mode, **base)
    on = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=on_st, text_encoder=encoder(), seed=[0, 1])
    l_off, l_on = _eq4(off.features, kf, on_st), _eq4(on.features, kf, on_st)
    assert l_on < 0.9 * l_off, (l_on, l_off)


def test_paste_and_inpaint_exact_keyframes():
    model = tiny_model(0)
    kf = keyframes(2, N, FRAMES)
    fm = kf.feature_mask() & (torch.arange(N)[None] < torch.tensor(LENGTHS)[:, None])[..., None]
    for st in (_settings(paste_keyframes=True), _settings(mode="inpaint")):
        res = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1])
        torch.testing.assert_close(res.features[fm], kf.values[fm])
    res = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=_settings(), text_encoder=encoder(), seed=[0, 1])
    assert not torch.allclose(res.features[fm], kf.values[fm])  # off by default: K-Err measures the model


def test_grad_mode_moves_towards_keyframes():
    model = tiny_model(0)
    kf = keyframes(2, N, FRAMES)
    fm = kf.feature_mask() & (torch.arange(N)[None] < torch.tensor(LENGTHS)[:, None])[..., None]
    errs = []
    for scale in (0.0, 1e4):
        st = SampleSettings(sampler="ddpm", steps=50, mode="grad", grad_scale=scale)
        res = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1])
        errs.append(float((res.features[fm] - kf.values[fm]).pow(2).mean()))
    assert errs[1] < errs[0], errs


def test_body_part_editing_keeps_lower_body():
    from diffkfc.data.keyframe_masks import body_part_mask
    from diffkfc.sampling.references import body_part_keyframes

    ref = torch.randn(2, N, D)
    kf = body_part_keyframes(ref, LENGTHS, "deepmimic", keep="lower")
    assert kf.per_feature
    res = sample(tiny_model(0), TEXTS, LENGTHS, keyframes=kf, settings=_settings(paste_keyframes=True),
                 text_encoder=encoder(), seed=[0, 1])
    lower = body_part_mask("deepmimic", "lower")
    torch.testing.assert_close(res.features[0, : LENGTHS[0]][:, lower], ref[0, : LENGTHS[0]][:, lower])


def test_row_noise_is_batch_invariant():
    model = tiny_model(0)
    st = SampleSettings(sampler="ddpm", steps=10, kf_scale=2.5, tg_scale=100.0)
    kf = keyframes(2, N, FRAMES)
    both = sample(model, TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[5, 6])
    kf1 = Keyframes(kf.mask[1:, :], kf.values[1:, :])
    alone = sample(model, TEXTS[1:], LENGTHS[1:], keyframes=kf1, settings=st, text_encoder=encoder(), seed=[6])
    torch.testing.assert_close(alone.features[0], both.features[1], rtol=1e-4, atol=1e-5)


def test_history_and_denormalised():
    mean, std = torch.full((D,), 0.5), torch.full((D,), 2.0)
    res = sample(tiny_model(0), TEXTS, LENGTHS, settings=_settings(return_history=True), text_encoder=encoder(),
                 seed=0, mean=mean, std=std)
    assert len(res.history) == 10 and res.timesteps[0] > res.timesteps[-1]
    pad = res.pad_mask[..., None]
    torch.testing.assert_close(res.features_raw, (res.features * 2 + 0.5) * pad)


@pytest.mark.parametrize("texts, lengths, kf, match", [
    (["walk", "run"], [24, 40], "beyond", "beyond its length"),
    (["walk", ""], [24, 32], None, r"texts\[1\] is empty"),
    (["walk", "run"], [24, -3], None, r"lengths\[1\] must be >= 1"),
    (["walk"], [24, 32], None, "texts has 1 entries"),
    (["walk", "run"], [24, 32], "dim", "feature size"),
])
def test_bad_input(texts, lengths, kf, match):
    counted = Counting(tiny_model(0))
    if kf == "beyond":
        kf = keyframes(2, 40, [[0, 30], [1]])
    elif kf == "dim":
        kf = keyframes(2, 32, [[0], [1]], d=D + 1)
    with pytest.raises(ValueError, match=match):
        Sampler(counted, text_encoder=encoder()).sample(texts, lengths, keyframes=kf, settings=_settings(), seeds=0)
    assert counted.denoise_calls == [] and counted.encode_calls == []


def test_nan_keyframes_rejected():
    values = torch.randn(1, 10, D)
    values[0, 3, 5] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        Keyframes.from_indices(torch.tensor([[3]]), values)


def test_settings_errors():
    with pytest.raises(ValueError, match="sampler"):
        SampleSettings(sampler="euler")
    with pytest.raises(ValueError, match="kf_scale"):
        SampleSettings(kf_scale=float("nan"))
    with pytest.raises(ValueError, match="tg_mode"):
        SampleSettings(tg_mode="full")


def test_row_noise_independent_of_padding_and_batch():
    """A row's counter-based noise on frames [0, length) does not depend on N or the batch."""
    from diffkfc.sampling.noise import philox4x32, row_normal, seed_keys

    words = philox4x32(*[torch.tensor([v]) for v in (0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344,
                                                       0xa4093822, 0x299f31d0)])
    assert [int(w) for w in words] == [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]  # Random123 KAT
    big = row_normal(seed_keys([7, 2**40 + 3, 9], "cpu"), 5, 40, D)
    small = row_normal(seed_keys([2**40 + 3], "cpu"), 5, 17, D)
    assert torch.equal(small[0], big[1, :17])
    assert not torch.equal(row_normal(seed_keys([7], "cpu"), 6, 17, D)[0], big[0, :17])  # a new draw
    z = row_normal(seed_keys(list(range(16)), "cpu"), 0, 64, D)
    assert abs(float(z.mean())) < 0.01 and abs(float(z.std()) - 1.0) < 0.01


def test_bf16_precision_close_to_fp32():
    """precision="bf16": the network under bf16 autocast, x_t and the scheduler in float32;
    a bf16-cast model samples too."""
    kf = keyframes(2, N, FRAMES)
    st = SampleSettings(sampler="ddim", steps=5, kf_scale=2.5, tg_scale=100.0)
    ref = sample(tiny_model(0), TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1],
                 precision="fp32")
    amp = sample(tiny_model(0), TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1],
                 precision="bf16")
    assert amp.features.dtype == torch.float32
    rel = float((amp.features - ref.features).norm() / ref.features.norm())
    assert rel < 0.05, rel
    true = sample(tiny_model(0), TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1],
                  precision="bf16-true")
    assert true.features.dtype == torch.float32
    rel = float((true.features - ref.features).norm() / ref.features.norm())
    assert rel < 0.05, rel
    cast = sample(tiny_model(0).to(torch.bfloat16), TEXTS, LENGTHS, keyframes=kf, settings=st, text_encoder=encoder(),
                  seed=[0, 1], precision="fp32")
    assert cast.features.dtype == torch.float32 and torch.isfinite(cast.features).all()
    with pytest.raises(ValueError, match="precision"):
        sample(tiny_model(0), TEXTS, LENGTHS, settings=st, text_encoder=encoder(), seed=0, precision="fp16")


def test_bf16_true_samples_through_padded_linears(monkeypatch):
    """On CUDA the odd-sized products (263 features) go through padded_linear on the bf16
    copy the sampler makes in inference mode; here forced on the CPU: the same motion as
    the plain products (on the H200 of 2026-12-17 this path raised for every sample)."""
    import diffkfc.model.diffkfc as net_mod
    from diffkfc.model.layers import padded_linear

    kf = keyframes(2, N, FRAMES)
    st = SampleSettings(sampler="ddim", steps=3, kf_scale=2.5, tg_scale=100.0)
    kw = dict(keyframes=kf, settings=st, text_encoder=encoder(), seed=[0, 1], precision="bf16-true")
    plain = sample(tiny_model(0), TEXTS, LENGTHS, **kw)
    monkeypatch.setattr(net_mod, "aligned_linear", padded_linear)
    padded = sample(tiny_model(0), TEXTS, LENGTHS, **kw)
    torch.testing.assert_close(padded.features, plain.features, rtol=0, atol=2e-2)


def test_bf16_true_copy_follows_the_weights_and_compile_matches():
    """precision="bf16-true" runs a bf16 copy of the weights: the user's model stays fp32, and
    a change of its weights (an optimiser step, load_state_dict) is seen by the next call;
    compile= runs the denoiser through torch.compile with the same result."""
    from diffkfc.sampling import Sampler

    model = tiny_model(0)
    sampler = Sampler(model, text_encoder=encoder(), precision="bf16-true")
    st = SampleSettings(sampler="ddim", steps=3)
    first = sampler.sample(TEXTS, LENGTHS, settings=st, seeds=[0, 1]).features
    assert all(p.dtype == torch.float32 for p in model.parameters())
    again = sampler.sample(TEXTS, LENGTHS, settings=st, seeds=[0, 1]).features
    torch.testing.assert_close(again, first, rtol=0, atol=0)
    copy_before = sampler._network("bf16-true")
    with torch.no_grad():
        model.head.bias.add_(1.0)
    moved = sampler.sample(TEXTS, LENGTHS, settings=st, seeds=[0, 1]).features
    assert sampler._network("bf16-true") is not copy_before
    assert not torch.allclose(moved, first)
    fresh = Sampler(model, text_encoder=encoder(), precision="bf16-true").sample(TEXTS, LENGTHS, settings=st,
                                                                              seeds=[0, 1]).features
    torch.testing.assert_close(moved, fresh, rtol=0, atol=0)
    compiled = Sampler(model, text_encoder=encoder(), precision="fp32", compile="aot_eager")
    eager = Sampler(model, text_encoder=encoder(), precision="fp32")
    torch.testing.assert_close(compiled.sample(TEXTS, LENGTHS, settings=st, seeds=[0, 1]).features,
                               eager.sample(TEXTS, LENGTHS, settings=st, seeds=[0, 1]).features, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="compile"):
        Sampler(model, compile=3)
    with torch.inference_mode():  # a model made of inference tensors (no version counters)
        frozen = tiny_model(0)
    out = Sampler(frozen, text_encoder=encoder(), precision="bf16-true").sample(TEXTS, LENGTHS, settings=st,
                                                                               seeds=[0, 1]).features
    torch.testing.assert_close(out, first, rtol=0, atol=0)


def test_scheduler_is_made_once_per_settings():
    """The scheduler tables are built once per (sampler, eta, steps), not at every call, and
    a kept scheduler gives the same samples as a fresh one."""
    s = Sampler(tiny_model(0), text_encoder=encoder())
    st = _settings(kf_scale=2.5)
    first = s._scheduler(st)
    assert s._scheduler(st.replace(kf_scale=1.0)) is first  # guidance does not change the scheduler
    assert s._scheduler(st.replace(steps=7)) is not first
    assert s._scheduler(st.replace(eta=0.5)) is not first
    kf = keyframes(2, N, FRAMES)
    a = s.sample(TEXTS, LENGTHS, keyframes=kf, settings=st, seeds=[0, 1]).features
    b = s.sample(TEXTS, LENGTHS, keyframes=kf, settings=st, seeds=[0, 1]).features
    c = Sampler(tiny_model(0), text_encoder=encoder()).sample(TEXTS, LENGTHS, keyframes=kf, settings=st,
                                                               seeds=[0, 1]).features
    assert torch.equal(a, b) and torch.equal(a, c)


def test_compile_mode_from_the_environment(monkeypatch):
    """DIFFKFC_COMPILE_MODE picks Inductor's mode; a mode with CUDA graphs (which would nest
    in the recorded loop) or a misspelt one is refused, naming the variable."""
    model = tiny_model(0)
    monkeypatch.setenv("DIFFKFC_COMPILE_MODE", "reduce-overhead")
    with pytest.raises(ValueError, match="DIFFKFC_COMPILE_MODE"):
        Sampler(model, text_encoder=encoder(), compile=True)._denoiser(model)
    seen = {}
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: seen.update(kw) or fn)
    monkeypatch.setenv("DIFFKFC_COMPILE_MODE", "max-autotune-no-cudagraphs")
    Sampler(model, text_encoder=encoder(), compile=True)._denoiser(model)
    assert seen == {"backend": "inductor", "mode": "max-autotune-no-cudagraphs"}
    seen.clear()
    Sampler(model, text_encoder=encoder(), compile="aot_eager")._denoiser(model)  # a mode is Inductor's only
    assert seen == {"backend": "aot_eager"}
