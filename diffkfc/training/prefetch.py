"""Host-to-device copies of the next batch on a side stream, while the current step runs.

A training step's batch (features, mask, lengths, text embeddings: ~9 MB at the ``paper``
size, B 64, 132 frames) copied from pinned memory on the compute stream holds the GPU for
~0.19 ms a step (four copies, measured on an H200: ``benchmarks/RESULTS.md``): the
stream's kernels wait for the copy engine. :func:`prefetch_to_device` issues the copies
of item ``i + 1`` on a copy stream before it hands out item ``i``, so they run under
step ``i``'s kernels; the compute stream waits only for the copies of the item it uses
(an event), and every copied tensor is recorded on the compute stream, so the caching
allocator does not reuse its memory while that stream may still read it. The same
tensors arrive either way: a copy is a copy.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Iterable, Iterator

import torch

from .graphs import tensor_leaves

__all__ = ["prefetch_to_device", "side_stream"]

_SIDE: dict[int, torch.cuda.Stream] = {}


def side_stream(device: torch.device | str) -> torch.cuda.Stream:
    """The copy stream of ``device``, one per device for the process: the caching allocator
    keeps its blocks per stream, so a new stream for each call would allocate (``cudaMalloc``)
    its copies' memory afresh and keep the last one's reserved."""
    device = torch.device(device)
    index = device.index if device.index is not None else torch.cuda.current_device()
    if index not in _SIDE:
        _SIDE[index] = torch.cuda.Stream(torch.device("cuda", index))
    return _SIDE[index]


def prefetch_to_device(items: Iterable[Any], move: Callable[[Any], Any], device: torch.device | str) -> Iterator[Any]:
    """``move(item)`` for each item, in order, with the copies of the next item issued
    ahead on a side stream where ``device`` is CUDA (elsewhere, or with ``DIFFKFC_PREFETCH=0``:
    ``move`` item by item, on the current stream).

    ``move`` must only copy (``tensor.to(device, non_blocking=True)`` from pinned memory,
    for the copies to overlap) and may do host work (e.g. look up text embeddings); it is
    called one item ahead of the one handed out.
    """
    device = torch.device(device)
    setting = os.environ.get("DIFFKFC_PREFETCH", "")
    if setting not in ("", "0", "1"):
        raise ValueError(f"DIFFKFC_PREFETCH must be 0 or 1, got {setting!r}")
    if device.type != "cuda" or setting == "0":
        for item in items:
            yield move(item)
        return
    side = side_stream(device)
    source = iter(items)

    def fetch() -> tuple[Any, torch.cuda.Event] | None:
        try:
            item = next(source)
        except StopIteration:
            return None
        with torch.cuda.stream(side):
            moved = move(item)
            done = torch.cuda.Event()
            done.record(side)
        return moved, done

    ahead = fetch()
    while ahead is not None:
        moved, done = ahead
        main = torch.cuda.current_stream(device)
        main.wait_event(done)
        for t in tensor_leaves(moved):
            if t.is_cuda:
                t.record_stream(main)
        ahead = fetch()
        yield moved
