"""Input listing for ``diffkfc convert bvh|acclaim|positions``: a file or a folder
(searched recursively, sorted) -> :class:`~.build.MocapSource` items whose ``read()``
parses the file lazily (one file in memory at a time)."""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Sequence

from .acclaim import read_acclaim_clip
from .build import MocapSource
from .bvh import read_bvh_clip
from .errors import MocapError
from .positions import read_joint_names, read_positions_clip

__all__ = ["bvh_sources", "acclaim_sources", "positions_sources"]


def _files(src: "str | Path", suffixes: Sequence[str], what: str) -> tuple[Path, list[Path]]:
    src = Path(src).expanduser()
    if src.is_file():
        return src.parent, [src]
    if not src.is_dir():
        raise FileNotFoundError(f"SRC {src}: no such file or folder")
    files = sorted(p for p in src.rglob("*") if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        raise ValueError(f"SRC {src}: no {what} files ({', '.join(suffixes)}) in it")
    return src, files


def bvh_sources(src: "str | Path") -> list[MocapSource]:
    root, files = _files(src, (".bvh",), "BVH")
    return [MocapSource(str(f.relative_to(root)), partial(read_bvh_clip, f)) for f in files]


def _asf_for(amc: Path, asf: "Path | None") -> Path:
    if asf is not None:
        return asf
    same = amc.with_suffix(".asf")
    if same.is_file():
        return same
    subject = amc.parent / f"{amc.stem.split('_')[0]}.asf"  # CMU: 01_02.amc -> 01.asf
    if subject.is_file():
        return subject
    here = sorted(amc.parent.glob("*.asf")) + sorted(amc.parent.glob("*.ASF"))
    if len(here) == 1:
        return here[0]
    raise MocapError(amc, "no ASF skeleton found (same name, CMU subject name, or the only .asf in the folder); "
                          "pass --asf FILE")


def _read_acclaim(amc: Path, asf: "Path | None", fps: float):
    return read_acclaim_clip(_asf_for(amc, asf), amc, fps=fps)


def acclaim_sources(src: "str | Path", *, asf: "str | Path | None" = None, fps: float = 120.0) -> list[MocapSource]:
    root, files = _files(src, (".amc",), "AMC")
    asf_path = Path(asf).expanduser() if asf is not None else None
    if asf_path is not None and not asf_path.is_file():
        raise FileNotFoundError(f"--asf {asf_path}: not found")
    return [MocapSource(str(f.relative_to(root)), partial(_read_acclaim, f, asf_path, fps)) for f in files]


def positions_sources(src: "str | Path", *, joint_names: "str | Sequence[str] | None" = None,
                      fps: "float | None" = None) -> list[MocapSource]:
    """``joint_names``: a list, a comma-separated string, or a names file (.txt / .json)."""
    if isinstance(joint_names, str):
        p = Path(joint_names).expanduser()
        joint_names = read_joint_names(p) if p.is_file() else [n.strip() for n in joint_names.split(",") if n.strip()]
    root, files = _files(src, (".npy", ".npz"), "positions")
    return [MocapSource(str(f.relative_to(root)), partial(read_positions_clip, f, joint_names=joint_names, fps=fps))
            for f in files]
