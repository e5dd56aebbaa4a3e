"""Joint-name maps from common mocap rigs to the target skeletons (``t2m``, ``deepmimic``).

A *rig* maps the joints of one vocabulary to source joint names. Every entry is a list
of alternatives tried in order; an alternative is a name or ``{"mix": {name: weight}}``
(a weighted mean of source joints, for rigs that lack a joint, e.g. a third spine joint).
Names compare after :func:`normalize_name` (namespace prefixes such as ``mixamorig:`` and
``m_avg_`` removed, case and punctuation ignored).

Rigs are written in the ``t2m`` vocabulary (its 22 SMPL body joints), except
``diffkfc_deepmimic`` (files on our DeepMimic skeleton, e.g. our own BVH export); the
``deepmimic`` target takes its joints from the ``t2m`` vocabulary through
:data:`DEEPMIMIC_FROM_T2M`. The maps place joints where the rigs' joints rotate; where
rigs differ in spine detail the mapping is approximate (bone lengths are never changed:
the features are built from the mapped positions).

A user map (``--joint-map JSON``) is ``{target joint: alternative or [alternatives]}`` in
the target skeleton's names; its entries win over the rig's, and a complete user map needs
no rig.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..skeleton import get_skeleton
from .errors import MocapError

__all__ = ["RIGS", "DEEPMIMIC_FROM_T2M", "normalize_name", "resolve_joint_map", "read_joint_map", "JointMap"]


def _mix(**w) -> dict:
    return {"mix": w}


def _sides(entries: dict) -> dict:
    """Expand ``{side}`` keys into left and right entries (``{side}``/``{s}``/``{S}``:
    ``left``/``l``/``Left`` in names)."""
    out = {}
    for key, alts in entries.items():
        if "{side}" not in key:
            out[key] = alts
            continue
        for side, s, S in (("left", "l", "Left"), ("right", "r", "Right")):
            def fill(a):
                if isinstance(a, dict):
                    return {"mix": {k.format(s=s, S=S, side=side): v for k, v in a["mix"].items()}}
                return a.format(s=s, S=S, side=side)
            out[key.format(side=side)] = [fill(a) for a in alts]
    return out


# Mixamo (``mixamorig:Hips``...) and rigs named like it (Rokoko, holosoma's mocap).
_MIXAMO = _sides({
    "pelvis": ["Hips"], "spine1": ["Spine"], "spine2": ["Spine1"],
    "spine3": ["Spine2", _mix(Spine1=0.7, Neck=0.3)], "neck": ["Neck"], "head": ["Head"],
    "{side}_hip": ["{S}UpLeg"], "{side}_knee": ["{S}Leg"], "{side}_ankle": ["{S}Foot"],
    "{side}_foot": ["{S}ToeBase", "{S}Toe"], "{side}_collar": ["{S}Shoulder"],
    "{side}_shoulder": ["{S}Arm"], "{side}_elbow": ["{S}ForeArm"], "{side}_wrist": ["{S}Hand"],
})
# LAFAN1 (Ubisoft La Forge): Mixamo-like names, toes are ``LeftToe``.
_LAFAN1 = {**_MIXAMO, **_sides({"{side}_foot": ["{S}Toe", "{S}ToeBase"]})}
# CMU BVH conversions (``LHipJoint``, ``LowerBack``, ``Spine``, ``Spine1``, ``Neck1``).
_CMU_BVH = {**_MIXAMO, "spine1": ["Spine"], "spine2": [_mix(Spine=0.5, Spine1=0.5)],
            "spine3": ["Spine1"], "neck": ["Neck", "Neck1"], "head": ["Head"]}
# CMU Acclaim ASF/AMC bones (joint at the bone's start; see acclaim.py).
_CMU_ASF = _sides({
    "pelvis": ["root"], "spine1": ["upperback"], "spine2": ["thorax"], "spine3": ["lowerneck"],
    "neck": ["upperneck"], "head": ["head"],
    "{side}_hip": ["{s}femur"], "{side}_knee": ["{s}tibia"], "{side}_ankle": ["{s}foot"],
    "{side}_foot": ["{s}toes"], "{side}_collar": [_mix(**{"{s}clavicle": 0.5, "{s}humerus": 0.5})],
    "{side}_shoulder": ["{s}humerus"], "{side}_elbow": ["{s}radius"], "{side}_wrist": ["{s}wrist"],
})
# SMPL / SMPL-X / SMPL-H names (``pelvis``, ``left_hip``; ``L_Hip``; ``m_avg_L_Hip``) and
# our own t2m joint names.
_SMPL = _sides({
    "pelvis": ["pelvis"], "spine1": ["spine1"], "spine2": ["spine2"], "spine3": ["spine3"],
    "neck": ["neck"], "head": ["head"],
    "{side}_hip": ["{side}_hip", "{s}_hip"], "{side}_knee": ["{side}_knee", "{s}_knee"],
    "{side}_ankle": ["{side}_ankle", "{s}_ankle"], "{side}_foot": ["{side}_foot", "{s}_foot"],
    "{side}_collar": ["{side}_collar", "{s}_collar"], "{side}_shoulder": ["{side}_shoulder", "{s}_shoulder"],
    "{side}_elbow": ["{side}_elbow", "{s}_elbow"], "{side}_wrist": ["{side}_wrist", "{s}_wrist"],
})


_DM_NAMES = get_skeleton("deepmimic").joints
RIGS: dict[str, dict] = {
    "smpl": {"vocabulary": "t2m", "map": _SMPL},
    "mixamo": {"vocabulary": "t2m", "map": _MIXAMO},
    "lafan1": {"vocabulary": "t2m", "map": _LAFAN1},
    "cmu_bvh": {"vocabulary": "t2m", "map": _CMU_BVH},
    "cmu_asf": {"vocabulary": "t2m", "map": _CMU_ASF},
    "diffkfc_deepmimic": {"vocabulary": "deepmimic", "map": {n: [n] for n in _DM_NAMES}},
}
# the deepmimic skeleton's joints in the t2m vocabulary (its chest sits at t2m's spine2
# height, its toes on the sole like t2m's feet)
DEEPMIMIC_FROM_T2M = {
    "root": "pelvis", "chest": "spine2", "neck": "neck", "head": "head",
    **{f"{s}_{j}": f"{s}_{k}" for s in ("left", "right") for j, k in
       (("hip", "hip"), ("knee", "knee"), ("ankle", "ankle"), ("toe", "foot"),
        ("shoulder", "shoulder"), ("elbow", "elbow"), ("wrist", "wrist"))},
}


def normalize_name(name: str) -> str:
    """``"mixamorig:LeftUpLeg"`` -> ``"leftupleg"``; ``"m_avg_L_Hip"`` -> ``"lhip"``."""
    n = str(name).rsplit(":", 1)[-1]
    n = re.sub(r"^m_avg_", "", n, flags=re.I)
    return re.sub(r"[^0-9a-z]", "", n.lower())


class JointMap:
    """A resolved map: target positions = ``weights @ source positions``."""

    def __init__(self, target: str, rig: "str | None", weights: np.ndarray, sources: list[str]):
        self.target, self.rig, self.weights, self.sources = target, rig, weights, sources

    def apply(self, positions: np.ndarray) -> np.ndarray:
        return np.einsum("ts,fsc->ftc", self.weights, positions)


def _lookup(alt, index: Mapping[str, int]) -> "dict[int, float] | None":
    """Source weights of one alternative, or None when a name is absent."""
    if isinstance(alt, str):
        i = index.get(normalize_name(alt))
        return None if i is None else {i: 1.0}
    if isinstance(alt, dict) and isinstance(alt.get("mix"), dict) and alt["mix"]:
        out: dict[int, float] = {}
        for name, w in alt["mix"].items():
            i = index.get(normalize_name(name))
            if i is None:
                return None
            out[i] = out.get(i, 0.0) + float(w)
        total = sum(out.values())
        return {i: w / total for i, w in out.items()} if total > 0 else None
    raise ValueError(f"joint map entry must be a name or {{'mix': {{name: weight}}}}, got {alt!r}")


def _rig_entries(rig: str, target: str) -> "dict[str, list] | None":
    spec = RIGS[rig]
    if spec["vocabulary"] == target:
        return spec["map"]
    if spec["vocabulary"] == "t2m" and target == "deepmimic":
        return {dm: spec["map"][t] for dm, t in DEEPMIMIC_FROM_T2M.items()}
    return None


def _alts(entry) -> list:
    return list(entry) if isinstance(entry, list) else [entry]


def read_joint_map(path: "str | Path") -> tuple[dict, dict[str, int]]:
    """``(map, {target joint: line})`` from a ``--joint-map`` JSON file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text)
    except OSError as e:
        raise MocapError(path, f"cannot read --joint-map ({e.strerror or e})") from None
    except ValueError as e:
        raise MocapError(path, f"--joint-map is not valid JSON ({e.msg})", line=getattr(e, "lineno", None)) from None
    if not isinstance(data, dict):
        raise MocapError(path, "--joint-map must be a JSON object {target joint: source joint(s)}", line=1)
    lines = {}
    for key in data:
        m = re.search(r'"' + re.escape(key) + r'"\s*:', text)
        lines[key] = text.count("\n", 0, m.start()) + 1 if m else None
    return data, lines


def resolve_joint_map(source_names: Sequence[str], target: str, *, file: str, where: "int | None" = None,
                      user_map: "dict | None" = None, user_lines: "dict | None" = None,
                      user_file: "str | None" = None, rig: "str | None" = None) -> JointMap:
    """Map ``source_names`` to ``target``'s joints: the user map's entries, then the rig's
    (``rig`` or, when None, the built-in rig that resolves every joint with the most first
    choices). Raises :class:`MocapError` naming the file and the joints it cannot map."""
    sk = get_skeleton(target)
    index: dict[str, int] = {}
    for i, n in enumerate(source_names):
        index.setdefault(normalize_name(n), i)
    user_map = dict(user_map or {})
    bad = [k for k in user_map if k not in sk.joints]
    if bad:
        k = bad[0]
        raise MocapError(user_file or file, f"--joint-map names {k!r}, not a joint of skeleton {target!r} "
                                            f"({list(sk.joints)})", line=(user_lines or {}).get(k))
    fixed: dict[str, dict[int, float]] = {}
    for k, entry in user_map.items():
        got = None
        for alt in _alts(entry):
            got = _lookup(alt, index)
            if got is not None:
                break
        if got is None:
            raise MocapError(user_file or file, f"--joint-map maps {k!r} to {entry!r}, which {Path(file).name} "
                                                f"does not have (its joints: {list(source_names)})",
                             line=(user_lines or {}).get(k))
        fixed[k] = got
    rigs = [rig] if rig else list(RIGS)
    if rig and rig not in RIGS:
        raise ValueError(f"unknown rig {rig!r}; expected one of {sorted(RIGS)}")
    best, best_score, best_missing = None, None, None
    for name in rigs:
        entries = _rig_entries(name, target)
        if entries is None:
            continue
        rows, missing, first = {}, [], 0
        for j in sk.joints:
            if j in fixed:
                rows[j] = fixed[j]
                continue
            alts = entries.get(j, [])
            for n, alt in enumerate(alts):
                got = _lookup(alt, index)
                if got is not None:
                    rows[j], first = got, first + (n == 0)
                    break
            else:
                missing.append((j, alts))
        score = (not missing, first, -len(missing))
        if best_score is None or score > best_score:
            best, best_score, best_missing, best_rows = name, score, missing, rows
    if len(fixed) == sk.num_joints:
        best, best_missing, best_rows = None, [], fixed
    if best_missing is None or best_missing:
        miss = best_missing or [(j, []) for j in sk.joints if j not in fixed]
        detail = "; ".join(f"{j} (tried {[a if isinstance(a, str) else a['mix'] for a in alts]})"
                           for j, alts in miss)
        raise MocapError(file, f"joint(s) missing for skeleton {target!r} with rig {best!r}: {detail}; the file "
                               f"has {list(source_names)} (pass --joint-map JSON)", line=where)
    w = np.zeros((sk.num_joints, len(source_names)))
    for j, name in enumerate(sk.joints):
        for i, v in best_rows[name].items():
            w[j, i] = v
    used = [source_names[i] for i in np.flatnonzero(w.any(0))]
    return JointMap(target, best, w, used)
