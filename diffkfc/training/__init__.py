"""Training internals: the loop, distributed set-up, EMA, deterministic data order.

The public entry points live in :mod:`diffkfc.train` (``TrainConfig``, ``train``).
"""
from .config import TrainConfig

__all__ = ["TrainConfig"]
