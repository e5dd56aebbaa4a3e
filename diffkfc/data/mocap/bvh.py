"""BVH reader with line numbers: hierarchy (OFFSET, CHANNELS in any order, position
channels on any joint, End Sites) and MOTION data -> global joint positions by forward
kinematics, in file units and axes.

Rules (as BVH exporters and Blender use them): rotation channels compose left to right
in the order listed (``Zrotation Xrotation Yrotation`` -> ``Rz @ Rx @ Ry``); a position
channel replaces the OFFSET on its axis (for the root, the absolute position). End Sites
become joints named ``<parent>_End`` (mappable, e.g. a head top). Every problem raises
:class:`MocapError` with the file and line.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .clip import MocapClip
from .errors import MocapError
from ..rotations import axis_rotation

__all__ = ["read_bvh_clip"]

_CHANNELS = {f"{a}{k}" for a in "xyz" for k in ("position", "rotation")}


def _tokens(lines: list[str], start: int, stop: int):
    for n in range(start, stop):
        for tok in lines[n].split():
            yield tok, n + 1


def _parse_hierarchy(path: Path, lines: list[str], stop: int):
    """``[(name, parent, offset, channels)]`` from lines ``[0, stop)``."""
    toks = list(_tokens(lines, 0, stop))
    pos = 0
    nodes: list[list] = []

    def fail(msg: str, line: "int | None" = None):
        raise MocapError(path, f"malformed BVH hierarchy: {msg}",
                         line=line if line is not None else (toks[min(pos, len(toks) - 1)][1] if toks else 1))

    def take() -> tuple[str, int]:
        nonlocal pos
        if pos >= len(toks):
            fail("unexpected end of the hierarchy (file truncated?)", stop)
        pos += 1
        return toks[pos - 1]

    def node(parent: int, end_site: bool) -> None:
        parts = []
        while (tok := take())[0] != "{":
            parts.append(tok[0])
        name = f"{nodes[parent][0]}_End" if end_site else " ".join(parts)
        if not name:
            fail("joint without a name", tok[1])
        index = len(nodes)
        nodes.append([name, parent, (0.0, 0.0, 0.0), ()])
        while (tok := take())[0] != "}":
            key = tok[0].upper()
            if key == "OFFSET":
                try:
                    nodes[index][2] = tuple(float(take()[0]) for _ in range(3))
                except ValueError:
                    fail(f"OFFSET of {name!r} needs 3 numbers", tok[1])
            elif key == "CHANNELS":
                count_tok = take()
                try:
                    count = int(count_tok[0])
                except ValueError:
                    fail(f"bad CHANNELS count {count_tok[0]!r} in joint {name!r}", count_tok[1])
                chans = tuple(take()[0].lower() for _ in range(count))
                bad = [c for c in chans if c not in _CHANNELS]
                if bad:
                    fail(f"unknown channel(s) {bad} in joint {name!r}", tok[1])
                nodes[index][3] = chans
            elif key == "JOINT":
                node(index, False)
            elif key == "END":
                node(index, True)
            else:
                fail(f"unexpected token {tok[0]!r} in joint {name!r}", tok[1])

    if not toks or toks[0][0].upper() != "HIERARCHY":
        fail("file does not start with HIERARCHY", toks[0][1] if toks else 1)
    pos = 1
    while pos < len(toks):
        tok = take()
        if tok[0].upper() != "ROOT":
            fail(f"expected ROOT, got {tok[0]!r}", tok[1])
        node(-1, False)
    if not nodes:
        fail("no ROOT joint")
    return nodes


def _read_motion(path: Path, lines: list[str], start: int, n_chan: int) -> tuple[np.ndarray, float]:
    """Frames ``[T, n_chan]`` and the frame time from the lines after ``MOTION``."""
    rows = [(n + 1, lines[n]) for n in range(start, len(lines)) if lines[n].strip()]
    header: dict[str, tuple[int, str]] = {}
    for key in ("frames", "frame time"):
        if not rows:
            raise MocapError(path, f"missing '{key.title()}:' after MOTION (file truncated?)", line=len(lines))
        lineno, text = rows.pop(0)
        label, _, value = text.partition(":")
        if label.strip().lower() != key:
            raise MocapError(path, f"expected '{key.title()}:', got {text.strip()[:40]!r}", line=lineno)
        header[key] = (lineno, value.strip())
    try:
        n_frames = int(header["frames"][1])
        frame_time = float(header["frame time"][1])
    except ValueError:
        raise MocapError(path, "'Frames:' must be an integer and 'Frame Time:' a number",
                         line=header["frames"][0]) from None
    if n_frames <= 0:
        raise MocapError(path, f"zero-length clip (Frames: {n_frames})", line=header["frames"][0])
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise MocapError(path, f"Frame Time must be > 0, got {frame_time}", line=header["frame time"][0])
    if len(rows) < n_frames:
        raise MocapError(path, f"file ends after {len(rows)} of {n_frames} frames (truncated?)",
                         line=len(lines))
    data = np.empty((n_frames, n_chan))
    for k, (lineno, text) in enumerate(rows[:n_frames]):
        parts = text.split()
        if len(parts) != n_chan:
            raise MocapError(path, f"frame {k} has {len(parts)} values, the hierarchy has {n_chan} channels",
                             line=lineno)
        try:
            data[k] = [float(v) for v in parts]
        except ValueError as e:
            raise MocapError(path, f"frame {k}: {e}", line=lineno) from None
        if not np.isfinite(data[k]).all():
            raise MocapError(path, f"frame {k} has NaN/inf values", line=lineno)
    return data, frame_time


def read_bvh_clip(path: "str | Path") -> MocapClip:
    """Read a BVH file: joint names (End Sites as ``<parent>_End``) and global positions
    ``[T, J, 3]`` in file units and axes. Raises :class:`MocapError` (file and line)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise MocapError(path, f"cannot read ({e.strerror or e})") from None
    motion_at = next((n for n, l in enumerate(lines) if l.strip().upper() == "MOTION"), None)
    if motion_at is None:
        raise MocapError(path, "no MOTION section (file truncated?)", line=len(lines) or 1)
    nodes = _parse_hierarchy(path, lines, motion_at)
    n_chan = sum(len(n[3]) for n in nodes)
    data, frame_time = _read_motion(path, lines, motion_at + 1, n_chan)
    t = len(data)
    pos = np.zeros((t, len(nodes), 3))
    rot = np.zeros((t, len(nodes), 3, 3))
    col = 0
    for j, (_, parent, offset, chans) in enumerate(nodes):
        trans = np.tile(np.asarray(offset, np.float64), (t, 1))
        r = np.broadcast_to(np.eye(3), (t, 3, 3)).copy()
        for ch in chans:
            axis = ch[0].upper()
            if ch.endswith("position"):
                trans[:, "XYZ".index(axis)] = data[:, col]
            else:
                r = r @ axis_rotation(axis, np.radians(data[:, col]))
            col += 1
        if parent < 0:
            pos[:, j], rot[:, j] = trans, r
        else:
            pos[:, j] = pos[:, parent] + np.einsum("tij,tj->ti", rot[:, parent], trans)
            rot[:, j] = rot[:, parent] @ r
    fps = 1.0 / frame_time
    if abs(fps - round(fps)) < 1e-3:
        fps = float(round(fps))
    return MocapClip(str(path), tuple(n[0] for n in nodes), pos, fps, None, 1)
