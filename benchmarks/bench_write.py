"""Output writing throughput of ``diffkfc sample --jobs``: motions/s through the jobs
writer (``diffkfc.sampling.jobs._write_outputs``: joints by FK, then each format's file,
written atomically), on this machine's CPU and disk.

The writer runs beside the sampling loop, so for a job file to run at the GPU's rate it
must write faster than the loop samples (~300 motions/s for ``paper`` at batch 512 on an
H200, ``benchmarks/RESULTS.md``). ``--writers`` as ``run_jobs`` takes it: 1 = one thread,
N > 1 = N worker processes (their start-up is timed apart, in the warm-up).

    python benchmarks/bench_write.py --motions 256 --formats npz,bvh --writers 1,2
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from diffkfc.sampling import SampleSettings
from diffkfc.sampling import jobs as J


def time_writes(pool, n: int, features, skeleton: str, formats: tuple[str, ...], out: Path) -> float:
    """Seconds for ``pool`` to write ``n`` copies of the motion ``features [T, F]`` in ``formats``."""
    st = SampleSettings(sampler="ddim", steps=50)
    frames = features.shape[0]
    res = {"features": features, "keyframe_idx": []}
    info = J.WriterInfo(skeleton, "bench_write")
    jobs = [J.parse_job({"id": f"j{i}", "text": "a person walks forward", "length": frames, "seed": i}, i + 1)
            for i in range(n)]
    t0 = time.perf_counter()
    for fut in [pool.submit(J._write_outputs, info, job, st, res, out, formats, {}) for job in jobs]:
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
    p.add_argument("--formats", default="npz", help="comma list of npz, bvh, gif, mp4")
    p.add_argument("--writers", default="1", help="comma list: 1 = one thread, N > 1 = N processes")
    p.add_argument("--dir", default=None, help="write here (default: a temporary directory under /tmp)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    formats = J._check_formats(a.formats.split(","))
    if "html" in formats:
        p.error("--formats: html is one page per run, not a per-motion file")
    if a.motions < 1 or a.frames < 2:
        p.error("--motions must be >= 1 and --frames >= 2")
    if a.features:
        feats, source = np.load(a.features).astype(np.float32), a.features
    else:
        feats, source = (0.1 * torch.randn(a.frames, 263, generator=torch.Generator().manual_seed(0))).numpy(), "random"
    rows = []
    for writers in (int(w) for w in a.writers.split(",")):
        if writers < 1:
            p.error("--writers must be >= 1")
        warm = min(2 * writers, a.motions)
        with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
            pool = J._writer_pool(writers)
            try:
                start = time_writes(pool, warm, feats, a.skeleton, formats, Path(tmp) / "warm")  # start-up, imports
                dt = time_writes(pool, a.motions, feats, a.skeleton, formats, Path(tmp) / "out")
            finally:
                pool.shutdown(wait=True)
        kind = "thread" if writers == 1 else f"{writers} processes"
        rows.append(dict(motions=a.motions, frames=int(feats.shape[0]), motion=source, formats=list(formats),
                         writers=writers, seconds=dt, motions_per_s=a.motions / dt, warmup_seconds=start,
                         warmup=f"{warm} motions written first by the same writers (start-up included)"))
        print(f"{','.join(formats):>12} {source} motion, {kind}: {a.motions / dt:7.1f} motions/s "
              f"({1e3 * dt / a.motions:.1f} ms each; start-up + {warm} motions {start:.1f} s)", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(dict(rows=rows), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
