"""Smoke test of an installed diffkfc, run by the wheel checks in a fresh virtual environment.

    python wheel_smoke.py --prefix VENV [--local cputorch2.13] [--device cpu|cuda] [--json OUT]

Run outside the source tree (``import diffkfc`` must resolve under ``--prefix``, the
environment the wheel was installed into). Checks: the installed version (and its local
part), ``build_info()`` and that the compiled extension loaded, then every compiled backend
usable on ``--device`` against ``reference`` for every op it implements (forward, and
backward where the op has one). Used by ``scripts/wheel_check.py`` (CPU, in
``make test``) and ``scripts/gpu_wheel_check.sh`` (GPU). Exits non-zero on any failure.
"""
from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import sys

import torch


def _close(name: str, got: torch.Tensor, want: torch.Tensor, tol: float) -> None:
    err = (got.double() - want.double()).abs().max().item() if got.numel() else 0.0
    if not (got.shape == want.shape and err <= tol):
        raise AssertionError(f"{name}: shape {tuple(got.shape)} vs {tuple(want.shape)}, max error {err:.3g} > {tol:g}")


def check_backend(ops, backend: str, device: str) -> list[str]:
    """Every op ``backend`` implements, on ``device``, against the reference; returns the ops checked."""
    from diffkfc.ops import reference

    gen = torch.Generator().manual_seed(0)
    checked = []
    implemented = ops.backends.get(backend).OPS

    if "dilated_mask_attention" in implemented:
        q, k, v = (torch.randn(2, 2, 37, 16, generator=gen).to(device).requires_grad_(True) for _ in range(3))
        valid = (torch.rand(2, 37, generator=gen) < 0.6).to(device)
        valid[1] = False  # a row with no key: exactly zero, zero gradient
        grad = torch.randn(2, 2, 37, 16, generator=gen).to(device)
        for window in (0, 3, 36):
            with ops.backend(backend):
                out = ops.dilated_mask_attention(q, k, v, valid, window)
            want = reference.dilated_mask_attention(q, k, v, valid, window, 16 ** -0.5)
            _close(f"{backend} dilated_mask_attention w={window} out", out, want, 1e-4)
            got_g = torch.autograd.grad(out, (q, k, v), grad)
            want_g = torch.autograd.grad(want, (q, k, v), grad)
            for name, a, b in zip(("dq", "dk", "dv"), got_g, want_g):
                _close(f"{backend} dilated_mask_attention w={window} {name}", a, b, 1e-4)
        checked.append("dilated_mask_attention")

    if "dilate_mask" in implemented:
        valid = (torch.rand(3, 50, generator=gen) < 0.1).to(device)
        pad = (torch.arange(50)[None, :] < torch.tensor([[50], [30], [1]])).to(device)
        for window in (0, 2, 60):
            with ops.backend(backend):
                got = ops.dilate_mask(valid, window, pad)
            want = reference.dilate_mask(valid, window, pad)
            if not torch.equal(got, want):
                raise AssertionError(f"{backend} dilate_mask w={window}: differs from reference")
        checked.append("dilate_mask")

    if "dct_smoothness" in implemented:
        x = torch.randn(2, 40, 7, generator=gen).to(device).requires_grad_(True)
        key_idx = torch.tensor([[0, 20, -1], [5, 39, 12]]).to(device)
        key_val = torch.randn(2, 3, 7, generator=gen).to(device)
        lengths = torch.tensor([40, 40]).to(device)
        with ops.backend(backend):
            loss, grad = ops.dct_smoothness(x, key_idx, key_val, 5, 4, lengths)
        with ops.backend("reference"):
            want_loss, want_grad = ops.dct_smoothness(x, key_idx, key_val, 5, 4, lengths)
        _close(f"{backend} dct_smoothness loss", loss, want_loss, 1e-5)
        _close(f"{backend} dct_smoothness grad", grad, want_grad, 1e-5)
        (dx,) = torch.autograd.grad(loss.sum(), x)
        _close(f"{backend} dct_smoothness d loss / dx", dx, want_grad, 1e-5)
        checked.append("dct_smoothness")
    return checked


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", required=True, help="the environment diffkfc must be imported from")
    parser.add_argument("--local", default=None, help="expected local version part, e.g. cputorch2.13")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None, help="write the report here")
    args = parser.parse_args(argv)

    import diffkfc
    import diffkfc.ops as ops

    where = os.path.realpath(diffkfc.__file__)
    if not where.startswith(os.path.realpath(args.prefix) + os.sep):
        raise SystemExit(f"diffkfc imported from {where}, not from the installed wheel under {args.prefix}")
    version = importlib.metadata.version("diffkfc")
    if args.local is not None and version != f"{diffkfc.__version__}+{args.local}":
        raise SystemExit(f"installed version {version}, expected {diffkfc.__version__}+{args.local}")
    info, status = ops.build_info(), ops.extension_status()
    if not (info and info["loaded"]):
        raise SystemExit(f"the compiled extension did not load from the wheel: {status}")
    if args.device == "cuda" and not status["cuda_kernels"]:
        raise SystemExit(f"the wheel has no CUDA kernels: {info}")

    compiled = [b for b in ops.available_backends(args.device) if b != "reference"]
    report = {"version": version, "diffkfc": where, "torch": torch.__version__, "build_info": info,
              "extension_status": status, "device": args.device, "checked": {}}
    for backend in compiled:
        report["checked"][backend] = check_backend(ops, backend, args.device)
    expected = {"cpp"} if args.device == "cpu" else {"cuda"}
    missing = expected - set(report["checked"])
    print(json.dumps(report, indent=1, default=str))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1, default=str)
    if missing:
        raise SystemExit(f"backends {sorted(missing)} not usable from the wheel on {args.device}: {status}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
