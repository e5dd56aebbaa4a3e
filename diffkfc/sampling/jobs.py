"""Batch sampling jobs: one JSON object per line, sharded, resumable (SPEC §7 "Jobs").

A job line::

    {"id": "walk_01", "text": "a person walks forward", "length": 120,
     "keyframes": "clip.npz:0,40,80" | {"source": "clip.npz", "frames": [0, 40]} |
                  {"source": "dataset:walk", "rate": 0.05} | null,
     "seed": 7, "kf_scale": 2.5, "tg_scale": 100, ...}

Any :class:`~diffkfc.sampling.SampleSettings` field may be given per job (it overrides the
run's settings). Relative keyframe paths are resolved against the jobs file's directory.
A missing ``seed`` is derived from the id (BLAKE2b), so a job is always reproducible.

Rules:

* ids match ``[A-Za-z0-9._-]+`` and are not ``.``/``..``: outputs never escape ``out``.
* Jobs with equal settings are sorted by length and batched (``batch_size`` rows, the
  longest at most ``max_pad`` × the shortest), padded; each row draws its noise from its
  own generator seeded by its job's seed, so a job's output does not depend on its batch.
* Under ``torchrun`` rank ``r`` of ``W`` (env ``RANK`` / ``WORLD_SIZE``) takes the lines
  ``i`` with ``i % W == r`` (malformed lines included, so each is reported once).
* Every output (``<id>.npz``, ``.bvh``, ``.gif``) is written atomically (a temporary file
  renamed: no partial file is ever visible), without an fsync each (one ``os.sync`` when the
  rank's jobs are done: a sync per file cost the writer its time on slow disks); a job whose
  outputs all exist and whose npz reads back (its zip CRCs checked) is skipped, so a killed
  run resumes, and a file torn by a power loss is sampled again.
* Each rank appends one record per job to ``manifest.rank<r>.jsonl`` (flushed per line,
  fsynced at most once a second and at the end):
  ``{"id", "line", "status": "ok"|"skipped"|"error", "message", "files", "rank"}``.
  At the end each rank drops ``manifest.rank<r>.done``; rank 0 waits for all of them (up to
  ``merge_timeout`` s) and writes ``manifest.jsonl``: the latest record of every line, in line
  order. :func:`read_manifest` reads the merged file or the parts together. A run of one
  process removes its part, its ``.done`` and ``manifest.merged`` once merged (a killed
  run keeps its part, so the next run's manifest still holds the killed run's records).
* A malformed line or a failing job is recorded with its error; the rest proceed.
* ``html`` in ``formats``: at the end rank 0 writes ``index.html``, the browser viewer
  over every motion in ``out`` (:func:`diffkfc.viewer.write_viewer`).
"""
from __future__ import annotations

import dataclasses
import collections
import hashlib
import json
import os
import re
import sys
import time
from concurrent.futures import BrokenExecutor, CancelledError, Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .references import KeyframeSpec, frames_at_rate, keyframes_from_references, load_reference, parse_frames, parse_keyframe_spec
from .settings import SampleSettings

__all__ = ["Job", "JobError", "validate_job_id", "parse_job", "read_jobs", "shard", "dist_env", "run_jobs",
           "read_manifest", "MANIFEST", "output_paths", "job_seed", "default_writers", "WriterInfo"]

MANIFEST = "manifest.jsonl"
MERGED = "manifest.merged"  # rank 0 writes the run token here once manifest.jsonl is complete
SYNC_EVERY_S = 1.0  # a rank's manifest part is fsynced at most this often (and when the run ends)
_ID = re.compile(r"[A-Za-z0-9._-]+")
_JOB_KEYS = {"id", "text", "length", "keyframes", "seed", "rate"}
_SETTING_KEYS = {f.name for f in dataclasses.fields(SampleSettings)} - {"return_history"}


def validate_job_id(job_id: Any, *, name: str = "id") -> str:
    """A job id that is safe as a file stem: ``[A-Za-z0-9._-]+``, not ``.``/``..``."""
    if not isinstance(job_id, str):
        raise ValueError(f"{name} must be a string, got {type(job_id).__name__}")
    if not job_id or job_id in (".", "..") or not _ID.fullmatch(job_id) or job_id.startswith("."):
        raise ValueError(f"{name} {job_id!r} is not a safe file name: use letters, digits, '.', '_', '-' "
                         "(no '/', '..', leading '.', NUL or empty)")
    if len(job_id) > 200:
        raise ValueError(f"{name} is longer than 200 characters")
    return job_id


def job_seed(job_id: str) -> int:
    """A stable seed from a job id (when the line gives none)."""
    return int.from_bytes(hashlib.blake2b(job_id.encode(), digest_size=8).digest(), "little") >> 2


@dataclass(frozen=True)
class Job:
    line: int
    id: str
    text: str
    length: int
    seed: int
    keyframes: KeyframeSpec | None = None
    rate: float | None = None
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class JobError:
    line: int
    id: str | None
    message: str


def _resolve(spec: KeyframeSpec, base: Path | None) -> KeyframeSpec:
    if spec.kind in ("npz", "bvh") and base is not None and not Path(spec.source).is_absolute():
        return dataclasses.replace(spec, source=str(base / spec.source))
    return spec


def parse_job(obj: Any, line: int, *, base: Path | None = None) -> Job:
    """A :class:`Job` from a decoded JSON line; ``ValueError`` naming the field otherwise."""
    if not isinstance(obj, dict):
        raise ValueError(f"a job must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - _JOB_KEYS - _SETTING_KEYS)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}")
    job_id = validate_job_id(obj.get("id"))
    text = obj.get("text")
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"text must be a non-empty string, got {text!r}")
    length = obj.get("length")
    if isinstance(length, bool) or not isinstance(length, int) or length < 1:
        raise ValueError(f"length must be an int >= 1, got {length!r}")
    seed = obj.get("seed", None)
    if seed is None:
        seed = job_seed(job_id)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    rate = obj.get("rate")
    kf = obj.get("keyframes")
    spec = None
    if isinstance(kf, str):
        spec = parse_keyframe_spec(kf, name="keyframes")
    elif isinstance(kf, dict):
        bad = sorted(set(kf) - {"source", "frames", "rate"})
        if bad or not isinstance(kf.get("source"), str):
            raise ValueError("keyframes must be 'SRC:FRAMES' or {'source': SRC, 'frames': [...] | 'rate': r}")
        spec = parse_keyframe_spec(kf["source"], name="keyframes.source")
        if kf.get("frames") is not None:
            fr = kf["frames"]
            if not isinstance(fr, list) or any(isinstance(f, bool) or not isinstance(f, int) for f in fr):
                raise ValueError(f"keyframes.frames must be a list of ints, got {fr!r}")
            spec = dataclasses.replace(spec, frames=parse_frames(",".join(map(str, fr)), name="keyframes.frames"))
        rate = kf.get("rate", rate)
    elif kf is not None:
        raise ValueError(f"keyframes must be a string or an object, got {type(kf).__name__}")
    if rate is not None:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= 1:
            raise ValueError(f"rate must be a number in (0, 1], got {rate!r}")
        rate = float(rate)
    if spec is not None and spec.frames is None and rate is None:
        raise ValueError("keyframes give no frames: list them (SRC:0,40) or give a rate")
    overrides = {k: obj[k] for k in obj if k in _SETTING_KEYS}
    if spec is not None:
        spec = _resolve(spec, base)
    return Job(line=line, id=job_id, text=text, length=length, seed=int(seed), keyframes=spec, rate=rate,
               overrides=overrides)


def read_jobs(path: str | os.PathLike) -> list[Job | JobError]:
    """Every non-blank line of ``path`` as a :class:`Job` or a :class:`JobError` (never raises on a line)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"jobs file not found: {path}")
    out: list[Job | JobError] = []
    seen: dict[str, int] = {}
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, 1):
            if not raw.strip():
                continue
            job_id = None
            try:
                try:
                    obj = json.loads(raw)
                except json.JSONDecodeError as e:
                    raise ValueError(f"malformed JSON ({e.msg} at column {e.colno})") from None
                if isinstance(obj, dict) and isinstance(obj.get("id"), str):
                    job_id = obj["id"] if _ID.fullmatch(obj["id"] or "-") else None
                job = parse_job(obj, lineno, base=path.parent)
                if job.id in seen:
                    raise ValueError(f"duplicate id {job.id!r} (first on line {seen[job.id]})")
                seen[job.id] = lineno
                out.append(job)
            except (ValueError, TypeError) as e:
                out.append(JobError(lineno, job_id, f"line {lineno}: {e}"))
    return out


def dist_env() -> tuple[int, int]:
    """``(rank, world_size)`` from ``RANK`` / ``WORLD_SIZE`` (torchrun), default ``(0, 1)``."""
    try:
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError as e:
        raise ValueError(f"RANK / WORLD_SIZE must be integers: {e}") from e
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"need 0 <= RANK < WORLD_SIZE, got RANK={rank} WORLD_SIZE={world}")
    return rank, world


def shard(items: Sequence, rank: int, world: int) -> list:
    """Items ``i`` with ``i % world == rank``."""
    return [it for i, it in enumerate(items) if i % world == rank]


def output_paths(out_dir: Path, job_id: str, formats: Sequence[str]) -> dict[str, Path]:
    # html is one page per folder (written at the end of run_jobs), not a file per job
    return {fmt: out_dir / f"{job_id}.{fmt}" for fmt in formats if fmt != "html"}


def _complete(paths: dict[str, Path]) -> bool:
    if not all(p.is_file() and p.stat().st_size > 0 for p in paths.values()):
        return False
    try:
        from diffkfc.io import load_motion_npz

        load_motion_npz(paths["npz"])
    except (ValueError, OSError):
        return False
    return True


class _Manifest:
    def __init__(self, out_dir: Path, rank: int) -> None:
        self.path = out_dir / f"manifest.rank{rank}.jsonl"
        self.rank = rank
        self._f = open(self.path, "a", encoding="utf-8")
        self._synced = float("-inf")

    def write(self, line: int, job_id: str | None, status: str, message: str = "", files: Iterable[Path] = (),
              seed: int | None = None) -> None:
        rec = {"line": line, "id": job_id, "status": status, "message": message,
               "files": [Path(p).name for p in files], "rank": self.rank, "time": round(time.time(), 3)}
        if seed is not None:
            rec["seed"] = int(seed)
        self._f.write(json.dumps(rec, sort_keys=True) + "\n")
        self._f.flush()  # other processes (and a killed run's resume) see the line now
        now = time.monotonic()
        if now - self._synced >= SYNC_EVERY_S:  # on disk at most a second later (a sync per line took
            os.fsync(self._f.fileno())           # the sampling thread's time on slow disks)
            self._synced = now

    def close(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()


def read_manifest(out_dir: str | os.PathLike) -> list[dict]:
    """The latest record of every job line: ``manifest.jsonl`` and any newer rank parts, in line order."""
    out_dir = Path(out_dir)
    latest: dict[int, dict] = {}
    files = ([out_dir / MANIFEST] if (out_dir / MANIFEST).is_file() else []) + sorted(out_dir.glob("manifest.rank*.jsonl"))
    for p in files:
        for raw in p.read_text(encoding="utf-8").splitlines():
            if not raw.strip():
                continue
            try:
                rec = json.loads(raw)
            except json.JSONDecodeError:
                continue  # a line cut by a kill
            old = latest.get(rec["line"])
            if old is None or rec.get("time", 0) >= old.get("time", 0):
                latest[rec["line"]] = rec
    return [latest[k] for k in sorted(latest)]


def _run_token() -> str:
    """Identifies this launch, so a stale ``.done`` of an earlier run is not taken.

    torchrun's run id is ``none`` unless a rendezvous id is given, so the launcher's pid
    (the parent of every worker of one launch) is part of it too.
    """
    world = os.environ.get("WORLD_SIZE", "1")
    parent = str(os.getppid()) if world != "1" else ""
    return f"{os.environ.get('TORCHELASTIC_RUN_ID', '')}:{world}:{parent}"


def _wait_for(path: Path, token: str, timeout: float) -> bool:
    deadline = time.time() + timeout
    while True:
        try:
            if path.read_text() == token:
                return True
        except OSError:
            pass
        if time.time() > deadline:
            return False
        time.sleep(0.2)


def _merge(out_dir: Path, world: int, timeout: float) -> bool:
    from diffkfc.io import atomic_write_text

    deadline = time.time() + timeout
    token = _run_token()

    def done(r: int) -> bool:
        p = out_dir / f"manifest.rank{r}.done"
        try:
            return p.read_text() == token
        except OSError:
            return False

    while not all(done(r) for r in range(world)):
        if time.time() > deadline:
            return False
        time.sleep(0.2)
    recs = read_manifest(out_dir)
    atomic_write_text(out_dir / MANIFEST, "".join(json.dumps(r, sort_keys=True) + "\n" for r in recs))
    atomic_write_text(out_dir / MERGED, token)
    return True


def _batches(jobs: list[Job], batch_size: int, max_pad: float) -> list[list[Job]]:
    groups: dict[str, list[Job]] = {}
    for j in jobs:
        groups.setdefault(json.dumps(j.overrides, sort_keys=True), []).append(j)
    out = []
    for key in sorted(groups):
        cur: list[Job] = []
        for j in sorted(groups[key], key=lambda j: (j.length, j.line)):
            if cur and (len(cur) >= batch_size or j.length > max_pad * cur[0].length):
                out.append(cur)
                cur = []
            cur.append(j)
        if cur:
            out.append(cur)
    return out


def run_jobs(sampler, jobs: "str | os.PathLike | Sequence[Job | JobError]", out_dir: str | os.PathLike, *,
             settings: SampleSettings,
             formats: Sequence[str] = ("npz",), batch_size: int = 64, max_pad: float = 1.25,
             rank: int | None = None, world: int | None = None, data_root=None, progress: bool = True,
             merge_timeout: float = 600.0, on_output: Callable[[Job], None] | None = None,
             render_kw: dict | None = None, overwrite: bool = False, writers: int = 1) -> dict[str, int]:
    """Run this rank's share of ``jobs`` (a jobs file, or parsed entries) into ``out_dir``.

    Returns counts by status. ``overwrite=True`` re-samples jobs whose outputs exist.
    ``writers=1`` writes each batch's files in a background thread while the next batch
    samples (at most ``2 × batch_size`` finished motions wait to be written); ``0`` writes
    them in the calling thread; ``N > 1`` in ``N`` worker processes (started with
    ``spawn``, ~2 s each, in parallel): a gif takes seconds and a BVH tens of ms of CPU
    (``benchmarks/bench_write.py``), which one thread cannot keep up with at the GPU's
    sampling rate (a script that calls this with ``N > 1`` needs the usual ``if __name__ ==
    "__main__":`` guard, as for any ``spawn``). The outputs are the same.
    :func:`default_writers` picks one.

    ``sampler`` is a :class:`~diffkfc.sampling.Sampler` (with text encoder, statistics and
    skeleton). ``on_output(job)`` is called after each job's files are written (a hook for
    progress or tests).
    """
    from tqdm.auto import tqdm

    formats = _check_formats(formats)
    if not isinstance(writers, int) or isinstance(writers, bool) or writers < 0:
        raise ValueError(f"writers must be an int >= 0, got {writers!r}")
    if rank is None or world is None:
        rank, world = dist_env()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"manifest.rank{rank}.done").unlink(missing_ok=True)
    if rank == 0:
        (out_dir / MERGED).unlink(missing_ok=True)
    entries = shard(read_jobs(jobs) if isinstance(jobs, (str, os.PathLike)) else list(jobs), rank, world)
    manifest = _Manifest(out_dir, rank)
    counts = {"ok": 0, "skipped": 0, "error": 0}

    def record(line, job_id, status, message="", files=(), seed=None):
        counts[status] += 1
        manifest.write(line, job_id, status, message, files, seed)

    try:
        todo: list[Job] = []
        for e in entries:
            if isinstance(e, JobError):
                record(e.line, e.id, "error", e.message)
                continue
            paths = output_paths(out_dir, e.id, formats)
            if not overwrite and _complete(paths):
                record(e.line, e.id, "skipped", "outputs exist", paths.values(), e.seed)
            else:
                todo.append(e)
        # load references once per source, resolve frames and settings; bad jobs recorded here
        refs: dict[tuple, Any] = {}
        ready: list[tuple[Job, SampleSettings, Any, tuple[int, ...] | None]] = []
        max_length = getattr(sampler, "max_length", None)
        for job in todo:
            try:
                if max_length is not None and job.length > max_length:
                    raise ValueError(f"length {job.length} exceeds the model's maximum of {max_length} frames "
                                     "(raise it deliberately with --max-length)")
                st = settings.replace(**job.overrides) if job.overrides else settings
                ref, frames = None, None
                if job.keyframes is not None:
                    key = job.keyframes.key()
                    if key not in refs:
                        refs[key] = load_reference(job.keyframes, skeleton=sampler.skeleton, mean=sampler.mean,
                                                   std=sampler.std, data_root=data_root,
                                                   feature_dim=sampler.feature_dim)
                    ref = refs[key]
                    frames = job.keyframes.frames or frames_at_rate(min(job.length, ref.length), job.rate)
                    keyframes_from_references([ref], [frames], [job.length], feature_dim=sampler.feature_dim)
                ready.append((job, st, ref, frames))
            except (ValueError, TypeError, FileNotFoundError) as e:
                record(job.line, job.id, "error", f"line {job.line}: {e}")
        by_id = {j.id: (st, ref, fr) for j, st, ref, fr in ready}
        batches = _batches([j for j, *_ in ready], batch_size, max_pad)
        bar = tqdm(total=len(ready), disable=None if progress else True, desc=f"sample[rank {rank}/{world}]",
                   unit="motion", file=sys.stderr, smoothing=0.1)
        pending: collections.deque = collections.deque()  # (job, writer args, future) in submission order

        def finish(limit: int) -> None:
            """Record written jobs: every finished one at the front, and wait while more than
            ``limit`` are in flight (bounds the finished samples held in memory)."""
            while pending and (len(pending) > limit or pending[0][2].done()):
                job, args, fut = pending.popleft()
                try:
                    try:
                        files = fut.result()
                    except (BrokenExecutor, CancelledError):  # its writer process died (e.g. killed for memory)
                        # or the pool went with it: write it here
                        files = _write_outputs(*args)
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as e:  # noqa: BLE001
                    record(job.line, job.id, "error", f"writing outputs: {type(e).__name__}: {e}")
                else:
                    record(job.line, job.id, "ok", "", files, job.seed)
                    if on_output is not None:
                        on_output(job)
                bar.update(1)

        # npz / BVH / gif writing overlaps the sampling of the next batch: one writer thread (one,
        # so matplotlib never renders from two threads at once), or worker processes
        pool = _writer_pool(writers)
        info = WriterInfo(sampler.skeleton, sampler.model_id)
        try:
            for batch in batches:
                st = by_id[batch[0].id][0]
                try:
                    results = _sample_batch(sampler, batch, st, by_id, progress=progress and not bar.disable)
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as e:  # noqa: BLE001 — recorded, the rest proceed
                    msg = f"{type(e).__name__}: {e}"
                    for job in batch:
                        record(job.line, job.id, "error", msg)
                    bar.update(len(batch))
                    continue
                for job, res in zip(batch, results):
                    args = (info, job, st, res, out_dir, formats, render_kw or {})
                    fut = None
                    if pool is not None:
                        try:
                            fut = pool.submit(_write_outputs, *args)
                        except BrokenExecutor as e:  # a writer process died: write here from now on
                            _writer_lost(pool, e)
                            pool = None
                    if fut is None:
                        fut = _write_now(args)
                    pending.append((job, args, fut))
                    if pool is None:
                        finish(0)
                finish(2 * batch_size)
            finish(0)
        finally:
            if pool is not None:
                pool.shutdown(wait=True)
        bar.close()
        if hasattr(os, "sync"):  # the outputs, written without a sync each, on disk before the run is done
            os.sync()
    finally:
        manifest.close()
    (out_dir / f"manifest.rank{rank}.done").write_text(_run_token())
    if rank == 0 and not _merge(out_dir, world, merge_timeout):
        print(f"diffkfc sample: not every rank finished within {merge_timeout}s; "
              f"read the parts with diffkfc.sampling.jobs.read_manifest({str(out_dir)!r})", file=sys.stderr)
    elif world == 1:  # one process: manifest.jsonl holds every record; no other rank reads the rest
        for name in (f"manifest.rank{rank}.jsonl", f"manifest.rank{rank}.done", MERGED):
            (out_dir / name).unlink(missing_ok=True)
    elif rank != 0:
        # Stay until rank 0 has merged: under torchrun a rank that exits first (non-zero
        # when it recorded errors) gets its siblings killed mid-work.
        _wait_for(out_dir / MERGED, _run_token(), merge_timeout)
    if rank == 0 and "html" in formats:  # one page over every motion of out_dir
        from diffkfc.viewer import NoMotionsError, write_viewer

        try:
            write_viewer(out_dir)
        except NoMotionsError as e:
            print(f"diffkfc sample: no viewer page: {e}", file=sys.stderr)
    return counts


def _check_formats(formats) -> tuple[str, ...]:
    fmts = tuple(dict.fromkeys(str(f).strip().lower().lstrip(".") for f in formats if str(f).strip()))
    bad = sorted(set(fmts) - {"npz", "bvh", "gif", "mp4", "html"})
    if bad or not fmts:
        raise ValueError(f"formats must be a comma list of npz,bvh,gif,mp4,html, got {','.join(fmts) or '(none)'}")
    if "npz" not in fmts:
        fmts = ("npz",) + fmts  # the npz is the record every other file is made from
    return fmts


def _sample_batch(sampler, batch: list[Job], st: SampleSettings, by_id, progress: bool = False) -> list[dict]:
    lengths = [j.length for j in batch]
    refs = [by_id[j.id][1] for j in batch]
    frames = [by_id[j.id][2] for j in batch]
    kf = None
    if any(r is not None for r in refs):
        kf = keyframes_from_references(refs, frames, lengths, feature_dim=sampler.feature_dim, device=sampler.device)
    res = sampler.sample([j.text for j in batch], lengths, keyframes=kf, settings=st, seeds=[j.seed for j in batch],
                         progress=progress, pad_to=_graph_padding(sampler, max(lengths)))
    feats = res.features_raw if res.features_raw is not None else res.features
    feats = feats.detach().float().cpu().numpy()  # one copy for the batch, not one per row
    out = []
    for i, job in enumerate(batch):
        out.append({"features": feats[i, : job.length].copy(),
                    "keyframe_idx": list(frames[i] or ())})
    return out


GRAPH_FRAME_BUCKET = 32  # with recorded loops, a batch's decoder tokens are padded to a multiple of this


def _graph_padding(sampler, n: int) -> int | None:
    """Frames to pad a batch to when the sampler records its loops (so that batches of
    similar lengths replay one graph), else ``None``. As ``diffkfc train --length-bucket``,
    the frames plus the decoder's condition tokens fill whole buckets (126 frames, 128 tokens:
    one tile of the attention kernels, where 128 frames would take two)."""
    from ..data import bucket_length
    from ..model import DiffKFC
    from .sampler import resolve_graph

    try:
        on = resolve_graph(getattr(sampler, "graph", None), sampler.device)
    except (ValueError, AttributeError):
        return None
    if not on:
        return None
    return bucket_length(n, GRAPH_FRAME_BUCKET, DiffKFC.CONDITION_TOKENS, getattr(sampler, "max_length", None))


@dataclass(frozen=True)
class WriterInfo:
    """What the writer needs of the sampler (picklable, for writer processes)."""

    skeleton: str
    model_id: str


def default_writers(n_jobs: int, formats: Sequence[str], cpus: int | None = None) -> int:
    """The writers :func:`run_jobs` should use: worker processes (up to 8, one core left to
    the sampling loop) when at least 16 jobs write BVH, gif or mp4 files, else one thread
    (``.npz`` alone: ~1.7 ms a motion, ~600 motions/s on one thread). ``cpus``: this
    process's share of the cores (default: ``os.cpu_count()`` over torchrun's
    ``LOCAL_WORLD_SIZE``, the ranks on this machine)."""
    if cpus is None:
        try:
            local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
        except ValueError:
            local = 1
        cpus = (os.cpu_count() or 1) // local
    slow = set(formats) & {"bvh", "gif", "mp4"}
    if not slow or n_jobs < 16 or cpus < 3:
        return 1
    return min(8, cpus - 1, n_jobs)


def _write_now(args) -> Future:
    """``_write_outputs(*args)`` in this thread, as a finished future."""
    fut: Future = Future()
    try:
        fut.set_result(_write_outputs(*args))
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception as e:  # noqa: BLE001 — recorded by the caller
        fut.set_exception(e)
    return fut


def _writer_lost(pool, exc: BaseException) -> None:
    """A writer process died: say so, and let the broken pool go (its unfinished jobs are
    written again in the sampling thread as they come up, and so is the rest)."""
    print(f"diffkfc sample: a writer process died ({type(exc).__name__}: {exc}); the remaining files are "
          "written by the sampling process", file=sys.stderr)
    pool.shutdown(wait=False)  # (its unfinished futures fail with the same error)


def _writer_pool(writers: int):
    if writers == 0:
        return None
    if writers == 1:
        return ThreadPoolExecutor(max_workers=1, thread_name_prefix="diffkfc-writer")
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn: the sampling process holds a CUDA context and threads, which a forked child must not inherit
    return ProcessPoolExecutor(max_workers=writers, mp_context=multiprocessing.get_context("spawn"))


def _write_outputs(info: WriterInfo, job: Job, st: SampleSettings, res: dict, out_dir: Path, formats,
                   render_kw) -> list[Path]:
    import torch

    from diffkfc.data.features import features_to_positions
    from diffkfc.data.skeleton import get_skeleton
    from diffkfc.io import positions_to_bvh, render_motion, save_motion_npz

    sk = get_skeleton(info.skeleton)
    feats = torch.as_tensor(res["features"])
    joints = features_to_positions(feats, sk).numpy()
    paths = output_paths(out_dir, job.id, formats)
    settings = st.to_dict()
    settings.update(keyframes=None if job.keyframes is None else f"{job.keyframes.kind}:{job.keyframes.source}",
                    rate=job.rate, job_line=job.line)
    written = []
    # the npz goes last: its presence (with the others) marks the job complete
    for fmt, path in paths.items():
        if fmt == "bvh":
            positions_to_bvh(joints, sk, path, fps=sk.fps, fsync=False)
        elif fmt in ("gif", "mp4"):
            render_motion(joints, sk, path, fps=sk.fps, keyframe_idx=res["keyframe_idx"], title=job.text,
                          fsync=False, **render_kw)
        else:
            continue
        written.append(path)
    save_motion_npz(paths["npz"], features=feats.numpy(), joints=joints, text=job.text,
                    keyframe_idx=np.asarray(res["keyframe_idx"], np.int64), settings=settings, seed=job.seed,
                    model_id=info.model_id, skeleton=sk.name, fps=sk.fps, length=job.length, fsync=False)
    return [paths["npz"], *written]
