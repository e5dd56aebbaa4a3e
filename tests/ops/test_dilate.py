"""dilate_mask (SPEC §2.2): every compiled backend against ``reference`` (exact, it is boolean)."""
from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import diffkfc.ops as ops
from diffkfc import reference

pytestmark = pytest.mark.op("dilate_mask")


def run(backend, valid, window, pad=None):
    with ops.backend(backend):
        return ops.dilate_mask(valid, window, pad)


def loop_definition(valid, window, pad):
    """SPEC §2.2 written out with loops, independent of reference's max-pool."""
    b, n = valid.shape
    out = torch.zeros(b, n, dtype=torch.bool)
    for bi in range(b):
        for i in range(n):
            out[bi, i] = any(bool(valid[bi, j]) for j in range(max(0, i - window), min(n, i + window + 1)))
    return out & pad if pad is not None else out


@st.composite
def cases(draw):
    b = draw(st.integers(1, 4))
    n = draw(st.integers(1, 40))
    window = draw(st.one_of(st.just(0), st.integers(0, n + 2), st.just(10**6)))
    p = draw(st.sampled_from([0.0, 0.05, 0.3, 1.0]))
    use_pad = draw(st.booleans())
    transposed = draw(st.booleans())
    seed = draw(st.integers(0, 2**31 - 1))
    return b, n, window, p, use_pad, transposed, seed


def test_matches_reference_random(backend, device, examples):
    @settings(max_examples=examples, deadline=None)
    @given(case=cases())
    def check(case):
        b, n, window, p, use_pad, transposed, seed = case
        gen = torch.Generator().manual_seed(seed)
        valid = torch.rand(b, n, generator=gen) < p
        if transposed:  # non-contiguous
            valid = valid.T.contiguous().T
        lengths = torch.randint(1, n + 1, (b,), generator=gen)
        pad = (torch.arange(n)[None] < lengths[:, None]) if use_pad else None
        out = run(backend, valid.to(device), window, None if pad is None else pad.to(device))
        assert out.dtype == torch.bool and out.shape == (b, n) and out.device.type == device
        expected = reference.dilate_mask(valid, window, pad)
        assert torch.equal(out.cpu(), expected)
        assert torch.equal(expected, loop_definition(valid, window, pad))

    check()


def test_known_values(backend, device):
    valid = torch.tensor([[0, 0, 0, 1, 0, 0, 0, 0, 1, 0], [0] * 10, [1] + [0] * 9], dtype=torch.bool, device=device)
    pad = torch.ones_like(valid)
    pad[:, 8:] = False
    out = run(backend, valid, 1, pad).cpu().int()
    assert out.tolist() == [[0, 0, 1, 1, 1, 0, 0, 1, 0, 0], [0] * 10, [1, 1] + [0] * 8]
    assert run(backend, valid, 0).cpu().equal(valid.cpu())


def test_opcheck(backend, device):
    if backend not in ("cpp", "cuda"):
        pytest.skip("opcheck covers the torch.ops.diffkfc ops")
    gen = torch.Generator().manual_seed(0)
    valid = (torch.rand(3, 17, generator=gen) < 0.2).to(device)
    pad = (torch.rand(3, 17, generator=gen) < 0.8).to(device)
    torch.library.opcheck(torch.ops.diffkfc.dilate_mask.default, (valid, 2, pad))
    torch.library.opcheck(torch.ops.diffkfc.dilate_mask.default, (valid, 100, None))


def test_errors(backend, device):
    valid = torch.ones(2, 5, dtype=torch.bool, device=device)
    with pytest.raises(TypeError, match=r"\bvalid must be a bool"):
        run(backend, valid.float(), 1)
    with pytest.raises(ValueError, match=r"\bvalid must be \[B, N\]"):
        run(backend, valid[0], 1)
    with pytest.raises(ValueError, match=r"\bwindow must be >= 0"):
        run(backend, valid, -1)
    with pytest.raises(TypeError, match=r"\bwindow must be an int"):
        run(backend, valid, 2.0)
    with pytest.raises(TypeError, match=r"\bpad must be a bool"):
        run(backend, valid, 1, valid.int())
    with pytest.raises(ValueError, match=r"\bpad must have valid's shape"):
        run(backend, valid, 1, valid[:, :3])
    if backend in ("cpp", "cuda"):
        op = torch.ops.diffkfc.dilate_mask
        for args, match in [
            ((valid.float(), 1, None), r"\bvalid must be bool"),
            ((valid[0], 1, None), r"\bvalid must be \[B, N\]"),
            ((valid, -1, None), r"\bwindow must be >= 0"),
            ((valid, 1, valid.int()), r"\bpad must be bool"),
            ((valid, 1, valid[:, :3]), r"\bpad must have valid's shape"),
        ]:
            with pytest.raises(RuntimeError, match=match):
                op(*args)
