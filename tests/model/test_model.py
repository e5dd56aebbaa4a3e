import dataclasses
import inspect
import json

import pytest
import torch

import diffkfc.model.layers as layers
import diffkfc.ops as ops
from diffkfc.ops.choice import forced_backend
from diffkfc.testing import backends_for
from diffkfc.model import PRESETS, Condition, DiffKFC, Keyframes, ModelConfig, model_config

from ._helpers import D, inputs, tiny_model

# measured, and written in diffkfc/model/config.py's docstring
PARAMS = {"paper": 45_404_935, "small": 6_031_879, "tiny": 82_983}


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_preset_parameter_counts(preset):
    n = DiffKFC(model_config(preset)).num_parameters()
    print(f"{preset}: {n:,} parameters")
    assert n == PARAMS[preset]


def test_paper_forward_shapes():
    torch.manual_seed(0)
    cfg = model_config("paper")
    assert (cfg.d_model, cfg.num_heads, cfg.ffn_dim, cfg.encoder_layers, cfg.decoder_layers) == (512, 8, 1024, 8, 8)
    assert cfg.windows == (2, 2, 4, 4, 6, 6, 8, -1)
    model = DiffKFC(cfg).eval()
    b, n, d = 2, 196, 263
    x = torch.randn(b, n, d)
    pad = torch.ones(b, n, dtype=torch.bool)
    pad[1, 120:] = False
    kf = Keyframes.from_indices(torch.tensor([[0, 98, 195], [5, 60, -1]]), torch.randn(b, n, d))
    with torch.no_grad():
        cond = model.encode_condition(torch.randn(b, cfg.text_dim), kf, pad)
        out = model.denoise(x, torch.tensor([3, 999]), cond, pad)
    assert cond.memory.shape == (b, n, 512) and cond.text.shape == (b, 512) and cond.memory_mask.shape == (b, n)
    assert out.shape == (b, n, d) and torch.isfinite(out).all()
    assert (out[1, 120:] == 0).all()
    print(f"paper: {model.num_parameters():,} parameters")


def test_clip_text_dim_follows_encoder():
    cfg = model_config("paper", text_encoder="clip")
    assert cfg.text_dim == 512
    assert model_config("paper").text_dim == 384


def test_config_json_round_trip_and_validation():
    for cfg in PRESETS.values():
        again = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg
    with pytest.raises(ValueError, match="windows"):
        model_config("tiny", encoder_layers=3)
    with pytest.raises(ValueError, match="unknown keys"):
        ModelConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="divisible"):
        model_config("tiny", num_heads=3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        PRESETS["tiny"].d_model = 3  # type: ignore[misc]
    with pytest.raises(TypeError):
        ModelConfig(263)  # keyword-only


def test_encoder_never_sees_t():
    assert "t" not in inspect.signature(DiffKFC.encode_condition).parameters
    model = tiny_model()
    x, _, text, kf, pad = inputs(model)
    seen = []
    handle = model.encoder.register_forward_hook(lambda mod, args, out: seen.append(out.detach().clone()))
    with torch.no_grad():
        out1 = model(x, torch.full((3,), 10), text, kf, pad)
        out2 = model(x, torch.full((3,), 900), text, kf, pad)
        cond = model.encode_condition(text, kf, pad)
        out3 = model.denoise(x, torch.full((3,), 900), cond, pad)
    handle.remove()
    assert len(seen) == 3
    assert torch.equal(seen[0], seen[1]) and torch.equal(seen[0], seen[2])  # same Condition whatever t
    assert not torch.allclose(out1, out2)  # t changes the decoder's output only
    assert torch.allclose(out2, out3)  # forward = encode_condition + denoise


def test_condition_cat_and_index():
    model = tiny_model()
    x, t, text, kf, pad = inputs(model)
    with torch.no_grad():
        cond = model.encode_condition(text, kf, pad)
        both = Condition.cat(cond, cond)
        out = model.denoise(torch.cat([x, x]), torch.cat([t, t]), both, torch.cat([pad, pad]))
        ref = model.denoise(x, t, cond, pad)
    assert both.batch_size == 6
    torch.testing.assert_close(out[:3], ref)
    torch.testing.assert_close(out[3:], ref)
    torch.testing.assert_close(cond[1:2].memory, cond.memory[1:2])


def test_per_frame_and_per_feature_masks():
    model = tiny_model()
    x, t, text, kf, pad = inputs(model)
    full = Keyframes(kf.feature_mask().clone(), kf.values)
    with torch.no_grad():
        a = model(x, t, text, kf, pad)
        b = model(x, t, text, full, pad)
        assert torch.equal(a, b)  # a per-frame mask is the per-feature mask with all features set
        part = kf.feature_mask().clone()
        part[..., : D // 2] = False  # only the second half of the features of the keyframes
        c = model(x, t, text, Keyframes(part, kf.values), pad)
        lower = torch.zeros_like(part)
        lower[..., :3] = True  # three features on every frame (body-part editing)
        d = model(x, t, text, Keyframes(lower, kf.values), pad)
    assert torch.isfinite(c).all() and torch.isfinite(d).all()
    assert not torch.allclose(a, c) and not torch.allclose(a, d)


def test_only_given_keyframe_values_matter():
    model = tiny_model()
    x, t, text, kf, pad = inputs(model)
    other = torch.where(kf.feature_mask(), kf.values, torch.full_like(kf.values, float("nan")))
    moved = torch.where(kf.feature_mask(), kf.values + 1.0, kf.values)
    with torch.no_grad():
        a = model(x, t, text, kf, pad)
        b = model(x, t, text, Keyframes(kf.mask, other), pad)
        c = model(x, t, text, Keyframes(kf.mask, moved), pad)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_padding_does_not_leak():
    model = tiny_model()
    n, lengths = 16, [16, 9, 5]
    x, t, text, kf, pad = inputs(model, n=n, lengths=lengths)
    g = torch.Generator().manual_seed(5)
    garbage_x = torch.where(pad[..., None], x, 100 * torch.randn(x.shape, generator=g))
    kmask = kf.mask | ~pad  # "keyframes" on padding frames too, with garbage values
    garbage_kf = Keyframes(kmask, torch.where(pad[..., None], kf.values, -50 * torch.randn(x.shape, generator=g)))
    with torch.no_grad():
        a = model(x, t, text, kf, pad)
        b = model(garbage_x, t, text, garbage_kf, pad)
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        assert (a[~pad] == 0).all()
        # the same sample unpadded gives the same frames
        i, length = 2, lengths[2]
        single = Keyframes(kf.mask[i:i + 1, :length], kf.values[i:i + 1, :length])
        c = model(x[i:i + 1, :length], t[i:i + 1], text[i:i + 1], single, None)
    torch.testing.assert_close(a[i:i + 1, :length], c, rtol=1e-5, atol=1e-5)


def test_dilation_schedule(monkeypatch):
    model = tiny_model(encoder_layers=3, windows=(2, 2, -1))
    n = 30
    seen = []
    real = layers.ops.dilated_mask_attention

    def spy(q, k, v, valid, window, scale=None):
        seen.append((valid.clone(), window, q.dtype, k.dtype, v.dtype))
        return real(q, k, v, valid, window, scale)

    monkeypatch.setattr(layers.ops, "dilated_mask_attention", spy)
    pad = torch.ones(1, n, dtype=torch.bool)
    pad[0, 25:] = False
    kf = Keyframes.from_indices(torch.tensor([[10, 24]]), torch.randn(1, n, D))
    with torch.no_grad():
        model.encode_condition(torch.zeros(1, model.config.text_dim), kf, pad)
    expect = [{10, 24}, set(range(8, 13)) | {22, 23, 24}, set(range(6, 15)) | set(range(20, 25))]
    # the global block passes a constant span (the op clamps it to N - 1), not N - 1
    assert [w for _, w, *_ in seen] == [2, 2, layers.ops.GLOBAL_SPAN]
    for (valid, *_), want in zip(seen, expect):
        assert set(valid[0].nonzero().flatten().tolist()) == want
    # a global block before the last: every real frame is valid after it (dilation by N - 1)
    model = tiny_model(encoder_layers=3, windows=(2, -1, 2))
    seen.clear()
    with torch.no_grad():
        model.encode_condition(torch.zeros(1, model.config.text_dim), kf, pad)
    assert [w for _, w, *_ in seen] == [2, layers.ops.GLOBAL_SPAN, 2]
    assert set(seen[2][0][0].nonzero().flatten().tolist()) == set(range(25))
    assert set(seen[1][0][0].nonzero().flatten().tolist()) == expect[1]


def test_a_block_can_force_its_attention_backend(monkeypatch):
    """``DMABlock.backend``: that block's attention runs under ``ops.backend(name)``; the other
    blocks keep the automatic choice; the output is the same."""
    model = tiny_model(encoder_layers=3, windows=(2, 2, -1))
    x, t, text, kf, pad = inputs(model, b=2, n=12, lengths=[12, 7])
    with torch.no_grad():
        auto = model(x, t, text, kf, pad)
    seen = []
    real = layers.ops.dilated_mask_attention

    def spy(q, k, v, valid, window, scale=None):
        seen.append(forced_backend())
        return real(q, k, v, valid, window, scale)

    monkeypatch.setattr(layers.ops, "dilated_mask_attention", spy)
    model.encoder.blocks[1].backend = "reference"
    with torch.no_grad():
        forced = model(x, t, text, kf, pad)
    assert seen == [None, "reference", None]
    torch.testing.assert_close(forced, auto, rtol=1e-4, atol=1e-4)
    model.encoder.blocks[1].backend = "no-such-backend"
    with pytest.raises(ValueError, match="backend must be one of"):
        model(x, t, text, kf, pad)


def test_no_keyframes_gives_zero_attention():
    model = tiny_model()
    x, t, text, kf, pad = inputs(model)
    empty = Keyframes.empty(3, 20, D)
    with torch.no_grad():
        out = model(x, t, text, empty, pad)
        dropped = model(x, t, text, kf.drop(torch.ones(3, dtype=torch.bool)), pad)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, dropped)


def test_bf16_autocast_forward_backward():
    model = tiny_model().train()
    x, t, text, kf, pad = inputs(model, lengths=[20, 13, 7])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x, t, text, kf, pad)
    assert out.dtype == torch.bfloat16 and torch.isfinite(out.float()).all()
    out.float().square().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_bad_inputs():
    model = tiny_model()
    x, t, text, kf, pad = inputs(model)
    with pytest.raises(ValueError, match="text_emb"):
        model(x, t, text[:, :5], kf, pad)
    with pytest.raises(ValueError, match="pad_mask"):
        model(x, t, text, kf, pad.float())
    with pytest.raises(ValueError, match="x_t"):
        model(x[..., :5], t, text, kf, pad)
    with pytest.raises(ValueError, match="keyframes.values"):
        model(x, t, text, Keyframes(kf.mask, kf.values[..., :5]), pad)


@pytest.mark.parametrize("backend", backends_for("cpu"))
def test_model_same_on_every_backend(backend):
    model = tiny_model()
    x, t, text, kf, pad = inputs(model, b=2, n=12, lengths=[12, 7])
    with torch.no_grad():
        with ops.backend("reference"):
            ref = model(x, t, text, kf, pad)
        with ops.backend(backend):
            out = model(x, t, text, kf, pad)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)


def test_post_norm_variant():
    model = tiny_model(norm_first=False)
    x, t, text, kf, pad = inputs(model, lengths=[20, 11, 4])
    with torch.no_grad():
        out = model(x, t, text, kf, pad)
    assert torch.isfinite(out).all() and (out[~pad] == 0).all()
    assert isinstance(model.decoder.norm, torch.nn.Identity)


def test_prepared_condition_equals_uncached():
    """Cross-attention K/V cached once per sample (prepare_condition) and the unmasked path
    for unpadded batches give the same prediction as the plain call."""
    from diffkfc.model import DiffKFC, Keyframes, model_config

    torch.manual_seed(0)
    model = DiffKFC(model_config("tiny", feature_dim=12)).eval()
    b, n = 3, 10
    g = torch.Generator().manual_seed(1)
    emb = torch.randn(b, model.config.text_dim, generator=g)
    mask = torch.zeros(b, n, dtype=torch.bool)
    mask[:, ::4] = True
    kf = Keyframes(mask, torch.randn(b, n, 12, generator=g))
    x = torch.randn(b, n, 12, generator=g)
    t = torch.tensor([3, 500, 999])
    with torch.no_grad():
        pad = torch.arange(n)[None] < torch.tensor([10, 7, 4])[:, None]
        cond = model.encode_condition(emb, Keyframes(mask & pad, kf.values), pad)
        plain = model.denoise(x, t, cond, pad)
        cached = model.denoise(x, t, model.prepare_condition(cond), pad)
        torch.testing.assert_close(cached, plain, rtol=1e-5, atol=1e-6)
        both = model.prepare_condition(Condition.cat(cond, cond))
        torch.testing.assert_close(model.denoise(x.repeat(2, 1, 1), t.repeat(2), both, pad.repeat(2, 1))[b:], plain,
                                   rtol=1e-5, atol=1e-6)
        full = torch.ones(b, n, dtype=torch.bool)
        cond = model.encode_condition(emb, kf, full)
        masked = model.denoise(x, t, cond, full)
        unmasked = model.denoise(x, t, model.prepare_condition(cond, padded=False), None)
        torch.testing.assert_close(unmasked, masked, rtol=1e-5, atol=1e-6)


def _decoder_case(b: int, n: int, seed: int):
    """A tiny model, ``x_t`` ``[b, n, 12]`` and its encoded condition (sparse keyframes)."""
    model = tiny_model(feature_dim=12).eval()
    g = torch.Generator().manual_seed(seed)
    emb = torch.randn(b, model.config.text_dim, generator=g)
    kf = Keyframes(torch.rand(b, n, generator=g) < 0.3, torch.randn(b, n, 12, generator=g))
    x = torch.randn(b, n, 12, generator=g)
    with torch.no_grad():
        cond = model.encode_condition(emb, kf)
    return model, b, x, cond


def test_time_tokens_computed_ahead_give_the_same_output():
    """``denoise(..., t_emb=embed_timesteps(t))`` (a sampler's per-call table) is ``denoise``
    from ``t``; a table row broadcast over the batch is that step's token; bad tables are
    refused naming the argument."""
    model, b, x, cond = _decoder_case(3, 10, seed=2)
    t = torch.tensor([7, 7, 7])
    with torch.no_grad():
        plain = model.denoise(x, t, cond)
        table = model.embed_timesteps(torch.tensor([999, 7, 0]))
        assert table.shape == (3, model.config.d_model)
        ahead = model.denoise(x, t, cond, t_emb=table[1].expand(b, -1))
        torch.testing.assert_close(ahead, plain, rtol=1e-5, atol=1e-6)
        other = model.denoise(x, t, cond, t_emb=table[0].expand(b, -1))
        assert not torch.allclose(other, plain)  # the token is what the decoder uses
        with pytest.raises(ValueError, match="t_emb"):
            model.denoise(x, t, cond, t_emb=table[:2])
        with pytest.raises(ValueError, match="integer"):
            model.embed_timesteps(torch.tensor([0.5]))


def test_padded_linear_is_the_same_product():
    """aligned_linear's padding (odd sizes to a multiple of 8, for cuBLAS's fast kernels on
    CUDA) only adds zeros: same output and same gradients as the plain layer."""
    from diffkfc.model.layers import aligned_linear, padded_linear

    torch.manual_seed(0)
    for in_f, out_f in [(263, 512), (512, 263), (532, 64), (64, 64)]:
        layer = torch.nn.Linear(in_f, out_f).double()
        x = torch.randn(3, 7, in_f, dtype=torch.float64, requires_grad=True)
        y = padded_linear(x, layer)
        ref = layer(x)
        assert y.shape == ref.shape
        torch.testing.assert_close(y, ref)
        g = torch.randn_like(ref)
        got = torch.autograd.grad(y, [x, layer.weight, layer.bias], g)
        want = torch.autograd.grad(ref, [x, layer.weight, layer.bias], g)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b)
        torch.testing.assert_close(aligned_linear(x, layer), ref)  # on the CPU: the layer itself


def test_network_compiles_as_one_graph_with_dynamic_lengths():
    """torch.compile(dynamic=True, fullgraph=True) traces the whole network, the DMA blocks'
    backend choice included (a symbolic global window or head size as an argument of the
    constant-result chooser broke the graph at every block, so --compile ran eagerly)."""
    from diffkfc.model import Keyframes

    torch.manual_seed(0)
    net = DiffKFC(model_config("tiny", feature_dim=263)).train()
    compiled = torch.compile(net, backend="aot_eager", dynamic=True, fullgraph=True)
    for n in (24, 37):
        mask = torch.zeros(2, n, dtype=torch.bool)
        mask[:, ::5] = True
        kf = Keyframes(mask, torch.randn(2, n, 263))
        pad = torch.ones(2, n, dtype=torch.bool)
        pad[1, n - 4:] = False
        x, t, emb = torch.randn(2, n, 263), torch.randint(0, 1000, (2,)), torch.randn(2, net.config.text_dim)
        out = compiled(x, t, emb, kf, pad)
        out.square().mean().backward()
        torch.testing.assert_close(out, net(x, t, emb, kf, pad), rtol=1e-4, atol=1e-5)


def test_padded_linear_takes_inference_weights():
    """A model copied in inference mode (the sampler's bf16 copy) has weights without a version
    counter: padded_linear must neither fail on them nor keep a padding that could go stale
    (on the H200 of 2026-12-17 every bf16-true sample, the CUDA default, failed here)."""
    from diffkfc.model.layers import padded_linear

    torch.manual_seed(0)
    x = torch.randn(2, 5, 263)
    with torch.inference_mode():
        layer = torch.nn.Linear(263, 263)
        assert layer.weight.is_inference()
        torch.testing.assert_close(padded_linear(x, layer), layer(x))
        assert "_diffkfc_padded" not in layer.__dict__
        layer.weight.mul_(2.0)  # no version bump: a kept padding would be stale
        torch.testing.assert_close(padded_linear(x, layer), layer(x))


def test_padded_weights_and_positions_are_kept_until_they_change():
    """Without autograd the padded weights of aligned_linear are built once and rebuilt when
    the weights change; the model's position table is kept per length, device and dtype."""
    from diffkfc.model.layers import padded_linear

    torch.manual_seed(0)
    layer = torch.nn.Linear(263, 263)
    x = torch.randn(2, 5, 263)
    with torch.no_grad():
        a = padded_linear(x, layer)
        kept = layer.__dict__["_diffkfc_padded"][1]
        padded_linear(x, layer)
        assert layer.__dict__["_diffkfc_padded"][1] is kept  # reused
        layer.weight.mul_(2.0)  # an in-place update (optimizer, EMA copy) bumps the version
        b = padded_linear(x, layer)
        assert layer.__dict__["_diffkfc_padded"][1] is not kept
    torch.testing.assert_close(b, layer(x))
    torch.testing.assert_close(a, (b - layer.bias) / 2.0 + layer.bias, rtol=1e-5, atol=1e-5)
    y = padded_linear(x, layer)  # with autograd: built anew, gradients reach the weights
    y.sum().backward()
    assert layer.weight.grad is not None and layer.weight.grad.abs().sum() > 0

    from diffkfc.model.layers import sinusoidal_embedding

    model = DiffKFC(model_config("tiny", feature_dim=12, text_dim=64))
    p = model._positions(9, "cpu")
    assert model._positions(9, "cpu") is p
    torch.testing.assert_close(p, sinusoidal_embedding(torch.arange(9), model.config.d_model))
    model.to(torch.float64)
    assert model._positions(9, "cpu").dtype == torch.float64


def test_sdpa_mask_as_float_bias_gives_the_same_output(monkeypatch):
    """DIFFKFC_SDPA_MASK=bias hands the decoder's key masks to SDPA as additive 0 / -inf
    masks: the same outputs as the boolean masks over padded batches (fp32, and under CPU
    bf16 autocast, where the bias must be built in the attention's dtype); padding frames
    still never reach real ones; a bad value is refused naming the variable."""
    model, b, x, _ = _decoder_case(3, 12, seed=4)
    g = torch.Generator().manual_seed(5)
    emb = torch.randn(b, model.config.text_dim, generator=g)
    kf = Keyframes(torch.rand(b, 12, generator=g) < 0.3, torch.randn(b, 12, 12, generator=g))
    pad = torch.arange(12)[None, :] < torch.tensor([12, 7, 3])[:, None]
    t = torch.tensor([5, 400, 900])

    def run():
        with torch.no_grad():
            return model(x, t, emb, kf, pad)

    plain = run()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plain_bf16 = run()
    monkeypatch.setenv("DIFFKFC_SDPA_MASK", "bias")
    assert layers.sdpa_mask_kind() == "bias"
    bias = layers.sdpa_key_mask(pad, torch.bfloat16)
    assert bias.dtype == torch.bfloat16 and bias.shape == (b, 1, 1, 12)
    assert torch.equal(bias == 0, pad[:, None, None, :]) and bool(torch.isinf(bias[~pad[:, None, None, :]]).all())
    assert layers.sdpa_key_mask(pad).dtype == torch.bool  # no dtype: boolean either way
    torch.testing.assert_close(run(), plain, rtol=1e-5, atol=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        torch.testing.assert_close(run(), plain_bf16, rtol=2e-2, atol=2e-2)
    moved = x.clone()
    moved[1, 7:] += 10.0  # padding frames of row 1
    with torch.no_grad():
        torch.testing.assert_close(model(moved, t, emb, kf, pad)[:, :7], plain[:, :7], rtol=1e-5, atol=1e-6)
    monkeypatch.setenv("DIFFKFC_SDPA_MASK", "float")
    with pytest.raises(ValueError, match="DIFFKFC_SDPA_MASK"):
        run()


def test_sdpa_backend_knob(monkeypatch):
    """DIFFKFC_SDPA restricts the decoder's attention kernels (a measuring knob): the
    same output with the math kernel on the CPU; a bad name is refused naming the variable;
    a kernel that cannot run the call fails rather than silently running another."""
    model, b, x, cond = _decoder_case(2, 8, seed=3)
    t = torch.tensor([5, 900])
    with torch.no_grad():
        plain = model.denoise(x, t, cond)
        monkeypatch.setenv("DIFFKFC_SDPA", "math")
        assert layers.sdpa_backends() == ("math",)
        torch.testing.assert_close(model.denoise(x, t, cond), plain, rtol=1e-5, atol=1e-6)
        monkeypatch.setenv("DIFFKFC_SDPA", "math, bogus")
        with pytest.raises(ValueError, match="DIFFKFC_SDPA"):
            model.denoise(x, t, cond)
        monkeypatch.setenv("DIFFKFC_SDPA", "cudnn")  # no cuDNN attention for CPU tensors
        with pytest.raises(RuntimeError):
            model.denoise(x, t, cond)
