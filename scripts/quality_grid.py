"""The quality grid of docs/QUALITY.md: ``diffkfc eval`` at every keyframe rate and sampler.

    python scripts/quality_grid.py --checkpoint CK --data DIR --out grid.json \\
        [--rates 0,0.01,0.02,0.05,0.1,0.2] [--ddpm-rates 0.05] [--repeats 5] [--crops 32] [--budget-s 480] \\
        [--modes diffkfc,diffkfc-notg,inpaint,grad,none] [--ddpm-repeats N]

For each keyframe rate, DDIM-50 runs every method (DiffKFC w/ and w/o TG, inpaint, grad,
no keyframes; at rate 0 only "no keyframes", which is then the same network with nothing
given); DDPM-1000 runs the rates of ``--ddpm-rates``. Each cell is a
:func:`diffkfc.metrics.evaluate.evaluate` over ``--crops`` random crops of the held-out
split (so R-Precision's batch of 32 is filled), ``--repeats`` repeats (fresh keyframes and
noise), mean ± 95 % CI. The JSON (one record per cell: sampler, rate, the table's
summary and markdown) is rewritten after every cell, so a run cut short keeps what it
finished; ``scripts/quality_report.py`` turns it into the tables and plot.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from diffkfc.metrics.evaluate import EvalConfig, evaluate

ALL_MODES = ("diffkfc", "diffkfc-notg", "inpaint", "grad", "none")


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def _sampler(args):
    """The checkpoint's sampler; captions come from the dataset's caption cache when it has
    one for the model's text encoder (GPU machines may lack the MiniLM package)."""
    from diffkfc.model.checkpoint import read_config, resolve_checkpoint
    from diffkfc.model.text import TextCache
    from diffkfc.sampling import Sampler

    ckpt = resolve_checkpoint(args.checkpoint)
    name = read_config(ckpt)["model"].get("text_encoder")
    cache = Path(args.data) / "text_cache.safetensors"
    encoder = None
    if cache.is_file():
        loaded = TextCache.load(cache)
        encoder = loaded if loaded.name == name else None
    device = args.device if args.device != "auto" else ("cuda" if __import__("torch").cuda.is_available() else "cpu")
    return Sampler.from_checkpoint(ckpt, device=device, text_encoder=encoder, precision=args.precision)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--rates", default="0,0.01,0.02,0.05,0.1,0.2")
    p.add_argument("--ddpm-rates", default="0.05")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--crops", type=int, default=32)
    p.add_argument("--modes", default=",".join(ALL_MODES),
                   help="methods at rates > 0 (default: all); rate 0 always runs 'none' alone")
    p.add_argument("--ddpm-repeats", type=int, default=None, help="repeats of the DDPM-1000 cells (default: --repeats)")
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", default="auto", choices=["auto", "bf16-true", "bf16", "fp32"],
                   help="the sampler's network precision (default auto: bf16-true on CUDA, fp32 on the CPU)")
    p.add_argument("--budget-s", type=float, default=None, help="stop starting new cells after this many seconds")
    args = p.parse_args(argv)
    cells = [("ddim", 50, r) for r in _floats(args.rates)] + [("ddpm", None, r) for r in _floats(args.ddpm_rates)]
    sampler = _sampler(args)
    records, t_start = [], time.perf_counter()
    for kind, steps, rate in cells:
        if args.budget_s is not None and time.perf_counter() - t_start > args.budget_s:
            print(f"quality_grid: budget of {args.budget_s:.0f} s spent; skipping {kind} rate {rate}", file=sys.stderr)
            continue
        modes = ("none",) if rate == 0 else tuple(m for m in args.modes.split(",") if m)
        repeats = args.repeats if kind == "ddim" or args.ddpm_repeats is None else args.ddpm_repeats
        cfg = EvalConfig(checkpoint=args.checkpoint, data=args.data, split=args.split, rate=rate, modes=modes,
                         sampler=kind, steps=steps,
                         repeats=repeats, crops=args.crops, batch_size=args.crops,
                         device=args.device, seed=0)
        t0 = time.perf_counter()
        table = evaluate(cfg, sampler=sampler, log=lambda s: None)
        dt = time.perf_counter() - t0
        records.append({"sampler": kind, "steps": steps or 1000, "rate": rate, "seconds": round(dt, 1),
                        "precision": sampler.precision or "auto",
                        "repeats": repeats, "modes": list(modes),
                        "summary": json.loads(table.to_json())["summary"], "markdown": table.to_markdown()})
        args.out.write_text(json.dumps({"checkpoint": args.checkpoint, "crops": args.crops, "repeats": args.repeats,
                                        "cells": records}, indent=1) + "\n")
        print(f"quality_grid: {kind} rate {rate:g}: {dt:.1f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
