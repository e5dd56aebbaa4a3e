"""Shared pieces of the operator tests: backend parametrization and per-backend budgets.

Every test here is generic over the compiled backends: a test taking ``backend, device`` and
marked ``@pytest.mark.op(name)`` is parametrized with
``diffkfc.testing.backend_device_pairs(name)``, so the same tests check ``cpp`` on the CPU,
``cuda`` / ``triton`` on the GPU machine, and ``triton`` under ``TRITON_INTERPRET=1`` here.
The fixture ``examples`` gives the hypothesis budget of the case (smaller under the Triton
interpreter).
"""
from __future__ import annotations

import os
import re

import pytest
import torch

import diffkfc.ops as ops
from diffkfc.testing import backend_device_pairs


def pairs(op: str) -> list:
    """``pytest.param(backend, device)`` for every compiled backend of ``op`` usable here.

    An empty list would make the tests vanish silently, so a placeholder that skips with the
    reason is returned instead.
    """
    found = backend_device_pairs(op)
    if not found:
        why = ops.extension_status()["extension_reason"] or "no compiled backend for this device"
        return [pytest.param(None, None, marks=pytest.mark.skip(reason=f"no compiled backend for {op}: {why}"))]
    return [pytest.param(b, d, id=f"{b}-{d}") for b, d in found]


def interpreted(backend: str | None, device: str | None) -> bool:
    """Triton on the CPU runs in the (slow) interpreter: such cases get smaller budgets."""
    return backend == "triton" and device == "cpu" and os.environ.get("TRITON_INTERPRET") == "1"


def budget(backend: str | None, device: str | None, examples: int = 30) -> int:
    """Hypothesis ``max_examples`` for a backend: fewer under the Triton interpreter."""
    return max(4, examples // 5) if interpreted(backend, device) else examples


# The one documented case where a backend refuses float64: Triton's lowering of a float64
# ``tl.dot`` (DMMA) for sm_90, "fp64 don't support largeK MMA" (Triton 3.6; docs/DESIGN.md
# "Known gaps"). The kernels now multiply float64 tiles without tl.dot, so this should not
# occur; if a Triton build raises it, the float64 cases skip with the message. Any other
# error of the probe fails the test that asked.
FP64_DOT_UNSUPPORTED = re.compile(r"fp64 don'?t support largeK MMA")


def _documented_fp64_refusal(exc: BaseException) -> bool:
    """``exc`` (or an exception it was raised from) is Triton's fp64 ``tl.dot`` lowering error."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if FP64_DOT_UNSUPPORTED.search(str(exc)):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def takes_float64(backend: str, device: str) -> bool:
    """cpp, cuda and triton compute in double for float64 inputs.

    For triton a float64 probe runs first: it skips the calling test on the documented
    refusal above and re-raises anything else (a regression in the float64 path must fail).
    """
    if backend in ("cpp", "cuda"):
        return True
    if backend == "triton":
        q = torch.zeros(1, 1, 2, 4, dtype=torch.float64, device=device)
        try:
            with ops.backend("triton"):
                ops.dilated_mask_attention(q, q, q, torch.ones(1, 2, dtype=torch.bool, device=device), 1)
        except Exception as exc:
            if _documented_fp64_refusal(exc):
                pytest.skip(f"triton on {device}: float64 tl.dot does not lower here ({exc})")
            raise
        return True
    return False


def pytest_configure(config):
    config.addinivalue_line("markers", "op(name): parametrize backend, device over the compiled backends of op")


def pytest_generate_tests(metafunc):
    if {"backend", "device"} <= set(metafunc.fixturenames):
        marker = metafunc.definition.get_closest_marker("op")
        assert marker is not None, f"{metafunc.definition.name} takes backend, device but has no @pytest.mark.op"
        metafunc.parametrize(("backend", "device"), pairs(marker.args[0]))


@pytest.fixture
def examples(backend, device):
    """Hypothesis ``max_examples`` for this backend."""
    return budget(backend, device)


@pytest.fixture
def small(backend, device):
    """True where shapes should stay tiny (the Triton interpreter)."""
    return interpreted(backend, device)


@pytest.fixture
def float64_ok(backend, device):
    """Whether the backend takes float64 inputs (for gradcheck)."""
    return takes_float64(backend, device)
