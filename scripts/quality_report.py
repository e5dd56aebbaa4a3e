"""docs/QUALITY.md's tables and plot from the JSON of ``scripts/quality_grid.py``.

    python scripts/quality_report.py grid.json --plot docs/quality_rates.png > tables.md

Prints markdown: the 5 % DDIM-50 table (every method, every metric), K-Err (world and
pose) and ADE against the keyframe rate per method, DDIM-50 against DDPM-1000, and the
issue's targets with the measured values; writes the plot (K-Err and ADE against the rate,
matplotlib, PNG).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

METHODS = ("DiffKFC (w/ TG)", "DiffKFC (w/o TG)", "inpaint (MDM-inp)", "grad (MDM-grad)", "no keyframes")


def _get(cell, method, key):
    m = (cell["summary"].get(method) or {}).get(key) or {}
    return m.get("mean"), m.get("ci")


def _fmt(v, ci=None, digits=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    s = f"{v:.{digits}f}"
    return s + (f" ± {ci:.{digits}f}" if ci is not None and math.isfinite(ci) else "")


def _cell(cells, sampler, rate):
    for c in cells:
        if c["sampler"] == sampler and abs(c["rate"] - rate) < 1e-9:
            return c
    return None


def rate_table(cells, sampler: str) -> str:
    rates = sorted({c["rate"] for c in cells if c["sampler"] == sampler})
    lines = ["| method | metric | " + " | ".join(f"{r:.0%}" for r in rates) + " |",
             "|---|---|" + "---:|" * len(rates)]
    for method in METHODS:
        for key, label in (("kerr", "K-Err world (m)"), ("kerr_pose", "K-Err pose (m)"), ("ade", "ADE (m)"),
                           ("ks", "KS (m/s²)")):
            vals = []
            for r in rates:
                c = _cell(cells, sampler, r)
                mth = "no keyframes" if r == 0 else method
                vals.append(_fmt(*_get(c, mth, key)) if c else "–")
            if all(v in ("n/a", "–") for v in vals):
                continue
            lines.append(f"| {method} | {label} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def targets(cells) -> str:
    out = []
    c5 = _cell(cells, "ddim", 0.05)
    if c5 is None:
        return "(no 5 % DDIM-50 cell)"
    kw, _ = _get(c5, METHODS[0], "kerr")
    kp, _ = _get(c5, METHODS[0], "kerr_pose")
    kn, _ = _get(c5, "no keyframes", "kerr")
    out.append(f"- K-Err world ≤ 0.05 m: {_fmt(kw)}; pose only ≤ 0.03 m: {_fmt(kp)}; "
               f"≥ 10× lower than without keyframes ({_fmt(kn)}): {kn / kw:.1f}×" if kw and kn else "- K-Err: n/a")
    ades = []
    for c in sorted((c for c in cells if c["sampler"] == "ddim"), key=lambda c: c["rate"]):
        m = "no keyframes" if c["rate"] == 0 else METHODS[0]
        ades.append((c["rate"], _get(c, m, "ade")[0]))
    mono = all(a[1] is not None and b[1] is not None and b[1] < a[1] for a, b in zip(ades, ades[1:]))
    a0 = dict(ades).get(0.0)
    a10 = dict(ades).get(0.1)
    out.append(f"- ADE falls with every rate step: {'yes' if mono else 'no'} "
               f"({', '.join(f'{r:.0%} {_fmt(v)}' for r, v in ades)}); at 10 % ≤ ¼ of 0 %: "
               + (f"{a10 / a0:.2f} of it" if a0 and a10 else "n/a"))
    ks = {m: _get(c5, m, "ks")[0] for m in METHODS[:4]}
    ks_real = _get(c5, "Real", "ks")[0]
    if ks_real is not None:
        d = {m: abs(v - ks_real) for m, v in ks.items() if v is not None}
        out.append(f"- KS (real {_fmt(ks_real)}): " + ", ".join(f"{m} {_fmt(ks[m])}" for m in d)
                   + f"; w/ TG closest of TG/no-TG/inpaint: "
                   + ("yes" if d and min(d, key=lambda m: d[m] if m != METHODS[3] else math.inf) == METHODS[0] else "no"))
    fid = {m: _get(c5, m, "fid")[0] for m in METHODS[:4]}
    out.append("- FID: " + ", ".join(f"{m} {_fmt(v)}" for m, v in fid.items()))
    cp = _cell(cells, "ddpm", 0.05)
    if cp is not None:
        kd, _ = _get(cp, METHODS[0], "kerr")
        out.append(f"- DDPM-1000 vs DDIM-50 K-Err: {_fmt(kd)} vs {_fmt(kw)}"
                   + (f" ({abs(kd - kw) / max(kw, 1e-9):.0%} apart)" if kd and kw else ""))
    return "\n".join(out)


def merge_cells(grids: list[list[dict]]) -> list[dict]:
    """One cell per (sampler, rate): the methods of every grid, later grids winning."""
    merged: dict[tuple, dict] = {}
    for cells in grids:
        for c in cells:
            key = (c["sampler"], round(c["rate"], 9))
            if key not in merged:
                merged[key] = {**c, "summary": dict(c["summary"])}
            else:
                m = merged[key]
                m["summary"].update(c["summary"])
                m["markdown"] = m["markdown"] + "\n\n" + c["markdown"]
    return list(merged.values())


def plot(cells, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, label in zip(axes, ("kerr", "kerr_pose", "ade"), ("K-Err world (m)", "K-Err pose (m)", "ADE (m)")):
        for method in METHODS:
            pts = []
            for c in sorted((c for c in cells if c["sampler"] == "ddim"), key=lambda c: c["rate"]):
                m = "no keyframes" if c["rate"] == 0 else method
                v, ci = _get(c, m, key)
                if v is not None and math.isfinite(v):
                    pts.append((100 * c["rate"], v, ci or 0.0))
            if pts:
                x, y, e = zip(*pts)
                ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=method)
        ax.set_xlabel("keyframe rate (%)")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("held-out clips, DDIM-50, mean ± 95 % CI")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grid", type=Path, nargs="+", help="grid JSON files; a later file's methods replace an "
                                                        "earlier file's in the same (sampler, rate) cell")
    p.add_argument("--plot", type=Path, default=None)
    args = p.parse_args(argv)
    cells = merge_cells([json.loads(g.read_text())["cells"] for g in args.grid])
    out = ["## Targets (5 % keyframes, DDIM-50)", "", targets(cells), "",
           "## Against the keyframe rate (DDIM-50)", "", rate_table(cells, "ddim"), ""]
    if any(c["sampler"] == "ddpm" for c in cells):
        out += ["## DDPM-1000", "", rate_table(cells, "ddpm"), ""]
    c5 = _cell(cells, "ddim", 0.05)
    if c5 is not None:
        out += ["## Every method and metric (5 %, DDIM-50)", "", c5["markdown"]]
    sys.stdout.write("\n".join(out) + "\n")
    if args.plot:
        plot(cells, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
