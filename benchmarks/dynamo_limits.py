"""Dynamo's recompile limit for benchmarks that compile one graph per shape or case
(:func:`diffkfc.training.losses.raise_recompile_limit`). Past Dynamo's limit (8 by default) a
``dynamic=False`` function runs eagerly from then on, so a benchmark's "compiled" rows would
time eager code (2026-12-24: a column-sum benchmark's rows past the eighth shape read 2-8x slow
that way; flex_attention falls back to a dense implementation)."""
from __future__ import annotations

from diffkfc.training.losses import raise_recompile_limit

__all__ = ["raise_recompile_limit"]
