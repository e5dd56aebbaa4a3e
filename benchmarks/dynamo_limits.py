"""Dynamo's recompile limit for benchmarks that compile one graph per shape or case."""
from __future__ import annotations

__all__ = ["raise_recompile_limit"]


def raise_recompile_limit(limit: int) -> None:
    """Keep at least ``limit`` compiled graphs per function (never lowers the setting). Past
    Dynamo's limit (8 by default) a ``dynamic=False`` function runs eagerly from then on, so a
    benchmark's "compiled" rows would time eager code (2026-12-24: bench_bias_grad's rows past
    the eighth shape read 2-8x slow that way; flex_attention falls back to a dense implementation)."""
    import torch._dynamo.config as dynamo_config

    for name in ("recompile_limit", "cache_size_limit"):  # the name changed across torch versions
        if hasattr(dynamo_config, name):
            setattr(dynamo_config, name, max(getattr(dynamo_config, name), int(limit)))
