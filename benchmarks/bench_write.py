"""Output writing throughput of ``diffkfc sample --jobs``: motions/s through the jobs
writer (``diffkfc.sampling.jobs._write_outputs``: joints by FK, then each format's file,
written atomically), on this machine's CPU and disk.

The writer runs on one thread beside the sampling loop, so for a job file to run at the
GPU's rate it must write faster than the loop samples (~300 motions/s for ``paper`` at
batch 512 on an H200, ``benchmarks/RESULTS.md``). ``--threads`` times it with more
threads (Python-bound work shares the GIL, so more threads help only where the work
releases it: zlib, disk syncs).

    python benchmarks/bench_write.py --motions 256 --formats npz,bvh --threads 1,2
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from diffkfc.sampling import SampleSettings
from diffkfc.sampling import jobs as J


class _Writer:
    """The sampler attributes the writer reads."""

    def __init__(self, skeleton: str) -> None:
        self.skeleton, self.model_id = skeleton, "bench_write"


def time_writes(n: int, features: torch.Tensor, skeleton: str, formats: tuple[str, ...], threads: int,
                out: Path) -> float:
    """Seconds to write ``n`` copies of the motion ``features [T, F]`` in ``formats`` on ``threads`` threads."""
    st = SampleSettings(sampler="ddim", steps=50)
    frames = features.shape[0]
    res = {"features": features, "keyframe_idx": []}
    jobs = [J.parse_job({"id": f"j{i}", "text": "a person walks forward", "length": frames, "seed": i}, i + 1)
            for i in range(n)]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(threads, thread_name_prefix="bench-writer") as pool:
        for fut in [pool.submit(J._write_outputs, _Writer(skeleton), job, st, res, out, formats, {}) for job in jobs]:
            fut.result()
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--motions", type=int, default=256)
    p.add_argument("--frames", type=int, default=196, help="frames of the default (random) motion")
    p.add_argument("--features", default=None,
                   help="a motion's features (.npy [T, F], e.g. a HumanML3D new_joint_vecs file) instead of random "
                        "ones: BVH's joint solve is slowest on random motions (bones far from their rest direction)")
    p.add_argument("--skeleton", default="t2m", help="the features' skeleton (default t2m)")
    p.add_argument("--formats", default="npz", help="comma list of npz, bvh (gif / mp4 render: slower, not timed here)")
    p.add_argument("--threads", default="1", help="comma list of writer thread counts")
    p.add_argument("--dir", default=None, help="write here (default: a temporary directory under /tmp)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    formats = J._check_formats(a.formats.split(","))
    if set(formats) - {"npz", "bvh"}:
        p.error("--formats: npz and bvh only")
    if a.motions < 1 or a.frames < 2:
        p.error("--motions must be >= 1 and --frames >= 2")
    if a.features:
        import numpy as np

        feats, source = torch.from_numpy(np.load(a.features)).float(), a.features
    else:
        feats, source = 0.1 * torch.randn(a.frames, 263, generator=torch.Generator().manual_seed(0)), "random"
    rows = []
    for threads in (int(t) for t in a.threads.split(",")):
        if threads < 1:
            p.error("--threads must be >= 1")
        with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
            time_writes(min(8, a.motions), feats, a.skeleton, formats, threads, Path(tmp) / "warm")  # first files
            dt = time_writes(a.motions, feats, a.skeleton, formats, threads, Path(tmp) / "out")
        rows.append(dict(motions=a.motions, frames=int(feats.shape[0]), motion=source, formats=list(formats), threads=threads, seconds=dt,
                         motions_per_s=a.motions / dt, warmup=f"{min(8, a.motions)} motions written first"))
        print(f"{','.join(formats):>8} {source} motion, threads={threads}: {a.motions / dt:7.0f} motions/s "
              f"({1e3 * dt / a.motions:.2f} ms each)", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(dict(rows=rows), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
