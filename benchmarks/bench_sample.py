"""Sampling throughput: motions/s for DDIM-50 and DDPM-1000 at several batch sizes, with
and without guidance (keyframe + text CFG and transition guidance), STYLE item 14.

    python benchmarks/bench_sample.py --preset small --batch 1,64,512 --json out.json
    python benchmarks/bench_sample.py --quick          # tiny model, CPU-friendly

Checks first that the guided sampler runs and gives finite output, warms up, times whole
sampling calls (CUDA-synchronised), prints a table with the device name, writes JSON.
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from diffkfc.model import DiffKFC, Keyframes, model_config
from diffkfc.sampling import SampleSettings, Sampler

CONFIGS = {
    "plain": dict(kf_scale=1.0, text_scale=1.0, tg_scale=0.0),
    "guided": dict(kf_scale=2.5, text_scale=1.5, tg_scale=100.0, tg_mode="x0"),
    "guided-exact": dict(kf_scale=2.5, text_scale=1.0, tg_scale=100.0, tg_mode="exact"),
}
SAMPLERS = {"ddim50": dict(sampler="ddim", steps=50), "ddpm1000": dict(sampler="ddpm", steps=None)}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small", choices=("paper", "small", "tiny"))
    p.add_argument("--batch", default="1,64,512")
    p.add_argument("--length", type=int, default=196)
    p.add_argument("--samplers", default="ddim50,ddpm1000")
    p.add_argument("--configs", default="plain,guided")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="tiny model, batch 1,8, length 60, ddim50 only")
    p.add_argument("--json", help="write results here")
    a = p.parse_args(argv)
    if a.quick:
        a.preset, a.batch, a.length, a.samplers = "tiny", "1,8", 60, "ddim50"
    device = torch.device(a.device)
    dtype = getattr(torch, a.dtype)
    torch.manual_seed(0)
    cfg = model_config(a.preset, feature_dim=263, dropout=0.0)
    model = DiffKFC(cfg).to(device=device, dtype=dtype).eval()
    sampler = Sampler(model)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or "cpu")
    rows = []
    for bs in [int(b) for b in a.batch.split(",")]:
        n = a.length
        emb = torch.randn(bs, cfg.text_dim, device=device)
        mask = torch.zeros(bs, n, dtype=torch.bool, device=device)
        mask[:, :: max(1, n // 10)] = True  # ~5-10 % keyframes
        kf = Keyframes(mask, torch.randn(bs, n, cfg.feature_dim, device=device, dtype=dtype))
        for sname in a.samplers.split(","):
            for cname in a.configs.split(","):
                st = SampleSettings(**SAMPLERS[sname], **CONFIGS[cname])
                gen = torch.Generator(device=device).manual_seed(0)
                # correctness first + warm-up: a short run of the same settings
                warm = st.replace(steps=2)
                out = sampler.sample(None, [n] * bs, keyframes=kf, settings=warm, text_emb=emb, generator=gen)
                assert torch.isfinite(out.features).all(), "non-finite sample"
                _sync(device)
                times = []
                for _ in range(a.repeats):
                    t0 = time.perf_counter()
                    sampler.sample(None, [n] * bs, keyframes=kf, settings=st, text_emb=emb, generator=gen)
                    _sync(device)
                    times.append(time.perf_counter() - t0)
                best = min(times)
                rows.append(dict(batch=bs, length=n, sampler=sname, config=cname, seconds=best,
                                 motions_per_s=bs / best, steps=50 if sname == "ddim50" else 1000))
                r = rows[-1]
                print(f"{name:>24} {a.preset:>6} B={bs:<4} {sname:>9} {cname:>13} {best:9.3f} s  "
                      f"{r['motions_per_s']:9.2f} motions/s", flush=True)
    result = dict(device=name, torch=torch.__version__, preset=a.preset, dtype=a.dtype, rows=rows)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
