"""The whole sampling loop as one CUDA graph, cached per input signature.

A sampling call has two parts: preparing its inputs (text embeddings, the encoded
conditions and their cross-attention K/V, keyframe and world-guidance targets, the rows'
noise keys) and the loop (every denoising step with all its CFG passes, transition and
world-space guidance, and the scheduler). The loop reads nothing back to the host (each
step's coefficients are host floats fixed by the schedule, the noise is drawn from
counter-based keys, the operators' value checks run once before it), so it can be
recorded once as a CUDA graph and replayed: at batch 1 a step then costs its GPU time,
not the ~50 kernel launches of the network and the guidance.

:class:`LoopGraphs` keeps the recorded loops of one sampler, keyed by the signature of
their inputs (every tensor's shape, dtype and device, plus the non-tensor settings). A
call whose signature is cached copies its freshly prepared inputs into the recorded
input buffers and replays; a new signature records a new graph (after a one-step eager
warm-up on a side stream, as ``torch.cuda.graphs`` asks). Old graphs are dropped past
``capacity`` (each holds its own memory pool).

``backend="emulate"`` runs the same bookkeeping without CUDA: the recorded "graph" is the
loop re-run eagerly on the static buffers. It exists to test, on any device, that every
input of the loop is part of the signature and is refreshed before a replay.
"""
from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Any, Callable

import torch

__all__ = ["LoopGraphs", "flatten_tensors", "signature"]


def _leaves(obj: Any, out_t: list, out_c: list, path: str = "") -> None:
    if isinstance(obj, torch.Tensor):
        out_t.append(obj)
        out_c.append((path, "T", tuple(obj.shape), obj.dtype, obj.device.type, obj.device.index))
    elif obj is None or isinstance(obj, (bool, int, float, str)):
        out_c.append((path, obj))
    elif isinstance(obj, (tuple, list)):
        out_c.append((path, type(obj).__name__, len(obj)))
        for i, v in enumerate(obj):
            _leaves(v, out_t, out_c, f"{path}[{i}]")
    elif isinstance(obj, dict):
        for k in sorted(obj):
            _leaves(obj[k], out_t, out_c, f"{path}.{k}")
    elif dataclasses.is_dataclass(obj):
        out_c.append((path, type(obj).__name__))
        for f in dataclasses.fields(obj):
            _leaves(getattr(obj, f.name), out_t, out_c, f"{path}.{f.name}")
    elif hasattr(obj, "__dict__"):
        out_c.append((path, type(obj).__name__))
        for k in sorted(vars(obj)):
            _leaves(vars(obj)[k], out_t, out_c, f"{path}.{k}")
    else:
        raise TypeError(f"LoopGraphs: cannot record an input of type {type(obj).__name__} at {path or 'the root'}")


def flatten_tensors(state: Any) -> list[torch.Tensor]:
    """Every tensor of ``state`` (tensors, None, scalars, tuples, dicts, dataclasses and
    plain objects, nested) in a fixed order."""
    out_t: list = []
    _leaves(state, out_t, [])
    return out_t


def signature(state: Any) -> tuple:
    """What must match for a recorded loop to be replayed on ``state``: the structure,
    every non-tensor leaf, and every tensor's shape, dtype and device."""
    out_c: list = []
    _leaves(state, [], out_c)
    return tuple(out_c)


class _Recorded:
    def __init__(self, loop: Callable[[Any], torch.Tensor], state: Any, warmup: Callable[[Any], Any] | None,
                 backend: str) -> None:
        self.loop, self.state, self.backend = loop, state, backend
        self.static = flatten_tensors(state)
        self.graph = None
        self.out = None
        if backend == "cuda":
            device = self.static[0].device if self.static else torch.device("cuda")
            side = torch.cuda.Stream(device=device)
            side.wait_stream(torch.cuda.current_stream(device))
            with torch.cuda.stream(side):
                if warmup is not None:  # lazy initialisation (cuBLAS handles, autograd) outside the capture
                    warmup(state)
            torch.cuda.current_stream(device).wait_stream(side)
            self.graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self.graph, capture_error_mode="thread_local"):  # other threads' CUDA calls allowed
                self.out = loop(state)

    def refresh(self, state: Any) -> None:
        for dst, src in zip(self.static, flatten_tensors(state)):
            if dst is not src:
                dst.copy_(src)

    def replay(self) -> torch.Tensor:
        if self.graph is None:  # "emulate": the loop on the static buffers
            return self.loop(self.state)
        self.graph.replay()
        return self.out.clone()


class LoopGraphs:
    """Recorded sampling loops of one sampler (module doc).

    Args:
        backend: ``"cuda"`` (CUDA graphs) or ``"emulate"`` (module doc).
        capacity: graphs kept (least recently used dropped first).
    """

    def __init__(self, backend: str = "cuda", capacity: int = 4) -> None:
        if backend not in ("cuda", "emulate"):
            raise ValueError(f"LoopGraphs: backend must be 'cuda' or 'emulate', got {backend!r}")
        if capacity < 1:
            raise ValueError(f"LoopGraphs: capacity must be >= 1, got {capacity}")
        self.backend, self.capacity = backend, int(capacity)
        self._cache: OrderedDict[tuple, _Recorded] = OrderedDict()
        self.recorded = 0  # graphs recorded so far (cache misses)
        self.replayed = 0  # calls served

    def __len__(self) -> int:
        return len(self._cache)

    def clear(self) -> None:
        self._cache.clear()

    def run(self, key: tuple, state: Any, loop: Callable[[Any], torch.Tensor],
            warmup: Callable[[Any], Any] | None = None) -> torch.Tensor:
        """``loop(state)``, from the graph recorded for ``(key, signature(state))`` (recorded
        now on a miss). ``loop`` must read its inputs only from ``state``'s tensors and
        return one tensor; ``key`` holds what the loop's code depends on besides them."""
        full = (key, signature(state))
        rec = self._cache.get(full)
        if rec is None:
            rec = _Recorded(loop, state, warmup, self.backend)
            self.recorded += 1
            self._cache[full] = rec
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(full)
            rec.refresh(state)
        self.replayed += 1
        return rec.replay()
