"""Training: the loop, losses, distributed set-up, EMA, deterministic data order.

Python::

    from diffkfc.training import TrainConfig, train
    ckpt = train(TrainConfig(data="data/deepmimic", preset="small", max_steps=20_000, out="runs/small"))

``diffkfc train`` (:mod:`diffkfc.cli.train`) is the command line over it.
"""
from __future__ import annotations

from pathlib import Path

from .config import TrainConfig

__all__ = ["TrainConfig", "train"]


def train(cfg: TrainConfig) -> Path:
    """Run training; returns the final checkpoint directory (see :mod:`diffkfc.training.loop`)."""
    from .loop import train as _train

    return _train(cfg)
