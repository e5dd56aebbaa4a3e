"""Benchmark the compiled operators against what a user would otherwise write.

For the dilated mask attention: every available diffkfc backend, the dense masked
``scaled_dot_product_attention`` (the ``reference`` backend), and on GPU
``torch.nn.attention.flex_attention`` with a block mask (compiled; block-mask creation
is timed separately and left out of the per-call time). Forward and forward+backward,
wall time per call (the Python op layer included) and, on CUDA, GPU time alone (20 calls
recorded as one CUDA graph, replayed, timed with CUDA events: "GPU fwd", "GPU f+b"),
fp32 and bf16. For the DCT smoothness prior: every backend's loss+gradient.

Correctness is checked first (each backend vs. the float64 reference); a backend that
disagrees is reported and not timed.

    python benchmarks/bench_ops.py                   # shapes for the device present
    python benchmarks/bench_ops.py --suite cpu       # the CPU acceptance shapes
    python benchmarks/bench_ops.py --suite gpu --json out.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field

import torch
import torch.utils.benchmark as tb

import diffkfc.ops as ops
from diffkfc import reference


@dataclass
class AttnCase:
    batch: int
    heads: int
    n: int
    window: int  # -1 = global
    density: float  # fraction of valid tokens
    dh: int = 64

    @property
    def name(self) -> str:
        w = "global" if self.window < 0 else str(self.window)
        return f"B{self.batch} H{self.heads} N{self.n} Dh{self.dh} w={w} valid={self.density:.0%}"


@dataclass
class Row:
    op: str
    case: str
    dtype: str
    impl: str
    fwd_ms: float | None = None
    fwdbwd_ms: float | None = None
    max_rel_err: float | None = None
    note: str = ""
    extra: dict = field(default_factory=dict)


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {platform.processor() or platform.machine()} ({torch.get_num_threads()} threads)"


def suites(device: torch.device) -> dict[str, list[AttnCase]]:
    gpu = []
    for w in (2, 8, -1):
        for dens in (0.05, 1.0):
            gpu.append(AttnCase(64, 8, 196, w, dens))
    for w in (8, -1):
        gpu.append(AttnCase(8, 8, 1024, w, 1.0))
        gpu.append(AttnCase(2, 8, 4096, w, 1.0))
    cpu = [
        AttnCase(8, 8, 196, 2, 0.05),
        AttnCase(8, 8, 196, 2, 0.5),
        AttnCase(8, 8, 196, 2, 1.0),
        AttnCase(8, 8, 196, 8, 1.0),
        AttnCase(8, 8, 196, -1, 1.0),
        AttnCase(1, 8, 1024, 8, 1.0),
        AttnCase(1, 8, 1024, 8, 0.05),
    ]
    # issue 16's kernel targets: B 128, bf16, 5 % valid at windows 2 and 8; the global window
    # over all-valid tokens (against unmasked Flash SDPA, timed in the same rows)
    target = [AttnCase(128, 8, 196, 2, 0.05), AttnCase(128, 8, 196, 8, 0.05), AttnCase(128, 8, 196, -1, 1.0)]
    # the narrow windows of the target shape at three densities (a kernel variant's cost off the
    # sparse inputs it is made for)
    narrow = [AttnCase(128, 8, 196, w, d) for w in (2, 8) for d in (0.05, 0.5, 1.0)]
    return {"gpu": gpu, "cpu": cpu, "target": target, "narrow": narrow}


def timeit(fn, device: torch.device, min_run_time: float) -> float:
    """Median milliseconds of ``fn`` after warm-up (CUDA synchronised by torch.utils.benchmark)."""
    for _ in range(3):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = tb.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    return t.blocked_autorange(min_run_time=min_run_time).median * 1e3


def copy_bandwidth(device: torch.device) -> dict:
    """Measured memory bandwidth (GB/s): a 1 GiB device-to-device copy on CUDA (best of
    10, CUDA events; bytes read + written), a 256 MiB copy on CPU."""
    n = (1 << 30 if device.type == "cuda" else 1 << 28) // 4
    src = torch.empty(n, device=device, dtype=torch.float32).fill_(1.0)
    dst = torch.empty_like(src)
    best = float("inf")
    for _ in range(10 if device.type == "cuda" else 3):
        if device.type == "cuda":
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            dst.copy_(src)
            e.record()
            e.synchronize()
            t = s.elapsed_time(e) / 1e3
        else:
            t0 = time.perf_counter()
            dst.copy_(src)
            t = time.perf_counter() - t0
        best = min(best, t)
    return {"gbps": 2 * src.numel() * 4 / best / 1e9, "bytes": 2 * src.numel() * 4}


def floor_bytes(op: str, shape: tuple, elem: int, backward: bool = False) -> int:
    """The bytes an op must move at least (RESULTS.md, "Memory and compute floors"):
    attention ``shape = (B, H, N, Dh)``: q, k, v read, out and lse written; with the backward
    also q, k, v, out, dO, lse read and dq, dk, dv written. DCT ``shape = (B, N, D)``: x
    read, grad written (fp32)."""
    if op == "dct_smoothness":
        b, n, d = shape
        return 2 * b * n * d * elem
    b, h, n, dh = shape
    t, lse = b * h * n * dh * elem, b * h * n * 4
    return 4 * t + lse + ((8 * t + lse) if backward else 0)


def graph_ms(fn, device: torch.device, reps: int = 20) -> float | None:
    """GPU milliseconds per call of ``fn`` with the host out of the way: ``reps`` calls
    recorded as one CUDA graph, replayed and timed with CUDA events (None off CUDA, or if
    the calls cannot be recorded)."""
    if device.type != "cuda":
        return None
    try:
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            for _ in range(3):
                fn()
        torch.cuda.current_stream(device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            for _ in range(reps):
                fn()
        graph.replay()
        torch.cuda.synchronize(device)
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        best = float("inf")
        for _ in range(5):
            start.record()
            graph.replay()
            end.record()
            end.synchronize()
            best = min(best, start.elapsed_time(end) / reps)
        return best
    except Exception:  # noqa: BLE001 — an op that cannot be recorded has no GPU-only time
        torch.cuda.synchronize(device)
        return None


def make_inputs(case: AttnCase, dtype, device, seed=0):
    g = torch.Generator(device="cpu").manual_seed(seed)
    shape = (case.batch, case.heads, case.n, case.dh)
    q, k, v = (torch.randn(shape, generator=g).to(device=device, dtype=dtype) for _ in range(3))
    valid = (torch.rand(case.batch, case.n, generator=g) < case.density).to(device)
    if case.density < 1.0:  # at least one keyframe per sequence, like the encoder's input
        valid[:, 0] = True
    return q, k, v, valid


def flex_impl(case: AttnCase, valid, device):
    """flex_attention with a block mask for the band & valid pattern (GPU only)."""
    from torch.nn.attention.flex_attention import create_block_mask, flex_attention

    w = case.n if case.window < 0 else case.window

    def mask_mod(b, h, qi, kj):
        return valid[b, kj] & ((qi - kj).abs() <= w)

    t0 = time.perf_counter()
    bm = create_block_mask(mask_mod, case.batch, None, case.n, case.n, device=device)
    torch.cuda.synchronize()
    build_ms = (time.perf_counter() - t0) * 1e3
    # every case and dtype compiles flex_attention anew
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from dynamo_limits import raise_recompile_limit

    raise_recompile_limit(256)
    compiled = torch.compile(flex_attention)

    def run(q, k, v):
        return compiled(q, k, v, block_mask=bm)

    return run, build_ms


def attention_rows(cases, dtypes, device, min_run_time, with_flex, on_rows=None) -> list[Row]:
    """Rows of every case; ``on_rows(rows so far)`` after each case (partial results survive a cut-off)."""
    rows = []
    backends = [b for b in ops.available_backends(device) if b != "reference"]
    for case in cases:
        window = case.n if case.window < 0 else case.window
        for dtype in dtypes:
            q, k, v, valid = make_inputs(case, dtype, device)
            ref64 = reference.dilated_mask_attention(q.double(), k.double(), v.double(), valid, window)
            impls = {"sdpa (reference)": lambda q, k, v: reference.dilated_mask_attention(q, k, v, valid, window)}
            if window >= case.n - 1 and bool(valid.all()):  # the same function: plain (Flash) SDPA, no mask
                impls["sdpa flash (no mask)"] = lambda q, k, v: torch.nn.functional.scaled_dot_product_attention(q, k, v)
            for b in backends:
                def run(q, k, v, b=b):
                    with ops.backend(b):
                        return ops.dilated_mask_attention(q, k, v, valid, window)
                impls[b] = run
            notes = {}
            if device.type == "cuda":  # what a call without a forced backend gets (window and density)
                chosen, unmasked = ops.dma_plan(q, k, v, valid, window)
                chosen = "unmasked SDPA (every token valid)" if unmasked else chosen
                chosen_bwd = ops.dma_backend(q.detach().requires_grad_(), k, v, valid, window)
                impls["auto"] = lambda q, k, v: ops.dilated_mask_attention(q, k, v, valid, window)
                notes["auto"] = f"chose {chosen} (forward), {chosen_bwd} (with backward)"
            if with_flex and device.type == "cuda":
                try:
                    impls["flex_attention"], build_ms = flex_impl(case, valid, device)
                    notes["flex_attention"] = f"block mask build {build_ms:.2f} ms (not in time)"
                except Exception as exc:  # flex missing on this torch
                    notes["flex_attention"] = f"unavailable: {type(exc).__name__}"
            for name, fn in impls.items():
                row = Row("dilated_mask_attention", case.name, str(dtype).replace("torch.", ""), name,
                          note=notes.get(name, ""))
                try:
                    out = fn(q, k, v).double()
                    # flex gives NaN-free zeros for key-less rows too; compare on every row
                    err = ((out - ref64).norm() / ref64.norm().clamp_min(1e-12)).item()
                    row.max_rel_err = err
                    tol = 1e-3 if dtype == torch.float32 else 3e-2
                    if not err <= tol:
                        row.note = f"WRONG (rel err {err:.2e} > {tol}); not timed"
                        rows.append(row)
                        continue
                    row.fwd_ms = timeit(lambda: fn(q, k, v), device, min_run_time)
                    qg, kg, vg = (t.detach().clone().requires_grad_(True) for t in (q, k, v))
                    grad = torch.randn_like(q)

                    def fb():
                        out = fn(qg, kg, vg)
                        torch.autograd.grad(out, (qg, kg, vg), grad)

                    row.fwdbwd_ms = timeit(fb, device, min_run_time)
                    # GPU time alone (the host's op layer and launches recorded away)
                    row.extra["fwd_gpu_ms"] = graph_ms(lambda: fn(q, k, v), device)
                    row.extra["fwdbwd_gpu_ms"] = graph_ms(fb, device)
                    shape, elem = (case.batch, case.heads, case.n, case.dh), q.element_size()
                    row.extra["floor_bytes"] = floor_bytes(row.op, shape, elem)
                    row.extra["floor_bytes_fwdbwd"] = floor_bytes(row.op, shape, elem, backward=True)
                except Exception as exc:
                    row.note = f"failed: {type(exc).__name__}: {str(exc)[:120]}"
                rows.append(row)
            del q, k, v
            if on_rows is not None:
                on_rows(rows)
    return rows


def dct_rows(batches, device, min_run_time) -> list[Row]:
    rows = []
    n, d, kk, hw, nb = 196, 263, 10, 5, 4
    for b in batches:
        g = torch.Generator().manual_seed(1)
        x = torch.randn(b, n, d, generator=g).to(device)
        lengths = torch.randint(40, n + 1, (b,), generator=g).to(device)
        key_idx = (torch.rand(b, kk, generator=g).to(device) * lengths[:, None]).long()
        key_idx[:, -2:] = -1  # some rows with fewer keyframes
        key_val = torch.randn(b, kk, d, generator=g).to(device)
        ref_loss, ref_grad = reference.dct_smoothness(x.double(), key_idx, key_val.double(), hw, nb, lengths)
        case = f"B{b} N{n} D{d} K{kk} hw{hw} m{nb}"
        for name in ops.available_backends(device):
            if name not in ops._OP_BACKENDS["dct_smoothness"]:
                continue

            def fn(name=name):
                with ops.backend(name):
                    return ops.dct_smoothness(x, key_idx, key_val, hw, nb, lengths)

            row = Row("dct_smoothness", case, "float32", name if name != "reference" else "torch (reference)")
            try:
                loss, grad = fn()
                err = max(
                    ((loss.double() - ref_loss).norm() / ref_loss.norm()).item(),
                    ((grad.double() - ref_grad).norm() / ref_grad.norm()).item(),
                )
                row.max_rel_err = err
                if not err <= 1e-4:
                    row.note = f"WRONG (rel err {err:.2e}); not timed"
                else:
                    row.fwd_ms = timeit(fn, device, min_run_time)
                    row.extra["fwd_gpu_ms"] = graph_ms(fn, device)
                    row.extra["floor_bytes"] = floor_bytes(row.op, (b, n, d), 4)
            except Exception as exc:
                row.note = f"failed: {type(exc).__name__}: {str(exc)[:120]}"
            rows.append(row)
    return rows


def print_table(rows: list[Row], dev_name: str, rates: dict | None = None) -> None:
    print(f"\ndevice: {dev_name}; torch {torch.__version__}; backends {ops.available_backends()}")
    gbps = None
    if rates:
        gbps = rates["copy"]["gbps"]
        print(f"measured in this run: matmul {rates['matmul']['tflops']:.1f} TFLOP/s ({rates['matmul']['dtype']} "
              f"{rates['matmul']['n']}²), copy bandwidth {gbps:.0f} GB/s; '% floor' = the op's minimum bytes at "
              "that bandwidth over its GPU time (forward, forward+backward)")
    base: dict[tuple, Row] = {}
    for r in rows:
        if r.impl.endswith("(reference)"):
            base[(r.op, r.case, r.dtype)] = r
    hdr = (f"{'op':<8} {'case':<44} {'dtype':<9} {'impl':<18} {'fwd ms':>9} {'x ref':>7} {'fwd+bwd ms':>11} {'x ref':>7} "
           f"{'GPU fwd':>8} {'GPU f+b':>8} {'% floor':>11}  note")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        b = base.get((r.op, r.case, r.dtype))
        sp = lambda a, c: f"{a / c:7.1f}" if (a and c) else "      -"  # noqa: E731
        f = f"{r.fwd_ms:9.3f}" if r.fwd_ms else "        -"
        fb = f"{r.fwdbwd_ms:11.3f}" if r.fwdbwd_ms else "          -"
        op = "dma" if r.op.startswith("dilated") else "dct"
        gpu = lambda key: f"{r.extra[key]:8.3f}" if r.extra.get(key) else "       -"  # noqa: E731

        def pct(bytes_key, ms_key):
            if not (gbps and r.extra.get(bytes_key) and r.extra.get(ms_key)):
                return "-"
            return f"{100 * r.extra[bytes_key] / (gbps * 1e9) / (r.extra[ms_key] / 1e3):.0f}"

        floor = f"{pct('floor_bytes', 'fwd_gpu_ms')}/{pct('floor_bytes_fwdbwd', 'fwdbwd_gpu_ms')}"
        print(f"{op:<8} {r.case:<44} {r.dtype:<9} {r.impl:<18} {f} {sp(b and b.fwd_ms, r.fwd_ms)} {fb} "
              f"{sp(b and b.fwdbwd_ms, r.fwdbwd_ms)} {gpu('fwd_gpu_ms')} {gpu('fwdbwd_gpu_ms')} {floor:>11}  {r.note}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--suite", choices=["cpu", "gpu", "target", "narrow"], default=None,
                   help="shape set (default: by device; target: issue 16's B 128 cases; narrow: windows 2 "
                        "and 8 of that shape at 5, 50 and 100 %% valid)")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--min-run-time", type=float, default=None, help="seconds of timing per measurement")
    p.add_argument("--no-flex", action="store_true", help="skip flex_attention")
    p.add_argument("--no-dct", action="store_true")
    p.add_argument("--no-attention", action="store_true", help="the DCT rows alone")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    suite = args.suite or ("gpu" if device.type == "cuda" else "cpu")
    dtypes = [getattr(torch, s) for s in args.dtypes.split(",") if s]
    mrt = args.min_run_time if args.min_run_time is not None else (0.2 if device.type == "cuda" else 0.5)
    dev_name = device_name(device)
    from bench_sample import matmul_rate

    rates = {"matmul": matmul_rate(device), "copy": copy_bandwidth(device)}
    print(f"device: {dev_name}; measured matmul {rates['matmul']['tflops']:.1f} TFLOP/s, copy "
          f"{rates['copy']['gbps']:.0f} GB/s", flush=True)

    def dump(rows: list[Row]) -> None:
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"device": dev_name, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
                           "backends": ops.available_backends(), "rates": rates,
                           "rows": [asdict(r) for r in rows]}, fh, indent=1)

    rows = []
    if not args.no_dct:
        rows += dct_rows((1, 64, 512), device, mrt)
        dump(rows)
    done = list(rows)
    if not args.no_attention:
        rows = done + attention_rows(suites(device)[suite], dtypes, device, mrt, not args.no_flex,
                                     on_rows=lambda r: dump(done + r))
    dump(rows)
    print_table(rows, dev_name, rates)
    return 0 if not any(r.note.startswith("WRONG") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
