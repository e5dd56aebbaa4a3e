"""Acclaim ASF (skeleton) + AMC (motion) reader -> global joint positions, file units.

Conventions (the Acclaim format as CMU's capture lab writes it): a bone's ``axis a b c
ORDER`` gives its local frame ``C`` (Euler angles about the axes of ``ORDER``, first axis
applied first); a frame's ``dof`` values give ``M`` the same way; the bone's world
rotation is ``W = W_parent C M C^-1`` and its far end lies ``length * W direction`` past
its start (the parent's end, or the root position). The root's values follow ``:root
order`` (translations absolute), its frame ``C`` comes from ``orientation`` and ``axis``.

Joint names: each bone is placed at its *start* (where it rotates, as a BVH joint:
``lfemur`` is the hip, ``ltibia`` the knee), the root at ``root``, and bones without
children also get their far end as ``<bone>_end``. ``:units length L`` gives the unit:
CMU files are in ``1/L`` inches, so ``unit_scale = 0.0254 / L`` metres per unit.
AMC carries no frame rate: ``fps`` (default 120, CMU's) is the caller's.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .clip import MocapClip
from .errors import MocapError
from ..rotations import axis_rotation

__all__ = ["read_asf", "read_amc", "read_acclaim_clip"]

INCH = 0.0254


def _extrinsic(angles: np.ndarray, axes: str) -> np.ndarray:
    """Rotation applying ``angles[..., k]`` about ``axes[k]`` first to last (fixed axes)."""
    out = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for k, a in enumerate(axes):
        out = axis_rotation(a, angles[..., k]) @ out
    return out


def _lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise MocapError(path, f"cannot read ({e.strerror or e})") from None


def _floats(path: Path, parts: list[str], n: int, lineno: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in parts[:n]]
    except ValueError:
        raise MocapError(path, f"{what}: expected {n} numbers, got {' '.join(parts)!r}", line=lineno) from None
    if len(vals) != n:
        raise MocapError(path, f"{what}: expected {n} numbers, got {len(vals)}", line=lineno)
    return vals


def read_asf(path: "str | Path") -> dict:
    """Parse an ASF file: ``{"bones": {name: {direction, length, axis, order, dof, line}},
    "children": {name: [..]}, "root": {order, axis, position, orientation}, "length": L or
    None, "degrees": bool}``. Raises :class:`MocapError` with the line."""
    path = Path(path)
    lines = _lines(path)
    out = {"bones": {}, "children": {}, "root": {"order": ["TX", "TY", "TZ", "RX", "RY", "RZ"], "axis": "XYZ",
           "position": [0.0, 0.0, 0.0], "orientation": [0.0, 0.0, 0.0]}, "length": None, "degrees": True}
    section, bone = None, None
    for lineno, raw in enumerate(lines, 1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        key = parts[0].lower()
        if key.startswith(":"):
            section = key[1:]
            if len(parts) > 1 and section in ("units",):
                parts = parts[1:]
                key = parts[0].lower()
            else:
                continue
        if section == "units":
            if key == "length":
                out["length"] = _floats(path, parts[1:], 1, lineno, "units length")[0]
            elif key == "angle":
                out["degrees"] = not parts[-1].lower().startswith("rad")
        elif section == "root":
            if key == "order":
                out["root"]["order"] = [p.upper() for p in parts[1:]]
            elif key == "axis":
                out["root"]["axis"] = parts[1].upper()
            elif key in ("position", "orientation"):
                out["root"][key] = _floats(path, parts[1:], 3, lineno, f"root {key}")
        elif section == "bonedata":
            if key == "begin":
                bone = {"line": lineno, "dof": [], "axis": [0.0, 0.0, 0.0], "order": "XYZ",
                        "direction": None, "length": None, "name": None}
            elif key == "end":
                if bone is None or not bone["name"] or bone["direction"] is None or bone["length"] is None:
                    raise MocapError(path, "bone block needs a name, direction and length", line=lineno)
                out["bones"][bone.pop("name")] = bone
                bone = None
            elif bone is None:
                if not key.startswith("("):
                    raise MocapError(path, f"{parts[0]!r} outside a begin/end bone block", line=lineno)
            elif key == "name":
                bone["name"] = parts[1]
            elif key == "direction":
                bone["direction"] = _floats(path, parts[1:], 3, lineno, "direction")
            elif key == "length":
                bone["length"] = _floats(path, parts[1:], 1, lineno, "length")[0]
            elif key == "axis":
                bone["axis"] = _floats(path, parts[1:], 3, lineno, "axis")
                bone["order"] = parts[4].upper() if len(parts) > 4 else "XYZ"
            elif key == "dof":
                bone["dof"] = [p.lower() for p in parts[1:]]
        elif section == "hierarchy":
            if key in ("begin", "end"):
                continue
            parent = parts[0]
            if parent != "root" and parent not in out["bones"]:
                raise MocapError(path, f"hierarchy names unknown bone {parent!r}", line=lineno)
            for child in parts[1:]:
                if child not in out["bones"]:
                    raise MocapError(path, f"hierarchy names unknown bone {child!r}", line=lineno)
                out["children"].setdefault(parent, []).append(child)
    if bone is not None:
        raise MocapError(path, "bone block without 'end' (file truncated?)", line=len(lines))
    if not out["bones"]:
        raise MocapError(path, "no :bonedata bones", line=len(lines) or 1)
    if "root" not in out["children"]:
        raise MocapError(path, "no :hierarchy entry for root", line=len(lines) or 1)
    return out


def read_amc(path: "str | Path", asf: dict) -> tuple[dict[str, np.ndarray], bool]:
    """Parse an AMC file against ``asf``: ``({bone: values [T, n_dof]}, degrees)``."""
    path = Path(path)
    lines = _lines(path)
    degrees = asf["degrees"]
    n_dof = {name: len(b["dof"]) for name, b in asf["bones"].items()}
    n_dof["root"] = len(asf["root"]["order"])
    frames: list[dict[str, list[float]]] = []
    frame_lines: list[int] = []
    for lineno, raw in enumerate(lines, 1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        if text.startswith(":"):
            if text.upper().startswith(":RAD"):
                degrees = False
            elif text.upper().startswith(":DEG"):
                degrees = True
            continue
        parts = text.split()
        if len(parts) == 1 and parts[0].isdigit():
            frames.append({})
            frame_lines.append(lineno)
            continue
        if not frames:
            raise MocapError(path, f"bone values before the first frame number: {text[:40]!r}", line=lineno)
        name = parts[0]
        if name not in n_dof:
            raise MocapError(path, f"bone {name!r} is not in the ASF skeleton", line=lineno)
        vals = _floats(path, parts[1:], n_dof[name], lineno, f"bone {name!r}")
        if len(parts) - 1 != n_dof[name]:
            raise MocapError(path, f"bone {name!r} has {len(parts) - 1} values, its dof has {n_dof[name]}",
                             line=lineno)
        if not all(math.isfinite(v) for v in vals):
            raise MocapError(path, f"frame {len(frames) - 1}: bone {name!r} has NaN/inf values", line=lineno)
        frames[-1][name] = vals
    if not frames:
        raise MocapError(path, "zero-length clip (no frames)", line=len(lines) or 1)
    need = [n for n, k in n_dof.items() if k]
    for k, fr in enumerate(frames):
        missing = [n for n in need if n not in fr]
        if missing:
            end = frame_lines[k + 1] - 1 if k + 1 < len(frames) else len(lines)
            raise MocapError(path, f"frame {k} lacks bone(s) {missing} (file truncated?)", line=end)
    out = {n: np.asarray([fr[n] for fr in frames], dtype=np.float64) for n in need}
    return out, degrees


def read_acclaim_clip(asf_path: "str | Path", amc_path: "str | Path", *, fps: float = 120.0) -> MocapClip:
    """Forward kinematics of ``amc_path`` on ``asf_path``: joints at bone starts (module
    docstring), file units, file axes."""
    asf_path, amc_path = Path(asf_path), Path(amc_path)
    asf = read_asf(asf_path)
    values, degrees = read_amc(amc_path, asf)
    t = len(next(iter(values.values())))
    to_rad = (math.pi / 180.0) if degrees else 1.0
    root = asf["root"]
    rv = values.get("root", np.zeros((t, len(root["order"]))))
    r_pos = np.tile(np.asarray(root["position"]), (t, 1))
    r_ang, r_axes = [], ""
    for k, ch in enumerate(root["order"]):
        if ch.startswith("T"):
            r_pos[:, "XYZ".index(ch[1])] = rv[:, k]
        else:
            r_ang.append(rv[:, k] * to_rad)
            r_axes += ch[1]
    orient = np.asarray(root["orientation"], np.float64)
    c = _extrinsic(np.radians(orient) if asf["degrees"] else orient,
                   root["axis"])
    m = _extrinsic(np.stack(r_ang, -1), r_axes) if r_axes else np.broadcast_to(np.eye(3), (t, 3, 3))
    names, pos = ["root"], [r_pos]
    world = {"root": c @ m @ c.T}
    end = {"root": r_pos}
    stack = list(reversed(asf["children"].get("root", [])))
    parent_of = {ch: p for p, kids in asf["children"].items() for ch in kids}
    while stack:
        b = stack.pop()
        bone = asf["bones"][b]
        p = parent_of[b]
        ang = np.asarray(bone["axis"]) * (math.pi / 180.0 if asf["degrees"] else 1.0)
        cb = _extrinsic(ang, bone["order"])
        rot = [k for k, d in enumerate(bone["dof"]) if d in ("rx", "ry", "rz")]  # translations ignored
        if rot:
            dof = values[b][:, rot] * to_rad
            mb = _extrinsic(dof, "".join(bone["dof"][k][1].upper() for k in rot))
        else:
            mb = np.broadcast_to(np.eye(3), (t, 3, 3))
        w = world[p] @ cb @ mb @ cb.T
        d = np.asarray(bone["direction"], np.float64)
        d = d / max(np.linalg.norm(d), 1e-12)
        world[b] = w
        end[b] = end[p] + bone["length"] * np.einsum("tij,j->ti", w, d)
        names.append(b)
        pos.append(end[p])
        kids = asf["children"].get(b, [])
        if not kids:
            names.append(f"{b}_end")
            pos.append(end[b])
        stack.extend(reversed(kids))
    scale = INCH / asf["length"] if asf["length"] else None
    return MocapClip(str(amc_path), tuple(names), np.stack(pos, 1), float(fps), scale, 1)
