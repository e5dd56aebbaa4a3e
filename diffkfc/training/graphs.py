"""The whole training step as one CUDA graph per batch shape (``diffkfc train --step-graphs``).

``torch.compile(mode="reduce-overhead")`` records the loss's forward and backward as CUDA
graphs, but the host still runs the rest of a step: the autograd engine's hand-over
between the two graphs, one ``AccumulateGrad`` per parameter, gradient clipping, the
optimiser, and cudagraph trees' bookkeeping. At the ``paper`` size (238 parameters) that
host work was ~20 ms per step on an H100 whatever the batch length, while the GPU work of
a 96-frame batch was ~10.6 ms (``benchmarks/RESULTS.md``, 2026-12-22): the step was
host-bound. :class:`StepGraphs` records everything between the draws and the EMA —
:func:`~diffkfc.training.losses.loss_from_draws` (eager or compiled with the default
mode), ``backward``, ``clip_grad_norm_`` and ``Adam.step`` — as one graph, PyTorch's
"whole network capture" (CUDA semantics notes, CUDA graphs), so that a step costs the
host a few launches.

How a step runs (:meth:`StepGraphs.run`):

* the key is the shapes, dtypes and devices of the step's input tensors (the batch's
  features and mask, the text embeddings, every tensor of the draws), in order;
* a key's first ``warmup`` steps run eagerly on a side stream (lazy initialisation —
  optimiser state, cuBLAS workspaces, a compiled shape — must happen outside a capture);
* the next one records the graph on copies of its inputs ("static inputs"), then every
  step of that key copies its inputs into them (one ``_foreach_copy_``), replays the graph
  and returns clones of its outputs (the next replay overwrites them);
* a capture that fails (an operation that syncs with the host, say) is reported once
  with a warning and that key runs eagerly from then on: nothing of the step is lost,
  since a capture executes nothing;
* each graph keeps its own memory (the activations of its batch shape), so at most
  ``max_graphs`` are recorded (default 16); keys past that run eagerly, with one warning.
  Batches padded to a few lengths (``--length-bucket``) need only a few.

The draws (keyframes, dropout, ``t``, ε from the step's own ``torch.Generator``) stay
outside the graph, as does the EMA update (its weight changes every step during warm-up);
dropout inside the network draws from the default CUDA generator, which graphs replay
correctly (each replay reads the generator's seed and offset, and ``seed_globals`` reseeds
it every step). The learning rate is read when a key is captured: the training loop keeps
it constant. Adam is recorded with ``capturable=True`` (the flag is set for the capture
only, so checkpoints keep the run's own setting).
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import warnings
from typing import Any, Callable

import torch

__all__ = ["StepGraphs", "tensor_leaves", "check_step_graphs"]

log = logging.getLogger(__name__)


def _walk(obj: Any, leaves: list[torch.Tensor], seen: set[int]) -> Any:
    """Append the tensors in ``obj`` to ``leaves`` (see :func:`tensor_leaves`) and return its
    structure: what, besides the tensors' shapes, a graph depends on (which optional parts
    are None, the plain values)."""
    if isinstance(obj, torch.Tensor):
        if id(obj) not in seen:
            seen.add(id(obj))
            leaves.append(obj)
        return "T"
    if isinstance(obj, (tuple, list)):
        return tuple(_walk(x, leaves, seen) for x in obj)
    if isinstance(obj, dict):
        return tuple((k, _walk(obj[k], leaves, seen)) for k in sorted(obj, key=str))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        items = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
    elif hasattr(obj, "__dict__") and not isinstance(obj, (type, torch.nn.Module)):
        items = sorted(vars(obj).items())
    else:
        return obj if obj is None or isinstance(obj, (bool, int, float, str)) else type(obj).__name__
    return (type(obj).__name__,) + tuple((k, _walk(v, leaves, seen)) for k, v in items)


def tensor_leaves(obj: Any) -> list[torch.Tensor]:
    """The tensors in ``obj`` (tensors, tuples / lists, dicts, dataclasses and objects with a
    ``__dict__``), depth first in a fixed order, each tensor object once (a tensor reached
    twice, e.g. the keyframe values that are the batch's features, is listed at its first
    place). Two objects of the same structure give leaves that pair up position by position."""
    leaves: list[torch.Tensor] = []
    _walk(obj, leaves, set())
    return leaves


def check_step_graphs(device: torch.device, *, distributed: bool = False, compile_mode: str = "") -> None:
    """Raise a clear error where whole-step graphs cannot run."""
    if device.type != "cuda":
        raise ValueError(f"step_graphs: whole-step CUDA graphs need a CUDA device, got {device}")
    if distributed:
        raise ValueError("step_graphs: not supported with several processes (DDP's gradient all-reduce "
                         "runs outside a graph); leave it off or train on one GPU")
    if compile_mode in ("reduce-overhead", "max-autotune"):
        raise ValueError(f"step_graphs: the whole step is one CUDA graph already; compile mode {compile_mode!r} "
                         "would record graphs inside it (use --compile with the default mode)")


@dataclasses.dataclass
class _Graph:
    graph: Any  # torch.cuda.CUDAGraph, or None where the capture failed (the key runs eagerly)
    static: list[torch.Tensor]
    outputs: dict[str, Any]


class StepGraphs:
    """One CUDA graph per input signature of ``update(*inputs) -> dict of outputs``.

    ``update`` must do all its work on the GPU without reading anything back; the optimiser
    whose ``step`` it calls is given so that it can be recorded with ``capturable=True``.
    ``warmup``: eager steps of a key before it is recorded (>= 1); ``max_graphs``: keys
    recorded at most (the rest run eagerly).
    """

    def __init__(self, optimizer: torch.optim.Optimizer | None = None, *, warmup: int = 1,
                 max_graphs: int = 16) -> None:
        if int(warmup) < 1:
            raise ValueError(f"StepGraphs: warmup must be >= 1, got {warmup}")
        if int(max_graphs) < 1:
            raise ValueError(f"StepGraphs: max_graphs must be >= 1, got {max_graphs}")
        self.optimizer = optimizer
        self.warmup = int(warmup)
        self.max_graphs = int(max_graphs)
        self._capped = False
        self.graphs: dict[Any, _Graph] = {}
        self.eager_steps: dict[Any, int] = {}
        self.replays = 0
        self._side: torch.cuda.Stream | None = None

    def key(self, inputs: tuple) -> Any:
        return self._signature(inputs)[0]

    @staticmethod
    def _signature(inputs: tuple) -> tuple[Any, list[torch.Tensor]]:
        """``(key, leaves)`` in one walk of the inputs."""
        leaves: list[torch.Tensor] = []
        structure = _walk(inputs, leaves, set())
        return (structure,) + tuple((tuple(t.shape), t.dtype, str(t.device)) for t in leaves), leaves

    def run(self, update: Callable[..., dict[str, Any]], inputs: tuple) -> dict[str, Any]:
        key, leaves = self._signature(inputs)
        entry = self.graphs.get(key)
        if entry is None:
            if self.eager_steps.get(key, 0) < self.warmup:
                self.eager_steps[key] = self.eager_steps.get(key, 0) + 1
                return self._eager_on_side_stream(update, inputs)
            if sum(e.graph is not None for e in self.graphs.values()) >= self.max_graphs:
                if not self._capped:
                    self._capped = True
                    warnings.warn(f"step_graphs: {self.max_graphs} batch shapes recorded already; steps of new "
                                  "shapes run eagerly (pad batches to a few lengths: --length-bucket 32)",
                                  RuntimeWarning, stacklevel=3)
                return self._eager_on_side_stream(update, inputs)
            entry = self.graphs[key] = self._capture(update, inputs)
        if entry.graph is None:
            return update(*inputs)
        torch._foreach_copy_(entry.static, leaves)
        entry.graph.replay()
        self.replays += 1
        return {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in entry.outputs.items()}

    def _stream(self, device: torch.device) -> torch.cuda.Stream:
        if self._side is None:
            self._side = torch.cuda.Stream(device)
        return self._side

    def _eager_on_side_stream(self, update, inputs: tuple) -> dict[str, Any]:
        device = tensor_leaves(inputs)[0].device
        side, main = self._stream(device), torch.cuda.current_stream(device)
        side.wait_stream(main)
        with torch.cuda.stream(side):
            out = update(*inputs)
        main.wait_stream(side)
        return out

    def _capture(self, update, inputs: tuple) -> _Graph:
        device = tensor_leaves(inputs)[0].device
        static_inputs = copy.deepcopy(inputs)  # the structure kept, aliasing included (deepcopy's memo)
        static = tensor_leaves(static_inputs)
        groups = self.optimizer.param_groups if self.optimizer is not None else []
        saved = [g.get("capturable", False) for g in groups]
        graph = torch.cuda.CUDAGraph()
        torch.cuda.synchronize(device)
        rng = torch.cuda.default_generators[device.index if device.index is not None else torch.cuda.current_device()]
        rng_saved = rng.clone_state() if hasattr(rng, "clone_state") else None
        try:
            for g in groups:
                g["capturable"] = True
            # thread_local: CUDA calls of other threads (the data loader's pin-memory thread allocating
            # pinned buffers) do not invalidate the capture, as they would in the default global mode
            with torch.cuda.graph(graph, stream=self._stream(device), capture_error_mode="thread_local"):
                outputs = update(*static_inputs)
        except Exception as exc:  # noqa: BLE001 — any capture failure leaves this key eager
            torch.cuda.synchronize(device)
            if rng_saved is not None:  # a failed capture leaves the generator in capture mode (dropout
                rng.graphsafe_set_state(rng_saved)  # would then fail eagerly): back to its state before
            warnings.warn(f"step_graphs: the training step could not be recorded as a CUDA graph for inputs of "
                          f"shapes {[tuple(t.shape) for t in static][:3]}...; it runs eagerly for them "
                          f"({type(exc).__name__}: {str(exc)[:200]})", RuntimeWarning, stacklevel=3)
            return _Graph(None, [], {})
        finally:
            for g, flag in zip(groups, saved):
                g["capturable"] = flag
        log.debug("step_graphs: recorded a graph for %s", [tuple(t.shape) for t in static][:3])
        return _Graph(graph, static, outputs)
