"""dilated_mask_attention (SPEC §2.1): every compiled backend against ``reference``.

Tests taking ``backend, device`` run once per compiled backend usable here (see conftest).
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import diffkfc
import diffkfc.ops as ops
from diffkfc import reference
from diffkfc.testing import backend_device_pairs

OP = "dilated_mask_attention"
pytestmark = pytest.mark.op(OP)

VALID_MODES = ("none", "sparse", "half", "all", "edges", "one")
LAYOUTS = ("contiguous", "transposed", "sliced")


# ----------------------------------------------------------------------------- helpers


def make_valid(modes, n, gen, device):
    rows = []
    for mode in modes:
        r = torch.rand(n, generator=gen)
        row = {
            "none": torch.zeros(n, dtype=torch.bool),
            "sparse": r < 0.1,
            "half": r < 0.5,
            "all": torch.ones(n, dtype=torch.bool),
            "edges": (torch.arange(n) == 0) | (torch.arange(n) == n - 1),
            "one": torch.arange(n) == int(r[0] * n),
        }[mode]
        rows.append(row)
    return torch.stack(rows).to(device)


def make_qkv(shape, layout, gen, dtype, device):
    """A ``[B, H, N, Dh]`` tensor with the given memory layout (views keep their strides)."""
    b, h, n, dh = shape
    if layout == "transposed":
        return torch.randn(b, n, h, dh, generator=gen).to(device=device, dtype=dtype).transpose(1, 2)
    if layout == "sliced":
        return torch.randn(b, h, n, 2 * dh + 1, generator=gen).to(device=device, dtype=dtype)[..., 1::2]
    return torch.randn(b, h, n, dh, generator=gen).to(device=device, dtype=dtype)


def run(backend, q, k, v, valid, window, scale=None):
    with ops.backend(backend):
        return ops.dilated_mask_attention(q, k, v, valid, window, scale)


def reference_out(q, k, v, valid, window, scale=None, dtype=torch.float64):
    """The reference in float64 (the ground truth), window clamped as the public op does."""
    n, dh = q.shape[2], q.shape[3]
    s = dh**-0.5 if scale is None else scale
    return reference.dilated_mask_attention(
        q.to(dtype), k.to(dtype), v.to(dtype), valid, min(window, max(n - 1, 0)), s
    )


def has_key(valid, window):
    """``[B, 1, N, 1]`` bool: the queries with at least one allowed key."""
    return reference.band_mask(valid, min(window, valid.shape[1])).any(-1, keepdim=True)


def leaves(*ts):
    """Detached copies that require grad and keep each input's strides."""
    return [t.detach().requires_grad_(True) for t in ts]


def check_forward_backward(backend, q, k, v, valid, window, scale=None, atol=2e-5, rtol=1e-4):
    q, k, v = leaves(q, k, v)
    out = run(backend, q, k, v, valid, window, scale)
    assert out.shape == q.shape and out.dtype == q.dtype and out.device == q.device
    qd, kd, vd = leaves(q.double(), k.double(), v.double())
    ref = reference_out(qd, kd, vd, valid, window, scale)
    torch.testing.assert_close(out.double(), ref, atol=atol, rtol=rtol)
    empty = ~has_key(valid, window).expand_as(out)
    assert bool((out[empty] == 0).all()), "a query with no key must output exactly 0"
    assert torch.isfinite(out).all()

    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(7)).to(out)
    grads = torch.autograd.grad(out, (q, k, v), g)
    ref_grads = torch.autograd.grad(ref, (qd, kd, vd), g.double())
    for name, a, b in zip("qkv", grads, ref_grads):
        assert a.shape == q.shape and a.dtype == q.dtype
        torch.testing.assert_close(a.double(), b, atol=atol * 5, rtol=rtol * 5, msg=lambda m: f"d{name}: {m}")
    assert bool((grads[0][empty] == 0).all()), "a query with no key must get zero gradient"
    invalid_key = (~valid)[:, None, :, None].expand_as(out)
    assert bool((grads[1][invalid_key] == 0).all()) and bool((grads[2][invalid_key] == 0).all())
    return out, ref


@st.composite
def dma_cases(draw, small: bool):
    b = draw(st.integers(1, 2 if small else 3))
    h = draw(st.integers(1, 2))
    n = draw(st.integers(1, 10 if small else 24))
    dh = draw(st.sampled_from([1, 4, 8] if small else [1, 3, 8, 16]))
    window = draw(st.one_of(st.just(0), st.integers(0, n + 1), st.just(max(n - 1, 0)), st.just(10**6)))
    modes = draw(st.lists(st.sampled_from(VALID_MODES), min_size=b, max_size=b))
    layouts = draw(st.tuples(*[st.sampled_from(LAYOUTS)] * 3))
    scale = draw(st.sampled_from([None, 0.37]))
    seed = draw(st.integers(0, 2**31 - 1))
    return (b, h, n, dh), window, modes, layouts, scale, seed


def build(case, device, dtype=torch.float32):
    shape, window, modes, layouts, scale, seed = case
    gen = torch.Generator().manual_seed(seed)
    q, k, v = (make_qkv(shape, lay, gen, dtype, device) for lay in layouts)
    valid = make_valid(modes, shape[2], gen, device)
    return q, k, v, valid, window, scale


# ----------------------------------------------------------------------------- presence


def test_compiled_backend_present_when_built():
    """Guard against the whole file skipping: a built extension must give the cpp backend."""
    status = ops.extension_status()
    built = list(Path(diffkfc.__file__).parent.glob("_C*.so")) + list(Path(diffkfc.__file__).parent.glob("_C*.pyd"))
    if not built or status["extension_reason"] == "DIFFKFC_NO_EXT=1":
        pytest.skip(f"extension not built or disabled: {status['extension_reason'] or 'no diffkfc/_C*.so'}")
    assert status["extension"], f"diffkfc._C is built but did not load: {status['extension_reason']}"
    for op in ("dilated_mask_attention", "dilate_mask", "dct_smoothness"):
        assert ("cpp", "cpu") in backend_device_pairs(op), op


def patch_can_run(monkeypatch, present):
    """Every backend's ``can_run`` says yes for the backends in ``present`` (a set the test
    may change), no otherwise: the policy itself needs no GPU."""
    for name in ops.BACKENDS:
        module = ops.backends.get(name)
        monkeypatch.setattr(module, "can_run", lambda op, inputs, name=name, module=module: (
            name in present and op in module.OPS, "patched"))


def test_automatic_choice_skips_cuda_for_wide_windows(monkeypatch):
    """On a GPU the cuda kernel is chosen for narrow windows; a window wider than
    DIFFKFC_CUDA_MAX_WINDOW goes to triton, or to reference without triton; a forced
    backend is kept. (can_run is patched: the policy itself needs no GPU.)"""
    gpu = torch.device("cuda")
    present = {"cuda", "triton", "reference"}
    patch_can_run(monkeypatch, present)
    monkeypatch.delenv("DIFFKFC_BACKEND", raising=False)
    monkeypatch.delenv("DIFFKFC_CUDA_MAX_WINDOW", raising=False)
    choose = ops.choose_backend.__wrapped__ if hasattr(ops.choose_backend, "__wrapped__") else ops.choose_backend
    op = "dilated_mask_attention"
    assert choose(op, gpu, 2) == "cuda" and choose(op, gpu, 32) == "cuda" and choose(op, gpu) == "cuda"
    assert choose(op, gpu, 33) == "triton" and choose(op, gpu, 195) == "triton"
    monkeypatch.setenv("DIFFKFC_CUDA_MAX_WINDOW", "1000")
    assert choose(op, gpu, 195) == "cuda"
    monkeypatch.setenv("DIFFKFC_CUDA_MAX_WINDOW", "wide")
    with pytest.raises(ValueError, match="DIFFKFC_CUDA_MAX_WINDOW"):
        choose(op, gpu, 195)
    monkeypatch.delenv("DIFFKFC_CUDA_MAX_WINDOW")
    assert choose(op, gpu, 195, wide="reference") == "reference"  # dma_backend's choice with a backward pass
    monkeypatch.setenv("DIFFKFC_WIDE_BACKEND", "reference")  # dense SDPA for wide windows instead
    assert choose(op, gpu, 195) == "reference" and choose(op, gpu, 8) == "cuda"
    assert choose(op, gpu, 195, dense=False) == "cuda"
    monkeypatch.setenv("DIFFKFC_WIDE_BACKEND", "flash")
    with pytest.raises(ValueError, match="DIFFKFC_WIDE_BACKEND"):
        choose(op, gpu, 195)
    monkeypatch.delenv("DIFFKFC_WIDE_BACKEND")
    present.discard("triton")
    assert choose(op, gpu, 195) == "reference"
    with ops.backend("cuda"):
        assert choose(op, gpu, 195) == "cuda"
    assert choose("dct_smoothness", gpu) == "cuda"


def test_global_window_over_all_valid_tokens_runs_unmasked_sdpa(monkeypatch):
    """Where the valid count is read (a wide window, forward only, eager) and every token is
    valid, a global window is plain attention: the op runs SDPA without a mask (Flash on a
    GPU). One invalid token, a narrower window, a backward pass to come (no count read) or a
    forced backend keep the backend. (can_run is patched; CPU tensors stand in.)"""
    patch_can_run(monkeypatch, {"cuda", "triton", "reference"})
    for var in ("DIFFKFC_BACKEND", "DIFFKFC_CUDA_MAX_WINDOW", "DIFFKFC_CUDA_MAX_DENSITY", "DIFFKFC_WIDE_BACKEND"):
        monkeypatch.delenv(var, raising=False)
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention

    def spy(*args, **kwargs):
        calls.append(kwargs.get("attn_mask"))
        return sdpa(*args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    g = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(2, 2, 40, 8, generator=g, dtype=torch.float64) for _ in range(3))
    every = torch.ones(2, 40, dtype=torch.bool)
    assert ops.dma_plan(q, k, v, every, 39)[1] is True
    out = ops.dilated_mask_attention(q, k, v, every, 100)  # (clamped to N - 1: global)
    assert calls == [None]  # one SDPA call, no mask
    calls.clear()
    torch.testing.assert_close(out, reference.dilated_mask_attention(q, k, v, every, 39), rtol=1e-12, atol=1e-12)
    assert calls and calls[0] is not None  # (the reference masks)
    one_off = every.clone()
    one_off[1, 7] = False
    assert ops.dma_plan(q, k, v, one_off, 39)[1] is False
    assert ops.dma_plan(q, k, v, every, 38)[1] is False  # not global
    with monkeypatch.context() as m:  # a backward pass to come: no count read, the backend runs
        m.setattr(torch.Tensor, "count_nonzero", lambda *a, **kw: pytest.fail("read the valid count"))
        assert ops.dma_plan(q.clone().requires_grad_(), k, v, every, 39)[1] is False
    with ops.backend("reference"):
        assert ops.dma_plan(q, k, v, every, 39) == ("reference", False)


def test_automatic_choice_keeps_cuda_for_wide_windows_over_few_valid_tokens(monkeypatch):
    """A wide window over a sparse ``valid`` still goes to cuda (it visits valid keys
    only): up to DIFFKFC_CUDA_MAX_DENSITY of the tokens, 0.25 forward only and never with
    a backward pass to come (then dense SDPA: measured faster at the model level); a forced
    backend is kept. (can_run is patched; the choice is made
    from the inputs' values only, so CPU tensors stand in for GPU ones.)"""
    present = {"cuda", "triton", "reference"}
    patch_can_run(monkeypatch, present)
    monkeypatch.setattr(ops.choice, "choose_backend", lambda op, device, window=None, dense=True, **inputs: (
        "cuda" if window is None or window <= 32 or (not dense and "cuda" in present)
        else ("triton" if "triton" in present and inputs.get("wide") == "triton" else "reference")))
    for var in ("DIFFKFC_BACKEND", "DIFFKFC_CUDA_MAX_WINDOW", "DIFFKFC_CUDA_MAX_DENSITY", "DIFFKFC_WIDE_BACKEND"):
        monkeypatch.delenv(var, raising=False)
    q = torch.zeros(2, 1, 100, 4)
    qg = q.clone().requires_grad_(True)

    def valid_with(count):
        v = torch.zeros(2, 100, dtype=torch.bool)
        v.view(-1)[torch.randperm(200)[:count]] = True
        return v

    assert ops.dma_backend(q, q, q, valid_with(200), 8) == "cuda"  # narrow: always cuda
    assert ops.dma_backend(q, q, q, valid_with(50), 99) == "cuda"  # 25 %, forward only
    assert ops.dma_backend(q, q, q, valid_with(52), 99) == "triton"
    with monkeypatch.context() as m:  # backward to come: dense SDPA, however few are valid, and no count
        m.setattr(torch.Tensor, "count_nonzero", lambda *a, **k: pytest.fail("read the valid count"))
        assert ops.dma_backend(qg, q, q, valid_with(2), 99) == "reference"
        assert ops.dma_backend(qg, q, q, valid_with(200), 8) == "cuda"  # narrow: always cuda
        m.setenv("DIFFKFC_WIDE_BACKEND", "triton")
        assert ops.dma_backend(qg, q, q, valid_with(200), 99) == "triton"
    with torch.no_grad():
        assert ops.dma_backend(qg, q, q, valid_with(100), 99) == "triton"
    with monkeypatch.context() as m:  # under torch.compile: the same choice wherever no host read is needed
        m.setattr(ops.choice, "is_compiling", lambda: True)
        assert ops.dma_backend(qg, q, q, valid_with(200), 99) == "reference"  # backward to come
        assert ops.dma_backend(q, q, q, valid_with(10), 99) == "triton"  # forward only: dense, no count
        assert ops.dma_backend(q, q, q, valid_with(10), 8) == "cuda"
    monkeypatch.setenv("DIFFKFC_CUDA_MAX_DENSITY", "0.9")
    assert ops.dma_backend(q, q, q, valid_with(170), 99) == "cuda"
    assert ops.dma_backend(q, q, q, valid_with(190), 99) == "triton"
    assert ops.dma_backend(qg, q, q, valid_with(170), 99) == "cuda"
    assert ops.dma_backend(qg, q, q, valid_with(190), 99) == "reference"
    monkeypatch.setenv("DIFFKFC_CUDA_MAX_DENSITY", "0")  # never: no host read either
    with monkeypatch.context() as m:
        m.setattr(torch.Tensor, "count_nonzero", lambda *a, **k: pytest.fail("read the valid count"))
        assert ops.dma_backend(q, q, q, valid_with(1), 99) == "triton"
    monkeypatch.setenv("DIFFKFC_CUDA_MAX_DENSITY", "half")
    with pytest.raises(ValueError, match="DIFFKFC_CUDA_MAX_DENSITY"):
        ops.dma_backend(q, q, q, valid_with(10), 99)
    monkeypatch.delenv("DIFFKFC_CUDA_MAX_DENSITY")
    present.discard("triton")
    assert ops.dma_backend(q, q, q, valid_with(10), 99) == "cuda"
    assert ops.dma_backend(q, q, q, valid_with(190), 99) == "reference"
    with ops.backend("reference"):
        assert ops.dma_backend(q, q, q, valid_with(10), 99) == "reference"
    present.discard("cuda")
    assert ops.dma_backend(q, q, q, valid_with(10), 99) == "reference"


# ----------------------------------------------------------------------------- against reference


def test_matches_reference_random(backend, device, examples, small):
    @settings(max_examples=examples, deadline=None)
    @given(case=dma_cases(small))
    def check(case):
        check_forward_backward(backend, *build(case, device))

    check()


@pytest.mark.parametrize("window", [0, 2, 33, 10**6])
@pytest.mark.parametrize("mode", ["sparse", "half", "all"])
def test_matches_reference_wide(backend, device, small, window, mode):
    """Long rows and wide bands (the blocked-GEMM path of cpp), gathered and contiguous keys."""
    n, dh = (24, 8) if small else (75, 16)
    gen = torch.Generator().manual_seed(window + len(mode))
    q, k, v = (make_qkv((2, 2, n, dh), lay, gen, torch.float32, device) for lay in LAYOUTS)
    valid = make_valid([mode, "edges"], n, gen, device)
    out, ref = check_forward_backward(backend, q, k, v, valid, window)
    assert ref.abs().max() > 0.1  # a kernel returning zeros cannot pass


def test_matches_reference_model_shape(backend, device, small):
    """Dh = 64 as in the paper's model, sparse first-layer valid tokens and a dilated one."""
    n = 16 if small else 60
    gen = torch.Generator().manual_seed(3)
    q, k, v = (make_qkv((2, 2, n, 64), "contiguous", gen, torch.float32, device) for _ in range(3))
    valid = make_valid(["sparse", "half"], n, gen, device)
    valid[0, n // 2] = True
    out, ref = check_forward_backward(backend, q, k, v, valid, 2)
    assert ref.abs().max() > 0.1


def test_single_key_copies_value(backend, device):
    """One valid key in range: the output is exactly that key's value row (softmax of one)."""
    q, k, v = (torch.randn(1, 1, 5, 4, device=device) for _ in range(3))
    valid = torch.tensor([[False, False, True, False, False]], device=device)
    out = run(backend, q, k, v, valid, 1)
    torch.testing.assert_close(out[0, 0, 1:4], v[0, 0, 2].expand(3, 4))
    assert bool((out[0, 0, [0, 4]] == 0).all())


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_rows(backend, device, n):
    for modes in (["all"], ["none"]):
        gen = torch.Generator().manual_seed(n)
        q, k, v = (make_qkv((1, 1, n, 4), "contiguous", gen, torch.float32, device) for _ in range(3))
        check_forward_backward(backend, q, k, v, make_valid(modes, n, gen, device), 0)


# ----------------------------------------------------------------------------- direct op (lse)


def test_dma_forward_lse(backend, device):
    """torch.ops.diffkfc.dma_forward returns (out, lse): lse = logsumexp of the scaled scores."""
    if backend not in ("cpp", "cuda"):
        pytest.skip("lse is an output of the torch.ops.diffkfc op (cpp / cuda)")
    gen = torch.Generator().manual_seed(11)
    q, k, v = (make_qkv((2, 2, 13, 8), "transposed", gen, torch.float32, device) for _ in range(3))
    valid = make_valid(["half", "none"], 13, gen, device)
    for window in (0, 3, 10**6):
        out, lse = torch.ops.diffkfc.dma_forward(q, k, v, valid, window, 0.5)
        assert out.is_contiguous() and lse.dtype == torch.float32 and lse.shape == (2, 2, 13)
        mask = reference.band_mask(valid, min(window, 12))
        scores = (q.double() @ k.double().transpose(-1, -2) * 0.5).masked_fill(~mask, -math.inf)
        torch.testing.assert_close(lse.double(), torch.logsumexp(scores, -1), atol=1e-5, rtol=1e-5)
        assert bool(torch.isneginf(lse[1]).all())
        torch.testing.assert_close(out.double(), reference_out(q, k, v, valid, window, 0.5), atol=2e-5, rtol=1e-4)


# ----------------------------------------------------------------------------- gradcheck, opcheck, compile


@pytest.mark.parametrize("window", [0, 1, 10**6])
def test_gradcheck_float64(backend, device, float64_ok, small, window):
    if not float64_ok:
        pytest.skip(f"{backend} takes no float64")
    gen = torch.Generator().manual_seed(window % 97)
    n = 4 if small else 6
    q, k, v = leaves(*(make_qkv((2, 2, n, 3), lay, gen, torch.float64, device) for lay in LAYOUTS))
    valid = make_valid(["half", "none"], n, gen, device)
    valid[0, 2] = True
    # The interpreter runs a forward per perturbed element in NumPy: use the fast (random
    # projection) mode there; full Jacobians elsewhere.
    torch.autograd.gradcheck(lambda a, b, c: run(backend, a, b, c, valid, window), (q, k, v), fast_mode=small)


def _opcheck_device(backend):
    if backend not in ("cpp", "cuda"):
        pytest.skip("opcheck covers the torch.ops.diffkfc ops (cpp / cuda); triton ops are checked in diffkfc.triton")


@pytest.mark.parametrize("window", [1, 10**6])
def test_opcheck_dma_forward(backend, device, window):
    _opcheck_device(backend)
    gen = torch.Generator().manual_seed(5)
    q, k, v = leaves(*(make_qkv((2, 2, 7, 4), "contiguous", gen, torch.float32, device) for _ in range(3)))
    valid = make_valid(["half", "none"], 7, gen, device)
    torch.library.opcheck(torch.ops.diffkfc.dma_forward.default, (q, k, v, valid, window, 0.5))


def test_opcheck_dma_backward(backend, device):
    _opcheck_device(backend)
    gen = torch.Generator().manual_seed(6)
    q, k, v, g = (make_qkv((2, 2, 7, 4), "contiguous", gen, torch.float32, device) for _ in range(4))
    valid = make_valid(["half", "none"], 7, gen, device)
    out, lse = torch.ops.diffkfc.dma_forward(q, k, v, valid, 2, 0.5)
    torch.library.opcheck(torch.ops.diffkfc.dma_backward.default, (g, q, k, v, valid, out, lse, 2, 0.5))


@pytest.mark.parametrize("compiler", ["aot_eager", "inductor"])
def test_torch_compile_fullgraph(backend, device, small, compiler):
    """dilate_mask + dilated_mask_attention compile without graph breaks, forward and backward."""
    if compiler == "inductor" and (small or backend == "triton"):
        pytest.skip("inductor is exercised with the torch.ops.diffkfc ops; Triton ops go through aot_eager here")
    torch._dynamo.reset()

    def f(q, k, v, valid):
        grown = ops.dilate_mask(valid, 1)
        return ops.dilated_mask_attention(q, k, v, grown, 2).square().sum()

    gen = torch.Generator().manual_seed(8)
    q, k, v = leaves(*(make_qkv((2, 2, 9, 4), "transposed", gen, torch.float32, device) for _ in range(3)))
    valid = make_valid(["sparse", "one"], 9, gen, device)
    with ops.backend(backend):
        eager = f(q, k, v, valid)
        eager_grads = torch.autograd.grad(eager, (q, k, v))
        compiled = torch.compile(f, fullgraph=True, backend=compiler)(q, k, v, valid)
        grads = torch.autograd.grad(compiled, (q, k, v))
    torch.testing.assert_close(compiled, eager)
    for a, b in zip(grads, eager_grads):
        torch.testing.assert_close(a, b)


# ----------------------------------------------------------------------------- low precision


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
def test_low_precision_error_bound(backend, device, dtype):
    """STYLE 7: error vs an fp32 reference <= 2x the error of the reference in the same precision."""
    gen = torch.Generator().manual_seed(9)
    shape = (2, 2, 20, 16)
    q, k, v = leaves(*(make_qkv(shape, "contiguous", gen, dtype, device) for _ in range(3)))
    valid = make_valid(["half", "sparse"], 20, gen, device)
    valid[1, 10] = True
    g = torch.randn(shape, generator=gen).to(device=device, dtype=dtype)

    def outputs(fn, *inputs):
        out = fn(*inputs)
        return [out, *torch.autograd.grad(out, inputs, g.to(out.dtype))]

    hi = outputs(lambda a, b, c: reference_out(a, b, c, valid, 3, dtype=torch.float32), *leaves(q, k, v))
    low_ref = outputs(lambda a, b, c: reference_out(a, b, c, valid, 3, dtype=dtype), *leaves(q, k, v))
    low_be = outputs(lambda a, b, c: run(backend, a, b, c, valid, 3), *leaves(q, k, v))
    for name, h, r, b in zip(("out", "dq", "dk", "dv"), hi, low_ref, low_be):
        assert b.dtype == dtype
        err_ref = (r.float() - h).abs().max().item()
        err_be = (b.float() - h).abs().max().item()
        assert err_be <= 2 * err_ref + 1e-4, f"{name}: {backend} error {err_be:.3g} > 2 x reference {err_ref:.3g}"


# ----------------------------------------------------------------------------- errors


def _inputs(device, n=5):
    q = torch.randn(2, 3, n, 4, device=device)
    return q, q.clone(), q.clone(), torch.ones(2, n, dtype=torch.bool, device=device)


def test_errors_public(backend, device):
    q, k, v, valid = _inputs(device)
    cases = [
        ((q[0], k[0], v[0], valid, 1), ValueError, r"\bq must be \[B, H, N, Dh\]"),
        ((q, k[:, :2], v, valid, 1), ValueError, r"\bk must have q's shape"),
        ((q, k, v[..., :3], valid, 1), ValueError, r"\bv must have q's shape"),
        ((q, k, v.double(), valid, 1), TypeError, r"\bv dtype"),
        ((q, k, v, valid.float(), 1), TypeError, r"\bvalid must be a bool"),
        ((q, k, v, valid[:, :4], 1), ValueError, r"\bvalid must be \[B, N\]"),
        ((q, k, v, valid[:1], 1), ValueError, r"\bvalid must be \[B, N\]"),
        ((q, k, v, valid, -1), ValueError, r"\bwindow must be >= 0"),
        ((q, k, v, valid, 1.5), TypeError, r"\bwindow must be an int"),
        ((q.int(), k.int(), v.int(), valid, 1), TypeError, r"\bq must be float"),
    ]
    for args, exc, match in cases:
        with pytest.raises(exc, match=match):
            run(backend, *args)


def test_errors_direct_op(backend, device):
    if backend not in ("cpp", "cuda"):
        pytest.skip("direct checks of the torch.ops.diffkfc ops (cpp / cuda)")
    q, k, v, valid = _inputs(device)
    fwd = torch.ops.diffkfc.dma_forward
    cases = [
        ((q[0], k[0], v[0], valid, 1, 0.5), r"\bq must be \[B, H, N, Dh\]"),
        ((q, k[:, :2], v, valid, 1, 0.5), r"\bk must have q's shape"),
        ((q, k, v[..., :3], valid, 1, 0.5), r"\bv must have q's shape"),
        ((q, k, v.double(), valid, 1, 0.5), r"q, k, v must share a dtype"),
        ((q, k, v, valid.float(), 1, 0.5), r"\bvalid must be bool"),
        ((q, k, v, valid[:, :4], 1, 0.5), r"\bvalid must be \[B, N\]"),
        ((q, k, v, valid, -1, 0.5), r"\bwindow must be >= 0"),
        ((q.int(), k.int(), v.int(), valid, 1, 0.5), r"\bq must be float"),
    ]
    for args, match in cases:
        with pytest.raises(RuntimeError, match=match):
            fwd(*args)
    out, lse = fwd(q, k, v, valid, 1, 0.5)
    bwd = torch.ops.diffkfc.dma_backward
    with pytest.raises(RuntimeError, match=r"\bgrad_out must have q's shape"):
        bwd(out[:, :1], q, k, v, valid, out, lse, 1, 0.5)
    with pytest.raises(RuntimeError, match=r"\bout must have q's shape"):
        bwd(out, q, k, v, valid, out[..., :2], lse, 1, 0.5)
    with pytest.raises(RuntimeError, match=r"\blse must be \[B, H, N\]"):
        bwd(out, q, k, v, valid, out, lse[:, :, :2], 1, 0.5)
    with pytest.raises(RuntimeError, match=r"\blse must be float32"):
        bwd(out, q, k, v, valid, out, lse.double(), 1, 0.5)
    with pytest.raises(RuntimeError, match=r"\bwindow must be >= 0"):
        bwd(out, q, k, v, valid, out, lse, -2, 0.5)
