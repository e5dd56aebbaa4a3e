"""Exponential moving average of a model's weights.

``shadow = decay_t · shadow + (1 - decay_t) · param`` after every optimiser step, with
the usual warm-up ``decay_t = min(decay, (1 + t) / (10 + t))`` (``t`` = updates so far)
so that early, poor weights are forgotten quickly. Buffers are copied, not averaged.

``every = k`` folds the parameters in once every ``k`` optimiser steps (at steps ``k, 2k,
…`` of the run) with the product of the ``k`` steps' decays, ``shadow = keep · shadow +
(1 - keep) · param``, ``keep = Π decay_t``: the same average for weights that move little
within ``k`` steps, for ``1/k`` of the memory traffic (the lerp reads and writes every
weight in fp32: 0.156 ms a step in a profile of the ``paper`` training step on an H200,
over a third of fused Adam's 0.42 ms). The schedule depends only on the step count, so a
resumed run folds exactly where an uninterrupted one does; a checkpoint's EMA holds the
steps up to the last fold.
The state dict uses the model's own ``state_dict`` keys, so ``ema.safetensors`` loads
straight into a fresh ``DiffKFC``.
"""
from __future__ import annotations

from typing import Mapping

import torch

__all__ = ["EMA"]


class EMA:
    """EMA weights of ``model`` (kept on the model's device, in the parameters' dtype)."""

    def __init__(self, model: torch.nn.Module, *, decay: float = 0.9999, warmup: bool = True,
                 every: int = 1) -> None:
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"EMA: decay must lie in [0, 1], got {decay}")
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"EMA: every must be an int >= 1, got {every!r}")
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.every = every
        self.num_updates = 0  # optimiser steps folded into the shadow
        self.num_steps = 0  # optimiser steps seen (update() calls)
        self._param_names = [n for n, _ in model.named_parameters()]
        self.shadow: dict[str, torch.Tensor] = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay_at(self, num_updates: int) -> float:
        if not self.warmup:
            return self.decay
        return min(self.decay, (1.0 + num_updates) / (10.0 + num_updates))

    def _lists(self, model: torch.nn.Module):
        """``(shadows, params, shadow buffers, buffers)`` of ``model``, built once per model
        (parameters are updated in place by the optimiser, so the lists stay valid)."""
        cached = getattr(self, "_cached", None)
        if cached is not None and cached[0] is model:
            return cached[1]
        params = dict(model.named_parameters())
        param_set = set(self._param_names)
        buffers = [(n, b) for n, b in model.state_dict(keep_vars=True).items() if n not in param_set]
        lists = ([self.shadow[n] for n in self._param_names], [params[n] for n in self._param_names],
                 [self.shadow[n] for n, _ in buffers], [b for _, b in buffers])
        self._cached = (model, lists)
        return lists

    def keep_over(self, start: int, stop: int) -> float:
        """``Π decay_at(t)`` for ``t`` in ``[start, stop)``: the shadow's share after folding
        the steps ``start … stop - 1`` in at once."""
        keep = 1.0
        for t in range(start, stop):
            keep *= self.decay_at(t)
        return keep

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """Count one optimiser step; every ``every``-th, fold the steps since the last fold
        in: ``torch._foreach_lerp_`` over cached parameter lists (one fused launch per
        dtype/device group, no ``state_dict()`` rebuilt); buffers copied."""
        self.num_steps += 1
        if self.num_steps % self.every:
            return
        keep = self.keep_over(self.num_updates, self.num_steps)
        shadows, current, shadow_bufs, bufs = self._lists(model)
        if shadows:
            torch._foreach_lerp_(shadows, [p.detach() for p in current], 1.0 - keep)
        if bufs:
            torch._foreach_copy_(shadow_bufs, [b.detach() for b in bufs])
        self.num_updates = self.num_steps

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, state: Mapping[str, torch.Tensor], *, num_updates: int,
                        num_steps: int | None = None) -> None:
        """The shadow and its counters: ``num_updates`` steps folded in, ``num_steps`` seen
        (default: ``num_updates``; a resumed run passes its step, which may lie past the last fold)."""
        num_steps = int(num_updates) if num_steps is None else int(num_steps)
        if not 0 <= int(num_updates) <= num_steps:
            raise ValueError(f"EMA.load_state_dict: need 0 <= num_updates <= num_steps, got {num_updates}, {num_steps}")
        missing = set(self.shadow) - set(state)
        if missing:
            raise ValueError(f"EMA.load_state_dict: missing keys {sorted(missing)[:5]}")
        with torch.no_grad():
            for k, v in self.shadow.items():
                v.copy_(state[k])
        self.num_updates = int(num_updates)
        self.num_steps = num_steps

    @torch.no_grad()
    def copy_to(self, model: torch.nn.Module) -> None:
        model.load_state_dict(self.shadow, strict=True)
