"""``diffkfc demo`` (``make demo``): sample a few motions with the shipped model.

Writes a jobs file into ``--out`` and runs it: for held-out clips of the embedded
DeepMimic data, a text prompt plus 5 % of the clip's frames as keyframes, and one prompt
with hand-picked keyframes taken from another clip; each motion comes out as ``.npz``,
``.bvh`` and ``.gif`` (keyframe poses in another colour), with ``manifest.jsonl`` and
``index.html``, the browser viewer over all of them (:mod:`diffkfc.viewer`).
The data directory is built from ``pybullet``'s clips on first use.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

# (id, caption, keyframe source clip, frames or rate) — the clips are in the test split,
# so the model never saw them.
DEMO_JOBS = (
    ("walk_forward", "a person walks forward", "walker_0walk_forward", {"rate": 0.05}),
    ("turn_left", "a person walks and turns to the left", "walker_turn_left1", {"rate": 0.05}),
    ("dance", "a person dances energetically", "humanoid3d_dance_b", {"rate": 0.05}),
    # keyframes at these fractions of the motion's length (first, a third, two thirds, last)
    ("walk_keyframes", "a person walks forward", "walker_0walk_forward", {"at": [0.0, 1 / 3, 2 / 3, 1.0]}),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory (default out/demo)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="checkpoint or training run directory (default: the shipped model)")
    parser.add_argument("--data-root", type=Path, default=None, help="converted DeepMimic directory (default: cache)")
    parser.add_argument("--steps", type=int, default=50, help="DDIM steps (default 50)")
    parser.add_argument("--length", type=int, default=120, help="frames per motion (default 120 = 6 s)")
    parser.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    parser.add_argument("--formats", default="npz,bvh,gif,html",
                        help="comma list of npz,bvh,gif,mp4,html (default npz,bvh,gif,html; html: OUT/index.html)")


def write_jobs(path: Path, length: int) -> Path:
    lines = []
    for seed, (job_id, text, clip, keys) in enumerate(DEMO_JOBS):
        if "at" in keys:
            keys = {"frames": sorted({round(f * (length - 1)) for f in keys["at"]})}
        spec = {"source": f"dataset:{clip}", **keys}
        lines.append(json.dumps({"id": job_id, "text": text, "length": length, "keyframes": spec, "seed": seed}))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def run_from_args(args) -> int:
    import torch

    from diffkfc.cli.sample import load_sampler
    from diffkfc.data import ensure_deepmimic
    from diffkfc.sampling import SampleSettings
    from diffkfc.sampling.jobs import read_manifest, run_jobs

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    sampler = load_sampler(str(args.checkpoint) if args.checkpoint else None, device=device)
    data_root = ensure_deepmimic(args.data_root)
    settings = SampleSettings(sampler="ddim", steps=args.steps)
    jobs = write_jobs(args.out / "jobs.jsonl", args.length)
    formats = [f for f in args.formats.split(",") if f]
    counts = run_jobs(sampler, jobs, args.out, settings=settings, formats=formats, data_root=data_root)
    for rec in read_manifest(args.out):
        print(f"{rec['id']:<16} {rec['status']:<8} {' '.join(Path(f).name for f in rec.get('files', []))}"
              f"{'  ' + rec['message'] if rec.get('message') else ''}")
    print(f"demo: {counts} -> {args.out}")
    if "html" in formats and (args.out / "index.html").is_file():
        print(f"demo: viewer {args.out / 'index.html'}")
    return 0 if counts.get("error", 0) == 0 else 1
