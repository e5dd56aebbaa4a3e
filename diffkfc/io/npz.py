"""Our motion file: one ``.npz`` per generated motion (SPEC §7 "Outputs").

Layout (``np.savez``, stored uncompressed, read with ``allow_pickle=False``, never pickled;
zlib saved ~10 % of a motion's bytes for ~50x the write time, which capped ``--jobs``
at ~100 motions/s per writer thread; files written compressed by older versions read
the same):

================  =====================  =============================================
key               dtype / shape          meaning
================  =====================  =============================================
format_version    int64 []               ``FORMAT_VERSION``
features          float32 [T_f, F]       features, T_f = T or T - 1 (``F = 0``: none)
joints            float32 [T, J, 3]      joint positions, metres, y up
text              str []                 the prompt
keyframe_idx      int64 [K]              keyframe frame indices, in ``[0, length)``
settings_json     str []                 sampling settings, ``json.dumps(sort_keys=True)``
seed              int64 []               random seed
model_id          str []                 checkpoint / model identifier
skeleton          str []                 skeleton registry name (``diffkfc.data.get_skeleton``)
fps               float64 []             frame rate
length            int64 []               valid frames, ``1 <= length <= T``
extra.<name>      any non-object array   caller-defined extras
================  =====================  =============================================
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ._checks import check_fps, check_joints, check_keyframe_idx
from .atomic import atomic_write

__all__ = ["FORMAT_VERSION", "MotionFileError", "MotionRecord", "save_motion_npz", "load_motion_npz"]

FORMAT_VERSION = 1
_EXTRA = "extra."
_REQUIRED = ("format_version", "features", "joints", "text", "keyframe_idx", "settings_json",
             "seed", "model_id", "skeleton", "fps", "length")


class MotionFileError(ValueError):
    """A motion file exists but is corrupt, truncated, or lacks a key."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class MotionRecord:
    """A loaded motion file. Arrays are read-only; ``joints[:length]`` is the motion."""

    features: np.ndarray
    joints: np.ndarray
    text: str
    keyframe_idx: np.ndarray
    settings: dict
    seed: int
    model_id: str
    skeleton: str
    fps: float
    length: int
    extra: dict = field(default_factory=dict)


def _json_default(o: Any):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def save_motion_npz(path, *, features, joints, text: str, keyframe_idx, settings: Mapping[str, Any],
                    seed: int, model_id: str, skeleton: str, fps: float, length: int,
                    extra: Mapping[str, Any] | None = None, fsync: bool = True) -> Path:
    """Check the arguments and write them atomically to ``path`` (see the module docstring;
    ``fsync``: as :func:`~diffkfc.io.atomic_write`).

    ``features=None`` stores an empty ``[T, 0]`` array. Raises ``ValueError``/``TypeError``
    naming the bad argument; nothing is written then. Returns the path.
    """
    joints = check_joints(joints).astype(np.float32)
    t = joints.shape[0]
    if features is None:
        features = np.zeros((t, 0), np.float32)
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2 or features.shape[0] not in (t, t - 1):
        raise ValueError(f"features must have shape [T_f, F] with T_f = T or T - 1 (T = {t} from joints), "
                         f"got {tuple(features.shape)}")
    if not np.isfinite(features).all():
        raise ValueError("features contains NaN/inf values")
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or not 1 <= length <= t:
        raise ValueError(f"length must be an int in [1, {t}] (T of joints), got {length!r}")
    keyframe_idx = check_keyframe_idx(keyframe_idx, int(length))
    for name, value in (("text", text), ("model_id", model_id), ("skeleton", skeleton)):
        if not isinstance(value, str):
            raise TypeError(f"{name} must be a str, got {type(value).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if not isinstance(settings, Mapping):
        raise TypeError(f"settings must be a dict, got {type(settings).__name__}")
    try:
        settings_json = json.dumps(dict(settings), sort_keys=True, allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as e:
        raise ValueError(f"settings must be JSON-serializable: {e}") from e
    arrays = dict(format_version=np.int64(FORMAT_VERSION), features=features, joints=joints,
                  text=np.str_(text), keyframe_idx=keyframe_idx, settings_json=np.str_(settings_json),
                  seed=np.int64(seed), model_id=np.str_(model_id), skeleton=np.str_(skeleton),
                  fps=np.float64(check_fps(fps)), length=np.int64(length))
    for key, value in (extra or {}).items():
        arr = np.asarray(value)
        if not isinstance(key, str) or not key or arr.dtype.hasobject:
            raise ValueError(f"extra[{key!r}] must be a non-empty str key with a numeric or str array value")
        arrays[_EXTRA + key] = arr

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path, write, fsync=fsync)
    return Path(path)


def load_motion_npz(path) -> MotionRecord:
    """Read a file written by :func:`save_motion_npz`.

    Raises ``FileNotFoundError`` for a missing file and :class:`MotionFileError` (a
    ``ValueError``) naming the file, and the key where there is one, for anything corrupt.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"motion file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _REQUIRED if k not in z.files]
            if missing:
                raise MotionFileError(f"{path}: missing key(s) {', '.join(map(repr, missing))}")
            data = {k: z[k] for k in z.files}
    except MotionFileError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise MotionFileError(f"{path}: not a readable motion .npz ({type(e).__name__}: {e})") from e

    def scalar(key, kind):
        try:
            return kind(data[key].item()) if data[key].shape == () else kind(data[key])
        except (TypeError, ValueError) as e:
            raise MotionFileError(f"{path}: key {key!r} is not a scalar {kind.__name__}") from e

    version = scalar("format_version", int)
    if version > FORMAT_VERSION:
        raise MotionFileError(f"{path}: format_version {version} is newer than this diffkfc ({FORMAT_VERSION})")
    joints, features = data["joints"], data["features"]
    if joints.ndim != 3 or joints.shape[-1] != 3:
        raise MotionFileError(f"{path}: key 'joints' has shape {joints.shape}, expected [T, J, 3]")
    if features.ndim != 2 or features.shape[0] not in (joints.shape[0], joints.shape[0] - 1):
        raise MotionFileError(f"{path}: key 'features' has shape {features.shape}, expected [T or T-1, F] "
                              f"(T = {joints.shape[0]})")
    try:
        settings = json.loads(scalar("settings_json", str))
    except json.JSONDecodeError as e:
        raise MotionFileError(f"{path}: key 'settings_json' is not valid JSON ({e})") from e
    extra = {k[len(_EXTRA):]: _readonly(v) for k, v in data.items() if k.startswith(_EXTRA)}
    return MotionRecord(
        features=_readonly(features), joints=_readonly(joints), text=scalar("text", str),
        keyframe_idx=_readonly(data["keyframe_idx"].astype(np.int64).reshape(-1)), settings=settings,
        seed=scalar("seed", int), model_id=scalar("model_id", str), skeleton=scalar("skeleton", str),
        fps=scalar("fps", float), length=scalar("length", int), extra=extra)
