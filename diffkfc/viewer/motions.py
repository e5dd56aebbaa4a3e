"""What the viewer page shows: the motions of a folder, in the compact form the page reads.

A folder is a sampling output folder (``<id>.npz`` + ``manifest.jsonl``) or any folder of
our ``.npz`` motion files (:mod:`diffkfc.io.npz`). Each motion becomes one JSON object:

* ``id`` (the file stem), ``file``, ``text``, ``length``, ``fps``, ``seed``, ``model_id``,
  ``settings``, ``keyframes`` (the ``keyframe_idx``, sorted, unique);
* ``status`` and ``message`` from the manifest (``"-"`` when the folder has none);
* ``skeleton``, ``joint_names`` and ``parents`` (from :mod:`diffkfc.data.skeleton`; an
  unknown skeleton, or one whose joint count differs, gives ``parents = []``: joints only);
* ``joints``: the first ``length`` frames, ``[length, J, 3]`` row-major, rounded to whole
  millimetres and stored as little-endian ``int16`` (``"i2"``, when every value fits in
  +-32.767 m) or ``int32`` (``"i4"``), base64 — position = integer x ``scale`` metres.

Manifest records of jobs that wrote no ``.npz`` (errors) are listed apart (``failed``) so
the page's table shows them. The manifest is ``manifest.jsonl`` together with any
``manifest.rank<r>.jsonl`` parts of an unfinished run: the latest record of each job line,
as :func:`diffkfc.sampling.jobs.read_manifest` reads it (not imported here: that module
needs torch; the viewer needs only numpy).
"""
from __future__ import annotations

import base64
import json
import warnings
from pathlib import Path

import numpy as np

from diffkfc.io.npz import MotionFileError, load_motion_npz

__all__ = ["NoMotionsError", "MM", "encode_joints", "decode_joints", "read_manifest_records", "collect_motions"]

MM = 0.001  # metres per stored unit
_I2_MAX = np.iinfo(np.int16).max


class NoMotionsError(ValueError):
    """The folder holds no readable motion ``.npz`` file."""


def encode_joints(joints) -> dict:
    """``[T, J, 3]`` metres -> ``{"dtype", "scale", "shape", "b64"}`` (whole millimetres)."""
    mm = np.rint(np.asarray(joints, np.float64) / MM)
    dtype = "<i2" if np.abs(mm).max(initial=0) <= _I2_MAX else "<i4"
    raw = mm.astype(dtype).tobytes(order="C")
    return {"dtype": dtype[1:], "scale": MM, "shape": list(np.shape(joints)),
            "b64": base64.b64encode(raw).decode("ascii")}


def decode_joints(blob: dict) -> np.ndarray:
    """Inverse of :func:`encode_joints` (what the page's JavaScript does), in metres."""
    arr = np.frombuffer(base64.b64decode(blob["b64"]), dtype="<" + blob["dtype"])
    return arr.reshape(blob["shape"]).astype(np.float64) * blob["scale"]


def read_manifest_records(directory: Path) -> list[dict]:
    """The latest record of every job line of ``directory``'s manifest (``[]`` without one)."""
    files = [directory / "manifest.jsonl"] if (directory / "manifest.jsonl").is_file() else []
    files += sorted(directory.glob("manifest.rank*.jsonl"))
    latest: dict[int, dict] = {}
    for path in files:
        for raw in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(raw)
            except json.JSONDecodeError:
                continue  # empty, or a line cut by a kill
            if not isinstance(rec, dict) or not isinstance(rec.get("line"), int):
                continue
            old = latest.get(rec["line"])
            if old is None or rec.get("time", 0) >= old.get("time", 0):
                latest[rec["line"]] = rec
    return [latest[k] for k in sorted(latest)]


def _skeleton_info(name: str, num_joints: int) -> tuple[list[str], list[int]]:
    from diffkfc.data.skeleton import SKELETONS

    sk = SKELETONS.get(name)
    if sk is None or sk.num_joints != num_joints:
        return [f"joint{j}" for j in range(num_joints)], []
    return list(sk.joints), list(sk.parents)


def _motion(path: Path, manifest: dict | None) -> dict:
    rec = load_motion_npz(path)
    joints = np.asarray(rec.joints[: rec.length], np.float64)
    names, parents = _skeleton_info(rec.skeleton, joints.shape[1])
    return {
        "id": path.stem, "file": path.name, "text": rec.text, "length": int(rec.length), "fps": float(rec.fps),
        "seed": int(rec.seed), "model_id": rec.model_id, "settings": rec.settings,
        "keyframes": sorted({int(k) for k in rec.keyframe_idx}),
        "status": manifest.get("status", "-") if manifest else "-",
        "message": manifest.get("message", "") if manifest else "",
        "skeleton": rec.skeleton, "joint_names": names, "parents": parents,
        "joints": encode_joints(joints),
    }


def collect_motions(directory) -> tuple[list[dict], list[dict]]:
    """``(motions, failed)`` of ``directory`` (see the module docstring), motions in manifest
    order, then the other files by name.

    Raises ``FileNotFoundError`` / ``NotADirectoryError`` for a bad path and
    :class:`NoMotionsError` when no ``.npz`` reads as a motion. A ``.npz`` that is not one
    of our motion files is skipped with a warning naming it.
    """
    directory = Path(directory)
    if not directory.exists():
        raise FileNotFoundError(f"no such directory: {directory}")
    if not directory.is_dir():
        raise NotADirectoryError(f"not a directory: {directory}")
    manifest = read_manifest_records(directory)
    by_id = {r["id"]: r for r in manifest if isinstance(r.get("id"), str)}
    order = {job_id: i for i, job_id in enumerate(by_id)}
    files = sorted(directory.glob("*.npz"), key=lambda p: (order.get(p.stem, len(order)), p.name))
    motions, skipped = [], []
    for path in files:
        try:
            motions.append(_motion(path, by_id.get(path.stem)))
        except MotionFileError as e:
            skipped.append(path.name)
            warnings.warn(f"viewer: skipping {path}: {e}", stacklevel=2)
    if not motions:
        what = f"{len(files)} .npz file(s), none a motion file ({', '.join(skipped)})" if files else "no .npz files"
        raise NoMotionsError(f"{directory} holds no motions to view: {what}; "
                             "expected the output folder of `diffkfc sample` or `diffkfc demo`")
    have = {m["id"] for m in motions}
    failed = [{"id": r.get("id") or f"line {r['line']}", "status": r.get("status", "?"),
               "message": r.get("message", "")} for r in manifest if r.get("id") not in have]
    return motions, failed
