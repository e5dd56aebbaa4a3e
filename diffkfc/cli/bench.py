"""``diffkfc bench``: run a benchmark script of the source tree's ``benchmarks/`` folder."""
from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

NAMES = ("ops", "sample", "train")


def _bench_dir() -> Path:
    return Path(__file__).resolve().parent.parent.parent / "benchmarks"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("which", choices=NAMES, help="benchmarks/bench_<which>.py")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="arguments passed to the benchmark")


def run_from_args(args) -> int:
    path = _bench_dir() / f"bench_{args.which}.py"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: benchmarks ship with the source tree (pip install -e .)")
    sys.argv = [str(path), *args.rest]
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0
