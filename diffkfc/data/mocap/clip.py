"""``MocapClip``: what every reader returns, before mapping to a target skeleton."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["MocapClip"]


class MocapClip(NamedTuple):
    """Global joint positions of one file, in the file's own units and axes.

    ``unit_scale`` is the metres-per-file-unit factor when the format states it (Acclaim's
    ``:units length``), else ``None`` (detected later); ``where`` is the location quoted when
    a joint cannot be mapped (e.g. the BVH hierarchy's line range).
    """

    file: str
    joint_names: tuple[str, ...]
    positions: np.ndarray  # [T, J, 3] float64
    fps: float
    unit_scale: "float | None" = None
    where: "int | None" = None  # line of the joint definitions, for errors
