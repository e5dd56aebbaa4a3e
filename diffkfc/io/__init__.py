"""Motion files in and out: our ``.npz``, BVH (write and read), stick-figure gif/mp4.

Importing this package needs only numpy; matplotlib is imported when rendering, the
rotation helpers (``diffkfc.data.rotations``) when a BVH is written or read, and the
skeleton registry (``diffkfc.data``) when :func:`export_motion` looks a skeleton up.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Mapping

from .atomic import atomic_write, atomic_write_bytes, atomic_write_text
from .bvh import BvhMotion, bvh_to_skeleton, positions_to_bvh, read_bvh
from .npz import FORMAT_VERSION, MotionFileError, MotionRecord, load_motion_npz, save_motion_npz
from .render import render_motion

__all__ = [
    "atomic_write", "atomic_write_bytes", "atomic_write_text",
    "BvhMotion", "bvh_to_skeleton", "positions_to_bvh", "read_bvh",
    "FORMAT_VERSION", "MotionFileError", "MotionRecord", "load_motion_npz", "save_motion_npz",
    "render_motion", "export_motion", "EXPORT_FORMATS",
]

EXPORT_FORMATS = ("bvh", "gif", "mp4")


def export_motion(npz_path, out: str | os.PathLike | Mapping[str, str | os.PathLike] | None = None,
                  formats: Iterable[str] = ("bvh", "gif"), *, skeleton=None, bvh_scale: float = 100.0,
                  **render_kw) -> dict[str, Path]:
    """Convert one of our motion ``.npz`` files to other formats; returns ``{format: path}``.

    ``out`` is a directory (files are named ``<npz stem>.<format>``; default: the npz's
    directory) or a mapping ``{format: path}``, which then also decides the formats.
    The skeleton is ``diffkfc.data.get_skeleton(<name stored in the npz>)`` unless given.
    Only the first ``length`` frames are exported; the stored fps, keyframes and text
    (as the title) are used. ``render_kw`` goes to :func:`render_motion`.
    """
    npz_path = Path(npz_path)
    if isinstance(out, Mapping):
        targets = {str(k).lower().lstrip("."): Path(v) for k, v in out.items()}
    else:
        fmts = [str(f).lower().lstrip(".") for f in ([formats] if isinstance(formats, str) else formats)]
        out_dir = npz_path.parent if out is None else Path(out)
        targets = {f: out_dir / f"{npz_path.stem}.{f}" for f in fmts}
    unknown = sorted(set(targets) - set(EXPORT_FORMATS))
    if unknown or not targets:
        raise ValueError(f"formats must be a non-empty subset of {EXPORT_FORMATS}, got {sorted(targets)}")
    record = load_motion_npz(npz_path)
    if skeleton is None:
        try:
            from diffkfc.data import get_skeleton
        except ImportError:  # diffkfc.data without its package __init__
            from diffkfc.data.skeleton import get_skeleton
        skeleton = get_skeleton(record.skeleton)
    joints = record.joints[: record.length]
    written: dict[str, Path] = {}
    for fmt, target in targets.items():
        if fmt == "bvh":
            written[fmt] = positions_to_bvh(joints, skeleton, target, fps=record.fps, scale=bvh_scale)
        else:
            kw = dict(fps=record.fps, keyframe_idx=record.keyframe_idx, title=record.text, **render_kw)
            written[fmt] = render_motion(joints, skeleton, target, **kw)
    return written
