"""The hash dropout of the compiled training step (diffkfc.model.dropout)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from diffkfc.model import DiffKFC, model_config
from diffkfc.model.dropout import (SeededDropout, effective_rate, fmix32, hash_dropout, hash_keep, number_sites,
                                   train_dropout, uses_hash_dropout)

from ._helpers import inputs, tiny_model


def _fmix32_uint32(h: np.ndarray) -> np.ndarray:
    h = h.astype(np.uint32)
    h ^= h >> np.uint32(16)
    h = h * np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h = h * np.uint32(0xC2B2AE35)
    return h ^ (h >> np.uint32(16))


def test_fmix32_on_int32_words_is_murmurs_finaliser_on_unsigned_words():
    words = torch.randint(-(1 << 31), (1 << 31) - 1, (50_000,), generator=torch.Generator().manual_seed(0),
                          dtype=torch.int32)
    edge = torch.tensor([0, 1, -1, -(1 << 31), (1 << 31) - 1], dtype=torch.int32)
    for x in (words, edge):
        got = fmix32(x).numpy().view(np.uint32)
        assert np.array_equal(got, _fmix32_uint32(x.numpy().view(np.uint32)))
    assert fmix32(edge)[0] == 0  # fmix32(0) = 0; the index is hashed before the seed is added


@pytest.mark.parametrize("p", [0.1, 0.3, 0.5])
def test_keep_rate_and_independence(p):
    n = 1 << 20
    seed = torch.tensor(20261224, dtype=torch.int32)
    keep = hash_keep((n,), p, seed).float()
    sigma = (p * (1 - p) / n) ** 0.5
    assert abs(float(keep.mean()) - (1 - p)) < 5 * sigma
    # neighbours (along the flat index, across rows of a [., 512] tensor) and another seed's mask
    centred = keep - keep.mean()
    var = float((centred * centred).mean())
    for lag in (1, 2, 512):
        corr = float((centred[:-lag] * centred[lag:]).mean()) / var
        assert abs(corr) < 5 / n ** 0.5, (lag, corr)
    other = hash_keep((n,), p, seed + 1).float()
    corr = float(((other - other.mean()) * centred).mean()) / var
    assert abs(corr) < 5 / n ** 0.5
    assert not torch.equal(keep, other)


def test_mask_depends_on_the_seed_only_and_keeps_the_rate_per_row():
    seed = torch.tensor(-5, dtype=torch.int32)
    a = hash_keep((64, 130, 512), 0.1, seed)
    assert torch.equal(a, hash_keep((64, 130, 512), 0.1, int(seed)))
    assert torch.equal(a.flatten(), hash_keep((64 * 130 * 512,), 0.1, seed))  # by flat index
    rows = a.float().mean(-1)
    assert float((rows - 0.9).abs().max()) < 0.08  # 512 draws a row: 6 sigma
    assert torch.equal(hash_keep((4, 4), 0.0, seed), torch.ones(4, 4, dtype=torch.bool))


def test_hash_dropout_scales_kept_values_and_its_gradient_is_the_same_mask():
    x = torch.randn(6, 40, 32, dtype=torch.float64, requires_grad=True)
    seed = torch.tensor(7, dtype=torch.int32)
    y = hash_dropout(x, 0.25, seed)
    keep = hash_keep(x.shape, 0.25, seed)
    torch.testing.assert_close(y, torch.where(keep, x / 0.75, 0.0))  # 0.25 · 2^24 is whole: exact
    g = torch.randn_like(x)
    y.backward(g)
    torch.testing.assert_close(x.grad, torch.where(keep, g / 0.75, 0.0))
    assert effective_rate(0.1) == round(0.1 * 2 ** 24) / 2 ** 24 and abs(effective_rate(0.1) - 0.1) < 2 ** -25
    assert hash_dropout(x, 0.0, seed) is x
    with pytest.raises(ValueError, match="p must lie"):
        hash_dropout(x, 1.0, seed)
    bf = hash_dropout(x.detach().bfloat16(), 0.25, seed)
    assert bf.dtype == torch.bfloat16


def test_compiled_hash_dropout_gives_the_eager_masks():
    """Inductor's code for the int32 hash (wrapping multiplies, shifts) gives the same bits."""
    torch._dynamo.reset()
    f = torch.compile(lambda x, s: torch.nn.functional.gelu(hash_dropout(x, 0.1, s)) + 1.0)
    x = torch.randn(5, 33, 64)
    for s in (0, -123456789, (1 << 31) - 2):
        seed = torch.tensor(s, dtype=torch.int32)
        torch.testing.assert_close(f(x, seed), torch.nn.functional.gelu(hash_dropout(x, 0.1, seed)) + 1.0)
    torch._dynamo.reset()


def test_seeded_dropout_without_seeds_is_torch_dropout():
    d = SeededDropout(0.3).train()
    x = torch.randn(100, 50)
    torch.manual_seed(3)
    got = d(x)
    torch.manual_seed(3)
    assert torch.equal(got, torch.nn.functional.dropout(x, 0.3, True))
    seeds = torch.tensor([11, 12], dtype=torch.int32)
    d.site = 1
    assert torch.equal(d(x, seeds), hash_dropout(x, 0.3, seeds[1]))
    assert torch.equal(d.eval()(x, seeds), x)
    d.train().site = 2
    with pytest.raises(ValueError, match="site 2 has no seed"):
        d(x, seeds)


def test_every_dropout_of_the_network_has_a_site_of_its_own():
    model = DiffKFC(model_config("paper"))
    sites = [m.site for m in model.modules() if isinstance(m, SeededDropout)]
    # 8 encoder MLPs, 8 decoder layers x 4, the encoder's and the decoder's input tokens
    assert model.dropout_sites == 42 and sorted(sites) == list(range(42))
    plain = [m for m in model.modules() if isinstance(m, torch.nn.Dropout) and not isinstance(m, SeededDropout)]
    assert not plain
    assert number_sites(torch.nn.Sequential(SeededDropout(0.1), torch.nn.Linear(2, 2), SeededDropout(0.1))) == 2


def test_model_forward_takes_the_seeds_in_training_only():
    model = tiny_model(dropout=0.2).train()
    x_t, t, text, kf, pad = inputs(model)
    seeds = torch.randint(-1000, 1000, (model.dropout_sites,), generator=torch.Generator().manual_seed(0),
                          dtype=torch.int32)

    def run(s):  # (the attention's own dropout draws from torch's generator)
        torch.manual_seed(0)
        return model(x_t, t, text, kf, pad, dropout_seeds=s)

    a = run(seeds)
    torch.testing.assert_close(run(seeds.clone()), a, rtol=0, atol=0)
    assert not torch.allclose(a, run(seeds + 1))
    model.eval()
    torch.testing.assert_close(model(x_t, t, text, kf, pad, dropout_seeds=seeds), model(x_t, t, text, kf, pad),
                               rtol=0, atol=0)


def test_the_mode_setting(monkeypatch):
    monkeypatch.delenv("DIFFKFC_TRAIN_DROPOUT", raising=False)
    assert train_dropout() == "auto"
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    from diffkfc.model import dropout

    assert uses_hash_dropout(cuda, True) == dropout.AUTO_HASH
    monkeypatch.setattr(dropout, "AUTO_HASH", True)
    assert uses_hash_dropout(cuda, True) and not uses_hash_dropout(cuda, False) and not uses_hash_dropout(cpu, True)
    monkeypatch.setenv("DIFFKFC_TRAIN_DROPOUT", "hash")
    assert uses_hash_dropout(cpu, False)
    monkeypatch.setenv("DIFFKFC_TRAIN_DROPOUT", "native")
    assert not uses_hash_dropout(cuda, True)
    monkeypatch.setenv("DIFFKFC_TRAIN_DROPOUT", "philox")
    with pytest.raises(ValueError, match="DIFFKFC_TRAIN_DROPOUT"):
        train_dropout()


def test_seeds_are_drawn_last_so_the_other_draws_stay_the_same():
    from diffkfc.diffusion import NoiseSchedule
    from diffkfc.training.losses import draw_training_inputs

    b, n, f = 3, 20, 12
    lengths = torch.tensor([20, 17, 11])
    batch = SimpleNamespace(features=torch.randn(b, n, f), lengths=lengths,
                            mask=torch.arange(n)[None] < lengths[:, None])
    sched = NoiseSchedule(1000)
    plain = draw_training_inputs(batch, sched, generator=torch.Generator().manual_seed(4))
    seeded = draw_training_inputs(batch, sched, generator=torch.Generator().manual_seed(4), dropout_sites=5)
    assert plain.dropout_seeds is None and seeded.dropout_seeds.shape == (5,)
    assert seeded.dropout_seeds.dtype == torch.int32
    assert torch.equal(plain.noise, seeded.noise) and torch.equal(plain.t, seeded.t)
    assert torch.equal(plain.keyframes.mask, seeded.keyframes.mask)
    again = draw_training_inputs(batch, sched, generator=torch.Generator().manual_seed(4), dropout_sites=5)
    assert torch.equal(again.dropout_seeds, seeded.dropout_seeds)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_compiled_hash_dropout_on_cuda_gives_the_cpu_masks():
    """Inductor's Triton code for the hash (int32 multiplies wrapping on the GPU) draws the
    masks the CPU draws, and its backward applies the same mask. Positive inputs: GELU of a
    kept value is then never 0 (below x ~ -5.5, float32's 1 + erf(x / sqrt 2) may be 0, so a kept
    element of a ``randn`` input could read as dropped)."""
    torch._dynamo.reset()
    x = (torch.rand(64, 131, 1024, device="cuda") + 0.5).to(torch.bfloat16).requires_grad_()
    f = torch.compile(lambda x, s: torch.nn.functional.gelu(hash_dropout(x, 0.1, s)))
    for s in (3, -(1 << 31), 987654321):
        seed = torch.tensor(s, dtype=torch.int32)
        want = hash_keep(x.shape, 0.1, seed)
        y = f(x, seed.cuda())
        keep = want.cuda()
        assert torch.equal(y != 0, keep), (s, int((y != 0).ne(keep).sum()))
        (g,) = torch.autograd.grad(y.float().sum(), x)
        assert torch.equal(g != 0, keep), (s, int((g != 0).ne(keep).sum()))
    torch._dynamo.reset()


def test_a_dynamic_length_stays_dynamic_under_compile():
    """The mask's size is symbolic in a dynamic graph: two lengths, one graph."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    f = torch.compile(lambda x, s: hash_dropout(x, 0.1, s), backend="aot_eager", dynamic=True)
    seed = torch.tensor(9, dtype=torch.int32)
    for n in (40, 72):
        x = torch.randn(3, n, 16)
        assert torch.equal(f(x, seed), hash_dropout(x, 0.1, seed))
    assert counters["stats"]["unique_graphs"] == 1, dict(counters["stats"])
    torch._dynamo.reset()
