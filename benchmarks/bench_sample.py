"""Sampling throughput of the path users get, against the pure-PyTorch path, same run (STYLE item 14).

    python benchmarks/bench_sample.py --presets paper,small --batch 1,512 --json out.json
    python benchmarks/bench_sample.py --quick          # tiny model, CPU-friendly

What is timed: ``Sampler.sample`` with per-row seeds (row ``b`` seed ``b``: the path of
``diffkfc sample --jobs`` and of every seeded call), N = ``--length`` frames, ~10 %
keyframes, **random (untrained) weights** (the cost does not depend on the weights).
Two paths per case, in the same process:

* ``reference``: ``ops.backend("reference")`` (pure PyTorch, as ``DIFFKFC_BACKEND=reference``),
  ``precision="fp32"``, eager;
* ``fast``: automatic backends, ``precision="bf16"`` (autocast; x_t and the scheduler in
  fp32) on CUDA, fp32 on CPU;
* ``graph``: ``fast`` with the whole loop recorded as one CUDA graph (``graph=True``; CUDA
  only): its warm-up is one full call (records the graph and replays it, timed as
  ``record_seconds``), then the timed call replays it with the same shapes;
* ``compiled``: ``graph`` with the denoiser, and with placed keyframes the world-space
  guidance's Gauss–Newton corrections, through ``torch.compile`` (inductor; the warm-up
  call compiles too).

``--precisions`` gives the fast / graph / compiled paths' precision on CUDA, one set of
rows each: ``bf16`` (autocast; x_t and the scheduler in fp32) and ``bf16-true`` (a bf16
copy of the weights, bf16 activations; x_t and the scheduler in fp32).

Guidance configs: ``plain`` (1 pass), ``paper`` (keyframe CFG 2.5 + transition guidance
r = 100, x0 mode: 2 passes), ``paper+text`` (text CFG 1.5 too: 3 passes), ``paper+world``
(``paper`` with placed keyframes on the t2m skeleton, so the world-space keyframe guidance
runs with its defaults: the path of ``diffkfc sample`` / ``demo`` / ``eval`` with keyframes
taken from motions). Each timed call
follows a warm-up call of the same shapes (3 steps), checked finite; the row says so. The
card's bf16 matmul rate is measured in the run (8192² products, CUDA events); the
denoiser's FLOPs per step are counted with ``torch.utils.flop_counter`` on the prepared
condition (cross-attention K/V excluded: computed once per sample), and each row reports
the denoiser's achieved rate over the whole sampling call (``loop TF/s``) and, for
``--denoiser-rows``, the denoiser alone (``net TF/s``), both as a fraction of the matmul
rate. ``--budget-s`` skips the remaining cases once the run has taken that long (cases
run in the order given: most important first). ``--jobs N`` also times
``diffkfc.sampling.jobs.run_jobs`` on N text-only jobs with the fast path (``--jobs-formats``,
``--jobs-writers``).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import sys
import tempfile
import time

import torch

from diffkfc import ops
from diffkfc.model import DiffKFC, Keyframes, model_config
from diffkfc.sampling import SampleSettings, Sampler

CONFIGS = {
    "plain": dict(kf_scale=1.0, text_scale=1.0, tg_scale=0.0),
    "paper": dict(kf_scale=2.5, text_scale=1.0, tg_scale=100.0, tg_mode="x0"),
    "paper+text": dict(kf_scale=2.5, text_scale=1.5, tg_scale=100.0, tg_mode="x0"),
    "guided-exact": dict(kf_scale=2.5, text_scale=1.0, tg_scale=100.0, tg_mode="exact"),
}
CONFIGS["paper+world"] = CONFIGS["paper"]  # the same settings, with placed keyframes (PLACED)
PASSES = {"plain": 1, "paper": 2, "paper+text": 3, "guided-exact": 2, "paper+world": 2}
# configs whose keyframes are placed (root position and heading given) and whose sampler has
# the skeleton and feature statistics: the world-space keyframe guidance acts, with its
# defaults (SampleSettings.kf_guidance, kf_guidance_iters, kf_refine_iters) — the path of
# ``diffkfc sample`` / ``demo`` / ``eval`` with keyframes taken from motions
PLACED = {"paper+world"}
SAMPLERS = {"ddim50": dict(sampler="ddim", steps=50), "ddpm1000": dict(sampler="ddpm", steps=None)}
STEPS = {"ddim50": 50, "ddpm1000": 1000}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def matmul_rate(device: torch.device) -> dict:
    """Measured dense matmul rate (TFLOP/s): bf16 8192² on CUDA (median of 20, CUDA events);
    on CPU a float32 1024² product (bf16 matmul has no fast path on most CPUs)."""
    if device.type == "cuda":
        n, dtype = 8192, torch.bfloat16
        a = torch.randn(n, n, device=device, dtype=dtype)
        b = torch.randn(n, n, device=device, dtype=dtype)
        for _ in range(3):
            a @ b
        times = []
        for _ in range(20):
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            a @ b
            e.record()
            e.synchronize()
            times.append(s.elapsed_time(e) / 1e3)
        t = statistics.median(times)
    else:
        n, dtype = 1024, torch.float32
        a, b = torch.randn(n, n), torch.randn(n, n)
        a @ b
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            a @ b
            times.append(time.perf_counter() - t0)
        t = statistics.median(times)
    return {"tflops": 2 * n**3 / t / 1e12, "n": n, "dtype": str(dtype).replace("torch.", "")}


def make_inputs(cfg, bs: int, n: int, device, seed: int = 0, placed: bool = False):
    g = torch.Generator().manual_seed(seed)
    emb = torch.randn(bs, cfg.text_dim, generator=g).to(device)
    mask = torch.zeros(bs, n, dtype=torch.bool)
    mask[:, :: max(1, n // 10)] = True  # ~10 % keyframes, the first frame included
    values = torch.randn(bs, n, cfg.feature_dim, generator=g)
    kf = Keyframes(mask, values)
    if placed:  # where the keyframes put the body: the root path of a slow random motion
        from diffkfc.data import features_to_placement

        kf = kf.with_placement(features_to_placement(0.05 * values, "t2m"))
    return emb, kf.to(device)


@contextlib.contextmanager
def path_context(path: str):
    if path == "reference":
        with ops.backend("reference"):
            yield
    else:
        yield


def set_block_backends(model, first: int | None) -> list[int]:
    """Force the encoder's narrow DMA blocks ``first, first + 1, ...`` onto ``triton``
    (``DMABlock.backend``), the others back to the automatic choice; ``None`` = all automatic.
    Returns the forced blocks' indices."""
    forced = []
    for i, block in enumerate(model.encoder.blocks):
        on = first is not None and i >= first and not block.is_global
        block.backend = "triton" if on else None
        if on:
            forced.append(i)
    return forced


def path_precision(path: str, device, wanted: str = "bf16") -> str:
    return "fp32" if path == "reference" or device.type != "cuda" else wanted


@contextlib.contextmanager
def denoiser_call(model, cfg, rows: int, n: int, device, precision: str, seed: int, compile: bool = False):
    """Inside inference mode (and bf16 autocast for ``precision="bf16"``; a bf16 copy of the
    model for ``"bf16-true"``): a function making one denoiser call on ``rows`` random rows
    of ``n`` frames at t = 500, with the condition prepared once (cross-attention K/V
    cached) and no padding; ``compile``: the denoiser through ``torch.compile``."""
    emb, kf = make_inputs(cfg, rows, n, device, seed=seed)
    pad = torch.ones(rows, n, dtype=torch.bool, device=device)
    if precision == "bf16-true":
        import copy

        model = copy.deepcopy(model).to(torch.bfloat16)
    amp = torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext()
    denoise = torch.compile(model.denoise) if compile else model.denoise
    with torch.inference_mode(), amp:
        cond = model.prepare_condition(model.encode_condition(emb, kf, pad), padded=False)
        x = torch.randn(rows, n, cfg.feature_dim, device=device)
        t = torch.full((rows,), 500, dtype=torch.long, device=device)
        yield lambda: denoise(x, t, cond, None)


def profile_denoiser(model, cfg, rows: int, n: int, device, precision: str, compile: bool = False) -> None:
    """Print the kernels of one denoiser call (after 3 warm-up calls), by CUDA time."""
    from torch.profiler import ProfilerActivity, profile

    with denoiser_call(model, cfg, rows, n, device, precision, seed=3, compile=compile) as call:
        for _ in range(3):
            call()
        _sync(device)
        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            call()
            _sync(device)
    print(f"profile: one denoiser call, rows={rows}, n={n}, {precision}{', compiled' if compile else ''}:")
    print(prof.key_averages().table(sort_by="self_cuda_time_total", row_limit=32, max_name_column_width=60))


def denoiser_flops(model, cfg, passes: int, n: int, device, precision: str) -> float:
    """FLOPs of one denoising step's network call for ONE motion (``passes`` rows), prepared
    condition (cross-attention K/V cached), counted by torch's FlopCounterMode."""
    from torch.utils.flop_counter import FlopCounterMode

    with denoiser_call(model, cfg, passes, n, device, precision, seed=1) as call:
        counter = FlopCounterMode(display=False)
        with counter:
            call()
    return float(counter.get_total_flops())


def time_denoiser(model, cfg, rows: int, n: int, device, precision: str, reps: int = 10,
                  compile: bool = False) -> float:
    """Median seconds of one denoiser call over ``rows`` rows (prepared condition, no padding)."""
    with denoiser_call(model, cfg, rows, n, device, precision, seed=2, compile=compile) as call:
        for _ in range(3):
            call()
        _sync(device)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            call()
            _sync(device)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_jobs(sampler, cfg, n_jobs: int, settings, device, min_len: int, max_len: int, formats=("npz",),
              writers: int | None = None) -> dict:
    """``run_jobs`` on ``n_jobs`` text-only jobs (random lengths) into ``formats``, fast path,
    ``writers`` as ``diffkfc sample --writers`` (None: auto), batch size 512.

    Run twice on the same sampler, into two directories (nothing skipped): the first run is
    what a user's file gets in a fresh process (each batch shape sampled eagerly the first
    time it comes), the second records each shape's loop as a CUDA graph (the automatic
    choice records a shape the second time it comes). Both times are reported."""
    from diffkfc.sampling import jobs as J

    g = torch.Generator().manual_seed(0)
    lengths = torch.randint(min_len, max_len + 1, (n_jobs,), generator=g).tolist()
    formats = J._check_formats(formats)
    writers = J.default_writers(n_jobs, formats) if writers is None else writers
    with tempfile.TemporaryDirectory() as tmp:
        path = f"{tmp}/jobs.jsonl"
        with open(path, "w") as f:
            for i, length in enumerate(lengths):
                f.write(json.dumps({"id": f"j{i}", "text": f"a person does motion {i % 37}", "length": length,
                                    "seed": i}) + "\n")
        times, counts = [], None
        for out in ("first", "second"):
            t0 = time.perf_counter()
            counts = J.run_jobs(sampler, path, f"{tmp}/{out}", settings=settings, formats=formats, batch_size=512,
                                rank=0, world=1, progress=False, writers=writers)
            _sync(device)
            times.append(time.perf_counter() - t0)
        batches = len(J._batches(J.read_jobs(path), 512, 1.25))
    first, second = times
    return {"jobs": n_jobs, "seconds": first, "motions_per_s": n_jobs / first, "second_run_seconds": second,
            "batches": batches, "counts": counts, "lengths": f"{min_len}..{max_len}", "formats": list(formats),
            "writers": writers}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--presets", "--preset", default="small", help="comma list of paper, small, tiny")
    p.add_argument("--batch", default="1,64,512")
    p.add_argument("--length", type=int, default=196)
    p.add_argument("--samplers", default="ddim50", help="comma list of ddim50, ddpm1000")
    p.add_argument("--configs", default="paper,paper+text", help=f"comma list of {', '.join(CONFIGS)}")
    p.add_argument("--paths", default="fast,reference", help="comma list of fast, graph, compiled, reference")
    p.add_argument("--precisions", default="bf16",
                   help="comma list of the fast / graph / compiled paths' precisions on CUDA: bf16 (autocast), "
                        "bf16-true (bf16 weights and activations); each gives its own rows (default: bf16)")
    p.add_argument("--profile", action="store_true",
                   help="print the kernels of one denoiser call at the largest batch, per precision")
    p.add_argument("--profile-batch", type=int, default=0, metavar="B",
                   help="with --profile: the batch of the profiled (and timed) denoiser call (default: the largest)")
    p.add_argument("--reference-batches", default=None,
                   help="batch sizes that also run the reference path (default: all)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                   help="weights dtype of the fast path's model (default float32 + autocast)")
    p.add_argument("--budget-s", type=float, default=0.0, help="skip the remaining cases past this many seconds")
    p.add_argument("--jobs", type=int, default=0, metavar="N", help="also time run_jobs on N text-only jobs")
    p.add_argument("--jobs-formats", default="npz", help="with --jobs: the files each job writes (default npz)")
    p.add_argument("--jobs-writers", type=int, default=None, metavar="N",
                   help="with --jobs: writers as diffkfc sample --writers (default: auto)")
    p.add_argument("--quick", action="store_true", help="tiny model, batch 1,4, length 40, ddim50, CPU-friendly")
    p.add_argument("--triton-from-block", type=int, default=None, metavar="K",
                   help="fast paths: force the encoder's narrow DMA blocks K, K+1, ... onto triton (the later "
                        "blocks see dense tokens once the keyframes are dilated; default: the automatic choice)")
    p.add_argument("--json", help="write results here")
    a = p.parse_args(argv)
    if a.quick:
        a.presets, a.batch, a.length, a.samplers = "tiny", "1,4", 40, "ddim50"
    device = torch.device(a.device)
    t_start = time.perf_counter()
    name = device_name(device)
    rate = matmul_rate(device)
    print(f"device: {name}   torch {torch.__version__}   measured matmul rate {rate['tflops']:.1f} TFLOP/s "
          f"({rate['dtype']} {rate['n']}²)   weights: random (untrained)", flush=True)
    batches = [int(b) for b in a.batch.split(",")]
    ref_batches = batches if a.reference_batches is None else [int(b) for b in a.reference_batches.split(",")]
    rows, skipped, jobs_rows, denoiser_rows = [], [], [], []
    for preset in a.presets.split(","):
        cfg = model_config(preset, feature_dim=263, dropout=0.0)
        torch.manual_seed(0)
        model = DiffKFC(cfg).to(device=device).eval()
        fast_model = model if a.dtype == "float32" else DiffKFC(cfg).to(device=device, dtype=torch.bfloat16).eval()
        params = model.num_parameters()
        n = a.length
        flops = {}
        for sname in a.samplers.split(","):
            for cname in a.configs.split(","):
                for bs in batches:
                    for path, want in [(p_, q_) for p_ in a.paths.split(",")
                                       for q_ in (["fp32"] if p_ == "reference" else a.precisions.split(","))]:
                        if path == "reference" and bs not in ref_batches:
                            continue
                        if device.type != "cuda" and path != "reference" and want != a.precisions.split(",")[0]:
                            continue  # every precision is fp32 off CUDA
                        case = f"{preset} B={bs} {sname} {cname} {path} {want}"
                        if a.budget_s and time.perf_counter() - t_start > a.budget_s:
                            skipped.append(case)
                            continue
                        if path in ("graph", "compiled") and device.type != "cuda":
                            skipped.append(f"{case} (CUDA graphs need a CUDA device)")
                            continue
                        prec = path_precision(path, device, want)
                        m = model if path == "reference" else fast_model
                        forced = set_block_backends(m, None if path == "reference" else a.triton_from_block)
                        recorded = path in ("graph", "compiled")
                        world = {"skeleton": "t2m", "mean": torch.zeros(263), "std": torch.ones(263)} \
                            if cname in PLACED else {}
                        sampler = Sampler(m, precision=prec, graph=recorded, compile=path == "compiled", **world)
                        st = SampleSettings(**SAMPLERS[sname], **CONFIGS[cname])
                        emb, kf = make_inputs(cfg, bs, n, device, placed=cname in PLACED)
                        seeds = list(range(bs))
                        record_s = None
                        with path_context(path):
                            t0 = time.perf_counter()
                            out = sampler.sample(None, [n] * bs, keyframes=kf,
                                                 settings=st if recorded else st.replace(steps=3),
                                                 text_emb=emb, seeds=seeds)
                            assert torch.isfinite(out.features).all(), f"{case}: non-finite sample"
                            _sync(device)
                            if recorded:
                                record_s = time.perf_counter() - t0
                            t0 = time.perf_counter()
                            sampler.sample(None, [n] * bs, keyframes=kf, settings=st, text_emb=emb, seeds=seeds)
                            _sync(device)
                            dt = time.perf_counter() - t0
                        key = (cname, prec)
                        if key not in flops:  # the same network FLOPs whatever the bf16 flavour
                            flops[key] = denoiser_flops(model, cfg, PASSES[cname], n, device,
                                                        "bf16" if prec != "fp32" else prec)
                        steps = STEPS[sname]
                        achieved = flops[key] * bs * steps / dt / 1e12
                        row = dict(preset=preset, parameters=params, batch=bs, length=n, sampler=sname,
                                   steps=steps, config=cname, passes=PASSES[cname], path=path, precision=prec,
                                   backend="reference" if path == "reference" else "auto",
                                   triton_blocks=forced, seconds=dt,
                                   ms_per_motion=1e3 * dt / bs, motions_per_s=bs / dt,
                                   denoiser_gflop_per_motion_step=flops[key] / 1e9,
                                   loop_tflops=achieved, loop_fraction_of_matmul=achieved / rate["tflops"],
                                   warmup=("one full call (compiles, records the graph), then 1 timed replay"
                                           if recorded else "one 3-step call of the same shapes, then 1 timed call"),
                                   record_seconds=record_s,
                                   seeds="per row (row b: seed b)", weights="random")
                        rows.append(row)
                        print(f"{preset:>6} B={bs:<4} {sname:>8} {cname:>10} {path:>9} {prec:>9} "
                              f"{dt:8.3f} s {row['ms_per_motion']:9.2f} ms/motion {row['motions_per_s']:9.1f} motions/s "
                              f"loop {achieved:6.1f} TF/s ({100 * row['loop_fraction_of_matmul']:4.1f} %)", flush=True)
        if a.jobs and not (a.budget_s and time.perf_counter() - t_start > a.budget_s):
            from diffkfc.model import HashEncoder

            prec = path_precision("fast", device, a.precisions.split(",")[0])
            sampler = Sampler(fast_model, text_encoder=HashEncoder(dim=cfg.text_dim), skeleton="t2m",
                              mean=torch.zeros(263), std=torch.ones(263), precision=prec)
            sname = a.samplers.split(",")[0]
            st = SampleSettings(**SAMPLERS[sname], **CONFIGS["paper+text"])
            try:
                r = time_jobs(sampler, cfg, a.jobs, st, device, min(40, n), n, formats=a.jobs_formats.split(","),
                              writers=a.jobs_writers)
                r.update(preset=preset, sampler=sname, config="paper+text (text-only jobs: text CFG only)",
                         precision=prec, warmup="none: the first run_jobs of the file in this process (each new "
                                                "batch shape eager); second_run_seconds: the same again (each "
                                                "shape recorded)")
                jobs_rows.append(r)
                print(f"{preset:>6} jobs={a.jobs} {sname} run_jobs ({a.jobs_formats}, writers {r['writers']}) "
                      f"{r['seconds']:8.3f} s {r['motions_per_s']:9.1f} motions/s ({r['batches']} batches; "
                      f"second run, recording: {r['second_run_seconds']:.3f} s)", flush=True)
            except Exception as exc:  # report, do not lose the table
                print(f"{preset:>6} jobs: failed: {type(exc).__name__}: {exc}", flush=True)
        variants = [(q_, False) for q_ in a.precisions.split(",")]
        if "compiled" in a.paths.split(","):
            variants += [(q_, True) for q_ in a.precisions.split(",")]
        for cname in a.configs.split(","):
            for want, comp in variants:
                if device.type != "cuda" or not batches or (a.budget_s and time.perf_counter() - t_start > a.budget_s):
                    break
                prec = path_precision("fast", device, want)
                bs = a.profile_batch or max(batches)
                rows_n = PASSES[cname] * bs
                if a.profile and cname == a.configs.split(",")[0]:
                    profile_denoiser(fast_model, cfg, rows_n, n, device, prec, compile=comp)
                dt = time_denoiser(fast_model, cfg, rows_n, n, device, prec, compile=comp)
                f = denoiser_flops(model, cfg, PASSES[cname], n, device, "bf16" if prec != "fp32" else prec) * bs
                denoiser_rows.append(dict(preset=preset, config=cname, rows=rows_n, length=n, precision=prec,
                                          compiled=comp, ms=1e3 * dt, tflops=f / dt / 1e12,
                                          fraction_of_matmul=f / dt / 1e12 / rate["tflops"],
                                          warmup="3 calls, median of 10"))
                r = denoiser_rows[-1]
                print(f"{preset:>6} denoiser alone {cname:>10} rows={rows_n} {prec}{' compiled' if comp else ''}: "
                      f"{r['ms']:.2f} ms/call {r['tflops']:.1f} TF/s ({100 * r['fraction_of_matmul']:.1f} % of "
                      f"measured matmul)", flush=True)
        del model, fast_model
        if device.type == "cuda":
            torch.cuda.empty_cache()

    # summary: fast / reference ratios at equal cases
    print("\nsummary (same run; ratio = reference time / fast time):")
    print(f"{'preset':>6} {'batch':>5} {'sampler':>8} {'config path precision':>26} {'fast ms/motion':>15} "
          f"{'ref ms/motion':>14} {'ratio':>6} {'fast loop % matmul':>18}")
    ratios = []
    for r in rows:
        if r["path"] not in ("fast", "graph", "compiled"):
            continue
        ref = next((q for q in rows if q["path"] == "reference" and all(
            q[k] == r[k] for k in ("preset", "batch", "sampler", "config"))), None)
        ratio = ref["seconds"] / r["seconds"] if ref else None
        if ratio:
            ratios.append(dict(preset=r["preset"], batch=r["batch"], sampler=r["sampler"], config=r["config"],
                               path=r["path"], precision=r["precision"], ratio=ratio))
        case = f"{r['config']} {r['path']} {r['precision']}"
        print(f"{r['preset']:>6} {r['batch']:>5} {r['sampler']:>8} {case:>26} {r['ms_per_motion']:15.2f} "
              f"{(ref['ms_per_motion'] if ref else float('nan')):14.2f} {(ratio or float('nan')):6.2f} "
              f"{100 * r['loop_fraction_of_matmul']:17.1f}%")
    if skipped:
        print(f"skipped (past --budget-s {a.budget_s:.0f} s, or as said): {'; '.join(skipped)}")
    result = dict(device=name, torch=torch.__version__, date=time.strftime("%Y-%m-%d"), matmul=rate, rows=rows,
                  ratios=ratios, denoiser=denoiser_rows, jobs=jobs_rows, skipped=skipped,
                  seconds=time.perf_counter() - t_start, argv=sys.argv[1:] if argv is None else list(argv))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
