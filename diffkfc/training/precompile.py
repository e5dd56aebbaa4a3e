"""Static-shape compiles ahead of a training run, side by side (``TrainConfig.compile_workers``).

With ``compile_shapes="static"`` every padded length is a graph of its own, compiled when
the length first comes: ~100 s each for the ``paper`` preset on a 16-core host, one after
the other. :func:`precompile` first runs ``workers`` processes at once; each sets up the
same run (data, model, the compiled step; nothing written) and takes one step on a batch
of each length of its share. Their compiles land in Inductor's on-disk cache
(``TORCHINDUCTOR_CACHE_DIR``), which the run then reads back. The workers' steps change
nothing of the run: its weights, batches and random draws are its own.

A worker is ``python -m diffkfc.training.precompile CONFIG.json I/K THREADS``: it runs on the
run's number of intra-op threads (a CPU graph's cache key holds it), whatever ``OMP_NUM_THREADS`` says.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from .config import TrainConfig

__all__ = ["padded_lengths", "probe_batch", "compile_share", "precompile", "auto_workers"]

log = logging.getLogger(__name__)


def padded_lengths(dataset: Any, bucket: int, offset: int) -> list[int]:
    """The padded lengths ``collate_motions(pad_multiple=bucket, pad_offset=offset,
    max_frames=dataset.max_length)`` can give for batches of ``dataset``, longest first: those
    of every crop length (a multiple of ``unit_length``) from a unit under the shortest item
    (HumanML3D's own crops may take one off) up to the longest one."""
    from ..data.humanml3d import bucket_length

    u, top = int(dataset.unit_length), int(dataset.max_length)
    cap = (top // u) * u
    lo = max(u, (int(dataset.min_length) + u - 1) // u * u - u)
    hi = cap
    if hasattr(dataset, "nominal_lengths") and len(dataset):
        nominal = dataset.nominal_lengths()
        hi = min(cap, int(nominal.max()))
        lo = max(u, min(lo, int(nominal.min()) - u))
    return sorted({bucket_length(m, int(bucket), int(offset), top) for m in range(lo, hi + 1, u)}, reverse=True)


def auto_workers(backend: str, lengths: int, *, distributed: bool = False, cpus: int | None = None) -> int:
    """``compile_workers=None``'s choice for a static run of ``lengths`` padded lengths: one
    worker per length, at most half of ``cpus`` (``os.cpu_count()``; each worker's Inductor
    compiles on a pool of its own), none below two or for a backend other than Inductor (no
    on-disk cache to fill) or under ``torchrun``. On one H200 host (16 cores) six workers
    compiled the ``paper`` preset's six lengths in 112 s, where each takes ~100 s alone."""
    if backend != "inductor" or distributed:
        return 0
    cpus = (os.cpu_count() or 1) if cpus is None else int(cpus)
    workers = min(int(lengths), cpus // 2)
    return workers if workers >= 2 else 0


def probe_batch(dataset: Any, batch_size: int, n_frames: int):
    """A ``MotionBatch`` of ``batch_size`` items of ``dataset`` (the first ones, repeated if
    few), each cut to at most ``n_frames`` frames, padded to exactly ``n_frames``: the shapes
    of a training batch of that padded length (the compiled step specialises on shapes only)."""
    from ..data import collate_motions

    items = []
    for i in range(int(batch_size)):
        it = dict(dataset[i % len(dataset)])
        m = min(int(it["length"]), int(n_frames))
        it["features"], it["length"] = it["features"][:m], m
        items.append(it)
    return collate_motions(items, n_frames=int(n_frames))


def compile_share(cfg: TrainConfig, index: int, parts: int) -> dict[str, Any]:
    """In a worker: set up the run of ``cfg`` and take one step at each ``index``-th of every
    ``parts`` padded lengths (:func:`padded_lengths`); returns what it compiled and how long it took."""
    from ..model import DiffKFC
    from .data import step_generator
    from .loop import Trainer, _batch_to

    t0 = time.perf_counter()
    trainer = Trainer(cfg.replace(compile_workers=0))
    lengths = padded_lengths(trainer.dataset, cfg.length_bucket, DiffKFC.CONDITION_TOKENS)
    mine = lengths[index::parts]
    device = trainer.device
    for n in mine:
        batch = _batch_to(probe_batch(trainer.dataset, cfg.batch_size, n), device)
        text_emb = trainer.cache.encode(list(batch.texts)).to(device)
        trainer.step_fn(batch, text_emb, step_generator(cfg.seed, device))
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return {"part": f"{index}/{parts}", "padded_lengths": mine, "all_padded_lengths": lengths,
            "seconds": time.perf_counter() - t0}


def _fx_graph_cache_on() -> None:
    """Turn on Inductor's on-disk FX-graph cache, here and for the workers, where it is off
    (on by default from torch 2.5; 2.4 needs asking)."""
    import torch._inductor.config as inductor_config

    if not getattr(inductor_config, "fx_graph_cache", False):
        inductor_config.fx_graph_cache = True
        os.environ["TORCHINDUCTOR_FX_GRAPH_CACHE"] = "1"  # for the workers
        log.info("compile_workers: Inductor's FX-graph cache turned on (the workers fill it)")


def precompile(cfg: TrainConfig, lengths: list[int], workers: int, *, show_progress: bool = False) -> dict[str, Any]:
    """Compile the static graphs of ``lengths`` (the run's padded lengths) with ``workers``
    processes side by side (at most one per length); returns ``{"workers", "padded_lengths",
    "seconds", "parts"}``. A failed worker raises ``RuntimeError`` with the tail of its output."""
    from tqdm import tqdm

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"precompile: workers must be an int >= 1, got {workers!r}")
    _fx_graph_cache_on()
    k = min(int(workers), len(lengths))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="diffkfc-precompile-") as tmp:
        config = Path(tmp) / "train_config.json"
        config.write_text(json.dumps(cfg.to_dict()))
        procs = []
        for i in range(k):
            out = open(Path(tmp) / f"worker{i}.log", "w+", encoding="utf-8")
            cmd = [sys.executable, "-m", "diffkfc.training.precompile", str(config), f"{i}/{k}",
                   str(torch.get_num_threads())]
            procs.append((subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=dict(os.environ)), out))
        parts, failed = [], []
        try:
            with tqdm(total=k, desc=f"compiling {len(lengths)} lengths", unit="worker",
                      disable=not show_progress) as bar:
                for i, (p, out) in enumerate(procs):
                    rc = p.wait()
                    out.seek(0)
                    text = out.read()
                    bar.update(1)
                    if rc != 0:
                        failed.append(f"worker {i}/{k} (lengths {lengths[i::k]}) exited with {rc}:\n{text[-3000:]}")
                        continue
                    last = [line for line in text.splitlines() if line.startswith("{")]
                    parts.append(json.loads(last[-1]) if last else {"part": f"{i}/{k}"})
        finally:  # interrupted (Ctrl-C) or done: no worker outlives this call
            for p, out in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
                out.close()
    if failed:
        raise RuntimeError("compile_workers: a compile worker failed\n" + "\n".join(failed))
    seconds = time.perf_counter() - t0
    log.info("compiled %d padded lengths %s with %d workers in %.0f s", len(lengths), lengths, k, seconds)
    return {"workers": k, "padded_lengths": list(lengths), "seconds": seconds, "parts": parts}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3:
        print("usage: python -m diffkfc.training.precompile CONFIG.json I/K THREADS", file=sys.stderr)
        return 2
    index, parts = (int(x) for x in argv[1].split("/"))
    torch.set_num_threads(int(argv[2]))
    cfg = TrainConfig(**json.loads(Path(argv[0]).read_text()))
    print(json.dumps(compile_share(cfg, index, parts)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
