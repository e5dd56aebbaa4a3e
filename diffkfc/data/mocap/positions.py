"""Global joint positions from ``.npy`` / ``.npz`` arrays ``[T, J, 3]`` with a joint-name list.

``.npz``: the positions under ``positions`` / ``joints`` / ``joint_positions``, names
under ``joint_names`` / ``names``, optionally ``fps`` / ``mocap_framerate``. ``.npy``:
names from the caller (``--joint-names``), else a sidecar ``<stem>.joints.txt`` or
``joint_names.txt`` / ``joint_names.json`` in the same folder. Arrays are read with
``allow_pickle=False``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from .clip import MocapClip
from .errors import MocapError

__all__ = ["read_positions_clip", "read_joint_names"]

_POS_KEYS = ("positions", "joints", "joint_positions", "pos")
_NAME_KEYS = ("joint_names", "names")
_FPS_KEYS = ("fps", "frame_rate", "mocap_framerate")


def read_joint_names(path: "str | Path") -> list[str]:
    """Names from a ``.json`` list or a text file (one per line, or comma-separated)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise MocapError(path, f"cannot read joint names ({e.strerror or e})") from None
    if path.suffix.lower() == ".json":
        try:
            names = json.loads(text)
        except ValueError as e:
            raise MocapError(path, f"not JSON ({e.msg})", line=e.lineno) from None
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise MocapError(path, "expected a JSON list of joint names", line=1)
        return names
    return [n.strip() for line in text.splitlines() for n in line.split(",") if n.strip()]


def _sidecar(path: Path) -> "Path | None":
    for cand in (path.with_suffix(".joints.txt"), path.parent / "joint_names.txt",
                 path.parent / "joint_names.json"):
        if cand.is_file():
            return cand
    return None


def read_positions_clip(path: "str | Path", *, joint_names: "Sequence[str] | None" = None,
                        fps: "float | None" = None) -> MocapClip:
    """Read one positions file; ``fps`` (the caller's) wins over one stored in an npz.
    Raises :class:`MocapError` naming the file (and the first bad frame)."""
    path = Path(path)
    stored_fps = None
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as z:
                key = next((k for k in _POS_KEYS if k in z.files), None)
                if key is None:
                    raise MocapError(path, f"no positions array; expected one of {list(_POS_KEYS)}, "
                                           f"found {z.files}")
                arr = np.asarray(z[key])
                nk = next((k for k in _NAME_KEYS if k in z.files), None)
                if joint_names is None and nk is not None:
                    joint_names = [str(n) for n in z[nk].tolist()]
                fk = next((k for k in _FPS_KEYS if k in z.files), None)
                if fk is not None:
                    stored_fps = float(np.asarray(z[fk]).reshape(-1)[0])
        else:
            arr = np.load(path, allow_pickle=False)
    except MocapError:
        raise
    except (OSError, ValueError) as e:
        raise MocapError(path, f"not a readable numpy array ({e})") from None
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise MocapError(path, f"positions must have shape [T, J, 3], got {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise MocapError(path, "zero-length clip (0 frames)")
    if joint_names is None:
        side = _sidecar(path)
        if side is None:
            raise MocapError(path, "no joint names: pass --joint-names, store 'joint_names' in an npz, or put "
                                   f"{path.with_suffix('.joints.txt').name} beside it")
        joint_names = read_joint_names(side)
    names = tuple(str(n) for n in joint_names)
    if len(names) != arr.shape[1]:
        raise MocapError(path, f"{arr.shape[1]} joints in the array but {len(names)} joint names")
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr).reshape(len(arr), -1).all(1)
    if bad.any():
        k = int(np.argmax(bad))
        raise MocapError(path, f"{int(bad.sum())} frame(s) with NaN/inf values, the first is frame {k}", frame=k)
    rate = fps if fps is not None else stored_fps
    if rate is None or not rate > 0:
        raise MocapError(path, "frame rate unknown: pass --src-fps (or store 'fps' in the npz)")
    return MocapClip(str(path), names, arr, float(rate), None, None)
