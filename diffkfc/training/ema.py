"""Exponential moving average of a model's weights.

``shadow = decay_t · shadow + (1 - decay_t) · param`` after every optimiser step, with
the usual warm-up ``decay_t = min(decay, (1 + t) / (10 + t))`` (``t`` = updates so far)
so that early, poor weights are forgotten quickly. Buffers are copied, not averaged.
The state dict uses the model's own ``state_dict`` keys, so ``ema.safetensors`` loads
straight into a fresh ``DiffKFC``.
"""
from __future__ import annotations

from typing import Mapping

import torch

__all__ = ["EMA"]


class EMA:
    """EMA weights of ``model`` (kept on the model's device, in the parameters' dtype)."""

    def __init__(self, model: torch.nn.Module, *, decay: float = 0.9999, warmup: bool = True) -> None:
        if not 0.0 <= decay <= 1.0:
            raise ValueError(f"EMA: decay must lie in [0, 1], got {decay}")
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.num_updates = 0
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

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """One EMA step: ``torch._foreach_lerp_`` over cached parameter lists (one fused
        launch per dtype/device group, no ``state_dict()`` rebuilt); buffers copied."""
        d = self.decay_at(self.num_updates)
        shadows, current, shadow_bufs, bufs = self._lists(model)
        if shadows:
            torch._foreach_lerp_(shadows, [p.detach() for p in current], 1.0 - d)
        if bufs:
            torch._foreach_copy_(shadow_bufs, [b.detach() for b in bufs])
        self.num_updates += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, state: Mapping[str, torch.Tensor], *, num_updates: int) -> None:
        missing = set(self.shadow) - set(state)
        if missing:
            raise ValueError(f"EMA.load_state_dict: missing keys {sorted(missing)[:5]}")
        with torch.no_grad():
            for k, v in self.shadow.items():
                v.copy_(state[k])
        self.num_updates = int(num_updates)

    @torch.no_grad()
    def copy_to(self, model: torch.nn.Module) -> None:
        model.load_state_dict(self.shadow, strict=True)
