"""Shared test axes (STYLE item 6): devices, dtypes and the compiled backends present.

Used by the test-suite and the benchmarks; importing it never fails without a GPU or
without the compiled extension.
"""
from __future__ import annotations

import torch

from . import ops

HAS_CUDA = torch.cuda.is_available()
DEVICES = ["cpu"] + (["cuda"] if HAS_CUDA else [])
DTYPES = [torch.float32, torch.float16, torch.bfloat16]


def compiled_backends() -> list[str]:
    return [b for b in ("cpp", "cuda", "triton") if b in ops.available_backends()]


def backends_for(device: str, op: str = "dilated_mask_attention") -> list[str]:
    """Compiled backends implementing ``op`` that can run on ``device``."""
    implemented = ops.op_backends(op)
    return [b for b in compiled_backends() if b in implemented and ops.can_run(b, torch.device(device), op)[0]]


def backend_device_pairs(op: str = "dilated_mask_attention") -> list[tuple[str, str]]:
    """``(backend, device)`` for every compiled backend of ``op`` usable here."""
    return [(b, d) for d in DEVICES for b in backends_for(d, op)]


def run_process_group(cmd: list[str], *, timeout: float, env=None, cwd=None):
    """``subprocess.run(cmd)`` in its own process group, capturing text output.

    On timeout the whole group is killed — a ``torchrun`` launcher *and* its workers, so
    no orphaned rank lingers to meet a later run at its rendezvous — and
    ``subprocess.TimeoutExpired`` carries what was printed until then.
    """
    import os
    import signal
    import subprocess

    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise subprocess.TimeoutExpired(cmd, timeout, output=out, stderr=err) from None
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
