"""Mocap files -> a HumanML3D-layout dataset directory (``diffkfc convert bvh|acclaim|positions``).

Per file: read (BVH / Acclaim / positions) -> map joints to the target skeleton by name
-> Y-up -> metres -> resample to ``fps`` -> windows of at most ``max_length`` frames ->
features. A file that fails any step is listed in ``convert_report.json`` (file, line or
frame, reason) and the others go on. The output holds ``new_joint_vecs/``, ``new_joints/``
(positions in the features' canonical frame, as HumanML3D's), ``texts/``, ``Mean.npy`` /
``Std.npy`` (train split), ``train/val/test/all.txt``, ``meta.json`` and the report.

Splits keep every window (and mirror) of one source file together: files are shuffled
with ``seed`` and the first ``test_fraction`` go to test, the next ``val_fraction`` to val
(each at least one file when there are three or more; with two files val = test; with one
file all splits list it, said in ``meta.json``).
"""
from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..captions import mirror_caption
from ..features import canonicalize_positions, mirror_positions, positions_to_features
from ..humanml3d import replacing_dir, write_motion_dir
from ..skeleton import get_skeleton
from .caption_files import CaptionSource
from .clip import MocapClip
from .errors import MocapError
from .joint_maps import read_joint_map, resolve_joint_map
from .prepare import detect_unit_scale, detect_up, resample, to_y_up, windows

__all__ = ["MocapConvertConfig", "MocapSource", "convert_mocap", "REPORT_NAME"]

REPORT_NAME = "convert_report.json"
FORMAT_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class MocapConvertConfig:
    """Settings of a mocap conversion (``diffkfc convert bvh --help``)."""

    skeleton: str = "auto"
    fps: float = 20.0
    unit_scale: "float | None" = None
    up: str = "auto"
    joint_map: "str | None" = None
    rig: "str | None" = None
    max_length: int = 196
    min_length: int = 40
    window_stride: "int | None" = None
    captions: "str | None" = None
    mirror: bool = False
    test_fraction: float = 0.1
    val_fraction: float = 0.1
    seed: int = 0
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.skeleton not in ("auto", "t2m", "deepmimic"):
            raise ValueError(f"--skeleton must be t2m, deepmimic or auto, got {self.skeleton!r}")
        if not self.fps > 0:
            raise ValueError(f"--fps must be > 0, got {self.fps}")
        if self.unit_scale is not None and not self.unit_scale > 0:
            raise ValueError(f"--unit-scale must be > 0 (metres per file unit), got {self.unit_scale}")
        if self.up not in ("auto", "y", "z"):
            raise ValueError(f"--up must be y, z or auto, got {self.up!r}")
        if not 1 <= self.min_length <= self.max_length:
            raise ValueError(f"need 1 <= --min-length <= --max-length, got {self.min_length}, {self.max_length}")
        if self.window_stride is not None and self.window_stride < 1:
            raise ValueError(f"--window-stride must be >= 1, got {self.window_stride}")
        for name in ("test_fraction", "val_fraction"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1), got {getattr(self, name)}")


@dataclass(frozen=True)
class MocapSource:
    """One input: ``rel`` (its name relative to the source folder) and ``read()`` -> clip."""

    rel: str
    read: Callable[[], MocapClip]


def _clip_name(rel: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(Path(rel).with_suffix("")).replace(os.sep, "__")).strip("_") or "clip"


def _split(groups: list[str], cfg: MocapConvertConfig) -> tuple[dict[str, list[str]], str]:
    order = list(np.random.default_rng(cfg.seed).permutation(sorted(groups)))
    n = len(order)
    if n == 1:
        return {"train": order, "val": order, "test": order}, "one source file: train, val and test all list it"
    if n == 2:
        return {"train": order[:1], "val": order[1:], "test": order[1:]}, "two source files: val = test"
    n_test = max(1, round(cfg.test_fraction * n)) if cfg.test_fraction > 0 else 0
    n_val = max(1, round(cfg.val_fraction * n)) if cfg.val_fraction > 0 else 0
    n_test, n_val = min(n_test, n - 1), min(n_val, max(n - 1 - n_test, 0))
    test, val = order[:n_test], order[n_test:n_test + n_val]
    note = "by source file"
    if not val:
        val, note = list(test), "by source file; val = test"
    return {"train": order[n_test + n_val:], "val": val, "test": test}, note


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and not overwrite and any(p.name != REPORT_NAME for p in out.iterdir()):
        raise ValueError(f"--out {out}: directory exists and is not empty (pass --overwrite to replace it)")


def convert_mocap(sources: Sequence[MocapSource], out_dir: "str | os.PathLike", cfg: MocapConvertConfig, *,
                  fmt: str, meta_extra: "dict | None" = None, progress: bool = True) -> Path:
    """Convert ``sources`` into a dataset at ``out_dir`` (see the module docstring).

    Raises ``ValueError`` before any work for bad settings or an existing non-empty
    ``out_dir`` (unless ``cfg.overwrite``), and after the run when no file converted
    (the report is written to ``out_dir`` either way)."""
    out = Path(out_dir).expanduser()
    _check_out(out, cfg.overwrite)
    if not sources:
        raise ValueError("no input files found")
    user_map, user_lines = (read_joint_map(cfg.joint_map) if cfg.joint_map else (None, None))
    captions = CaptionSource(cfg.captions)
    target = None if cfg.skeleton == "auto" else cfg.skeleton
    stride = cfg.window_stride or max(1, cfg.max_length // 2)
    motions, joints, texts, group = {}, {}, {}, {}
    report = {"format": fmt, "converted": [], "failed": [], "skipped": []}
    map_cache: dict = {}

    for src in sources:
        try:
            clip = src.read()
            sk_name = target
            if sk_name is None:  # auto: the first file that maps decides, t2m first
                for cand in ("t2m", "deepmimic"):
                    try:
                        resolve_joint_map(clip.joint_names, cand, file=clip.file, where=clip.where,
                                          user_map=user_map, user_lines=user_lines, user_file=cfg.joint_map,
                                          rig=cfg.rig)
                        sk_name = cand
                        break
                    except MocapError:
                        continue
                if sk_name is None:  # neither: report against t2m
                    sk_name = "t2m"
                else:
                    target = sk_name
            sk = get_skeleton(sk_name)
            key = (clip.joint_names, sk_name)
            if key not in map_cache:
                map_cache[key] = resolve_joint_map(clip.joint_names, sk_name, file=clip.file, where=clip.where,
                                                   user_map=user_map, user_lines=user_lines,
                                                   user_file=cfg.joint_map, rig=cfg.rig)
            jm = map_cache[key]
            p = jm.apply(clip.positions)
            up = cfg.up if cfg.up != "auto" else detect_up(p, sk, clip.file)
            p = to_y_up(p, up)
            if cfg.unit_scale is not None:
                scale, unit_source = cfg.unit_scale, "given"
            elif clip.unit_scale is not None:
                scale, unit_source = clip.unit_scale, "file"
            else:
                scale, unit_source = detect_unit_scale(p, sk, clip.file), "detected"
            p = resample(p * scale, clip.fps, cfg.fps)
            if len(p) - 1 < cfg.min_length:
                report["skipped"].append({"file": clip.file, "reason": f"{len(p) - 1} frames at {cfg.fps:g} fps, "
                                                                       f"fewer than --min-length {cfg.min_length}"})
                continue
            caps, cap_source = captions.captions_for(src.rel)
            base = _clip_name(src.rel)
            names = []
            for k, (a, b) in enumerate(windows(len(p), cfg.max_length, stride)):
                name = base if (a, b) == (0, len(p)) else f"{base}_w{k:03d}"
                variants = [(name, p[a:b], caps)]
                if cfg.mirror:
                    variants.append((f"M_{name}", mirror_positions(p[a:b], sk), [mirror_caption(c) for c in caps]))
                for vname, vp, vcaps in variants:
                    motions[vname] = positions_to_features(vp, sk)
                    joints[vname] = canonicalize_positions(vp, sk)[:-1].astype(np.float32)
                    texts[vname] = list(vcaps)
                    group[vname] = src.rel
                    names.append(vname)
            report["converted"].append({
                "file": clip.file, "clips": names, "source_frames": int(len(clip.positions)),
                "source_fps": clip.fps, "frames": int(len(p) - 1), "skeleton": sk_name, "rig": jm.rig,
                "source_joints": jm.sources, "up": up, "up_source": "given" if cfg.up != "auto" else "detected",
                "unit_scale": scale, "unit_source": unit_source, "captions": caps, "caption_source": cap_source})
            if progress:
                print(f"[diffkfc] {src.rel}: {len(names)} clip(s), {len(p) - 1} frames at {cfg.fps:g} fps "
                      f"(rig {jm.rig}, up {up}, {scale:g} m/unit {unit_source}, captions from {cap_source})",
                      file=sys.stderr)
        except MocapError as e:
            report["failed"].append(e.as_dict())
            if progress:
                print(f"[diffkfc] skipped: {e}", file=sys.stderr)
    out.parent.mkdir(parents=True, exist_ok=True)
    report["settings"] = asdict(cfg)
    if not motions:
        out.mkdir(exist_ok=True)
        (out / REPORT_NAME).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        raise ValueError(f"no file converted ({len(report['failed'])} failed, {len(report['skipped'])} skipped); "
                         f"see {out / REPORT_NAME}")
    sk = get_skeleton(target)
    split_groups, note = _split(sorted(set(group.values())), cfg)
    names = sorted(motions)
    splits = {s: [n for n in names if group[n] in set(g)] for s, g in split_groups.items()}
    splits["all"] = names
    by_source = {g: sorted(n for n in names if group[n] == g) for g in sorted(set(group.values()))}
    meta = {"source": fmt, "format_version": FORMAT_VERSION, "fps": cfg.fps, "min_length": cfg.min_length,
            "split_rule": note, "caption_source": sorted({c["caption_source"] for c in report["converted"]}),
            "clips_by_source_file": by_source, **(meta_extra or {})}
    with replacing_dir(out) as tmp:
        write_motion_dir(tmp, motions, texts, splits, sk, meta=meta)
        (tmp / "new_joints").mkdir()
        for n, j in joints.items():
            np.save(tmp / "new_joints" / f"{n}.npy", j)
        (tmp / REPORT_NAME).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    if progress:
        print(f"[diffkfc] wrote {len(motions)} clips from {len(report['converted'])} file(s) to {out} "
              f"({len(report['failed'])} failed, {len(report['skipped'])} skipped: see {REPORT_NAME})",
              file=sys.stderr)
    return out
