"""The backend registry (diffkfc/ops/backends/), the chooser's inputs-aware fallback, the lazy
Triton import and the float64 probe of conftest. No GPU needed: where a CUDA device is
asked about, the extension's and Triton's presence are patched."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch

import diffkfc.ops as ops
from diffkfc.ops import backends, choice, extension
from diffkfc.ops.backends import Inputs
from diffkfc.ops.backends import triton as triton_backend

CUDA = torch.device("cuda")
OP = "dilated_mask_attention"


def test_every_backend_module_has_the_interface():
    for name in ops.BACKENDS:
        module = backends.get(name)
        assert callable(module.can_run) and callable(module.forward) and callable(module.backward), name
        assert module.OPS <= {"dilated_mask_attention", "dilate_mask", "dct_smoothness"}, name
    assert backends.implementing("dilate_mask") == ("cuda", "cpp", "reference")
    assert backends.implementing(OP) == ("cuda", "triton", "cpp", "reference")
    with pytest.raises(ValueError, match="backend must be one of"):
        backends.get("cudnn")


def test_can_run_reasons_name_what_is_missing():
    ok, why = backends.get("cpp").can_run(OP, Inputs(CUDA))
    assert not ok and ("CPU tensors" in why or why == extension.reason())
    ok, why = backends.get("triton").can_run("dct_smoothness", Inputs(torch.device("cpu")))
    assert not ok and "does not implement dct_smoothness" in why
    assert ops.can_run("reference", "cpu") == (True, "")


@pytest.fixture
def gpu_kernels(monkeypatch):
    """As if the extension had CUDA kernels and Triton's kernels were importable."""
    monkeypatch.setattr(extension, "loaded", lambda: True)
    monkeypatch.setattr(extension, "has_cuda_kernels", lambda: True)
    fake = types.SimpleNamespace(MAX_HEAD_DIM=256, DTYPES=(torch.float32, torch.float16, torch.bfloat16, torch.float64))
    monkeypatch.setattr(triton_backend, "_kernels", fake)
    monkeypatch.setattr(triton_backend, "_reason", "")
    for var in ("DIFFKFC_BACKEND", "DIFFKFC_CUDA_MAX_WINDOW"):
        monkeypatch.delenv(var, raising=False)


def test_head_size_the_kernels_do_not_take_falls_back(gpu_kernels):
    """Dh = 300 is beyond the cuda (kDmaMaxHeadDim = 256) and triton (256) kernels: the
    automatic choice falls back to reference instead of crashing; Dh = 64 stays on cuda."""
    choose = getattr(ops.choose_backend, "__wrapped__", ops.choose_backend)
    assert choose(OP, CUDA, 2, dtype=torch.float16, head_dim=64) == "cuda"
    assert choose(OP, CUDA, 100, dtype=torch.float16, head_dim=64) == "triton"  # wide window
    assert choose(OP, CUDA, 2, dtype=torch.float16, head_dim=300) == "reference"
    ok, why = backends.get("cuda").can_run(OP, Inputs(CUDA, torch.float32, 300))
    assert not ok and "head sizes 1..256, got 300" in why
    ok, why = backends.get("cuda").can_run(OP, Inputs(CUDA, torch.float32, 0))
    assert not ok and "got 0" in why
    ok, why = backends.get("triton").can_run(OP, Inputs(CUDA, torch.float32, 300))
    assert not ok and "head sizes <= 256, got 300" in why
    ok, why = backends.get("cuda").can_run(OP, Inputs(CUDA, torch.int32, 64))
    assert not ok and "int32" in why
    with ops.backend("cuda"), pytest.raises(RuntimeError, match=r"forced backend 'cuda' cannot run: .*got 300"):
        choose(OP, CUDA, 2, dtype=torch.float32, head_dim=300)


def test_choose_backend_is_marked_constant_as_torch_marks_it():
    """choice._constant_result stands in for torch.compiler.assume_constant_result (whose
    import of torch._dynamo costs seconds): it must set what torch's decorator sets."""
    import torch._dynamo

    marked = torch._dynamo.assume_constant_result(lambda: 0)
    ours = choice._constant_result(lambda: 0)
    attrs = {k for k in vars(marked) if k.startswith("_dynamo")}
    assert attrs and attrs == {k for k in vars(ours) if k.startswith("_dynamo")}
    assert all(getattr(ours, k) == getattr(marked, k) for k in attrs)
    assert ops.choose_backend._dynamo_marked_constant is True


def test_import_does_not_import_triton_and_cpu_ops_never_do():
    code = (
        "import sys, torch\n"
        "import diffkfc.ops as ops\n"
        "assert 'triton' not in sys.modules and 'torch._dynamo' not in sys.modules, 'eager import'\n"
        "q = torch.randn(1, 2, 8, 4); valid = torch.ones(1, 8, dtype=torch.bool)\n"
        "ops.dilated_mask_attention(q, q, q, valid, 100); ops.dilate_mask(valid, 1)\n"
        "ops.available_backends('cpu')\n"
        "assert 'triton' not in sys.modules, 'a CPU op imported triton'\n"
        "print('ok')\n"
    )
    env = {"PATH": "/usr/bin:/bin", "CUDA_VISIBLE_DEVICES": ""}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr[-3000:]


# ----------------------------------------------------------------------------- the float64 probe


def _conftest():
    spec = importlib.util.spec_from_file_location("ops_conftest", Path(__file__).with_name("conftest.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_float64_probe_skips_only_on_the_documented_refusal(monkeypatch):
    conftest = _conftest()
    documented = RuntimeError("PassManager::run failed")
    documented.__cause__ = RuntimeError("error: fp64 don't support largeK MMA")
    assert conftest._documented_fp64_refusal(documented)
    assert not conftest._documented_fp64_refusal(RuntimeError("CompilationError: at 12:4: dot of float64"))

    def raising(exc):
        def call(*args, **kwargs):
            raise exc
        return call

    monkeypatch.setattr(conftest.ops, "dilated_mask_attention", raising(documented))
    with pytest.raises(pytest.skip.Exception, match="float64 tl.dot does not lower"):
        conftest.takes_float64("triton", "cpu")
    monkeypatch.setattr(conftest.ops, "dilated_mask_attention", raising(ValueError("a regression")))
    with pytest.raises(ValueError, match="a regression"):
        conftest.takes_float64("triton", "cpu")
    assert conftest.takes_float64("cpp", "cpu") and not conftest.takes_float64("reference", "cpu")


def test_backward_of_every_backend_matches_the_reference():
    """Each backend's ``backward`` (the formula its autograd registration calls) against the
    reference's, for the ops with a backward, on the backends usable here."""
    gen = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(2, 2, 9, 4, generator=gen) for _ in range(3))
    valid = torch.rand(2, 9, generator=gen) < 0.6
    grad_out = torch.randn(2, 2, 9, 4, generator=gen)
    want = backends.get("reference").backward(OP, grad_out, q, k, v, valid, 2, 0.5)
    with torch.enable_grad():
        leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
        expected = torch.autograd.grad(ops.reference.dilated_mask_attention(*leaves, valid, 2, 0.5), leaves, grad_out)
    for a, b in zip(want, expected):
        torch.testing.assert_close(a, b)
    if ops.can_run("cpp", "cpu", OP)[0]:
        out, lse = torch.ops.diffkfc.dma_forward(q, k, v, valid, 2, 0.5)
        got = backends.get("cpp").backward(OP, grad_out, q, k, v, valid, out, lse, 2, 0.5)
        for a, b in zip(got, want):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    grad_loss, grad = torch.tensor([2.0, -1.0]), torch.randn(2, 5, 3, generator=gen)
    for name in ("reference", "cpp", "cuda"):
        torch.testing.assert_close(backends.get(name).backward("dct_smoothness", grad_loss, grad),
                                   grad_loss[:, None, None] * grad)
