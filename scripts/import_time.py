"""Wall time of importing diffkfc and of ``diffkfc --help``, each in a fresh interpreter.

    python scripts/import_time.py [--repeat 5] [--root DIR] [--json OUT]

Each case runs ``--repeat`` times in a new process (``python -c "import ..."``); the table
gives the median and the fastest. ``python -c pass`` and ``import torch`` are the floor
every diffkfc import pays. ``--root DIR`` times another checkout (``PYTHONPATH=DIR``, e.g.
an older commit unpacked with ``git archive``), so a change can be measured before / after
on the same machine. The machine's load matters: compare rows of one run.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CASES = {
    "python -c pass": ["-c", "pass"],
    "import torch": ["-c", "import torch"],
    "import diffkfc": ["-c", "import diffkfc"],
    "import diffkfc.ops": ["-c", "import diffkfc.ops"],
    "import diffkfc.ops (triton imported?)": ["-c", "import sys, diffkfc.ops; sys.exit(1 if 'triton' in sys.modules else 0)"],
    "diffkfc --help": ["-m", "diffkfc", "--help"],
}


def time_case(args: list[str], repeat: int, env: dict, cwd: str) -> tuple[list[float], int]:
    times, rc = [], 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, *args], env=env, cwd=cwd, capture_output=True, text=True)
        times.append(time.perf_counter() - t0)
        rc = rc or res.returncode
    return times, rc


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--root", default=str(Path(__file__).resolve().parents[1]),
                        help="checkout whose diffkfc is imported (default: this one)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    env = {k: v for k, v in os.environ.items() if k not in ("TRITON_INTERPRET", "PYTHONPATH")}
    env["PYTHONPATH"] = args.root
    cwd = args.root
    rows = []
    print(f"python {sys.version.split()[0]} ({sys.executable}); diffkfc from {args.root}; {args.repeat} runs each; "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'case':40s} {'median s':>9s} {'min s':>7s}")
    for name, case in CASES.items():
        times, rc = time_case(case, args.repeat, env, cwd)
        row = {"case": name, "median_s": statistics.median(times), "min_s": min(times), "rc": rc}
        rows.append(row)
        note = "" if rc == 0 else ("  (yes)" if "triton" in name else f"  (exit status {rc})")
        if "triton" in name and rc == 0:
            note = "  (no)"
        print(f"{name:40s} {row['median_s']:9.3f} {row['min_s']:7.3f}{note}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"root": args.root, "python": sys.version, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
