"""BVH export of joint positions and BVH reading (forward kinematics of any BVH file).

Writer choices (:func:`positions_to_bvh`):

* Units: positions are multiplied by ``scale`` (default 100: centimetres, the usual BVH
  unit of mocap tools). In Blender, import with *Scale* 0.01 to get metres.
* Axes: y up, as our data; no axis change (Blender's importer converts from y up).
* Channels: root ``Xposition Yposition Zposition`` + 3 rotations, other joints 3
  rotations, degrees, made continuous in time (no 360-degree wraps, no flips between the
  two Euler solutions). ``order="auto"`` (default) picks per joint the Euler order whose
  middle angle stays farthest from +-90 degrees over the clip (no gimbal lock: a turning
  root gets yaw outermost, e.g. ``Yrotation Xrotation Zrotation``); BVH allows a CHANNELS
  order per joint and Blender reads it. Pass e.g. ``order="ZYX"`` (CMU's) for tools that
  want one order everywhere.
* Rest pose: each joint's OFFSET is a rest direction times the motion's own mean bone
  length, so FK of the file reproduces the positions (exactly for rigid motions; within
  the bone-length spread otherwise). A chain joint's child takes the skeleton's rest
  direction. The children of a joint with several (pelvis: hips and spine; chest: neck
  and collars) share ONE rotation per frame, so their directions must form the motion's
  own rigid configuration, not the skeleton's schematic one (t2m's hips point along +-x,
  a real pelvis's down and sideways; using it put HumanML3D's collars 0.14 m off): they
  are the least-squares rigid template of the observed child directions over all frames
  (alternating Kabsch fits and means, weighted by bone length), turned as a whole to lie
  closest to the skeleton's rest directions.
* Rotations: joints without children get identity (a leaf joint is written as a JOINT
  with an End Site, so it keeps its name). A joint whose children span a plane gets the
  best-fit rotation of that template onto the observed directions (Kabsch, weighted by
  bone length). A chain joint gets the
  smallest rotation, in its parent's frame, taking the rest bone direction to the observed
  one (zero twist relative to the parent: deterministic, no drift); where the bone turns
  more than 120 degrees from rest, where that choice becomes unstable, the previous frame's
  rotation is carried forward and eased back (see :func:`diffkfc.data.rotations.swing_rotations`).
* Bones are aimed from the already reconstructed parent joint at the observed child, so
  bone-length errors of non-rigid motions do not add up along chains.

Reader (:func:`read_bvh`): any BVH with 3- or 6-channel joints (or any subset of channels)
and any Euler order given by the CHANNELS lines; position channels give the joint's
translation from its parent (for the root, its absolute position, as Blender reads it),
replacing the OFFSET on those axes.
"""
from __future__ import annotations

import io as _io
import re
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from ._checks import check_fps, check_joints
from .atomic import atomic_write_text

__all__ = ["BvhMotion", "positions_to_bvh", "read_bvh", "bvh_to_skeleton"]

_EPS = 1e-8


class BvhMotion(NamedTuple):
    """Result of :func:`read_bvh`; unpacks as ``names, parents, offsets, positions, fps``."""

    joint_names: tuple[str, ...]
    parents: np.ndarray  # [J] int, -1 for roots
    offsets: np.ndarray  # [J, 3] metres (file units / scale)
    positions: np.ndarray  # [T, J, 3] metres
    fps: float


# ----------------------------------------------------------------------------- writing
def _check_tree(skeleton) -> list[list[int]]:
    parents = list(skeleton.parents)
    if not parents or parents[0] != -1 or any(not 0 <= p < j for j, p in enumerate(parents) if j):
        raise ValueError(f"skeleton {skeleton.name!r}: parents must be -1 for joint 0 and < j for joint j")
    children: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents[1:], 1):
        children[p].append(j)
    return children


def _bvh_names(names) -> list[str]:
    out, seen = [], set()
    for n in names:
        base = re.sub(r"\s+", "_", str(n).strip()) or "joint"
        name, k = base, 1
        while name in seen:
            name, k = f"{base}_{k}", k + 1
        seen.add(name)
        out.append(name)
    return out


def _rigid_template(bones: np.ndarray, rest: np.ndarray, weights: np.ndarray, iters: int = 4) -> np.ndarray:
    """Unit directions ``[C, 3]`` of one rigid set of child bones that best fits ``bones [T, C, 3]``.

    Minimises ``sum_t,c w_c |R_t d_c - b_tc / |b_tc||^2`` over the rotations ``R_t`` and
    unit ``d_c`` by alternating Kabsch fits and means, starting from frame 0 (exact after
    one step for a rigid motion), then turns ``d`` as a whole onto ``rest`` (unit
    ``[C, 3]``), which also stands in for zero-length bones.
    """
    from diffkfc.data.rotations import kabsch
    n = np.linalg.norm(bones, axis=-1, keepdims=True)
    u = np.where(n > _EPS, bones / np.maximum(n, _EPS), 0.0)  # a zero bone does not pull
    d = np.where(n[0] > _EPS, u[0], rest)
    for _ in range(iters):
        m = np.einsum("tji,tcj->ci", kabsch(d, u, weights), u)  # sum_t R_t^T u_tc
        k = np.linalg.norm(m, axis=-1, keepdims=True)
        d = np.where(k > _EPS, m / np.maximum(k, _EPS), d)
    return d @ kabsch(d, rest[None], weights)[0].T


def _solve(pos: np.ndarray, skeleton, children):
    """Rest offsets ``[J, 3]`` (metres) and local rotations ``[T, J, 3, 3]``."""
    from diffkfc.data.rotations import kabsch, swing_rotations  # here: importing io needs only numpy
    t, nj, _ = pos.shape
    parents = skeleton.parents
    rest = np.asarray(skeleton.offsets, np.float64).reshape(nj, 3)
    bones = pos[:, 1:] - pos[:, np.asarray(parents[1:])]
    length = np.concatenate([[0.0], np.linalg.norm(bones, axis=-1).mean(0)])
    direction = np.zeros((nj, 3))
    for j in range(1, nj):
        for cand in (rest[j], bones[0, j - 1]):  # fall back to frame 0 if the rest offset is zero
            n = np.linalg.norm(cand)
            if n > _EPS:
                direction[j] = cand / n
                break
    kids_of = [[c for c in children[j] if length[c] > 1e-6 and np.linalg.norm(direction[c]) > 0]
               for j in range(nj)]
    for j, kids in enumerate(kids_of):
        if len(kids) > 1:
            direction[kids] = _rigid_template(pos[:, kids] - pos[:, j : j + 1], direction[kids], length[kids])
    offsets = direction * length[:, None]
    glob = np.zeros((t, nj, 3, 3))
    local = np.broadcast_to(np.eye(3), (t, nj, 3, 3)).copy()
    recon = np.zeros_like(pos)  # FK of what is solved so far
    recon[:, 0] = pos[:, 0]
    for j in range(nj):
        g_parent = glob[:, parents[j]] if j else np.broadcast_to(np.eye(3), (t, 3, 3))
        if j:
            recon[:, j] = recon[:, parents[j]] + g_parent @ offsets[j]
        kids = kids_of[j]
        if kids:
            # aim from the reconstructed joint at the observed children, so that
            # bone-length errors do not add up along a chain
            u = pos[:, kids] - recon[:, j : j + 1]  # [T, C, 3] world
            n = np.linalg.norm(u, axis=-1, keepdims=True)
            fallback = np.einsum("tij,cj->tci", g_parent, direction[kids])
            u = np.where(n > _EPS, u / np.maximum(n, _EPS), fallback)
            v = np.einsum("tji,tcj->tci", g_parent, u)  # in the parent's frame
            d, w = direction[kids], length[kids]
            spans_plane = len(kids) > 1 and np.linalg.matrix_rank(d, tol=1e-3) >= 2
            if spans_plane:
                local[:, j] = kabsch(d, v, w)
            else:
                mean = np.einsum("c,tci->ti", w, v)
                mean /= np.maximum(np.linalg.norm(mean, axis=-1, keepdims=True), _EPS)
                local[:, j] = swing_rotations(d[0], mean)
        glob[:, j] = g_parent @ local[:, j]
    return offsets, local


_ORDERS = ("ZYX", "ZXY", "YXZ", "YZX", "XYZ", "XZY")  # preference on ties


def _euler(local: np.ndarray, order: str) -> tuple[list[str], np.ndarray]:
    """Per-joint orders and continuous angles in degrees ``[T, J, 3]``."""
    from diffkfc.data.rotations import continuous_euler, matrix_to_euler
    nj = local.shape[1]
    if order == "AUTO":
        cands = {o: matrix_to_euler(local, o) for o in _ORDERS}
        score = np.stack([np.abs(cands[o][..., 1]).max(0) + 1e-3 * k for k, o in enumerate(_ORDERS)])
        orders = [_ORDERS[k] for k in score.argmin(0)]
        angles = np.stack([cands[o][:, j] for j, o in enumerate(orders)], axis=1)
    else:
        orders, angles = [order] * nj, matrix_to_euler(local, order)
    return orders, np.degrees(continuous_euler(angles))


def positions_to_bvh(joints, skeleton, path, *, fps: float, scale: float = 100.0,
                     order: str = "auto", fsync: bool = True) -> Path:
    """Write joint positions ``[T, J, 3]`` (metres, y up) on ``skeleton`` as a BVH file.

    ``scale`` converts metres to file units (100: centimetres); ``order`` is the Euler
    order of the rotation channels (``"auto"``: chosen per joint, or one of ``"ZYX"``,
    ``"ZXY"``, ...). See the module docstring for the rest-pose and rotation choices.
    The file is written atomically (``fsync``: as :func:`~diffkfc.io.atomic_write`). Returns the path.
    """
    pos = check_joints(joints, skeleton)
    fps = check_fps(fps)
    scale = check_fps(scale, name="scale")
    order = str(order).upper()
    if order != "AUTO" and order not in _ORDERS:
        raise ValueError(f"order must be 'auto' or a permutation of 'XYZ' such as 'ZYX', got {order!r}")
    children = _check_tree(skeleton)
    offsets, local = _solve(pos, skeleton, children)
    orders, euler = _euler(local, order)  # [T, J, 3] degrees
    names = _bvh_names(skeleton.joints)

    lines, dfs = ["HIERARCHY"], []

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        dfs.append(j)
        kind = "ROOT" if j == 0 else "JOINT"
        lines.append(f"{pad}{kind} {names[j]}")
        lines.append(f"{pad}{{")
        off = offsets[j] * scale
        lines.append(f"{pad}\tOFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        rot_channels = " ".join(f"{a}rotation" for a in orders[j])
        if j == 0:
            lines.append(f"{pad}\tCHANNELS 6 Xposition Yposition Zposition {rot_channels}")
        else:
            lines.append(f"{pad}\tCHANNELS 3 {rot_channels}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            n = np.linalg.norm(offsets[j])
            end = offsets[j] * 0.25 if n > 0.04 else (offsets[j] / n * 0.01 if n > _EPS else np.array([0, 0.01, 0]))
            end = end * scale
            lines.append(f"{pad}\tEnd Site")
            lines.append(f"{pad}\t{{")
            lines.append(f"{pad}\t\tOFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}")
            lines.append(f"{pad}\t}}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {pos.shape[0]}", f"Frame Time: {1.0 / fps:.8f}"]
    values = np.concatenate([pos[:, 0] * scale, euler[:, dfs].reshape(pos.shape[0], -1)], axis=1)
    buf = _io.StringIO()
    np.savetxt(buf, values, fmt="%.6f", delimiter=" ")
    atomic_write_text(path, "\n".join(lines) + "\n" + buf.getvalue(), fsync=fsync)
    return Path(path)


# ----------------------------------------------------------------------------- reading
class _Node(NamedTuple):
    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: tuple[str, ...]
    end_site: bool


def _parse_hierarchy(tokens: list[str], source: str) -> list[_Node]:
    nodes: list[_Node] = []
    pos = 0

    def fail(msg: str):
        raise ValueError(f"{source}: malformed BVH hierarchy: {msg}")

    def take() -> str:
        nonlocal pos
        if pos >= len(tokens):
            fail("unexpected end of hierarchy")
        pos += 1
        return tokens[pos - 1]

    def floats(n: int) -> list[float]:
        try:
            return [float(take()) for _ in range(n)]
        except ValueError:
            fail(f"expected {n} numbers near token {pos}")

    def node(parent: int, end_site: bool) -> None:
        name_parts = []
        while (tok := take()) != "{":
            name_parts.append(tok)
        if end_site:
            name = (f"{nodes[parent].name}_End" if parent >= 0 else "End")
        else:
            name = " ".join(name_parts) or fail("joint without a name")
        index = len(nodes)
        nodes.append(_Node(name, parent, (0.0, 0.0, 0.0), (), end_site))
        while (tok := take()) != "}":
            key = tok.upper()
            if key == "OFFSET":
                nodes[index] = nodes[index]._replace(offset=tuple(floats(3)))
            elif key == "CHANNELS":
                try:
                    count = int(take())
                except ValueError:
                    fail(f"bad CHANNELS count in joint {name!r}")
                chans = tuple(take().lower() for _ in range(count))
                bad = [c for c in chans if c not in {f"{a}{k}" for a in "xyz" for k in ("position", "rotation")}]
                if bad:
                    fail(f"unknown channel(s) {bad} in joint {name!r}")
                nodes[index] = nodes[index]._replace(channels=chans)
            elif key == "JOINT":
                node(index, False)
            elif key == "END":
                node(index, True)
            else:
                fail(f"unexpected token {tok!r} in joint {name!r}")

    if not tokens or tokens[0].upper() != "HIERARCHY":
        fail("file does not start with HIERARCHY")
    pos = 1
    while pos < len(tokens):
        if take().upper() != "ROOT":
            fail(f"expected ROOT, got {tokens[pos - 1]!r}")
        node(-1, False)
    if not nodes:
        fail("no ROOT")
    return nodes


def read_bvh(path, *, scale: float = 100.0, include_end_sites: bool = False) -> BvhMotion:
    """Read a BVH file and return its joints' world positions by forward kinematics.

    Positions and offsets are divided by ``scale`` (100: a centimetre file gives metres).
    Joints are in file (depth-first) order. End Sites are left out unless
    ``include_end_sites``, when each becomes a joint named ``"<parent>_End"``.
    Raises ``FileNotFoundError`` or ``ValueError`` naming the file.
    """
    path = Path(path)
    scale = check_fps(scale, name="scale")
    text = path.read_text(encoding="utf-8", errors="replace")
    split = re.search(r"^\s*MOTION\s*$", text, flags=re.M | re.I)
    if split is None:
        raise ValueError(f"{path}: malformed BVH: no MOTION section")
    nodes = _parse_hierarchy(text[: split.start()].split(), str(path))
    motion = text[split.end():]
    frames = re.search(r"Frames:\s*(\d+)", motion, flags=re.I)
    ftime = re.search(r"Frame\s+Time:\s*([-+0-9.eE]+)", motion, flags=re.I)
    if frames is None or ftime is None:
        raise ValueError(f"{path}: malformed BVH: missing 'Frames:' or 'Frame Time:'")
    n_frames, frame_time = int(frames.group(1)), float(ftime.group(1))
    if frame_time <= 0:
        raise ValueError(f"{path}: Frame Time must be positive, got {frame_time}")
    n_chan = sum(len(n.channels) for n in nodes)
    try:
        data = np.array(motion[ftime.end():].split(), dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{path}: non-numeric value in MOTION data ({e})") from e
    if data.size < n_frames * n_chan:
        raise ValueError(f"{path}: expected {n_frames} frames x {n_chan} channels, found {data.size} values")
    data = data[: n_frames * n_chan].reshape(n_frames, n_chan)

    from diffkfc.data.rotations import axis_rotation

    t = n_frames
    world_pos = np.zeros((t, len(nodes), 3))
    world_rot = np.zeros((t, len(nodes), 3, 3))
    col = 0
    for j, nd in enumerate(nodes):
        trans = np.broadcast_to(np.asarray(nd.offset, np.float64), (t, 3)).copy()
        rot = np.broadcast_to(np.eye(3), (t, 3, 3)).copy()
        for ch in nd.channels:
            axis, kind = ch[0].upper(), ch[1:]
            if kind == "position":
                trans[:, "XYZ".index(axis)] = data[:, col]
            else:
                rot = rot @ axis_rotation(axis, np.radians(data[:, col]))
            col += 1
        if nd.parent < 0:
            world_pos[:, j], world_rot[:, j] = trans, rot
        else:
            g = world_rot[:, nd.parent]
            world_pos[:, j] = world_pos[:, nd.parent] + np.einsum("tij,tj->ti", g, trans)
            world_rot[:, j] = g @ rot

    keep = [j for j, nd in enumerate(nodes) if include_end_sites or not nd.end_site]
    remap = {old: new for new, old in enumerate(keep)}
    fps = 1.0 / frame_time
    if abs(fps - round(fps)) < 1e-4 * fps:
        fps = float(round(fps))
    return BvhMotion(
        joint_names=tuple(nodes[j].name for j in keep),
        parents=np.array([remap.get(nodes[j].parent, -1) for j in keep], dtype=np.int64),
        offsets=np.array([nodes[j].offset for j in keep], dtype=np.float64).reshape(-1, 3) / scale,
        positions=world_pos[:, keep] / scale,
        fps=fps,
    )


def bvh_to_skeleton(motion: BvhMotion, skeleton, *, name_map: Mapping[str, str] | None = None) -> np.ndarray:
    """Positions ``[T, J, 3]`` of ``motion`` in ``skeleton``'s joint order, matched by name.

    ``name_map`` maps skeleton joint names to BVH joint names (default: the same name);
    matching falls back to case-insensitive and then to spaces-as-underscores. To match a
    joint written as a bare End Site, read the file with ``include_end_sites=True`` and map
    to ``"<parent>_End"``. Raises ``ValueError`` listing the joints not found.
    """
    name_map = dict(name_map or {})
    exact = {n: i for i, n in enumerate(motion.joint_names)}
    loose = {re.sub(r"\s+", "_", n).lower(): i for i, n in enumerate(motion.joint_names)}
    index, missing = [], []
    for name in skeleton.joints:
        want = name_map.get(name, name)
        i = exact.get(want, loose.get(re.sub(r"\s+", "_", want).lower()))
        (missing.append(want) if i is None else index.append(i))
    if missing:
        raise ValueError(f"skeleton {skeleton.name!r}: BVH has no joint(s) {missing}; "
                         f"it has {list(motion.joint_names)} (pass name_map=...)")
    return motion.positions[:, index]
