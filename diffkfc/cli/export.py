"""``diffkfc export``: our sampled ``.npz`` files → BVH / gif / mp4 (:func:`diffkfc.io.export_motion`)."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", type=Path, help="motion .npz files written by `diffkfc sample`")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: beside each input)")
    parser.add_argument("--formats", default="bvh,gif", help="comma-separated: bvh, gif, mp4 (default bvh,gif)")
    parser.add_argument("--bvh-scale", type=float, default=100.0, help="BVH units per metre (default 100: cm)")


def run_from_args(args) -> int:
    from diffkfc.io import EXPORT_FORMATS, export_motion

    formats = [f.strip().lower() for f in args.formats.split(",") if f.strip()]
    bad = [f for f in formats if f not in EXPORT_FORMATS]
    if bad or not formats:
        raise ValueError(f"--formats must be a comma-separated subset of {EXPORT_FORMATS}, got {args.formats!r}")
    missing = [str(p) for p in args.inputs if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"input file(s) not found: {', '.join(missing)}")
    for path in args.inputs:
        written = export_motion(path, args.out, formats=formats, bvh_scale=args.bvh_scale)
        for fmt, dest in written.items():
            print(f"{path} -> {dest}")
    return 0
