"""Shared test axes (STYLE item 6) and session set-up.

Triton kernels run on the CPU through Triton's interpreter when no GPU is present, so
``TRITON_INTERPRET=1`` is set here, before anything imports triton.
"""
import os

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

import diffkfc.ops as ops  # noqa: E402  (after TRITON_INTERPRET)

HAS_CUDA = torch.cuda.is_available()
DEVICES = ["cpu"] + (["cuda"] if HAS_CUDA else [])
DTYPES = [torch.float32, torch.float16, torch.bfloat16]
COMPILED_BACKENDS = [b for b in ("cpp", "cuda", "triton") if b in ops.available_backends()]


def backends_for(device: str, op: str = "dilated_mask_attention") -> list[str]:
    """Compiled backends implementing ``op`` that can run on ``device``."""
    implemented = ops._OP_BACKENDS[op]
    return [b for b in COMPILED_BACKENDS if b in implemented and ops.can_run(b, torch.device(device))[0]]


def backend_device_pairs(op: str = "dilated_mask_attention") -> list:
    """``(backend, device)`` parameters for every compiled backend of ``op`` here."""
    return [pytest.param(b, d, id=f"{b}-{d}") for d in DEVICES for b in backends_for(d, op)]


gpu = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA GPU (run scripts/gpu_check.sh on the device machine)")


def pytest_report_header(config):
    return f"diffkfc backends: {ops.available_backends()}; status: {ops.extension_status()}"
