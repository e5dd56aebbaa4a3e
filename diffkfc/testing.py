"""Shared test axes (STYLE item 6): devices, dtypes and the compiled backends present;
:func:`no_host_reads`, the detector of host syncs in a loop that must have none.

Used by the test-suite and the benchmarks; importing it never fails without a GPU or
without the compiled extension.
"""
from __future__ import annotations

import contextlib
import threading

import torch

from . import ops

HAS_CUDA = torch.cuda.is_available()
DEVICES = ["cpu"] + (["cuda"] if HAS_CUDA else [])
DTYPES = [torch.float32, torch.float16, torch.bfloat16]


def has_cuda_backend() -> bool:
    """A CUDA GPU and the compiled ``cuda`` backend (the kernel-variant tests need both)."""
    return HAS_CUDA and "cuda" in ops.available_backends("cuda")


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


_SYNCS = ("item", "tolist", "__bool__", "__int__", "__float__", "cpu", "numpy", "nonzero", "argwhere",
          "masked_select", "unique")
# the same reads as functions of torch (their output's size depends on the values)
_SYNC_FNS = ("nonzero", "argwhere", "masked_select", "unique")


# host data turned into tensors: on a GPU each is a host-to-device copy, which a CUDA graph
# capture refuses (pageable memory)
_FROM_HOST = ("tensor", "as_tensor", "from_numpy")


def _sync_index(index) -> str:
    """What in an index synchronises on a GPU ("" if nothing): host data that becomes an
    index tensor (a list or an array: a host-to-device copy from pageable memory), or a
    boolean mask (its ``nonzero`` reads the count back)."""
    for i in index if isinstance(index, tuple) else (index,):
        if isinstance(i, list) or (type(i).__module__ == "numpy" and hasattr(i, "shape")):
            return f"host data {i!r}"
        if isinstance(i, torch.Tensor) and i.dtype == torch.bool:
            return f"a boolean mask of shape {tuple(i.shape)}"
    return ""


@contextlib.contextmanager
def no_host_reads(where: str = "the loop"):
    """Any read of a tensor's values back to Python (what would sync a CUDA stream and end a
    graph capture), any host value written into a tensor or indexing one (a list or an
    array: a host-to-device copy, which a capture refuses) and any boolean-mask index (a
    hidden ``nonzero``) raise inside the block — in the thread that entered it (the jobs'
    writer thread converts the previous batch's motions while the sampling loop replays, as
    it should). ``where`` names the block in the message."""
    saved = {name: getattr(torch.Tensor, name) for name in (*_SYNCS, "__setitem__", "__getitem__")}
    saved_fns = {name: getattr(torch, name) for name in (*_FROM_HOST, *_SYNC_FNS)}
    owner = threading.get_ident()

    def forbid(name):
        def f(self, *a, **k):
            if threading.get_ident() != owner:
                return saved[name](self, *a, **k)
            raise AssertionError(f"host read inside {where}: Tensor.{name}")
        return f

    def forbid_fn(name):
        fn = saved_fns[name]

        def f(data, *a, **k):
            if threading.get_ident() != owner or (name == "as_tensor" and isinstance(data, torch.Tensor)):
                return fn(data, *a, **k)  # another thread, or no copy from the host
            raise AssertionError(f"host data copied into a tensor inside {where}: torch.{name}")
        return f

    def forbid_sync_fn(name):
        fn = saved_fns[name]

        def f(*a, **k):
            if threading.get_ident() != owner:
                return fn(*a, **k)
            raise AssertionError(f"host read inside {where}: torch.{name}")
        return f

    setitem, getitem = saved["__setitem__"], saved["__getitem__"]

    def checked_setitem(self, index, value):
        if threading.get_ident() == owner:
            if not isinstance(value, torch.Tensor):
                raise AssertionError(f"host value {value!r} written into a tensor inside {where}")
            what = _sync_index(index)
            if what:
                raise AssertionError(f"a tensor indexed by {what} inside {where}")
        return setitem(self, index, value)

    def checked_getitem(self, index):
        what = _sync_index(index) if threading.get_ident() == owner else ""
        if what:
            raise AssertionError(f"a tensor indexed by {what} inside {where}")
        return getitem(self, index)

    for name in _SYNCS:
        setattr(torch.Tensor, name, forbid(name))
    torch.Tensor.__setitem__ = checked_setitem
    torch.Tensor.__getitem__ = checked_getitem
    for name in _FROM_HOST:
        setattr(torch, name, forbid_fn(name))
    for name in _SYNC_FNS:
        setattr(torch, name, forbid_sync_fn(name))
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(torch.Tensor, name, fn)
        for name, fn in saved_fns.items():
            setattr(torch, name, fn)
